"""Batched L-BFGS and AL / penalty continuation on reduced gait problems."""

import math
from dataclasses import replace
from pathlib import Path

import pytest
import torch

from torchgait.dynamics import slope_gravity
from torchgait.gait.guess import initial_guess
from torchgait.gait.problem import GaitProblem, ProblemSettings
from torchgait.gait.stepping import make_plan, walk_stages
from torchgait.model import load_skeleton
from torchgait.solve.gauss_newton import (
    _LSQ,
    _line_min,
    damping_scale,
    gain_damping_update,
    row_weights,
    solve_batch_lm,
)
from torchgait.solve.lbfgs import History, armijo_search
from torchgait.solve.penalty import SolverSettings, _Merit, solve_batch

SMALL = ProblemSettings(segments_per_stage=2, samples_per_segment=1)


@pytest.fixture(scope="module")
def skel():
    return load_skeleton()


def small_problem(skel, slopes=(0.0,), settings=SMALL, x_final=(-0.5, 0, 0), n_steps=1):
    # one step: the right foot swings, the left stays, so LT1 ends where it starts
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


KIN = ProblemSettings(segments_per_stage=6, samples_per_segment=1,
                      families=("contact_height", "contact_slip", "toe_target", "swing_clearance",
                                "joint_limits", "fca", "static_velocity", "static_acceleration"))


@pytest.mark.parametrize("inner", ["lm", "lm_marquardt", "lm_geodesic", "lm_fixed", "lm_warm_set",
                                   "lbfgs"])
def test_violation_falls_by_orders_of_magnitude(skel, inner):
    # the kinematic families of a one-step walk (the solver's first phase); L-BFGS on 4
    # segments per stage, where it takes about 0.7 of its time on 6
    seg = 4 if inner == "lbfgs" else KIN.segments_per_stage
    P = small_problem(skel, settings=replace(KIN, segments_per_stage=seg))
    x0 = initial_guess(P)
    m = _Merit(P, SolverSettings())
    v0, _, _ = m.violation_at(x0, torch.ones(1, dtype=torch.bool))
    if inner.startswith("lm"):
        geo = 0.75 if inner == "lm_geodesic" else 0.0
        damping = "marquardt" if inner == "lm_marquardt" else "adaptive"
        update = "fixed" if inner == "lm_fixed" else "gain"
        res = solve_batch_lm(P, x0, SolverSettings(max_evals=80, max_inner=10,
                                                   lm_geodesic=geo, lm_damping=damping,
                                                   lm_damping_update=update,
                                                   lm_warm_set=inner == "lm_warm_set"))
    else:
        res = solve_batch(P, x0, SolverSettings(max_evals=400, max_inner=60))
    v1, _, _ = m.violation_at(res.x, torch.ones(1, dtype=torch.bool))
    assert float(v1) < 0.05 * float(v0)
    assert float(v1) <= 1.0 and res.status[0] == "converged"
    assert res.status[0] in ("converged", "max_iter", "infeasible")


@pytest.mark.parametrize("inner", ["lm", "lm_active_set", "lm_rows", "lbfgs"])
def test_batched_equals_alone(skel, inner):
    # lm_rows: without a cost, so the constraint rows are weighted (each variant's own weights)
    run = solve_batch if inner == "lbfgs" else solve_batch_lm
    settings = SolverSettings(max_evals=40 if inner == "lbfgs" else 30, max_inner=10,
                              lm_step="hinge" if inner == "lm" else "active_set")
    P = small_problem(skel, slopes=(0.0, 0.15),
                      settings=replace(SMALL, cost_weights={}) if inner == "lm_rows" else SMALL)
    x0 = initial_guess(P)
    both = run(P, x0, settings)
    for b in range(2):
        alone = run(P.select([b]), x0[b:b + 1], settings)
        assert both.iterations[b] == alone.iterations[0]
        assert (both.x[b] - alone.x[0]).abs().max() < 1e-6


@pytest.mark.parametrize("inner", ["lm", "lm_active_set", "lbfgs"])
def test_nan_in_one_variant_leaves_others_identical(skel, inner):
    run = solve_batch if inner == "lbfgs" else solve_batch_lm
    settings = SolverSettings(max_evals=40 if inner == "lbfgs" else 20, max_inner=10,
                              lm_step="active_set" if inner == "lm_active_set" else "hinge")
    P = small_problem(skel, slopes=(0.0, 0.15, 0.3))
    x0 = initial_guess(P)
    ref = run(P, x0, settings)
    bad = x0.clone()
    bad[1, 5] = math.nan
    res = run(P, bad, settings)
    assert res.status[1] == "diverged"
    for b in (0, 2):
        assert torch.equal(res.x[b], ref.x[b])
        assert res.status[b] == ref.status[b]


def test_jacobian_reuse_takes_chord_steps_converges_and_batched_equals_alone(skel, monkeypatch):
    # lm_reuse: an iteration after a strong decrease takes its step with the last Jacobian
    P = small_problem(skel, slopes=(0.0, 0.15), settings=KIN)
    x0 = initial_guess(P)
    formed = []                 # variant-Jacobians formed, call by call
    sparse_jacobian = _LSQ.sparse_jacobian

    def counting(self, sub, x, *a, **k):
        formed.append(x.shape[0])
        return sparse_jacobian(self, sub, x, *a, **k)

    monkeypatch.setattr(_LSQ, "sparse_jacobian", counting)
    s = SolverSettings(max_evals=80, max_inner=10, lm_reuse=0.5)
    ref = solve_batch_lm(P, x0, replace(s, lm_reuse=0.0))
    assert sum(formed) == int(ref.iterations.sum())     # off: one Jacobian per iteration
    formed.clear()
    both = solve_batch_lm(P, x0, s)
    assert sum(formed) < int(both.iterations.sum())     # on: some iterations reuse one
    assert both.status == ["converged", "converged"]
    v, _, _ = _Merit(P, s).violation_at(both.x, torch.ones(2, dtype=torch.bool))
    assert float(v.max()) <= 1.0                        # every tolerance, as without reuse
    for b in range(2):
        alone = solve_batch_lm(P.select([b]), x0[b:b + 1], s)
        assert both.iterations[b] == alone.iterations[0]
        assert (both.x[b] - alone.x[0]).abs().max() < 1e-6


def test_lm_in_float32_factorises_in_float64_and_reaches_the_tolerances(skel, monkeypatch):
    # the residuals and the Jacobian in float32, the normal equations and their Cholesky
    # factors in float64 (J^T J squares J's condition number)
    P = small_problem(skel.to(dtype=torch.float32), slopes=(0.0, 0.15), settings=KIN)
    x0 = initial_guess(P)
    assert x0.dtype == torch.float32
    from torchgait.solve import gauss_newton as gn

    seen = []
    factor = gn._LSQ.factor

    def recording(self, JtJ, damp):
        seen.append((JtJ.dtype, damp.dtype))
        return factor(self, JtJ, damp)

    monkeypatch.setattr(gn._LSQ, "factor", recording)
    res = solve_batch_lm(P, x0, SolverSettings(max_evals=80, max_inner=10))
    assert seen and set(seen) == {(torch.float64, torch.float64)}
    assert res.x.dtype == torch.float32 and res.status == ["converged", "converged"]
    v, _, _ = _Merit(P, SolverSettings()).violation_at(res.x, torch.ones(2, dtype=torch.bool))
    assert float(v.max()) <= 1.0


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
    with pytest.raises(ValueError, match="lm_step"):
        SolverSettings(lm_step="newton")
    with pytest.raises(ValueError, match="active_set_sweeps = 0: must be an integer >= 1"):
        SolverSettings(active_set_sweeps=0)
    with pytest.raises(ValueError, match="active_set_sweeps = 2.5: must be an integer >= 1"):
        SolverSettings(active_set_sweeps=2.5)
    with pytest.raises(ValueError, match="lm_jacobian = 'reverse'"):
        SolverSettings(lm_jacobian="reverse")
    with pytest.raises(ValueError, match="lm_row_scale = -1.0: must be a finite number >= 0"):
        SolverSettings(lm_row_scale=-1.0)
    with pytest.raises(ValueError, match="lm_geodesic = -0.5: must be >= 0"):
        SolverSettings(lm_geodesic=-0.5)
    with pytest.raises(ValueError, match="lm_damping = 'levenberg': allowed 'adaptive'"):
        SolverSettings(lm_damping="levenberg")
    with pytest.raises(ValueError, match="lm_damping_update = 'nielsen': allowed 'gain', 'fi"):
        SolverSettings(lm_damping_update="nielsen")
    with pytest.raises(ValueError, match="lm_damping_switch = 0.0: must be > 0"):
        SolverSettings(lm_damping_switch=0.0)
    with pytest.raises(ValueError, match="lm_damping_run = 0.5: must be >= 1"):
        SolverSettings(lm_damping_run=0.5)
    with pytest.raises(ValueError, match=r"lm_reuse = 1.0: must be in \[0, 1\)"):
        SolverSettings(lm_reuse=1.0)


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_damping_scale(dtype):
    # two variants, three variables: a stiff column (a joint's control point under the
    # yaw-moment rows), a soft one (contact rows only) and one the residuals barely see
    diag = torch.tensor([[1e12, 1e6, 0.0], [4e8, 1e2, 1e-3]], dtype=dtype)
    viol = torch.tensor([50.0, 2.0], dtype=dtype)
    mq = damping_scale(diag, viol, "marquardt")
    floor = 1e-8 * diag.max(-1).values
    assert torch.equal(mq, torch.maximum(diag, floor[:, None]))
    geo = damping_scale(diag, viol, "geometric")
    torch.testing.assert_close(geo, (mq * diag.mean(-1, keepdim=True)).sqrt())
    # the stiff column is still damped more than the soft one, by the square root of
    # Marquardt's ratio
    torch.testing.assert_close(geo[:, 0] / geo[:, 1], (mq[:, 0] / mq[:, 1]).sqrt())
    # adaptive: Marquardt above the switch (variant 0), geometric at or below it (variant 1)
    ad = damping_scale(diag, viol, "adaptive", switch=10.0)
    assert torch.equal(ad[0], mq[0]) and torch.equal(ad[1], geo[1])
    assert torch.equal(damping_scale(diag, viol, "adaptive", switch=100.0), geo)
    assert ad.dtype == dtype and ad.shape == diag.shape


