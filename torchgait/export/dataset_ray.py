"""The Ray backend of `torchgait dataset`: one Ray task per batch, each writes its own shard.

Needs the `ray` extra (`pip install -e ".[ray]"`). The cluster: `dataset.ray_address` of
the config, else the RAY_ADDRESS environment variable, else a local Ray started here with
`dataset.ray_num_cpus` CPUs (None = the machine's cores). A Ray already initialised in
this process (`ray.init(...)` by the caller) is used as it is.

Every task writes DIR/shards/shard-NNNNN.{h5,json} itself, so DIR must be on a filesystem
that the driver and every worker node see at the same path (NFS, a cluster filesystem);
the driver only merges. The workers must import the same torchgait (installed on every
node, or the repository on the shared filesystem); a local Ray gets this process's
torchgait through PYTHONPATH. Each task takes one CPU and runs torch on one thread, so a
node runs as many batches at once as it has CPUs.
"""

from __future__ import annotations

import os
from pathlib import Path

from .dataset import DatasetError, solve_shard


def _task(shard: int, variants: list, shard_dir: str) -> dict:
    import torch

    from ..malloc import tune_malloc

    torch.set_num_threads(1)
    tune_malloc()
    return solve_shard(shard, variants, shard_dir, workers=1)   # one CPU per task


def _ray():
    try:
        import ray
    except ImportError:
        raise DatasetError("backend 'ray' needs Ray: pip install 'torchgait[ray]' "
                           "(or use --backend local)") from None
    return ray


def run_ray(batches, shard_dir: Path, *, on_done, cfg, progress=None, **_) -> None:
    """Solve `batches` [(shard id, variants)] as Ray tasks; on_done(marker) as each ends."""
    ray = _ray()
    started = False
    if not ray.is_initialized():
        address = cfg.dataset.ray_address or os.environ.get("RAY_ADDRESS")
        if address:
            ray.init(address=address, log_to_driver=False)
        else:
            import torchgait

            root = str(Path(torchgait.__file__).resolve().parents[1])
            path = os.pathsep.join(p for p in (root, os.environ.get("PYTHONPATH")) if p)
            ray.init(num_cpus=cfg.dataset.ray_num_cpus or os.cpu_count(),
                     include_dashboard=False, log_to_driver=False,
                     runtime_env={"env_vars": {"PYTHONPATH": path}})
        started = True
    try:
        remote = ray.remote(num_cpus=1, max_retries=0)(_task)
        pending = {remote.remote(shard, batch, str(shard_dir)): shard for shard, batch in batches}
        while pending:
            done, _ = ray.wait(list(pending), num_returns=1)
            for ref in done:
                pending.pop(ref)
                on_done(ray.get(ref))
    finally:
        if started:
            ray.shutdown()
