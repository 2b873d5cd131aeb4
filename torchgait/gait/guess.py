"""A walking-like initial guess that needs no user input.

The guess is built in task space and turned into joint angles by inverse
kinematics, then into spline control points by least squares:
  1. footholds from the LT1 start/end targets and the stepping plan (equal steps);
  2. each foot flat on its foothold while in contact, a min-jerk arc with a
     5 cm lift while it swings (single support of the other foot);
  3. the pelvis upright (on an incline pitched so that the trunk stands along -g),
     its x moving over the stance foot during single support
     and between feet in double support, its y over the stance foot, its height
     set so that the legs reach both footholds in double support;
  4. analytic leg IK (hip abduction in the frontal plane, hip/knee in the leg
     plane, ankle keeping the foot flat), arms swinging opposite to the legs;
  5. a least-squares fit of the spline control points to these histories, on
     dense samples, with the guessed stage durations.
  3b. (balance, the default) the pelvis moved until the whole-body COM follows a
     cart-table plan whose ZMP follows a path inside every BOS (on an incline aimed
     downhill of the feet, where an upright body's ZMP falls).
The guess is kinematically close to feasible (feet flat and still in contact) and its
ZMP stays near the BOS; the solver does the rest.
This expects the kim2008 topology (DOF names of configs/models/kim2008.yaml).
"""

from __future__ import annotations

import math

import torch

from .. import spline
from ..model.kinematics import forward_kinematics, whole_body_com
from .problem import GaitProblem


def _minjerk(s: torch.Tensor) -> torch.Tensor:
    s = s.clamp(0, 1)
    return s ** 3 * (10 - 15 * s + 6 * s ** 2)


def _hermite(t: torch.Tensor, tk: torch.Tensor, vk: torch.Tensor) -> torch.Tensor:
    """C1 cubic Hermite through waypoints, Catmull-Rom slopes inside, zero slope at both ends.

    t (B, M), tk / vk (B, K) -> (B, M). Repeated waypoint times are allowed (zero-length pieces).
    """
    dt = (tk[:, 2:] - tk[:, :-2]).clamp(min=1e-9)
    m = torch.cat([torch.zeros_like(vk[:, :1]), (vk[:, 2:] - vk[:, :-2]) / dt,
                   torch.zeros_like(vk[:, :1])], -1)
    idx = torch.searchsorted(tk.contiguous(), t.contiguous(), right=True).clamp(1, tk.shape[1] - 1)
    t0, t1 = tk.gather(1, idx - 1), tk.gather(1, idx)
    v0, v1 = vk.gather(1, idx - 1), vk.gather(1, idx)
    m0, m1 = m.gather(1, idx - 1), m.gather(1, idx)
    h = (t1 - t0).clamp(min=1e-9)
    s = ((t - t0) / h).clamp(0, 1)
    h00, h10 = 2 * s ** 3 - 3 * s ** 2 + 1, s ** 3 - 2 * s ** 2 + s
    h01, h11 = -2 * s ** 3 + 3 * s ** 2, s ** 3 - s ** 2
    return h00 * v0 + h10 * h * m0 + h01 * v1 + h11 * h * m1