def test_row_weights_scale_the_stiff_rows_by_the_square_root():
    """`row_weights`: min(1, sqrt(scale / |dr_i/dx|_inf)) per constraint row, from a Jacobian
    of F = [cost rows, sqrt(rho) (r + lambda / rho)] (rho divided out, the cost rows left
    out); 1 for a row without derivative."""
    rho = 4.0
    # two cost rows, then four constraint rows whose largest |dr/dx| are 1e6, 1e4, 10, 0
    # (the cost rows' entries are large, and must not count)
    dense = torch.tensor([[5e9, 0.0, 0.0],
                          [0.0, 7e9, 0.0],
                          [-1e6, 3e5, 0.0],
                          [0.0, 2e3, -1e4],
                          [10.0, 0.0, 0.0],
                          [0.0, 0.0, 0.0]], dtype=torch.float64)
    dense[2:] *= math.sqrt(rho)
    w = row_weights(dense.to_sparse(), rho, n_cost=2, scale=1e4)
    torch.testing.assert_close(w, torch.tensor([0.1, 1.0, 1.0, 1.0], dtype=torch.float64),
                               rtol=1e-15, atol=0)
    w = row_weights(dense.to_sparse(), rho, n_cost=2, scale=100.0)
    torch.testing.assert_close(w, torch.tensor([1e-2, 0.1, 1.0, 1.0], dtype=torch.float64),
                               rtol=1e-15, atol=0)
    assert row_weights(dense.float().to_sparse(), rho, 2, 1e4).dtype == torch.float32


def test_row_weights_leave_solves_with_a_cost_alone(skel):
    """The rows are weighted in a solve without a cost only: with the cost (the full phase),
    lm_row_scale changes nothing, to the bit; without it, it changes the path."""
    P = small_problem(skel)
    x0 = initial_guess(P)
    s = SolverSettings(max_iter=8, lm_row_scale=1e4)    # on (the default is 0: off)
    a = solve_batch_lm(P, x0, s)
    b = solve_batch_lm(P, x0, replace(s, lm_row_scale=0.0))
    assert torch.equal(a.x, b.x)
    Pf = small_problem(skel, settings=replace(SMALL, cost_weights={}))
    a = solve_batch_lm(Pf, x0, s)
    b = solve_batch_lm(Pf, x0, replace(s, lm_row_scale=0.0))
    assert not torch.equal(a.x, b.x)


def _feasibility_030(yaw_rows: str):
    """The paper's 0.30 incline (configs/slope_030.yaml) with the yaw bound's rows
    `yaw_rows`: its feasibility problem, the guess and the config's solver settings."""
    from torchgait.api import _phase_problem, build_problem, solver_settings
    from torchgait.config import expand_variants, load_config

    cfg = load_config(Path(__file__).resolve().parents[2] / "configs" / "slope_030.yaml")
    cfg = replace(cfg, discretization=replace(cfg.discretization, yaw_rows=yaw_rows))
    P = build_problem(expand_variants(cfg))
    assert P.settings.yaw_rows == yaw_rows
    return _phase_problem(P, cost_weights={}), initial_guess(P), solver_settings(cfg)


def test_row_weights_halve_the_030_inclines_feasibility_phase_with_abs_yaw_rows():
    """The paper's 0.30 incline, its feasibility phase from the guess, with the yaw bound as
    one row |Y_D| - Y_max per sample (yaw_rows "abs", the formulation these figures were
    measured in): with the rows weighted (lm_row_scale 1e4) it converges in under half the
    LM iterations it takes with the rows as their tolerances scale them (lm_row_scale 0),
    and in at most 30. Measured under five roundings of the same code (two machines,
    MKL_CBWR=COMPATIBLE, ATEN_CPU_CAPABILITY=default, one thread): 19 / 47, 18 / 73, 21 / 74,
    18 / 184, 13 / 32. Over the three walks and the 12 sweep variants, 235 against 722
    iterations in all on one machine and 298 against 801 on the other
    (docs/benchmark_notes.md). The level walk is not the test: its unweighted path took 46
    iterations on the first machine and 16 on the second (14 weighted on both). On small
    problems without that stall the weights do not pay: the one-step walk on three slopes,
    2 or 4 segments per stage, took 103 against 76 and 65 against 29 iterations. With the
    split yaw rows (the default) the stall is gone and so is the weights' gain (below)."""
    Pf, x0, s = _feasibility_030("abs")
    res = solve_batch_lm(Pf, x0, replace(s, lm_row_scale=1e4))
    assert res.status == ["converged"]
    its = int(res.iterations[0])
    assert its <= 30, its
    # unweighted, the phase has not converged in twice as many (its budget, to keep the
    # test short)
    res0 = solve_batch_lm(Pf, x0, replace(s, lm_row_scale=0.0, max_iter=2 * its - 1))
    assert res0.status == ["max_iter"] and int(res0.iterations[0]) == 2 * its - 1, \
        (its, res0.status, res0.iterations)


def test_split_yaw_rows_end_the_030_inclines_feasibility_stall_without_row_weights():
    """The same feasibility phase with the yaw bound as two rows per sample, Y_D - Y_max
    and -Y_D - Y_max (yaw_rows "split", the default), and the rows unweighted: at one and at
    two threads it converges within 80 LM iterations, and in fewer in all than the abs rows
    take (capped at 120 each). A solved walk's yaw moment sits at +Y_max or -Y_max at most
    samples, 10 tolerances apart, so the LM's steps cross Y_D = 0, where the abs row's
    derivative flips sign and its linearisation is wrong; the split rows are linear in Y_D.

    Both paths move with the rounding. Under twelve roundings (the dense and the envelope
    triangular solves, docs/benchmark_notes.md's last section; torch's defaults,
    MKL_CBWR=COMPATIBLE and ATEN_CPU_CAPABILITY=default; one and two threads) the split
    rows took 12 to 52 iterations (median 16), the abs rows 15 to 171 (median 66): fewer
    for the split rows in 11 of the 12 draws, and in all 6 pairs of one and two threads (by
    24 to 195 iterations). One draw is no test of either; this test holds in every pair
    measured, the split rows' bound 28 iterations above the most they took."""
    total = {"split": 0, "abs": 0}
    threads = torch.get_num_threads()
    try:
        for n in (1, 2):
            torch.set_num_threads(n)
            Pf, x0, s = _feasibility_030("split")
            res = solve_batch_lm(Pf, x0, replace(s, lm_row_scale=0.0, max_iter=80))
            assert res.status == ["converged"], (n, res.iterations)
            total["split"] += int(res.iterations[0])
            Pa, xa, sa = _feasibility_030("abs")
            assert torch.equal(xa, x0)          # the same guess: the rows do not move it
            res_abs = solve_batch_lm(Pa, xa, replace(sa, lm_row_scale=0.0, max_iter=120))
            total["abs"] += int(res_abs.iterations[0])
    finally:
        torch.set_num_threads(threads)
    assert total["split"] < total["abs"], total


