"""`torchgait dataset` in-process: files, index, card, loader, reruns, config mismatch."""

import csv
import fcntl
import json
import sys

import h5py
import numpy as np
import pytest
import torch

from torchgait.cli import EXIT_USAGE, main
from torchgait.data import open_dataset
from torchgait.export import dataset as D
from torchgait.export.metrics import METRIC_DOCS

from .conftest import ROOT, TINY_NAMES, write_tiny

sys.path.insert(0, str(ROOT.parent / "shared" / "tools"))

CONTRACT = ("time", "sample_time", "q", "qd", "qdd", "dof_names", "segment_names",
            "segment_mass", "segment_com", "joint_names", "joint_parent", "joint_position",
            "foot_point_names", "foot_point", "contact", "stage_names", "stage_time", "com",
            "com_acc", "zmp", "gravity", "durations", "knots", "control_points")


def test_files_and_hdf5_groups(local_dataset, tmp_path):
    out, report = local_dataset
    assert report.n_variants == 3 and report.n_solved == 3 and report.n_skipped == 0
    assert sum(report.counts.values()) == 3
    assert {"dataset.h5", "index.csv", "DATASET.md", "manifest.json"} <= {
        p.name for p in out.iterdir()}
    assert not (out / "shards").exists()  # merged, then removed (keep_shards false)
    with h5py.File(out / "dataset.h5", "r") as f:
        assert f.attrs["format"] == D.FORMAT
        assert sorted(f["variants"]) == sorted(TINY_NAMES)
        assert "surface:" in f.attrs["config_yaml"]
        for n in TINY_NAMES:
            g = f["variants"][n]
            assert set(CONTRACT) <= set(g)
            summary = json.loads(g.attrs["summary_json"])
            assert summary["name"] == n and g.attrs["status"] == summary["status"]
            assert g.attrs["cost"] == summary["cost"]
            assert g["q"].dtype == np.float64 and g["q"].shape[1] == 31
            assert g["contact"].dtype == bool


def test_groups_hold_the_results_npz_contract(local_dataset, tmp_path):
    from check_results import check

    out, _ = local_dataset
    with open_dataset(out) as ds:
        arrays = ds.variant(TINY_NAMES[1]).load()
    assert isinstance(arrays["dof_names"][0], np.str_)
    np.savez(tmp_path / "results.npz", **arrays)
    assert check(tmp_path / "results.npz") == []


def test_index_csv_and_parquet(local_dataset):
    out, _ = local_dataset
    with open(out / "index.csv", newline="") as fh:
        rows = list(csv.DictReader(fh))
    assert [r["name"] for r in rows] == TINY_NAMES  # sweep order
    head = list(rows[0])
    assert head[:4] == ["name", "status", "slope", "stature"]
    assert set(METRIC_DOCS) <= set(head)
    assert {"cost", "mean_trunk_tilt_deg", "total_time_s", "stage0_LDS_s", "stage1_LSS_s",
            "max_violation_zmp", "worst_family", "iterations"} <= set(head)
    assert [float(r["slope"]) for r in rows] == [0.0, 0.05, 0.1]
    for r in rows:
        assert r["status"] in D.STATUSES
        # stage durations add up to the walk's time; cadence is steps over that time
        stages = sum(float(r[c]) for c in head if c.startswith("stage"))
        assert stages == pytest.approx(float(r["total_time_s"]), rel=1e-9)
        assert float(r["cadence_steps_per_min"]) == pytest.approx(
            60 * int(r["n_steps"]) / float(r["total_time_s"]), rel=1e-6)
        assert float(r["peak_knee_flexion_r_deg"]) > 0
    with h5py.File(out / "dataset.h5", "r") as f:
        q = f["variants"][TINY_NAMES[0]]["q"][()]
        names = [s.decode() for s in f["variants"][TINY_NAMES[0]]["dof_names"][()]]
    knee = np.degrees(-q[:, names.index("knee_extension_r")]).max()
    assert float(rows[0]["peak_knee_flexion_r_deg"]) == pytest.approx(knee, rel=1e-12)
    pq = pytest.importorskip("pyarrow.parquet", reason="pyarrow not installed: no index.parquet")
    t = pq.read_table(out / "index.parquet")
    assert t.column_names == head
    assert t.column("name").to_pylist() == TINY_NAMES
    np.testing.assert_allclose(t.column("cost").to_numpy(), [float(r["cost"]) for r in rows],
                               rtol=1e-15)


