"""Tests for torchgait.model.skeleton: the YAML loader and the frozen Skeleton container."""

import copy
import dataclasses
import math

import pytest
import torch
import yaml

from torchgait.model.kinematics import forward_kinematics
from torchgait.model.skeleton import (
    FOOT_POINT_NAMES,
    PRISMATIC,
    REVOLUTE,
    ModelError,
    Skeleton,
    default_model_path,
    load_skeleton,
    skeleton_from_dict,
)

F64 = torch.float64

EXPECTED_DOF_NAMES = (
    "pelvis_rotation", "pelvis_list", "pelvis_tilt",
    "spine1_flexion", "spine1_bending", "spine2_flexion", "spine2_rotation", "spine3_rotation",
    "shoulder_flexion_r", "shoulder_abduction_r", "elbow_flexion_r",
    "hip_abduction_r", "hip_rotation_r", "hip_extension_r", "knee_extension_r",
    "ankle_plantarflexion_r", "ankle_inversion_r", "toe_extension_r",
    "shoulder_flexion_l", "shoulder_abduction_l", "elbow_flexion_l",
    "hip_abduction_l", "hip_rotation_l", "hip_extension_l", "knee_extension_l",
    "ankle_plantarflexion_l", "ankle_inversion_l", "toe_extension_l",
    "pelvis_tx", "pelvis_ty", "pelvis_tz",
)


def _seg(d: dict, name: str) -> dict:
    return next(s for s in d["segments"] if s["name"] == name)


def _dof(d: dict, q: int) -> dict:
    for s in d["segments"]:
        for spec in s["joint"]["dofs"]:
            if spec["q"] == q:
                return spec
    raise KeyError(q)


# --------------------------------------------------------------------------- the paper's model

def test_dof_names_in_q_order(skel):
    assert skel.n_dof == 31
    assert skel.dof_names == EXPECTED_DOF_NAMES
    assert skel.dof_names[13] == "hip_extension_r"
    assert skel.dof_names[14] == "knee_extension_r"
    assert skel.dof_names[15] == "ankle_plantarflexion_r"
    assert skel.dof_index("knee_extension_r") == 14
    with pytest.raises(KeyError, match="no_such_dof"):
        skel.dof_index("no_such_dof")


def test_dof_types(skel):
    expected = torch.full((31,), REVOLUTE, dtype=torch.long)
    expected[28:31] = PRISMATIC
    assert torch.equal(skel.dof_type, expected)


def test_segments(skel):
    assert len(skel.segment_names) == 16
    assert len(set(skel.segment_names)) == 16
    assert len(skel.joint_names) == 16
    assert skel.segment_names[0] == "pelvis"
    assert skel.segment_parent.tolist()[0] == -1
    # parents come before children, and exactly one root
    parents = skel.segment_parent.tolist()
    assert parents.count(-1) == 1
    assert all(p < i for i, p in enumerate(parents) if p >= 0)
    assert skel.segment_names[parents[skel.segment_index("shank_l")]] == "thigh_l"
    assert skel.segment_names[parents[skel.segment_index("toes_r")]] == "foot_r"
    with pytest.raises(KeyError, match="no_such_segment"):
        skel.segment_index("no_such_segment")


def test_total_mass(skel):
    assert skel.batch_size == 1
    assert skel.total_mass().shape == (1,)
    assert abs(skel.total_mass().item() - 82.8) < 1e-9


def test_mass_table_groups(skel):
    table = skel.mass_table
    assert set(table) == {"trunk", "pelvis", "upper_arm", "forearm_hand", "thigh", "shank",
                          "foot_toes"}
    assert set(skel.segment_group) == set(table)
    mass = skel.segment_mass[0].tolist()
    for group, kg in table.items():
        idx = [i for i, g in enumerate(skel.segment_group) if g == group]
        sides = {skel.segment_side[i] for i in idx}
        if sides == {""}:
            assert abs(sum(mass[i] for i in idx) - kg) < 1e-9, group
        else:
            assert sides == {"l", "r"}, group
            for side in ("l", "r"):
                got = sum(mass[i] for i in idx if skel.segment_side[i] == side)
                assert abs(got - kg) < 1e-9, (group, side)
    trunk = sum(m for m, g in zip(mass, skel.segment_group, strict=True) if g == "trunk")
    assert abs(trunk - 35.0) < 1e-9
    thigh_l = mass[skel.segment_index("thigh_l")]
    thigh_r = mass[skel.segment_index("thigh_r")]
    assert thigh_l == thigh_r == 8.0


