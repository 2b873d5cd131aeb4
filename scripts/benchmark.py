"""Throughput of torchgait's building blocks on the paper's level-walk problem.

    python scripts/benchmark.py [--batch 1 4 16 64] [--repeat 5] [--out BENCHMARKS.md]

For each batch size B and dtype: the median wall time of one merit evaluation with its
gradient (what an L-BFGS iteration costs) and of one column-coloured Jacobian (what a
Levenberg-Marquardt iteration costs), per batch and per gait, with the torch thread
count. Repeats report medians; the machine is noisy. Full solves and the IPOPT / SciPy
peers are not part of this script yet.
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import time
from pathlib import Path

import torch


def build(B: int, dtype):
    from torchgait.dynamics import slope_gravity
    from torchgait.gait.guess import initial_guess
    from torchgait.gait.problem import GaitProblem
    from torchgait.gait.stepping import PAPER_STAGES, make_plan
    from torchgait.model import load_skeleton

    sk = load_skeleton(dtype=dtype)
    slopes = torch.linspace(0.0, 0.3, B).tolist()
    P = GaitProblem(sk, make_plan(PAPER_STAGES), slope_gravity(slopes, dtype=dtype),
                    [-0.5, 0, 0], [0.5, 0, 0], 0.45, 0.1, 0.01)
    return P, initial_guess(P)


def timed(fn, repeat: int) -> float:
    fn()  # warm-up
    ts = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t0)
    return statistics.median(ts)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--batch", type=int, nargs="+", default=[1, 4, 16, 64])
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--dtypes", nargs="+", default=["float64", "float32"])
    ap.add_argument("--jacobian-max-batch", type=int, default=16,
                    help="largest B for the Jacobian timing (memory: ~56 MB per gait)")
    ap.add_argument("--out", default="BENCHMARKS.md")
    args = ap.parse_args(argv)

    from torchgait.solve.gauss_newton import _LSQ
    from torchgait.solve.penalty import SolverSettings, _Merit

    rows = []
    for dn in args.dtypes:
        dtype = getattr(torch, dn)
        for B in args.batch:
            P, x = build(B, dtype)
            mask = torch.ones(B, dtype=torch.bool)
            merit = _Merit(P, SolverSettings())
            _, r, _ = merit.violation_at(x, mask)
            lam = torch.zeros_like(r)
            rho = torch.full((B,), 10.0, dtype=dtype)
            t_grad = timed(lambda: merit(x, mask, lam, rho), args.repeat)  # noqa: B023 (called at once)
            t_jac = float("nan")
            if B <= args.jacobian_max_batch:
                lsq = _LSQ(P, SolverSettings())
                t_jac = timed(lambda: lsq.jacobian(P, x, lam, rho), max(1, args.repeat // 2))  # noqa: B023
            rows.append(dict(dtype=dn, B=B, merit_grad_s=t_grad, merit_grad_per_gait_s=t_grad / B,
                             jacobian_s=t_jac, jacobian_per_gait_s=t_jac / B))
            print(f"{dn} B={B:4d}: merit+grad {t_grad * 1e3:8.1f} ms ({t_grad / B * 1e3:7.2f} "
                  f"ms/gait)   jacobian {t_jac:7.2f} s ({t_jac / B:6.3f} s/gait)", flush=True)
    info = dict(torch=torch.__version__, threads=torch.get_num_threads(),
                machine=platform.machine(), processor=platform.processor() or "unknown",
                python=platform.python_version(), command="python scripts/benchmark.py " +
                " ".join(f"--{k.replace('_', '-')} {' '.join(map(str, v)) if isinstance(v, list) else v}"
                         for k, v in vars(args).items() if k != "out"))
    out = Path(args.out)
    lines = ["# torchgait benchmarks", "",
             f"torch {info['torch']}, {info['threads']} threads, {info['machine']}, "
             f"Python {info['python']}. Medians of {args.repeat} repeats.", "",
             f"Command: `{info['command']}`", "",
             "| dtype | B | merit + grad (ms) | per gait (ms) | coloured Jacobian (s) | per gait (s) |",
             "|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['dtype']} | {r['B']} | {r['merit_grad_s'] * 1e3:.1f} | "
                     f"{r['merit_grad_per_gait_s'] * 1e3:.2f} | {r['jacobian_s']:.2f} | "
                     f"{r['jacobian_per_gait_s']:.3f} |")
    out.write_text("\n".join(lines) + "\n")
    out.with_suffix(".json").write_text(json.dumps(dict(info=info, rows=rows), indent=2) + "\n")
    print(f"wrote {out} and {out.with_suffix('.json')}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