def test_adaptive_damping_reaches_feasibility_in_fewer_iterations(skel):
    """Every family, no cost (the feasibility phase), on a one-step walk with two segments
    per stage on three slopes: the adaptive damping converges every variant in fewer LM
    iterations than Marquardt's. Iteration counts follow the solver's path, which any change
    of rounding moves: 44 against 82 in all at aa798ac (per variant 17 / 20 / 7 against
    47 / 22 / 13); 85 against 105 (18 / 55 / 12 against 28 / 64 / 13) once the Jacobian's
    body derivatives came in closed form, which changed them by 3e-15 of each row's
    largest entry. If this trips after such a change, re-measure the paper's walks.
    Measured with the dense factorisation (lm_factor "dense"): 73 against 185 at 940325d;
    the envelope factorisation's rounding gives 104 against 111 (60 / 34 / 10 against
    53 / 47 / 11), the first variant's path lengthened by its rounding alone. With the
    constraint rows unweighted (lm_row_scale 0), as when it was written: a claim about
    the damping's scaling of the tolerance-scaled rows. With the damping's runs
    (lm_damping_run 64, the default since 338a0df) 83 against 233 (40 / 33 / 10 against
    138 / 82 / 13), Marquardt's first variant past the old budget of 100; with
    lm_damping_run 1, Nielsen's update, still 73 against 185."""
    P = small_problem(skel, slopes=(0.0, 0.15, 0.3),
                      settings=ProblemSettings(segments_per_stage=2, samples_per_segment=1,
                                               cost_weights={}))
    x0 = initial_guess(P)
    its = {}
    for mode in ("marquardt", "adaptive"):
        res = solve_batch_lm(P, x0, SolverSettings(lm_damping=mode, max_iter=200,
                                                   lm_factor="dense", lm_row_scale=0.0))
        assert res.status == ["converged"] * 3, mode
        its[mode] = res.iterations
    assert int(its["adaptive"].sum()) <= 0.85 * int(its["marquardt"].sum())


@pytest.mark.parametrize("mode", ["pointwise", "colours", "direct"])
@pytest.mark.parametrize("change", [{}, {"inertia_scale": 0.5}, {"utp_top": "shoulders"}],
                         ids=["full", "inertia0.5", "shoulders"])
def test_colored_jacobian_equals_dense(skel, mode, change):
    """Each way of forming the LM's compressed Jacobian (the chain rule through the samples,
    the written-out forward mode along the colours, functorch's forward mode along the
    colours) decompresses to the dense forward-mode Jacobian, with the full dynamics, with
    the inertia scaled (the homotopy's quasi-static steps) and with the UTP line to the
    shoulders (a cost row that averages two frames)."""
    P = small_problem(skel, slopes=(0.0, 0.15), settings=replace(SMALL, **change))
    x = initial_guess(P)
    lsq = _LSQ(P, SolverSettings(lm_jacobian=mode))
    _, r, _ = lsq.merit.violation_at(x, torch.ones(2, dtype=torch.bool))
    torch.manual_seed(0)
    lam = torch.rand_like(r)
    rho = torch.tensor([10.0, 100.0], dtype=torch.float64)
    F, J = lsq.jacobian(P, x, lam, rho)
    assert lsq.n_colors < x.shape[1]
    for b in range(2):
        f = lambda z, b=b: lsq.residual(P.select([b]), z[None], lam[b:b + 1], rho[b:b + 1])[0]  # noqa: E731
        Jd = torch.autograd.functional.jacobian(f, x[b], vectorize=True, strategy="forward-mode")
        torch.testing.assert_close(J[b], Jd, rtol=1e-9, atol=1e-9 * float(Jd.abs().max()))
        torch.testing.assert_close(F[b], f(x[b]))
    # the sparse form: built as coalesced, and it is (the solver's sparse products rely on it)
    _, Js = lsq.sparse_jacobian(P, x, lam, rho)
    for b in range(2):
        C = torch.sparse_coo_tensor(Js[b].indices(), Js[b].values(), Js[b].shape,
                                    check_invariants=True).coalesce()
        assert torch.equal(Js[b].indices(), C.indices())
        assert torch.equal(Js[b].values(), C.values())
        assert torch.equal(Js[b].to_dense(), J[b])


@pytest.mark.parametrize("mode", ["pointwise", "colours", "direct"])
def test_compressed_jacobian_in_float32_follows_float64(mode):
    """Every mode of solve/jacobian.py keeps the dtype it is given: float32 in, float32 out,
    and within float32 rounding of the float64 result."""
    from torchgait.solve.jacobian import compressed_jacobian

    out = {}
    x64 = initial_guess(small_problem(load_skeleton(dtype=torch.float64), slopes=(0.0, 0.15)))
    for dtype in (torch.float64, torch.float32):
        P = small_problem(load_skeleton(dtype=dtype), slopes=(0.0, 0.15))
        x = x64.to(dtype)                   # the same point in both
        seeds = torch.randn(5, x.shape[1], generator=torch.Generator().manual_seed(0),
                            dtype=torch.float64).to(dtype)
        F, Jc = compressed_jacobian(P, x, seeds, lambda ev: torch.cat(
            [v for v in ev.residuals.values()], 1), mode)
        assert F.dtype == Jc.dtype == dtype and Jc.shape == (5, *F.shape)
        out[dtype] = Jc
    ref = out[torch.float64]
    torch.testing.assert_close(out[torch.float32].double(), ref, rtol=1e-3,
                               atol=1e-3 * float(ref.abs().max()))


def test_jacobian_pattern_does_not_depend_on_the_variant_that_finds_it(skel, monkeypatch):
    """The structural pattern (and so the colouring, and every Jacobian value after it) is
    found once per structure, from whichever variant a process meets first; it must be the
    same for a level walk and for a shorter body on an incline. (Found at the guess, it used
    to differ by the entries that vanish in exact arithmetic and by the inequality rows too
    far from their bound to count, which made a variant's solve depend on what the process
    had solved before.)"""
    import importlib

    from torchgait.model.anthropometry import Anthropometry, scale_skeleton

    gn = importlib.import_module("torchgait.solve.gauss_newton")
    monkeypatch.setattr(gn, "STORE_PATTERNS", False)     # found afresh each time, not loaded
    pats = []
    for body, slope in ((skel, 0.0), (scale_skeleton(skel, [Anthropometry(stature=1.55)]), 0.15)):
        P = small_problem(body, slopes=(slope,))
        x = initial_guess(P)
        gn._PATTERNS.clear()
        gn._COLORINGS.clear()
        lsq = _LSQ(P, SolverSettings())
        _, r, _ = lsq.merit.violation_at(x, torch.ones(1, dtype=torch.bool))
        pats.append(lsq._pattern(P, x, torch.zeros_like(r), torch.full((1,), 10.0,
                                                                        dtype=x.dtype)))
    gn._PATTERNS.clear()
    gn._COLORINGS.clear()
    assert int(pats[0].sum()) > 0
    assert torch.equal(pats[0], pats[1])


def test_layout_of_a_structure_is_made_once_and_shared_by_later_solver_objects(skel):
    """Every LM solve and descent step makes its own `_LSQ`; the pattern's entries, their
    column-major order and the colours come from the first one of the structure (cached,
    the same tensors), and are what the pattern gives."""
    P = small_problem(skel)
    x = initial_guess(P)
    lam, rho = torch.zeros(1, 1, dtype=x.dtype), torch.full((1,), 10.0, dtype=x.dtype)
    first, second = _LSQ(P, SolverSettings()), _LSQ(P, SolverSettings())
    first.layout(P, x, lam, rho)
    second.layout(P, x, lam, rho)
    for k in ("pattern", "colors", "nz_rows", "nz_cols", "t_order"):
        assert getattr(second, k) is getattr(first, k), k
    rows, cols = first.pattern.nonzero(as_tuple=True)
    assert torch.equal(first.nz_rows, rows) and torch.equal(first.nz_cols, cols)
    key = first.nz_cols * first.pattern.shape[0] + first.nz_rows
    assert bool((key[first.t_order].diff() > 0).all())      # column-major, each entry once
    assert torch.equal(first.t_order.sort().values, torch.arange(rows.numel()))


