"""Tests for torchgait.model.kinematics: batched forward kinematics with exact derivatives."""

import math

import pytest
import torch

from torchgait.model.anthropometry import Anthropometry, scale_skeleton
from torchgait.model.kinematics import (
    Kinematics,
    axis_angle_to_matrix,
    forward_kinematics,
    kinematics_jvp,
    kinematics_partials,
    whole_body_com,
)

F64 = torch.float64
FIELDS = [f for f in Kinematics.__dataclass_fields__]


# --------------------------------------------------------------------------- helpers

class Trajectory:
    """Analytic q(t) = sums of sines per DOF, pelvis translation linear + sine; exact qd, qdd."""

    def __init__(self, B, seed, n_dof=31, K=2, dtype=F64):
        g = torch.Generator().manual_seed(seed)
        r = lambda *s: torch.rand(*s, generator=g, dtype=F64)  # noqa: E731
        self.bias = 0.2 * (r(B, 1, n_dof) - 0.5)
        self.amp = 0.3 * r(B, 1, n_dof, K) / K * 2
        self.freq = 2 * math.pi * (0.4 + 1.2 * r(B, 1, n_dof, K))
        self.phase = 2 * math.pi * r(B, 1, n_dof, K)
        self.lin = torch.zeros(B, 1, n_dof, dtype=F64)
        # pelvis translations q28..q30: forward walking, small sway, around standing height
        self.bias[..., 28:31] = torch.tensor([0.1, 0.0, 0.93], dtype=F64)
        self.amp[..., 28:31, :] = 0.03 * r(B, 1, 3, K)
        self.lin[..., 28] = 1.0 + 0.3 * r(B, 1)
        self.dtype = dtype

    def __call__(self, t):
        """t: (T,) -> q, qd, qdd each (B, T, D)."""
        t = torch.as_tensor(t, dtype=F64)[None, :, None, None]
        arg = self.freq * t + self.phase
        s, c = torch.sin(arg), torch.cos(arg)
        q = self.bias + self.lin * t[..., 0] + (self.amp * s).sum(-1)
        qd = self.lin + (self.amp * self.freq * c).sum(-1)
        qdd = -(self.amp * self.freq ** 2 * s).sum(-1)
        return q.to(self.dtype), qd.to(self.dtype), qdd.to(self.dtype)


def _rel(a, b):
    return ((a - b).abs().max() / a.abs().max()).item()


def _skew_part(W):
    return 0.5 * torch.stack([W[..., 2, 1] - W[..., 1, 2], W[..., 0, 2] - W[..., 2, 0],
                              W[..., 1, 0] - W[..., 0, 1]], -1)


def _standing(skel):
    q = torch.zeros(skel.batch_size, 1, skel.n_dof, dtype=skel.dtype)
    q[..., 30] = skel.standing_height()[:, None]
    return q


def _convex_hull(pts):
    """Andrew's monotone chain; pts (N, 2) -> hull vertices counter-clockwise (list of tuples)."""
    p = sorted(set(map(tuple, pts.tolist())))

    def cross(o, a, b):
        return (a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0])

    lower, upper = [], []
    for x in p:
        while len(lower) >= 2 and cross(lower[-2], lower[-1], x) <= 0:
            lower.pop()
        lower.append(x)
    for x in reversed(p):
        while len(upper) >= 2 and cross(upper[-2], upper[-1], x) <= 0:
            upper.pop()
        upper.append(x)
    return lower[:-1] + upper[:-1]


@pytest.fixture(scope="module")
def bodies(skel):
    """Three different bodies: short, tall and heavy, asymmetric leg."""
    return scale_skeleton(skel, [
        Anthropometry(stature=1.60),
        Anthropometry(stature=1.88, body_mass=95.0),
        Anthropometry(length_factors={"leg_l": 1.05}, mass_factors={"thigh_r": 1.2}),
    ])


# --------------------------------------------------------------------------- neutral standing

def test_neutral_feet_on_the_ground(skel):
    kin = forward_kinematics(skel, _standing(skel))
    assert kin.point_pos.shape == (1, 1, 12, 3)
    assert kin.point_pos[..., 2].abs().max() < 1e-12
    # every foot point is on the sole, so the heel, ball and toe rows are all at z = 0
    assert torch.isclose(skel.standing_height(), torch.tensor([0.9571], dtype=F64), atol=1e-12)


