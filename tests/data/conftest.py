"""Shared pieces of the dataset tests: a tiny sweep (seconds to solve) and its dataset."""

from pathlib import Path

import pytest
import torch

ROOT = Path(__file__).resolve().parents[2]

# 3 variants of a one-step walk with very small solver budgets: the statuses are what
# such budgets give (max_iter), which is all these tests need
TINY = (
    "name: tiny\n"
    "plan: {n_steps: 1, start_toe: [-0.5, 0.0, 0.0], end_toe: [-0.5, 0.0, 0.0]}\n"
    "discretization: {segments_per_stage: 2, samples_per_segment: 1}\n"
    "solver: {max_evals: 4, max_inner: 2, max_iter: 3, kinematic_phase: false}\n"
    "run: {batch_size: BATCH}\n"
    "sweep: {slope: [0.0, 0.05, 0.1], stature: [1.7]}\n"
)
TINY_NAMES = ["tiny__slope0_stature1.7", "tiny__slope0.05_stature1.7", "tiny__slope0.1_stature1.7"]


def write_tiny(path: Path, batch_size: int = 2, extra: str = "") -> Path:
    path.write_text(TINY.replace("BATCH", str(batch_size)) + extra)
    return path


@pytest.fixture(scope="session")
def tiny_config(tmp_path_factory):
    from torchgait.config import load_config

    return load_config(write_tiny(tmp_path_factory.mktemp("cfg") / "tiny.yaml"))


@pytest.fixture(scope="session")
def local_dataset(tiny_config, tmp_path_factory):
    """The tiny sweep as a dataset, in-process backend, torch on one thread (as Ray tasks)."""
    from torchgait.export.dataset import build_dataset

    out = tmp_path_factory.mktemp("local") / "ds"
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        report = build_dataset(tiny_config, out, backend="local")
    finally:
        torch.set_num_threads(threads)
    return out, report
