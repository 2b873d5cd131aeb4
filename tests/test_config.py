"""Tests for torchgait.config: schema, defaults, validation messages, sweeps, fuzzing."""

import copy
import dataclasses
import functools
import math
import pickle
import subprocess
import sys
from pathlib import Path

import pytest
import yaml
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from torchgait import config as C
from torchgait.config import (
    ConfigError,
    RunConfig,
    config_from_dict,
    expand_variants,
    load_config,
    with_overrides,
)

REPO = Path(__file__).resolve().parents[1]
CONFIGS = REPO / "configs"
KIM = CONFIGS / "models" / "kim2008.yaml"
PAPER = ("level.yaml", "slope_015.yaml", "slope_030.yaml")


def _error(data, **kw) -> str:
    with pytest.raises(ConfigError) as e:
        config_from_dict(data, **kw)
    return str(e.value)


def _write(tmp_path, text, name="cfg.yaml") -> Path:
    p = tmp_path / name
    p.write_text(text)
    return p


# --------------------------------------------------------------------------- shipped configs

@pytest.mark.parametrize("name, slope", zip(PAPER, (0.0, 0.15, 0.30), strict=True))
def test_paper_configs(name, slope):
    cfg = load_config(CONFIGS / name)
    assert cfg.name == Path(name).stem
    assert cfg.path == (CONFIGS / name).resolve()
    assert cfg.model_path == KIM.resolve()
    assert cfg.plan.n_steps == 3 and cfg.plan.first_stance == "L"
    assert cfg.plan.start_toe == (-0.5, 0.0, 0.0) and cfg.plan.end_toe == (0.5, 0.0, 0.0)
    assert cfg.surface.slope == slope and cfg.surface.slope_unit == "rise_over_run"
    assert cfg.surface.friction == 0.45
    assert cfg.gait.d_min == 0.1 and cfg.gait.y_max == 0.01
    assert cfg.cost.weights() == {"utp": 1.0}
    assert cfg.model.anthropometry == C.AnthropometrySection()
    assert cfg.sweep == {}
    assert [v.name for v in expand_variants(cfg)] == [cfg.name]
    # the three walks differ in the slope only (Sec. 4.2)
    level = load_config(CONFIGS / "level.yaml")
    assert dataclasses.replace(cfg, name="level", surface=level.surface, path=level.path) == level


def test_sweep_config():
    cfg = load_config(CONFIGS / "sweep_slope_stature.yaml")
    assert cfg.sweep == {"slope": [0.0, 0.05, 0.10, 0.15], "stature": [1.55, 1.70, 1.85]}
    variants = expand_variants(cfg)
    assert len(variants) == 12
    assert len({v.name for v in variants}) == 12
    assert variants[0].name == "sweep_slope_stature__slope0_stature1.55"
    assert variants[4].name == "sweep_slope_stature__slope0.05_stature1.7"
    grid = [(v.config.surface.slope, v.config.model.anthropometry.stature) for v in variants]
    assert grid == [(s, h) for s in (0.0, 0.05, 0.10, 0.15) for h in (1.55, 1.70, 1.85)]
    for v in variants:
        assert v.params == {"slope": v.config.surface.slope,
                            "stature": v.config.model.anthropometry.stature}
        assert v.config.sweep == {} and v.config.name == v.name
        assert v.config.gait == cfg.gait and v.config.model_path == cfg.model_path


# --------------------------------------------------------------------------- defaults

def test_defaults_as_documented():
    cfg = config_from_dict({})
    assert cfg == RunConfig()
    assert cfg.name == "run" and cfg.path is None and cfg.model_path is None
    assert cfg.model.file is None
    a = cfg.model.anthropometry
    assert (a.stature, a.body_mass, a.length_factors, a.mass_factors) == (None, None, {}, {})
    p = cfg.plan
    assert (p.n_steps, p.first_stance, p.start_toe, p.end_toe, p.step_length, p.step_width) == (
        3, "L", (-0.5, 0.0, 0.0), (0.5, 0.0, 0.0), None, None)
    assert (cfg.surface.slope, cfg.surface.slope_unit, cfg.surface.friction) == (
        0.0, "rise_over_run", 0.45)
    assert (cfg.gait.d_min, cfg.gait.y_max, cfg.gait.max_total_time) == (0.1, 0.01, None)
    assert (cfg.cost.utp, cfg.cost.joint_acceleration, cfg.cost.total_time) == (1.0, 0.0, 0.0)
    d = cfg.discretization
    assert (d.segments_per_stage, d.samples_per_segment, d.tolerances) == (6, 1, {})
    s = cfg.solver
    assert s.lm_step == "active_set"
    assert (s.lm_jacobian, s.lm_geodesic) == ("pointwise", 0.0)
    assert (s.lm_damping, s.lm_damping_switch) == ("adaptive", 10.0)
    assert s.cost_scale == 1e-3
    assert (s.method, s.inner, s.kinematic_phase, s.feasibility_phase, s.rho_init, s.rho_growth,
            s.rho_max, s.max_outer, s.max_inner, s.max_iter, s.max_evals, s.history,
            s.warm_start, s.continuation) == ("al", "lm", False, True, 10.0, 4.0, 1e9, 30, 20,
                                              300, 600, 30, None, None)
    o = cfg.output
    assert (o.rate_hz, o.usd, o.plots, o.gif) == (100.0, "usda", True, True)
    assert (cfg.run.dtype, cfg.run.device, cfg.run.batch_size) == ("float64", "cpu", 64)
    assert cfg.sweep == {}