def test_neutral_feet_on_the_ground_scaled(bodies):
    kin = forward_kinematics(bodies, _standing(bodies))
    z = kin.point_pos[:, 0, :, 2]  # (B, P)
    # symmetric bodies (short; tall and heavy): both feet flat on the ground
    assert z[:2].abs().max() < 1e-12
    # the body with the longer left leg stands on its left foot; the right foot hangs
    # (1.05 - 1) * (L9 + L10 + L11) above the ground, flat
    assert z[2, :6].abs().max() < 1e-12
    lift = 0.05 * (0.3826 + 0.3945 + 0.09)
    torch.testing.assert_close(z[2, 6:], torch.full((6,), lift, dtype=F64), rtol=0, atol=1e-12)


def test_neutral_com_over_support_polygon(skel):
    kin = forward_kinematics(skel, _standing(skel))
    com, _ = whole_body_com(skel, kin)
    assert com.shape == (1, 1, 3)
    c = com[0, 0]
    hull = _convex_hull(kin.point_pos[0, 0, :, :2])
    assert len(hull) >= 4
    for i in range(len(hull)):
        a, b = torch.tensor(hull[i], dtype=F64), torch.tensor(hull[(i + 1) % len(hull)], dtype=F64)
        e, r = b - a, c[:2] - a
        signed = (e[0] * r[1] - e[1] * r[0]) / e.norm()  # distance to the left of the edge
        assert signed > 1e-3, (hull[i], hull[(i + 1) % len(hull)], c)
    assert 0.8 < c[2].item() < 1.1
    assert abs(c[1].item()) < 1e-14  # left/right symmetric body


def test_neutral_feet_mirror(skel):
    kin = forward_kinematics(skel, _standing(skel))
    p = kin.point_pos[0, 0]
    names = skel.point_names
    for i, n in enumerate(names[:6]):
        j = names.index("R" + n[1:])
        assert p[i, 1] > 0 and p[j, 1] < 0  # left foot on +y
        torch.testing.assert_close(p[i, 1], -p[j, 1], rtol=0, atol=1e-15)
        torch.testing.assert_close(p[i, [0, 2]], p[j, [0, 2]], rtol=0, atol=1e-15)
    # medial (1) is closer to the midline than lateral (2)
    for row in ("LH", "LB", "LT", "RH", "RB", "RT"):
        assert abs(p[names.index(row + "1"), 1]) < abs(p[names.index(row + "2"), 1])


def test_neutral_geometry(skel):
    """x anterior, y left, z up: toes ahead of heels, left shoulder on +y, head above hips."""
    kin = forward_kinematics(skel, _standing(skel))
    jp = kin.joint_pos[0, 0]
    ix = skel.segment_index
    assert jp[ix("upperarm_l"), 1] > 0 > jp[ix("upperarm_r"), 1]
    assert jp[ix("thorax"), 2] > jp[ix("pelvis"), 2] > jp[ix("shank_l"), 2] > jp[ix("foot_l"), 2]
    pts = kin.point_pos[0, 0]
    assert pts[skel.point_names.index("LT1"), 0] > pts[skel.point_names.index("LH1"), 0]


# --------------------------------------------------------------------------- derivatives

T_SAMPLES = torch.tensor([0.11, 0.47, 0.93], dtype=F64)


@pytest.fixture(scope="module")
def fd_setup(skel):
    body = scale_skeleton(skel, [Anthropometry(), Anthropometry(stature=1.9, length_factors={"leg_l": 1.05})])
    traj = Trajectory(B=2, seed=11)
    out = {}
    for h_name, h in (("h1", 1e-5), ("h2", 1e-4)):
        ts = torch.cat([T_SAMPLES - h, T_SAMPLES, T_SAMPLES + h])
        q, qd, qdd = traj(ts)
        kin = forward_kinematics(body, q, qd, qdd)
        com, com_acc = whole_body_com(body, kin)
        T = len(T_SAMPLES)
        split = lambda x, T=T: (x[:, :T], x[:, T:2 * T], x[:, 2 * T:])  # noqa: E731
        out[h_name] = (h, kin, split, (com, com_acc))
    return body, out


@pytest.mark.parametrize("vel, pos", [("point_vel", "point_pos"), ("com_vel", "com_pos"),
                                      ("frame_vel", "frame_pos")])
