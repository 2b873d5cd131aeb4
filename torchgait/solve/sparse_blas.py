"""The LM's normal matrices J^T W J by the sparse BLAS of torch's own CPU library.

`torch.sparse.mm` of two sparse COO matrices (torch 2.13, CPU) converts both to CSR, forms
the sparse product and then the caller makes it dense: on the level walk's Jacobian (6544
rows, 1282 columns, 110k entries) 27 ms a call on one thread, 13 % of an LM iteration.
MKL's `mkl_sparse_d_spmmd` (the product of two CSR matrices into a dense array) forms the
same matrix from the same entries in 10 ms, and to the same bits on the solver's Jacobians
(a test checks it, and the B = 64 sweep's 3547 iterations came out the same). torch links
MKL statically and exports its sparse routines; they are reached here through ctypes, as
`envelope.torch_cpu_routines` reaches its BLAS and LAPACK, by their 32-bit-index names
(`*_i4`: the CSR arrays are int32 whatever interface the library was built with). Where
they are missing (another BLAS, CUDA, float32) or do not give the product of a test
matrix to rounding, `normal_matrix` returns None and the caller forms the product with
torch, as before.
"""

from __future__ import annotations

import ctypes
import functools

import torch

from .envelope import torch_cpu_routines

# mkl_spblas.h's enums
_INDEX_BASE_ZERO = 0
_OPERATION_TRANSPOSE = 11
_LAYOUT_ROW_MAJOR = 101


@functools.cache
def _routines():
    """(create_csr, spmmd, destroy) from torch's CPU library, or None where they are not
    exported or do not give the product of a test matrix to rounding (1e-14)."""
    fs = torch_cpu_routines("mkl_sparse_d_create_csr_i4", "mkl_sparse_d_spmmd_i4",
                            "mkl_sparse_destroy_i4")
    if fs is None:
        return None
    for f in fs:
        f.restype = ctypes.c_int          # sparse_status_t (0: success)
    g = torch.Generator().manual_seed(0)
    J = torch.randn(9, 5, dtype=torch.float64, generator=g)
    J[torch.rand(9, 5, generator=g) < 0.5] = 0.0
    J[3] = 0.0                            # an empty row
    w = torch.tensor([1.0, 0.0, -1.0, 1.0, 2.0, 1.0, 0.0, 1.0, 1.0], dtype=torch.float64)
    S = (J * (w != 0)[:, None]).to_sparse_coo().coalesce()
    got = _product(fs, S.indices(), S.values(), w, J.shape)
    want = (J * w[:, None]).T @ J
    if got is None or not torch.allclose(got, want, rtol=1e-14, atol=1e-14):
        return None
    return fs


def _product(fs, idx: torch.Tensor, vals: torch.Tensor, w: torch.Tensor, shape
             ) -> torch.Tensor | None:
    """sum_m w_m J_m^T J_m, dense (n, n), of J (M, n) given by its entries idx (2, nnz) long
    (row-major, as a coalesced COO tensor holds them) and vals (nnz,) float64 in the rows to
    be summed, and the rows' weights w (M,); None on an MKL error."""
    create, spmmd, destroy = fs
    M, n = (int(s) for s in shape)
    if vals.numel() == 0:                 # MKL refuses a matrix without entries
        return torch.zeros(n, n, dtype=torch.float64)
    v = vals.contiguous()
    vw = (v * w[idx[0]]).contiguous()
    crow = torch.zeros(M + 1, dtype=torch.int32)
    crow[1:] = torch.bincount(idx[0], minlength=M).cumsum(0)
    col = idx[1].to(torch.int32).contiguous()
    C = torch.empty(n, n, dtype=torch.float64)
    handles = []
    try:
        for values in (vw, v):
            h = ctypes.c_void_p()
            st = create(ctypes.byref(h), _INDEX_BASE_ZERO, ctypes.c_int(M), ctypes.c_int(n),
                        ctypes.c_void_p(crow.data_ptr()), ctypes.c_void_p(crow[1:].data_ptr()),
                        ctypes.c_void_p(col.data_ptr()), ctypes.c_void_p(values.data_ptr()))
            if st != 0:
                return None
            handles.append(h)
        st = spmmd(_OPERATION_TRANSPOSE, handles[0], handles[1], _LAYOUT_ROW_MAJOR,
                   ctypes.c_void_p(C.data_ptr()), ctypes.c_int(n))
    finally:
        for h in handles:
            destroy(h)
    return C if st == 0 else None


def normal_matrix(idx: torch.Tensor, vals: torch.Tensor, w: torch.Tensor, shape
                  ) -> torch.Tensor | None:
    """sum_m w_m J_m^T J_m (n, n) dense, of a sparse J (M, n) = shape given by its entries in
    the rows m with w_m != 0: idx (2, nnz) long, row-major (a coalesced COO tensor's
    order), vals (nnz,), with the rows' weights w (M,); by MKL's sparse product on the CPU
    in float64, or None where that is not at hand (the caller then forms it with
    torch.sparse.mm)."""
    if vals.device.type != "cpu" or vals.dtype != torch.float64 \
            or w.dtype != torch.float64 or max(int(shape[0]), vals.numel()) >= 2 ** 31:
        return None
    fs = _routines()
    if fs is None:
        return None
    return _product(fs, idx, vals, w, shape)
