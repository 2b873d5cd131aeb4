"""Dense-time audit: do the constraints also hold between the optimiser's samples?

For each constraint family that is defined at every instant (not the start / end
conditions), the squared positive part of its residuals, summed over the family's
entries, is integrated over continuous time with an adaptive ODE solver
(torchdiffeq's dopri5): dy/dt = sum_i h_i^+(t)^2, stage by stage, because the contact
set (and so the integrand) jumps at stage boundaries. Reported per family:
  integral  [unit^2 s],  rms = sqrt(integral / T) [unit],
  dense_max: the max violation over uniform frames (default 100 Hz) [unit].
"""

from __future__ import annotations

import math

import torch
from torchdiffeq import odeint

from .. import spline
from ..gait import constraints as C

POINT_FAMILIES = ("toe_target", "static_velocity", "static_acceleration", "duration")


def _positive(family: str, r: torch.Tensor) -> torch.Tensor:
    return r.abs() if C.FAMILIES[family].kind == "eq" else r.clamp(min=0)


def dense_audit(problem, x: torch.Tensor, b: int, rate_hz: float = 100.0, rtol: float = 1e-4,
                atol: float = 1e-10) -> dict:
    """{family: {"integral", "rms", "dense_max"}} for variant b of `problem` at x (B, n)."""
    sub = problem.select([b])
    xb = x[b:b + 1].detach()
    fams = [f for f in sub.settings.families if f not in POINT_FAMILIES]
    with torch.no_grad():
        _, d_stage, d_outer = sub.unpack(xb)
        knots = sub.knots(d_stage, d_outer)
        bounds = torch.cat([d_stage.new_zeros(1), d_stage[0].cumsum(0)])
        T = float(bounds[-1])

        def rhs_of(lo, hi):
            # dopri5 may probe a little past the end of the interval and interpolate back:
            # clamp into the stage, whose contact set defines the integrand
            def rhs(t, y):
                tc = t.clamp(lo, hi).reshape(1, 1).to(xb)
                ev = sub.evaluate_at(xb, tc)
                return torch.stack([(_positive(f, ev.residuals[f]) ** 2).sum() for f in fams])
            return rhs

        total = torch.zeros(len(fams), dtype=xb.dtype)
        for g in range(sub.G):
            # stay a hair inside the stage so that both ends use its contact set
            eps = 1e-9 * max(1.0, T)
            lo, hi = float(bounds[g]) + eps, float(bounds[g + 1]) - eps
            rhs = rhs_of(lo, hi)
            ts = torch.tensor([lo, hi], dtype=xb.dtype)
            y = odeint(rhs, torch.zeros(len(fams), dtype=xb.dtype), ts, rtol=rtol, atol=atol,
                       method="dopri5")
            total += y[-1]
        t_dense = spline.uniform_times(knots[0], rate_hz)[None]
        ev = sub.evaluate_at(xb, t_dense)
        dense_max = {f: float(_positive(f, ev.residuals[f]).max()) for f in fams}
    return {f: {"integral": float(total[i]), "rms": math.sqrt(max(float(total[i]), 0.0) / T),
                "dense_max": dense_max[f]} for i, f in enumerate(fams)}
