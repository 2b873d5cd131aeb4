"""Modified cubic B-splines with optimized knot spacing (Kim et al. 2008, Eqs. 13-16).

Every joint history q(t) is a cubic B-spline whose knot *gaps* are optimization variables,
so that step timing is optimized together with the control points.

Conventions (all times in seconds; ``ctrl`` in the units of q, e.g. rad or m):

* A spline has ``n_seg`` regular segments spanning the simulated interval, ``n_knots =
  n_seg + 5`` knots ``t_0 .. t_{n_seg+4}``, ``n_ctrl = n_seg + 3`` control points and
  ``n_dur = n_seg + 4`` positive durations ``d_0 .. d_{n_seg+3}``, one per knot gap.
  ``d_0, d_1`` are the two gaps left of the simulated interval, ``d_2 .. d_{n_seg+1}`` the
  regular segments and ``d_{n_seg+2}, d_{n_seg+3}`` the two gaps right of it.
* Knots: ``t_i = t0 + sum_{j<i} d_j - (d_0 + d_1)``, so ``t_2 = t0`` starts the simulated
  interval and ``t_{n_seg+2}`` ends it.
* Regular segment ``r`` (0-based) is ``[t_{r+2}, t_{r+3}]`` and uses ``ctrl[r .. r+3]``. With
  the paper's index ``i = r + 3`` it is ``[t_{i-1}, t_i]`` and
  ``q(t) = sum_j ctrl[i-3+j] M_ij(t)``, where ``M_ij`` (Eq. 14) only involves the six knots
  ``t_{i-3} .. t_{i+2}``.

The paper's Eqs. 15-16 index the knots and segments inconsistently (the segment is labelled
Omega_i while the basis pieces of Eq. 14 live on ``[t_{i-1}, t_i]``, and the outer knots are
described both as fixed and as spaced by durations). We read them as above: every regular
segment is exactly one knot gap, and the two outer knots at each end are spaced by optimized
durations as well. This is an ordinary non-uniform cubic B-spline restricted to its
interior; the outermost knots ``t_{-1}`` / ``t_{n_seg+5}`` that a full B-spline with
``n_ctrl`` coefficients would need never influence the simulated interval, so they are
dropped.

Each ``M_ij`` is a signed sum of cubic terms ``c (t - a)(t - b)(t - e)`` with knot roots
``a, b, e``; the time derivatives are taken analytically from this factored form.
"""

from __future__ import annotations

import torch

__all__ = [
    "durations_to_knots",
    "basis",
    "evaluate",
    "find_segment",
    "segment_sample_times",
    "uniform_times",
]

# Eq. 14 as 8 cubic terms. Knot indices are local to a segment's window w = t_{i-3} .. t_{i+2}
# (w[0] = t_{i-3}, w[3] = t_i, w[5] = t_{i+2}). Each term is
#   sign * prod_k (t - w[root_k]) / prod_k (w[num_k] - w[den_k]).
# Factors written as (w - t) in the paper are flipped to (t - w), which gives the sign. The
# transcription of Eq. 14 in the design brief checks out against Cox-de Boor term by term
# (N_{i-3,3} and N_{i-2,3} expanded on [t_{i-1}, t_i]); no sign was changed.
_TERM_BASIS = (0, 1, 1, 1, 2, 2, 2, 3)
# the terms of each basis function, in order
_BASIS_GROUPS = tuple(tuple(i for i, j in enumerate(_TERM_BASIS) if j == k) for k in range(4))
_TERM_SIGN = (-1.0, 1.0, 1.0, 1.0, -1.0, -1.0, -1.0, 1.0)
_TERM_ROOTS = (
    (3, 3, 3),  # M0: (t_i - t)^3
    (3, 3, 0),  # M1: (t - t_i)^2 (t - t_{i-3})
    (1, 3, 4),  # M1: (t - t_{i-2})(t - t_i)(t - t_{i+1})
    (4, 4, 2),  # M1: (t - t_{i+1})^2 (t - t_{i-1})
    (1, 1, 3),  # M2: (t_{i-2} - t)^2 (t_i - t)
    (1, 2, 4),  # M2: (t_{i-2} - t)(t_{i-1} - t)(t_{i+1} - t)
    (2, 2, 5),  # M2: (t_{i-1} - t)^2 (t_{i+2} - t)
    (2, 2, 2),  # M3: (t - t_{i-1})^3
)
# Denominator factors (num, den) meaning (w[num] - w[den]); all positive for increasing knots.
_TERM_DEN = (
    ((3, 0), (3, 1), (3, 2)),
    ((3, 0), (3, 1), (3, 2)),
    ((3, 1), (3, 2), (4, 1)),
    ((3, 2), (4, 1), (4, 2)),
    ((3, 1), (3, 2), (4, 1)),
    ((3, 2), (4, 1), (4, 2)),
    ((3, 2), (4, 2), (5, 2)),
    ((3, 2), (4, 2), (5, 2)),
)
_END_TOL = 1e-9  # absolute slack (s) allowed outside the simulated interval


