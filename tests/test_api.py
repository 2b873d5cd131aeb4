"""config -> problem -> Solution, and warm starts from a results.npz."""

from dataclasses import replace

import pytest
import torch

from torchgait.api import build_problem, warm_start_x
from torchgait.config import config_from_dict, expand_variants
from torchgait.export.results import dense_arrays, write_results_npz
from torchgait.gait.guess import initial_guess

TINY = {"plan": {"n_steps": 1, "end_toe": [-0.5, 0.0, 0.0]},
        "discretization": {"segments_per_stage": 2, "samples_per_segment": 1},
        "sweep": {"slope": [0.0, 0.2], "stature": [1.6, 1.9]}}


def test_build_problem_maps_the_config():
    variants = expand_variants(config_from_dict(TINY))
    P = build_problem(variants)
    assert P.B == 4 and P.plan.stages == ("LDS", "LSS", "RDS")
    # slope enters through gravity only (Eq. 42): rise over run 0.2
    g = P.gravity[[v.params["slope"] for v in variants].index(0.2)]
    assert abs(float(-g[0] / -g[2]) - 0.2) < 1e-12 and abs(float(g.norm()) - 9.81) < 1e-12
    # stature scales the body, mass stays
    tall = [v.params["stature"] for v in variants].index(1.9)
    short = [v.params["stature"] for v in variants].index(1.6)
    ratio = P.skel.dof_offset[tall].norm() / P.skel.dof_offset[short].norm()
    assert abs(float(ratio) - 1.9 / 1.6) < 1e-12
    assert torch.allclose(P.skel.total_mass(), torch.full((4,), 82.8, dtype=torch.float64))


def test_warm_start_reproduces_the_design(tmp_path):
    variants = expand_variants(config_from_dict(TINY))
    P = build_problem(variants)
    x = initial_guess(P)
    x = x + 0.01 * torch.randn(x.shape, generator=torch.Generator().manual_seed(0),
                               dtype=x.dtype)
    path = tmp_path / "results.npz"
    write_results_npz(path, dense_arrays(P, x, 2))
    x2 = warm_start_x(P, path)
    assert x2.shape == x.shape
    assert torch.allclose(x2[2], x[2], atol=1e-9)


def _result(P, x, status):
    from torchgait.solve.penalty import SolveResult
    with torch.no_grad():
        ev = P.evaluate(x)
    B = P.B
    zeros = torch.zeros(B, dtype=torch.long)
    return SolveResult(x.clone(), list(status), zeros.clone(), zeros.clone(), zeros.clone(),
                       torch.ones(B, dtype=x.dtype), P.violations(ev), P.weighted_cost(ev), 0.0)


def test_polish_phase_keeps_a_feasible_motion_and_labels_it_by_its_cost():
    from torchgait.api import _polish
    from torchgait.solve.penalty import SolverSettings

    variants = expand_variants(config_from_dict(TINY))[:3]
    P = build_problem(variants)
    g = torch.Generator().manual_seed(1)
    x = initial_guess(P)
    x = x + 0.05 * torch.randn(x.shape, generator=g, dtype=x.dtype)   # a tilted trunk: cost > 0
    res = _result(P, x, ["converged", "max_iter", "infeasible"])
    assert (res.cost > 0).all()
    calls = []

    def run(sub, x0, settings, progress=None):
        # a stand-in for the inner solve that reaches tolerance for both variants: variant 1
        # hardly moves (the same cost), variant 2 moves far (another cost)
        calls.append((sub.B, sub.settings.cost_weights))
        out = _result(sub, x0, ["converged", "converged"])
        out.x[0] = x0[0] + 1e-9
        out.x[1] = x0[1] + 0.3 * torch.randn(x0[1].shape, generator=g, dtype=x0.dtype)
        out.iterations += 2
        return out

    _polish(P, res, SolverSettings(), run, None)
    assert calls == [(2, {})]                      # only the two stopped variants, no cost
    assert torch.equal(res.x[0], x[0]) and res.status[0] == "converged"
    assert torch.allclose(res.x[1], x[1] + 1e-9, rtol=0, atol=1e-12)
    assert res.status[1:] == ["converged", "max_iter"]   # a cost change is not the optimum
    assert res.iterations.tolist() == [0, 2, 2]
    # a polish that fails leaves the motion and the status as they were
    res = _result(P, x, ["converged", "max_iter", "infeasible"])
    _polish(P, res, SolverSettings(), lambda sub, x0, s, progress=None: _result(
        sub, x0 + 1.0, ["max_iter", "infeasible"]), None)
    assert torch.equal(res.x, x) and res.status == ["converged", "max_iter", "infeasible"]


def test_polish_phase_runs_the_real_solver_on_the_stopped_variants_only():
    from torchgait.api import _polish
    from torchgait.solve.gauss_newton import solve_batch_lm
    from torchgait.solve.penalty import SolverSettings

    variants = expand_variants(config_from_dict(TINY))[:2]
    P = build_problem(variants)
    x = initial_guess(P)
    res = _result(P, x, ["converged", "max_iter"])
    _polish(P, res, SolverSettings(max_evals=3, max_iter=2), solve_batch_lm, None)
    assert torch.equal(res.x[0], x[0]) and res.status[0] == "converged"
    assert int(res.iterations[1]) > 0 and res.status[1] in ("max_iter", "converged")
    with torch.no_grad():
        v = P.violations(P.evaluate(res.x))
    assert all(torch.equal(v[k], res.violation[k]) for k in v)


