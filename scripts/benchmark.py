"""Batched torchgait solves against sequential IPOPT and SciPy SLSQP, on one machine, in one run.

    python scripts/benchmark.py [--batches 1,4,16,64] [--repeats 3] [--max-evals 10]
        [--peers ipopt,slsqp] [--peer-variants 2] [--peer-max-time 240]
        [--dtype float64,float32] [--device cpu] [--out BENCHMARKS.md]

Problems: the paper's level walk (configs/level.yaml) at B = 1, and a sweep batch of B
variants (slopes x statures around configs/sweep_slope_stature.yaml) at every B of
--batches. torchgait solves a batch at once (torchgait.api.solve_phases, the solver and
settings of the config, budgets capped by --max-evals / --max-iter per phase and variant);
the peers solve the first --peer-variants variants of the largest sweep batch one after
another, float64, on the same formulation (torchgait/solve/nlp.py: same design vector,
initial guess, cost and un-aggregated constraints in tolerance units), each under an
iteration and wall-time cap. Every final x, torchgait's or a peer's, is judged by
torchgait's own check: converged = every family's max violation at the samples <= its
tolerance. Peer per-gait time at B is extrapolated from the variants it ran (sequential
solves scale linearly), and the table says so.

Writes the markdown report (--out, a file name, checked before any solve), the raw
numbers beside it (.json; rewritten after every case with "complete": false, so an
interrupted run keeps what it measured) and a figure beside both (.png: time per gait
against B with the peers and the goals, and the largest sweep's variants on their grid).
--render RUN.json writes the report and the figure again from a finished run's numbers,
solving nothing (beside RUN.json, with the suffixes .md and .png, unless --out is given). Medians of --repeats; the machine is noisy.
--throughput adds the building blocks (one merit + gradient, one coloured Jacobian) per B.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import statistics
import sys
import threading
import time
from dataclasses import replace
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:  # run from a checkout without installing
    sys.path.insert(0, str(ROOT))

_DTYPES = {"float64": torch.float64, "float32": torch.float32}
_COLD = "initial guess"     # started_from of a variant solved from the guess (api._origin)


# ----------------------------------------------------------------------------- problems
def level_variants(config: Path):
    from torchgait.config import expand_variants, load_config

    return expand_variants(load_config(config))


def _grid(B: int) -> tuple[int, int]:
    """B = a * b with a <= b as close as possible (slopes x statures)."""
    a = int(math.isqrt(B))
    while B % a:
        a -= 1
    return a, B // a


def sweep_variants(config: Path, B: int, continuation: str | None = None,
                   heads: str | None = None):
    """B variants: a grid of slopes in [0, 0.15] x statures in [1.55, 1.85] m; with
    continuation (an axis: slope or stature) solved along its chains (solver.continuation),
    and with heads (the other axis) the chains' first variants from each other
    (solver.continuation_heads)."""
    from torchgait.config import expand_variants, load_config

    cfg = load_config(config)
    if continuation:
        cfg = replace(cfg, solver=replace(cfg.solver, continuation=continuation))
    if heads:
        cfg = replace(cfg, solver=replace(cfg.solver, continuation_heads=heads))
    a, b = _grid(B)
    lin = lambda lo, hi, k: [round(lo + (hi - lo) * i / (k - 1), 6) for i in range(k)] \
        if k > 1 else [round((lo + hi) / 2, 6)]  # noqa: E731
    return expand_variants(replace(cfg, sweep={"slope": lin(0.0, 0.15, a),
                                               "stature": lin(1.55, 1.85, b)}))


def tiny_variants(B: int):
    """A one-step walk with two segments per stage: for the smoke test only."""
    from torchgait.config import load_config

    vs = sweep_variants(ROOT / "configs" / "sweep_slope_stature.yaml", B)
    cfg = load_config(ROOT / "configs" / "level.yaml")
    plan = replace(cfg.plan, n_steps=1, end_toe=cfg.plan.start_toe)
    disc = replace(cfg.discretization, segments_per_stage=2)
    return [replace(v, config=replace(v.config, plan=plan, discretization=disc)) for v in vs]


# ----------------------------------------------------------------------------- measuring
class PeakRSS:
    """Peak resident memory (MiB) of this process and its worker processes while the block
    runs, above its start.

    Sampled every 20 ms from /proc (Linux); nan elsewhere. On CUDA, the peak allocated
    device memory instead.
    """

    def __init__(self, device: torch.device):
        self.device, self.peak_mib = device, math.nan

    @staticmethod
    def _rss() -> float:
        """This process's resident set plus its worker processes' (--workers)."""
        import multiprocessing

        total = 0.0
        for pid in ["self"] + [str(c.pid) for c in multiprocessing.active_children()]:
            try:
                with open(f"/proc/{pid}/statm") as f:
                    total += int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2 ** 20
            except OSError:
                if pid == "self":
                    return math.nan         # not Linux; a worker that just ended counts 0
        return total

    def __enter__(self):
        if self.device.type == "cuda":
            torch.cuda.reset_peak_memory_stats(self.device)
            self._base = torch.cuda.memory_allocated(self.device) / 2 ** 20
            return self
        self._base = self._peak = self._rss()
        self._stop = threading.Event()

        def poll():
            while not self._stop.wait(0.02):
                self._peak = max(self._peak, self._rss())

        self._thread = threading.Thread(target=poll, daemon=True)
        self._thread.start()
        return self

    def __exit__(self, *exc):
        if self.device.type == "cuda":
            self.peak_mib = torch.cuda.max_memory_allocated(self.device) / 2 ** 20 - self._base
            return
        self._stop.set()
        self._thread.join()
        self.peak_mib = max(self._peak, self._rss()) - self._base


def _sync(device):
    if device.type == "cuda":
        torch.cuda.synchronize(device)


# the solver settings that scripts/benchmark.py's flags can set (--descent-target, ...)
SOLVER_FLAGS = ("descent_target", "lm_factor", "lm_row_scale", "lm_damping_run")


def torchgait_solve(variants, dtype, device, max_evals, max_iter, workers=1, solver=None):
    """One batched solve from the initial guess, or along chains where the variants' configs
    set solver.continuation (torchgait.api.solve_chains; their first variants from each
    other where solver.continuation_heads is set); returns a dict of its measurements.
    workers > 1: the batch on that many CPU processes (torchgait.api.solve_in_processes;
    the wall time includes starting them). solver: {setting: value} of SOLVER_FLAGS that
    replace the config's (a value None leaves the config's)."""
    from torchgait.api import (
        build_problem,
        continuation_chains,
        continuation_heads,
        solve_chains,
        solve_in_processes,
        solve_phases,
        solver_settings,
    )
    from torchgait.gait.guess import initial_guess

    t0 = time.perf_counter()
    s = solver_settings(variants[0].config)
    s = replace(s, max_evals=min(s.max_evals, max_evals) if max_evals else s.max_evals,
                max_iter=min(s.max_iter, max_iter) if max_iter else s.max_iter)
    s = replace(s, **{k: v for k, v in (solver or {}).items() if v is not None})
    axis = variants[0].config.solver.continuation
    started = None
    if axis is not None and len(variants) > 1:
        chains = continuation_chains(variants, axis)
        by = variants[0].config.solver.continuation_heads
        heads = None if by is None else continuation_heads(variants, chains, by)
        with PeakRSS(device) as mem:
            sol = solve_chains(variants, chains, device=device, dtype=dtype, settings=s,
                               workers=workers, heads=heads)
        P, res = sol.problem, sol.result
        started = [sol.extra[b]["started_from"] for b in range(P.B)]
    elif workers > 1 and len(variants) > 1:
        with PeakRSS(device) as mem:
            sol = solve_in_processes(variants, workers, device=device, dtype=dtype, settings=s)
        P, res = sol.problem, sol.result
    else:
        P = build_problem(variants, device=device, dtype=dtype)
        x0 = initial_guess(P)
        with PeakRSS(device) as mem:
            res = solve_phases(P, x0, s)
            _sync(device)
    wall = time.perf_counter() - t0
    worst = _worst_normalised(variants, res.x)
    return dict(wall_s=wall, per_gait_s=wall / P.B, iterations_median=_med(res.iterations),
                iterations=res.iterations.tolist(),
                iterations_max=int(res.iterations.max()),
                evaluations_median=_med(res.evaluations), evaluations_max=int(res.evaluations.max()),
                worst_violation_median=statistics.median(worst), worst_violation_max=max(worst),
                converged=sum(w <= 1.0 for w in worst), status=list(res.status),
                cost_median=_med(res.cost), costs=res.cost.tolist(),
                variants=[v.name for v in variants],
                peak_mib=mem.peak_mib, workers=workers if len(variants) > 1 else 1,
                settings=dict(inner=s.inner, max_evals=s.max_evals, max_iter=s.max_iter,
                              **{k: getattr(s, k) for k in SOLVER_FLAGS}),
                **({} if started is None else dict(continuation=axis, started_from=started)))


def _med(t: torch.Tensor) -> float:
    return float(t.double().median())


def _worst_normalised(variants, x) -> list[float]:
    """(B,) per variant: the worst family's max violation / its tolerance (<= 1: converged),
    judged in float64 on the CPU, so that a float32 or CUDA solve is held to the same check."""
    from torchgait.api import build_problem

    P = build_problem(variants, device="cpu", dtype=torch.float64)
    x = x.detach().to("cpu", torch.float64)
    with torch.no_grad():
        ev = P.evaluate(x)
        v = P.violations(ev)
    ratios = torch.stack([v[k].double() / P.settings.tol(k) for k in v], -1)
    return ratios.max(-1).values.cpu().tolist()


def peer_solve(name, variants, max_iter, max_time, chained=False):
    """Variants one after another through peer `name`, float64 on the CPU; chained: the
    variants are one chain of a continuation, and each starts from the peer's own solution
    of the last one before it that converged (as torchgait's chains do), else the guess."""
    from torchgait.api import build_problem, transfer_x
    from torchgait.gait.guess import initial_guess
    from torchgait.solve.nlp import PEERS, GaitNLP

    out = []
    last = None         # (problem, x (1, n), name) of the last converged variant
    for v in variants:
        t0 = time.perf_counter()
        P = build_problem([v], device="cpu", dtype=torch.float64)
        if chained and last is not None:
            x0 = transfer_x(last[0], last[1], P)[0].numpy()
            started = last[2]
        else:
            x0 = initial_guess(P)[0].numpy()
            started = _COLD
        with PeakRSS(torch.device("cpu")) as mem:
            nlp = GaitNLP(P)
            t_setup = time.perf_counter() - t0
            r = PEERS[name](nlp, x0, max_iter=max_iter, max_time=max_time)
        out.append(dict(variant=v.name, wall_s=time.perf_counter() - t0, setup_s=t_setup,
                        solve_s=r.wall_time, iterations=r.iterations, points=r.points,
                        jacobians=r.jacobians, converged=r.converged, worst_violation=r.worst,
                        cost=r.cost, message=r.message, eval_s=r.time_eval,
                        peak_mib=mem.peak_mib, n=nlp.n, m=nlp.m, nnz=len(nlp.jac_rows),
                        colors=nlp.n_colors, started_from=started))
        if chained and r.converged:
            last = (P, torch.as_tensor(r.x, dtype=torch.float64)[None], v.name)
        print(f"  {name} {v.name}: {out[-1]['wall_s']:.1f} s, {r.iterations} it, "
              f"converged={r.converged}, worst={r.worst:.3g}, {r.message[:60]}", flush=True)
    return out


def throughput(variants, dtype, device, repeat, with_jacobian):
    """Median s of one merit + gradient and of one coloured Jacobian of the batch."""
    from torchgait.api import build_problem
    from torchgait.gait.guess import initial_guess
    from torchgait.solve.gauss_newton import _LSQ
    from torchgait.solve.penalty import SolverSettings, _Merit

    P = build_problem(variants, device=device, dtype=dtype)
    x = initial_guess(P)
    B = P.B
    mask = torch.ones(B, dtype=torch.bool, device=x.device)
    merit = _Merit(P, SolverSettings())
    _, r, _ = merit.violation_at(x, mask)
    lam = torch.zeros_like(r)
    rho = torch.full((B,), 10.0, dtype=dtype, device=x.device)

    def timed(fn, k):
        fn()
        ts = []
        for _ in range(k):
            t0 = time.perf_counter()
            fn()
            _sync(x.device)
            ts.append(time.perf_counter() - t0)
        return statistics.median(ts)

    t_grad = timed(lambda: merit(x, mask, lam, rho), repeat)
    t_jac = math.nan
    if with_jacobian:
        lsq = _LSQ(P, SolverSettings())
        t_jac = timed(lambda: lsq.jacobian(P, x, lam, rho), max(1, repeat // 2))
    return dict(merit_grad_s=t_grad, jacobian_s=t_jac)


# ----------------------------------------------------------------------------- report
_GOAL_LEVEL_S = 10.0       # the benchmark's goals: the level walk alone in <= 10 s,
_GOAL_B64_S = 60.0         # and B = 64 variants in <= 60 s


def _sweep_axes(names: list[str]) -> dict | None:
    """{axis: [value per variant]} from sweep variant names (`<name>__slope0.1_stature1.7`),
    or None where a name does not follow that pattern (the tiny problem's, say)."""
    out: dict[str, list[float]] = {}
    for nm in names:
        if "__" not in nm:
            return None
        for tok in nm.split("__", 1)[1].split("_"):
            i = next((j for j, ch in enumerate(tok) if ch.isdigit() or ch in "-."), len(tok))
            try:
                out.setdefault(tok[:i], []).append(float(tok[i:]))
            except ValueError:
                return None
    return out if out and all(len(v) == len(names) for v in out.values()) else None


def build_figure(info: dict, rows: list[dict], peers: dict):
    """The run as a matplotlib Figure (`write_figure`), or None where there is no row."""
    if not rows:
        return None
    import matplotlib
    import numpy as np
    from matplotlib.colors import LogNorm
    from matplotlib.patches import Rectangle
    from matplotlib.ticker import FuncFormatter

    from torchgait.export.plots import _STYLE, _figure

    sweep = [r for r in rows if r["problem"] == "sweep"]
    level = [r for r in rows if r["problem"] == "level"]
    # the largest sweep batch, in float64 where the run has one
    big = max(sweep, key=lambda r: (r["B"], r["dtype"] == "float64"), default=None)
    fig = _figure((11.5, 4.6))
    with matplotlib.rc_context(_STYLE):
        ax, grid = fig.subplots(1, 2, width_ratios=[1.15, 1])
        styles = {"float64": dict(color="C0", marker="o", ls="-"),
                  "float32": dict(color="C2", marker="s", ls="--")}
        for dn in sorted({r["dtype"] for r in sweep}, key=lambda d: d != "float64"):
            rs = sorted((r for r in sweep if r["dtype"] == dn), key=lambda r: r["B"])
            st = styles.get(dn, dict(marker="^", ls=":"))
            ax.plot([r["B"] for r in rs], [r["per_gait_s"] for r in rs], lw=1.8, ms=6,
                    label=f"torchgait sweep, {dn}", **st)
            for r in rs:
                if r["converged"] < r["B"]:
                    ax.annotate(f"{r['converged']}/{r['B']} conv.", (r["B"], r["per_gait_s"]),
                                textcoords="offset points", xytext=(4, 6), fontsize=8,
                                color="C3")
        for r in level:
            st = styles.get(r["dtype"], {})
            ax.plot([1], [r["per_gait_s"]], marker="*", ms=13, ls="none",
                    color=st.get("color", "C1"), mec="k", mew=0.6,
                    label=f"level walk alone, {r['dtype']}: {r['per_gait_s']:.1f} s")
        colours = iter(["C1", "C4", "C5", "C6", "C8"])
        for name, p in peers.items():
            runs = p.get("runs", [])
            if not runs or all(x["message"].startswith("not run") for x in runs):
                continue    # refused the problem: no time to draw (the table says n/a)
            pg = peer_per_gait(runs, info.get("peer_cold_share"))
            c = next(colours, "C7")
            ax.axhline(pg, color=c, ls=":", lw=1.6,
                       label=f"{name}, one gait after another: {pg:.1f} s per gait")
            if big is not None:
                ax.annotate("", xy=(big["B"], big["per_gait_s"]), xytext=(big["B"], pg),
                            arrowprops=dict(arrowstyle="<->", color=c, lw=1.0))
                ax.text(big["B"] * 0.93, math.sqrt(pg * big["per_gait_s"]),
                        f"{pg / big['per_gait_s']:.1f}x\nper gait", ha="right", va="center",
                        fontsize=9, color=c)
        if level:
            ax.plot([1], [_GOAL_LEVEL_S], marker="_", ms=22, mew=2.2, ls="none", color="C3",
                    label=f"goal: level walk <= {_GOAL_LEVEL_S:g} s")
        if any(r["B"] == 64 for r in sweep):
            ax.plot([64], [_GOAL_B64_S / 64], marker="_", ms=22, mew=2.2, ls="none",
                    color="C3", alpha=0.55, label=f"goal: B = 64 in <= {_GOAL_B64_S:g} s")
        Bs = sorted({r["B"] for r in rows})
        ax.set_xscale("log", base=2)
        ax.set_yscale("log")
        ax.set_xticks(Bs, [str(b) for b in Bs])

        def minor(v, _):        # 2 and 5 times a power of ten, whatever the decade
            m = v / 10 ** math.floor(math.log10(v)) if v > 0 else 0.0
            return f"{v:g}" if abs(m - 2) < 1e-6 or abs(m - 5) < 1e-6 else ""

        ax.yaxis.set_major_formatter(FuncFormatter(lambda v, _: f"{v:g}"))
        ax.yaxis.set_minor_formatter(FuncFormatter(minor))
        ax.set_xlabel("variants solved at once, B")
        ax.set_ylabel("wall time per gait [s]")
        ax.set_title("time per gait (median of the repeats)", fontsize=11)
        ax.legend(loc="best", fontsize=8)
        ax.grid(True, which="major", alpha=0.3)
        # right: the largest sweep's variants on their grid
        axes = None if big is None else _sweep_axes(big.get("variants", []))
        costs = [] if big is None else big.get("costs") or []
        if axes is None or len(axes) != 2 or len(costs) != len(big["variants"]):
            grid.set_axis_off()
            grid.text(0.5, 0.5, "no sweep of slopes x statures in this run", ha="center",
                      va="center", transform=grid.transAxes)
        else:
            (xa, xv), (ya, yv) = list(axes.items())
            xs, ys = sorted(set(xv)), sorted(set(yv))
            C = np.full((len(ys), len(xs)), np.nan)
            good = [c for c in costs if math.isfinite(c) and c > 0]
            floor = min(good) / 10 if good else 1e-16   # a zero cost: a decade below the rest
            for i, (u, v) in enumerate(zip(xv, yv, strict=True)):
                c = costs[i]
                C[ys.index(v), xs.index(u)] = max(c, floor) if math.isfinite(c) else np.nan
            lo = float(np.nanmin(C)) if np.isfinite(C).any() else floor
            hi = float(np.nanmax(C)) if np.isfinite(C).any() else floor
            im = grid.imshow(C, origin="lower", aspect="auto", cmap="viridis",
                             norm=LogNorm(vmin=lo, vmax=max(hi, lo * 10)))
            its = big.get("iterations") or [None] * len(xv)
            status = big.get("status") or ["converged"] * len(xv)
            for i, (u, v) in enumerate(zip(xv, yv, strict=True)):
                cx, cy = xs.index(u), ys.index(v)
                if its[i] is not None:
                    dark = not np.isfinite(C[cy, cx]) or float(im.norm(C[cy, cx])) < 0.5
                    grid.text(cx, cy, str(its[i]), ha="center", va="center", fontsize=7.5,
                              color="w" if dark else "k")
                if status[i] != "converged":
                    grid.add_patch(Rectangle((cx - 0.5, cy - 0.5), 1, 1, fill=False, ec="C3",
                                             lw=2.0))
            grid.set_xticks(range(len(xs)), [f"{v:.3g}" for v in xs], rotation=45)
            grid.set_yticks(range(len(ys)), [f"{v:.3g}" for v in ys])
            grid.set_xlabel(xa)
            grid.set_ylabel(ya)
            fig.colorbar(im, ax=grid, label="cost (UTP, the paper's scale)")
            chained = f", along chains of {info['continuation']}" \
                if info.get("continuation") else ""
            grid.set_title(f"B = {big['B']}, {big['dtype']}{chained}: {big['converged']}/"
                           f"{big['B']} converged in {big['wall_s']:.0f} s\n(number: LM "
                           "iterations; red outline: solver status not converged)",
                           fontsize=10)
        fig.suptitle(f"torchgait on {info.get('cpu', '?')} ({info.get('cpu_count', '?')} "
                     f"CPUs), torch {info.get('torch', '?')}, {info.get('device', '?')}",
                     fontsize=11)
    return fig


def write_figure(path: Path, info: dict, rows: list[dict], peers: dict) -> Path | None:
    """The run as a picture (PNG at `path`, written atomically): time per gait against B
    for each dtype, the level walk, the peers' sequential time per gait and the goals
    (left); the largest sweep batch's variants (float64 where the run has it) on their grid
    of slopes x statures, coloured by cost, with their iterations written in and those
    whose solver status is not `converged` outlined (right). Returns the path, or None
    where there is no row to draw."""
    from torchgait.export.plots import _save

    fig = build_figure(info, rows, peers)
    if fig is None:
        return None
    return _save(fig, path)[0]


def _median_row(runs: list[dict]) -> dict:
    keys = [k for k, v in runs[0].items() if isinstance(v, (int, float)) and not isinstance(v, bool)]
    row = {k: statistics.median(r[k] for r in runs) for k in keys}
    row["converged"] = min(r["converged"] for r in runs)  # the worst repeat: honest
    row["status"] = runs[0]["status"]
    for k in ("costs", "variants", "iterations", "continuation", "started_from"):
        if k in runs[0]:
            row[k] = runs[0][k]
    row["settings"] = runs[0]["settings"]
    row["repeats"] = len(runs)
    row["wall_s_all"] = [r["wall_s"] for r in runs]
    return row


def peer_per_gait(runs: list[dict], cold_share: float | None) -> float:
    """A peer's time per gait (s) from its runs: their mean; for a chain (runs that record
    started_from, cold_share the share of torchgait's variants that start from the guess,
    chains / B), cold_share x the mean of the runs from the guess + the rest x the mean of
    those from a neighbour, so that the peer's mix of cold and warm starts is torchgait's
    (with solver.continuation_heads, cold_share counts the heads' roots only)."""
    cold = [r["wall_s"] for r in runs if r.get("started_from", _COLD) == _COLD]
    warm = [r["wall_s"] for r in runs if r.get("started_from", _COLD) != _COLD]
    if cold_share is None or not cold or not warm:
        return statistics.fmean(r["wall_s"] for r in runs)
    return cold_share * statistics.fmean(cold) + (1 - cold_share) * statistics.fmean(warm)


def _fmt(v, spec=".3g"):
    return "n/a" if v is None or (isinstance(v, float) and math.isnan(v)) else format(v, spec)


def write_report(out: Path, info: dict, rows: list[dict], peers: dict, thr: list[dict],
                 fig: Path | None = None):
    """The markdown report at `out`; fig: the run's figure (`write_figure`), linked from it
    by its file name (so it belongs beside `out`), or None."""
    out.write_text(_report_text(out, info, rows, peers, thr, fig))


def _report_text(out: Path, info: dict, rows: list[dict], peers: dict, thr: list[dict],
                 fig: Path | None = None) -> str:
    """`write_report`'s markdown."""
    # BENCHMARKS.md: the hand-written summary (where the goals stand, what changed) first,
    # then this run, then the hand-written notes (docs/benchmark_summary.md and _notes.md)
    summary = ROOT / "docs" / "benchmark_summary.md"
    top = out.name == "BENCHMARKS.md" and summary.exists()
    L = ["# torchgait benchmarks", ""]
    if top:
        L += [summary.read_text().rstrip(), "", "## The run this file was written by", ""]
    L += [
         f"Machine: {info['cpu']} ({info['cpu_count']} logical CPUs visible), "
         f"{info['machine']}, {info['os']}. Device: {info['device']}. "
         f"torch {info['torch']} with {info['threads']} intra-op threads"
         + (f" (torchgait's batches of B > 1 on {info['workers']} worker processes of "
            f"{max(1, info['threads'] // info['workers'])} thread(s) each)"
            if info.get("workers", 1) > 1 else "") + "; "
         f"Python {info['python']}; numpy {info['numpy']}; scipy {info['scipy']}; "
         f"cyipopt {info['cyipopt']}; Ipopt {info['ipopt']}.", "",
         f"Command: `{info['command']}` ({info['total_s'] / 60:.1f} min in all).", "",
         _cache_line(info.get("pattern_cache")), "",
         *([] if info.get("malloc_tuned") is None else [
             "The C allocator " + ("kept the solver's large blocks for reuse (glibc's "
                                     "mallopt, torchgait/malloc.py; TORCHGAIT_MALLOC=off "
                                     "leaves it alone)."
                                     if info["malloc_tuned"] else
                                     "was left at its defaults (TORCHGAIT_MALLOC=off, or not "
                                     "glibc)."),
             ""]),
         f"torchgait: `{info['solver']}`, budget per variant and phase "
         f"max_evals = {info['max_evals']}, max_iter = {info['max_iter']} "
         "(each phase the settings run gets it). Times are wall seconds "
         f"from building the problem to the solution, medians over the repeats (`rep.`); "
         "`conv.` counts variants whose every constraint family meets its tolerance at the "
         "samples (torchgait's check, worst repeat); `worst viol.` is the median over the "
         "variants of the worst family's max violation divided by its tolerance (<= 1 is "
         "feasible); `cost` is the median weighted cost (the paper's UTP scale); peak memory "
         "is the resident-set growth during the solve (the worker processes' included)."
         + (f" The sweep batches were solved along chains of `{info['continuation']}` "
            "(solver.continuation): the variants that differ only in it, in its order, each "
            "from the solution of its predecessor (the first from the guess)."
            if info.get("continuation") else "")
         + (f" The chains' first variants started from each other along "
            f"`{info['continuation_heads']}` (solver.continuation_heads), from two roots at "
            "its ends." if info.get("continuation_heads") else "")
         + (f" torchgait's descent phase stopped each variant at its first cost at or below "
            f"{info['descent_target']:g} (solver.descent_target; the peers' stop is their own)."
            if info.get("descent_target") else "")
         + (f" torchgait factorised its normal matrices with solver.lm_factor = "
            f"`{info['lm_factor']}`." if info.get("lm_factor") else "")
         + (f" torchgait weighted the constraint rows of its solves without a cost with "
            f"solver.lm_row_scale = {info['lm_row_scale']:g}."
            if info.get("lm_row_scale") else "")
         + (" torchgait's constraint rows were not weighted (solver.lm_row_scale = 0)."
            if info.get("lm_row_scale") == 0 else "")
         + (f" torchgait's LM damping came down over good steps in a row with "
            f"solver.lm_damping_run = {info['lm_damping_run']:g}"
            + (" (Nielsen's update)" if info["lm_damping_run"] == 1 else "") + "."
            if info.get("lm_damping_run") is not None else ""), "",
         *([f"![time per gait against B, and the largest sweep's variants]("
            f"{f'<{fig.name}>' if ' ' in fig.name else fig.name})", "",
            f"`{fig.name}`, beside this file: time per gait against B, with the level walk, "
            "the peers and the goals (left); the largest float64 sweep batch's variants on "
            "their grid, coloured by cost, with their iterations (right).", ""]
           if fig is not None else []),
         "## torchgait, batched", "",
         "| problem | dtype | B | wall (s) | per gait (s) | iterations (median / max) | "
         "evaluations (median / max) | worst viol. (median / max) | conv. | cost | peak MiB "
         "| rep. |",
         "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        L.append(f"| {r['problem']} | {r['dtype']} | {r['B']} | {_fmt(r['wall_s'], '.1f')} | "
                 f"{_fmt(r['per_gait_s'], '.2f')} | {r['iterations_median']:.0f} / "
                 f"{r['iterations_max']:.0f} | {r['evaluations_median']:.0f} / "
                 f"{r['evaluations_max']:.0f} | {_fmt(r['worst_violation_median'])} / "
                 f"{_fmt(r['worst_violation_max'])} | {r['converged']}/{r['B']} | "
                 f"{_fmt(r.get('cost_median'))} | {_fmt(r['peak_mib'], '.0f')} | "
                 f"{r['repeats']} |")
    L += ["", "## Peers, sequential, float64, CPU", ""]
    for name, p in peers.items():
        if "missing" in p:
            L.append(f"- **{name}**: not run: {p['missing']}")
    ran = {k: p for k, p in peers.items() if "runs" in p}
    if ran:
        L += ["", f"Each peer solved the first {info['peer_variants']} variant(s) of the "
              f"B = {info['peer_B']} sweep batch one after another, capped at "
              f"{info['peer_max_iter']} iterations and {info['peer_max_time']:g} wall s per "
              "variant; per-gait time is the mean over those variants (setup, i.e. the "
              "Jacobian's sparsity pattern and colouring, included), and the peer's time "
              "for B gaits is extrapolated as B x that, since a peer solves one gait after "
              "another."
              + (f" With the continuation the peers solved the first chain's variants, each "
                 f"from the peer's own solution of the one before it; the per-gait time is "
                 f"weighted as torchgait's batch is made: {info['peer_cold_share']:.3f} x the "
                 f"mean of the runs from the guess + the rest x the mean of those from a "
                 f"neighbour (`peer_per_gait`)." if info.get("peer_cold_share") else ""), "",
              "| peer | variants run | per gait (s) | iterations (mean) | f+grad / Jacobian "
              "evals (mean) | worst viol. (median) | conv. | cost (median) | stop reason "
              "(first) |",
              "|---|---|---|---|---|---|---|---|---|"]
        for name, p in ran.items():
            rs = p["runs"]
            mean = lambda k: statistics.fmean(r[k] for r in rs)  # noqa: E731,B023
            L.append(f"| {name} | {len(rs)} | "
                     f"{peer_per_gait(rs, info.get('peer_cold_share')):.1f} | "
                     f"{mean('iterations'):.0f} | "
                     f"{mean('points'):.0f} / {mean('jacobians'):.0f} | "
                     f"{_fmt(statistics.median(r['worst_violation'] for r in rs))} | "
                     f"{sum(r['converged'] for r in rs)}/{len(rs)} | "
                     f"{_fmt(statistics.median(r['cost'] for r in rs))} | "
                     f"{rs[0]['message'][:70]} |")
        L += ["", "### torchgait / peer, per-gait time (< 1: torchgait is faster)", "",
              "| problem | dtype | B | torchgait per gait (s) | conv. | " +
              " | ".join(f"{k} per gait (s, extrapolated) | ratio torchgait/{k}" for k in ran) +
              " |", "|---|---|---|---|---|" + "---|---|" * len(ran)]
        for r in rows:
            cells = []
            for _name, p in ran.items():
                if all(x["message"].startswith("not run") for x in p["runs"]):
                    cells += ["not run", "n/a"]  # refused the problem: no time to compare
                    continue
                st = r.get("started_from")      # this row's own share of cold starts
                share = (sum(x == _COLD for x in st) / len(st) if st
                         else info.get("peer_cold_share"))
                pg = peer_per_gait(p["runs"], share)
                cells += [f"{pg:.1f}", f"{r['per_gait_s'] / pg:.3f}"]
            L.append(f"| {r['problem']} | {r['dtype']} | {r['B']} | {r['per_gait_s']:.2f} | "
                     f"{r['converged']}/{r['B']} | " + " | ".join(cells) + " |")
        L += ["", "The ratio compares time per gait under each solver's budget, not time to "
              "a converged gait, unless both converged counts are full. The variants are the "
              f"same only in the B = {info['peer_B']} row, and only when the peers ran all "
              f"{info['peer_B']} of them: a B row solves the B-point grid of slopes x "
              "statures (B = 1: its midpoint), the peers the first variants of the largest."]
    if thr:
        L += ["", "## Building blocks", "",
              "| dtype | B | merit + grad (ms) | per gait (ms) | coloured Jacobian (s) | "
              "per gait (s) |", "|---|---|---|---|---|---|"]
        for t in thr:
            L.append(f"| {t['dtype']} | {t['B']} | {t['merit_grad_s'] * 1e3:.1f} | "
                     f"{t['merit_grad_s'] / t['B'] * 1e3:.2f} | {_fmt(t['jacobian_s'], '.2f')} | "
                     f"{_fmt(t['jacobian_s'] / t['B'], '.3f')} |")
    if info.get("notes"):
        L += ["", "## Notes", ""] + [f"- {n}" for n in info["notes"]]
    notes = ROOT / "docs" / "benchmark_notes.md"
    if out.name == "BENCHMARKS.md" and notes.exists():  # hand-written: install, profile
        L += ["", notes.read_text().rstrip()]
    return "\n".join(L) + "\n"


def _pattern_cache_state() -> dict:
    """Where the on-disk cache of the LM's sparsity patterns is and how many it held at the
    start (torchgait/cache.py): a run that found them stored did not pay for finding them."""
    from torchgait import cache

    d = cache.cache_dir()
    if d is None:
        return dict(dir=None, patterns_at_start=0)
    return dict(dir=str(d), patterns_at_start=len(list((d / "lm_pattern").glob("*.pt"))))


def _cache_line(state: dict | None) -> str:
    if not state:
        return ""
    if state["dir"] is None:
        return ("Sparsity-pattern cache: off (TORCHGAIT_CACHE_DIR); each process found its "
                "patterns.")
    n = state["patterns_at_start"]
    return (f"Sparsity-pattern cache: `{state['dir']}`, {n} stored pattern(s) at the start"
            + (" (a process that found its structure's there checked it at one point "
               "instead of finding it, about 1 s less on the paper's walk)." if n else
               " (the first process of each structure found it)."))


def _versions() -> dict:
    import numpy

    v = dict(numpy=numpy.__version__, scipy="missing", cyipopt="missing", ipopt="missing")
    try:
        import scipy
        v["scipy"] = scipy.__version__
    except ImportError:
        pass
    try:
        import cyipopt
        v["cyipopt"] = cyipopt.__version__
        v["ipopt"] = getattr(cyipopt, "IPOPT_VERSION", None) or "unknown"
        if isinstance(v["ipopt"], tuple):
            v["ipopt"] = ".".join(map(str, v["ipopt"]))
    except Exception:
        pass
    return v


def _cpu_name() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown CPU"


def _csv(kind):
    return lambda s: [kind(x) for x in s.split(",") if x]


def _render(ap, src: Path, out: Path) -> int:
    """--render: the report and figure of a finished run, from its raw numbers."""
    why = None
    try:
        data = json.loads(src.read_text())
    except OSError as e:
        ap.error(f"--render {str(src)!r}: cannot read it ({e.strerror})")
    except json.JSONDecodeError as e:
        ap.error(f"--render {str(src)!r}: not JSON ({e.msg}, line {e.lineno})")
    except ValueError as e:        # not UTF-8 text, say
        ap.error(f"--render {str(src)!r}: not JSON text ({e})")
    if not isinstance(data, dict):
        why = f"a JSON {type(data).__name__}, not an object"
    else:
        missing = [k for k in ("info", "rows", "peers") if k not in data]
        if missing:
            why = f"no {', '.join(missing)}: an interrupted run keeps only its rows and peers"
        elif data.get("complete") is not True:
            why = '"complete" is not true'
    if why is None:
        try:
            # malformed numbers raise here, before anything is written
            _report_text(out, data["info"], data["rows"], data["peers"],
                         data.get("throughput", []), out.with_suffix(".png"))
        except (KeyError, TypeError, AttributeError, ValueError) as e:
            why = f"{type(e).__name__}: {e}"
    if why is not None:
        ap.error(f"--render {str(src)!r}: not a finished run's raw numbers ({why})")
    fig = _figure_or_warn(out.with_suffix(".png"), data["info"], data["rows"], data["peers"])
    write_report(out, data["info"], data["rows"], data["peers"], data.get("throughput", []), fig)
    print(f"wrote {out}" + (f" and {fig}" if fig else "") + f" from {src}")
    return 0


def _figure_or_warn(path: Path, info: dict, rows: list[dict], peers: dict) -> Path | None:
    """`write_figure`, or None with a warning where drawing fails: a finished run's report
    must not be lost to its picture."""
    try:
        return write_figure(path, info, rows, peers)
    except Exception as e:  # noqa: BLE001 -- any drawing error; the report is what matters
        print(f"warning: the figure {str(path)!r} was not written ({type(e).__name__}: {e})",
              file=sys.stderr)
        return None


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--batches", type=_csv(int), default=[1, 4, 16, 64])
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--repeats-large", type=int, default=1,
                    help="repeats for B >= --large-batch (their solves take minutes)")
    ap.add_argument("--large-batch", type=int, default=16)
    ap.add_argument("--float32-max-batch", type=int, default=16,
                    help="largest B solved in float32 (float64 runs every B)")
    ap.add_argument("--max-evals", type=int, default=4,
                    help="torchgait evaluation budget per variant and phase (0: the config's)")
    ap.add_argument("--max-iter", type=int, default=0, help="iteration budget (0: the config's)")
    ap.add_argument("--dtype", type=_csv(str), default=["float64", "float32"])
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--threads", type=int, default=0, help="torch threads (0: torch's default)")
    ap.add_argument("--workers", type=int, default=1,
                    help="CPU processes per torchgait batch, the threads divided among them "
                         "(1: the batch in this process)")
    ap.add_argument("--problems", type=_csv(str), default=["level", "sweep"])
    ap.add_argument("--peers", type=_csv(str), default=["ipopt", "slsqp"],
                    help="comma-separated peers (ipopt, slsqp), or none")
    ap.add_argument("--peer-variants", type=int, default=1)
    ap.add_argument("--peer-max-iter", type=int, default=3000)
    ap.add_argument("--peer-max-time", type=float, default=180.0, help="wall s per peer variant")
    ap.add_argument("--throughput", action="store_true", help="also time merit+grad / Jacobian")
    ap.add_argument("--continuation", default="", choices=["", "slope", "stature"],
                    help="solve the sweep batches along chains of this axis, each variant "
                         "from its solved neighbour (solver.continuation), and the peers "
                         "along the first chain likewise ('': every variant from the guess)")
    ap.add_argument("--continuation-heads", default="", choices=["", "slope", "stature"],
                    help="with --continuation, the chains' first variants also start from "
                         "each other along this axis, from two roots at its ends "
                         "(solver.continuation_heads; '': each from the guess)")
    ap.add_argument("--descent-target", type=float, default=None,
                    help="torchgait's solver.descent_target: the descent phase stops a variant "
                         "at a cost at or below this (default: the config's)")
    ap.add_argument("--lm-factor", default=None, choices=["envelope", "dense"],
                    help="torchgait's solver.lm_factor: how the LM factorises its normal "
                         "matrices (default: the config's)")
    ap.add_argument("--lm-row-scale", type=float, default=None,
                    help="torchgait's solver.lm_row_scale: the weights of the constraint rows "
                         "in the LM's solves without a cost (0: off; default: the config's)")
    ap.add_argument("--lm-damping-run", type=float, default=None,
                    help="torchgait's solver.lm_damping_run: how far good LM steps in a row "
                         "take the damping down (1: Nielsen's update; default: the config's)")
    ap.add_argument("--tiny", action="store_true", help="a one-step problem (smoke test)")
    ap.add_argument("--config", default=str(ROOT / "configs" / "level.yaml"))
    ap.add_argument("--sweep-config", default=str(ROOT / "configs" / "sweep_slope_stature.yaml"))
    ap.add_argument("--out", default=None,
                    help="the report's file name (default: BENCHMARKS.md in the checkout; "
                         "with --render, the raw numbers' name with the suffix .md)")
    ap.add_argument("--render", metavar="RUN.json", default=None,
                    help="solve nothing: write --out's report and figure from the raw numbers "
                         "of a finished run (its .json)")
    args = ap.parse_args(argv)
    from torchgait.malloc import tune_malloc

    malloc_tuned = tune_malloc()   # as torchgait's CLI and worker processes do (malloc.py)
    if args.out is None:
        args.out = str(Path(args.render).with_suffix(".md") if args.render is not None
                       else ROOT / "BENCHMARKS.md")
    out = Path(args.out)
    # checked before any solve: a run of an hour must not end on an unwritable report
    if out.is_dir():
        ap.error(f"--out {args.out!r} is a directory: give the report's file name (the raw "
                 f"numbers go beside it, with the suffix .json)")
    if not out.parent.is_dir():
        ap.error(f"--out {args.out!r}: the folder {str(out.parent)!r} does not exist")
    raw = out.with_suffix(".json")
    if raw == out:
        ap.error(f"--out {args.out!r} ends in .json, the name of the raw numbers beside the "
                 f"report: give the report's file name (e.g. {str(out.with_suffix('.md'))!r})")
    if out.suffix.lower() == ".png":
        ap.error(f"--out {args.out!r} ends in .png, the name of the figure beside the report: "
                 f"give the report's file name (e.g. {str(out.with_suffix('.md'))!r})")
    if args.render is not None:
        return _render(ap, Path(args.render), out)
    if args.continuation_heads and (not args.continuation
                                    or args.continuation_heads == args.continuation):
        ap.error(f"--continuation-heads {args.continuation_heads}: needs --continuation along "
                 "the other axis")
    if args.continuation and args.tiny:
        ap.error("--continuation with --tiny: the tiny problem's variants are not a sweep of "
                 "slopes and statures")
    if args.descent_target is not None and not (math.isfinite(args.descent_target)
                                                and args.descent_target >= 0):
        ap.error(f"--descent-target {args.descent_target!r}: allowed a finite number >= 0 "
                 "(0: no target)")
    if args.lm_row_scale is not None and not (math.isfinite(args.lm_row_scale)
                                              and args.lm_row_scale >= 0):
        ap.error(f"--lm-row-scale {args.lm_row_scale!r}: allowed a finite number >= 0 (0: off)")
    if args.lm_damping_run is not None and not (math.isfinite(args.lm_damping_run)
                                                and args.lm_damping_run >= 1):
        ap.error(f"--lm-damping-run {args.lm_damping_run!r}: allowed a finite number >= 1 "
                 "(1: Nielsen's update)")
    if args.peers == ["none"]:
        args.peers = []
    for d in args.dtype:
        if d not in _DTYPES:
            ap.error(f"--dtype {d!r}: allowed {sorted(_DTYPES)}")
    if args.threads:
        torch.set_num_threads(args.threads)
    device = torch.device(args.device)
    if args.workers < 1 or (args.workers > 1 and device.type != "cpu"):
        ap.error(f"--workers {args.workers}: allowed an integer >= 1, and 1 on a GPU "
                 "(worker processes solve on the CPU)")
    if device.type == "cuda" and not torch.cuda.is_available():
        print("--device cuda: no CUDA device here (torch.cuda.is_available() is False)")
        return 2
    t_all = time.perf_counter()
    pattern_cache = _pattern_cache_state()

    def variants(problem, B):
        if args.tiny:
            return tiny_variants(B)
        return level_variants(args.config) if problem == "level" else \
            sweep_variants(Path(args.sweep_config), B, args.continuation or None,
                           args.continuation_heads or None)

    def checkpoint():
        # the raw numbers so far, after every case: an interrupted run keeps them
        raw.write_text(json.dumps(dict(complete=False, rows=rows, peers=peers), indent=2,
                                  default=str) + "\n")

    flags = {k: getattr(args, k) for k in SOLVER_FLAGS}
    cases = [(p, B) for p in args.problems for B in ([1] if p == "level" else args.batches)]
    # one untimed solve first: imports, lazily built tables and allocator warm-up
    torchgait_solve(variants(*cases[0]), _DTYPES[args.dtype[0]], device, 1, 1)
    rows, thr, peers = [], [], {}
    for dn in args.dtype:
        for problem, B in cases:
            if dn == "float32" and B > args.float32_max_batch:
                continue
            vs = variants(problem, B)
            runs = []
            n_rep = args.repeats_large if B >= args.large_batch else args.repeats
            for k in range(n_rep):
                runs.append(torchgait_solve(vs, _DTYPES[dn], device, args.max_evals, args.max_iter,
                                            args.workers, flags))
                r = runs[-1]
                print(f"torchgait {problem} {dn} B={B:3d} repeat {k}: {r['wall_s']:7.1f} s "
                      f"({r['per_gait_s']:6.2f} s/gait), converged {r['converged']}/{B}, "
                      f"worst viol/tol {r['worst_violation_max']:.3g}, "
                      f"peak {r['peak_mib']:.0f} MiB", flush=True)
            rows.append(dict(problem=problem, dtype=dn, B=B, **_median_row(runs), runs=runs))
            checkpoint()
            if args.throughput and problem == "sweep":
                thr.append(dict(dtype=dn, B=B, **throughput(vs, _DTYPES[dn], device,
                                                            max(3, args.repeats), B <= 16)))

    from torchgait.solve.nlp import peer_available

    peer_B = max(args.batches)
    pvs = variants("sweep", peer_B)
    chains = None
    if args.continuation:
        from torchgait.api import continuation_chains

        # the peers follow the first chain, as far as --peer-variants goes
        chains = continuation_chains(pvs, args.continuation)
        # torchgait's share of variants from the guess: the chains' first variants, or with
        # heads only their roots
        cold_n = len(chains)
        if args.continuation_heads:
            from torchgait.api import continuation_heads

            cold_n -= len(continuation_heads(pvs, chains, args.continuation_heads))
        pvs = [pvs[b] for b in chains[0]]
    pvs = pvs[:args.peer_variants]
    for name in args.peers:
        why = peer_available(name)
        if why is not None:
            print(f"peer {name}: not run ({why})")
            peers[name] = {"missing": why}
            continue
        print(f"peer {name}: {len(pvs)} variant(s), sequential", flush=True)
        peers[name] = {"runs": peer_solve(name, pvs, args.peer_max_iter, args.peer_max_time,
                                          chained=chains is not None)}
        checkpoint()

    from torchgait.solve.penalty import SolverSettings

    base = level_variants(args.config)[0].config
    cmd = "python scripts/benchmark.py " + " ".join(a if " " not in a else repr(a)
                                                     for a in (argv if argv is not None
                                                               else sys.argv[1:]))
    info = dict(torch=torch.__version__, threads=torch.get_num_threads(), workers=args.workers,
                machine=platform.machine(), cpu=_cpu_name(), cpu_count=os.cpu_count(),
                os=platform.platform(terse=True), python=platform.python_version(),
                device=str(device) if device.type == "cpu" else torch.cuda.get_device_name(device),
                command=cmd.strip(), repeats=args.repeats, max_evals=args.max_evals or "config",
                max_iter=args.max_iter or "config",
                solver=f"inner={base.solver.inner}, method={base.solver.method}, "
                       f"kinematic_phase={base.solver.kinematic_phase}",
                peer_variants=len(pvs), peer_B=peer_B, peer_max_iter=args.peer_max_iter,
                peer_max_time=args.peer_max_time, total_s=time.perf_counter() - t_all,
                continuation=args.continuation or None, **flags,
                peer_cold_share=None if chains is None else cold_n / peer_B,
                continuation_heads=args.continuation_heads or None,
                defaults=dict(vars(SolverSettings())), pattern_cache=pattern_cache,
                malloc_tuned=malloc_tuned,
                **_versions(),
                notes=["No GPU was available to this run: `--device cuda` was not measured."]
                if device.type == "cpu" else [])
    raw.write_text(json.dumps(dict(complete=True, info=info, rows=rows, peers=peers,
                                   throughput=thr), indent=2, default=str) + "\n")
    fig = _figure_or_warn(out.with_suffix(".png"), info, rows, peers)
    write_report(out, info, rows, peers, thr, fig)
    print(f"wrote {out}, {raw}" + (f" and {fig}" if fig else ""))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
