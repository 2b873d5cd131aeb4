"""The `torchgait` command as a user runs it: messages, exit codes, files."""

import json
import sys
from pathlib import Path

import numpy as np
import pytest

from torchgait.cli import EXIT_USAGE, _progress_worst, main

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT.parent / "shared" / "tools"))


def run(capsys, *argv):
    code = main(list(argv))
    out, err = capsys.readouterr()
    return code, out, err


BAD = {
    "typo top-level": ("surfce:\n  slope: 0.1\n", "did you mean 'surface'"),
    "typo nested": ("surface:\n  slop: 0.1\n", "surface.slop"),
    "string slope": ("surface:\n  slope: steep\n", "surface.slope"),
    "bool friction": ("surface:\n  friction: true\n", "surface.friction"),
    "negative mass": ("model:\n  anthropometry:\n    body_mass: -70\n", "body_mass"),
    "slope too steep": ("surface:\n  slope: 1.5\n", "surface.slope"),
    "zero d_min": ("gait:\n  d_min: 0\n", "gait.d_min"),
    "unknown method": ("solver:\n  method: newton\n", "solver.method"),
    "float n_steps": ("plan:\n  n_steps: 2.5\n", "plan.n_steps"),
    "missing model": ("model:\n  file: nowhere.yaml\n", "model.file"),
    "bad sweep axis": ("sweep:\n  colour: [1, 2]\n", "sweep.colour"),
    "yaml syntax": ("surface: [1, 2\n", "YAML"),
    "not a mapping": ("- 1\n- 2\n", "mapping"),
}


@pytest.mark.parametrize("case", sorted(BAD))
def test_bad_config_exits_2_with_one_message(tmp_path, capsys, case):
    text, needle = BAD[case]
    cfg = tmp_path / "bad.yaml"
    cfg.write_text(text)
    code, out, err = run(capsys, "solve", str(cfg), "--out", str(tmp_path / "out"))
    assert code == EXIT_USAGE
    assert "Traceback" not in err
    assert needle.lower() in err.lower(), err
    assert len(err.strip().splitlines()) <= 3


def test_missing_config_file(tmp_path, capsys):
    code, _, err = run(capsys, "solve", str(tmp_path / "missing.yaml"))
    assert code == EXIT_USAGE and "missing.yaml" in err


def test_missing_results_file(tmp_path, capsys):
    for cmd in ("plot", "export-usd"):
        code, _, err = run(capsys, cmd, str(tmp_path / "nope.npz"))
        assert code == EXIT_USAGE and "nope.npz" in err


def test_model_summary_and_png(tmp_path, capsys):
    png = tmp_path / "posture.png"
    code, out, _ = run(capsys, "model", "--png", str(png))
    assert code == 0
    assert "31 DOFs" in out and "82.80 kg" in out and "knee_extension_r" in out
    assert png.stat().st_size > 10_000


def test_model_bad_file(tmp_path, capsys):
    bad = tmp_path / "m.yaml"
    bad.write_text("segments: 3\n")
    code, _, err = run(capsys, "model", str(bad))
    assert code == EXIT_USAGE and "segments" in err


def _tiny_config(tmp_path, output: str, sweep: str,
                 solver: str = "{max_evals: 6, max_inner: 3, max_iter: 6}"):
    """A one-step walk on a coarse spline with a few solver iterations, as tiny.yaml."""
    cfg = tmp_path / "tiny.yaml"
    cfg.write_text(
        "name: tiny\n"
        "plan: {n_steps: 1, start_toe: [-0.5, 0.0, 0.0], end_toe: [-0.5, 0.0, 0.0]}\n"
        "discretization: {segments_per_stage: 2, samples_per_segment: 1}\n"
        f"solver: {solver}\n"
        f"output: {output}\n"
        f"sweep: {sweep}\n")
    return cfg


def test_solve_writes_every_output_and_resumes(tmp_path, capsys):
    from check_results import check

    cfg = _tiny_config(tmp_path, "{gif: false}", "{slope: [0.0, 0.1]}")
    out = tmp_path / "out"
    code, stdout, err = run(capsys, "solve", str(cfg), "--out", str(out))
    assert code in (0, 1)
    rows = (out / "summary.csv").read_text().splitlines()
    assert len(rows) == 3 and rows[0].startswith("name,status")
    for d in sorted(p for p in out.iterdir() if p.is_dir()):
        assert check(d / "results.npz") == []
        s = json.loads((d / "summary.json").read_text())
        assert s["status"] in ("converged", "max_iter", "infeasible", "diverged")
        assert set(s["max_violation"]) >= {"zmp", "contact_slip", "yaw"}
        assert (d / "gait.usda").exists()
        assert {p.name for p in (d / "plots").iterdir()} >= {"zmp_plan.png", "durations.png"}
        r = np.load(d / "results.npz", allow_pickle=False)
        assert r["q"].shape[1] == 31
        # where each family's worst violation sits, and one line per unconverged variant
        ratios = {k: v / s["tolerance"][k] for k, v in s["max_violation"].items()}
        worst = max(ratios, key=ratios.get)
        assert s["worst_at"][worst]["value"] == pytest.approx(s["max_violation"][worst])
        if s["status"] != "converged":
            line = next(ln for ln in stdout.splitlines() if ln.startswith(f"{s['name']}: worst "))
            assert f"worst {worst} " in line and f"({ratios[worst]:.2f}x tol)" in line
    if code == 1:
        assert "did not converge" in err
    # a second run skips converged variants only and ends the same way
    code2, stdout2, _ = run(capsys, "solve", str(cfg), "--out", str(out))
    assert code2 == code


