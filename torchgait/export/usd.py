"""USD export of a solved gait: an animated UsdSkel walker on an (inclined) walking surface.

`export_usd(results, path)` writes one stage (``.usda`` ASCII, ``.usdc`` binary, ``.usd``
binary) laid out as::

    /Gait                       Xform, defaultPrim. Its one op, ``xformOp:rotateY`` (double),
                                is the surface tilt: -degrees(slope angle). Everything below is
                                authored in the solver's ground frame (x anterior along the
                                surface, y left, z the surface normal) and this op turns the
                                ground frame into the world (Z up, gravity -z). Level walks get
                                rotateY = 0 (the op is always authored).
      Walker                    SkelRoot
        Skeleton                Skeleton: joints as paths (root, root/spine1, ...), parents
                                before children; jointNames = the unique leaf names; rest pose =
                                identity rotations with translations joint_offset (the root at
                                its frame-0 position); bindTransforms = that rest pose in skel
                                space (product of the restTransforms along the chain).
        Animation               SkelAnimation: per frame, local translations (the root's world
                                position; for other joints R_parent^T (p_joint - p_parent), which
                                equals joint_offset for a consistent result) and local rotations
                                R_parent^T R_segment as quatf; scales constant ones.
        Body/<segment>          Mesh per segment: low-poly capsules from the joint to its child
                                joints (or to the foot points it carries, or along its COM for a
                                leaf), radius ~ mass^(1/3), authored in bind (rest) space and
                                rigidly bound to its joint (constant skel:jointIndices [j],
                                weights [1], geomBindTransform identity).
      Surface
        Ground                  a large quad in the plane z = 0 (normal +z in the ground frame)
        Footprints/<side>_NN    one flat polygon per foot per stance phase: the convex hull of
                                that foot's contact points at the middle frame of the contact
                                interval, 1 mm above the surface
        Tracks/COM, Tracks/ZMP  linear BasisCurves: the whole-body COM projected on z = 0, the ZMP
      Markers/COM, Markers/ZMP  spheres following the COM and the ZMP (time-sampled translate)

Time codes are frame indices 0 .. T-1 at timeCodesPerSecond = the frame rate (1/dt of
``time``, rounded to an integer when within 1e-6); frame i is at time[0] + i / rate. The root
layer's customLayerData holds the variant name and params, the stage names and times, the
slope, gravity and the torchgait version (when ``torchgait.__version__`` exists).
The file is written to a temporary file in the same folder and renamed into place.
"""

from __future__ import annotations

import json
import math
import os
import uuid
from collections.abc import Mapping
from pathlib import Path

import numpy as np

__all__ = ["export_usd", "slope_angle", "slope_rotation", "matrix_to_quat_xyzw",
           "GAIT_PATH", "WALKER_PATH", "SKELETON_PATH", "ANIMATION_PATH", "GROUND_PATH"]

GAIT_PATH = "/Gait"
WALKER_PATH = "/Gait/Walker"
SKELETON_PATH = "/Gait/Walker/Skeleton"
ANIMATION_PATH = "/Gait/Walker/Animation"
BODY_PATH = "/Gait/Walker/Body"
SURFACE_PATH = "/Gait/Surface"
GROUND_PATH = "/Gait/Surface/Ground"
FOOTPRINTS_PATH = "/Gait/Surface/Footprints"
TRACKS_PATH = "/Gait/Surface/Tracks"
MARKERS_PATH = "/Gait/Markers"

_REQUIRED = ("time", "joint_names", "joint_parent", "joint_position", "segment_rotation",
             "joint_offset")
_FOOTPRINT_LIFT = 1e-3      # footprints float this far above the surface [m]
_TRACK_WIDTH = 0.01         # BasisCurves width [m]
_SIDE_COLOR = {"r": (0.80, 0.30, 0.25), "l": (0.25, 0.45, 0.80), "": (0.75, 0.75, 0.72)}


# --------------------------------------------------------------------------- math helpers

def slope_angle(gravity) -> float:
    """Surface inclination a [rad] from the ground-frame gravity -|g| (sin a, 0, cos a)."""
    g = np.asarray(gravity, dtype=np.float64).reshape(3)
    n = float(np.linalg.norm(g))
    if not n > 0:
        raise ValueError(f"gravity = {g.tolist()}: expected a non-zero vector")
    if abs(g[1]) > 1e-6 * n:
        raise ValueError(f"gravity = {g.tolist()} has a lateral (y) component; only slopes "
                         "about the ground frame's y axis are supported")
    return math.atan2(-g[0], -g[2])


