"""Constraint families, one function each, every residual in its own physical unit.

Each function is a pure function of tensors and returns residuals whose sign
convention is fixed by the family's kind: equality (h = 0) or inequality
(g <= 0). The registry FAMILIES gives, per family, the kind, the unit and the
default tolerance at which a solve is called feasible; the penalty divides each
residual by its tolerance, so one weight schedule serves all families.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch


@dataclass(frozen=True)
class Family:
    kind: str        # "eq" or "ineq"
    unit: str
    tol: float       # feasibility tolerance, in `unit`
    doc: str


FAMILIES = {
    "zmp": Family("ineq", "m", 1e-3, "ZMP inside the BOS, signed distance to each edge (Eq. 28)"),
    "fca": Family("ineq", "m", 1e-3, "foot collision avoidance (Eq. 29)"),
    "joint_limits": Family("ineq", "rad|m", 1e-4, "joint limits (Eq. 30)"),
    "toe_target": Family("eq", "m", 1e-3, "initial / final left toe LT1 location (Eq. 31)"),
    "static_velocity": Family("eq", "rad/s|m/s", 1e-3, "zero qd at start and end (Eq. 32)"),
    "static_acceleration": Family("eq", "rad/s^2|m/s^2", 1e-2, "zero qdd at start and end (Eq. 32)"),
    "yaw": Family("ineq", "N m", 1e-3, "|yaw moment about the ZMP| <= Y_max (Eqs. 33-34)"),
    "friction": Family("ineq", "1", 1e-3,
                       "(|F_t| - mu F_n) / body weight <= 0 (Eqs. 35-36; also F_n > 0)"),
    "contact_slip": Family("eq", "m/s", 1e-3, "in-plane velocity of contact points (Eq. 41)"),
    "contact_height": Family("eq", "m", 1e-3, "height of contact points above the surface"),
    "contact_drift": Family("eq", "m", 1e-3,
                            "in-plane displacement of a contact point since it touched down"),
    "swing_clearance": Family("ineq", "m", 1e-3, "points not in contact are not below the surface"),
    "duration": Family("ineq", "s", 1e-9, "stage durations >= d_min (held by construction)"),
}


def edge_distance(x: torch.Tensor, x1: torch.Tensor, x2: torch.Tensor, eps: float = 1e-9):
    """Signed distance of x from the line x1-x2 in the ground plane (Eq. 10b, normalised).

    b = n . [(x - x2) x (x1 - x2)] / |x1 - x2|, n = e_z; <= 0 on the inner side of an edge
    oriented clockwise seen from above. The paper's b is not divided by the edge length;
    dividing makes it a distance in metres, so its tolerance means the same for every edge.

    Args: x, x1, x2: (..., 3) [m]. Returns: (...) [m].
    """
    a = x - x2
    e = x1 - x2
    cross = a[..., 0] * e[..., 1] - a[..., 1] * e[..., 0]
    return cross / torch.sqrt(e[..., 0] ** 2 + e[..., 1] ** 2 + eps ** 2)


def zmp_in_bos(zmp: torch.Tensor, points: torch.Tensor, edges: torch.Tensor,
               mask: torch.Tensor) -> torch.Tensor:
    """ZMP constraint g = b(x_D, x_eta1, x_eta2) <= 0 for every BOS edge (Eq. 28).

    Args:
        zmp: (B, N, 3) [m]; points: (B, N, P, 3) foot points [m];
        edges: (N, E, 2) long point indices per sample; mask: (N, E) real edges.
    Returns: (B, N, E) [m], 0 on padded edges.
    """
    B, N = zmp.shape[:2]
    idx = edges.reshape(N, -1)                                    # (N, E*2)
    pts = torch.gather(points, 2, idx[None, :, :, None].expand(B, N, idx.shape[-1], 3))
    pts = pts.reshape(B, N, edges.shape[1], 2, 3)
    d = edge_distance(zmp[:, :, None, :], pts[..., 0, :], pts[..., 1, :])
    return d * mask.to(d.dtype)


# Eq. 29 as (tested point, medial edge back point, medial edge front point, side):
# a left-foot point must lie left of (>=) the right foot's medial line and a right-foot
# point right of the left foot's. The paper's g1, g2 list the right foot's edge in the
# order that makes b > 0 for a normal stance under Table 2's sign convention; the
# orientation here is the one that is <= 0 when the feet do not cross.
FCA_TRIPLES = (("LH1", "RT1", "RH1"), ("LT1", "RT1", "RB1"),
               ("RH1", "LH1", "LT1"), ("RT1", "LH1", "LT1"))


def foot_collision(points: torch.Tensor, point_names) -> torch.Tensor:
    """Foot collision avoidance g^FCA <= 0 (Eq. 29). points: (B, N, P, 3) -> (B, N, 4) [m]."""
    ix = {n: i for i, n in enumerate(point_names)}
    out = [edge_distance(points[:, :, ix[p]], points[:, :, ix[a]], points[:, :, ix[b]])
           for p, a, b in FCA_TRIPLES]
    return torch.stack(out, -1)


def joint_limits(q: torch.Tensor, lower: torch.Tensor, upper: torch.Tensor) -> torch.Tensor:
    """g^JAL <= 0 (Eq. 30). q: (B, N, D); lower, upper: (D,) -> (B, N, 2D) [rad or m]."""
    return torch.cat([lower - q, q - upper], -1)


def toe_target(lt1_start: torch.Tensor, lt1_end: torch.Tensor, x_init: torch.Tensor,
               x_final: torch.Tensor) -> torch.Tensor:
    """h^IFL = 0 (Eq. 31). lt1_*: (B, 3); x_*: (B, 3) -> (B, 6) [m]."""
    return torch.cat([lt1_start - x_init, lt1_end - x_final], -1)


def static_ends(qd_ends: torch.Tensor) -> torch.Tensor:
    """h^SIF = 0 (Eq. 32) for one derivative order. qd_ends: (B, 2, D) -> (B, 2D)."""
    return qd_ends.flatten(1)


YAW_ROWS = ("split", "abs")


def yaw_moment(yaw: torch.Tensor, y_max: torch.Tensor, rows: str = "split") -> torch.Tensor:
    """|Y_D| <= Y_max (Eq. 33, written in N m rather than its square) as residual rows <= 0.

    yaw: (B, N); y_max: (B,). rows "split" (the default): (B, 2N), Y_D - Y_max at every
    sample, then -Y_D - Y_max; "abs": (B, N), |Y_D| - Y_max. Both give the same violation at
    every sample (the larger of a split pair is the abs row). Y_max is small (the paper's
    0.01 N m, ten tolerances), so a solved walk's yaw moment sits at one bound or the other
    at most samples and a step that moves it by more than Y_max crosses Y_D = 0, where the
    abs row's derivative flips sign: its linearisation, the LM's model, is then wrong by up
    to twice the change. Each split row is linear in Y_D, and the active-set step sees the
    opposite bound as its own row (docs/benchmark_notes.md, "The yaw bound as two rows").
    """
    if rows == "split":
        return torch.cat([yaw - y_max[:, None], -yaw - y_max[:, None]], -1)
    if rows == "abs":
        return yaw.abs() - y_max[:, None]
    raise ValueError(f"yaw rows = {rows!r}: allowed {', '.join(map(repr, YAW_ROWS))}")


def friction(tangential: torch.Tensor, normal: torch.Tensor, mu: torch.Tensor,
             weight: torch.Tensor) -> torch.Tensor:
    """(|F_t| - mu F_n) / W <= 0 (Eq. 35 without the squares, which would accept F_n < 0).

    tangential, normal: (B, N) [N]; mu, weight: (B,) -> (B, N) [1]. Also demands F_n > 0.
    """
    return (tangential - mu[:, None] * normal) / weight[:, None]


def contact_slip(point_vel: torch.Tensor, contact: torch.Tensor) -> torch.Tensor:
    """In-plane velocity of points in contact, = 0 (Eq. 41).

    point_vel: (B, N, P, 3) [m/s]; contact: (N, P) bool -> (B, N, P, 2), 0 off contact.
    Components rather than the norm of Eq. 41: the norm has no gradient at 0.
    """
    return point_vel[..., :2] * contact[None, :, :, None].to(point_vel.dtype)


def contact_height(point_pos: torch.Tensor, contact: torch.Tensor) -> torch.Tensor:
    """Height of points in contact, = 0. point_pos: (B, N, P, 3) -> (B, N, P) [m]."""
    return point_pos[..., 2] * contact[None].to(point_pos.dtype)


def swing_clearance(point_pos: torch.Tensor, contact: torch.Tensor) -> torch.Tensor:
    """-z <= 0 for points not in contact. point_pos: (B, N, P, 3) -> (B, N, P) [m]."""
    return -point_pos[..., 2] * (~contact)[None].to(point_pos.dtype)


def contact_anchor(contact: torch.Tensor) -> torch.Tensor:
    """(N, P) long: for each instant and point, the first instant of its current contact run.

    contact: (N, P) bool, instants in time order. Off contact the instant itself.
    """
    N, P = contact.shape
    idx = torch.arange(N, device=contact.device)[:, None].expand(N, P)
    start = contact.clone()
    start[1:] &= ~contact[:-1]                       # a run starts where contact begins
    first = torch.where(start | ~contact, idx, torch.zeros_like(idx))
    return torch.cummax(first, dim=0).values


def contact_drift(point_pos: torch.Tensor, contact: torch.Tensor,
                  anchor: torch.Tensor) -> torch.Tensor:
    """In-plane displacement of points in contact since their touchdown, = 0.

    Eq. 41 asks for zero velocity; at a finite set of samples that alone lets a stance foot
    slide between them. Holding each contact point at the place where its contact run began
    closes that gap (and is what "no slip" means for the stance foot as a whole).
    point_pos: (B, N, P, 3) [m]; contact: (N, P) bool; anchor: (N, P) long from
    `contact_anchor` -> (B, N, P, 2) [m], 0 off contact and at touchdown.
    """
    B, N, P, _ = point_pos.shape
    ref = point_pos[..., :2].gather(1, anchor[None, :, :, None].expand(B, N, P, 2))
    return (point_pos[..., :2] - ref) * contact[None, :, :, None].to(point_pos.dtype)
