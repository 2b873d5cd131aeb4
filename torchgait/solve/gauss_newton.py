"""Batched Levenberg-Marquardt on the augmented-Lagrangian merit written as least squares.

The merit of solve/penalty.py is a sum of squares once the cost is one too (the UTP
integrand |(x_pelv - x_sp3) x g|^2 is):

    2 L_b = |c_b|^2 + rho_b sum_eq (r + lambda/rho)^2 + rho_b sum_ineq max(0, r + lambda/rho)^2 + const

so Gauss-Newton applies with the residual vector
    F_b = [ c_b ; sqrt(rho_b) (r + lambda/rho) ; sqrt(rho_b) max(0, r + lambda/rho) ].
Each variant gets its own Jacobian (exact, forward mode), its own damping and its own
accept / reject test; nothing is shared across the batch.

The Jacobian is computed column-compressed: a control point only moves the samples of
the four spline segments it spans, so columns whose row supports are disjoint share one
forward-mode tangent (greedy column colouring of the structural pattern, found once per
problem structure from a dense Jacobian and checked at more points, `significant_pattern`).
This cuts the tangents from n (~1300) to 134 on the paper's walk; solve/jacobian.py forms
them (by default through the samples' coordinates, with the body's derivatives in closed
form).

The step (SolverSettings.lm_step): "hinge" is the Gauss-Newton step of F as it stands, in
which an inequality row that is not violated now has a zero row (the clamp) and a step may
push it past zero unseen; "active_set" minimises the damped model
    0.5 |[F_u + J_u dx]_A(dx)|^2 + 0.5 dx^T diag(mu D) dx
of the unclamped rows F_u, A(dx) = cost rows, equalities and the inequality rows that are
positive at dx, by semismooth Newton sweeps (`_LSQ.active_set_step`). The model is convex
and C1, the Gauss-Newton model of the merit wherever no row changes sign, and its first sweep
is the hinge step.
"""

from __future__ import annotations

import ctypes
import functools
import math
import time
import warnings
from dataclasses import replace

import torch

from .. import cache
from ..gait.problem import COST_TERMS, cat_evaluations, cat_variants, take_evaluation, take_variants
from .coloring import greedy_coloring
from .envelope import (
    EnvelopePlan,
    envelope_cholesky,
    envelope_order,
    envelope_solve,
    torch_cpu_routines,
)
from .jacobian import compressed_jacobian
from .penalty import SolveResult, SolverSettings, _Merit, _result, _State
from .sparse_blas import normal_matrix

# structure key -> (pattern of every cost term and constraint row, cost rows per term, n cost
# rows); (structure key, active cost terms) -> (pattern, column colours)
_PATTERNS: dict = {}
_COLORINGS: dict = {}
# (structure key, active cost terms) -> the LM factor's variable order and layouts
# (`_factor_layout`)
_ORDERS: dict = {}
# (id of a colouring's colours (`_COLORINGS`), raw blocks' row counts) -> (those colours, the
# sparse Jacobian's entry layout by blocks, `_LSQ._entry_layout`)
_ENTRY_LAYOUTS: dict = {}
# the structural pattern is the union of the significant entries of the dense Jacobian at
# this many random points, the guess plus this much noise (lever-scaled units)
_PATTERN_POINTS = 3
_PATTERN_NOISE = 0.05
# an entry counts when above this share of its row's largest and of the median entry
_PATTERN_SIGNIFICANT = 1e-10
# the LM's sparse Jacobians are formed this many variants at a time (`_LSQ.sparse_jacobian`)
JACOBIAN_CHUNK = 4
_DENSE_CHUNK = 512       # unit vectors per forward pass of the pattern's dense Jacobians
# the structural patterns are kept in the on-disk cache (torchgait/cache.py; the environment
# variable TORCHGAIT_CACHE_DIR names it or turns it off): a new process then checks the
# stored pattern at one new point instead of finding it (level walk: 0.1 against 1.1 s)
STORE_PATTERNS = True


# the LM's normal equations, factorisations and steps are formed in this dtype whatever the
# problem's: J^T J squares the condition number of J (its rows' lengths span three orders of
# magnitude and the steps that matter near feasibility lie along singular values 1e-4 to
# 1e-6 of the largest, docs/benchmark_notes.md), which float32's 1e-7 cannot resolve. The
# residuals and the Jacobian stay in the problem's dtype; a float64 problem is unchanged.
LINEAR_ALGEBRA_DTYPE = torch.float64


def damped_cholesky(JtJ: torch.Tensor, damp: torch.Tensor) -> tuple[torch.Tensor, int]:
    """The lower Cholesky factor L of JtJ + diag(damp) and LAPACK's info (0: positive
    definite), for `_cho_solve`: JtJ (n, n) symmetric, damp (n,) -> L (n, n), int. On the
    CPU in float64 the triangle above L's diagonal is left as the factorisation found it,
    not zeroed; only the triangular solves may read L.

    torch.linalg.cholesky_ex copies its input into column-major order and zeroes the other
    triangle of the factor afterwards, and JtJ + torch.diag(damp) makes the input with two
    more passes over n^2 entries (13 MB at the level walk's n = 1282). Here the damped
    matrix is one copy of JtJ, factorised in place by the dpotrf that torch's CPU library
    calls itself (`_torch_dpotrf`): a symmetric matrix in row-major order is the same
    matrix in column-major order, so the factor is torch's to the bit. On the level walk's
    76 active-set factorisations, alternating 8 times on the 2-core benchmark machine:
    1.91 s against 2.79 s (medians). JtJ must be symmetric to the bit (dpotrf reads the
    triangle above the diagonal of the row-major array, torch the one below); it is wherever
    the solver forms one: J^T diag(w) J with w in {0, 1, -1}, and sums of such. Elsewhere
    (CUDA, float32, a torch whose library does not export dpotrf),
    torch.linalg.cholesky_ex of the same matrix.
    """
    A = JtJ.clone(memory_format=torch.contiguous_format)
    A.diagonal().add_(damp)
    potrf = _torch_dpotrf() if A.device.type == "cpu" and A.dtype == torch.float64 else None
    if potrf is None:
        L, info = torch.linalg.cholesky_ex(A)
        return L, int(info)
    return A.mT, potrf(A)


@functools.cache
def _torch_dpotrf():
    """LAPACK's dpotrf from torch's own CPU library (torch.linalg.cholesky_ex's on the CPU,
    the MKL that torch links statically), as f(A) -> info factorising a contiguous float64
    (n, n) tensor in place (lower factor, column-major); None where it is not exported or
    does not give torch's factor on a test matrix."""
    routines = torch_cpu_routines("dpotrf_")
    if routines is None:
        return None
    (f,) = routines

    def potrf(A: torch.Tensor) -> int:
        # the integers as 64-bit zeros with the value in their low bytes: right for LAPACK's
        # 32-bit (LP64) and 64-bit (ILP64) interfaces alike on a little-endian machine
        n = ctypes.c_int64(A.shape[0])
        info = ctypes.c_int64(0)
        f(ctypes.c_char_p(b"L"), ctypes.byref(n), ctypes.c_void_p(A.data_ptr()),
          ctypes.byref(n), ctypes.byref(info))
        return int(info.value)

    g = torch.Generator().manual_seed(0)
    X = torch.randn(7, 9, dtype=torch.float64, generator=g)
    M = X @ X.T + torch.eye(7, dtype=torch.float64)
    M = 0.5 * (M + M.T)
    A = M.clone()
    if potrf(A) != 0 or not torch.equal(torch.tril(A.mT), torch.linalg.cholesky(M)):
        return None
    return potrf


def _cho_solve(b: torch.Tensor, L: torch.Tensor) -> torch.Tensor:
    """A^-1 b for A = L L^T: b (n, k), L (n, n) lower -> (n, k).

    The two triangular solves that torch.cholesky_solve makes, without its copies: equal to
    it bit for bit on the CPU (LAPACK's potrs is those two trsm calls), and about four times
    faster for one right-hand side at n = 1282 (0.4 against 1.6 ms)."""
    return torch.linalg.solve_triangular(
        L.mT, torch.linalg.solve_triangular(L, b, upper=False), upper=True)


def _wide(J: torch.Tensor) -> torch.Tensor:
    """A sparse COO (coalesced) J in LINEAR_ALGEBRA_DTYPE (J itself if it already is)."""
    if J.dtype == LINEAR_ALGEBRA_DTYPE:
        return J
    return torch.sparse_coo_tensor(J.indices(), J.values().to(LINEAR_ALGEBRA_DTYPE), J.shape,
                                   check_invariants=False, is_coalesced=True)


def _structure_key(P) -> tuple:
    """What a residual vector's sparsity pattern depends on (not the bodies' sizes, the
    slope, the targets or the weights; the UTP line's upper end moves the cost rows'): the
    model's names and topology (which frame carries what, the joint types and axes), the
    stage sequence, the discretisation, the families and the yaw bound's rows."""
    s, sk = P.settings, P.skel
    topology = tuple(tuple(t.tolist()) for t in (sk.dof_parent, sk.dof_type, sk.segment_frame,
                                                 sk.point_frame))
    axes = tuple(round(float(a), 12) for a in sk.dof_axis.flatten())
    return (sk.dof_names, sk.segment_names, sk.point_names, topology, axes,
            tuple(P.plan.stages),
            s.segments_per_stage, s.samples_per_segment, tuple(s.families), s.static_ends,
            s.utp_top, s.yaw_rows, P.n_var, str(sk.dtype), str(sk.device))


