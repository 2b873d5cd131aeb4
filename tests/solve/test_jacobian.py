"""solve/jacobian.py: the scoped Meta kernels of the zero tangents' binary ops."""

import sys

import pytest
import torch
import torch.autograd.forward_ad as fwAD

from torchgait.gait.guess import initial_guess
from torchgait.model import load_skeleton
from torchgait.solve import jacobian
from torchgait.solve.jacobian import binary_meta, compressed_jacobian, fast_zero_tangents

from .test_solver import small_problem

OPS = {"add": torch.add, "sub": torch.sub, "mul": torch.mul, "div": torch.div}

# operands: float64 / float32 / int64 / bool tensors, 0-dim tensors and Python numbers,
# shapes that broadcast either way
OPERANDS = [
    torch.ones(2, 3, dtype=torch.float64),
    torch.ones(1, 3, dtype=torch.float32),
    torch.ones(3, dtype=torch.int64),
    torch.ones(2, 1, dtype=torch.bool),
    torch.tensor(2.0, dtype=torch.float64),
    torch.tensor(2.0, dtype=torch.float32),
    torch.tensor(3),
    2.5,
    3,
]


@pytest.mark.parametrize("op", sorted(OPS))
def test_binary_meta_is_what_torch_references_give(op):
    """binary_meta gives the shape and dtype of torch's reference implementation (the Meta
    kernel it stands in for) for every pair of operands, mixed dtypes, 0-dim tensors and
    Python numbers included."""
    ref = getattr(torch._refs, op)
    meta = [t.to("meta") if isinstance(t, torch.Tensor) else t for t in OPERANDS]
    for am in meta:
        for bm in meta:
            if not any(isinstance(t, torch.Tensor) for t in (am, bm)):
                continue
            if op == "sub" and torch.bool in (getattr(am, "dtype", None),
                                              getattr(bm, "dtype", None)):
                continue                                   # not defined for bools
            want = ref(am, bm)
            got = binary_meta(am, bm, true_division=op == "div")
            assert (got.shape, got.dtype, got.device) == (want.shape, want.dtype,
                                                          want.device), (op, am, bm)


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
@pytest.mark.parametrize("op", sorted(OPS))
def test_forward_mode_with_a_constant_is_the_same_inside_the_scope(op, dtype):
    """A binary op between a dual tensor and a constant (a tensor of each kind, a 0-dim
    tensor, a Python number; on either side) gives the same primal and tangent, dtype and
    shape with the scoped kernels as without them."""
    g = torch.Generator().manual_seed(0)
    x = torch.rand(2, 3, generator=g, dtype=torch.float64).to(dtype) + 0.5
    v = torch.randn(2, 3, generator=g, dtype=torch.float64).to(dtype)

    def run():
        out = []
        with fwAD.dual_level():
            d = fwAD.make_dual(x, v)
            for c in OPERANDS:
                if isinstance(c, torch.Tensor) and c.dtype == torch.bool and op == "sub":
                    c = c.to(dtype)
                for left in (True, False):
                    y = OPS[op](d, c) if left else OPS[op](c, d)
                    p, t = fwAD.unpack_dual(y)
                    out.append((p.clone(), t.clone()))
        return out

    plain = run()
    with fast_zero_tangents():
        fast = run()
    for (p0, t0), (p1, t1) in zip(plain, fast, strict=True):
        assert p0.dtype == p1.dtype and t0.dtype == t1.dtype
        torch.testing.assert_close(p1, p0, rtol=0, atol=0)
        torch.testing.assert_close(t1, t0, rtol=0, atol=0)


def _reference_calls(fn) -> int:
    """How many Python functions of torch._refs run during fn()."""
    count = 0

    def hook(frame, event, arg):
        nonlocal count
        if event == "call" and "_refs" in frame.f_code.co_filename:
            count += 1

    sys.setprofile(hook)
    try:
        fn()
    finally:
        sys.setprofile(None)
    return count


def test_a_jacobian_runs_no_python_reference_and_gives_the_same_values(monkeypatch):
    """One compressed Jacobian of a gait problem calls none of torch's Python references
    (the cost this module avoids; with the scoped kernels turned off it calls them), and
    its values are those of the unscoped computation, bit for bit."""
    P = small_problem(load_skeleton(), slopes=(0.0, 0.15))
    x = initial_guess(P)
    seeds = torch.randn(7, x.shape[1], generator=torch.Generator().manual_seed(1),
                        dtype=torch.float64)

    def outer(ev):
        return torch.cat([v for v in ev.residuals.values()], 1)

    out = {}
    for fast in (True, False):
        monkeypatch.setattr(jacobian, "FAST_ZERO_TANGENTS", fast)
        compressed_jacobian(P, x, seeds, outer)          # lazy initialisation first
        res = []
        calls = _reference_calls(lambda res=res: res.append(
            compressed_jacobian(P, x, seeds, outer)))
        out[fast] = (calls, res[0])
    assert out[True][0] == 0
    assert out[False][0] > 0
    for a, b in zip(out[True][1], out[False][1], strict=True):
        assert torch.equal(a, b)