def test_pattern_check_finds_a_missing_entry_and_the_pattern_is_the_dense_union(skel,
                                                                                monkeypatch):
    """`pattern_holds` accepts the structural pattern at a new point and rejects it with any
    one entry taken out (the smallest entries of their rows included, and a whole row's);
    and the pattern that `significant_pattern` builds from one dense Jacobian and the
    checks at the other points equals the union of the significant entries of the dense
    Jacobians at all of them."""
    import importlib

    gn = importlib.import_module("torchgait.solve.gauss_newton")
    from torchgait.solve.jacobian import compressed_jacobian

    P = small_problem(skel, slopes=(0.1,))
    x = initial_guess(P)
    lsq = _LSQ(P, SolverSettings())
    _, r, _ = lsq.merit.violation_at(x, torch.ones(1, dtype=torch.bool))
    lam, rho = torch.zeros_like(r), torch.full((1,), 10.0, dtype=x.dtype)
    fun = lambda ev: lsq.residual_of(P, ev, lam, rho, False)  # noqa: E731
    eye = torch.eye(x.shape[1], dtype=x.dtype)
    union = torch.zeros(0)
    for seed in range(gn._PATTERN_POINTS):
        xp = x + gn._PATTERN_NOISE * torch.randn(
            x.shape, generator=torch.Generator().manual_seed(seed), dtype=x.dtype)
        Jp = compressed_jacobian(P, xp, eye, fun)[1][:, 0].t().abs()
        eps = gn._PATTERN_SIGNIFICANT
        sig = (Jp > eps * Jp.amax(1, keepdim=True)) & (Jp > eps * Jp[Jp > 0].median())
        union = sig if union.numel() == 0 else union | sig
    xq = x + gn._PATTERN_NOISE * torch.randn(
        x.shape, generator=torch.Generator().manual_seed(7), dtype=x.dtype)
    assert gn.pattern_holds(P, xq, fun, union, seed=7)
    rr, cc = union.nonzero(as_tuple=True)
    Jq = compressed_jacobian(P, xq, eye, fun)[1][:, 0].t().abs()
    rel = Jq[rr, cc] / Jq.amax(1)[rr]
    order = rel.argsort()
    some = torch.randint(0, len(rr), (5,), generator=torch.Generator().manual_seed(1))
    for i in order[:5].tolist() + some.tolist():
        less = union.clone()
        less[rr[i], cc[i]] = False
        assert not gn.pattern_holds(P, xq, fun, less, seed=7)
    less = union.clone()
    less[rr[order[0]]] = False
    assert not gn.pattern_holds(P, xq, fun, less, seed=7)
    assert torch.equal(gn.significant_pattern(P, x, fun), union)

    # a row that is flat at the first point and not at a later one (a ramp that starts at
    # the first point's value of one coordinate, where that value is the smallest of the
    # points'): the check there must fail, and that point's dense entries join the union
    xs = [x + gn._PATTERN_NOISE * torch.randn(
        x.shape, generator=torch.Generator().manual_seed(k), dtype=x.dtype)
        for k in range(gn._PATTERN_POINTS)]
    qs = torch.stack([P.sample_state(xk)[0][0] for xk in xs])           # (points, N, D)
    lowest = (qs[0] < qs[1:].amin(0)).nonzero()[0].tolist()
    q0 = float(qs[0][tuple(lowest)])

    def ramp(ev):
        extra = torch.relu(ev.q[:, lowest[0], lowest[1]] - q0)[:, None]
        return torch.cat([fun(ev), extra], 1)

    dense = torch.zeros(0)
    for xk in xs:
        Jp = compressed_jacobian(P, xk, eye, ramp)[1][:, 0].t().abs()
        sig = (Jp > eps * Jp.amax(1, keepdim=True)) & (Jp > eps * Jp[Jp > 0].median())
        dense = sig if dense.numel() == 0 else dense | sig
    assert bool(dense[-1].any())
    seen = []
    holds = gn.pattern_holds
    monkeypatch.setattr(gn, "pattern_holds", lambda *a, **k: seen.append(holds(*a, **k))
                        or seen[-1])
    assert torch.equal(gn.significant_pattern(P, x, ramp), dense)
    assert False in seen


def test_kinematic_phase_reaches_millimetres(skel):
    Pk = small_problem(skel, settings=KIN)
    res = solve_batch_lm(Pk, initial_guess(Pk), SolverSettings(max_evals=120, max_inner=15))
    assert res.status[0] == "converged"
    for k, v in res.violation.items():
        assert float(v[0]) <= Pk.settings.tol(k), k


@pytest.mark.parametrize("inner", ["lm", "lbfgs"])
def test_feasibility_solve_stops_at_its_first_feasible_iterate(skel, inner):
    # without a cost a variant is done once it meets every tolerance: one iteration fewer
    # leaves it infeasible (a solver that went on to the end of its inner solve would have
    # been feasible for a while before it stopped)
    # L-BFGS on 4 segments per stage: 154 iterations there against 205 on 6 (8.6 s a solve)
    seg = KIN.segments_per_stage if inner == "lm" else 4
    Pk = small_problem(skel, settings=replace(KIN, cost_weights={}, segments_per_stage=seg))
    x0 = initial_guess(Pk)
    run, kw = (solve_batch_lm, dict(max_evals=120, max_inner=15)) if inner == "lm" \
        else (solve_batch, dict(max_evals=600, max_inner=60))
    res = run(Pk, x0, SolverSettings(**kw))
    assert res.status[0] == "converged"
    k = int(res.iterations[0])
    short = run(Pk, x0, SolverSettings(**kw, max_iter=k - 1))
    assert short.status[0] == "max_iter"
    worst = max(float(v[0]) / Pk.settings.tol(f) for f, v in short.violation.items())
    assert worst > 1.0


def _model(J, F, always, damp, dx):
    """Value and gradient of 0.5 |[F + J dx]_A(dx)|^2 + 0.5 dx^T diag(damp) dx."""
    r = F + J @ dx
    r = torch.where(always | (r > 0), r, torch.zeros_like(r))
    return 0.5 * (r @ r) + 0.5 * (damp * dx) @ dx, J.T @ r + damp * dx


def _random_lsq(seed, n_always, damping):
    """A random sparse least squares (M = 40 rows, n = 12): J (M, n) dense and Js sparse,
    F (M,), always (M,) bool (the first n_always rows), damp (n,)."""
    g = torch.Generator().manual_seed(seed)
    M, n = 40, 12
    J = torch.randn(M, n, generator=g, dtype=torch.float64)
    J = J * (torch.rand(M, n, generator=g, dtype=torch.float64) < 0.3)
    F = torch.randn(M, generator=g, dtype=torch.float64)
    always = torch.arange(M) < n_always
    damp = torch.full((n,), damping, dtype=torch.float64)
    return J, J.to_sparse().coalesce(), F, always, damp


def test_gain_damping_update_follows_the_gain_ratio():
    mu = torch.full((6,), 1e-2, dtype=torch.float64)
    nu = torch.tensor([2.0, 2.0, 8.0, 2.0, 4.0, 2.0], dtype=torch.float64)
    one = torch.ones(6, dtype=torch.float64)
    acc = torch.tensor([True, True, True, False, False, True])
    rej = torch.tensor([False, False, False, True, False, False])
    # gain ratios 1, 1/2, 0, -3, 0.7 and a prediction of 0 (counts as 1)
    actual = torch.tensor([2.0, 1.0, 0.0, -6.0, 1.4, 1e-20], dtype=torch.float64)
    pred = torch.tensor([2.0, 2.0, 2.0, 2.0, 2.0, 0.0], dtype=torch.float64)
    m, v, u = gain_damping_update(mu, nu, one, acc, rej, actual, pred)
    torch.testing.assert_close(m, torch.tensor([1e-2 / 3, 1e-2, 2e-2, 2e-2, 1e-2, 1e-2 / 3],
                                               dtype=torch.float64))
    torch.testing.assert_close(v, torch.tensor([2.0, 2.0, 2.0, 4.0, 4.0, 2.0],
                                               dtype=torch.float64))
    assert torch.equal(u, one)      # run_max 1: Nielsen's update, no runs
    # rejections in a row: x2, x4, x8
    m, v = mu[:1], nu[:1]
    for _ in range(3):
        m, v, _ = gain_damping_update(m, v, one[:1], torch.tensor([False]),
                                      torch.tensor([True]), actual[:1], pred[:1])
    torch.testing.assert_close(m, torch.tensor([1e-2 * 64], dtype=torch.float64))
    # the floor
    m, _, _ = gain_damping_update(torch.tensor([1e-9], dtype=torch.float64), nu[:1], one[:1],
                                  torch.tensor([True]), torch.tensor([False]), actual[:1],
                                  pred[:1])
    assert float(m) == 1e-9