def _small_problem(*args, **kw):
    """tests/solve/test_solver.py's one-step walk (`small_problem`), loaded from its file."""
    import importlib.util
    from pathlib import Path

    spec = importlib.util.spec_from_file_location(
        "_solver_tests", Path(__file__).parent / "solve" / "test_solver.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod.small_problem(*args, **kw)


def test_descent_phase_lowers_the_cost_within_every_tolerance_and_batched_equals_alone():
    """The descent phase after the feasibility phase: on a one-step walk (three segments per
    stage) on the level and the 0.15 incline it lowers each variant's cost at least
    fivefold (1.5e-3 -> 3.9e-9 and 4.1e-4 -> 6.1e-5 when written), keeps every family
    within tolerance and the status `converged`, and solves each variant as it would alone.
    With the feasibility phase's rows unweighted (lm_row_scale 0), as when it was written:
    from the weighted phase's motion (the default) the incline's descent lowers its cost
    from 6.5e-3 to 4.5e-3 only, above the full phase's 4.3e-3 (docs/benchmark_notes.md,
    the last section, has what the weights do to the costs)."""
    from torchgait.api import solve_phases
    from torchgait.gait.problem import ProblemSettings
    from torchgait.model import load_skeleton
    from torchgait.solve.penalty import SolverSettings

    P = _small_problem(load_skeleton(), slopes=(0.0, 0.15),
                      settings=ProblemSettings(segments_per_stage=3, samples_per_segment=1))
    x0 = initial_guess(P)
    s = SolverSettings(lm_row_scale=0.0)
    off = solve_phases(P, x0, replace(s, descent_cycles=0))
    on = solve_phases(P, x0, s)
    assert off.status == on.status == ["converged", "converged"]
    assert (on.cost < 0.2 * off.cost).all(), (on.cost, off.cost)
    for k, v in on.violation.items():
        assert float(v.max()) <= P.settings.tol(k), k
    # the cycles' iterations are counted: more than the feasibility phase's alone (a
    # target above every cost stops the descent before its first cycle)
    feas = solve_phases(P, x0, replace(s, descent_target=1e9))
    assert (on.iterations > feas.iterations).all(), (on.iterations, feas.iterations)
    alone = solve_phases(P.select([1]), x0[1:], s)     # the incline alone
    assert torch.equal(alone.x[0], on.x[1]) and alone.status[0] == on.status[1]
    assert int(alone.iterations[0]) == int(on.iterations[1])


def test_a_variant_that_keeps_no_descent_cycle_gets_the_full_phase(monkeypatch):
    """With the descent phase on, a variant that the feasibility phase converges skips the
    full phase; should no descent cycle be kept, its cost would never have been seen, so it
    gets the full phase after all, from the same feasible motion: the motion and status of
    the pipeline without the descent phase, plus the cycles' iterations.

    No cycle is kept here because every cycle's step is NaN, which the phase takes as no
    step (the restoration starts at the feasible motion), and every restoration is reported
    short of tolerance. (A restoration from the feasible motion may well lower the cost
    within tolerance, and that cycle would rightly be kept.)"""
    import importlib
    from dataclasses import replace

    from torchgait.api import solve_phases
    from torchgait.model import load_skeleton
    from torchgait.solve.penalty import SolverSettings

    gn = importlib.import_module("torchgait.solve.gauss_newton")
    P = _small_problem(load_skeleton())
    x0 = initial_guess(P)
    off = solve_phases(P, x0, SolverSettings(descent_cycles=0))
    steps, restorations = [], []

    def nan_steps(problem, x, settings, jacobians=None, **kw):
        steps.append(x.shape[0])
        return torch.full_like(x, float("nan"))

    lm = gn.solve_batch_lm

    def short_restorations(problem, x, settings, progress=None, **kw):
        res = lm(problem, x, settings, progress, **kw)
        if settings.feasible_stop:          # the descent's restorations alone
            restorations.append(res.status)
            res = replace(res, status=["max_iter"] * len(res.status))
        return res

    monkeypatch.setattr(gn, "cost_tangent_steps", nan_steps)
    monkeypatch.setattr(gn, "solve_batch_lm", short_restorations)
    late = solve_phases(P, x0, SolverSettings(descent_restore_iter=1))
    assert restorations, "no restoration ran"
    # the variant misses three cycles from the same motion: its step is formed once and
    # taken again (x has not moved), at a quarter of the step fraction each time
    assert steps == [1], steps
    assert len(restorations) == 3
    assert off.status == late.status == ["converged"]
    assert torch.equal(late.x, off.x)
    assert int(late.iterations[0]) > int(off.iterations[0])


def test_descent_restore_chord_hands_each_restoration_its_steps_jacobian(monkeypatch):
    """solver.descent_restore_chord (on by default): each descent restoration gets the Jacobian that its
    cycle's tangent step took (None for a variant's first cycle, which forms its own; after
    a kept cycle the last Jacobian of the restoration that reached the motion), and the
    variant ends `converged`; off, no restoration gets one."""
    import importlib

    from torchgait.api import solve_phases
    from torchgait.model import load_skeleton
    from torchgait.solve.penalty import SolverSettings

    gn = importlib.import_module("torchgait.solve.gauss_newton")
    P = _small_problem(load_skeleton())
    x0 = initial_guess(P)
    lm = gn.solve_batch_lm
    tangent = gn.cost_tangent_steps
    calls, given_to_steps = [], []

    def restorations(problem, x, settings, progress=None, **kw):
        res = lm(problem, x, settings, progress, **kw)
        if settings.feasible_stop:
            calls.append((kw.get("jacobians"), res.jacobians))
        return res

    def steps(problem, x, settings, lsq=None, jacobians=None, **kw):
        given_to_steps.append(jacobians)
        return tangent(problem, x, settings, lsq, jacobians=jacobians, **kw)

    monkeypatch.setattr(gn, "solve_batch_lm", restorations)
    monkeypatch.setattr(gn, "cost_tangent_steps", steps)
    assert SolverSettings().descent_restore_chord is True
    on = solve_phases(P, x0, SolverSettings(descent_cycles=3))
    assert len(calls) >= 2 and on.status == ["converged"]
    assert calls[0][0] == [None]                # the first cycle's step formed its own
    # a later restoration gets the Jacobian its step took: the one kept by a restoration
    kept = {id(J) for _, js in calls for J in (js or []) if J is not None}
    later = [g[0] for g, _ in calls[1:]]
    assert any(J is not None for J in later)
    stepped = {id(J) for js in given_to_steps for J in (js or []) if J is not None}
    for J in later:
        assert J is None or (id(J) in kept and id(J) in stepped)
    calls.clear()
    solve_phases(P, x0, SolverSettings(descent_cycles=3, descent_restore_chord=False))
    assert calls and all(g is None for g, _ in calls)


def test_descent_restore_mu_is_the_restorations_first_damping(monkeypatch):
    """solver.descent_restore_mu reaches every descent restoration as its lm_mu_init (the
    other LM solves keep theirs), and a restoration starting more damped takes a shorter
    first step: from the same stepped motion, one LM iteration at mu 1e3 moves x by far
    less than at 1e-3."""
    import importlib
    from dataclasses import replace

    from torchgait.api import solve_phases
    from torchgait.model import load_skeleton
    from torchgait.solve.penalty import SolverSettings

    gn = importlib.import_module("torchgait.solve.gauss_newton")
    P = _small_problem(load_skeleton())
    x0 = initial_guess(P)
    lm = gn.solve_batch_lm
    seen, starts = [], []

    def spy(problem, x, settings, progress=None, **kw):
        seen.append((settings.feasible_stop, settings.lm_mu_init))
        if settings.feasible_stop:
            starts.append((problem, x.clone(), settings))
        return lm(problem, x, settings, progress, **kw)

    monkeypatch.setattr(gn, "solve_batch_lm", spy)
    res = solve_phases(P, x0, SolverSettings(descent_cycles=2, descent_restore_mu=0.5,
                                             lm_mu_init=2e-3))
    assert res.status == ["converged"] and starts
    assert {mu for stop, mu in seen if stop} == {0.5}
    assert {mu for stop, mu in seen if not stop} == {2e-3}
    problem, x, s = starts[0]
    moved = []
    for mu in (1e-3, 1e3):
        one = lm(problem, x, replace(s, lm_mu_init=mu, max_iter=1))
        moved.append(float((one.x - x).abs().max()))
    assert moved[1] < 0.1 * moved[0], moved
    with pytest.raises(ValueError, match="descent_restore_mu = 0.0: must be > 0"):
        SolverSettings(descent_restore_mu=0.0)
    with pytest.raises(ValueError, match="lm_mu_init = -1.0: must be > 0"):
        SolverSettings(lm_mu_init=-1.0)


def test_descent_restore_cap_caps_each_restoration_at_the_cost_to_beat(monkeypatch):
    """solver.descent_restore_cap: each descent restoration gets cost_cap = the cap times
    the variant's cost before the cycle (the first: the feasible motion's cost, where the
    first tangent step starts); 0 passes none."""
    import importlib

    from torchgait.api import solve_phases
    from torchgait.model import load_skeleton
    from torchgait.solve.penalty import SolverSettings

    gn = importlib.import_module("torchgait.solve.gauss_newton")
    P = _small_problem(load_skeleton())
    x0 = initial_guess(P)
    lm = gn.solve_batch_lm
    tangent = gn.cost_tangent_steps
    caps, starts = [], []

    def restorations(problem, x, settings, progress=None, **kw):
        if settings.feasible_stop:
            caps.append(kw.get("cost_cap"))
        return lm(problem, x, settings, progress, **kw)

    def steps(problem, x, settings, lsq=None, jacobians=None, **kw):
        with torch.no_grad():
            starts.append(problem.weighted_cost(problem.evaluate(x)))
        return tangent(problem, x, settings, lsq, jacobians=jacobians, **kw)

    monkeypatch.setattr(gn, "solve_batch_lm", restorations)
    monkeypatch.setattr(gn, "cost_tangent_steps", steps)
    res = solve_phases(P, x0, SolverSettings(descent_cycles=3, descent_restore_cap=1.5))
    assert res.status == ["converged"] and caps and starts
    torch.testing.assert_close(caps[0], 1.5 * starts[0], rtol=1e-12, atol=0)
    caps.clear()
    solve_phases(P, x0, SolverSettings(descent_cycles=3, descent_restore_cap=0.0))
    assert caps and all(c is None for c in caps)


def test_descent_target_stops_the_descent_where_the_cost_reaches_it(monkeypatch):
    """solver.descent_target: a variant stops descending at its first kept cycle whose cost
    is at or below the target, so its motion is that cycle's (the default run's path up to
    there, with fewer iterations); a target above the feasible motion's cost takes no
    cycle and no full phase (the motion is the feasibility phase's). The target's logic does
    not depend on the LM's damping update; with Nielsen's (lm_damping_run 1) this small
    walk keeps at least two cycles, which the first assertion needs."""
    import importlib
    from dataclasses import replace

    from torchgait.api import solve_phases
    from torchgait.gait.problem import ProblemSettings
    from torchgait.model import load_skeleton
    from torchgait.solve.penalty import SolverSettings

    gn = importlib.import_module("torchgait.solve.gauss_newton")
    P = _small_problem(load_skeleton(),
                      settings=ProblemSettings(segments_per_stage=3, samples_per_segment=1))
    x0 = initial_guess(P)
    nielsen = SolverSettings(lm_damping_run=1.0)
    calls = []
    lm = gn.solve_batch_lm

    def traced(problem, x, settings, progress=None, **kw):
        res = lm(problem, x, settings, progress, **kw)
        calls.append((settings.feasible_stop, res))
        return res

    monkeypatch.setattr(gn, "solve_batch_lm", traced)
    full = solve_phases(P, x0, nielsen)
    feas = calls[0][1]
    cycles = [r for stop, r in calls if stop]
    kept = []
    with torch.no_grad():
        best = float(P.weighted_cost(P.evaluate(feas.x)))
    for r in cycles:
        if r.status[0] == "converged" and float(r.cost[0]) < best:
            best = float(r.cost[0])
            kept.append(r)
    assert len(kept) >= 2, "the descent kept fewer than two cycles"
    first = kept[0]
    calls.clear()
    stopped = solve_phases(P, x0, replace(nielsen, descent_target=float(first.cost[0])))
    assert torch.equal(stopped.x, first.x) and stopped.status == ["converged"]
    assert float(stopped.cost[0]) == float(first.cost[0]) > float(full.cost[0])
    assert int(stopped.iterations[0]) < int(full.iterations[0])
    calls.clear()
    none = solve_phases(P, x0, replace(nielsen, descent_target=1e9))
    assert not any(stop for stop, _ in calls), "a cycle ran with the target met"
    assert len(calls) == 1                                  # no full phase either
    assert torch.equal(none.x, calls[0][1].x) and none.status == ["converged"]
    assert int(none.iterations[0]) == int(calls[0][1].iterations[0])
    with pytest.raises(ValueError, match="descent_target = -1.0: must be a finite number >= 0"):
        replace(SolverSettings(), descent_target=-1.0)


def test_cost_utp_top_reaches_the_problem():
    """cost.utp_top picks the frames of Eq. 27's upper point; the default is the paper's."""
    cfg = config_from_dict({"plan": {"n_steps": 1}, "discretization": {"segments_per_stage": 1}})
    P = build_problem(expand_variants(cfg))
    assert P.settings.utp_top == "spine3" and len(P.sp3_frames) == 1
    cfg = config_from_dict({"plan": {"n_steps": 1}, "discretization": {"segments_per_stage": 1},
                            "cost": {"utp_top": "shoulders"}})
    P = build_problem(expand_variants(cfg))
    sk = P.skel
    assert P.settings.utp_top == "shoulders"
    assert P.sp3_frames == [int(sk.segment_frame[sk.segment_index(n)])
                            for n in ("upperarm_r", "upperarm_l")]


def test_a_variant_solves_as_alone_whatever_the_bodies_of_its_batch():
    """Each body gets its own variable scaling (GaitProblem.lever, (B, D)): a variant's guess
    and solver path are the same in a batch of other statures as alone. While the batch's
    first body scaled every variant, the taller variant's guess differed from its own by 0.1
    in the scaled variables, and its path with it."""
    from dataclasses import replace

    from torchgait.api import solve_phases, solver_settings

    variants = expand_variants(config_from_dict(TINY))
    P = build_problem(variants)
    x0 = initial_guess(P)
    s = replace(solver_settings(variants[0].config), max_iter=12)
    batch = solve_phases(P, x0, s)
    tall = [v.params["stature"] for v in variants].index(1.9)
    assert tall != 0
    Q = build_problem([variants[tall]])
    assert not torch.equal(P.lever[0], P.lever[tall])          # the two statures differ
    assert torch.equal(Q.lever[0], P.lever[tall])
    assert torch.equal(initial_guess(Q)[0], x0[tall])
    alone = solve_phases(Q, initial_guess(Q), s)
    assert torch.equal(alone.x[0], batch.x[tall])
    assert int(alone.iterations[0]) == int(batch.iterations[tall])
    assert alone.status[0] == batch.status[tall]


def test_worker_processes_solve_each_variant_as_one_process_does():
    """solve_in_processes: the batch in chunks on two spawned workers of one thread gives
    every variant the motion, status and iteration count of the batch solved here on one
    thread, and hands each chunk to on_chunk as it ends."""
    from dataclasses import replace

    from torchgait.api import solve_in_processes, solve_variants, solver_settings

    variants = expand_variants(config_from_dict(TINY))
    s = replace(solver_settings(variants[0].config), max_iter=12)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        one = solve_variants(variants, settings=s, workers=1)
    finally:
        torch.set_num_threads(threads)
    seen = []
    par = solve_in_processes(variants, 2, settings=s, threads=1,
                             on_chunk=lambda idx, sol: seen.append((idx, sol)))
    assert sorted(b for idx, _ in seen for b in idx) == list(range(4))
    assert torch.equal(par.x0, one.x0)           # the guess is made in the workers too
    assert torch.equal(par.result.x, one.result.x)
    assert par.result.status == one.result.status
    assert torch.equal(par.result.iterations, one.result.iterations)
    assert all(torch.equal(par.result.violation[k], one.result.violation[k])
               for k in one.result.violation)
    for idx, sol in seen:                   # a chunk's Solution holds its own variants
        assert sol.names == [variants[b].name for b in idx]
        assert torch.equal(sol.result.x, one.result.x[idx])
        assert sol.summary(0)["status"] == one.result.status[idx[0]]


class _DiesInTheWorker:
    """Settings whose unpickling ends the process it happens in (a worker's)."""

    def __reduce__(self):
        import os

        return (os._exit, (3,))


def test_a_worker_that_dies_is_an_error_not_a_hang():
    """A worker killed mid-chunk (the system's OOM killer, say) stops the solve with an
    error naming the variants and the likely cause, instead of waiting for its chunk."""
    import time

    import pytest

    from torchgait.api import solve_in_processes

    variants = expand_variants(config_from_dict(TINY))
    t0 = time.perf_counter()
    with pytest.raises(RuntimeError, match=r"a worker process died while variants .* lack "
                                           r"of memory .*run.workers = 2"):
        solve_in_processes(variants, 2, settings=_DiesInTheWorker(), threads=1)
    assert time.perf_counter() - t0 < 120


def test_workers_started_from_a_starting_worker_name_the_main_guard(monkeypatch):
    """A script without an `if __name__ == "__main__":` guard calls solve_in_processes
    again in each spawned worker as it starts; there the call says what is wrong instead
    of spawning (which multiprocessing refuses with a bootstrapping error)."""
    import multiprocessing

    import pytest

    from torchgait.api import solve_in_processes

    variants = expand_variants(config_from_dict(TINY))
    monkeypatch.setattr(multiprocessing.current_process(), "_inheriting", True,
                        raising=False)
    with pytest.raises(RuntimeError, match=r'while a worker process was starting.*'
                                           r'if __name__ == "__main__":'):
        solve_in_processes(variants, 2, threads=1)


def test_workers_are_refused_on_a_gpu():
    import pytest

    from torchgait.config import ConfigError, with_overrides

    cfg = config_from_dict(TINY)
    with pytest.raises(ConfigError, match=r"run.workers = 2: worker processes solve on the CPU"):
        config_from_dict({**TINY, "run": {"device": "cuda", "workers": 2}})
    with pytest.raises(ConfigError, match=r"run.workers = 2"):
        with_overrides(cfg, device="cuda:0", workers=2)
    with pytest.raises(ConfigError, match=r"run.workers = 0"):
        with_overrides(cfg, workers=0)
    assert with_overrides(cfg, workers=3).run.workers == 3


# ------------------------------------------------------------------ continuation
CHAINED = {**TINY, "solver": {"continuation": "slope", "descent_cycles": 2}}


def test_continuation_chains_follow_the_axis_and_group_by_the_others():
    from torchgait.api import continuation_chains

    variants = expand_variants(config_from_dict(CHAINED))
    # (slope, stature): (0, 1.6), (0, 1.9), (0.2, 1.6), (0.2, 1.9), the last axis fastest
    assert continuation_chains(variants, "slope") == [[0, 2], [1, 3]]
    assert continuation_chains(variants, "stature") == [[0, 1], [2, 3]]
    with pytest.raises(ValueError, match="'friction': variant 'run__slope0_stature1.6' has no"):
        continuation_chains(variants, "friction")


def test_transfer_keeps_the_motion_and_rescales_the_variables():
    """transfer_x: the same control points [rad, m] and durations, in the target's lever-
    scaled variables (a taller body has longer levers): x itself where source = target."""
    from torchgait.api import transfer_x

    variants = expand_variants(config_from_dict(TINY))
    P = build_problem(variants)
    x = initial_guess(P)
    short, tall = P.select([0]), P.select([1])
    assert not torch.equal(short.lever, tall.lever)
    y = transfer_x(short, x[:1], tall)
    assert torch.allclose(tall.control_points(y), short.control_points(x[:1]), rtol=1e-13,
                          atol=1e-15)
    for a, b in zip(tall.unpack(y)[1:], short.unpack(x[:1])[1:], strict=True):
        assert torch.allclose(a, b, rtol=1e-12)
    assert torch.allclose(transfer_x(short, x[:1], short), x[:1], rtol=1e-12, atol=1e-14)
    with pytest.raises(ValueError, match=r"source's \(D, n_ctrl, G\)"):
        transfer_x(build_problem(expand_variants(config_from_dict(
            {**TINY, "discretization": {"segments_per_stage": 3}}))).select([0]), x[:1], tall)


def test_a_correction_start_is_the_targets_guess_plus_the_sources_change():
    """correction_x: the target's guess plus (x - the source's guess) per control point, on
    the target's guessed durations. From the source's own guess it is the target's guess;
    onto the source itself it is x's control points on the guess's durations; the feet of a
    shorter body's solution land where the target's guess puts them, unlike transfer_x's."""
    from torchgait.api import correction_x, transfer_x

    variants = expand_variants(config_from_dict(TINY))      # statures 1.6 and 1.9 m
    P = build_problem(variants)
    short, tall = P.select([0]), P.select([1])
    g_short, g_tall = initial_guess(short), initial_guess(tall)
    assert torch.allclose(correction_x(short, g_short, tall), g_tall, rtol=1e-12, atol=1e-12)
    x = g_short.clone()
    x[:, :-(P.G + 4)] += 1e-3 * torch.randn_like(x[:, :-(P.G + 4)],
                                                generator=torch.Generator().manual_seed(0))
    x[:, -(P.G + 4):] += 0.05
    own = correction_x(short, x, short)
    assert torch.allclose(short.unpack(own)[0], short.unpack(x)[0], rtol=1e-12, atol=1e-12)
    y = correction_x(short, x, tall)
    change = short.control_points(x) - short.control_points(g_short)
    assert torch.allclose(tall.control_points(y) - tall.control_points(g_tall), change,
                          rtol=1e-10, atol=1e-12)
    for d_y, d_g, d_x in zip(tall.unpack(y)[1:], tall.unpack(g_tall)[1:],
                             short.unpack(x)[1:], strict=True):
        assert torch.allclose(d_y, d_g, rtol=1e-12)           # the guess's durations
        assert not torch.allclose(d_y, d_x, rtol=1e-3)        # not the source's
    # where the guess puts the feet: the toe targets of a correction start are the guess's
    ev_c, ev_s, ev_g = (tall.evaluate(z) for z in (y, transfer_x(short, x, tall), g_tall))
    gap_c = (ev_c.residuals["toe_target"] - ev_g.residuals["toe_target"]).abs().max()
    gap_s = (ev_s.residuals["toe_target"] - ev_g.residuals["toe_target"]).abs().max()
    assert gap_c < 0.2 * gap_s, (gap_c, gap_s)
    with pytest.raises(ValueError, match=r"correction_x: source's \(D, n_ctrl, G\)"):
        correction_x(build_problem(expand_variants(config_from_dict(
            {**TINY, "discretization": {"segments_per_stage": 3}}))).select([0]), x, tall)


def test_transfer_mode_corrects_where_the_bodies_differ():
    from torchgait.api import transfer_mode
    from torchgait.config import ConfigError

    v = expand_variants(config_from_dict(CHAINED))  # (0, 1.6), (0, 1.9), (0.2, 1.6), (0.2, 1.9)
    assert transfer_mode(v[0], v[2]) == "solution"          # the slope only
    assert transfer_mode(v[0], v[1]) == "correction"        # the stature
    assert transfer_mode(v[0], v[2], "correction") == "correction"
    assert transfer_mode(v[0], v[1], "solution") == "solution"
    with pytest.raises(ValueError, match="continuation_transfer = 'guess': must be one of"):
        transfer_mode(v[0], v[1], "guess")
    with pytest.raises(ConfigError, match="solver.continuation_transfer"):
        config_from_dict({**CHAINED, "solver": {"continuation_transfer": "guess"}})
    cfg = config_from_dict({**CHAINED, "solver": {"continuation_transfer": "solution"}})
    assert cfg.solver.continuation_transfer == "solution"


def test_a_chain_starts_each_variant_from_its_predecessors_solution():
    """solve_chains, in this process and on two workers: each chain's first variant from
    the guess, the next from its predecessor's solution; each variant ends as it does when
    solved alone from that start; the workers give the same bits; summary.json says where
    each variant started."""
    from torchgait.api import solve_variants, transfer_x

    # slopes 0 and 0.1 (CHAINED's 0.2 takes the link at 1.9 m 147 iterations, 10 s)
    variants = expand_variants(config_from_dict(
        {**CHAINED, "sweep": {"slope": [0.0, 0.1], "stature": [1.6, 1.9]}}))
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        seen = []
        sol = solve_variants(variants, workers=1, on_chunk=lambda idx, s: seen.append(idx))
        assert seen == [[0, 1], [2, 3]]          # the chains' first variants, then the next
        P, R = sol.problem, sol.result
        assert R.status[:2] == ["converged", "converged"], R.status
        guess = initial_guess(P)
        assert torch.equal(sol.x0[:2], guess[:2])
        for a, b in ((0, 2), (1, 3)):
            start = transfer_x(P.select([a]), R.x[a:a + 1], P.select([b]))
            assert torch.equal(sol.x0[b:b + 1], start)
            alone = solve_variants([variants[b]], x0=start, workers=1)
            assert torch.equal(alone.result.x[0], R.x[b])
            assert int(alone.result.iterations[0]) == int(R.iterations[b])
            assert sol.summary(b)["started_from"] == variants[a].name
        assert sol.summary(0)["started_from"] == "initial guess"
    finally:
        torch.set_num_threads(threads)
    from torchgait.api import solve_chains

    par = solve_chains(variants, [[0, 2], [1, 3]], workers=2, threads=1)
    assert torch.equal(par.result.x, R.x) and par.result.status == R.status
    assert torch.equal(par.x0, sol.x0) and par.extra == sol.extra


def test_a_chain_link_whose_predecessor_failed_starts_from_the_guess():
    from dataclasses import replace

    from torchgait.api import solve_chains, solver_settings

    variants = expand_variants(config_from_dict(CHAINED))
    s = replace(solver_settings(variants[0].config), max_iter=2)
    sol = solve_chains(variants, [[0, 2], [1, 3]], settings=s, workers=1)
    assert "converged" not in sol.result.status
    assert torch.equal(sol.x0, initial_guess(sol.problem))
    assert {b: e["started_from"] for b, e in sol.extra.items()} == dict.fromkeys(
        range(4), "initial guess")
    with pytest.raises(ValueError, match="every variant's index once"):
        solve_chains(variants, [[0, 2], [1]], workers=1)
    with pytest.raises(ValueError, match="non-empty"):
        solve_chains(variants, [[0, 1, 2, 3], []], workers=1)
    with pytest.raises(ValueError, match="first variants only"):
        solve_chains(variants, [[0, 2], [1, 3]], workers=1, starts={2: (sol.x0[2], "x")})


def _stand_in_solve(batches: list, failing: str):
    """A stand-in for api.solve_variants: x0 + 1, 'converged' but for the variant named
    `failing`; each call's variant names appended to `batches`."""
    from torchgait import api

    def fake(vs, *, x0, **kw):
        batches.append([v.name for v in vs])
        P = api.build_problem(vs)
        res = _result(P, x0 + 1.0, ["max_iter" if v.name == failing else "converged"
                                    for v in vs])
        return api.Solution(P, res, list(vs), x0, 0.0)

    return fake


def test_a_chain_goes_on_from_its_last_converged_variant(monkeypatch):
    """The bookkeeping of solve_chains in this process, with a stand-in solve (x0 + 1,
    'converged' but for the variant named): a link after a failed one starts from the last
    converged one before it; a chain's first variant from its `starts` entry; batches of at
    most run.batch_size."""
    from torchgait import api

    cfg = {**TINY, "sweep": {"stature": [1.6, 1.9], "slope": [0.0, 0.1, 0.2]},
           "run": {"batch_size": 1}, "solver": {"continuation": "slope"}}
    variants = expand_variants(config_from_dict(cfg))       # chains [0, 1, 2], [3, 4, 5]
    failing = variants[1].name
    batches = []

    monkeypatch.setattr(api, "solve_variants", _stand_in_solve(batches, failing))
    P = api.build_problem(variants)
    head = initial_guess(P.select([3]))[0] + 0.5
    sol = api.solve_chains(variants, api.continuation_chains(variants, "slope"), workers=1,
                           starts={3: (head, "an earlier run")})
    assert all(len(b) == 1 for b in batches) and len(batches) == 6
    started = {b: e["started_from"] for b, e in sol.extra.items()}
    assert started == {0: "initial guess", 1: variants[0].name, 2: variants[0].name,
                       3: "an earlier run", 4: variants[3].name, 5: variants[4].name}
    x = sol.result.x
    assert torch.equal(sol.x0[3], head)
    assert torch.equal(sol.x0[2], api.transfer_x(P.select([0]), x[:1], P.select([2]))[0])
    assert torch.equal(sol.x0[5], api.transfer_x(P.select([4]), x[4:5], P.select([5]))[0])


def test_continuation_heads_start_from_two_roots_at_the_ends():
    """continuation_heads: per group of the other axes, the chains' first variants along
    the axis from two roots at its ends, the lower half from below, the upper from above."""
    from torchgait.api import continuation_chains, continuation_heads

    cfg = {**TINY, "sweep": {"friction": [0.4, 0.5], "stature": [1.5, 1.6, 1.7, 1.8, 1.9],
                             "slope": [0.0, 0.1]}, "solver": {"continuation": "slope"}}
    variants = expand_variants(config_from_dict(cfg))
    chains = continuation_chains(variants, "slope")         # 10 chains of 2
    first = {(v.params["friction"], v.params["stature"]): b for b, v in enumerate(variants)
             if v.params["slope"] == 0.0}
    heads = continuation_heads(variants, chains, "stature")
    for f in (0.4, 0.5):
        h = [first[(f, t)] for t in (1.5, 1.6, 1.7, 1.8, 1.9)]
        # roots 1.5 and 1.9; 1.6 from 1.5; 1.7 and 1.8 from above (m // 2 = 2)
        assert h[0] not in heads and h[4] not in heads
        assert (heads[h[1]], heads[h[2]], heads[h[3]]) == (h[0], h[3], h[4])
    assert len(heads) == 6
    two = expand_variants(config_from_dict(CHAINED))        # two statures: two roots
    assert continuation_heads(two, continuation_chains(two, "slope"), "stature") == {}
    with pytest.raises(ValueError, match="continuation_heads = 'gait.mu'"):
        continuation_heads(variants, chains, "gait.mu")


def test_chains_heads_start_from_each_other_in_generations(monkeypatch):
    """solve_chains with heads, in this process, with a stand-in solve (x0 + 1, 'converged'
    but for the variant named): the roots first, then each head from its head's solution,
    a head after a failed one from the guess, then the chains' later links as before."""
    from torchgait import api

    cfg = {**TINY, "sweep": {"stature": [1.6, 1.7, 1.8, 1.9, 2.0], "slope": [0.0, 0.1]},
           "run": {"batch_size": 8}, "solver": {"continuation": "slope",
                                                "continuation_heads": "stature"}}
    variants = expand_variants(config_from_dict(cfg))   # chains [0, 1], [2, 3], ..., [8, 9]
    failing = variants[8].name                           # the root at 2.0 m
    batches = []

    monkeypatch.setattr(api, "solve_variants", _stand_in_solve(batches, failing))
    chains = api.continuation_chains(variants, "slope")
    heads = api.continuation_heads(variants, chains, "stature")
    assert heads == {2: 0, 4: 6, 6: 8}
    sol = api.solve_chains(variants, chains, workers=1, heads=heads)
    n = [v.name for v in variants]
    assert batches == [[n[0], n[8]], [n[2], n[6]], [n[4]], [n[1], n[3], n[5], n[7], n[9]]]
    started = {b: e["started_from"] for b, e in sol.extra.items() if b % 2 == 0}
    assert started == {0: "initial guess", 8: "initial guess", 2: n[0],
                       6: "initial guess", 4: n[6]}
    P, x = sol.problem, sol.result.x
    # the heads differ in stature: "auto" starts them from corrections of their guesses
    assert torch.equal(sol.x0[2], api.correction_x(P.select([0]), x[:1], P.select([2]))[0])
    assert torch.equal(sol.x0[4], api.correction_x(P.select([6]), x[6:7], P.select([4]))[0])
    assert {b: e.get("start_transfer") for b, e in sol.extra.items() if b % 2 == 0} == \
        {0: None, 8: None, 2: "correction", 6: None, 4: "correction"}
    assert all(sol.extra[b]["start_transfer"] == "solution" for b in (1, 3, 5, 7))  # 9: 8 failed
    # a head with a start of its own keeps it, and its child still starts from it
    batches.clear()
    own = api.solve_chains(variants, chains, workers=1, heads=heads,
                           starts={6: (sol.x0[6] + 0.25, "an earlier run")})
    assert own.extra[6]["started_from"] == "an earlier run"
    assert torch.equal(own.x0[6], sol.x0[6] + 0.25)
    assert own.extra[4]["started_from"] == n[6]
    assert batches[0] == [n[0], n[6], n[8]]          # 6 is a root now
    # through the config: solve_variants hands solve_chains the heads of its axis
    monkeypatch.undo()
    given = {}
    monkeypatch.setattr(api, "solve_chains", lambda vs, ch, **kw: given.update(kw) or "ok")
    assert api.solve_variants(variants, workers=1) == "ok" and given["heads"] == heads
    monkeypatch.undo()
    with pytest.raises(ValueError, match="heads link the chains' first variants only"):
        api.solve_chains(variants, chains, workers=1, heads={1: 0})
    with pytest.raises(ValueError, match="cycle"):
        api.solve_chains(variants, chains, workers=1, heads={0: 2, 2: 0})


def test_chains_heads_generations_wider_than_the_batch_are_cut_into_batches(monkeypatch):
    """A generation of the heads' tree wider than run.batch_size is solved in batches of at
    most that many, in the generation's order, before the next generation: with
    batch_size 1 every batch is one variant, in the order of the batches of 8, and every
    variant starts as it does there."""
    from torchgait import api

    cfg = {**TINY, "sweep": {"stature": [1.6, 1.7, 1.8, 1.9, 2.0], "slope": [0.0, 0.1]},
           "solver": {"continuation": "slope", "continuation_heads": "stature"}}
    runs = {}
    for width in (8, 1, 2):
        variants = expand_variants(config_from_dict({**cfg, "run": {"batch_size": width}}))
        batches = []
        monkeypatch.setattr(api, "solve_variants",
                            _stand_in_solve(batches, variants[8].name))
        chains = api.continuation_chains(variants, "slope")
        sol = api.solve_chains(variants, chains, workers=1,
                               heads=api.continuation_heads(variants, chains, "stature"))
        runs[width] = (batches, sol)
    n = [v.name for v in variants]
    wide, sol8 = runs[8]
    assert wide == [[n[0], n[8]], [n[2], n[6]], [n[4]], [n[1], n[3], n[5], n[7], n[9]]]
    assert runs[1][0] == [[b] for batch in wide for b in batch]
    assert runs[2][0] == [[n[0], n[8]], [n[2], n[6]], [n[4]], [n[1], n[3]], [n[5], n[7]],
                          [n[9]]]
    for width in (1, 2):
        sol = runs[width][1]
        assert sol.extra == sol8.extra
        assert torch.equal(sol.x0, sol8.x0) and torch.equal(sol.result.x, sol8.result.x)


def test_chains_heads_keep_a_worker_per_chain_and_are_checked(monkeypatch):
    """With heads only the roots start at once, but the pool is sized by the chains (a
    head's children and the chains' later links keep every worker busy); heads without
    chains, or naming other variants, are refused before any process starts."""
    import concurrent.futures

    from torchgait import api

    cfg = {**TINY, "sweep": {"stature": [1.6, 1.7, 1.8, 1.9, 2.0], "slope": [0.0, 0.1]},
           "solver": {"continuation": "slope"}}
    variants = expand_variants(config_from_dict(cfg))
    chains = api.continuation_chains(variants, "slope")
    heads = api.continuation_heads(variants, chains, "stature")
    sizes = []

    class Pool:
        def __init__(self, max_workers, **kw):
            sizes.append(max_workers)
            raise RuntimeError("no pool here")

    monkeypatch.setattr(concurrent.futures, "ProcessPoolExecutor", Pool)
    with pytest.raises(RuntimeError, match="no pool here"):
        api.solve_in_processes(variants, 4, chains=chains, heads=heads, threads=1)
    assert sizes == [4]                  # 5 chains, 2 roots: 4 workers, not 2
    with pytest.raises(ValueError, match="give the chains too"):
        api.solve_in_processes(variants, 2, heads=heads)
    with pytest.raises(ValueError, match="first variants only"):
        api.solve_in_processes(variants, 2, chains=chains, heads={1: 0})
    assert sizes == [4]


def test_chains_heads_on_two_workers_are_the_same_as_in_this_process():
    """The heads' schedule on two workers gives each variant the start and the bits it
    gets in this process (roots first, each head from its head)."""
    from torchgait.api import solve_variants

    cfg = {**CHAINED, "sweep": {"slope": [0.0, 0.1], "stature": [1.6, 1.75, 1.9]},
           "solver": {**CHAINED["solver"], "continuation_heads": "stature"}}
    variants = expand_variants(config_from_dict(cfg))
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        one = solve_variants(variants, workers=1)
    finally:
        torch.set_num_threads(threads)
    from torchgait.api import continuation_chains, continuation_heads, solve_chains

    chains = continuation_chains(variants, "slope")          # [0, 3], [1, 4], [2, 5]
    heads = continuation_heads(variants, chains, "stature")
    assert heads == {1: 2}                                    # 1.75 m from 1.9 m
    two = solve_chains(variants, chains, workers=2, threads=1, heads=heads)
    assert one.extra[1]["started_from"] == variants[heads[1]].name
    assert torch.equal(two.x0, one.x0) and two.extra == one.extra
    assert torch.equal(two.result.x, one.result.x) and two.result.status == one.result.status
    # a head that did not converge hands its child the guess, on the workers too
    from dataclasses import replace

    from torchgait.api import solver_settings

    s = replace(solver_settings(variants[0].config), max_iter=2)
    cut = solve_chains(variants, chains, workers=2, threads=1, heads=heads, settings=s)
    assert "converged" not in cut.result.status
    assert cut.extra[1]["started_from"] == "initial guess"
    torch.set_num_threads(1)                 # the workers make their guesses on one thread
    try:
        assert torch.equal(cut.x0, initial_guess(cut.problem))
    finally:
        torch.set_num_threads(threads)


def test_a_float32_transfer_of_durations_at_their_bound_is_finite():
    from torchgait.api import transfer_x

    variants = expand_variants(config_from_dict(TINY))
    P = build_problem(variants, dtype=torch.float32)
    x = initial_guess(P)[:1].clone()
    x[:, -(P.G + 4):] = -25.0                           # every duration at its bound
    y = transfer_x(P.select([0]), x, P.select([1]))
    assert torch.isfinite(y).all()
    assert (P.select([1]).unpack(y)[1] > P.d_min[1]).all()
