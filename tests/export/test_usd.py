"""torchgait.export.usd: stage metadata, validators, UsdSkel kinematics, slope transform."""

from __future__ import annotations

import math
import os

import numpy as np
import pytest
import torch

pxr = pytest.importorskip("pxr")
from pxr import Gf, Sdf, Usd, UsdGeom, UsdSkel  # noqa: E402

from torchgait.export.usd import (  # noqa: E402
    ANIMATION_PATH,
    GAIT_PATH,
    GROUND_PATH,
    SKELETON_PATH,
    WALKER_PATH,
    export_usd,
    matrix_to_quat_xyzw,
    slope_rotation,
)
from torchgait.model import forward_kinematics, load_skeleton, whole_body_com  # noqa: E402

T = 20
DT = 0.01
SLOPE = 0.15


def _results(slope: float = 0.0, dt: float = DT) -> dict:
    """A results.npz-like dict from the model's kinematics on a small smooth q trajectory."""
    skel = load_skeleton(dtype=torch.float64)
    D = skel.n_dof
    t = torch.arange(T, dtype=torch.float64) * dt
    d = torch.arange(D, dtype=torch.float64)
    q = 0.3 * torch.sin(2 * math.pi * t[:, None] / (T * dt) * (1 + d % 3) + 0.7 * d)
    q[:, skel.dof_index("pelvis_tx")] = 1.2 * t - 0.5
    q[:, skel.dof_index("pelvis_ty")] = 0.02 * torch.sin(2 * math.pi * t / (T * dt))
    q[:, skel.dof_index("pelvis_tz")] = float(skel.standing_height()[0]) - 0.02
    kin = forward_kinematics(skel, q[None])
    com, _ = whole_body_com(skel, kin)
    S = len(skel.segment_names)
    first_dof = [int((skel.dof_segment == s).nonzero()[0]) for s in range(S)]
    f = lambda x: x[0].detach().numpy().astype(np.float64)  # noqa: E731
    names = list(skel.point_names)
    contact = np.zeros((T, len(names)), bool)
    left = [i for i, n in enumerate(names) if n.startswith("L")]
    right = [i for i, n in enumerate(names) if n.startswith("R")]
    contact[:12, left] = True
    contact[8:, right] = True
    contact[8:12, [i for i in left if names[i][1] == "H"]] = False   # heel off
    zmp = f(com).copy()
    zmp[:, 2] = 0.0
    zmp[:, 0] += 0.05 * np.sin(np.arange(T))
    return {
        "time": f(t[None]),
        "q": f(q[None]),
        "dof_names": np.array(skel.dof_names),
        "segment_names": np.array(skel.segment_names),
        "segment_mass": f(skel.segment_mass),
        "segment_com": f(kin.com_pos),
        "joint_names": np.array(skel.joint_names),
        "joint_parent": skel.segment_parent.numpy().astype(np.int64),
        "joint_position": f(kin.joint_pos),
        "segment_rotation": f(kin.frame_rot[:, :, skel.segment_frame]),
        "joint_offset": skel.dof_offset[0][first_dof].numpy().astype(np.float64),
        "foot_point_names": np.array(names),
        "foot_point": f(kin.point_pos),
        "contact": contact,
        "stage_names": np.array(["LDS", "RDS", "RSS"]),
        "stage_time": np.array([0.0, 0.08, 0.12, (T - 1) * dt]),
        "com": f(com),
        "zmp": zmp,
        "gravity": -9.81 * np.array([math.sin(slope), 0.0, math.cos(slope)]),
    }


@pytest.fixture(scope="module")
def level():
    return _results()


@pytest.fixture(scope="module")
def slope():
    return _results(SLOPE)


@pytest.fixture(scope="module")
def level_file(level, tmp_path_factory):
    p = tmp_path_factory.mktemp("usd") / "level.usda"
    export_usd(level, p, name="level_walk", params={"speed": 1.2, "stature": 1.75,
                                                     "tags": ["a", "b"], "seed": 3})
    return p


@pytest.fixture(scope="module")
def slope_file(slope, tmp_path_factory):
    p = tmp_path_factory.mktemp("usd") / "slope.usdc"
    export_usd(slope, p, name="slope_walk")
    return p


