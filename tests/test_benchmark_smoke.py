"""Smoke test of scripts/benchmark.py on a tiny problem (no timing is asserted)."""

import json
import os
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def bench(load_script):
    return load_script("benchmark")


def test_benchmark_script_runs_and_writes_tables(bench, tmp_path):
    out = tmp_path / "BENCH.md"
    # an unknown peer stands in for a missing one: the script must say so and go on
    assert bench.main(["--tiny", "--batches", "1,2", "--repeats", "1", "--max-evals", "2",
                       "--max-iter", "2", "--dtype", "float64", "--problems", "sweep",
                       "--peers", "slsqp,nosuchpeer", "--peer-variants", "1",
                       "--peer-max-iter", "2", "--peer-max-time", "20", "--threads", "1",
                       "--descent-target", "1e-3", "--lm-factor", "dense",
                       "--lm-row-scale", "100", "--lm-damping-run", "2",
                       "--out", str(out)]) == 0
    data = json.loads(out.with_suffix(".json").read_text())
    assert data["complete"] is True
    # the descent target reaches every solve, and the report says so
    assert all(r["settings"]["descent_target"] == 1e-3 for r in data["rows"])
    assert all(r["settings"]["lm_factor"] == "dense" for r in data["rows"])
    assert all(r["settings"]["lm_row_scale"] == 100.0 for r in data["rows"])
    assert all(r["settings"]["lm_damping_run"] == 2.0 for r in data["rows"])
    assert [(r["problem"], r["B"]) for r in data["rows"]] == [("sweep", 1), ("sweep", 2)]
    assert all(r["wall_s"] > 0 and 0 <= r["converged"] <= r["B"] for r in data["rows"])
    # each row names its variants and their costs (the peers' rows carry theirs)
    assert [len(r["variants"]) for r in data["rows"]] == [1, 2]
    assert all(len(r["costs"]) == r["B"] and r["cost_median"] >= 0 for r in data["rows"])
    assert "missing" in data["peers"]["nosuchpeer"]
    assert len(data["peers"]["slsqp"]["runs"]) == 1
    text = out.read_text()
    assert "| sweep | float64 | 2 |" in text
    assert "nosuchpeer**: not run" in text
    assert "ratio torchgait/slsqp" in text
    assert "at or below 0.001 (solver.descent_target" in text
    assert "solver.lm_factor = `dense`" in text
    assert "solver.lm_row_scale = 100." in text
    assert "solver.lm_damping_run = 2." in text
    assert "| conv. | cost | peak MiB |" in text and "| cost (median) |" in text
    assert data["info"]["threads"] == 1
    # the tests' own pattern cache (tests/conftest.py), named in the report
    assert data["info"]["pattern_cache"]["dir"] == os.environ["TORCHGAIT_CACHE_DIR"]
    assert "Sparsity-pattern cache: `" in text
    # a peer that refused every variant has no time to compare with
    for r in data["peers"]["slsqp"]["runs"]:
        r["message"] = "not run: too many equalities"
    again = tmp_path / "AGAIN.md"
    bench.write_report(again, data["info"], data["rows"], data["peers"], data["throughput"])
    assert "| not run | n/a |" in again.read_text()
    # a report named BENCHMARKS.md is the hand-written summary, this run, then the notes;
    # any other name is the run alone
    top = tmp_path / "BENCHMARKS.md"
    bench.write_report(top, data["info"], data["rows"], data["peers"], data["throughput"])
    full = top.read_text()
    summary = (ROOT / "docs" / "benchmark_summary.md").read_text().splitlines()[0]
    notes = (ROOT / "docs" / "benchmark_notes.md").read_text().splitlines()[0]
    assert full.index(summary) < full.index("## The run this file was written by") \
        < full.index("| sweep | float64 | 2 |") < full.index(notes)
    assert summary not in text and notes not in text


def test_sweep_grid_has_b_variants(bench):
    assert bench._grid(64) == (8, 8) and bench._grid(12) == (3, 4) and bench._grid(1) == (1, 1)
    assert len(bench.sweep_variants(ROOT / "configs" / "sweep_slope_stature.yaml", 4)) == 4


