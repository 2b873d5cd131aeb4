"""Where the time of one torchgait evaluation and one solver iteration goes.

    python scripts/profile_solve.py [--batch 1] [--evals 5] [--threads 1] [--compile]
    python scripts/profile_solve.py --solve configs/level.yaml [--threads 2] [--cycles]
    python scripts/profile_solve.py --jacobian-batches 1,4,16 [--evals 5] [--threads 2]

On the paper's level walk (configs/level.yaml; --batch B tiles it into B variants):
  1. torch.profiler on --evals merit + gradient evaluations (one L-BFGS iteration's work)
     with record_function labels around the spline, kinematics, dynamics, constraints and
     cost pieces (installed by wrapping the module functions from here: the library is not
     edited), the backward pass and the L-BFGS direction update;
  2. the same on one Levenberg-Marquardt iteration: the coloured forward-mode Jacobian,
     J^T J and the Cholesky solves, one trial residual;
  3. float32 against float64: time and the relative difference of merit and gradient;
  4. with --compile, torch.compile of the merit (compile time, steady-state speed-up).
Prints a summary and writes it as JSON (--out).

With --solve CONFIG, instead: one whole solve of CONFIG's variants (the default phases
and the LM solver, as `torchgait solve` runs it), its wall time split by timers around the
pieces of solve/gauss_newton.py (the Jacobian, the normal equations, the active-set steps
and their Cholesky factorisations, the trial residuals), with call counts, and by phase
(kinematic, feasibility, full, polish, each descent round): iterations and seconds.
With --cycles too, every feasibility solve of the descent phase (one per cycle and
variant): the cost at the motion its cycle's step reached and at its end, the worst
constraint family at that motion (violation / tolerance), its iterations and status. This
costs one more evaluation per restoration (in the wall time, not in the pieces).

With --jacobian-batches B1,B2,..., instead: for the level walk tiled into each B, the
median time of one evaluation and of one LM Jacobian (the coloured forward-mode sparse
Jacobian of solve/gauss_newton.py) in float64 and float32, and the time per gait: whether
the LM solver's dominant piece gets cheaper per gait with batching.
"""

from __future__ import annotations

import argparse
import functools
import json
import statistics
import sys
import time
from pathlib import Path

import torch
from torch.profiler import ProfilerActivity, profile, record_function

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

PHASES = ("spline", "kinematics", "dynamics", "constraints", "cost", "backward",
          "lbfgs update", "jacobian", "lm linear algebra", "lm trial residual")


def _label(name, fn):
    @functools.wraps(fn)
    def wrapped(*a, **k):
        with record_function(name):
            return fn(*a, **k)
    return wrapped


def install_labels():
    """Wrap the functions GaitProblem._evaluate calls in record_function labels."""
    import torchgait.gait.problem as prob
    from torchgait import spline
    from torchgait.gait import constraints as C

    spline.evaluate = _label("spline", spline.evaluate)
    prob.forward_kinematics = _label("kinematics", prob.forward_kinematics)
    prob.igf_wrench = _label("dynamics", prob.igf_wrench)
    prob.trunk_tilt = _label("cost", prob.trunk_tilt)
    for name in ("zmp_in_bos", "foot_collision", "joint_limits", "toe_target", "static_ends",
                 "yaw_moment", "friction", "contact_slip", "contact_height", "swing_clearance"):
        setattr(C, name, _label("constraints", getattr(C, name)))


def build(B, dtype):
    from torchgait.api import build_problem
    from torchgait.config import expand_variants, load_config
    from torchgait.gait.guess import initial_guess

    vs = expand_variants(load_config(ROOT / "configs" / "level.yaml")) * B
    P = build_problem(vs, dtype=dtype, device="cpu")
    return P, initial_guess(P)


