"""The human model as data: a frozen container of tensors loaded from YAML.

The skeleton is a tree of one-DOF frames (the paper's Denavit-Hartenberg style
chain, Eqs. 17-19): DOF ``d`` has a parent frame ``dof_parent[d]`` (-1 for the
ground), a fixed offset from that parent frame's origin (expressed in the parent
frame, applied before the DOF's own motion), a unit axis in the parent frame and
a type (revolute or prismatic). Segments (rigid bodies with a point mass at
their COM, Sec. 2.1.1) and foot contact points are rigidly attached to a frame.

Anthropometric variants are scalings of the same data (`scale_skeleton`), so a
single Skeleton holds B bodies: per-body tensors carry a leading batch dim B,
topology is shared.
"""

from __future__ import annotations

import ast
import math
from dataclasses import dataclass, field, replace
from pathlib import Path

import torch
import yaml

REVOLUTE, PRISMATIC = 0, 1
FOOT_POINT_NAMES = ("LH1", "LH2", "LB1", "LB2", "LT1", "LT2",
                    "RH1", "RH2", "RB1", "RB2", "RT1", "RT2")
N_DOF = 31
_UNIT = {"m": 1.0, "cm": 0.01, "mm": 0.001}


class ModelError(ValueError):
    """A model file that cannot describe a valid skeleton. The message names the key and value."""