def pattern_holds(problem, x: torch.Tensor, outer, pattern: torch.Tensor, seed: int = 0,
                  probes: int = 2, colors: torch.Tensor | None = None,
                  typical: torch.Tensor | None = None) -> bool:
    """Whether the (M, n) bool pattern holds every significant entry of the Jacobian of
    outer(problem.evaluate(x)) at x (1, n): every entry above _PATTERN_SIGNIFICANT of
    max(its row's largest entry, the median entry), the row's largest and the median taken
    over the pattern's entries (the median no larger than `typical`, when given: the dense
    Jacobian's median counts its entries of 1e-17 too).

    The Jacobian compressed by the pattern's colouring and decompressed at the pattern's
    entries, J_P, is compared with the exact directional derivatives J v along `probes`
    Gaussian directions v (seeded by seed). An entry J_rc outside the pattern shows in
    (J v - J_P v)_r as J_rc (v_c - v_c'), c' the pattern's column of c's colour in row r
    (v_c' = 0 where there is none), so it is seen unless v_c and v_c' nearly coincide in
    every probe. Rounding leaves up to about 1e-12 of the row's scale (the chain rule's
    intermediate terms cancel), so a difference above a tenth of the bound (1e-11 of the
    scale) counts as a miss; an entry at the bound then goes unseen only where
    |v_c - v_c'| (|v_c| without a partner) < 0.1 in both probes (0.3 to 0.6 %), a
    structural entry (1e-7 of its row's largest and more on the gait patterns) practically
    never. Not finite anywhere (an empty pattern's median, say): not held.

    colors: pattern's greedy colouring, when the caller has it.
    """
    if colors is None:
        colors = greedy_coloring(pattern)
    n = x.shape[1]
    seeds = torch.zeros(int(colors.max()) + 1, n, dtype=x.dtype, device=x.device)
    seeds[colors, torch.arange(n, device=x.device)] = 1.0
    Jc = compressed_jacobian(problem, x, seeds, outer)[1][:, 0]         # (K, M)
    r, c = pattern.nonzero(as_tuple=True)
    vals = Jc[colors[c], r]                                             # (nnz,)
    v = torch.randn(probes, n, generator=torch.Generator().manual_seed(10_000 + seed),
                    dtype=x.dtype).to(x.device)
    Jv = compressed_jacobian(problem, x, v, outer)[1][:, 0]             # (probes, M)
    JPv = torch.zeros_like(Jv).index_add_(1, r, vals * v[:, c])
    a = vals.abs()
    row_max = torch.zeros_like(Jv[0]).scatter_reduce_(0, r, a, "amax")
    med = a[a > 0].median()
    if typical is not None:
        med = torch.minimum(med, typical)
    bound = _PATTERN_SIGNIFICANT * torch.maximum(row_max, med)
    return bool(((Jv - JPv).abs() <= 0.1 * bound).all())


def _pattern_point(x: torch.Tensor, seed: int) -> torch.Tensor:
    """x (1, n) plus _PATTERN_NOISE Gaussian noise seeded by seed: a point the pattern is
    found or checked at."""
    return x + _PATTERN_NOISE * torch.randn(
        x.shape, generator=torch.Generator().manual_seed(seed), dtype=x.dtype).to(x.device)


def significant_pattern(problem, x: torch.Tensor, outer,
                        points: int = _PATTERN_POINTS) -> torch.Tensor:
    """(M, n) bool: the entries of the Jacobian of outer(problem.evaluate(.)) that are
    significant (above _PATTERN_SIGNIFICANT of their row's largest and of the median entry)
    at any of `points` random points around x (1, n) (x plus _PATTERN_NOISE Gaussian noise,
    seeded 0, 1, ...).

    The first point's dense Jacobian gives the entries; at each later point the pattern so
    far is checked (`pattern_holds`: one coloured Jacobian and two directional derivatives,
    a fifth of a dense Jacobian's time on the level walk) and that point's dense Jacobian is
    formed only where it misses an entry (the smallest median of the dense Jacobians so far
    caps the median the check scales by). Below float64 the rounding is above what the
    check tells apart: each point gets a dense Jacobian.
    """
    eye = torch.eye(x.shape[1], dtype=x.dtype, device=x.device)
    J, colors, typical = torch.zeros(0), None, None
    for seed in range(points):
        xp = _pattern_point(x, seed)
        if J.numel() and x.dtype == torch.float64:
            colors = greedy_coloring(J) if colors is None else colors
            if pattern_holds(problem, xp, outer, J, seed, colors=colors, typical=typical):
                continue
            colors = None
        # the dense Jacobian, by the pointwise chain rule along the unit vectors, in chunks
        # of _DENSE_CHUNK: each chunk finds the body's derivatives again, but its tangents
        # (chunk x M) stay in cache (level walk: 0.22 s in chunks of 512, 0.43 s at once)
        Jp = torch.cat([compressed_jacobian(problem, xp, eye[i:i + _DENSE_CHUNK], outer)[1][:, 0]
                        for i in range(0, eye.shape[0], _DENSE_CHUNK)]).t().abs()
        # entries that vanish in exact arithmetic (an outer knot gap seen through the equal
        # control points of a static end, say, or a whole row that a static end holds at
        # zero) come out as 0 or as 1e-17 depending on the point and the body; counting
        # only the entries above 1e-10 of their row's largest and of the median entry, at
        # any of a few random points, makes the pattern, and so the colouring and every
        # Jacobian after it, the same whichever variant of the structure a process meets
        # first (an entry left out adds at most that much to another column's entry of its
        # colour)
        med = Jp[Jp > 0].median()
        typical = med if typical is None else torch.minimum(typical, med)
        sig = (Jp > _PATTERN_SIGNIFICANT * Jp.amax(1, keepdim=True)) \
            & (Jp > _PATTERN_SIGNIFICANT * med)
        J = sig if J.numel() == 0 else J | sig
    return J


def _stored_pattern(key, problem, x: torch.Tensor, outer) -> torch.Tensor | None:
    """The (M, n) bool pattern stored in the on-disk cache (torchgait/cache.py) under the
    structure key, when there is one of the right shape and, for a float64 problem, it holds
    at a new random point around x (1, n) (`pattern_holds`, seed _PATTERN_POINTS: one
    coloured Jacobian and two directional derivatives, about a tenth of finding it); else
    None. Below float64 the check cannot tell rounding from a missing entry, and the entry's
    key (the structure, torchgait's source and torch's version) is what vouches for it."""
    if not STORE_PATTERNS:
        return None
    stored = cache.load("lm_pattern", key)
    try:
        shape = tuple(int(v) for v in stored["shape"])
        nz = stored["nonzero"].long()
        J = torch.zeros(shape, dtype=torch.bool)
        J[nz[:, 0], nz[:, 1]] = True
    except Exception:       # absent (None) or not what `_pattern` stores
        return None
    J = J.to(x.device)
    if shape[1] != x.shape[1] or not bool(J.any()):
        return None
    if x.dtype == torch.float64:
        xp = _pattern_point(x, _PATTERN_POINTS)
        try:
            if not pattern_holds(problem, xp, outer, J, _PATTERN_POINTS,
                                 colors=_coloring((key, "all rows"), J)):
                return None
        except (RuntimeError, IndexError):  # a pattern whose rows do not fit F
            return None
    return J


def _coloring(key, pattern: torch.Tensor) -> torch.Tensor:
    """greedy_coloring(pattern), from the on-disk cache where it holds one under key that is
    a valid colouring of pattern (no two columns of a colour share a row), else found and
    stored (the gait pattern's: 10 against 67 ms)."""
    if STORE_PATTERNS:
        stored = cache.load("lm_coloring", key)
        if (isinstance(stored, torch.Tensor) and stored.dtype == torch.long
                and tuple(stored.shape) == (pattern.shape[1],) and bool((stored >= 0).all())):
            colors = stored.to(pattern.device)
            r, c = pattern.nonzero(as_tuple=True)
            pairs = r * (int(colors.max()) + 1) + colors[c]
            if pairs.unique().numel() == r.numel():
                return colors
    colors = greedy_coloring(pattern)
    if STORE_PATTERNS:
        cache.save("lm_coloring", key, colors.cpu())
    return colors


def _factor_layout(key, pattern: torch.Tensor) -> dict:
    """The variable order in which the LM factorises its normal matrices
    (SolverSettings.lm_factor "envelope", solve/envelope.py) for the (M, n) bool Jacobian
    pattern: perm (n,) (the factor's variable k is the problem's perm[k]), inv (n,) its
    inverse, plan (the EnvelopePlan of J^T J's pattern in that order: every normal matrix
    the solver forms has its nonzeros within it), and the layout of a sparse J with its
    columns in that order: take (nnz,), the entries of the pattern's row-major layout in
    the new row-major order, idx (2, nnz) their (row, column), t_order (nnz,) their
    column-major order (`weighted_normal`). The order comes from the on-disk cache where it
    holds a permutation of n under key, else from `envelope_order` (0.3 s on the level walk)
    and is stored."""
    M, n = pattern.shape
    r, c = pattern.nonzero(as_tuple=True)
    rc, cc = r.cpu(), c.cpu()
    ones = torch.ones(rc.numel(), dtype=torch.float32)
    P = torch.sparse_coo_tensor(torch.stack([rc, cc]), ones, (M, n), check_invariants=False,
                                is_coalesced=True)
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message="Sparse CSR tensor support is in beta")
        G = torch.sparse.mm(P.t().coalesce(), P).to_dense() != 0       # (n, n) J^T J's pattern
    perm = None
    if STORE_PATTERNS:
        stored = cache.load("lm_order", key)
        if (isinstance(stored, torch.Tensor) and stored.dtype == torch.long
                and tuple(stored.shape) == (n,)
                and torch.equal(stored.sort().values, torch.arange(n))):
            perm = stored
    if perm is None:
        perm = envelope_order(G)
        if STORE_PATTERNS:
            cache.save("lm_order", key, perm)
    inv = torch.empty_like(perm)
    inv[perm] = torch.arange(n)
    plan = EnvelopePlan(G[perm[:, None], perm])
    c2 = inv[cc]
    take = torch.argsort(rc * n + c2)
    idx = torch.stack([rc[take], c2[take]])
    t_order = torch.argsort(idx[1] * M + idx[0])
    dev = pattern.device
    return dict(perm=perm.to(dev), inv=inv.to(dev), plan=plan, take=take.to(dev),
                idx=idx.to(dev), t_order=t_order.to(dev))


