"""Stepping plans: stage sequences, contact sets (Table 1) and BOS edges (Table 2).

Stages: LDS / RDS double support with the left / right foot in front, LSS / RSS
single support on the left / right foot. The contact set of a stage is fixed
(Sec. 3.3.1), and samples are uniform inside each time segment (Eq. 40), so
which points are in contact at a sample never depends on the design variables.

Deviations from the paper's tables, both fixed here once:
- Table 1 labels its last row RDS; its contents (all left points, no right) are LSS.
- Table 2's LDS row (LH2-LB1, LB1-RT1, RT1-RT2, ...) is not convex in the order
  it lists the points; the row used here is the mirror image of the RDS row
  (which is consistent with the other rows): RB1-LH2, LH2-LB2, LB2-LB1, LB1-RT2,
  RT2-RB2, RB2-RB1.
Edges are oriented so that b(x, x1, x2) <= 0 inside (Eq. 10b, clockwise seen from above).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from ..model.skeleton import FOOT_POINT_NAMES

STAGES = ("LDS", "LSS", "RDS", "RSS")

# Table 1 (with the last row read as LSS). Columns in FOOT_POINT_NAMES order.
CONTACT_TABLE = {
    "RDS": "NNYYYY" + "YYYYNN",
    "RSS": "NNNNNN" + "YYYYYY",
    "LDS": "YYYYNN" + "NNYYYY",
    "LSS": "YYYYYY" + "NNNNNN",
}

# Table 2, edges (eta_1, eta_2); LDS mirrored from RDS, see the module docstring.
BOS_TABLE = {
    "LSS": (("LH2", "LT2"), ("LT2", "LT1"), ("LT1", "LH1"), ("LH1", "LH2")),
    "RSS": (("RH1", "RT1"), ("RT1", "RT2"), ("RT2", "RH2"), ("RH2", "RH1")),
    "LDS": (("RB1", "LH2"), ("LH2", "LB2"), ("LB2", "LB1"), ("LB1", "RT2"),
            ("RT2", "RB2"), ("RB2", "RB1")),
    "RDS": (("LB2", "LT2"), ("LT2", "RB1"), ("RB1", "RB2"), ("RB2", "RH2"),
            ("RH2", "LB1"), ("LB1", "LB2")),
}
MAX_BOS_EDGES = 6


@dataclass(frozen=True)
class SteppingPlan:
    """A sequence of G stages, each split into `segments_per_stage` spline segments.

    stages: (G,) stage names.
    contact: (G, P) bool, points in ground contact in each stage.
    bos_edges: (G, 6, 2) long point indices of each BOS edge (padded).
    bos_mask: (G, 6) bool, which edges are real.
    """

    stages: tuple[str, ...]
    contact: torch.Tensor
    bos_edges: torch.Tensor
    bos_mask: torch.Tensor

    @property
    def n_stages(self) -> int:
        return len(self.stages)

    def swing_counts(self) -> dict[str, int]:
        """Number of swings of each foot: the left swings in RSS, the right in LSS."""
        return {"L": self.stages.count("RSS"), "R": self.stages.count("LSS")}


def make_plan(stages) -> SteppingPlan:
    """Build a plan from a stage list such as ["LDS", "LSS", "RDS", ...]."""
    stages = tuple(stages)
    if not stages:
        raise ValueError("a stepping plan needs at least one stage")
    for i, s in enumerate(stages):
        if s not in STAGES:
            raise ValueError(f"stages[{i}] = {s!r}: allowed {list(STAGES)}")
    for i in range(1, len(stages)):
        a, b = stages[i - 1], stages[i]
        ok = {"LDS": ("LSS",), "LSS": ("RDS",), "RDS": ("RSS",), "RSS": ("LDS",)}[a]
        if b not in ok:
            raise ValueError(f"stages[{i}] = {b!r} cannot follow {a!r}; after {a} comes {ok[0]}")
    idx = {n: i for i, n in enumerate(FOOT_POINT_NAMES)}
    contact = torch.tensor([[c == "Y" for c in CONTACT_TABLE[s]] for s in stages])
    edges = torch.zeros(len(stages), MAX_BOS_EDGES, 2, dtype=torch.long)
    mask = torch.zeros(len(stages), MAX_BOS_EDGES, dtype=torch.bool)
    for g, s in enumerate(stages):
        for e, (a, b) in enumerate(BOS_TABLE[s]):
            edges[g, e] = torch.tensor([idx[a], idx[b]])
            mask[g, e] = True
    return SteppingPlan(stages, contact, edges, mask)


def walk_stages(n_steps: int = 3, first_stance: str = "L") -> tuple[str, ...]:
    """Stage sequence of an n-step walk starting in double support.

    `first_stance="L"` starts in LDS (left foot in front) and then stands on the
    left while the right foot swings: the paper's 3-step plan is
    LDS-LSS-RDS-RSS-LDS-LSS-RDS.
    """
    if int(n_steps) != n_steps or n_steps < 1:
        raise ValueError(f"n_steps = {n_steps!r}: must be an integer >= 1")
    if first_stance not in ("L", "R"):
        raise ValueError(f"first_stance = {first_stance!r}: allowed 'L' or 'R'")
    cycle = ["LDS", "LSS", "RDS", "RSS"]
    start = 0 if first_stance == "L" else 2
    return tuple(cycle[(start + k) % 4] for k in range(2 * n_steps + 1))


PAPER_STAGES = walk_stages(3, "L")