def test_good_steps_in_a_row_take_the_damping_down_faster_up_to_run_max():
    """lm_damping_run: good steps in a row divide by 3, 6, 12, then 3 run_max; a mediocre
    step (gain ratio < 3/4) or a rejection starts the run again at 3."""
    f64 = dict(dtype=torch.float64)
    yes, no = torch.tensor([True]), torch.tensor([False])
    good = (torch.tensor([2.0], **f64), torch.tensor([2.0], **f64))        # gain ratio 1
    fair = (torch.tensor([1.2], **f64), torch.tensor([2.0], **f64))        # 0.6
    m, v, u = torch.tensor([1.0], **f64), torch.tensor([2.0], **f64), torch.ones(1, **f64)
    divisors = []
    for kind in ["good"] * 5 + ["fair", "good", "rejected", "good", "good"]:
        m0 = float(m)
        if kind == "rejected":
            m, v, u = gain_damping_update(m, v, u, no, yes, *good, run_max=8.0)
            continue
        m, v, u = gain_damping_update(m, v, u, yes, no, *(good if kind == "good" else fair),
                                      run_max=8.0)
        divisors.append(round(m0 / float(m), 6))
    fair_div = round(1 / (1 - (2 * 0.6 - 1) ** 3), 6)
    assert divisors == [3, 6, 12, 24, 24, fair_div, 3, 3, 6]
    # a variant that neither accepted nor rejected keeps its run
    _, _, u2 = gain_damping_update(m, v, torch.tensor([4.0], **f64), no, no, *good,
                                   run_max=8.0)
    assert float(u2) == 4.0


def test_active_set_sweeps_descend_the_model_monotonically():
    """With few always-active rows and almost no damping, full semismooth Newton steps are
    not monotone: the Newton point of the set active at the plain Gauss-Newton step lies
    above that step's model value for some of these problems (the case is real, checked
    below). The sweeps' exact line search makes each sweep's point no higher than the
    last: cut off after k sweeps, the step's model value falls with k, never above the
    plain step's, and with enough sweeps it is the model's minimum (zero gradient)."""
    worse_newton = 0
    for seed in range(100):
        J, Js, F, always, damp = _random_lsq(seed, n_always=4, damping=1e-6)
        JtJ, gr = _LSQ.masked_normal(Js, always | (F > 0), F)
        one = _LSQ.active_set_step(Js, F, always, JtJ, gr, damp, max_sweeps=1)
        last = _model(J, F, always, damp, one)[0]
        for k in range(2, 8):
            dk = _LSQ.active_set_step(Js, F, always, JtJ, gr, damp, max_sweeps=k)
            val = _model(J, F, always, damp, dk)[0]
            assert val <= last * (1 + 1e-12) + 1e-15, (seed, k)
            last = val
        dx = _LSQ.active_set_step(Js, F, always, JtJ, gr, damp, max_sweeps=100)
        grad = _model(J, F, always, damp, dx)[1]
        assert grad.abs().max() < 1e-8 * max(1.0, float(F.abs().max())), seed
        # one full Newton step from the plain step, by a fresh solve
        active = always | (F + J @ one > 0)
        A = J[active]
        nt = -torch.linalg.solve(A.T @ A + torch.diag(damp), A.T @ F[active])
        worse_newton += _model(J, F, always, damp, nt)[0] > _model(J, F, always, damp, one)[0]
    assert worse_newton > 0


@pytest.mark.parametrize("seed", range(6))
def test_active_set_step_from_a_guessed_set_reaches_the_same_minimum(seed):
    """`active_set_step`'s start (SolverSettings.lm_warm_set): from the minimiser's own
    active set the first sweep is the minimiser (one linear solve); from a wrong guess
    (every inequality row in, or a random set) the sweeps still reach the model's minimum.
    sets gets the returned step's active set, always | (F + J dx > 0)."""
    J, Js, F, always, damp = _random_lsq(seed, n_always=10, damping=1e-2)
    JtJ, gr = _LSQ.masked_normal(Js, always | (F > 0), F)
    sets: list = []
    cold = _LSQ.active_set_step(Js, F, always, JtJ, gr, damp, max_sweeps=50, sets=sets)
    final = always | (F + J @ cold > 0)
    assert len(sets) == 1 and torch.equal(sets[0], final)
    tol = 1e-9 * max(1.0, float(cold.abs().max()))
    hinge = _LSQ.active_set_step(Js, F, always, JtJ, gr, damp, max_sweeps=1)
    assert (hinge - cold).abs().max() > 1e-6         # the set at 0 is not the minimiser's
    two = _LSQ.active_set_step(Js, F, always, JtJ, gr, damp, max_sweeps=2, start=final)
    torch.testing.assert_close(two, cold, rtol=0, atol=tol)
    g = torch.Generator().manual_seed(50 + seed)
    for guess in (torch.ones_like(always), always | (torch.rand(F.shape, generator=g) < 0.5)):
        dx = _LSQ.active_set_step(Js, F, always, JtJ, gr, damp, max_sweeps=50, start=guess)
        val, grad = _model(J, F, always, damp, dx)
        assert grad.abs().max() < 1e-9, seed
        torch.testing.assert_close(dx, cold, rtol=0,
                                   atol=1e-7 * max(1.0, float(cold.abs().max())))


def test_line_min_finds_the_minimum_along_the_line():
    """`_line_min` against a fine grid of the piecewise quadratic phi(t) on [0, 1]."""
    for seed in range(30):
        J, Js, F, always, damp = _random_lsq(seed, n_always=5, damping=1e-1)
        g = torch.Generator().manual_seed(100 + seed)
        dx = torch.randn(J.shape[1], generator=g, dtype=torch.float64) * 0.3
        p = torch.randn(J.shape[1], generator=g, dtype=torch.float64)
        r, Jp = F + J @ dx, J @ p

        def phi(t, J=J, F=F, always=always, damp=damp, dx=dx, p=p):
            return _model(J, F, always, damp, dx + t * p)[0]

        t = _line_min(r, Jp, dx, p, damp, always)
        assert 0.0 <= t <= 1.0
        # phi on the whole grid at once, as _model forms it per point
        grid = torch.linspace(0, 1, 4001, dtype=torch.float64)
        X = dx + grid[:, None] * p                                   # (4001, n)
        R = F + X @ J.T
        R = torch.where(always | (R > 0), R, torch.zeros_like(R))
        values = 0.5 * (R * R).sum(1) + 0.5 * ((damp * X) * X).sum(1)
        assert abs(float(values[-1]) - float(phi(1.0))) <= 1e-12 * max(1.0, float(phi(1.0)))
        best = float(values.min())
        assert float(phi(t)) <= best + 1e-12 * max(1.0, abs(best)), seed
        # first-order condition: phi'(t) = 0 inside, <= 0 at t = 1, >= 0 at t = 0
        d = float(_model(J, F, always, damp, dx + t * p)[1] @ p)
        if 0 < t < 1:
            assert abs(d) < 1e-9 * max(1.0, float(Jp.norm() ** 2)), (seed, t, d)
        elif t == 1:
            assert d <= 1e-9
        else:
            assert d >= -1e-9


@pytest.mark.parametrize("low_rank", [0, 256])
@pytest.mark.parametrize("seed", range(4))
def test_active_set_step_minimises_the_piecewise_quadratic_model(seed, low_rank):
    """Both ways of solving a sweep (a fresh factorisation, low_rank=0; the first factor with
    the Woodbury identity over the rows that changed) reach the model's minimum."""
    # random sparse least squares with equality rows and inequality rows, some of them
    # inactive at dx = 0 that the plain Gauss-Newton step would push past zero
    J, Js, F, always, damp = _random_lsq(seed, n_always=10, damping=1e-2)
    active0 = always | (F > 0)
    JtJ, gr = _LSQ.masked_normal(Js, active0, F)
    torch.testing.assert_close(JtJ, J[active0].T @ J[active0])
    dx = _LSQ.active_set_step(Js, F, always, JtJ, gr, damp, max_sweeps=50, low_rank=low_rank)
    # more than one sweep was needed (else the low-rank path is not exercised)
    one = _LSQ.active_set_step(Js, F, always, JtJ, gr, damp, max_sweeps=1)
    assert (one - dx).abs().max() > 1e-6
    val, grad = _model(J, F, always, damp, dx)
    # the model is convex and C1: a zero gradient is its minimum
    assert grad.abs().max() < 1e-9
    # a budget of sweeps too small to settle returns the best of its steps: never a model
    # value above the plain step's
    val_one, _ = _model(J, F, always, damp, one)
    for k in range(2, 6):
        dk = _LSQ.active_set_step(Js, F, always, JtJ, gr, damp, max_sweeps=k, low_rank=low_rank)
        assert _model(J, F, always, damp, dk)[0] <= val_one + 1e-12
    # the Gauss-Newton step of the rows active at dx = 0 ignores the other inequalities
    dx_gn = -torch.linalg.solve(JtJ + torch.diag(damp), gr)
    val_gn, _ = _model(J, F, always, damp, dx_gn)
    assert val <= val_gn + 1e-12
    r_gn = F + J @ dx_gn
    assert bool(((r_gn > 0) & ~active0).any())      # the case the step is for