def test_velocity_matches_central_difference(fd_setup, vel, pos):
    _, out = fd_setup
    h, kin, split, _ = out["h1"]
    xm, x0, xp = split(getattr(kin, pos))
    _, v0, _ = split(getattr(kin, vel))
    fd = (xp - xm) / (2 * h)
    assert v0.abs().max() > 0.1  # a real motion
    assert _rel(v0, fd) < 1e-6


def test_angular_velocity_matches_rotation_difference(fd_setup):
    _, out = fd_setup
    h, kin, split, _ = out["h1"]
    Rm, R0, Rp = split(kin.frame_rot)
    _, w0, _ = split(kin.frame_omega)
    W = (Rp - Rm) / (2 * h) @ R0.transpose(-1, -2)
    assert w0.abs().max() > 0.5
    assert _rel(w0, _skew_part(W)) < 1e-6
    # and W is (numerically) skew-symmetric
    assert (W + W.transpose(-1, -2)).abs().max() < 1e-7


def test_angular_acceleration_matches_difference_of_omega(fd_setup):
    _, out = fd_setup
    h, kin, split, _ = out["h1"]
    wm, _, wp = split(kin.frame_omega)
    _, a0, _ = split(kin.frame_alpha)
    assert _rel(a0, (wp - wm) / (2 * h)) < 1e-6


@pytest.mark.parametrize("acc, pos", [("point_acc", "point_pos"), ("com_acc", "com_pos"),
                                      ("frame_acc", "frame_pos")])
def test_acceleration_matches_second_difference(fd_setup, acc, pos):
    _, out = fd_setup
    h, kin, split, _ = out["h2"]
    xm, x0, xp = split(getattr(kin, pos))
    _, a0, _ = split(getattr(kin, acc))
    fd = (xp - 2 * x0 + xm) / h ** 2
    assert a0.abs().max() > 0.5
    assert _rel(a0, fd) < 1e-5


@pytest.mark.parametrize("acc, vel", [("point_acc", "point_vel"), ("com_acc", "com_vel"),
                                      ("frame_acc", "frame_vel")])
def test_acceleration_matches_difference_of_velocity(fd_setup, acc, vel):
    _, out = fd_setup
    h, kin, split, _ = out["h1"]
    vm, _, vp = split(getattr(kin, vel))
    _, a0, _ = split(getattr(kin, acc))
    assert _rel(a0, (vp - vm) / (2 * h)) < 1e-6


def test_whole_body_com_acceleration(fd_setup):
    body, out = fd_setup
    h, kin, split, (com, com_acc) = out["h2"]
    cm, c0, cp = split(com)
    _, a0, _ = split(com_acc)
    assert a0.shape == (2, 3, 3)
    assert _rel(a0, (cp - 2 * c0 + cm) / h ** 2) < 1e-5
    # it is the mass-weighted mean of the segment values
    m = body.segment_mass[:, None, :, None]
    torch.testing.assert_close(com, (m * kin.com_pos).sum(2) / m.sum(2), rtol=1e-14, atol=1e-15)


def _sliding_knee_and_elbow(kim_dict):
    """The paper's model with q14 and q20 (a knee and an elbow) made prismatic."""
    from torchgait.model.skeleton import skeleton_from_dict

    for s in kim_dict["segments"]:
        for spec in s["joint"]["dofs"]:
            if spec["q"] in (14, 20):
                spec.update(type="prismatic", axis=[0.3, 0, 1], limits=[-0.3, 0.3])
                spec.pop("limits_deg", None)
    return skeleton_from_dict(kim_dict)


def test_prismatic_dof_on_a_moving_parent(kim_dict):
    """The paper's model has prismatic DOFs only at the root (no Coriolis term there); a model
    with a sliding knee and elbow exercises the sliding terms v += a qd, acc += 2 w x a qd + a qdd."""
    slide = _sliding_knee_and_elbow(kim_dict)
    assert slide.dof_type[14] == 1 and slide.dof_type[20] == 1
    traj = Trajectory(B=2, seed=13)
    for h, order in ((1e-5, 1), (1e-4, 2)):
        ts = torch.cat([T_SAMPLES - h, T_SAMPLES, T_SAMPLES + h])
        kin = forward_kinematics(slide, *traj(ts))
        T = len(T_SAMPLES)
        for pos, vel, acc in (("point_pos", "point_vel", "point_acc"),
                              ("frame_pos", "frame_vel", "frame_acc"),
                              ("com_pos", "com_vel", "com_acc")):
            xm, x0, xp = (getattr(kin, pos)[:, i * T:(i + 1) * T] for i in range(3))
            if order == 1:
                v0 = getattr(kin, vel)[:, T:2 * T]
                assert _rel(v0, (xp - xm) / (2 * h)) < 1e-6, vel
            else:
                a0 = getattr(kin, acc)[:, T:2 * T]
                assert _rel(a0, (xp - 2 * x0 + xm) / h ** 2) < 1e-5, acc
        # a sliding joint does not rotate its frame
        torch.testing.assert_close(kin.frame_omega[:, :, 14], kin.frame_omega[:, :, 13],
                                   rtol=0, atol=0)