@dataclass(frozen=True)
class Skeleton:
    """A batch of B human bodies sharing one topology.

    Attributes (D DOFs, S segments, P foot points, B bodies):
        name: model name.
        dof_names: (D,) names in the paper's q order.
        dof_parent: (D,) long, parent DOF frame index, -1 for the ground.
        dof_type: (D,) long, 0 revolute, 1 prismatic.
        dof_axis: (D, 3) unit axis in the parent frame.
        dof_offset: (B, D, 3) translation from the parent frame's origin [m], in the parent frame.
        dof_lower, dof_upper: (D,) joint limits [rad or m].
        dof_levels: tuple of (n_k,) long index tensors, the DOFs at depth k in the tree;
            the parent of every DOF at depth k is at depth k-1.
        dof_segment: (D,) long, the segment whose joint the DOF belongs to.
        segment_names: (S,) names; also the joint names' children (joint j moves segment j).
        joint_names: (S,) the joint that moves each segment (unique leaf names).
        segment_parent: (S,) long, parent segment index, -1 for the root.
        segment_frame: (S,) long, the DOF frame the segment is attached to (its joint's last DOF).
        segment_group: (S,) the row of the paper's mass table it belongs to.
        segment_side: (S,) 'l', 'r' or '' (midline).
        segment_mass: (B, S) [kg].
        segment_com: (B, S, 3) COM in the segment frame [m].
        point_names: (P,) foot contact point names, FOOT_POINT_NAMES order.
        point_frame: (P,) long, DOF frame carrying each point.
        point_segment: (P,) long, segment carrying each point.
        point_local: (B, P, 3) position in that frame [m].
        reference_stature: stature [m] the unscaled model stands for.
        mass_table: the paper's mass table {group: kg} (per side for limbs).
    """

    name: str
    dof_names: tuple[str, ...]
    dof_parent: torch.Tensor
    dof_type: torch.Tensor
    dof_axis: torch.Tensor
    dof_offset: torch.Tensor
    dof_lower: torch.Tensor
    dof_upper: torch.Tensor
    dof_levels: tuple[torch.Tensor, ...]
    dof_segment: torch.Tensor
    segment_names: tuple[str, ...]
    joint_names: tuple[str, ...]
    segment_parent: torch.Tensor
    segment_frame: torch.Tensor
    segment_group: tuple[str, ...]
    segment_side: tuple[str, ...]
    segment_mass: torch.Tensor
    segment_com: torch.Tensor
    point_names: tuple[str, ...]
    point_frame: torch.Tensor
    point_segment: torch.Tensor
    point_local: torch.Tensor
    reference_stature: float = 1.75
    mass_table: dict = field(default_factory=dict)

    @property
    def batch_size(self) -> int:
        return self.segment_mass.shape[0]

    @property
    def n_dof(self) -> int:
        return len(self.dof_names)

    @property
    def dtype(self) -> torch.dtype:
        return self.segment_mass.dtype

    @property
    def device(self) -> torch.device:
        return self.segment_mass.device

    def total_mass(self) -> torch.Tensor:
        """(B,) total body mass [kg]."""
        return self.segment_mass.sum(-1)

    def standing_height(self) -> torch.Tensor:
        """(B,) pelvis height [m] at which the neutral posture's lowest foot points touch z = 0."""
        zero = torch.zeros(self.batch_size, 1, self.n_dof, dtype=self.dtype, device=self.device)
        from .kinematics import forward_kinematics  # local import: kinematics imports this module

        feet = forward_kinematics(self, zero).point_pos[:, 0, :, 2]
        return -feet.min(-1).values

    def dof_index(self, name: str) -> int:
        try:
            return self.dof_names.index(name)
        except ValueError:
            raise KeyError(f"no DOF named {name!r}; DOFs are {', '.join(self.dof_names)}") from None

    def segment_index(self, name: str) -> int:
        try:
            return self.segment_names.index(name)
        except ValueError:
            raise KeyError(
                f"no segment named {name!r}; segments are {', '.join(self.segment_names)}"
            ) from None

    def to(self, device=None, dtype=None) -> Skeleton:
        """Move tensors to `device`; cast floating tensors to `dtype`."""

        def mv(x):
            if x.is_floating_point():
                return x.to(device=device, dtype=dtype)
            return x.to(device=device)

        changes = {k: mv(getattr(self, k)) for k in _TENSOR_FIELDS}
        changes["dof_levels"] = tuple(lv.to(device=device) for lv in self.dof_levels)
        return replace(self, **changes)

    def expand(self, batch_size: int) -> Skeleton:
        """Repeat a B=1 skeleton to `batch_size` identical bodies."""
        if self.batch_size == batch_size:
            return self
        if self.batch_size != 1:
            raise ValueError(f"can only expand a skeleton with B=1, got B={self.batch_size}")
        return replace(self, **{k: getattr(self, k).expand(batch_size, *getattr(self, k).shape[1:])
                                .clone() for k in _BATCHED_FIELDS})

    def select(self, index) -> Skeleton:
        """Bodies `index` (list, slice or long tensor) as a smaller batch."""
        if isinstance(index, int):
            index = [index]
        return replace(self, **{k: getattr(self, k)[index] for k in _BATCHED_FIELDS})

    @staticmethod
    def cat(skeletons: list[Skeleton]) -> Skeleton:
        """Concatenate bodies of skeletons sharing one topology along the batch dim."""
        first = skeletons[0]
        for s in skeletons[1:]:
            if s.dof_names != first.dof_names or s.segment_names != first.segment_names:
                raise ValueError("cannot concatenate skeletons with different topologies")
        return replace(first, **{k: torch.cat([getattr(s, k) for s in skeletons])
                                 for k in _BATCHED_FIELDS})


_BATCHED_FIELDS = ("dof_offset", "segment_mass", "segment_com", "point_local")
_TENSOR_FIELDS = ("dof_parent", "dof_type", "dof_segment", "dof_axis", "dof_offset", "dof_lower", "dof_upper",
                  "segment_parent", "segment_frame", "segment_mass", "segment_com",
                  "point_frame", "point_segment", "point_local")


# --------------------------------------------------------------------------- YAML loading

def default_model_path() -> Path:
    """The paper's model, configs/models/kim2008.yaml (a copy ships inside the package)."""
    repo = Path(__file__).resolve().parents[2] / "configs" / "models" / "kim2008.yaml"
    if repo.exists():
        return repo
    return Path(__file__).resolve().parents[1] / "data" / "kim2008.yaml"


