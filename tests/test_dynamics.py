"""IGF resultant, ZMP, yaw moment, friction and trunk tilt (torchgait.dynamics)."""

import math

import pytest
import torch

from torchgait.dynamics import (
    STANDARD_GRAVITY,
    igf_wrench,
    igf_wrench_jvp,
    slope_gravity,
    trunk_tilt,
)
from torchgait.model import forward_kinematics, load_skeleton, whole_body_com

F64 = torch.float64


@pytest.fixture(scope="module")
def skel():
    return load_skeleton(dtype=F64)


def static_posture(skel, seed=None):
    """(kin, q) of one static posture: neutral, or random joint angles when seeded."""
    q = torch.zeros(1, 1, skel.n_dof, dtype=F64)
    if seed is not None:
        gen = torch.Generator().manual_seed(seed)
        q = 0.3 * torch.randn(1, 1, skel.n_dof, dtype=F64, generator=gen)
        q[..., skel.dof_index("pelvis_tx")] = 0.2
        q[..., skel.dof_index("pelvis_ty")] = -0.05
    q[..., skel.dof_index("pelvis_tz")] = skel.standing_height()
    return forward_kinematics(skel, q), q


def point_mass(pos, acc, gravity, m=70.0):
    """A single point mass as a (B=1, T, S=1) body. pos, acc: (T, 3)."""
    mass = torch.tensor([[m]], dtype=F64)
    return igf_wrench(mass, pos[None, :, None], acc[None, :, None], gravity)


# ---------------------------------------------------------------- slope_gravity

def test_slope_gravity_level():
    g = slope_gravity(0.0)
    assert g.shape == (1, 3) and g.dtype == F64
    assert torch.allclose(g, torch.tensor([[0.0, 0.0, -9.81]], dtype=F64), atol=0, rtol=0)


def test_slope_gravity_rise_over_run():
    g = slope_gravity(0.15)[0]
    assert float(g.norm()) == pytest.approx(9.81, abs=1e-12)
    # angle between g and the surface normal -e_z is atan(0.15)
    ang = math.atan2(-float(g[0]), -float(g[2]))
    assert ang == pytest.approx(math.atan(0.15), abs=1e-12)
    assert float(g[1]) == 0.0
    # uphill in +x: gravity pulls backward (down the slope)
    assert float(g[0]) < 0


def test_slope_gravity_radians_and_batch():
    g = slope_gravity([0.0, 0.15, -0.3], slope_unit="radians")
    assert g.shape == (3, 3)
    assert torch.allclose(g.norm(dim=-1), torch.full((3,), 9.81, dtype=F64), atol=1e-12)
    ang = torch.atan2(-g[:, 0], -g[:, 2])
    assert torch.allclose(ang, torch.tensor([0.0, 0.15, -0.3], dtype=F64), atol=1e-12)
    assert STANDARD_GRAVITY == 9.81


def test_slope_gravity_bad_unit():
    with pytest.raises(ValueError, match="slope_unit"):
        slope_gravity(0.15, slope_unit="degrees")


# ---------------------------------------------------------------- static ZMP

@pytest.mark.parametrize("seed", [None, 3])
def test_static_zmp_is_com_ground_projection_level(skel, seed):
    kin, _ = static_posture(skel, seed)
    com, _ = whole_body_com(skel, kin)
    w = igf_wrench(skel.segment_mass, kin.com_pos, torch.zeros_like(kin.com_acc), slope_gravity(0.0))
    assert torch.allclose(w.zmp[..., :2], com[..., :2], atol=1e-12, rtol=0)
    assert float(w.zmp[..., 2].abs().max()) == 0.0
    weight = float(skel.total_mass()[0]) * 9.81
    assert float(w.normal[0, 0]) == pytest.approx(weight, rel=1e-12)
    assert float(w.tangential[0, 0]) == pytest.approx(0.0, abs=1e-9)


@pytest.mark.parametrize("slope", [0.15, -0.3])
@pytest.mark.parametrize("seed", [None, 3])
def test_static_zmp_is_com_projected_along_gravity_on_a_slope(skel, slope, seed):
    kin, _ = static_posture(skel, seed)
    com, _ = whole_body_com(skel, kin)
    g = slope_gravity(slope)
    w = igf_wrench(skel.segment_mass, kin.com_pos, torch.zeros_like(kin.com_acc), g)
    # the line com + s g hits z = 0 at s = -com_z / g_z
    s = -com[..., 2:3] / g[:, None, 2:3]
    proj = com + s * g[:, None, :]
    assert float(proj[..., 2].abs().max()) < 1e-14
    assert torch.allclose(w.zmp, proj, atol=1e-12, rtol=0)
    # it differs from the vertical projection by com_z tan(a)
    a = math.atan(slope)
    assert float(w.zmp[0, 0, 0] - com[0, 0, 0]) == pytest.approx(
        -float(com[0, 0, 2]) * math.tan(a), abs=1e-12)
    # normal and tangential ground reaction: W cos a and W |sin a|
    W = float(skel.total_mass()[0]) * 9.81
    assert float(w.normal[0, 0]) == pytest.approx(W * math.cos(a), rel=1e-12)
    assert float(w.tangential[0, 0]) == pytest.approx(W * abs(math.sin(a)), rel=1e-9)