@pytest.mark.parametrize("sliding", [False, True])
def test_level_branches_equal_the_mixed_formulas(kim_dict, monkeypatch, sliding):
    """The revolute-only and prismatic-only levels drop the general formulas' terms times
    0 and 1; the result is the same to the bit as every level taken as "mixed" (float64
    and float32), on the paper's body and on one with a sliding knee and elbow (whose
    levels of those DOFs are mixed)."""
    import torchgait.model.kinematics as km
    from torchgait.model.skeleton import skeleton_from_dict

    body = _sliding_knee_and_elbow(kim_dict) if sliding else skeleton_from_dict(kim_dict)
    kinds, same = km._level_maps(body, "cpu")[3:]
    assert kinds[:3] == ("prismatic",) * 3 and "revolute" in kinds
    assert same[1:6] == (True,) * 5 and not same[6]    # the root chain; the hips and lumbar
    assert ("mixed" in kinds) == sliding
    real = km._level_maps

    def all_mixed(skel, device):
        # every level by the general formulas, and every parent by index_select
        levels, parent_slot, inv, kinds, same = real(skel, device)
        return levels, parent_slot, inv, ("mixed",) * len(kinds), (False,) * len(same)

    for dtype in (torch.float64, torch.float32):
        q, qd, qdd = (t.to(dtype) for t in Trajectory(B=2, seed=21)(T_SAMPLES))
        fast = forward_kinematics(body.to(dtype=dtype), q, qd, qdd)
        monkeypatch.setattr(km, "_level_maps", all_mixed)
        general = forward_kinematics(body.to(dtype=dtype), q, qd, qdd)
        monkeypatch.setattr(km, "_level_maps", real)
        for f in FIELDS:
            assert torch.equal(getattr(fast, f), getattr(general, f)), (dtype, f)


def test_zero_rates_give_zero_derivatives(skel):
    q, _, _ = Trajectory(B=1, seed=5)(T_SAMPLES)
    kin = forward_kinematics(skel, q)
    for f in ("frame_vel", "frame_acc", "frame_omega", "frame_alpha", "com_vel", "com_acc",
              "point_vel", "point_acc"):
        assert getattr(kin, f).abs().max() == 0, f


def test_output_shapes(bodies):
    B, T = 3, 2
    q = torch.zeros(B, T, 31, dtype=F64)
    kin = forward_kinematics(bodies, q)
    assert kin.frame_rot.shape == (B, T, 31, 3, 3)
    for f in ("frame_pos", "frame_vel", "frame_acc", "frame_omega", "frame_alpha"):
        assert getattr(kin, f).shape == (B, T, 31, 3), f
    for f in ("joint_pos", "com_pos", "com_vel", "com_acc"):
        assert getattr(kin, f).shape == (B, T, 16, 3), f
    for f in ("point_pos", "point_vel", "point_acc"):
        assert getattr(kin, f).shape == (B, T, 12, 3), f
    for f in FIELDS:
        assert getattr(kin, f).dtype == F64


# --------------------------------------------------------------------------- batching

def test_batch_equals_singles(bodies):
    q, qd, qdd = Trajectory(B=3, seed=21)(torch.linspace(0, 0.6, 4, dtype=F64))
    kin = forward_kinematics(bodies, q, qd, qdd)
    com, com_acc = whole_body_com(bodies, kin)
    for b in range(3):
        one = bodies.select([b])
        k1 = forward_kinematics(one, q[b:b + 1], qd[b:b + 1], qdd[b:b + 1])
        c1, a1 = whole_body_com(one, k1)
        for f in FIELDS:
            torch.testing.assert_close(getattr(kin, f)[b:b + 1], getattr(k1, f), rtol=0, atol=1e-12,
                                       msg=lambda m, f=f, b=b: f"{f} body {b}: {m}")
        torch.testing.assert_close(com[b:b + 1], c1, rtol=0, atol=1e-12)
        torch.testing.assert_close(com_acc[b:b + 1], a1, rtol=0, atol=1e-12)
    # the bodies really differ
    assert (kin.point_pos[0] - kin.point_pos[1]).abs().max() > 1e-2


