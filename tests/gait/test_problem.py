"""GaitProblem: packing, batching, dtypes, gradients, static ends and evaluate_at."""

import math
from dataclasses import replace

import pytest
import torch
import torch.nn.functional as F

from torchgait.dynamics import slope_gravity, trunk_tilt
from torchgait.gait.guess import initial_guess
from torchgait.gait.problem import GaitProblem, ProblemSettings
from torchgait.gait.stepping import make_plan, walk_stages
from torchgait.model import Anthropometry, load_skeleton, scale_skeleton

F64 = torch.float64
SMALL = ProblemSettings(segments_per_stage=2, samples_per_segment=1)
SLOPES = (0.0, 0.15, 0.3)
# families defined at every instant (not only at the ends or per stage)
INSTANT_FAMILIES = ("zmp", "fca", "joint_limits", "yaw", "friction", "contact_slip",
                    "contact_height", "swing_clearance")


def make_problem(skel, slopes=SLOPES, settings=SMALL, dtype=F64, **kw):
    args = dict(x_init=[-0.5, 0.0, 0.0], x_final=[-0.5, 0.0, 0.0], mu=0.45, d_min=0.1, y_max=0.01)
    args.update(kw)
    return GaitProblem(skel, make_plan(walk_stages(1)), slope_gravity(list(slopes), dtype=dtype),
                       settings=settings, **args)


@pytest.fixture(scope="module")
def skel():
    return load_skeleton(dtype=F64)


@pytest.fixture(scope="module")
def problem(skel):
    # per-variant settings differ too, so that select() has something to get wrong
    return make_problem(skel, mu=[0.45, 0.6, 0.8], y_max=[0.01, 0.5, 2.0],
                        x_final=[[-0.5, 0.0, 0.0], [-0.45, 0.01, 0.0], [-0.55, -0.01, 0.0]])


@pytest.fixture(scope="module")
def x_guess(problem):
    gen = torch.Generator().manual_seed(0)
    x = initial_guess(problem)
    return x + 0.01 * torch.randn(x.shape, dtype=F64, generator=gen)


def random_x(problem, scale=1.0, seed=1):
    gen = torch.Generator().manual_seed(seed)
    return scale * torch.randn(problem.B, problem.n_var, dtype=F64, generator=gen)


def test_sizes(problem):
    # walk_stages(1): 3 stages x 2 segments, 9 control points, 5 free with exact static ends
    assert (problem.B, problem.G, problem.n_seg, problem.n_ctrl, problem.n_free) == (3, 3, 6, 9, 5)
    assert problem.n_var == 31 * 5 + 3 + 4
    assert problem.N == 7
    assert problem.sample_stage.tolist() == [0, 0, 1, 1, 2, 2, 2]


# ---------------------------------------------------------------- pack / unpack

@pytest.mark.parametrize("static_ends", ["exact", "constraint"])
@pytest.mark.parametrize("dof_scale", ["lever", "none"])
def test_unpack_pack_round_trip(skel, static_ends, dof_scale):
    s = ProblemSettings(segments_per_stage=2, samples_per_segment=1, static_ends=static_ends,
                        dof_scale=dof_scale)
    P = make_problem(skel, settings=s)
    x = random_x(P, 3.0)
    ctrl, d_stage, d_outer = P.unpack(x)
    assert ctrl.shape == (3, 31, P.n_ctrl) and d_stage.shape == (3, 3) and d_outer.shape == (3, 4)
    x2 = P.pack(ctrl, d_stage, d_outer)
    assert x2.shape == x.shape
    assert float((x2 - x).abs().max()) < 1e-10
    if static_ends == "exact":
        assert torch.equal(ctrl[..., 0], ctrl[..., 2]) and torch.equal(ctrl[..., -1], ctrl[..., -3])


def test_durations_bounded_by_construction(problem):
    x = random_x(problem)
    nc = problem.D * problem.n_free
    x[:, nc:] = torch.tensor([-1e4, -50.0, -1.0, 0.0, -1e300, -30.0, 20.0], dtype=F64)
    _, d_stage, d_outer = problem.unpack(x)
    d_min = problem.d_min[:, None]
    assert (d_stage >= d_min).all()
    assert (d_outer >= d_min / 2).all()
    assert torch.equal(d_stage[:, 0], problem.d_min)
    ev = problem.evaluate(x)
    assert (ev.residuals["duration"] <= 0).all()
    assert all(torch.isfinite(r).all() for r in ev.residuals.values())
    # and the softplus map: d = d_min + softplus(z)
    assert torch.allclose(d_stage[:, 2] - problem.d_min, F.softplus(torch.tensor(-1.0, dtype=F64)).expand(3))


