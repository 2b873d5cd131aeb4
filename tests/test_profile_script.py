"""The profiling script's Jacobian timing mode, on the smallest batch."""

import json

import torch


def _tiny_config(tmp_path, solver: str):
    """A one-step walk with two segments per stage and the given `solver:` section."""
    cfg = tmp_path / "tiny.yaml"
    cfg.write_text(
        "name: tiny\n"
        "plan: {n_steps: 1, start_toe: [-0.5, 0.0, 0.0], end_toe: [-0.5, 0.0, 0.0]}\n"
        "discretization: {segments_per_stage: 2, samples_per_segment: 1}\n"
        f"solver: {solver}\n")
    return cfg


def test_jacobian_timing_mode_writes_per_gait_times(load_script, tmp_path, capsys):
    mod = load_script("profile_solve")
    out = tmp_path / "jac.json"
    threads = torch.get_num_threads()
    try:
        assert mod.main(["--jacobian-batches", "1,2", "--evals", "1", "--threads", "1",
                         "--out", str(out)]) == 0
    finally:
        torch.set_num_threads(threads)  # the script sets it for the whole process
    rows = json.loads(out.read_text())["jacobian"]
    assert [r["batch"] for r in rows] == [1, 2]
    for r in rows:
        assert r["n_colors"] > 1
        for k in ("evaluate_float64_s", "jacobian_float64_s", "jacobian_float32_s"):
            assert r[k] > 0, k
        assert abs(r["jacobian_per_gait_float64_s"] * r["batch"] - r["jacobian_float64_s"]) < 1e-12
    assert "per gait" in capsys.readouterr().out


def test_solve_timing_mode_splits_the_wall_time_by_piece_and_phase(load_script, tmp_path,
                                                                   capsys):
    mod = load_script("profile_solve")
    cfg = _tiny_config(tmp_path, "{max_evals: 6, max_inner: 3, max_iter: 6, descent_cycles: 1}")
    threads = torch.get_num_threads()
    try:
        out = mod.time_solve(str(cfg))
    finally:
        torch.set_num_threads(threads)
    assert out["wall_s"] > 0
    assert out["pieces"]["jacobian (pattern included)"]["calls"] >= 1
    assert out["pieces"]["  of it: cholesky"]["calls"] >= 1     # the LM's factorisations
    ph = out["phases"]
    assert "feasibility" in ph
    # one variant: each of its LM iterations is reported once, in its phase (the descent
    # counts one more per cycle for its step, which is not an LM iteration)
    assert 1 <= sum(v["iterations"] for v in ph.values()) <= int(out["iterations"][0])
    assert 0 < sum(v["s"] for v in ph.values()) <= out["wall_s"]
    assert "by phase" in capsys.readouterr().out


def test_solve_timing_mode_logs_each_descent_restoration(load_script, tmp_path, capsys):
    import importlib

    gn = importlib.import_module("torchgait.solve.gauss_newton")
    orig = gn.solve_batch_lm
    mod = load_script("profile_solve")
    cfg = _tiny_config(tmp_path, "{descent_cycles: 2}")
    threads = torch.get_num_threads()
    try:
        out = mod.time_solve(str(cfg), cycles=True)
    finally:
        torch.set_num_threads(threads)
    assert gn.solve_batch_lm is orig                 # the stand-in is taken out again
    assert out["status"] == ["converged"] and len(out["cost"]) == 1
    log = out["restorations"]
    # one variant: one entry per descent round, each with that round's LM iterations
    rounds = sorted(k for k in out["phases"] if k.startswith("descent "))
    assert 1 <= len(log) <= 2 and len(log) == len(rounds)
    assert [e["iterations"] for e in log] == [out["phases"][k]["iterations"] for k in rounds]
    for e in log:
        assert e["start_cost"] >= 0 and e["end_cost"] >= 0
        assert e["worst_violation"] >= 0 and e["status"] in ("converged", "max_iter")
    assert "the descent's restorations" in capsys.readouterr().out