def test_sides(skel):
    for name, side in zip(skel.segment_names, skel.segment_side, strict=True):
        expected = "l" if name.endswith("_l") else "r" if name.endswith("_r") else ""
        assert side == expected, name


def test_foot_points(skel):
    assert skel.point_names == FOOT_POINT_NAMES
    assert skel.point_names == ("LH1", "LH2", "LB1", "LB2", "LT1", "LT2",
                                "RH1", "RH2", "RB1", "RB2", "RT1", "RT2")
    assert skel.point_local.shape == (1, 12, 3)
    segs = [skel.segment_names[i] for i in skel.point_segment.tolist()]
    assert segs == ["foot_l"] * 4 + ["toes_l"] * 2 + ["foot_r"] * 4 + ["toes_r"] * 2
    # each point is carried by its segment's frame
    for p, s in enumerate(skel.point_segment.tolist()):
        assert skel.point_frame[p] == skel.segment_frame[s]
    # point 1 medial, 2 lateral: left foot medial is -y in the foot frame, right foot +y
    y = skel.point_local[0, :, 1]
    for k in range(0, 6, 2):
        assert y[k] < y[k + 1]          # left: 1 medial (-y), 2 lateral (+y)
        assert y[6 + k] > y[6 + k + 1]  # right: 1 medial (+y), 2 lateral (-y)


def test_q7_is_spine3(skel):
    thorax = skel.segment_index("thorax")
    assert skel.dof_segment[7].item() == thorax
    assert skel.joint_names[thorax] == "spine3"
    assert skel.dof_names[7].startswith("spine")
    assert skel.segment_group[thorax] == "trunk"
    # spine DOFs q3..q7 all belong to the trunk links
    assert {skel.segment_group[i] for i in skel.dof_segment[3:8].tolist()} == {"trunk"}


def test_limits(skel):
    assert skel.dof_lower.shape == skel.dof_upper.shape == (31,)
    assert bool((skel.dof_lower < skel.dof_upper).all())
    # limits_deg are converted to rad
    knee = skel.dof_index("knee_extension_r")
    assert skel.dof_lower[knee].item() == pytest.approx(-140 * math.pi / 180, abs=1e-12)
    assert skel.dof_upper[knee].item() == pytest.approx(5 * math.pi / 180, abs=1e-12)
    # plain limits are in rad / m, untouched (pelvis_tz in m)
    assert skel.dof_lower[30].item() == 0.3 and skel.dof_upper[30].item() == 1.5


def test_axes_unit_and_units_in_metres(skel):
    torch.testing.assert_close(skel.dof_axis.norm(dim=-1), torch.ones(31, dtype=F64),
                               rtol=0, atol=1e-15)
    # length_unit cm: the right hip is L7 = 8.52 cm lateral, L8 = 9 cm below the pelvis centre
    hip_r = skel.dof_index("hip_abduction_r")
    torch.testing.assert_close(skel.dof_offset[0, hip_r],
                               torch.tensor([0.0, -0.0852, -0.09], dtype=F64), rtol=0, atol=1e-15)


def test_dof_levels_cover_all_dofs(skel):
    allq = torch.cat(list(skel.dof_levels)).tolist()
    assert sorted(allq) == list(range(31))
    depth = {q: k for k, lv in enumerate(skel.dof_levels) for q in lv.tolist()}
    for q in range(31):
        p = skel.dof_parent[q].item()
        assert (p == -1 and depth[q] == 0) or depth[p] == depth[q] - 1


def test_default_path_and_dtype():
    a = load_skeleton()
    b = load_skeleton(default_model_path())
    assert torch.equal(a.dof_offset, b.dof_offset)
    f32 = load_skeleton(dtype=torch.float32)
    assert f32.dtype == torch.float32 and f32.dof_axis.dtype == torch.float32
    assert f32.dof_parent.dtype == torch.long


