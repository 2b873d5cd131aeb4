"""Batched L-BFGS: every variant has its own curvature history, step and stop test.

Summing B objectives into `torch.optim.LBFGS` would couple the variants through
shared inner products and a shared step length. Here all inner products are
per row of the (B, n) iterate: nothing is ever reduced over the batch.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch


@dataclass
class History:
    """Per-variant L-BFGS memory, newest pair last.

    S, Y: (B, m, n) steps and gradient changes; rho: (B, m) 1 / (s.y); valid: (B, m) bool.
    """

    S: torch.Tensor
    Y: torch.Tensor
    rho: torch.Tensor
    valid: torch.Tensor

    @staticmethod
    def empty(B: int, n: int, m: int, dtype, device) -> History:
        z = torch.zeros(B, m, n, dtype=dtype, device=device)
        return History(z, z.clone(), torch.zeros(B, m, dtype=dtype, device=device),
                       torch.zeros(B, m, dtype=torch.bool, device=device))

    def reset(self, mask: torch.Tensor) -> None:
        """Forget the pairs of variants where mask (B,) is True."""
        self.valid &= ~mask[:, None]

    def push(self, s: torch.Tensor, y: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        """Append (s, y) (B, n) where mask (B,) and the curvature s.y is safely positive.

        Returns the (B,) mask of variants that stored the pair.
        """
        sy = (s * y).sum(-1)
        ok = mask & (sy > 1e-12 * (s * s).sum(-1).sqrt() * (y * y).sum(-1).sqrt()) & (sy > 0)
        sel = ok[:, None, None]
        self.S = torch.where(sel, torch.cat([self.S[:, 1:], s[:, None]], 1), self.S)
        self.Y = torch.where(sel, torch.cat([self.Y[:, 1:], y[:, None]], 1), self.Y)
        new_rho = torch.where(ok, 1.0 / torch.where(ok, sy, torch.ones_like(sy)), torch.zeros_like(sy))
        self.rho = torch.where(ok[:, None], torch.cat([self.rho[:, 1:], new_rho[:, None]], 1), self.rho)
        self.valid = torch.where(ok[:, None], torch.cat([self.valid[:, 1:], ok[:, None]], 1), self.valid)
        return ok

    def direction(self, g: torch.Tensor, gamma0: torch.Tensor,
                  dinv: torch.Tensor | None = None) -> torch.Tensor:
        """Two-loop recursion: -H g for each variant.

        g: (B, n); gamma0: (B,) scaling with no history; dinv: optional (B, n) diagonal
        preconditioner, the initial inverse Hessian H0 = gamma * diag(dinv).
        """
        q = g.clone()
        m = self.S.shape[1]
        vmask = self.valid.to(g.dtype)
        alpha = []
        for i in range(m - 1, -1, -1):
            a = self.rho[:, i] * (self.S[:, i] * q).sum(-1) * vmask[:, i]
            q = q - a[:, None] * self.Y[:, i]
            alpha.append(a)
        alpha = alpha[::-1]
        s_new, y_new = self.S[:, -1], self.Y[:, -1]
        dv = torch.ones_like(g) if dinv is None else dinv
        gamma = (s_new * y_new).sum(-1) / (y_new * y_new * dv).sum(-1).clamp(min=1e-300)
        gamma = torch.where(self.valid[:, -1], gamma, gamma0)
        r = gamma[:, None] * dv * q
        for i in range(m):
            b = self.rho[:, i] * (self.Y[:, i] * r).sum(-1) * vmask[:, i]
            r = r + self.S[:, i] * (alpha[i] - b)[:, None]
        return -r


def armijo_search(fun, x: torch.Tensor, f: torch.Tensor, g: torch.Tensor, d: torch.Tensor,
                  active: torch.Tensor, c1: float = 1e-4, max_trials: int = 12):
    """Per-variant backtracking line search along d (B, n) with the Armijo condition.

    fun(x_trial, mask) -> (f (B,), g (B, n)) evaluates the rows where mask is True (others
    may be anything finite). Each variant backtracks on its own: a quadratic fit of
    f(alpha), safeguarded to [0.1, 0.5] of the last step; a non-finite trial value counts
    as a failure and halves the step.

    Returns: x_new, f_new, g_new, alpha (B,), success (B,) bool, n_evals (B,) long.
    """
    B = x.shape[0]
    slope = (g * d).sum(-1)
    alpha = torch.ones(B, dtype=x.dtype, device=x.device)
    todo = active & (slope < 0)
    done = torch.zeros_like(active)
    x_new, f_new, g_new = x.clone(), f.clone(), g.clone()
    evals = torch.zeros(B, dtype=torch.long, device=x.device)
    for _ in range(max_trials):
        if not bool(todo.any()):
            break
        xt = torch.where(todo[:, None], x + alpha[:, None] * d, x)
        ft, gt = fun(xt, todo)
        evals += todo.long()
        finite = torch.isfinite(ft) & torch.isfinite(gt).all(-1)
        ok = todo & finite & (ft <= f + c1 * alpha * slope)
        x_new = torch.where(ok[:, None], xt, x_new)
        f_new = torch.where(ok, ft, f_new)
        g_new = torch.where(ok[:, None], gt, g_new)
        done |= ok
        todo &= ~ok
        # quadratic model f(a) = f + slope a + c a^2 through the failed trial
        denom = 2 * (torch.where(finite, ft, f) - f - slope * alpha)
        a_q = torch.where(finite & (denom > 0), -slope * alpha ** 2 / denom.clamp(min=1e-300),
                          0.5 * alpha)
        alpha = torch.where(todo, a_q.clamp(0.1 * alpha, 0.5 * alpha), alpha)
    return x_new, f_new, g_new, torch.where(done, alpha, torch.zeros_like(alpha)), done, evals
