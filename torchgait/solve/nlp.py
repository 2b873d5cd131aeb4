"""One gait variant as a standard nonlinear program, for general-purpose NLP solvers.

    minimise   f(x) = weighted cost(x) / cost_scale
    subject to c_E(x) = 0,  c_I(x) <= 0

x is torchgait's own design vector (GaitProblem.pack / unpack: lever-scaled control points,
durations through their softplus transform), f the cost the batched solver minimises and
c every constraint family's residuals un-aggregated, each divided by its family's
tolerance, so |c_i| <= 1 (or c_i <= 1) is exactly torchgait's feasibility test. Residual
rows that no design variable can move (padding: ZMP edges a stage does not have, contact
rows of points off contact, end velocities held by construction) are dropped; they are
zero at every x.

Derivatives are exact: the gradient of f by reverse-mode autograd, the constraint
Jacobian by forward mode with column compression (columns whose row supports are disjoint
share one tangent; the structural pattern is found once per discretisation from a dense
forward-mode Jacobian), formed as the batched solver forms its own (solve/jacobian.py:
`jacobian="pointwise"`, the default, or "colours" / "direct" with functorch's forward mode
through the whole residual), so that the peers and torchgait pay the same for a Jacobian.
The sparse structure is what IPOPT takes.

This reads only the problem's public surface (select, evaluate, weighted_cost, settings);
the solvers of torchgait do not use it. `solve_ipopt` and `solve_slsqp` run the peers
that scripts/benchmark.py compares against.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
import torch

from ..gait import constraints as C
from .coloring import greedy_coloring
from .jacobian import MODES as JACOBIAN_MODES
from .jacobian import compressed_jacobian

# structural patterns, keyed by what fixes them (see _pattern_key)
_PATTERNS: dict = {}


def _pattern_key(problem) -> tuple:
    s = problem.settings
    return (problem.n_var, problem.N, problem.G, tuple(s.families), s.segments_per_stage,
            s.samples_per_segment, s.static_ends, tuple(problem.plan.stages),
            problem.skel.dtype, str(problem.skel.device))


@dataclass
class Counters:
    """Evaluations made by a peer: objective (with gradient) points and constraint Jacobians."""

    points: int = 0        # distinct x at which f, grad f and c were evaluated
    jacobians: int = 0
    iterations: int = 0
    time_eval: float = 0.0  # s spent in torch (residuals and derivatives)
    extra: dict = field(default_factory=dict)


class GaitNLP:
    """Variant `b` of a GaitProblem as min f(x) s.t. c_E = 0, c_I <= 0 (numpy in, numpy out).

    Attributes: n (variables), m (constraints kept), eq (m,) bool, rows (m,) index of each
    kept row in the full normalised residual vector, family (m,) family name per row,
    jac_rows, jac_cols: (nnz,) the Jacobian's structural nonzeros.
    """

    def __init__(self, problem, b: int = 0, cost_scale: float = 1e-3,
                 jacobian: str = "pointwise"):
        if jacobian not in JACOBIAN_MODES:
            raise ValueError(f"jacobian = {jacobian!r}: allowed "
                             + ", ".join(map(repr, JACOBIAN_MODES)))
        self.P = problem.select([b]) if problem.B > 1 else problem
        self.cost_scale = cost_scale
        self.jacobian_mode = jacobian
        self.dtype, self.device = self.P.skel.dtype, self.P.skel.device
        self.n = self.P.n_var
        self.counters = Counters()
        self._cache_x = None
        self._layout()
        self._structure()

    # ------------------------------------------------------------------ layout
    def _layout(self):
        from ..gait.guess import initial_guess

        x = initial_guess(self.P)
        with torch.no_grad():
            ev = self.P.evaluate(x)
        self.names = list(ev.residuals)
        sizes = [ev.residuals[k].shape[1] for k in self.names]
        self._tol = torch.cat([torch.full((m,), self.P.settings.tol(k), dtype=self.dtype)
                               for k, m in zip(self.names, sizes, strict=True)]).to(self.device)
        self._eq_full = np.concatenate([np.full(m, C.FAMILIES[k].kind == "eq")
                                        for k, m in zip(self.names, sizes, strict=True)])
        self._fam_full = np.concatenate([np.full(m, k, dtype=object)
                                         for k, m in zip(self.names, sizes, strict=True)])

    def _residual_fn(self, problem):
        def fn(z):  # (k, n) -> (k, M_full) normalised residuals
            ev = problem.evaluate(z)
            return torch.cat([ev.residuals[k] for k in self.names], 1) / self._tol
        return fn

    def _structure(self):
        key = _pattern_key(self.P)
        if key not in _PATTERNS:
            # pattern at two perturbed points under a tilted gravity (level gravity would hide
            # entries that a slope variant has), so that no structural entry is missed
            from ..gait.guess import initial_guess

            P = self.P
            tilt = torch.tensor([[0.3, 0.2, 0.0]], dtype=self.dtype, device=self.device)
            Pt = type(P)(P.skel, P.plan, P.gravity + tilt, P.x_init, P.x_final, P.mu, P.d_min,
                         P.y_max, P.settings, lever=P.lever)
            fn = self._residual_fn(Pt)
            x0 = initial_guess(P)[0]
            gen = torch.Generator().manual_seed(0)
            pat = None
            for _ in range(2):
                xp = x0 + 1e-2 * torch.randn(x0.shape, generator=gen, dtype=self.dtype).to(x0)
                with torch.no_grad():
                    J = torch.func.jacfwd(lambda z: fn(z[None])[0])(xp)  # noqa: B023
                pat = (J != 0) if pat is None else pat | (J != 0)
            pat = pat.cpu()
            keep = pat.any(1)
            sub = pat[keep]
            _PATTERNS[key] = (keep, sub, greedy_coloring(sub))
        keep, sub, color = _PATTERNS[key]
        self.rows = keep.nonzero().flatten().numpy()
        self.m = int(keep.sum())
        self.eq = self._eq_full[self.rows]
        self.family = self._fam_full[self.rows]
        self.pattern = sub
        self.colors = color
        self.n_colors = int(color.max()) + 1
        r, c = sub.nonzero(as_tuple=True)
        self.jac_rows, self.jac_cols = r.numpy(), c.numpy()
        self._rows_t = torch.as_tensor(self.rows, device=self.device)
        self._r_t, self._c_t = r.to(self.device), c.to(self.device)
        seeds = torch.zeros(self.n_colors, self.n, dtype=self.dtype)
        seeds[color, torch.arange(self.n)] = 1.0
        self._seeds = seeds.to(self.device)

    # ------------------------------------------------------------------ evaluations
    def _tensor(self, x) -> torch.Tensor:
        return torch.as_tensor(np.asarray(x, dtype=float), dtype=self.dtype,
                               device=self.device)[None]

    def _point(self, x):
        """f, grad f, c at x, cached for the last point."""
        xa = np.asarray(x, dtype=float)
        if self._cache_x is not None and np.array_equal(xa, self._cache_x):
            return self._cache
        t0 = time.perf_counter()
        xt = self._tensor(xa).requires_grad_(True)
        with torch.enable_grad():
            ev = self.P.evaluate(xt)
            f = self.P.weighted_cost(ev)[0] / self.cost_scale
            (g,) = torch.autograd.grad(f, xt)
        with torch.no_grad():
            r = torch.cat([ev.residuals[k] for k in self.names], 1)[0] / self._tol
        self._cache_x = xa.copy()
        self._cache = (float(f.detach()), g[0].detach().cpu().numpy().astype(float),
                       r[self._rows_t].detach().cpu().numpy().astype(float))
        self._jac_cache = None
        self.counters.points += 1
        self.counters.time_eval += time.perf_counter() - t0
        return self._cache

    def objective(self, x) -> float:
        return self._point(x)[0]

    def gradient(self, x) -> np.ndarray:
        return self._point(x)[1]

    def constraints(self, x) -> np.ndarray:
        """(m,) normalised residuals: eq rows = 0, ineq rows <= 0 at a feasible point."""
        return self._point(x)[2]

    def jacobian_values(self, x) -> np.ndarray:
        """(nnz,) dc/dx at (jac_rows, jac_cols)."""
        self._point(x)
        if self._jac_cache is not None:
            return self._jac_cache
        t0 = time.perf_counter()
        xt = self._tensor(x)

        def outer(ev):
            return torch.cat([ev.residuals[k] for k in self.names], 1) / self._tol

        with torch.no_grad():
            _, Jc = compressed_jacobian(self.P, xt, self._seeds, outer, self.jacobian_mode)
            Jc = Jc[:, 0, self._rows_t]                                        # (K, m)
            vals = Jc[self.colors.to(self.device)[self._c_t], self._r_t]
        self._jac_cache = vals.cpu().numpy().astype(float)
        self.counters.jacobians += 1
        self.counters.time_eval += time.perf_counter() - t0
        return self._jac_cache

    def jacobian_dense(self, x) -> np.ndarray:
        """(m, n) dc/dx."""
        J = np.zeros((self.m, self.n))
        J[self.jac_rows, self.jac_cols] = self.jacobian_values(x)
        return J

    def violations(self, x) -> dict:
        """{family: max violation in its unit} at x, by torchgait's own check."""
        with torch.no_grad():
            ev = self.P.evaluate(self._tensor(x))
            return {k: float(v[0]) for k, v in self.P.violations(ev).items()}

    def converged(self, x) -> tuple[bool, float]:
        """(every family within its tolerance, worst violation / tolerance) at x."""
        v = self.violations(x)
        worst = max(v[k] / self.P.settings.tol(k) for k in v)
        return bool(worst <= 1.0), float(worst)


