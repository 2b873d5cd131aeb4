"""Constraint families (torchgait.gait.constraints): signs, units, masks."""

import math

import pytest
import torch

from torchgait.gait import constraints as C
from torchgait.gait.stepping import make_plan
from torchgait.model import FOOT_POINT_NAMES, forward_kinematics, load_skeleton

F64 = torch.float64
IDX = {n: i for i, n in enumerate(FOOT_POINT_NAMES)}


def v(*xs):
    return torch.tensor(xs, dtype=F64)


@pytest.fixture(scope="module")
def skel():
    return load_skeleton(dtype=F64)


@pytest.fixture(scope="module")
def neutral_points(skel):
    q = torch.zeros(1, 1, skel.n_dof, dtype=F64)
    q[..., skel.dof_index("pelvis_tz")] = skel.standing_height()
    return forward_kinematics(skel, q).point_pos  # (1, 1, P, 3)


# ---------------------------------------------------------------- registry

def test_family_registry():
    for name, fam in C.FAMILIES.items():
        assert fam.kind in ("eq", "ineq"), name
        assert fam.tol > 0, name
    assert C.FAMILIES["zmp"].kind == "ineq" and C.FAMILIES["zmp"].unit == "m"
    assert C.FAMILIES["contact_slip"].kind == "eq"


# ---------------------------------------------------------------- edge_distance

# the unit square [0, 1]^2, clockwise seen from above
SQUARE = (v(0, 0, 0), v(0, 1, 0), v(1, 1, 0), v(1, 0, 0))
SQUARE_EDGES = [(SQUARE[i], SQUARE[(i + 1) % 4]) for i in range(4)]


def test_edge_distance_is_signed_distance_in_metres():
    # 0.1 m inside the left edge (x = 0), 0.1 m outside, and on it
    x1, x2 = SQUARE_EDGES[0]
    assert float(C.edge_distance(v(0.1, 0.5, 0), x1, x2)) == pytest.approx(-0.1, abs=1e-12)
    assert float(C.edge_distance(v(-0.1, 0.5, 0), x1, x2)) == pytest.approx(0.1, abs=1e-12)
    assert float(C.edge_distance(v(0.0, 0.3, 0), x1, x2)) == pytest.approx(0.0, abs=1e-15)
    # height of the point and of the edge does not matter
    assert float(C.edge_distance(v(0.1, 0.5, 7), x1, x2 + v(0, 0, 3))) == pytest.approx(-0.1, abs=1e-12)


def test_edge_distance_does_not_scale_with_edge_length():
    p = v(0.25, 0.5, 0)
    for L in (0.01, 1.0, 100.0):
        d = C.edge_distance(p, v(0, 0, 0), v(L, 0, 0))
        # edge along +x seen clockwise: inside is -y
        assert float(d) == pytest.approx(0.5, abs=1e-12)


def test_edge_distance_square_inside_and_outside():
    pts = torch.stack([v(0.5, 0.5, 0), v(0.9, 0.2, 0), v(1.3, 0.5, 0), v(0.5, -0.2, 0)])
    d = torch.stack([C.edge_distance(pts, a.expand(4, 3), b.expand(4, 3)) for a, b in SQUARE_EDGES], -1)
    assert torch.allclose(d[0], torch.full((4,), -0.5, dtype=F64), atol=1e-12)
    assert float(d[1].max()) == pytest.approx(-0.1, abs=1e-12)
    assert float(d[2].max()) == pytest.approx(0.3, abs=1e-12)
    assert float(d[3].max()) == pytest.approx(0.2, abs=1e-12)


def test_zmp_in_bos_gathers_edges_and_masks_padding():
    # a plan with one stage per sample: LSS (4 edges), LDS (6 edges)
    plan = make_plan(["LDS", "LSS"])
    edges, mask = plan.bos_edges[[1, 0]], plan.bos_mask[[1, 0]]
    pts = torch.randn(2, 2, 12, 3, dtype=F64, generator=torch.Generator().manual_seed(1))
    zmp = torch.randn(2, 2, 3, dtype=F64, generator=torch.Generator().manual_seed(2))
    r = C.zmp_in_bos(zmp, pts, edges, mask)
    assert r.shape == (2, 2, 6)
    assert (r[:, 0, 4:] == 0).all()
    for b in range(2):
        for n in range(2):
            for e in range(6):
                i, j = edges[n, e].tolist()
                ref = C.edge_distance(zmp[b, n], pts[b, n, i], pts[b, n, j]) if mask[n, e] else 0.0
                assert float(r[b, n, e]) == pytest.approx(float(ref), abs=1e-14)