def _check_knots(knots: torch.Tensor, batched: bool = False) -> int:
    """Validate a (..., n_knots) (or, if batched, (B, n_knots)) knot tensor; return n_seg."""
    if not torch.is_tensor(knots) or not knots.is_floating_point():
        got = knots.dtype if torch.is_tensor(knots) else type(knots).__name__
        raise ValueError(f"knots must be a floating-point tensor, got {got}")
    if knots.dim() < 1 or knots.shape[-1] < 6:
        raise ValueError(
            f"knots must have shape (..., n_seg+5) with n_seg >= 1, got shape {tuple(knots.shape)}"
        )
    if batched and knots.dim() != 2:
        raise ValueError(f"knots must have shape (B, n_knots), got {tuple(knots.shape)}")
    if not bool((torch.diff(knots.detach(), dim=-1) > 0).all()):
        raise ValueError("knots must be strictly increasing along the last dimension")
    return knots.shape[-1] - 5


def durations_to_knots(durations: torch.Tensor, t0: float | torch.Tensor = 0.0) -> torch.Tensor:
    """Cumulate knot gaps into knots, placing ``t_2`` at ``t0``.

    Args:
        durations: (..., n_dur) positive knot gaps in s, ``n_dur = n_seg + 4 >= 5``.
        t0: start of the simulated interval in s; a float or a tensor broadcastable to (...).

    Returns:
        (..., n_dur + 1) knots in s, ``t_i = t0 + sum_{j<i} d_j - (d_0 + d_1)``.
    """
    if not torch.is_tensor(durations) or not durations.is_floating_point():
        raise ValueError("durations must be a floating-point tensor")
    if durations.dim() < 1 or durations.shape[-1] < 5:
        raise ValueError(
            f"durations must have shape (..., n_seg+4) with n_seg >= 1, "
            f"got shape {tuple(durations.shape)}"
        )
    if not bool((durations.detach() > 0).all()):
        raise ValueError(
            f"durations must be positive, got min {durations.detach().min().item():.3g}"
        )
    knots = _relative_knots(durations)
    t0 = torch.as_tensor(t0, dtype=knots.dtype, device=knots.device)
    return knots + t0[..., None]


def _relative_knots(durations: torch.Tensor) -> torch.Tensor:
    """Unchecked core of :func:`durations_to_knots` with t0 = 0: linear in the durations,
    so it maps their tangents to the knots' too."""
    zero = torch.zeros_like(durations[..., :1])
    cum = torch.cat([zero, torch.cumsum(durations, dim=-1)], dim=-1)
    # Subtracting the same cumulative entry makes t_2 == t0 exactly in floating point.
    return cum - cum[..., 2:3]


def _basis(knots: torch.Tensor, segment: torch.Tensor, t: torch.Tensor):
    """Unchecked core of :func:`basis`; knots (B, n_knots), segment and t (B, T)."""
    return _basis_terms(knots, segment, t)[0]


