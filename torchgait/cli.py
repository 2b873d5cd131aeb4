"""The `torchgait` command: solve, dataset, plot, export-usd, model.

The CLI only wires a config to the solver and the exporters. Bad input (config,
model or results files; a dataset directory of another config) ends with one message
and exit code 2; a solve or dataset in which some variant did not converge ends with
exit code 1 and says which (a dataset is complete all the same).
"""

from __future__ import annotations

import argparse
import csv
import io
import os
import sys
from collections import Counter
from pathlib import Path

EXIT_OK, EXIT_NOT_CONVERGED, EXIT_USAGE = 0, 1, 2


def _progress_worst(e: dict) -> str:
    """The progress entry's worst violation as a multiple of its tolerance, three significant
    digits, so that 0.9985 (feasible) does not read as 1x."""
    return f"{e['worst_violation']:.3g}x tol"


def _err(msg: str) -> int:
    print(f"torchgait: error: {msg}", file=sys.stderr)
    return EXIT_USAGE


# --------------------------------------------------------------------------- model
def cmd_model(args) -> int:
    import torch

    from .model import ModelError, forward_kinematics, load_skeleton

    try:
        sk = load_skeleton(args.model)
    except ModelError as e:
        return _err(str(e))
    print(f"model {sk.name}: {sk.n_dof} DOFs, {len(sk.segment_names)} segments, "
          f"total mass {float(sk.total_mass()[0]):.2f} kg, reference stature "
          f"{sk.reference_stature:.2f} m, standing pelvis height {float(sk.standing_height()[0]):.3f} m")
    print()
    print(f"{'segment':<12} {'joint':<11} {'parent':<11} {'group':<13} {'mass kg':>8}  DOFs")
    for s, name in enumerate(sk.segment_names):
        p = int(sk.segment_parent[s])
        dofs = [f"q{d} {sk.dof_names[d]}" for d in range(sk.n_dof) if int(sk.dof_segment[d]) == s]
        print(f"{name:<12} {sk.joint_names[s]:<11} {sk.segment_names[p] if p >= 0 else '-':<11} "
              f"{sk.segment_group[s]:<13} {float(sk.segment_mass[0, s]):>8.3f}  {', '.join(dofs)}")
    print()
    print(f"{'q':>3} {'DOF':<24} {'type':<9} {'axis':<16} {'min':>8} {'max':>8}")
    for d, n in enumerate(sk.dof_names):
        rev = int(sk.dof_type[d]) == 0
        lo, hi = float(sk.dof_lower[d]), float(sk.dof_upper[d])
        if rev:
            lo, hi = lo * 57.29577951308232, hi * 57.29577951308232
        ax = "(" + ", ".join(f"{a:+.0f}" for a in sk.dof_axis[d].tolist()) + ")"
        print(f"{d:>3} {n:<24} {'revolute' if rev else 'prismatic':<9} {ax:<16} {lo:>8.1f} {hi:>8.1f}"
              f" {'deg' if rev else 'm'}")
    if args.png:
        from .export.plots import draw_posture

        q = torch.zeros(1, 1, sk.n_dof, dtype=sk.dtype)
        q[..., sk.dof_index("pelvis_tz")] = sk.standing_height()
        kin = forward_kinematics(sk, q)
        draw_posture(kin.joint_pos[0, 0].numpy(), sk.segment_parent.numpy(),
                     kin.point_pos[0, 0].numpy(), args.png,
                     title=f"{sk.name}: neutral posture ({float(sk.total_mass()[0]):.1f} kg)",
                     joint_names=list(sk.joint_names), foot_point_names=list(sk.point_names),
                     segment_com=kin.com_pos[0, 0].numpy())
        print(f"\nneutral posture drawn to {args.png}")
    return EXIT_OK


# --------------------------------------------------------------------------- solve
SUMMARY_COLUMNS = ("name", "status", "cost", "mean_trunk_tilt_deg", "total_time", "worst_family",
                   "worst_violation_ratio", "iterations", "evaluations", "wall_time_batch")


def describe_worst(summary: dict) -> str:
    """One line: a variant's worst family, how far over tolerance, and where it sits."""
    from .gait.constraints import FAMILIES

    k, ratio = _worst(summary)
    loc = summary.get("worst_at", {}).get(k, {})
    value, unit = summary["max_violation"][k], FAMILIES[k].unit
    shown = f"{value * 1e3:.3g} mm" if unit == "m" else f"{value:.3g} {unit}"
    where = ""
    if "sample" in loc:
        where = f" at t = {loc['time']:.2f} s (sample {loc['sample']}, {loc['stage']})"
    if loc.get("item"):
        where += f", {loc['item']}"
    return f"{summary['name']}: worst {k} {shown} ({ratio:.2f}x tol){where}"