class _LSQ:
    """The least-squares residual vector F(x) (B, M) of the AL merit, and its Jacobian."""

    def __init__(self, problem, settings: SolverSettings):
        self.P, self.s = problem, settings
        self.merit = _Merit(problem, settings)
        self.colors = None
        self._order = None
        self._layouts: dict = {}

    def cost_residuals(self, sub, ev) -> torch.Tensor:
        """(B, M_c) residuals whose squares sum to the weighted cost / cost_scale."""
        w = sub.settings.cost_weights
        cs = self.s.cost_scale
        out = []
        # sqrt of the quadrature weights; the final instant has weight 0, and sqrt has no
        # derivative there, so it is masked instead of square-rooted
        w0 = ev.weights                                              # (B, N) [s]
        pos = w0 > 0
        sq = torch.where(pos, w0, torch.ones_like(w0)).sqrt() * pos
        if w.get("utp", 0):
            d = ev.body.pelvis - ev.body.sp3
            g = sub.gravity / sub.gravity.norm(dim=-1, keepdim=True)
            c = torch.linalg.cross(d, g[:, None].expand_as(d), dim=-1)
            out.append((c * (sq * (w["utp"] / cs) ** 0.5)[..., None]).flatten(1))
        if w.get("joint_acceleration", 0):
            out.append((ev.qdd * (sq * (w["joint_acceleration"] / cs) ** 0.5)[..., None]).flatten(1))
        if w.get("total_time", 0):
            out.append((w["total_time"] * ev.stage_durations.sum(-1, keepdim=True) / cs).sqrt())
        return torch.cat(out, 1) if out else ev.t[:, :0]

    def residual(self, sub, x, lam, rho, clamp: bool = True, raw: bool = False, w=None):
        """F (B, M) at x (B, n) with multipliers lam (B, R) and weights rho (B,).

        clamp=False leaves the inequality rows unclamped (sqrt(rho) (r + lambda/rho)), the
        linearisation the active-set step needs. raw=True returns (F, r) with the
        normalised constraint residuals r (B, R) too. w: None, or (B, R) weights of the
        constraint rows (`row_weights`), each row times its weight.
        """
        return self.residual_of(sub, sub.evaluate(x), lam, rho, clamp, raw, w)

    def trial(self, sub, x, lam, rho, clamp: bool = True, w=None):
        """`residual`(..., raw=True) and the evaluation there: (F (B, M), r (B, R),
        sub.evaluate(x)), whose body (`Evaluation.body`, `.kin`) a Jacobian at x can take
        (`sparse_jacobian`'s primal) and whose violations and cost the solve's result can."""
        ev = sub.evaluate(x)
        F, r = self.residual_of(sub, ev, lam, rho, clamp, raw=True, w=w)
        return F, r, ev

    def residual_of(self, sub, ev, lam, rho, clamp: bool = True, raw: bool = False, w=None):
        """`residual` from an Evaluation ev of sub."""
        F, r, _ = self.rows_from_raw(torch.cat(self.raw_blocks(sub, ev), 1), lam, rho, clamp,
                                     w)
        return (F, r) if raw else F

    def raw_blocks(self, sub, ev) -> tuple:
        """F's rows before the constraint rows' scaling, block by block, (B, M_i) each: the
        cost rows as F has them, then every constraint family's residuals as the problem
        gives them (in the merit's order, not divided by their tolerances)."""
        if self.merit.names is None:
            self.merit._layout(ev)
        return (self.cost_residuals(sub, ev), *(ev.residuals[k] for k in self.merit.names))

    def rows_from_raw(self, raw, lam, rho, clamp: bool = True, w=None):
        """F (B, M) from the concatenated `raw_blocks` (B, M), with r (B, R), the normalised
        constraint residuals, and keep (B, R) bool or None: the constraint rows whose
        derivative F keeps (None: all of them; with clamp, the equalities and the
        inequality rows at or above their clamp, where clamp(min=0)'s derivative is 1).
        w: None or (B, R), the constraint rows' weights (`residual`)."""
        nc = raw.shape[1] - self.merit.tol.shape[0]
        r = raw[:, nc:] / self.merit.tol
        sr = rho.sqrt()[:, None]
        shifted = r + lam / rho[:, None]
        keep = None
        if clamp:
            keep = self.merit.eq | (shifted >= 0)
            shifted = torch.where(self.merit.eq, shifted, shifted.clamp(min=0))
        rows = shifted * sr if w is None else (shifted * sr) * w
        return torch.cat([raw[:, :nc], rows], 1), r, keep

    def always_active(self, n_rows: int) -> torch.Tensor:
        """(M,) bool: the rows whose square always enters F (cost rows and equalities)."""
        eq = self.merit.eq
        return torch.cat([torch.ones(n_rows - eq.shape[0], dtype=torch.bool,
                                     device=eq.device), eq])

    def _pattern(self, sub, x, lam, rho):
        """(M, n) bool structural pattern of F for sub's residual layout (cached).

        The pattern of every cost term and every constraint row is found once per problem
        structure (model topology, stage sequence, discretisation, families): the
        significant entries of the unclamped rows' (every inequality as if active) Jacobian
        at random points (`significant_pattern`), under a tilted gravity (level gravity
        would hide entries that a slope variant has) and with the full dynamics
        (inertia_scale 1), so that no structural entry is missed; the phases of a solve
        (feasibility without cost, full with it) and later solves of the same structure
        then reuse it.
        """
        key = _structure_key(sub)
        if key not in _PATTERNS:
            one = sub.select([0])
            tilt = torch.tensor([[0.3, 0.2, 0.0]], dtype=x.dtype, device=x.device)
            every_cost = replace(one.settings, inertia_scale=1.0,
                                 cost_weights={t: 1.0 for t in COST_TERMS})
            pat_problem = type(one)(one.skel, one.plan, one.gravity + tilt, one.x_init,
                                    one.x_final, one.mu, one.d_min, one.y_max, every_cost,
                                    lever=one.lever)
            fun = lambda ev: self.residual_of(pat_problem, ev, lam[:1], rho[:1], False)  # noqa: E731
            J = _stored_pattern(key, pat_problem, x[:1], fun)
            if J is None:
                J = significant_pattern(pat_problem, x[:1], fun)
                if STORE_PATTERNS:
                    cache.save("lm_pattern", key, dict(
                        shape=list(J.shape), nonzero=J.nonzero().to(torch.int32).cpu()))
            N, D = one.N, one.D
            widths = {"utp": 3 * N, "joint_acceleration": D * N, "total_time": 1}
            rows, start = {}, 0
            for t in COST_TERMS:
                rows[t] = slice(start, start + widths[t])
                start += widths[t]
            _PATTERNS[key] = (J, rows, start)
        pat, rows, n_cost = _PATTERNS[key]
        active = [rows[t] for t in COST_TERMS if sub.settings.cost_weights.get(t, 0)]
        return torch.cat([pat[r] for r in active] + [pat[n_cost:]], 0)

    def _compressed_raw(self, sub, x, lam, rho, primal=None):
        """`raw_blocks` at x and their column-compressed Jacobians, block by block: two
        tuples of (B, M_i) and (K, B, M_i); `_sparse_chunk` gathers the pattern's entries
        from each block, without the concatenation of the whole compressed Jacobian.

        The constraint rows' scaling (1 / tolerance, sqrt(rho), the clamp's 0 / 1) is a
        factor per row, applied to the Jacobian's entries afterwards (`_sparse_chunk`) by
        the operations the forward mode makes through `residual_of`,
        so the entries are the same to the bit; formed through `residual_of` the forward
        mode makes those passes over the whole compressed Jacobian (134 x 6415 on the
        level walk, 7 MB each) where only its pattern's 108k entries are needed."""
        self.layout(sub, x, lam, rho)
        n = x.shape[1]
        seeds = torch.zeros(self.n_colors, n, dtype=x.dtype, device=x.device)
        seeds[self.colors, torch.arange(n, device=x.device)] = 1.0
        return compressed_jacobian(sub, x, seeds, lambda ev: self.raw_blocks(sub, ev),
                                   self.s.lm_jacobian, primal)

    def layout(self, sub, x, lam, rho) -> None:
        """The structural pattern, its column colours and the sparse Jacobians' entry
        order for sub's structure (cached across solves; found from a dense Jacobian at x
        the first time), set on this object once."""
        if self.colors is None:
            key = (_structure_key(sub), tuple(t for t in COST_TERMS
                                              if sub.settings.cost_weights.get(t, 0)))
            if key not in _COLORINGS:
                pat = self._pattern(sub, x, lam, rho)
                rows, cols = pat.nonzero(as_tuple=True)
                # the sparse Jacobians' entries (the pattern's, row-major) in column-major
                # order: their transposes' layout, so the normal equations need no sort
                # (`weighted_normal`). Kept with the colours: a descent's every cycle makes
                # new solver objects (17 ms each on the paper's walk for these two)
                _COLORINGS[key] = (pat, _coloring(key, pat), rows, cols,
                                   torch.argsort(cols * pat.shape[0] + rows))
            self.pattern, self.colors, self.nz_rows, self.nz_cols, self.t_order = \
                _COLORINGS[key]
            self._key = key
            self.n_colors = int(self.colors.max()) + 1

    def _ordering(self) -> dict | None:
        """`_factor_layout` of this problem's pattern (known after its first Jacobian), or
        None when the normal matrices are factorised in the variables' own order
        (SolverSettings.lm_factor "dense")."""
        if self.s.lm_factor == "dense":
            return None
        if self._order is None:
            if self._key not in _ORDERS:
                _ORDERS[self._key] = _factor_layout(self._key, self.pattern)
            self._order = _ORDERS[self._key]
        return self._order

    def ordered(self, J: torch.Tensor) -> torch.Tensor:
        """A sparse J (M, n) of `sparse_jacobian` (the pattern's layout) with its columns in
        the factor's order (`_factor_layout`): the matrix the LM forms its normal equations,
        steps and active sets from. Its steps go back to the variables' order by `to_x`."""
        o = self._ordering()
        if o is None:
            return J
        return torch.sparse_coo_tensor(o["idx"], J.values()[o["take"]], J.shape,
                                       check_invariants=False, is_coalesced=True)

    def to_x(self, dx: torch.Tensor) -> torch.Tensor:
        """(..., n) in the factor's order (`ordered`) -> the same in the variables' order."""
        o = self._ordering()
        return dx if o is None else dx.index_select(-1, o["inv"])

    @property
    def lm_order(self) -> torch.Tensor:
        """The column-major order of `ordered` Jacobians' entries (`weighted_normal`)."""
        o = self._ordering()
        return self.t_order if o is None else o["t_order"]

    def factor(self, JtJ: torch.Tensor, damp: torch.Tensor) -> tuple[torch.Tensor, int]:
        """The Cholesky factor of JtJ + diag(damp) for a normal matrix of `ordered`
        Jacobians: JtJ (n, n), damp (n,) -> (L (n, n), info) by `envelope_cholesky` in the
        factor's order, or `damped_cholesky`."""
        o = self._ordering()
        if o is None:
            return damped_cholesky(JtJ, damp)
        return envelope_cholesky(JtJ, damp, o["plan"])

    def solve(self, b: torch.Tensor, L: torch.Tensor) -> torch.Tensor:
        """(L L^T)^-1 b for a factor L that `factor` gave: b (n, k) -> (n, k), by
        `envelope_solve` within the factor's envelope, or `_cho_solve`."""
        o = self._ordering()
        if o is None:
            return _cho_solve(b, L)
        return envelope_solve(b, L, o["plan"])

    def jacobian(self, sub, x, lam, rho, clamp: bool = True) -> tuple[torch.Tensor, torch.Tensor]:
        """F (B, M) and the dense J (B, M, n) at x (B, n): `sparse_jacobian` made dense."""
        F, Js = self.sparse_jacobian(sub, x, lam, rho, clamp)
        return F, torch.stack([J.to_dense() for J in Js])

    def sparse_jacobian(self, sub, x, lam, rho, clamp: bool = True, primal=None, w=None):
        """F (B, M) and, per variant, J (M, n) as a coalesced sparse COO tensor; clamp and w
        as in `residual`. J has under 1 % nonzeros. primal: None, or per variant None or the
        (BodyPieces, Kinematics) of one variant's evaluation at its x (`trial`'s third
        value, taken with problem.take_variants): a chunk whose variants all have theirs
        takes the body from them instead of computing it again.

        Formed JACOBIAN_CHUNK variants at a time: the compressed Jacobian and the forward
        mode's intermediates grow with B (K x B x M, 540 MB for 64 variants of the paper's
        walk), and a batch's variants are independent, so chunks give each variant the same
        Jacobian with a small working set."""
        B, c = x.shape[0], JACOBIAN_CHUNK
        primal = [None] * B if primal is None else list(primal)
        if B <= c:
            return self._sparse_chunk(sub, x, lam, rho, clamp, _joined(primal), w)
        F, Js = [], []
        for i in range(0, B, c):
            f, j = self._sparse_chunk(sub.select(range(i, min(i + c, B))), x[i:i + c],
                                      lam[i:i + c], rho[i:i + c], clamp,
                                      _joined(primal[i:i + c]),
                                      None if w is None else w[i:i + c])
            F.append(f)
            Js += j
        return torch.cat(F), Js

    def _entry_layout(self, widths: tuple) -> tuple:
        """For raw blocks of these row counts: per block (colour, row), the colour and the
        row within the block of each of its entries of the pattern's row-major layout (a
        block's entries are contiguous in it, the blocks in order); k0, where the
        constraint rows' entries begin (the cost rows come first, so the constraint rows'
        entries are the layout's tail k0:), rc (nnz - k0,) their constraint rows, tol
        (nnz - k0, 1) those rows' tolerances, and idx (2, nnz) the entries' rows and
        columns. Cached per widths, the parts that do not depend on the tolerances per
        structure too (a descent makes a new solver object for every solve)."""
        if widths not in self._layouts:
            key = (id(self.colors), widths)
            hit = _ENTRY_LAYOUTS.get(key)
            if hit is None or hit[0] is not self.colors:
                r, c = self.nz_rows, self.nz_cols
                starts = [sum(widths[:i]) for i in range(len(widths) + 1)]
                bounds = torch.searchsorted(r, torch.tensor(starts, device=r.device)).tolist()
                entries = [(self.colors[c[bounds[i]:bounds[i + 1]]],
                            r[bounds[i]:bounds[i + 1]] - starts[i]) for i in range(len(widths))]
                k0 = bounds[1]
                if len(_ENTRY_LAYOUTS) > 64:
                    _ENTRY_LAYOUTS.clear()
                hit = _ENTRY_LAYOUTS[key] = (self.colors, entries, k0, r[k0:] - widths[0],
                                             torch.stack([r, c]))
            entries, k0, rc, idx = hit[1:]
            self._layouts[widths] = (entries, k0, rc, self.merit.tol.index_select(0, rc)[:, None],
                                     idx)
        return self._layouts[widths]

    def _sparse_chunk(self, sub, x, lam, rho, clamp: bool, primal=None, w=None):
        blocks, Jb = self._compressed_raw(sub, x, lam, rho, primal)
        F, _, keep = self.rows_from_raw(torch.cat(blocks, 1), lam, rho, clamp, w)
        entries, k0, rc, tol, idx = self._entry_layout(tuple(b.shape[1] for b in blocks))
        # the pattern's entries block by block, (nnz, B): J[colour, :, row] of each block
        # (K, B, M_i), as flat offsets into it (torch.take: a quarter of advanced indexing's
        # time, the same values)
        B = x.shape[0]
        vals = torch.cat([
            torch.take(J.contiguous(), (k * (B * J.shape[2]) + m)[:, None]
                       + (torch.arange(B, device=m.device) * J.shape[2])[None, :])
            for J, (k, m) in zip(Jb, entries, strict=True)])
        # the constraint rows' entries scaled by the operations the forward mode through
        # `residual_of` makes per entry (so the same bits)
        v = (vals[k0:] / tol) * rho.sqrt()[None, :]
        if w is not None:
            v = v * w.index_select(1, rc).t()
        if keep is not None:
            v = torch.where(keep.index_select(1, rc).t(), v, torch.zeros_like(v))
        vals = torch.cat([vals[:k0], v])
        M, n = self.pattern.shape
        # (r, c) come from nonzero() of the pattern, sorted row-major without repeats: the
        # tensor is coalesced as built (coalescing would sort the 82k entries again)
        return F, [torch.sparse_coo_tensor(idx, vals[:, b].contiguous(), (M, n),
                                           check_invariants=False, is_coalesced=True)
                   for b in range(x.shape[0])]

    @staticmethod
    def masked_normal(Js, active, F, order=None):
        """J_A^T J_A (n, n) and J_A^T F_A (n,) of the rows where active (M,) bool; order as
        in `weighted_normal`.

        Formed sparse, one variant at a time: an order of magnitude faster than the dense
        product, and a variant's normal equations do not depend on its batch.
        """
        return _LSQ.weighted_normal(Js, active.to(F.dtype), F, order)

    @staticmethod
    def weighted_normal(Js, w, F, order=None):
        """Js (M, n) sparse COO (coalesced), w (M,), F (M,) -> sum_m w_m J_m^T J_m (n, n)
        dense and sum_m w_m F_m J_m^T (n,), over the rows m with w_m != 0. w is a 0/1 mask,
        or +1 / -1 to add and remove rows of a sum formed before (only the rows named are
        touched, so a small change costs little).

        order: (nnz,) long, the permutation that puts Js's entries in column-major order
        (`_LSQ.t_order`, for a Js laid out as the solver's pattern), or None: J^T is then
        laid out by it instead of by a sort of its entries (coalesce), the same tensor
        (level walk: 3 ms of a call's 20).

        J^T W J comes from MKL's sparse product where torch's CPU library exports it
        (`sparse_blas.normal_matrix`, float64 on the CPU: the same bits as torch.sparse.mm,
        10 against 27 ms a call on the level walk's J on one thread), else from
        torch.sparse.mm; J^T W F from torch.sparse.mm either way."""
        ij, v = Js.indices(), Js.values()
        keep = w[ij[0]] != 0
        # the kept entries by index_select of their positions: what boolean indexing
        # gives, in 0.86 of the call's time (level walk, one thread)
        sel = keep.nonzero().squeeze(1)
        idx = ij.index_select(1, sel)
        vals = v.index_select(0, sel)
        JtJ = normal_matrix(idx, vals, w, Js.shape)       # None: torch's product below
        if order is None:
            Jt = torch.sparse_coo_tensor(idx, vals, Js.shape, check_invariants=False,
                                         is_coalesced=True).t().coalesce()
        else:
            o = order.index_select(0, keep.index_select(0, order).nonzero().squeeze(1))
            Jt = torch.sparse_coo_tensor(
                torch.stack([ij[1].index_select(0, o), ij[0].index_select(0, o)]),
                v.index_select(0, o), (Js.shape[1], Js.shape[0]), check_invariants=False,
                is_coalesced=True)
        # (CSR @ CSR of torch 2.13 on the CPU is up to 0.7 of this time, the same bits, but
        # leaks its result's memory, about 2.5 MB a call on the level walk's J: a B = 64
        # sweep's workers reached 11 GB each)
        with warnings.catch_warnings():
            # sparse.mm goes through CSR internally, which announces itself as beta
            warnings.filterwarnings("ignore", message="Sparse CSR tensor support is in beta")
            if JtJ is None:
                Jw = torch.sparse_coo_tensor(idx, vals * w[idx[0]], Js.shape,
                                             check_invariants=False, is_coalesced=True)
                JtJ = torch.sparse.mm(Jt, Jw).to_dense()
            return JtJ, torch.sparse.mm(Jt, (F * w)[:, None])[:, 0]

    @staticmethod
    def active_set_step(Js, F, always, JtJ, g, damp, max_sweeps: int, low_rank: int = 256,
                        Jcsr=None, order=None, factor=None, start=None, sets: list | None = None,
                        solve=None):
        """The minimiser of the damped piecewise-quadratic model
            m(dx) = 0.5 |[F + J dx]_A(dx)|^2 + 0.5 dx^T diag(damp) dx,
        A(dx) = always-active rows and the inequality rows with F + J dx > 0, by semismooth
        Newton sweeps with an exact line search. Unlike the plain Gauss-Newton step, it sees
        an inequality the step would newly violate (a swing foot pushed below the ground
        while the landing foot is pulled down, say).

        m is convex and C1 (strongly convex for damp > 0), and on each active set A it is
        the quadratic q_A whose minimiser (the Newton point) solves
        (J_A^T J_A + damp) dx = -J_A^T F_A. A sweep takes the Newton point of the set
        active at the current dx; m and q_A agree there to first order, so the Newton
        point's direction descends m, and the sweep moves to the minimum of m along it in
        [0, 1] (`_line_min`, exact: m is a piecewise quadratic along a line). The sweeps
        end at a Newton point that keeps its own active set (m's minimiser), or after
        max_sweeps linear solves at the last (and lowest) point. Without the line search
        (full Newton steps) the sweeps are not monotone: on 47 steps of the level walk a
        fifth of them came back more than twice the model's minimum (up to 2e4 times it,
        7 above m(0)), and two mathematically equal ways of solving for the Newton point
        returned steps up to 1e3 apart in m; with it and 20 sweeps, all 47 are within
        1.2e-4 of the minimum (docs/benchmark_notes.md).

        The Newton points come from the first set's Cholesky factor L (A0 = J_0^T J_0 +
        damp) by the Sherman-Morrison-Woodbury identity over the r rows U that differ from
        the first set (signs S: +1 entered, -1 left): with Z = A0^-1 U^T,
            y = A0^-1 g + Z (S F_U),   (S + U Z) w = U y,   dx = -(y - Z w),
        an r x r system. The columns of Z are kept across the sweeps, so a sweep solves
        with L only for the rows that changed for the first time. (The same in triangular
        solves, W = L^-1 U^T, cap S + W^T W, is cheaper but lost the model's minimum by
        orders of magnitude at the small dampings of the level walk's stall, a row leaving
        the set making S + U Z nearly singular.) Past `low_rank` such rows, or where the
        small system fails, the matrix is formed and factorised afresh (the updated normal
        equations, as `weighted_normal` adds and removes rows).

        Js: (M, n) sparse COO J of the unclamped rows (Jcsr: the same as CSR, for the
        products J dx; converted here when not given; order: its entries' column-major
        order, `weighted_normal`); F: (M,) unclamped rows; always:
        (M,) bool; JtJ (n, n), g (n,): the normal equations of the rows active at dx = 0;
        damp: (n,). max_sweeps 1: the plain Gauss-Newton step of the rows active at 0.
        factor: f(JtJ, damp) -> (L, info), the factorisation (`_LSQ.factor`; None:
        `damped_cholesky`); solve: f(b, L) -> (L L^T)^-1 b for its factors (`_LSQ.solve`,
        whose blocked solves hold for `_LSQ.factor`'s factors only: pass the two together;
        None: `_cho_solve`). Returns dx (n,); zeros when the matrix is not positive definite.

        start: None, or (M,) bool, a guess of the minimiser's active set (the set where the
        last step of the same variant ended, `solve_batch_lm`): the first sweep takes the
        Newton point of that set instead of the set active at 0 (the rows where they differ
        by the identity above, in one solve with L), and falls back to the set at 0 where
        that point does not descend m. The sweeps then go on as from any other point, to
        the same minimiser; from a good guess in fewer sweeps. sets: None, or a list that
        gets the active set A(dx) of the returned step appended.
        """
        factor = damped_cholesky if factor is None else factor
        cho = _cho_solve if solve is None else solve
        if Jcsr is None:
            Jcsr = Js.to_sparse_csr()
        base = always | (F > 0)
        L, info = factor(JtJ, damp)
        if info != 0:
            return torch.zeros_like(g)
        y0 = cho(g[:, None], L)[:, 0]                       # A0^-1 g
        step = -y0
        if max_sweeps <= 1:
            if sets is not None:
                sets.append(always | (F + (Jcsr @ step[:, None])[:, 0] > 0))
            return step
        M, n = Js.shape
        pos = torch.full((M,), -1, dtype=torch.long, device=F.device)  # row -> column of Zc
        Uc, Zc = F.new_zeros(0, n), F.new_zeros(n, 0)       # rows of J met, A0^-1 Uc^T
        dx, r, piece = torch.zeros_like(g), F, base         # piece: the set step solves
        guessed = False
        if start is not None and start.shape == base.shape and not bool((start == base).all()):
            rows = (start != base).nonzero().flatten()
            if rows.numel() <= low_rank:
                U = _csr_rows(Jcsr, rows)
                Z = cho(U.t(), L)
                newton = _woodbury_newton(U, Z, start[rows], F[rows], y0)
                if newton is not None:
                    pos[rows] = torch.arange(rows.numel(), device=F.device)
                    Uc, Zc, step, piece, guessed = U, Z, newton, start, True

        def done(dx, r):
            if sets is not None:
                sets.append(always | (r > 0))
            return dx

        for sweep in range(max_sweeps):
            p = step - dx
            Jp = (Jcsr @ p[:, None])[:, 0]
            t = _line_min(r, Jp, dx, p, damp, always)
            if t <= 0.0 and guessed and sweep == 0:
                # the guessed set's Newton point does not descend m: the set at 0's does
                step, piece = -y0, base
                p = step
                Jp = (Jcsr @ p[:, None])[:, 0]
                t = _line_min(r, Jp, dx, p, damp, always)
            if t <= 0.0:
                return done(dx, r)          # no descent left (rounding)
            dx, r = dx + t * p, r + t * Jp
            act = always | (r > 0)
            if t == 1.0 and bool((act == piece).all()):
                return done(dx, r)          # a Newton point on its own active set: m's minimum
            if sweep == max_sweeps - 1:
                break
            piece = act
            rows = (piece != base).nonzero().flatten()
            if rows.numel() <= low_rank:
                fresh = rows[pos[rows] < 0]
                if fresh.numel():
                    Uf = _csr_rows(Jcsr, fresh)                     # (f, n)
                    pos[fresh] = torch.arange(Uc.shape[0], Uc.shape[0] + fresh.numel(),
                                              device=F.device)
                    Uc = torch.cat([Uc, Uf])
                    Zc = torch.cat([Zc, cho(Uf.t(), L)], 1)
                at = pos[rows]
                newton = _woodbury_newton(Uc[at], Zc[:, at], piece[rows], F[rows], y0)
                if newton is not None:
                    step = newton
                    continue
            # many rows changed (or the small system failed): a fresh factorisation
            dJtJ, dg = _LSQ.weighted_normal(Js, piece.to(F.dtype) - base.to(F.dtype), F,
                                            order)
            JtJ, g, base = JtJ + dJtJ, g + dg, piece
            L, info = factor(JtJ, damp)
            if info != 0:
                return done(dx, r)
            y0 = cho(g[:, None], L)[:, 0]
            step = -y0
            pos.fill_(-1)
            Uc, Zc = F.new_zeros(0, n), F.new_zeros(n, 0)
        return done(dx, r)


