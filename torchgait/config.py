"""Run configuration: the YAML schema, loading, validation and sweep expansion.

A run is described by one YAML file (see configs/level.yaml for a commented
example). Every key is optional; a missing key takes the default of its
dataclass field below. Sections and what they hold:

    name            run name, filesystem-safe [the file's stem]
    model           file (a model YAML; [None] = the built-in kim2008 model) and
                    anthropometry (stature, body_mass, length_factors, mass_factors)
    plan            n_steps, first_stance, start_toe / end_toe (LT1 targets [m]),
                    step_length / step_width (optional targets for the initial guess)
    surface         slope, slope_unit, friction
    gait            d_min [s], y_max [N m], max_total_time [s] (reserved: refused if set)
    cost            weights of the cost terms utp, joint_acceleration, total_time;
                    utp_top (spine3 | shoulders), the upper end of the UTP trunk line
    discretization  segments_per_stage, samples_per_segment, tolerances {family: tol},
                    yaw_rows (split | abs: the yaw bound's residual rows)
    solver          method (al | penalty), inner (lm | lbfgs), lm_step (active_set |
                    hinge), active_set_sweeps (>= 1), lm_jacobian (pointwise |
                    colours | direct), lm_factor (envelope | dense), lm_damping
                    (adaptive | marquardt | geometric), lm_damping_switch (> 0),
                    lm_damping_update (gain | fixed), lm_damping_run (>= 1),
                    lm_row_scale (>= 0, 0 off), lm_geodesic (>= 0, 0 off),
                    lm_reuse (0 <= . < 1, 0 off), lm_warm_set (true | false),
                    lm_mu_init (> 0, the LM's first damping),
                    phases,
                    descent_* (the descent phase; descent_cycles 0 turns it off;
                    descent_target, a cost at which it stops, 0 off), penalty
                    schedule, cost_scale, budgets, warm_start, continuation (a
                    sweep axis along which each variant starts from its solved
                    neighbour; null: every variant from the guess)
    output          rate_hz, usd (usda | usdc | none), plots, gif
    run             dtype, device, batch_size, workers (CPU processes per batch)
    dataset         backend (local | ray), ray_address, ray_num_cpus, keep_shards:
                    how `torchgait dataset` runs (not what it computes)
    sweep           {axis: [values]}: a grid of variants (see `expand_variants`)

Validation happens once, here, and every error is a `ConfigError` whose message
reads "<file>: <key.path> = <value>: <what is allowed>". Values are normalised:
numbers become floats (ints where ints are required, and a float is never
accepted as an int), 3-vectors become tuples, paths are resolved.

Relative paths: `model.file` is looked up in the config file's folder first,
then in the repository's configs/ folder; `solver.warm_start` in the config
file's folder, then the current directory. A `config_from_dict` without
`base_dir` uses the current directory in place of the config file's folder.

Sweeps: each axis is a key path (surface.slope, plan.end_toe[0],
model.anthropometry.length_factors.leg_l) or an alias from SWEEP_ALIASES, with a
non-empty list of distinct values, each validated as if written in place (an
error names sweep.<axis>[i]). Only what the variants of one batched solve may
differ in can be swept: model.anthropometry, plan (not n_steps or first_stance:
they change the stage sequence), surface and gait. Cost, discretisation and
solver settings are shared by a batch, and model.file, output and run by the
whole run: a sweep over them is rejected with the reason.

YAML note: PyYAML reads `1e9` (no dot) as a string under YAML 1.1; the loader
here reads it as the float it looks like (YAML 1.2), as users expect.

This module must stay importable without torch (the CLI imports it for a fast
--help): plain Python and PyYAML only. The names of the constraint families and
cost terms (and the yaw rows' forms) are therefore repeated here; tests/test_config.py
checks that they match torchgait.gait.constraints.FAMILIES (and YAW_ROWS) and
torchgait.gait.problem.COST_TERMS.
"""

from __future__ import annotations

import difflib
import hashlib
import itertools
import math
import re
from collections.abc import Callable, Hashable, Mapping
from dataclasses import dataclass, field, fields, replace
from pathlib import Path
from typing import Any

import yaml

__all__ = [
    "ConfigError", "AnthropometrySection", "ModelSection", "PlanSection", "SurfaceSection",
    "GaitSection", "CostSection", "DiscretizationSection", "SolverSection", "OutputSection",
    "RunSection", "DatasetSection", "RunConfig", "Variant", "SWEEP_ALIASES", "load_config",
    "config_from_dict", "expand_variants", "with_overrides",
]

REPO_CONFIGS = Path(__file__).resolve().parents[1] / "configs"

# mirrors of torchgait.gait.constraints.FAMILIES / YAW_ROWS and torchgait.gait.problem.COST_TERMS
# (no torch here)
CONSTRAINT_FAMILIES = ("zmp", "fca", "joint_limits", "toe_target", "static_velocity",
                       "static_acceleration", "yaw", "friction", "contact_slip", "contact_height",
                       "contact_drift",
                       "swing_clearance", "duration")
COST_TERMS = ("utp", "joint_acceleration", "total_time")
YAW_ROWS = ("split", "abs")
# solver.continuation_transfer: how a variant starts from its neighbour (api.transfer_mode)
CONTINUATION_TRANSFERS = ("auto", "solution", "correction")

