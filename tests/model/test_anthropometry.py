"""Tests for torchgait.model.anthropometry: batched scalings of one base skeleton."""

import pytest
import torch

from torchgait.model.anthropometry import Anthropometry, factor_keys, scale_skeleton
from torchgait.model.kinematics import forward_kinematics

F64 = torch.float64
LENGTH_FIELDS = ("dof_offset", "segment_com", "point_local")

# base model lengths [m] (configs/models/kim2008.yaml)
L9, L10 = 0.3826, 0.3945


def _neutral(skel):
    """Kinematics of the all-zero pose (pelvis centre at the origin), B bodies, T=1."""
    return forward_kinematics(skel, torch.zeros(skel.batch_size, 1, skel.n_dof, dtype=skel.dtype))


def _mirror_name(name: str) -> str:
    if name.endswith("_l"):
        return name[:-2] + "_r"
    if name.endswith("_r"):
        return name[:-2] + "_l"
    return name


@pytest.fixture(scope="module")
def three(skel):
    return scale_skeleton(skel, [Anthropometry(), Anthropometry(stature=1.90),
                                 Anthropometry(body_mass=60.0)])


def test_batch_size_and_shapes(three, skel):
    assert three.batch_size == 3
    assert three.dof_offset.shape == (3, 31, 3)
    assert three.segment_mass.shape == (3, 16)
    assert three.segment_com.shape == (3, 16, 3)
    assert three.point_local.shape == (3, 12, 3)
    assert three.dtype == F64
    # topology is shared
    assert three.dof_names == skel.dof_names and three.segment_names == skel.segment_names
    assert torch.equal(three.dof_axis, skel.dof_axis)
    assert torch.equal(three.dof_parent, skel.dof_parent)


def test_default_variant_is_the_base_exactly(three, skel):
    first = three.select([0])
    for k in LENGTH_FIELDS + ("segment_mass",):
        assert torch.equal(getattr(first, k), getattr(skel, k)), k


def test_stature_scales_every_length(three, skel):
    s = 1.90 / skel.reference_stature
    assert skel.reference_stature == 1.75
    tall = three.select([1])
    for k in LENGTH_FIELDS:
        torch.testing.assert_close(getattr(tall, k), getattr(skel, k) * s, rtol=1e-15, atol=0)
    assert torch.equal(tall.segment_mass, skel.segment_mass)
    # so the whole neutral posture scales: standing height and every joint position
    torch.testing.assert_close(tall.standing_height(), skel.standing_height() * s,
                               rtol=1e-14, atol=0)
    torch.testing.assert_close(_neutral(tall).joint_pos, _neutral(skel).joint_pos * s,
                               rtol=1e-14, atol=1e-15)
    torch.testing.assert_close(_neutral(tall).point_pos, _neutral(skel).point_pos * s,
                               rtol=1e-14, atol=1e-15)


def test_body_mass_sets_total_and_keeps_proportions(three, skel):
    light = three.select([2])
    assert abs(light.total_mass().item() - 60.0) < 1e-12
    torch.testing.assert_close(light.segment_mass / skel.segment_mass,
                               torch.full((1, 16), 60.0 / 82.8, dtype=F64), rtol=1e-13, atol=0)
    for k in LENGTH_FIELDS:
        assert torch.equal(getattr(light, k), getattr(skel, k)), k
    torch.testing.assert_close(three.total_mass(), torch.tensor([82.8, 82.8, 60.0], dtype=F64),
                               rtol=0, atol=1e-12)