def slope_rotation(angle: float) -> np.ndarray:
    """(3, 3) R_y(-angle): ground-frame vectors -> world (gravity then points along -z)."""
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[c, 0.0, -s], [0.0, 1.0, 0.0], [s, 0.0, c]])


def matrix_to_quat_xyzw(R) -> np.ndarray:
    """Rotation matrices (..., 3, 3) -> unit quaternions (..., 4) ordered (x, y, z, w), w >= 0.

    Shepperd's method (the largest of w, x, y, z is computed from the trace), then normalized.
    The (x, y, z, w) order is what ``Vt.QuatfArray.FromNumpy`` expects (``Gf.Quatf`` takes w
    first).
    """
    R = np.asarray(R, dtype=np.float64)
    m00, m11, m22 = R[..., 0, 0], R[..., 1, 1], R[..., 2, 2]
    tr = m00 + m11 + m22
    cand = np.stack([tr, m00, m11, m22], -1)
    k = cand.argmax(-1)
    q = np.empty(R.shape[:-2] + (4,))          # (w, x, y, z) first, reordered at the end
    # w largest
    s = np.sqrt(np.maximum(1.0 + tr, 1e-300)) * 2
    qw = np.stack([s / 4, (R[..., 2, 1] - R[..., 1, 2]) / s, (R[..., 0, 2] - R[..., 2, 0]) / s,
                   (R[..., 1, 0] - R[..., 0, 1]) / s], -1)
    s = np.sqrt(np.maximum(1.0 + m00 - m11 - m22, 1e-300)) * 2
    qx = np.stack([(R[..., 2, 1] - R[..., 1, 2]) / s, s / 4, (R[..., 0, 1] + R[..., 1, 0]) / s,
                   (R[..., 0, 2] + R[..., 2, 0]) / s], -1)
    s = np.sqrt(np.maximum(1.0 - m00 + m11 - m22, 1e-300)) * 2
    qy = np.stack([(R[..., 0, 2] - R[..., 2, 0]) / s, (R[..., 0, 1] + R[..., 1, 0]) / s, s / 4,
                   (R[..., 1, 2] + R[..., 2, 1]) / s], -1)
    s = np.sqrt(np.maximum(1.0 - m00 - m11 + m22, 1e-300)) * 2
    qz = np.stack([(R[..., 1, 0] - R[..., 0, 1]) / s, (R[..., 0, 2] + R[..., 2, 0]) / s,
                   (R[..., 1, 2] + R[..., 2, 1]) / s, s / 4], -1)
    for i, cq in enumerate((qw, qx, qy, qz)):
        q = np.where((k == i)[..., None], cq, q)
    q /= np.linalg.norm(q, axis=-1, keepdims=True)
    q = np.where(q[..., :1] < 0, -q, q)
    q = np.where(np.abs(q) < 1e-12, 0.0, q)        # round-off noise, not rotation
    return q[..., [1, 2, 3, 0]]


def _continuous(q: np.ndarray) -> np.ndarray:
    """Flip quaternion signs along axis 0 so consecutive samples lie in the same hemisphere."""
    q = q.copy()
    for t in range(1, q.shape[0]):
        flip = (q[t] * q[t - 1]).sum(-1) < 0
        q[t, flip] *= -1
    return q


def _slerp(q0: np.ndarray, q1: np.ndarray, u: np.ndarray) -> np.ndarray:
    """Spherical interpolation of (..., 4) quaternions with fractions u (...)."""
    d = (q0 * q1).sum(-1)
    q1 = np.where((d < 0)[..., None], -q1, q1)
    d = np.abs(d).clip(max=1.0)
    th = np.arccos(d)
    sin = np.sin(th)
    small = sin < 1e-9
    safe = np.where(small, 1.0, sin)
    w0 = np.where(small, 1 - u, np.sin((1 - u) * th) / safe)
    w1 = np.where(small, u, np.sin(u * th) / safe)
    q = w0[..., None] * q0 + w1[..., None] * q1
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