def test_pack_then_unpack_returns_the_durations(problem, x_guess):
    ctrl, d_stage, d_outer = problem.unpack(x_guess)
    x = problem.pack(ctrl, d_stage + 0.25, d_outer)
    _, d2, _ = problem.unpack(x)
    assert torch.allclose(d2, d_stage + 0.25, atol=1e-12)


# ---------------------------------------------------------------- batching

def test_batched_evaluate_equals_single_variant_problems(problem, x_guess):
    ev = problem.evaluate(x_guess)
    for b in range(problem.B):
        sub = problem.select([b])
        assert sub.B == 1
        e1 = sub.evaluate(x_guess[b:b + 1])
        assert set(e1.residuals) == set(ev.residuals)
        for k, r in ev.residuals.items():
            assert e1.residuals[k].shape == (1, r.shape[1])
            assert float((e1.residuals[k][0] - r[b]).abs().max()) <= 1e-12, (b, k)
        for k, c in ev.cost.items():
            assert float(e1.cost[k][0]) == pytest.approx(float(c[b]), abs=1e-12, rel=1e-12)
        assert float((e1.zmp[0] - ev.zmp[b]).abs().max()) <= 1e-12


def _fields(ev):
    """Every tensor of an Evaluation (its kin, body, residuals and cost too), by name."""
    from dataclasses import fields, is_dataclass

    out = {}

    def walk(name, v):
        if isinstance(v, torch.Tensor):
            out[name] = v
        elif isinstance(v, dict):
            for k, u in v.items():
                walk(f"{name}.{k}", u)
        elif isinstance(v, tuple):
            for k, u in zip(v._fields, v, strict=True):
                walk(f"{name}.{k}", u)
        elif is_dataclass(v):
            for f in fields(v):
                walk(f"{name}.{f.name}", getattr(v, f.name))
        else:
            assert v is None, name
    walk("ev", ev)
    return out


def test_take_evaluation_is_the_sub_problems_evaluation_to_the_bit(problem, x_guess):
    """What the LM solver's result and the descent's tangent steps take instead of an
    evaluation of their own: the rows of a batch's evaluation are the evaluation of those
    variants alone, to the bit (the evaluation is pointwise per variant), but for the
    reported trunk tilt, whose atan2 rounds by the batch's size (neither reads it), and the
    rows of one variant each cat back to the batch's."""
    from torchgait.gait.problem import cat_evaluations, take_evaluation

    ev = problem.evaluate(x_guess)
    whole = _fields(ev)
    assert len(whole) > 40
    for idx in ([1], [0, 2], [2, 0]):
        alone = _fields(problem.select(idx).evaluate(x_guess[idx]))
        taken = _fields(take_evaluation(ev, idx))
        assert alone.keys() == taken.keys() == whole.keys()
        for k in alone:
            if k == "ev.tilt":
                torch.testing.assert_close(taken[k], alone[k], rtol=1e-15, atol=1e-16)
            else:
                assert torch.equal(taken[k], alone[k]), (idx, k)
    back = _fields(cat_evaluations([take_evaluation(ev, [b]) for b in range(problem.B)]))
    assert all(torch.equal(back[k], whole[k]) for k in whole)


def test_variants_see_their_own_slope(problem, x_guess):
    # same motion, different gravity: friction and ZMP residuals differ, kinematics do not
    x = x_guess[:1].expand(3, -1)
    ev = problem.evaluate(x)
    assert torch.equal(ev.q[0], ev.q[2])
    assert float((ev.zmp[0] - ev.zmp[2]).abs().max()) > 1e-3


def test_select_of_a_mixed_stature_batch_keeps_the_design_vector_meaning(skel):
    bodies = scale_skeleton(skel, [Anthropometry(stature=s) for s in (1.6, 1.75, 1.9)])
    P = make_problem(bodies)
    x = initial_guess(P)
    ev = P.evaluate(x)
    for b in range(3):
        e1 = P.select([b]).evaluate(x[b:b + 1])
        for k, r in ev.residuals.items():
            assert float((e1.residuals[k][0] - r[b]).abs().max()) <= 1e-12, (b, k)


