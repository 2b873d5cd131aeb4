"""The Ray backend on a local Ray: the same dataset as the in-process backend.

CI installs the `ray` extra, so this runs there; without Ray it is skipped, saying why.
"""

import numpy as np
import pytest

ray = pytest.importorskip("ray", reason="Ray is not installed (pip install -e '.[ray]')")

from torchgait.data import open_dataset  # noqa: E402
from torchgait.export.dataset import build_dataset  # noqa: E402

from .conftest import ROOT, TINY_NAMES  # noqa: E402


@pytest.fixture(scope="module")
def local_ray():
    """A local Ray of 2 CPUs whose workers import this checkout's torchgait."""
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False,
             runtime_env={"env_vars": {"PYTHONPATH": str(ROOT), "OMP_NUM_THREADS": "1"}})
    yield
    ray.shutdown()


def test_ray_dataset_equals_in_process(local_ray, local_dataset, tiny_config, tmp_path):
    import torchgait

    markers = []
    report = build_dataset(tiny_config, tmp_path / "ray", backend="ray",
                           on_batch=markers.append)
    assert report.n_solved == 3
    assert sorted(m["shard"] for m in markers) == [0, 1]  # batches of 2 and 1, as in-process
    assert {m["torchgait_path"] for m in markers} == {torchgait.__file__}  # this checkout's code
    local_out, _ = local_dataset
    with open_dataset(local_out) as a, open_dataset(tmp_path / "ray") as b:
        assert a.names == b.names == TINY_NAMES
        assert a.column("status").tolist() == b.column("status").tolist()
        np.testing.assert_array_equal(a.column("shard"), b.column("shard"))
        for col in ("cost", "stride_length_m", "peak_knee_flexion_r_deg", "total_time_s"):
            np.testing.assert_allclose(b.column(col), a.column(col), rtol=0, atol=1e-9)
        for n in TINY_NAMES:
            va, vb = a.variant(n), b.variant(n)
            assert va.keys() == vb.keys()
            for k in va.keys():
                xa, xb = va[k], vb[k]
                if xa.dtype.kind == "f":
                    assert xa.shape == xb.shape, (n, k)
                    np.testing.assert_allclose(xb, xa, rtol=0, atol=1e-9, err_msg=f"{n} {k}")
                else:
                    np.testing.assert_array_equal(xb, xa, err_msg=f"{n} {k}")
        assert "ray" in b.attrs["versions_json"]