def test_single_skeleton_broadcasts(skel):
    q, qd, qdd = Trajectory(B=4, seed=31)(torch.tensor([0.0, 0.3], dtype=F64))
    kin = forward_kinematics(skel, q, qd, qdd)
    ref = forward_kinematics(skel.expand(4), q, qd, qdd)
    assert kin.point_pos.shape == (4, 2, 12, 3)
    for f in FIELDS:
        torch.testing.assert_close(getattr(kin, f), getattr(ref, f), rtol=0, atol=1e-12)
    com, com_acc = whole_body_com(skel, kin)
    com_ref, acc_ref = whole_body_com(skel.expand(4), ref)
    assert com.shape == (4, 2, 3)
    torch.testing.assert_close(com, com_ref, rtol=0, atol=1e-12)
    torch.testing.assert_close(com_acc, acc_ref, rtol=0, atol=1e-12)
    for b in range(4):
        k1 = forward_kinematics(skel, q[b:b + 1], qd[b:b + 1], qdd[b:b + 1])
        torch.testing.assert_close(kin.com_acc[b:b + 1], k1.com_acc, rtol=0, atol=1e-12)


def test_time_samples_are_independent(skel):
    q, qd, qdd = Trajectory(B=1, seed=41)(torch.tensor([0.1, 0.2, 0.3], dtype=F64))
    kin = forward_kinematics(skel, q, qd, qdd)
    k1 = forward_kinematics(skel, q[:, 1:2], qd[:, 1:2], qdd[:, 1:2])
    for f in FIELDS:
        torch.testing.assert_close(getattr(kin, f)[:, 1:2], getattr(k1, f), rtol=0, atol=1e-12)


# --------------------------------------------------------------------------- autograd, dtypes

def test_gradcheck(skel):
    q, qd, qdd = Trajectory(B=1, seed=51)(torch.tensor([0.2, 0.5], dtype=F64))
    inputs = tuple(x.clone().requires_grad_(True) for x in (q, qd, qdd))

    def f(q, qd, qdd):
        kin = forward_kinematics(skel, q, qd, qdd)
        _, com_acc = whole_body_com(skel, kin)
        return kin.point_pos, kin.com_acc, com_acc

    assert torch.autograd.gradcheck(f, inputs, eps=1e-6, atol=1e-7, rtol=1e-5, fast_mode=True)


def test_gradcheck_full_wrt_q(skel):
    """Full (not fast-mode) Jacobian of the whole-body COM acceleration w.r.t. every q."""
    q, qd, qdd = Trajectory(B=1, seed=52)(torch.tensor([0.2], dtype=F64))
    q = q.clone().requires_grad_(True)
    lt1 = skel.point_names.index("LT1")

    def f(q):
        kin = forward_kinematics(skel, q, qd, qdd)
        return kin.point_pos[:, :, lt1], whole_body_com(skel, kin)[1]

    assert torch.autograd.gradcheck(f, (q,), eps=1e-6, atol=1e-7, rtol=1e-5)


def test_float32_matches_float64(bodies):
    q, qd, qdd = Trajectory(B=3, seed=61)(torch.tensor([0.0, 0.25, 0.5], dtype=F64))
    k64 = forward_kinematics(bodies, q, qd, qdd)
    b32 = bodies.to(dtype=torch.float32)
    k32 = forward_kinematics(b32, q.float(), qd.float(), qdd.float())
    for f in FIELDS:
        x32, x64 = getattr(k32, f), getattr(k64, f)
        assert x32.dtype == torch.float32, f
        scale = max(1.0, x64.abs().max().item())
        assert (x32.double() - x64).abs().max().item() < 1e-4 * scale, f
    c32, a32 = whole_body_com(b32, k32)
    c64, a64 = whole_body_com(bodies, k64)
    assert c32.dtype == torch.float32
    assert (c32.double() - c64).abs().max() < 1e-4
    assert (a32.double() - a64).abs().max() < 1e-4 * max(1.0, a64.abs().max().item())


def test_float64_skeleton_with_float32_pose_follows_pose_dtype(skel):
    q = torch.zeros(1, 1, 31, dtype=torch.float32)
    kin = forward_kinematics(skel, q)
    assert kin.point_pos.dtype == torch.float32


