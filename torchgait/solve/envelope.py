"""The LM's normal matrices factorised within their envelope, in a bandwidth-reducing order.

J^T J of the gait problem (n = 1282 variables on the paper's walk) is 15 % nonzero: a
control point meets only the samples of its own spline segments, and the rows that reach
across a whole stage (the stage durations, the contact drift of a stance) are a few. In the
variables' own order (joint by joint, then time) its nonzeros are spread over the whole
matrix, and a factor in that order fills in completely; in the reverse Cuthill-McKee order
of its graph (`rcm_order`) every row's nonzeros lie within a short distance to the left of
the diagonal (its envelope), and the Cholesky factor fills in only within that envelope.
Factorised by blocks of BLOCK rows, each block row needs one triangular solve against the
part of the factor its envelope reaches, one product and one small dense factorisation
(`envelope_cholesky`): on the level walk's matrices about a sixth of the dense
factorisation's flops at BLOCK = 32, a fifth at 64 (47.8 and 64.0 million multiply-adds
against 351).

The blocks go through torch's own CPU library's BLAS and LAPACK (dtrsm, dgemm, dpotrf,
through ctypes, as `gauss_newton.damped_cholesky`), in place on one copy of the matrix: no
copies of the sub-blocks. Where those are not at hand (CUDA, float32, a library that does
not export them or does not give the factor of a test matrix) it is the dense factorisation
of the same matrix, which is right in any order.
"""

from __future__ import annotations

import ctypes
import functools
import sys
from pathlib import Path

import torch

# rows per block of the blocked factorisation. On the level walk's matrices (n = 1282,
# 30 of them, the 2-core benchmark machine), ms per factorisation, the copy of the matrix
# included (5.7 ms with 2 threads, 9.5 with 1), against the dense factorisation's:
#   block           16     32     64    128    dense
#   1 thread      17.4   16.5   16.0   18.6    35.6
#   2 threads     32.2   22.1   16.8   15.0    20.8
# small blocks follow the envelope more closely, large ones run the BLAS (and its threads)
# better
BLOCK = 64

# the LM's triangular solves with an envelope factor within its block rows (`envelope_solve`);
# False: the dense solves of the whole triangle (`gauss_newton._cho_solve`)
ENVELOPE_SOLVES = True


def _neighbours(adjacency: torch.Tensor) -> list[list[int]]:
    A = adjacency.detach().to("cpu", torch.bool).clone()
    A.fill_diagonal_(False)
    return [row.nonzero().flatten().tolist() for row in A]


def rcm_order(adjacency: torch.Tensor, root: int | None = None, nbrs=None) -> torch.Tensor:
    """The reverse Cuthill-McKee order of a symmetric graph: adjacency (n, n) bool (the
    diagonal is ignored) -> (n,) long, the permutation p with new index k = old index p[k].

    Breadth-first numbering, a node's unnumbered neighbours in order of increasing degree
    (ties by index: deterministic), from root (None: a pseudo-peripheral node of the
    largest component by George and Liu's search, from its node of least degree to the
    farthest node of least degree while the distance grows), then every other component
    from its node of least degree; the whole order reversed. nbrs: the adjacency lists, when
    the caller has them."""
    nbrs = _neighbours(adjacency) if nbrs is None else nbrs
    n = len(nbrs)
    deg = [len(v) for v in nbrs]

    def levels(r: int) -> list[list[int]]:
        lev, mark, front = [[r]], {r}, [r]
        while True:
            nxt = sorted({w for v in front for w in nbrs[v] if w not in mark})
            if not nxt:
                return lev
            mark.update(nxt)
            lev.append(nxt)
            front = nxt

    if root is None:
        big = max(range(n), key=lambda v: (deg[v], -v)) if n else 0
        lev = levels(big)
        root = min((v for lv in lev for v in lv), key=lambda v: (deg[v], v))
        lev = levels(root)
        while True:
            cand = min(lev[-1], key=lambda v: (deg[v], v))
            lev2 = levels(cand)
            if len(lev2) <= len(lev):
                break
            root, lev = cand, lev2
    seen = [False] * n
    order: list[int] = []
    for start in [root] + sorted(range(n), key=lambda v: (deg[v], v)):
        if seen[start]:
            continue
        seen[start] = True
        queue, head = [start], 0
        while head < len(queue):
            v = queue[head]
            head += 1
            new = sorted((w for w in nbrs[v] if not seen[w]), key=lambda w: (deg[w], w))
            for w in new:
                seen[w] = True
            queue += new
        order += queue
    return torch.tensor(order[::-1], dtype=torch.long)