def _worst(summary: dict):
    ratios = {k: v / summary["tolerance"][k] for k, v in summary["max_violation"].items()}
    k = max(ratios, key=ratios.get)
    return k, ratios[k]


def _write_csv(path: Path, rows: list[dict]) -> None:
    from .export.results import atomic_write_text

    buf = io.StringIO()
    keys = list(SUMMARY_COLUMNS)
    if any("started_from" in r for r in rows):      # solver.continuation: where each began
        keys.append("started_from")
    if any("start_transfer" in r for r in rows):    # and how (api.transfer_mode)
        keys.append("start_transfer")
    extra = sorted({k for r in rows for k in r.get("params", {})})
    w = csv.writer(buf)
    w.writerow(keys + extra)
    for r in rows:
        k, ratio = _worst(r)
        flat = {**r, "worst_family": k, "worst_violation_ratio": ratio}
        w.writerow([flat.get(c, "") for c in keys] + [r.get("params", {}).get(c, "") for c in extra])
    atomic_write_text(path, buf.getvalue())


def write_variant(sol, b: int, out_dir: Path, cfg, audit: bool = False) -> dict:
    """results.npz, summary.json, USD and plots of variant b into out_dir/NAME/."""
    from .export.results import dense_arrays, write_results_npz, write_summary_json

    name = sol.names[b]
    vdir = out_dir / name
    arrays = dense_arrays(sol.problem, sol.result.x, b, rate_hz=cfg.output.rate_hz)
    summary = sol.summary(b, audit=audit)
    write_results_npz(vdir / "results.npz", arrays)
    if cfg.output.usd != "none":
        from .export.usd import export_usd

        export_usd(arrays, vdir / f"gait.{cfg.output.usd}", name=name, params=summary["params"])
    if cfg.output.plots:
        from .export import plots

        pdir = vdir / "plots"
        plots.plot_zmp_plan(arrays, pdir / "zmp_plan.png")
        plots.plot_zmp_time(arrays, pdir / "zmp_time.png")
        plots.plot_durations(arrays, pdir / "durations.png", d_min=cfg.gait.d_min)
        plots.plot_joint_angles(arrays, pdir / "joint_angles.png")
        plots.plot_stick_strip(arrays, pdir / "stick_figures.png")
        if cfg.output.gif:
            plots.plot_gif(arrays, pdir / "walk.gif")
    # summary last: its presence with status converged marks the variant done (resume)
    write_summary_json(vdir / "summary.json", summary)
    return summary


def _done(out_dir: Path, name: str) -> dict | None:
    import json

    p = out_dir / name / "summary.json"
    if not (p.exists() and (out_dir / name / "results.npz").exists()):
        return None
    try:
        s = json.loads(p.read_text())
    except (OSError, ValueError):
        return None
    return s if s.get("status") == "converged" else None


def _chains_to_solve(cfg, variants, todo, out_dir):
    """solver.continuation for a run that skips the variants already converged in out_dir:
    the chains over todo (indices into it) and, for a chain that follows a converged
    variant on disk, its start from that variant's results.npz. A converged variant splits
    its chain: the ones after it start from it, as in a run that solved it just now (as
    a correction of the guess where solver.continuation_transfer says so, `api.transfer_mode`)."""
    from .api import build_problem, continuation_chains, correction_x, transfer_mode, warm_start_x

    at = {v.name: i for i, v in enumerate(todo)}
    chains, starts = [], {}
    for chain in continuation_chains(variants, cfg.solver.continuation):
        seg, before = [], None
        for b in chain:
            v = variants[b]
            if v.name in at:
                if not seg and before is not None:
                    path = out_dir / before.name / "results.npz"
                    if transfer_mode(before, v, cfg.solver.continuation_transfer) == "correction":
                        P = build_problem([before, v])
                        x = correction_x(P.select([0]), warm_start_x(P.select([0]), path),
                                         P.select([1]))
                    else:
                        x = warm_start_x(build_problem([v]), path)
                    starts[at[v.name]] = (x[0], before.name)
                seg.append(at[v.name])
            else:
                if seg:
                    chains.append(seg)
                seg, before = [], v
        if seg:
            chains.append(seg)
    return chains, starts