def _frame_rate(time: np.ndarray) -> float:
    if time.ndim != 1 or time.size < 2:
        raise ValueError(f"time has shape {time.shape}: need at least two frames (or pass fps)")
    dt = np.diff(time)
    mean = float(dt.mean())
    if not mean > 0 or np.abs(dt - mean).max() > 1e-6 * mean + 1e-12:
        raise ValueError("time is not uniformly spaced and increasing")
    rate = 1.0 / mean
    return float(round(rate)) if abs(rate - round(rate)) <= 1e-6 else rate


def _hull2d(p: np.ndarray) -> np.ndarray:
    """Convex hull of (n, 2) points, counter-clockwise, collinear points dropped."""
    pts = sorted({(float(a), float(b)) for a, b in np.round(p, 12)})
    if len(pts) < 3:
        return np.array(pts).reshape(-1, 2)

    def cross(o, a, b):
        return (a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0])

    lower, upper = [], []
    for q in pts:
        while len(lower) >= 2 and cross(lower[-2], lower[-1], q) <= 1e-14:
            lower.pop()
        lower.append(q)
    for q in reversed(pts):
        while len(upper) >= 2 and cross(upper[-2], upper[-1], q) <= 1e-14:
            upper.pop()
        upper.append(q)
    return np.array(lower[:-1] + upper[:-1])


def _capsule(p0, p1, radius: float, n_around: int = 12, n_cap: int = 3):
    """Closed, outward-facing capsule mesh around the segment p0 -> p1.

    Returns (points (n, 3), faceVertexCounts (f,), faceVertexIndices (k,)).
    """
    p0, p1 = np.asarray(p0, float), np.asarray(p1, float)
    axis = p1 - p0
    L = float(np.linalg.norm(axis))
    e3 = axis / L if L > 1e-12 else np.array([0.0, 0.0, 1.0])
    helper = np.array([1.0, 0, 0]) if abs(e3[0]) < 0.9 else np.array([0, 1.0, 0])
    e1 = np.cross(e3, helper)
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(e3, e1)
    ang = 2 * np.pi * np.arange(n_around) / n_around
    lat = np.concatenate([-np.pi / 2 + np.pi / 2 * np.arange(1, n_cap + 1) / n_cap,  # to 0
                          np.pi / 2 * np.arange(0, n_cap) / n_cap])                 # from 0
    base = np.concatenate([np.zeros(n_cap), np.full(n_cap, L)])
    rings = []
    for phi, z0 in zip(lat, base, strict=True):
        rho = radius * np.cos(phi)
        rings.append(np.stack([rho * np.cos(ang), rho * np.sin(ang),
                               np.full(n_around, z0 + radius * np.sin(phi))], -1))
    local = np.concatenate([[[0, 0, -radius]], *rings, [[0, 0, L + radius]]])
    n_r = len(rings)
    ring = lambda r, i: 1 + r * n_around + (i % n_around)  # noqa: E731
    counts, idx = [], []
    top = 1 + n_r * n_around
    for i in range(n_around):                                  # bottom fan (seen from -z)
        counts.append(3)
        idx += [0, ring(0, i + 1), ring(0, i)]
    for r in range(n_r - 1):
        for i in range(n_around):
            counts.append(4)
            idx += [ring(r, i), ring(r, i + 1), ring(r + 1, i + 1), ring(r + 1, i)]
    for i in range(n_around):                                  # top fan
        counts.append(3)
        idx += [ring(n_r - 1, i), ring(n_r - 1, i + 1), top]
    pts = p0 + local @ np.stack([e1, e2, e3])
    return pts, np.array(counts), np.array(idx)


# --------------------------------------------------------------------------- input handling

def _load(results) -> dict:
    if isinstance(results, Mapping):
        return {k: (v if isinstance(v, str) else np.asarray(v)) for k, v in results.items()}
    with np.load(Path(results), allow_pickle=False) as f:
        return {k: f[k] for k in f.files}


def _default_name(results, path: Path) -> str:
    if isinstance(results, Mapping):
        for key in ("variant", "name"):
            v = results.get(key)
            if isinstance(v, str) or (isinstance(v, np.ndarray) and v.dtype.kind == "U"
                                      and v.ndim == 0):
                return str(v)
        return path.stem
    p = Path(results)
    return p.parent.name if p.stem == "results" and p.parent.name else p.stem