# ---------------------------------------------------------------- dtypes

def test_float32_matches_float64(skel, problem, x_guess):
    P32 = make_problem(skel.to(dtype=torch.float32), dtype=torch.float32,
                       mu=[0.45, 0.6, 0.8], y_max=[0.01, 0.5, 2.0],
                       x_final=[[-0.5, 0.0, 0.0], [-0.45, 0.01, 0.0], [-0.55, -0.01, 0.0]])
    ev32 = P32.evaluate(x_guess.to(torch.float32))
    ev64 = problem.evaluate(x_guess)
    assert ev32.zmp.dtype == torch.float32
    for r in ev32.residuals.values():
        assert r.dtype == torch.float32 and torch.isfinite(r).all()
    err = (ev32.zmp.double() - ev64.zmp).abs().max()
    assert float(err) <= 1e-3 * float(ev64.zmp.abs().max())
    assert float((ev32.residuals["zmp"].double() - ev64.residuals["zmp"]).abs().max()) < 1e-3


# ---------------------------------------------------------------- gradients

def test_gradcheck_of_zmp_and_utp(skel, x_guess):
    P = make_problem(skel, slopes=(0.15,))
    x0 = x_guess[1:2].clone()
    nf = P.n_free
    nc = P.D * nf
    hip = P.skel.dof_index("hip_extension_r")
    tx = P.skel.dof_index("pelvis_tx")
    spine = P.skel.dof_index("spine1_flexion")
    idx = torch.tensor([hip * nf + 2, tx * nf + 1, spine * nf + 3, nc + 1, nc + P.G + 3])
    gen = torch.Generator().manual_seed(5)
    wz = torch.rand(P.evaluate(x0).residuals["zmp"].shape, dtype=F64, generator=gen)

    def f(z):
        x = x0.clone()
        x[:, idx] = z
        ev = P.evaluate(x)
        return (wz * ev.residuals["zmp"]).sum() + 10.0 * ev.cost["utp"].sum()

    z = x0[:, idx].clone().requires_grad_()
    assert torch.autograd.gradcheck(f, (z,), eps=1e-6, atol=1e-6, rtol=1e-4)


def test_utp_top_shoulders_sees_the_thorax_lean_that_spine3_misses(skel):
    """Eq. 27's line from the pelvis centre to spine3 stays vertical under an S-bend of the
    lumbar spine (spine1 flexed forward, spine2 back so that spine3 is straight above the
    pelvis centre) while the thorax above leans; the line to the shoulders' midpoint sees it."""
    P3 = make_problem(skel, slopes=(0.0,))
    Ps = make_problem(skel, slopes=(0.0,), settings=replace(SMALL, utp_top="shoulders"))
    L = {k: float(v) / 100 for k, v in (("L0", 5.63), ("L1", 5.44), ("L2", 6.00), ("L3", 18.13))}
    b = 0.2                                          # spine1 flexion [rad]
    lean = math.asin(-L["L1"] * math.sin(b) / L["L2"])  # the abdomen's (and thorax's) pitch
    q = torch.zeros(1, 1, P3.D, dtype=F64)
    q[..., P3.skel.dof_index("pelvis_tz")] = 1.0
    q[..., P3.skel.dof_index("spine1_flexion")] = b
    q[..., P3.skel.dof_index("spine2_flexion")] = lean - b
    body3, kin = P3.body(q, torch.zeros_like(q), torch.zeros_like(q), full=True)
    bodys = Ps.body(q, torch.zeros_like(q), torch.zeros_like(q))
    g = P3.gravity
    f3, tilt3 = trunk_tilt(body3.pelvis, body3.sp3, g)
    assert float(f3.max()) < 1e-20 and float(tilt3.max()) < 1e-9
    # the shoulders' midpoint is L3 up the thorax's own z axis from spine3
    R_th = kin.frame_rot[:, :, P3.sp3_frames[0]]
    top = body3.sp3 + L["L3"] * R_th[..., :, 2]
    torch.testing.assert_close(bodys.sp3, top, rtol=0, atol=1e-12)
    assert torch.equal(bodys.pelvis, body3.pelvis)
    fs, tilts = trunk_tilt(bodys.pelvis, bodys.sp3, g)
    d = bodys.sp3 - bodys.pelvis
    expected = math.atan2(float(d[..., 0].abs().max()), float(d[..., 2].max()))
    assert float(tilts.max()) == pytest.approx(expected, rel=1e-9)
    assert float(tilts.max()) > 0.05 and float(fs.max()) > 1e-4
    # and the cost the solver sees follows the line
    x = initial_guess(Ps)
    ev3, evs = P3.evaluate(x), Ps.evaluate(x)
    assert not torch.equal(ev3.cost["utp"], evs.cost["utp"])
    for k in ev3.residuals:
        assert torch.equal(ev3.residuals[k], evs.residuals[k])
    with pytest.raises(ValueError, match="utp_top = 'neck'.*'spine3', 'shoulders'"):
        ProblemSettings(utp_top="neck")