def test_card(local_dataset):
    out, report = local_dataset
    card = (out / "DATASET.md").read_text()
    for s, n in report.counts.items():
        assert f"{s} {n}" in card
    for needle in ("## Index columns", "## Per-variant arrays", "## Frames and units",
                   "## Versions", f"torch: {torch.__version__}", "## Config used",
                   "max_evals: 4", "`stride_length_m` | m |", "`peak_knee_flexion_r_deg` | deg |",
                   "x anterior along the walking surface", "open_dataset"):
        assert needle in card, needle


def test_loader_filters_and_reads_lazily(local_dataset, monkeypatch):
    out, _ = local_dataset
    calls = []
    real = D.read_array
    monkeypatch.setattr(D, "read_array", lambda d: calls.append(d.name) or real(d))
    with open_dataset(out) as ds:
        assert all(c.startswith("/index/") for c in calls)  # opening reads the index only
        n_index = len(calls)
        assert len(ds) == 3 and ds.names == TINY_NAMES and ds.index[0]["name"] == TINY_NAMES[0]
        assert len(ds.filter(slope=(0.01, None))) == 2
        assert ds.filter(slope=0.05).names == [TINY_NAMES[1]]
        assert ds.filter(slope=[0.0, 0.1], stature=(1.6, 1.8)).names == TINY_NAMES[::2]
        assert len(ds.filter(status="converged")) == ds.counts().get("converged", 0)
        assert len(ds.filter(status=list(D.STATUSES))) == 3
        with pytest.raises(KeyError, match="no index column 'colour'"):
            ds.filter(colour=1)
        it = ds.filter(slope=(0.01, None)).arrays("q", as_torch=True)
        assert len(calls) == n_index  # nothing read before the first item is asked for
        name, q = next(it)
        assert name == TINY_NAMES[1] and isinstance(q, torch.Tensor)
        assert q.dtype == torch.float64 and q.shape[1] == 31
        assert calls[n_index:] == [f"/variants/{name}/q"]
        v = ds.variant(TINY_NAMES[2])
        assert v.params == {"slope": 0.1, "stature": 1.7} and v.summary["name"] == TINY_NAMES[2]
        np.testing.assert_array_equal(v["q"], next(it)[1].numpy())
    with pytest.raises(Exception):  # noqa: B017 - h5py's closed-file error
        ds.variant(TINY_NAMES[0])["q"]


def test_rerun_solves_nothing_and_keeps_files(local_dataset, tiny_config):
    out, _ = local_dataset
    before = (out / "dataset.h5").read_bytes()
    report = D.build_dataset(tiny_config, out)
    assert report.n_solved == 0 and report.n_skipped == 3
    assert (out / "dataset.h5").read_bytes() == before


def test_other_config_in_same_dir_is_refused(local_dataset, tmp_path, capsys):
    out, _ = local_dataset
    cfg = write_tiny(tmp_path / "other.yaml", extra="surface: {friction: 0.5}\n")
    code = main(["dataset", str(cfg), "--out", str(out)])
    err = capsys.readouterr().err
    assert code == EXIT_USAGE
    assert "another config" in err and "surface.friction: 0.45 -> 0.5" in err
    assert "Traceback" not in err


def test_fingerprint_ignores_how_the_run_goes(tmp_path):
    from dataclasses import replace

    from torchgait.config import load_config, with_overrides

    cfg = load_config(write_tiny(tmp_path / "a.yaml"))
    h = D.fingerprint_hash(D.config_fingerprint(cfg))
    same = [with_overrides(cfg, batch_size=7),
            replace(cfg, dataset=replace(cfg.dataset, backend="ray", keep_shards=True))]
    assert all(D.fingerprint_hash(D.config_fingerprint(c)) == h for c in same)
    other = with_overrides(cfg, dtype="float32")
    assert D.fingerprint_diff(D.config_fingerprint(cfg), D.config_fingerprint(other)) == [
        'run.dtype: "float64" -> "float32"']