def test_symmetric_factor_keeps_symmetry(skel):
    s = scale_skeleton(skel, [Anthropometry(length_factors={"thigh": 1.1})])
    kin = _neutral(s)
    names = s.segment_names
    mirror = [names.index(_mirror_name(n)) for n in names]
    for field in ("joint_pos", "com_pos"):
        x = getattr(kin, field)[0, 0]           # (S, 3)
        xm = x[mirror]
        torch.testing.assert_close(x[:, 1], -xm[:, 1], rtol=0, atol=1e-15)
        torch.testing.assert_close(x[:, [0, 2]], xm[:, [0, 2]], rtol=0, atol=1e-15)
        midline = [i for i, n in enumerate(names) if _mirror_name(n) == n]
        assert x[midline, 1].abs().max() < 1e-15
    pts = kin.point_pos[0, 0]
    torch.testing.assert_close(pts[:6, 1], -pts[6:, 1], rtol=0, atol=1e-15)
    torch.testing.assert_close(pts[:6, [0, 2]], pts[6:, [0, 2]], rtol=0, atol=1e-15)
    # and the factor did act: both knees are 1.1 * L9 below the hips
    for side in ("l", "r"):
        hip = kin.joint_pos[0, 0, names.index(f"thigh_{side}")]
        knee = kin.joint_pos[0, 0, names.index(f"shank_{side}")]
        assert abs((hip - knee).norm().item() - 1.1 * L9) < 1e-14


def test_asymmetric_leg_factor(skel):
    s = scale_skeleton(skel, [Anthropometry(length_factors={"leg_l": 1.05})])
    kin = _neutral(s)
    ix = s.segment_index

    def hip_to_ankle(side):
        hip = kin.joint_pos[0, 0, ix(f"thigh_{side}")]
        ankle = kin.joint_pos[0, 0, ix(f"foot_{side}")]
        return (hip - ankle).norm().item()

    left, right = hip_to_ankle("l"), hip_to_ankle("r")
    assert abs(right - (L9 + L10)) < 1e-14
    assert abs(left / right - 1.05) < 1e-12
    # the hips themselves (in the pelvis) are unchanged, the right leg is the base's
    base_kin = _neutral(skel)
    for name in ("thigh_l", "thigh_r", "shank_r", "foot_r", "toes_r", "thorax"):
        torch.testing.assert_close(kin.joint_pos[0, 0, ix(name)], base_kin.joint_pos[0, 0, ix(name)],
                                   rtol=0, atol=1e-15)
    # the left foot and toes scale too
    torch.testing.assert_close(s.point_local[0, :6], skel.point_local[0, :6] * 1.05,
                               rtol=1e-15, atol=0)
    torch.testing.assert_close(s.point_local[0, 6:], skel.point_local[0, 6:], rtol=0, atol=0)
    assert torch.equal(s.segment_mass, skel.segment_mass)


def test_arm_and_side_keys(skel):
    s = scale_skeleton(skel, [Anthropometry(length_factors={"arm_r": 1.2}),
                              Anthropometry(length_factors={"left": 0.9})])
    r_arm = [skel.segment_index("upperarm_r"), skel.segment_index("forearm_r")]
    others = [i for i in range(16) if i not in r_arm]
    torch.testing.assert_close(s.segment_com[0, r_arm], skel.segment_com[0, r_arm] * 1.2,
                               rtol=1e-15, atol=0)
    assert torch.equal(s.segment_com[0, others], skel.segment_com[0, others])
    left = [i for i, side in enumerate(skel.segment_side) if side == "l"]
    notleft = [i for i in range(16) if i not in left]
    assert len(left) == 6
    torch.testing.assert_close(s.segment_com[1, left], skel.segment_com[0, left] * 0.9,
                               rtol=1e-15, atol=0)
    assert torch.equal(s.segment_com[1, notleft], skel.segment_com[0, notleft])


