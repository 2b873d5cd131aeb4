"""From a validated config to a solved batch and its files.

config (RunConfig) -> variants -> GaitProblem (B variants) -> solve_batch -> Solution
Solution -> results.npz, summary.json per variant (export/results.py); USD and plots
are written by the CLI from the results files only.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field, fields, replace

import numpy as np
import torch

from .config import CONTINUATION_TRANSFERS, RunConfig, Variant, expand_variants
from .dynamics import slope_gravity
from .gait.guess import initial_guess
from .gait.problem import GaitProblem, ProblemSettings
from .gait.stepping import make_plan, walk_stages
from .malloc import tune_malloc
from .model.anthropometry import Anthropometry, scale_skeleton
from .model.skeleton import load_skeleton
from .solve.penalty import SolveResult, SolverSettings, solve_batch

_DTYPES = {"float32": torch.float32, "float64": torch.float64}


def _check_same_structure(variants: list[Variant]) -> RunConfig:
    base = variants[0].config
    for v in variants[1:]:
        c = v.config
        for key in ("discretization", "solver", "cost"):
            if getattr(c, key) != getattr(base, key):
                raise ValueError(f"variant {v.name!r}: {key} differs from {variants[0].name!r}; "
                                 "variants solved in one batch must share it")
        if (c.plan.n_steps, c.plan.first_stance) != (base.plan.n_steps, base.plan.first_stance):
            raise ValueError(f"variant {v.name!r}: the stage sequence differs from the batch's")
        if c.model_path != base.model_path:
            raise ValueError(f"variant {v.name!r}: model file differs from the batch's")
    return base


def problem_settings(cfg: RunConfig) -> ProblemSettings:
    d = cfg.discretization
    return ProblemSettings(segments_per_stage=d.segments_per_stage,
                           samples_per_segment=d.samples_per_segment,
                           cost_weights=cfg.cost.weights(), tolerances=dict(d.tolerances),
                           utp_top=cfg.cost.utp_top, yaw_rows=d.yaw_rows)


def solver_settings(cfg: RunConfig) -> SolverSettings:
    """The solver's settings from the config's `solver:` section: every key the two share
    (the config's defaults are the solver's; tests/test_config.py checks both), so that a
    key added to both cannot be left behind here. warm_start is the API's, not the solver's."""
    s = cfg.solver
    keys = {f.name for f in fields(SolverSettings)}
    kw = {f.name: getattr(s, f.name) for f in fields(s) if f.name in keys}
    kw["homotopy"] = tuple(kw["homotopy"])
    return SolverSettings(**kw)


def build_problem(variants: list[Variant], *, device=None, dtype=None) -> GaitProblem:
    """One GaitProblem for variants that share a stage sequence and discretisation."""
    base = _check_same_structure(variants)
    dtype = dtype or _DTYPES[base.run.dtype]
    device = torch.device(device or base.run.device)
    skel0 = load_skeleton(base.model_path, dtype=dtype, device=device)
    bodies = [Anthropometry(stature=v.config.model.anthropometry.stature,
                            body_mass=v.config.model.anthropometry.body_mass,
                            length_factors=dict(v.config.model.anthropometry.length_factors),
                            mass_factors=dict(v.config.model.anthropometry.mass_factors))
              for v in variants]
    skel = scale_skeleton(skel0, bodies)
    plan = make_plan(walk_stages(base.plan.n_steps, base.plan.first_stance))
    opts = dict(dtype=dtype, device=device)
    g = torch.cat([slope_gravity(v.config.surface.slope, slope_unit=v.config.surface.slope_unit,
                                 **opts) for v in variants])
    vec = lambda f: torch.tensor([f(v.config) for v in variants], **opts)  # noqa: E731
    return GaitProblem(
        skel, plan, g,
        x_init=vec(lambda c: list(c.plan.start_toe)), x_final=vec(lambda c: list(c.plan.end_toe)),
        mu=vec(lambda c: c.surface.friction), d_min=vec(lambda c: c.gait.d_min),
        y_max=vec(lambda c: c.gait.y_max), settings=problem_settings(base))


def warm_start_x(problem: GaitProblem, path) -> torch.Tensor:
    """Design vectors (B, n): every variant starts from an earlier results.npz of the same
    stage sequence and discretisation."""
    r = np.load(path, allow_pickle=False)
    k = problem.settings.segments_per_stage
    ctrl = torch.as_tensor(r["control_points"], dtype=problem.skel.dtype,
                           device=problem.skel.device)[None]
    gaps = torch.as_tensor(r["durations"], dtype=problem.skel.dtype, device=problem.skel.device)
    if ctrl.shape[1:] != (problem.D, problem.n_ctrl) or gaps.numel() != problem.n_seg + 4:
        raise ValueError(f"warm start {str(path)!r}: control points {tuple(ctrl.shape[1:])} and "
                         f"{gaps.numel()} knot gaps do not match this problem's "
                         f"({problem.D}, {problem.n_ctrl}) and {problem.n_seg + 4}")
    B = problem.B
    stage = gaps[2:-2].reshape(problem.G, k).sum(-1)[None].expand(B, -1)
    outer = torch.cat([gaps[:2], gaps[-2:]])[None].expand(B, -1)
    return _pack_within_bounds(problem, ctrl.expand(B, -1, -1), stage, outer)


def _pack_within_bounds(problem: GaitProblem, ctrl: torch.Tensor, stage: torch.Tensor,
                        outer: torch.Tensor) -> torch.Tensor:
    """problem.pack of (B, D, n_ctrl), (B, G), (B, 4) with the durations lifted just above
    problem's bounds where they are not (another variant's d_min may be lower, and a
    duration at its bound comes back from softplus as the bound itself). The margin is
    relative, 1e-9 or 8 of the dtype's epsilon if larger (float32: d_min * (1 + 1e-9) is
    d_min, and the packed variable would be log 0)."""
    k = problem.settings.segments_per_stage
    lift = 1 + max(1e-9, 8 * torch.finfo(stage.dtype).eps)
    stage = torch.maximum(stage, problem.d_min[:, None] * lift)
    outer = torch.maximum(outer, problem.d_min[:, None] / k * lift)
    return problem.pack(ctrl, stage, outer)


def transfer_x(source: GaitProblem, x: torch.Tensor, target: GaitProblem) -> torch.Tensor:
    """Design vectors of `source`'s variants (x (B, n)) as starting points of `target`'s B
    variants (same stage sequence and discretisation): the same control points [rad, m] and
    durations [s], packed with target's variable scaling (a variant's lever arms follow its
    body) and within its duration bounds."""
    if (source.D, source.n_ctrl, source.G) != (target.D, target.n_ctrl, target.G):
        raise ValueError(f"transfer_x: source's (D, n_ctrl, G) = "
                         f"{(source.D, source.n_ctrl, source.G)} differ from target's "
                         f"{(target.D, target.n_ctrl, target.G)}")
    ctrl, stage, outer = source.unpack(x)
    dev, dt = target.skel.device, target.skel.dtype
    return _pack_within_bounds(target, ctrl.to(dev, dt), stage.to(dev, dt), outer.to(dev, dt))


def continuation_chains(variants: list[Variant], axis: str) -> list[list[int]]:
    """The variants' indices as chains along the sweep axis `axis` (as the sweep writes it):
    the variants that agree on every other axis, in the order given (for `expand_variants`'s
    list, the order in which the sweep writes axis's values, not sorted). Every variant is
    in one chain."""
    chains: dict = {}
    for b, v in enumerate(variants):
        if axis not in v.params:
            raise ValueError(f"solver.continuation = {axis!r}: variant {v.name!r} has no such "
                             f"sweep axis (its axes: {', '.join(v.params) or 'none'})")
        rest = tuple((a, repr(val)) for a, val in v.params.items() if a != axis)
        chains.setdefault(rest, []).append(b)
    return list(chains.values())


def continuation_heads(variants: list[Variant], chains: list[list[int]], axis: str) -> dict:
    """{first variant of a chain: the first variant of another chain it starts from} along
    the sweep axis `axis` (solver.continuation_heads): the chains' first variants that agree
    on every other axis, in the order given, start from each other, from two roots at the
    ends (the first and the last value, so that two workers have work from the start): the
    i-th of m (0 < i < m - 1) from its lower neighbour where i < m // 2, else from its upper
    one. The first variants of a group are then solved about m / 2 one after another. A
    root is not a key."""
    groups: dict = {}
    for c in chains:
        v = variants[c[0]]
        if axis not in v.params:
            raise ValueError(f"solver.continuation_heads = {axis!r}: variant {v.name!r} has no "
                             f"such sweep axis (its axes: {', '.join(v.params) or 'none'})")
        rest = tuple((a, repr(val)) for a, val in v.params.items() if a != axis)
        groups.setdefault(rest, []).append(c[0])
    parent = {}
    for heads in groups.values():
        m = len(heads)
        for i in range(1, m - 1):
            parent[heads[i]] = heads[i - 1] if i < m // 2 else heads[i + 1]
    return parent


@dataclass
class Solution:
    """A solved batch: the problem, the per-variant result, the variants' names and params."""

    problem: GaitProblem
    result: SolveResult
    variants: list
    x0: torch.Tensor
    wall_time: float
    extra: dict = field(default_factory=dict)

    @property
    def names(self) -> list[str]:
        return [v.name for v in self.variants]

    def summary(self, b: int, audit: bool = False) -> dict:
        """summary.json contents of variant b; `audit` adds the dense-time audit (slow)."""
        import torchgait

        P, R, v = self.problem, self.result, self.variants[b]
        with torch.no_grad():
            sub = P.select([b])
            ev = sub.evaluate(R.x[b:b + 1])
            viol = {k: float(a[0]) for k, a in sub.violations(ev).items()}
            where = sub.worst_locations(ev, 0)
            tilt_deg = float((ev.tilt[0] * ev.weights[0]).sum() / ev.weights[0].sum()) * 180 / np.pi
        out = {
            "name": v.name,
            "params": v.params,
            "status": R.status[b],
            "cost": float(ev.cost["utp"][0]),
            "cost_weighted": float(R.cost[b]),
            "mean_trunk_tilt_deg": tilt_deg,
            "total_time": float(ev.stage_durations[0].sum()),
            "stage_names": list(P.plan.stages),
            "stage_durations": ev.stage_durations[0].tolist(),
            "max_violation": viol,
            "tolerance": {k: P.settings.tol(k) for k in viol},
            "worst_at": where,
            "iterations": int(R.iterations[b]),
            "evaluations": int(R.evaluations[b]),
            "outer_iterations": int(R.outer[b]),
            "rho": float(R.rho[b]),
            "wall_time_batch": self.wall_time,
            "batch_size": P.B,
            "versions": {"torchgait": torchgait.__version__, "torch": torch.__version__},
        }
        if audit:
            from .solve.audit import dense_audit

            out["dense_audit"] = dense_audit(P, R.x, b)
        out.update(self.extra.get(b, {}))
        return out


def solve_variants(variants: list[Variant], *, device=None, dtype=None, progress=None,
                   x0: torch.Tensor | None = None, settings: SolverSettings | None = None,
                   workers: int | None = None, on_chunk=None,
                   continuation: bool = True) -> Solution:
    """Build, guess (or warm start) and solve one batch of variants.

    settings: the solver's settings (None: the config's `solver:` section). workers: CPU
    processes that solve the batch's variants side by side (None: the config's
    `run.workers`; see `solve_in_processes`, which takes on_chunk too); 1 solves the batch
    in this process, reporting each iteration to progress(event). With the config's
    `solver.continuation` set and no x0, the variants are solved as chains along that axis
    (`solve_chains`); continuation False solves them from x0 or the guess all the same.
    """
    base = variants[0].config
    workers = base.run.workers if workers is None else workers
    if continuation and base.solver.continuation is not None and x0 is None \
            and len(variants) > 1:
        chains = continuation_chains(variants, base.solver.continuation)
        heads = None if base.solver.continuation_heads is None else \
            continuation_heads(variants, chains, base.solver.continuation_heads)
        return solve_chains(variants, chains, device=device, dtype=dtype, progress=progress,
                            settings=settings, workers=workers, on_chunk=on_chunk, heads=heads)
    if workers > 1 and len(variants) > 1:
        return solve_in_processes(variants, workers, device=device, dtype=dtype, x0=x0,
                                  settings=settings, on_chunk=on_chunk)
    t0 = time.perf_counter()
    P = build_problem(variants, device=device, dtype=dtype)
    if x0 is None:
        x0 = initial_guess(P)
        ws = base.solver.warm_start
        if ws is not None:
            x0 = warm_start_x(P, ws)
    res = solve_phases(P, x0, settings or solver_settings(base), progress=progress)
    return Solution(P, res, list(variants), x0, time.perf_counter() - t0)


def _starts(P: GaitProblem, base: RunConfig) -> torch.Tensor:
    """The guess (or solver.warm_start) of P's variants, (B, n)."""
    if base.solver.warm_start is not None:
        return warm_start_x(P, base.solver.warm_start)
    return initial_guess(P)


def transfer_mode(va: Variant, vb: Variant, transfer: str = "auto") -> str:
    """How variant vb starts from variant va's solution (solver.continuation_transfer):
    "solution" or "correction" as given; "auto" is "correction" where the two bodies differ
    (their model sections: stature, mass, segment factors), else "solution"."""
    if transfer not in CONTINUATION_TRANSFERS:
        raise ValueError(f"solver.continuation_transfer = {transfer!r}: must be one of "
                         f"{', '.join(CONTINUATION_TRANSFERS)}")
    if transfer == "auto":
        return "correction" if va.config.model != vb.config.model else "solution"
    return transfer


def correction_x(source: GaitProblem, x: torch.Tensor, target: GaitProblem) -> torch.Tensor:
    """Starts of target's variants (B, n) from source's solutions x (B, n) as corrections of
    the guess: target's guess plus what the solve changed in source's guess, per control
    point [rad, m], on target's guessed stage and outer durations [s].

    The same joint angles on another body put its feet off their targets. From the
    solution of the level walk at 1.55 m, the one at 1.593 m took 67 LM iterations from
    that solution (`transfer_x`), 29 from this start and 48 from its own guess; the one at
    1.65 m 153, 28 and 45 (docs/benchmark_notes.md, last section). The guess
    (`initial_guess`) places the feet, pelvis and legs for each body; the solve's
    correction of it (the balance, the posture, the arms) carries over.

    The durations are the guess's, not the source's: a solve may end in a slower walk than
    its guess (the config's walk at 1.85 m took 8.7 s against its guess's 5.4 s), and a
    start on those durations keeps that family along the stature. From there the walk at
    1.70 m ended at 11.9 s and a cost of 1.2e-5 on the source's durations (29 iterations),
    at 5.6 s and 9.1e-9 on its guess's (35), at 5.4 s and 2.8e-7 from its guess alone (58).
    It costs two guesses, about 0.3 s each for the paper's walk."""
    if (source.D, source.n_ctrl, source.G) != (target.D, target.n_ctrl, target.G):
        raise ValueError(f"correction_x: source's (D, n_ctrl, G) = "
                         f"{(source.D, source.n_ctrl, source.G)} differ from target's "
                         f"{(target.D, target.n_ctrl, target.G)}")
    dev, dt = target.skel.device, target.skel.dtype
    ca = source.unpack(x)[0]
    ga_c = source.unpack(initial_guess(source))[0]
    gb_c, gb_s, gb_o = target.unpack(initial_guess(target))
    ctrl = gb_c + (ca - ga_c).to(dev, dt)
    return _pack_within_bounds(target, ctrl, gb_s.expand(ctrl.shape[0], -1),
                               gb_o.expand(ctrl.shape[0], -1))


def _neighbour_start(P: GaitProblem, variants, a: int, xa: torch.Tensor, b: int,
                     transfer: str = "auto"):
    """Variant b's start from variant a's solution xa (1, n), by `transfer_mode`: (x0 (1, n)
    in P's dtype, its `extra` entry naming a and the transfer)."""
    mode = transfer_mode(variants[a], variants[b], transfer)
    how = transfer_x if mode == "solution" else correction_x
    x = how(P.select([a]), xa.to(P.skel.device, P.skel.dtype), P.select([b]))
    return x, {"started_from": variants[a].name, "start_transfer": mode}


@dataclass(frozen=True)
class _FromNeighbour:
    """A worker's start from another variant's solution x (1, n), computed in the worker
    (the correction's guesses on its own thread count, as in one process)."""

    variant: Variant
    x: torch.Tensor
    transfer: str


def _start_in_worker(variants, device, dtype, start: _FromNeighbour) -> torch.Tensor:
    """The start (1, n) of the one variant in `variants` from `start`, in device / dtype."""
    P = build_problem([start.variant, *variants], device=device, dtype=dtype)
    x, _ = _neighbour_start(P, [start.variant, *variants], 0, start.x, 1, start.transfer)
    return x


def _head_depths(heads: dict, firsts: set) -> dict:
    """{first variant: its depth in the heads' tree (0: a root)} for the chains' first
    variants `firsts`; a ValueError where heads names another variant or has a cycle."""
    if set(heads) - firsts or set(heads.values()) - firsts:
        raise ValueError("solve_chains: heads link the chains' first variants only")
    depth: dict = {}
    for h in firsts:
        path, a = [], h
        while a in heads and a not in depth:
            if a in path:
                raise ValueError(f"solve_chains: heads have a cycle through variant {a}")
            path.append(a)
            a = heads[a]
        d = depth.get(a, 0)
        depth.setdefault(a, d)
        for b in reversed(path):
            d += 1
            depth[b] = d
    return depth


def _origin(base: RunConfig) -> str:
    return "solver.warm_start" if base.solver.warm_start is not None else "initial guess"


def solve_chains(variants: list[Variant], chains: list[list[int]], *, device=None, dtype=None,
                 progress=None, settings: SolverSettings | None = None,
                 workers: int | None = None, on_chunk=None, threads: int | None = None,
                 starts: dict | None = None, heads: dict | None = None) -> Solution:
    """The variants solved along chains (`continuation_chains`): each chain's first variant
    starts from the guess (or solver.warm_start, where set), each later one from the
    solution of the last variant before it in its chain that converged (`transfer_x`), or
    from the guess (or solver.warm_start) where none did.

    A sweep's neighbours are near each other's solutions, and a solved neighbour can be a
    much better start than the guess. On the benchmark's 8 x 8 grid of slopes 0 .. 0.15 x
    statures 1.55 .. 1.85 m, chains along the slope took 4125 variant-iterations against
    8373 from the guess, all 64 converged either way, and the costs came out lower on 38
    variants, higher on 18 and equal on the 8 chains' first (geometric mean of the ratios
    0.22): solves from the guess land in different local minima from one variant to the
    next, a chain keeps to one family of motions. Along the stature it pays less: the same
    joint angles on a shorter body put the feet off their targets (one step from 1.76 to
    1.72 m took 101 iterations against 81 from the guess). docs/benchmark_notes.md has
    the figures.

    With workers > 1 (and more than one chain), `solve_in_processes` solves the variants one
    at a time in its worker processes (of `threads` threads each, as there), each variant as
    soon as its predecessor has ended; otherwise this process solves the chains' k-th
    variants as batches of at most run.batch_size, for k = 1, 2, ...
    starts: {index of a chain's first variant: (x (n,), what it is)}, that variant's start
    instead of the guess (a rerun's converged predecessor read from its results.npz, say).
    The returned Solution holds every variant in the order given (its wall_time the
    whole run's); its `extra` names, per variant, what it started from (summary.json's
    `started_from`). on_chunk(indices, Solution) is called as variants end, as in
    `solve_in_processes`; progress(event) gets the in-process batches' iterations, the
    event's phase prefixed with "link k/K".
    heads: None, or {a chain's first variant: another chain's first variant}
    (`continuation_heads`): the first starts from the other's solution where it converged
    (else from the guess), after it; a first variant named in starts keeps that start.
    In this process the first variants are then solved by generations of that tree.
    """
    base = _check_same_structure(variants)
    workers = base.run.workers if workers is None else workers
    if any(not c for c in chains) or \
            sorted(b for c in chains for b in c) != list(range(len(variants))):
        raise ValueError("solve_chains: the chains must be non-empty and hold every variant's "
                         "index once")
    starts = starts or {}
    firsts = {c[0] for c in chains}
    if set(starts) - firsts:
        raise ValueError("solve_chains: starts are for the chains' first variants only")
    heads = {h: p for h, p in (heads or {}).items() if h not in starts}
    depth = _head_depths(heads, firsts)
    if workers > 1 and len(chains) > 1:
        return solve_in_processes(variants, workers, device=device, dtype=dtype,
                                  settings=settings, on_chunk=on_chunk, chains=chains,
                                  threads=threads, starts=starts, heads=heads)
    t0 = time.perf_counter()
    P = build_problem(variants, device=device, dtype=dtype)
    settings = settings or solver_settings(base)
    last: list = [None] * len(chains)       # per chain: (index, x (1, n)) last converged
    parts, extra = [], {}
    K = max(len(c) for c in chains)
    width = base.run.batch_size
    chain_of = {c[0]: ci for ci, c in enumerate(chains)}
    for k in range(K):
        live = [ci for ci, c in enumerate(chains) if k < len(c)]
        # the first variants by generations of the heads' tree (one generation without it)
        gens = [live] if k > 0 or not heads else \
            [[ci for ci in live if depth[chains[ci][0]] == d]
             for d in range(max(depth.values()) + 1)]
        for gen, lo in ((g, lo) for g in gens for lo in range(0, len(g), width)):
            group = gen[lo:lo + width]
            idx = [chains[ci][k] for ci in group]
            rows = []                   # (1, n) starts, in idx's order
            src = {}                    # a first variant: its head's (index, x), converged
            if k == 0:
                for b in idx:
                    if b in heads and last[chain_of[heads[b]]] is not None:
                        src[b] = last[chain_of[heads[b]]]
            cold = [b for ci, b in zip(group, idx, strict=True)
                    if last[ci] is None and b not in starts and b not in src]
            guess = dict(zip(cold, _starts(P.select(cold), base), strict=True)) if cold else {}
            for ci, b in zip(group, idx, strict=True):
                if last[ci] is not None or b in src:
                    x, extra[b] = _neighbour_start(P, variants, *(src.get(b) or last[ci]), b,
                                                   base.solver.continuation_transfer)
                    rows.append(x)
                elif b in starts:
                    rows.append(starts[b][0].to(P.skel.device, P.skel.dtype)[None])
                    extra[b] = {"started_from": starts[b][1]}
                else:
                    rows.append(guess[b][None])
                    extra[b] = {"started_from": _origin(base)}
            x0 = torch.cat(rows)
            step = None if progress is None else (
                lambda e, k=k: progress({**e, "phase": f"link {k + 1}/{K} "
                                         f"{e.get('phase', '')}".rstrip()}))
            sol = solve_variants([variants[b] for b in idx], device=device, dtype=dtype,
                                 progress=step, x0=x0, settings=settings, workers=1)
            sol.extra = {j: extra[b] for j, b in enumerate(idx)}
            parts.append((idx, sol.x0, sol.result))
            if on_chunk is not None:
                on_chunk(idx, sol)
            for j, ci in enumerate(group):
                if sol.result.status[j] == "converged":
                    last[ci] = (idx[j], sol.result.x[j:j + 1])
    return _joined_solution(P, variants, parts, t0, extra)


# ------------------------------------------------------------------ worker processes
def _worker_init(threads: int) -> None:
    torch.set_num_threads(threads)
    tune_malloc()


def _solve_chunk(variants, device, dtype, x0, settings) -> tuple:
    """In a worker process: (x0, SolveResult, wall s) of `variants`, on the CPU; x0 None
    (the guess), (B, n), or a `_FromNeighbour` (one variant)."""
    if isinstance(x0, _FromNeighbour):
        x0 = _start_in_worker(variants, device, dtype, x0)
    # a chunk is solved as given: the chains, if any, are the caller's (solve_in_processes)
    sol = solve_variants(variants, device=device, dtype=dtype, x0=x0, settings=settings,
                         workers=1, continuation=False)
    return sol.x0.cpu(), sol.result, sol.wall_time


def _chunks(B: int, workers: int) -> list[list[int]]:
    """Contiguous chunks of the batch's indices: at least four per worker where B allows,
    of at most four variants (a chunk runs until its slowest variant ends, so small chunks
    balance the workers; a variant of a chunk costs about 6 % less than alone)."""
    size = max(1, min(4, B // (4 * workers)))
    return [list(range(i, min(i + size, B))) for i in range(0, B, size)]


def _cat_results(parts: list, B: int):
    """One SolveResult (B variants) from [(indices, x0, SolveResult)] covering 0..B-1."""
    order = [None] * B
    for idx, _, r in parts:
        for j, b in enumerate(idx):
            order[b] = (r, j)

    def cat(f):
        return torch.stack([getattr(r, f)[j] for r, j in order])

    keys = list(order[0][0].violation)
    return SolveResult(cat("x"), [r.status[j] for r, j in order], cat("iterations"),
                       cat("evaluations"), cat("outer"), cat("rho"),
                       {k: torch.stack([r.violation[k][j] for r, j in order]) for k in keys},
                       cat("cost"), 0.0, [e for _, _, r in parts for e in r.log])


def _joined_solution(P: GaitProblem, variants, parts: list, t0: float, extra: dict) -> Solution:
    """The Solution of all of P's variants from [(indices, x0, SolveResult)] covering them,
    its wall time since t0 (perf_counter)."""
    res = _cat_results(parts, P.B)
    res.wall_time = time.perf_counter() - t0
    x0 = torch.empty_like(res.x)
    for idx, x, _ in parts:
        x0[idx] = x.to(x0)
    return Solution(P, res, list(variants), x0, res.wall_time, extra)


def solve_in_processes(variants: list[Variant], workers: int, *, device=None, dtype=None,
                       x0: torch.Tensor | None = None, settings: SolverSettings | None = None,
                       threads: int | None = None, on_chunk=None,
                       chains: list[list[int]] | None = None,
                       starts: dict | None = None, heads: dict | None = None) -> Solution:
    """The batch's variants solved by `workers` CPU processes side by side.

    The batch is cut into contiguous chunks (`_chunks`); each worker solves one chunk after
    another as its own batch, torch on `threads` threads (None: this process's thread count
    divided among the workers, at least 1). A variant's solve does not depend on its batch,
    so every variant ends as it would in one process with that thread count; the thread
    count does move the solver's path (BLAS's reductions round differently), so a batch on
    2 workers of 1 thread can end differently from the same batch on 1 process of 2 threads.
    On the 2-core benchmark machine, 2 workers of 1 thread took 0.88 to 0.94 of one 2-thread
    process's time on four sweep variants (docs/benchmark_notes.md, last section): there two
    single-thread processes slow each other down by about 1.3x, and torch's second thread
    gains about as much. It has not been measured on a machine with more cores.

    on_chunk(indices, Solution): called here as each chunk ends (its Solution holds those
    variants only), so a caller can keep them before the rest end. The returned Solution's
    wall_time is the whole batch's; its result's log holds the chunks' iteration logs one
    after another. An error in a worker is raised here, after the workers are stopped.

    chains (`solve_chains`, which documents them; x0 is then not given): the workers solve
    one variant at a time instead of chunks, each chain's first variant at the start and
    each later one as soon as its predecessor has ended, from that predecessor's solution
    (the last converged one of its chain, else the guess or solver.warm_start), a first
    variant named in starts from its entry there. heads (`solve_chains`): a first variant
    named there waits for its head and starts from the head's solution where it converged,
    else from the guess (or solver.warm_start).
    """
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor, as_completed
    from concurrent.futures.process import BrokenProcessPool

    if getattr(multiprocessing.current_process(), "_inheriting", False):
        # a spawned worker runs the main script again while it starts (multiprocessing's
        # own check has this test): without a guard that script lands here
        raise RuntimeError(
            f"solve_in_processes (workers = {workers}) was called while a worker process "
            f"was starting: the workers are spawned and import the main script, so a script "
            f"that starts them must put its top-level code under "
            f"`if __name__ == \"__main__\":`")
    t0 = time.perf_counter()
    device = torch.device(device or variants[0].config.run.device)
    if device.type != "cpu":
        raise ValueError(f"workers = {workers}: worker processes solve on the CPU only "
                         f"(device {str(device)!r}); use workers = 1 on a GPU")
    P = build_problem(variants, device=device, dtype=dtype)
    # the guess (x0 None) is made in the workers, on their thread count, as it would be in
    # one process of that many threads
    if chains is not None and x0 is not None:
        raise ValueError("solve_in_processes: chains start from their predecessors' "
                         "solutions, not from a given x0")
    base = variants[0].config
    if heads and chains is None:
        raise ValueError("solve_in_processes: heads link the first variants of chains; "
                         "give the chains too")
    # with heads (`solve_chains`), a chain's first variant waits for its head to end; a
    # first variant with a start of its own does not
    heads = {h: a for h, a in (heads or {}).items() if h not in (starts or {})}
    if chains is not None:
        _head_depths(heads, {c[0] for c in chains})        # only first variants, no cycle
    chunks = _chunks(P.B, workers) if chains is None else \
        [[c[0]] for c in chains if c[0] not in heads]
    children: dict = {}
    for h, a in heads.items():
        children.setdefault(a, []).append(h)
    # with chains, as many workers as chains can be busy at once, whatever starts first
    workers = min(workers, len(chunks) if chains is None else len(chains))
    nxt = {} if chains is None else {a: b for c in chains for a, b in zip(c[:-1], c[1:], strict=True)}
    last = {}           # chains: variant -> (index, x (1, n)) its chain's last converged
    starts = starts or {}
    extra = {c[0]: {"started_from": starts[c[0]][1] if c[0] in starts else _origin(base)}
             for c in chains or []}
    threads = threads or max(1, torch.get_num_threads() // workers)
    parts = []
    # a ProcessPoolExecutor, not a multiprocessing.Pool: a worker that dies (killed by the
    # system for lack of memory, say) breaks the executor, which every pending chunk then
    # reports, where a Pool replaces the worker silently and waits for its chunk forever
    pool = ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("spawn"),
                               initializer=_worker_init, initargs=(threads,))
    finished = False
    try:
        def submit(idx, start):
            pending[pool.submit(_solve_chunk, [variants[b] for b in idx], str(device),
                                P.skel.dtype, start, settings)] = idx

        def from_neighbour(a, xa, b):
            """b's start from a's solution xa (1, n), made in the worker (`_start_in_worker`)."""
            mode = transfer_mode(variants[a], variants[b], base.solver.continuation_transfer)
            extra[b] = {"started_from": variants[a].name, "start_transfer": mode}
            return _FromNeighbour(variants[a], xa.cpu(), mode)

        pending = {}
        for idx in chunks:
            if chains is not None:
                first = starts.get(idx[0])
                submit(idx, None if first is None else first[0][None].cpu())
            else:
                submit(idx, None if x0 is None else x0[idx].cpu())
        while pending:
            fut = next(as_completed(pending))
            idx = pending.pop(fut)
            try:
                x0_chunk, r, wall = fut.result()
            except BrokenProcessPool as e:
                ended = sum(len(i) for i, _, _ in parts)
                raise RuntimeError(
                    f"a worker process died while variants {idx[0]}..{idx[-1]} were being "
                    f"solved ({ended} of {P.B} variants had ended); a worker killed by "
                    f"the system for lack of memory is the usual cause: try fewer workers "
                    f"(run.workers = {workers}) or smaller batches. A worker that dies as "
                    f"it starts (the errors above, if any) is often a script without an "
                    f"`if __name__ == \"__main__\":` guard: the workers are spawned and "
                    f"import the main script") from e
            parts.append((idx, x0_chunk, r))
            if on_chunk is not None:
                on_chunk(idx, Solution(P.select(idx), replace(r, wall_time=wall),
                                       [variants[b] for b in idx], x0_chunk, wall,
                                       {j: extra[b] for j, b in enumerate(idx) if b in extra}))
            if chains is not None:
                a = idx[0]
                for h in children.get(a, []):      # first variants that start from this one
                    if r.status[0] == "converged":
                        submit([h], from_neighbour(a, r.x[:1], h))
                    else:
                        extra[h] = {"started_from": _origin(base)}
                        submit([h], None)
            if chains is not None and idx[0] in nxt:
                a, b = idx[0], nxt[idx[0]]
                good = (a, r.x[:1]) if r.status[0] == "converged" else last.get(a)
                if good is None:
                    extra[b] = {"started_from": _origin(base)}
                    submit([b], None)
                else:
                    last[b] = good
                    submit([b], from_neighbour(*good, b))
        finished = True
    finally:
        # an error or an interrupt stops the workers at once; their chunks are lost, the
        # chunks that ended were handed to on_chunk (the executor has no public way to stop
        # a running task: its processes are terminated)
        if not finished:
            procs = getattr(pool, "_processes", None) or {}
            for proc in list(procs.values()):
                proc.terminate()
        pool.shutdown(wait=True, cancel_futures=True)
    return _joined_solution(P, variants, parts, t0, extra)


KINEMATIC_FAMILIES = ("contact_height", "contact_slip", "contact_drift", "toe_target", "swing_clearance",
                      "joint_limits", "fca", "static_velocity", "static_acceleration", "duration")


def _tagged(progress, phase: str):
    if progress is None:
        return None
    return lambda e: progress({**e, "phase": phase})


def _phase_problem(P: GaitProblem, **changes) -> GaitProblem:
    # the same variable scaling: a design vector means the same motion
    return GaitProblem(P.skel, P.plan, P.gravity, P.x_init, P.x_final, P.mu, P.d_min,
                       P.y_max, replace(P.settings, **changes), lever=P.lever)


def solve_phases(P: GaitProblem, x0: torch.Tensor, settings: SolverSettings, progress=None):
    """The solve in up to three phases, each starting where the last one ended.

    kinematic (settings.kinematic_phase): the kinematic families alone;
    feasibility (settings.feasibility_phase): every family, no cost: a nonlinear
        least-squares problem whose solution is a motion that meets the constraints; first
        with the segment accelerations scaled by each of settings.homotopy (0: the
        quasi-static walk, whose ZMP is the COM's projection), then with the full dynamics;
    full: the cost under every constraint (augmented Lagrangian); with the descent phase
        on, only for the variants that the feasibility phase left short of tolerance;
    polish (settings.polish_phase): the variants whose full phase stopped short of
        tolerance, without the cost, from where they stopped (see SolverSettings);
    descent (settings.descent_cycles): the variants that converged, cycles of a cost-lowering
        step along the constraints and a feasibility solve (`_descent`); a variant that
        skipped the full phase and keeps no cycle gets the full phase after all.
    The cost pulls a motion away from the constraints much less from a feasible start than
    from a guess. Iterations, evaluations and wall time of all phases are summed; the status
    is the full phase's, or, for a variant that skipped it, the feasibility phase's (its
    rho is then the feasibility phase's and it has no multiplier updates). A variant whose
    full phase ends worse than tolerance while its feasibility phase had met it gets the
    feasible motion back (status `max_iter`: feasible, not optimal), so nothing the solver
    found is lost.
    """
    from .solve.gauss_newton import solve_batch_lm

    run = solve_batch_lm if settings.inner == "lm" else solve_batch
    done = []
    if settings.kinematic_phase:
        kin = tuple(f for f in P.settings.families if f in KINEMATIC_FAMILIES)
        done.append(run(_phase_problem(P, families=kin), x0, settings,
                        progress=_tagged(progress, "kinematic")))
        x0 = done[-1].x
    feas = None
    if settings.feasibility_phase:
        for scale in settings.homotopy:
            done.append(run(_phase_problem(P, cost_weights={}, inertia_scale=scale), x0,
                            settings, progress=_tagged(progress, f"feasibility@{scale:g}")))
            x0 = done[-1].x
        feas = run(_phase_problem(P, cost_weights={}), x0, settings,
                   progress=_tagged(progress, "feasibility"))
        done.append(feas)
        x0 = feas.x
    descent = settings.descent_cycles > 0 and P.has_cost()
    skipped = []
    if feas is not None and descent:
        # the descent phase lowers the cost from the feasible motions; the full phase is
        # left to the variants the feasibility phase did not bring within tolerance
        res = _from_feasible(P, feas)
        skipped = [b for b, st in enumerate(res.status) if st == "converged"]
        _full_on(P, res, [b for b in range(P.B) if b not in skipped], settings, run,
                 progress)
    else:
        res = run(P, x0, settings, progress=_tagged(progress, "full"))
    for r in done:
        res.iterations = res.iterations + r.iterations
        res.evaluations = res.evaluations + r.evaluations
        res.wall_time += r.wall_time
    if settings.polish_phase:
        _polish(P, res, settings, run, progress)
    if feas is not None:
        _keep_feasible(P, res, feas)
    if descent:
        kept = _descent(P, res, settings, run, progress)
        # a variant that skipped the full phase and kept no descent cycle has not seen its
        # cost at all: it gets the full phase (and polish) as without the descent phase
        late = [b for b in skipped if not kept[b] and res.status[b] == "converged"]
        if late:
            _full_on(P, res, late, settings, run, progress)
            if settings.polish_phase:
                _polish(P, res, settings, run, progress, only=late)
            _keep_feasible(P, res, feas)
    return res


def _descent(P: GaitProblem, res, settings: SolverSettings, run, progress) -> torch.Tensor:
    """The descent phase (SolverSettings.descent_cycles), in place on the result; returns
    (B,) bool, the variants that kept at least one cycle.

    The full phase cannot lower the cost much from a feasible motion: its merit's penalty of
    residuals already within tolerance outweighs the cost by orders of magnitude (the level
    walk: 161.5 against 0.17), and the constraints are curved on the scale of their
    tolerances, so any step that saves cost breaks them by more than the penalty allows (it
    moved the level walk's cost by 1 %; docs/benchmark_notes.md). Each cycle here takes one
    step along the equalities' tangent space that lowers the cost's Gauss-Newton model
    (`cost_tangent_steps`), scaled by the variant's step fraction, and solves the
    feasibility problem from there (the cost kept in its merit, much lighter, and stopping
    at its first iterate within every tolerance); the result is kept when it meets every
    tolerance at a lower cost. Nothing is lost: a variant's motion only ever changes to a
    feasible one of lower cost, and it stays `converged`. The cycles' iterations and
    evaluations (a step formed counts one of each; a step taken again after a miss none)
    are added to the variant's.

    The step after a kept cycle comes from that cycle's restoration's last Jacobian (a
    chord: formed at the iterate before the feasible one, rescaled to the step's weights)
    and the cost rows at the motion; only a variant's first step, or one after a
    restoration that kept no Jacobian, forms a Jacobian at its motion
    (docs/benchmark_notes.md has the figures). A variant at or
    below settings.descent_target stops (or does not start): its path is the one without
    the target, cut there.
    """
    from .solve.gauss_newton import cost_tangent_steps

    s = settings
    t0 = time.perf_counter()
    B = P.B
    cost = res.cost.clone()         # every phase before leaves res.cost at res.x
    kept = torch.zeros(B, dtype=torch.bool)
    # a variant whose cost is already 0, or at solver.descent_target, has nothing to gain;
    # one at its target counts as kept (its cost has been seen: it needs no full phase)
    target = s.descent_target
    todo = torch.tensor([st == "converged" and float(c) > 0
                         for st, c in zip(res.status, cost, strict=True)], dtype=torch.bool)
    met = todo & (cost.cpu() <= target)
    kept |= met
    todo &= ~met
    if not bool(todo.any()):
        return kept
    alpha = torch.ones(B, dtype=res.x.dtype)
    misses = torch.zeros(B, dtype=torch.long)
    cycles = torch.zeros(B, dtype=torch.long)
    k = 1 if s.inner == "lm" else 10        # L-BFGS needs about 10x the LM's iterations
    restore = replace(s, max_iter=k * s.descent_restore_iter,
                      max_evals=3 * k * s.descent_restore_iter,
                      cost_scale=s.descent_restore_cost_scale, feasible_stop=True,
                      lm_mu_init=s.descent_restore_mu)
    changed = False
    rounds = 0
    lm = s.inner == "lm"
    # per variant: the Jacobian of its last kept restoration (SolveResult.jacobians), which
    # its next tangent step takes (`cost_tangent_steps`: a chord, no Jacobian at x), and
    # its last step, which a cycle after a miss takes again (x has not moved: the same step)
    chord: list = [None] * B
    last_dx: list = [None] * B
    # and the evaluation at its motion from that restoration (SolveResult.at_x), for the
    # step's rows there
    at_x: list = [None] * B
    while bool(todo.any()):
        rounds += 1
        idx = todo.nonzero().flatten().tolist()
        sub = P.select(idx)
        x = res.x[idx]
        new = [j for j, b in enumerate(idx) if last_dx[b] is None]
        formed = set(new)
        dx = torch.empty_like(x)
        if new:
            sel = new if len(new) < len(idx) else None
            dx_new = cost_tangent_steps(sub if sel is None else sub.select(sel),
                                        x if sel is None else x[sel], s,
                                        jacobians=[chord[idx[j]] for j in new],
                                        evaluations=[at_x[idx[j]] for j in new])
            for k, j in enumerate(new):
                dx[j] = dx_new[k]
                last_dx[idx[j]] = dx_new[k]
        for j, b in enumerate(idx):
            if j not in formed:
                dx[j] = last_dx[b]
        # a step that is not finite (a failed factorisation, say) is no step: that variant's
        # restoration starts from its feasible motion, ends there, and the cycle is a miss
        dx = torch.where(torch.isfinite(dx).all(-1, keepdim=True), dx, torch.zeros_like(dx))
        big = dx.abs().max(-1, keepdim=True).values.clamp(min=1e-300)
        dx = dx * (s.max_step / big).clamp(max=1.0)
        a = alpha[idx][:, None].to(x.device)
        kw = {"keep_jacobians": True, "keep_evaluations": True} if lm else {}
        if lm and s.descent_restore_chord:
            kw["jacobians"] = [chord[b] for b in idx]
        if lm and s.descent_restore_cap > 0:
            # a restoration that climbs above the cost it must beat (times the cap) before
            # it is feasible ends there: the cycle is a miss, as it would most likely be
            kw["cost_cap"] = cost[idx].to(x.device) * s.descent_restore_cap
        rs = run(sub, x + a * dx, restore, progress=_tagged(progress, f"descent {rounds}"),
                 **kw)
        c_new = rs.cost                     # the cost at rs.x (the restoration keeps it)
        for j, b in enumerate(idx):
            # a step formed here counts one iteration and one evaluation; one taken again
            # after a miss counts none
            stepped = int(j in formed)
            res.iterations[b] += rs.iterations[j] + stepped
            res.evaluations[b] += rs.evaluations[j] + stepped
            cycles[b] += 1
            cb, cn = float(cost[b]), float(c_new[j])
            if rs.status[j] == "converged" and math.isfinite(cn) and cn < cb:
                res.x[b] = rs.x[j]
                cost[b] = cn
                changed = kept[b] = True
                alpha[b] = min(1.0, 2 * float(alpha[b]))
                misses[b] = 0
                chord[b] = rs.jacobians[j] if rs.jacobians is not None else None
                at_x[b] = rs.at_x[j] if rs.at_x is not None else None
                last_dx[b] = None
                if cb - cn < s.descent_rtol * cb or cn <= target:
                    todo[b] = False
            else:
                alpha[b] = alpha[b] / 4
                misses[b] += 1
                if int(misses[b]) >= 3:
                    todo[b] = False
            if int(cycles[b]) >= s.descent_cycles:
                todo[b] = False
    res.wall_time += time.perf_counter() - t0
    if changed:
        _refresh(P, res)
    return kept


def _from_feasible(P: GaitProblem, feas):
    """A result (B variants) that holds the feasibility phase's motions and statuses, with no
    iterations of its own (feas's are added by the caller) and the full problem's cost."""
    zeros = torch.zeros(P.B, dtype=torch.long, device=feas.x.device)
    res = SolveResult(feas.x.clone(), list(feas.status), zeros.clone(), zeros.clone(),
                      zeros.clone(), feas.rho.clone(), {}, feas.cost, 0.0)
    _refresh(P, res)
    return res


def _full_on(P: GaitProblem, res, todo: list, settings: SolverSettings, run, progress) -> None:
    """The full phase for the variants todo, from their motions in res, in place: their
    motion, status, multiplier updates and weight become the full phase's, and its
    iterations and evaluations are added to theirs."""
    if not todo:
        return
    sub = run(P.select(todo), res.x[todo], settings, progress=_tagged(progress, "full"))
    for j, b in enumerate(todo):
        res.x[b] = sub.x[j]
        res.status[b] = sub.status[j]
        res.iterations[b] += sub.iterations[j]
        res.evaluations[b] += sub.evaluations[j]
        res.outer[b] = sub.outer[j]
        res.rho[b] = sub.rho[j]
    res.wall_time += sub.wall_time
    res.log = res.log + sub.log
    _refresh(P, res)


def _polish(P: GaitProblem, res, settings: SolverSettings, run, progress,
            only: list | None = None) -> None:
    """The polish phase (SolverSettings.polish_phase), in place on the full phase's result
    (only: the variants to consider; all by default)."""
    todo = [b for b, st in enumerate(res.status) if st in ("max_iter", "infeasible")
            and (only is None or b in only)]
    if not todo:
        return
    sub = P.select(todo)
    pol = run(_phase_problem(sub, cost_weights={}), res.x[todo], settings,
              progress=_tagged(progress, "polish"))
    with torch.no_grad():
        cost = sub.weighted_cost(sub.evaluate(pol.x))
    kept = False
    for j, b in enumerate(todo):
        res.iterations[b] += pol.iterations[j]
        res.evaluations[b] += pol.evaluations[j]
        if pol.status[j] == "converged":
            res.x[b] = pol.x[j]
            same = float(cost[j]) <= (1 + settings.polish_cost_rtol) * float(res.cost[b]) + 1e-12
            res.status[b] = "converged" if same else "max_iter"
            kept = True
    res.wall_time += pol.wall_time
    if kept:
        _refresh(P, res)


def _refresh(P: GaitProblem, res) -> None:
    """Violations {family: (B,)} and cost (B,) of res.x (B, n), after a phase replaced some
    variants' motions (a phase's own result already holds those of its x)."""
    with torch.no_grad():
        ev = P.evaluate(res.x)
        res.violation = P.violations(ev)
        res.cost = P.weighted_cost(ev)


def _keep_feasible(P: GaitProblem, res, feas) -> None:
    """Where the full phase lost the feasibility that the feasibility phase had reached."""
    def worst(r):
        return torch.stack([v / P.settings.tol(k) for k, v in r.violation.items()]).max(0).values

    w_full, w_feas = worst(res), worst(feas)
    kept = False
    for b, st in enumerate(res.status):
        if st != "converged" and float(w_feas[b]) <= 1.0 < float(w_full[b]):
            res.x[b] = feas.x[b]
            res.status[b] = "max_iter"
            kept = True
    if kept:
        _refresh(P, res)


def solve(config: RunConfig, **kw) -> Solution:
    """Solve every variant of a config in one batch (see the CLI for batching by size)."""
    return solve_variants(expand_variants(config), **kw)