def test_segment_order_in_file_does_not_matter(kim_dict, skel):
    kim_dict["segments"].reverse()  # children before parents
    other = skeleton_from_dict(kim_dict)
    assert other.dof_names == skel.dof_names
    q = 0.2 * torch.randn(1, 2, 31, generator=torch.Generator().manual_seed(3), dtype=F64)
    a, b = forward_kinematics(skel, q), forward_kinematics(other, q)
    torch.testing.assert_close(a.frame_pos, b.frame_pos, rtol=0, atol=1e-14)
    torch.testing.assert_close(a.point_pos, b.point_pos, rtol=0, atol=1e-14)
    perm = [other.segment_names.index(n) for n in skel.segment_names]
    torch.testing.assert_close(a.com_pos, b.com_pos[:, :, perm], rtol=0, atol=1e-14)
    torch.testing.assert_close(skel.segment_mass, other.segment_mass[:, perm], rtol=0, atol=0)


# --------------------------------------------------------------------------- bad files

def _unknown_parent(d):
    _seg(d, "thigh_l")["parent"] = "nonexistent_seg"


def _cycle(d):
    _seg(d, "lumbar")["parent"] = "abdomen"
    _seg(d, "abdomen")["parent"] = "lumbar"


def _zero_mass(d):
    _seg(d, "thigh_l")["mass"] = 0


def _negative_mass(d):
    _seg(d, "shank_r")["mass"] = -3.72


def _zero_axis(d):
    _dof(d, 24)["axis"] = [0, 0, 0]


def _limits_min_gt_max(d):
    _dof(d, 21)["limits_deg"] = [45, -30]


def _limits_min_gt_max_rad(d):
    _dof(d, 30)["limits"] = [1.5, 0.3]


def _missing_foot_point(d):
    del d["foot_points"]["LT1"]


def _delete_dof(d):
    _seg(d, "lumbar")["joint"]["dofs"] = [_dof(d, 3)]  # drops q4


def _duplicate_q(d):
    _dof(d, 4)["q"] = 3


def _q_out_of_range(d):
    _dof(d, 4)["q"] = 31


def _unknown_top_key(d):
    d["colour"] = "red"


def _unknown_dof_key(d):
    _dof(d, 14)["stiffness"] = 12.5


def _unparsable_offset(d):
    _seg(d, "lumbar")["joint"]["offset"] = [0, 0, "L0 +* 2"]


def _unknown_length_name(d):
    _seg(d, "thigh_r")["joint"]["offset"] = [0, "-L77", "-L8"]


def _offset_not_vec3(d):
    _seg(d, "thigh_r")["joint"]["offset"] = [0, "-L7"]


def _two_roots(d):
    _seg(d, "thigh_l")["parent"] = None


def _foot_point_unknown_segment(d):
    d["foot_points"]["LH1"]["segment"] = "hoof_l"


def _bad_length_unit(d):
    d["length_unit"] = "furlong"


def _bad_type(d):
    _dof(d, 14)["type"] = "helical"


BAD_CASES = [
    (_unknown_parent, ["parent", "'nonexistent_seg'", "unknown segment"]),
    (_cycle, ["parent", "cycle", "'abdomen'"]),
    (_zero_mass, ["thigh_l", "mass", "= 0"]),
    (_negative_mass, ["shank_r", "mass", "-3.72"]),
    (_zero_axis, ["axis", "[0, 0, 0]", "zero-length"]),
    (_limits_min_gt_max, ["thigh_l", "limits", "[45, -30]", "min > max"]),
    (_limits_min_gt_max_rad, ["limits", "[1.5, 0.3]", "min > max"]),
    (_missing_foot_point, ["foot_points", "LT1"]),
    (_delete_dof, ["30 DOFs", "31", "missing q indices [4]"]),
    (_duplicate_q, ["q", "q3", "already used", "spine1_flexion"]),
    (_q_out_of_range, ["q", "31"]),
    (_unknown_top_key, ["unknown key", "colour"]),
    (_unknown_dof_key, ["unknown key", "stiffness"]),
    (_unparsable_offset, ["lumbar", "offset", "L0 +* 2"]),
    (_unknown_length_name, ["offset", "L77"]),
    (_offset_not_vec3, ["offset", "3"]),
    (_two_roots, ["parent", "thigh_l", "pelvis"]),
    (_foot_point_unknown_segment, ["LH1", "segment", "hoof_l"]),
    (_bad_length_unit, ["length_unit", "furlong"]),
    (_bad_type, ["type", "helical"]),
]


