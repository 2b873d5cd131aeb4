"""Fixtures shared by the top-level tests."""

import importlib.util
import os
from pathlib import Path

import pytest

from torchgait import cache

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="session")
def load_script():
    """load_script(name) -> the module scripts/<name>.py, imported from its file."""
    def load(name: str):
        spec = importlib.util.spec_from_file_location(name, ROOT / "scripts" / f"{name}.py")
        mod = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(mod)
        return mod
    return load


@pytest.fixture(scope="session", autouse=True)
def private_cache_dir(tmp_path_factory):
    """The tests' on-disk cache (torchgait/cache.py) is a directory of their own, not the
    user's (set in the environment, so that spawned workers use it too)."""
    old = os.environ.get(cache.ENV)
    path = tmp_path_factory.mktemp("torchgait-cache")
    os.environ[cache.ENV] = str(path)
    yield path
    if old is None:
        os.environ.pop(cache.ENV, None)
    else:
        os.environ[cache.ENV] = old
