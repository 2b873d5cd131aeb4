"""The gait optimization problem for a batch of B variants (Kim et al. 2008, Sec. 3).

Design variables per variant (Eq. 24), packed in one vector x (B, n):
    ctrl      (D, n_ctrl)  spline control points of the 31 coordinates,
    z_stage   (G,)         stage durations d = d_min + softplus(z)  (>= d_min by construction),
    z_outer   (4,)         the four knot gaps outside the simulated interval, >= d_min / k.
Every stage is split into k = `segments_per_stage` equal spline segments (the paper
uses k = 1 and allows "one or more"), each sampled at `samples_per_segment` uniform
instants (Eq. 40); the final instant is sampled too, for the end conditions.

`GaitProblem.evaluate(x)` returns every constraint family's residuals (B, ...) in its own
unit and the cost terms (B,); the solver turns them into a penalised objective.
"""

from __future__ import annotations

from dataclasses import dataclass, field, fields
from typing import NamedTuple

import torch
import torch.nn.functional as F

from .. import spline
from ..dynamics import igf_wrench, igf_wrench_jvp, trunk_tilt
from ..model.kinematics import Kinematics, forward_kinematics, kinematics_jvp, kinematics_partials
from ..model.skeleton import Skeleton
from . import constraints as C
from .stepping import SteppingPlan

COST_TERMS = ("utp", "joint_acceleration", "total_time")
# The upper end of the trunk line whose tilt from gravity Eq. 27 measures, as the segments
# whose frame origins (joint centres) are averaged. "spine3" is the paper's x_sp3, the centre
# of the third spinal joint (q7), at the base of the thorax. In this model's spine (spine1 and
# spine2 flex, spine3 only turns) the pelvis-sp3 line can stay vertical while the lumbar spine
# bends into an S and the thorax (20 kg) leans, so Eq. 27 does not see the thorax's lean.
# "shoulders", the midpoint of the two shoulder joint centres (the top of the thorax), makes
# the line run through the whole trunk, so that any lean of the thorax costs.
UTP_TOPS = {"spine3": ("thorax",), "shoulders": ("upperarm_r", "upperarm_l")}


@dataclass(frozen=True)
class ProblemSettings:
    """How the problem is discretised and what it minimises.

    segments_per_stage: spline segments per gait stage (k).
    samples_per_segment: samples inside each segment (Eq. 40).
    cost_weights: {term: weight}, terms from COST_TERMS; the paper uses UTP alone.
    tolerances: {family: tol} overrides of constraints.FAMILIES tolerances.
    families: the constraint families imposed (default: all).
    static_ends: "exact" shares the first three and the last three control points of every
        coordinate, which makes qd = qdd = 0 at both ends hold by construction (for a cubic
        B-spline at the start of its first regular segment, qd = qdd = 0 iff the first three
        control points are equal); "constraint" keeps them free and imposes Eq. 32 by penalty.
    dof_scale: "lever" optimises control points multiplied by a typical lever arm of each
        coordinate (about how far 1 rad of it moves the body's points, in m), so that a unit
        step means a similar displacement for every coordinate; "none" uses raw units.
    utp_top: the upper end of Eq. 27's trunk line, a key of UTP_TOPS: "spine3" (the paper's
        x_sp3, default) or "shoulders" (the midpoint of the shoulder joint centres).
    yaw_rows: the yaw bound's residual rows (constraints.yaw_moment): "split" (default),
        Y_D - Y_max and -Y_D - Y_max at every sample, or "abs", |Y_D| - Y_max. The same
        constraint and the same violations; the split rows are linear in Y_D, which the
        LM's steps follow better (with them and the rows unweighted, solver.lm_row_scale 0,
        B = 64 along chains of slopes took 0.557 of the iterations at costs 10 times lower
        in geometric mean; docs/benchmark_notes.md).
    inertia_scale: factor on the segment accelerations in the ZMP, yaw and friction wrench
        (Eqs. 1-8): 1 is the paper's dynamics, 0 the quasi-static walk in which the ZMP is the
        COM's projection along gravity. Values in between give the homotopy of the solver's
        feasibility phase (solve/penalty.py SolverSettings.homotopy).
    """

    segments_per_stage: int = 6
    samples_per_segment: int = 1
    cost_weights: dict = field(default_factory=lambda: {"utp": 1.0})
    tolerances: dict = field(default_factory=dict)
    families: tuple = tuple(C.FAMILIES)
    static_ends: str = "exact"
    dof_scale: str = "lever"
    inertia_scale: float = 1.0
    utp_top: str = "spine3"
    yaw_rows: str = "split"

    def __post_init__(self):
        for k in ("segments_per_stage", "samples_per_segment"):
            v = getattr(self, k)
            if int(v) != v or v < 1:
                raise ValueError(f"{k} = {v!r}: must be an integer >= 1")
        for k, w in self.cost_weights.items():
            if k not in COST_TERMS:
                raise ValueError(f"cost_weights.{k}: unknown cost term; allowed {list(COST_TERMS)}")
            if not w >= 0:
                raise ValueError(f"cost_weights.{k} = {w!r}: must be >= 0")
        if not 0.0 <= self.inertia_scale <= 1.0:
            raise ValueError(f"inertia_scale = {self.inertia_scale!r}: must be in [0, 1]")
        if self.static_ends not in ("exact", "constraint"):
            raise ValueError(f"static_ends = {self.static_ends!r}: allowed 'exact' or 'constraint'")
        if self.utp_top not in UTP_TOPS:
            raise ValueError(f"utp_top = {self.utp_top!r}: allowed {list(UTP_TOPS)}")
        if self.yaw_rows not in C.YAW_ROWS:
            raise ValueError(f"yaw_rows = {self.yaw_rows!r}: allowed {list(C.YAW_ROWS)}")
        if self.dof_scale not in ("lever", "none"):
            raise ValueError(f"dof_scale = {self.dof_scale!r}: allowed 'lever' or 'none'")
        for k in list(self.tolerances) + list(self.families):
            if k not in C.FAMILIES:
                raise ValueError(f"unknown constraint family {k!r}; allowed {list(C.FAMILIES)}")

    def tol(self, family: str) -> float:
        return float(self.tolerances.get(family, C.FAMILIES[family].tol))