def _to_float(value, expr, where: str) -> float:
    try:
        return float(value)
    except OverflowError:  # an integer literal too large for a float
        raise ModelError(f"{where} = {expr!r}: number too large") from None


def _eval_expr(expr, names: dict[str, float], where: str) -> float:
    """Evaluate a number or a small arithmetic expression of named lengths ("-0.5*L11").

    The result must be finite: inf / nan (YAML .inf, overflow, inf - inf) would only
    surface later as NaN kinematics.
    """
    if isinstance(expr, bool):
        raise ModelError(f"{where} = {expr!r}: expected a number or an expression of lengths")
    if isinstance(expr, (int, float)):
        value = _to_float(expr, expr, where)
    elif isinstance(expr, str):
        value = _eval_str(expr, names, where)
    else:
        raise ModelError(f"{where} = {expr!r}: expected a number or an expression of lengths")
    if not math.isfinite(value):
        raise ModelError(f"{where} = {expr!r}: not a finite number ({value})")
    return value


def _eval_str(expr: str, names: dict[str, float], where: str) -> float:
    try:
        tree = ast.parse(expr, mode="eval")
    except (SyntaxError, ValueError, RecursionError, MemoryError):  # ValueError: NUL in the text
        raise ModelError(f"{where} = {expr!r}: not a valid expression") from None

    def ev(node):
        if isinstance(node, ast.Expression):
            return ev(node.body)
        # bool is an int subclass: "True*L7" is not a length
        if (isinstance(node, ast.Constant) and isinstance(node.value, (int, float))
                and not isinstance(node.value, bool)):
            return _to_float(node.value, expr, where)
        if isinstance(node, ast.Name):
            if node.id not in names:
                raise ModelError(f"{where} = {expr!r}: unknown name {node.id!r}; "
                                 f"known: {', '.join(sorted(names))}")
            return names[node.id]
        if isinstance(node, ast.UnaryOp) and isinstance(node.op, (ast.USub, ast.UAdd)):
            v = ev(node.operand)
            return -v if isinstance(node.op, ast.USub) else v
        if isinstance(node, ast.BinOp) and isinstance(node.op, (ast.Add, ast.Sub, ast.Mult, ast.Div)):
            a, b = ev(node.left), ev(node.right)
            if isinstance(node.op, ast.Add):
                return a + b
            if isinstance(node.op, ast.Sub):
                return a - b
            if isinstance(node.op, ast.Mult):
                return a * b
            if b == 0:
                raise ModelError(f"{where} = {expr!r}: division by zero")
            return a / b
        raise ModelError(f"{where} = {expr!r}: only numbers, lengths and + - * / are allowed")

    try:
        return ev(tree)
    except RecursionError:  # absurdly nested text
        raise ModelError(f"{where} = {expr!r}: expression nested too deeply") from None


def _vec3(value, names, where, unit=1.0) -> list[float]:
    if not isinstance(value, (list, tuple)) or len(value) != 3:
        raise ModelError(f"{where} = {value!r}: expected a list of 3 numbers or expressions")
    return [_eval_expr(v, names, f"{where}[{i}]") * unit for i, v in enumerate(value)]


def _mapping(value, where: str, optional: bool = False) -> dict:
    """`value` if it is a mapping; an optional section may also be null (empty)."""
    if optional and value is None:
        return {}
    if not isinstance(value, dict):
        raise ModelError(f"{where} = {value!r}: expected a mapping")
    return value


def _name(value, where: str) -> str:
    # names end up in tuples and lookups; a list or number there is a typo, not a name
    if not isinstance(value, str) or not value:
        raise ModelError(f"{where} = {value!r}: expected a non-empty string")
    return value


def _require(d: dict, key: str, where: str):
    _mapping(d, where)
    if key not in d:
        raise ModelError(f"{where}: missing key {key!r}")
    return d[key]


