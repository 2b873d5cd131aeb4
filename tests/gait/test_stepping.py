"""Stepping plans: stage sequences, Table 1 contact sets and Table 2 BOS edges."""

import pytest
import torch

from torchgait.gait.constraints import edge_distance
from torchgait.gait.stepping import (
    BOS_TABLE,
    CONTACT_TABLE,
    MAX_BOS_EDGES,
    PAPER_STAGES,
    STAGES,
    make_plan,
    walk_stages,
)
from torchgait.model import FOOT_POINT_NAMES, forward_kinematics, load_skeleton

IDX = {n: i for i, n in enumerate(FOOT_POINT_NAMES)}


@pytest.fixture(scope="module")
def skel():
    return load_skeleton(dtype=torch.float64)


@pytest.fixture(scope="module")
def neutral_points(skel):
    """(P, 3) foot points of the neutral standing model, soles on z = 0."""
    q = torch.zeros(1, 1, skel.n_dof, dtype=torch.float64)
    q[..., skel.dof_index("pelvis_tz")] = skel.standing_height()
    return forward_kinematics(skel, q).point_pos[0, 0]


def stance_points(points, stage):
    """A plausible stance for `stage`: the front foot of a double support 0.3 m ahead."""
    pts = points.clone()
    if stage == "LDS":
        pts[:6, 0] += 0.3
    elif stage == "RDS":
        pts[6:, 0] += 0.3
    return pts


# ---------------------------------------------------------------- stage sequences

def test_walk_stages_three_steps_is_the_papers_plan():
    paper = ("LDS", "LSS", "RDS", "RSS", "LDS", "LSS", "RDS")
    assert walk_stages(3) == paper
    assert PAPER_STAGES == paper
    assert walk_stages(1) == ("LDS", "LSS", "RDS")
    assert walk_stages(1, "R") == ("RDS", "RSS", "LDS")


@pytest.mark.parametrize("n", [0, -1, 1.5])
def test_walk_stages_rejects_bad_step_counts(n):
    with pytest.raises(ValueError, match="n_steps"):
        walk_stages(n)


def test_walk_stages_rejects_bad_first_stance():
    with pytest.raises(ValueError, match="first_stance"):
        walk_stages(1, "X")


def test_make_plan_accepts_every_walk():
    for n in (1, 2, 3):
        for f in ("L", "R"):
            plan = make_plan(walk_stages(n, f))
            assert plan.n_stages == 2 * n + 1


def test_make_plan_rejects_unknown_stage_naming_its_index():
    with pytest.raises(ValueError, match=r"stages\[2\].*'XSS'"):
        make_plan(["LDS", "LSS", "XSS"])


def test_make_plan_rejects_wrong_order_naming_its_index():
    # LSS must be followed by RDS
    with pytest.raises(ValueError, match=r"stages\[2\] = 'LDS'.*'LSS'"):
        make_plan(["LDS", "LSS", "LDS"])
    with pytest.raises(ValueError, match=r"stages\[1\]"):
        make_plan(["LDS", "RDS"])


def test_make_plan_rejects_empty():
    with pytest.raises(ValueError):
        make_plan([])


# ---------------------------------------------------------------- Table 1

def contact_names(plan, g):
    return {n for n, c in zip(FOOT_POINT_NAMES, plan.contact[g].tolist(), strict=False) if c}


def test_contact_sets_match_table_1():
    plan = make_plan(["LDS", "LSS", "RDS", "RSS"])
    assert plan.contact.shape == (4, 12) and plan.contact.dtype == torch.bool
    # LDS: left (front) foot on heel and ball, right (rear) foot on ball and toes
    assert contact_names(plan, 0) == {"LH1", "LH2", "LB1", "LB2", "RB1", "RB2", "RT1", "RT2"}
    # LSS (Table 1's mislabelled last row): every left point, no right point
    assert contact_names(plan, 1) == {"LH1", "LH2", "LB1", "LB2", "LT1", "LT2"}
    # RDS: left B and T, right H and B
    assert contact_names(plan, 2) == {"LB1", "LB2", "LT1", "LT2", "RH1", "RH2", "RB1", "RB2"}
    # RSS: every right point, no left point
    assert contact_names(plan, 3) == {"RH1", "RH2", "RB1", "RB2", "RT1", "RT2"}


def test_swing_counts():
    plan = make_plan(walk_stages(3))
    assert plan.swing_counts() == {"L": 1, "R": 2}


