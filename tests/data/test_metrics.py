"""Gait metrics on a hand-made walk whose answers are known."""

import math

import numpy as np
import pytest

from torchgait.export.metrics import METRIC_DOCS, gait_metrics

POINTS = ["LH1", "LH2", "LB1", "LB2", "LT1", "LT2", "RH1", "RH2", "RB1", "RB2", "RT1", "RT2"]
DOFS = ["hip_extension_r", "knee_extension_r", "ankle_plantarflexion_r",
        "hip_extension_l", "knee_extension_l", "ankle_plantarflexion_l", "pelvis_tx"]


def one_step_walk():
    """2 s: double support 0-0.5 s, the right foot swings 0.5-1.5 s by 0.6 m, double support."""
    t = np.linspace(0.0, 2.0, 201)
    right_down = (t < 0.5 - 1e-9) | (t >= 1.5 - 1e-9)
    contact = np.zeros((len(t), 12), dtype=bool)
    contact[:, :6] = True
    contact[:, 6:] = right_down[:, None]
    fp = np.zeros((len(t), 12, 3))
    fp[:, 6:, 0] = np.clip((t - 0.5) / 1.0, 0.0, 1.0)[:, None] * 0.6
    fp[:, :6, 0] = 0.3
    com = np.zeros((len(t), 3))
    com[:, 0] = 0.15 * t
    q = np.zeros((len(t), len(DOFS)))
    q[:, 0] = -0.3 * np.sin(np.pi * t)            # hip: flexion peak 0.3 rad at t = 0.5
    q[(t > 1.0), 0] = 0.2 * np.sin(np.pi * t[t > 1.0]) ** 2  # extension peak 0.2 rad at 1.5
    q[:, 1] = -0.5 * np.sin(np.pi * t / 2)        # knee flexion peak 0.5 rad at t = 1
    q[:, 2] = 0.1 - 0.25 * t / 2                  # ankle: plantar 0.1 at 0, dorsi 0.15 at 2
    return {"time": t, "foot_point_names": np.array(POINTS), "contact": contact,
            "foot_point": fp, "stage_time": np.array([0.0, 0.5, 1.5, 2.0]), "com": com,
            "q": q, "dof_names": np.array(DOFS)}


def test_known_walk():
    m = gait_metrics(one_step_walk())
    assert m["n_steps"] == 1
    assert m["stride_length_m"] == pytest.approx(0.6)
    assert m["cadence_steps_per_min"] == pytest.approx(30.0)
    assert m["speed_m_s"] == pytest.approx(0.15)
    assert m["stance_time_s"] == pytest.approx(1.0)   # the right foot: 0.5 + 0.5 s
    assert m["swing_time_s"] == pytest.approx(1.0)
    assert m["stance_swing_ratio"] == pytest.approx(1.0)
    assert m["double_support_time_s"] == pytest.approx(1.0)
    assert m["single_support_time_s"] == pytest.approx(1.0)
    assert m["peak_hip_flexion_r_deg"] == pytest.approx(math.degrees(0.3))
    assert m["peak_hip_extension_r_deg"] == pytest.approx(math.degrees(0.2))
    assert m["peak_knee_flexion_r_deg"] == pytest.approx(math.degrees(0.5))
    assert m["peak_ankle_plantarflexion_r_deg"] == pytest.approx(math.degrees(0.1))
    assert m["peak_ankle_dorsiflexion_r_deg"] == pytest.approx(math.degrees(0.15))
    assert m["peak_knee_flexion_l_deg"] == pytest.approx(0.0)
    assert set(m) == set(METRIC_DOCS)


def test_no_swing_gives_nan_not_zero():
    a = one_step_walk()
    a["contact"][:] = True
    m = gait_metrics(a)
    assert m["n_steps"] == 0 and m["cadence_steps_per_min"] == 0.0
    assert math.isnan(m["stride_length_m"]) and math.isnan(m["stance_swing_ratio"])
    assert m["double_support_time_s"] == pytest.approx(2.0)