def _woodbury_newton(U: torch.Tensor, Z: torch.Tensor, entered: torch.Tensor,
                     F_U: torch.Tensor, y0: torch.Tensor) -> torch.Tensor | None:
    """The Newton point of an active set that differs from the factorised one A0 in the
    rows U (r, n) of J, by the Sherman-Morrison-Woodbury identity (`_LSQ.active_set_step`):
    Z (n, r) = A0^-1 U^T, entered (r,) bool (True: the row entered the set, False: it
    left), F_U (r,) the rows' values at dx = 0, y0 (n,) = A0^-1 g. Returns dx (n,), or None
    where the r x r system fails or the point is not finite."""
    sign = entered.to(F_U.dtype) * 2 - 1                    # +1 entered, -1 left
    y = y0 + Z @ (sign * F_U)                               # A0^-1 g_A
    cap = torch.diag(sign) + U @ Z                          # diag(s)^-1 = diag(s)
    w, info = torch.linalg.solve_ex(cap, U @ y)
    newton = -(y - Z @ w)
    if int(info) == 0 and bool(torch.isfinite(newton).all()):
        return newton
    return None


def _joined(primal: list):
    """Per-variant bodies (`_LSQ.sparse_jacobian`'s primal) as one of them all, or None when
    any is missing."""
    if not primal or any(p is None for p in primal):
        return None
    if len(primal) == 1:
        return primal[0]
    return tuple(cat_variants([p[i] for p in primal]) for i in range(2))


