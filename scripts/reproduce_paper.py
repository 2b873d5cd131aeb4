"""Solve the paper's three walks (level, slope 0.15, slope 0.30) as ONE batch and compare
with Kim et al. 2008, Table 3 and Fig. 11.

    python scripts/reproduce_paper.py [--out runs/paper] [--max-evals N] [--inner lm|lbfgs]
                                      [--alone] [--samples-per-segment K]
                                      [--utp-top spine3|shoulders]

Prints, side by side with the paper: status, cost (paper scale: unit gravity direction
in Eq. 27), mean trunk tilt, total travel time, every stage duration, iterations,
evaluations, wall time and each constraint family's max violation at the samples.
Writes results.npz / summary.json per walk into --out. --alone then solves each walk alone
from the same initial guess and prints the largest joint-angle difference from the batch
at the samples (the batch must not change any variant's solve). --samples-per-segment
overrides the configs' discretization.samples_per_segment (1: six samples per stage, as
the paper; 2 holds the constraints much closer between the samples, at about ten times
the solve time). --utp-top overrides the configs' cost.utp_top, the upper end of Eq. 27's
trunk line (spine3: the paper's third spinal joint; shoulders: the top of the thorax).
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PAPER = {  # Table 3 and Fig. 11
    "level": dict(cost=3.80e-4, iterations=58, cpu_s=840),
    "slope_015": dict(cost=2.16e-3, iterations=87, cpu_s=1260),
    "slope_030": dict(cost=5.37e-3, iterations=92, cpu_s=1380),
}
PAPER_LEVEL_TOTAL_TIME = 4.65


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default=str(ROOT / "runs" / "paper"))
    ap.add_argument("--max-evals", type=int, default=None, help="per variant and phase")
    ap.add_argument("--inner", choices=["lm", "lbfgs"], default=None)
    ap.add_argument("--alone", action="store_true",
                    help="also solve each walk alone and compare with the batch")
    ap.add_argument("--samples-per-segment", type=int, default=None,
                    help="override discretization.samples_per_segment of the three configs")
    ap.add_argument("--utp-top", choices=["spine3", "shoulders"], default=None,
                    help="override cost.utp_top of the three configs")
    args = ap.parse_args(argv)
    from torchgait.malloc import tune_malloc

    tune_malloc()   # as torchgait's CLI and worker processes do (torchgait/malloc.py)
    if args.samples_per_segment is not None and args.samples_per_segment < 1:
        ap.error(f"--samples-per-segment {args.samples_per_segment}: allowed is an integer >= 1")

    from torchgait.api import solve_variants
    from torchgait.cli import write_variant
    from torchgait.config import expand_variants, load_config

    variants = []
    for name in PAPER:
        cfg = load_config(ROOT / "configs" / f"{name}.yaml")
        over = {}
        if args.max_evals:
            over["max_evals"] = args.max_evals
        if args.inner:
            over["inner"] = args.inner
        if over:
            cfg = dataclasses.replace(cfg, solver=dataclasses.replace(cfg.solver, **over))
        if args.samples_per_segment is not None:
            cfg = dataclasses.replace(cfg, discretization=dataclasses.replace(
                cfg.discretization, samples_per_segment=args.samples_per_segment))
        if args.utp_top is not None:
            cfg = dataclasses.replace(cfg, cost=dataclasses.replace(cfg.cost, utp_top=args.utp_top))
        variants += expand_variants(cfg)
    t0 = time.perf_counter()
    last = [0.0]

    def progress(e):
        if time.perf_counter() - last[0] > 10:
            last[0] = time.perf_counter()
            print(f"  iteration {e['iteration']:4d}  running {e['running']}  worst violation "
                  f"{e['worst_violation']:.3g} x tol  rho {e['rho_median']:.0e}", flush=True)

    sol = solve_variants(variants, progress=progress)
    wall = time.perf_counter() - t0
    out = Path(args.out)
    rows = [write_variant(sol, b, out, v.config, audit=True) for b, v in enumerate(variants)]

    print(f"\nthree walks in one batch: {wall:.1f} s wall on this machine "
          f"(paper: 840-1380 CPU s each, SNOPT)\n")
    hdr = f"{'':<26}" + "".join(f"{r['name']:>22}" for r in rows)
    print(hdr)

    def line(label, vals):
        print(f"{label:<26}" + "".join(f"{v:>22}" for v in vals))

    line("status", [r["status"] for r in rows])
    line("cost (torchgait)", [f"{r['cost']:.3e}" for r in rows])
    line("cost (paper, Table 3)", [f"{PAPER[r['name']]['cost']:.3e}" for r in rows])
    line("cost ratio", [f"{r['cost'] / PAPER[r['name']]['cost']:.2f}" for r in rows])
    line("mean trunk tilt (deg)", [f"{r['mean_trunk_tilt_deg']:.2f}" for r in rows])
    line("total time (s)", [f"{r['total_time']:.2f}" for r in rows])
    line("total time paper (s)", [f"{PAPER_LEVEL_TOTAL_TIME:.2f}" if r["name"] == "level" else "-"
                                  for r in rows])
    for g, st in enumerate(rows[0]["stage_names"]):
        line(f"stage {g + 1} {st} (s)", [f"{r['stage_durations'][g]:.3f}" for r in rows])
    line("DS at d_min (paper: yes)", [str(all(abs(d - 0.1) < 5e-3 for d, s in zip(
        r["stage_durations"], r["stage_names"], strict=True) if s.endswith("DS"))) for r in rows])
    line("iterations", [str(r["iterations"]) for r in rows])
    line("iterations (paper)", [str(PAPER[r["name"]]["iterations"]) for r in rows])
    line("evaluations", [str(r["evaluations"]) for r in rows])
    print("\nmax violation at the samples (family: value / tolerance)")
    for k in rows[0]["max_violation"]:
        line(f"  {k}", [f"{r['max_violation'][k]:.2e}/{r['tolerance'][k]:.0e}" for r in rows])
    print("\nbetween the samples (dense-time audit, torchdiffeq dopri5): max over 100 Hz frames, rms")
    for k in rows[0]["dense_audit"]:
        line(f"  {k}", [f"{r['dense_audit'][k]['dense_max']:.2e} {r['dense_audit'][k]['rms']:.1e}"
                        for r in rows])
    if args.alone:
        import torch

        print("\neach walk alone, from the same initial guess")
        with torch.no_grad():
            q_batch = sol.problem.evaluate(sol.result.x).q
        for b, v in enumerate(variants):
            t1 = time.perf_counter()
            one = solve_variants([v], x0=sol.x0[b:b + 1])
            with torch.no_grad():
                dq = (one.problem.evaluate(one.result.x).q[0] - q_batch[b]).abs().max()
            print(f"  {v.name}: {one.result.status[0]}, {time.perf_counter() - t1:.1f} s, "
                  f"max |q_alone - q_batch| at the samples = {float(dq):.2e} "
                  f"(rad or m; the bound is 1e-6)", flush=True)
    costs = [r["cost"] for r in rows]
    print(f"\ncost rises with slope (level < 0.15 < 0.30): {costs[0] < costs[1] < costs[2]}")
    print(f"results in {out}")
    return 0 if all(r["status"] == "converged" for r in rows) else 1


if __name__ == "__main__":
    sys.exit(main())