def test_weighted_normal_adds_and_removes_rows():
    # the active-set sweeps update J_A^T J_A by the rows that change; the result must equal
    # the normal equations formed from scratch on the new set
    g = torch.Generator().manual_seed(3)
    M, n = 50, 9
    J = torch.randn(M, n, generator=g, dtype=torch.float64)
    J = J * (torch.rand(M, n, generator=g, dtype=torch.float64) < 0.4)
    F = torch.randn(M, generator=g, dtype=torch.float64)
    Js = J.to_sparse().coalesce()
    a = torch.rand(M, generator=g) < 0.5
    b = torch.rand(M, generator=g) < 0.5
    JtJ, gr = _LSQ.masked_normal(Js, a, F)
    dJ, dg = _LSQ.weighted_normal(Js, b.double() - a.double(), F)
    torch.testing.assert_close(JtJ + dJ, J[b].T @ J[b])
    torch.testing.assert_close(gr + dg, J[b].T @ F[b])


def test_normal_equations_do_not_leak_memory():
    """masked_normal a few hundred times on a Jacobian of the level walk's shape keeps the
    process's peak memory: CSR @ CSR of torch 2.13 on the CPU leaks its result (about
    2.5 MB a call at the level walk's size, 11 GB per worker over a B = 64 sweep)."""
    import resource

    g = torch.Generator().manual_seed(0)
    M, n, per_row = 3000, 600, 8
    rows = torch.arange(M).repeat_interleave(per_row)
    cols = torch.randint(0, n, (M * per_row,), generator=g)
    J = torch.sparse_coo_tensor(torch.stack([rows, cols]),
                                torch.randn(M * per_row, generator=g, dtype=torch.float64),
                                (M, n), check_invariants=True).coalesce()
    F = torch.randn(M, generator=g, dtype=torch.float64)
    active = F > -0.5
    JtJ, _ = _LSQ.masked_normal(J, active, F)
    Jd = J.to_dense()[active]
    torch.testing.assert_close(JtJ, Jd.T @ Jd)
    before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss      # KiB on Linux
    for _ in range(150):
        _LSQ.masked_normal(J, active, F)
    grown = (resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - before) / 1024
    # the result is 600 x 600 doubles (2.7 MiB); a leak of its sparse form would add
    # about that much per call
    assert grown < 100, f"peak memory grew by {grown:.0f} MiB"


def test_cost_tangent_steps_lower_the_cost_model_along_the_constraints(skel):
    """The descent phase's trial step minimises |F_c + J_c dx|^2 + |J_e dx|^2 (+ damping),
    J_e the equality rows (weighted by descent_rho): below its value at dx = 0, |F_c|^2, so
    it lowers the cost's Gauss-Newton model and moves the linearised equality rows by at
    most |F_c|. A step that still chased the residuals' values would
    break that bound at this perturbed guess, whose residuals are hundreds of tolerances. Each
    variant's step is its own: the batch of two equals the two alone."""
    from torchgait.solve.gauss_newton import cost_tangent_steps

    P = small_problem(skel, slopes=(0.0, 0.15))
    x = initial_guess(P)        # upright: a tilted trunk so that the cost has some way to fall
    x = x + 0.05 * torch.randn(x.shape, generator=torch.Generator().manual_seed(1),
                               dtype=x.dtype)
    s = SolverSettings()
    dx = cost_tangent_steps(P, x, s)
    lsq = _LSQ(P, s)
    _, r, _ = lsq.merit.violation_at(x, torch.ones(2, dtype=torch.bool))
    rho = torch.full((2,), s.descent_rho, dtype=x.dtype)
    F, J = lsq.jacobian(P, x, torch.zeros_like(r), rho)
    _, Ju = lsq.jacobian(P, x, torch.zeros_like(r), rho, clamp=False)
    nc = F.shape[1] - r.shape[1]
    assert float(r.abs().max()) > 100
    ratios = []
    for b in range(2):
        Fc, Jc = F[b, :nc], Ju[b, :nc]
        before, after = float(Fc @ Fc), float(((Fc + Jc @ dx[b]) ** 2).sum())
        assert after < before
        ratios.append(after / before)
        moved = Ju[b, nc:][lsq.merit.eq] @ dx[b]
        assert float(moved @ moved) <= before
        alone = cost_tangent_steps(P.select([b]), x[b:b + 1], s)
        assert torch.equal(alone[0], dx[b])
    assert min(ratios) < 0.1            # 0.79 and 0.021 when written


def test_cost_tangent_steps_take_a_restorations_jacobian_rescaled_to_their_weights(skel):
    """The descent's tangent step from a feasibility solve's Jacobian (SolveResult
    .jacobians: formed at another weight rho and cost_scale) rescales its cost rows by
    sqrt(cost_scale / settings.cost_scale) and its constraint rows by sqrt(descent_rho /
    rho): given the Jacobian at x itself, formed at rho 3 and cost_scale 1, it is the step
    from the Jacobian at x to rounding (a wrong factor on either block moves it by far
    more). A mix of variants with and without one gets each variant's own step. And
    solve_batch_lm(keep_jacobians=True) keeps the Jacobian of its last iteration: after one
    iteration, the one at x0 with the solve's rho."""
    from dataclasses import replace

    from torchgait.solve.gauss_newton import _wide, cost_tangent_steps, solve_batch_lm

    P = small_problem(skel, slopes=(0.0, 0.15))
    x = initial_guess(P)
    x = x + 0.05 * torch.randn(x.shape, generator=torch.Generator().manual_seed(1),
                               dtype=x.dtype)
    s = SolverSettings()
    plain = cost_tangent_steps(P, x, s)
    other = _LSQ(P, replace(s, cost_scale=1.0))
    _, r, _ = other.merit.violation_at(x, torch.ones(2, dtype=torch.bool))
    rho = torch.full((2,), 3.0, dtype=x.dtype)
    _, Js = other.sparse_jacobian(P, x, torch.zeros_like(r), rho, clamp=False)
    given = [(other.ordered(_wide(J)), 3.0, 1.0) for J in Js]
    chord = cost_tangent_steps(P, x, s, jacobians=given)
    torch.testing.assert_close(chord, plain, rtol=1e-6, atol=1e-9 * float(plain.abs().max()))
    wrong = cost_tangent_steps(P, x, s, jacobians=[(J, 30.0, 1.0) for J, _, _ in given])
    assert float((wrong - plain).abs().max()) > 1e-3 * float(plain.abs().max())
    mixed = cost_tangent_steps(P, x, s, jacobians=[None, given[1]])
    assert torch.equal(mixed[0], plain[0])
    torch.testing.assert_close(mixed[1], chord[1])
    # the rows at x from the evaluation there (SolveResult.at_x) instead of one of its own:
    # the same step to the bit, one variant's or both
    from torchgait.gait.problem import take_evaluation
    with torch.no_grad():
        at = [take_evaluation(P.evaluate(x), [b]) for b in range(2)]
    assert torch.equal(cost_tangent_steps(P, x, s, jacobians=given, evaluations=at), chord)
    assert torch.equal(cost_tangent_steps(P, x, s, jacobians=given, evaluations=[None, at[1]]),
                       chord)
    one = solve_batch_lm(P, x, replace(s, max_iter=1), keep_jacobians=True)
    assert one.jacobians is not None and len(one.jacobians) == 2
    lsq = _LSQ(P, s)
    _, J0 = lsq.sparse_jacobian(P, x, torch.zeros_like(r), one.rho, clamp=False)
    for b in range(2):
        J, rho_b, cs = one.jacobians[b]
        assert rho_b == float(one.rho[b]) and cs == s.cost_scale
        torch.testing.assert_close(J.to_dense(), lsq.ordered(_wide(J0[b])).to_dense(),
                                   rtol=0, atol=0)
    assert solve_batch_lm(P, x, replace(s, max_iter=1)).jacobians is None