def _csr_rows(J: torch.Tensor, rows: torch.Tensor) -> torch.Tensor:
    """Rows `rows` (f,) long of the sparse CSR J (M, n) as a dense (f, n) tensor (what
    index_select of the COO J and to_dense give, in a third of the time)."""
    crow, col, val = J.crow_indices(), J.col_indices(), J.values()
    start = crow[rows]
    count = crow[rows + 1] - start
    which = torch.repeat_interleave(torch.arange(rows.numel(), device=J.device), count)
    first = torch.repeat_interleave(count.cumsum(0) - count, count)
    k = start[which] + torch.arange(which.numel(), device=J.device) - first
    out = val.new_zeros(rows.numel(), J.shape[1])
    out[which, col[k]] = val[k]
    return out


def _line_min(r: torch.Tensor, Jp: torch.Tensor, dx: torch.Tensor, p: torch.Tensor,
              damp: torch.Tensor, always: torch.Tensor) -> float:
    """argmin over t in [0, 1] of the convex, C1, piecewise-quadratic
        phi(t) = 0.5 sum_always (r + t Jp)^2 + 0.5 sum_other max(0, r + t Jp)^2
                 + 0.5 sum damp (dx + t p)^2,
    exactly: phi'(t) = a + b t between the breakpoints t_m = -r_m / Jp_m of the other rows
    in (0, 1) (a row enters where its r + t Jp turns positive, leaves where it turns
    negative), continuous and nondecreasing; the minimiser is its first zero, or 1.

    r, Jp: (M,) the rows at dx and their change along p; dx, p, damp: (n,); always: (M,)
    bool. Returns t as a float.
    """
    on = always | (r > 0) | ((r == 0) & (Jp > 0))          # active just after t = 0
    a = (r * Jp * on).sum() + (damp * dx * p).sum()
    b = (Jp * Jp * on).sum() + (damp * p * p).sum()
    tm = -r / torch.where(Jp == 0, torch.ones_like(Jp), Jp)
    ev = ~always & (Jp != 0) & (tm > 0) & (tm < 1)
    if bool(ev.any()):
        te, order = torch.sort(tm[ev])
        re, je = r[ev][order], Jp[ev][order]
        sgn = torch.where(je > 0, 1.0, -1.0).to(r.dtype)            # enters / leaves at te
        A = torch.cat([a[None], a + torch.cumsum(sgn * re * je, 0)])  # segment k ends at
        Bk = torch.cat([b[None], b + torch.cumsum(sgn * je * je, 0)])  # te[k] (1 for the last)
        ends = torch.cat([te, te.new_ones(1)])
        hit = (A + Bk * ends >= 0).nonzero()
        if hit.numel() == 0:
            return 1.0
        a, b = A[int(hit[0, 0])], Bk[int(hit[0, 0])]
    elif float(a + b) < 0:
        return 1.0
    if float(b) <= 0:
        return 1.0 if float(a) < 0 else 0.0
    return float((-a / b).clamp(0.0, 1.0))