def summarise(prof, wall: float, n: int) -> dict:
    """Per-phase inclusive CPU time, operator counts and Python vs operator time."""
    evs = prof.events()
    phase = {p: 0.0 for p in PHASES}
    top_ops, self_ops = 0, 0.0
    for e in evs:
        if e.name in phase:
            phase[e.name] += e.cpu_time_total / 1e6
        if e.name.startswith("aten::"):
            self_ops += e.self_cpu_time_total / 1e6
            p = e.cpu_parent
            if p is None or not p.name.startswith("aten::"):
                top_ops += 1
    return dict(wall_s=wall, per_call_s=wall / n, ops_per_call=top_ops / n,
                aten_self_s_per_call=self_ops / n,
                outside_ops_share=max(0.0, 1 - self_ops / wall),
                phase_s_per_call={k: v / n for k, v in phase.items() if v},
                phase_share={k: v / wall for k, v in phase.items() if v})


def profile_merit(P, x, n):
    from torchgait.solve.lbfgs import History
    from torchgait.solve.penalty import SolverSettings, _Merit

    B = P.B
    merit = _Merit(P, SolverSettings())
    mask = torch.ones(B, dtype=torch.bool)
    _, r, _ = merit.violation_at(x, mask)
    lam, rho = torch.zeros_like(r), torch.full((B,), 10.0, dtype=x.dtype)
    hist = History.empty(B, x.shape[1], 30, x.dtype, "cpu")
    for _ in range(3):  # fill some memory so the two-loop recursion does real work
        hist.push(1e-3 * torch.randn_like(x), 1e-3 * torch.randn_like(x),
                  torch.ones(B, dtype=torch.bool))

    def once():
        xs = x.detach().requires_grad_(True)
        ev = P.evaluate(xs)
        rr = merit.residuals(ev)
        L = merit.merit(P, ev, rr, lam, rho)
        with record_function("backward"):
            (g,) = torch.autograd.grad(L.sum(), xs)
        with record_function("lbfgs update"):
            hist.direction(g, torch.full((B,), 1e-2, dtype=x.dtype))

    once()
    with profile(activities=[ProfilerActivity.CPU]) as prof:
        t0 = time.perf_counter()
        for _ in range(n):
            once()
        wall = time.perf_counter() - t0
    return summarise(prof, wall, n), prof


def _lsq_at(P, x):
    """The LM solver's residual (default settings) for P, with zero multipliers and rho 10
    for every variant of x (B, n): (lsq, lam (B, R), rho (B,))."""
    from torchgait.solve.gauss_newton import _LSQ
    from torchgait.solve.penalty import SolverSettings

    lsq = _LSQ(P, SolverSettings())
    _, r, _ = lsq.merit.violation_at(x, torch.ones(P.B, dtype=torch.bool))
    return lsq, torch.zeros_like(r), torch.full((P.B,), 10.0, dtype=x.dtype)


def profile_lm(P, x):
    B = P.B
    lsq, lam, rho = _lsq_at(P, x)
    with torch.no_grad():
        lsq.jacobian(P, x, lam, rho)  # the pattern and colouring, once per problem

    def once():
        with torch.no_grad():
            with record_function("jacobian"):
                F, J = lsq.jacobian(P, x, lam, rho)
            with record_function("lm linear algebra"):
                JtJ = torch.stack([Jb.T @ Jb for Jb in J])
                g = torch.stack([Jb.T @ Fb[:, None] for Jb, Fb in zip(J, F, strict=True)])
                d = JtJ.diagonal(dim1=1, dim2=2).clamp(min=1e-12)
                A = JtJ + torch.diag_embed(1e-3 * d)
                L, _ = torch.linalg.cholesky_ex(A)
                dx = -torch.cholesky_solve(g, L)[..., 0]
            with record_function("lm trial residual"):
                lsq.residual(P, x + 1e-3 * dx / dx.abs().max(), lam, rho)

    with profile(activities=[ProfilerActivity.CPU]) as prof:
        t0 = time.perf_counter()
        once()
        wall = time.perf_counter() - t0
    out = summarise(prof, wall, 1)
    out["n_colors"] = int(lsq.n_colors)
    out["jacobian_shape"] = [int(B), int(lsq.pattern.shape[0]), int(lsq.pattern.shape[1])]
    return out