def test_solve_batch_lm_from_given_jacobians_takes_them_for_its_first_iteration(skel):
    """solve_batch_lm(jacobians=): a variant given a Jacobian (SolveResult.jacobians: formed
    at another rho and cost_scale) takes it, rescaled to the solve's weights, for its first
    iteration, with that iteration's trials and damping, and forms none there. Given the
    Jacobian at x0 itself, formed at rho 3 and cost_scale 1, the solve is the one without it
    to rounding, with one evaluation less (plain Gauss-Newton steps, active_set_sweeps 1:
    the active-set sweeps carry rounding to about 1e-5 of a step); a Jacobian given with
    the wrong rho moves the step; a variant given None in the same batch solves as without
    one."""
    from dataclasses import replace

    from torchgait.solve.gauss_newton import _wide, solve_batch_lm

    P = small_problem(skel, slopes=(0.0, 0.15))
    x = initial_guess(P)
    x = x + 0.02 * torch.randn(x.shape, generator=torch.Generator().manual_seed(3),
                               dtype=x.dtype)
    other = _LSQ(P, replace(SolverSettings(), cost_scale=1.0))
    _, r, _ = other.merit.violation_at(x, torch.ones(2, dtype=torch.bool))
    rho = torch.full((2,), 3.0, dtype=x.dtype)
    _, Js = other.sparse_jacobian(P, x, torch.zeros_like(r), rho, clamp=False)
    given = [(other.ordered(_wide(J)), 3.0, 1.0) for J in Js]
    for sweeps, rtol in ((1, 1e-10), (20, 1e-3)):
        s = replace(SolverSettings(), max_iter=3, feasible_stop=True,
                    active_set_sweeps=sweeps)
        plain = solve_batch_lm(P, x, s)
        size = float((plain.x - x).abs().max())
        assert size > 1e-2
        seeded = solve_batch_lm(P, x, s, jacobians=given)
        assert seeded.iterations.tolist() == plain.iterations.tolist()
        assert (seeded.evaluations + 1).tolist() == plain.evaluations.tolist()
        torch.testing.assert_close(seeded.x, plain.x, rtol=0, atol=rtol * size)
    s = replace(SolverSettings(), max_iter=1, feasible_stop=True, active_set_sweeps=1)
    plain = solve_batch_lm(P, x, s)
    size = float((plain.x - x).abs().max())
    wrong = solve_batch_lm(P, x, s, jacobians=[(J, 300.0, 1.0) for J, _, _ in given])
    assert float((wrong.x - plain.x).abs().max()) > 1e-2 * size
    mixed = solve_batch_lm(P, x, s, jacobians=[None, given[1]])
    assert torch.equal(mixed.x[0], plain.x[0])
    assert mixed.evaluations.tolist() == [int(plain.evaluations[0]),
                                          int(plain.evaluations[1]) - 1]
    torch.testing.assert_close(mixed.x[1], plain.x[1], rtol=0, atol=1e-10 * size)


def test_solve_batch_lm_cost_cap_stops_a_variant_that_climbs_above_it(skel):
    """solve_batch_lm(cost_cap=): a variant whose accepted step is short of tolerance and
    costs more than its cap stops there, `max_iter`, after one iteration (a cap of 0 from
    the guess); a variant with an infinite cap in the same batch solves bit for bit as
    without one."""
    from dataclasses import replace

    from torchgait.solve.gauss_newton import solve_batch_lm

    P = small_problem(skel, slopes=(0.0, 0.15))
    x = initial_guess(P)
    s = replace(SolverSettings(), max_iter=6, feasible_stop=True)
    plain = solve_batch_lm(P, x, s)
    capped = solve_batch_lm(P, x, s, cost_cap=torch.tensor([0.0, float("inf")],
                                                            dtype=x.dtype))
    assert capped.status[0] == "max_iter" and int(capped.iterations[0]) == 1
    assert int(plain.iterations[0]) > 1
    assert torch.equal(capped.x[1], plain.x[1])
    assert capped.status[1] == plain.status[1]
    assert int(capped.iterations[1]) == int(plain.iterations[1])


def test_descent_settings_are_validated():
    with pytest.raises(ValueError, match="descent_cycles = -1: must be an integer >= 0"):
        SolverSettings(descent_cycles=-1)
    with pytest.raises(ValueError, match="descent_rtol = 0.0: must be > 0"):
        SolverSettings(descent_rtol=0.0)
    with pytest.raises(ValueError, match="descent_restore_iter = 0"):
        SolverSettings(descent_restore_iter=0)
    with pytest.raises(ValueError, match=r"descent_restore_cap = 0.5: must be 0 \(off\) or >= 1"):
        SolverSettings(descent_restore_cap=0.5)


def _lm_rows(skel):
    """The LM's helper, the sparse Jacobian J (M, n) and the unclamped rows F (M,) of a
    one-step walk on the 0.1 incline at its guess."""
    P = small_problem(skel, slopes=(0.1,))
    x = initial_guess(P)
    lsq = _LSQ(P, SolverSettings())
    _, r, _ = lsq.merit.violation_at(x, torch.ones(1, dtype=torch.bool))
    F, Js = lsq.sparse_jacobian(P, x, torch.zeros_like(r), torch.full((1,), 10.0,
                                                                       dtype=x.dtype), False)
    return lsq, Js[0], F[0]


def test_normal_equations_laid_out_by_the_patterns_order_are_the_same_bits(skel):
    """weighted_normal with the pattern's column-major order (`_LSQ.t_order`, no sort of
    J^T's entries) gives what it gives with the sort, bit for bit, for masks and for the
    +1 / -1 weights of the active-set step's refresh."""
    lsq, J, F = _lm_rows(skel)
    g = torch.Generator().manual_seed(4)
    for share in (1.0, 0.5, 0.05, 0.0):
        w = (torch.rand(F.shape, generator=g) < share).to(F.dtype)
        w[torch.rand(F.shape, generator=g) < 0.3 * share] = -1.0
        a = _LSQ.weighted_normal(J, w, F)
        b = _LSQ.weighted_normal(J, w, F, lsq.t_order)
        assert torch.equal(a[0], b[0]) and torch.equal(a[1], b[1])
    assert int(a[0].count_nonzero()) == 0


def test_normal_matrix_by_the_sparse_blas_is_torchs_product_bit_for_bit(skel, monkeypatch):
    """J^T W J by MKL's sparse product (solve/sparse_blas.py) equals torch.sparse.mm's, bit
    for bit, for masks, the +1 / -1 weights of the active-set refresh and no rows at all,
    and is symmetric to the bit; without the routines (or in float32) weighted_normal forms
    it with torch, as before."""
    from torchgait.solve import gauss_newton as gn
    from torchgait.solve import sparse_blas

    lsq, J, F = _lm_rows(skel)
    J, F = gn._wide(J), F.to(torch.float64)
    if sparse_blas._routines() is None:
        pytest.skip("this torch's CPU library does not export MKL's sparse routines")
    g = torch.Generator().manual_seed(6)
    weights = []
    for share in (1.0, 0.5, 0.05, 0.0):
        w = (torch.rand(F.shape, generator=g) < share).to(F.dtype)
        w[torch.rand(F.shape, generator=g) < 0.3 * share] = -1.0
        weights.append(w)

    def kept(J, w):
        keep = w[J.indices()[0]] != 0
        return J.indices()[:, keep], J.values()[keep]

    got = [sparse_blas.normal_matrix(*kept(J, w), w, J.shape) for w in weights]
    with_mkl = [_LSQ.weighted_normal(J, w, F, lsq.t_order) for w in weights]
    monkeypatch.setattr(gn, "normal_matrix", lambda *a: None)
    with_torch = [_LSQ.weighted_normal(J, w, F, lsq.t_order) for w in weights]
    for a, b, c in zip(got, with_mkl, with_torch, strict=True):
        assert torch.equal(a, c[0]) and torch.equal(b[0], c[0]) and torch.equal(b[1], c[1])
        assert torch.equal(a, a.mT)
    assert int(got[-1].count_nonzero()) == 0
    assert float(got[0].abs().max()) > 0
    # float32 is torch's, not MKL's
    Jf, wf = J.float(), weights[0].float()
    assert sparse_blas.normal_matrix(*kept(Jf, wf), wf, J.shape) is None