@dataclass(frozen=True)
class Evaluation:
    """Everything computed at one design point, B variants, N samples.

    t: (B, N) sample times [s]; q, qd, qdd: (B, N, D); kin: Kinematics at the samples;
    zmp, com: (B, N, 3); yaw: (B, N); residuals: {family: (B, m_f)} flattened residuals;
    cost: {term: (B,)}; stage_durations: (B, G); tilt: (B, N) trunk tilt [rad];
    weights: (B, N) quadrature weights of Eq. 25 [s].
    body: the per-sample body quantities the residuals and the cost were computed from.
    """

    t: torch.Tensor
    q: torch.Tensor
    qd: torch.Tensor
    qdd: torch.Tensor
    kin: Kinematics
    zmp: torch.Tensor
    com: torch.Tensor
    yaw: torch.Tensor
    residuals: dict
    cost: dict
    stage_durations: torch.Tensor
    tilt: torch.Tensor
    weights: torch.Tensor
    body: BodyPieces | None = None


class BodyPieces(NamedTuple):
    """What the residuals and the cost read of the body at each sample, B variants, N
    samples, P foot points.

    point_pos, point_vel: (B, N, P, 3) foot contact points [m, m/s].
    pelvis, sp3: (B, N, 3) the two ends of Eq. 27's trunk line [m]: the pelvis centre and
    x_sp3, the third spinal joint centre (or the shoulders' midpoint, ProblemSettings.utp_top).
    com: (B, N, 3) whole-body COM [m]. zmp: (B, N, 3) [m]. yaw: (B, N) yaw moment about the
    ZMP [N m]. tangential, normal: (B, N) ground reaction in-plane magnitude and normal
    force [N].

    Each depends on the joint coordinates and their rates at its own sample only (the
    kinematics and the dynamics are pointwise in time); the compressed Jacobians of
    solve/jacobian.py rely on that.
    """

    point_pos: torch.Tensor
    point_vel: torch.Tensor
    pelvis: torch.Tensor
    sp3: torch.Tensor
    com: torch.Tensor
    zmp: torch.Tensor
    yaw: torch.Tensor
    tangential: torch.Tensor
    normal: torch.Tensor


def take_variants(pieces, index):
    """A BodyPieces or Kinematics (every field a tensor with the B variants leading) of the
    variants `index` (a list of ints or a long tensor): the same type, indexed fields."""
    if isinstance(pieces, tuple):                   # BodyPieces (a NamedTuple)
        return type(pieces)(*(f[index] for f in pieces))
    return type(pieces)(**{f.name: getattr(pieces, f.name)[index] for f in fields(pieces)})


