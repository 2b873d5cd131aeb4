"""The profiling script's Jacobian timing mode, on the smallest batch."""

import json

import torch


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
