"""kill -9 a real `torchgait dataset` run part-way, rerun it, and check nothing is lost or twice."""

import json
import os
import signal
import subprocess
import sys
import time

import h5py
import pytest

from torchgait.data import open_dataset

from .conftest import ROOT, TINY_NAMES, write_tiny


def _cmd(cfg, out):
    return [sys.executable, "-m", "torchgait.cli", "dataset", str(cfg), "--out", str(out)]


def _env():
    return {**os.environ, "PYTHONPATH": str(ROOT), "OMP_NUM_THREADS": "1"}


def test_kill_9_then_rerun_completes_every_variant_once(tmp_path):
    cfg = write_tiny(tmp_path / "tiny.yaml", batch_size=1)  # 3 batches, 3 shards
    out = tmp_path / "ds"
    first = out / "shards" / "shard-00000.json"
    proc = subprocess.Popen(_cmd(cfg, out), env=_env(), stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 120
        while not first.exists() and proc.poll() is None and time.monotonic() < deadline:
            time.sleep(0.02)
        assert proc.poll() is None, f"the run ended before it could be killed: {proc.stderr.read()}"
        assert first.exists(), "no shard written within 120 s"
        proc.send_signal(signal.SIGKILL)
        assert proc.wait(30) == -signal.SIGKILL
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        proc.stderr.close()
    assert not (out / "dataset.h5").exists()  # killed before the merge
    kept = json.loads(first.read_text())["variants"]
    assert kept == TINY_NAMES[:1]
    # what a kill in the middle of a write leaves: a temporary file, a shard without marker
    (out / "shards" / ".shard-00001.h5.tmp").write_bytes(b"\x89HDF half a file")
    (out / "shards" / "shard-00005.h5").write_bytes(b"\x89HDF torn")

    rerun = subprocess.run(_cmd(cfg, out), env=_env(), capture_output=True, text=True,
                           timeout=300)
    assert rerun.returncode in (0, 1), rerun.stderr
    assert "1 variant(s) were already in" in rerun.stdout
    assert "dataset tiny: 3 variants (2 solved now, 1 kept)" in rerun.stdout
    assert not (out / "shards").exists()

    with h5py.File(out / "dataset.h5", "r") as f:  # every array of every variant reads back
        assert sorted(f["variants"]) == sorted(TINY_NAMES)
        for g in f["variants"].values():
            for d in g.values():
                d[()]
    with open_dataset(out) as ds:
        assert ds.names == TINY_NAMES  # once each, in sweep order
        shard = dict(zip(ds.names, ds.column("shard").tolist(), strict=True))
        assert shard[TINY_NAMES[0]] == 0  # kept from before the kill, not solved again
        assert len({shard[n] for n in TINY_NAMES[1:]} | {0}) == 3
        assert all(s in ("converged", "max_iter", "infeasible", "diverged") for s in
                   ds.column("status"))
    lines = (out / "index.csv").read_text().splitlines()
    assert len(lines) == 4 and sum(line.startswith(TINY_NAMES[0] + ",") for line in lines) == 1
    assert "3 gait variants" in (out / "DATASET.md").read_text()


@pytest.mark.parametrize("where", ["tmp", "unmarked"])
def test_torn_shards_are_discarded(tmp_path, where):
    from torchgait.export.dataset import _scan_shards

    d = tmp_path / "shards"
    d.mkdir()
    bad = d / (".shard-00000.h5.tmp" if where == "tmp" else "shard-00000.h5")
    bad.write_bytes(b"torn")
    found, next_id = _scan_shards(d)
    assert found == {} and not bad.exists()