# ---------------------------------------------------------------- foot collision (Eq. 29)

def test_foot_collision_neutral_stance_is_feasible(neutral_points):
    r = C.foot_collision(neutral_points, FOOT_POINT_NAMES)
    assert r.shape == (1, 1, 4)
    assert (r < 0).all(), r
    # the medial points are about 0.1 m apart
    assert float(r.max()) == pytest.approx(-0.1, abs=0.02)


def _move_right_foot(points, dx=0.0, dy=0.0):
    p = points.clone()
    p[..., 6:, 0] += dx
    p[..., 6:, 1] += dy
    return p


def test_foot_collision_catches_crossed_feet(neutral_points):
    # the right foot (centre y ~ -0.085) translated to y = +0.3, beyond the left foot
    centre = float(neutral_points[0, 0, 6:, 1].mean())
    crossed = _move_right_foot(neutral_points, dy=0.3 - centre)
    r = C.foot_collision(crossed, FOOT_POINT_NAMES)
    assert float(r.max()) > 0.1
    assert (r > 0).all()


@pytest.mark.parametrize("dx", [
    -0.4, 0.0,
    0.4,
])
def test_foot_collision_catches_overlap_in_any_step_phase(neutral_points, dx):
    # medial edges overlap by 2 cm: the right foot moved 0.12 m to the left
    p = _move_right_foot(neutral_points, dx=dx, dy=0.12)
    assert float(C.foot_collision(p, FOOT_POINT_NAMES).max()) > 0.005
    # still 3 cm apart: feasible
    p = _move_right_foot(neutral_points, dx=dx, dy=0.07)
    assert float(C.foot_collision(p, FOOT_POINT_NAMES).max()) < -0.02


def test_foot_collision_catches_a_toed_in_foot(neutral_points):
    # rotate the right foot about its heel RH1 by 45 deg to the left (toe-in across the left foot)
    p = neutral_points.clone()
    c, s = math.cos(0.8), math.sin(0.8)
    o = p[0, 0, IDX["RH1"]].clone()
    d = p[0, 0, 6:] - o
    p[0, 0, 6:, 0] = o[0] + c * d[:, 0] - s * d[:, 1]
    p[0, 0, 6:, 1] = o[1] + s * d[:, 0] + c * d[:, 1]
    assert float(C.foot_collision(p, FOOT_POINT_NAMES).max()) > 0


def test_foot_collision_is_a_distance_in_metres(neutral_points):
    # moving the right foot to the right by 5 cm makes the left points 5 cm safer
    r0 = C.foot_collision(neutral_points, FOOT_POINT_NAMES)
    r1 = C.foot_collision(_move_right_foot(neutral_points, dy=-0.05), FOOT_POINT_NAMES)
    assert torch.allclose(r1 - r0, torch.full_like(r0, -0.05), atol=1e-3)


# ---------------------------------------------------------------- other families

def test_joint_limits_sign():
    lower, upper = v(-1.0, 0.0, 0.3), v(1.0, 2.0, 1.5)
    q = torch.stack([v(0.0, 1.0, 1.0), v(-1.5, 2.5, 1.0)])[None]   # (1, 2, 3)
    r = C.joint_limits(q, lower, upper)
    assert r.shape == (1, 2, 6)
    assert (r[0, 0] < 0).all()
    # q0 = -1.5 below its lower bound by 0.5, q1 = 2.5 above its upper bound by 0.5
    assert float(r[0, 1, 0]) == pytest.approx(0.5)
    assert float(r[0, 1, 3 + 1]) == pytest.approx(0.5)
    assert float(r[0, 1, 3 + 0]) < 0 and float(r[0, 1, 1]) < 0
    # on a bound: 0
    assert float(C.joint_limits(lower[None, None], lower, upper)[0, 0, 0]) == 0.0


def test_contact_slip_zero_off_contact():
    gen = torch.Generator().manual_seed(0)
    vel = torch.randn(2, 3, 12, 3, dtype=F64, generator=gen)
    contact = make_plan(["LDS", "LSS", "RDS"]).contact                 # (N=3, P)
    r = C.contact_slip(vel, contact)
    assert r.shape == (2, 3, 12, 2)
    assert (r[:, ~contact] == 0).all()
    assert torch.equal(r[:, contact], vel[:, contact][..., :2])
    # vertical velocity is not slip
    vz = torch.zeros_like(vel)
    vz[..., 2] = 1.0
    assert (C.contact_slip(vz, contact) == 0).all()


