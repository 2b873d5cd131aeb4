"""Smoke test of scripts/benchmark.py on a tiny run (no timing is asserted)."""

import importlib.util
import json
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_benchmark_script_runs_and_writes_tables(tmp_path):
    spec = importlib.util.spec_from_file_location("benchmark", ROOT / "scripts" / "benchmark.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    out = tmp_path / "BENCH.md"
    assert mod.main(["--batch", "1", "2", "--repeat", "1", "--dtypes", "float64",
                     "--jacobian-max-batch", "1", "--out", str(out)]) == 0
    rows = json.loads(out.with_suffix(".json").read_text())["rows"]
    assert [r["B"] for r in rows] == [1, 2]
    assert all(r["merit_grad_s"] > 0 for r in rows)
    assert rows[0]["jacobian_s"] > 0
    assert "| float64 | 2 |" in out.read_text()