def _solve_batch_by_parts(cfg, batch, k, n_batches, rows, out_dir, args, tqdm, variants):
    """One batch on cfg.run.workers processes (`api.solve_in_processes`), or along the
    chains of solver.continuation (`api.solve_chains`, the chains and their starts from
    `_chains_to_solve`): each variant is written as the part of the batch that holds it
    ends, so an interrupt keeps it. Returns an exit code on error, else None."""
    from .api import continuation_heads, solve_chains, solve_variants
    from .model import ModelError

    try:
        chains = starts = heads = None
        if cfg.solver.continuation is not None:
            chains, starts = _chains_to_solve(cfg, variants, batch, out_dir)
            if cfg.solver.continuation_heads is not None:
                heads = continuation_heads(batch, chains, cfg.solver.continuation_heads)
    except (ModelError, ValueError) as e:
        return _err(str(e))
    parts = []
    if chains is not None:
        parts.append(f"{len(chains)} chain(s) along {cfg.solver.continuation}")
    if cfg.run.workers > 1 and (chains is None or len(chains) > 1):
        parts.append(f"{cfg.run.workers} workers")
    bar = tqdm(total=len(batch), desc=f"batch {k + 1}/{n_batches} ({', '.join(parts)})",
               unit="variant", file=sys.stderr, dynamic_ncols=True) if tqdm else None
    n_conv = [0]

    def on_chunk(idx, sol):
        for j, b in enumerate(idx):
            rows[batch[b].name] = row = write_variant(sol, j, out_dir, batch[b].config,
                                                      audit=args.audit)
            n_conv[0] += row["status"] == "converged"
        if bar is not None:
            bar.set_postfix(converged=n_conv[0], refresh=False)
            bar.update(len(idx))

    def progress(e):
        # in this process (a continuation's batches of the chains' k-th variants): the
        # batch being solved, between the variants' ends
        if bar is not None:
            bar.set_postfix(converged=n_conv[0], at=f"{e.get('phase', '')} it {e['iteration']}",
                            running=e["running"], worst=_progress_worst(e), refresh=True)

    try:
        if chains is not None:
            solve_chains(batch, chains, starts=starts, on_chunk=on_chunk, progress=progress,
                         heads=heads)
        else:
            solve_variants(batch, on_chunk=on_chunk)
    except (ModelError, ValueError) as e:
        return _err(str(e))
    finally:
        if bar is not None:
            bar.close()
    return None