def test_factors_multiply(skel):
    s = scale_skeleton(skel, [Anthropometry(stature=2.1,
                                            length_factors={"thigh": 1.1, "thigh_l": 1.2})])
    st = 2.1 / 1.75
    tl, tr = skel.segment_index("thigh_l"), skel.segment_index("thigh_r")
    torch.testing.assert_close(s.segment_com[0, tl], skel.segment_com[0, tl] * st * 1.1 * 1.2,
                               rtol=1e-14, atol=0)
    torch.testing.assert_close(s.segment_com[0, tr], skel.segment_com[0, tr] * st * 1.1,
                               rtol=1e-14, atol=0)
    pel = skel.segment_index("pelvis")
    torch.testing.assert_close(s.segment_com[0, pel], skel.segment_com[0, pel] * st,
                               rtol=1e-14, atol=0)


def test_mass_factor_with_body_mass(skel):
    s = scale_skeleton(skel, [Anthropometry(body_mass=75.0, mass_factors={"thigh_l": 1.5}),
                              Anthropometry(mass_factors={"thigh_l": 1.5})])
    torch.testing.assert_close(s.total_mass()[0], torch.tensor(75.0, dtype=F64), rtol=0, atol=1e-12)
    tl, tr = s.segment_index("thigh_l"), s.segment_index("thigh_r")
    m = s.segment_mass
    assert abs((m[0, tl] / m[0, tr]).item() - 1.5) < 1e-13
    # every other segment keeps its share relative to the others
    others = [i for i in range(16) if i != tl]
    ratio = m[0, others] / skel.segment_mass[0, others]
    torch.testing.assert_close(ratio, ratio[0].expand_as(ratio), rtol=1e-13, atol=0)
    # without body_mass, the factor just multiplies that segment
    assert abs(m[1, tl].item() - 12.0) < 1e-12
    assert abs(s.total_mass()[1].item() - 86.8) < 1e-12
    # lengths untouched by mass factors
    assert torch.equal(s.dof_offset[0], skel.dof_offset[0])


@pytest.mark.parametrize("field", ["length_factors", "mass_factors"])
def test_unknown_key_raises(skel, field):
    with pytest.raises(ValueError, match="shinbone"):
        scale_skeleton(skel, [Anthropometry(**{field: {"shinbone": 1.1}})])
    with pytest.raises(ValueError, match="leg_x"):
        scale_skeleton(skel, [Anthropometry(**{field: {"leg_x": 1.1}})])


@pytest.mark.parametrize("field", ["length_factors", "mass_factors"])
@pytest.mark.parametrize("value", [0.0, -1.1, float("nan"), True, "1.1"])
def test_non_positive_factor_raises(skel, field, value):
    with pytest.raises(ValueError) as info:
        scale_skeleton(skel, [Anthropometry(), Anthropometry(**{field: {"shank_r": value}})])
    assert "shank_r" in str(info.value) and field in str(info.value)


@pytest.mark.parametrize("kw, word", [({"stature": 0.0}, "stature"), ({"stature": -1.7}, "stature"),
                                      ({"body_mass": 0.0}, "body_mass"),
                                      ({"body_mass": -70.0}, "body_mass")])
def test_bad_stature_or_mass_raises(skel, kw, word):
    with pytest.raises(ValueError, match=word):
        scale_skeleton(skel, [Anthropometry(**kw)])


def test_base_must_be_single_and_variants_nonempty(skel):
    with pytest.raises(ValueError, match="B=1"):
        scale_skeleton(skel.expand(2), [Anthropometry()])
    with pytest.raises(ValueError):
        scale_skeleton(skel, [])


def test_factor_keys(skel):
    keys = factor_keys(skel)
    for k in ("thigh_l", "thigh", "trunk", "left", "right", "leg_l", "arm_r"):
        assert k in keys
    # every advertised key is accepted
    s = scale_skeleton(skel, [Anthropometry(length_factors={k: 1.01}) for k in keys])
    assert s.batch_size == len(keys)


def test_float32_base(skel):
    s = scale_skeleton(skel.to(dtype=torch.float32), [Anthropometry(stature=1.6, body_mass=55.0)])
    assert s.dtype == torch.float32 and s.dof_offset.dtype == torch.float32
    assert abs(s.total_mass().item() - 55.0) < 1e-4