@pytest.mark.parametrize("change", [{}, {"inertia_scale": 0.5, "utp_top": "shoulders"}])
def test_body_partials_equal_body_jvp_along_the_unit_tangents(skel, x_guess, change):
    """The closed-form body derivatives that the LM's Jacobian uses equal the written-out
    forward mode along the unit tangents of q, qd and qdd, field by field, on three slopes."""
    P = make_problem(skel, settings=replace(SMALL, **change))
    q, qd, qdd, _, _ = P.sample_state(x_guess)
    D = P.D
    e = torch.eye(D, dtype=F64)[:, None, None, :].expand(D, *q.shape)
    body0, ref = P.body_jvp(q, qd, qdd, (e, None, None), (None, e, None), (None, None, e))
    body1, got = P.body_partials(q, qd, qdd)
    for a, b in zip(body0, body1, strict=True):
        assert torch.equal(a, b)
    for kind_ref, kind_got in zip(ref, got, strict=True):
        for name, r, g in zip(kind_ref._fields, kind_ref, kind_got, strict=True):
            assert (r is None) == (g is None), name
            if r is not None:
                torch.testing.assert_close(g, r, rtol=1e-10, atol=1e-10 * float(r.abs().max()),
                                           msg=name)


# ---------------------------------------------------------------- static ends

@pytest.mark.parametrize("scale", [1.0, 5.0])
def test_static_ends_hold_by_construction(problem, scale):
    ev = problem.evaluate(random_x(problem, scale, seed=7))
    assert float(ev.qd.abs().max()) > 1e-2 and float(ev.qdd.abs().max()) > 1e-2
    assert float(ev.qd[:, [0, -1]].abs().max()) < 1e-10
    assert float(ev.qdd[:, [0, -1]].abs().max()) < 1e-10
    assert float(ev.residuals["static_velocity"].abs().max()) < 1e-10
    assert float(ev.residuals["static_acceleration"].abs().max()) < 1e-10


def test_static_ends_constraint_mode_is_free(skel):
    s = ProblemSettings(segments_per_stage=2, samples_per_segment=1, static_ends="constraint")
    P = make_problem(skel, settings=s)
    assert P.n_free == P.n_ctrl
    ev = P.evaluate(random_x(P))
    assert float(ev.residuals["static_velocity"].abs().max()) > 1e-3


# ---------------------------------------------------------------- evaluate_at

@pytest.mark.parametrize("samples", [1, 2])
def test_evaluate_at_sample_times_reproduces_evaluate(skel, samples, x_guess):
    s = ProblemSettings(segments_per_stage=2, samples_per_segment=samples)
    P = make_problem(skel, slopes=(0.15,), settings=s)
    x = x_guess[1:2]   # the layout of x does not depend on samples_per_segment
    ev = P.evaluate(x)
    ea = P.evaluate_at(x, ev.t)
    assert ev.t.shape == (1, P.N)
    for k in INSTANT_FAMILIES:
        assert ea.residuals[k].shape == ev.residuals[k].shape, k
        assert float((ea.residuals[k] - ev.residuals[k]).abs().max()) <= 1e-12, k
    assert float((ea.zmp - ev.zmp).abs().max()) <= 1e-12
    assert (ea.weights == 0).all()