def _check_keys(d: dict, allowed: set[str], where: str):
    extra = set(_mapping(d, where)) - allowed
    if extra:
        raise ModelError(f"{where}: unknown key(s) {sorted(extra)}; allowed: {sorted(allowed)}")


# libyaml's parser where PyYAML has it, with the safe constructor: the same data as
# yaml.safe_load (the constructor and resolver are PyYAML's own), the paper's model in 4
# against 26 ms. A sweep builds its problem once per chain link and worker, which made the
# pure-Python parser a few percent of a solve; without libyaml, PyYAML's SafeLoader.
_YAML_LOADER = getattr(yaml, "CSafeLoader", yaml.SafeLoader)


def load_skeleton(path=None, *, dtype=torch.float64, device=None) -> Skeleton:
    """Load a model YAML file into a B=1 Skeleton; `path=None` loads the paper's model.

    Raises ModelError naming the key and the value for any invalid content.
    """
    path = Path(path) if path is not None else default_model_path()
    try:
        text = path.read_text(encoding="utf-8")  # YAML files are UTF-8, whatever the locale
    except OSError as e:
        raise ModelError(f"model file {str(path)!r} cannot be read: {e.strerror}") from None
    except UnicodeDecodeError as e:  # a binary file, or another encoding
        raise ModelError(f"model file {str(path)!r} is not UTF-8 text: byte {e.object[e.start]:#04x} "
                         f"at offset {e.start}") from None
    except ValueError as e:  # a NUL byte in the path
        raise ModelError(f"model file {str(path)!r} cannot be read: {e}") from None
    try:
        data = yaml.load(text, Loader=_YAML_LOADER)
    except yaml.YAMLError as e:
        raise ModelError(f"model file {str(path)!r} is not valid YAML: {e}") from None
    try:
        return skeleton_from_dict(data, dtype=dtype, device=device)
    except ModelError as e:
        raise ModelError(f"model file {str(path)!r}: {e}") from None


