"""The LM's envelope factorisation (solve/envelope.py) and the factor's variable order in
the LM (gauss_newton._factor_layout)."""

import pytest
import torch

from torchgait.model.skeleton import load_skeleton
from torchgait.solve import envelope as ev
from torchgait.solve import gauss_newton as gn
from torchgait.solve.penalty import SolverSettings

from .test_solver import _lm_rows


@pytest.fixture(scope="module")
def skel():
    return load_skeleton()


def _banded(n, half, dense_rows=(), seed=0, isolated=()):
    """A symmetric, diagonally dominant (positive definite) (n, n) float64 matrix whose
    nonzeros are a band of half width `half`, the full rows and columns `dense_rows`, and no
    off-diagonal entry at all in the rows `isolated`."""
    g = torch.Generator().manual_seed(seed)
    i = torch.arange(n)
    pat = (i[:, None] - i[None]).abs() <= half
    for r in dense_rows:
        pat[r] = pat[:, r] = True
    for r in isolated:
        pat[r] = pat[:, r] = False
    X = torch.randn(n, n, generator=g, dtype=torch.float64) * pat
    S = torch.triu(X, 1)
    S = S + S.mT
    return S + torch.diag(S.abs().sum(1) + 1.0)


def test_rcm_order_recovers_a_band_from_shuffled_labels():
    """A band of half width 2 whose nodes are relabelled at random: the reverse Cuthill-McKee
    order is a permutation that brings the half bandwidth back to 2 (any breadth-first order
    from an end of a band does), where the shuffled labels spread it over the matrix; a
    graph of several components and isolated nodes is ordered whole."""
    n = 60
    A = _banded(n, 2) != 0
    g = torch.Generator().manual_seed(1)
    shuffle = torch.randperm(n, generator=g)
    S = A[shuffle[:, None], shuffle]
    i = torch.arange(n)

    def half_bandwidth(M):
        r, c = M.nonzero(as_tuple=True)
        return int((r - c).abs().max())

    assert half_bandwidth(S) > 20
    p = ev.rcm_order(S)
    assert torch.equal(p.sort().values, i)
    assert half_bandwidth(S[p[:, None], p]) == 2
    two = torch.block_diag(S, torch.eye(5, dtype=torch.bool), S)
    q = ev.envelope_order(two, tries=4)
    assert torch.equal(q.sort().values, torch.arange(2 * n + 5))
    assert half_bandwidth(two[q[:, None], q]) == 2


def test_envelope_plan_follows_each_rows_first_nonzero():
    A = _banded(10, 1, dense_rows=(9,)) != 0
    plan = ev.EnvelopePlan(A, block=4)
    want = [0, 0, 1, 2, 3, 4, 5, 6, 7, 0]
    assert plan.first.tolist() == want
    assert plan.blocks == [(0, 4, 0), (4, 8, 3), (8, 10, 0)]
    assert plan.flops() < 10 ** 3 / 6 + 4 ** 3    # at most about the dense factorisation's


def test_an_empty_pattern_has_an_empty_plan_factor_and_solve():
    """No variables: no rows, no blocks, a 0 x 0 factor and (0, k) solutions."""
    plan = ev.EnvelopePlan(torch.zeros(0, 0, dtype=torch.bool))
    assert plan.n == 0 and plan.first.shape == (0,) and plan.blocks == [] and plan.flops() == 0
    A = torch.zeros(0, 0, dtype=torch.float64)
    L, info = ev.envelope_cholesky(A, torch.zeros(0, dtype=torch.float64), plan)
    assert L.shape == (0, 0) and info == 0
    assert ev.envelope_solve(torch.zeros(0, 3, dtype=torch.float64), L, plan).shape == (0, 3)


@pytest.mark.parametrize("block", [1, 3, 8, 32, 200])
def test_envelope_cholesky_is_the_cholesky_factor(block):
    """The blocked factor within the envelope is the Cholesky factor of A + diag(damp) to
    rounding, for blocks of one row up to one block for the whole matrix, with dense rows
    (whose envelope reaches the first column), isolated rows (nothing left of the diagonal)
    and a matrix that is not positive definite (info: the failing leading minor's order);
    its lower triangle outside the envelope is exactly zero, and its triangular solves
    (`_cho_solve`) solve the system."""
    if ev._torch_blas() is None:
        pytest.skip("this torch's CPU library does not export dtrsm, dgemm and dpotrf")
    n = 90
    A = _banded(n, 4, dense_rows=(60, 89), isolated=(10, 11, 40))
    plan = ev.EnvelopePlan(A != 0, block=block)
    damp = torch.linspace(0.0, 2.0, n, dtype=torch.float64)
    want = torch.linalg.cholesky(A + torch.diag(damp))
    L, info = ev.envelope_cholesky(A, damp, plan)
    assert info == 0
    torch.testing.assert_close(torch.tril(L), want, rtol=1e-13, atol=1e-13)
    i = torch.arange(n)
    outside = (i[None] < plan.first[:, None]) & (i[None] < i[:, None])
    assert bool((torch.tril(L)[outside] == 0).all())
    b = torch.randn(n, 2, dtype=torch.float64, generator=torch.Generator().manual_seed(2))
    torch.testing.assert_close((A + torch.diag(damp)) @ gn._cho_solve(b, L), b,
                               rtol=1e-12, atol=1e-12)
    bad = damp.clone()
    bad[50] = -3 * A[50, 50]
    _, info = ev.envelope_cholesky(A, bad, plan)
    assert info == 51
    assert torch.equal(A, _banded(n, 4, dense_rows=(60, 89), isolated=(10, 11, 40)))  # input kept