# short names of sweep axes -> key paths
SWEEP_ALIASES = {
    "slope": "surface.slope",
    "friction": "surface.friction",
    "stature": "model.anthropometry.stature",
    "body_mass": "model.anthropometry.body_mass",
    "leg_length_left": "model.anthropometry.length_factors.leg_l",
    "leg_length_right": "model.anthropometry.length_factors.leg_r",
    "step_length": "plan.step_length",
    "step_width": "plan.step_width",
    "end_toe_x": "plan.end_toe[0]",
    "n_steps": "plan.n_steps",  # named so that the rejection can say why
}

_NAME_RE = re.compile(r"[A-Za-z0-9][A-Za-z0-9._+=,-]{0,127}")
_NAME_ALLOWED = ("must be a non-empty string of letters, digits and . _ + = , - "
                 "starting with a letter or digit (at most 128 characters)")
_NO_VALUE = object()


class ConfigError(ValueError):
    """A config that cannot be used. Message: "<file>: <key.path> = <value!r>: <what is allowed>".

    Attributes: source (file name or "<dict>"), key (dotted key path or None for file-level
    problems), value (what was given, if any), allowed (what would be accepted).
    """

    def __init__(self, source, key=None, value=_NO_VALUE, allowed=""):
        self.source, self.key, self.value, self.allowed = str(source), key, value, allowed
        head = [self.source]
        if key is not None:
            head.append(key if value is _NO_VALUE else f"{key} = {_short_repr(value)}")
        super().__init__(": ".join(head + [allowed]))

    def __reduce__(self):
        return (type(self), (self.source, self.key, self.value, self.allowed))


def _short_repr(value, limit: int = 80) -> str:
    r = repr(value)
    return r if len(r) <= limit else r[: limit - 3] + "..."


# --------------------------------------------------------------------------- sections

@dataclass(frozen=True)
class AnthropometrySection:
    """The body, as factors on the model (see torchgait.model.anthropometry.Anthropometry).

    stature: body height [m], None = the model's reference stature.
    body_mass: total mass [kg], None = the model's.
    length_factors / mass_factors: {key: factor}; keys are checked later by the model.
    """

    stature: float | None = None
    body_mass: float | None = None
    length_factors: dict[str, float] = field(default_factory=dict)
    mass_factors: dict[str, float] = field(default_factory=dict)


@dataclass(frozen=True)
class ModelSection:
    """file: the model YAML as written (None = built-in); RunConfig.model_path is it resolved."""

    file: str | None = None
    anthropometry: AnthropometrySection = field(default_factory=AnthropometrySection)


@dataclass(frozen=True)
class PlanSection:
    """Stepping plan. start_toe / end_toe: LT1 at the start and end, ground frame [m]."""

    n_steps: int = 3
    first_stance: str = "L"
    start_toe: tuple[float, float, float] = (-0.5, 0.0, 0.0)
    end_toe: tuple[float, float, float] = (0.5, 0.0, 0.0)
    step_length: float | None = None
    step_width: float | None = None


@dataclass(frozen=True)
class SurfaceSection:
    """slope: incline, positive uphill in +x, read per slope_unit; friction: coefficient mu."""

    slope: float = 0.0
    slope_unit: str = "rise_over_run"
    friction: float = 0.45

    @property
    def slope_angle(self) -> float:
        """The incline angle [rad] (atan(slope) for rise_over_run)."""
        return math.atan(self.slope) if self.slope_unit == "rise_over_run" else self.slope


@dataclass(frozen=True)
class GaitSection:
    """d_min: minimum stage duration [s]; y_max: yaw moment bound [N m]; max_total_time [s]:
    reserved, not supported yet (a config that sets it is refused rather than solved without
    the bound; the walk's duration is free, and cost.total_time prices it)."""

    d_min: float = 0.1
    y_max: float = 0.01
    max_total_time: float | None = None


@dataclass(frozen=True)
class CostSection:
    """Weights of the cost terms; a term not written keeps its default (utp 1, others 0).

    utp_top: the upper end of the UTP cost's trunk line (ProblemSettings.utp_top): "spine3",
    the paper's third spinal joint centre, or "shoulders", the top of the thorax.
    """

    utp: float = 1.0
    joint_acceleration: float = 0.0
    total_time: float = 0.0
    utp_top: str = "spine3"

    def weights(self) -> dict[str, float]:
        """{term: weight} of the non-zero terms (ProblemSettings.cost_weights)."""
        return {k: getattr(self, k) for k in COST_TERMS if getattr(self, k) != 0}


@dataclass(frozen=True)
class DiscretizationSection:
    """Spline segments per stage, samples per segment, {family: tolerance} overrides, and
    the yaw bound's residual rows (split | abs; gait/problem.py ProblemSettings.yaw_rows)."""

    segments_per_stage: int = 6
    samples_per_segment: int = 1
    tolerances: dict[str, float] = field(default_factory=dict)
    yaw_rows: str = "split"