def test_evaluate_at_between_samples_uses_the_stage_contact_set(skel, x_guess):
    P = make_problem(skel, slopes=(0.15,))
    x = x_guess[1:2]
    ev = P.evaluate(x)
    t_mid = 0.5 * (ev.t[:, 1:] + ev.t[:, :-1])
    ea = P.evaluate_at(x, t_mid)
    stage = P.sample_stage[:-1]        # the midpoint of two samples lies in the earlier stage
    contact = P.plan.contact[stage]    # (N - 1, P)
    h = ea.residuals["contact_height"].reshape(1, -1, 12)
    assert (h[0][~contact] == 0).all()
    c = ea.residuals["swing_clearance"].reshape(1, -1, 12)
    assert (c[0][contact] == 0).all()


def test_evaluate_at_needs_one_variant(problem, x_guess):
    ev = problem.evaluate(x_guess)
    with pytest.raises(ValueError, match="B=3"):
        problem.evaluate_at(x_guess, ev.t[:1])


# ---------------------------------------------------------------- misc

def test_quadrature_weights_sum_to_total_time(problem, x_guess):
    ev = problem.evaluate(x_guess)
    assert torch.allclose(ev.weights.sum(-1), ev.stage_durations.sum(-1), atol=1e-12)
    assert (ev.weights[:, -1] == 0).all()
    assert torch.allclose(ev.cost["total_time"], ev.stage_durations.sum(-1))


def test_bad_settings_raise():
    with pytest.raises(ValueError, match="segments_per_stage"):
        ProblemSettings(segments_per_stage=0)
    with pytest.raises(ValueError, match="cost_weights"):
        ProblemSettings(cost_weights={"speed": 1.0})
    with pytest.raises(ValueError, match="static_ends"):
        ProblemSettings(static_ends="soft")
    with pytest.raises(ValueError, match="unknown constraint family"):
        ProblemSettings(families=("zmp", "nope"))
    with pytest.raises(ValueError, match=r"yaw_rows = 'square': allowed \['split', 'abs'\]"):
        ProblemSettings(yaw_rows="square")


def test_split_yaw_rows_keep_every_violation_and_name_the_bound(skel, x_guess):
    # the yaw bound as two rows per sample (the default) or as |Y_D| - Y_max: the same
    # constraint, so the same violations, cost and yaw moment; only the yaw rows differ
    P = {rows: make_problem(skel, settings=replace(SMALL, yaw_rows=rows))
         for rows in ("split", "abs")}
    with torch.no_grad():
        ev = {rows: p.evaluate(x_guess) for rows, p in P.items()}
    assert ev["split"].residuals["yaw"].shape == (3, 2 * P["split"].N)
    assert ev["abs"].residuals["yaw"].shape == (3, P["abs"].N)
    assert torch.equal(ev["split"].yaw, ev["abs"].yaw)
    y, ymax = ev["split"].yaw, P["split"].y_max[:, None]
    assert torch.equal(ev["split"].residuals["yaw"], torch.cat([y - ymax, -y - ymax], 1))
    for k in ev["abs"].residuals:
        if k != "yaw":
            assert torch.equal(ev["split"].residuals[k], ev["abs"].residuals[k]), k
    va, vs = P["abs"].violations(ev["abs"]), P["split"].violations(ev["split"])
    assert va.keys() == vs.keys()
    for k in va:
        assert torch.equal(vs[k], va[k]), k
    assert float(va["yaw"][0]) > 0          # the guess passes the bound of variant 0
    for b in range(3):
        ws, wa = P["split"].worst_locations(ev["split"], b), P["abs"].worst_locations(ev["abs"], b)
        assert ws["yaw"]["value"] == wa["yaw"]["value"]
        if wa["yaw"]["value"] > 0:
            j = ws["yaw"]["sample"]
            assert j == wa["yaw"]["sample"] and wa["yaw"]["item"] is None
            side = "above +Y_max" if float(y[b, j]) > 0 else "below -Y_max"
            assert ws["yaw"]["item"] == side


def test_bad_d_min_raises(skel):
    with pytest.raises(ValueError, match="d_min"):
        make_problem(skel, d_min=0.0)


