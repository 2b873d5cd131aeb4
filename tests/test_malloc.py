"""torchgait.malloc: glibc's thresholds set once, or left alone where asked or impossible."""

import platform
import sys

import pytest

from torchgait import malloc


@pytest.fixture
def recorder(monkeypatch):
    """A stand-in for glibc's mallopt that records its calls and returns `answer`."""
    calls = []

    class Rec:
        answer = 1

        def __call__(self, param, value):
            calls.append((param, value))
            return self.answer

    rec = Rec()
    monkeypatch.setattr(malloc, "_libc", lambda: rec)
    monkeypatch.delenv(malloc.ENV, raising=False)
    malloc.tune_malloc.cache_clear()
    yield rec, calls
    malloc.tune_malloc.cache_clear()


def test_tune_malloc_sets_both_thresholds_once(recorder):
    rec, calls = recorder
    assert malloc.tune_malloc() is True
    assert malloc.tune_malloc() is True                 # once per process
    assert calls == [(malloc.M_MMAP_THRESHOLD, 32 * 2 ** 20),
                     (malloc.M_TRIM_THRESHOLD, 512 * 2 ** 20)]


@pytest.mark.parametrize("value", ["off", "OFF", "0", " no "])
def test_tune_malloc_leaves_the_allocator_alone_when_told(recorder, monkeypatch, value):
    rec, calls = recorder
    monkeypatch.setenv(malloc.ENV, value)
    assert malloc.tune_malloc() is False
    assert calls == []


def test_tune_malloc_reports_a_refused_value(recorder):
    rec, calls = recorder
    rec.answer = 0                                      # mallopt's "not set"
    assert malloc.tune_malloc() is False


def test_tune_malloc_finds_glibc_here_or_does_nothing(monkeypatch):
    monkeypatch.delenv(malloc.ENV, raising=False)
    malloc.tune_malloc.cache_clear()
    try:
        glibc = sys.platform.startswith("linux") and platform.libc_ver()[0] == "glibc"
        assert (malloc._libc() is not None) == glibc
        assert malloc.tune_malloc() is glibc
    finally:
        malloc.tune_malloc.cache_clear()