def test_partial_sections_keep_other_defaults(tmp_path):
    cfg = config_from_dict({"cost": {"total_time": 0.5}, "surface": None,
                            "model": {"anthropometry": {"length_factors": None}}})
    assert cfg.cost.weights() == {"utp": 1.0, "total_time": 0.5}
    assert cfg.cost.utp_top == "spine3"
    assert config_from_dict({"cost": {"utp_top": "shoulders"}}).cost.weights() == {"utp": 1.0}
    assert cfg.surface == C.SurfaceSection()
    # name defaults to the file stem, made filesystem-safe
    assert load_config(_write(tmp_path, "plan: {n_steps: 2}\n", "my walk.yaml")).name == "my_walk"


def test_normalised_values():
    cfg = config_from_dict({"surface": {"slope": 0, "friction": 1}, "output": {"rate_hz": 60},
                            "plan": {"end_toe": [1, 0, 0]}})
    assert type(cfg.surface.slope) is float and type(cfg.output.rate_hz) is float
    assert cfg.plan.end_toe == (1.0, 0.0, 0.0) and isinstance(cfg.plan.end_toe, tuple)
    assert config_from_dict({"output": {"usd": None}}).output.usd == "none"
    assert math.isclose(config_from_dict({"surface": {"slope": 0.15}}).surface.slope_angle,
                        math.atan(0.15))
    assert config_from_dict({"surface": {"slope": 0.15, "slope_unit": "radians"}}
                            ).surface.slope_angle == 0.15


# --------------------------------------------------------------------------- bad configs
# (data, substrings the message must hold: the key path, the value, what is allowed)