def _vt(value):
    """A Python / numpy value as something a VtDictionary (customLayerData) can hold."""
    from pxr import Vt

    if value is None:
        return "None"
    if isinstance(value, (bool, np.bool_)):
        return bool(value)
    if isinstance(value, (int, np.integer)):
        return int(value)
    if isinstance(value, (float, np.floating)):
        return float(value)
    if isinstance(value, (str, np.str_)):
        return str(value)
    if isinstance(value, os.PathLike):
        return os.fspath(value)
    if isinstance(value, Mapping):
        return {str(k): _vt(v) for k, v in value.items()}
    if hasattr(value, "detach") and hasattr(value, "cpu"):   # a torch tensor
        value = value.detach().cpu().numpy()
    if isinstance(value, (list, tuple, np.ndarray)):
        a = np.asarray(value) if not isinstance(value, np.ndarray) else value
        if a.ndim == 1 and a.dtype != object:
            if a.dtype.kind == "b":
                return Vt.BoolArray([bool(x) for x in a])
            if a.dtype.kind in "iu":
                return Vt.Int64Array([int(x) for x in a])
            if a.dtype.kind == "f":
                return Vt.DoubleArray([float(x) for x in a])
            if a.dtype.kind == "U":
                return Vt.StringArray([str(x) for x in a])
        if a.ndim == 0 and a.dtype != object:
            return _vt(a.item())
        return json.dumps(a.tolist() if a.dtype != object else list(value), default=str)
    return str(value)


# --------------------------------------------------------------------------- the exporter

