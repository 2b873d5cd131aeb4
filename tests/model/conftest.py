"""Shared fixtures for the torchgait.model tests."""

import copy
import functools

import pytest
import torch
import yaml

from torchgait.model.skeleton import default_model_path, load_skeleton


@functools.lru_cache(maxsize=1)
def _kim_raw() -> dict:
    with open(default_model_path()) as f:
        return yaml.safe_load(f)


@pytest.fixture
def kim_dict() -> dict:
    """A fresh, mutable copy of the parsed configs/models/kim2008.yaml."""
    return copy.deepcopy(_kim_raw())


@pytest.fixture(scope="session")
def skel():
    """The paper's model as a B=1 float64 Skeleton."""
    return load_skeleton(dtype=torch.float64)
