"""Gait metrics of one variant, from its dense results arrays (the results.npz contract).

Everything here is numpy on the arrays that `dense_arrays` returns, so the same numbers
come out of a results.npz, a dataset group or a fresh solve. Units are in the names
(`_m`, `_s`, `_deg`, `_per_min`); `METRIC_DOCS` says what each one is.

Conventions:
- A foot is in contact at a frame when any of its six points is (`contact`, planned);
  a swing is a maximal run of frames with the foot off the ground.
- Stride length: the forward (ground-frame x, along the surface) displacement of a foot
  over one swing, the mean of its six points, averaged over every swing of both feet.
  A start-stop walk's first and last swings are shorter than the steady ones.
- Cadence: swings (steps) per minute of the whole walk, 60 * n_steps / total_time.
- Stance and swing times come from the plan's stage durations (`stage_time`): a foot
  is in stance during a stage when it is in contact at the stage's middle frame.
  stance_swing_ratio = stance / swing time of the feet that swing, summed over them.
- Peak angles, degrees, from q of the named DOFs: flexion is the negative of
  hip_extension_* and knee_extension_*, dorsiflexion the negative of
  ankle_plantarflexion_* (the model's signs, configs/models/kim2008.yaml).
"""

from __future__ import annotations

import math

import numpy as np

# (column, dof, sign): peak of sign * q[dof] over the walk, in degrees
_PEAKS = (
    ("peak_hip_flexion", "hip_extension", -1.0),
    ("peak_hip_extension", "hip_extension", 1.0),
    ("peak_knee_flexion", "knee_extension", -1.0),
    ("peak_ankle_dorsiflexion", "ankle_plantarflexion", -1.0),
    ("peak_ankle_plantarflexion", "ankle_plantarflexion", 1.0),
)

METRIC_DOCS = {
    "n_steps": ("1", "swings (steps) of both feet"),
    "stride_length_m": ("m", "mean forward displacement of a foot over one swing"),
    "cadence_steps_per_min": ("1/min", "60 * n_steps / total time"),
    "speed_m_s": ("m/s", "forward displacement of the whole-body COM / total time"),
    "stance_time_s": ("s", "stance time of the feet that swing, mean per foot"),
    "swing_time_s": ("s", "swing time of the feet that swing, mean per foot"),
    "stance_swing_ratio": ("1", "stance / swing time of the feet that swing"),
    "double_support_time_s": ("s", "total duration of the stages with both feet down"),
    "single_support_time_s": ("s", "total duration of the stages with one foot down"),
}
for _col, _dof, _sign in _PEAKS:
    for _side, _word in (("r", "right"), ("l", "left")):
        METRIC_DOCS[f"{_col}_{_side}_deg"] = (
            "deg", f"max of {'-' if _sign < 0 else ''}q[{_dof}_{_side}] ({_word})")


def _runs(mask: np.ndarray) -> list[tuple[int, int]]:
    """[start, stop) of every maximal run of True in a (T,) bool array."""
    m = np.concatenate([[False], mask, [False]]).astype(np.int8)
    d = np.diff(m)
    return list(zip(np.flatnonzero(d == 1), np.flatnonzero(d == -1), strict=True))


def foot_contact(arrays: dict) -> dict[str, np.ndarray]:
    """{"L": (T,) bool, "R": (T,) bool}: a foot is down when any of its points is."""
    names = [str(n) for n in arrays["foot_point_names"]]
    c = np.asarray(arrays["contact"], dtype=bool)
    return {s: c[:, [i for i, n in enumerate(names) if n.startswith(s)]].any(1) for s in "LR"}


def gait_metrics(arrays: dict) -> dict[str, float]:
    """The METRIC_DOCS metrics of one variant. arrays: its results arrays (numpy).

    Inputs used: time (T,), foot_point (T, 12, 3), foot_point_names, contact (T, 12),
    stage_time (G+1,), com (T, 3), q (T, D), dof_names. Metrics that a walk does not
    define (a stride without a swing) are nan.
    """
    t = np.asarray(arrays["time"], dtype=float)
    total = float(t[-1] - t[0])
    names = [str(n) for n in arrays["foot_point_names"]]
    fp = np.asarray(arrays["foot_point"], dtype=float)
    down = foot_contact(arrays)
    strides = []
    for side, mask in down.items():
        x = fp[:, [i for i, n in enumerate(names) if n.startswith(side)], 0].mean(1)
        for a, b in _runs(~mask):
            if a > 0 and b < len(t):  # a swing that starts and ends on the ground
                strides.append(x[b] - x[a - 1])
    n_steps = len(strides)
    out = {
        "n_steps": float(n_steps),
        "stride_length_m": float(np.mean(strides)) if strides else math.nan,
        "cadence_steps_per_min": 60.0 * n_steps / total if total > 0 else math.nan,
    }
    com = np.asarray(arrays["com"], dtype=float)
    out["speed_m_s"] = float(com[-1, 0] - com[0, 0]) / total if total > 0 else math.nan

    st = np.asarray(arrays["stage_time"], dtype=float)
    dur = np.diff(st)
    mid = np.clip(np.searchsorted(t, 0.5 * (st[:-1] + st[1:])), 0, len(t) - 1)
    stage_down = {s: m[mid] for s, m in down.items()}          # (G,) per foot
    swinging = [s for s in "LR" if not stage_down[s].all()]
    stance = sum(float(dur[stage_down[s]].sum()) for s in swinging)
    swing = sum(float(dur[~stage_down[s]].sum()) for s in swinging)
    k = max(len(swinging), 1)
    out["stance_time_s"] = stance / k if swinging else math.nan
    out["swing_time_s"] = swing / k if swinging else math.nan
    out["stance_swing_ratio"] = stance / swing if swing > 0 else math.nan
    both = stage_down["L"] & stage_down["R"]
    out["double_support_time_s"] = float(dur[both].sum())
    out["single_support_time_s"] = float(dur[~both].sum())

    dofs = [str(n) for n in arrays["dof_names"]]
    q = np.asarray(arrays["q"], dtype=float)
    for col, dof, sign in _PEAKS:
        for side in "rl":
            name = f"{dof}_{side}"
            out[f"{col}_{side}_deg"] = (float(np.degrees((sign * q[:, dofs.index(name)]).max()))
                                        if name in dofs else math.nan)
    return out
