"""The on-disk cache (torchgait/cache.py) and the LM solver's stored sparsity patterns."""

import importlib

import pytest
import torch

from torchgait import cache
from torchgait.gait.guess import initial_guess
from torchgait.model import load_skeleton
from torchgait.solve.gauss_newton import _LSQ
from torchgait.solve.penalty import SolverSettings

from .test_solver import small_problem

gn = importlib.import_module("torchgait.solve.gauss_newton")


@pytest.fixture(scope="module")
def skel():
    return load_skeleton()


@pytest.fixture
def cache_in(tmp_path, monkeypatch):
    monkeypatch.setenv(cache.ENV, str(tmp_path))
    return tmp_path


def test_entries_round_trip_and_are_keyed(cache_in):
    value = dict(shape=[3, 2], nonzero=torch.tensor([[0, 1], [2, 0]], dtype=torch.int32))
    path = cache.save("thing", ("a", 1), value)
    assert path is not None and path.is_file() and path.parent.parent == cache_in
    got = cache.load("thing", ("a", 1))
    assert got["shape"] == [3, 2] and torch.equal(got["nonzero"], value["nonzero"])
    assert cache.load("thing", ("a", 2)) is None            # another key
    assert cache.load("other", ("a", 1)) is None            # another kind
    assert not list(cache_in.rglob(".tmp-*"))               # nothing half-written left


def test_an_unreadable_entry_is_absent_not_an_error(cache_in):
    path = cache.save("thing", "k", [1, 2])
    path.write_bytes(b"not a torch file")
    assert cache.load("thing", "k") is None
    # an entry stored under another key that hashed to the same file
    torch.save({"key": repr("other"), "value": 5}, path)
    assert cache.load("thing", "k") is None


@pytest.mark.parametrize("value", ["", "off", "None", " OFF "])
def test_the_cache_can_be_turned_off(monkeypatch, tmp_path, value):
    monkeypatch.setenv(cache.ENV, value)
    assert cache.cache_dir() is None
    assert cache.save("thing", "k", 1) is None and cache.load("thing", "k") is None


def test_the_default_directory_is_the_users_cache(monkeypatch, tmp_path):
    monkeypatch.delenv(cache.ENV, raising=False)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    assert cache.cache_dir() == tmp_path / "torchgait"
    monkeypatch.delenv("XDG_CACHE_HOME")
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    assert cache.cache_dir() == tmp_path / "home" / ".cache" / "torchgait"


def test_a_directory_that_cannot_be_written_only_skips_the_cache(monkeypatch, tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("a file where the cache's directory would be")
    monkeypatch.setenv(cache.ENV, str(blocker / "sub"))
    assert cache.save("thing", "k", 1) is None
    assert cache.load("thing", "k") is None


def test_the_fingerprint_follows_the_source(monkeypatch):
    first = cache.source_fingerprint()
    assert len(first) == 64 and first == cache.source_fingerprint()
    monkeypatch.setattr(cache, "_FINGERPRINT", None)
    monkeypatch.setattr(torch, "__version__", torch.__version__ + "+other")
    assert cache.source_fingerprint() != first


def _pattern_once(P, x):
    """A fresh process's first pattern of P's structure (the in-memory caches cleared)."""
    gn._PATTERNS.clear()
    gn._COLORINGS.clear()
    lsq = _LSQ(P, SolverSettings())
    _, r, _ = lsq.merit.violation_at(x, torch.ones(x.shape[0], dtype=torch.bool))
    return lsq._pattern(P, x, torch.zeros_like(r), torch.full((x.shape[0],), 10.0,
                                                              dtype=x.dtype))


def test_a_stored_pattern_is_loaded_checked_and_found_again_when_wrong(skel, cache_in,
                                                                      monkeypatch):
    P = small_problem(skel, slopes=(0.05,))
    x = initial_guess(P)
    found = []
    real = gn.significant_pattern
    monkeypatch.setattr(gn, "significant_pattern",
                        lambda *a, **k: found.append(1) or real(*a, **k))
    try:
        first = _pattern_once(P, x)
        assert len(found) == 1
        files = list((cache_in / "lm_pattern").glob("*.pt"))
        assert len(files) == 1

        # the next process loads it (no dense Jacobians) and gets the same pattern
        again = _pattern_once(P, x)
        assert len(found) == 1 and torch.equal(again, first)

        # a stored pattern that lacks an entry fails the check: found again, stored again
        stored = torch.load(files[0], weights_only=True)
        nz = stored["value"]["nonzero"]
        stored["value"]["nonzero"] = nz[torch.arange(len(nz)) != len(nz) // 2]
        torch.save(stored, files[0])
        fixed = _pattern_once(P, x)
        assert len(found) == 2 and torch.equal(fixed, first)
        assert len(torch.load(files[0], weights_only=True)["value"]["nonzero"]) == len(nz)

        # a stored pattern of the wrong shape, or an unreadable file: found again
        files[0].write_bytes(b"garbage")
        assert torch.equal(_pattern_once(P, x), first) and len(found) == 3

        # with the store off nothing is read or written
        monkeypatch.setattr(gn, "STORE_PATTERNS", False)
        files[0].unlink()
        assert torch.equal(_pattern_once(P, x), first) and len(found) == 4
        assert not list((cache_in / "lm_pattern").glob("*.pt"))
    finally:
        gn._PATTERNS.clear()
        gn._COLORINGS.clear()


def test_a_stored_colouring_is_used_only_where_it_is_valid(cache_in, monkeypatch):
    """The colourings are stored too: a valid one is loaded as it is, one that gives two
    columns sharing a row one colour (or of the wrong length) is found again."""
    g = torch.Generator().manual_seed(0)
    pat = torch.rand(50, 12, generator=g) < 0.2
    found = []
    real = gn.greedy_coloring
    monkeypatch.setattr(gn, "greedy_coloring", lambda p: found.append(1) or real(p))
    first = gn._coloring("k", pat)
    assert torch.equal(first, real(pat)) and found == [1]
    assert torch.equal(gn._coloring("k", pat), first) and found == [1]
    other = torch.arange(12) % 3                # a valid colouring other than the greedy one
    pat2 = torch.zeros(12, 12, dtype=torch.bool)
    pat2[torch.arange(12), torch.arange(12)] = True
    cache.save("lm_coloring", "d", other)
    assert torch.equal(gn._coloring("d", pat2), other) and found == [1]
    for bad in (torch.zeros(12, dtype=torch.long), torch.arange(5), torch.arange(12.0)):
        cache.save("lm_coloring", "k", bad)
        assert torch.equal(gn._coloring("k", pat), first)
    assert len(found) == 4


def test_the_structure_key_follows_the_models_topology(skel):
    """The pattern's key (in memory and on disk) changes with the model's topology or its
    joint axes, not with the body's size."""
    import dataclasses

    from torchgait.model.anthropometry import Anthropometry, scale_skeleton

    key = gn._structure_key(small_problem(skel))
    scaled = scale_skeleton(skel, [Anthropometry(stature=1.55)])
    assert gn._structure_key(small_problem(scaled)) == key
    moved = dataclasses.replace(skel, point_frame=skel.point_frame.roll(1))
    assert gn._structure_key(small_problem(moved)) != key
    turned = dataclasses.replace(skel, dof_axis=skel.dof_axis.roll(1, dims=1))
    assert gn._structure_key(small_problem(turned)) != key