def test_cart_table_com_puts_the_point_mass_zmp_on_the_reference(skel):
    # a ZMP reference that steps sideways and back: away from the ends (where the COM must be
    # at rest) the cart-table ZMP of the fitted COM path follows it to a few millimetres
    from torchgait import spline
    from torchgait.gait.guess import _cart_table_com

    P = make_problem(skel, slopes=(0.0, 0.2), settings=ProblemSettings(segments_per_stage=8))
    d_stage = torch.full((2, P.G), 1.0, dtype=F64)
    knots = P.knots(d_stage, torch.full((2, 4), 0.125, dtype=F64))
    t, seg = spline.segment_sample_times(knots, 8, include_end=True)
    T = float(knots[0, -3])
    ref = torch.zeros(2, t.shape[1], 2, dtype=F64)
    ref[..., 0] = 0.1 * torch.sin(torch.pi * t / T) ** 2
    h = torch.full_like(t, 0.9)
    c = _cart_table_com(knots, t, seg, ref, h, torch.zeros_like(t), P.gravity)
    eye = torch.eye(knots.shape[1] - 2, dtype=F64)[None].expand(2, -1, -1).contiguous()
    A0, _, A2 = spline.evaluate(eye, knots, t, seg)
    ctrl = torch.linalg.lstsq(A0, c).solution
    cdd = A2 @ ctrl
    G = -P.gravity[:, 2]
    zmp = c - (0.9 / G)[:, None, None] * (cdd - P.gravity[:, None, :2])
    inner = (t[0] > 0.25 * T) & (t[0] < 0.75 * T)
    assert (zmp - ref)[:, inner].abs().max() < 5e-3
    # and the COM is at rest at both ends
    assert torch.allclose(c[:, 0], c[:, 1], atol=1e-4)


def test_balanced_guess_keeps_the_zmp_near_the_bos(skel):
    # the cart-table plan brings the guess's ZMP within centimetres of every stage's BOS;
    # the kinematic pelvis path alone leaves it tens of centimetres out (without the lean
    # on inclines, which trades some of this ZMP accuracy for reachable ankles: see below)
    P = make_problem(skel, slopes=(0.0, 0.15), settings=ProblemSettings(segments_per_stage=6),
                     x_final=[0.5, 0.0, 0.0])
    vb = P.violations(P.evaluate(initial_guess(P, lean=False)))["zmp"]
    vk = P.violations(P.evaluate(initial_guess(P, balance=False, lean=False)))["zmp"]
    assert vb.max() < 0.02
    assert (vb < 0.25 * vk).all()


def test_guess_on_an_incline_stands_upright_and_keeps_the_feet_reachable(skel):
    # on a 0.3 incline the guess pitches the pelvis by atan(0.3) (trunk along -g) and aims
    # the ZMP downhill of the feet, so the COM stays between the feet: both the ZMP and
    # the joint limits (the ankles, which fold when the pelvis is pushed uphill of the
    # front foot) end far closer to feasible than with the level-ground guess
    P = make_problem(skel, slopes=(0.3,), settings=ProblemSettings(segments_per_stage=6))
    x = initial_guess(P)
    ev = P.evaluate(x)
    tilt = ev.q[..., skel.dof_index("pelvis_tilt")]
    assert torch.allclose(tilt, torch.full_like(tilt, math.atan(0.3)), atol=1e-3)
    ev_flat = P.evaluate(initial_guess(P, lean=False))
    v, v_flat = P.violations(ev), P.violations(ev_flat)
    assert float(v["zmp"]) < 0.7 * float(v_flat["zmp"])
    assert float(v["joint_limits"]) < 0.5 * float(v_flat["joint_limits"])
    # level ground: lean changes nothing
    P0 = make_problem(skel, slopes=(0.0,), settings=ProblemSettings(segments_per_stage=6))
    assert torch.equal(initial_guess(P0), initial_guess(P0, lean=False))


def test_guess_of_a_batch_equals_each_variant_alone(skel):
    # bitwise: the path of a solve is sensitive to rounding, so a variant's guess must not
    # depend on which variants share its batch (mixed statures and slopes, a 3-step walk)
    bodies = scale_skeleton(skel, [Anthropometry(stature=h) for h in (1.55, 1.75, 1.95)])
    P = GaitProblem(bodies, make_plan(walk_stages(3)), slope_gravity(list(SLOPES), dtype=F64),
                    x_init=[-0.5, 0.0, 0.0], x_final=[0.5, 0.0, 0.0], mu=0.45, d_min=0.1,
                    y_max=0.01, settings=ProblemSettings(segments_per_stage=6))
    x = initial_guess(P)
    for b in range(P.B):
        assert torch.equal(x[b:b + 1], initial_guess(P.select([b])))