@pytest.mark.parametrize("block", [1, 3, 8, 32, 200])
def test_envelope_solve_is_the_dense_triangular_solves(block):
    """The block rows' substitutions within the envelope solve (L L^T) x = b as the two
    dense triangular solves do (`_cho_solve`) to rounding: for one, several and no
    right-hand sides, given row-major or as the transpose of rows (the active-set step's
    U.t()), with dense and isolated rows; b is left as it was."""
    if ev.torch_cpu_routines("dtrsm_", "dgemm_", "dpotrf_") is None:
        pytest.skip("this torch's CPU library does not export dtrsm, dgemm and dpotrf")
    # where the routines are there, their own checks must pass (a broken solve would
    # otherwise turn itself off and these comparisons test the dense solves)
    assert ev._torch_blas() is not None and ev._torch_solve() is not None
    n = 90
    A = _banded(n, 4, dense_rows=(60, 89), isolated=(10, 11, 40))
    plan = ev.EnvelopePlan(A != 0, block=block)
    damp = torch.linspace(0.0, 2.0, n, dtype=torch.float64)
    L, info = ev.envelope_cholesky(A, damp, plan)
    assert info == 0
    g = torch.Generator().manual_seed(3)
    for b in (torch.randn(n, 1, generator=g, dtype=torch.float64),
              torch.randn(n, 7, generator=g, dtype=torch.float64),
              torch.randn(5, n, generator=g, dtype=torch.float64).t(),
              torch.zeros(n, 0, dtype=torch.float64)):
        kept = b.clone()
        got = ev.envelope_solve(b, L, plan)
        assert got.shape == b.shape and torch.equal(b, kept)
        want = gn._cho_solve(b, L)
        torch.testing.assert_close(got, want, rtol=1e-12, atol=1e-12)
        torch.testing.assert_close((A + torch.diag(damp)) @ got, b, rtol=1e-10, atol=1e-10)
    # a dense factor of the same matrix (no envelope structure in its layout) is solved alike
    Ld, _ = gn.damped_cholesky(A, damp)
    b = torch.randn(n, 3, generator=g, dtype=torch.float64)
    torch.testing.assert_close(ev.envelope_solve(b, Ld, plan), gn._cho_solve(b, Ld),
                               rtol=1e-12, atol=1e-12)
    # a plan that has solved still pickles (the disk cache and worker processes may carry
    # one), and right-hand sides that require grad take the dense solves, which autograd sees
    import pickle
    assert pickle.loads(pickle.dumps(plan)).blocks == plan.blocks
    bg = b.clone().requires_grad_()
    ev.envelope_solve(bg, L, plan).sum().backward()
    bd = b.clone().requires_grad_()
    gn._cho_solve(bd, L).sum().backward()
    assert torch.equal(bg.grad, bd.grad)


def test_envelope_solve_falls_back_to_the_dense_solves(monkeypatch):
    """In float32, for a factor in torch's own layout (row-major lower), for another size
    than the plan's, with ENVELOPE_SOLVES off, or without the BLAS routines, it is
    `_cho_solve`, to the bit."""
    A = _banded(20, 2)
    plan = ev.EnvelopePlan(A != 0, block=4)
    damp = torch.full((20,), 0.5, dtype=torch.float64)
    b = torch.randn(20, 3, dtype=torch.float64, generator=torch.Generator().manual_seed(4))
    L32, _ = ev.envelope_cholesky(A.float(), damp.float(), plan)
    assert torch.equal(ev.envelope_solve(b.float(), L32, plan), gn._cho_solve(b.float(), L32))
    Lt = torch.linalg.cholesky(A + torch.diag(damp)).contiguous()      # row-major
    assert not Lt.mT.is_contiguous()
    assert torch.equal(ev.envelope_solve(b, Lt, plan), gn._cho_solve(b, Lt))
    other = ev.EnvelopePlan(_banded(21, 2) != 0, block=4)
    L, _ = ev.envelope_cholesky(A, damp, plan)
    assert torch.equal(ev.envelope_solve(b, L, other), gn._cho_solve(b, L))
    calls = []
    monkeypatch.setattr(ev, "_torch_solve", lambda: lambda M, Y, p: calls.append(p))
    ev.envelope_solve(b, L, plan)
    assert calls == [plan]                     # the blocked solves where they apply
    monkeypatch.setattr(ev, "ENVELOPE_SOLVES", False)
    assert torch.equal(ev.envelope_solve(b, L, plan), gn._cho_solve(b, L))
    assert calls == [plan]
    monkeypatch.setattr(ev, "ENVELOPE_SOLVES", True)
    monkeypatch.setattr(ev, "_torch_solve", lambda: None)
    assert torch.equal(ev.envelope_solve(b, L, plan), gn._cho_solve(b, L))