def export_usd(results, path, *, name: str | None = None, params: Mapping | None = None,
               fps: float | None = None) -> Path:
    """Write a solved gait as a USD stage with an animated UsdSkel walker.

    Args:
        results: path of a ``results.npz`` or a dict of its arrays (see torchgait.export.results).
        path: output file, ending ``.usda`` (ASCII), ``.usdc`` or ``.usd`` (binary).
        name: variant name stored in customLayerData (default: the results' folder name, or
            the output file's stem for a dict).
        params: the variant's parameters, stored in customLayerData["params"].
        fps: frame rate of the animation. Default: the results' own rate 1/dt. Any other rate
            resamples the animation (root translation linear, joint rotations slerp) over
            [time[0], time[-1]]; the surface, footprints and tracks are unaffected.
    Returns:
        The written path.
    """
    from pxr import Gf, Sdf, Tf, Usd, UsdGeom, UsdSkel, Vt

    path = Path(path)
    fmt = path.suffix.lower()
    if fmt not in (".usda", ".usdc", ".usd"):
        raise ValueError(f"{path}: the file name must end with .usda, .usdc or .usd")
    data = _load(results)
    missing = [k for k in _REQUIRED if k not in data]
    if missing:
        raise ValueError(f"results lack {missing}")
    if name is None:
        name = _default_name(results, path)

    time = np.asarray(data["time"], np.float64)
    P = np.asarray(data["joint_position"], np.float64)            # (T, J, 3)
    Rseg = np.asarray(data["segment_rotation"], np.float64)       # (T, J, 3, 3)
    parent = np.asarray(data["joint_parent"]).astype(np.int64)
    offset = np.asarray(data["joint_offset"], np.float64)
    T, J = P.shape[:2]
    if P.shape != (T, J, 3) or Rseg.shape != (T, J, 3, 3) or time.shape != (T,):
        raise ValueError(f"shapes disagree: time {time.shape}, joint_position {P.shape}, "
                         f"segment_rotation {Rseg.shape}")
    if parent.shape != (J,) or offset.shape != (J, 3):
        raise ValueError(f"joint_parent {parent.shape} / joint_offset {offset.shape}: expected "
                         f"({J},) / ({J}, 3)")
    if np.any(parent >= np.arange(J)) or np.any(parent < -1):
        raise ValueError(f"joint_parent = {parent.tolist()}: parents must come before children")

    joint_names = [str(n) for n in np.asarray(data["joint_names"]).reshape(-1)]
    seg_names = ([str(n) for n in np.asarray(data["segment_names"]).reshape(-1)]
                 if "segment_names" in data else joint_names)
    leaf = [Tf.MakeValidIdentifier(n) for n in joint_names]
    if len(set(leaf)) != J:
        raise ValueError(f"joint names {joint_names} are not unique valid identifiers")
    joint_paths = []
    for j in range(J):
        joint_paths.append(leaf[j] if parent[j] < 0 else f"{joint_paths[parent[j]]}/{leaf[j]}")

    gravity = np.asarray(data.get("gravity", (0.0, 0.0, -9.81)), np.float64).reshape(3)
    a = slope_angle(gravity)

    data_rate = _frame_rate(time) if T > 1 else None
    if fps is None:
        rate = data_rate if data_rate is not None else 1.0
    else:
        rate = float(fps)
        if not (rate > 0 and math.isfinite(rate)):
            raise ValueError(f"fps = {fps}: expected a positive frame rate")

    # ---- local joint transforms (ground frame; the root's parent is the ground)
    Rp = np.where((parent < 0)[None, :, None, None], np.eye(3),
                  Rseg[:, np.maximum(parent, 0)])                 # (T, J, 3, 3)
    Pp = np.where((parent < 0)[None, :, None], 0.0, P[:, np.maximum(parent, 0)])
    loc_t = np.einsum("tjki,tjk->tji", Rp, P - Pp)                # R_p^T (p - p_p)
    loc_q = _continuous(matrix_to_quat_xyzw(np.einsum("tjki,tjkl->tjil", Rp, Rseg)))
    com = np.asarray(data["com"], np.float64) if "com" in data else None
    zmp = np.asarray(data["zmp"], np.float64) if "zmp" in data else None

    # ---- resampling to the requested rate
    if data_rate is not None and abs(rate - data_rate) > 1e-9 * data_rate:
        n_out = int(math.floor((time[-1] - time[0]) * rate + 1e-6)) + 1
        s = (np.arange(n_out) / rate) * data_rate                 # fractional frame index
        i0 = np.clip(np.floor(s + 1e-9).astype(int), 0, T - 1)
        i1 = np.minimum(i0 + 1, T - 1)
        u = np.clip(s - i0, 0.0, 1.0)

        def lerp(x):
            sh = (-1,) + (1,) * (x.ndim - 1)
            return x[i0] * (1 - u).reshape(sh) + x[i1] * u.reshape(sh)

        loc_t = lerp(loc_t)
        loc_q = _continuous(_slerp(loc_q[i0], loc_q[i1],
                                   np.broadcast_to(u[:, None], (n_out, J))))
        com_anim = lerp(com) if com is not None else None
        zmp_anim = lerp(zmp) if zmp is not None else None
    else:
        n_out = T
        com_anim, zmp_anim = com, zmp

    # ---- rest / bind pose: identity rotations, translations joint_offset (root: frame 0)
    rest_t = np.where((parent < 0)[:, None], P[0], offset)
    bind_t = np.zeros((J, 3))
    for j in range(J):
        bind_t[j] = rest_t[j] + (bind_t[parent[j]] if parent[j] >= 0 else 0.0)

    stage = Usd.Stage.CreateInMemory()
    layer = stage.GetRootLayer()
    UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.z)
    UsdGeom.SetStageMetersPerUnit(stage, 1.0)
    stage.SetTimeCodesPerSecond(rate)
    stage.SetFramesPerSecond(rate)
    stage.SetStartTimeCode(0)
    stage.SetEndTimeCode(n_out - 1)
    layer.documentation = f"torchgait gait '{name}' (Kim et al. 2008 walking prediction)"

    def matrix(t) -> Gf.Matrix4d:
        return Gf.Matrix4d(1.0).SetTranslate(Gf.Vec3d(*map(float, t)))

    def vec3f(x):
        return Vt.Vec3fArray.FromNumpy(np.ascontiguousarray(x, dtype=np.float32).reshape(-1, 3))

    def set_extent(gprim, pts):
        pts = np.asarray(pts).reshape(-1, 3)
        gprim.CreateExtentAttr(Vt.Vec3fArray([Gf.Vec3f(*map(float, pts.min(0))),
                                              Gf.Vec3f(*map(float, pts.max(0)))]))

    def color(gprim, rgb):
        gprim.CreateDisplayColorPrimvar(UsdGeom.Tokens.constant).Set(
            Vt.Vec3fArray([Gf.Vec3f(*rgb)]))

    def mesh(prim_path, pts, counts, indices, rgb):
        m = UsdGeom.Mesh.Define(stage, prim_path)
        m.CreatePointsAttr(vec3f(pts))
        m.CreateFaceVertexCountsAttr(Vt.IntArray([int(c) for c in counts]))
        m.CreateFaceVertexIndicesAttr(Vt.IntArray([int(i) for i in indices]))
        m.CreateSubdivisionSchemeAttr(UsdGeom.Tokens.none)
        set_extent(m, pts)
        color(m, rgb)
        return m

    gait = UsdGeom.Xform.Define(stage, GAIT_PATH)
    stage.SetDefaultPrim(gait.GetPrim())
    gait.AddRotateYOp(UsdGeom.XformOp.PrecisionDouble).Set(-math.degrees(a) + 0.0)  # + 0.0: no "-0"

    # ---- skeleton and animation
    UsdSkel.Root.Define(stage, WALKER_PATH)
    skel = UsdSkel.Skeleton.Define(stage, SKELETON_PATH)
    skel.CreateJointsAttr(Vt.TokenArray(joint_paths))
    skel.CreateJointNamesAttr(Vt.TokenArray(leaf))
    skel.CreateRestTransformsAttr(Vt.Matrix4dArray([matrix(t) for t in rest_t]))
    skel.CreateBindTransformsAttr(Vt.Matrix4dArray([matrix(t) for t in bind_t]))
    anim = UsdSkel.Animation.Define(stage, ANIMATION_PATH)
    anim.CreateJointsAttr(Vt.TokenArray(joint_paths))
    anim.CreateScalesAttr(Vt.Vec3hArray([Gf.Vec3h(1, 1, 1)] * J))
    tr_attr, rot_attr = anim.CreateTranslationsAttr(), anim.CreateRotationsAttr()
    for i in range(n_out):
        tc = Usd.TimeCode(i)
        tr_attr.Set(vec3f(loc_t[i]), tc)
        rot_attr.Set(Vt.QuatfArray.FromNumpy(np.ascontiguousarray(loc_q[i], np.float32)), tc)
    UsdSkel.BindingAPI.Apply(skel.GetPrim()).CreateAnimationSourceRel().SetTargets(
        [anim.GetPath()])

    # ---- one capsule mesh per segment, rigidly bound to its joint
    UsdGeom.Scope.Define(stage, BODY_PATH)
    mass = (np.asarray(data["segment_mass"], np.float64).reshape(-1)
            if "segment_mass" in data else np.full(J, 5.0))
    ends = _segment_ends(data, P, Rseg, parent, offset)
    used = set()
    for j in range(J):
        r = float(np.clip(0.02 * max(mass[j], 1e-6) ** (1 / 3), 0.01, 0.08))
        pts, counts, idx = [], [], []
        for e in ends[j]:
            cp, cc, ci = _capsule(bind_t[j], bind_t[j] + e, r)
            idx.append(ci + sum(len(x) for x in pts))
            pts.append(cp)
            counts.append(cc)
        nm = Tf.MakeValidIdentifier(seg_names[j] if j < len(seg_names) else leaf[j])
        if nm in used:
            nm = f"{nm}_{j}"
        used.add(nm)
        side = nm[-2:] if nm[-2:] in ("_r", "_l") else ""
        m = mesh(f"{BODY_PATH}/{nm}", np.concatenate(pts), np.concatenate(counts),
                 np.concatenate(idx), _SIDE_COLOR[side[1:]])
        m.GetPrim().SetCustomDataByKey("torchgait:joint", joint_paths[j])
        bind = UsdSkel.BindingAPI.Apply(m.GetPrim())
        bind.CreateSkeletonRel().SetTargets([skel.GetPath()])
        bind.CreateJointIndicesPrimvar(True, 1).Set(Vt.IntArray([j]))
        bind.CreateJointWeightsPrimvar(True, 1).Set(Vt.FloatArray([1.0]))
        bind.CreateGeomBindTransformAttr(Gf.Matrix4d(1.0))

    # ---- walking surface, footprints, tracks
    UsdGeom.Xform.Define(stage, SURFACE_PATH)
    fp = np.asarray(data["foot_point"], np.float64) if "foot_point" in data else None
    allpts = np.concatenate([P.reshape(-1, 3)] + ([fp.reshape(-1, 3)] if fp is not None
                                                  else []))
    lo, hi = allpts[:, :2].min(0) - 1.5, allpts[:, :2].max(0) + 1.5
    quad = np.array([[lo[0], lo[1], 0], [hi[0], lo[1], 0], [hi[0], hi[1], 0],
                     [lo[0], hi[1], 0]])
    g = mesh(GROUND_PATH, quad, [4], [0, 1, 2, 3], (0.55, 0.57, 0.52))
    g.CreateNormalsAttr(Vt.Vec3fArray([Gf.Vec3f(0, 0, 1)]))
    g.SetNormalsInterpolation(UsdGeom.Tokens.uniform)
    g.CreateDoubleSidedAttr(True)

    UsdGeom.Scope.Define(stage, FOOTPRINTS_PATH)
    n_side: dict[str, int] = {}
    for side, t0, t1, poly in _footprints(data, time):
        label = {"L": "left", "R": "right"}.get(side, Tf.MakeValidIdentifier(side))
        k = n_side[label] = n_side.get(label, -1) + 1
        pts = np.concatenate([poly, np.full((len(poly), 1), _FOOTPRINT_LIFT)], 1)
        m = mesh(f"{FOOTPRINTS_PATH}/{label}_{k:02d}", pts, [len(poly)],
                 list(range(len(poly))),
                 _SIDE_COLOR.get(side.lower(), _SIDE_COLOR[""]))
        m.GetPrim().SetCustomData({"foot": label, "startTime": float(t0),
                                   "endTime": float(t1)})

    UsdGeom.Scope.Define(stage, TRACKS_PATH)
    for nm, pts, rgb in (("COM", com, (0.95, 0.75, 0.10)), ("ZMP", zmp, (0.85, 0.15, 0.55))):
        if pts is None:
            continue
        pts = pts[np.isfinite(pts).all(1)]       # e.g. an undefined ZMP in a flight phase
        if len(pts) < 2:
            continue
        if nm == "COM":
            pts[:, 2] = 0.0              # projected on the surface
        c = UsdGeom.BasisCurves.Define(stage, f"{TRACKS_PATH}/{nm}")
        c.CreateTypeAttr(UsdGeom.Tokens.linear)
        c.CreateCurveVertexCountsAttr(Vt.IntArray([len(pts)]))
        c.CreatePointsAttr(vec3f(pts))
        c.CreateWidthsAttr(Vt.FloatArray([_TRACK_WIDTH]))
        c.SetWidthsInterpolation(UsdGeom.Tokens.constant)
        lo3, hi3 = pts.min(0) - _TRACK_WIDTH / 2, pts.max(0) + _TRACK_WIDTH / 2
        set_extent(c, np.stack([lo3, hi3]))
        color(c, rgb)

    # ---- moving COM / ZMP markers
    UsdGeom.Scope.Define(stage, MARKERS_PATH)
    for nm, pts, rad, rgb in (("COM", com_anim, 0.04, (0.95, 0.75, 0.10)),
                              ("ZMP", zmp_anim, 0.025, (0.85, 0.15, 0.55))):
        if pts is None:
            continue
        sph = UsdGeom.Sphere.Define(stage, f"{MARKERS_PATH}/{nm}")
        sph.CreateRadiusAttr(rad)
        sph.CreateExtentAttr(Vt.Vec3fArray([Gf.Vec3f(-rad), Gf.Vec3f(rad)]))
        color(sph, rgb)
        op = sph.AddTranslateOp(UsdGeom.XformOp.PrecisionDouble)
        for i in np.nonzero(np.isfinite(pts).all(1))[0]:   # undefined frames interpolate
            op.Set(Gf.Vec3d(*map(float, pts[i])), Usd.TimeCode(int(i)))

    # ---- metadata
    meta = {
        "generator": "torchgait.export.usd",
        "variant": str(name),
        "params": _vt(dict(params) if params is not None else {}),
        "frameRate": float(rate),
        "timeStart": float(time[0]),
        "timeEnd": float(time[-1]),
        "slopeAngle": float(a),
        "gravity": Vt.DoubleArray([float(x) for x in gravity]),
        "surfaceTransform": f"{GAIT_PATH} xformOp:rotateY = -degrees(slopeAngle); its "
                            "children are in the solver's ground frame",
    }
    if "stage_names" in data:
        meta["stageNames"] = Vt.StringArray([str(s) for s in
                                             np.asarray(data["stage_names"]).reshape(-1)])
    if "stage_time" in data:
        meta["stageTimes"] = Vt.DoubleArray([float(s) for s in
                                             np.asarray(data["stage_time"]).reshape(-1)])
    import torchgait
    version = getattr(torchgait, "__version__", None)
    if version is not None:
        meta["torchgaitVersion"] = str(version)
    layer.customLayerData = meta

    # ---- atomic write: a temporary file next to the target (same extension), then a rename
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.stem}.{uuid.uuid4().hex[:12]}.tmp{path.suffix}")
    try:
        if not layer.Export(str(tmp)):
            raise OSError(f"USD could not write {tmp}")
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()
    cached = Sdf.Layer.Find(str(path.resolve()))
    if cached is not None:            # a stage opened on the old file in this process
        cached.Reload(True)
    return path


