"""Batched L-BFGS and AL / penalty continuation on reduced gait problems."""

import math

import pytest
import torch

from torchgait.dynamics import slope_gravity
from torchgait.gait.guess import initial_guess
from torchgait.gait.problem import GaitProblem, ProblemSettings
from torchgait.gait.stepping import make_plan, walk_stages
from torchgait.model import load_skeleton
from torchgait.solve.lbfgs import History, armijo_search
from torchgait.solve.penalty import SolverSettings, _Merit, solve_batch

SMALL = ProblemSettings(segments_per_stage=1, samples_per_segment=2)


@pytest.fixture(scope="module")
def skel():
    return load_skeleton()


def small_problem(skel, slopes=(0.0,), settings=SMALL, x_final=(0.5, 0, 0), n_steps=1):
    plan = make_plan(walk_stages(n_steps))
    return GaitProblem(skel, plan, slope_gravity(list(slopes)), [-0.5, 0, 0], list(x_final),
                       0.45, 0.1, 0.01, settings)


def test_lbfgs_solves_independent_quadratics():
    # B=3 quadratics with very different curvatures: each variant converges on its own
    torch.manual_seed(0)
    B, n = 3, 6
    A = torch.stack([torch.diag(torch.logspace(0, k, n, dtype=torch.float64)) for k in (0, 2, 4)])
    xs = torch.randn(B, n, dtype=torch.float64)

    def fun(x, mask):
        d = x - xs
        f = 0.5 * torch.einsum("bi,bij,bj->b", d, A, d)
        g = torch.einsum("bij,bj->bi", A, d)
        return f, g

    x = torch.zeros(B, n, dtype=torch.float64)
    f, g = fun(x, None)
    h = History.empty(B, n, 10, torch.float64, "cpu")
    active = torch.ones(B, dtype=torch.bool)
    for _ in range(200):
        d = h.direction(g, 1e-2 / g.abs().max(-1).values.clamp(min=1e-300))
        xn, fn, gn, _, ok, _ = armijo_search(fun, x, f, g, d, active)
        h.push(xn - x, gn - g, ok)
        x, f, g = xn, fn, gn
        active = g.abs().max(-1).values > 1e-10
        if not active.any():
            break
    assert (x - xs).abs().max() < 1e-8


def test_merit_gradient_matches_finite_differences(skel):
    P = small_problem(skel, slopes=(0.0, 0.15))
    x = initial_guess(P)
    m = _Merit(P, SolverSettings())
    torch.manual_seed(1)
    viol, r, _ = m.violation_at(x, torch.ones(2, dtype=torch.bool))
    lam = torch.rand_like(r)
    rho = torch.tensor([3.0, 30.0], dtype=torch.float64)
    mask = torch.ones(2, dtype=torch.bool)
    f, g = m(x, mask, lam, rho)
    v = torch.randn_like(x)
    h = 1e-6
    fp, _ = m(x + h * v, mask, lam, rho)
    fm, _ = m(x - h * v, mask, lam, rho)
    fd = (fp - fm) / (2 * h)
    an = (g * v).sum(-1)
    assert torch.allclose(fd, an, rtol=1e-5, atol=1e-6 * an.abs().max())


def test_violation_falls_by_orders_of_magnitude(skel):
    P = small_problem(skel)
    x0 = initial_guess(P)
    m = _Merit(P, SolverSettings())
    v0, _, _ = m.violation_at(x0, torch.ones(1, dtype=torch.bool))
    res = solve_batch(P, x0, SolverSettings(max_evals=400, max_inner=60))
    v1, _, _ = m.violation_at(res.x, torch.ones(1, dtype=torch.bool))
    assert float(v1) < 1e-2 * float(v0)
    assert res.status[0] in ("converged", "max_iter", "infeasible")


def test_batched_equals_alone(skel):
    settings = SolverSettings(max_evals=60, max_inner=20)
    P = small_problem(skel, slopes=(0.0, 0.15))
    x0 = initial_guess(P)
    both = solve_batch(P, x0, settings)
    for b in range(2):
        alone = solve_batch(P.select([b]), x0[b:b + 1], settings)
        assert both.iterations[b] == alone.iterations[0]
        assert (both.x[b] - alone.x[0]).abs().max() < 1e-6


def test_nan_in_one_variant_leaves_others_identical(skel):
    settings = SolverSettings(max_evals=40, max_inner=15)
    P = small_problem(skel, slopes=(0.0, 0.15, 0.3))
    x0 = initial_guess(P)
    ref = solve_batch(P, x0, settings)
    bad = x0.clone()
    bad[1, 5] = math.nan
    res = solve_batch(P, bad, settings)
    assert res.status[1] == "diverged"
    for b in (0, 2):
        assert torch.equal(res.x[b], ref.x[b])
        assert res.status[b] == ref.status[b]


def test_impossible_plan_is_not_converged(skel):
    # the left toe must travel 10 m in one swing within the joint limits: never feasible
    P = small_problem(skel, x_final=(10.0, 0, 0))
    res = solve_batch(P, initial_guess(P), SolverSettings(max_evals=150, max_inner=30,
                                                          rho_max=1e4))
    assert res.status[0] in ("infeasible", "max_iter")
    assert res.violation["toe_target"][0] > 1.0


def test_settings_are_validated():
    with pytest.raises(ValueError, match="method"):
        SolverSettings(method="newton")
    with pytest.raises(ValueError, match="rho_init"):
        SolverSettings(rho_init=0.0)
