"""Quadratic-penalty / augmented-Lagrangian continuation around the batched L-BFGS.

The paper aggregates every constraint into one equality (Eq. 26) for SNOPT. Here
the same residuals enter a merit function per variant:

    L_b(x) = cost_b(x) / cost_scale + sum_i phi(r_i / tol_i; lambda_bi, rho_b)

with each residual divided by its family's tolerance (so one weight schedule
serves metres, m/s, N m and radians alike) and
    equality:    phi = lambda r + rho/2 r^2
    inequality:  phi = (max(0, lambda + rho r)^2 - lambda^2) / (2 rho)      (PHR)
The pure quadratic penalty is the same with lambda = 0. Each variant runs its own
inner L-BFGS until it stalls; then, for that variant only, the multipliers are
updated (augmented Lagrangian) and rho grows if the violation did not shrink
enough; its L-BFGS memory is reset because its objective changed. A variant
stops as `converged` when every family meets its tolerance at the end of an inner
solve, `infeasible` when rho passes rho_max, `max_iter` when its iteration or
evaluation budget runs out, `diverged` when its merit turns non-finite.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import torch

from ..gait import constraints as C
from .jacobian import MODES as JACOBIAN_MODES
from .lbfgs import History, armijo_search

STATUSES = ("converged", "max_iter", "diverged", "infeasible")
LM_DAMPINGS = ("adaptive", "marquardt", "geometric")
LM_FACTORS = ("envelope", "dense")
# SolverSettings.lm_damping_update: the LM damping's update between trial steps
LM_DAMPING_UPDATES = ("gain", "fixed")


@dataclass(frozen=True)
class SolverSettings:
    """Settings of the continuation and of the inner L-BFGS.

    method: "al" (augmented Lagrangian, PHR multipliers) or "penalty" (quadratic penalty).
    inner: the inner solver, "lm" (batched Levenberg-Marquardt on the merit as least
        squares, solve/gauss_newton.py) or "lbfgs" (batched L-BFGS, solve/lbfgs.py).
    kinematic_phase: first solve the kinematic families alone (contacts, toe targets,
        limits, foot collision), then go on from there.
    feasibility_phase: then solve every constraint family with the cost switched off (a
        nonlinear least-squares feasibility problem, which a variant leaves at its first
        iterate that meets every tolerance), then the full problem from there.
    homotopy: inertia scales in [0, 1) solved, in order, before the feasibility phase proper
        (GaitProblem's ProblemSettings.inertia_scale): 0 is the quasi-static walk.
    polish_phase: a variant whose full phase stops short of tolerance (max_iter or
        infeasible) is solved once more without the cost, from where it stopped; the
        polished motion is kept when it meets every tolerance, as `converged` when its cost
        is within polish_cost_rtol of the full phase's (the same local optimum, corrected
        onto the constraints), else as `max_iter` (feasible, not optimal).
    rho_init, rho_growth, rho_max: penalty weight schedule (per variant).
    feas_reduction: rho grows unless the worst violation fell below this fraction of the last.
    max_outer: multiplier / weight updates per variant. max_inner: inner iterations per update
        (LM steps or L-BFGS iterations; L-BFGS needs ~10x the LM budgets).
    max_iter, max_evals: total inner iterations / objective evaluations per variant (and phase).
    history: L-BFGS memory. first_step: infinity-norm of the first step after a reset.
    inner_ftol: an inner solve stops after 3 iterations whose relative decrease is below this.
    inner_gtol: an inner solve stops when |grad L|_inf <= inner_gtol * (1 + |L|).
    cost_scale: the cost is divided by this (the paper's costs are 1e-4 .. 1e-2).
    precondition: scale L-BFGS's initial inverse Hessian by the inverse diagonal of the
        penalty's Gauss-Newton Hessian rho J^T J (estimated per variant with `probes` random
        +-1 probes of the active residuals, refreshed at every multiplier / weight update).
    max_step: largest change of any design variable in one Gauss-Newton step (trust region).
    lm_step: the LM step: "hinge" solves the Gauss-Newton model of the rows violated now;
        "active_set" minimises the piecewise-quadratic model in which every inequality the
        step would violate counts too (semismooth Newton with an exact line search, at most
        active_set_sweeps linear solves per trial step).
    active_set_sweeps: the active-set step's budget of sweeps; past it the step is the
        lowest point of the model its sweeps reached (each sweep descends it). 8 (the
        default) against 20, side by side at B = 64 along chains of slopes: 1717 against
        1732 variant-iterations in 0.70 of the time (medians of three runs each,
        alternating), costs the same in geometric mean (1.04, lower on 36 of the 64); the
        paper's walks and the B = 4 sweep 368 against 301 iterations in the same time, costs
        lower on 5 of the 7 (the 0.15 incline's 9.5e-5 against 7.2e-7 higher;
        docs/benchmark_notes.md).
    lm_jacobian: how the LM Jacobian is formed (solve/jacobian.py): "pointwise" (the
        default; the chain rule through the samples' coordinates, whose body quantities are
        pointwise in time), "colours" (written-out forward mode of the body along each
        colour) or "direct" (functorch's forward mode through the whole residual). Equal to
        rounding; "pointwise" is the fastest.
    lm_factor: how the LM factorises its normal matrices J^T J + damping (solve/envelope.py):
        "envelope" (the default: in the reverse Cuthill-McKee order of J^T J's graph, block
        row by block row within the envelope, about a fifth of the dense factorisation's
        flops on the level walk; on the CPU in float64, else "dense" in that order) or
        "dense" (LAPACK's dense Cholesky in the variables' own order, as before). Equal to
        rounding, which moves a solve's path as any rounding does.
    lm_damping: the LM damping's diagonal scaling (solve/gauss_newton.py `damping_scale`):
        "adaptive" (the default: Marquardt's diag(J^T J) while a variant's worst violation is
        above lm_damping_switch tolerances, then its geometric mean with Levenberg's
        isotropic damping), "marquardt" or "geometric" throughout.
    lm_damping_switch: the violation, in tolerances, below which "adaptive" switches.
    lm_damping_update: how the LM damping moves between trial steps: "gain" (the default:
        Nielsen's update from each accepted step's gain ratio, actual over predicted decrease
        of the sum of squares, and growth by 2, 4, 8, ... over rejections in a row) or
        "fixed" (divided by 3 after every accepted step, multiplied by 4 after a rejection).
    lm_damping_run: with "gain", good steps in a row (gain ratio >= 3/4) divide the damping
        by 3, 6, 12, ..., up to 3 lm_damping_run, as rejections in a row multiply it by 2,
        4, 8, ... (gauss_newton.py `gain_damping_update`); 1 is Nielsen's update, which
        divides by at most 3 a step. After a run of rejections (a step into the
        constraints' curvature) Nielsen's damping came back down by 3x an iteration, and
        the descent's feasibility solves spent most of their iterations there, each step
        short only for its damping (the level walk: 8 iterations at gain ratios near 1
        from a damping of 0.97 back to 1.4e-3). 64 (the default): the benchmark's B = 64
        along chains took 3315 variant-iterations against 3547, 282.1 against 293.7 s and
        223.0 against 243.2 s in two pairs side by side, all converged, the costs lower on
        46 of the 64 (5.8 times lower in geometric mean); the 15 feasibility phases alone
        294 against 298 iterations (docs/benchmark_notes.md).
    lm_row_scale: in the LM solves without a cost (the feasibility phase and the homotopy,
        kinematic and polish phases: a zero residual within tolerance is their end), each
        constraint row of the least squares is weighted by min(1, sqrt(lm_row_scale /
        |dr_i/dx|_inf)), r_i the row's residual over its tolerance, from the variant's first
        Jacobian of the solve (gauss_newton.py `row_weights`): the yaw moment's rows, whose
        gradients reach 1e6, no longer damp away the steps of the contact rows (1e3). The
        feasible set is the same; the convergence test and the multipliers' updates see the
        unweighted residuals. With the yaw bound as one row |Y_D| - Y_max per sample
        (ProblemSettings.yaw_rows "abs"), 1e4 took the feasibility phases of the three
        walks and the 12 sweep variants from 722 to 235 LM iterations in all (from 801 to
        298 on a machine whose rounding drew other paths). With the split yaw rows (the
        default) the stall those weights worked around is gone, and unweighted rows do
        better: 210 against 268 iterations for those 15 phases, and at B = 64 along chains
        of slopes 1847 against 1997 variant-iterations at costs 26 times lower in geometric
        mean. 0 (the default): off, every row as its tolerance scales it. The solves with a
        cost (full phase, descent) are not weighted.
    lm_geodesic: > 0 adds the geodesic acceleration to each LM trial step where its size
        relative to the step is at most this (Transtrum and Sethna's alpha, e.g. 0.75);
        0 (the default) leaves the step as it is.
    lm_reuse: Jacobian reuse (a chord step): a variant whose accepted LM step brought its
        sum of squares to at most this fraction of its value takes its next step with the
        same Jacobian (only its normal equations re-formed at the new residuals), one trial
        at its present damping; a chord step that does not lower the sum of squares, or an
        update of the multipliers or the weight, brings a new Jacobian. 0 (off) forms one
        at every iteration; must be < 1.
    lm_warm_set: each active-set step (lm_step "active_set") starts its sweeps from the
        Newton point of the active set where the variant's previous step in the same solve
        ended (a retry at a larger damping, or the next iteration), instead of from the set
        active at its iterate; the same minimiser of the same model, in fewer sweeps, and
        within the sweeps' budget (active_set_sweeps) closer to it
        (`gauss_newton._LSQ.active_set_step`'s start). Off by default: at B = 64 along
        chains of slopes it took 1706 variant-iterations against 1788 and 0.90 of the
        time, but at costs 1.7 times higher in geometric mean (lower on 29 of the 64), and
        the paper's walks came out no faster (docs/benchmark_notes.md).
    lm_mu_init: the LM damping mu that each solve starts from, per variant (its damping
        is mu D, `gauss_newton.damping_scale`); the damping updates take it from there.
    descent_cycles: the descent phase (api.solve_phases), after the other phases, for the
        variants that are `converged` (not for those that the polish or the feasibility
        phase's motion labels `max_iter`): at most this many cycles of one step along the
        equality constraints' tangent space that lowers the cost (gauss_newton.py
        `cost_tangent_steps`, constraint rows weighted by descent_rho, damping descent_mu)
        and a feasibility solve from there (at most descent_restore_iter iterations); a
        cycle is kept when it ends within every tolerance at a lower cost. A variant stops
        when a kept cycle lowers its cost by less than descent_rtol (relative) or three
        cycles in a row are not kept (each one quarters its step; a kept one doubles it, up
        to the full step). A cycle after a kept one forms its step from the Jacobian of
        the feasibility solve that reached the motion (its last iterate's, a chord; with
        the LM inner solver), not from a new one; a cycle after a miss takes the missed
        step again, shorter (the motion has not moved, so the step is the same). 0: no
        descent phase (the motion is the full phase's: feasible, not optimal). The
        feasibility solve keeps the cost in its merit, divided by descent_restore_cost_scale
        (1000 times lighter than in the full phase by default), so that among the nearby
        feasible motions it lands on a cheap one, and stops at its first iterate within
        every tolerance. With the descent phase on, the full phase runs only for the
        variants that the feasibility phase left short of tolerance, and for those that
        keep no descent cycle (their cost has not been seen otherwise). The restoration's
        budget is ten times larger with the L-BFGS inner solver.
    descent_restore_chord: each feasibility solve of the descent starts from a chord: its
        first LM iteration takes the Jacobian that the cycle's tangent step took (the last
        one of the feasibility solve that reached the motion, rescaled to this solve's
        weights) instead of forming one at the stepped motion, with that iteration's
        trials and damping as usual; later iterations form their own
        (`solve_batch_lm`'s jacobians). A feasibility solve that
        ends after that one iteration forms no Jacobian, and hands the same one on to the
        next cycle. With the LM inner solver only. On by default: at B = 64 along chains
        of slopes it took 0.90 of the time taken without it over four alternating pairs,
        1713 against 1717 variant-iterations (evaluations per variant median 34 against 41), at
        costs 0.57 of the ones without it in geometric mean (lower on 38 of the 64); the
        paper's walks and the B = 4 sweep 0.93 of the time, costs lower on 6 of 7
        (docs/benchmark_notes.md, "The descent's restorations from the chord, on by
        default"). False forms each restoration's first Jacobian at its start.
    descent_restore_mu: the LM damping mu that each feasibility solve of the descent starts
        from (its lm_mu_init; 1e-3, the default, is every LM solve's). A more damped first
        step stays nearer the tangent step's motion and keeps more of its gain: at B = 64
        along chains of slopes 0.1 gave costs 6.6 times lower in geometric mean (median
        1.2e-8 against 1.0e-7, lower on 46 of the 64) in 2799 against 1788
        variant-iterations and 1.34 of the time (docs/benchmark_notes.md; measured with
        descent_restore_chord off, before it became the default). For lower
        costs at more time; `descent_cycles: 4` makes the opposite trade.
    descent_restore_cap: a feasibility solve of the descent stops, and its cycle is a miss,
        at an accepted iterate that is not yet within every tolerance and costs more than
        this times the cost the cycle must beat (the variant's cost before it); 0: off,
        every restoration runs to its end. A restoration that has climbed above that cost
        mostly ends above it (a miss after all); on two chains of the B = 64 sweep, 1
        (the default) took 199 against 214 and 165 against 168 iterations to the same
        costs, bit for bit (docs/benchmark_notes.md; descent_restore_chord off). Must be
        0 or >= 1.
    descent_target: a cost at or below which a variant's descent phase stops (the cost
        `GaitProblem.weighted_cost` gives: summary.json's `cost_weighted`, which is its
        `cost`, the UTP term, under the default weights): a variant whose
        feasible motion already costs that little takes no cycle, and one that gets there
        takes no more; 0 (the default) stops only as descent_rtol, descent_cycles and the
        misses say. On the UTP cost alone a cost C is a mean squared sideways offset of the
        trunk line's top of C / T (T the walk's total time): 1e-6 on a 6.4 s walk is 0.4 mm
        RMS on the paper model's 0.171 m line (pelvis to spine3), a tilt of 0.13 deg RMS.
        A kept cycle lowers the cost by a factor of 1.2 to 7, with no sign of an end (IPOPT
        reaches 1e-12 on the same problems), so without a target the cycle budget decides
        where the descent stops, and its last cycles may all miss: the level walk keeps five
        of its eight (3.5e-5 to 8.4e-7), and with a target of 1e-6 it ends at the same
        motion in 53 iterations instead of 63. A sweep or a dataset that needs near-upright
        gaits, not the last digits, can say so here (docs/benchmark_notes.md has a B = 64
        sweep with and without it).
    feasible_stop: a variant stops at its first iterate that meets every tolerance even
        when the problem has a cost (the descent phase's feasibility solves); without a cost
        it always does.
    """

    method: str = "al"
    inner: str = "lm"
    kinematic_phase: bool = False
    feasibility_phase: bool = True
    homotopy: tuple = ()
    polish_phase: bool = True
    polish_cost_rtol: float = 0.01
    rho_init: float = 10.0
    rho_growth: float = 4.0
    rho_max: float = 1e9
    feas_reduction: float = 0.5
    max_outer: int = 30
    max_inner: int = 20
    max_iter: int = 300
    max_evals: int = 600
    history: int = 30
    first_step: float = 1e-2
    inner_ftol: float = 1e-9
    inner_gtol: float = 1e-7
    cost_scale: float = 1e-3
    precondition: bool = True
    probes: int = 8
    max_step: float = 0.2
    lm_step: str = "active_set"
    active_set_sweeps: int = 8
    lm_jacobian: str = "pointwise"
    lm_factor: str = "envelope"
    lm_damping: str = "adaptive"
    lm_damping_switch: float = 10.0
    lm_damping_update: str = "gain"
    lm_damping_run: float = 64.0
    lm_row_scale: float = 0.0
    lm_geodesic: float = 0.0
    lm_reuse: float = 0.0
    lm_warm_set: bool = False
    lm_mu_init: float = 1e-3
    descent_cycles: int = 8
    descent_rtol: float = 0.01
    descent_rho: float = 10.0
    descent_mu: float = 1e-6
    descent_restore_iter: int = 60
    descent_restore_cost_scale: float = 1.0
    descent_restore_chord: bool = True
    descent_restore_mu: float = 1e-3
    descent_restore_cap: float = 1.0
    descent_target: float = 0.0
    feasible_stop: bool = False

    def __post_init__(self):
        if self.method not in ("al", "penalty"):
            raise ValueError(f"method = {self.method!r}: allowed 'al' or 'penalty'")
        if self.lm_step not in ("hinge", "active_set"):
            raise ValueError(f"lm_step = {self.lm_step!r}: allowed 'hinge' or 'active_set'")
        if not (isinstance(self.active_set_sweeps, int) and self.active_set_sweeps >= 1):
            raise ValueError(f"active_set_sweeps = {self.active_set_sweeps!r}: must be an "
                             "integer >= 1")
        if self.lm_jacobian not in JACOBIAN_MODES:
            raise ValueError(f"lm_jacobian = {self.lm_jacobian!r}: allowed "
                             + ", ".join(map(repr, JACOBIAN_MODES)))
        if self.lm_factor not in LM_FACTORS:
            raise ValueError(f"lm_factor = {self.lm_factor!r}: allowed "
                             + ", ".join(map(repr, LM_FACTORS)))
        if self.lm_damping not in LM_DAMPINGS:
            raise ValueError(f"lm_damping = {self.lm_damping!r}: allowed "
                             + ", ".join(map(repr, LM_DAMPINGS)))
        if self.lm_damping_update not in LM_DAMPING_UPDATES:
            raise ValueError(f"lm_damping_update = {self.lm_damping_update!r}: allowed "
                             + ", ".join(map(repr, LM_DAMPING_UPDATES)))
        if not self.lm_damping_switch > 0:
            raise ValueError(f"lm_damping_switch = {self.lm_damping_switch!r}: must be > 0")
        if not self.lm_damping_run >= 1:
            raise ValueError(f"lm_damping_run = {self.lm_damping_run!r}: must be >= 1 "
                             "(1: Nielsen's update)")
        if not (isinstance(self.descent_cycles, int) and self.descent_cycles >= 0):
            raise ValueError(f"descent_cycles = {self.descent_cycles!r}: must be an integer >= 0"
                             " (0: no descent phase)")
        if not self.descent_restore_iter >= 1:
            raise ValueError(f"descent_restore_iter = {self.descent_restore_iter!r}: must be >= 1")
        for k in ("descent_rtol", "descent_rho", "descent_mu", "descent_restore_cost_scale",
                  "descent_restore_mu", "lm_mu_init"):
            if not getattr(self, k) > 0:
                raise ValueError(f"{k} = {getattr(self, k)!r}: must be > 0")
        if not (self.descent_restore_cap == 0 or self.descent_restore_cap >= 1):
            raise ValueError(f"descent_restore_cap = {self.descent_restore_cap!r}: must be 0 "
                             "(off) or >= 1")
        if not (math.isfinite(self.descent_target) and self.descent_target >= 0):
            raise ValueError(f"descent_target = {self.descent_target!r}: must be a finite "
                             "number >= 0 (0: off)")
        if not (math.isfinite(self.lm_row_scale) and self.lm_row_scale >= 0):
            raise ValueError(f"lm_row_scale = {self.lm_row_scale!r}: must be a finite number "
                             ">= 0 (0: off)")
        if not self.lm_geodesic >= 0:
            raise ValueError(f"lm_geodesic = {self.lm_geodesic!r}: must be >= 0 (0: off)")
        if not 0 <= self.lm_reuse < 1:
            raise ValueError(f"lm_reuse = {self.lm_reuse!r}: must be in [0, 1) (0: off)")
        if self.inner not in ("lm", "lbfgs"):
            raise ValueError(f"inner = {self.inner!r}: allowed 'lm' or 'lbfgs'")
        if not all(0.0 <= h < 1.0 for h in self.homotopy):
            raise ValueError(f"homotopy = {self.homotopy!r}: inertia scales must be in [0, 1)")
        if not self.polish_cost_rtol >= 0:
            raise ValueError(f"polish_cost_rtol = {self.polish_cost_rtol!r}: must be >= 0")
        for k in ("rho_init", "rho_growth", "rho_max", "cost_scale", "first_step"):
            if not getattr(self, k) > 0:
                raise ValueError(f"{k} = {getattr(self, k)!r}: must be > 0")


@dataclass
class SolveResult:
    """Per-variant outcome of a batched solve (B variants).

    x: (B, n) final design vectors. status: B strings from STATUSES. iterations, evaluations,
    outer: (B,) long. rho: (B,) final weights. violation: {family: (B,)} max violation in the
    family's unit at the samples. cost: (B,) weighted cost. wall_time: s for the whole batch.
    log: one dict per iteration (worst normalised violation, running count, ...).
    jacobians: None, or (the LM solver with keep_jacobians) per variant None or
    (J, rho, cost_scale): its last Jacobian, a sparse COO (M, n) in the LM factor's column
    order (`gauss_newton._LSQ.ordered`), with the weight rho and the cost_scale its rows
    were formed with, for the descent's next tangent step (`cost_tangent_steps`).
    at_x: None, or (the LM solver with keep_evaluations) per variant its evaluation at x, a
    one-variant gait.problem.Evaluation, for the same step's rows at x.
    """

    x: torch.Tensor
    status: list
    iterations: torch.Tensor
    evaluations: torch.Tensor
    outer: torch.Tensor
    rho: torch.Tensor
    violation: dict
    cost: torch.Tensor
    wall_time: float
    log: list = field(default_factory=list)
    jacobians: list | None = None
    at_x: list | None = None


class _Merit:
    """Evaluates L_b and its gradient for a subset of variants, nothing shared between rows."""

    def __init__(self, problem, settings: SolverSettings):
        self.problem, self.s = problem, settings
        self._subs = {}
        self.names = None

    def _layout(self, ev):
        names = list(ev.residuals)
        p = self.problem
        tol = torch.cat([torch.full((ev.residuals[k].shape[1],), p.settings.tol(k))
                         for k in names]).to(ev.t)
        eq = torch.cat([torch.full((ev.residuals[k].shape[1],), C.FAMILIES[k].kind == "eq")
                        for k in names]).to(ev.t.device)
        fam = torch.cat([torch.full((ev.residuals[k].shape[1],), i) for i, k in enumerate(names)])
        self.names, self.tol, self.eq, self.fam = names, tol, eq, fam.to(ev.t.device)

    def sub(self, idx: tuple):
        if len(idx) == self.problem.B:
            return self.problem
        if idx not in self._subs:
            if len(self._subs) > 64:
                self._subs.clear()
            self._subs[idx] = self.problem.select(list(idx))
        return self._subs[idx]

    def residuals(self, ev) -> torch.Tensor:
        """(B, R) residuals divided by their tolerances."""
        if self.names is None:
            self._layout(ev)
        return torch.cat([ev.residuals[k] for k in self.names], 1) / self.tol

    def feasible_without_cost(self, x: torch.Tensor, mask: torch.Tensor,
                              r: torch.Tensor | None = None) -> torch.Tensor:
        """(B,) bool: the variants of mask (B,) that meet every tolerance at x (B, n), when the
        problem has no cost term (a feasibility solve); all False when it has one.

        r: (M, R) normalised residuals at x of mask's M variants (in index order), when the
        caller has them (the LM solver's accepted trial steps); else they are evaluated.
        Without a cost nothing is left to minimise once every tolerance is met, so a
        feasibility solve ends there, not at the end of its inner solve (max_inner more
        iterations that only shave the residuals further).
        """
        out = torch.zeros_like(mask)
        if (self.problem.settings.cost_weights and not self.s.feasible_stop) \
                or not bool(mask.any()):
            return out
        if r is None:
            v, _, ii = self.violation_at(x, mask)
        else:
            v, ii = self.normalized_violation(r), mask.nonzero().flatten()
        out[ii] = v <= 1.0
        return out

    def normalized_violation(self, r: torch.Tensor) -> torch.Tensor:
        """(B, R) normalised residuals -> (B,) worst violation / tolerance."""
        v = torch.where(self.eq, r.abs(), r.clamp(min=0))
        return v.max(-1).values

    def merit(self, sub, ev, r, lam, rho):
        """(B,) merit of the rows of sub-problem `sub`."""
        s = self.s
        cost = sub.weighted_cost(ev) / s.cost_scale
        rho_ = rho[:, None]
        if s.method == "penalty":
            lam = torch.zeros_like(r)
        eq = self.eq
        pen_eq = lam * r + 0.5 * rho_ * r * r
        pen_in = (torch.clamp(lam + rho_ * r, min=0) ** 2 - lam * lam) / (2 * rho_)
        return cost + torch.where(eq, pen_eq, pen_in).sum(-1)

    def __call__(self, x, mask, lam, rho):
        """f (B,), g (B, n) for rows where mask; NaN elsewhere."""
        B, n = x.shape
        idx = tuple(int(i) for i in mask.nonzero().flatten())
        f = torch.full((B,), math.nan, dtype=x.dtype, device=x.device)
        g = torch.zeros(B, n, dtype=x.dtype, device=x.device)
        if not idx:
            return f, g
        sub = self.sub(idx)
        ii = torch.tensor(idx, device=x.device)
        xs = x[ii].detach().requires_grad_(True)
        with torch.enable_grad():
            ev = sub.evaluate(xs)
            r = self.residuals(ev)
            L = self.merit(sub, ev, r, lam[ii], rho[ii])
            (gs,) = torch.autograd.grad(L.sum(), xs)
        f[ii] = L.detach()
        g[ii] = gs
        return f, g

    def gn_diagonal(self, x, mask, lam, rho, probes: int):
        """(B, n) estimate of diag(rho J^T J) over the active residuals, rows where mask.

        Hutchinson-style: for u with iid +-1 entries, E[(J^T u)_j^2] = sum_i J_ij^2.
        """
        B, n = x.shape
        out = torch.ones(B, n, dtype=x.dtype, device=x.device)
        idx = tuple(int(i) for i in mask.nonzero().flatten())
        if not idx:
            return out
        ii = torch.tensor(idx, device=x.device)
        xs = x[ii].detach().requires_grad_(True)
        with torch.enable_grad():
            sub = self.sub(idx)
            ev = sub.evaluate(xs)
            r = self.residuals(ev)
            active = self.eq | (lam[ii] + rho[ii, None] * r > 0)
            rw = r * active.to(r.dtype) * rho[ii, None].sqrt()
            acc = torch.zeros_like(xs)
            # the same probe signs for every variant, so that a variant's preconditioner does
            # not depend on which other variants share its batch
            gen = torch.Generator(device="cpu").manual_seed(0)
            for k in range(probes):
                u = (torch.randint(0, 2, rw.shape[1:], generator=gen) * 2 - 1).to(rw)
                (gk,) = torch.autograd.grad((rw * u).sum(), xs, retain_graph=k < probes - 1)
                acc = acc + gk * gk
        d = acc / probes
        d = d + 1e-6 * d.max(-1, keepdim=True).values + 1e-300
        out[ii] = d
        return out

    def violation_at(self, x, mask):
        """(B,) worst normalised violation and (B, R) residuals at rows where mask."""
        idx = tuple(int(i) for i in mask.nonzero().flatten())
        ii = torch.tensor(idx, device=x.device)
        with torch.no_grad():
            ev = self.sub(idx).evaluate(x[ii])
            r = self.residuals(ev)
        return self.normalized_violation(r), r, ii


@dataclass
class _State:
    """Per-variant continuation state shared by both inner solvers (B variants, R residuals)."""

    status: list
    running: torch.Tensor   # (B,) bool
    lam: torch.Tensor       # (B, R) multipliers
    rho: torch.Tensor       # (B,) penalty weights
    viol: torch.Tensor      # (B,) worst normalised violation at the last update
    v_prev: torch.Tensor    # (B,) the same at the previous update
    outer: torch.Tensor     # (B,) long

    @staticmethod
    def start(viol: torch.Tensor, R: int, s: SolverSettings) -> _State:
        B = viol.shape[0]
        running = torch.isfinite(viol).clone()
        status = ["running" if bool(r) else "diverged" for r in running]
        return _State(status, running, torch.zeros(B, R, dtype=viol.dtype, device=viol.device),
                      torch.full((B,), s.rho_init, dtype=viol.dtype, device=viol.device),
                      viol.clone(), viol.clone(), torch.zeros(B, dtype=torch.long,
                                                              device=viol.device))

    def update(self, merit: _Merit, x: torch.Tensor, mask: torch.Tensor, inner_done: torch.Tensor,
               out_of_budget: torch.Tensor, s: SolverSettings,
               r: torch.Tensor | None = None) -> torch.Tensor:
        """Outer step for the variants in mask (B,): stop, or update lambda / rho.

        A variant converges when every family meets its tolerance at the end of an inner
        solve; otherwise the multipliers move (augmented Lagrangian) and rho grows unless the
        violation fell below feas_reduction of the last one. Returns the (B,) mask of variants
        that go on with a changed objective. r: (M, R) the normalised residuals at x of
        mask's M variants (in index order) where the caller has them (the LM solver's
        accepted trials); else they are evaluated.
        """
        if r is None:
            v, r, ii = merit.violation_at(x, mask)
        else:
            v, ii = merit.normalized_violation(r), mask.nonzero().flatten()
        changed = torch.zeros_like(mask)
        for j, b in enumerate(ii.tolist()):
            vb = float(v[j])
            if not math.isfinite(vb):
                self.status[b], self.running[b] = "diverged", False
            elif vb <= 1.0 and bool(inner_done[b]):
                self.status[b], self.running[b] = "converged", False
            elif bool(out_of_budget[b]):
                self.status[b], self.running[b] = "max_iter", False
            else:
                if s.method == "al":
                    step = self.lam[b] + self.rho[b] * r[j]
                    self.lam[b] = torch.where(merit.eq, step, step.clamp(min=0))
                if vb > s.feas_reduction * float(self.v_prev[b]):
                    self.rho[b] = self.rho[b] * s.rho_growth
                self.v_prev[b] = vb
                self.outer[b] += 1
                if float(self.rho[b]) > s.rho_max:
                    self.status[b], self.running[b] = "infeasible", False
                elif int(self.outer[b]) >= s.max_outer:
                    self.status[b], self.running[b] = "max_iter", False
                else:
                    changed[b] = True
            self.viol[b] = vb
        return changed

    def log_entry(self, iters: torch.Tensor, evals: torch.Tensor) -> dict:
        return {"iteration": int(iters.max()), "running": int(self.running.sum()),
                "worst_violation": float(self.viol.max()), "rho_median": float(self.rho.median()),
                "evaluations": int(evals.max())}


def _result(problem, x, st: _State, iters, evals, t_start, log, at_x=None) -> SolveResult:
    """The SolveResult at x; at_x: None, or (violations, cost) at x as problem.violations and
    problem.weighted_cost give them (from the evaluations that reached x), else from an
    evaluation here."""
    if at_x is not None:
        vio, cost = at_x
    else:
        with torch.no_grad():
            ev = problem.evaluate(x)
            vio = problem.violations(ev)
            cost = problem.weighted_cost(ev)
    return SolveResult(x, st.status, iters, evals, st.outer, st.rho, vio, cost,
                       time.perf_counter() - t_start, log)


def solve_batch(problem, x0: torch.Tensor, settings: SolverSettings | None = None,
                progress=None) -> SolveResult:
    """Minimise every variant's merit from x0 (B, n); returns per-variant results.

    progress: optional callable(dict) called once per iteration with the iteration number,
    the number of running variants, the worst normalised violation, median rho.
    """
    s = settings or SolverSettings()
    t_start = time.perf_counter()
    B, n = x0.shape
    opts = dict(dtype=x0.dtype, device=x0.device)
    merit = _Merit(problem, s)
    all_rows = torch.ones(B, dtype=torch.bool, device=x0.device)
    x = x0.detach().clone()
    viol, r0, _ = merit.violation_at(x, all_rows)
    st = _State.start(viol, r0.shape[1], s)
    f, g = merit(x, all_rows, st.lam, st.rho)
    for b in (~torch.isfinite(f)).nonzero().flatten().tolist():
        st.status[b], st.running[b] = "diverged", False
    hist = History.empty(B, n, s.history, **opts)
    dinv = (1.0 / merit.gn_diagonal(x, all_rows, st.lam, st.rho, s.probes)) \
        if s.precondition else None
    iters = torch.zeros(B, dtype=torch.long, device=x0.device)
    evals = torch.ones(B, dtype=torch.long, device=x0.device)
    inner = torch.zeros_like(iters)
    stall = torch.zeros_like(iters)
    log = []
    running = st.running
    while bool(running.any()):
        pg = g if dinv is None else g * dinv
        gamma0 = s.first_step / pg.abs().max(-1).values.clamp(min=1e-300)
        d = hist.direction(g, gamma0, dinv)
        bad_dir = running & ~((g * d).sum(-1) < 0)
        if bool(bad_dir.any()):  # not a descent direction: drop the memory, use steepest descent
            hist.reset(bad_dir)
            d = torch.where(bad_dir[:, None], -gamma0[:, None] * pg, d)
        x_new, f_new, g_new, _, ok, ne = armijo_search(
            lambda xt, m: merit(xt, m, st.lam, st.rho), x, f, g, d, running)
        evals += ne
        iters += running.long()
        inner += running.long()
        hist.push(x_new - x, g_new - g, ok)
        rel = (f - f_new) / (1 + f.abs())
        stall = torch.where(ok & (rel < s.inner_ftol), stall + 1, torch.where(ok, 0, stall))
        had_memory = hist.valid.any(-1)
        ls_fail = running & ~ok
        hist.reset(ls_fail)
        x, f, g = x_new, f_new, g_new
        gnorm = g.abs().max(-1).values
        inner_done = running & ((inner >= s.max_inner) | (stall >= 3)
                                | (gnorm <= s.inner_gtol * (1 + f.abs()))
                                | (ls_fail & ~had_memory))
        inner_done |= merit.feasible_without_cost(x, running & ~inner_done)
        out_of_budget = running & ((iters >= s.max_iter) | (evals >= s.max_evals))
        if bool((inner_done | out_of_budget).any()):
            reset = st.update(merit, x, inner_done | out_of_budget, inner_done, out_of_budget, s)
            if bool(reset.any()):
                # the variant's objective changed: new memory, preconditioner, merit value
                hist.reset(reset)
                inner[reset] = 0
                stall[reset] = 0
                if dinv is not None:
                    dinv = torch.where(reset[:, None], 1.0 / merit.gn_diagonal(
                        x, reset, st.lam, st.rho, s.probes), dinv)
                f_r, g_r = merit(x, reset, st.lam, st.rho)
                evals += reset.long()
                f = torch.where(reset, f_r, f)
                g = torch.where(reset[:, None], g_r, g)
                for b in (reset & ~torch.isfinite(f)).nonzero().flatten().tolist():
                    st.status[b], st.running[b] = "diverged", False
        entry = st.log_entry(iters, evals)
        log.append(entry)
        if progress is not None:
            progress(entry)
    return _result(problem, x, st, iters, evals, t_start, log)