def merit_fn(P, x):
    from torchgait.solve.penalty import SolverSettings, _Merit

    merit = _Merit(P, SolverSettings())
    B = P.B
    _, r, _ = merit.violation_at(x, torch.ones(B, dtype=torch.bool))
    lam, rho = torch.zeros_like(r), torch.full((B,), 10.0, dtype=x.dtype)

    def f(z):
        ev = P.evaluate(z)
        return merit.merit(P, ev, merit.residuals(ev), lam, rho).sum()
    return f


def timed_grad(f, x, k=10):
    ts = []
    for _ in range(k + 1):
        t0 = time.perf_counter()
        xs = x.detach().requires_grad_(True)
        (g,) = torch.autograd.grad(f(xs), xs)
        ts.append(time.perf_counter() - t0)
    return statistics.median(ts[1:]), g


def compare_float32(B):
    P64, x64 = build(B, torch.float64)
    P32, _ = build(B, torch.float32)
    x32 = x64.float()
    t64, g64 = timed_grad(merit_fn(P64, x64), x64)
    t32, g32 = timed_grad(merit_fn(P32, x32), x32)
    f64 = float(merit_fn(P64, x64)(x64))
    f32 = float(merit_fn(P32, x32)(x32))
    return dict(float64_s=t64, float32_s=t32, speedup=t64 / t32,
                merit_rel_diff=abs(f32 - f64) / abs(f64),
                grad_rel_diff=float((g32.double() - g64).norm() / g64.norm()))


def try_compile(B):
    P, x = build(B, torch.float64)
    f = merit_fn(P, x)
    t_eager, _ = timed_grad(f, x)
    try:
        cf = torch.compile(f, dynamic=False)
        t0 = time.perf_counter()
        xs = x.detach().requires_grad_(True)
        torch.autograd.grad(cf(xs), xs)
        t_compile = time.perf_counter() - t0
        t_comp, _ = timed_grad(cf, x)
        return dict(eager_s=t_eager, compile_s=t_compile, compiled_s=t_comp,
                    speedup=t_eager / t_comp)
    except Exception as e:  # record why, do not hide it
        return dict(eager_s=t_eager, error=f"{type(e).__name__}: {str(e)[:500]}")


def _restoration_log(gn, log: list):
    """A stand-in for gn.solve_batch_lm that appends one entry per variant of each descent
    restoration (a solve with a cost and feasible_stop) to log: the cost and the worst
    family (violation / tolerance) at its start, the cost at its end, iterations, status."""
    orig = gn.solve_batch_lm

    @functools.wraps(orig)
    def logged(problem, x0, settings=None, **kw):
        res = orig(problem, x0, settings, **kw)
        if settings is not None and settings.feasible_stop and problem.has_cost():
            with torch.no_grad():
                ev = problem.evaluate(x0)
                c0 = problem.weighted_cost(ev).tolist()
                viol = {k: (v / problem.settings.tol(k)).tolist()
                        for k, v in problem.violations(ev).items()}
            for j in range(x0.shape[0]):
                fam = max(viol, key=lambda k: viol[k][j])
                log.append(dict(start_cost=c0[j], end_cost=float(res.cost[j]),
                                worst_family=fam, worst_violation=viol[fam][j],
                                iterations=int(res.iterations[j]), status=res.status[j]))
        return res
    return orig, logged