def test_the_scoped_kernels_are_gone_after_the_block():
    """After the block (and after an error inside it), the Meta kernel of mul is torch's
    own again; two scopes that end out of order (two threads' Jacobians) keep the plain
    kernel until the last one ends."""
    a = torch.ones(2, 3, device="meta")
    with pytest.raises(RuntimeError, match="inside"):
        with fast_zero_tangents():
            assert _reference_calls(lambda: torch.mul(a, a)) == 0
            raise RuntimeError("inside")
    assert _reference_calls(lambda: torch.mul(a, a)) > 0
    first, second = fast_zero_tangents(), fast_zero_tangents()
    first.__enter__()
    second.__enter__()
    first.__exit__(None, None, None)
    assert _reference_calls(lambda: torch.mul(a, a)) == 0
    second.__exit__(None, None, None)
    assert _reference_calls(lambda: torch.mul(a, a)) > 0


@pytest.mark.parametrize("static_ends", ["exact", "constraint"])
@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_sample_tangents_equal_functorch_forward_mode(static_ends, dtype):
    """The written-out forward mode of the samples (control points by the basis matrix,
    knot gaps through the knots, the times and the basis functions) gives functorch's
    vmapped jvp of problem.sample_state, for two variants of different slopes and variable
    scalings, along seeds that mix control points and knot gaps."""
    from dataclasses import replace

    from .test_solver import SMALL

    skel = load_skeleton(dtype=dtype)
    P = small_problem(skel, slopes=(0.0, 0.2),
                      settings=replace(SMALL, static_ends=static_ends))
    P.lever = P.lever * torch.tensor([[1.0], [1.7]], dtype=dtype)   # distinct variants
    g = torch.Generator().manual_seed(3)
    x = (initial_guess(P) + 0.05 * torch.randn(P.B, P.n_var, generator=g,
                                               dtype=torch.float64).to(dtype))
    seeds = torch.randn(6, P.n_var, generator=g, dtype=torch.float64).to(dtype)
    want_state, want = torch.func.vmap(
        lambda v: torch.func.jvp(P.sample_state, (x,), (v.expand_as(x),)),
        out_dims=(None, 0))(seeds)
    state, got = jacobian.sample_tangents(P, x, seeds)
    tol = dict(rtol=1e-12, atol=1e-12) if dtype == torch.float64 else dict(rtol=1e-5,
                                                                          atol=1e-5)
    for a, b in zip(state, want_state, strict=True):
        assert torch.equal(a, b)
    for a, b in zip(got, want, strict=True):
        assert a.shape == b.shape and a.dtype == dtype
        torch.testing.assert_close(a, b, rtol=tol["rtol"],
                                   atol=tol["atol"] * float(b.abs().max()))


def test_sample_tangents_of_a_batch_are_each_variant_alone_bit_for_bit():
    """A variant's sample tangents do not depend on the batch it is formed in (the solver's
    batched-equals-alone guarantee rests on it): equal bit for bit to the variant alone."""
    P = small_problem(load_skeleton(), slopes=(0.0, 0.15, 0.3))
    g = torch.Generator().manual_seed(5)
    x = initial_guess(P) + 0.01 * torch.randn(P.B, P.n_var, generator=g, dtype=torch.float64)
    seeds = torch.randn(7, P.n_var, generator=g, dtype=torch.float64)
    _, both = jacobian.sample_tangents(P, x, seeds)
    for b in range(P.B):
        _, alone = jacobian.sample_tangents(P.select([b]), x[b:b + 1], seeds)
        for a, c in zip(both, alone, strict=True):
            assert torch.equal(a[:, b], c[:, 0])