def test_envelope_cholesky_falls_back_to_the_dense_factor(monkeypatch):
    """In float32, or without the BLAS routines, it is `damped_cholesky` of the same matrix."""
    A = _banded(20, 2)
    plan = ev.EnvelopePlan(A != 0, block=4)
    damp = torch.full((20,), 0.5, dtype=torch.float64)
    L32, _ = ev.envelope_cholesky(A.float(), damp.float(), plan)
    assert torch.equal(L32, gn.damped_cholesky(A.float(), damp.float())[0])
    monkeypatch.setattr(ev, "_torch_blas", lambda: None)
    L, info = ev.envelope_cholesky(A, damp, plan)
    assert info == 0 and torch.equal(torch.tril(L), torch.tril(gn.damped_cholesky(A, damp)[0]))


def test_the_lm_in_the_factors_order_takes_the_same_steps(skel):
    """The LM's Jacobian with its columns in the factor's order (`_LSQ.ordered`) is J with
    permuted columns, laid out row-major with `lm_order` its column-major order; its normal
    matrix is P J^T J P^T with every nonzero inside the plan's envelope; and the active-set
    step from it, back in the variables' order (`to_x`), is the dense factorisation's step
    in the variables' own order to rounding."""
    lsq, J, F = _lm_rows(skel)
    J, F = gn._wide(J), F.to(torch.float64)
    o = lsq._ordering()
    perm, n = o["perm"], J.shape[1]
    assert torch.equal(perm.sort().values, torch.arange(n))
    assert torch.equal(lsq.to_x(torch.arange(n)[perm].double()), torch.arange(n).double())
    Jo = lsq.ordered(J)
    assert torch.equal(Jo.to_dense(), J.to_dense()[:, perm])
    r, c = Jo.indices()
    assert bool(((r * n + c).diff() > 0).all())                     # row-major, coalesced
    t = o["t_order"]
    assert bool(((c[t] * J.shape[0] + r[t]).diff() > 0).all())       # column-major
    always = lsq.always_active(F.shape[0])
    act = always | (F > 0)
    JtJ, g = gn._LSQ.masked_normal(J, act, F, lsq.t_order)
    JtJo, go = gn._LSQ.masked_normal(Jo, act, F, lsq.lm_order)
    torch.testing.assert_close(JtJo, JtJ[perm[:, None], perm], rtol=1e-12, atol=0)
    torch.testing.assert_close(go, g[perm], rtol=1e-12, atol=0)
    i = torch.arange(n)
    outside = (i[None] < o["plan"].first[:, None]) & (i[None] < i[:, None])
    assert bool((JtJo[outside] == 0).all())
    damp = 1e-3 * JtJ.diagonal() + 1e-9

    def model(dx):                      # the active-set step's piecewise-quadratic model
        r = F + torch.sparse.mm(J, dx[:, None])[:, 0]
        return 0.5 * (r * r * (always | (r > 0))).sum() + 0.5 * (damp * dx * dx).sum()

    for sweeps in (1, 20):
        dense = gn._LSQ.active_set_step(J, F, always, JtJ, g, damp, sweeps, order=lsq.t_order)
        env = lsq.to_x(gn._LSQ.active_set_step(Jo, F, always, JtJo, go, damp[perm], sweeps,
                                               order=lsq.lm_order, factor=lsq.factor,
                                               solve=lsq.solve))
        if sweeps == 1:     # the Gauss-Newton step: one factorisation, two triangular solves
            torch.testing.assert_close(env, dense, rtol=0, atol=1e-10 * dense.abs().max())
        else:
            # the sweeps' small updates of a matrix whose condition number is 5e19 move the
            # step by 2e-6 of its largest entry (either way), at the same model value: within
            # 1e-10 of the decrease from m(0) (the triangular solves within the envelope end
            # 4e-8 of m above the dense ones, 1e-11 of the decrease)
            assert float((env - dense).abs().max()) < 1e-4 * float(dense.abs().max())
            drop = float(model(torch.zeros_like(dense)) - model(dense))
            assert abs(float(model(env) - model(dense))) < 1e-10 * drop
    dense_lsq = gn._LSQ(lsq.P, SolverSettings(lm_factor="dense"))
    assert dense_lsq._ordering() is None and dense_lsq.ordered(J) is J
