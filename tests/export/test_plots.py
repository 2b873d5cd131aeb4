"""Tests of torchgait.export.plots on a small synthetic (but consistent) results dict."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest
from PIL import Image

from torchgait.export import plots

DOF_NAMES = [
    "pelvis_rotation", "pelvis_list", "pelvis_tilt", "spine1_flexion", "spine1_bending",
    "spine2_flexion", "spine2_rotation", "spine3_rotation", "shoulder_flexion_r",
    "shoulder_abduction_r", "elbow_flexion_r", "hip_abduction_r", "hip_rotation_r",
    "hip_extension_r", "knee_extension_r", "ankle_plantarflexion_r", "ankle_inversion_r",
    "toe_extension_r", "shoulder_flexion_l", "shoulder_abduction_l", "elbow_flexion_l",
    "hip_abduction_l", "hip_rotation_l", "hip_extension_l", "knee_extension_l",
    "ankle_plantarflexion_l", "ankle_inversion_l", "toe_extension_l", "pelvis_tx", "pelvis_ty",
    "pelvis_tz",
]
JOINT_NAMES = ["root", "spine1", "spine2", "spine3", "shoulder_r", "elbow_r", "hip_r", "knee_r",
               "ankle_r", "toe_r", "shoulder_l", "elbow_l", "hip_l", "knee_l", "ankle_l", "toe_l"]
JOINT_PARENT = [-1, 0, 1, 2, 3, 4, 0, 6, 7, 8, 3, 10, 0, 12, 13, 14]
SEGMENT_NAMES = ["pelvis", "lumbar", "abdomen", "thorax", "upperarm_r", "forearm_r", "thigh_r",
                 "shank_r", "foot_r", "toes_r", "upperarm_l", "forearm_l", "thigh_l", "shank_l",
                 "foot_l", "toes_l"]
FOOT_POINT_NAMES = ["LH1", "LH2", "LB1", "LB2", "LT1", "LT2",
                    "RH1", "RH2", "RB1", "RB2", "RT1", "RT2"]


def _foot_track(t, stance_x0, stance_x1, swing_t0, swing_t1):
    """x and z of a foot that is planted at x0, swings in [t0, t1] to x1, then stays."""
    s = np.clip((t - swing_t0) / (swing_t1 - swing_t0), 0.0, 1.0)
    x = stance_x0 + (stance_x1 - stance_x0) * (0.5 - 0.5 * np.cos(np.pi * s))
    z = 0.05 * np.sin(np.pi * s)
    planted = (t <= swing_t0) | (t >= swing_t1)
    return x, z, planted


def _foot_points(x, y, z, left):
    """(T, 6, 3) in the order H1 H2 B1 B2 T1 T2 (1 medial, 2 lateral)."""
    out = 1.0 if left else -1.0  # lateral direction in y
    rel = np.array([[0.0, -0.02], [0.0, 0.03], [0.14, -0.03], [0.14, 0.04],
                    [0.20, -0.02], [0.20, 0.03]])
    p = np.zeros((len(x), 6, 3))
    p[..., 0] = x[:, None] + rel[:, 0]
    p[..., 1] = y + out * rel[:, 1]
    p[..., 2] = z[:, None]
    return p


def make_results(T: int = 40) -> dict:
    """A straight walk: stages LDS LSS RDS RSS, feet alternating, a stick man on top."""
    time = np.linspace(0.0, 1.18, T)
    stage_time = np.array([0.0, 0.3, 0.6, 0.9, 1.18])
    xl, zl, pl = _foot_track(time, 0.3, 0.9, 0.9, 1.18)   # left swings during RSS
    xr, zr, pr = _foot_track(time, 0.0, 0.6, 0.3, 0.6)    # right swings during LSS
    fp = np.concatenate([_foot_points(xl, 0.1, zl, True), _foot_points(xr, -0.1, zr, False)],
                        axis=1)
    contact = np.concatenate([np.repeat(pl[:, None], 6, 1), np.repeat(pr[:, None], 6, 1)], 1)

    root = np.stack([0.1 + 0.45 * time, 0.01 * np.sin(2 * np.pi * time), 0.9 + 0 * time], 1)
    jp = np.zeros((T, 16, 3))
    jp[:, 0] = root
    for j, dz in ((1, 0.1), (2, 0.2), (3, 0.3)):
        jp[:, j] = root + [0, 0, dz]
    swing = 0.1 * np.sin(2 * np.pi * time / 1.18)
    for (sh, el, hip, knee, ank, toe), sign, (fx, fz) in (
            ((4, 5, 6, 7, 8, 9), -1.0, (xr, zr)), ((10, 11, 12, 13, 14, 15), 1.0, (xl, zl))):
        jp[:, sh] = root + [0, sign * 0.17, 0.45]
        jp[:, el] = jp[:, sh] + np.stack([-sign * swing, 0 * time, -0.28 + 0 * time], 1)
        jp[:, hip] = root + [0, sign * 0.09, -0.05]
        jp[:, ank] = np.stack([fx + 0.05, sign * 0.1 + 0 * time, fz + 0.08], 1)
        jp[:, knee] = 0.5 * (jp[:, hip] + jp[:, ank]) + [0.05, 0, 0]
        jp[:, toe] = jp[:, ank] + [0.12, 0, -0.06]
    seg_com = jp.copy()
    for j in (5, 11):  # forearms hang below the elbow
        seg_com[:, j] += [0, 0, -0.12]

    D = len(DOF_NAMES)
    phase = np.linspace(0, np.pi, D)
    w = 2 * np.pi / 1.18
    q = 0.4 * np.sin(w * time[:, None] + phase)
    qd = 0.4 * w * np.cos(w * time[:, None] + phase)
    qdd = -0.4 * w * w * np.sin(w * time[:, None] + phase)
    com = root + [0.0, 0.0, 0.05]
    zmp = com.copy()
    zmp[:, 0] += 0.05 * np.sin(w * time)
    zmp[:, 2] = 0.0
    sample_time = np.linspace(0.0, 1.18, 13)
    return {
        "time": time, "sample_time": sample_time,
        "q": q, "qd": qd, "qdd": qdd, "dof_names": np.array(DOF_NAMES),
        "segment_names": np.array(SEGMENT_NAMES), "segment_mass": np.full(16, 4.0),
        "segment_com": seg_com,
        "joint_names": np.array(JOINT_NAMES), "joint_parent": np.array(JOINT_PARENT),
        "joint_position": jp,
        "foot_point_names": np.array(FOOT_POINT_NAMES), "foot_point": fp, "contact": contact,
        "stage_names": np.array(["LDS", "LSS", "RDS", "RSS"]), "stage_time": stage_time,
        "com": com, "com_acc": np.zeros((T, 3)), "zmp": zmp,
        "gravity": np.array([0.0, 0.0, -9.81]),
        "durations": np.full(12, 0.1), "knots": np.linspace(-0.2, 1.38, 13),
        "control_points": np.zeros((D, 10)),
        "segment_rotation": np.tile(np.eye(3), (T, 16, 1, 1)),
        "joint_offset": np.zeros((16, 3)), "trunk_tilt": np.zeros(T),
    }


@pytest.fixture(scope="module")
def res() -> dict:
    return make_results()


def _png_ok(path, min_w=300, min_h=200):
    assert path.exists() and path.stat().st_size > 1000
    with Image.open(path) as im:
        assert im.format == "PNG"
        w, h = im.size
        assert w >= min_w and h >= min_h, im.size
        assert w <= 4000 and h <= 4000, im.size
    return w, h


SINGLE = [
    ("zmp_plan", plots.plot_zmp_plan),
    ("zmp_time", plots.plot_zmp_time),
    ("durations", plots.plot_durations),
    ("joint_angles", plots.plot_joint_angles),
    ("stick_figures", plots.plot_stick_strip),
]


@pytest.mark.parametrize("name,fn", SINGLE, ids=[n for n, _ in SINGLE])
def test_each_plot_writes_a_png(res, tmp_path, name, fn):
    out = fn(res, tmp_path / f"{name}.png")
    assert out == [tmp_path / f"{name}.png"]
    _png_ok(out[0])
    # atomic writes leave no temporary files behind
    assert sorted(p.name for p in tmp_path.iterdir()) == [f"{name}.png"]


def test_plots_accept_a_path_and_overwrite(res, tmp_path):
    npz = tmp_path / "results.npz"
    np.savez(npz, **res)
    d = plots.load(npz)
    assert type(d) is dict and set(d) == set(res)
    target = tmp_path / "d.png"
    target.write_bytes(b"old")
    plots.plot_durations(npz, target, d_min=0.2)
    _png_ok(target)


def test_plot_all_writes_six_files(res, tmp_path):
    out = plots.plot_all(res, tmp_path / "figs")
    names = sorted(p.name for p in out)
    assert names == sorted(["zmp_plan.png", "zmp_time.png", "durations.png",
                            "joint_angles.png", "stick_figures.png", "walk.gif"])
    for p in out:
        assert p.exists() and p.stat().st_size > 1000
        if p.suffix == ".png":
            _png_ok(p)
    assert sorted(p.name for p in (tmp_path / "figs").iterdir()) == names


def test_gif_has_several_frames(res, tmp_path):
    out = plots.plot_gif(res, tmp_path / "walk.gif", fps=10, max_frames=8)
    with Image.open(out[0]) as im:
        assert im.format == "GIF"
        assert im.n_frames == 8
        assert im.size[0] > 200 and im.size[1] > 150
        frames = []
        for k in (0, im.n_frames - 1):
            im.seek(k)
            frames.append(np.asarray(im.convert("RGB")))
    assert not np.array_equal(frames[0], frames[1])  # the walker moves


def test_convex_hull_square_with_interior_points():
    rng = np.random.default_rng(0)
    square = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]])
    inner = rng.uniform(0.1, 0.9, (20, 2))
    edge = np.array([[0.5, 0.0], [1.0, 0.5], [0.0, 0.25]])  # collinear: dropped
    pts = np.vstack([inner, square, edge, square[:2]])  # with duplicates
    pts = pts[rng.permutation(len(pts))]
    hull = plots.convex_hull(pts)
    assert hull.shape == (4, 2)
    # counter-clockwise from the smallest-x (then smallest-y) vertex
    np.testing.assert_allclose(hull, square)
    x, y = hull[:, 0], hull[:, 1]
    area = 0.5 * np.sum(x * np.roll(y, -1) - np.roll(x, -1) * y)
    assert area == pytest.approx(1.0)  # positive: counter-clockwise


def test_convex_hull_degenerate():
    assert plots.convex_hull(np.zeros((0, 2))).shape == (0, 2)
    assert plots.convex_hull([[1.0, 2.0], [1.0, 2.0]]).shape == (1, 2)
    line = plots.convex_hull([[0, 0], [1, 1], [2, 2], [3, 3]])
    np.testing.assert_allclose(line, [[0, 0], [3, 3]])
    with pytest.raises(ValueError):
        plots.convex_hull(np.zeros((4, 3)))


def test_bos_polygon_double_and_single_support(res):
    k = int(np.argmin(np.abs(res["time"] - 0.45)))  # mid LSS: right foot in the air
    ds = plots.bos_polygon(res, 0)      # LDS: both feet down
    ss = plots.bos_polygon(res, k)
    assert ds[:, 1].min() < -0.1 < 0.1 < ds[:, 1].max()
    assert ss[:, 1].min() > 0.0
    fp = res["foot_point"][k][res["contact"][k]][:, :2]
    assert len(ss) >= 3 and all(any(np.allclose(v, p) for p in fp) for v in ss)


def test_draw_posture(res, tmp_path):
    k = 0
    out = plots.draw_posture(res["joint_position"][k], res["joint_parent"],
                             res["foot_point"][k], tmp_path / "posture.png",
                             title="neutral posture")
    _png_ok(out[0])
    out = plots.draw_posture(res["joint_position"][k], res["joint_parent"], None,
                             tmp_path / "bare.png", joint_names=res["joint_names"],
                             segment_com=res["segment_com"][k])
    _png_ok(out[0])
    with pytest.raises(ValueError):
        plots.draw_posture(np.zeros((5, 3)), np.zeros(4, int), None, tmp_path / "x.png")


@pytest.mark.parametrize("fn,key", [
    (plots.plot_zmp_plan, "zmp"),
    (plots.plot_zmp_time, "contact"),
    (plots.plot_durations, "stage_time"),
    (plots.plot_joint_angles, "qdd"),
    (plots.plot_stick_strip, "joint_parent"),
    (plots.plot_gif, "foot_point"),
    (plots.plot_all, "com"),
])
def test_missing_key_is_named(res, tmp_path, fn, key):
    bad = {k: v for k, v in res.items() if k != key}
    with pytest.raises((KeyError, ValueError), match=key):
        fn(bad, tmp_path / "x.png") if fn is not plots.plot_all else fn(bad, tmp_path)
    assert not any(p.suffix in (".png", ".gif") for p in tmp_path.rglob("*"))


def test_inconsistent_shapes_are_named(res, tmp_path):
    bad = dict(res, zmp=res["zmp"][:-3])
    with pytest.raises(ValueError, match="zmp"):
        plots.plot_zmp_time(bad, tmp_path / "x.png")
    bad = dict(res, stage_time=res["stage_time"][:-1])
    with pytest.raises(ValueError, match="stage_time"):
        plots.plot_durations(bad, tmp_path / "x.png")
    bad = dict(res, dof_names=np.array([n.replace("knee", "kn") for n in DOF_NAMES]))
    with pytest.raises(ValueError, match="knee_extension_r"):
        plots.plot_joint_angles(bad, tmp_path / "x.png")


def test_import_does_not_touch_pyplot():
    code = ("import sys; import torchgait.export.plots; "
            "assert 'matplotlib.pyplot' not in sys.modules; print('ok')")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0 and "ok" in r.stdout, r.stderr


def test_com_is_projected_along_gravity_on_a_slope(res, tmp_path):
    level, label = plots._com_ground(res)
    np.testing.assert_allclose(level[:, :2], res["com"][:, :2])
    assert "ground projection" in label
    a = 0.15
    slope = dict(res, gravity=9.81 * np.array([-np.sin(a), 0.0, -np.cos(a)]))
    proj, label = plots._com_ground(slope)
    assert "gravity" in label
    np.testing.assert_allclose(proj[:, 2], 0.0, atol=1e-12)
    np.testing.assert_allclose(proj[:, 0], res["com"][:, 0] - res["com"][:, 2] * np.tan(a))
    _png_ok(plots.plot_stick_strip(slope, tmp_path / "s.png", n=3)[0])
