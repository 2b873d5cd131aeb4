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
    # the figure beside the report, linked from it
    png = out.with_suffix(".png")
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert "![time per gait against B" in text and "(BENCH.png)" in text
    # --render writes the same report (and a figure) again from the raw numbers alone
    again = tmp_path / "RENDERED.md"
    assert bench.main(["--render", str(out.with_suffix(".json")), "--out", str(again)]) == 0
    assert again.read_text() == text.replace("BENCH.png", "RENDERED.png")
    assert again.with_suffix(".png").read_bytes() == png.read_bytes()
    # without --out, beside the raw numbers: never over the checkout's BENCHMARKS.md
    assert bench.main(["--render", str(out.with_suffix(".json"))]) == 0
    assert out.read_text() == text


def test_render_refuses_what_is_not_a_finished_run(bench, tmp_path, capsys):
    def file(name, text):
        (tmp_path / name).write_bytes(text if isinstance(text, bytes) else text.encode())
        return tmp_path / name

    cases = (
        (file("cut.json", json.dumps({"complete": False, "rows": [], "peers": {}})),
         "not a finished run's raw numbers (no info: an interrupted run"),
        (file("half.json", json.dumps({"complete": False, "info": {}, "rows": [], "peers": {}})),
         '"complete" is not true'),
        (file("list.json", "[1, 2]"), "a JSON list, not an object"),
        (file("thin.json", json.dumps({"complete": True, "info": {}, "rows": [], "peers": {}})),
         "KeyError"),
        (file("bad.json", "{not json"), "not JSON"),
        (file("latin.json", b"\xff\xfe"), "not JSON text"),
        (tmp_path / "none.json", "cannot read it"))
    for src, why in cases:
        with pytest.raises(SystemExit) as e:
            bench.main(["--render", str(src), "--out", str(tmp_path / "R.md")])
        assert e.value.code == 2
        err = capsys.readouterr().err
        assert f"--render {str(src)!r}" in err and why in err
    assert not (tmp_path / "R.md").exists() and not (tmp_path / "R.png").exists()
    # the report may not take the figure's name
    with pytest.raises(SystemExit) as e:
        bench.main(["--render", str(cases[0][0]), "--out", str(tmp_path / "R.png")])
    assert e.value.code == 2 and "ends in .png" in capsys.readouterr().err


def test_sweep_axes_come_from_the_variant_names(bench):
    names = ["sweep__slope0_stature1.55", "sweep__slope0.021429_stature1.55",
             "sweep__slope-0.1_stature1.7"]
    assert bench._sweep_axes(names) == {"slope": [0.0, 0.021429, -0.1],
                                        "stature": [1.55, 1.55, 1.7]}
    assert bench._sweep_axes(["level"]) is None                 # not a sweep's name
    assert bench._sweep_axes(["s__slope0_stature1", "s__slope1"]) is None   # ragged
    assert bench._sweep_axes(["s__slopex"]) is None                          # no value


def test_figure_draws_a_grid_with_an_unconverged_variant(bench, tmp_path):
    from matplotlib.image import AxesImage, imread
    from matplotlib.patches import Rectangle

    names = [f"s__slope{a}_stature{h}" for a in (0.0, 0.1) for h in (1.6, 1.8)]
    row = dict(problem="sweep", dtype="float64", B=4, wall_s=8.0, per_gait_s=2.0,
               converged=3, variants=names, costs=[1e-7, 2e-8, 3e-6, 0.0],
               iterations=[20, 30, 40, 300],
               status=["converged"] * 3 + ["max_iter"])
    level = dict(row, problem="level", B=1, per_gait_s=7.0, converged=1)
    peers = {"ipopt": {"runs": [dict(wall_s=20.0, message="ok", started_from="initial guess")]},
             "slsqp": {"runs": [dict(wall_s=0.1, message="not run: too many equalities")]},
             "absent": {"missing": "not installed"}}
    info = dict(cpu="test CPU", cpu_count=2, torch="x", device="cpu", continuation="slope")
    fig = bench.build_figure(info, [level, row], peers)
    times, grid = fig.axes[:2]
    images = [a for a in grid.get_children() if isinstance(a, AxesImage)]
    assert len(images) == 1 and images[0].get_array().shape == (2, 2)
    # the grid: slope along x, stature along y; the zero cost drawn a decade below the rest
    assert images[0].get_array()[1, 1] == 2e-9 and images[0].get_array()[0, 1] == 3e-6
    outlines = [p for p in grid.patches if isinstance(p, Rectangle) and not p.get_fill()]
    assert len(outlines) == 1 and outlines[0].get_xy() == (0.5, 0.5)  # slope 0.1, 1.8 m
    assert sorted(t.get_text() for t in grid.texts) == ["20", "30", "300", "40"]
    legend = [t.get_text() for t in times.get_legend().get_texts()]
    assert any(t.startswith("ipopt") for t in legend)
    assert not any(t.startswith(("slsqp", "absent")) for t in legend)  # refused / missing
    assert any("10.0x" in t.get_text() for t in times.texts)           # 20 s against 2 s
    path = bench.write_figure(tmp_path / "F.png", info, [level, row], peers)
    assert path == tmp_path / "F.png"
    h, w, _ = imread(path).shape
    assert (w, h) == (1380, 552)                # 11.5 x 4.6 in at 120 dpi
    assert bench.write_figure(tmp_path / "G.png", info, [], peers) is None
    assert not (tmp_path / "G.png").exists()
    # a float32-only run still draws its sweep; names that are no grid get the notice
    f32 = bench.build_figure(info, [dict(row, dtype="float32")], {})
    assert any(isinstance(a, AxesImage) for a in f32.axes[1].get_children())
    flat = bench.build_figure(info, [dict(row, variants=["a", "b", "c", "d"])], {})
    assert "no sweep of slopes x statures" in flat.axes[1].texts[0].get_text()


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
    for bad in (["--continuation-heads", "stature"],
                ["--continuation", "slope", "--continuation-heads", "slope"]):
        with pytest.raises(SystemExit) as e:
            bench.main(["--tiny", "--batches", "1", "--peers", "none", *bad])
        assert e.value.code == 2
        assert "needs --continuation along the other axis" in capsys.readouterr().err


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
