"""The paper's three walks and the benchmark's B = 4 sweep, one solve after another.

    python scripts/walks.py [--set lm_damping_update=fixed ...] [--threads 2] [--out F.json]

Each walk (configs/level.yaml, slope_015.yaml, slope_030.yaml) is solved alone and the
sweep (configs/sweep_slope_stature.yaml on the benchmark's 2 x 2 grid of slopes and
statures, scripts/benchmark.py) as one batch, with the default phases and the configs'
solver settings, after one untimed solve that pays the sparsity pattern and torch's lazy
imports. Prints, per case, the wall time, each variant's iterations, cost and status, and
the totals: a quick side-by-side of solver changes (`--set` overrides SolverSettings
fields; run the two versions one after the other, the machine's speed drifts).
"""

from __future__ import annotations

import argparse
import ast
import json
import sys
import time
from dataclasses import fields, replace
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:  # run from a checkout without installing
    sys.path.insert(0, str(ROOT))


def _override(text: str, names: set) -> tuple[str, object]:
    key, sep, value = text.partition("=")
    if not sep or key not in names:
        raise SystemExit(f"--set {text!r}: expected NAME=VALUE with NAME one of "
                         f"{', '.join(sorted(names))}")
    try:
        return key, ast.literal_eval(value)
    except (ValueError, SyntaxError):
        return key, value                       # a bare word: a string setting


def main(argv=None) -> int:
    from torchgait.api import build_problem, solve_phases, solver_settings
    from torchgait.gait.guess import initial_guess
    from torchgait.solve.penalty import SolverSettings

    sys.path.insert(0, str(ROOT / "scripts"))
    from benchmark import level_variants, sweep_variants

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--set", action="append", default=[], metavar="NAME=VALUE")
    ap.add_argument("--threads", type=int, default=None)
    ap.add_argument("--out", type=Path, default=None, help="a JSON file of the figures")
    args = ap.parse_args(argv)
    from torchgait.malloc import tune_malloc

    tune_malloc()   # as torchgait's CLI and worker processes do (torchgait/malloc.py)
    names = {f.name for f in fields(SolverSettings)}
    over = dict(_override(t, names) for t in args.set)
    if args.threads:
        torch.set_num_threads(args.threads)
    cfgs = ROOT / "configs"
    cases = [(name, level_variants(cfgs / f)) for name, f in
             (("level", "level.yaml"), ("0.15", "slope_015.yaml"), ("0.30", "slope_030.yaml"))]
    cases.append(("sweep B=4", sweep_variants(cfgs / "sweep_slope_stature.yaml", 4)))

    P = build_problem(cases[0][1])
    solve_phases(P, initial_guess(P), replace(solver_settings(cases[0][1][0].config),
                                              max_iter=1, max_evals=2))
    out, total_s, total_it = {}, 0.0, 0
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads, overrides {over}")
    for name, vs in cases:
        P = build_problem(vs)
        s = replace(solver_settings(vs[0].config), **over)
        x0 = initial_guess(P)
        t0 = time.perf_counter()
        res = solve_phases(P, x0, s)
        wall = time.perf_counter() - t0
        it = res.iterations.tolist()
        out[name] = dict(wall_s=wall, iterations=it, costs=res.cost.tolist(), status=res.status)
        total_s, total_it = total_s + wall, total_it + sum(it)
        print(f"{name:10s} {wall:7.1f} s  iterations {it}  costs "
              f"{[f'{c:.3g}' for c in res.cost.tolist()]}  {res.status}", flush=True)
    print(f"in all     {total_s:7.1f} s  {total_it} iterations")
    if args.out:
        args.out.write_text(json.dumps(dict(overrides=over, cases=out), indent=2) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