def _segment_ends(data, P, Rseg, parent, offset) -> list[list[np.ndarray]]:
    """Capsule end points (segment-frame vectors from the joint) for every segment.

    To each child joint; plus the foot points rigidly carried by the segment (constant in its
    frame, within 30 cm, not at the joint); plus twice the COM offset when the COM lies away
    from those capsules (a leaf such as the forearm, the head above the thorax); a 10 cm stub
    along the parent->joint direction when nothing else is known.
    """
    T, J = P.shape[:2]
    ends: list[list[np.ndarray]] = [[] for _ in range(J)]
    for c in range(J):
        if parent[c] >= 0 and np.linalg.norm(offset[c]) > 1e-3:
            ends[parent[c]].append(offset[c].copy())
    fp = np.asarray(data["foot_point"], np.float64) if "foot_point" in data else None
    com = np.asarray(data["segment_com"], np.float64) if "segment_com" in data else None
    for s in range(J):
        if fp is not None and fp.ndim == 3 and fp.shape[0] == T and T > 1:
            loc = np.einsum("tki,tpk->tpi", Rseg[:, s], fp - P[:, s:s + 1])
            mean = loc.mean(0)
            spread = np.abs(loc - mean).max((0, 2))
            for p in np.nonzero(spread < 1e-6)[0]:
                d = np.linalg.norm(mean[p])
                if 0.02 <= d <= 0.3 and all(np.linalg.norm(mean[p] - e) > 0.01 for e in ends[s]):
                    ends[s].append(mean[p])
        if com is not None and com.shape[:2] == (T, J):
            c = np.einsum("tki,tk->ti", Rseg[:, s], com[:, s] - P[:, s]).mean(0)
            if np.linalg.norm(c) > 0.02:
                def dist(e, c=c):
                    u = np.clip(c @ e / (e @ e), 0, 1)
                    return np.linalg.norm(c - u * e)
                if not ends[s] or min(dist(e) for e in ends[s]) > 0.05:
                    ends[s].append(2 * c)
        if not ends[s]:
            d = offset[s] if np.linalg.norm(offset[s]) > 1e-6 else np.array([0.0, 0, -1])
            ends[s].append(0.1 * d / np.linalg.norm(d))
    return ends


def _footprints(data, time):
    """(side, start time, end time, (n, 2) hull polygon) per foot per contact interval."""
    if not all(k in data for k in ("foot_point", "contact", "foot_point_names")):
        return []
    fp = np.asarray(data["foot_point"], np.float64)
    contact = np.asarray(data["contact"]).astype(bool)
    names = [str(n) for n in np.asarray(data["foot_point_names"]).reshape(-1)]
    if fp.ndim != 3 or contact.shape != fp.shape[:2] or len(names) != fp.shape[1]:
        return []
    out = []
    for side in sorted({n[:1] for n in names}):
        cols = np.array([i for i, n in enumerate(names) if n[:1] == side])
        on = contact[:, cols].any(1)
        edges = np.diff(np.concatenate([[0], on.astype(int), [0]]))
        for s, e in zip(np.nonzero(edges == 1)[0], np.nonzero(edges == -1)[0], strict=True):
            mid = (s + e - 1) // 2
            pts = fp[mid, cols[contact[mid, cols]], :2]
            hull = _hull2d(pts)
            if len(hull) < 3:
                hull = _hull2d(fp[mid, cols, :2])
            if len(hull) >= 3:
                out.append((side, time[s], time[e - 1], hull))
    return out