def test_contact_height_and_swing_clearance():
    contact = make_plan(["LSS"]).contact                                # (1, P): left points
    pos = torch.zeros(1, 1, 12, 3, dtype=F64)
    pos[..., 2] = -0.01                                                 # all 1 cm below ground
    h = C.contact_height(pos, contact)
    s = C.swing_clearance(pos, contact)
    assert torch.allclose(h[0, 0, :6], torch.full((6,), -0.01, dtype=F64)) and (h[0, 0, 6:] == 0).all()
    assert (s[0, 0, :6] == 0).all() and torch.allclose(s[0, 0, 6:], torch.full((6,), 0.01, dtype=F64))
    pos[..., 2] = 0.05
    assert (C.swing_clearance(pos, contact) <= 0).all()


def test_friction_sign():
    mu, W = v(0.5), v(700.0)
    # inside the cone, on it, outside it, and a pulling ground (F_n < 0)
    Ft = v(100.0, 350.0, 400.0, 0.0)[None]
    Fn = v(700.0, 700.0, 700.0, -10.0)[None]
    r = C.friction(Ft, Fn, mu, W)
    assert float(r[0, 0]) < 0
    assert float(r[0, 1]) == pytest.approx(0.0, abs=1e-15)
    assert float(r[0, 2]) == pytest.approx(50.0 / 700.0)
    assert float(r[0, 3]) > 0


def test_yaw_moment_sign():
    r = C.yaw_moment(v(-2.0, 0.5, 1.0)[None], v(1.0), "abs")
    assert r.tolist() == [[1.0, -0.5, 0.0]]


def test_yaw_moment_split_rows_are_the_two_bounds_and_give_the_abs_violation():
    yaw = v(-2.0, 0.5, 1.0, 0.0)[None]
    r = C.yaw_moment(yaw, v(1.0))           # the default: split
    assert r.tolist() == [[-3.0, -0.5, 0.0, -1.0, 1.0, -1.5, -2.0, -1.0]]
    # the larger of each pair is the abs row, so every sample's violation is the same
    a = C.yaw_moment(yaw, v(1.0), "abs")
    assert torch.equal(r.view(1, 2, -1).max(1).values, a)
    # linear in the yaw moment, where the abs row's derivative flips at 0
    y = torch.tensor([[1e-3, -1e-3]], dtype=F64, requires_grad=True)
    g, = torch.autograd.grad(C.yaw_moment(y, v(0.01)).sum(), y)
    assert g.tolist() == [[0.0, 0.0]]       # +1 from the upper row, -1 from the lower
    with pytest.raises(ValueError, match="yaw rows = 'square'"):
        C.yaw_moment(yaw, v(1.0), "square")


def test_toe_target_and_static_ends():
    a, b = v(0.1, 0.2, 0.0)[None], v(1.1, 0.2, 0.0)[None]
    r = C.toe_target(a, b, v(0.0, 0.2, 0.0)[None], v(1.0, 0.2, 0.0)[None])
    assert torch.allclose(r, v(0.1, 0, 0, 0.1, 0, 0)[None])
    qd = torch.arange(6, dtype=F64).reshape(1, 2, 3)
    assert C.static_ends(qd).tolist() == [[0, 1, 2, 3, 4, 5]]


def test_contact_anchor_marks_the_start_of_each_contact_run():
    c = torch.tensor([[1, 0], [1, 1], [0, 1], [1, 1], [1, 0]], dtype=torch.bool)
    assert C.contact_anchor(c).tolist() == [[0, 0], [0, 1], [2, 1], [3, 1], [3, 4]]


def test_contact_drift_is_displacement_since_touchdown():
    # one point in contact at instants 1..3, sliding 2 mm per instant in x, lifting at 4
    c = torch.tensor([[0], [1], [1], [1], [0]], dtype=torch.bool)
    pos = torch.zeros(1, 5, 1, 3, dtype=torch.float64)
    pos[0, :, 0, 0] = torch.tensor([5.0, 0.0, 0.002, 0.004, 9.0])
    pos[0, :, 0, 1] = 0.3                        # a constant y gives no drift
    r = C.contact_drift(pos, c, C.contact_anchor(c))
    assert r.shape == (1, 5, 1, 2)
    assert torch.allclose(r[0, :, 0, 0], torch.tensor([0.0, 0.0, 0.002, 0.004, 0.0], dtype=torch.float64))
    assert r[..., 1].abs().max() == 0