def cmd_solve(args) -> int:
    from .config import ConfigError, expand_variants, load_config, with_overrides

    try:
        cfg = load_config(args.config)
        cfg = with_overrides(cfg, device=args.device, dtype=args.dtype, batch_size=args.batch_size,
                             workers=args.workers, continuation=args.continuation,
                             continuation_heads=args.continuation_heads)
        variants = expand_variants(cfg)
    except ConfigError as e:
        return _err(str(e))
    import torch

    from .api import solve_variants
    from .model import ModelError

    if cfg.run.device.startswith("cuda") and not torch.cuda.is_available():
        return _err(f"run.device = {cfg.run.device!r}: CUDA is not available on this machine "
                    "(use --device cpu)")
    out_dir = Path(args.out or Path("runs") / cfg.name)
    out_dir.mkdir(parents=True, exist_ok=True)
    rows, todo = {}, []
    for v in variants:
        prev = None if args.overwrite else _done(out_dir, v.name)
        if prev is not None:
            rows[v.name] = prev
        else:
            todo.append(v)
    if rows:
        print(f"{len(rows)} variant(s) already converged in {out_dir}: skipped "
              "(--overwrite solves them again)")
    bs = cfg.run.batch_size
    # a continuation's chains run through the whole sweep: one batch, whatever its size (in
    # one process the chains' k-th variants are solved at most run.batch_size at a time)
    chained = cfg.solver.continuation is not None and len(todo) > 0
    batches = [todo] if chained else [todo[i:i + bs] for i in range(0, len(todo), bs)]
    try:
        from tqdm import tqdm
    except ImportError:  # pragma: no cover - tqdm is a dependency
        tqdm = None
    for k, batch in enumerate(batches):
        if chained or (cfg.run.workers > 1 and len(batch) > 1):
            err = _solve_batch_by_parts(cfg, batch, k, len(batches), rows, out_dir, args, tqdm,
                                        variants)
            if err is not None:
                return err
            continue
        bar = tqdm(total=batch[0].config.solver.max_iter, desc=f"batch {k + 1}/{len(batches)}",
                   unit="it", file=sys.stderr, dynamic_ncols=True) if tqdm else None

        phase = [None]

        def progress(e, bar=bar, k=k, phase=phase):
            if bar is not None:
                if e.get("phase") != phase[0]:
                    # each phase counts its own iterations: restart the bar's clock, so that
                    # its rate and time left are the phase's, not the run's so far
                    phase[0] = e.get("phase")
                    bar.reset(total=bar.total)
                bar.set_description(f"batch {k + 1}/{len(batches)} {e.get('phase', '')}".rstrip(),
                                    refresh=False)
                bar.n = e["iteration"]
                bar.set_postfix(running=e["running"], worst=_progress_worst(e),
                                rho=f"{e['rho_median']:.0e}", refresh=False)
                bar.refresh()

        try:
            sol = solve_variants(batch, progress=progress)
        except (ModelError, ValueError) as e:
            if bar is not None:
                bar.close()
            return _err(str(e))
        if bar is not None:
            bar.close()
        for b in range(len(batch)):
            rows[batch[b].name] = write_variant(sol, b, out_dir, batch[b].config, audit=args.audit)
    ordered = [rows[v.name] for v in variants]
    _write_csv(out_dir / "summary.csv", ordered)
    print()
    print(f"{'variant':<32} {'status':<11} {'cost':>10} {'tilt deg':>9} {'time s':>7} "
          f"{'worst (x tol)':>22} {'iter':>6} {'wall s':>7}")
    bad = []
    for r in ordered:
        k, ratio = _worst(r)
        print(f"{r['name']:<32} {r['status']:<11} {r['cost']:>10.3e} {r['mean_trunk_tilt_deg']:>9.2f} "
              f"{r['total_time']:>7.2f} {k + f' {ratio:.2f}':>22} {r['iterations']:>6} "
              f"{r['wall_time_batch']:>7.1f}")
        if r["status"] != "converged":
            bad.append(r)
    for r in bad:
        print(describe_worst(r))
    print(f"\nresults in {out_dir} (summary.csv, one folder per variant)")
    if bad:
        print(f"{len(bad)} of {len(ordered)} variant(s) did not converge: "
              f"{', '.join(r['name'] for r in bad)}", file=sys.stderr)
        return EXIT_NOT_CONVERGED
    return EXIT_OK


# --------------------------------------------------------------------------- dataset
def cmd_dataset(args) -> int:
    import time
    from dataclasses import replace

    from .config import ConfigError, expand_variants, load_config, with_overrides

    t0 = time.perf_counter()
    try:
        cfg = load_config(args.config)
        cfg = with_overrides(cfg, device=args.device, dtype=args.dtype, batch_size=args.batch_size,
                             workers=args.workers)
        n_variants = len(expand_variants(cfg))
    except ConfigError as e:
        return _err(str(e))
    if args.keep_shards:
        cfg = replace(cfg, dataset=replace(cfg.dataset, keep_shards=True))
    import torch

    from .export.dataset import DatasetError, build_dataset
    from .model import ModelError

    if cfg.run.device.startswith("cuda") and not torch.cuda.is_available():
        return _err(f"run.device = {cfg.run.device!r}: CUDA is not available on this machine "
                    "(use --device cpu)")
    backend = args.backend or cfg.dataset.backend
    out_dir = Path(args.out or Path("runs") / cfg.name)
    try:
        from tqdm import tqdm
    except ImportError:  # pragma: no cover - tqdm is a dependency
        tqdm = None
    bar = tqdm(total=n_variants, desc=f"dataset {cfg.name}", unit="variant", file=sys.stderr,
               dynamic_ncols=True) if tqdm else None
    def progress(shard, batch):
        def cb(e):
            if bar is not None:
                bar.set_postfix(shard=shard, phase=e.get("phase", ""), it=e["iteration"],
                                running=e["running"], worst=_progress_worst(e),
                                refresh=True)
        return cb

    def on_plan(n_kept, n_todo):
        if bar is not None and n_kept:
            bar.update(n_kept)

    def on_batch(marker):
        if bar is not None:
            bar.update(len(marker["variants"]))

    try:
        report = build_dataset(cfg, out_dir, backend=backend, overwrite=args.overwrite,
                               progress=progress if backend == "local" else None,
                               on_plan=on_plan, on_batch=on_batch)
    except (DatasetError, ModelError) as e:
        if bar is not None:
            bar.close()
        return _err(str(e))
    except KeyboardInterrupt:
        if bar is not None:
            bar.close()
        print(f"torchgait: interrupted; the finished batches are kept in {out_dir}/shards: "
              "run the same command again to continue", file=sys.stderr)
        return 130
    if bar is not None:
        bar.n = report.n_variants
        bar.close()
    if report.n_skipped:
        print(f"{report.n_skipped} variant(s) were already in {out_dir}: kept")
    for k in ("h5", "csv", "parquet", "card"):
        if k in report.files:
            print(f"wrote {report.files[k]}")
    counts = ", ".join(f"{s} {n}" for s, n in report.counts.items())
    print(f"dataset {cfg.name}: {report.n_variants} variants ({report.n_solved} solved now, "
          f"{report.n_skipped} kept) in {time.perf_counter() - t0:.1f} s: {counts}")
    return EXIT_OK if report.counts.get("converged", 0) == report.n_variants else EXIT_NOT_CONVERGED