@pytest.mark.parametrize("mutate, fragments", BAD_CASES, ids=[f.__name__[1:] for f, _ in BAD_CASES])
def test_bad_dict_raises_model_error(kim_dict, mutate, fragments):
    mutate(kim_dict)
    with pytest.raises(ModelError) as info:
        skeleton_from_dict(kim_dict)
    msg = str(info.value)
    for frag in fragments:
        assert frag in msg, f"{frag!r} not in {msg!r}"


def test_unmutated_dict_loads(kim_dict):
    # the base of every bad case is itself valid
    s = skeleton_from_dict(kim_dict)
    assert s.n_dof == 31


def test_bad_file_message_names_path(tmp_path, kim_dict):
    _zero_mass(kim_dict)
    path = tmp_path / "bad_model.yaml"
    path.write_text(yaml.safe_dump(kim_dict))
    with pytest.raises(ModelError) as info:
        load_skeleton(path)
    msg = str(info.value)
    assert str(path) in msg and "mass" in msg and "thigh_l" in msg


def test_nonexistent_file():
    with pytest.raises(ModelError, match="/nonexistent.yaml"):
        load_skeleton("/nonexistent.yaml")


def test_directory_instead_of_file(tmp_path):
    with pytest.raises(ModelError) as info:
        load_skeleton(tmp_path)
    assert str(tmp_path) in str(info.value)


def test_invalid_yaml_text(tmp_path):
    path = tmp_path / "broken.yaml"
    path.write_text("segments: [\n  {name: pelvis, parent: \n: :\n")
    with pytest.raises(ModelError) as info:
        load_skeleton(path)
    assert str(path) in str(info.value)
    assert "YAML" in str(info.value)


def test_model_parser_reads_what_safe_load_reads_and_names_the_line(tmp_path):
    from torchgait.model import skeleton as sk

    text = default_model_path().read_text(encoding="utf-8")
    assert yaml.load(text, Loader=sk._YAML_LOADER) == yaml.safe_load(text)
    path = tmp_path / "broken.yaml"
    path.write_text("name: x\nsegments: [a, b\nlengths: {}\n")
    with pytest.raises(ModelError, match="line 2"):
        load_skeleton(path)
    # the safe constructor either way: no Python objects from a model file
    path.write_text("name: !!python/object/apply:os.getcwd []\n")
    with pytest.raises(ModelError, match="not valid YAML"):
        load_skeleton(path)


@pytest.mark.parametrize("text", ["just some prose, not a model\n", "- 1\n- 2\n", ""])
def test_yaml_that_is_not_a_mapping(tmp_path, text):
    path = tmp_path / "prose.txt"
    path.write_text(text)
    with pytest.raises(ModelError) as info:
        load_skeleton(path)
    assert str(path) in str(info.value)


def test_binary_file(tmp_path):
    path = tmp_path / "model.yaml"
    path.write_bytes(bytes(range(256)))
    with pytest.raises(ModelError) as info:
        load_skeleton(path)
    assert str(path) in str(info.value)
    assert "UTF-8" in str(info.value)


# -- invalid content the loader's contract ("ModelError ... for any invalid content") covers

def _joint_null(d):
    _seg(d, "thigh_l")["joint"] = None


def _dof_entry_not_mapping(d):
    _seg(d, "thigh_l")["joint"]["dofs"][0] = 21


def _lengths_is_list(d):
    d["lengths"] = [5.63, 5.44]


def _mass_table_not_number(d):
    d["mass_table"]["trunk"] = "thirty-five"


def _length_unit_is_list(d):
    d["length_unit"] = ["cm"]


def _parameters_is_list(d):
    d["parameters"] = ["heel", 4.5]


def _mass_table_is_list(d):
    d["mass_table"] = [35.0, 14.0]


