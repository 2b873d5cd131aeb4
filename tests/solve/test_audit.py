"""Dense-time audit: the adaptive integral agrees with a fine quadrature."""

import torch

from torchgait import spline
from torchgait.dynamics import slope_gravity
from torchgait.gait.guess import initial_guess
from torchgait.gait.problem import GaitProblem, ProblemSettings
from torchgait.gait.stepping import make_plan, walk_stages
from torchgait.model import load_skeleton
from torchgait.solve.audit import _positive, dense_audit


def test_audit_integral_matches_fine_quadrature():
    sk = load_skeleton()
    P = GaitProblem(sk, make_plan(walk_stages(1)), slope_gravity([0.0]), [-0.5, 0, 0],
                    [-0.5, 0, 0], 0.45, 0.1, 0.01,
                    ProblemSettings(segments_per_stage=2, samples_per_segment=1,
                                    families=("contact_height", "swing_clearance", "zmp")))
    x = initial_guess(P)
    a = dense_audit(P, x, 0, rtol=1e-7, atol=1e-12)
    _, d_stage, d_outer = P.unpack(x)
    knots = P.knots(d_stage, d_outer)
    bounds = torch.cat([d_stage.new_zeros(1), d_stage[0].cumsum(0)])
    for fam in ("contact_height", "zmp"):
        total = 0.0
        for g in range(P.G):
            t = torch.linspace(float(bounds[g]) + 1e-9, float(bounds[g + 1]) - 1e-9, 4001,
                               dtype=torch.float64)[None]
            ev = P.evaluate_at(x, t)
            y = (_positive(fam, ev.residuals[fam]) ** 2).reshape(t.shape[1], -1).sum(-1)
            total += float(torch.trapezoid(y, t[0]))
        assert abs(a[fam]["integral"] - total) <= 2e-3 * total + 1e-12, fam
        assert a[fam]["dense_max"] > 0
    # the dense max is taken over uniform frames of the whole walk
    assert spline.uniform_times(knots[0], 100.0).shape[0] > 10