def envelope_order(adjacency: torch.Tensor, tries: int = 16, block: int = BLOCK
                   ) -> torch.Tensor:
    """The reverse Cuthill-McKee order (`rcm_order`) whose blocked envelope factorisation
    takes the fewest flops (`EnvelopePlan.flops`), of George and Liu's root and `tries`
    roots spread evenly over the nodes with neighbours: adjacency (n, n) bool -> (n,) long.

    The gait problem's graph has a diameter of 5 (the stage durations and the contact
    drift rows reach across whole stages), where a pseudo-peripheral root is a weak guide:
    on the level walk's J^T J, in blocks of 32, the roots' factorisations span 50 to 167 million
    multiply-adds (the dense one: 351), George and Liu's 82."""
    nbrs = _neighbours(adjacency)
    A = adjacency.to("cpu", torch.bool)
    linked = [v for v in range(len(nbrs)) if nbrs[v]]
    roots = [None] + [linked[i * len(linked) // tries] for i in range(tries)] if linked else [None]
    best, best_f = None, float("inf")
    for r in roots:
        p = rcm_order(A, r, nbrs)
        f = EnvelopePlan(A[p[:, None], p], block).flops()
        if f < best_f:
            best, best_f = p, f
    return best


class EnvelopePlan:
    """The blocks of the factorisation of a symmetric matrix with a given nonzero pattern,
    in the order of that pattern's rows (the caller permutes the matrix first).

    pattern: (n, n) bool, symmetric, the possible nonzeros of every matrix to be factorised
    (a superset is right, only slower). first[i]: the column of row i's first possible
    nonzero (i where there is none left of the diagonal); blocks: (i0, i1, lo) per block row
    i0:i1, lo = the least first[] of its rows. A Cholesky factor's nonzeros lie within the
    envelope {(i, j): first[i] <= j <= i} of its matrix, so block row i0:i1 of L has
    nonzeros in columns lo:i1 only."""

    def __init__(self, pattern: torch.Tensor, block: int = BLOCK):
        P = pattern.to("cpu", torch.bool)
        n = P.shape[0]
        idx = torch.arange(n)
        low = torch.tril(P, -1)
        has = low.any(1)
        # argmax has no empty reduction: a 0 x 0 pattern (no variables) has no rows
        self.first = torch.where(has, low.to(torch.uint8).argmax(1), idx) if n else idx
        self.n, self.block = n, block
        self.blocks = [(i0, min(n, i0 + block), int(self.first[i0:i0 + block].min()))
                       for i0 in range(0, n, block)]

    def flops(self) -> float:
        """The blocked factorisation's multiply-adds (the dense one's: n^3 / 6)."""
        f = 0.0
        for i0, i1, lo in self.blocks:
            b, w = i1 - i0, i0 - lo
            f += b * w * w / 2 + b * b * w + b ** 3 / 6
        return f


def envelope_cholesky(A: torch.Tensor, damp: torch.Tensor, plan: EnvelopePlan
                      ) -> tuple[torch.Tensor, int]:
    """The lower Cholesky factor L of A + diag(damp) and LAPACK's info (0: positive
    definite), as `gauss_newton.damped_cholesky` gives it (for `_cho_solve`; the triangle
    above L's diagonal is not zeroed), factorised block row by block row within the
    envelope of plan: A (n, n) symmetric to the bit with its nonzeros within plan's
    pattern, damp (n,) -> L (n, n), int.

    L's lower triangle outside the envelope is A's there, zero. In torch's row-major array
    the factor is the column-major lower factor of the same symmetric matrix (as
    damped_cholesky's); for each block row i0:i1 (column-major rows) with envelope from
    column lo:
        L[i0:i1, lo:i0] = A[i0:i1, lo:i0] L[lo:i0, lo:i0]^-T         (dtrsm)
        A[i0:i1, i0:i1] -= L[i0:i1, lo:i0] L[i0:i1, lo:i0]^T          (dgemm)
        L[i0:i1, i0:i1] = chol(A[i0:i1, i0:i1])                       (dpotrf)
    the left-looking block Cholesky, exact within the envelope since L[i, j] = 0 for j <
    first[i]."""
    from .gauss_newton import damped_cholesky

    blas = _torch_blas() if A.device.type == "cpu" and A.dtype == torch.float64 else None
    if blas is None or A.shape[0] != plan.n:
        return damped_cholesky(A, damp)
    M = A.clone(memory_format=torch.contiguous_format)
    M.diagonal().add_(damp)
    return M.mT, blas(M, plan.blocks)


def envelope_solve(b: torch.Tensor, L: torch.Tensor, plan: EnvelopePlan) -> torch.Tensor:
    """(L L^T)^-1 b for a factor L that `envelope_cholesky` (or `damped_cholesky`) gave of
    a matrix within plan's pattern: b (n, k), L (n, n) -> (n, k), by two blocked triangular
    solves that read L's block rows within their envelope only (`_torch_solve`).

    `_cho_solve`'s two dense triangular solves read the whole triangle (6.6 MB at the level
    walk's n = 1282) for every right-hand side set; within the envelope, in the plan's
    blocks of 64 rows, they read about 0.40 of it. On factors of a chain of the B = 64 sweep, one
    thread, medians of 60 alternating: 0.80 of the dense solves' time for one right-hand
    side, 0.56 to 0.73 for 2 to 4, 0.51 for 10; equal to them to rounding (a relative
    difference of about 1e-16), not to the bit, so the solver's paths move. On four 4 x 4
    grids of slopes x statures that no setting was chosen on (chains along the slope, two
    workers): 0.82 of the dense solves' time and 0.91 of their variant-iterations, at costs
    0.97 of theirs in geometric mean (docs/benchmark_notes.md). Where the routines are not
    at hand (CUDA, float32, a factor in another layout, a torch whose library does not
    export them), or with ENVELOPE_SOLVES False (the paths of the dense solves, as before
    this function), or where b or L requires grad (the blocked solves write in place, which
    autograd does not see), it is `_cho_solve`. The result is column-major, a view of a
    (k, n) array; the factor must be of a matrix within plan's pattern (a factor of one with
    entries outside it is not solved right, and nothing here checks it)."""
    from .gauss_newton import _cho_solve

    cpu64 = L.device.type == "cpu" and L.dtype == torch.float64
    solve = _torch_solve() if ENVELOPE_SOLVES and cpu64 else None
    n = L.shape[0]
    if (solve is None or b.dtype != L.dtype or b.device != L.device or n != plan.n
            or not L.mT.is_contiguous() or b.shape[0] != n
            or (torch.is_grad_enabled() and (b.requires_grad or L.requires_grad))):
        return _cho_solve(b, L)
    # the right-hand sides column-major (k rows of n in a row-major array), solved in place
    Y = torch.empty(b.shape[1], n, dtype=b.dtype, device=b.device).copy_(b.mT)
    if b.shape[1]:
        solve(L.mT, Y, plan)
    return Y.mT


def torch_cpu_routines(*names: str) -> tuple | None:
    """The Fortran BLAS / LAPACK routines `names` (e.g. "dpotrf_") from torch's own CPU
    library (the MKL it links statically), as ctypes functions returning nothing; None on a
    big-endian machine (the callers pass 64-bit integers whose low bytes an LP64 library
    reads) or where the library does not export them all."""
    if sys.byteorder != "little":
        return None
    lib_dir = Path(torch.__file__).parent / "lib"
    for name in ("libtorch_cpu.so", "libtorch_cpu.dylib"):
        try:
            lib = ctypes.CDLL(str(lib_dir / name))
            fs = tuple(getattr(lib, n) for n in names)
        except (OSError, AttributeError):
            continue
        for f in fs:
            f.restype = None
        return fs
    return None


def _test_matrix() -> tuple[torch.Tensor, EnvelopePlan]:
    """The routines' check: an (11, 11) symmetric positive definite float64 matrix with an
    envelope (a band of half width 3 plus a dense last row) and its plan in blocks of 4."""
    g = torch.Generator().manual_seed(0)
    n = 11
    i = torch.arange(n)
    pat = ((i[:, None] - i[None]).abs() <= 3) | (i[:, None] == n - 1) | (i[None] == n - 1)
    X = torch.randn(n, n, dtype=torch.float64, generator=g) * pat
    S = torch.triu(X, 1)
    S = S + S.T
    S = S + torch.diag(S.abs().sum(1) + 1.0)      # diagonally dominant: positive definite
    return S, EnvelopePlan(S != 0, block=4)


@functools.cache
def _torch_blas():
    """f(M, blocks) -> info: the blocked envelope factorisation in place on a contiguous
    float64 (n, n) tensor, by dtrsm, dgemm and dpotrf from torch's CPU library; None where
    they are not exported or do not give torch's factor of a test matrix to rounding."""
    routines = torch_cpu_routines("dtrsm_", "dgemm_", "dpotrf_")
    if routines is None:
        return None
    trsm, gemm, potrf = routines
    # the integers as 64-bit zeros with the value in their low bytes: right for the 32-bit
    # (LP64) and 64-bit (ILP64) interfaces alike on a little-endian machine
    ref = ctypes.byref
    R, L, T, N = (ctypes.c_char_p(c) for c in (b"R", b"L", b"T", b"N"))
    one, minus = ctypes.c_double(1.0), ctypes.c_double(-1.0)

    def factor(M: torch.Tensor, blocks) -> int:
        n = M.shape[0]
        base = M.data_ptr()
        ld, info = ctypes.c_int64(n), ctypes.c_int64(0)

        def at(i, j):                   # column-major element (i, j)
            return ctypes.c_void_p(base + 8 * (i + j * n))

        for i0, i1, lo in blocks:
            b = ctypes.c_int64(i1 - i0)
            if lo < i0:
                k = ctypes.c_int64(i0 - lo)
                trsm(R, L, T, N, ref(b), ref(k), ref(one), at(lo, lo), ref(ld), at(i0, lo),
                     ref(ld))
                gemm(N, T, ref(b), ref(b), ref(k), ref(minus), at(i0, lo), ref(ld),
                     at(i0, lo), ref(ld), ref(one), at(i0, i0), ref(ld))
            potrf(L, ref(b), at(i0, i0), ref(ld), ref(info))
            if info.value != 0:
                return int(info.value) + i0
        return 0

    S, plan = _test_matrix()
    M = S.clone()
    if factor(M, plan.blocks) != 0 or not torch.allclose(torch.tril(M.mT),
                                                         torch.linalg.cholesky(S),
                                                         rtol=1e-12, atol=1e-12):
        return None
    return factor


@functools.cache
def _torch_solve():
    """f(M, Y, plan): the forward and back substitutions with the column-major lower factor
    L held in the contiguous float64 (n, n) M (`envelope_cholesky`'s layout), in place on
    the k column-major right-hand sides Y (k, n), block row by block row of plan: dgemm and
    dtrsm from torch's CPU library. None where they are not exported or do not solve a test
    system to rounding.

        forward,  blocks in order:    y_i -= L[i0:i1, lo:i0] y[lo:i0];  y_i = L_ii^-1 y_i
        backward, blocks reversed:    y_i = L_ii^-T y_i;  y[lo:i0] -= L[i0:i1, lo:i0]^T y_i

    (y_i the rows i0:i1), exact within the envelope: L's block row i0:i1 is zero left of
    column lo."""
    routines = torch_cpu_routines("dtrsm_", "dgemm_")
    if routines is None:
        return None
    trsm, gemm = routines
    ref, V, I64 = ctypes.byref, ctypes.c_void_p, ctypes.c_int64
    LOW, N, T = (ctypes.c_char_p(c) for c in (b"L", b"N", b"T"))
    one, minus = ref(ctypes.c_double(1.0)), ref(ctypes.c_double(-1.0))

    def solve(M: torch.Tensor, Y: torch.Tensor, plan: EnvelopePlan) -> None:
        n, k = M.shape[0], Y.shape[0]
        base, y = M.data_ptr(), Y.data_ptr()
        ld, kk = ref(I64(n)), ref(I64(k))
        # per block: its rows, its envelope's width left of it (0: none), the byte offsets
        # of L[i0, i0] and L[i0, lo] (column-major) and of rows lo and i0 in a column
        blocks = [(ref(I64(i1 - i0)), i0 - lo, 8 * (i0 + i0 * n), 8 * (i0 + lo * n), 8 * lo,
                   8 * i0) for i0, i1, lo in plan.blocks]
        for b, w, diag, left, y_lo, y_i in blocks:
            if w:
                gemm(N, N, b, kk, ref(I64(w)), minus, V(base + left), ld, V(y + y_lo), ld,
                     one, V(y + y_i), ld)
            trsm(LOW, LOW, N, N, b, kk, one, V(base + diag), ld, V(y + y_i), ld)
        for b, w, diag, left, y_lo, y_i in reversed(blocks):
            trsm(LOW, LOW, T, N, b, kk, one, V(base + diag), ld, V(y + y_i), ld)
            if w:
                gemm(T, N, ref(I64(w)), kk, b, minus, V(base + left), ld, V(y + y_i), ld,
                     one, V(y + y_lo), ld)

    # the test matrix's dense factor, 3 blocks
    S, plan = _test_matrix()
    Lf = torch.linalg.cholesky(S)
    rhs = torch.randn(S.shape[0], 2, dtype=torch.float64,
                      generator=torch.Generator().manual_seed(1))
    Y = rhs.mT.contiguous()
    solve(Lf.mT.contiguous(), Y, plan)
    if not torch.allclose(Y.mT, torch.cholesky_solve(rhs, Lf), rtol=1e-12, atol=1e-12):
        return None
    return solve