def _world_joints(stage: Usd.Stage, frame: int) -> list[Gf.Matrix4d]:
    cache = UsdSkel.Cache()
    root = UsdSkel.Root(stage.GetPrimAtPath(WALKER_PATH))
    cache.Populate(root, Usd.PrimDefaultPredicate)
    query = cache.GetSkelQuery(UsdSkel.Skeleton(stage.GetPrimAtPath(SKELETON_PATH)))
    assert query
    return list(query.ComputeJointWorldTransforms(UsdGeom.XformCache(Usd.TimeCode(frame))))


def test_stage_metadata(level_file, level):
    stage = Usd.Stage.Open(str(level_file))
    assert stage
    assert UsdGeom.GetStageUpAxis(stage) == UsdGeom.Tokens.z
    assert UsdGeom.GetStageMetersPerUnit(stage) == 1.0
    assert stage.GetTimeCodesPerSecond() == 100.0
    assert stage.GetStartTimeCode() == 0 and stage.GetEndTimeCode() == T - 1
    layer = stage.GetRootLayer()
    assert layer.HasTimeCodesPerSecond() and layer.HasStartTimeCode() and layer.HasEndTimeCode()
    assert stage.GetDefaultPrim().GetPath() == Sdf.Path(GAIT_PATH)
    meta = layer.customLayerData
    assert meta["variant"] == "level_walk"
    assert meta["params"]["speed"] == 1.2 and meta["params"]["seed"] == 3
    assert list(meta["params"]["tags"]) == ["a", "b"]
    assert list(meta["stageNames"]) == ["LDS", "RDS", "RSS"]
    np.testing.assert_allclose(list(meta["stageTimes"]), level["stage_time"])
    np.testing.assert_allclose(list(meta["gravity"]), level["gravity"])
    assert meta["slopeAngle"] == 0.0


def test_validators_report_no_errors(level_file, slope_file):
    try:
        from pxr import UsdValidation
    except ImportError:                                   # older usd-core
        from pxr import UsdUtils
        for f in (level_file, slope_file):
            checker = UsdUtils.ComplianceChecker()
            checker.CheckCompliance(str(f))
            for w in checker.GetWarnings():
                print("warning:", w)
            assert not checker.GetErrors() and not checker.GetFailedChecks()
        return
    validators = UsdValidation.ValidationRegistry().GetOrLoadAllValidators()
    names = {v.GetMetadata().name for v in validators}
    assert any(n.startswith("usdSkelValidators:") for n in names)
    ctx = UsdValidation.ValidationContext(validators)
    for f in (level_file, slope_file):
        issues = ctx.Validate(Usd.Stage.Open(str(f)))
        errors = [i for i in issues if i.GetType() == UsdValidation.ValidationErrorType.Error]
        for i in issues:
            print(f.name, i.GetType(), i.GetIdentifier(), i.GetMessage())
        assert not errors, [i.GetMessage() for i in errors]
    # negative control: the same validators do flag a skinned mesh outside a SkelRoot
    bad = Usd.Stage.CreateInMemory()
    UsdGeom.SetStageUpAxis(bad, UsdGeom.Tokens.z)
    UsdGeom.SetStageMetersPerUnit(bad, 1.0)
    m = UsdGeom.Mesh.Define(bad, "/M")
    bad.SetDefaultPrim(m.GetPrim())
    UsdSkel.BindingAPI.Apply(m.GetPrim())
    assert any(i.GetType() == UsdValidation.ValidationErrorType.Error for i in ctx.Validate(bad))


@pytest.mark.parametrize("which", ["level", "slope"])
def test_joint_world_transforms_match_results(which, request):
    res = request.getfixturevalue(which)
    stage = Usd.Stage.Open(str(request.getfixturevalue(f"{which}_file")))
    a = SLOPE if which == "slope" else 0.0
    Rw = slope_rotation(a)
    exp_p = np.einsum("ij,tkj->tki", Rw, res["joint_position"])
    exp_R = np.einsum("ij,tkjl->tkil", Rw, res["segment_rotation"])
    for t in range(T):
        mats = _world_joints(stage, t)
        got_p = np.array([list(m.ExtractTranslation()) for m in mats])
        np.testing.assert_allclose(got_p, exp_p[t], atol=1e-5, rtol=0)
        # Gf matrices act on row vectors: the rotation block is R^T
        got_R = np.array([np.array(m.ExtractRotationMatrix()).T for m in mats])
        np.testing.assert_allclose(got_R, exp_R[t], atol=2e-6, rtol=0)