def skeleton_from_dict(data: dict, *, dtype=torch.float64, device=None) -> Skeleton:
    """Build a B=1 Skeleton from the parsed YAML mapping (see configs/models/kim2008.yaml)."""
    if not isinstance(data, dict):
        raise ModelError(f"top level = {type(data).__name__}: expected a mapping")
    _check_keys(data, {"name", "length_unit", "reference_stature", "lengths", "parameters",
                       "mass_table", "segments", "foot_points", "description"}, "top level")
    unit_name = data.get("length_unit", "m")
    if not isinstance(unit_name, str) or unit_name not in _UNIT:  # a list is unhashable
        raise ModelError(f"length_unit = {unit_name!r}: allowed {sorted(_UNIT)}")
    unit = _UNIT[unit_name]
    stature = data.get("reference_stature", 1.75)
    if isinstance(stature, bool) or not isinstance(stature, (int, float)) \
            or not math.isfinite(stature) or not stature > 0:
        raise ModelError(f"reference_stature = {stature!r}: expected a finite number > 0 m")
    names: dict[str, float] = {}
    for section in ("lengths", "parameters"):
        for k, v in _mapping(data.get(section), section, optional=True).items():
            # a key that is not an identifier can never be referenced by an expression
            if not isinstance(k, str) or not k.isidentifier():
                raise ModelError(f"{section}: key {k!r} is not a valid name")
            names[k] = _eval_expr(v, names, f"{section}.{k}")
            if section == "lengths" and names[k] <= 0:
                raise ModelError(f"lengths.{k} = {v!r}: must be > 0")
    mass_table = {}
    for k, v in _mapping(data.get("mass_table"), "mass_table", optional=True).items():
        if not isinstance(k, str):
            raise ModelError(f"mass_table: key {k!r} is not a group name")
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) \
                or not v > 0:
            raise ModelError(f"mass_table.{k} = {v!r}: expected a finite number > 0 kg")
        mass_table[k] = float(v)

    segs = _require(data, "segments", "top level")
    if not isinstance(segs, list) or not segs:
        raise ModelError(f"segments = {segs!r}: expected a non-empty list")
    seg_names = []
    for i, s in enumerate(segs):
        nm = _name(_require(s, "name", f"segments[{i}]"), f"segments[{i}].name")
        if nm in seg_names:
            raise ModelError(f"segments[{i}].name = {nm!r}: duplicate segment name")
        seg_names.append(nm)

    # parents, cycle check (walk up from each segment)
    seg_parent = []
    for i, s in enumerate(segs):
        _check_keys(s, {"name", "parent", "group", "mass", "com", "joint", "side"}, f"segments[{i}]")
        p = s.get("parent")
        if p is None:
            seg_parent.append(-1)
        elif p not in seg_names:
            raise ModelError(f"segments[{i}].parent = {p!r}: unknown segment; "
                             f"known: {', '.join(seg_names)}")
        else:
            seg_parent.append(seg_names.index(p))
    roots = [i for i, p in enumerate(seg_parent) if p == -1]
    if len(roots) != 1:
        raise ModelError(f"segments: exactly one segment must have parent null, found "
                         f"{[seg_names[i] for i in roots]}")
    for i in range(len(segs)):
        seen, j = set(), i
        while j != -1:
            if j in seen:
                raise ModelError(f"segments[{i}].parent = {segs[i]['parent']!r}: the parent chain "
                                 f"of {seg_names[i]!r} forms a cycle")
            seen.add(j)
            j = seg_parent[j]

    # order segments parents-before-children (stable), keep DOF order from q indices
    order, placed = [], set()
    while len(order) < len(segs):
        for i in range(len(segs)):
            if i not in placed and (seg_parent[i] == -1 or seg_parent[i] in placed):
                order.append(i)
                placed.add(i)
    segs = [segs[i] for i in order]
    seg_names = [seg_names[i] for i in order]
    seg_parent = [-1 if seg_parent[i] == -1 else order.index(seg_parent[i]) for i in order]

    dof_info: dict[int, dict] = {}
    dof_names: dict[str, int] = {}  # name -> q, for the duplicate check
    seg_frame, joint_names, masses, coms, groups, sides = [], [], [], [], [], []
    for i, s in enumerate(segs):
        where = f"segment {seg_names[i]!r}"
        m = _eval_expr(_require(s, "mass", where), names, f"{where}.mass")
        if not m > 0 or not math.isfinite(m):
            raise ModelError(f"{where}.mass = {s['mass']!r}: must be a finite number > 0 kg")
        masses.append(m)
        coms.append(_vec3(_require(s, "com", where), names, f"{where}.com", unit))
        groups.append(_name(s.get("group", seg_names[i]), f"{where}.group"))
        side = s.get("side")
        if side is None:
            side = "l" if seg_names[i].endswith("_l") else "r" if seg_names[i].endswith("_r") else ""
        if side not in ("l", "r", ""):
            raise ModelError(f"{where}.side = {side!r}: allowed 'l', 'r' or ''")
        sides.append(side)
        joint = _require(s, "joint", where)
        _check_keys(joint, {"name", "offset", "dofs"}, f"{where}.joint")
        jname = _name(_require(joint, "name", f"{where}.joint"), f"{where}.joint.name")
        if jname in joint_names:
            raise ModelError(f"{where}.joint.name = {jname!r}: duplicate joint name")
        joint_names.append(jname)
        offset = _vec3(joint.get("offset", [0, 0, 0]), names, f"{where}.joint.offset", unit)
        dofs = _require(joint, "dofs", f"{where}.joint")
        if not isinstance(dofs, list) or not dofs:
            raise ModelError(f"{where}.joint.dofs = {dofs!r}: expected a non-empty list")
        prev = None  # parent frame of the first DOF: the parent segment's frame
        for k, dspec in enumerate(dofs):
            dw = f"{where}.joint.dofs[{k}]"
            _check_keys(dspec, {"q", "name", "type", "axis", "limits", "limits_deg"}, dw)
            qi = _require(dspec, "q", dw)
            if not isinstance(qi, int) or isinstance(qi, bool) or not 0 <= qi < N_DOF:
                raise ModelError(f"{dw}.q = {qi!r}: expected an integer in 0..{N_DOF - 1}")
            if qi in dof_info:
                raise ModelError(f"{dw}.q = {qi}: q{qi} is already used by "
                                 f"{dof_info[qi]['name']!r}")
            typ = dspec.get("type", "revolute")
            if typ not in ("revolute", "prismatic"):
                raise ModelError(f"{dw}.type = {typ!r}: allowed 'revolute' or 'prismatic'")
            axis = _vec3(_require(dspec, "axis", dw), names, f"{dw}.axis")
            norm = math.sqrt(sum(a * a for a in axis))
            if not norm > 1e-9:
                raise ModelError(f"{dw}.axis = {dspec['axis']!r}: zero-length axis")
            axis = [a / norm for a in axis]
            # messages name the key the file actually uses
            lim_key = "limits_deg" if "limits_deg" in dspec else "limits" if "limits" in dspec else None
            if lim_key is None:
                raise ModelError(f"{dw}: missing key 'limits_deg' (or 'limits' in rad / m)")
            lim = dspec[lim_key]
            if not isinstance(lim, list) or len(lim) != 2:
                raise ModelError(f"{dw}.{lim_key} = {lim!r}: expected [min, max]")
            scale = math.pi / 180 if lim_key == "limits_deg" else 1.0
            lo_hi = [_eval_expr(v, names, f"{dw}.{lim_key}[{j}]") * scale for j, v in enumerate(lim)]
            if lo_hi[0] > lo_hi[1]:
                raise ModelError(f"{dw}.{lim_key} = {lim!r}: min > max")
            dname = _name(dspec.get("name", f"q{qi}"), f"{dw}.name")
            if dname in dof_names:  # Skeleton.dof_index would silently pick the first
                raise ModelError(f"{dw}.name = {dname!r}: duplicate DOF name "
                                 f"(also q{dof_names[dname]})")
            dof_names[dname] = qi
            dof_info[qi] = dict(name=dname, type=typ, axis=axis,
                                offset=offset if k == 0 else [0.0, 0.0, 0.0],
                                limits=lo_hi, segment=i, parent=prev, first=(k == 0))
            prev = qi
        seg_frame.append(prev)

    _check_mass_table(mass_table, seg_names, groups, sides, masses)

    missing = sorted(set(range(N_DOF)) - set(dof_info))
    if missing or len(dof_info) != N_DOF:
        raise ModelError(f"segments: the joints define {len(dof_info)} DOFs, expected "
                         f"{N_DOF} (q0..q{N_DOF - 1}); missing q indices {missing}")
    # the first DOF of each joint hangs from the parent segment's frame
    for info in dof_info.values():
        if info["first"]:
            ps = seg_parent[info["segment"]]
            info["parent"] = -1 if ps == -1 else seg_frame[ps]

    # depth levels
    depth = {}

    def dep(qi):
        if qi not in depth:
            p = dof_info[qi]["parent"]
            depth[qi] = 0 if p == -1 else dep(p) + 1
        return depth[qi]

    for qi in range(N_DOF):
        dep(qi)
    n_levels = max(depth.values()) + 1
    levels = tuple(torch.tensor([q for q in range(N_DOF) if depth[q] == k], dtype=torch.long)
                   for k in range(n_levels))

    fp = _require(data, "foot_points", "top level")
    if not isinstance(fp, dict):
        raise ModelError(f"foot_points = {fp!r}: expected a mapping name -> {{segment, position}}")
    missing_pts = [n for n in FOOT_POINT_NAMES if n not in fp]
    if missing_pts:
        raise ModelError(f"foot_points: missing {missing_pts}; all of "
                         f"{list(FOOT_POINT_NAMES)} are required")
    extra_pts = sorted(set(fp) - set(FOOT_POINT_NAMES))
    if extra_pts:
        raise ModelError(f"foot_points: unknown point(s) {extra_pts}; allowed {list(FOOT_POINT_NAMES)}")
    pt_seg, pt_local = [], []
    for n in FOOT_POINT_NAMES:
        spec = fp[n]
        _check_keys(spec, {"segment", "position"}, f"foot_points.{n}")
        seg = _require(spec, "segment", f"foot_points.{n}")
        if seg not in seg_names:
            raise ModelError(f"foot_points.{n}.segment = {seg!r}: unknown segment")
        pt_seg.append(seg_names.index(seg))
        pt_local.append(_vec3(_require(spec, "position", f"foot_points.{n}"), names,
                              f"foot_points.{n}.position", unit))

    f = dict(dtype=dtype, device=device)
    dev_long = dict(dtype=torch.long, device=device)
    return Skeleton(
        name=str(data.get("name", "model")),
        dof_names=tuple(dof_info[q]["name"] for q in range(N_DOF)),
        dof_parent=torch.tensor([dof_info[q]["parent"] for q in range(N_DOF)], **dev_long),
        dof_type=torch.tensor([REVOLUTE if dof_info[q]["type"] == "revolute" else PRISMATIC
                               for q in range(N_DOF)], **dev_long),
        dof_axis=torch.tensor([dof_info[q]["axis"] for q in range(N_DOF)], **f),
        dof_offset=torch.tensor([[dof_info[q]["offset"] for q in range(N_DOF)]], **f),
        dof_lower=torch.tensor([dof_info[q]["limits"][0] for q in range(N_DOF)], **f),
        dof_upper=torch.tensor([dof_info[q]["limits"][1] for q in range(N_DOF)], **f),
        dof_levels=tuple(lv.to(device) for lv in levels),
        dof_segment=torch.tensor([dof_info[q]["segment"] for q in range(N_DOF)], **dev_long),
        segment_names=tuple(seg_names),
        joint_names=tuple(joint_names),
        segment_parent=torch.tensor(seg_parent, **dev_long),
        segment_frame=torch.tensor(seg_frame, **dev_long),
        segment_group=tuple(groups),
        segment_side=tuple(sides),
        segment_mass=torch.tensor([masses], **f),
        segment_com=torch.tensor([coms], **f),
        point_names=FOOT_POINT_NAMES,
        point_frame=torch.tensor([seg_frame[s] for s in pt_seg], **dev_long),
        point_segment=torch.tensor(pt_seg, **dev_long),
        point_local=torch.tensor([pt_local], **f),
        reference_stature=float(stature),
        mass_table=mass_table,
    )


def _check_mass_table(table: dict[str, float], seg_names, groups, sides, masses):
    """The segment masses must reproduce the mass table (per side for limb groups)."""
    for group, kg in table.items():
        idx = [i for i, g in enumerate(groups) if g == group]
        where = f"mass_table.{group} = {kg!r}"
        if not idx:
            raise ModelError(f"{where}: no segment has group {group!r} (sum found 0 kg)")
        group_sides = {sides[i] for i in idx}
        if group_sides == {""}:
            parts = {"": idx}
        elif "" in group_sides:  # per side or whole body: the table value cannot mean both
            raise ModelError(f"{where}: group mixes midline segments "
                             f"{[seg_names[i] for i in idx if not sides[i]]} with sided ones "
                             f"{[seg_names[i] for i in idx if sides[i]]}")
        else:  # limb group: the table gives one side, both sides must match it
            parts = {side: [i for i in idx if sides[i] == side] for side in ("l", "r")}
        for side, members in parts.items():
            got = math.fsum(masses[i] for i in members)
            if not abs(got - kg) <= 1e-6 * kg:
                what = f"side {side!r} segments" if side else "segments"
                raise ModelError(f"{where}: {what} {[seg_names[i] for i in members]} "
                                 f"sum to {got!r} kg")