def test_solve_on_worker_processes_writes_every_variant_as_one_process(tmp_path, capsys):
    """`solve --workers 2`: every variant's results and summary, with the status and
    iterations it gets in one process of the workers' thread count (1 here)."""
    cfg = _tiny_config(tmp_path, "{gif: false, plots: false, usd: none}",
                       "{slope: [0.0, 0.1], stature: [1.6, 1.9]}")
    import torch

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        code1, _, _ = run(capsys, "solve", str(cfg), "--out", str(tmp_path / "one"))
    finally:
        torch.set_num_threads(threads)
    code2, _, _ = run(capsys, "solve", str(cfg), "--out", str(tmp_path / "par"),
                      "--workers", "2")
    assert code1 == code2
    names = sorted(p.name for p in (tmp_path / "one").iterdir() if p.is_dir())
    assert len(names) == 4
    assert sorted(p.name for p in (tmp_path / "par").iterdir() if p.is_dir()) == names
    for n in names:
        a = json.loads((tmp_path / "one" / n / "summary.json").read_text())
        b = json.loads((tmp_path / "par" / n / "summary.json").read_text())
        assert (a["status"], a["iterations"], a["cost"]) == (b["status"], b["iterations"], b["cost"])
        qa = np.load(tmp_path / "one" / n / "results.npz")["q"]
        assert np.array_equal(qa, np.load(tmp_path / "par" / n / "results.npz")["q"])
    code, _, err = run(capsys, "solve", str(cfg), "--workers", "0", "--out", str(tmp_path / "x"))
    assert code == EXIT_USAGE and "run.workers = 0" in err


def test_solve_with_continuation_writes_every_variant_and_where_it_started(tmp_path, capsys):
    """solver.continuation: the sweep in one batch of chains, whatever run.batch_size; each
    variant written with `started_from` (the guess here: no variant converges in 3
    iterations, and a chain's next variant starts from a converged one only)."""
    cfg = _tiny_config(tmp_path, "{gif: false, plots: false, usd: none}",
                       "{slope: [0.0, 0.1], stature: [1.6, 1.9]}",
                       "{max_evals: 3, max_inner: 3, max_iter: 3, continuation: slope}")
    code, _, err = run(capsys, "solve", str(cfg), "--out", str(tmp_path / "c"),
                       "--batch-size", "1")
    assert code == 1 and "2 chain(s) along slope" in err
    dirs = sorted(p for p in (tmp_path / "c").iterdir() if p.is_dir())
    assert len(dirs) == 4
    for d in dirs:
        s = json.loads((d / "summary.json").read_text())
        assert s["status"] != "converged" and s["started_from"] == "initial guess"
    rows = (tmp_path / "c" / "summary.csv").read_text().splitlines()
    assert "started_from" in rows[0].split(",") and rows[1].count("initial guess") == 1


def test_solve_hands_the_chains_heads_to_solve_chains(tmp_path, capsys, monkeypatch):
    """solver.continuation_heads reaches `torchgait solve`'s chains: solve_chains gets the
    heads of the config's axis (a stand-in that stops the run there)."""
    from torchgait import api

    cfg = _tiny_config(tmp_path, "{gif: false, plots: false, usd: none}",
                       "{slope: [0.0, 0.1], stature: [1.6, 1.7, 1.8]}",
                       "{continuation: slope, continuation_heads: stature}")
    given = {}

    def stop(batch, chains, **kw):
        given.update(kw, chains=chains, names=[v.name for v in batch])
        raise ValueError("stopped here")

    monkeypatch.setattr(api, "solve_chains", stop)
    code, _, err = run(capsys, "solve", str(cfg), "--out", str(tmp_path / "h"))
    assert code != 0 and "stopped here" in err
    # chains [0, 3], [1, 4], [2, 5] (stature fastest); 1.7 m from 1.8 m
    assert given["chains"] == [[0, 3], [1, 4], [2, 5]] and given["heads"] == {1: 2}
    # the same from the command line, over a config without them
    bare = _tiny_config(tmp_path, "{gif: false, plots: false, usd: none}",
                        "{slope: [0.0, 0.1], stature: [1.6, 1.7, 1.8]}")
    given.clear()
    code, _, err = run(capsys, "solve", str(bare), "--out", str(tmp_path / "h2"),
                       "--continuation", "slope", "--continuation-heads", "stature")
    assert code != 0 and "stopped here" in err and given["heads"] == {1: 2}
    code, _, err = run(capsys, "solve", str(bare), "--out", str(tmp_path / "h3"),
                       "--continuation-heads", "stature")
    assert code != 0 and "solver.continuation_heads" in err and "needs solver.continuation" in err