# --------------------------------------------------------------------------- invariants

def test_rotations_orthonormal(bodies):
    q, _, _ = Trajectory(B=3, seed=71)(torch.tensor([0.0, 0.4], dtype=F64))
    q[..., :28] *= 3.0  # large angles too
    R = forward_kinematics(bodies, q).frame_rot
    eye = torch.eye(3, dtype=F64).expand_as(R)
    torch.testing.assert_close(R.transpose(-1, -2) @ R, eye, rtol=0, atol=1e-12)
    torch.testing.assert_close(torch.linalg.det(R), torch.ones(R.shape[:-2], dtype=F64),
                               rtol=0, atol=1e-12)


def test_yaw_about_pelvis_vertical(bodies):
    q, qd, qdd = Trajectory(B=3, seed=81)(torch.tensor([0.0, 0.3, 0.6], dtype=F64))
    dq0 = 0.7
    q2 = q.clone()
    q2[..., 0] += dq0
    k1, k2 = forward_kinematics(bodies, q, qd, qdd), forward_kinematics(bodies, q2, qd, qdd)
    c, s = math.cos(dq0), math.sin(dq0)
    Rz = torch.tensor([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]], dtype=F64)
    pelvis = q[..., None, 28:31]  # (B, T, 1, 3)
    moved = 0
    below_yaw = [d for d in range(31) if d not in (28, 29)]  # q28, q29 frames precede q0
    for f in ("frame_pos", "joint_pos", "com_pos", "point_pos"):
        a, b = getattr(k1, f), getattr(k2, f)
        if f == "frame_pos":
            torch.testing.assert_close(a[:, :, [28, 29]], b[:, :, [28, 29]], rtol=0, atol=0)
            a, b = a[:, :, below_yaw], b[:, :, below_yaw]
        torch.testing.assert_close(a[..., 2], b[..., 2], rtol=0, atol=1e-12)
        # horizontal positions turn about the vertical through the pelvis origin
        torch.testing.assert_close(b - pelvis, (a - pelvis) @ Rz.T, rtol=0, atol=1e-12)
        moved = max(moved, (a - b).abs().max().item())
    assert moved > 0.05
    for f in ("point_acc", "com_acc"):  # vertical accelerations unchanged too
        torch.testing.assert_close(getattr(k1, f)[..., 2], getattr(k2, f)[..., 2],
                                   rtol=0, atol=1e-10)


def test_root_joint_is_pelvis_translation(bodies):
    q, qd, qdd = Trajectory(B=3, seed=91)(torch.tensor([0.1, 0.9], dtype=F64))
    kin = forward_kinematics(bodies, q, qd, qdd)
    root = bodies.segment_parent.tolist().index(-1)
    assert bodies.segment_names[root] == "pelvis"
    torch.testing.assert_close(kin.joint_pos[:, :, root], q[..., 28:31], rtol=0, atol=1e-15)
    frame = bodies.segment_frame[root]
    torch.testing.assert_close(kin.frame_vel[:, :, frame], qd[..., 28:31], rtol=0, atol=1e-15)
    torch.testing.assert_close(kin.frame_acc[:, :, frame], qdd[..., 28:31], rtol=0, atol=1e-15)


def test_axis_angle_to_matrix():
    g = torch.Generator().manual_seed(101)
    axis = torch.randn(5, 3, generator=g, dtype=F64)
    axis = axis / axis.norm(dim=-1, keepdim=True)
    angle = 4 * torch.rand(5, generator=g, dtype=F64) - 2
    R = axis_angle_to_matrix(axis, angle)
    x, y, z = axis.unbind(-1)
    zero = torch.zeros_like(x)
    K = torch.stack([zero, -z, y, z, zero, -x, -y, x, zero], -1).reshape(5, 3, 3)
    torch.testing.assert_close(R, torch.linalg.matrix_exp(angle[:, None, None] * K),
                               rtol=0, atol=1e-12)
    # rotation about +z by +90 deg takes x to y (right-handed)
    Rz = axis_angle_to_matrix(torch.tensor([0.0, 0.0, 1.0], dtype=F64), torch.tensor(math.pi / 2, dtype=F64))
    torch.testing.assert_close(Rz @ torch.tensor([1.0, 0.0, 0.0], dtype=F64),
                               torch.tensor([0.0, 1.0, 0.0], dtype=F64), rtol=0, atol=1e-15)