def test_locked_dir_is_refused(tmp_path, tiny_config):
    out = tmp_path / "ds"
    out.mkdir()
    with open(out / ".lock", "a+") as fh:
        fcntl.flock(fh.fileno(), fcntl.LOCK_EX)
        with pytest.raises(D.DatasetError, match="another torchgait dataset run"):
            D.build_dataset(tiny_config, out)


def test_a_solve_that_raises_is_recorded_as_error(tmp_path, tiny_config, monkeypatch):
    import torchgait.api

    def boom(variants, **kw):
        raise RuntimeError("linear solve failed")

    monkeypatch.setattr(torchgait.api, "solve_variants", boom)
    report = D.build_dataset(tiny_config, tmp_path / "ds")
    assert report.counts == {"error": 3}
    with open_dataset(tmp_path / "ds") as ds:
        assert ds.counts() == {"error": 3}
        row = ds.index[0]
        assert row["error"] == "RuntimeError: linear solve failed" and row["shard"] == 0
        assert list(ds.arrays("q")) == []
        with pytest.raises(KeyError, match="status error"):
            ds.variant(TINY_NAMES[0])["q"]
    assert "error 3" in (tmp_path / "ds" / "DATASET.md").read_text()


def test_plot_script_draws_the_metrics(local_dataset, tmp_path):
    import importlib.util

    spec = importlib.util.spec_from_file_location("plot_dataset", ROOT / "scripts" /
                                                  "plot_dataset.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    out, _ = local_dataset
    png = tmp_path / "m.png"
    assert mod.main([str(out), "--out", str(png)]) == 0
    assert png.stat().st_size > 20_000


@pytest.mark.parametrize("text, needle", [
    ("sweep: {slop: [0.0, 0.1]}\n", "sweep.slop"),
    ("dataset: {backend: spark}\n", "dataset.backend = 'spark'"),
    ("dataset: {ray_num_cpus: 0}\n", "dataset.ray_num_cpus"),
])
def test_bad_input_exits_2_naming_the_key(tmp_path, capsys, text, needle):
    cfg = tmp_path / "bad.yaml"
    cfg.write_text(text)
    code = main(["dataset", str(cfg), "--out", str(tmp_path / "out")])
    err = capsys.readouterr().err
    assert code == EXIT_USAGE and needle in err and "Traceback" not in err
    assert not (tmp_path / "out").exists()


def test_with_a_continuation_each_shard_holds_whole_chains(tmp_path):
    """_plan_batches: chains along the slope (one per stature) packed whole into shards of
    at most batch_size variants, a chain longer than that alone; the dataset's index says
    where each variant started (the guess here: nothing converges in these budgets)."""
    from torchgait.config import expand_variants, load_config

    from .conftest import TINY

    text = (TINY.replace("BATCH", "4").replace("solver: {", "solver: {continuation: slope, ")
            .replace("sweep: {slope: [0.0, 0.05, 0.1], stature: [1.7]}",
                     "sweep: {slope: [0.0, 0.1], stature: [1.6, 1.7, 1.8]}"))
    (tmp_path / "c.yaml").write_text(text)
    cfg = load_config(tmp_path / "c.yaml")
    variants = expand_variants(cfg)          # (slope, stature), stature fastest
    plan = D._plan_batches(variants, 4, 7, "slope")
    names = [[v.name for v in b] for _, b in plan]
    by = {v.name: v.params for v in variants}
    assert [i for i, _ in plan] == [7, 8] and [len(b) for b in names] == [4, 2]
    for b in names:                          # whole chains: both slopes of each stature
        st = [by[n]["stature"] for n in b]
        assert all(st.count(x) == 2 for x in st)
    assert [len(b) for _, b in D._plan_batches(variants, 1, 0, "slope")] == [2, 2, 2]
    assert [len(b) for _, b in D._plan_batches(variants, 4, 0, None)] == [4, 2]
    report = D.build_dataset(cfg, tmp_path / "ds")
    assert report.n_variants == 6
    with open_dataset(tmp_path / "ds") as ds:
        assert {r["started_from"] for r in ds.index} == {"initial guess"}
