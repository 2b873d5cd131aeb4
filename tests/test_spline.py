"""Tests for torchgait.spline (modified cubic B-spline with optimized knot spacing)."""

import pytest
import torch

from torchgait.spline import (
    basis,
    durations_to_knots,
    evaluate,
    find_segment,
    segment_sample_times,
    uniform_times,
)

F64 = torch.float64


def random_spline(batch=1, n_seg=5, dim=3, dtype=F64, device="cpu", seed=0, t0=0.0):
    g = torch.Generator().manual_seed(seed)
    durations = 0.05 + 0.3 * torch.rand(batch, n_seg + 4, generator=g, dtype=F64)
    ctrl = torch.randn(batch, dim, n_seg + 3, generator=g, dtype=F64)
    return (
        ctrl.to(device, dtype),
        durations.to(device, dtype),
        durations_to_knots(durations.to(device, dtype), t0),
    )


def cox_de_boor(ctrl, knots, x):
    """Independent reference: plain Cox-de Boor recursion in Python floats.

    The library drops the outermost knots t_{-1}, t_{n_seg+5} of a full B-spline with n_ctrl
    coefficients (they never affect the simulated interval), so pad them back arbitrarily.
    ctrl (n_ctrl,), knots (n_knots,), x float -> q(x).
    """
    k = [knots[0] - 1.0] + list(knots) + [knots[-1] + 1.0]
    n = len(ctrl)
    assert len(k) == n + 4
    # degree-0 bases on half-open intervals, then raise the degree
    N = [1.0 if k[j] <= x < k[j + 1] else 0.0 for j in range(len(k) - 1)]
    for p in range(1, 4):
        N = [
            ((x - k[j]) / (k[j + p] - k[j]) * N[j] if k[j + p] > k[j] else 0.0)
            + (
                (k[j + p + 1] - x) / (k[j + p + 1] - k[j + 1]) * N[j + 1]
                if k[j + p + 1] > k[j + 1]
                else 0.0
            )
            for j in range(len(k) - 1 - p)
        ]
    return sum(c * b for c, b in zip(ctrl, N, strict=True))


def test_knot_convention():
    d = torch.tensor([[0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7]], dtype=F64)
    k = durations_to_knots(d, t0=1.0)
    assert k.shape == (1, 8)
    expected = 1.0 + torch.tensor([0, 0.1, 0.3, 0.6, 1.0, 1.5, 2.1, 2.8], dtype=F64) - 0.3
    torch.testing.assert_close(k, expected[None])
    assert k[0, 2] == 1.0  # t_2 == t0 exactly
    torch.testing.assert_close(torch.diff(k), d)


def test_partition_of_unity():
    _, _, knots = random_spline(batch=4, n_seg=6, seed=1)
    t, seg = segment_sample_times(knots, 7, include_end=True)
    M, dM, ddM = basis(knots, seg, t)
    assert M.shape == dM.shape == ddM.shape == (4, t.shape[1], 4)
    torch.testing.assert_close(M.sum(-1), torch.ones_like(t), atol=1e-12, rtol=0)
    torch.testing.assert_close(dM.sum(-1), torch.zeros_like(t), atol=1e-9, rtol=0)
    torch.testing.assert_close(ddM.sum(-1), torch.zeros_like(t), atol=1e-7, rtol=0)
    assert (M >= -1e-12).all()  # B-spline bases are non-negative


def test_uniform_knots_give_uniform_bspline():
    h = 0.25
    knots = durations_to_knots(torch.full((1, 8), h, dtype=F64), t0=0.5)
    t, seg = segment_sample_times(knots, 9)
    u = (t - knots[0, 2 + seg]) / h
    M, dM, ddM = basis(knots, seg, t)
    ref = (
        torch.stack(
            [(1 - u) ** 3, 3 * u**3 - 6 * u**2 + 4, -3 * u**3 + 3 * u**2 + 3 * u + 1, u**3], dim=-1
        )
        / 6
    )
    dref = torch.stack(
        [-3 * (1 - u) ** 2, 9 * u**2 - 12 * u, -9 * u**2 + 6 * u + 3, 3 * u**2], dim=-1
    ) / (6 * h)
    ddref = torch.stack([6 * (1 - u), 18 * u - 12, -18 * u + 6, 6 * u], dim=-1) / (6 * h * h)
    torch.testing.assert_close(M, ref)
    torch.testing.assert_close(dM, dref)
    torch.testing.assert_close(ddM, ddref)


def test_matches_cox_de_boor():
    ctrl, _, knots = random_spline(batch=2, n_seg=6, dim=2, seed=2, t0=-0.3)
    t, _ = segment_sample_times(knots, 5)
    t = t[:, 1:]  # Cox-de Boor uses half-open intervals; stay off the final instant
    q, _, _ = evaluate(ctrl, knots, t)
    ref = torch.tensor(
        [
            [
                [cox_de_boor(ctrl[b, d].tolist(), knots[b].tolist(), x) for d in range(2)]
                for x in t[b].tolist()
            ]
            for b in range(2)
        ],
        dtype=F64,
    )
    torch.testing.assert_close(q, ref, atol=1e-12, rtol=1e-12)