def _segment_entry_not_mapping(d):
    d["segments"][3] = "thigh_l"


def _foot_point_not_mapping(d):
    d["foot_points"]["LH1"] = [0, 0, 0]


def _limits_one_value(d):
    _dof(d, 30)["limits"] = [0.3]


def _limits_deg_scalar(d):
    _dof(d, 21)["limits_deg"] = 45


def _segment_name_is_list(d):
    _seg(d, "thigh_l")["name"] = ["thigh_l"]


def _dof_name_is_number(d):
    _dof(d, 21)["name"] = 21


def _reference_stature_text(d):
    d["reference_stature"] = "tall"


WRONGLY_TYPED = [
    (_joint_null, ["thigh_l", "joint", "None", "mapping"]),
    (_dof_entry_not_mapping, ["thigh_l", "dofs[0]", "21", "mapping"]),
    (_lengths_is_list, ["lengths", "[5.63, 5.44]", "mapping"]),
    (_mass_table_not_number, ["mass_table.trunk", "'thirty-five'"]),
    (_length_unit_is_list, ["length_unit", "['cm']"]),
    (_parameters_is_list, ["parameters", "['heel', 4.5]", "mapping"]),
    (_mass_table_is_list, ["mass_table", "[35.0, 14.0]", "mapping"]),
    (_segment_entry_not_mapping, ["segments[3]", "'thigh_l'", "mapping"]),
    (_foot_point_not_mapping, ["foot_points.LH1", "[0, 0, 0]", "mapping"]),
    (_limits_one_value, ["limits", "[0.3]", "[min, max]"]),
    (_limits_deg_scalar, ["limits_deg", "45", "[min, max]"]),
    (_segment_name_is_list, ["name", "['thigh_l']", "string"]),
    (_dof_name_is_number, ["dofs[0].name", "21", "string"]),
    (_reference_stature_text, ["reference_stature", "'tall'"]),
]


@pytest.mark.parametrize("mutate, fragments", WRONGLY_TYPED,
                         ids=[f.__name__[1:] for f, _ in WRONGLY_TYPED])
def test_wrongly_typed_content_raises_model_error(kim_dict, mutate, fragments):
    mutate(kim_dict)
    with pytest.raises(ModelError) as info:  # any other exception fails the test
        skeleton_from_dict(kim_dict)
    msg = str(info.value)
    for frag in fragments:
        assert frag in msg, f"{frag!r} not in {msg!r}"


def test_wrongly_typed_file_names_path(tmp_path, kim_dict):
    _joint_null(kim_dict)
    path = tmp_path / "bad_model.yaml"
    path.write_text(yaml.safe_dump(kim_dict))
    with pytest.raises(ModelError) as info:
        load_skeleton(path)
    assert str(path) in str(info.value) and "joint" in str(info.value)


def test_mass_table_mismatch_rejected(kim_dict):
    _seg(kim_dict, "thigh_l")["mass"] = 9.0
    with pytest.raises(ModelError) as info:
        skeleton_from_dict(kim_dict)
    msg = str(info.value)
    for frag in ("mass_table.thigh", "8.0", "'l'", "thigh_l", "9.0"):
        assert frag in msg, f"{frag!r} not in {msg!r}"


def test_mass_table_midline_group_mismatch_rejected(kim_dict):
    _seg(kim_dict, "thorax")["mass"] = 20.0  # trunk = 7.285 + 7.285 + 20.0 = 34.57, table 35
    with pytest.raises(ModelError) as info:
        skeleton_from_dict(kim_dict)
    msg = str(info.value)
    for frag in ("mass_table.trunk", "35.0", "thorax", "34.57"):
        assert frag in msg, f"{frag!r} not in {msg!r}"


def test_mass_table_group_without_segments_rejected(kim_dict):
    kim_dict["mass_table"]["head"] = 5.0
    with pytest.raises(ModelError) as info:
        skeleton_from_dict(kim_dict)
    msg = str(info.value)
    for frag in ("mass_table.head", "5.0", "no segment", "0 kg"):
        assert frag in msg, f"{frag!r} not in {msg!r}"