def test_rigid_skinning_follows_joints(slope, slope_file):
    stage = Usd.Stage.Open(str(slope_file))
    cache = UsdSkel.Cache()
    root = UsdSkel.Root(stage.GetPrimAtPath(WALKER_PATH))
    cache.Populate(root, Usd.PrimDefaultPredicate)
    (binding,) = cache.ComputeSkelBindings(root, Usd.PrimDefaultPredicate)
    targets = binding.GetSkinningTargets()
    assert len(targets) == len(slope["joint_names"])
    skel_query = cache.GetSkelQuery(binding.GetSkeleton())
    bind = np.array([list(m.ExtractTranslation()) for m in
                     skel_query.GetJointWorldBindTransforms()])
    Rw = slope_rotation(SLOPE)
    frame = 13
    skin_xf = skel_query.ComputeSkinningTransforms(Usd.TimeCode(frame))
    skel_to_world = UsdGeom.XformCache(frame).GetLocalToWorldTransform(
        binding.GetSkeleton().GetPrim())
    for sq in targets:
        assert sq.IsRigidlyDeformed()
        (j,) = list(sq.GetJointIndicesPrimvar().Get())
        pts = np.array(UsdGeom.Mesh(sq.GetPrim()).GetPointsAttr().Get(), np.float64)
        M = sq.ComputeSkinnedTransform(skin_xf, Usd.TimeCode(frame)) * skel_to_world
        got = np.array([list(M.Transform(Gf.Vec3d(*p))) for p in pts])
        exp = (Rw @ (slope["segment_rotation"][frame, j] @ (pts - bind[j]).T
                     + slope["joint_position"][frame, j][:, None])).T
        np.testing.assert_allclose(got, exp, atol=1e-5, rtol=0)


def test_skeleton_topology_and_rest_pose(level_file, level):
    stage = Usd.Stage.Open(str(level_file))
    skel = UsdSkel.Skeleton(stage.GetPrimAtPath(SKELETON_PATH))
    joints = [str(j) for j in skel.GetJointsAttr().Get()]
    leaves = [j.split("/")[-1] for j in joints]
    assert leaves == list(level["joint_names"])
    assert len(set(leaves)) == len(leaves)
    assert [str(n) for n in skel.GetJointNamesAttr().Get()] == leaves
    index = {p: i for i, p in enumerate(joints)}
    for i, p in enumerate(joints):
        parent = p.rpartition("/")[0]
        exp = level["joint_parent"][i]
        assert (parent == "" and exp == -1) or index[parent] == exp < i
    anim = UsdSkel.Animation(stage.GetPrimAtPath(ANIMATION_PATH))
    assert [str(j) for j in anim.GetJointsAttr().Get()] == joints
    rel = UsdSkel.BindingAPI(skel.GetPrim()).GetAnimationSourceRel().GetTargets()
    assert rel == [Sdf.Path(ANIMATION_PATH)]
    rest = list(skel.GetRestTransformsAttr().Get())
    bind = list(skel.GetBindTransformsAttr().Get())
    for i, p in enumerate(joints):
        parent = p.rpartition("/")[0]
        chain = rest[i] if not parent else rest[i] * bind[index[parent]]
        assert Gf.IsClose(chain, bind[i], 1e-12)
        assert bind[i].GetDeterminant() > 0 and rest[i].GetDeterminant() > 0
        assert Gf.IsClose(rest[i].ExtractRotationMatrix(), Gf.Matrix3d(1.0), 1e-15)
    np.testing.assert_allclose(list(rest[0].ExtractTranslation()), level["joint_position"][0, 0])
    np.testing.assert_allclose([list(r.ExtractTranslation()) for r in rest[1:]],
                               level["joint_offset"][1:], atol=1e-15)
    scales = np.array(anim.GetScalesAttr().Get())
    assert np.all(scales == 1.0)
    # every segment mesh is rigidly bound to its joint, in bind space
    for prim in stage.GetPrimAtPath(WALKER_PATH).GetAllChildren():
        if prim.IsA(UsdGeom.Mesh):
            pytest.fail("meshes are expected under Walker/Body")
    meshes = [p for p in Usd.PrimRange(stage.GetPrimAtPath(WALKER_PATH)) if p.IsA(UsdGeom.Mesh)]
    assert len(meshes) == len(joints)
    for m in meshes:
        api = UsdSkel.BindingAPI(m)
        assert api.GetSkeletonRel().GetTargets() == [Sdf.Path(SKELETON_PATH)]
        assert api.GetJointIndicesPrimvar().GetInterpolation() == UsdGeom.Tokens.constant
        assert list(api.GetJointWeightsPrimvar().Get()) == [1.0]
        assert api.GetGeomBindTransformAttr().Get() == Gf.Matrix4d(1.0)