def test_worst_locations_name_the_instant_and_the_item_that_is_violated(skel):
    # a guess whose final toe target is 0.3 m off to the side, and one control point of
    # the right knee pushed 1 rad past its upper limit
    P = make_problem(skel, slopes=(0.0,), x_final=[-0.5, 0.3, 0.0])
    x = initial_guess(P)
    ctrl, d_stage, d_outer = P.unpack(x)
    knee = P.skel.dof_names.index("knee_extension_r")
    j = 4                                   # an interior control point
    ctrl = ctrl.clone()
    ctrl[0, knee, j] = P.skel.dof_upper[knee] + 1.0
    x = P.pack(ctrl, d_stage, d_outer)
    with torch.no_grad():
        ev = P.evaluate(x)
    where = P.worst_locations(ev, 0)
    viol = P.violations(ev)
    for fam, loc in where.items():
        assert loc["value"] == pytest.approx(float(viol[fam][0]), abs=1e-15), fam
    toe = where["toe_target"]
    assert toe["item"] == "LT1 y at the end" and toe["sample"] == P.N - 1
    assert toe["value"] == pytest.approx(0.3, abs=0.05)
    lim = where["joint_limits"]
    assert lim["item"] == "upper limit of knee_extension_r"
    # a cubic B-spline's control point j moves the segments j-3 .. j (one sample each here)
    assert j - 3 <= lim["sample"] <= j
    assert lim["stage"] == P.plan.stages[int(P.sample_stage[lim["sample"]])]
    assert lim["time"] == pytest.approx(float(ev.t[0, lim["sample"]]))
    assert where["duration"] == {"value": 0.0}


@pytest.mark.parametrize("weights", [{}, {"utp": 0.0}])
def test_weighted_cost_without_terms_is_a_zero_per_variant(skel, x_guess, weights):
    # a feasibility problem (no cost term, or only zero weights) still has a (B,) cost,
    # which the results and summaries index per variant
    P = make_problem(skel, settings=ProblemSettings(segments_per_stage=2, samples_per_segment=1,
                                                    cost_weights=weights))
    c = P.weighted_cost(P.evaluate(x_guess))
    assert torch.equal(c, torch.zeros(3, dtype=F64))


def test_to_keeps_the_problem_and_the_meaning_of_a_design_vector(skel, problem, x_guess):
    P32 = problem.to(dtype=torch.float32)
    assert P32.skel.dtype == torch.float32 and P32.gravity.dtype == torch.float32
    assert torch.equal(P32.lever, problem.lever.to(torch.float32))
    back = P32.to(dtype=F64)
    assert torch.equal(back.lever, problem.lever.to(torch.float32).double())
    ev, ev32 = problem.evaluate(x_guess), P32.evaluate(x_guess.float())
    for k, r in ev.residuals.items():
        assert ev32.residuals[k].dtype == torch.float32
        assert float((ev32.residuals[k].double() - r).abs().max()) <= 1e-3 * max(
            1.0, float(r.abs().max())), k


def test_float32_guess_is_the_float64_guess_rounded(skel):
    # the guess's least-squares fits are ill-conditioned: computed in float32 the paper's
    # level walk's guess came out up to 3.1 (scaled units) from the float64 one
    bodies = scale_skeleton(skel, [Anthropometry(stature=h) for h in (1.55, 1.95)])
    P = GaitProblem(bodies, make_plan(walk_stages(3)), slope_gravity([0.0, 0.3], dtype=F64),
                    x_init=[-0.5, 0.0, 0.0], x_final=[0.5, 0.0, 0.0], mu=0.45, d_min=0.1,
                    y_max=0.01, settings=ProblemSettings(segments_per_stage=6))
    x64 = initial_guess(P)
    x32 = initial_guess(P.to(dtype=torch.float32))
    assert x32.dtype == torch.float32
    # the float32 problem's data rounded once, the guess built from it in float64
    err = (x32.double() - x64).abs() / (1 + x64.abs())
    assert float(err.max()) <= 1e-5