@dataclass
class PeerResult:
    """Outcome of one peer solve of one variant."""

    solver: str
    x: np.ndarray
    wall_time: float
    iterations: int
    points: int          # f + grad f + c evaluations (one point each)
    jacobians: int
    converged: bool      # torchgait's check on the final x
    worst: float         # worst violation / tolerance at the final x
    cost: float          # f(x) * cost_scale: the weighted cost
    message: str
    time_eval: float


def _finish(nlp: GaitNLP, solver, x, t0, it, msg) -> PeerResult:
    wall = time.perf_counter() - t0
    ok, worst = nlp.converged(x)
    return PeerResult(solver, np.asarray(x), wall, int(it), nlp.counters.points,
                      nlp.counters.jacobians, ok, worst, nlp.objective(x) * nlp.cost_scale,
                      str(msg), nlp.counters.time_eval)


def ipopt_available() -> str | None:
    """None if cyipopt imports, else the reason it does not."""
    try:
        import cyipopt  # noqa: F401
    except Exception as e:  # ImportError, or a broken libipopt
        return f"{type(e).__name__}: {e}"
    return None


def solve_ipopt(nlp: GaitNLP, x0, max_iter: int = 3000, max_time: float = 600.0,
                tol: float = 1e-4, print_level: int = 0,
                equality_band: float = 0.5) -> PeerResult:
    """IPOPT (cyipopt) from x0: exact gradient and sparse constraint Jacobian, limited-memory
    (L-BFGS) Hessian of the Lagrangian, constraints as bounds cl <= c <= cu.

    equality_band (in tolerance units, 0 <= band < 1): the equalities enter as
    -band <= c_E <= band, the inequalities as c_I <= 0, and IPOPT's constr_viol_tol is
    1 - band, so that IPOPT's own convergence implies torchgait's test (|c_E| <= 1,
    c_I <= 1). The band is the default because the gait's equalities are redundant (the six
    contact points of one rigid foot, held by height, velocity and drift rows): as strict
    equalities (band 0, constr_viol_tol 1) they outnumber the variables and IPOPT stops at
    once with "too few degrees of freedom"; as ranges they are inequalities to IPOPT.

    Stops at IPOPT's own convergence (tol on the scaled KKT error), max_iter or max_time
    wall seconds; `converged` is torchgait's check on the final x either way.
    """
    import cyipopt

    if not 0.0 <= equality_band < 1.0:
        raise ValueError(f"equality_band = {equality_band!r}; allowed: 0 <= band < 1 "
                         "(tolerance units)")
    m = nlp.m
    cl = np.where(nlp.eq, -equality_band, -1e20)
    cu = np.where(nlp.eq, equality_band, 0.0)
    state = {"it": 0, "t0": time.perf_counter(), "x": np.asarray(x0, dtype=float).copy()}

    class _Fn:
        objective = staticmethod(nlp.objective)
        gradient = staticmethod(nlp.gradient)
        constraints = staticmethod(nlp.constraints)
        jacobian = staticmethod(nlp.jacobian_values)

        @staticmethod
        def jacobianstructure():
            return nlp.jac_rows, nlp.jac_cols

        @staticmethod
        def intermediate(alg_mod, iter_count, *args):
            state["it"] = iter_count
            return time.perf_counter() - state["t0"] < max_time

    prob = cyipopt.Problem(n=nlp.n, m=m, problem_obj=_Fn(), lb=np.full(nlp.n, -1e20),
                           ub=np.full(nlp.n, 1e20), cl=cl, cu=cu)
    for k, v in (("hessian_approximation", "limited-memory"), ("max_iter", int(max_iter)),
                 ("tol", float(tol)), ("constr_viol_tol", 1.0 - equality_band),
                 ("acceptable_iter", 0),
                 ("print_level", int(print_level)), ("sb", "yes"),
                 ("max_cpu_time", float(max_time) * 2)):
        prob.add_option(k, v)
    x, info = prob.solve(state["x"])
    msg = info["status_msg"]
    msg = msg.decode(errors="replace") if isinstance(msg, bytes) else str(msg)
    return _finish(nlp, "ipopt", x, state["t0"], state["it"], msg)


