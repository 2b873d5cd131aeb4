"""How gait metrics vary with slope and stature across a torchgait dataset.

    python scripts/plot_dataset.py runs/dataset_slopes_anthropometry [--out PNG] [--status converged]

Four panels against slope: cost (UTP, paper scale), cadence, stance time and peak knee
flexion (mean of both knees); one line per stature, the mean over the other parameters
(e.g. body mass) with their range shaded. Variants are taken whatever their status
unless --status is given; the title says how many converged. Reads the index only
(torchgait.data.open_dataset), not the per-variant arrays.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

PANELS = (
    ("cost", "cost (UTP, paper scale)", "log"),
    ("cadence_steps_per_min", "cadence (steps/min)", "linear"),
    ("stance_time_s", "stance time per foot (s)", "linear"),
    ("peak_knee_flexion_deg", "peak knee flexion (deg, mean of L and R)", "linear"),
)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("dataset", help="dataset folder (or its dataset.h5)")
    ap.add_argument("--out", help="PNG [DATASET/metrics_vs_slope_stature.png]")
    ap.add_argument("--status", nargs="*", help="only these statuses [all]")
    args = ap.parse_args(argv)

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from torchgait.data import open_dataset

    with open_dataset(args.dataset) as ds:
        counts = ds.counts()
        view = ds.filter(status=args.status) if args.status else ds
        for col in ("slope", "stature"):
            if col not in view.columns:
                print(f"plot_dataset: the dataset has no sweep axis {col!r} "
                      f"(columns: {', '.join(view.columns[:8])}, ...)", file=sys.stderr)
                return 2
        cols = {c: view.column(c) for c in ("slope", "stature", "cost", "cadence_steps_per_min",
                                             "stance_time_s")}
        cols["peak_knee_flexion_deg"] = 0.5 * (view.column("peak_knee_flexion_r_deg")
                                               + view.column("peak_knee_flexion_l_deg"))
        name = Path(ds.path).parent.name
        n = len(view)
    if n == 0:
        print("plot_dataset: no variant to plot", file=sys.stderr)
        return 1
    slopes, statures = np.unique(cols["slope"]), np.unique(cols["stature"])
    fig, axes = plt.subplots(2, 2, figsize=(11, 8), sharex=True, constrained_layout=True)
    cmap = plt.get_cmap("viridis")
    for ax, (col, label, scale) in zip(axes.flat, PANELS, strict=True):
        for k, h in enumerate(statures):
            mean, lo, hi = [], [], []
            for s in slopes:
                v = cols[col][(cols["slope"] == s) & (cols["stature"] == h)]
                v = v[np.isfinite(v)]
                mean.append(v.mean() if len(v) else np.nan)
                lo.append(v.min() if len(v) else np.nan)
                hi.append(v.max() if len(v) else np.nan)
            c = cmap(k / max(len(statures) - 1, 1))
            ax.plot(slopes, mean, "o-", color=c, lw=1.6, ms=4, label=f"{h:g} m")
            ax.fill_between(slopes, lo, hi, color=c, alpha=0.12, lw=0)
        ax.set_yscale(scale)
        ax.set_ylabel(label)
        ax.grid(True, color="0.9")
    for ax in axes[-1]:
        ax.set_xlabel("slope (rise over run; < 0 downhill)")
    axes[0, 0].legend(title="stature", fontsize=8, title_fontsize=8)
    status = ", ".join(f"{s} {c}" for s, c in counts.items())
    others = [p for p in ("body_mass",) if p in view.columns]
    title = (f"{name}: {n} variants ({status}); line = mean over "
             f"{', '.join(others) or 'the other parameters'}, band = its range")
    if not counts.get("converged"):
        title += "\nno variant converged: these are the solver's unconverged walks"
    fig.suptitle(title, fontsize=10)
    base = Path(args.dataset)
    base = base.parent if base.suffix == ".h5" else base
    out = Path(args.out) if args.out else base / "metrics_vs_slope_stature.png"
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    print(out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