# --------------------------------------------------------------------------- plot / usd
def _load_results(path):
    import numpy as np

    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"results file {str(p)!r} does not exist")
    try:
        return dict(np.load(p, allow_pickle=False))
    except Exception as e:  # noqa: BLE001 - any unreadable file is a usage error
        raise FileNotFoundError(f"results file {str(p)!r} cannot be read as .npz: {e}") from None


def cmd_plot(args) -> int:
    from .export import plots

    try:
        res = _load_results(args.results)
        out = Path(args.out or Path(args.results).parent / "plots")
        paths = plots.plot_all(res, out) if not args.no_gif else [
            p for f in (plots.plot_zmp_plan, plots.plot_zmp_time, plots.plot_durations,
                        plots.plot_joint_angles, plots.plot_stick_strip)
            for p in f(res, out / f"{f.__name__[5:]}.png")]
    except (FileNotFoundError, KeyError, ValueError) as e:
        return _err(str(e).strip("'\""))
    for p in paths:
        print(p)
    return EXIT_OK


def cmd_export_usd(args) -> int:
    from .export.usd import export_usd

    try:
        res = _load_results(args.results)
        out = Path(args.out or Path(args.results).with_name("gait.usda"))
        path = export_usd(res, out)
    except (FileNotFoundError, KeyError, ValueError) as e:
        return _err(str(e).strip("'\""))
    print(path)
    return EXIT_OK