def test_anatomical_signs(skel):
    """Positive angles mean the anatomical name (header of kim2008.yaml)."""
    ix = skel.segment_index

    def pose(**angles):
        q = _standing(skel)
        for name, v in angles.items():
            q[..., skel.dof_index(name)] = v
        return forward_kinematics(skel, q).joint_pos[0, 0]

    base = pose()
    # right knee flexion is negative knee extension: the ankle moves backwards (-x)
    assert pose(knee_extension_r=-0.5)[ix("foot_r"), 0] < base[ix("foot_r"), 0] - 0.1
    # hip extension moves the knee backwards
    assert pose(hip_extension_r=0.3)[ix("shank_r"), 0] < -0.05
    assert pose(hip_extension_l=0.3)[ix("shank_l"), 0] < -0.05
    # hip abduction moves the knee away from the midline on either side
    assert pose(hip_abduction_r=0.3)[ix("shank_r"), 1] < base[ix("shank_r"), 1] - 0.05
    assert pose(hip_abduction_l=0.3)[ix("shank_l"), 1] > base[ix("shank_l"), 1] + 0.05
    # shoulder flexion lifts the elbow forwards
    assert pose(shoulder_flexion_r=0.5)[ix("forearm_r"), 0] > 0.1
    assert pose(shoulder_flexion_l=0.5)[ix("forearm_l"), 0] > 0.1


# --------------------------------------------------------------------------- devices, errors

@pytest.mark.skipif(not torch.cuda.is_available(), reason="CUDA not available")
def test_cuda_matches_cpu(bodies):
    q, qd, qdd = Trajectory(B=3, seed=111)(torch.tensor([0.0, 0.5], dtype=F64))
    ref = forward_kinematics(bodies, q, qd, qdd)
    gpu = bodies.to(device="cuda")
    assert gpu.device.type == "cuda"
    kin = forward_kinematics(gpu, q.cuda(), qd.cuda(), qdd.cuda())
    for f in FIELDS:
        x = getattr(kin, f)
        assert x.device.type == "cuda", f
        torch.testing.assert_close(x.cpu(), getattr(ref, f), rtol=0, atol=1e-10)
    com, com_acc = whole_body_com(gpu, kin)
    assert com.device.type == "cuda"
    torch.testing.assert_close(gpu.standing_height().cpu(), bodies.standing_height(),
                               rtol=0, atol=1e-12)


@pytest.mark.parametrize("shape", [(1, 2, 30), (1, 2, 32), (2, 31), (1, 1, 2, 31)])
def test_bad_q_shape(skel, shape):
    with pytest.raises(ValueError) as info:
        forward_kinematics(skel, torch.zeros(shape, dtype=F64))
    msg = str(info.value)
    assert "(B, T, 31)" in msg and str(tuple(shape)) in msg


def test_bad_rate_shapes(skel):
    q = torch.zeros(1, 2, 31, dtype=F64)
    with pytest.raises(ValueError, match="qd"):
        forward_kinematics(skel, q, torch.zeros(1, 3, 31, dtype=F64))
    with pytest.raises(ValueError, match="qdd"):
        forward_kinematics(skel, q, torch.zeros_like(q), torch.zeros(1, 2, 30, dtype=F64))


def test_batch_mismatch(bodies):
    with pytest.raises(ValueError, match="B=3"):
        forward_kinematics(bodies, torch.zeros(2, 1, 31, dtype=F64))


# --------------------------------------------------------------------------- written-out jvp

def _vmapped_jvp(skel, q, qd, qdd, dq, dqd, dqdd):
    def f(a, b, c):
        k = forward_kinematics(skel, a, b, c)
        return tuple(getattr(k, n) for n in FIELDS)
    return torch.func.vmap(lambda u, v, w: torch.func.jvp(f, (q, qd, qdd), (u, v, w)),
                           out_dims=(None, 0))(dq, dqd, dqdd)[1]


