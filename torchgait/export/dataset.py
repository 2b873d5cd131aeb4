"""Datasets of solved gait variants: shards, the resumable run, the final merge.

`torchgait dataset CONFIG --out DIR` expands the sweep, solves it in batches and writes

    DIR/dataset.h5     one group per variant (/variants/NAME: the results.npz arrays,
                       the summary and metrics as attributes) and /index (one dataset per
                       index column)
    DIR/index.csv      the index table: parameters, status and metrics, one row per variant
    DIR/index.parquet  the same table, when pyarrow is installed
    DIR/DATASET.md     the dataset card: schema, units, frames, versions, config, counts
    DIR/manifest.json  the config fingerprint (and its hash) the directory belongs to
    DIR/shards/        per-batch shards while the run is going (removed after the merge
                       unless dataset.keep_shards)

Surviving kill -9 at any moment: every solved batch is written first to its own shard,
`shards/shard-NNNNN.h5` (written under a temporary name, fsynced, renamed), and then its
marker `shard-NNNNN.json` (the same way) listing the shard's variants and index rows. A
shard counts only once its marker exists; a rerun deletes temporary files and shards
without a marker, skips the variants of complete shards and solves the rest. The final
files are built the same way (temporary name, fsync, rename), from the shards and from
an earlier dataset.h5 of the same config, each variant taken once. A rerun with another
config into the same DIR stops with DatasetError naming the settings that differ; a
second run into a DIR that a live run holds (an flock on DIR/.lock) stops likewise.

Backends (BACKENDS): "local" solves the batches one after another in this process;
"ray" (torchgait.export.dataset_ray) sends each batch to a Ray task that writes its own
shard into DIR/shards (a filesystem that the driver and every worker share); the driver
merges. The shard format is the same, so both produce the same dataset.
"""

from __future__ import annotations

import contextlib
import csv
import hashlib
import io
import json
import math
import os
import platform
import re
import shutil
import sys
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

FORMAT, FORMAT_VERSION = "torchgait-dataset", 1
STATUSES = ("converged", "max_iter", "infeasible", "diverged", "error")
_SHARD_RE = re.compile(r"shard-(\d{5,})\.(h5|json)")

# the results.npz contract (DESIGN.md) and the exporter's extras: key -> (shape, unit, meaning)
ARRAY_DOCS = {
    "time": ("(T,)", "s", "dense frame times (uniform, first and last instants included)"),
    "sample_time": ("(N,)", "s", "the optimizer's sample times"),
    "q": ("(T, D)", "rad or m", "joint coordinates in dof_names order (D = 31)"),
    "qd": ("(T, D)", "rad/s or m/s", "their time derivatives"),
    "qdd": ("(T, D)", "rad/s^2 or m/s^2", "their second time derivatives"),
    "dof_names": ("(D,)", "", "names of the coordinates in the paper's q order"),
    "segment_names": ("(S,)", "", "rigid segments"),
    "segment_mass": ("(S,)", "kg", "segment masses"),
    "segment_com": ("(T, S, 3)", "m", "segment COM positions"),
    "joint_names": ("(J,)", "", "joint centres"),
    "joint_parent": ("(J,)", "", "parent joint index, -1 for the root"),
    "joint_position": ("(T, J, 3)", "m", "joint centre positions"),
    "foot_point_names": ("(12,)", "", "LH1 LH2 LB1 LB2 LT1 LT2 RH1 RH2 RB1 RB2 RT1 RT2"),
    "foot_point": ("(T, 12, 3)", "m", "foot contact point positions"),
    "contact": ("(T, 12)", "bool", "planned contact of each foot point"),
    "stage_names": ("(G,)", "", "gait stages, e.g. LDS LSS RDS RSS LDS LSS RDS"),
    "stage_time": ("(G+1,)", "s", "stage boundaries"),
    "com": ("(T, 3)", "m", "whole-body COM"),
    "com_acc": ("(T, 3)", "m/s^2", "whole-body COM acceleration"),
    "zmp": ("(T, 3)", "m", "zero-moment point on the walking surface"),
    "gravity": ("(3,)", "m/s^2", "gravity in the ground frame (a slope tilts it, Eq. 42)"),
    "durations": ("(n_dur,)", "s", "optimized spline knot spacing"),
    "knots": ("(n_knots,)", "s", "spline knots"),
    "control_points": ("(D, n_ctrl)", "rad or m", "spline control points"),
    "segment_rotation": ("(T, S, 3, 3)", "", "ground-frame rotation of every segment frame"),
    "joint_offset": ("(J, 3)", "m", "each joint centre in its parent segment's frame at rest"),
    "trunk_tilt": ("(T,)", "rad", "trunk tilt from the gravity direction"),
}