def test_benchmark_refuses_an_out_it_cannot_write_before_solving(bench, tmp_path, capsys):
    for bad, why in ((tmp_path, "is a directory"), (tmp_path / "no" / "B.md", "does not exist"),
                     (tmp_path / "B.json", "ends in .json")):
        with pytest.raises(SystemExit) as e:
            bench.main(["--tiny", "--batches", "1", "--peers", "none", "--out", str(bad)])
        assert e.value.code == 2
        err = capsys.readouterr().err
        assert "--out" in err and why in err


def test_benchmark_refuses_a_negative_descent_target(bench, capsys):
    with pytest.raises(SystemExit) as e:
        bench.main(["--tiny", "--batches", "1", "--peers", "none", "--descent-target", "-1"])
    assert e.value.code == 2
    assert "--descent-target -1.0: allowed a finite number >= 0" in capsys.readouterr().err
    with pytest.raises(SystemExit) as e:
        bench.main(["--tiny", "--batches", "1", "--peers", "none", "--lm-row-scale", "-1"])
    assert e.value.code == 2
    assert "--lm-row-scale -1.0: allowed a finite number >= 0" in capsys.readouterr().err
    with pytest.raises(SystemExit) as e:
        bench.main(["--tiny", "--batches", "1", "--peers", "none", "--lm-damping-run", "0.5"])
    assert e.value.code == 2
    assert "--lm-damping-run 0.5: allowed a finite number >= 1" in capsys.readouterr().err


def test_an_interrupted_benchmark_keeps_the_cases_it_finished(bench, tmp_path, monkeypatch):
    out = tmp_path / "B.md"
    solve, calls = bench.torchgait_solve, []

    def failing(*a, **k):       # the warm-up, B = 1, then B = 2 is interrupted
        calls.append(1)
        if len(calls) == 3:
            raise KeyboardInterrupt
        return solve(*a, **k)

    monkeypatch.setattr(bench, "torchgait_solve", failing)
    with pytest.raises(KeyboardInterrupt):
        bench.main(["--tiny", "--batches", "1,2", "--repeats", "1", "--max-evals", "2",
                    "--max-iter", "2", "--dtype", "float64", "--problems", "sweep",
                    "--peers", "none", "--threads", "1", "--out", str(out)])
    data = json.loads(out.with_suffix(".json").read_text())
    assert data["complete"] is False
    assert [(r["problem"], r["B"]) for r in data["rows"]] == [("sweep", 1)]
    assert not out.exists()


def test_walks_script_parses_its_overrides(load_script):
    walks = load_script("walks")
    names = {"lm_damping_update", "active_set_sweeps", "max_step"}
    assert walks._override("lm_damping_update=fixed", names) == ("lm_damping_update", "fixed")
    assert walks._override("active_set_sweeps=10", names) == ("active_set_sweeps", 10)
    assert walks._override("max_step=0.1", names) == ("max_step", 0.1)
    with pytest.raises(SystemExit, match="--set 'nosuch=1': expected NAME=VALUE"):
        walks._override("nosuch=1", names)
    with pytest.raises(SystemExit, match="expected NAME=VALUE"):
        walks._override("max_step", names)


def test_a_peers_chain_is_weighted_as_torchgaits_batch(bench):
    """peer_per_gait: plain mean without a continuation; along a chain, the share of cold
    starts that torchgait's batch has (chains / B) times the cold runs' mean, the rest
    times the warm runs' mean."""
    runs = [dict(wall_s=100.0, started_from="initial guess"),
            dict(wall_s=20.0, started_from="v0"), dict(wall_s=40.0, started_from="v1")]
    assert bench.peer_per_gait(runs, None) == pytest.approx(160 / 3)
    assert bench.peer_per_gait(runs, 0.125) == pytest.approx(0.125 * 100 + 0.875 * 30)
    assert bench.peer_per_gait(runs[:1], 0.125) == 100.0
    vs = bench.sweep_variants(ROOT / "configs" / "sweep_slope_stature.yaml", 4, "slope")
    assert {v.config.solver.continuation for v in vs} == {"slope"}