def cmd_cache(args) -> int:
    from . import cache

    d = cache.cache_dir()
    if d is None:
        print(f"the on-disk cache is off ({cache.ENV}={os.environ.get(cache.ENV)!r})")
        return EXIT_OK
    if args.clear:
        n = cache.clear()
        print(f"deleted {n} cache entr{'y' if n == 1 else 'ies'} in {d}")
        return EXIT_OK
    files = cache.entries()
    kinds = Counter(p.parent.name for p in files)
    size = sum(p.stat().st_size for p in files)
    print(f"cache directory: {d}" + ("" if d.is_dir() else " (not created yet)"))
    print(f"{len(files)} entries, {size / 2**20:.1f} MiB"
          + (": " + ", ".join(f"{k} {v}" for k, v in sorted(kinds.items())) if kinds else ""))
    print(f"({cache.ENV}=DIR moves it, {cache.ENV}=off turns it off; "
          "`torchgait cache --clear` empties it)")
    return EXIT_OK


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="torchgait", description=(
        "Predict 3D human walking by optimization (ZMP-balanced gait of a 31-DOF human, "
        "Kim et al. 2008), for batches of gait variants."))
    sub = p.add_subparsers(dest="command", metavar="COMMAND")
    s = sub.add_parser("solve", help="solve the gait variants of a YAML config",
                       description="Solve every variant of CONFIG; write results.npz, "
                       "summary.json, USD and plots per variant and summary.csv per run.")
    s.add_argument("config", help="YAML config, e.g. configs/level.yaml")
    s.add_argument("--out", help="output folder [runs/NAME]")
    s.add_argument("--device", help="cpu | cuda | cuda:N (overrides run.device)")
    s.add_argument("--dtype", choices=["float32", "float64"], help="overrides run.dtype")
    s.add_argument("--batch-size", type=int, help="variants per batched solve (run.batch_size)")
    s.add_argument("--workers", type=int, help="CPU processes per batch, torch's threads "
                   "divided among them (run.workers)")
    s.add_argument("--continuation", metavar="AXIS",
                   help="solve the sweep along chains of AXIS (a sweep axis as written, "
                   "e.g. slope), each variant from its solved neighbour; none: every variant "
                   "from the guess (solver.continuation)")
    s.add_argument("--continuation-heads", metavar="AXIS",
                   help="with --continuation, start the chains' first variants from each other "
                   "along this other sweep axis, e.g. stature, from two roots at its ends; none: "
                   "each from the guess (solver.continuation_heads)")
    s.add_argument("--audit", action="store_true",
                   help="also integrate every constraint's violation over continuous time "
                   "(torchdiffeq) into summary.json (slow: ~10 s per variant)")
    s.add_argument("--overwrite", action="store_true",
                   help="solve variants again even if converged results exist in --out")
    s.set_defaults(func=cmd_solve)
    d = sub.add_parser("dataset", help="solve a sweep into one resumable dataset (HDF5 + index)",
                       description="Solve every variant of CONFIG in batches and write one "
                       "dataset to --out: dataset.h5 (one group per variant), index.csv "
                       "(+ index.parquet with pyarrow) and the card DATASET.md. Rerunning the "
                       "same command after an interruption (even kill -9) continues where it "
                       "stopped. Exit code 0: every variant converged; 1: the dataset is "
                       "written but some variants did not converge (their status is in the "
                       "index); 2: bad input, or --out holds a dataset of another config.")
    d.add_argument("config", help="YAML config with a sweep, e.g. "
                   "configs/dataset_slopes_anthropometry.yaml")
    d.add_argument("--out", help="dataset folder [runs/NAME]")
    d.add_argument("--backend", choices=["local", "ray"],
                   help="local: in this process; ray: Ray tasks on the cluster at "
                   "dataset.ray_address / RAY_ADDRESS, else a local Ray [dataset.backend]")
    d.add_argument("--device", help="cpu | cuda | cuda:N (overrides run.device)")
    d.add_argument("--dtype", choices=["float32", "float64"], help="overrides run.dtype")
    d.add_argument("--batch-size", type=int, help="variants per batched solve and per shard "
                   "(run.batch_size; may change between reruns)")
    d.add_argument("--workers", type=int, help="CPU processes per batch with the local "
                   "backend (run.workers; may change between reruns)")
    d.add_argument("--keep-shards", action="store_true",
                   help="keep DIR/shards after the merge (dataset.keep_shards)")
    d.add_argument("--overwrite", action="store_true",
                   help="discard the dataset in --out (of any config) and start again")
    d.set_defaults(func=cmd_dataset)
    pl = sub.add_parser("plot", help="draw the paper's figures from a results.npz")
    pl.add_argument("results", help="results.npz")
    pl.add_argument("--out", help="folder for the PNGs [next to the file, plots/]")
    pl.add_argument("--no-gif", action="store_true", help="skip the animated GIF")
    pl.set_defaults(func=cmd_plot)
    u = sub.add_parser("export-usd", help="write a UsdSkel stage from a results.npz")
    u.add_argument("results", help="results.npz")
    u.add_argument("--out", help="gait.usda or gait.usdc [next to the file, gait.usda]")
    u.set_defaults(func=cmd_export_usd)
    m = sub.add_parser("model", help="print the model's segment / mass / DOF table")
    m.add_argument("model", nargs="?", help="model YAML [the paper's kim2008 model]")
    m.add_argument("--png", help="also draw the neutral posture (front and side) to this PNG")
    m.set_defaults(func=cmd_model)
    c = sub.add_parser("cache", help="where the on-disk cache of sparsity patterns is, and "
                       "what it holds", description="The sparsity patterns and colourings a "
                       "solve finds once per problem structure are kept on disk, so that a "
                       "new process checks them instead of finding them again. Deleting them "
                       "is always safe.")
    c.add_argument("--clear", action="store_true", help="delete the cache's entries")
    c.set_defaults(func=cmd_cache)
    return p


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return EXIT_USAGE
    from .malloc import tune_malloc

    tune_malloc()       # the solver's large blocks kept for reuse (torchgait/malloc.py)
    return args.func(args)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