BAD = {
    "top-level typo": ({"surfce": {"slope": 0.1}},
                       ["surfce", "unknown top-level key", "did you mean 'surface'?"]),
    "nested typo": ({"surface": {"slop": 0.1}},
                    ["surface.slop = 0.1", "unknown key in surface", "did you mean 'slope'?"]),
    "deep typo": ({"model": {"anthropometry": {"statur": 1.7}}},
                  ["model.anthropometry.statur = 1.7", "did you mean 'stature'?"]),
    "string slope": ({"surface": {"slope": "steep"}},
                     ["surface.slope = 'steep'", "must be a number > -1 and < 1"]),
    "bool friction": ({"surface": {"friction": True}},
                      ["surface.friction = True", "must be a number > 0", "not a number"]),
    "float n_steps": ({"plan": {"n_steps": 3.0}},
                      ["plan.n_steps = 3.0", "must be an integer >= 1", "write 3"]),
    "bool batch_size": ({"run": {"batch_size": True}},
                        ["run.batch_size = True", "must be an integer >= 1"]),
    "negative mass": ({"model": {"anthropometry": {"body_mass": -5}}},
                      ["model.anthropometry.body_mass = -5", "> 10 and < 300 [kg]"]),
    "tiny stature": ({"model": {"anthropometry": {"stature": 0.5}}},
                     ["model.anthropometry.stature = 0.5", "> 0.5 and < 2.5 [m]"]),
    "slope 1": ({"surface": {"slope": 1.0}}, ["surface.slope = 1.0", "> -1 and < 1"]),
    "slope -1.5": ({"surface": {"slope": -1.5}}, ["surface.slope = -1.5", "> -1 and < 1"]),
    "nan slope": ({"surface": {"slope": float("nan")}}, ["surface.slope = nan", "a number"]),
    "d_min 0": ({"gait": {"d_min": 0}}, ["gait.d_min = 0", "must be a number > 0 [s]"]),
    "friction 0": ({"surface": {"friction": 0.0}}, ["surface.friction = 0.0", "> 0"]),
    "rho_growth 1": ({"solver": {"rho_growth": 1}}, ["solver.rho_growth = 1", "> 1"]),
    "polish rtol": ({"solver": {"polish_cost_rtol": -0.1}},
                    ["solver.polish_cost_rtol = -0.1", ">= 0"]),
    "polish phase": ({"solver": {"polish_phase": "yes"}}, ["solver.polish_phase = 'yes'"]),
    "negative cost": ({"cost": {"utp": -1}}, ["cost.utp = -1", ">= 0"]),
    "unknown cost term": ({"cost": {"jerk": 1}}, ["cost.jerk = 1", "unknown key in cost"]),
    "utp top": ({"cost": {"utp_top": "neck"}}, ["cost.utp_top = 'neck'", "spine3", "shoulders"]),
    "length factor 3": ({"model": {"anthropometry": {"length_factors": {"thigh": 3}}}},
                        ["model.anthropometry.length_factors.thigh = 3", "> 0 and < 3"]),
    "tolerance family": ({"discretization": {"tolerances": {"zmpp": 1e-3}}},
                         ["discretization.tolerances.zmpp = 0.001", "did you mean 'zmp'?"]),
    "tolerance 0": ({"discretization": {"tolerances": {"zmp": 0}}},
                    ["discretization.tolerances.zmp = 0", "> 0"]),
    "max total time": ({"gait": {"max_total_time": 8.0}},
                       ["gait.max_total_time = 8.0", "not supported yet", "cost.total_time"]),
    "max total time swept": ({"sweep": {"gait.max_total_time": [6.0, 8.0]}},
                             ["sweep.gait.max_total_time", "cannot be swept", "not supported"]),
    "yaw rows": ({"discretization": {"yaw_rows": "square"}},
                 ["discretization.yaw_rows = 'square'", "must be one of 'split', 'abs'"]),
    "unknown method": ({"solver": {"method": "newton"}},
                       ["solver.method = 'newton'", "must be one of 'al', 'penalty'"]),
    "unknown lm jacobian": ({"solver": {"lm_jacobian": "reverse"}},
                            ["solver.lm_jacobian = 'reverse'",
                             "must be one of 'pointwise', 'colours', 'direct'"]),
    "negative row scale": ({"solver": {"lm_row_scale": -1}},
                           ["solver.lm_row_scale = -1", ">= 0"]),
    "negative geodesic": ({"solver": {"lm_geodesic": -0.5}},
                          ["solver.lm_geodesic = -0.5", ">= 0"]),
    "jacobian reuse 1": ({"solver": {"lm_reuse": 1}}, ["solver.lm_reuse = 1", ">= 0 and < 1"]),
    "unknown damping": ({"solver": {"lm_damping": "levenberg"}},
                        ["solver.lm_damping = 'levenberg'", "adaptive", "marquardt"]),
    "unknown damping update": ({"solver": {"lm_damping_update": "nielsen"}},
                               ["solver.lm_damping_update = 'nielsen'", "gain", "fixed"]),
    "zero damping switch": ({"solver": {"lm_damping_switch": 0}},
                            ["solver.lm_damping_switch = 0", "> 0"]),
    "damping run below 1": ({"solver": {"lm_damping_run": 0.5}},
                            ["solver.lm_damping_run = 0.5", ">= 1"]),
    "unknown lm factor": ({"solver": {"lm_factor": "sparse"}},
                          ["solver.lm_factor = 'sparse'", "'envelope', 'dense'"]),
    "unknown lm step": ({"solver": {"lm_step": "dogleg"}},
                        ["solver.lm_step = 'dogleg'", "must be one of 'hinge', 'active_set'"]),
    "unknown usd": ({"output": {"usd": "usdz"}}, ["output.usd = 'usdz'", "'usda', 'usdc', 'none'"]),
    "unknown stance": ({"plan": {"first_stance": "left"}}, ["plan.first_stance = 'left'", "'L', 'R'"]),
    "bad device": ({"run": {"device": "gpu"}}, ["run.device = 'gpu'", "'cpu', 'cuda' or 'cuda:N'"]),
    "bad dtype": ({"run": {"dtype": "float16"}}, ["run.dtype = 'float16'", "'float32', 'float64'"]),
    "plots not bool": ({"output": {"plots": "yes"}}, ["output.plots = 'yes'", "true or false"]),
    "short vector": ({"plan": {"end_toe": [0.5, 0.0]}},
                     ["plan.end_toe = [0.5, 0.0]", "a list of 3 numbers [m]"]),
    "vector entry": ({"plan": {"start_toe": [0, "x", 0]}}, ["plan.start_toe[1] = 'x'", "a number"]),
    "section not mapping": ({"surface": 0.3}, ["surface = 0.3", "must be a mapping"]),
    "bad name": ({"name": "a/b"}, ["name = 'a/b'", "letters, digits"]),
    "missing model file": ({"model": {"file": "models/nope.yaml"}},
                           ["model.file = 'models/nope.yaml'", "no such file",
                            str(CONFIGS / "models" / "nope.yaml")]),
    "missing warm start": ({"solver": {"warm_start": "runs/old/results.npz"}},
                           ["solver.warm_start = 'runs/old/results.npz'", "no such file"]),
    "continuation without sweep": ({"solver": {"continuation": "slope"}},
                                   ["solver.continuation = 'slope'", "needs a sweep"]),
    "continuation unknown axis": ({"solver": {"continuation": "stature"},
                                   "sweep": {"slope": [0.0, 0.1]}},
                                  ["solver.continuation = 'stature'",
                                   "one of the sweep's axes as written (slope) or null"]),
    "continuation one value": ({"solver": {"continuation": "slope"}, "sweep": {"slope": [0.1]}},
                               ["solver.continuation = 'slope'", "sweep.slope has one value"]),
    "continuation not a string": ({"solver": {"continuation": 3}},
                                  ["solver.continuation = 3", "non-empty string or null"]),
    "heads without continuation": ({"solver": {"continuation_heads": "stature"},
                                    "sweep": {"slope": [0.0, 0.1], "stature": [1.6, 1.8]}},
                                   ["solver.continuation_heads = 'stature'",
                                    "needs solver.continuation"]),
    "heads along the continuation": ({"solver": {"continuation": "slope",
                                                 "continuation_heads": "slope"},
                                      "sweep": {"slope": [0.0, 0.1], "stature": [1.6, 1.8]}},
                                     ["solver.continuation_heads = 'slope'",
                                      "another sweep axis than solver.continuation ('slope')"]),
    "heads unknown axis": ({"solver": {"continuation": "slope", "continuation_heads": "mu"},
                            "sweep": {"slope": [0.0, 0.1], "stature": [1.6, 1.8]}},
                           ["solver.continuation_heads = 'mu'",
                            "one of the sweep's axes as written (slope, stature) or null"]),
    "heads one value": ({"solver": {"continuation": "slope", "continuation_heads": "stature"},
                         "sweep": {"slope": [0.0, 0.1], "stature": [1.6]}},
                        ["solver.continuation_heads = 'stature'", "sweep.stature has one value"]),
    "non-mapping top level": ([1, 2], ["top level = [1, 2]", "must be a mapping"]),
    "non-string key": ({3: 1}, ["[3] = 1", "keys must be strings"]),
    "sweep unknown axis": ({"sweep": {"slop": [0.1]}},
                           ["sweep.slop = [0.1]", "unknown sweep axis", "did you mean 'slope'?"]),
    "sweep unknown path": ({"sweep": {"surface.slop": [0.1]}},
                           ["sweep.surface.slop", "unknown sweep axis", "'surface.slope'"]),
    "sweep empty list": ({"sweep": {"slope": []}},
                         ["sweep.slope = []", "must be a non-empty list of values"]),
    "sweep not a list": ({"sweep": {"slope": 0.1}}, ["sweep.slope = 0.1", "non-empty list"]),
    "sweep out of range": ({"sweep": {"slope": [0.0, 2.0]}},
                           ["sweep.slope[1] = 2.0", "must be a number > -1 and < 1"]),
    "sweep wrong type": ({"sweep": {"stature": [1.7, "tall"]}},
                         ["sweep.stature[1] = 'tall'", "> 0.5 and < 2.5 [m]"]),
    "sweep vector component": ({"sweep": {"end_toe_x": [0.5, None]}},
                               ["sweep.end_toe_x[1] = None", "must be a number"]),
    "sweep n_steps": ({"sweep": {"n_steps": [2, 3]}},
                      ["sweep.n_steps = [2, 3]", "cannot be swept", "problem structure"]),
    "sweep n_steps path": ({"sweep": {"plan.n_steps": [2, 3]}}, ["problem structure"]),
    "sweep shared setting": ({"sweep": {"solver.rho_init": [1, 10]}},
                             ["sweep.solver.rho_init", "cannot be swept", "batched solve"]),
    "sweep duplicate value": ({"sweep": {"slope": [0.1, 0.10]}},
                              ["sweep.slope[1] = 0.1", "duplicate of sweep.slope[0]"]),
    "sweep same target": ({"sweep": {"slope": [0.1], "surface.slope": [0.2]}},
                          ["sweep.surface.slope", "same value as sweep.slope"]),
    "sweep section": ({"sweep": {"surface": [0.1]}}, ["sweep.surface", "is a section"]),
    "sweep mapping": ({"sweep": {"model.anthropometry.length_factors": [{"leg_l": 1.1}]}},
                      ["is a mapping", "sweep one of its entries"]),
    "sweep bad index": ({"sweep": {"plan.end_toe[3]": [0.1]}}, ["has no component [3]"]),
    "sweep not mapping": ({"sweep": [0.1, 0.2]}, ["sweep = [0.1, 0.2]", "must be a mapping"]),
}