def test_a_jacobian_given_the_body_at_its_point_is_the_same_bit_for_bit():
    """The LM's Jacobian can take the body (kinematics and dynamics) from an evaluation at
    the same point, the accepted trial's (`_LSQ.trial`, `sparse_jacobian(primal=...)`): the
    values are those it finds by itself, for a batch in chunks (JACOBIAN_CHUNK) from
    variants evaluated in another batch, and a chunk lacking one variant's body computes
    them all."""
    import importlib

    from torchgait.gait.problem import take_variants
    from torchgait.solve.gauss_newton import _LSQ
    from torchgait.solve.penalty import SolverSettings

    gn = importlib.import_module("torchgait.solve.gauss_newton")
    slopes = (0.0, 0.05, 0.1, 0.15, 0.2, 0.25)
    P = small_problem(load_skeleton(), slopes=slopes)
    g = torch.Generator().manual_seed(2)
    x = initial_guess(P) + 0.01 * torch.randn(P.B, P.n_var, generator=g, dtype=torch.float64)
    lsq = _LSQ(P, SolverSettings())
    _, r, _ = lsq.merit.violation_at(x, torch.ones(P.B, dtype=torch.bool))
    lam, rho = 0.1 * torch.ones_like(r), torch.full((P.B,), 10.0, dtype=x.dtype)
    F0, J0 = lsq.sparse_jacobian(P, x, lam, rho, clamp=False)
    Ft, rt, ev = lsq.trial(P, x, lam, rho, clamp=False)
    assert torch.equal(Ft, F0) and torch.equal(rt, lsq.merit.residuals(P.evaluate(x)))
    per = [tuple(take_variants(p, [b]) for p in (ev.body, ev.kin)) for b in range(P.B)]
    assert gn.JACOBIAN_CHUNK < P.B
    calls = []
    # the chunks' sub-problems are new objects: count the body's calls through the class
    orig = type(P).body
    for primal, computed in ((per, 0), (per[:5] + [None], 1)):
        type(P).body = lambda self, *a, **k: (calls.append(1), orig(self, *a, **k))[1]
        try:
            calls.clear()
            F1, J1 = lsq.sparse_jacobian(P, x, lam, rho, clamp=False, primal=primal)
        finally:
            type(P).body = orig
        assert len(calls) == computed     # once for the chunk of variants 4 and 5
        assert torch.equal(F1, F0)
        for a, b in zip(J1, J0, strict=True):
            assert torch.equal(a.values(), b.values())


def test_the_jacobians_primals_get_storage_of_their_own_and_the_same_values(monkeypatch):
    """The pointwise Jacobian hands functorch's jvp primals that own their storage (a view
    of a larger one costs a zero tangent of that whole storage per seed): `_own_storage`
    copies a view, keeps a tensor that holds its storage, and the Jacobian's values are the
    same to the bit either way."""
    from torchgait.solve.gauss_newton import _LSQ
    from torchgait.solve.penalty import SolverSettings

    whole = torch.arange(24.0).view(2, 4, 3)
    assert jacobian._own_storage(whole) is whole and jacobian._own_storage(None) is None
    for view in (whole[:, :, 1], whole[1:], whole.transpose(0, 1)):
        own = jacobian._own_storage(view)
        assert torch.equal(own, view) and own.is_contiguous()
        assert own.untyped_storage().nbytes() == own.numel() * own.element_size()
    P = small_problem(load_skeleton(), slopes=(0.0, 0.2))
    x = initial_guess(P)
    lsq = _LSQ(P, SolverSettings())
    _, r, _ = lsq.merit.violation_at(x, torch.ones(P.B, dtype=torch.bool))
    lam, rho = 0.1 * torch.ones_like(r), torch.full((P.B,), 10.0, dtype=x.dtype)
    ev = P.evaluate(x)
    assert ev.body.pelvis.untyped_storage().nbytes() > ev.body.pelvis.numel() * 8  # a view
    seen = []
    real = torch.func.jvp

    def spy(f, primals, tangents, *a, **k):
        seen.extend(t.untyped_storage().nbytes() == t.numel() * t.element_size()
                    for t in (*primals[:3], *primals[5]) if t is not None)
        return real(f, primals, tangents, *a, **k)

    monkeypatch.setattr(torch.func, "jvp", spy)
    F0, J0 = lsq.sparse_jacobian(P, x, lam, rho, clamp=False, primal=[(ev.body, ev.kin)])
    assert seen and all(seen)
    monkeypatch.setattr(jacobian, "_own_storage", lambda t: t)
    F1, J1 = lsq.sparse_jacobian(P, x, lam, rho, clamp=False, primal=[(ev.body, ev.kin)])
    assert torch.equal(F0, F1)
    for a, b in zip(J0, J1, strict=True):
        assert torch.equal(a.values(), b.values())


def _lsq_at_a_random_point(seed: int):
    """The one-step walk on two slopes near its guess, its LM least squares there, and
    random multipliers: (P, x, lsq, r, lam, rho)."""
    from torchgait.solve.gauss_newton import _LSQ
    from torchgait.solve.penalty import SolverSettings

    P = small_problem(load_skeleton(), slopes=(0.0, 0.2))
    g = torch.Generator().manual_seed(seed)
    x = initial_guess(P) + 0.01 * torch.randn(P.B, P.n_var, generator=g, dtype=torch.float64)
    lsq = _LSQ(P, SolverSettings())
    _, r, _ = lsq.merit.violation_at(x, torch.ones(P.B, dtype=torch.bool))
    lam = torch.randn(r.shape, generator=g, dtype=torch.float64)
    rho = torch.tensor([10.0, 3.0], dtype=torch.float64)
    return P, x, lsq, r, lam, rho


