"""config -> problem -> Solution, and warm starts from a results.npz."""

import torch

from torchgait.api import build_problem, warm_start_x
from torchgait.config import config_from_dict, expand_variants
from torchgait.export.results import dense_arrays, write_results_npz
from torchgait.gait.guess import initial_guess

TINY = {"plan": {"n_steps": 1, "end_toe": [-0.5, 0.0, 0.0]},
        "discretization": {"segments_per_stage": 2, "samples_per_segment": 1},
        "sweep": {"slope": [0.0, 0.2], "stature": [1.6, 1.9]}}


def test_build_problem_maps_the_config():
    variants = expand_variants(config_from_dict(TINY))
    P = build_problem(variants)
    assert P.B == 4 and P.plan.stages == ("LDS", "LSS", "RDS")
    # slope enters through gravity only (Eq. 42): rise over run 0.2
    g = P.gravity[[v.params["slope"] for v in variants].index(0.2)]
    assert abs(float(-g[0] / -g[2]) - 0.2) < 1e-12 and abs(float(g.norm()) - 9.81) < 1e-12
    # stature scales the body, mass stays
    tall = [v.params["stature"] for v in variants].index(1.9)
    short = [v.params["stature"] for v in variants].index(1.6)
    ratio = P.skel.dof_offset[tall].norm() / P.skel.dof_offset[short].norm()
    assert abs(float(ratio) - 1.9 / 1.6) < 1e-12
    assert torch.allclose(P.skel.total_mass(), torch.full((4,), 82.8, dtype=torch.float64))


def test_warm_start_reproduces_the_design(tmp_path):
    variants = expand_variants(config_from_dict(TINY))
    P = build_problem(variants)
    x = initial_guess(P)
    x = x + 0.01 * torch.randn(x.shape, generator=torch.Generator().manual_seed(0),
                               dtype=x.dtype)
    path = tmp_path / "results.npz"
    write_results_npz(path, dense_arrays(P, x, 2))
    x2 = warm_start_x(P, path)
    assert x2.shape == x.shape
    assert torch.allclose(x2[2], x[2], atol=1e-9)