@pytest.mark.parametrize("case", list(BAD))
def test_bad_config(case):
    data, parts = BAD[case]
    msg = _error(data, source="bad.yaml")
    assert msg.startswith("bad.yaml: ")
    for part in parts:
        assert part in msg, f"{part!r} not in {msg!r}"


def test_error_carries_fields_and_pickles():
    with pytest.raises(ConfigError) as e:
        config_from_dict({"surface": {"slope": 2}}, source="x.yaml")
    err = e.value
    assert isinstance(err, ValueError)
    assert (err.source, err.key, err.value) == ("x.yaml", "surface.slope", 2)
    assert str(pickle.loads(pickle.dumps(err))) == str(err)


@pytest.mark.parametrize("text, parts", [
    ("- 1\n- 2\n", ["top level = [1, 2]", "must be a mapping"]),
    ("just a string\n", ["top level = 'just a string'", "must be a mapping"]),
    ("", ["empty"]),
    ("surface: {slope: 0.1\nplan: {}\n", ["not valid YAML", "line"]),
    ("surface:\n  slope: 0.1\n slope: 0.2\n", ["not valid YAML"]),
    ("surface: {slope: 0.1}\nsurface: {slope: 0.2}\n", ["not valid YAML", "duplicate key 'surface'"]),
    ("surface: !!python/object:os.system {}\n", ["not valid YAML"]),
])
def test_bad_file(tmp_path, text, parts):
    p = _write(tmp_path, text)
    with pytest.raises(ConfigError) as e:
        load_config(p)
    msg = str(e.value)
    assert msg.startswith(str(p)), msg
    for part in parts:
        assert part in msg, f"{part!r} not in {msg!r}"