@pytest.mark.parametrize("slope", [0.0, 0.15])
def test_yaw_of_symmetric_static_posture_is_zero(skel, slope):
    kin, _ = static_posture(skel)
    w = igf_wrench(skel.segment_mass, kin.com_pos, torch.zeros_like(kin.com_acc), slope_gravity(slope))
    assert abs(float(w.yaw[0, 0])) < 1e-10
    # the symmetric posture has its ZMP on the midline
    assert abs(float(w.zmp[0, 0, 1])) < 1e-12


# ---------------------------------------------------------------- point mass (LIPM)

@pytest.mark.parametrize("ax", [-2.0, 0.5, 3.0])
@pytest.mark.parametrize("h", [0.9, 1.2])
def test_horizontal_acceleration_shifts_zmp_by_lipm(ax, h):
    g = slope_gravity(0.0)
    x0, y0 = 0.3, -0.1
    pos = torch.tensor([[x0, y0, h], [x0, y0, h]], dtype=F64)
    acc = torch.tensor([[0.0, 0.0, 0.0], [ax, 0.0, 0.0]], dtype=F64)
    w = point_mass(pos, acc, g)
    assert float(w.zmp[0, 0, 0]) == pytest.approx(x0, abs=1e-12)
    assert float(w.zmp[0, 1, 0] - w.zmp[0, 0, 0]) == pytest.approx(-h * ax / 9.81, abs=1e-12)
    assert float(w.zmp[0, 1, 1]) == pytest.approx(y0, abs=1e-12)
    # a point mass has no moment about its ZMP (its IGF passes through the point)
    assert float(w.yaw.abs().max()) < 1e-10
    # lateral acceleration shifts y the same way
    acc_y = torch.tensor([[0.0, ax, 0.0]], dtype=F64)
    wy = point_mass(pos[:1], acc_y, g)
    assert float(wy.zmp[0, 0, 1] - y0) == pytest.approx(-h * ax / 9.81, abs=1e-12)
    assert float(wy.zmp[0, 0, 0]) == pytest.approx(x0, abs=1e-12)


@pytest.mark.parametrize("ax", [-2.0, 0.5, 3.0])
def test_friction_ratio_of_accelerating_point_mass(ax):
    pos = torch.tensor([[0.1, 0.0, 1.0]], dtype=F64)
    acc = torch.tensor([[ax, 0.0, 0.0]], dtype=F64)
    w = point_mass(pos, acc, slope_gravity(0.0), m=60.0)
    assert float(w.normal[0, 0]) == pytest.approx(60.0 * 9.81, rel=1e-12)
    assert float(w.tangential[0, 0] / w.normal[0, 0]) == pytest.approx(abs(ax) / 9.81, rel=1e-9)
    # a point mass (no angular momentum) has no yaw moment about its ZMP
    assert abs(float(w.yaw[0, 0])) < 1e-10


def test_vertical_acceleration_changes_normal_force_not_zmp():
    pos = torch.tensor([[0.1, 0.05, 1.0]], dtype=F64)
    acc = torch.tensor([[0.0, 0.0, 2.0]], dtype=F64)
    w = point_mass(pos, acc, slope_gravity(0.0), m=50.0)
    assert float(w.normal[0, 0]) == pytest.approx(50.0 * (9.81 + 2.0), rel=1e-12)
    assert torch.allclose(w.zmp[0, 0, :2], pos[0, :2], atol=1e-12)


def test_yaw_of_two_masses_accelerating_in_opposite_directions():
    # two masses at y = +-r accelerating along -+x: a pure yaw couple
    m, r, a = 5.0, 0.2, 1.5
    mass = torch.tensor([[m, m]], dtype=F64)
    pos = torch.tensor([[[[0.0, r, 1.0], [0.0, -r, 1.0]]]], dtype=F64)
    acc = torch.tensor([[[[a, 0.0, 0.0], [-a, 0.0, 0.0]]]], dtype=F64)
    w = igf_wrench(mass, pos, acc, slope_gravity(0.0))
    # M_z = sum_i (x_i f_y,i - y_i f_x,i) with f_x,i = -m a_x,i: 2 m r a, and R has no
    # in-plane part, so the yaw moment about the ZMP is M_z itself
    expected = 2 * m * r * a
    assert float(w.yaw[0, 0]) == pytest.approx(expected, rel=1e-12)
    assert float(w.tangential[0, 0]) == pytest.approx(0.0, abs=1e-8)