@pytest.mark.parametrize("given", [(1, 1, 1), (1, 0, 0), (0, 1, 0), (0, 0, 1), (0, 1, 1)])
@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_kinematics_jvp_equals_forward_mode_autograd(bodies, given, dtype):
    """The written-out tangents of every field equal torch.func.jvp's, for three different
    bodies, K = 4 random directions, and any of dq / dqd / dqdd left out (None = zero)."""
    traj = Trajectory(3, seed=7, dtype=dtype)
    q, qd, qdd = traj(torch.linspace(0, 1, 5))
    sk = bodies.to(dtype=dtype)
    g = torch.Generator().manual_seed(1)
    tangents = [torch.randn(4, *q.shape, generator=g, dtype=F64).to(dtype) for _ in range(3)]
    kin = forward_kinematics(sk, q, qd, qdd)
    got = kinematics_jvp(sk, kin, q, qd, qdd,
                         *(t if w else None for t, w in zip(tangents, given, strict=True)))
    ref = _vmapped_jvp(sk, q, qd, qdd,
                       *(t if w else torch.zeros_like(t) for t, w in zip(tangents, given, strict=True)))
    tol = dict(rtol=1e-10, atol=1e-10) if dtype == torch.float64 else dict(rtol=1e-4, atol=1e-4)
    for name, r in zip(FIELDS, ref, strict=True):
        a = getattr(got, name)
        if a is None:        # a tangent reported as zero must be zero
            assert float(r.abs().max()) == 0.0, name
            continue
        assert a.shape == (4, *getattr(kin, name).shape) and a.dtype == dtype, name
        torch.testing.assert_close(a, r, **{k: v * max(1.0, float(r.abs().max()))
                                             for k, v in tol.items()}, msg=name)
    # leaving dq out is what spares the positions: they must come back as None then
    if not given[0]:
        assert got.frame_pos is None and got.frame_rot is None and got.point_pos is None


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_kinematics_partials_equal_forward_mode_autograd_along_every_coordinate(bodies, dtype):
    """The closed-form derivatives by each q_j, qd_j, qdd_j (geometric Jacobian columns and
    their time derivatives) equal torch.func.jvp along the D unit tangents of q, of qd and
    of qdd, for three bodies (prismatic and revolute DOFs, every depth of the tree)."""
    traj = Trajectory(3, seed=11, dtype=dtype)
    q, qd, qdd = traj(torch.linspace(0, 1, 4))
    sk = bodies.to(dtype=dtype)
    D = q.shape[-1]
    e = torch.eye(D, dtype=dtype)[:, None, None, :].expand(D, *q.shape).contiguous()
    z = torch.zeros_like(e)
    kin = forward_kinematics(sk, q, qd, qdd)
    parts = kinematics_partials(sk, kin)
    tol = dict(rtol=1e-10, atol=1e-10) if dtype == torch.float64 else dict(rtol=1e-4, atol=1e-4)
    for part, tangents in zip(parts, [(e, z, z), (z, e, z), (z, z, e)], strict=True):
        ref = dict(zip(FIELDS, _vmapped_jvp(sk, q, qd, qdd, *tangents), strict=True))
        for name in part._fields:
            a, r = getattr(part, name), ref[name]
            if a is None:        # reported as zero: must be zero
                assert float(r.abs().max()) == 0.0, name
                continue
            assert a.shape == (D, *getattr(kin, name).shape) and a.dtype == dtype, name
            torch.testing.assert_close(a, r, **{k: v * max(1.0, float(r.abs().max()))
                                                 for k, v in tol.items()}, msg=name)
    # a derivative that is not zero somewhere is reported (the test is not vacuous)
    assert all(getattr(parts[0], n) is not None for n in parts[0]._fields)
    assert parts[1].point_vel is not None and parts[2].com_acc is not None
    # frames=: the origins of those frames only, in the order given, the same to the bit
    some = kinematics_partials(sk, kin, frames=[D - 1, 0, D // 2])
    assert torch.equal(some[0].frame_pos, parts[0].frame_pos[:, :, :, [D - 1, 0, D // 2]])
    for a, b in zip(some, parts, strict=True):
        for name in ("point_pos", "point_vel", "com_pos", "com_acc"):
            u, v = getattr(a, name), getattr(b, name)
            assert (u is None and v is None) or torch.equal(u, v), name


def test_kinematics_jvp_needs_a_tangent(skel):
    q = torch.zeros(1, 2, 31, dtype=F64)
    kin = forward_kinematics(skel, q)
    with pytest.raises(ValueError, match="at least one"):
        kinematics_jvp(skel, kin, q, q, q, None, None, None)
    with pytest.raises(ValueError, match=r"\(K, B, T, D\)"):
        kinematics_jvp(skel, kin, q, q, q, torch.zeros(3, 1, 2, 30, dtype=F64), None, None)