def time_solve(config: str, cycles: bool = False) -> dict:
    """Wall time of one solve of `config`, split among the LM solver's pieces (s, calls);
    cycles: and the descent's restorations, one entry each (`_restoration_log`)."""
    import collections
    import importlib

    from torchgait.api import solve
    from torchgait.config import load_config

    gn = importlib.import_module("torchgait.solve.gauss_newton")  # torchgait.solve is a function
    secs, calls = collections.defaultdict(float), collections.Counter()
    inside = []  # the pieces running now: a trial residual is one called outside the Jacobian

    def timed(fn, label):
        @functools.wraps(fn)
        def wrapped(*a, **k):
            if label == "trial residuals" and inside:
                return fn(*a, **k)
            inside.append(label)
            t0 = time.perf_counter()
            try:
                return fn(*a, **k)
            finally:
                secs[label] += time.perf_counter() - t0
                calls[label] += 1
                inside.pop()
        return wrapped

    # per phase (the progress entries' tags): iterations and the wall time up to each
    # iteration's report since the one before it
    phases: dict = {}
    last = [time.perf_counter()]

    def on_iteration(entry):
        now = time.perf_counter()
        ph = phases.setdefault(entry.get("phase", "?"), dict(iterations=0, s=0.0))
        ph["iterations"] += 1
        ph["s"] += now - last[0]
        last[0] = now

    pieces = [(gn._LSQ, "sparse_jacobian", "jacobian (pattern included)", False),
              (gn._LSQ, "_pattern", "  of it: structural pattern", False),
              (gn._LSQ, "masked_normal", "normal equations", True),
              (gn._LSQ, "active_set_step", "active-set steps", True),
              (gn._LSQ, "factor", "  of it: cholesky", False),
              (gn._LSQ, "trial", "trial residuals", False)]
    saved = [(obj, name, obj.__dict__[name]) for obj, name, _, _ in pieces]
    restorations: list = []
    if cycles:
        orig, logged = _restoration_log(gn, restorations)
        saved.append((gn, "solve_batch_lm", orig))
        gn.solve_batch_lm = logged
    try:
        for obj, name, label, static in pieces:
            fn = timed(getattr(obj, name), label)
            setattr(obj, name, staticmethod(fn) if static else fn)
        t0 = time.perf_counter()
        sol = solve(load_config(config), progress=on_iteration)
        wall = time.perf_counter() - t0
    finally:
        for obj, name, fn in saved:
            setattr(obj, name, fn)
    R = sol.result
    out = dict(config=config, wall_s=wall, status=list(R.status), phases=phases,
               iterations=R.iterations.tolist(), evaluations=R.evaluations.tolist(),
               cost=R.cost.tolist(),
               pieces={lb: dict(s=secs[lb], calls=calls[lb]) for _, _, lb, _ in pieces
                       if lb in secs})
    print(f"{config}: {wall:.1f} s, status {out['status']}, iterations {out['iterations']}, "
          f"evaluations {out['evaluations']}, costs "
          + " ".join(f"{c:.3g}" for c in out["cost"]))
    for k, v in out["pieces"].items():
        print(f"  {k:32s} {v['s']:8.2f} s {100 * v['s'] / wall:5.1f} %  {v['calls']:6d} calls")
    print("  by phase (the first iteration's time includes the process's first Jacobian:")
    print("  its colouring, its sparsity pattern and torch's lazy imports)")
    for k, v in phases.items():
        print(f"  {k:32s} {v['s']:8.2f} s {100 * v['s'] / wall:5.1f} %  "
              f"{v['iterations']:6d} iterations")
    if cycles:
        out["restorations"] = restorations
        print("  the descent's restorations, in the order run: cost at the stepped motion ->"
              " at the end, the worst family there / tolerance, iterations, status")
        for e in restorations:
            print(f"    {e['start_cost']:9.2e} -> {e['end_cost']:9.2e}  {e['worst_family']:>14s}"
                  f" {e['worst_violation']:9.3g}  {e['iterations']:3d}  {e['status']}")
    return out