@dataclass(frozen=True)
class SolverSection:
    """Continuation and L-BFGS settings (see torchgait.solve.penalty.SolverSettings).

    warm_start: resolved path of an earlier results.npz, or None.
    continuation: a sweep axis as the sweep writes it (e.g. "slope"), or None: the variants
        that differ only along it form a chain in the order the sweep writes its values,
        and each starts from its predecessor's solution (`api.solve_chains`). Both are the
        API's, not the solver's.
    continuation_heads: another sweep axis, or None (the default): with continuation set,
        the chains' first variants also start from each other along this axis, from two
        roots at its first and last values (`api.continuation_heads`), instead of each from
        the guess. Along the stature, with continuation_transfer "auto", the benchmark's
        8 x 8 grid along the slope took 0.88 of the variant-iterations (0.89 and 0.95 of the
        time side by side, in the correction's first form) at costs 0.41 times as high in
        geometric mean, and four fresh 4 x 4 grids 0.88 of them at costs 0.60 times as high
        (docs/benchmark_notes.md, last section). Before the correction starts, a first
        variant 0.1 m from its head took 297 iterations, and the 4 x 4 grid 1.9 times as
        long.
    continuation_transfer: how a variant starts from its neighbour's solution
        (`api.transfer_mode`): "solution" (its control points and durations as they are),
        "correction" (its own guess plus what the solve changed in the neighbour's guess,
        `api.correction_x`), or "auto" (the default): "correction" where the two bodies
        differ, "solution" where only the surface, plan or gait does.
    """

    method: str = "al"
    inner: str = "lm"
    lm_step: str = "active_set"
    active_set_sweeps: int = 8
    lm_jacobian: str = "pointwise"
    lm_factor: str = "envelope"
    lm_damping: str = "adaptive"
    lm_damping_switch: float = 10.0
    lm_damping_update: str = "gain"
    lm_damping_run: float = 64.0
    lm_row_scale: float = 0.0
    lm_geodesic: float = 0.0
    lm_reuse: float = 0.0
    lm_warm_set: bool = False
    lm_mu_init: float = 1.0e-3
    kinematic_phase: bool = False
    feasibility_phase: bool = True
    homotopy: tuple = ()
    polish_phase: bool = True
    polish_cost_rtol: float = 0.01
    descent_cycles: int = 8
    descent_rtol: float = 0.01
    descent_rho: float = 10.0
    descent_mu: float = 1.0e-6
    descent_restore_iter: int = 60
    descent_restore_cost_scale: float = 1.0
    descent_restore_chord: bool = True
    descent_restore_mu: float = 1.0e-3
    descent_restore_cap: float = 1.0
    descent_target: float = 0.0
    rho_init: float = 10.0
    rho_growth: float = 4.0
    rho_max: float = 1.0e9
    cost_scale: float = 1.0e-3
    max_outer: int = 30
    max_inner: int = 20
    max_iter: int = 300
    max_evals: int = 600
    history: int = 30
    warm_start: Path | None = None
    continuation: str | None = None
    continuation_heads: str | None = None
    continuation_transfer: str = "auto"


@dataclass(frozen=True)
class OutputSection:
    """rate_hz: dense frame rate [Hz]; usd: usda | usdc | none; plots, gif: write them or not."""

    rate_hz: float = 100.0
    usd: str = "usda"
    plots: bool = True
    gif: bool = True


@dataclass(frozen=True)
class RunSection:
    """dtype: float32 | float64; device: cpu | cuda | cuda:N; batch_size: variants per solve;
    workers: CPU processes that solve a batch's variants side by side, torch's threads
    divided among them (1: the batch in one process; see `api.solve_in_processes`). A
    variant's result does not depend on its batch or its worker, but it does on torch's
    thread count, which workers change."""

    dtype: str = "float64"
    device: str = "cpu"
    batch_size: int = 64
    workers: int = 1


@dataclass(frozen=True)
class DatasetSection:
    """How `torchgait dataset` runs; none of it changes the data written.

    backend: local (in-process) | ray. ray_address: a Ray cluster's address (None = the
    RAY_ADDRESS environment variable, else a local Ray). ray_num_cpus: CPUs of a local Ray
    (None = the machine's cores). keep_shards: keep DIR/shards after the final merge.
    """

    backend: str = "local"
    ray_address: str | None = None
    ray_num_cpus: int | None = None
    keep_shards: bool = False


@dataclass(frozen=True)
class RunConfig:
    """A validated run. sweep: {axis as written: [normalised values]} ({} = no sweep).

    path: the config file (None for a dict); model_path: model.file resolved (None = built-in).
    """

    name: str = "run"
    model: ModelSection = field(default_factory=ModelSection)
    plan: PlanSection = field(default_factory=PlanSection)
    surface: SurfaceSection = field(default_factory=SurfaceSection)
    gait: GaitSection = field(default_factory=GaitSection)
    cost: CostSection = field(default_factory=CostSection)
    discretization: DiscretizationSection = field(default_factory=DiscretizationSection)
    solver: SolverSection = field(default_factory=SolverSection)
    output: OutputSection = field(default_factory=OutputSection)
    run: RunSection = field(default_factory=RunSection)
    dataset: DatasetSection = field(default_factory=DatasetSection)
    sweep: dict[str, list] = field(default_factory=dict)
    path: Path | None = None
    model_path: Path | None = None

    def to_dict(self) -> dict:
        """Plain data (YAML-dumpable) that `config_from_dict` reads back to an equal config.

        model.file is written resolved (absolute), so the dict does not depend on its folder.
        """
        def plain(x):
            if isinstance(x, (tuple, list)):
                return [plain(v) for v in x]
            if isinstance(x, dict):
                return {k: plain(v) for k, v in x.items()}
            if isinstance(x, Path):
                return str(x)
            if hasattr(x, "__dataclass_fields__"):
                return {f.name: plain(getattr(x, f.name)) for f in fields(x)}
            return x

        out = {"name": self.name}
        for section in _SECTIONS:
            out[section] = plain(getattr(self, section))
        out["model"]["file"] = None if self.model_path is None else str(self.model_path)
        if self.sweep:
            out["sweep"] = plain(self.sweep)
        return out


# --------------------------------------------------------------------------- value checkers
# A checker is check(ctx, key, value) -> normalised value; it raises ConfigError via ctx.fail.

@dataclass
class _Ctx:
    source: str
    base_dir: Path | None

    def fail(self, key, value, allowed):
        raise ConfigError(self.source, key, value, allowed)