def test_mass_table_within_tolerance_and_optional(kim_dict):
    # 1e-6 relative: a rounding-level difference passes
    _seg(kim_dict, "thorax")["mass"] = 20.43 + 1e-6
    assert skeleton_from_dict(copy.deepcopy(kim_dict)).n_dof == 31
    # no mass_table: nothing to check against
    _seg(kim_dict, "thigh_l")["mass"] = 9.0
    del kim_dict["mass_table"]
    s = skeleton_from_dict(kim_dict)
    assert s.mass_table == {}
    assert s.segment_mass[0, s.segment_index("thigh_l")].item() == 9.0


def test_non_finite_offset_rejected(kim_dict):
    _seg(kim_dict, "thigh_l")["joint"]["offset"] = [0, "L7/0", "-L8"]
    with pytest.raises(ModelError, match="offset") as info:
        skeleton_from_dict(kim_dict)
    assert "division by zero" in str(info.value) and "L7/0" in str(info.value)


def _offset_inf(d):
    _seg(d, "thigh_l")["joint"]["offset"] = [0, math.inf, "-L8"]


def _length_nan(d):
    d["lengths"]["L9"] = math.nan


def _parameter_inf(d):
    d["parameters"]["heel"] = "1e308*L11"


def _com_nan(d):
    _seg(d, "thigh_l")["com"] = [0, 0, math.nan]


def _axis_inf(d):
    _dof(d, 21)["axis"] = [math.inf, 0, 0]


def _limit_neg_inf(d):
    _dof(d, 21)["limits_deg"] = [-math.inf, 45]


def _foot_point_inf(d):
    d["foot_points"]["RT1"]["position"] = ["L13", "w_toe/(L1-L1)", 0]


def _mass_inf(d):
    _seg(d, "thigh_l")["mass"] = math.inf


NON_FINITE = [
    (_offset_inf, ["thigh_l", "offset[1]", "inf"]),
    (_length_nan, ["lengths.L9", "nan"]),
    (_parameter_inf, ["parameters.heel", "1e308*L11", "finite"]),
    (_com_nan, ["thigh_l", "com[2]", "nan"]),
    (_axis_inf, ["axis[0]", "inf"]),
    (_limit_neg_inf, ["limits_deg[0]", "-inf"]),
    (_foot_point_inf, ["foot_points.RT1.position[1]", "w_toe/(L1-L1)", "division by zero"]),
    (_mass_inf, ["thigh_l", "mass", "inf"]),
]


@pytest.mark.parametrize("mutate, fragments", NON_FINITE, ids=[f.__name__[1:] for f, _ in NON_FINITE])
def test_non_finite_numbers_rejected(kim_dict, mutate, fragments):
    test_bad_dict_raises_model_error(kim_dict, mutate, fragments)


def test_yaml_inf_in_file_rejected(tmp_path):
    text = default_model_path().read_text().replace("L7: 8.52", "L7: .inf")
    assert ".inf" in text
    path = tmp_path / "inf.yaml"
    path.write_text(text)
    with pytest.raises(ModelError) as info:
        load_skeleton(path)
    assert str(path) in str(info.value) and "lengths.L7" in str(info.value)


def test_duplicate_dof_name_rejected(kim_dict):
    _dof(kim_dict, 22)["name"] = "hip_abduction_l"
    with pytest.raises(ModelError, match="hip_abduction_l") as info:
        skeleton_from_dict(kim_dict)
    assert "duplicate DOF name" in str(info.value)


def test_limits_deg_message_names_limits_deg(kim_dict):
    _limits_min_gt_max(kim_dict)
    with pytest.raises(ModelError) as info:
        skeleton_from_dict(kim_dict)
    assert "limits_deg = [45, -30]" in str(info.value)


# --------------------------------------------------------------------------- Skeleton methods

def _float_fields(s: Skeleton):
    return [f.name for f in dataclasses.fields(s)
            if isinstance(getattr(s, f.name), torch.Tensor) and getattr(s, f.name).is_floating_point()]


def _long_fields(s: Skeleton):
    return [f.name for f in dataclasses.fields(s)
            if isinstance(getattr(s, f.name), torch.Tensor)
            and not getattr(s, f.name).is_floating_point()]