def test_matches_scipy_bspline():
    interpolate = pytest.importorskip("scipy.interpolate")
    ctrl, _, knots = random_spline(n_seg=7, dim=1, seed=3)
    t, seg = segment_sample_times(knots, 6, include_end=True)
    q, qd, qdd = evaluate(ctrl, knots, t, seg)
    k = knots[0].tolist()
    spl = interpolate.BSpline([k[0] - 1] + k + [k[-1] + 1], ctrl[0, 0].numpy(), 3)
    x = t[0].numpy()
    for ours, nu in ((q, 0), (qd, 1), (qdd, 2)):
        torch.testing.assert_close(
            ours[0, :, 0], torch.from_numpy(spl(x, nu)), atol=1e-10, rtol=1e-10
        )


def test_c2_continuity_at_interior_knots():
    ctrl, _, knots = random_spline(batch=2, n_seg=6, seed=4)
    n_seg = 6
    t = knots[:, 3 : n_seg + 2]  # interior knots t_3 .. t_{n_seg+1}
    left = torch.arange(n_seg - 1)
    for a, b in zip(
        evaluate(ctrl, knots, t, left), evaluate(ctrl, knots, t, left + 1), strict=True
    ):
        scale = b.abs().max()
        assert (a - b).abs().max() <= 1e-9 * scale


def test_derivatives_match_finite_differences():
    ctrl, _, knots = random_spline(batch=2, n_seg=5, seed=5)
    t, seg = segment_sample_times(knots, 4)
    width = knots[:, 3:8] - knots[:, 2:7]
    t = t + 0.5 * width.repeat_interleave(4, dim=1) / 4  # mid-sample, away from knots
    h = 1e-5
    qp, qdp, _ = evaluate(ctrl, knots, t + h, seg)
    qm, qdm, _ = evaluate(ctrl, knots, t - h, seg)
    _, qd, qdd = evaluate(ctrl, knots, t, seg)
    for fd, exact in (((qp - qm) / (2 * h), qd), ((qdp - qdm) / (2 * h), qdd)):
        assert (fd - exact).abs().max() / exact.abs().max() < 1e-6


def test_gradcheck_ctrl_and_durations():
    ctrl, durations, _ = random_spline(batch=2, n_seg=2, dim=2, seed=6)
    ctrl.requires_grad_(True)
    durations.requires_grad_(True)

    def f(ctrl, durations):
        # samples move with the knots (Eq. 40), so this also exercises d/dknots through t
        knots = durations_to_knots(durations, t0=0.2)
        t, seg = segment_sample_times(knots, 3, include_end=True)
        return evaluate(ctrl, knots, t, seg)

    assert torch.autograd.gradcheck(f, (ctrl, durations))

    def g(ctrl, durations):  # fixed times, segment found by searchsorted
        knots = durations_to_knots(durations)
        return evaluate(ctrl, knots, t_fixed)

    t_fixed = torch.tensor([[0.05, 0.2, 0.4]], dtype=F64)  # both segments, off the knots
    assert (
        find_segment(durations_to_knots(durations.detach()), t_fixed) == torch.tensor([0, 0, 1])
    ).all()
    assert torch.autograd.gradcheck(g, (ctrl, durations))


def test_batch_matches_separate_evaluations():
    ctrl, _, knots = random_spline(batch=3, n_seg=4, seed=7)
    t, seg = segment_sample_times(knots, 5, include_end=True)
    batched = evaluate(ctrl, knots, t, seg)
    for b in range(3):
        single = evaluate(ctrl[b : b + 1], knots[b : b + 1], t[b : b + 1], seg)
        for x, y in zip(batched, single, strict=True):
            torch.testing.assert_close(x[b : b + 1], y, atol=0, rtol=0)


def test_shared_knots_broadcast():
    ctrl, _, knots = random_spline(batch=3, n_seg=4, seed=8)
    t, _ = segment_sample_times(knots[:1], 3)
    q, _, _ = evaluate(ctrl, knots[:1], t)
    assert q.shape == (3, t.shape[1], 3)
    torch.testing.assert_close(q[2:], evaluate(ctrl[2:], knots[:1], t)[0])


def test_float32_matches_float64():
    ctrl, durations, knots = random_spline(batch=3, n_seg=5, seed=9, t0=0.7)
    t, seg = segment_sample_times(knots, 6, include_end=True)
    ref = evaluate(ctrl, knots, t, seg)
    knots32 = durations_to_knots(durations.float(), t0=0.7)
    t32, _ = segment_sample_times(knots32, 6, include_end=True)
    out = evaluate(ctrl.float(), knots32, t32)  # also exercises searchsorted in float32
    for x, y in zip(out, ref, strict=True):
        assert x.dtype == torch.float32
        assert (x.double() - y).abs().max() <= 1e-5 * y.abs().max()


