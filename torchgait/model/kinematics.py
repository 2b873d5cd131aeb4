"""Batched forward kinematics with exact velocities and accelerations.

The paper propagates 4x4 transforms and their first and second time
derivatives DOF by DOF (Eqs. 19-23). The same quantities are computed here in
the equivalent rotation / angular-velocity form, which is exact too: for a DOF
with world axis a = R_parent @ axis and joint rate qd,

    revolute:  R = R_parent Rot(axis, q),  w = w_parent + a qd,
               dw = dw_parent + w_parent x a qd + a qdd
    prismatic: the frame origin moves along a; w, dw unchanged.

Origins follow rigid-body transport (v = v_p + w_p x r, acc = acc_p + dw_p x r
+ w_p x (w_p x r), plus the sliding terms for prismatic DOFs). Instead of one
step per DOF, all DOFs at the same depth of the tree are processed together
(about 14 steps for the 31 DOFs), which cuts the number of small tensor ops.
No finite differences anywhere; everything is differentiable by autograd.

Derivatives: `kinematics_jvp` differentiates the recursion along K tangents (forward mode
written out); `kinematics_partials` gives the derivatives by every single coordinate in
closed form, from each DOF's geometric Jacobian column and its time derivatives.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import torch

from .skeleton import PRISMATIC, Skeleton


@dataclass(frozen=True)
class Kinematics:
    """Forward kinematics of B bodies at T instants, ground frame [m, s, rad].

    frame_rot: (B, T, D, 3, 3) rotation of each DOF frame, R_GF (frame -> ground).
    frame_pos, frame_vel, frame_acc: (B, T, D, 3) DOF frame origins and derivatives.
    frame_omega, frame_alpha: (B, T, D, 3) angular velocity / acceleration.
    joint_pos: (B, T, S, 3) joint centres (the origin of each segment's frame).
    com_pos, com_vel, com_acc: (B, T, S, 3) segment COM and derivatives.
    point_pos, point_vel, point_acc: (B, T, P, 3) foot contact points and derivatives.
    """

    frame_rot: torch.Tensor
    frame_pos: torch.Tensor
    frame_vel: torch.Tensor
    frame_acc: torch.Tensor
    frame_omega: torch.Tensor
    frame_alpha: torch.Tensor
    joint_pos: torch.Tensor
    com_pos: torch.Tensor
    com_vel: torch.Tensor
    com_acc: torch.Tensor
    point_pos: torch.Tensor
    point_vel: torch.Tensor
    point_acc: torch.Tensor


def _skew(axis: torch.Tensor) -> torch.Tensor:
    """(..., 3) -> (..., 3, 3) cross-product matrix [a]x, with [a]x b = a x b."""
    x, y, z = axis.unbind(-1)
    zero = torch.zeros_like(x)
    return torch.stack([zero, -z, y, z, zero, -x, -y, x, zero], -1).reshape(*axis.shape[:-1], 3, 3)


def axis_angle_to_matrix(axis: torch.Tensor, angle: torch.Tensor) -> torch.Tensor:
    """Rodrigues' formula. axis: (..., 3) unit vectors; angle: (...) [rad] -> (..., 3, 3)."""
    K = _skew(axis)
    return _rodrigues(K, K @ K, angle)


def _cross(a, b):
    # broadcasting over leading dimensions of different counts (a tangent's K in front)
    while a.dim() < b.dim():
        a = a[None]
    while b.dim() < a.dim():
        b = b[None]
    return torch.linalg.cross(a, b, dim=-1)


# (id of a skeleton's dof_levels tuple, device) -> (that tuple, maps): the topology index maps
# are the same for every call on one skeleton (and its scaled copies, which share the tuple),
# so they are built once; keeping the tuple in the value keeps its id from being reused
_LEVEL_MAPS: dict = {}


def _level_maps(skel: Skeleton, device):
    """Level index tensors on `device`, the parent's slot in the previous level for each
    level's DOFs, the permutation from level order back to DOF order, each level's kind:
    "revolute" or "prismatic" where all its DOFs are, else "mixed", and whether each level's
    DOFs have the previous level's as their parents one to one, in order (its parent slots
    are 0, 1, ...: the paper's body's single-DOF root chain and most limb levels)."""
    key = (id(skel.dof_levels), str(device))
    hit = _LEVEL_MAPS.get(key)
    if hit is not None and hit[0] is skel.dof_levels:
        return hit[1]
    D = skel.n_dof
    slot = torch.empty(D, dtype=torch.long)
    for lv in skel.dof_levels:
        slot[lv.cpu()] = torch.arange(lv.numel())
    parent = skel.dof_parent.cpu()
    parent_slot = [None] + [slot[parent[lv.cpu()]].to(device) for lv in skel.dof_levels[1:]]
    order = torch.cat([lv.cpu() for lv in skel.dof_levels])
    inv = torch.empty(D, dtype=torch.long)
    inv[order] = torch.arange(D)
    types = skel.dof_type.cpu()
    kinds = tuple("prismatic" if bool((types[lv.cpu()] == PRISMATIC).all()) else
                  "revolute" if not bool((types[lv.cpu()] == PRISMATIC).any()) else "mixed"
                  for lv in skel.dof_levels)
    lvs = skel.dof_levels
    same = (False,) + tuple(
        lvs[k].numel() == lvs[k - 1].numel()
        and bool((parent_slot[k].cpu() == torch.arange(lvs[k].numel())).all())
        for k in range(1, len(lvs)))
    maps = (tuple(lv.to(device) for lv in lvs), parent_slot, inv.to(device), kinds, same)
    if len(_LEVEL_MAPS) > 64:
        _LEVEL_MAPS.clear()
    _LEVEL_MAPS[key] = (skel.dof_levels, maps)
    return maps


# (id of a skeleton's dof_axis, dtype, device) -> (that tensor, terms): every body of a sweep
# and its selections and scaled copies share the axes, so their Rodrigues terms are made once
_AXIS_TERMS: dict = {}


def _axis_terms(skel: Skeleton, levels: tuple, dtype, device) -> tuple:
    """Per level (in `_level_maps`' order), the DOFs' axes (n, 3), their cross-product
    matrices K = [a]x (n, 3, 3) and K @ K, in dtype on device: the parts of Rodrigues'
    formula (`axis_angle_to_matrix`) that do not depend on the angle, by the same operations."""
    key = (id(skel.dof_axis), dtype, str(device))
    hit = _AXIS_TERMS.get(key)
    if hit is not None and hit[0] is skel.dof_axis:
        return hit[1]
    axis_all = skel.dof_axis.to(dtype=dtype, device=device)
    terms = []
    for lv in levels:
        axis = axis_all[lv]
        K = _skew(axis)
        terms.append((axis, K, K @ K))
    if skel.dof_axis.requires_grad:          # axes being differentiated: no cache
        return tuple(terms)
    if len(_AXIS_TERMS) > 64:
        _AXIS_TERMS.clear()
    _AXIS_TERMS[key] = (skel.dof_axis, tuple(terms))
    return tuple(terms)


def _rodrigues(K: torch.Tensor, KK: torch.Tensor, angle: torch.Tensor,
               eye: torch.Tensor | None = None) -> torch.Tensor:
    """`axis_angle_to_matrix` from the axes' K and K @ K (n, 3, 3) and angles (..., n);
    eye: None, or the (3, 3) identity in K's dtype and device."""
    s, c = torch.sin(angle)[..., None, None], torch.cos(angle)[..., None, None]
    eye = torch.eye(3, dtype=K.dtype, device=K.device) if eye is None else eye
    return eye + s * K + (1 - c) * KK


def forward_kinematics(skel: Skeleton, q: torch.Tensor, qd: torch.Tensor | None = None,
                       qdd: torch.Tensor | None = None) -> Kinematics:
    """Frames, joint centres, segment COMs and foot points, with time derivatives.

    Args:
        skel: Skeleton with B bodies, or B=1 (broadcast over the batch of q).
        q: (B, T, D) joint coordinates [rad, m], in the model's q order.
        qd, qdd: (B, T, D) their first / second time derivatives (zeros if None).
    Returns:
        Kinematics with the shapes listed on the class.
    """
    if q.dim() != 3 or q.shape[-1] != skel.n_dof:
        raise ValueError(f"q has shape {tuple(q.shape)}, expected (B, T, {skel.n_dof})")
    B, T, D = q.shape
    if skel.batch_size not in (1, B):
        raise ValueError(f"skeleton has B={skel.batch_size} bodies but q has B={B}")
    qd = torch.zeros_like(q) if qd is None else qd
    qdd = torch.zeros_like(q) if qdd is None else qdd
    for nm, x in (("qd", qd), ("qdd", qdd)):
        if x.shape != q.shape:
            raise ValueError(f"{nm} has shape {tuple(x.shape)}, expected {tuple(q.shape)}")
    opts = dict(dtype=q.dtype, device=q.device)
    offset_all = skel.dof_offset.to(**opts)[:, None]          # (B|1, 1, D, 3)
    ptype = skel.dof_type.to(q.device)

    levels, parent_slot, inv, kinds, same = _level_maps(skel, q.device)
    axes = _axis_terms(skel, levels, q.dtype, q.device)
    eye = torch.eye(3, **opts)

    # per level outputs, in level order
    Rs, ps, vs, accs, ws, dws = [], [], [], [], [], []
    for k, lv in enumerate(levels):
        n = lv.numel()
        axis, K, KK = axes[k]                                 # (n, 3), (n, 3, 3) twice
        off = offset_all.index_select(2, lv)                  # (B|1, 1, n, 3)
        qk, qdk, qddk = (t.index_select(-1, lv) for t in (q, qd, qdd))  # (B, T, n)
        if k == 0:
            # children of the ground: parent frame is the identity at rest
            Rp = eye.expand(B, T, n, 3, 3)
            pp = vp = ap = wp = dwp = torch.zeros(B, T, n, 3, **opts)
        else:
            # a level whose parents are the previous level in order reads its outputs as they
            # are (the copies index_select would make hold the same values in the same
            # layout; an expanded view, the root's rotation, is still copied)
            Rp, pp, vp, ap, wp, dwp = (
                x if same[k] and x.is_contiguous() else x.index_select(2, parent_slot[k])
                for x in (Rs[-1], ps[-1], vs[-1], accs[-1], ws[-1], dws[-1]))
        a_w = (Rp @ axis[:, :, None])[..., 0]                 # (B, T, n, 3) world axis
        # lever from the parent origin: offset, plus the slide for prismatic DOFs
        r = (Rp @ off[..., None])[..., 0]
        if kinds[k] == "mixed":
            pm = (ptype[lv] == PRISMATIC).to(q.dtype)         # (n,)
            rm = 1 - pm
            r = r + a_w * (pm * qk)[..., None]
            p = pp + r
            wxr = _cross(wp, r)
            v = vp + wxr + a_w * (pm * qdk)[..., None]
            acc = (ap + _cross(dwp, r) + _cross(wp, wxr)
                   + (2 * _cross(wp, a_w) * qdk[..., None] + a_w * qddk[..., None]) * pm[:, None])
            R = Rp @ _rodrigues(K, KK, rm * qk, eye)
            w = wp + a_w * (rm * qdk)[..., None]
            dw = dwp + (_cross(wp, a_w) * qdk[..., None] + a_w * qddk[..., None]) * rm[:, None]
        elif kinds[k] == "prismatic":
            # the mixed formulas with pm = 1, rm = 0, without their terms times 0: the frame
            # slides along a_w and turns with its parent (the same values)
            r = r + a_w * qk[..., None]
            p = pp + r
            wxr = _cross(wp, r)
            v = vp + wxr + a_w * qdk[..., None]
            acc = (ap + _cross(dwp, r) + _cross(wp, wxr)
                   + (2 * _cross(wp, a_w) * qdk[..., None] + a_w * qddk[..., None]))
            R, w, dw = Rp, wp, dwp
        else:
            # revolute: pm = 0, rm = 1. The paper's body has its 3 prismatic DOFs at the
            # root, so 11 of its 14 levels take this branch. With the branches, the cached
            # Rodrigues terms, index_select for the levels' slices and the parents read in
            # place, the level walk's evaluation takes 0.66 of the time it took (10.6
            # against 16.0 ms, B = 1, one thread, medians of 180 alternating calls), with
            # the same values
            p = pp + r
            wxr = _cross(wp, r)
            v = vp + wxr
            acc = ap + _cross(dwp, r) + _cross(wp, wxr)
            R = Rp @ _rodrigues(K, KK, qk, eye)
            w = wp + a_w * qdk[..., None]
            dw = dwp + (_cross(wp, a_w) * qdk[..., None] + a_w * qddk[..., None])
        Rs.append(R)
        ps.append(p)
        vs.append(v)
        accs.append(acc)
        ws.append(w)
        dws.append(dw)

    # back to DOF order
    frame_rot = torch.cat(Rs, 2).index_select(2, inv)
    frame_pos, frame_vel, frame_acc, frame_omega, frame_alpha = (
        torch.cat(x, 2).index_select(2, inv) for x in (ps, vs, accs, ws, dws))

    def attached(frames: torch.Tensor, local: torch.Tensor):
        # points rigidly attached to DOF frames `frames` (n,) at local coordinates (B|1, n, 3)
        frames = frames.to(q.device)
        R = frame_rot.index_select(2, frames)
        r = (R @ local.to(**opts)[:, None, :, :, None])[..., 0]
        w, dw = frame_omega.index_select(2, frames), frame_alpha.index_select(2, frames)
        wxr = _cross(w, r)
        pos = frame_pos.index_select(2, frames) + r
        vel = frame_vel.index_select(2, frames) + wxr
        acc = frame_acc.index_select(2, frames) + _cross(dw, r) + _cross(w, wxr)
        return pos, vel, acc

    com_pos, com_vel, com_acc = attached(skel.segment_frame, skel.segment_com)
    point_pos, point_vel, point_acc = attached(skel.point_frame, skel.point_local)
    joint_pos = frame_pos.index_select(2, skel.segment_frame.to(q.device))
    return Kinematics(frame_rot, frame_pos, frame_vel, frame_acc, frame_omega, frame_alpha,
                      joint_pos, com_pos, com_vel, com_acc, point_pos, point_vel, point_acc)


def _sum(*terms):
    """Sum of the terms that are not None (None stands for a zero tangent); None if all are."""
    out = None
    for t in terms:
        if t is not None:
            out = t if out is None else out + t
    return out


def _tcross(a, b):
    return None if a is None or b is None else _cross(a, b)


def _tmul(a, b):
    return None if a is None or b is None else a * b


def kinematics_jvp(skel: Skeleton, kin: Kinematics, q: torch.Tensor, qd: torch.Tensor,
                   qdd: torch.Tensor, dq: torch.Tensor | None, dqd: torch.Tensor | None,
                   dqdd: torch.Tensor | None) -> Kinematics:
    """Directional derivatives of `forward_kinematics` along K tangents at once.

    Forward-mode differentiation written out: every line of the recursion of
    `forward_kinematics` differentiated by the product rule, with the K tangent directions
    as a leading dimension of plain tensor operations. It gives what `torch.func.jvp`
    vmapped over the K directions gives (equal to rounding, tests/model/test_kinematics.py)
    at a fraction of the cost: the functorch layers cost about 0.1 ms per operator on
    these small tensors, which made the vmapped jvp overhead-bound.

    Args:
        skel: the Skeleton of `forward_kinematics`.
        kin: forward_kinematics(skel, q, qd, qdd), the primal.
        q, qd, qdd: (B, T, D) joint coordinates and their time derivatives.
        dq, dqd, dqdd: (K, B, T, D) tangent directions of q, qd, qdd; None for a zero one
            (a zero dq leaves every position and rotation unchanged, a zero dq and dqd every
            velocity too, and those parts are skipped).
    Returns:
        Kinematics whose fields are the tangents, each (K, *shape of the primal field), or
        None where the tangent is zero (the positions and rotations when dq is None, the
        velocities too when dqd is None as well).
    """
    given = [t for t in (dq, dqd, dqdd) if t is not None]
    if not given:
        raise ValueError("kinematics_jvp needs at least one of dq, dqd, dqdd")
    K, B, T, D = given[0].shape
    if q.shape != (B, T, D) or any(t.shape != given[0].shape for t in given):
        raise ValueError(f"tangents {[tuple(t.shape) for t in given]} do not match q "
                         f"{tuple(q.shape)} as (K, B, T, D)")
    opts = dict(dtype=q.dtype, device=q.device)
    axis_all = skel.dof_axis.to(**opts)
    offset_all = skel.dof_offset.to(**opts)[:, None]          # (B|1, 1, D, 3)
    ptype = skel.dof_type.to(q.device)
    parent_all = skel.dof_parent.to(q.device)
    levels, parent_slot, inv = _level_maps(skel, q.device)[:3]
    Rs, ps, vs, accs, ws, dws = [], [], [], [], [], []        # tangents, level order
    sel = lambda a, lv: None if a is None else a[..., lv]  # noqa: E731
    for k, lv in enumerate(levels):
        n = lv.numel()
        axis = axis_all[lv]
        off = offset_all[:, :, lv]
        qk, qdk, qddk = q[..., lv], qd[..., lv], qdd[..., lv]
        tq, tqd, tqdd = sel(dq, lv), sel(dqd, lv), sel(dqdd, lv)   # (K, B, T, n)
        prism = (ptype[lv] == PRISMATIC)
        pm = prism.to(q.dtype)
        rm = 1 - pm
        if k == 0:
            Rp = torch.eye(3, **opts).expand(B, T, n, 3, 3)
            wp = dwp = torch.zeros(B, T, n, 3, **opts)
            tRp = tpp = tvp = tap = twp = tdwp = None
        else:
            par = parent_all[lv]
            Rp = kin.frame_rot.index_select(2, par)
            wp, dwp = kin.frame_omega.index_select(2, par), kin.frame_alpha.index_select(2, par)
            idx = parent_slot[k]
            tRp, tpp, tvp, tap, twp, tdwp = (None if x[-1] is None else x[-1].index_select(3, idx)
                                             for x in (Rs, ps, vs, accs, ws, dws))
        # primal pieces of the recursion
        a_w = (Rp @ axis[:, :, None])[..., 0]
        r = (Rp @ off[..., None])[..., 0] + a_w * (pm * qk)[..., None]
        wxr = _cross(wp, r)
        wxa = _cross(wp, a_w)
        # tangents
        ta = None if tRp is None else (tRp @ axis[:, :, None])[..., 0]
        tr = _sum(None if tRp is None else (tRp @ off[..., None])[..., 0],
                  _tmul(ta, (pm * qk)[..., None]),
                  None if tq is None else a_w * (pm * tq)[..., None])
        twxr = _sum(_tcross(twp, r), _tcross(wp, tr))
        twxa = _sum(_tcross(twp, a_w), _tcross(wp, ta))
        ps.append(_sum(tpp, tr))
        vs.append(_sum(tvp, twxr, _tmul(ta, (pm * qdk)[..., None]),
                       None if tqd is None else a_w * (pm * tqd)[..., None]))
        coriolis = _sum(_tmul(2 * twxa if twxa is not None else None, qdk[..., None]),
                        None if tqd is None else 2 * wxa * tqd[..., None],
                        _tmul(ta, qddk[..., None]),
                        None if tqdd is None else a_w * tqdd[..., None])
        accs.append(_sum(tap, _tcross(tdwp, r), _tcross(dwp, tr), _tcross(twp, wxr),
                         _tcross(wp, twxr), _tmul(coriolis, pm[:, None])))
        if tRp is None and tq is None:
            Rs.append(None)
        else:
            Rot = axis_angle_to_matrix(axis, rm * qk)             # (B, T, n, 3, 3)
            # d Rot(axis, q) / dq = Rot [axis]x
            Rs.append(_sum(None if tRp is None else tRp @ Rot,
                           None if tq is None else
                           Rp @ ((Rot @ _skew(axis)) * (rm * tq)[..., None, None])))
        ws.append(_sum(twp, _tmul(ta, (rm * qdk)[..., None]),
                       None if tqd is None else a_w * (rm * tqd)[..., None]))
        euler = _sum(_tmul(twxa, qdk[..., None]),
                     None if tqd is None else wxa * tqd[..., None],
                     _tmul(ta, qddk[..., None]),
                     None if tqdd is None else a_w * tqdd[..., None])
        dws.append(_sum(tdwp, _tmul(euler, rm[:, None])))

    def back(xs, shape):
        # tangents of one field, level order -> (K, B, T, D, ...) in DOF order; None if zero
        if all(t is None for t in xs):
            return None
        full = [torch.zeros(K, B, T, lv.numel(), *shape, **opts) if t is None else
                t.expand(K, B, T, lv.numel(), *shape) for t, lv in zip(xs, levels, strict=True)]
        return torch.cat(full, 3).index_select(3, inv)

    t_rot = back(Rs, (3, 3))
    t_pos, t_vel, t_acc, t_omega, t_alpha = (back(x, (3,)) for x in (ps, vs, accs, ws, dws))
    pick = lambda a, idx: None if a is None else a.index_select(3, idx)  # noqa: E731

    def attached(frames: torch.Tensor, local: torch.Tensor):
        frames = frames.to(q.device)
        loc = local.to(**opts)[:, None, :, :, None]
        R = kin.frame_rot.index_select(2, frames)
        r = (R @ loc)[..., 0]
        w, dw = kin.frame_omega.index_select(2, frames), kin.frame_alpha.index_select(2, frames)
        wxr = _cross(w, r)
        tR = pick(t_rot, frames)
        tr = None if tR is None else (tR @ loc)[..., 0]
        tw, tdw = pick(t_omega, frames), pick(t_alpha, frames)
        twxr = _sum(_tcross(tw, r), _tcross(w, tr))
        pos = _sum(pick(t_pos, frames), tr)
        vel = _sum(pick(t_vel, frames), twxr)
        acc = _sum(pick(t_acc, frames), _tcross(tdw, r), _tcross(dw, tr), _tcross(tw, wxr),
                   _tcross(w, twxr))
        return pos, vel, acc

    com_pos, com_vel, com_acc = attached(skel.segment_frame, skel.segment_com)
    point_pos, point_vel, point_acc = attached(skel.point_frame, skel.point_local)
    joint_pos = pick(t_pos, skel.segment_frame.to(q.device))
    return Kinematics(t_rot, t_pos, t_vel, t_acc, t_omega, t_alpha, joint_pos, com_pos, com_vel,
                      com_acc, point_pos, point_vel, point_acc)


class Partials(NamedTuple):
    """Derivatives of kinematic quantities by each coordinate, D coordinates leading.

    Each field is (D, *shape of the Kinematics field) or None where it is zero:
    frame_pos (D, B, T, D, 3), point_pos / point_vel (D, B, T, P, 3), com_pos / com_acc
    (D, B, T, S, 3); entry [j] is the derivative by coordinate j (by q_j, qd_j or qdd_j).
    """

    frame_pos: torch.Tensor | None
    point_pos: torch.Tensor | None
    point_vel: torch.Tensor | None
    com_pos: torch.Tensor | None
    com_acc: torch.Tensor | None


# (id of a skeleton's dof_parent tensor, device) -> (that tensor, (D, D) ancestor mask)
_ANCESTORS: dict = {}


def _ancestors(skel: Skeleton, device) -> torch.Tensor:
    """(D, D) bool, [f, k]: DOF k lies on the chain from the ground to DOF frame f, f included."""
    key = (id(skel.dof_parent), str(device))
    hit = _ANCESTORS.get(key)
    if hit is not None and hit[0] is skel.dof_parent:
        return hit[1]
    parent = skel.dof_parent.tolist()
    D = len(parent)
    A = torch.zeros(D, D, dtype=torch.bool)
    for f in range(D):
        k = f
        while k >= 0:
            A[f, k] = True
            k = parent[k]
    A = A.to(device)
    if len(_ANCESTORS) > 64:
        _ANCESTORS.clear()
    _ANCESTORS[key] = (skel.dof_parent, A)
    return A


def kinematics_partials(skel: Skeleton, kin: Kinematics, frames=None
                        ) -> tuple[Partials, Partials, Partials]:
    """The kinematics' derivatives by every coordinate q_j, qd_j and qdd_j in closed form.

    What `kinematics_jvp` gives along the D unit tangents of q, of qd and of qdd, without
    the recursion: a point x carried by a frame below DOF j moves, per unit of q_j, by the
    DOF's geometric Jacobian column

        revolute:  J = a x (x - p),   prismatic:  J = a,

    with a the DOF's world axis and p its frame origin. Since x depends on t only through
    q, d(xdot)/dq_j = dJ/dt, d(xddot)/dq_j = d2J/dt2, d(xddot)/dqd_j = 2 dJ/dt and
    d(xdot)/dqd_j = d(xddot)/dqdd_j = J, where, with w and dw the angular velocity and
    acceleration of the DOF's parent frame (in which a is fixed), r = x - p,

        a' = w x a,  a'' = dw x a + w x a',
        J' = a' x r + a x r',   J'' = a'' x r + 2 a' x r' + a x r''   (revolute),
        J' = a',  J'' = a''                                            (prismatic).

    Each J is formed at the (DOF, point) pairs where the DOF lies on the chain above the
    point's frame only (on the paper's body 30 % of the frames' pairs, 40 % of the foot
    points', 36 % of the COMs'), and is zero at the others.

    Args:
        skel: the Skeleton of `kin`.
        kin: forward_kinematics(skel, q, qd, qdd), (B, T) instants.
        frames: None, or the DOF frames (a list or a long tensor of F indices) whose origins'
            derivatives frame_pos holds, in that order, (D, B, T, F, 3): those a caller
            reads (the trunk line's ends, say). None: every frame, (D, B, T, D, 3).
    Returns:
        Partials by q, by qd and by qdd (Partials: which fields are None).
    """
    dev = kin.frame_pos.device
    opts = dict(dtype=kin.frame_pos.dtype, device=dev)
    A = _ancestors(skel, dev)
    parent = skel.dof_parent.to(dev)
    prism = (skel.dof_type.to(dev) == PRISMATIC).to(opts["dtype"])
    pm, rm = prism[:, None, None, None, None], 1 - prism[:, None, None, None, None]
    axis = skel.dof_axis.to(**opts)                                     # (D, 3)
    lead = lambda t: t.movedim(2, 0)[:, :, :, None]  # noqa: E731      (B, T, D, 3) -> (D, B, T, 1, 3)
    a = (kin.frame_rot @ axis[:, :, None])[..., 0]                      # (B, T, D, 3)
    pad = lambda t: torch.cat([torch.zeros_like(t[:, :, :1]), t], 2)  # noqa: E731
    # the parent frame's rates (the ground's are zero: index 0 of the padded tensors)
    w = pad(kin.frame_omega).index_select(2, parent + 1)
    dw = pad(kin.frame_alpha).index_select(2, parent + 1)
    a1 = torch.linalg.cross(w, a, dim=-1)
    a2 = torch.linalg.cross(dw, a, dim=-1) + torch.linalg.cross(w, a1, dim=-1)
    a, a1, a2 = lead(a), lead(a1), lead(a2)
    p, v, acc = lead(kin.frame_pos), lead(kin.frame_vel), lead(kin.frame_acc)
    cross = lambda x, y: torch.linalg.cross(x.expand_as(y), y, dim=-1)  # noqa: E731

    D = axis.shape[0]

    def carried(owner, x, xd=None, xdd=None, order=0):
        # J (and J', J'') at points x (B, T, X, 3) carried by DOF frames owner (X,), as
        # (D, B, T, X, 3): at the pairs (DOF d, point i) with d above i's frame, zero elsewhere
        di, xi = A.index_select(0, owner.to(dev)).t().nonzero(as_tuple=True)   # (P,) each
        pick = lambda t: t.index_select(0, di)[:, :, :, 0]  # noqa: E731  (D, B, T, 1, 3) -> (P, B, T, 3)
        at = lambda t: t.index_select(2, xi).movedim(2, 0)  # noqa: E731  (B, T, X, 3) -> (P, B, T, 3)
        rp, pp = rm[di, ..., 0], pm[di, ..., 0]                              # (P, 1, 1, 1)
        ap = pick(a)
        r = at(x) - pick(p)
        out = [rp * cross(ap, r) + pp * ap]
        if order >= 1:
            a1p = pick(a1)
            rd = at(xd) - pick(v)
            out.append(rp * (cross(a1p, r) + cross(ap, rd)) + pp * a1p)
        if order >= 2:
            a2p = pick(a2)
            rdd = at(xdd) - pick(acc)
            out.append(rp * (cross(a2p, r) + 2 * cross(a1p, rd) + cross(ap, rdd)) + pp * a2p)
        B, T, X = x.shape[:3]
        dense = []
        for o in out:
            full = o.new_zeros(D, B, T, X, 3)
            full[di, :, :, xi] = o
            dense.append(full)
        return dense

    frames = torch.arange(kin.frame_pos.shape[2], device=dev) if frames is None else \
        torch.as_tensor(frames, dtype=torch.long, device=dev)
    (J_f,) = carried(frames, kin.frame_pos.index_select(2, frames))
    J_p, Jd_p = carried(skel.point_frame, kin.point_pos, kin.point_vel, order=1)
    J_c, Jd_c, Jdd_c = carried(skel.segment_frame, kin.com_pos, kin.com_vel, kin.com_acc, order=2)
    by_q = Partials(J_f, J_p, Jd_p, J_c, Jdd_c)
    by_qd = Partials(None, None, J_p, None, 2 * Jd_c)
    by_qdd = Partials(None, None, None, None, J_c)
    return by_q, by_qd, by_qdd


def whole_body_com(skel: Skeleton, kin: Kinematics) -> tuple[torch.Tensor, torch.Tensor]:
    """Whole-body COM position and acceleration, each (B, T, 3) [m, m/s^2]."""
    m = skel.segment_mass.to(kin.com_pos)[:, None, :, None]  # (B|1, 1, S, 1)
    M = m.sum(2)
    return (m * kin.com_pos).sum(2) / M, (m * kin.com_acc).sum(2) / M
