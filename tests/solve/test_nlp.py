"""The NLP adapter for IPOPT / SLSQP: derivatives against finite differences, peers run."""

import numpy as np
import pytest
import torch

from torchgait.dynamics import slope_gravity
from torchgait.gait.guess import initial_guess
from torchgait.gait.problem import GaitProblem, ProblemSettings
from torchgait.gait.stepping import make_plan, walk_stages
from torchgait.model import load_skeleton
from torchgait.solve.nlp import GaitNLP, greedy_coloring, peer_available, solve_ipopt, solve_slsqp

SMALL = ProblemSettings(segments_per_stage=2, samples_per_segment=1)


@pytest.fixture(scope="module")
def nlp():
    skel = load_skeleton()
    P = GaitProblem(skel, make_plan(walk_stages(1)), slope_gravity([0.1, 0.0]), [-0.5, 0, 0],
                    [-0.5, 0, 0], 0.45, 0.1, 0.01, SMALL)
    x0 = initial_guess(P)[0].numpy()
    gen = np.random.default_rng(0)
    return GaitNLP(P, b=0), x0 + 1e-3 * gen.standard_normal(x0.shape)


needs_ipopt = pytest.mark.skipif(
    peer_available("ipopt") is not None,
    reason=f"cyipopt not installed ({peer_available('ipopt')}); "
           "pip install '.[bench]' after apt-get install coinor-libipopt-dev")

def test_coloring_gives_disjoint_columns():
    pat = torch.tensor([[1, 1, 0, 0], [0, 1, 1, 0], [0, 0, 0, 1]], dtype=torch.bool)
    c = greedy_coloring(pat)
    for k in range(int(c.max()) + 1):
        assert int(pat[:, c == k].sum(1).max()) <= 1
    assert c.tolist() == [0, 1, 0, 0]


def test_gradient_matches_finite_differences(nlp):
    model, x = nlp
    g = model.gradient(x)
    rng = np.random.default_rng(1)
    for _ in range(3):
        d = rng.standard_normal(x.shape)
        h = 1e-6
        fd = (model.objective(x + h * d) - model.objective(x - h * d)) / (2 * h)
        assert fd == pytest.approx(g @ d, rel=1e-5, abs=1e-8)


def test_sparse_jacobian_matches_finite_differences(nlp):
    model, x = nlp
    J = model.jacobian_dense(x)
    assert J.shape == (model.m, model.n)
    rng = np.random.default_rng(2)
    for _ in range(3):
        d = rng.standard_normal(x.shape)
        h = 1e-6
        fd = (model.constraints(x + h * d) - model.constraints(x - h * d)) / (2 * h)
        jd = J @ d
        assert np.abs(fd - jd).max() <= 1e-5 * (1 + np.abs(jd).max())


def test_jacobian_modes_agree(nlp):
    """The peer's constraint Jacobian is the same whichever way it is formed (the batched
    solver's default chain rule through the samples, or functorch's forward mode through
    the whole residual), and an unknown mode is refused by name."""
    model, x = nlp
    ref = GaitNLP(model.P, jacobian="direct")
    assert model.jacobian_mode == "pointwise"
    np.testing.assert_allclose(model.jacobian_values(x), ref.jacobian_values(x), rtol=1e-9,
                               atol=1e-9 * np.abs(ref.jacobian_values(x)).max())
    with pytest.raises(ValueError, match="jacobian = 'fast'.*'pointwise'"):
        GaitNLP(model.P, jacobian="fast")


def test_layout_is_torchgaits_check(nlp):
    model, x = nlp
    c = model.constraints(x)
    worst = max(np.abs(c[model.eq]).max(initial=0), c[~model.eq].clip(min=0).max(initial=0))
    ok, w = model.converged(x)
    # the dropped rows are zero at every x, so the kept rows carry the whole violation
    assert w == pytest.approx(worst, rel=1e-9)
    assert ok == (w <= 1.0)
    assert set(model.family) <= set(model.names)


def test_slsqp_runs_and_is_judged_by_torchgait(nlp):
    model, x = nlp
    r = solve_slsqp(model, x, max_iter=2, max_time=30)
    assert r.solver == "slsqp" and r.iterations >= 0 and r.wall_time > 0
    assert r.converged == model.converged(r.x)[0]


def _one_step_problem(segments: int, samples: int, families: tuple) -> GaitProblem:
    """A one-step level walk ending where it starts, with the families named."""
    return GaitProblem(load_skeleton(), make_plan(walk_stages(1)), slope_gravity([0.0]),
                       [-0.5, 0, 0], [-0.5, 0, 0], 0.45, 0.1, 0.01,
                       ProblemSettings(segments_per_stage=segments, samples_per_segment=samples,
                                       families=families))


@needs_ipopt
def test_ipopt_runs_on_a_tiny_problem():
    # one step with one segment per stage has fewer equalities than variables
    P = _one_step_problem(3, 1, ("toe_target", "joint_limits", "duration"))
    model = GaitNLP(P)
    r = solve_ipopt(model, initial_guess(P)[0].numpy(), max_iter=50, max_time=60)
    assert r.solver == "ipopt" and r.points > 0 and r.jacobians > 0
    assert r.converged == model.converged(r.x)[0]
    assert r.converged  # a few kinematic equalities and bounds: IPOPT meets them


@needs_ipopt
def test_ipopt_takes_redundant_contact_equalities_as_a_band():
    # the contact rows of a rigid foot are redundant and outnumber the variables: as strict
    # equalities IPOPT refuses the problem, as the tolerance band it iterates
    P = _one_step_problem(2, 2, ("toe_target", "contact_height", "contact_slip",
                                 "contact_drift", "duration"))
    model = GaitNLP(P)
    assert int(model.eq.sum()) > model.n
    x0 = initial_guess(P)[0].numpy()
    strict = solve_ipopt(model, x0, max_iter=5, max_time=60, equality_band=0.0)
    assert "degrees of freedom" in strict.message.lower()
    band = solve_ipopt(model, x0, max_iter=5, max_time=60)
    assert "degrees of freedom" not in band.message.lower()
    assert band.iterations > 0
    with pytest.raises(ValueError, match="equality_band"):
        solve_ipopt(model, x0, equality_band=1.0)


def test_coloring_is_the_greedy_one_on_random_patterns():
    # columns of one colour never share a row, and each column takes the smallest colour
    # that no earlier neighbour holds (so the colouring is reproducible)
    g = torch.Generator().manual_seed(0)
    for _ in range(10):
        M, n = (int(v) for v in torch.randint(1, 40, (2,), generator=g))
        pat = torch.rand(M, n, generator=g) < 0.15
        c = greedy_coloring(pat)
        for k in range(int(c.max()) + 1):
            assert int(pat[:, c == k].sum(1).max()) <= 1
        for j in range(n):
            nb = (pat[pat[:, j]].any(0)) & (torch.arange(n) < j)
            taken = set(c[nb].tolist())
            assert int(c[j]) == min(set(range(n + 1)) - taken)
    # no entries at all, and empty rows and columns among full ones
    assert torch.equal(greedy_coloring(torch.zeros(4, 3, dtype=torch.bool)),
                       torch.zeros(3, dtype=torch.long))
    pat = torch.tensor([[1, 0, 1, 0], [0, 0, 0, 0], [1, 0, 0, 1]], dtype=torch.bool)
    assert greedy_coloring(pat).tolist() == [0, 0, 1, 1]
