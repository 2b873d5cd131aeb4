"""glibc's allocator kept from handing the solver's large blocks back to the system.

The LM solver allocates and frees matrices of n x n float64 many times an iteration (the
normal matrix, its Cholesky factor's copy, the sparse product's dense result: 13 MB each
on the paper's walk, n = 1282). Under glibc's defaults such a block is often returned to the
system when it is freed (unmapped, or trimmed from the top of the heap) and faulted in
again, page by page, at the next allocation. `tune_malloc` asks glibc (mallopt) to serve
blocks up to 32 MiB from the heap (M_MMAP_THRESHOLD, its largest allowed value) and to
keep up to 512 MiB of freed memory at the heap's top (M_TRIM_THRESHOLD) for reuse. The
process holds on to freed memory longer; the peak was no higher at B = 64 (the benchmark's
resident-set growth, the workers' included: 774 against 796 to 808 MiB, with the two other
changes measured beside it). One chain of the B = 64 sweep (one process, one thread) took
0.91 of the time in three alternating pairs, and the whole sweep (two worker processes)
about 0.94, the same iterations to the bit (docs/benchmark_notes.md).

torchgait's own processes call it: the CLI, the worker processes of `api.solve_in_processes`,
the Ray tasks of a dataset and the scripts. A program that uses the API in its own process
may call it too. The environment variable TORCHGAIT_MALLOC=off leaves the allocator alone;
elsewhere than on Linux with glibc it does nothing.
"""

from __future__ import annotations

import ctypes
import functools
import os
import platform
import sys

ENV = "TORCHGAIT_MALLOC"
M_TRIM_THRESHOLD, M_MMAP_THRESHOLD = -1, -3        # glibc's malloc.h
MMAP_THRESHOLD = 32 * 2 ** 20
TRIM_THRESHOLD = 512 * 2 ** 20


def _libc():
    """glibc's mallopt as a ctypes function, or None where there is no glibc."""
    if not sys.platform.startswith("linux") or platform.libc_ver()[0] != "glibc":
        return None
    try:
        return ctypes.CDLL(None).mallopt
    except (OSError, AttributeError):
        return None


@functools.cache
def tune_malloc() -> bool:
    """Set glibc's mmap and trim thresholds for the solver (once per process); True where
    both were set, False where TORCHGAIT_MALLOC is "off" (or "0", "no"), where there is no
    glibc, or where glibc refused a value."""
    if os.environ.get(ENV, "").strip().lower() in ("off", "0", "no"):
        return False
    mallopt = _libc()
    if mallopt is None:
        return False
    return (mallopt(M_MMAP_THRESHOLD, MMAP_THRESHOLD) == 1
            and mallopt(M_TRIM_THRESHOLD, TRIM_THRESHOLD) == 1)