def test_zmp_and_yaw_do_not_depend_on_the_ground_origin():
    gen = torch.Generator().manual_seed(4)
    mass = torch.rand(1, 5, dtype=F64, generator=gen) + 0.5
    pos = torch.randn(1, 3, 5, 3, dtype=F64, generator=gen)
    pos[..., 2] += 1.0
    acc = torch.randn(1, 3, 5, 3, dtype=F64, generator=gen)
    g = slope_gravity(0.15)
    w0 = igf_wrench(mass, pos, acc, g)
    shift = torch.tensor([0.7, -0.4, 0.0], dtype=F64)
    w1 = igf_wrench(mass, pos + shift, acc, g)
    assert float(w0.tangential.min()) > 1.0          # in-plane forces present
    assert torch.allclose(w1.zmp, w0.zmp + shift, atol=1e-12)
    assert torch.allclose(w1.yaw, w0.yaw, atol=1e-10)
    assert torch.allclose(w1.force, w0.force, atol=0, rtol=0)


# ---------------------------------------------------------------- gradients

def test_igf_wrench_gradcheck():
    gen = torch.Generator().manual_seed(0)
    B, T, S = 1, 2, 3
    mass = torch.rand(B, S, dtype=F64, generator=gen) + 1.0
    pos = torch.randn(B, T, S, 3, dtype=F64, generator=gen)
    pos[..., 2] += 1.0
    acc = 0.5 * torch.randn(B, T, S, 3, dtype=F64, generator=gen)
    g = slope_gravity(0.15)

    def f(p, a):
        w = igf_wrench(mass, p, a, g)
        return w.zmp[..., :2], w.yaw, w.tangential, w.normal

    assert torch.autograd.gradcheck(f, (pos.requires_grad_(), acc.requires_grad_()),
                                    eps=1e-6, atol=1e-6, rtol=1e-5)


# ---------------------------------------------------------------- trunk tilt

def test_trunk_tilt_upright_is_zero():
    pelvis = torch.tensor([[[0.1, 0.2, 0.95]]], dtype=F64)
    sp3 = pelvis + torch.tensor([0.0, 0.0, 0.17], dtype=F64)
    f, tilt = trunk_tilt(pelvis, sp3, slope_gravity(0.0))
    assert float(f[0, 0]) == pytest.approx(0.0, abs=1e-20)
    assert abs(float(tilt[0, 0])) < 1e-12


@pytest.mark.parametrize("angle", [0.2, -0.2, 2.5])
def test_trunk_tilt_of_a_tilted_spine(angle):
    L = 0.17
    pelvis = torch.zeros(1, 1, 3, dtype=F64)
    sp3 = L * torch.tensor([[[math.sin(angle), 0.0, math.cos(angle)]]], dtype=F64)
    f, tilt = trunk_tilt(pelvis, sp3, slope_gravity(0.0))
    assert float(tilt[0, 0]) == pytest.approx(abs(angle), abs=1e-12)
    assert float(f[0, 0]) == pytest.approx((L * math.sin(angle)) ** 2, rel=1e-10)


def test_trunk_tilt_is_measured_from_gravity_on_a_slope():
    # upright in the world (along -g) is tilted by -a in the ground frame of the slope
    a = math.atan(0.15)
    g = slope_gravity(0.15)
    up = -g[0] / g[0].norm()
    pelvis = torch.zeros(1, 2, 3, dtype=F64)
    sp3 = torch.stack([0.2 * up, torch.tensor([0.0, 0.0, 0.2], dtype=F64)])[None]
    f, tilt = trunk_tilt(pelvis, sp3, g)
    assert abs(float(tilt[0, 0])) < 1e-12 and float(f[0, 0]) < 1e-20
    assert float(tilt[0, 1]) == pytest.approx(a, abs=1e-12)


@pytest.mark.parametrize("with_pos", [True, False])
def test_igf_wrench_jvp_equals_forward_mode_autograd(skel, with_pos):
    """The product / quotient-rule tangents of the wrench equal torch.func.jvp's, on an
    incline, for K = 3 random directions of the segment COM positions and accelerations."""
    g = torch.Generator().manual_seed(3)
    S = skel.segment_mass.shape[-1]
    pos = torch.randn(2, 4, S, 3, generator=g, dtype=F64) * 0.3 + torch.tensor([0, 0, 0.9], dtype=F64)
    acc = torch.randn(2, 4, S, 3, generator=g, dtype=F64)
    grav = slope_gravity([0.0, 0.3])
    mass = skel.segment_mass.expand(2, S)
    d_pos = torch.randn(3, *pos.shape, generator=g, dtype=F64)
    d_acc = torch.randn(3, *acc.shape, generator=g, dtype=F64)
    got = igf_wrench_jvp(mass, pos, acc, grav, d_pos if with_pos else None, d_acc)

    def f(p, a):
        w = igf_wrench(mass, p, a, grav)
        return w.force, w.moment_O, w.zmp, w.yaw, w.normal, w.tangential
    dp = d_pos if with_pos else torch.zeros_like(d_pos)
    ref = torch.func.vmap(lambda u, v: torch.func.jvp(f, (pos, acc), (u, v))[1])(dp, d_acc)
    for name, r in zip(("force", "moment_O", "zmp", "yaw", "normal", "tangential"), ref,
                       strict=True):
        torch.testing.assert_close(getattr(got, name), r, rtol=1e-10,
                                   atol=1e-12 * float(r.abs().max()), msg=name)