def test_missing_and_unreadable_file(tmp_path):
    with pytest.raises(ConfigError, match="nope.yaml: config file not found"):
        load_config(tmp_path / "nope.yaml")
    with pytest.raises(ConfigError, match="is a directory"):
        load_config(tmp_path)
    (tmp_path / "bin.yaml").write_bytes(b"\xff\xfe\x00bad")
    with pytest.raises(ConfigError, match="bin.yaml"):
        load_config(tmp_path / "bin.yaml")


def test_yaml_exponent_without_dot_is_a_float(tmp_path):
    cfg = load_config(_write(tmp_path, "solver: {rho_max: 1e8}\ngait: {y_max: 1e-2}\n"))
    assert cfg.solver.rho_max == 1e8 and cfg.gait.y_max == 0.01
    # quoted, it stays a string, and a string is not a number
    with pytest.raises(ConfigError, match="solver.rho_max = '1e8'"):
        load_config(_write(tmp_path, "solver: {rho_max: '1e8'}\n"))


def test_cost_scale_reaches_the_solver_and_must_be_positive(tmp_path):
    from torchgait.api import solver_settings

    cfg = load_config(_write(tmp_path, "solver: {cost_scale: 1e-6}\n"))
    assert cfg.solver.cost_scale == 1e-6 and solver_settings(cfg).cost_scale == 1e-6
    for bad in ("0", "-1", "'small'"):
        with pytest.raises(ConfigError, match=r"solver.cost_scale = .*must be a number > 0"):
            load_config(_write(tmp_path, f"solver: {{cost_scale: {bad}}}\n"))


def test_yaw_rows_reach_the_problem():
    from torchgait.api import problem_settings

    assert problem_settings(config_from_dict({})).yaw_rows == "split"
    cfg = config_from_dict({"discretization": {"yaw_rows": "abs"}})
    assert cfg.discretization.yaw_rows == "abs" and problem_settings(cfg).yaw_rows == "abs"


# --------------------------------------------------------------------------- paths

def test_model_file_resolution(tmp_path):
    # relative to the config's folder first ...
    (tmp_path / "models").mkdir()
    own = tmp_path / "models" / "kim2008.yaml"
    own.write_text(KIM.read_text())
    cfg = load_config(_write(tmp_path, "model: {file: models/kim2008.yaml}\n"))
    assert cfg.model_path == own.resolve() and cfg.model.file == "models/kim2008.yaml"
    # ... then the repository's configs/ folder
    other = tmp_path / "elsewhere"
    other.mkdir()
    cfg = load_config(_write(other, "model: {file: models/kim2008.yaml}\n"))
    assert cfg.model_path == KIM.resolve()
    # absolute paths, and base_dir for dicts
    assert config_from_dict({"model": {"file": str(own)}}).model_path == own.resolve()
    assert config_from_dict({"model": {"file": "models/kim2008.yaml"}},
                            base_dir=tmp_path).model_path == own.resolve()
    assert "model.file = 3" in _error({"model": {"file": 3}})


def test_warm_start(tmp_path):
    npz = tmp_path / "results.npz"
    npz.write_bytes(b"")
    cfg = load_config(_write(tmp_path, "solver: {warm_start: results.npz}\n"))
    assert cfg.solver.warm_start == npz.resolve()
    msg = _error({"solver": {"warm_start": "results.npz"}}, base_dir=tmp_path / "x")
    assert "solver.warm_start = 'results.npz'" in msg and "no such file" in msg


# --------------------------------------------------------------------------- sweeps