@pytest.mark.parametrize("clamp", [False, True])
def test_the_jacobian_from_the_raw_rows_is_the_forward_mode_through_the_residual(clamp):
    """The LM forms the compressed Jacobian of F's raw rows (`_LSQ.raw_blocks`: the cost rows,
    the constraint residuals before their scaling) and scales the constraint rows' entries
    afterwards (1 / tolerance, sqrt(rho), the clamp's 0 / 1): the same F, and the same
    entries to the bit, as the forward mode through `residual_of` gives, for the unclamped
    and the clamped rows (multipliers that put some inequality rows on either side of their
    clamp), the dense `jacobian` and the sparse one alike."""
    from torchgait.solve.jacobian import compressed_jacobian
    from torchgait.solve.penalty import SolverSettings

    P, x, lsq, r, lam, rho = _lsq_at_a_random_point(7)
    F, Js = lsq.sparse_jacobian(P, x, lam, rho, clamp=clamp)
    n = x.shape[1]
    seeds = torch.zeros(lsq.n_colors, n, dtype=x.dtype)
    seeds[lsq.colors, torch.arange(n)] = 1.0
    F0, Jc0 = compressed_jacobian(P, x, seeds,
                                  lambda ev: lsq.residual_of(P, ev, lam, rho, clamp),
                                  SolverSettings().lm_jacobian)
    assert torch.equal(F, F0)
    want = Jc0[lsq.colors[lsq.nz_cols], :, lsq.nz_rows]
    for b in range(P.B):
        assert torch.equal(Js[b].values(), want[:, b])
    F1, J = lsq.jacobian(P, x, lam, rho, clamp)
    assert torch.equal(F1, F0)
    assert torch.equal(J, Jc0[lsq.colors].permute(1, 2, 0) * lsq.pattern.to(x.dtype)[None])
    if clamp:       # some inequality rows on each side of the clamp
        shifted = r + lam / rho[:, None]
        ineq = ~lsq.merit.eq
        assert bool((shifted[:, ineq] > 0).any()) and bool((shifted[:, ineq] < 0).any())


@pytest.mark.parametrize("clamp", [False, True])
def test_the_weighted_rows_jacobian_is_the_forward_mode_through_the_weighted_residual(clamp):
    """With the constraint rows weighted (w, as `solver.lm_row_scale` gives them in a solve
    without a cost), the sparse Jacobian is the forward mode through `residual_of(..., w=w)`
    and F is that residual, to the bit; and a Jacobian formed with weights 1 and weighted
    afterwards (`_weighted_rows`, the solver's first Jacobian of a variant) is the same."""
    from torchgait.solve.gauss_newton import _weighted_rows, row_weights
    from torchgait.solve.jacobian import compressed_jacobian
    from torchgait.solve.penalty import SolverSettings

    P, x, lsq, r, lam, rho = _lsq_at_a_random_point(3)
    F1, J1 = lsq.sparse_jacobian(P, x, lam, rho, clamp=clamp, w=torch.ones_like(r))
    nc = F1.shape[1] - r.shape[1]
    w = torch.stack([row_weights(J1[b], float(rho[b]), nc, 1e3) for b in range(P.B)])
    assert bool((w < 1).any()) and bool((w == 1).any())
    F, Js = lsq.sparse_jacobian(P, x, lam, rho, clamp=clamp, w=w)
    n = x.shape[1]
    seeds = torch.zeros(lsq.n_colors, n, dtype=x.dtype)
    seeds[lsq.colors, torch.arange(n)] = 1.0
    F0, Jc0 = compressed_jacobian(P, x, seeds,
                                  lambda ev: lsq.residual_of(P, ev, lam, rho, clamp, w=w),
                                  SolverSettings().lm_jacobian)
    assert torch.equal(F, F0)
    assert torch.equal(F, lsq.residual(P, x, lam, rho, clamp, w=w))
    want = Jc0[lsq.colors[lsq.nz_cols], :, lsq.nz_rows]
    for b in range(P.B):
        assert torch.equal(Js[b].values(), want[:, b])
        Fb, Jb = _weighted_rows(F1[b], J1[b], w[b])
        assert torch.equal(Fb, F[b]) and torch.equal(Jb.values(), Js[b].values())
        assert torch.equal(Jb.indices(), Js[b].indices())
