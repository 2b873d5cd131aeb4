"""Anthropometric variants: batched scalings of one base skeleton.

A variant never changes topology, only the numbers: segment lengths (joint
offsets, COM offsets and contact points carried by a segment scale with that
segment's length factor), and segment masses. So B different bodies are one
Skeleton with a batch dim, and one solve handles them all.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, replace

import torch

from .skeleton import Skeleton

# named groups of segments a factor key may refer to, besides segment and mass-table names
_LIMBS = {
    "leg": ("thigh", "shank", "foot_toes"),
    "arm": ("upper_arm", "forearm_hand"),
}


@dataclass(frozen=True)
class Anthropometry:
    """One body, as factors on the base model.

    stature: body height [m]; every length is multiplied by stature / reference_stature.
    body_mass: total mass [kg]; masses are rescaled (after `mass_factors`) to sum to it.
    length_factors / mass_factors: {key: factor}; a key is a segment name (``thigh_l``),
        a mass-table group (``thigh``: both sides), ``left`` / ``right`` (every segment of
        that side), or a limb with a side (``leg_l``, ``arm_r``). Factors multiply.
    """

    stature: float | None = None
    body_mass: float | None = None
    length_factors: Mapping[str, float] = field(default_factory=dict)
    mass_factors: Mapping[str, float] = field(default_factory=dict)


def factor_keys(skel: Skeleton) -> list[str]:
    """Every key allowed in `length_factors` / `mass_factors`."""
    keys = list(skel.segment_names) + sorted(set(skel.segment_group)) + ["left", "right"]
    keys += [f"{limb}_{s}" for limb in _LIMBS for s in ("l", "r")]
    return keys


def _members(skel: Skeleton, key: str) -> list[int]:
    S = range(len(skel.segment_names))
    if key in skel.segment_names:
        return [skel.segment_names.index(key)]
    if key in skel.segment_group:
        return [i for i in S if skel.segment_group[i] == key]
    if key in ("left", "right"):
        return [i for i in S if skel.segment_side[i] == key[0]]
    limb, _, side = key.rpartition("_")
    if limb in _LIMBS and side in ("l", "r"):
        return [i for i in S if skel.segment_group[i] in _LIMBS[limb] and skel.segment_side[i] == side]
    raise ValueError(f"anthropometry factor key {key!r} is unknown; allowed: "
                     f"{', '.join(factor_keys(skel))}")


def _factors(skel: Skeleton, factors: Mapping[str, float], what: str) -> list[float]:
    out = [1.0] * len(skel.segment_names)
    for key, f in factors.items():
        if not isinstance(f, (int, float)) or isinstance(f, bool) or not f > 0:
            raise ValueError(f"{what}.{key} = {f!r}: must be a number > 0")
        for i in _members(skel, key):
            out[i] *= float(f)
    return out


def scale_skeleton(base: Skeleton, variants: Sequence[Anthropometry]) -> Skeleton:
    """Bodies scaled from a B=1 base: returns a Skeleton with B = len(variants).

    Args:
        base: B=1 skeleton.
        variants: one Anthropometry per body.
    Returns:
        Skeleton whose dof_offset (B, D, 3), segment_mass (B, S), segment_com (B, S, 3),
        point_local (B, P, 3) hold the scaled bodies.
    """
    if base.batch_size != 1:
        raise ValueError(f"scale_skeleton needs a B=1 base skeleton, got B={base.batch_size}")
    if len(variants) == 0:
        raise ValueError("scale_skeleton needs at least one Anthropometry")
    lf, mf, total = [], [], []
    for v in variants:
        s = 1.0
        if v.stature is not None:
            if not v.stature > 0:
                raise ValueError(f"stature = {v.stature!r}: must be > 0 m")
            s = v.stature / base.reference_stature
        lf.append([s * f for f in _factors(base, v.length_factors, "length_factors")])
        mf.append(_factors(base, v.mass_factors, "mass_factors"))
        if v.body_mass is not None and not v.body_mass > 0:
            raise ValueError(f"body_mass = {v.body_mass!r}: must be > 0 kg")
        total.append(v.body_mass)
    opts = dict(dtype=base.dtype, device=base.device)
    lf = torch.tensor(lf, **opts)  # (B, S)
    mass = base.segment_mass * torch.tensor(mf, **opts)  # (B, S)
    target = torch.tensor([t if t is not None else float("nan") for t in total], **opts)
    rescale = torch.where(torch.isnan(target), torch.ones_like(target), target / mass.sum(-1))
    mass = mass * rescale[:, None]
    # a joint offset lives in the parent segment's frame: it scales with the parent's length
    parent_seg = base.segment_parent[base.dof_segment]  # (D,)
    off_f = torch.where(parent_seg >= 0, lf[:, parent_seg.clamp(min=0)], torch.ones_like(lf[:, :1]))
    return replace(
        base,
        dof_offset=base.dof_offset * off_f[..., None],
        segment_mass=mass,
        segment_com=base.segment_com * lf[..., None],
        point_local=base.point_local * lf[:, base.point_segment][..., None],
    )