def test_sweep_grid_order_names_and_values():
    base = {"name": "grid",
            "model": {"anthropometry": {"length_factors": {"thigh": 1.1}}},
            "sweep": {"leg_length_left": [0.9, 1.0], "end_toe_x": [0.4, 0.5, 0.6],
                      "surface.friction": [0.45, 0.8]}}
    cfg = config_from_dict(base)
    variants = expand_variants(cfg)
    assert len(variants) == 2 * 3 * 2
    names = [v.name for v in variants]
    assert len(set(names)) == len(names)
    assert names == [v.name for v in expand_variants(config_from_dict(base))]  # stable
    assert names[0] == "grid__leg_length_left0.9_end_toe_x0.4_friction0.45"
    assert names[-1] == "grid__leg_length_left1_end_toe_x0.6_friction0.8"
    for v in variants:
        c = v.config
        assert c.model.anthropometry.length_factors == {"thigh": 1.1,
                                                        "leg_l": v.params["leg_length_left"]}
        assert c.plan.end_toe == (v.params["end_toe_x"], 0.0, 0.0)
        assert c.surface.friction == v.params["surface.friction"]
        assert c.sweep == {} and c.name == v.name
    # the base is untouched
    assert cfg.model.anthropometry.length_factors == {"thigh": 1.1} and cfg.plan.end_toe[0] == 0.5
    # last axis fastest
    assert [v.params["surface.friction"] for v in variants[:4]] == [0.45, 0.8, 0.45, 0.8]


def test_sweep_names_are_compact_and_safe():
    cfg = config_from_dict({"name": "s", "sweep": {
        "plan.start_toe": [[-0.5, 0, 0], [-0.4, 0.1, 0]], "step_length": [None, 0.6],
        "gait.y_max": [1e-5, 0.01]}})
    names = [v.name for v in expand_variants(cfg)]
    assert names[0] == "s__start_toe-0.5,0,0_step_lengthnone_y_max1e-05"
    assert all(all(ch.isalnum() or ch in "._+=,-" for ch in n) for n in names)
    # two paths ending alike get longer labels
    cfg = config_from_dict({"sweep": {"model.anthropometry.length_factors.leg_l": [1.1],
                                      "model.anthropometry.mass_factors.leg_l": [0.9]}})
    (v,) = expand_variants(cfg)
    assert v.name == "run__length_factors.leg_l1.1_mass_factors.leg_l0.9"
    assert v.config.model.anthropometry.mass_factors == {"leg_l": 0.9}


def test_no_sweep_is_one_variant():
    cfg = config_from_dict({"name": "one", "surface": {"slope": 0.1}})
    (v,) = expand_variants(cfg)
    assert (v.name, v.params, v.config) == ("one", {}, cfg)


# --------------------------------------------------------------------------- overrides, dumps

def test_with_overrides():
    cfg = load_config(CONFIGS / "sweep_slope_stature.yaml")
    new = with_overrides(cfg, device="cuda:1", dtype="float32", batch_size=16)
    assert (new.run.device, new.run.dtype, new.run.batch_size) == ("cuda:1", "float32", 16)
    assert dataclasses.replace(new, run=cfg.run) == cfg
    assert with_overrides(cfg, device=None) == cfg
    assert all(v.config.run == new.run for v in expand_variants(new))
    with pytest.raises(ConfigError, match="<command line>: run.device = 'tpu'"):
        with_overrides(cfg, device="tpu")
    with pytest.raises(ConfigError, match="run.batch_size = 0: must be an integer >= 1"):
        with_overrides(cfg, batch_size=0)
    with pytest.raises(TypeError):
        with_overrides(cfg, slope=0.1)
    chained = with_overrides(cfg, continuation="slope")
    assert chained.solver.continuation == "slope"
    assert {v.config.solver.continuation for v in expand_variants(chained)} == {"slope"}
    assert with_overrides(chained, continuation="none").solver.continuation is None
    headed = with_overrides(chained, continuation_heads="stature")
    assert headed.solver.continuation_heads == "stature"
    # the continuation off takes its heads with it; heads along the continuation are refused
    assert with_overrides(headed, continuation="none").solver.continuation_heads is None
    with pytest.raises(ConfigError, match="another sweep axis than solver.continuation"):
        with_overrides(headed, continuation="stature")
    with pytest.raises(ConfigError, match="<command line>: solver.continuation = 'slop': must be "
                                          "one of the sweep's axes as written"):
        with_overrides(cfg, continuation="slop")
    with pytest.raises(ConfigError, match="solver.continuation = 'slope': needs a sweep"):
        with_overrides(load_config(CONFIGS / "level.yaml"), continuation="slope")


@pytest.mark.parametrize("name", [*PAPER, "sweep_slope_stature.yaml"])
def test_to_dict_round_trip(name):
    cfg = load_config(CONFIGS / name)
    data = yaml.safe_load(yaml.safe_dump(cfg.to_dict()))
    again = config_from_dict(data)
    assert again.model_path == cfg.model_path
    assert dataclasses.replace(again, model=cfg.model, path=cfg.path) == cfg


# --------------------------------------------------------------------------- consistency