def solve_slsqp(nlp: GaitNLP, x0, max_iter: int = 500, max_time: float = 600.0,
                ftol: float = 1e-8) -> PeerResult:
    """SciPy SLSQP from x0: exact gradient and dense constraint Jacobian (SLSQP is dense),
    equalities c_E = 0 and inequalities -c_I >= 0 (SciPy's sign). Stops at SLSQP's own
    convergence, max_iter, or after max_time wall seconds (checked once per iteration)."""
    from scipy.optimize import minimize

    eq, ineq = np.flatnonzero(nlp.eq), np.flatnonzero(~nlp.eq)
    if len(eq) > nlp.n:
        # SciPy's SLSQP aborts the whole process (not an exception) when its least-squares
        # subproblem has more equality rows than variables; the gait's equalities are
        # redundant (six points of one rigid foot), so this happens on small problems
        return _finish(nlp, "slsqp", np.asarray(x0, dtype=float), time.perf_counter(), 0,
                       f"not run: {len(eq)} equality constraints > {nlp.n} variables "
                       "(SLSQP needs at most as many as variables)")
    cons = [dict(type="eq", fun=lambda x: nlp.constraints(x)[eq],
                 jac=lambda x: nlp.jacobian_dense(x)[eq]),
            dict(type="ineq", fun=lambda x: -nlp.constraints(x)[ineq],
                 jac=lambda x: -nlp.jacobian_dense(x)[ineq])]
    t0 = time.perf_counter()
    state = {"it": 0, "x": np.asarray(x0, dtype=float).copy()}

    def callback(xk):
        state["it"] += 1
        state["x"] = np.asarray(xk).copy()
        if time.perf_counter() - t0 > max_time:
            raise StopIteration

    res = minimize(nlp.objective, state["x"], jac=nlp.gradient, method="SLSQP",
                   constraints=cons, callback=callback,
                   options=dict(maxiter=int(max_iter), ftol=float(ftol)))
    x = res.x if res.x is not None else state["x"]
    msg = res.message if time.perf_counter() - t0 <= max_time else f"time cap {max_time:g} s"
    return _finish(nlp, "slsqp", x, t0, max(state["it"], int(getattr(res, "nit", 0) or 0)), msg)


PEERS = {"ipopt": solve_ipopt, "slsqp": solve_slsqp}


def peer_available(name: str) -> str | None:
    """None if peer `name` can run here, else why not."""
    if name == "ipopt":
        return ipopt_available()
    if name == "slsqp":
        try:
            import scipy.optimize  # noqa: F401
        except Exception as e:
            return f"{type(e).__name__}: {e}"
        return None
    return f"unknown peer {name!r}; allowed {sorted(PEERS)}"


__all__ = ["GaitNLP", "PeerResult", "solve_ipopt", "solve_slsqp", "peer_available", "PEERS",
           "greedy_coloring"]