def damping_scale(diag: torch.Tensor, viol: torch.Tensor, mode: str = "adaptive",
                  switch: float = 10.0) -> torch.Tensor:
    """(b, n) diagonal D of the LM damping mu D, from diag (b, n) = diag(J^T J) of the
    active rows and viol (b,) = each variant's worst violation / tolerance.

    "marquardt": D = diag(J^T J), floored at 1e-8 of its largest entry so that a variable
        the residuals barely see (an outer knot gap, say) cannot take an unbounded step.
        Scale-free, but the diagonal follows the stiffest rows: the yaw-moment, ZMP and
        friction rows see the joint accelerations (1 / h^2 for segments of h ~ 0.1 s) and
        have Jacobian rows 100 to 1000 times longer than the contact rows', so near
        feasibility the damping of a joint's control points is set by them, and the small
        corrections the contact rows still need (a stance foot tilted by 2 mm, whose fix
        lies along directions with singular values 1e-4 .. 1e-6 of the largest) are damped
        away: the level walk's feasibility phase sat at 1.2 .. 2.4 tolerances for 130 LM
        iterations.
    "geometric": the geometric mean of that and its mean over the variables (Levenberg's
        isotropic damping in the lever-scaled variables): the stiff rows' columns are still
        damped more, by the square root of their excess. It stalls, though, far from
        feasibility on the 0.30 incline (16 tolerances of contact height after 13
        iterations, then no progress), where Marquardt's damping finds its way.
    "adaptive" (the default): "marquardt" while a variant's worst violation is above
        `switch` tolerances, "geometric" from there on.
    Measured at d2efe55 on the paper's three walks, feasibility phase, LM iterations to
    feasibility (level / 0.15 / 0.30): marquardt 149 / 177 / 82; geometric 16 / 14 / max_iter;
    adaptive with switch 3: 33 / 81 / 21, 10 and 30: 25 / 51 / 21, 100: 25 / 61 / 19.
    """
    D = diag.clamp(min=1e-8 * diag.max(-1, keepdim=True).values.clamp(min=1e-300))
    if mode == "marquardt":
        return D
    geo = (D * diag.mean(-1, keepdim=True)).sqrt()
    if mode == "geometric":
        return geo
    return torch.where((viol <= switch)[:, None], geo, D)