def cat_variants(parts: list):
    """BodyPieces or Kinematics of a few variants each -> one of them all, in order."""
    first = parts[0]
    if isinstance(first, tuple):
        return type(first)(*(torch.cat(fs) for fs in zip(*parts, strict=True)))
    return type(first)(**{f.name: torch.cat([getattr(p, f.name) for p in parts])
                          for f in fields(first)})


def take_evaluation(ev: Evaluation, index) -> Evaluation:
    """The Evaluation of the variants `index` (a list of ints or a long tensor) of ev: every
    tensor field (those of its kin, body, residuals and cost too) indexed along its leading
    batch dimension. The evaluation of a sub-problem at those variants' points gives the
    same values, to the bit but for the reported trunk tilt, whose atan2 rounds by the
    batch's size (the evaluation is pointwise per variant: tests/gait/test_problem.py)."""
    return _map_evaluation(lambda ts: ts[0][index], [ev])


def cat_evaluations(parts: list) -> Evaluation:
    """Evaluations of a few variants each -> one of them all, in order."""
    return _map_evaluation(torch.cat, parts)


def _map_evaluation(fn, evs: list) -> Evaluation:
    def one(vals):
        v0 = vals[0]
        if v0 is None:
            return None
        if isinstance(v0, torch.Tensor):
            return fn(vals)
        if isinstance(v0, dict):
            return {k: one([v[k] for v in vals]) for k in v0}
        if isinstance(v0, tuple):                   # BodyPieces (a NamedTuple)
            return type(v0)(*(one(list(fs)) for fs in zip(*vals, strict=True)))
        return type(v0)(**{f.name: one([getattr(v, f.name) for v in vals])
                           for f in fields(v0)})    # Kinematics
    return one(evs)


def _lever_arms(skel: Skeleton) -> torch.Tensor:
    """(B, D) typical displacement [m] of each body's points per unit of each coordinate.

    For a revolute DOF: the mean distance from its joint centre to the points of the
    segments it moves (COMs and foot points), at the neutral posture of that body; 1 for
    prismatic DOFs. Only used to scale the optimisation variables. Each body gets its own,
    so that a variant's scaled variables, and with them its solver path, do not depend on
    the other variants of its batch (they did while body 0's served the whole batch).
    """
    frame = torch.cat([skel.segment_frame, skel.point_frame]).tolist()
    parent = skel.dof_parent.tolist()
    moved = []
    for d in range(skel.n_dof):
        m = []
        for i, f in enumerate(frame):
            j = f
            while j != -1 and j != d:
                j = parent[j]
            if j == d:
                m.append(i)
        moved.append(m)
    q = torch.zeros(1, 1, skel.n_dof, dtype=skel.dtype, device=skel.device)
    rows = []
    for b in range(skel.batch_size):
        kin = forward_kinematics(skel.select([b]), q)
        pos = torch.cat([kin.com_pos[0, 0], kin.point_pos[0, 0]])          # (S + P, 3)
        out = []
        for d in range(skel.n_dof):
            if int(skel.dof_type[d]) != 0:
                out.append(1.0)
                continue
            r = (pos[moved[d]] - kin.frame_pos[0, 0, d]).norm(dim=-1)
            out.append(max(float(r.mean()), 0.05))
        rows.append(out)
    return torch.tensor(rows, dtype=skel.dtype)


def softplus_inv(y: torch.Tensor) -> torch.Tensor:
    """Inverse of softplus for y > 0, stable for large and small y."""
    return y + torch.log(-torch.expm1(-y))


def _violation_rows(family: str, r: torch.Tensor) -> torch.Tensor:
    """Per-row violation of a family's residuals r (..., m): |r| for an equality, its
    positive part for an inequality."""
    return r.abs() if C.FAMILIES[family].kind == "eq" else r.clamp(min=0)