def test_skeleton_is_frozen(skel):
    with pytest.raises(dataclasses.FrozenInstanceError):
        skel.name = "other"


def test_to_float32(skel):
    f32 = skel.to(dtype=torch.float32)
    assert f32.dtype == torch.float32
    floats, longs = _float_fields(skel), _long_fields(skel)
    assert {"dof_axis", "dof_offset", "dof_lower", "dof_upper", "segment_mass", "segment_com",
            "point_local"} <= set(floats)
    assert {"dof_parent", "dof_type", "dof_segment", "segment_parent", "segment_frame",
            "point_frame", "point_segment"} <= set(longs)
    for k in floats:
        assert getattr(f32, k).dtype == torch.float32, k
        torch.testing.assert_close(getattr(f32, k).double(), getattr(skel, k), rtol=1e-6, atol=1e-7)
    for k in longs:
        assert getattr(f32, k).dtype == torch.long, k
        assert torch.equal(getattr(f32, k), getattr(skel, k)), k
    assert all(lv.dtype == torch.long for lv in f32.dof_levels)
    # the original is untouched
    assert skel.dtype == torch.float64
    back = f32.to(dtype=torch.float64)
    assert back.dtype == torch.float64


def test_to_device_cpu_is_noop(skel):
    s = skel.to(device="cpu")
    assert s.device == torch.device("cpu")
    assert s.dtype == torch.float64
    assert torch.equal(s.dof_offset, skel.dof_offset)


BATCHED = ("dof_offset", "segment_mass", "segment_com", "point_local")


def test_expand_select_round_trip(skel):
    e = skel.expand(3)
    assert e.batch_size == 3
    assert e.dof_offset.shape == (3, 31, 3)
    assert e.segment_mass.shape == (3, 16)
    assert e.segment_com.shape == (3, 16, 3)
    assert e.point_local.shape == (3, 12, 3)
    for k in BATCHED:
        for b in range(3):
            assert torch.equal(getattr(e, k)[b], getattr(skel, k)[0]), k
    one = e.select([1])
    assert one.batch_size == 1
    for k in BATCHED:
        assert torch.equal(getattr(one, k), getattr(skel, k)), k
    # int index and slice give the same
    for idx in (1, slice(1, 2), torch.tensor([1])):
        sel = e.select(idx)
        for k in BATCHED:
            assert torch.equal(getattr(sel, k), getattr(skel, k)), (k, idx)
    # expanded bodies are independent storage (clone), not views of one another
    assert e.dof_offset.data_ptr() != skel.dof_offset.data_ptr()
    assert skel.expand(1) is skel
    with pytest.raises(ValueError, match="B=3"):
        e.expand(5)


def test_cat(skel):
    other = dataclasses.replace(skel, segment_mass=2 * skel.segment_mass)
    c = Skeleton.cat([skel, other, skel])
    assert c.batch_size == 3
    for k in BATCHED:
        assert torch.equal(getattr(c.select([0]), k), getattr(skel, k))
        assert torch.equal(getattr(c.select([2]), k), getattr(skel, k))
    assert torch.equal(c.segment_mass[1], 2 * skel.segment_mass[0])
    torch.testing.assert_close(c.total_mass(), torch.tensor([82.8, 165.6, 82.8], dtype=F64),
                               rtol=0, atol=1e-9)
    # topology mismatch
    renamed = dataclasses.replace(skel, dof_names=tuple(reversed(skel.dof_names)))
    with pytest.raises(ValueError, match="topolog"):
        Skeleton.cat([skel, renamed])


def test_standing_height_batched(skel):
    h = skel.expand(2).standing_height()
    assert h.shape == (2,)
    # pelvis centre L8 above the hips, then thigh L9, shank L10, ankle L11 above the sole
    expected = (9.00 + 38.26 + 39.45 + 9.00) / 100
    torch.testing.assert_close(h, torch.full((2,), expected, dtype=F64), rtol=0, atol=1e-12)


def test_yaml_roundtrip_copy_is_independent(kim_dict):
    # skeleton_from_dict must not mutate its input
    before = copy.deepcopy(kim_dict)
    skeleton_from_dict(kim_dict)
    assert kim_dict == before