def test_names_match_the_torch_side():
    from torchgait.gait.constraints import FAMILIES, YAW_ROWS
    from torchgait.gait.problem import COST_TERMS, ProblemSettings
    from torchgait.solve.penalty import SolverSettings

    assert C.CONSTRAINT_FAMILIES == tuple(FAMILIES)
    assert C.COST_TERMS == tuple(COST_TERMS)
    assert C.YAW_ROWS == YAW_ROWS
    d, ps = C.DiscretizationSection(), ProblemSettings()
    assert (d.segments_per_stage, d.samples_per_segment, d.yaw_rows) == (
        ps.segments_per_stage, ps.samples_per_segment, ps.yaw_rows)
    assert C.CostSection().weights() == ps.cost_weights
    ss = SolverSettings()
    shared = {f.name for f in dataclasses.fields(C.SolverSection)} & {
        f.name for f in dataclasses.fields(SolverSettings)}
    assert shared >= {"method", "rho_init", "rho_growth", "rho_max", "max_outer", "history",
                      "polish_phase", "polish_cost_rtol", "feasibility_phase", "homotopy",
                      "cost_scale"}
    for k in shared:
        assert getattr(C.SolverSection(), k) == getattr(ss, k), k


def test_schema_matches_the_dataclasses():
    def check(schema, prefix):
        cls = C._CLASSES[prefix]
        assert list(schema) == [f.name for f in dataclasses.fields(cls)], prefix
        for k, v in schema.items():
            if isinstance(v, dict):
                check(v, f"{prefix}.{k}")

    for section, schema in C._SCHEMA.items():
        check(schema, section)
    for alias, path in C.SWEEP_ALIASES.items():  # every alias resolves (n_steps to a rejection)
        if alias == "n_steps":
            continue
        ctx = C._Ctx("<test>", None)
        assert C._resolve_axis(ctx, alias, alias, [0]).target[0] == path.split(".")[0]


def test_config_module_does_not_import_torch():
    code = ("import importlib.util, sys\n"
            f"spec = importlib.util.spec_from_file_location('cfg', {str(Path(C.__file__))!r})\n"
            "m = sys.modules['cfg'] = importlib.util.module_from_spec(spec)\n"
            "spec.loader.exec_module(m)\n"
            "m.config_from_dict({})\n"
            "assert 'torch' not in sys.modules, 'torch imported'\n")
    subprocess.run([sys.executable, "-c", code], check=True)


# --------------------------------------------------------------------------- fuzzing

def _known_keys():
    keys = set(C._TOP_KEYS) | set(C.SWEEP_ALIASES) | set(C.CONSTRAINT_FAMILIES)

    def walk(schema, prefix=""):
        for k, v in schema.items():
            keys.update({k, prefix + k})
            if isinstance(v, dict):
                walk(v, f"{prefix}{k}.")

    walk(C._SCHEMA)
    return sorted(keys | {"plan.end_toe[0]", "plan.start_toe[2]", "leg_l", "thigh"})


KEYS = st.sampled_from(_known_keys()) | st.text(max_size=10)
LEAVES = (st.none() | st.booleans() | st.integers() | st.floats() | st.text(max_size=12)
          | st.floats(0.6, 2.4) | st.integers(1, 5)
          | st.sampled_from(["L", "al", "cpu", "cuda:0", "usdc", "radians", "models/kim2008.yaml"]))
VALUES = st.recursive(LEAVES, lambda inner: st.lists(inner, max_size=4)
                      | st.dictionaries(KEYS | st.integers() | st.none(), inner, max_size=5),
                      max_leaves=20)
LEAF_PATHS = sorted(C._leaf_paths())


@functools.lru_cache(maxsize=1)
def _level_dict() -> dict:
    return load_config(CONFIGS / "level.yaml").to_dict()


def _only_config_errors(data):
    try:
        cfg = config_from_dict(data)
    except ConfigError:
        return
    assert isinstance(cfg, RunConfig)
    variants = expand_variants(cfg)
    assert len({v.name for v in variants}) == len(variants)


@settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.dictionaries(KEYS, VALUES, max_size=6) | VALUES)
def test_fuzz_random_data(data):
    _only_config_errors(data)


@settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(st.tuples(st.sampled_from(LEAF_PATHS), VALUES), max_size=4),
       st.dictionaries(st.sampled_from(C._AXIS_CANDIDATES) | KEYS,
                       st.lists(VALUES, max_size=3) | VALUES, max_size=3))
def test_fuzz_valid_keys_random_values(edits, sweep):
    """Known keys with random values, and random sweeps, on top of the level config."""
    data = copy.deepcopy(_level_dict())
    for path, value in edits:
        *sections, key = path.split(".")
        node = data
        for s in sections:
            if not isinstance(node.get(s), dict):
                node[s] = {}
            node = node[s]
        node[key] = value
    data["sweep"] = sweep
    _only_config_errors(data)


SWEEP_VALUES = {"slope": st.floats(-0.99, 0.99), "stature": st.floats(0.51, 2.49),
                "body_mass": st.floats(10.5, 299.0), "friction": st.floats(0.01, 2.0),
                "leg_length_left": st.floats(0.01, 2.99), "step_length": st.floats(0.01, 1.0),
                "end_toe_x": st.floats(-2.0, 2.0), "gait.d_min": st.floats(0.01, 1.0),
                "plan.start_toe[1]": st.floats(-1.0, 1.0)}