def test_sample_times_lie_in_their_segments():
    _, _, knots = random_spline(batch=2, n_seg=5, seed=10)
    t, seg = segment_sample_times(knots, 4, include_end=True)
    assert t.shape == (2, 21) and seg.shape == (21,) and seg.dtype == torch.long
    assert seg[-1] == 4 and (t[:, -1] == knots[:, 7]).all()
    assert (t >= knots[:, 2 + seg]).all() and (t <= knots[:, 3 + seg]).all()
    assert (t[:, :-1] < knots[:, 3 + seg[:-1]]).all()
    torch.testing.assert_close(t[:, :-1:4], knots[:, 2:7])
    assert (torch.diff(t) > 0).all()


def test_segment_none_equals_explicit_segment():
    ctrl, _, knots = random_spline(batch=2, n_seg=5, seed=11)
    t, seg = segment_sample_times(knots, 3, include_end=True)
    assert (find_segment(knots, t) == seg).all()
    for x, y in zip(evaluate(ctrl, knots, t), evaluate(ctrl, knots, t, seg), strict=True):
        torch.testing.assert_close(x, y, atol=0, rtol=0)
    # times just outside the ends (within 1e-9 s) are clamped to the end segments
    t_edge = torch.stack([knots[:, 2] - 5e-10, knots[:, 7] + 5e-10], dim=1)
    assert find_segment(knots, t_edge).tolist() == [[0, 4], [0, 4]]


def test_uniform_times():
    _, _, knots = random_spline(n_seg=4, seed=12, t0=0.3)
    t = uniform_times(knots[0], 100.0)
    start, end = knots[0, 2], knots[0, 6]
    assert t.shape == (round(float(end - start) * 100) + 1,)
    assert t[0] == start and torch.isclose(t[-1], end, rtol=0, atol=1e-15)
    torch.testing.assert_close(
        torch.diff(t), torch.full_like(t[1:], float(end - start) / (len(t) - 1))
    )
    q, _, _ = evaluate(torch.randn(1, 2, 7, dtype=F64), knots, t[None])
    assert q.shape == (1, len(t), 2)


def test_bad_inputs_raise():
    ctrl, durations, knots = random_spline(n_seg=5)
    t, seg = segment_sample_times(knots, 2)
    with pytest.raises(ValueError, match=r"n_ctrl=7 but knots imply n_seg\+3=8"):
        evaluate(ctrl[..., :-1], knots, t)
    bad = durations.clone()
    bad[0, 3] = 0.0
    with pytest.raises(ValueError, match="durations must be positive"):
        durations_to_knots(bad)
    with pytest.raises(ValueError, match="durations must have shape"):
        durations_to_knots(durations[:, :4])
    with pytest.raises(ValueError, match="strictly increasing"):
        evaluate(ctrl, knots.flip(-1), t)
    with pytest.raises(ValueError, match="outside the simulated interval"):
        evaluate(ctrl, knots, t + 10.0)
    with pytest.raises(ValueError, match="outside the simulated interval"):
        evaluate(ctrl, knots, t - 1e-6)
    with pytest.raises(ValueError, match=r"segment indices must lie in \[0, n_seg-1\]"):
        evaluate(ctrl, knots, t, seg + 1)
    with pytest.raises(ValueError, match="segment must be a torch.long"):
        basis(knots, seg.float(), t)
    with pytest.raises(ValueError, match=r"ctrl must have shape \(B, D, n_ctrl\)"):
        evaluate(ctrl[0], knots, t)
    with pytest.raises(ValueError, match="must match knots"):
        evaluate(ctrl.float(), knots, t)
    with pytest.raises(ValueError, match="batch sizes do not broadcast"):
        evaluate(ctrl.expand(2, -1, -1), knots.expand(3, -1), t)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="CUDA not available")
def test_cuda_matches_cpu():
    ctrl, durations, knots = random_spline(batch=3, n_seg=5, seed=13)
    t, seg = segment_sample_times(knots, 4, include_end=True)
    ref = evaluate(ctrl, knots, t, seg)
    for dtype, tol in ((F64, 1e-12), (torch.float32, 1e-5)):
        c, d = (
            ctrl.cuda().to(dtype).requires_grad_(True),
            durations.cuda().to(dtype).requires_grad_(True),
        )
        k = durations_to_knots(d)
        tc, sc = segment_sample_times(k, 4, include_end=True)
        assert sc.device.type == "cuda"
        out = evaluate(c, k, tc)
        for x, y in zip(out, ref, strict=True):
            assert x.device.type == "cuda" and x.dtype == dtype
            assert (x.double().cpu() - y).abs().max() <= tol * y.abs().max()
        sum(o.square().sum() for o in out).backward()
        assert torch.isfinite(c.grad).all() and torch.isfinite(d.grad).all()