def test_progress_shows_a_feasible_violation_below_one():
    assert _progress_worst({"worst_violation": 0.9985}) == "0.999x tol"
    assert _progress_worst({"worst_violation": 1.0004}) == "1x tol"
    assert _progress_worst({"worst_violation": 9238.1}) == "9.24e+03x tol"


def test_cache_command_lists_and_clears_only_its_entries(tmp_path, capsys, monkeypatch):
    from torchgait import cache

    monkeypatch.setenv(cache.ENV, str(tmp_path / "c"))
    code, out, _ = run(capsys, "cache")
    assert code == 0 and "not created yet" in out and "0 entries" in out
    cache.save("lm_pattern", "a", [1])
    cache.save("lm_coloring", "b", [2])
    cache.save("lm_coloring", "c", [3])
    foreign = tmp_path / "c" / "notes.txt"
    foreign.write_text("someone else's file")
    code, out, _ = run(capsys, "cache")
    assert code == 0 and str(tmp_path / "c") in out
    assert "3 entries" in out and "lm_coloring 2, lm_pattern 1" in out
    code, out, _ = run(capsys, "cache", "--clear")
    assert code == 0 and "deleted 3 cache entries" in out
    assert cache.entries() == [] and foreign.read_text() == "someone else's file"
    assert not (tmp_path / "c" / "lm_pattern").exists()
    monkeypatch.setenv(cache.ENV, "off")
    code, out, _ = run(capsys, "cache")
    assert code == 0 and "off" in out


def _converged_on_disk(out, variant, scale: float = 1.0):
    """variant's guess (times scale) written to out/NAME as a converged result: its
    results.npz's path."""
    import json as _json

    from torchgait.api import build_problem
    from torchgait.export.results import dense_arrays, write_results_npz
    from torchgait.gait.guess import initial_guess

    P = build_problem([variant])
    (out / variant.name).mkdir(parents=True)
    write_results_npz(out / variant.name / "results.npz",
                      dense_arrays(P, initial_guess(P) * scale, 0))
    (out / variant.name / "summary.json").write_text(_json.dumps({"status": "converged"}))
    return out / variant.name / "results.npz"


def test_a_rerun_starts_a_chain_from_the_converged_variant_on_disk(tmp_path):
    """_chains_to_solve: a converged variant already in --out splits its chain, and the
    variant after it starts from its results.npz (warm_start_x), named in started_from;
    along a body axis as a correction of the guess (correction_x), as in memory."""
    import torch

    from torchgait.api import build_problem, correction_x, warm_start_x
    from torchgait.cli import _chains_to_solve
    from torchgait.config import expand_variants, load_config

    cfg = load_config(_tiny_config(tmp_path, "{gif: false}", "{slope: [0.0, 0.1, 0.2]}",
                                   "{continuation: slope}"))
    variants = expand_variants(cfg)
    done = variants[1]
    path = _converged_on_disk(tmp_path / "out", done)
    todo = [variants[0], variants[2]]
    chains, starts = _chains_to_solve(cfg, variants, todo, tmp_path / "out")
    assert chains == [[0], [1]] and set(starts) == {1}
    x, origin = starts[1]
    assert origin == done.name
    assert torch.equal(x, warm_start_x(build_problem([variants[2]]), path)[0])
    # along the stature the start from disk is a correction of the guess
    cfg = load_config(_tiny_config(tmp_path, "{gif: false}", "{stature: [1.6, 1.75, 1.9]}",
                                   "{continuation: stature}"))
    variants = expand_variants(cfg)
    done = variants[1]
    path = _converged_on_disk(tmp_path / "out", done, scale=1.001)
    chains, starts = _chains_to_solve(cfg, variants, [variants[0], variants[2]],
                                      tmp_path / "out")
    Q = build_problem([done, variants[2]])
    want = correction_x(Q.select([0]), warm_start_x(Q.select([0]), path), Q.select([1]))[0]
    assert chains == [[0], [1]] and torch.equal(starts[1][0], want)
    assert not torch.equal(want, warm_start_x(Q.select([1]), path)[0])


def test_summary_csv_names_how_each_variant_started(tmp_path):
    """summary.csv gets started_from and start_transfer columns where the rows have them."""
    from torchgait.cli import _write_csv

    base = {"max_violation": {"zmp": 0.001}, "tolerance": {"zmp": 0.002}, "params": {}}
    rows = [{**base, "name": "a", "started_from": "initial guess"},
            {**base, "name": "b", "started_from": "a", "start_transfer": "correction"}]
    _write_csv(tmp_path / "s.csv", rows)
    head, first, second = (tmp_path / "s.csv").read_text().splitlines()
    cols = head.split(",")
    assert cols[-2:] == ["started_from", "start_transfer"]
    assert first.split(",")[-2:] == ["initial guess", ""]
    assert second.split(",")[-2:] == ["a", "correction"]
    _write_csv(tmp_path / "t.csv", [{**base, "name": "c"}])
    assert "start_transfer" not in (tmp_path / "t.csv").read_text()