# index columns that are not parameters or gait metrics: column -> (unit, meaning)
INDEX_DOCS = {
    "name": ("", "variant name (the HDF5 group /variants/NAME)"),
    "status": ("", "converged, max_iter, infeasible, diverged or error (the solve raised)"),
    "cost": ("paper scale", "upright-trunk cost (UTP), as Table 3 of the paper"),
    "cost_weighted": ("", "the weighted objective the solver minimised"),
    "mean_trunk_tilt_deg": ("deg", "mean trunk tilt over the optimizer's samples"),
    "total_time_s": ("s", "duration of the walk (sum of the stage durations)"),
    "worst_family": ("", "constraint family with the largest violation / tolerance"),
    "worst_violation_ratio": ("1", "that family's max violation / its tolerance"),
    "iterations": ("1", "inner solver iterations (both phases)"),
    "evaluations": ("1", "merit evaluations"),
    "outer_iterations": ("1", "penalty / augmented-Lagrangian outer iterations"),
    "wall_time_batch_s": ("s", "wall time of the batched solve this variant was part of"),
    "batch_size": ("1", "variants in that batch"),
    "shard": ("1", "id of the batch (shard) that solved the variant"),
    "error": ("", "the exception message when status is error, else empty"),
}
# units of the sweep aliases (config.SWEEP_ALIASES); other axes: as in the config
PARAM_UNITS = {"slope": "rise over run (surface.slope_unit)", "friction": "1", "stature": "m",
               "body_mass": "kg", "leg_length_left": "factor", "leg_length_right": "factor",
               "step_length": "m", "step_width": "m", "end_toe_x": "m", "max_total_time": "s"}
_INT_COLUMNS = ("n_steps", "iterations", "evaluations", "outer_iterations", "batch_size", "shard")
_STR_COLUMNS = ("name", "status", "worst_family", "error")


class DatasetError(ValueError):
    """A dataset directory that cannot be used as asked (another config, locked, unreadable)."""


# --------------------------------------------------------------------------- config identity