@settings(max_examples=100, deadline=None)
@given(st.data())
def test_fuzz_valid_sweeps(data):
    """Any valid grid expands to the product of its axis lengths, uniquely named, values in place."""
    axes = data.draw(st.lists(st.sampled_from(sorted(SWEEP_VALUES)), min_size=1, max_size=4,
                              unique=True))
    sweep = {a: data.draw(st.lists(SWEEP_VALUES[a], min_size=1, max_size=3, unique=True))
             for a in axes}
    cfg = config_from_dict({"name": "fz", "sweep": sweep})
    variants = expand_variants(cfg)
    assert len(variants) == math.prod(len(v) for v in sweep.values())
    assert len({v.name for v in variants}) == len(variants)
    assert [v.name for v in variants] == [v.name for v in expand_variants(cfg)]
    first = variants[0]
    assert first.params == {a: v[0] for a, v in sweep.items()}
    c = first.config
    where = {"slope": c.surface.slope, "stature": c.model.anthropometry.stature,
             "body_mass": c.model.anthropometry.body_mass, "friction": c.surface.friction,
             "leg_length_left": c.model.anthropometry.length_factors.get("leg_l"),
             "step_length": c.plan.step_length, "end_toe_x": c.plan.end_toe[0],
             "gait.d_min": c.gait.d_min, "plan.start_toe[1]": c.plan.start_toe[1]}
    for a, v in sweep.items():
        assert where[a] == v[0], a


def test_lm_jacobian_and_geodesic_reach_the_solver(tmp_path):
    from torchgait.api import solver_settings

    cfg = load_config(_write(tmp_path, "solver: {lm_jacobian: direct, lm_geodesic: 0.75, "
                                       "lm_damping: geometric, lm_damping_switch: 3, "
                                       "lm_damping_update: fixed}\n"))
    s = solver_settings(cfg)
    assert (s.lm_jacobian, s.lm_geodesic) == ("direct", 0.75)
    assert (s.lm_damping, s.lm_damping_switch) == ("geometric", 3.0)
    assert s.lm_damping_update == "fixed"


def test_solver_choices_follow_the_solver(tmp_path):
    # config.py imports nothing from the solver, so its choice lists are written out: each
    # value the solver offers must load and reach SolverSettings
    from torchgait.api import solver_settings
    from torchgait.solve.jacobian import MODES
    from torchgait.solve.penalty import LM_DAMPING_UPDATES, LM_DAMPINGS, LM_FACTORS

    for key, values in (("lm_damping", LM_DAMPINGS), ("lm_jacobian", MODES),
                        ("lm_damping_update", LM_DAMPING_UPDATES), ("lm_factor", LM_FACTORS)):
        for v in values:
            cfg = load_config(_write(tmp_path, f"solver: {{{key}: {v}}}\n"))
            assert getattr(solver_settings(cfg), key) == v



def test_every_solver_key_reaches_the_solver_with_the_solver_default(tmp_path):
    # a key added to the config but not passed on (or with another default than the
    # solver's) would be silently ignored
    from dataclasses import fields

    from torchgait.api import solver_settings
    from torchgait.config import SolverSection
    from torchgait.solve.penalty import SolverSettings

    solver = {f.name for f in fields(SolverSettings)}
    shared = [f.name for f in fields(SolverSection) if f.name in solver]
    assert {"descent_cycles", "descent_rtol", "descent_restore_cost_scale"} <= set(shared)
    default = solver_settings(load_config(_write(tmp_path, "name: d\n")))
    for k in shared:
        assert getattr(SolverSection(), k) == getattr(SolverSettings(), k), k
        assert getattr(default, k) == getattr(SolverSettings(), k), k
    changed = {"descent_cycles": 3, "descent_rtol": 0.2, "descent_rho": 100.0,
               "descent_mu": 1.0e-4, "descent_restore_iter": 9,
               "descent_restore_cost_scale": 0.1, "descent_target": 1.0e-6}
    body = "".join(f"  {k}: {v}\n" for k, v in changed.items())
    got = solver_settings(load_config(_write(tmp_path, "solver:\n" + body)))
    for k, v in changed.items():
        assert getattr(got, k) == v, k


def test_descent_keys_are_validated(tmp_path):
    with pytest.raises(ConfigError, match="solver.descent_cycles"):
        load_config(_write(tmp_path, "solver: {descent_cycles: -1}\n"))
    with pytest.raises(ConfigError, match="solver.descent_rtol"):
        load_config(_write(tmp_path, "solver: {descent_rtol: 0}\n"))
    with pytest.raises(ConfigError, match=r"solver.descent_target = -1: must be a number >= 0"):
        load_config(_write(tmp_path, "solver: {descent_target: -1}\n"))