def test_quaternion_order_roundtrip(level, tmp_path):
    Rz = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])   # 90 deg about z
    np.testing.assert_allclose(matrix_to_quat_xyzw(Rz), [0, 0, math.sqrt(0.5), math.sqrt(0.5)],
                               atol=1e-15)
    res = dict(level)
    rot = res["segment_rotation"].copy()
    rot[:, 0] = Rz                       # root turned 90 deg left, the rest keep their poses
    res["segment_rotation"] = rot
    p = export_usd(res, tmp_path / "rz.usda")
    stage = Usd.Stage.Open(str(p))
    anim = UsdSkel.Animation(stage.GetPrimAtPath(ANIMATION_PATH))
    q = anim.GetRotationsAttr().Get(Usd.TimeCode(0))[0]
    assert isinstance(q, Gf.Quatf)
    assert q.GetReal() == pytest.approx(math.sqrt(0.5), abs=1e-7)
    np.testing.assert_allclose(list(q.GetImaginary()), [0, 0, math.sqrt(0.5)], atol=1e-7)
    x_to = Gf.Rotation(Gf.Quatd(q.GetReal(), Gf.Vec3d(q.GetImaginary()))).TransformDir(
        Gf.Vec3d(1, 0, 0))
    np.testing.assert_allclose(list(x_to), [0, 1, 0], atol=1e-7)
    m = _world_joints(stage, 0)[0]
    np.testing.assert_allclose(np.array(m.ExtractRotationMatrix()).T, Rz, atol=1e-7)


def test_matrix_to_quat_random_rotations():
    rng = np.random.default_rng(0)
    A = rng.normal(size=(500, 3, 3))
    Q, _ = np.linalg.qr(A)
    Q *= np.sign(np.linalg.det(Q))[:, None, None]
    Q[:3] = [np.diag([1.0, -1, -1]), np.diag([-1.0, 1, -1]), np.diag([-1.0, -1, 1])]  # w = 0
    x, y, z, w = np.moveaxis(matrix_to_quat_xyzw(Q), -1, 0)
    R = np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w),
                  2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w),
                  2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1)
    np.testing.assert_allclose(R.reshape(-1, 3, 3), Q, atol=1e-12)
    assert np.all(w >= 0)