def _is_number(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def _g(x) -> str:
    return f"{x:g}"


def _num(*, gt=None, lt=None, ge=None, optional=False, unit=""):
    conds = [f"{op} {_g(b)}" for op, b in ((">", gt), (">=", ge), ("<", lt)) if b is not None]
    allowed = "must be a number" + (" " + " and ".join(conds) if conds else "")
    allowed += f" [{unit}]" * bool(unit) + " or null" * optional

    def check(ctx, key, v):
        if v is None and optional:
            return None
        if not _is_number(v):
            ctx.fail(key, v, allowed + " (true / false is not a number)" * isinstance(v, bool))
        try:
            f = float(v)
        except OverflowError:
            ctx.fail(key, v, allowed)
        if not (math.isfinite(f) and (gt is None or f > gt) and (ge is None or f >= ge)
                and (lt is None or f < lt)):
            ctx.fail(key, v, allowed)
        return f

    return check


def _int(ge=1):
    allowed = f"must be an integer >= {ge}"

    def check(ctx, key, v):
        if not isinstance(v, int) or isinstance(v, bool):
            hint = ""
            if isinstance(v, float) and math.isfinite(v) and v.is_integer():
                hint = f" (write {int(v)}, not {v!r})"
            ctx.fail(key, v, allowed + hint)
        if v < ge:
            ctx.fail(key, v, allowed)
        return v

    return check


def _choice(*options, null_means=None):
    allowed = "must be one of " + ", ".join(repr(o) for o in options)

    def check(ctx, key, v):
        if v is None and null_means is not None:
            return null_means
        if not isinstance(v, str) or v not in options:
            hint = ""
            if isinstance(v, str):
                close = difflib.get_close_matches(v, options, n=1)
                hint = f" (did you mean {close[0]!r}?)" if close else ""
            ctx.fail(key, v, allowed + hint)
        return v

    return check


def _bool(ctx, key, v):
    if not isinstance(v, bool):
        ctx.fail(key, v, "must be true or false")
    return v


def _inertia_scales(ctx, key, v):
    allowed = "must be a list of numbers in [0, 1) (inertia scales), e.g. [0.0] or []"
    if not isinstance(v, (list, tuple)):
        ctx.fail(key, v, allowed)
    out = []
    for i, h in enumerate(v):
        if not _is_number(h) or not 0.0 <= float(h) < 1.0:
            ctx.fail(f"{key}[{i}]", h, allowed)
        out.append(float(h))
    return tuple(out)


def _vec3(unit="m"):
    component = _num()
    allowed = f"must be a list of 3 numbers [{unit}]"

    def check(ctx, key, v):
        if not isinstance(v, (list, tuple)) or len(v) != 3:
            ctx.fail(key, v, allowed)
        return tuple(component(ctx, f"{key}[{i}]", x) for i, x in enumerate(v))

    check.component = component  # what a sweep of one component (end_toe[0]) must be
    return check


def _opt_int(ge=1):
    inner = _int(ge)

    def check(ctx, key, v):
        return None if v is None else inner(ctx, key, v)

    return check


def _opt_str(ctx, key, v):
    if v is not None and (not isinstance(v, str) or not v.strip()):
        ctx.fail(key, v, "must be a non-empty string or null")
    return v


def _device(ctx, key, v):
    if not isinstance(v, str) or not re.fullmatch(r"cpu|cuda|cuda:[0-9]+", v):
        ctx.fail(key, v, "must be 'cpu', 'cuda' or 'cuda:N' (N a device index)")
    return v


def _name(ctx, key, v):
    if not isinstance(v, str) or not _NAME_RE.fullmatch(v):
        ctx.fail(key, v, _NAME_ALLOWED)
    return v


def _find_file(ctx, key, v, roots, what):
    """The first existing file among roots / v (v itself when absolute), resolved."""
    if not isinstance(v, str) or not v.strip():
        ctx.fail(key, v, f"must be the path of {what} (a non-empty string)")
    tried = []
    try:
        p = Path(v).expanduser()
        tried = [p] if p.is_absolute() else list(dict.fromkeys(r / p for r in roots()))
        for c in tried:
            if c.is_file():
                return c.resolve()
    except (OSError, ValueError, RuntimeError):  # odd names (NUL, too long), no home dir
        pass
    looked = " or ".join(str(c) for c in tried) or v
    ctx.fail(key, v, f"must be the path of {what}; no such file ({looked})")


def _model_file(ctx, key, v):
    """Only the type here; `_build` resolves the path once (RunConfig.model_path)."""
    if v is not None and (not isinstance(v, str) or not v.strip()):
        ctx.fail(key, v, "must be the path of a model YAML file (a non-empty string) or null")
    return v


def _warm_start(ctx, key, v):
    if v is None:
        return None
    return _find_file(ctx, key, v, lambda: [ctx.base_dir or Path.cwd(), Path.cwd()],
                      "an earlier results.npz")


class _Entries:
    """A {key: value} mapping. keys: the allowed keys (None: any non-empty string)."""

    def __init__(self, value_check, keys=None, what="key"):
        self.value_check, self.keys, self.what = value_check, keys, what

    def check_key(self, ctx, key, k, v):
        if not isinstance(k, str) or not k:
            ctx.fail(key, v, "keys must be non-empty strings")
        if self.keys is not None and k not in self.keys:
            ctx.fail(key, v, _unknown(k, self.keys, f"unknown {self.what}"))

    def __call__(self, ctx, key, v):
        if v is None:
            return {}
        if not isinstance(v, Mapping):
            ctx.fail(key, v, "must be a mapping {key: value}"
                     + (f" with keys from {', '.join(self.keys)}" if self.keys else ""))
        out = {}
        for k, x in v.items():
            sub = f"{key}.{k}" if isinstance(k, str) else f"{key}[{k!r}]"
            self.check_key(ctx, sub, k, x)
            out[k] = self.value_check(ctx, sub, x)
        return out


def _unknown(k, allowed, what="unknown key") -> str:
    close = difflib.get_close_matches(k, list(allowed), n=1) if isinstance(k, str) else []
    hint = f"; did you mean {close[0]!r}?" if close else ""
    return f"{what}{hint} (allowed: {', '.join(allowed)})"


_FACTOR = _num(gt=0, lt=3)
_POSITIVE = _num(gt=0)

# key -> checker, or key -> {subsection}; the keys are the dataclass fields of _CLASSES
_SCHEMA: dict[str, Any] = {
    "model": {
        "file": _model_file,
        "anthropometry": {
            "stature": _num(gt=0.5, lt=2.5, optional=True, unit="m"),
            "body_mass": _num(gt=10, lt=300, optional=True, unit="kg"),
            "length_factors": _Entries(_FACTOR),
            "mass_factors": _Entries(_FACTOR),
        },
    },
    "plan": {
        "n_steps": _int(1),
        "first_stance": _choice("L", "R"),
        "start_toe": _vec3(),
        "end_toe": _vec3(),
        "step_length": _num(gt=0, optional=True, unit="m"),
        "step_width": _num(gt=0, optional=True, unit="m"),
    },
    "surface": {
        "slope": _num(gt=-1, lt=1),
        "slope_unit": _choice("rise_over_run", "radians"),
        "friction": _POSITIVE,
    },
    "gait": {
        "d_min": _num(gt=0, unit="s"),
        "y_max": _num(gt=0, unit="N m"),
        "max_total_time": _num(gt=0, optional=True, unit="s"),
    },
    "cost": {**{k: _num(ge=0) for k in COST_TERMS}, "utp_top": _choice("spine3", "shoulders")},
    "discretization": {
        "segments_per_stage": _int(1),
        "samples_per_segment": _int(1),
        "tolerances": _Entries(_POSITIVE, CONSTRAINT_FAMILIES, "constraint family"),
        "yaw_rows": _choice(*YAW_ROWS),
    },
    "solver": {
        "method": _choice("al", "penalty"),
        "inner": _choice("lm", "lbfgs"),
        "lm_step": _choice("hinge", "active_set"),
        "active_set_sweeps": _int(1),
        "lm_jacobian": _choice("pointwise", "colours", "direct"),
        "lm_factor": _choice("envelope", "dense"),
        "lm_damping": _choice("adaptive", "marquardt", "geometric"),
        "lm_damping_switch": _POSITIVE,
        "lm_damping_update": _choice("gain", "fixed"),
        "lm_damping_run": _num(ge=1),
        "lm_row_scale": _num(ge=0),
        "lm_geodesic": _num(ge=0),
        "lm_reuse": _num(ge=0, lt=1),
        "lm_warm_set": _bool,
        "lm_mu_init": _POSITIVE,
        "kinematic_phase": _bool,
        "feasibility_phase": _bool,
        "homotopy": _inertia_scales,
        "polish_phase": _bool,
        "polish_cost_rtol": _num(ge=0),
        "descent_cycles": _int(0),
        "descent_rtol": _POSITIVE,
        "descent_rho": _POSITIVE,
        "descent_mu": _POSITIVE,
        "descent_restore_iter": _int(1),
        "descent_restore_cost_scale": _POSITIVE,
        "descent_restore_chord": _bool,
        "descent_restore_mu": _POSITIVE,
        "descent_restore_cap": _num(ge=0),
        "descent_target": _num(ge=0),
        "rho_init": _POSITIVE,
        "rho_growth": _num(gt=1),
        "rho_max": _POSITIVE,
        "cost_scale": _POSITIVE,
        "max_outer": _int(1),
        "max_inner": _int(1),
        "max_iter": _int(1),
        "max_evals": _int(1),
        "history": _int(1),
        "warm_start": _warm_start,
        "continuation": _opt_str,
        "continuation_heads": _opt_str,
        "continuation_transfer": _choice(*CONTINUATION_TRANSFERS),
    },
    "output": {
        "rate_hz": _num(gt=0, unit="Hz"),
        "usd": _choice("usda", "usdc", "none", null_means="none"),
        "plots": _bool,
        "gif": _bool,
    },
    "run": {
        "dtype": _choice("float32", "float64"),
        "device": _device,
        "batch_size": _int(1),
        "workers": _int(1),
    },
    "dataset": {
        "backend": _choice("local", "ray"),
        "ray_address": _opt_str,
        "ray_num_cpus": _opt_int(1),
        "keep_shards": _bool,
    },
}
_SECTIONS = tuple(_SCHEMA)
_TOP_KEYS = ("name", *_SECTIONS, "sweep")
_CLASSES = {
    "model": ModelSection, "model.anthropometry": AnthropometrySection, "plan": PlanSection,
    "surface": SurfaceSection, "gait": GaitSection, "cost": CostSection,
    "discretization": DiscretizationSection, "solver": SolverSection, "output": OutputSection,
    "run": RunSection, "dataset": DatasetSection,
}


def _section(ctx, key, data, schema):
    """Validate one (sub)section mapping and build its dataclass."""
    if data is None:
        data = {}
    if not isinstance(data, Mapping):
        ctx.fail(key, data, f"must be a mapping with keys from {', '.join(schema)}")
    values = {}
    for k, v in data.items():
        sub = f"{key}.{k}" if isinstance(k, str) else f"{key}[{k!r}]"
        if not isinstance(k, str):
            ctx.fail(sub, v, f"keys must be strings (allowed: {', '.join(schema)})")
        if k not in schema:
            ctx.fail(sub, v, _unknown(k, schema, f"unknown key in {key}"))
        spec = schema[k]
        values[k] = _section(ctx, sub, v, spec) if isinstance(spec, dict) else spec(ctx, sub, v)
    return _CLASSES[key](**values)


# --------------------------------------------------------------------------- sweeps

_BATCH_REASON = ("is shared by all the variants of one batched solve; write one config per value "
                 "(sweeps cover model.anthropometry, plan, surface and gait)")
_NOT_SWEPT = {
    "plan.n_steps": "n_steps changes the problem structure (the number of gait stages and of "
                    "design variables), so the variants could not share one batched solve; "
                    "write one config per n_steps",
    "plan.first_stance": "first_stance changes the problem structure (the stage sequence); "
                         "write one config per first_stance",
    "name": "variant names are made from the swept values",
    "gait.max_total_time": "not supported yet (see gait.max_total_time)",
}
_SWEEPABLE = ("model.anthropometry.", "plan.", "surface.", "gait.")


def _leaf_paths(schema=_SCHEMA, prefix=""):
    for k, v in schema.items():
        if isinstance(v, dict):
            yield from _leaf_paths(v, f"{prefix}{k}.")
        else:
            yield f"{prefix}{k}"


_AXIS_CANDIDATES = list(SWEEP_ALIASES) + [p for p in _leaf_paths()
                                          if p.startswith(_SWEEPABLE) and p not in _NOT_SWEPT]


@dataclass(frozen=True)
class _Axis:
    target: tuple          # attribute path into RunConfig, e.g. ("plan", "end_toe", 0)
    check: Callable        # what one value must be


def _resolve_axis(ctx, key, axis, values) -> _Axis:
    """Map an axis (alias or key path such as surface.slope or plan.end_toe[0]) to its target."""
    path = SWEEP_ALIASES.get(axis, axis)
    m = re.fullmatch(r"([A-Za-z_]\w*(?:\.[^.\[\]]+)*)(?:\[(\d+)\])?", path)
    parts = m.group(1).split(".") if m else []
    node: Any = {"name": _name, **_SCHEMA}
    target: list = []
    for i, p in enumerate(parts):
        if isinstance(node, dict) and p in node:
            node = node[p]
        elif isinstance(node, _Entries) and i == len(parts) - 1:
            node.check_key(ctx, f"{key}", p, values)
            node = node.value_check
        else:
            node = None
            break
        target.append(p)
    if node is None or not parts:
        close = difflib.get_close_matches(axis, _AXIS_CANDIDATES, n=1)
        ctx.fail(key, values, "unknown sweep axis" + (f"; did you mean {close[0]!r}?" if close else "")
                 + " (allowed: a key path under model.anthropometry, plan, surface or gait, e.g. "
                 "surface.slope or plan.end_toe[0], or an alias: " + ", ".join(SWEEP_ALIASES) + ")")
    dotted = ".".join(target)
    if isinstance(node, dict):
        ctx.fail(key, values, f"{dotted} is a section, not one setting; sweep a key inside it")
    if isinstance(node, _Entries):
        ctx.fail(key, values, f"{dotted} is a mapping; sweep one of its entries, "
                              f"e.g. {dotted}.{node.keys[0] if node.keys else 'leg_l'}")
    if dotted in _NOT_SWEPT:
        ctx.fail(key, values, f"cannot be swept: {_NOT_SWEPT[dotted]}")
    if not (dotted + ".").startswith(_SWEEPABLE):
        ctx.fail(key, values, f"cannot be swept: {dotted} {_BATCH_REASON}")
    if m.group(2) is not None:
        index = int(m.group(2))
        if not hasattr(node, "component") or index > 2:
            ctx.fail(key, values, f"{dotted} has no component [{index}]"
                     + (" (indices 0, 1, 2)" if hasattr(node, "component") else ""))
        return _Axis((*target, index), node.component)
    return _Axis(tuple(target), node)


def _sweep(ctx, data) -> dict[str, list]:
    if data is None:
        return {}
    if not isinstance(data, Mapping):
        ctx.fail("sweep", data, "must be a mapping {axis: [values]}, an axis being a key path "
                                "(e.g. surface.slope) or one of " + ", ".join(SWEEP_ALIASES))
    out, seen = {}, {}
    for axis, values in data.items():
        key = f"sweep.{axis}" if isinstance(axis, str) else f"sweep[{axis!r}]"
        if not isinstance(axis, str):
            ctx.fail(key, values, "sweep axes must be strings (key paths or aliases)")
        ax = _resolve_axis(ctx, key, axis, values)
        for other, t in seen.items():  # same setting twice, or a vector and one of its components
            n = min(len(t), len(ax.target))
            if t[:n] == ax.target[:n]:
                ctx.fail(key, values, f"sets the same value as sweep.{other}")
        seen[axis] = ax.target
        if not isinstance(values, (list, tuple)) or not values:
            ctx.fail(key, values, "must be a non-empty list of values")
        normed = []
        for i, v in enumerate(values):
            nv = ax.check(ctx, f"{key}[{i}]", v)
            if nv in normed:
                ctx.fail(f"{key}[{i}]", v, f"duplicate of {key}[{normed.index(nv)}]; "
                                           "sweep values must be distinct")
            normed.append(nv)
        out[axis] = normed
    return out


# --------------------------------------------------------------------------- loading

class _Loader(yaml.SafeLoader):
    """SafeLoader that reads 1e9 as a float (YAML 1.2) and rejects duplicate keys."""

    def construct_mapping(self, node, deep=False):
        if isinstance(node, yaml.MappingNode):
            keys = set()
            for key_node, _ in node.value:
                if key_node.tag == "tag:yaml.org,2002:merge":
                    continue
                k = self.construct_object(key_node, deep=deep)
                if isinstance(k, Hashable):
                    if k in keys:
                        raise yaml.constructor.ConstructorError(
                            "while constructing a mapping", node.start_mark,
                            f"found duplicate key {k!r}", key_node.start_mark)
                    keys.add(k)
        return super().construct_mapping(node, deep=deep)


_Loader.add_implicit_resolver(
    "tag:yaml.org,2002:float",
    re.compile(r"^[-+]?(?:[0-9][0-9_]*)(?:\.[0-9_]*)?[eE][-+]?[0-9]+$"),
    list("-+0123456789"))


def load_config(path) -> RunConfig:
    """Read, validate and resolve a YAML run config. Raises ConfigError naming the file."""
    p = Path(path)
    src = str(path)
    try:
        text = p.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ConfigError(src, allowed="config file not found") from None
    except IsADirectoryError:
        raise ConfigError(src, allowed="is a directory, not a config file") from None
    except (OSError, UnicodeDecodeError, ValueError) as e:
        raise ConfigError(src, allowed=f"cannot read the config file ({e})") from None
    try:
        data = yaml.load(text, Loader=_Loader)
    except yaml.MarkedYAMLError as e:
        where = e.problem_mark or e.context_mark
        at = f" at line {where.line + 1}, column {where.column + 1}" if where else ""
        what = "; ".join(s for s in (e.context, e.problem) if s)
        raise ConfigError(src, allowed=f"not valid YAML{at}: {what}") from None
    except yaml.YAMLError as e:
        raise ConfigError(src, allowed=f"not valid YAML: {e}") from None
    if data is None:
        raise ConfigError(src, allowed="the file is empty; expected a mapping with keys from "
                                       + ", ".join(_TOP_KEYS))
    stem = re.sub(r"[^A-Za-z0-9._+=,-]", "_", p.stem).lstrip("._+=,-")[:128] or "run"
    resolved = p.resolve()
    return _build(data, _Ctx(src, resolved.parent), path=resolved, default_name=stem)


def config_from_dict(data, *, source="<dict>", base_dir=None) -> RunConfig:
    """Validate a parsed config (a mapping). base_dir: where relative paths start [cwd]."""
    return _build(data, _Ctx(str(source), None if base_dir is None else Path(base_dir)),
                  path=None, default_name="run")


def _build(data, ctx: _Ctx, *, path, default_name) -> RunConfig:
    if not isinstance(data, Mapping):
        ctx.fail("top level", data, "must be a mapping with keys from " + ", ".join(_TOP_KEYS))
    for k, v in data.items():
        if not isinstance(k, str):
            ctx.fail(f"[{k!r}]", v, f"top-level keys must be strings ({', '.join(_TOP_KEYS)})")
        if k not in _TOP_KEYS:
            ctx.fail(k, v, _unknown(k, _TOP_KEYS, "unknown top-level key"))
    name = _name(ctx, "name", data["name"]) if "name" in data else default_name
    sections = {s: _section(ctx, s, data.get(s), _SCHEMA[s]) for s in _SECTIONS}
    model_file = sections["model"].file
    model_path = None if model_file is None else _find_file(
        ctx, "model.file", model_file, lambda: [ctx.base_dir or Path.cwd(), REPO_CONFIGS],
        "a model YAML file")
    _check_workers(ctx, sections["run"])
    if sections["gait"].max_total_time is not None:
        ctx.fail("gait.max_total_time", sections["gait"].max_total_time,
                 "not supported yet: no constraint bounds the walk's total time (it is free; "
                 "cost.total_time prices it); remove the key or set it to null")
    sweep = _sweep(ctx, data.get("sweep"))
    _check_continuation(ctx, sections["solver"].continuation, sweep)
    _check_continuation_heads(ctx, sections["solver"], sweep)
    return RunConfig(name=name, **sections, sweep=sweep, path=path, model_path=model_path)


def _check_continuation(ctx, axis, sweep: dict) -> None:
    if axis is None:
        return
    if not sweep:
        ctx.fail("solver.continuation", axis, "needs a sweep: it names the sweep axis along "
                 "which each variant starts from its neighbour's solution (or null)")
    if axis not in sweep:
        ctx.fail("solver.continuation", axis, "must be one of the sweep's axes as written ("
                 + ", ".join(sweep) + ") or null")
    if len(sweep[axis]) < 2:
        ctx.fail("solver.continuation", axis, f"sweep.{axis} has one value: there is no "
                 "neighbour to start from (use null)")


def _check_continuation_heads(ctx, solver: SolverSection, sweep: dict) -> None:
    axis = solver.continuation_heads
    if axis is None:
        return
    key = "solver.continuation_heads"
    if solver.continuation is None:
        ctx.fail(key, axis, "needs solver.continuation: it links the first variants of the "
                 "continuation's chains (or null)")
    if axis == solver.continuation:
        ctx.fail(key, axis, "must be another sweep axis than solver.continuation "
                 f"({solver.continuation!r}), or null")
    if axis not in sweep:
        ctx.fail(key, axis, "must be one of the sweep's axes as written ("
                 + ", ".join(sweep) + ") or null")
    if len(sweep[axis]) < 2:
        ctx.fail(key, axis, f"sweep.{axis} has one value: there is no neighbour to start "
                 "from (use null)")


def _check_workers(ctx, run: RunSection) -> None:
    if run.workers > 1 and run.device != "cpu":
        ctx.fail("run.workers", run.workers, f"worker processes solve on the CPU only; with "
                 f"run.device = {run.device!r} use 1")


# --------------------------------------------------------------------------- variants

@dataclass(frozen=True)
class Variant:
    """One point of a sweep grid.

    name: unique, filesystem-safe, e.g. "sweep__slope0.15_stature1.7".
    params: {axis as written in the sweep: value}. config: the base config with these
    values applied, named `name`, without a sweep.
    """

    name: str
    params: dict
    config: RunConfig


def _apply(obj, target, value):
    """A copy of obj with the setting at `target` (attribute / key / index path) replaced."""
    head, rest = target[0], target[1:]
    if isinstance(obj, dict):
        return {**obj, head: _apply(obj.get(head), rest, value) if rest else value}
    if isinstance(obj, tuple):
        return obj[:head] + (_apply(obj[head], rest, value) if rest else value,) + obj[head + 1:]
    return replace(obj, **{head: _apply(getattr(obj, head), rest, value) if rest else value})


def _format_value(v) -> str:
    """Compact and injective: 1.70 -> 1.7, 2.0 -> 2, 1e-05 -> 1e-05, None -> none."""
    if v is None:
        return "none"
    if isinstance(v, bool):
        return str(v).lower()
    if isinstance(v, float):
        return str(int(v)) if v.is_integer() and abs(v) < 1e15 else repr(v)
    if isinstance(v, (tuple, list)):
        return ",".join(_format_value(x) for x in v)
    return str(v)


def _axis_labels(targets: dict[str, tuple]) -> dict[str, str]:
    """Alias as written; a key path by its last part (end_toe[0] -> end_toe_x), longer if needed."""
    def parts(axis):
        t = targets[axis]
        if isinstance(t[-1], int):
            return [str(p) for p in t[:-2]] + [f"{t[-2]}_{'xyz'[t[-1]]}"]
        return [str(p) for p in t]

    labels = {a: a if a in SWEEP_ALIASES else parts(a)[-1] for a in targets}
    for depth in range(2, 8):
        clash = {a for a in labels if list(labels.values()).count(labels[a]) > 1}
        if not clash:
            break
        for a in clash:
            if a not in SWEEP_ALIASES:
                labels[a] = ".".join(parts(a)[-depth:])
    return labels


def _safe(s: str) -> str:
    return re.sub(r"[^A-Za-z0-9._+=,-]", "-", s)


def expand_variants(cfg: RunConfig) -> list[Variant]:
    """The sweep grid of cfg, Cartesian product in the order written (last axis fastest).

    Without a sweep: [Variant(cfg.name, {}, cfg)].
    """
    if not cfg.sweep:
        return [Variant(cfg.name, {}, cfg)]
    ctx = _Ctx(str(cfg.path) if cfg.path else "<dict>", None)
    targets = {a: _resolve_axis(ctx, f"sweep.{a}", a, v).target for a, v in cfg.sweep.items()}
    labels = _axis_labels(targets)
    base = replace(cfg, sweep={})
    variants, used = [], set()
    for combo in itertools.product(*cfg.sweep.values()):
        params = dict(zip(cfg.sweep, combo, strict=True))
        name = cfg.name + "__" + "_".join(_safe(labels[a] + _format_value(v))
                                          for a, v in params.items())
        if len(name) > 200:  # keep clear of file-name length limits
            name = name[:180] + "__" + hashlib.sha1(name.encode()).hexdigest()[:10]
        if name in used:  # cannot happen with distinct values, but names must be unique
            name = f"{name}__{len(variants)}"
        used.add(name)
        c = base
        for a, v in params.items():
            c = _apply(c, targets[a], v)
        variants.append(Variant(name, params, replace(c, name=name)))
    return variants


def with_overrides(cfg: RunConfig, *, device=None, dtype=None, batch_size=None, workers=None,
                   continuation=None, continuation_heads=None,
                   source="<command line>") -> RunConfig:
    """cfg with CLI overrides of run.device / run.dtype / run.batch_size / run.workers,
    solver.continuation and solver.continuation_heads ("none" or "null": off; turning the
    continuation off turns its heads off too) (None = keep)."""
    ctx = _Ctx(source, None)
    if continuation is not None:
        axis = None if continuation in ("none", "null") else _opt_str(
            ctx, "solver.continuation", continuation)
        _check_continuation(ctx, axis, cfg.sweep)
        heads = cfg.solver.continuation_heads if axis is not None else None
        cfg = replace(cfg, solver=replace(cfg.solver, continuation=axis,
                                          continuation_heads=heads))
    if continuation_heads is not None:
        axis = None if continuation_heads in ("none", "null") else _opt_str(
            ctx, "solver.continuation_heads", continuation_heads)
        cfg = replace(cfg, solver=replace(cfg.solver, continuation_heads=axis))
    if continuation is not None or continuation_heads is not None:
        _check_continuation_heads(ctx, cfg.solver, cfg.sweep)
    given = {"device": device, "dtype": dtype, "batch_size": batch_size, "workers": workers}
    values = {k: _SCHEMA["run"][k](ctx, f"run.{k}", v) for k, v in given.items() if v is not None}
    if not values:
        return cfg
    run = replace(cfg.run, **values)
    _check_workers(ctx, run)
    return replace(cfg, run=run)