def gain_damping_update(mu: torch.Tensor, nu: torch.Tensor, run: torch.Tensor,
                        accepted: torch.Tensor, rejected: torch.Tensor, actual: torch.Tensor,
                        predicted: torch.Tensor, run_max: float = 1.0
                        ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Nielsen's LM damping update (Madsen, Nielsen and Tingleff, "Methods for non-linear
    least squares problems", 2004, eq. 3.16 and after), SolverSettings.lm_damping_update
    "gain": an accepted step multiplies the damping by max(1/3, 1 - (2 rho - 1)^3), rho =
    actual / predicted decrease of the sum of squares (rho >= 1: divided by 3; rho = 1/2:
    kept; rho near 0: doubled), floored at 1e-9, and resets nu to 2; each rejection in a
    row multiplies it by nu and doubles nu (2, 4, 8, ...). Rows that are neither keep all
    three. A prediction that is not positive (rounding at a stationary point) counts as
    rho = 1.

    run_max > 1 (SolverSettings.lm_damping_run) lets good steps in a row take the damping
    down as rejections in a row take it up: an accepted step with rho >= 3/4 is further
    divided by run, which then doubles (up to run_max); any other accepted step, and a
    rejection, sets run back to 1. So good steps in a row divide by 3, 6, 12, ... (at rho
    near 1), where Nielsen's update divides by at most 3 a step. run_max = 1 is Nielsen's
    update as published.

    mu, nu, run, actual, predicted: (b,) (the decreases of the sum of squares); accepted,
    rejected: (b,) bool. Returns the new (mu, nu, run).
    """
    pos = predicted > 0
    ratio = torch.where(pos, actual / torch.where(pos, predicted, torch.ones_like(predicted)),
                        torch.ones_like(actual))
    scale = (1 - (2 * ratio - 1) ** 3).clamp(min=1 / 3)
    good = accepted & (ratio >= 0.75)
    scale = torch.where(good, scale / run, scale)
    new_mu = torch.where(accepted, (mu * scale).clamp(min=1e-9),
                         torch.where(rejected, mu * nu, mu))
    new_nu = torch.where(accepted, torch.full_like(nu, 2.0),
                         torch.where(rejected, 2 * nu, nu))
    new_run = torch.where(good, (2 * run).clamp(max=run_max),
                          torch.where(accepted | rejected, torch.ones_like(run), run))
    return new_mu, new_nu, new_run


def cost_tangent_steps(problem, x: torch.Tensor, settings: SolverSettings,
                       lsq: _LSQ | None = None, jacobians: list | None = None,
                       evaluations: list | None = None) -> torch.Tensor:
    """(B, n) steps from x (B, n) that lower each variant's cost and hold its equality
    constraints' linearisation where it is: the descent phase's trial steps
    (api.solve_phases).

    Each step is the minimiser of
        |F_c + J_c dx|^2 + descent_rho |J_e dx|^2 + descent_mu dx^T D dx,
    the Gauss-Newton model of the cost rows (F_c, J_c) with the equality rows' Jacobian
    J_e (normalised by their tolerances) held at its present values, damped lightly by
    descent_mu times the geometric damping scale D (`damping_scale`). It moves along the
    equalities' tangent space; the inequalities are left out of it, and what the step does
    to them, with the second-order violations it leaves (the yaw, ZMP and contact rows are
    curved on the scale of their tolerances), is for the feasibility solve that follows it
    to remove. (The inequalities in the model too, by the active-set sweeps, gave the
    paper's three walks to the bit: the same steps.) problem: the full problem (with its cost). Computed per variant, so a
    step does not depend on the batch; a zero step where the factorisation fails.

    jacobians: None, or per variant None or (J, rho, cost_scale) as in
    SolveResult.jacobians: the Jacobian of the feasibility solve that reached x, formed at
    its last iterate before x (a chord). The step then takes its cost and equality rows,
    rescaled to this step's weights (the cost rows by sqrt(cost_scale / settings
    .cost_scale), the equalities by sqrt(descent_rho / rho)), with F_c at x from one
    evaluation, instead of a Jacobian at x. A variant without one gets its Jacobian at x.
    evaluations: None, or per variant None or its evaluation at x (a one-variant Evaluation,
    SolveResult.at_x of the feasibility solve that reached x): the rows at x of the
    variants with a chord come from those instead of that evaluation, where each has one.
    """
    s = settings
    lsq = lsq or _LSQ(problem, s)
    B = x.shape[0]
    jacobians = [None] * B if jacobians is None else list(jacobians)
    with torch.no_grad():
        rho = torch.full((B,), s.descent_rho, dtype=x.dtype, device=x.device)
        fresh = [b for b in range(B) if jacobians[b] is None]
        chord = [b for b in range(B) if jacobians[b] is not None]
        Fu, Js = [None] * B, [None] * B
        # zero multipliers, one column broadcast over the rows (r + 0 / rho is r)
        for group in (fresh, chord):
            if not group:
                continue
            gi = torch.tensor(group, device=x.device)
            sub = problem if len(group) == B else problem.select(group)
            lam = x.new_zeros(len(group), 1)
            if group is fresh:
                F_g, J_g = lsq.sparse_jacobian(sub, x[gi], lam, rho[gi], clamp=False)
                J_g = [lsq.ordered(_wide(J)) for J in J_g]
            else:
                evs = [None] * len(group) if evaluations is None else \
                    [evaluations[b] for b in group]
                if all(e is not None for e in evs):
                    ev = evs[0] if len(evs) == 1 else cat_evaluations(evs)
                    F_g = lsq.residual_of(sub, ev, lam, rho[gi], clamp=False)
                else:
                    F_g = lsq.residual(sub, x[gi], lam, rho[gi], clamp=False)
                lsq.layout(sub, x[gi], lam, rho[gi])        # the factor's order (cached)
                R = lsq.merit.tol.shape[0]
                nc = F_g.shape[1] - R
                J_g = []
                for b in group:
                    J, rho_J, cs_J = jacobians[b]
                    J_g.append(_rescaled(J, nc, math.sqrt(cs_J / s.cost_scale),
                                         math.sqrt(s.descent_rho / rho_J)))
            for j, b in enumerate(group):
                Fu[b], Js[b] = F_g[j].to(LINEAR_ALGEBRA_DTYPE), J_g[j]
        M = Fu[0].shape[0]
        R = lsq.merit.tol.shape[0]
        nc = M - R
        always = lsq.always_active(M)
        steps = []
        for b in range(B):
            Ft = torch.cat([Fu[b][:nc], torch.zeros_like(Fu[b][nc:])])  # the equalities held
            JtJ, g = lsq.masked_normal(Js[b], always, Ft, lsq.lm_order)
            D = damping_scale(JtJ.diagonal()[None], torch.zeros(1, dtype=JtJ.dtype,
                                                                device=x.device),
                              "geometric")[0]
            L, info = lsq.factor(JtJ, s.descent_mu * D)
            steps.append(-lsq.solve(g[:, None], L)[:, 0] if info == 0
                         else torch.zeros_like(g))
        return lsq.to_x(torch.stack(steps)).to(x.dtype)


def _rescaled(J: torch.Tensor, n_cost: int, cost: float, constraints: float) -> torch.Tensor:
    """A sparse COO J (M, n) of the LM's rows formed at other weights, its first n_cost rows
    (the cost rows) times `cost` and the rest (the constraint rows) times `constraints`:
    e.g. sqrt(cost_scale_J / cost_scale) and sqrt(rho / rho_J) to the weights of a solve
    at cost_scale and rho (`cost_tangent_steps`, `solve_batch_lm`'s jacobians)."""
    M = J.shape[0]
    scale = torch.cat([torch.full((n_cost,), cost, dtype=J.dtype, device=J.device),
                       torch.full((M - n_cost,), constraints, dtype=J.dtype, device=J.device)])
    return torch.sparse_coo_tensor(J.indices(), J.values() * scale[J.indices()[0]], J.shape,
                                   check_invariants=False, is_coalesced=True)


def row_weights(J: torch.Tensor, rho: float, n_cost: int, scale: float) -> torch.Tensor:
    """(R,) weights of the constraint rows of one variant's LM least squares (SolverSettings
    .lm_row_scale): w_i = min(1, sqrt(scale / |dr_i/dx|_inf)), with r_i the row's residual
    over its tolerance; 1 for a row whose derivative is zero.

    J: (M, n) sparse COO, the Jacobian of F = [cost rows, sqrt(rho) (r + lambda / rho)]
    without weights (its first n_cost rows are the cost's); rho: the weight it was formed
    with.

    Why: divided by their tolerances, the rows' gradients span orders of magnitude (level
    walk at its guess, inf-norms: the yaw moment's up to 1.3e6, the joint limits' 1.2e5,
    the ZMP's and friction's 4.5e4, the contact rows' under 1e4, and the stage durations'
    6e8 over their 1e-9 s tolerance: weights down to 0.087, 0.29, 0.47 and 0.004), and the
    damping and the least-squares compromise of the stiff rows then hold the soft ones:
    the feasibility phase of the level walk crept from 1.53 to 0.97 tolerances over 27
    iterations at three contact heights, the step that fixes them damped away. Weights
    change the least squares but not its zero set, so a solve without a cost (whose end
    is a zero residual within tolerance) may weight its rows freely; the square root (half
    of full equilibration, in log scale) keeps the stiff rows heavier than the soft ones,
    which full equilibration above scale did not (docs/benchmark_notes.md). With the
    plain step (lm_step "hinge", a clamped first Jacobian) an inequality row inactive
    there has no derivative and keeps weight 1."""
    ij, v = J.indices(), J.values()
    rows = ij[0] >= n_cost
    norm = torch.zeros(J.shape[0] - n_cost, dtype=v.dtype, device=v.device).scatter_reduce_(
        0, ij[0, rows] - n_cost, v[rows].abs(), "amax") / math.sqrt(rho)
    return torch.where(norm > scale, (scale / norm.clamp(min=1e-300)).sqrt(),
                       torch.ones_like(norm))


def _weighted_rows(F: torch.Tensor, J: torch.Tensor, w: torch.Tensor):
    """F (M,) and J (M, n) sparse COO of one variant, formed with weights 1, with their
    constraint rows (the last R) times w (R,): the same values as formed with w."""
    wf = torch.cat([torch.ones(F.shape[0] - w.shape[0], dtype=w.dtype, device=w.device), w])
    ij = J.indices()
    return F * wf, torch.sparse_coo_tensor(ij, J.values() * wf[ij[0]], J.shape,
                                           check_invariants=False, is_coalesced=True)


def _geodesic(lsq, sub, x, v, Fu, Js, always, JtJ, damp, lam, rho, todo, alpha, evals, ii,
              h: float = 0.1, w=None):
    """v + a / 2 with the geodesic acceleration a of the LM step v (Transtrum and Sethna,
    "Improvements to the Levenberg-Marquardt algorithm for nonlinear least-squares
    minimization", 2012): a = -(J^T J + damp)^-1 J^T F_vv, F_vv the second directional
    derivative of the residuals along v, here by the difference between the residuals at
    x + h v and their (clamped) linear model there, over h^2 / 2. Kept where
    2 |a| / |v| <= alpha in the damping's scaled norm, else v alone. One residual evaluation
    per variant of `todo` (counted in evals), and one Cholesky factorisation of the first
    sweep's matrix, which the active-set step has factorised too (an option, off by
    default: not worth threading the factor through for it).

    x, v: (b, n); Fu: (b, M) unclamped rows at x; Js: b sparse (M, n); JtJ (b, n, n) of the
    rows active at x; damp (b, n); w: the constraint rows' weights (b, R) or None.
    Returns (b, n).
    """
    with torch.no_grad():
        Fh = lsq.residual(sub, x + (h * lsq.to_x(v)).to(x.dtype), lam, rho,
                          w=w).to(v.dtype)
    evals[ii] += todo.long()
    out = v.clone()
    for b in range(v.shape[0]):
        if not bool(todo[b]):
            continue
        lin = Fu[b] + h * torch.sparse.mm(Js[b], v[b][:, None])[:, 0]
        lin = torch.where(always | (lin > 0), lin, torch.zeros_like(lin))
        fvv = (2.0 / h ** 2) * (Fh[b] - lin)
        active0 = always | (Fu[b] > 0)
        L, info = lsq.factor(JtJ[b], damp[b])
        if info != 0 or not bool(torch.isfinite(fvv).all()):
            continue
        rhs = torch.sparse.mm(Js[b].t(), (fvv * active0)[:, None])
        a = -lsq.solve(rhs, L)[:, 0]
        sd = damp[b].clamp(min=0).sqrt()
        ratio = 2 * float((sd * a).norm()) / max(float((sd * v[b]).norm()), 1e-300)
        if ratio <= alpha:
            out[b] = v[b] + 0.5 * a
    return out


def solve_batch_lm(problem, x0: torch.Tensor, settings: SolverSettings | None = None,
                   progress=None, keep_jacobians: bool = False,
                   jacobians: list | None = None, cost_cap=None,
                   keep_evaluations: bool = False) -> SolveResult:
    """AL / penalty continuation with a batched Levenberg-Marquardt inner solver.

    Same statuses and result as `solve_batch`; `max_inner` counts LM iterations per
    multiplier update, `max_iter` / `max_evals` the totals per variant (a Jacobian counts
    as one evaluation). keep_jacobians: the result's `jacobians` holds each variant's last
    Jacobian (None for a variant that formed none, or whose rows were weighted,
    SolverSettings.lm_row_scale), which the descent's next tangent step takes
    (`cost_tangent_steps`). jacobians: None, or per variant None or (J, rho, cost_scale)
    as in SolveResult.jacobians, a Jacobian formed near x0 at another weight: that
    variant's first iteration takes it for the Jacobian at x0 (its cost rows rescaled by
    sqrt(cost_scale / settings.cost_scale), its constraint rows by sqrt(rho0 / rho), the
    rows at x0 from the start's evaluation), with that iteration's trials and damping as
    usual, and forms no Jacobian (SolverSettings.descent_restore_chord); ignored in a solve
    whose rows are weighted. cost_cap: None, or (B,) costs: a variant whose accepted step is not yet
    within every tolerance and whose weighted cost there (its cost rows' sum of squares
    times cost_scale) is above its cap stops there, `max_iter` (the descent's
    restorations, SolverSettings.descent_restore_cap). keep_evaluations: the result's
    `at_x` holds each variant's evaluation at its x (a one-variant Evaluation), which the
    descent's next tangent step takes for its rows at x (`cost_tangent_steps`).

    The result's violations and cost come from the evaluations that reached each variant's
    x (its start's, or its last accepted trial's), not from an evaluation of their own: the
    evaluation is pointwise per variant, so they are the values an evaluation at x gives.
    """
    s = settings or SolverSettings()
    t_start = time.perf_counter()
    B, n = x0.shape
    lsq = _LSQ(problem, s)
    merit = lsq.merit
    x = x0.detach().clone()
    with torch.no_grad():
        ev0 = problem.evaluate(x)
        r0 = merit.residuals(ev0)
        # each variant's violations and cost at its iterate, from the evaluation that
        # reached it (this one, then its accepted trials'): the result's
        vio_x, cost_x = problem.violations(ev0), problem.weighted_cost(ev0)
    ev_x = ([ev0] if B == 1 else [take_evaluation(ev0, [b]) for b in range(B)]) \
        if keep_evaluations else None
    viol = merit.normalized_violation(r0)
    st = _State.start(viol, r0.shape[1], s)
    # (B, R) each variant's normalised residuals at its iterate (from its accepted trials),
    # for the outer updates, which then need no evaluation of their own
    r_cur = r0.clone()
    # the constraint rows' weights (s.lm_row_scale, `row_weights`) in a solve without a
    # cost: each variant's from its first Jacobian (W_set), then fixed for the solve
    weighted = s.lm_row_scale > 0 and not problem.has_cost()
    W = torch.ones_like(r0) if weighted else None
    W_set = torch.zeros(B, dtype=torch.bool, device=x0.device)
    vcur = viol.clone()     # (B,) worst violation / tolerance at each variant's iterate
    running = st.running
    mu = torch.full((B,), s.lm_mu_init, dtype=LINEAR_ALGEBRA_DTYPE, device=x0.device)
    nu = torch.full_like(mu, 2.0)   # "gain" damping update: the growth after a rejection
    run = torch.ones_like(mu)       # and the extra divisor of the next good step
    gain = s.lm_damping_update == "gain"
    iters = torch.zeros(B, dtype=torch.long, device=x0.device)
    evals = torch.zeros_like(iters)
    inner = torch.zeros_like(iters)
    log = []
    lam_eff = lambda: st.lam if s.method == "al" else torch.zeros_like(st.lam)  # noqa: E731
    active_set = s.lm_step == "active_set"
    sweeps = s.active_set_sweeps if active_set else 1
    # Jacobian reuse (s.lm_reuse): per variant, its last Jacobian (sparse and CSR), the
    # unclamped rows at its iterate, and whether the next iteration takes a chord step with
    # that Jacobian instead of forming a new one
    reuse = torch.zeros(B, dtype=torch.bool, device=x0.device)
    kept_J: list = [None] * B
    # per variant, the body at its iterate from the trial that reached it (BodyPieces,
    # Kinematics of one variant), for its next Jacobian (the kinematics and the dynamics
    # there, 7 of a Jacobian's 50 ms on the level walk); None where there is none yet
    # (the first from the start's evaluation)
    # (the body and kinematics of ev_x's evaluations, where those are kept)
    at_x: list = [(e.body, e.kin) for e in ev_x] if ev_x is not None else \
        [tuple(take_variants(p, [b]) for p in (ev0.body, ev0.kin)) for b in range(B)]
    last_J: list = [None] * B       # keep_jacobians: (J, rho, cost_scale) per variant
    # a given Jacobian (formed at a nearby point): each such variant's first iteration takes
    # it, rescaled to this solve's row weights, at the rows of x0, for the Jacobian at x0
    # (its trials and damping as with a Jacobian formed there)
    given = torch.zeros(B, dtype=torch.bool, device=x0.device)
    seeded = [b for b in range(B) if jacobians is not None and jacobians[b] is not None]
    if seeded and W is None:
        with torch.no_grad():
            Fu0 = lsq.residual_of(problem, ev0, lam_eff(), st.rho,
                                  clamp=not active_set).to(LINEAR_ALGEBRA_DTYPE)
            lsq.layout(problem, x, lam_eff(), st.rho)
        nc = Fu0.shape[1] - merit.tol.shape[0]
        for b in seeded:
            J, rho_J, cs_J = jacobians[b]
            Jb = _rescaled(J, nc, math.sqrt(cs_J / s.cost_scale),
                           math.sqrt(float(st.rho[b]) / rho_J))
            kept_J[b] = [Jb, None, Fu0[b]]
            given[b] = True
            if keep_jacobians:
                last_J[b] = (Jb, float(st.rho[b]), s.cost_scale)
    del ev0
    # s.lm_warm_set: per variant, the active set where its last active-set step ended
    last_set: list = [None] * B
    while bool(running.any()):
        idx = tuple(int(i) for i in running.nonzero().flatten())
        ii = torch.tensor(idx, device=x0.device)
        sub = merit.sub(idx)
        chord = reuse[ii].clone()       # (len(idx),) this iteration reuses the Jacobian
        skip = chord | given[ii]        # and these form none (a chord or a given one)
        given[ii] = False
        with torch.no_grad():
            # the active-set model linearises every inequality (unclamped rows), the plain
            # one only the rows violated now (clamped rows, all of them in the model); the
            # normal equations per variant, not as one batched matmul: BLAS picks kernels by
            # batch size, and a variant's step must not depend on which others are running
            fresh = tuple(b for b, c in zip(idx, skip.tolist(), strict=True) if not c)
            if fresh:
                fi = torch.tensor(fresh, device=x0.device)
                Fu_f, Js_f = lsq.sparse_jacobian(merit.sub(fresh), x[fi], lam_eff()[fi],
                                                 st.rho[fi], clamp=not active_set,
                                                 primal=[at_x[b] for b in fresh],
                                                 w=None if W is None else W[fi])
                if W is not None:
                    for j, b in enumerate(fresh):
                        if not bool(W_set[b]):  # formed with weights 1: weighted now
                            W[b] = row_weights(Js_f[j], float(st.rho[b]),
                                               Fu_f.shape[1] - W.shape[1], s.lm_row_scale)
                            W_set[b] = True
                            Fu_f[j], Js_f[j] = _weighted_rows(Fu_f[j], Js_f[j], W[b])
                for j, b in enumerate(fresh):
                    kept_J[b] = [lsq.ordered(_wide(Js_f[j])), None,
                                 Fu_f[j].to(LINEAR_ALGEBRA_DTYPE)]
                    if keep_jacobians and W is None:
                        last_J[b] = (kept_J[b][0], float(st.rho[b]), s.cost_scale)
            Fu = torch.stack([kept_J[b][2] for b in idx])
            Js = [kept_J[b][0] for b in idx]
            always = (lsq.always_active(Fu.shape[1]) if active_set
                      else torch.ones(Fu.shape[1], dtype=torch.bool, device=x0.device))
            act = always | (Fu > 0)
            F = Fu * act
            normal = [lsq.masked_normal(J, a, f, lsq.lm_order)
                      for J, a, f in zip(Js, act, Fu, strict=True)]
            # the per-variant matrices go once stacked (64 of n x n are 841 MB); the stack
            # stays, since damping_scale's means over its strided diagonals round as they
            # do. One variant (a chain's, a worker's) needs no copy: the same (1, n, n)
            # layout as a view (13 MB a copy on the paper's walk, about 6 ms an iteration)
            if len(normal) == 1:
                JtJ, g = normal[0][0][None], normal[0][1][None]
            else:
                JtJ = torch.stack([a for a, _ in normal])
                g = torch.stack([b for _, b in normal])
            g = g[..., None]
            del normal
        evals[ii] += (~skip).long()
        # (len(idx), R) their rows' weights, once the first Jacobians have set them
        Wi = None if W is None else W[ii]
        f0 = (F * F).sum(-1)
        D = damping_scale(JtJ.diagonal(dim1=1, dim2=2), vcur[ii], s.lm_damping,
                          s.lm_damping_switch)
        for b in idx:                   # CSR for the sweeps' products J dx
            if kept_J[b][1] is None:
                kept_J[b][1] = kept_J[b][0].to_sparse_csr()
        Jcsr = [kept_J[b][1] for b in idx]
        accepted = torch.zeros(len(idx), dtype=torch.bool, device=x0.device)
        step_small = torch.zeros_like(accepted)
        gave_up = torch.zeros_like(accepted)    # a chord step that failed its one trial
        x_new, f_new, m, v = x[ii].clone(), f0.clone(), mu[ii].clone(), nu[ii].clone()
        u = run[ii].clone()
        c_acc = torch.zeros_like(f0)    # the cost rows' sum of squares at the accepted step
        r_new = None        # (len(idx), R) constraint residuals at each variant's accepted step
        Fu_new = None       # (len(idx), M) unclamped rows there (for a chord step after it)
        for _ in range(16):
            todo = ~accepted & ~gave_up
            if not bool(todo.any()):
                break
            # one sweep of the active-set iteration is the plain Gauss-Newton step
            steps = []
            for b in range(len(idx)):
                if not bool(todo[b]):
                    steps.append(torch.zeros_like(g[b, :, 0]))
                    continue
                sets = [] if active_set and s.lm_warm_set else None
                steps.append(lsq.active_set_step(
                    Js[b], Fu[b], always, JtJ[b], g[b, :, 0], m[b] * D[b], sweeps,
                    Jcsr=Jcsr[b], order=lsq.lm_order, factor=lsq.factor, solve=lsq.solve,
                    start=last_set[idx[b]] if sets is not None else None, sets=sets))
                if sets:
                    last_set[idx[b]] = sets[-1]
            dx = torch.stack(steps)
            if s.lm_geodesic > 0:
                dx = _geodesic(lsq, sub, x[ii], dx, Fu, Js, always, JtJ, m[:, None] * D,
                               lam_eff()[ii], st.rho[ii], todo, s.lm_geodesic, evals, ii,
                               w=Wi)
            # trust region in the (lever-scaled) variables: at most max_step per entry
            big = dx.abs().max(-1, keepdim=True).values
            dx = dx * (s.max_step / big.clamp(min=s.max_step))
            xt = x[ii] + lsq.to_x(dx).to(x.dtype)    # dx in the factor's variable order
            if gain:
                # the decrease of the sum of squares that the step's (undamped) model
                # predicts: |F_A|^2 - |[F + J dx]_A(dx)|^2
                pred = torch.zeros_like(f0)
                for b in range(len(idx)):
                    if bool(todo[b]):
                        rb = Fu[b] + (Jcsr[b] @ dx[b][:, None])[:, 0]
                        pred[b] = f0[b] - (rb * rb * (always | (rb > 0))).sum()
            with torch.no_grad():
                if s.lm_reuse > 0:
                    # the unclamped rows too, for a chord step from this point; clamped
                    # as `residual` clamps them (an unclamped row times 0 or 1)
                    Fut, rt, ev_t = lsq.trial(sub, xt, lam_eff()[ii], st.rho[ii],
                                                clamp=not active_set,
                                                w=Wi)
                    Fut = Fut.to(LINEAR_ALGEBRA_DTYPE)
                    Ft = Fut * (always | (Fut > 0)) if active_set else Fut
                else:
                    Ft, rt, ev_t = lsq.trial(sub, xt, lam_eff()[ii], st.rho[ii],
                                               w=Wi)
                    Ft = Ft.to(LINEAR_ALGEBRA_DTYPE)
            evals[ii] += todo.long()
            ft = (Ft * Ft).sum(-1)
            ok = todo & torch.isfinite(ft) & (ft < f0)
            x_new = torch.where(ok[:, None], xt, x_new)
            r_new = rt if r_new is None else torch.where(ok[:, None], rt, r_new)
            if s.lm_reuse > 0:
                Fu_new = Fut if Fu_new is None else torch.where(ok[:, None], Fut, Fu_new)
            f_new = torch.where(ok, ft, f_new)
            if cost_cap is not None:
                n_c = Ft.shape[1] - merit.tol.shape[0]
                c_acc = torch.where(ok, (Ft[:, :n_c] ** 2).sum(-1), c_acc)
            step_small |= ok & (dx.abs().max(-1).values < 1e-12)
            accepted |= ok
            took = ok.nonzero().flatten().tolist()
            if took:
                with torch.no_grad():
                    vio_t, cost_t = sub.violations(ev_t), sub.weighted_cost(ev_t)
            # (names of their own: this loop sits inside the trials' loop, whose b, k, v are
            # taken)
            for j in took:
                for fam, vf in vio_t.items():
                    vio_x[fam][idx[j]] = vf[j]
                cost_x[idx[j]] = cost_t[j]
                if ev_x is not None:
                    e = ev_t if len(idx) == 1 else take_evaluation(ev_t, [j])
                    ev_x[idx[j]], at_x[idx[j]] = e, (e.body, e.kin)
                else:
                    at_x[idx[j]] = tuple(take_variants(p, [j]) for p in (ev_t.body, ev_t.kin))
            # a chord step gets one trial at the damping it has: if it fails, the next
            # iteration forms a new Jacobian (the damping is the Jacobian's business)
            gave_up |= todo & chord & ~ok
            if gain:
                m, v, u = gain_damping_update(m, v, u, ok, todo & ~chord & ~ok, f0 - ft, pred,
                                              s.lm_damping_run)
            else:
                m = torch.where(ok, (m / 3).clamp(min=1e-9),
                                torch.where(todo & ~chord, m * 4, m))
        if s.lm_reuse > 0:
            nxt = accepted & (f_new <= s.lm_reuse * f0)
            reuse[ii] = nxt
            for j, b in enumerate(idx):
                if bool(nxt[j]):
                    kept_J[b][2] = Fu_new[j]
        mu[ii] = m
        nu[ii] = v
        run[ii] = u
        x[ii] = x_new
        vcur[ii] = torch.where(accepted, merit.normalized_violation(r_new), vcur[ii])
        r_cur[ii] = torch.where(accepted[:, None], r_new, r_cur[ii])
        iters[ii] += 1
        inner[ii] += 1
        rel = (f0 - f_new) / f0.clamp(min=1e-300)
        # an inner solve ends when LM stalls (no decrease even with strong damping), when the
        # decrease becomes negligible, or at max_inner
        done = torch.zeros(B, dtype=torch.bool, device=x0.device)
        done[ii] = ((~accepted) & (m > 1e6)) | (accepted & (rel < 1e-6)) | step_small \
            | (inner[ii] >= s.max_inner)
        # a feasibility solve ends where a step first meets every tolerance (judged on the
        # residuals of that step's trial evaluation, no extra evaluation)
        check = accepted & ~done[ii]
        if bool(check.any()):
            mask = torch.zeros_like(done)
            mask[ii[check]] = True
            done |= merit.feasible_without_cost(x, mask, r_new[check])
        budget = running & ((iters >= s.max_iter) | (evals >= s.max_evals))
        if cost_cap is not None:
            over = torch.zeros_like(done)
            over[ii] = accepted & ~done[ii] & (c_acc * s.cost_scale > cost_cap[ii])
            budget |= over
        if bool((done | budget).any()):
            stop = done | budget
            changed = st.update(merit, x, stop, done, budget, s, r=r_cur[stop])
            inner[changed] = 0
            reuse[changed] = False      # the multipliers or the weight changed F and J
            for b in idx:
                if not bool(running[b]):
                    kept_J[b] = None        # a variant that stopped needs its Jacobian no more
                    at_x[b] = None
        entry = st.log_entry(iters, evals)
        log.append(entry)
        if progress is not None:
            progress(entry)
    res = _result(problem, x, st, iters, evals, t_start, log, at_x=(vio_x, cost_x))
    if keep_jacobians:
        res.jacobians = last_J
    res.at_x = ev_x
    return res


__all__ = ["cost_tangent_steps", "damping_scale", "gain_damping_update", "row_weights",
           "solve_batch_lm"]