def test_slope_transform(slope, slope_file):
    stage = Usd.Stage.Open(str(slope_file))
    assert stage.GetRootLayer().GetFileFormat().formatId == "usdc"
    xf = UsdGeom.XformCache(Usd.TimeCode(0))
    to_world = xf.GetLocalToWorldTransform(stage.GetPrimAtPath(GAIT_PATH))
    g = to_world.TransformDir(Gf.Vec3d(*slope["gravity"]))
    np.testing.assert_allclose(list(g), [0.0, 0.0, -9.81], atol=1e-9, rtol=0)
    assert stage.GetRootLayer().customLayerData["slopeAngle"] == pytest.approx(SLOPE, abs=1e-15)
    ground = UsdGeom.Mesh(stage.GetPrimAtPath(GROUND_PATH))
    pts = np.array(ground.GetPointsAttr().Get(), np.float64)
    M = xf.GetLocalToWorldTransform(ground.GetPrim())
    w = np.array([list(M.Transform(Gf.Vec3d(*p))) for p in pts])
    n = np.cross(w[1] - w[0], w[2] - w[0])
    n /= np.linalg.norm(n)
    exp = slope_rotation(SLOPE) @ np.array([0.0, 0.0, 1.0])
    np.testing.assert_allclose(n, exp, atol=1e-9)
    np.testing.assert_allclose(exp, [-math.sin(SLOPE), 0, math.cos(SLOPE)], atol=1e-15)
    # walking forward goes uphill
    assert (slope_rotation(SLOPE) @ [1.0, 0, 0])[2] > 0
    nrm = np.array(M.TransformDir(Gf.Vec3d(*ground.GetNormalsAttr().Get()[0])))
    np.testing.assert_allclose(nrm, exp, atol=1e-9)


def test_footprints_and_tracks(level, level_file):
    stage = Usd.Stage.Open(str(level_file))
    prints = [p for p in stage.GetPrimAtPath("/Gait/Surface/Footprints").GetChildren()]
    assert sorted(p.GetName() for p in prints) == ["left_00", "right_00"]
    for p in prints:
        pts = np.array(UsdGeom.Mesh(p).GetPointsAttr().Get())
        assert 3 <= len(pts) <= 6 and np.allclose(pts[:, 2], 1e-3)
    com = np.array(UsdGeom.BasisCurves(stage.GetPrimAtPath("/Gait/Surface/Tracks/COM"))
                   .GetPointsAttr().Get(), np.float64)
    np.testing.assert_allclose(com[:, :2], level["com"][:, :2], atol=1e-6)
    assert np.all(com[:, 2] == 0)
    zmp = UsdGeom.BasisCurves(stage.GetPrimAtPath("/Gait/Surface/Tracks/ZMP"))
    assert zmp.GetTypeAttr().Get() == UsdGeom.Tokens.linear
    np.testing.assert_allclose(np.array(zmp.GetPointsAttr().Get()), level["zmp"], atol=1e-6)


def test_frame_rate_rounding_and_resampling(level, tmp_path):
    res = dict(level)
    res["time"] = np.arange(T) / 30.0
    stage = Usd.Stage.Open(str(export_usd(res, tmp_path / "r30.usda")))
    assert stage.GetTimeCodesPerSecond() == 30.0 and stage.GetEndTimeCode() == T - 1
    stage = Usd.Stage.Open(str(export_usd(level, tmp_path / "r50.usda", fps=50)))
    assert stage.GetTimeCodesPerSecond() == 50.0
    assert stage.GetStartTimeCode() == 0 and stage.GetEndTimeCode() == (T - 1) // 2
    for k in (0, 4, 9):                  # 50 fps frame k is 100 Hz frame 2k
        got = np.array([list(m.ExtractTranslation()) for m in _world_joints(stage, k)])
        np.testing.assert_allclose(got, level["joint_position"][2 * k], atol=1e-5)


def test_atomic_write_overwrite_and_errors(level, slope, tmp_path):
    p = tmp_path / "gait.usda"
    export_usd(level, p)
    stage = Usd.Stage.Open(str(p))         # keep the old layer alive in this process
    export_usd(slope, p)
    assert os.listdir(tmp_path) == ["gait.usda"]
    again = Usd.Stage.Open(str(p))
    assert again.GetRootLayer().customLayerData["slopeAngle"] == pytest.approx(SLOPE)
    del stage
    np.savez(tmp_path / "results.npz", **level)
    out = export_usd(tmp_path / "results.npz", tmp_path / "from_npz.usdc")
    reopened = Usd.Stage.Open(str(out))
    meta = reopened.GetRootLayer().customLayerData
    assert meta["variant"] == tmp_path.name
    with pytest.raises(ValueError, match="usda"):
        export_usd(level, tmp_path / "gait.txt")
    bad = dict(level)
    del bad["segment_rotation"]
    with pytest.raises(ValueError, match="segment_rotation"):
        export_usd(bad, tmp_path / "bad.usda")
    assert not (tmp_path / "bad.usda").exists()
