"""Column colouring of a sparse Jacobian pattern, for column-compressed forward-mode AD.

Columns of one colour have disjoint row supports, so one forward-mode tangent (the sum of
their unit vectors) yields all their Jacobian columns at once (Curtis, Powell and Reid,
"On the estimation of sparse Jacobian matrices", IMA J. Appl. Math. 13, 1974). Both the
batched Levenberg-Marquardt solver and the NLP peers use it.
"""

from __future__ import annotations

import warnings

import numpy as np
import torch


def greedy_coloring(pattern: torch.Tensor) -> torch.Tensor:
    """(M, n) bool structural pattern -> (n,) long colour per column, on pattern's device.

    Greedy in column order: column c takes the smallest colour that no earlier column
    sharing a row with it has. Found on the column-intersection graph (one sparse product
    P^T P), so it takes milliseconds for the ~6500 x 1300 gait pattern.
    """
    if pattern.dim() != 2:
        raise ValueError(f"pattern has shape {tuple(pattern.shape)}, expected (M, n)")
    P = pattern.detach().to("cpu", torch.bool)
    M, n = P.shape
    # the column-intersection graph from one sparse product P^T P (its nonzeros sorted
    # row-major: the neighbours of each column in one contiguous run)
    S = P.to(torch.float32).to_sparse()
    with warnings.catch_warnings():
        # sparse.mm goes through CSR internally, which announces itself as beta
        warnings.filterwarnings("ignore", message="Sparse CSR tensor support is in beta")
        G = torch.sparse.mm(S.t(), S).coalesce().indices().numpy()
    starts = np.searchsorted(G[0], np.arange(n + 1))
    color = np.full(n, -1, dtype=np.int64)
    for c in range(n):
        nb = G[1, starts[c]:starts[c + 1]]               # columns sharing a row with c
        if nb.size:
            used = color[nb]
            used = used[used >= 0]
            mark = np.zeros(used.size + 1, dtype=bool)
            mark[used[used <= used.size]] = True
            color[c] = int(np.argmin(mark))               # the first colour not taken
        else:
            color[c] = 0
    return torch.from_numpy(color).to(pattern.device)


__all__ = ["greedy_coloring"]