def initial_guess(problem: GaitProblem, ds_duration: float = 0.4, ss_duration: float = 1.0,
                  lift: float = 0.05, heel_pitch: float = 0.35, fit_samples: int = 16,
                  arm_swing: float = 0.6, balance: bool = True,
                  balance_passes: int = 3, pelvis_smoothing: float = 0.08,
                  lean: bool = True) -> torch.Tensor:
    """Design vector x (B, n_var) of a walking-like motion for every variant.

    Args:
        problem: the batch problem.
        ds_duration, ss_duration: guessed double / single support durations [s]
            (raised to d_min where needed).
        lift: swing foot lift [m]. heel_pitch: rear foot pitch at toe-off [rad].
        fit_samples: dense samples per segment for the fit.
        arm_swing: shoulder flexion per radian of opposite hip extension.
        balance: plan the COM with the cart-table model so that the guess's ZMP stays near
            a reference path inside the BOS (step 3b); False keeps the kinematic pelvis path.
        balance_passes: pelvis corrections that make the multi-body COM follow the plan.
        pelvis_smoothing: width [s] of the Gaussian kernel that smooths the pelvis height.
        lean: on an incline, pitch the pelvis (and the trunk above it) so that the trunk is
            upright in the world, along -g, as people stand on a slope; the legs and feet
            stay on the slope (the ankles take the difference), and aim the ZMP downhill of
            the feet's middle (inside the BOS) by the COM offset that an upright body has
            there, so that the COM stays between the feet.
    """
    kw = dict(ds_duration=ds_duration, ss_duration=ss_duration, lift=lift,
              heel_pitch=heel_pitch, fit_samples=fit_samples, arm_swing=arm_swing,
              balance=balance, balance_passes=balance_passes,
              pelvis_smoothing=pelvis_smoothing, lean=lean)
    if problem.skel.dtype != torch.float64:
        # built in float64 and rounded once: the least-squares fits below are ill-conditioned
        # enough that in float32 the level walk's guess came out up to 3.1 (scaled units)
        # from the float64 one, 100 times further from feasibility (worst violation 9.2e5
        # against 9.2e3 tolerances), and the solve never recovered
        wide = initial_guess(problem.to(dtype=torch.float64), **kw)
        return wide.to(problem.skel.dtype)
    if problem.B > 1:
        # one variant at a time: batched matrix products round differently with the batch
        # size and the least-squares fits below amplify that (2.5e-7 in x for the level walk
        # in a batch of three), so a variant's guess, and the path of its solve, would
        # depend on which variants share its batch
        return torch.cat([initial_guess(problem.select([b]), **kw) for b in range(problem.B)])
    P, sk = problem, problem.skel
    B, G, D = P.B, P.G, P.D
    opts = dict(dtype=sk.dtype, device=sk.device)
    stages = P.plan.stages
    dur = torch.tensor([ds_duration if s.endswith("DS") else ss_duration for s in stages], **opts)
    # the first and last double support start / end at rest: give them time to accelerate
    if stages[0].endswith("DS"):
        dur[0] = 2 * ds_duration
    if stages[-1].endswith("DS") and len(stages) > 1:
        dur[-1] = 2 * ds_duration
    d_stage = torch.maximum(dur[None].expand(B, G), P.d_min[:, None] * 1.05)
    k = P.settings.segments_per_stage
    d_outer = (d_stage[:, :1] / k).expand(B, 4).clone().clamp(min=0) + 0.0
    d_outer = torch.maximum(d_outer, P.d_min[:, None] / k * 1.05)
    knots = P.knots(d_stage, d_outer)
    T_stage = torch.cat([torch.zeros(B, 1, **opts), d_stage.cumsum(-1)], -1)  # (B, G+1)

    # body dimensions (per variant)
    di = sk.dof_index
    off = sk.dof_offset                                   # (B, D, 3)
    hip_off = {s: off[:, di(f"hip_abduction_{s}")] for s in "lr"}
    thigh = -off[:, di("knee_extension_r"), 2]
    shank = -off[:, di("ankle_plantarflexion_r"), 2]
    toe_off = off[:, di("toe_extension_l")]               # ankle -> toe joint (L12, 0, -L11)
    lt1_local = sk.point_local[:, sk.point_names.index("LT1")]  # toe joint -> LT1
    ankle_h = -toe_off[:, 2]
    # footholds as the x of the toe joint (ball); the rear foot swings to the front + step
    swings = P.plan.swing_counts()
    dx = (P.x_final[:, 0] - P.x_init[:, 0])
    step = dx / (2 * swings["L"]) if swings["L"] > 0 else torch.full_like(dx, 0.4)
    front = "L" if stages[0] in ("LDS", "RSS") else "R"
    ball_x0 = {"L": P.x_init[:, 0] - lt1_local[:, 0]}
    ball_x0["R"] = ball_x0["L"] + (-step if front == "L" else step)
    ankle_y = {"L": P.x_init[:, 1] - lt1_local[:, 1] - toe_off[:, 1]}
    ankle_y["R"] = ankle_y["L"] + hip_off["r"][:, 1] - hip_off["l"][:, 1]
    hold = {f: [ball_x0[f]] for f in "LR"}
    swing_of = lambda s, f: (s == "LSS" and f == "R") or (s == "RSS" and f == "L")  # noqa: E731
    for s in stages:
        for f in "LR":
            other = "R" if f == "L" else "L"
            hold[f].append(hold[other][-1] + step if swing_of(s, f) else hold[f][-1])
    # dense fit samples
    tt, seg = spline.segment_sample_times(knots, fit_samples, include_end=True)
    stage_of = (seg // k).clamp(max=G - 1)
    M = tt.shape[1]
    # per foot: ball (toe joint) path and foot pitch; the rear foot in double support
    # rolls over its ball (heel lifts, toes stay flat) before it swings
    ankle, pitch = {}, {}
    for f in "LR":
        bx = torch.zeros(B, M, **opts)
        bz = torch.zeros(B, M, **opts)
        ph = torch.zeros(B, M, **opts)
        for g, s in enumerate(stages):
            sel = stage_of == g
            u = ((tt[:, sel] - T_stage[:, g:g + 1]) / d_stage[:, g:g + 1]).clamp(0, 1)
            a, b = hold[f][g], hold[f][g + 1]
            bx[:, sel] = a[:, None] + (b - a)[:, None] * _minjerk(u)
            rear = (s == "LDS" and f == "R") or (s == "RDS" and f == "L")
            if swing_of(s, f):
                bz[:, sel] = lift * torch.sin(math.pi * u) ** 2
                ph[:, sel] = heel_pitch * (1 - _minjerk(u))
            elif rear:
                # the rear foot of a double support stands on its ball and toes (Table 1):
                # its heel rises, from the start if the walk starts here
                ph[:, sel] = heel_pitch * (_minjerk(u) if g > 0 else torch.ones_like(u))
        c, sn = torch.cos(ph), torch.sin(ph)
        lx, lz = -toe_off[:, 0:1], -toe_off[:, 2:3]   # ankle relative to the ball, foot flat
        ankle[f] = torch.stack([bx + lx * c + lz * sn, ankle_y[f][:, None].expand(B, M),
                                bz - lx * sn + lz * c], -1)
        pitch[f] = ph

    # the pelvis pitch that makes the trunk upright along -g (Eq. 42: g = -G (sin a, 0, cos a))
    tilt = torch.atan2(-P.gravity[:, 0], -P.gravity[:, 2]) if lean else torch.zeros(B, **opts)
    ca, sa = torch.cos(tilt)[:, None], torch.sin(tilt)[:, None]          # (B, 1)
    hip_w = {s_: torch.stack([ca[:, 0] * h[:, 0] + sa[:, 0] * h[:, 2], h[:, 1],
                              -sa[:, 0] * h[:, 0] + ca[:, 0] * h[:, 2]], -1)
             for s_, h in hip_off.items()}                          # R_y(a) hip offset (B, 3)
    support = {}
    for f in "LR":
        m = torch.ones(M, dtype=torch.bool, device=sk.device)
        for g, st in enumerate(stages):
            if swing_of(st, f):
                m &= stage_of != g
        support[f] = m

    # pelvis waypoints: above the middle of the two footholds at every stage boundary (both
    # feet are down there), and at mid single support swayed over the stance foot
    ymid = 0.5 * (ankle_y["L"] + ankle_y["R"])
    mid = lambda g: 0.5 * (hold["L"][g] + hold["R"][g]) - toe_off[:, 0]  # noqa: E731
    wp_t, wp_x, wp_y = [T_stage[:, 0]], [mid(0)], [ymid]
    for g, s in enumerate(stages):
        if s.endswith("SS"):
            wp_t.append(0.5 * (T_stage[:, g] + T_stage[:, g + 1]))
            wp_x.append(0.5 * (mid(g) + mid(g + 1)))
            wp_y.append(ymid + 0.8 * (ankle_y[s[0]] - ymid))
        wp_t.append(T_stage[:, g + 1])
        wp_x.append(mid(g + 1))
        wp_y.append(ymid)
    wp_t, wp_x, wp_y = (torch.stack(v, -1) for v in (wp_t, wp_x, wp_y))
    px, py = _hermite(tt, wp_t, wp_x), _hermite(tt, wp_t, wp_y)
    leg = thigh + shank

    def pose(px: torch.Tensor, py: torch.Tensor, smooth_pelvis: bool) -> torch.Tensor:
        """Joint angles (B, M, D) with the pelvis at (px, py) (B, M) and the feet on their paths."""
        # height: as high as both supporting legs reach with the knee slightly bent (so the
        # pelvis bobs: lower in double support), never above a comfortable stance height
        pz = (ankle_h + 0.985 * leg - hip_w["l"][:, 2])[:, None].expand(B, M).clone()
        for f, s_ in (("L", "l"), ("R", "r")):
            dxy2 = (ankle[f][..., 0] - px - hip_w[s_][:, 0:1]) ** 2 \
                + (ankle[f][..., 1] - py - hip_w[s_][:, 1:2]) ** 2
            z_f = ankle[f][..., 2] + torch.sqrt(((0.975 * leg[:, None]) ** 2 - dxy2).clamp(min=1e-4)) \
                - hip_w[s_][:, 2:3]
            pz = torch.where(support[f][None], torch.minimum(pz, z_f), pz)
        if smooth_pelvis:
            # the reach-limited height has kinks (large vertical accelerations, which move
            # the ZMP): smooth it with a Gaussian kernel in time, staying below the reach
            W = torch.exp(-0.5 * ((tt[:, :, None] - tt[:, None, :]) / pelvis_smoothing) ** 2)
            W = W / W.sum(-1, keepdim=True)
            reach = pz
            for _ in range(4):
                pz = (W @ torch.minimum(pz, reach)[..., None])[..., 0]

        q = torch.zeros(B, M, D, **opts)
        q[..., di("pelvis_tx")], q[..., di("pelvis_ty")], q[..., di("pelvis_tz")] = px, py, pz
        sgn = lambda name: float(sk.dof_axis[di(name)].sum())  # noqa: E731  (axes are +-unit)
        q[..., di("pelvis_tilt")] = (tilt / sgn("pelvis_tilt"))[:, None]
        pelvis = torch.stack([px, py, pz], -1)
        for f, s in (("L", "l"), ("R", "r")):
            d = ankle[f] - (pelvis + hip_w[s][:, None])
            # the leg's IK in the pitched pelvis frame: R_y(-a) d
            d = torch.stack([ca * d[..., 0] - sa * d[..., 2], d[..., 1],
                             sa * d[..., 0] + ca * d[..., 2]], -1)
            ell = torch.sqrt(d[..., 1] ** 2 + d[..., 2] ** 2)
            alpha = torch.atan2(d[..., 1], -d[..., 2])           # rotation about +x
            r = torch.sqrt(d[..., 0] ** 2 + ell ** 2).clamp(max=0.995 * (thigh + shank)[:, None])
            a, b = thigh[:, None], shank[:, None]
            cos_k = ((a ** 2 + b ** 2 - r ** 2) / (2 * a * b)).clamp(-1, 1)
            flex = math.pi - torch.acos(cos_k)                   # knee flexion >= 0
            theta_t = torch.atan2(-d[..., 0], ell)
            gamma = torch.acos(((a ** 2 + r ** 2 - b ** 2) / (2 * a * r)).clamp(-1, 1))
            th1 = theta_t - gamma                                # thigh pitch about +y
            th2 = th1 + flex                                     # shank pitch about +y
            q[..., di(f"hip_abduction_{s}")] = alpha / sgn(f"hip_abduction_{s}")
            q[..., di(f"hip_extension_{s}")] = th1
            q[..., di(f"knee_extension_{s}")] = -flex
            q[..., di(f"ankle_plantarflexion_{s}")] = pitch[f] - tilt[:, None] - th2
            q[..., di(f"toe_extension_{s}")] = pitch[f]
            q[..., di(f"ankle_inversion_{s}")] = -alpha / sgn(f"ankle_inversion_{s}")
        # arms swing opposite to the legs; elbows slightly bent
        q[..., di("shoulder_flexion_r")] = -arm_swing * q[..., di("hip_extension_l")]
        q[..., di("shoulder_flexion_l")] = -arm_swing * q[..., di("hip_extension_r")]
        q[..., di("elbow_flexion_r")] = 0.25
        q[..., di("elbow_flexion_l")] = 0.25
        q[..., di("shoulder_abduction_r")] = 0.05
        q[..., di("shoulder_abduction_l")] = 0.05
        return q

    q = pose(px, py, balance)
    if balance:
        # cart-table (linear inverted pendulum) plan of the whole-body COM whose ZMP follows
        # a reference inside every stage's BOS; the pelvis is then moved until the
        # multi-body COM of the posture follows that plan
        kin = forward_kinematics(sk, q)
        com = whole_body_com(sk, kin)[0]                                    # (B, M, 3)
        # on an incline the ZMP sits downhill of the COM by z g_xy / G: aim the ZMP that
        # far downhill (inside the BOS), so that the COM stays over the middle of the feet
        shift = com[..., 2].mean(1, keepdim=True) * P.gravity[:, :2] / -P.gravity[:, 2:3]
        p_ref = _zmp_reference(P, kin.point_pos, tt, stage_of, T_stage,
                               shift if lean else None)                      # (B, M, 2)
        zc = fit_control_points(knots, tt, seg, com[..., 2:])
        _, _, zdd = spline.evaluate(zc, knots, tt, seg)
        target = _cart_table_com(knots, tt, seg, p_ref, com[..., 2], zdd[..., 0], P.gravity)
        for _ in range(balance_passes):
            px = px + (target[..., 0] - com[..., 0])
            py = py + (target[..., 1] - com[..., 1])
            q = pose(px, py, balance)
            com = whole_body_com(sk, forward_kinematics(sk, q))[0]

    ctrl = fit_control_points(knots, tt, seg, q, static_ends=True)
    return P.pack(ctrl, d_stage, d_outer)


def _interp(t: torch.Tensor, tk: torch.Tensor, vk: torch.Tensor) -> torch.Tensor:
    """Piecewise-linear interpolation. t (B, M), tk (B, K) nondecreasing, vk (B, K, C) -> (B, M, C)."""
    idx = torch.searchsorted(tk.contiguous(), t.contiguous(), right=True).clamp(1, tk.shape[1] - 1)
    t0, t1 = tk.gather(1, idx - 1), tk.gather(1, idx)
    s = ((t - t0) / (t1 - t0).clamp(min=1e-9)).clamp(0, 1)[..., None]
    C = vk.shape[-1]
    v0 = vk.gather(1, (idx - 1)[..., None].expand(-1, -1, C))
    v1 = vk.gather(1, idx[..., None].expand(-1, -1, C))
    return v0 + s * (v1 - v0)


def _zmp_reference(P: GaitProblem, points: torch.Tensor, tt: torch.Tensor, stage_of: torch.Tensor,
                   T_stage: torch.Tensor, shift: torch.Tensor | None = None,
                   margin: float = 0.03) -> torch.Tensor:
    """A ZMP path (B, M, 2) inside every stage's BOS, at the dense times tt (B, M).

    points: (B, M, P, 3) foot points of the guess. In single support the reference sits at
    the centroid of the stance foot's contact points; in double support it moves linearly
    from the last stance foot to the next; a walk that starts (ends) in double support
    starts (ends) at rest midway between the two feet.
    shift (B, 2) [m] moves every waypoint (on an incline: downhill, by the offset that puts
    the COM over the middle of its support, -z g_xy / G); a shifted waypoint is clamped
    along x into its support's extent, `margin` inside its rearmost and frontmost points.
    """
    contact = P.plan.contact.to(points.device)                  # (G, P)
    foot = torch.tensor([n[0] == "L" for n in P.skel.point_names], device=points.device)
    stages = P.plan.stages
    G = len(stages)

    def mid_sample(g: int) -> int:
        return int((stage_of == g).nonzero()[(stage_of == g).sum() // 2])

    def centroid(g: int, side: str) -> torch.Tensor:            # (B, 2) at the stage's middle
        sel = contact[g] & (foot if side == "L" else ~foot)
        return points[:, mid_sample(g), sel, :2].mean(1)

    def shifted(c: torch.Tensor, g: int) -> torch.Tensor:
        if shift is None:
            return c
        xs = points[:, mid_sample(g), contact[g], 0]               # (B, P_g)
        lo, hi = xs.min(1).values + margin, xs.max(1).values - margin
        c = c + shift
        return torch.stack([torch.minimum(torch.maximum(c[:, 0], lo), hi), c[:, 1]], -1)

    wt, wv = [], []
    for g, s in enumerate(stages):
        if s.endswith("SS"):
            c = shifted(centroid(g, s[0]), g)
            wt += [T_stage[:, g], T_stage[:, g + 1]]
            wv += [c, c]
        elif g == 0 or g == G - 1:
            c = shifted(0.5 * (centroid(g, "L") + centroid(g, "R")), g)
            wt.append(T_stage[:, 0] if g == 0 else T_stage[:, G])
            wv.append(c)
    return _interp(tt, torch.stack(wt, 1), torch.stack(wv, 1))


def _cart_table_com(knots: torch.Tensor, t: torch.Tensor, segment: torch.Tensor,
                    p_ref: torch.Tensor, height: torch.Tensor, height_acc: torch.Tensor,
                    gravity: torch.Tensor, smooth: float = 1e-6) -> torch.Tensor:
    """Horizontal COM path (B, M, 2) at rest at both ends whose point-mass ZMP follows p_ref.

    With the COM at height z(t) above the ground, vertical acceleration z'', and gravity
    g = (g_x, g_y, -G) in the ground frame, the ZMP of a point mass is
        p = c - z (c'' - g_xy) / (G + z''),
    which is linear in the horizontal path c once z is fixed. c is a cubic B-spline on the
    problem's knots with c' = c'' = 0 at both ends; its control points solve
        min sum_t |(G + z'') c - z c'' - (G + z'') p_ref + z g_xy|^2
    on the samples t (B, M). knots (B, K), segment (M,), height / height_acc (B, M) [m, m/s^2],
    gravity (B, 3).
    """
    B, M, _ = p_ref.shape
    n_ctrl = knots.shape[1] - 2
    n_seg = n_ctrl - 3
    eye = torch.eye(n_ctrl, dtype=p_ref.dtype, device=p_ref.device)
    basis = eye[None].expand(B, -1, -1).contiguous()
    A0, _, A2 = spline.evaluate(basis, knots, t, segment)       # (B, M, n_ctrl)
    a = (-gravity[:, 2:3] + height_acc)[..., None]               # (B, M, 1)
    z = height[..., None]
    rows = [a * A0 - z * A2]
    rhs = [a * p_ref - z * gravity[:, None, :2]]
    te = torch.stack([knots[:, 2], knots[:, n_seg + 2]], -1)
    _, E1, E2 = spline.evaluate(basis, knots, te, torch.tensor([0, n_seg - 1], device=t.device))
    w = 1e3 * M ** 0.5
    rows += [w * E1, w * E2]
    rhs += [torch.zeros(B, 2, 2, dtype=p_ref.dtype, device=p_ref.device)] * 2
    A, y = torch.cat(rows, 1), torch.cat(rhs, 1)
    Dm = eye[2:] - 2 * eye[1:-1] + eye[:-2]
    lhs = A.transpose(1, 2) @ A + smooth * M * (Dm.T @ Dm)[None]
    c = torch.linalg.solve(lhs, A.transpose(1, 2) @ y)          # (B, n_ctrl, 2)
    return A0 @ c


def fit_control_points(knots: torch.Tensor, t: torch.Tensor, segment: torch.Tensor,
                       q: torch.Tensor, smooth: float = 1e-6,
                       static_ends: bool = False) -> torch.Tensor:
    """Least-squares spline fit. knots (B, K), t (B, M), segment (M,), q (B, M, D) -> ctrl (B, D, n_ctrl).

    With `static_ends`, qd = qdd = 0 at both ends of the interval are imposed as heavily
    weighted rows (Eq. 32), so the guess already starts and ends at rest.
    """
    B, M, D = q.shape
    n_ctrl = knots.shape[1] - 2
    n_seg = n_ctrl - 3
    eye = torch.eye(n_ctrl, dtype=q.dtype, device=q.device)
    basis = eye[None].expand(B, -1, -1).contiguous()
    A = spline.evaluate(basis, knots, t, segment)[0]  # (B, M, n_ctrl)
    rows, rhs = [A], [q]
    if static_ends:
        te = torch.stack([knots[:, 2], knots[:, n_seg + 2]], -1)
        _, A1, A2 = spline.evaluate(basis, knots, te, torch.tensor([0, n_seg - 1], device=q.device))
        w = 1e3 * M ** 0.5
        rows += [w * A1, w * A2]
        rhs += [torch.zeros(B, 2, D, dtype=q.dtype, device=q.device)] * 2
    A = torch.cat(rows, 1)
    y = torch.cat(rhs, 1)
    # second-difference smoothing keeps the outer control points determined
    Dm = eye[2:] - 2 * eye[1:-1] + eye[:-2]
    lhs = A.transpose(1, 2) @ A + smooth * M * (Dm.T @ Dm)[None]
    return torch.linalg.solve(lhs, A.transpose(1, 2) @ y).transpose(1, 2)