def _sha256_file(path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def config_fingerprint(cfg) -> dict:
    """What decides the data: the config as plain data, less what only decides how it runs.

    Left out: run.batch_size, run.workers, the dataset section and output.usd / plots / gif.
    Files are named by content (sha256), so moving the repository does not change the
    fingerprint.
    """
    d = cfg.to_dict()
    d["run"].pop("batch_size", None)
    d["run"].pop("workers", None)
    d.pop("dataset", None)
    for k in ("usd", "plots", "gif"):
        d["output"].pop(k, None)
    d["model"]["file"] = "builtin" if cfg.model_path is None else (
        "sha256:" + _sha256_file(cfg.model_path))
    ws = cfg.solver.warm_start
    d["solver"]["warm_start"] = None if ws is None else "sha256:" + _sha256_file(ws)
    return d


def fingerprint_hash(fp: dict) -> str:
    return hashlib.sha256(json.dumps(fp, sort_keys=True).encode()).hexdigest()[:16]


def _flatten(d, prefix=""):
    out = {}
    for k, v in d.items():
        key = f"{prefix}{k}"
        if isinstance(v, dict) and v:
            out.update(_flatten(v, key + "."))
        else:
            out[key] = v
    return out


def fingerprint_diff(old: dict, new: dict) -> list[str]:
    """'key: old -> new' for every setting that differs (missing keys shown as <unset>)."""
    a, b = _flatten(old), _flatten(new)
    unset = "<unset>"
    return [f"{k}: {json.dumps(a.get(k, unset))} -> {json.dumps(b.get(k, unset))}"
            for k in sorted(set(a) | set(b)) if a.get(k, unset) != b.get(k, unset)]


# --------------------------------------------------------------------------- file helpers

def _fsync_path(path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _fsync_dir(path) -> None:
    with contextlib.suppress(OSError):  # not every filesystem lets a directory be fsynced
        _fsync_path(path)


def _readable(path) -> None:
    """rw-r--r-- less the umask: temporary files start private (mkstemp), datasets are shared."""
    mask = os.umask(0)
    os.umask(mask)
    os.chmod(path, 0o644 & ~mask)


def _commit(tmp: Path, final: Path) -> None:
    """fsync a finished temporary file and rename it over `final`."""
    _readable(tmp)
    _fsync_path(tmp)
    os.replace(tmp, final)
    _fsync_dir(final.parent)


def _atomic_text(path: Path, text: str) -> None:
    from .results import atomic_write_text

    atomic_write_text(path, text)
    _readable(path)
    _fsync_dir(path.parent)


def _h5():
    try:
        import h5py
    except ImportError as e:  # pragma: no cover - h5py is a dependency
        raise DatasetError("h5py is needed for datasets: pip install h5py") from e
    return h5py


def _write_arrays(group, arrays: dict) -> None:
    """The results arrays into an HDF5 group: strings as UTF-8, larger arrays gzip'd."""
    h5py = _h5()
    for k, a in arrays.items():
        a = np.asarray(a)
        if a.dtype.kind == "U":
            group.create_dataset(k, data=a.astype(object), dtype=h5py.string_dtype())
        elif a.size >= 512:
            group.create_dataset(k, data=a, compression="gzip", compression_opts=4, shuffle=True)
        else:
            group.create_dataset(k, data=a)


def read_array(dset) -> np.ndarray:
    """One dataset of a variant group back as the numpy array results.npz would hold."""
    h5py = _h5()
    if h5py.check_string_dtype(dset.dtype) is not None:
        return np.array(dset.asstr()[()], dtype=str)
    return dset[()]


def _set_attrs(group, row: dict, summary: dict | None) -> None:
    for k, v in row.items():
        if v is not None:
            group.attrs[k] = v if isinstance(v, (str, int, float)) else json.dumps(v)
    if summary is not None:
        from .results import _jsonable

        group.attrs["summary_json"] = json.dumps(_jsonable(summary))


# --------------------------------------------------------------------------- rows

def index_row(summary: dict, metrics: dict, shard: int) -> dict:
    """One index row from a variant's summary.json contents and its gait metrics."""
    ratios = {k: v / summary["tolerance"][k] for k, v in summary["max_violation"].items()}
    worst = max(ratios, key=ratios.get)
    row = {"name": summary["name"], "status": summary["status"], **summary["params"],
           "cost": summary["cost"], "cost_weighted": summary["cost_weighted"],
           "mean_trunk_tilt_deg": summary["mean_trunk_tilt_deg"],
           "total_time_s": summary["total_time"], **metrics}
    for k, (g, d) in enumerate(zip(summary["stage_names"], summary["stage_durations"],
                                   strict=True)):
        row[f"stage{k}_{g}_s"] = d
    for fam, v in summary["max_violation"].items():
        row[f"max_violation_{fam}"] = v
    row.update(worst_family=worst, worst_violation_ratio=ratios[worst],
               iterations=summary["iterations"], evaluations=summary["evaluations"],
               outer_iterations=summary["outer_iterations"],
               wall_time_batch_s=summary["wall_time_batch"], batch_size=summary["batch_size"],
               shard=shard, error="")
    if "started_from" in summary:       # solver.continuation
        row["started_from"] = summary["started_from"]
    if "start_transfer" in summary:     # from a neighbour: "solution" or "correction"
        row["start_transfer"] = summary["start_transfer"]
    return row


def error_row(variant, shard: int, message: str, batch_size: int, wall: float) -> dict:
    return {"name": variant.name, "status": "error", **variant.params,
            "wall_time_batch_s": wall, "batch_size": batch_size, "shard": shard,
            "error": message[:2000]}


def _plain(v):
    if isinstance(v, (np.floating, np.integer)):
        return v.item()
    if isinstance(v, float) and not math.isfinite(v):
        return None  # JSON has no nan; read back as None -> nan
    return v


# --------------------------------------------------------------------------- one shard

def shard_paths(shard_dir: Path, shard: int) -> tuple[Path, Path]:
    return shard_dir / f"shard-{shard:05d}.h5", shard_dir / f"shard-{shard:05d}.json"


def solve_shard(shard: int, variants: list, shard_dir, *, progress=None,
                workers: int | None = None) -> dict:
    """Solve one batch and write its shard (h5, then marker). Returns the marker's contents.

    workers: CPU processes for the batch (None: the config's run.workers).

    A solve that raises (other than for bad model input) marks every variant of the batch
    `error` with the message: the dataset records it rather than stopping.
    """
    import torch

    from ..api import solve_variants
    from ..model import ModelError
    from .metrics import gait_metrics
    from .results import dense_arrays

    h5py = _h5()
    shard_dir = Path(shard_dir)
    shard_dir.mkdir(parents=True, exist_ok=True)
    h5_path, json_path = shard_paths(shard_dir, shard)
    t0 = time.perf_counter()
    entries = []
    try:
        # with solver.continuation the shard holds whole chains (`_plan_batches`), solved
        # along them as `torchgait solve` does
        sol = solve_variants(variants, progress=progress, workers=workers)
    except ModelError:
        raise
    except Exception as e:  # noqa: BLE001 - recorded as data, status "error"
        msg = f"{type(e).__name__}: {e}"
        wall = time.perf_counter() - t0
        entries = [(v.name, None, None, error_row(v, shard, msg, len(variants), wall))
                   for v in variants]
    else:
        for b, v in enumerate(variants):
            arrays = dense_arrays(sol.problem, sol.result.x, b, rate_hz=v.config.output.rate_hz)
            summary = sol.summary(b)
            entries.append((v.name, arrays, summary,
                            index_row(summary, gait_metrics(arrays), shard)))
    tmp = shard_dir / f".{h5_path.name}.tmp"
    with h5py.File(tmp, "w") as f:
        f.attrs["format"], f.attrs["format_version"] = FORMAT, FORMAT_VERSION
        f.attrs["shard"] = shard
        f.attrs["torch"] = str(torch.__version__)
        for name, arrays, summary, row in entries:
            g = f.create_group(f"variants/{name}")
            if arrays is not None:
                _write_arrays(g, arrays)
            _set_attrs(g, row, summary)
    _commit(tmp, h5_path)
    import torchgait

    marker = {"shard": shard, "variants": [e[0] for e in entries],
              "rows": [{k: _plain(v) for k, v in e[3].items()} for e in entries],
              "host": platform.node(), "pid": os.getpid(),
              "torchgait": torchgait.__version__, "torchgait_path": torchgait.__file__,
              "torch": str(torch.__version__), "wall_time_s": time.perf_counter() - t0}
    _atomic_text(json_path, json.dumps(marker, indent=1) + "\n")
    return marker


# --------------------------------------------------------------------------- the run

@dataclass
class _Source:
    path: Path
    row: dict


@dataclass
class DatasetReport:
    """What a dataset run did. counts: {status: n} over the whole dataset."""

    out_dir: Path
    n_variants: int
    n_solved: int
    n_skipped: int
    counts: dict
    wall_time_s: float
    files: dict = field(default_factory=dict)


@contextlib.contextmanager
def _locked(out_dir: Path):
    try:
        import fcntl
    except ImportError:  # pragma: no cover - not POSIX: no lock
        yield
        return
    fh = open(out_dir / ".lock", "a+")  # noqa: SIM115 - held for the whole run
    try:
        try:
            fcntl.flock(fh.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            raise DatasetError(f"{out_dir}: another torchgait dataset run is writing here "
                               "(DIR/.lock is held); wait for it or use another --out") from None
        yield
    finally:
        fh.close()  # releases the lock; kill -9 releases it too


def _check_manifest(out_dir: Path, fp: dict, n_variants: int) -> dict:
    path = out_dir / "manifest.json"
    h = fingerprint_hash(fp)
    if path.exists():
        try:
            man = json.loads(path.read_text())
        except (OSError, ValueError) as e:
            raise DatasetError(f"{path}: unreadable manifest ({e}); remove the directory or "
                               "use --overwrite") from None
        if man.get("config_hash") != h:
            diff = fingerprint_diff(man.get("config", {}), fp)
            shown = "; ".join(diff[:8]) + (f"; ... ({len(diff) - 8} more)" if len(diff) > 8 else "")
            raise DatasetError(
                f"{out_dir} holds a dataset of another config (hash {man.get('config_hash')}, "
                f"this config {h}): {shown}. Use another --out, or --overwrite to discard it")
        return man
    man = {"format": FORMAT, "format_version": FORMAT_VERSION, "config_hash": h,
           "config": fp, "n_variants": n_variants, "merged": 0,
           "created": time.strftime("%Y-%m-%dT%H:%M:%S%z")}
    _atomic_text(path, json.dumps(man, indent=1) + "\n")
    return man


def _scan_shards(shard_dir: Path) -> tuple[dict[str, _Source], int]:
    """Complete shards' variants {name: source}; deletes temporary and unmarked shards.

    Returns also the next free shard id.
    """
    found: dict[str, _Source] = {}
    if not shard_dir.is_dir():
        return found, 0
    for p in shard_dir.iterdir():
        if p.name.startswith(".") and p.name.endswith(".tmp"):
            p.unlink(missing_ok=True)  # a write that a kill interrupted
    ids = sorted({int(m.group(1)) for p in shard_dir.iterdir()
                  if (m := _SHARD_RE.fullmatch(p.name))})
    for i in ids:
        h5_path, json_path = shard_paths(shard_dir, i)
        marker = None
        if json_path.exists() and h5_path.exists():
            try:
                marker = json.loads(json_path.read_text())
            except (OSError, ValueError):
                marker = None
        if marker is None:  # killed between the shard and its marker: solve again
            h5_path.unlink(missing_ok=True)
            json_path.unlink(missing_ok=True)
            continue
        for row in marker["rows"]:
            found.setdefault(row["name"], _Source(h5_path, row))
    return found, (ids[-1] + 1 if ids else 0)


def _scan_dataset(out_dir: Path, h: str) -> dict[str, _Source]:
    """Variants of an earlier dataset.h5 of the same config (its shards may be gone)."""
    path = out_dir / "dataset.h5"
    if not path.exists():
        return {}
    h5py = _h5()
    try:
        with h5py.File(path, "r") as f:
            if f.attrs.get("config_hash") != h:
                return {}
            cols = {k: read_array(f["index"][k]) for k in f["index"].attrs["columns"]}
    except (OSError, KeyError) as e:
        raise DatasetError(f"{path}: cannot be read ({e}); remove it to rebuild it from "
                           "DIR/shards, or use --overwrite") from None
    n = len(cols["name"])
    rows = [{k: _plain(v[i]) for k, v in cols.items()} for i in range(n)]
    return {r["name"]: _Source(path, r) for r in rows}


def _plan_batches(todo: list, batch_size: int, first_id: int,
                  continuation: str | None = None) -> list[tuple[int, list]]:
    """The shards to solve: [(shard id, variants)], batch_size variants each (the last may
    hold fewer). With a continuation axis each shard holds whole chains of it
    (`api.continuation_chains` over todo), as many as fit in batch_size, a chain longer than
    that alone: a chain never runs across shards, so each shard is solved and resumed on
    its own, and what a variant starts from does not depend on batch_size. (A shard ends
    whole or not at all, so the variants left to solve are whole chains.)"""
    if continuation is None:
        return [(first_id + k, todo[i:i + batch_size])
                for k, i in enumerate(range(0, len(todo), batch_size))]
    from ..api import continuation_chains

    shards, cur = [], []
    for chain in continuation_chains(todo, continuation):
        if cur and len(cur) + len(chain) > batch_size:
            shards.append(cur)
            cur = []
        cur = cur + [todo[b] for b in chain]
    if cur:
        shards.append(cur)
    return [(first_id + k, batch) for k, batch in enumerate(shards)]


def run_local(batches, shard_dir: Path, *, on_done: Callable, progress=None, **_):
    for shard, batch in batches:
        on_done(solve_shard(shard, batch, shard_dir,
                            progress=None if progress is None else progress(shard, batch)))


def _run_ray(batches, shard_dir, **kw):
    from .dataset_ray import run_ray

    return run_ray(batches, shard_dir, **kw)


BACKENDS = {"local": run_local, "ray": _run_ray}


def discard(out_dir: Path) -> None:
    """Remove what a dataset run wrote into out_dir (for --overwrite)."""
    shutil.rmtree(out_dir / "shards", ignore_errors=True)
    for n in ("dataset.h5", "index.csv", "index.parquet", "DATASET.md", "manifest.json"):
        (out_dir / n).unlink(missing_ok=True)


def build_dataset(cfg, out_dir, *, backend: str | None = None, overwrite: bool = False,
                  progress=None, on_plan: Callable | None = None,
                  on_batch: Callable | None = None) -> DatasetReport:
    """Solve every variant of cfg not yet in out_dir, then merge the dataset.

    backend: a BACKENDS key [cfg.dataset.backend]. progress(shard, batch) -> a solver
    progress callback (local backend) or None. on_plan(n_kept, n_todo): once the
    directory is scanned. on_batch(marker): after each shard.
    Raises DatasetError (another config in out_dir, lock held, Ray missing).
    """
    from ..config import expand_variants

    t0 = time.perf_counter()
    backend = backend or cfg.dataset.backend
    if backend not in BACKENDS:
        raise DatasetError(f"backend = {backend!r}: must be one of {', '.join(BACKENDS)}")
    variants = expand_variants(cfg)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    shard_dir = out_dir / "shards"
    fp = config_fingerprint(cfg)
    with _locked(out_dir):
        if overwrite:
            discard(out_dir)
        man = _check_manifest(out_dir, fp, len(variants))
        h = man["config_hash"]
        sources = _scan_dataset(out_dir, h)
        shard_sources, next_id = _scan_shards(shard_dir)
        sources.update(shard_sources)  # a shard and an old dataset.h5 hold the same data
        names = {v.name for v in variants}
        todo = [v for v in variants if v.name not in sources]
        n_skipped = len(variants) - len(todo)
        batches = _plan_batches(todo, cfg.run.batch_size, next_id, cfg.solver.continuation)
        if on_plan is not None:
            on_plan(n_skipped, len(todo))
        if batches:
            def done(marker):
                for row in marker["rows"]:
                    sources[row["name"]] = _Source(shard_paths(shard_dir, marker["shard"])[0],
                                                   row)
                if on_batch is not None:
                    on_batch(marker)

            BACKENDS[backend](batches, shard_dir, on_done=done, progress=progress, cfg=cfg)
        missing = names - set(sources)
        if missing:  # pragma: no cover - a backend that returned without solving
            raise DatasetError(f"{len(missing)} variant(s) were not solved: {sorted(missing)[:5]}")
        files = {k: out_dir / n for k, n in (("h5", "dataset.h5"), ("csv", "index.csv"),
                                             ("card", "DATASET.md"))}
        complete = (not batches and man.get("merged") == len(variants)
                    and all(p.exists() for p in files.values()))
        rows = [sources[v.name].row for v in variants]
        if not complete:
            files.update(merge(cfg, variants, sources, out_dir, fp, h))
            man["merged"] = len(variants)
            _atomic_text(out_dir / "manifest.json", json.dumps(man, indent=1) + "\n")
        elif (out_dir / "index.parquet").exists():
            files["parquet"] = out_dir / "index.parquet"
        if not cfg.dataset.keep_shards and shard_dir.exists():
            for p in sorted(shard_dir.glob("shard-*.json")):  # marker first, then its data
                p.unlink(missing_ok=True)
            shutil.rmtree(shard_dir, ignore_errors=True)
    counts = Counter(r["status"] for r in rows)
    return DatasetReport(out_dir, len(variants), len(todo), n_skipped,
                         {s: counts[s] for s in (*STATUSES, *sorted(set(counts) - set(STATUSES)))
                          if counts[s]},
                         time.perf_counter() - t0, files)


# --------------------------------------------------------------------------- merge

def index_columns(variants, rows: list[dict]) -> list[str]:
    """Column order: name, status, sweep parameters, then the columns of the first solved row."""
    from .metrics import METRIC_DOCS

    cols = ["name", "status", *variants[0].params]
    solved = next((r for r in rows if r["status"] != "error"), None)
    rest = list(solved) if solved else list(INDEX_DOCS) + list(METRIC_DOCS)
    for r in rows:  # error rows may be the only ones
        rest += [k for k in r if k not in rest]
    return cols + [c for c in rest if c not in cols]


def _column_kind(col: str, values: list) -> str:
    if col in _STR_COLUMNS:
        return "str"
    if col in _INT_COLUMNS:
        return "int"
    present = [v for v in values if v is not None]
    if all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in present):
        return "float"
    return "str"


def index_table(variants, rows: list[dict]) -> dict[str, np.ndarray]:
    """{column: (V,) array}: float64 (nan = not defined), int64 (-1 = none) or str."""
    out = {}
    for c in index_columns(variants, rows):
        vals = [r.get(c) for r in rows]
        kind = _column_kind(c, vals)
        if kind == "float":
            out[c] = np.array([math.nan if v is None else float(v) for v in vals], dtype=np.float64)
        elif kind == "int":
            out[c] = np.array([-1 if v is None else int(v) for v in vals], dtype=np.int64)
        else:
            out[c] = np.array(["" if v is None else v if isinstance(v, str) else json.dumps(v)
                               for v in vals], dtype=str)
    return out


def column_doc(col: str, params=()) -> tuple[str, str]:
    """(unit, meaning) of an index column."""
    from ..gait.constraints import FAMILIES
    from .metrics import METRIC_DOCS

    if col in params:
        return (PARAM_UNITS.get(col, "as in the config"), f"sweep parameter {col}")
    if col in INDEX_DOCS:
        return INDEX_DOCS[col]
    if col in METRIC_DOCS:
        return METRIC_DOCS[col]
    if col == "started_from":           # solver.continuation
        return ("", "what the solve started from: another variant's name, the initial guess "
                    "or solver.warm_start")
    if col == "start_transfer":
        return ("", "from another variant: its solution as it is (solution) or as a "
                    "correction of this variant's guess (correction)")
    if m := re.fullmatch(r"stage(\d+)_(\w+)_s", col):
        return ("s", f"duration of stage {m.group(1)} ({m.group(2)})")
    if col.startswith("max_violation_"):
        fam = col[len("max_violation_"):]
        f = FAMILIES.get(fam)
        return (f.unit if f else "", f"max violation of {fam} at the optimizer's samples"
                + (f" (tolerance {f.tol:g})" if f else ""))
    return ("", "")


def _write_csv(path: Path, table: dict) -> None:
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    cols = list(table)
    w.writerow(cols)
    for i in range(len(table["name"])):
        w.writerow(["" if (isinstance(v := table[c][i], float) and math.isnan(v))
                    else repr(float(v)) if table[c].dtype.kind == "f" else v for c in cols])
    _atomic_text(path, buf.getvalue())


def _write_parquet(path: Path, table: dict, meta: dict) -> bool:
    try:
        import pyarrow as pa
        import pyarrow.parquet as pq
    except ImportError:
        return False
    t = pa.table({c: pa.array(v) for c, v in table.items()})
    t = t.replace_schema_metadata({k.encode(): json.dumps(v).encode() for k, v in meta.items()})
    tmp = path.with_name(f".{path.name}.tmp")
    pq.write_table(t, tmp)
    _commit(tmp, path)
    return True


def versions() -> dict:
    import h5py
    import torch

    import torchgait

    out = {"torchgait": torchgait.__version__, "torch": str(torch.__version__),
           "numpy": np.__version__, "h5py": h5py.__version__,
           "python": sys.version.split()[0], "platform": platform.platform()}
    with contextlib.suppress(ImportError):
        import pyarrow

        out["pyarrow"] = pyarrow.__version__
    if "ray" in sys.modules:  # the Ray backend ran in this process
        out["ray"] = sys.modules["ray"].__version__
    return out


def merge(cfg, variants, sources: dict[str, _Source], out_dir: Path, fp: dict, h: str) -> dict:
    """dataset.h5, index.csv (+ .parquet) and DATASET.md from the sources, each variant once."""
    import yaml

    h5py = _h5()
    rows = [sources[v.name].row for v in variants]
    table = index_table(variants, rows)
    params = list(variants[0].params)
    ver = versions()
    config_yaml = yaml.safe_dump(cfg.to_dict(), sort_keys=False)
    tmp = out_dir / ".dataset.h5.tmp"
    by_source: dict[Path, list[str]] = {}
    for v in variants:
        by_source.setdefault(sources[v.name].path, []).append(v.name)
    with h5py.File(tmp, "w") as f:
        f.attrs.update({"format": FORMAT, "format_version": FORMAT_VERSION, "config_hash": h,
                        "config_yaml": config_yaml, "fingerprint_json": json.dumps(fp),
                        "versions_json": json.dumps(ver), "n_variants": len(variants),
                        "created": time.strftime("%Y-%m-%dT%H:%M:%S%z")})
        dst = f.create_group("variants")
        for src_path, names in by_source.items():
            with h5py.File(src_path, "r") as src:
                for n in names:
                    src.copy(src[f"variants/{n}"], dst, name=n)
        ix = f.create_group("index")
        ix.attrs["columns"] = np.array(list(table), dtype=object)
        for c, a in table.items():
            if a.dtype.kind == "U":
                d = ix.create_dataset(c, data=a.astype(object), dtype=h5py.string_dtype())
            else:
                d = ix.create_dataset(c, data=a)
            d.attrs["unit"], d.attrs["doc"] = column_doc(c, params)
    _commit(tmp, out_dir / "dataset.h5")
    files = {"h5": out_dir / "dataset.h5", "csv": out_dir / "index.csv"}
    _write_csv(files["csv"], table)
    if _write_parquet(out_dir / "index.parquet", table, {"config_hash": h}):
        files["parquet"] = out_dir / "index.parquet"
    else:
        (out_dir / "index.parquet").unlink(missing_ok=True)  # never a stale one
    files["card"] = out_dir / "DATASET.md"
    _atomic_text(files["card"], dataset_card(cfg, variants, table, ver, config_yaml, h,
                                             files))
    return files


# --------------------------------------------------------------------------- card

def dataset_card(cfg, variants, table: dict, ver: dict, config_yaml: str, h: str,
                 files: dict) -> str:
    counts = Counter(table["status"].tolist())
    params = list(variants[0].params)
    n = len(variants)
    walls = {}
    for s, w in zip(table["shard"].tolist(), table["wall_time_batch_s"].tolist(), strict=True):
        walls[s] = w
    solve_s = sum(w for w in walls.values() if math.isfinite(w))
    size = files["h5"].stat().st_size
    conv = counts.get("converged", 0)
    L = [f"# Dataset `{cfg.name}`", "",
         f"{n} gait variants predicted by torchgait {ver['torchgait']} (3D human walking by "
         "optimization: the ZMP-balanced 31-DOF walk of Kim et al. 2008, J. Biomech. Eng. 130, "
         "doi:10.1115/1.2898730), one solve per variant, batched "
         f"{cfg.run.batch_size} at a time.", "",
         "Counts by status: " + ", ".join(f"{s} {counts[s]}" for s in
                                         (*STATUSES, *sorted(set(counts) - set(STATUSES)))
                                         if counts.get(s)) + f" (converged share {conv / n:.1%}).",
         f"Solve time: {solve_s:.1f} s summed over {len(walls)} batches. "
         f"dataset.h5: {size / 2**20:.1f} MiB. Config hash `{h}`.", "",
         "A variant that is not `converged` is kept, with its arrays, as the solver left it: "
         "`max_iter` ran out of budget, `infeasible` stopped with constraints violated, "
         "`diverged` went non-finite, `error` means the solve raised (the index's `error` "
         "column holds the message; such a variant has no arrays). Filter on `status` before "
         "using the motions.", "",
         "## Sweep", ""]
    for a, vals in cfg.sweep.items():
        L.append(f"- `{a}`: {', '.join(json.dumps(v) for v in vals)}")
    if not cfg.sweep:
        L.append("- none (one variant)")
    example = ""
    if params and params[0].isidentifier():
        vals = [v for v in cfg.sweep[params[0]] if isinstance(v, (int, float))]
        if vals:
            example = f", {params[0]}=({min(vals)!r}, {max(vals)!r})"
    L += ["", "## Loading", "", "```python", "from torchgait.data import open_dataset", "",
          f'with open_dataset("{files["h5"].parent.name}") as ds:',
          f'    ok = ds.filter(status="converged"{example})',
          "    print(ok.index[:3])             # rows as dicts (ok.to_pandas() with pandas)",
          "    for name, q in ok.arrays(\"q\"):  # read one variant at a time from dataset.h5",
          "        ...", "```", "",
          "Without torchgait: `h5py.File(\"dataset.h5\")[\"variants/NAME/q\"][()]`; the index "
          "is `index.csv`" + (" / `index.parquet`" if "parquet" in files else "")
          + " or the datasets under `/index` in dataset.h5.", "",
          "## Files", "",
          "| file | content |", "| --- | --- |",
          "| `dataset.h5` | `/variants/NAME/<key>`: the arrays below; the group's attributes: "
          "the index row and `summary_json` (the solver's summary.json); `/index/<column>`: "
          "the index, one dataset per column (attributes `unit`, `doc`); root attributes: "
          "`config_yaml`, `config_hash`, `versions_json`, `format`, `format_version` |",
          "| `index.csv` | the index, one row per variant in sweep order; empty cell = not "
          "defined |"]
    if "parquet" in files:
        L.append("| `index.parquet` | the same table (float64 with nan, int64 with -1 for none, "
                 "strings) |")
    L += ["| `DATASET.md` | this card |",
          "| `manifest.json` | the config fingerprint that this directory belongs to |", "",
          "## Frames and units", "",
          "Ground frame: x anterior along the walking surface, y left, z normal to the surface; "
          "a slope tilts gravity (`gravity`), the surface stays z = 0. SI units (m, s, kg, "
          "rad, N m) in the arrays; index columns carry their unit in the name (`_m`, `_s`, "
          "`_deg`, `_per_min`) or in the table below. Dense frames are the spline sampled "
          f"uniformly at {cfg.output.rate_hz:g} Hz, both ends included, so T differs between "
          "variants (their durations differ). Float arrays are float64.", "",
          "## Per-variant arrays (`/variants/NAME`)", "",
          "| key | shape | unit | meaning |", "| --- | --- | --- | --- |"]
    L += [f"| `{k}` | {s} | {u} | {m} |" for k, (s, u, m) in ARRAY_DOCS.items()]
    L += ["", "## Index columns", "", "| column | unit | meaning |", "| --- | --- | --- |"]
    L += [f"| `{c}` | {u} | {m} |" for c in table for u, m in [column_doc(c, params)]]
    from .metrics import __doc__ as metrics_doc

    conv_txt = metrics_doc.split("Conventions:", 1)[1].strip() if metrics_doc else ""
    L += ["", "How the gait metrics are derived (torchgait.export.metrics):", "", conv_txt, "",
          "## Versions", ""]
    L += [f"- {k}: {v}" for k, v in ver.items()]
    L += ["", "## Config used", "", "```yaml", config_yaml.rstrip(), "```", ""]
    return "\n".join(L)