class GaitProblem:
    """B gait variants sharing a stepping plan and a discretisation.

    Args:
        skel: Skeleton with B bodies (or 1, broadcast).
        plan: SteppingPlan (shared by the batch).
        gravity: (B, 3) gravity in the ground frame [m/s^2].
        x_init, x_final: (B, 3) LT1 targets at start and end [m].
        mu: (B,) friction coefficient; d_min: (B,) minimum stage duration [s];
        y_max: (B,) yaw moment bound [N m].
        settings: ProblemSettings.
        lever: (B, D) variable scaling (None: each body's own lever arms, `_lever_arms`, or
            ones with settings.dof_scale "none"); sub-problems and copies pass theirs on.
    """

    def __init__(self, skel: Skeleton, plan: SteppingPlan, gravity, x_init, x_final, mu, d_min,
                 y_max, settings: ProblemSettings | None = None, *,
                 lever: torch.Tensor | None = None):
        self.settings = settings or ProblemSettings()
        self.plan = plan
        g = torch.as_tensor(gravity, dtype=skel.dtype, device=skel.device)
        self.B = g.shape[0]
        opts = dict(dtype=skel.dtype, device=skel.device)

        def per_variant(v, name, shape=()):
            v = torch.as_tensor(v, **opts)
            v = v.expand(self.B, *shape) if v.dim() == len(shape) else v
            if tuple(v.shape) != (self.B, *shape):
                raise ValueError(f"{name} has shape {tuple(v.shape)}, expected ({self.B}, *{shape})")
            return v.clone()

        self.skel = skel if skel.batch_size == self.B else skel.expand(self.B)
        self.gravity = per_variant(g, "gravity", (3,))
        self.x_init = per_variant(x_init, "x_init", (3,))
        self.x_final = per_variant(x_final, "x_final", (3,))
        self.mu = per_variant(mu, "mu")
        self.d_min = per_variant(d_min, "d_min")
        self.y_max = per_variant(y_max, "y_max")
        if not bool((self.d_min > 0).all()):
            raise ValueError(f"d_min = {self.d_min.tolist()}: must be > 0 s")
        k, ns = self.settings.segments_per_stage, self.settings.samples_per_segment
        self.G = plan.n_stages
        self.n_seg = self.G * k
        self.n_ctrl = self.n_seg + 3
        self.D = self.skel.n_dof
        # free control points per coordinate: with exact static ends the first and last three
        # are one variable each
        self.n_free = self.n_ctrl - 4 if self.settings.static_ends == "exact" else self.n_ctrl
        self.n_var = self.D * self.n_free + self.G + 4
        if lever is not None:           # a sub-problem's or a copy's: the variants' own
            self.lever = lever.to(**opts)
        elif self.settings.dof_scale == "lever":
            self.lever = _lever_arms(self.skel).to(**opts)
        else:
            self.lever = torch.ones(self.B, self.D, **opts)
        # sample structure: stage index of every sample (the final instant is in the last stage)
        seg = torch.arange(self.n_seg).repeat_interleave(ns)
        self.sample_segment = torch.cat([seg, seg.new_tensor([self.n_seg - 1])]).to(skel.device)
        self.sample_stage = self.sample_segment // k
        self.contact = plan.contact.to(skel.device)[self.sample_stage]          # (N, P)
        self.bos_edges = plan.bos_edges.to(skel.device)[self.sample_stage]      # (N, E, 2)
        self.bos_mask = plan.bos_mask.to(skel.device)[self.sample_stage]        # (N, E)
        self.N = self.sample_segment.numel()
        self.lt1 = self.skel.point_names.index("LT1")
        self.pelvis_frame = int(self.skel.segment_frame[self.skel.segment_index("pelvis")])
        # x_sp3 of Eq. 27: the centre of the third spinal joint = origin of the thorax frame,
        # or the mean of the frame origins that settings.utp_top names (UTP_TOPS)
        self.sp3_frames = [int(self.skel.segment_frame[self.skel.segment_index(n)])
                           for n in UTP_TOPS[self.settings.utp_top]]
        self.weight = self.skel.total_mass() * self.gravity.norm(dim=-1)        # (B,) [N]

    # ------------------------------------------------------------------ packing
    def pack(self, ctrl: torch.Tensor, stage_durations: torch.Tensor,
             outer_durations: torch.Tensor) -> torch.Tensor:
        """(B, D, n_ctrl), (B, G), (B, 4) -> x (B, n_var). Durations must exceed their bounds."""
        k = self.settings.segments_per_stage
        z_s = softplus_inv(stage_durations - self.d_min[:, None])
        z_o = softplus_inv(outer_durations - self.d_min[:, None] / k)
        if self.settings.static_ends == "exact":
            ctrl = torch.cat([ctrl[..., :3].mean(-1, keepdim=True), ctrl[..., 3:-3],
                              ctrl[..., -3:].mean(-1, keepdim=True)], -1)
        free = ctrl * self.lever[..., None]
        return torch.cat([free.flatten(1), z_s, z_o], -1)

    def control_points(self, x: torch.Tensor) -> torch.Tensor:
        """x (..., B, n_var) -> the splines' control points (..., B, D, n_ctrl) [rad, m].

        Linear in x (the knot gaps, x's last G + 4 entries, play no part), so it maps a
        tangent of x to the control points' tangent too."""
        nc = self.D * self.n_free
        ctrl = x[..., :nc].unflatten(-1, (self.D, self.n_free)) / self.lever[..., None]
        if self.settings.static_ends == "exact":
            end = (*ctrl.shape[:-1], 3)
            ctrl = torch.cat([ctrl[..., :1].expand(end), ctrl[..., 1:-1],
                              ctrl[..., -1:].expand(end)], -1)
        return ctrl

    def unpack(self, x: torch.Tensor):
        """x (B, n_var) -> ctrl (B, D, n_ctrl), stage durations (B, G), outer gaps (B, 4)."""
        nc = self.D * self.n_free
        ctrl = self.control_points(x)
        k = self.settings.segments_per_stage
        d_stage = self.d_min[:, None] + F.softplus(x[:, nc:nc + self.G])
        d_outer = self.d_min[:, None] / k + F.softplus(x[:, nc + self.G:])
        return ctrl, d_stage, d_outer

    def knots(self, d_stage: torch.Tensor, d_outer: torch.Tensor) -> torch.Tensor:
        """(B, G), (B, 4) -> knots (B, n_seg + 5), the simulated interval starting at t = 0."""
        return spline.durations_to_knots(self.knot_gaps(d_stage, d_outer))

    def knot_gaps(self, d_stage: torch.Tensor, d_outer: torch.Tensor) -> torch.Tensor:
        """(..., G) stage durations, (..., 4) outer gaps -> (..., n_seg + 4) knot gaps [s]:
        each stage's k segments share its duration. Linear (it maps tangents too)."""
        k = self.settings.segments_per_stage
        seg = (d_stage / k).repeat_interleave(k, dim=-1)
        return torch.cat([d_outer[..., :2], seg, d_outer[..., 2:]], -1)

    # ------------------------------------------------------------------ evaluation
    def sample_splines(self, x: torch.Tensor):
        """x (B, n_var) -> the splines at the optimiser's samples: control points
        (B, D, n_ctrl), stage durations (B, G), knots (B, n_seg + 5) and sample times
        t (B, N) (segments: `sample_segment`)."""
        ctrl, d_stage, d_outer = self.unpack(x)
        knots = self.knots(d_stage, d_outer)
        t, _ = spline.segment_sample_times(knots, self.settings.samples_per_segment,
                                          include_end=True)
        return ctrl, d_stage, knots, t

    def sample_state(self, x: torch.Tensor):
        """x (B, n_var) -> q, qd, qdd (B, N, D) at the optimiser's samples, the stage
        durations (B, G) and the sample times t (B, N)."""
        ctrl, d_stage, knots, t = self.sample_splines(x)
        q, qd, qdd = spline.evaluate(ctrl, knots, t, self.sample_segment)
        return q, qd, qdd, d_stage, t

    def evaluate(self, x: torch.Tensor) -> Evaluation:
        """All residual families and cost terms at x (B, n_var), at the optimiser's samples."""
        q, qd, qdd, d_stage, t = self.sample_state(x)
        body, kin = self.body(q, qd, qdd, full=True)
        return self.assemble(q, qd, qdd, d_stage, t, body, kin)

    def evaluate_at(self, x: torch.Tensor, t: torch.Tensor) -> Evaluation:
        """Residuals at arbitrary instants t (1, T) of a single variant (B = 1).

        Used by the dense-time audit: the contact set and BOS are those of the stage that
        contains each instant. The quadrature weights are not meaningful there.
        """
        if self.B != 1:
            raise ValueError(f"evaluate_at needs a single-variant problem, got B={self.B}")
        ctrl, d_stage, d_outer = self.unpack(x)
        knots = self.knots(d_stage, d_outer)
        seg = spline.find_segment(knots, t)[0]
        stage = (seg // self.settings.segments_per_stage).clamp(max=self.G - 1)
        plan = self.plan
        dev = self.skel.device
        return self._evaluate(ctrl, d_stage, knots, t, seg, plan.contact.to(dev)[stage],
                              plan.bos_edges.to(dev)[stage], plan.bos_mask.to(dev)[stage],
                              quadrature=False)

    def _evaluate(self, ctrl, d_stage, knots, t, segment, contact, bos_edges, bos_mask,
                  quadrature: bool):
        q, qd, qdd = spline.evaluate(ctrl, knots, t, segment)
        body, kin = self.body(q, qd, qdd, full=True)
        return self.assemble(q, qd, qdd, d_stage, t, body, kin, contact, bos_edges, bos_mask,
                             quadrature)

    def body(self, q: torch.Tensor, qd: torch.Tensor, qdd: torch.Tensor, full: bool = False):
        """The kinematics and the dynamics at each instant: q, qd, qdd (B, T, D) ->
        BodyPieces, or (BodyPieces, Kinematics) when full."""
        s = self.settings
        kin = forward_kinematics(self.skel, q, qd, qdd)
        acc = kin.com_acc if s.inertia_scale == 1.0 else s.inertia_scale * kin.com_acc
        w = igf_wrench(self.skel.segment_mass, kin.com_pos, acc, self.gravity)
        m = self.skel.segment_mass[:, None, :, None]
        com = (m * kin.com_pos).sum(2) / m.sum(2)
        body = BodyPieces(kin.point_pos, kin.point_vel, kin.frame_pos[:, :, self.pelvis_frame],
                          self.trunk_top(kin.frame_pos), com, w.zmp, w.yaw,
                          w.tangential, w.normal)
        return (body, kin) if full else body

    def trunk_top(self, frame_pos: torch.Tensor, frames: list | None = None) -> torch.Tensor:
        """x_sp3 of Eq. 27 from frame origins (..., F, 3) -> (..., 3): the thorax frame's
        origin, or the mean of the frames that settings.utp_top names. frames: None (frame_pos
        holds every DOF frame), or the frames frame_pos holds, in its order."""
        f = self.sp3_frames if frames is None else [frames.index(i) for i in self.sp3_frames]
        return frame_pos[..., f[0], :] if len(f) == 1 else frame_pos[..., f, :].mean(-2)

    def body_jvp(self, q, qd, qdd, *tangents):
        """`body` and its directional derivatives, written-out forward mode
        (kinematics_jvp, igf_wrench_jvp).

        q, qd, qdd: (B, T, D); each of `tangents` a triple (dq, dqd, dqdd) of (K, B, T, D)
        tangents or None (zero). Returns (BodyPieces, [BodyPieces of (K, ...) tangents, one
        per triple, None for the fields whose tangent is zero]).
        """
        body, kin = self.body(q, qd, qdd, full=True)
        return body, [self._body_tangent(kin, kinematics_jvp(self.skel, kin, q, qd, qdd, *t))
                      for t in tangents]

    def body_partials(self, q, qd, qdd, primal: tuple | None = None):
        """`body` and its derivatives by every coordinate at each instant: what
        body_jvp(q, qd, qdd, (e, None, None), (None, e, None), (None, None, e)) gives for the
        D unit tangents e, from the closed-form kinematics_partials instead of the recursion.

        q, qd, qdd: (B, T, D); primal: what body(q, qd, qdd, full=True) returns, when the
        caller has it (an evaluation at the same point: `Evaluation.body`, `.kin`), so that
        it is not computed again. Returns (BodyPieces, [by q, by qd, by qdd]), each a
        BodyPieces of (D, B, T, ...) derivatives, None for the fields that do not depend on
        that kind.
        """
        body, kin = self.body(q, qd, qdd, full=True) if primal is None else primal
        # of the frames' origins the body reads the trunk line's ends only
        frames = sorted({self.pelvis_frame, *self.sp3_frames})
        return body, [self._body_tangent(kin, tk, frames)
                      for tk in kinematics_partials(self.skel, kin, frames=frames)]

    def _body_tangent(self, kin: Kinematics, tk, frames: list | None = None) -> BodyPieces:
        """The BodyPieces tangent from the kinematics' tangent tk (K leading; a Kinematics or
        Partials, None for zero fields); frames: None (tk.frame_pos holds every frame), or
        the frames tk.frame_pos holds, in its order."""
        s = self.settings
        acc = kin.com_acc if s.inertia_scale == 1.0 else s.inertia_scale * kin.com_acc
        m = self.skel.segment_mass[:, None, :, None]
        t_acc = None if tk.com_acc is None else (
            tk.com_acc if s.inertia_scale == 1.0 else s.inertia_scale * tk.com_acc)
        tw = igf_wrench_jvp(self.skel.segment_mass, kin.com_pos, acc, self.gravity,
                            tk.com_pos, t_acc)
        if tk.frame_pos is None:        # no position tangent (dq None)
            t_com = pelvis = sp3 = None
        else:
            t_com = (m * tk.com_pos).sum(3) / m.sum(2)
            pelvis = tk.frame_pos[:, :, :, self.pelvis_frame if frames is None
                                  else frames.index(self.pelvis_frame)]
            sp3 = self.trunk_top(tk.frame_pos, frames)
        return BodyPieces(tk.point_pos, tk.point_vel, pelvis, sp3, t_com, tw.zmp,
                          tw.yaw, tw.tangential, tw.normal)

    def assemble(self, q, qd, qdd, d_stage, t, body: BodyPieces, kin: Kinematics | None = None,
                 contact=None, bos_edges=None, bos_mask=None, quadrature: bool = True
                 ) -> Evaluation:
        """The Evaluation of the residual families and the cost terms from the samples'
        coordinates q, qd, qdd (B, N, D), the stage durations (B, G), the sample times t
        (B, N) and the body quantities there. contact / bos_edges / bos_mask default to the
        optimiser's samples'; quadrature=False (arbitrary instants) gives zero weights."""
        s = self.settings
        if contact is None:
            contact, bos_edges, bos_mask = self.contact, self.bos_edges, self.bos_mask
        pts = body.point_pos
        res = {}
        fam = set(s.families)
        if "zmp" in fam:
            res["zmp"] = C.zmp_in_bos(body.zmp, pts, bos_edges, bos_mask)
        if "fca" in fam:
            res["fca"] = C.foot_collision(pts, self.skel.point_names)
        if "joint_limits" in fam:
            res["joint_limits"] = C.joint_limits(q, self.skel.dof_lower.to(q), self.skel.dof_upper.to(q))
        if "toe_target" in fam:
            res["toe_target"] = C.toe_target(pts[:, 0, self.lt1], pts[:, -1, self.lt1],
                                             self.x_init, self.x_final)
        if "static_velocity" in fam:
            res["static_velocity"] = C.static_ends(qd[:, [0, -1]])
        if "static_acceleration" in fam:
            res["static_acceleration"] = C.static_ends(qdd[:, [0, -1]])
        if "yaw" in fam:
            res["yaw"] = C.yaw_moment(body.yaw, self.y_max, s.yaw_rows)
        if "friction" in fam:
            res["friction"] = C.friction(body.tangential, body.normal, self.mu, self.weight)
        if "contact_slip" in fam:
            res["contact_slip"] = C.contact_slip(body.point_vel, contact)
        if "contact_height" in fam:
            res["contact_height"] = C.contact_height(pts, contact)
        if "contact_drift" in fam:
            res["contact_drift"] = C.contact_drift(pts, contact, C.contact_anchor(contact))
        if "swing_clearance" in fam:
            res["swing_clearance"] = C.swing_clearance(pts, contact)
        if "duration" in fam:
            res["duration"] = self.d_min[:, None] - d_stage
        res = {k: v.flatten(1) for k, v in res.items()}

        # cost, Eq. 25: sum over segments of f(s_p) * d_seg / n_samp; the final instant has weight 0
        k = s.segments_per_stage
        seg_d = (d_stage / k).repeat_interleave(k, dim=-1)                     # (B, n_seg)
        if quadrature:
            wts = (seg_d / s.samples_per_segment).repeat_interleave(s.samples_per_segment, -1)
            wts = torch.cat([wts, torch.zeros_like(wts[:, :1])], -1)           # (B, N)
        else:  # arbitrary instants (audit): no quadrature
            wts = torch.zeros_like(t)
        f_utp, tilt = trunk_tilt(body.pelvis, body.sp3, self.gravity)
        cost = {"utp": (f_utp * wts).sum(-1),
                "joint_acceleration": ((qdd ** 2).sum(-1) * wts).sum(-1),
                "total_time": d_stage.sum(-1)}
        return Evaluation(t, q, qd, qdd, kin, body.zmp, body.com, body.yaw, res, cost, d_stage,
                          tilt, wts, body)

    def weighted_cost(self, ev: Evaluation) -> torch.Tensor:
        """(B,) the cost the solver minimises: sum of weighted terms (zeros without any)."""
        return sum((w * ev.cost[k] for k, w in self.settings.cost_weights.items() if w != 0),
                   torch.zeros_like(ev.t[:, 0]))

    def violations(self, ev: Evaluation) -> dict:
        """{family: (B,) max violation in the family's unit} (positive part for inequalities)."""
        out = {}
        for k, r in ev.residuals.items():
            v = _violation_rows(k, r)
            out[k] = v.max(-1).values if v.shape[-1] else torch.zeros_like(r[:, 0])
        return out

    def worst_locations(self, ev: Evaluation, b: int = 0) -> dict:
        """Where each family's worst violation of variant b sits: {family: dict}.

        Each dict has `value` (the max violation, in the family's unit), `item` (what is
        violated: a foot point and axis, a DOF and bound, a BOS edge, a toe coordinate, a
        stage; for the yaw, which bound it passes with split rows, else None, as for the
        friction rows), and for the families defined at
        samples `sample`, `time` [s] and `stage`. A family with no violation gets value 0
        and no location. This is what a stalled solve's summary reports besides its
        per-family maxima, so that a user sees at which instant and on which point or joint
        it stalled.
        """
        N, D, pn, dn = self.N, self.D, self.skel.point_names, self.skel.dof_names
        P = len(pn)
        stages = self.plan.stages

        def at(j):
            return {"sample": j, "time": float(ev.t[b, j]),
                    "stage": stages[int(self.sample_stage[j])]}

        out = {}
        for fam, r in ev.residuals.items():
            v = _violation_rows(fam, r[b])
            if v.numel() == 0 or not float(v.max()) > 0:
                out[fam] = {"value": 0.0}
                continue
            i = int(v.argmax())
            loc: dict = {"value": float(v[i])}
            if fam == "zmp":
                j, e = divmod(i, self.bos_edges.shape[1])
                a, c = self.bos_edges[j, e].tolist()
                loc.update(at(j), item=f"edge {pn[a]}-{pn[c]}")
            elif fam == "fca":
                j, e = divmod(i, len(C.FCA_TRIPLES))
                p, a, c = C.FCA_TRIPLES[e]
                loc.update(at(j), item=f"{p} against edge {a}-{c}")
            elif fam == "joint_limits":
                j, rem = divmod(i, 2 * D)
                side, d = divmod(rem, D)
                loc.update(at(j), item=f"{('lower', 'upper')[side]} limit of {dn[d]}")
            elif fam == "toe_target":
                end, ax = divmod(i, 3)
                loc.update(at(N - 1 if end else 0), item=f"LT1 {'xyz'[ax]} at the "
                                                         f"{('start', 'end')[end]}")
            elif fam in ("static_velocity", "static_acceleration"):
                end, d = divmod(i, D)
                loc.update(at(N - 1 if end else 0), item=dn[d])
            elif fam == "yaw" and self.settings.yaw_rows == "split":
                side, j = divmod(i, N)
                loc.update(at(j), item=("above +Y_max", "below -Y_max")[side])
            elif fam in ("yaw", "friction"):
                loc.update(at(i), item=None)
            elif fam in ("contact_slip", "contact_drift"):
                j, rem = divmod(i, 2 * P)
                p, ax = divmod(rem, 2)
                loc.update(at(j), item=f"{pn[p]} {'xy'[ax]}")
            elif fam in ("contact_height", "swing_clearance"):
                j, p = divmod(i, P)
                loc.update(at(j), item=pn[p])
            elif fam == "duration":
                loc.update(item=f"stage {i} ({stages[i]})")
            out[fam] = loc
        return out

    def to(self, device=None, dtype=None) -> GaitProblem:
        """The same problem with its tensors on `device` / in `dtype` (None: unchanged) and
        the same variable scaling, so that a design vector means the same motion."""
        sk = self.skel.to(device=device, dtype=dtype)

        def c(t):
            return t.to(device=sk.device, dtype=sk.dtype)

        return GaitProblem(sk, self.plan, c(self.gravity), c(self.x_init), c(self.x_final),
                           c(self.mu), c(self.d_min), c(self.y_max), self.settings,
                           lever=c(self.lever))

    def has_cost(self) -> bool:
        """Whether any cost term has a nonzero weight (a problem without one is a
        feasibility problem: its solves end at their first iterate within tolerance)."""
        return any(w != 0 for w in self.settings.cost_weights.values())

    def select(self, index) -> GaitProblem:
        """The sub-problem of variants `index` (list of ints)."""
        index = list(index)
        # each variant keeps its variable scaling, so that a design vector means the same
        # motion in the sub-problem
        return GaitProblem(self.skel.select(index), self.plan, self.gravity[index],
                           self.x_init[index], self.x_final[index], self.mu[index],
                           self.d_min[index], self.y_max[index], self.settings,
                           lever=self.lever[index])