def _basis_terms(knots, segment, t, dknots=None, dt=None):
    """`_basis` of knots (B, n_knots), segment (B, T) long and t (B, T), and, given
    tangents dknots (K, B, n_knots) and dt (K, B, T) of the knots and the times, the basis
    functions' tangents by the written-out forward mode of the same 8-term formula.
    Returns ((M, dM, ddM), each (B, T, 4); None or their tangents, each (K, B, T, 4))."""
    opts = dict(dtype=knots.dtype, device=knots.device)
    dev = knots.device
    batch = torch.arange(knots.shape[0], device=dev)[:, None, None]
    local = segment[..., None] + torch.arange(6, device=dev)           # (B, T, 6)
    w = knots[batch, local]                                            # (B, T, 6)
    roots = torch.tensor(_TERM_ROOTS, device=dev)
    den = torch.tensor(_TERM_DEN, device=dev)
    sign = torch.tensor(_TERM_SIGN, **opts)
    gap = w[..., den[..., 0]] - w[..., den[..., 1]]                    # (B, T, 8, 3)
    coef = sign / gap.prod(-1)  # (B, T, 8)
    x = t[..., None, None] - w[..., roots]  # (B, T, 8, 3): linear factors (t - root)
    x0, x1, x2 = x.unbind(-1)
    val = x0 * x1 * x2
    d1 = x1 * x2 + x0 * x2 + x0 * x1
    d2 = 2.0 * (x0 + x1 + x2)
    # Sum the 8 terms into the 4 basis functions.
    to_basis = torch.zeros(8, 4, **opts)
    to_basis[torch.arange(8, device=dev), torch.tensor(_TERM_BASIS, device=dev)] = 1.0
    out = tuple((coef * v) @ to_basis for v in (val, d1, d2))
    if dknots is None:
        return out, None
    dw = dknots[:, batch, local]                                       # (K, B, T, 6)
    dcoef = -coef * ((dw[..., den[..., 0]] - dw[..., den[..., 1]]) / gap).sum(-1)
    dx = dt[..., None, None] - dw[..., roots]                          # (K, B, T, 8, 3)
    e0, e1, e2 = dx.unbind(-1)
    dval = e0 * x1 * x2 + x0 * e1 * x2 + x0 * x1 * e2
    dd1 = e1 * x2 + x1 * e2 + e0 * x2 + x0 * e2 + e0 * x1 + x0 * e1
    dd2 = 2.0 * (e0 + e1 + e2)
    # the 8 terms summed into the 4 functions elementwise (a product with to_basis would
    # take its kernel by the batch's size, and a variant's tangents must not depend on it)
    tangents = tuple(_sum_terms(dcoef * v + coef * dv)
                     for v, dv in ((val, dval), (d1, dd1), (d2, dd2)))
    return out, tangents


def _sum_terms(terms: torch.Tensor) -> torch.Tensor:
    """(..., 8) terms -> (..., 4) basis functions (`_TERM_BASIS`), elementwise, each the
    left-to-right sum of its terms."""
    return torch.stack([sum((terms[..., i] for i in group[1:]), terms[..., group[0]])
                        for group in _BASIS_GROUPS], -1)


def _prepare_segment(segment: torch.Tensor, batch: int, t: torch.Tensor, n_seg: int):
    if not torch.is_tensor(segment) or segment.dtype != torch.long:
        raise ValueError("segment must be a torch.long tensor of regular-segment indices")
    if segment.dim() == 1:
        segment = segment[None]
    if segment.dim() != 2 or segment.shape[-1] != t.shape[-1] or segment.shape[0] not in (1, batch):
        raise ValueError(
            f"segment must have shape (T,) or (B, T) = ({batch}, {t.shape[-1]}), "
            f"got {tuple(segment.shape)}"
        )
    if segment.numel() and not (0 <= int(segment.min()) and int(segment.max()) < n_seg):
        raise ValueError(
            f"segment indices must lie in [0, n_seg-1] = [0, {n_seg - 1}], "
            f"got range [{int(segment.min())}, {int(segment.max())}]"
        )
    return segment.to(t.device).expand(batch, -1)


def _check_t(t: torch.Tensor, knots: torch.Tensor) -> None:
    if not torch.is_tensor(t) or t.dim() != 2:
        shape = tuple(t.shape) if torch.is_tensor(t) else type(t).__name__
        raise ValueError(f"t must have shape (B, T), got {shape}")
    if t.dtype != knots.dtype or t.device != knots.device:
        raise ValueError(
            f"t ({t.dtype}, {t.device}) must match knots ({knots.dtype}, {knots.device})"
        )


def _batch_size(**tensors: torch.Tensor) -> int:
    """Common batch size of batch-first tensors, where a batch of 1 broadcasts."""
    sizes = {x.shape[0] for x in tensors.values()} - {1}
    if len(sizes) > 1:
        got = ", ".join(f"{k} {x.shape[0]}" for k, x in tensors.items())
        raise ValueError(f"batch sizes do not broadcast: {got}")
    return sizes.pop() if sizes else 1


