"""results.npz and summary.json: the per-variant contract of DESIGN.md.

Dense frames are the spline sampled uniformly (default 100 Hz, both ends
included); `sample_time` are the optimizer's sample instants. Float arrays are
float64 in the ground frame. Beyond the contract, the file also holds
`segment_rotation` (T, S, 3, 3), the ground-frame rotation of every segment frame,
`joint_offset` (J, 3), each joint centre in its parent segment's frame at rest,
and `trunk_tilt` (T,) [rad], which the USD exporter and plots use.
Writes are atomic: a temporary file in the same folder, then a rename.
"""

from __future__ import annotations

import json
import math
import os
import tempfile
from pathlib import Path

import numpy as np
import torch

from .. import spline
from ..dynamics import igf_wrench, trunk_tilt
from ..model.kinematics import forward_kinematics


def atomic_write_bytes(path: Path, data: bytes) -> None:
    """Write `data` to `path` through a temporary file and a rename."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def atomic_write_text(path: Path, text: str) -> None:
    atomic_write_bytes(path, text.encode())


def dense_arrays(problem, x: torch.Tensor, b: int, rate_hz: float = 100.0) -> dict:
    """The contract's arrays for variant b of `problem` at design vector x (B, n)."""
    with torch.no_grad():
        sub = problem.select([b])
        xb = x[b:b + 1].to(dtype=sub.skel.dtype)
        ctrl, d_stage, d_outer = sub.unpack(xb)
        knots = sub.knots(d_stage, d_outer)
        n_seg = sub.n_seg
        t = spline.uniform_times(knots[0], rate_hz)[None]
        q, qd, qdd = spline.evaluate(ctrl, knots, t)
        kin = forward_kinematics(sub.skel, q, qd, qdd)
        w = igf_wrench(sub.skel.segment_mass, kin.com_pos, kin.com_acc, sub.gravity)
        m = sub.skel.segment_mass[:, None, :, None]
        com = (m * kin.com_pos).sum(2) / m.sum(2)
        com_acc = (m * kin.com_acc).sum(2) / m.sum(2)
        seg = spline.find_segment(knots, t)[0]
        stage = (seg // sub.settings.segments_per_stage).clamp(max=sub.G - 1)
        contact = sub.plan.contact.to(stage.device)[stage]
        st, _ = spline.segment_sample_times(knots, sub.settings.samples_per_segment, True)
        stage_time = torch.cat([torch.zeros(1, dtype=knots.dtype, device=knots.device),
                                d_stage[0].cumsum(0)])
        _, tilt = trunk_tilt(kin.frame_pos[:, :, sub.pelvis_frame],
                             sub.trunk_top(kin.frame_pos), sub.gravity)
        sk = sub.skel
        gaps = torch.cat([d_outer[0, :2], (d_stage[0] / sub.settings.segments_per_stage)
                          .repeat_interleave(sub.settings.segments_per_stage), d_outer[0, 2:]])
        seg_rot = kin.frame_rot[0][:, sk.segment_frame]
        joint_offset = sk.dof_offset[0][[int((sk.dof_segment == s).nonzero()[0]) for s in
                                         range(len(sk.segment_names))]]
        del n_seg
    f = lambda a: a.detach().cpu().to(torch.float64).numpy()  # noqa: E731
    u = lambda names: np.array(list(names), dtype=str)  # noqa: E731
    return {
        "time": f(t[0]), "sample_time": f(st[0]),
        "q": f(q[0]), "qd": f(qd[0]), "qdd": f(qdd[0]),
        "dof_names": u(sk.dof_names), "segment_names": u(sk.segment_names),
        "segment_mass": f(sk.segment_mass[0]), "segment_com": f(kin.com_pos[0]),
        "joint_names": u(sk.joint_names),
        "joint_parent": sk.segment_parent.cpu().numpy().astype(np.int64),
        "joint_position": f(kin.joint_pos[0]),
        "foot_point_names": u(sk.point_names), "foot_point": f(kin.point_pos[0]),
        "contact": contact.cpu().numpy().astype(bool),
        "stage_names": u(sub.plan.stages), "stage_time": f(stage_time),
        "com": f(com[0]), "com_acc": f(com_acc[0]), "zmp": f(w.zmp[0]),
        "gravity": f(sub.gravity[0]), "durations": f(gaps), "knots": f(knots[0]),
        "control_points": f(ctrl[0]),
        "segment_rotation": f(seg_rot), "joint_offset": f(joint_offset),
        "trunk_tilt": f(tilt[0]),
    }


def write_results_npz(path, arrays: dict) -> None:
    """Atomically write the arrays as an uncompressed .npz readable with allow_pickle=False."""
    import io

    buf = io.BytesIO()
    np.savez(buf, **arrays)
    atomic_write_bytes(Path(path), buf.getvalue())


def _jsonable(v):
    if isinstance(v, dict):
        return {str(k): _jsonable(a) for k, a in v.items()}
    if isinstance(v, (list, tuple)):
        return [_jsonable(a) for a in v]
    if isinstance(v, torch.Tensor):
        return _jsonable(v.tolist())
    if isinstance(v, (np.floating, np.integer)):
        return v.item()
    if isinstance(v, float) and not math.isfinite(v):
        return None
    return v


def write_summary_json(path, summary: dict) -> None:
    atomic_write_text(Path(path), json.dumps(_jsonable(summary), indent=2, sort_keys=False) + "\n")