def test_damped_cholesky_is_torchs_factor_bit_for_bit(skel, monkeypatch):
    """`damped_cholesky` (torch's own LAPACK dpotrf in place on one copy of the matrix):
    the normal equations the solver forms are symmetric to the bit, and their damped factor
    and its triangular solves are those of torch.linalg.cholesky_ex(JtJ + diag(damp)) to the
    bit; a matrix that is not positive definite gives a nonzero info; without the LAPACK
    routine (or in float32) it is torch.linalg.cholesky_ex of the same matrix."""
    from torchgait.solve import gauss_newton as gn

    lsq, J, F = _lm_rows(skel)
    J, F = gn._wide(J), F.to(torch.float64)
    g = torch.Generator().manual_seed(5)
    w = (torch.rand(F.shape, generator=g) < 0.6).to(F.dtype)
    w[torch.rand(F.shape, generator=g) < 0.1] = -1.0
    JtJ = _LSQ.weighted_normal(J, w.abs(), F, lsq.t_order)[0]
    JtJ = JtJ + _LSQ.weighted_normal(J, w, F, lsq.t_order)[0]      # a refresh's +-1 rows
    assert torch.equal(JtJ, JtJ.mT)
    damp = 1e-3 * JtJ.diagonal() + 1e-6
    b = torch.randn(JtJ.shape[0], 3, generator=g, dtype=torch.float64)
    L0, info0 = torch.linalg.cholesky_ex(JtJ + torch.diag(damp))
    want = gn._cho_solve(b, L0)
    assert int(info0) == 0
    if gn._torch_dpotrf() is None:
        pytest.skip("this torch's CPU library does not export dpotrf")
    L, info = gn.damped_cholesky(JtJ, damp)
    assert info == 0 and torch.equal(torch.tril(L), L0)
    assert torch.equal(gn._cho_solve(b, L), want)
    _, bad = gn.damped_cholesky(JtJ, damp - 2 * JtJ.diagonal())
    assert bad != 0
    monkeypatch.setattr(gn, "_torch_dpotrf", lambda: None)
    L1, info1 = gn.damped_cholesky(JtJ, damp)
    assert info1 == 0 and torch.equal(L1, L0)
    L32, _ = gn.damped_cholesky(JtJ.float(), damp.float())
    want32 = torch.linalg.cholesky_ex(JtJ.float() + torch.diag(damp.float()))[0]
    assert torch.equal(L32, want32)


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_csr_rows_are_the_dense_rows(dtype):
    """The active-set step's rows of a CSR matrix are the COO matrix's rows made dense, for
    rows in any order, repeated, empty or the last."""
    from torchgait.solve.gauss_newton import _csr_rows

    g = torch.Generator().manual_seed(3)
    dense = torch.randn(40, 17, generator=g, dtype=torch.float64).to(dtype)
    dense[torch.rand(40, 17, generator=g) < 0.8] = 0
    dense[5] = 0
    J = dense.to_sparse_coo().coalesce()
    for rows in ([0, 5, 39], [39, 2, 2, 7], [5], list(range(40))):
        r = torch.tensor(rows)
        got = _csr_rows(J.to_sparse_csr(), r)
        assert got.dtype == dtype and torch.equal(got, J.index_select(0, r).to_dense())
    assert _csr_rows(J.to_sparse_csr(), torch.tensor([], dtype=torch.long)).shape == (0, 17)


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_cho_solve_equals_torch_cholesky_solve(dtype):
    """The LM's triangular-solve pair gives torch.cholesky_solve's result bit for bit on the
    CPU (the same two triangular solves), for one and for many right-hand sides."""
    from torchgait.solve.gauss_newton import _cho_solve

    g = torch.Generator().manual_seed(0)
    A = torch.randn(60, 60, generator=g, dtype=torch.float64)
    L = torch.linalg.cholesky(A @ A.t() + 60 * torch.eye(60, dtype=torch.float64)).to(dtype)
    for k in (1, 7, 61):
        b = torch.randn(60, k, generator=g, dtype=torch.float64).to(dtype)
        assert torch.equal(_cho_solve(b, L), torch.cholesky_solve(b, L))


def test_sparse_jacobian_in_chunks_equals_each_variant_alone(skel, monkeypatch):
    """The LM's sparse Jacobians are formed JACOBIAN_CHUNK variants at a time: a batch of
    six (two chunks of four and two) gives every variant the Jacobian and residuals it gets
    alone, and the same as forming all six at once."""
    import importlib

    gn = importlib.import_module("torchgait.solve.gauss_newton")
    assert gn.JACOBIAN_CHUNK == 4
    P = small_problem(skel, slopes=(0.0, 0.05, 0.1, 0.15, 0.2, 0.25))
    x = initial_guess(P)
    lsq = _LSQ(P, SolverSettings())
    _, r, _ = lsq.merit.violation_at(x, torch.ones(6, dtype=torch.bool))
    lam = torch.rand(r.shape, generator=torch.Generator().manual_seed(0), dtype=r.dtype)
    rho = torch.logspace(1, 3, 6, dtype=torch.float64)
    F, Js = lsq.sparse_jacobian(P, x, lam, rho)
    assert len(Js) == 6
    for b in range(6):
        Fb, (Jb,) = lsq.sparse_jacobian(P.select([b]), x[b:b + 1], lam[b:b + 1], rho[b:b + 1])
        assert torch.equal(F[b], Fb[0])
        assert torch.equal(Js[b].indices(), Jb.indices())
        assert torch.equal(Js[b].values(), Jb.values())
    monkeypatch.setattr(gn, "JACOBIAN_CHUNK", 64)
    F6, Js6 = lsq.sparse_jacobian(P, x, lam, rho)
    assert torch.equal(F6, F)
    assert all(torch.equal(a.values(), b.values()) for a, b in zip(Js6, Js, strict=True))


def test_outer_update_from_given_residuals_equals_the_evaluated_one(skel):
    """_State.update with the residuals at x given (the LM solver's accepted trials) makes
    the same decisions, multipliers and weights as when it evaluates them itself: for a
    variant outside tolerance (its multipliers move), one not in the mask and one out of
    budget."""
    import copy

    from torchgait.solve.penalty import _State

    P = small_problem(skel, slopes=(0.0, 0.1, 0.15))
    x = initial_guess(P)
    s = SolverSettings()
    m = _Merit(P, s)
    every = torch.ones(3, dtype=torch.bool)
    v, r, _ = m.violation_at(x, every)
    st = _State.start(v, r.shape[1], s)
    st.rho = torch.tensor([10.0, 10.0, 10.0], dtype=x.dtype)
    mask = torch.tensor([True, False, True])
    done = torch.tensor([True, False, True])
    budget = torch.tensor([False, False, True])
    a, b = copy.deepcopy(st), copy.deepcopy(st)
    ca = a.update(m, x, mask, done, budget, s)
    cb = b.update(m, x, mask, done, budget, s, r=r[mask])
    assert torch.equal(ca, cb)
    assert a.status == b.status
    for f in ("lam", "rho", "viol", "v_prev", "outer"):
        assert torch.equal(getattr(a, f), getattr(b, f)), f
    # the guess is outside tolerance: variant 0's multipliers move, variant 2 is out of
    # budget, variant 1 is not touched
    assert float(v[0]) > 1 and a.status == ["running", "running", "max_iter"]
    assert int(a.outer[0]) == 1 and int(a.outer[1]) == 0
    assert not torch.equal(a.lam[0], st.lam[0]) and torch.equal(a.lam[1], st.lam[1])


def test_lm_result_holds_the_evaluation_at_its_x_without_one_of_its_own(skel):
    """solve_batch_lm's violations and cost come from the evaluations that reached each
    variant's x (the start's or its last accepted trial's), not from one more evaluation:
    they are what an evaluation at the result's x gives, to the bit, for a batch whose
    variants stop at different iterations; keep_evaluations keeps each variant's evaluation
    there (SolveResult.at_x), the same to the bit too."""
    import importlib
    from dataclasses import replace

    from torchgait.gait.problem import take_evaluation
    from torchgait.solve.gauss_newton import solve_batch_lm

    P = small_problem(skel, slopes=(0.0, 0.15, 0.3))
    x0 = initial_guess(P)
    x0 = x0 + 0.02 * torch.randn(x0.shape, generator=torch.Generator().manual_seed(3),
                                 dtype=x0.dtype)
    gn = importlib.import_module("torchgait.solve.gauss_newton")
    made, orig = [], gn._result
    gn._result = lambda *a, **k: (made.append(k.get("at_x")), orig(*a, **k))[1]
    try:
        res = solve_batch_lm(P, x0, replace(SolverSettings(), max_iter=6, max_inner=3),
                             keep_evaluations=True)
    finally:
        gn._result = orig
    assert len(made) == 1 and made[0] is not None      # no evaluation of its own
    assert res.iterations.tolist() != [0, 0, 0]
    with torch.no_grad():
        ev = P.evaluate(res.x)
    assert torch.equal(res.cost, P.weighted_cost(ev)) and float(res.cost.min()) > 0
    want = P.violations(ev)
    assert all(torch.equal(res.violation[k], want[k]) for k in want)
    assert len(res.at_x) == 3 and all(e.q.shape[0] == 1 for e in res.at_x)
    for b in range(3):
        mine = take_evaluation(ev, [b])
        assert torch.equal(res.at_x[b].q, mine.q)
        assert all(torch.equal(res.at_x[b].residuals[k], mine.residuals[k])
                   for k in mine.residuals)
    assert solve_batch_lm(P, x0, replace(SolverSettings(), max_iter=1)).at_x is None