def time_jacobians(batches, evals: int) -> list[dict]:
    """Median evaluation and LM Jacobian times at each batch size, float64 and float32."""
    def median_s(fn):
        ts = []
        for _ in range(evals):
            t0 = time.perf_counter()
            fn()
            ts.append(time.perf_counter() - t0)
        return statistics.median(ts)

    rows = []
    for B in batches:
        row = dict(batch=B)
        for name, dtype in (("float64", torch.float64), ("float32", torch.float32)):
            P, x = build(B, dtype)
            lsq, lam, rho = _lsq_at(P, x)
            with torch.no_grad():
                lsq.sparse_jacobian(P, x, lam, rho, clamp=False)  # pattern and colouring
                row[f"evaluate_{name}_s"] = median_s(lambda P=P, x=x: P.evaluate(x))
                row[f"jacobian_{name}_s"] = median_s(
                    lambda P=P, x=x, lsq=lsq, lam=lam, rho=rho:
                    lsq.sparse_jacobian(P, x, lam, rho, clamp=False))
            row["n_colors"] = int(lsq.n_colors)
        row["jacobian_per_gait_float64_s"] = row["jacobian_float64_s"] / B
        row["float32_speedup"] = row["jacobian_float64_s"] / row["jacobian_float32_s"]
        rows.append(row)
    print(f"LM Jacobian of the level walk ({rows[0]['n_colors']} colours), median of {evals}:")
    print("    B   evaluate   Jacobian   per gait   float32 Jacobian (speed-up)")
    for r in rows:
        print(f"{r['batch']:5d} {1e3 * r['evaluate_float64_s']:8.1f} ms "
              f"{1e3 * r['jacobian_float64_s']:8.0f} ms "
              f"{1e3 * r['jacobian_per_gait_float64_s']:8.0f} ms "
              f"{1e3 * r['jacobian_float32_s']:8.0f} ms ({r['float32_speedup']:.2f}x)")
    return rows


def _batches(text: str) -> list[int]:
    try:
        out = [int(v) for v in text.split(",")]
    except ValueError:
        out = []
    if not out or min(out) < 1:
        raise argparse.ArgumentTypeError(f"{text!r}: expected batch sizes >= 1, e.g. 1,4,16")
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--batch", type=int, default=1)
    ap.add_argument("--evals", type=int, default=5)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--compile", action="store_true")
    ap.add_argument("--table", action="store_true", help="print the profiler's operator table")
    ap.add_argument("--out", default="profile.json")
    ap.add_argument("--solve", metavar="CONFIG",
                    help="time one whole solve of CONFIG by the LM solver's pieces instead")
    ap.add_argument("--cycles", action="store_true",
                    help="with --solve: log every descent restoration's start and end")
    ap.add_argument("--jacobian-batches", type=_batches, metavar="B1,B2,...",
                    help="time the LM Jacobian per gait at these batch sizes instead")
    args = ap.parse_args(argv)
    from torchgait.malloc import tune_malloc

    tune_malloc()   # as torchgait's CLI and worker processes do (torchgait/malloc.py)
    if args.cycles and not args.solve:
        ap.error("--cycles goes with --solve CONFIG")
    torch.set_num_threads(args.threads)
    if args.jacobian_batches:
        res = dict(threads=args.threads, torch=torch.__version__,
                   jacobian=time_jacobians(args.jacobian_batches, args.evals))
        Path(args.out).write_text(json.dumps(res, indent=2) + "\n")
        return 0
    if args.solve:
        if not Path(args.solve).is_file():
            ap.error(f"--solve {args.solve}: no such config file")
        res = time_solve(args.solve, cycles=args.cycles)
        Path(args.out).write_text(json.dumps(res, indent=2) + "\n")
        return 0
    install_labels()
    P, x = build(args.batch, torch.float64)
    res = dict(batch=args.batch, threads=args.threads, torch=torch.__version__)
    res["merit_grad"], prof = profile_merit(P, x, args.evals)
    if args.table:
        print(prof.key_averages().table(sort_by="self_cpu_time_total", row_limit=25))
    res["lm_iteration"] = profile_lm(P, x)
    res["float32"] = compare_float32(args.batch)
    if args.compile:
        res["compile"] = try_compile(args.batch)
    print(json.dumps(res, indent=2))
    Path(args.out).write_text(json.dumps(res, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