def test_plan_edges_follow_table_2():
    plan = make_plan(STAGES)
    assert plan.bos_edges.shape == (4, MAX_BOS_EDGES, 2)
    for g, s in enumerate(STAGES):
        n = len(BOS_TABLE[s])
        assert plan.bos_mask[g].tolist() == [True] * n + [False] * (MAX_BOS_EDGES - n)
        got = [(FOOT_POINT_NAMES[a], FOOT_POINT_NAMES[b]) for a, b in plan.bos_edges[g, :n].tolist()]
        assert got == list(BOS_TABLE[s])
    assert [len(BOS_TABLE[s]) for s in STAGES] == [6, 4, 6, 4]


def test_lds_row_is_the_mirror_of_rds():
    swap = lambda n: ("R" if n[0] == "L" else "L") + n[1:]  # noqa: E731
    mirrored = {(swap(a), swap(b)) for a, b in BOS_TABLE["RDS"]}
    # mirroring reverses the orientation: edge (a, b) becomes (b', a')
    assert {(b, a) for a, b in mirrored} == set(BOS_TABLE["LDS"])
    assert {(b, a) for a, b in ((swap(a), swap(b)) for a, b in BOS_TABLE["RSS"])} \
        == set(BOS_TABLE["LSS"])


# ---------------------------------------------------------------- BOS geometry

@pytest.mark.parametrize("stage", STAGES)
def test_bos_is_a_closed_convex_clockwise_polygon(stage, neutral_points):
    pts = stance_points(neutral_points, stage)
    edges = BOS_TABLE[stage]
    # a closed chain: every edge starts where the previous one ends
    for e0, e1 in zip(edges, edges[1:] + edges[:1], strict=False):
        assert e0[1] == e1[0]
    verts = torch.stack([pts[IDX[a]] for a, _ in edges])
    centroid = verts.mean(0)
    for a, b in edges:
        assert float(edge_distance(centroid, pts[IDX[a]], pts[IDX[b]])) < -0.01
    cross = []
    for (a0, b0), (a1, b1) in zip(edges, edges[1:] + edges[:1], strict=False):
        u, v = pts[IDX[b0]] - pts[IDX[a0]], pts[IDX[b1]] - pts[IDX[a1]]
        cross.append(float(u[0] * v[1] - u[1] * v[0]))
    # clockwise seen from above: every turn is to the right
    assert all(c < 0 for c in cross), cross


def _assert_contacts_inside(stage, neutral_points):
    pts = stance_points(neutral_points, stage)
    plan = make_plan([stage])
    e = plan.bos_edges[0, plan.bos_mask[0]]
    x1, x2 = pts[e[:, 0]], pts[e[:, 1]]
    for n in contact_names(plan, 0):
        d = edge_distance(pts[IDX[n]][None], x1, x2)
        assert float(d.max()) <= 1e-12, (stage, n, d.tolist())
    # and a point 1 m away from the feet is outside in every direction
    c = pts[plan.contact[0]].mean(0)
    for dx, dy in ((1, 0), (-1, 0), (0, 1), (0, -1)):
        far = c + torch.tensor([dx, dy, 0.0], dtype=pts.dtype)
        assert float(edge_distance(far[None], x1, x2).max()) > 0.5


@pytest.mark.parametrize("stage", ["LDS", "RDS"])
def test_double_support_contact_points_lie_in_the_bos(stage, neutral_points):
    _assert_contacts_inside(stage, neutral_points)


@pytest.mark.parametrize("stage", ["LSS", "RSS"])
def test_single_support_contact_points_lie_in_the_bos(stage, neutral_points):
    _assert_contacts_inside(stage, neutral_points)


@pytest.mark.parametrize("stage", ["LSS", "RSS"])
def test_single_support_corner_points_lie_in_the_bos(stage, neutral_points):
    # the heel and toe points (the ones Table 2 uses) are on or inside the BOS
    pts = stance_points(neutral_points, stage)
    plan = make_plan([stage])
    e = plan.bos_edges[0, plan.bos_mask[0]]
    for n in contact_names(plan, 0) - {stage[0] + "B1", stage[0] + "B2"}:
        assert float(edge_distance(pts[IDX[n]][None], pts[e[:, 0]], pts[e[:, 1]]).max()) <= 1e-12


def test_contact_table_strings_are_well_formed():
    for _s, row in CONTACT_TABLE.items():
        assert len(row) == len(FOOT_POINT_NAMES) and set(row) <= {"Y", "N"}