def basis(knots: torch.Tensor, segment: torch.Tensor, t: torch.Tensor):
    """Basis functions of Eq. 14 and their analytic time derivatives.

    Args:
        knots: (B, n_knots) strictly increasing knots in s, ``n_knots = n_seg + 5``.
        segment: (T,) or (B, T) long regular-segment index ``r`` in ``[0, n_seg-1]``.
        t: (B, T) times in s (normally inside segment ``r``; the cubic piece is evaluated as is
            otherwise).

    Returns:
        ``(M, dM, ddM)``, each (B, T, 4): the weights of ``ctrl[r .. r+3]`` (unitless), their
        first (1/s) and second (1/s^2) time derivatives.
    """
    n_seg = _check_knots(knots, batched=True)
    _check_t(t, knots)
    batch = _batch_size(knots=knots, t=t)
    segment = _prepare_segment(segment, batch, t, n_seg)
    return _basis(knots.expand(batch, -1), segment, t.expand(batch, -1))


def find_segment(knots: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    """Regular segment containing each time (interior knots belong to the right segment).

    Args:
        knots: (B, n_knots) strictly increasing knots in s.
        t: (B, T) times in s, within ``[t_2, t_{n_seg+2}]`` up to 1e-9 s.

    Returns:
        (B, T) long segment indices in ``[0, n_seg-1]``.
    """
    n_seg = _check_knots(knots, batched=True)
    _check_t(t, knots)
    batch = _batch_size(knots=knots, t=t)
    return _find_segment(knots.expand(batch, -1), t.expand(batch, -1), n_seg)


def _find_segment(knots: torch.Tensor, t: torch.Tensor, n_seg: int) -> torch.Tensor:
    k, t = knots.detach(), t.detach()
    start, end = k[:, 2:3], k[:, n_seg + 2 : n_seg + 3]
    # 1e-9 s slack, widened to a few ulps so that float32 ends computed differently still pass.
    tol = torch.clamp(8 * torch.finfo(k.dtype).eps * end.abs(), min=_END_TOL)
    bad = (t < start - tol) | (t > end + tol)
    if bool(bad.any()):
        b, j = (int(v) for v in bad.nonzero()[0])
        raise ValueError(
            f"t[{b}, {j}] = {t[b, j].item():.9g} s lies outside the simulated "
            f"interval [{start[b, 0].item():.9g}, {end[b, 0].item():.9g}] s"
        )
    inner = k[:, 2 : n_seg + 2].contiguous()  # t_2 .. t_{n_seg+1}
    seg = torch.searchsorted(inner, t.contiguous(), right=True) - 1
    return seg.clamp_(0, n_seg - 1)


def evaluate(
    ctrl: torch.Tensor, knots: torch.Tensor, t: torch.Tensor, segment: torch.Tensor | None = None
):
    """Evaluate splines and their analytic first and second time derivatives.

    Args:
        ctrl: (B, D, n_ctrl) control points (units of q), ``n_ctrl = n_seg + 3``; D splines
            (e.g. joints) share the knots of their batch entry.
        knots: (B, n_knots) strictly increasing knots in s, ``n_knots = n_seg + 5``.
        t: (B, T) times in s inside the simulated interval ``[t_2, t_{n_seg+2}]``.
        segment: optional (T,) or (B, T) long regular-segment indices; when None they are found
            with ``torch.searchsorted`` (interior knots go to the right-hand segment).

    A batch size of 1 in any of ``ctrl``, ``knots``, ``t`` broadcasts against the others.
    Gradients flow to ``ctrl``, ``knots`` and ``t``.

    Returns:
        ``(q, qd, qdd)``, each (B, T, D), in units of q, q/s and q/s^2.
    """
    n_seg = _check_knots(knots, batched=True)
    if not torch.is_tensor(ctrl) or ctrl.dim() != 3:
        shape = tuple(ctrl.shape) if torch.is_tensor(ctrl) else type(ctrl).__name__
        raise ValueError(f"ctrl must have shape (B, D, n_ctrl), got {shape}")
    if ctrl.shape[-1] != n_seg + 3:
        raise ValueError(f"ctrl has n_ctrl={ctrl.shape[-1]} but knots imply n_seg+3={n_seg + 3}")
    if ctrl.dtype != knots.dtype or ctrl.device != knots.device:
        raise ValueError(
            f"ctrl ({ctrl.dtype}, {ctrl.device}) must match knots ({knots.dtype}, {knots.device})"
        )
    _check_t(t, knots)
    batch = _batch_size(ctrl=ctrl, knots=knots, t=t)
    knots, t = knots.expand(batch, -1), t.expand(batch, -1)
    ctrl = ctrl.expand(batch, -1, -1)
    if segment is None:
        segment = _find_segment(knots, t, n_seg)
    else:
        segment = _prepare_segment(segment, batch, t, n_seg)

    m = _basis(knots, segment, t)  # each (B, T, 4)
    idx = segment[..., None] + torch.arange(4, device=t.device)  # (B, T, 4)
    batch_idx = torch.arange(batch, device=t.device)[:, None, None]
    p = ctrl.transpose(1, 2)[batch_idx, idx]  # (B, T, 4, D)
    return tuple(torch.einsum("btj,btjd->btd", mi, p) for mi in m)


def segment_sample_times(knots: torch.Tensor, n_samp: int, include_end: bool = False):
    """Uniform samples inside each regular segment (Eq. 40).

    ``s_rp = t_{r+2} + p (t_{r+3} - t_{r+2}) / n_samp`` for ``p = 0 .. n_samp-1``, so the
    samples move with the knots and are differentiable w.r.t. them.

    Args:
        knots: (..., n_knots) knots in s.
        n_samp: samples per regular segment (>= 1).
        include_end: also append the final instant ``t_{n_seg+2}`` (segment ``n_seg - 1``).

    Returns:
        ``(t, segment)``: t (..., T) in s and segment (T,) long, with
        ``T = n_seg * n_samp (+ 1 if include_end)``, ordered by time.
    """
    n_seg = _check_knots(knots)
    if int(n_samp) != n_samp or n_samp < 1:
        raise ValueError(f"n_samp must be a positive integer, got {n_samp}")
    t = _sample_times(knots, n_samp, include_end)
    segment = torch.arange(n_seg, device=knots.device).repeat_interleave(n_samp)
    if include_end:
        segment = torch.cat([segment, segment.new_tensor([n_seg - 1])])
    return t, segment


def _sample_times(knots: torch.Tensor, n_samp: int, include_end: bool) -> torch.Tensor:
    """Unchecked core of :func:`segment_sample_times`, the times only: linear in the knots,
    so it maps the knots' tangents (..., n_knots) to the times' too."""
    n_seg = knots.shape[-1] - 5
    start = knots[..., 2 : n_seg + 2, None]
    width = knots[..., 3 : n_seg + 3, None] - start
    frac = torch.arange(n_samp, dtype=knots.dtype, device=knots.device) / n_samp
    t = (start + frac * width).flatten(-2)
    if include_end:
        t = torch.cat([t, knots[..., n_seg + 2 : n_seg + 3]], dim=-1)
    return t


def uniform_times(knots: torch.Tensor, rate_hz: float) -> torch.Tensor:
    """Dense, evenly spaced frames covering the simulated interval, both ends included.

    Args:
        knots: (n_knots,) knots in s of a single spline set.
        rate_hz: nominal frame rate in Hz.

    Returns:
        (T,) times in s with ``T = round(duration * rate_hz) + 1`` (at least 2), from
        ``t_2`` to ``t_{n_seg+2}``; the actual spacing ``duration / (T-1)`` is the nearest to
        ``1 / rate_hz`` that hits both ends. Differentiable w.r.t. the knots.
    """
    if torch.is_tensor(knots) and knots.dim() != 1:
        raise ValueError(f"knots must have shape (n_knots,), got {tuple(knots.shape)}")
    n_seg = _check_knots(knots)
    if not rate_hz > 0:
        raise ValueError(f"rate_hz must be positive, got {rate_hz}")
    start, end = knots[2], knots[n_seg + 2]
    n = max(1, round(float(end - start) * rate_hz))
    frac = torch.arange(n + 1, dtype=knots.dtype, device=knots.device) / n
    return start + frac * (end - start)
