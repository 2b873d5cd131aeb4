"""Column colouring of a sparse Jacobian pattern, for column-compressed forward-mode AD.

Columns of one colour have disjoint row supports, so one forward-mode tangent (the sum of
their unit vectors) yields all their Jacobian columns at once (Curtis, Powell and Reid,
"On the estimation of sparse Jacobian matrices", IMA J. Appl. Math. 13, 1974). Both the
batched Levenberg-Marquardt solver and the NLP peers use it.
"""

from __future__ import annotations

import numpy as np
import torch


def greedy_coloring(pattern: torch.Tensor) -> torch.Tensor:
    """(M, n) bool structural pattern -> (n,) long colour per column, on pattern's device.

    Greedy in column order: column c takes the smallest colour that no earlier column
    sharing a row with it has. Found on the column-intersection graph, one row lookup per
    column, so it takes milliseconds for the ~6500 x 1300 gait pattern.
    """
    if pattern.dim() != 2:
        raise ValueError(f"pattern has shape {tuple(pattern.shape)}, expected (M, n)")
    P = pattern.detach().to("cpu", torch.bool).numpy()
    M, n = P.shape
    rows_of = [np.flatnonzero(P[:, c]) for c in range(n)]
    color = np.full(n, -1, dtype=np.int64)
    for c in range(n):
        rows = rows_of[c]
        if rows.size:
            nb = np.flatnonzero(P[rows].any(0))          # columns sharing a row with c
            used = color[nb]
            used = used[used >= 0]
            mark = np.zeros(used.size + 1, dtype=bool)
            mark[used[used <= used.size]] = True
            color[c] = int(np.argmin(mark))               # the first colour not taken
        else:
            color[c] = 0
    return torch.from_numpy(color).to(pattern.device)


__all__ = ["greedy_coloring"]
