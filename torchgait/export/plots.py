"""Publication figures of a solved gait (the figures of Kim et al. 2008).

Every ``plot_*`` function takes a ``results.npz`` path or the loaded dict (see
:func:`load`), writes its file(s) and returns the written paths as a list of
:class:`pathlib.Path`. Figures are built on a plain :class:`matplotlib.figure.Figure`
with an explicit Agg canvas, so importing or calling this module never touches
pyplot's global state, never picks an interactive backend and never opens a
window; figures hold no global references and are released after saving.
Every write is atomic: a temporary file in the target folder, then ``os.replace``.

Figures (paper numbering):

* :func:`plot_zmp_plan`     Fig. 7, plan view: BOS polygons per stage, footprints,
  ZMP track and projected COM;
* :func:`plot_zmp_time`     Fig. 8, ZMP and COM vs time against the BOS extent;
* :func:`plot_durations`    Fig. 11, stage durations;
* :func:`plot_joint_angles` Fig. 12, right hip / knee / ankle angle histories with
  scaled first and second derivatives;
* :func:`plot_stick_strip`  Fig. 6, film strip of stick figures (side and top);
* :func:`plot_gif`          animated GIF of the walk (side and top);
* :func:`plot_all`          all of the above into one folder;
* :func:`draw_posture`      front and side views of one posture.

Colours are the same everywhere: left ``tab:blue``, right ``tab:red``, trunk dark
grey, ZMP black, COM ``tab:green`` (not blue, which would read as "left").
"Projected COM" is the COM projected onto the ground plane z = 0 along gravity:
straight down on level ground; on a slope (gravity tilted in the ground frame)
it is where a static ZMP would be, so it stays comparable with the ZMP.
Ground frame: x anterior, y left, z up; metres, seconds, radians (angles are
plotted in degrees).
"""

from __future__ import annotations

import math
import os
import tempfile
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np

__all__ = [
    "load",
    "convex_hull",
    "bos_polygon",
    "plot_zmp_plan",
    "plot_zmp_time",
    "plot_durations",
    "plot_joint_angles",
    "plot_stick_strip",
    "plot_gif",
    "plot_all",
    "draw_posture",
    "LEFT_COLOR",
    "RIGHT_COLOR",
]

LEFT_COLOR = "tab:blue"
RIGHT_COLOR = "tab:red"
CENTRE_COLOR = "0.25"
ZMP_COLOR = "black"
COM_COLOR = "tab:green"
DS_COLOR = "0.6"
BOS_BAND_COLOR = "0.82"
SIDE_COLOR = {"L": LEFT_COLOR, "R": RIGHT_COLOR, "C": CENTRE_COLOR}
# Stage outlines in the plan view: tab10 without blue / green / red (left, COM, right).
_STAGE_PALETTE = ("tab:orange", "tab:purple", "tab:brown", "tab:pink",
                  "tab:olive", "tab:cyan", "tab:gray")
DPI = 120

_STYLE = {
    "font.size": 10,
    "axes.titlesize": 11,
    "axes.labelsize": 10,
    "xtick.labelsize": 9,
    "ytick.labelsize": 9,
    "legend.fontsize": 8.5,
    "legend.framealpha": 0.9,
    "figure.titlesize": 12,
    "axes.spines.top": False,
    "axes.spines.right": False,
    "axes.grid": False,
    "savefig.dpi": DPI,
    "figure.dpi": DPI,
}

# Standard foot-point order of the results contract.
_DEFAULT_FOOT_POINTS = ("LH1", "LH2", "LB1", "LB2", "LT1", "LT2",
                        "RH1", "RH2", "RB1", "RB2", "RT1", "RT2")
# Outline of one foot: medial heel, ball, toe, then back along the lateral edge.
_OUTLINE = ("H1", "B1", "T1", "T2", "B2", "H2")


# ----------------------------------------------------------------------------
# loading and validation
# ----------------------------------------------------------------------------

def load(path) -> dict:
    """``numpy.load(path, allow_pickle=False)`` into a plain dict of arrays."""
    with np.load(Path(path), allow_pickle=False) as z:
        return {k: np.asarray(z[k]) for k in z.files}


def _as_dict(res) -> dict:
    if isinstance(res, (str, os.PathLike)):
        return load(res)
    if isinstance(res, Mapping):
        return dict(res)
    if hasattr(res, "files"):  # an open NpzFile
        return {k: np.asarray(res[k]) for k in res.files}
    raise TypeError(f"expected a results path or dict, got {type(res).__name__}")


# Expected shape of each key, in symbolic dimensions (None: any length).
_SHAPES = {
    "time": ("T",), "sample_time": ("N",),
    "q": ("T", "D"), "qd": ("T", "D"), "qdd": ("T", "D"), "dof_names": ("D",),
    "segment_com": ("T", "S", 3),
    "joint_names": ("J",), "joint_parent": ("J",), "joint_position": ("T", "J", 3),
    "foot_point_names": ("P",), "foot_point": ("T", "P", 3), "contact": ("T", "P"),
    "stage_names": ("G",), "stage_time": ("G1",),
    "com": ("T", 3), "zmp": ("T", 3), "gravity": (3,),
}


def _require(res, keys: Sequence[str], who: str) -> dict:
    """The results as a dict, checked to hold `keys` with consistent shapes.

    Raises KeyError naming a missing key, ValueError naming a key of a wrong shape.
    """
    d = _as_dict(res)
    for k in keys:
        if k not in d:
            raise KeyError(f"results are missing the key '{k}' (needed by {who})")
    dims: dict[str, int] = {}
    for k in keys:
        spec = _SHAPES.get(k)
        if spec is None:
            continue
        a = np.asarray(d[k])
        if a.ndim != len(spec):
            raise ValueError(f"results key '{k}' has shape {a.shape}, expected {len(spec)} "
                             f"dimensions {spec} (in {who})")
        for n, s in zip(a.shape, spec, strict=True):
            if isinstance(s, int):
                ok = n == s
            else:
                ok = dims.setdefault(s, n) == n
            if not ok:
                raise ValueError(f"results key '{k}' has shape {a.shape}, inconsistent with "
                                 f"{spec} given the other keys {dims} (in {who})")
    if "stage_names" in keys and "stage_time" in keys and dims.get("G1") != dims.get("G", 0) + 1:
        raise ValueError(f"results key 'stage_time' must have len(stage_names)+1 = "
                         f"{dims.get('G', 0) + 1} entries, has {dims.get('G1')} (in {who})")
    return d


# ----------------------------------------------------------------------------
# geometry helpers
# ----------------------------------------------------------------------------

def convex_hull(points) -> np.ndarray:
    """Convex hull of 2-D points by Andrew's monotone chain.

    Returns the hull vertices (H, 2) in **counter-clockwise** order (with x to
    the right and y up), starting from the point of smallest x (then smallest y),
    without repeating the first vertex; collinear boundary points and duplicates
    are dropped. Fewer than three distinct points are returned as they are (sorted).
    """
    p = np.asarray(points, dtype=float)
    if p.ndim != 2 or p.shape[1] != 2:
        raise ValueError(f"convex_hull expects an (n, 2) array, got shape {p.shape}")
    p = p[np.all(np.isfinite(p), axis=1)]
    if len(p) == 0:
        return np.zeros((0, 2))
    p = np.unique(p, axis=0)  # sorted by x, then y
    if len(p) < 3:
        return p

    def build(seq):
        chain: list[np.ndarray] = []
        for pt in seq:
            while len(chain) >= 2:
                o, a = chain[-2], chain[-1]
                cross = (a[0] - o[0]) * (pt[1] - o[1]) - (a[1] - o[1]) * (pt[0] - o[0])
                if cross > 0:
                    break
                chain.pop()
            chain.append(pt)
        return chain

    lower = build(p)
    upper = build(p[::-1])
    hull = np.array(lower[:-1] + upper[:-1])
    return hull if len(hull) else p[:1]


def bos_polygon(res, frame: int) -> np.ndarray:
    """Base of support at `frame`: the (H, 2) hull (x, y) of the foot points in contact."""
    d = _require(res, ("foot_point", "contact"), "bos_polygon")
    pts = d["foot_point"][frame][d["contact"][frame].astype(bool)]
    return convex_hull(pts[:, :2])


def _bos_extent(d: dict, axis: int) -> tuple[np.ndarray, np.ndarray]:
    """Per-frame min and max of the contact points along `axis` (NaN without contact)."""
    fp = d["foot_point"][..., axis]
    c = d["contact"].astype(bool)
    lo = np.where(c, fp, np.inf).min(axis=1)
    hi = np.where(c, fp, -np.inf).max(axis=1)
    none = ~c.any(axis=1)
    lo[none] = np.nan
    hi[none] = np.nan
    return lo, hi


def _nearest_frame(time: np.ndarray, t: float) -> int:
    return int(np.argmin(np.abs(np.asarray(time) - t)))


def _at_samples(d: dict, key: str) -> np.ndarray:
    """`key` (T, 3) interpolated at the optimizer's sample times (or all frames)."""
    t = d["time"]
    st = d.get("sample_time")
    st = t if st is None or len(st) == 0 else np.asarray(st)
    a = d[key]
    return np.stack([np.interp(st, t, a[:, k]) for k in range(a.shape[1])], axis=1)


def _com_ground(d: dict) -> tuple[np.ndarray, str]:
    """The COM projected onto the ground plane z = 0 along gravity, and a legend label.

    With vertical gravity this is the plain (x, y) of the COM; with a tilted
    gravity (a slope) it is where a static ZMP would sit.
    """
    com = np.asarray(d["com"], float)
    g = d.get("gravity")
    g = None if g is None else np.asarray(g, float)
    if g is None or g.shape != (3,) or not g[2] < 0 or np.hypot(g[0], g[1]) < 1e-9 * -g[2]:
        out = com.copy()
        out[:, 2] = 0.0
        return out, "COM (ground projection)"
    return com - com[:, 2:3] / g[2] * g, "COM (projected along gravity)"


def _stage_mids(d: dict) -> np.ndarray:
    st = d["stage_time"]
    return 0.5 * (st[:-1] + st[1:])


def _stage_kind(name: str) -> str:
    """'DS', 'LSS', 'RSS' or '' for a stage name such as LDS / LSS / RDS / RSS."""
    n = str(name).upper()
    if n.endswith("DS"):
        return "DS"
    if n.endswith("SS"):
        return "LSS" if n.startswith("L") else "RSS" if n.startswith("R") else "SS"
    return ""


def _gravity_slope(d: dict) -> float | None:
    """Ground slope angle [rad] encoded in a tilted gravity (positive: uphill), or None."""
    g = d.get("gravity")
    if g is None:
        return None
    g = np.asarray(g, float)
    if g.shape != (3,) or not np.all(np.isfinite(g)) or g[2] >= 0:
        return None
    a = math.atan2(-g[0], -g[2])
    return a if abs(a) > 1e-4 else None


# ----------------------------------------------------------------------------
# body description (which joint is on which side, how to draw the feet)
# ----------------------------------------------------------------------------

class _Body:
    """Index bookkeeping for stick figures."""

    def __init__(self, joint_parent, joint_names=None, foot_point_names=None,
                 n_points: int = 12, ref_position=None):
        self.parent = np.asarray(joint_parent, dtype=int)
        J = len(self.parent)
        names = None if joint_names is None else [str(n) for n in joint_names]
        side = []
        for j in range(J):
            n = names[j].lower() if names is not None else ""
            if n.endswith("_l") or n.startswith("left"):
                side.append("L")
            elif n.endswith("_r") or n.startswith("right"):
                side.append("R")
            elif names is None and ref_position is not None:
                dy = ref_position[j, 1] - ref_position[0, 1]
                side.append("L" if dy > 0.03 else "R" if dy < -0.03 else "C")
            else:
                side.append("C")
        self.side = side
        # segments parent -> joint, coloured by the child joint's side, except the
        # girdles (trunk joint -> hip / shoulder), which belong to the trunk
        bone_side = ["C" if self.parent[j] >= 0 and side[int(self.parent[j])] == "C" else side[j]
                     for j in range(J)]
        self.bones = {s: [(int(self.parent[j]), j) for j in range(J)
                          if self.parent[j] >= 0 and bone_side[j] == s] for s in "LCR"}
        # leaves that carry a distal segment worth drawing (forearms): extended
        # through the segment COM when it is known; feet / toes are drawn from points.
        has_child = np.zeros(J, bool)
        has_child[self.parent[self.parent >= 0]] = True
        self.tips = []
        if names is not None:
            for j in range(J):
                n = names[j].lower()
                if not has_child[j] and not any(w in n for w in ("toe", "ankle", "foot")):
                    self.tips.append(j)
        self.ankle = {}
        if names is not None:
            for j, n in enumerate(names):
                if n.lower().startswith("ankle") and side[j] in "LR":
                    self.ankle[side[j]] = j
        elif ref_position is not None:
            # no names: the ankle is the parent of the lowest leaf on each side (the toe)
            for s in "LR":
                leaves = [j for j in range(J) if side[j] == s and not has_child[j]]
                if leaves:
                    toe = min(leaves, key=lambda j: ref_position[j, 2])
                    if self.parent[toe] >= 0 and side[int(self.parent[toe])] == s:
                        self.ankle[s] = int(self.parent[toe])
        fpn = ([str(n) for n in foot_point_names] if foot_point_names is not None
               else list(_DEFAULT_FOOT_POINTS[:n_points]))
        self.feet: dict[str, dict] = {}
        for s in "LR":
            idx = {n[1:]: i for i, n in enumerate(fpn) if n[:1].upper() == s}
            if not idx:
                continue
            outline = [idx[k] for k in _OUTLINE if k in idx]
            heel = [idx[k] for k in ("H1", "H2") if k in idx]
            self.feet[s] = {"points": sorted(idx.values()), "outline": outline, "heel": heel}

    @classmethod
    def from_results(cls, d: dict) -> _Body:
        return cls(d["joint_parent"], d.get("joint_names"), d.get("foot_point_names"),
                   d["foot_point"].shape[1], d["joint_position"][0])

    def lines(self, jp, fp, com=None) -> dict[str, list[np.ndarray]]:
        """Polylines (k, 3) per side: bones, forearm tips, foot outlines, ankle-heel."""
        out: dict[str, list[np.ndarray]] = {s: [] for s in "LCR"}
        for s, bones in self.bones.items():
            out[s] += [jp[[p, j]] for p, j in bones]
        if com is not None:
            for j in self.tips:
                tip = jp[j] + 2.0 * (com[j] - jp[j])
                out[self.side[j]].append(np.stack([jp[j], tip]))
        if fp is not None:
            for s, f in self.feet.items():
                if len(f["outline"]) >= 2:
                    o = fp[f["outline"]]
                    out[s].append(np.vstack([o, o[:1]]))
                if s in self.ankle and f["heel"]:
                    out[s].append(np.stack([jp[self.ankle[s]], fp[f["heel"]].mean(0)]))
        return out


def _nan_join(polys: list[np.ndarray], dims: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """Concatenate polylines into one NaN-separated (x, y) pair for a single Line2D."""
    if not polys:
        return np.array([np.nan]), np.array([np.nan])
    xs, ys = [], []
    for p in polys:
        xs += [p[:, dims[0]], [np.nan]]
        ys += [p[:, dims[1]], [np.nan]]
    return np.concatenate(xs), np.concatenate(ys)


def _draw_stick(ax, lines: dict, dims, offset=(0.0, 0.0), lw=1.8, order="LCR", alpha=1.0,
                zorder=3):
    for k, s in enumerate(order):
        x, y = _nan_join(lines[s], dims)
        ax.plot(x + offset[0], y + offset[1], color=SIDE_COLOR[s], lw=lw, alpha=alpha,
                solid_capstyle="round", solid_joinstyle="round", zorder=zorder + 0.1 * k)


# ----------------------------------------------------------------------------
# figure plumbing
# ----------------------------------------------------------------------------

def _figure(figsize):
    import matplotlib
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    with matplotlib.rc_context(_STYLE):
        fig = Figure(figsize=figsize, dpi=DPI, layout="constrained")
        FigureCanvasAgg(fig)
    return fig


def _tmp_path(path: Path) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.",
                               suffix=path.suffix or ".png")
    os.close(fd)
    return Path(tmp)


def _current_umask() -> int:
    try:  # Linux: read it without changing it
        with open("/proc/self/status") as fh:
            for line in fh:
                if line.startswith("Umask:"):
                    return int(line.split()[1], 8)
    except OSError:
        pass
    return 0o022


def _fix_mode(path: Path) -> None:
    """Give a file made by mkstemp (0600) the usual 0666 & ~umask mode."""
    try:
        os.chmod(path, 0o666 & ~_current_umask())
    except OSError:
        pass


def _save(fig, path) -> list[Path]:
    """Atomically save `fig` to `path` (format from the suffix, PNG by default)."""
    import matplotlib

    path = Path(path)
    tmp = _tmp_path(path)
    fmt = path.suffix[1:].lower() or "png"
    try:
        with matplotlib.rc_context(_STYLE):
            fig.savefig(tmp, format=fmt, dpi=DPI)
        os.replace(tmp, path)
        _fix_mode(path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    finally:
        fig.clear()
    return [path]


def _styled(fn):
    """Run a plotting function under the module's rc style."""
    import functools

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        import matplotlib

        with matplotlib.rc_context(_STYLE):
            return fn(*args, **kwargs)

    return wrapper


def _stage_lines(ax, d: dict, labels: bool = False, fontsize: float = 8.5):
    """Stage boundaries as dotted verticals; names centred above the axes if `labels`."""
    from matplotlib.transforms import blended_transform_factory

    st = d["stage_time"]
    for t in st:
        ax.axvline(t, color="0.55", lw=0.8, ls=(0, (3, 3)), zorder=0.5)
    if labels:
        tr = blended_transform_factory(ax.transData, ax.transAxes)
        for name, t0, t1 in zip(d["stage_names"], st[:-1], st[1:], strict=True):
            kind = _stage_kind(name)
            c = LEFT_COLOR if kind == "LSS" else RIGHT_COLOR if kind == "RSS" else "0.3"
            ax.text(0.5 * (t0 + t1), 1.01, str(name), transform=tr, ha="center", va="bottom",
                    fontsize=fontsize, color=c, clip_on=False)


def _fmt_s(x: float) -> str:
    return f"{x:.2f}".rstrip("0").rstrip(".") if abs(x) >= 0.01 else f"{x:.1e}"


# ----------------------------------------------------------------------------
# Fig. 7: plan view of BOS, footprints, ZMP and COM
# ----------------------------------------------------------------------------

def _stances(contact_foot: np.ndarray) -> list[tuple[int, int]]:
    """Contiguous runs [a, b) of frames where the foot has any point in contact."""
    on = contact_foot.any(axis=1).astype(int)
    edges = np.diff(np.concatenate([[0], on, [0]]))
    return list(zip(np.flatnonzero(edges == 1), np.flatnonzero(edges == -1), strict=True))


@_styled
def plot_zmp_plan(res, path) -> list[Path]:
    """Fig. 7: plan view (x-y) of the BOS of every stage, footprints, ZMP and COM.

    Each stage's BOS (hull of the contact points at the stage's mid frame) is
    outlined in its own colour (dashed: double support, solid: single support);
    every stance of each foot is drawn as the outline of its six points at the
    frame of the stance with the most points in contact (blue left, red right);
    the ZMP at the sample times as black dots; the COM projected along gravity as
    green open squares.
    """
    from matplotlib.lines import Line2D
    from matplotlib.patches import Polygon

    d = _require(res, ("time", "foot_point", "contact", "stage_names", "stage_time",
                       "zmp", "com"), "plot_zmp_plan")
    body = _Body(np.full(1, -1), None, d.get("foot_point_names"), d["foot_point"].shape[1])
    time, fp, contact = d["time"], d["foot_point"], d["contact"].astype(bool)
    com_g, com_label = _com_ground(d)
    zmp_s, com_s = _at_samples(d, "zmp"), _at_samples(dict(d, com=com_g), "com")

    # extent -> figure size with an equal aspect
    allxy = np.vstack([fp[..., :2][contact], zmp_s[:, :2], com_s[:, :2]])
    allxy = allxy[np.all(np.isfinite(allxy), axis=1)]
    lo, hi = allxy.min(0), allxy.max(0)
    span = np.maximum(hi - lo, 0.2)
    pad = 0.06 * span.max()
    width = 11.0
    axes_h = (width - 0.9) * (span[1] + 2 * pad) / (span[0] + 2 * pad)
    fig = _figure((width, float(np.clip(axes_h + 1.6, 3.4, 10.0))))
    ax = fig.add_subplot()

    # footprints
    for s, f in body.feet.items():
        for a, b in _stances(contact[:, f["points"]]):
            n_on = contact[a:b][:, f["points"]].sum(1)
            flat = a + np.flatnonzero(n_on == n_on.max())
            k = int(flat[len(flat) // 2])
            o = fp[k, f["outline"], :2]
            ax.add_patch(Polygon(o, closed=True, fill=True, fc=SIDE_COLOR[s], alpha=0.07,
                                 ec="none", zorder=1))
            ax.add_patch(Polygon(o, closed=True, fill=False, ec=SIDE_COLOR[s], lw=1.0,
                                 zorder=2.2))  # above the (wider) BOS outlines
            pts = fp[k, f["points"], :2]
            ax.plot(pts[:, 0], pts[:, 1], ls="none", marker="o", ms=2.2, color=SIDE_COLOR[s],
                    zorder=2.3)

    # BOS per stage at its mid frame
    handles = []
    for g, (name, tm) in enumerate(zip(d["stage_names"], _stage_mids(d), strict=True)):
        k = _nearest_frame(time, tm)
        hull = bos_polygon(d, k)
        col = _STAGE_PALETTE[g % len(_STAGE_PALETTE)]
        ls = "--" if _stage_kind(name) == "DS" else "-"
        if len(hull) >= 3:
            ax.add_patch(Polygon(hull, closed=True, fill=True, fc=col, alpha=0.10, ec="none",
                                 zorder=1.5))
            ax.add_patch(Polygon(hull, closed=True, fill=False, ec=col, lw=2.6, ls=ls,
                                 alpha=0.85, zorder=2))
        handles.append(Line2D([], [], color=col, lw=2.4, ls=ls,
                              label=f"BOS {g + 1}: {name} ({time[k]:.2f} s)"))

    ax.plot(zmp_s[:, 0], zmp_s[:, 1], color=ZMP_COLOR, lw=0.6, alpha=0.5, zorder=3)
    ax.plot(zmp_s[:, 0], zmp_s[:, 1], ls="none", marker="o", ms=3.5, color=ZMP_COLOR,
            zorder=4)
    ax.plot(com_s[:, 0], com_s[:, 1], ls="none", marker="s", ms=4.5, mfc="none",
            mec=COM_COLOR, mew=1.0, zorder=3.5)

    handles = [
        Line2D([], [], ls="none", marker="o", ms=3.5, color=ZMP_COLOR, label="ZMP (sample times)"),
        Line2D([], [], ls="none", marker="s", ms=4.5, mfc="none", mec=COM_COLOR,
               label=com_label),
        Line2D([], [], color=LEFT_COLOR, lw=0.9, marker="o", ms=2.2, label="left footprints"),
        Line2D([], [], color=RIGHT_COLOR, lw=0.9, marker="o", ms=2.2, label="right footprints"),
    ] + handles
    ax.set_xlim(lo[0] - pad, lo[0] + span[0] + pad)
    ax.set_ylim(lo[1] - pad, lo[1] + span[1] + pad)
    ax.set_aspect("equal", adjustable="box")
    ax.set_xlabel("x, anterior (m)")
    ax.set_ylabel("y, left (m)")
    ax.set_title("ZMP, COM and base of support (plan view)")
    ax.grid(True, color="0.92", lw=0.6, zorder=0)
    fig.legend(handles=handles, loc="outside lower center", ncol=4, frameon=False)
    return _save(fig, path)


# ----------------------------------------------------------------------------
# Fig. 8: ZMP and COM vs time against the BOS extent
# ----------------------------------------------------------------------------

@_styled
def plot_zmp_time(res, path) -> list[Path]:
    """Fig. 8: x (anterior-posterior) and y (medio-lateral) of ZMP and COM vs time.

    The grey band is the BOS extent along that axis (min / max of the contact
    points at each frame); dotted verticals are stage boundaries, named on top.
    """
    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch

    d = _require(res, ("time", "foot_point", "contact", "stage_names", "stage_time",
                       "zmp", "com"), "plot_zmp_time")
    t = d["time"]
    st = d.get("sample_time")
    st = t if st is None or len(st) == 0 else st
    zmp_s = _at_samples(d, "zmp")
    com_g, com_label = _com_ground(d)
    fig = _figure((9.0, 6.4))
    axes = fig.subplots(2, 1, sharex=True)
    titles = ("anterior-posterior", "medio-lateral")
    for ax, axis, ttl in zip(axes, (0, 1), titles, strict=True):
        lo, hi = _bos_extent(d, axis)
        ax.fill_between(t, lo, hi, color=BOS_BAND_COLOR, lw=0, zorder=1, step=None)
        ax.plot(t, d["zmp"][:, axis], color=ZMP_COLOR, lw=1.0, zorder=3)
        ax.plot(st, zmp_s[:, axis], ls="none", marker="o", ms=3, color=ZMP_COLOR, zorder=4)
        ax.plot(t, com_g[:, axis], color=COM_COLOR, lw=1.6, ls="--", zorder=2.5)
        _stage_lines(ax, d, labels=(axis == 0))
        ax.set_ylabel(f"{'xy'[axis]}, {ttl} (m)")
        ax.set_xlim(t[0], t[-1])
    axes[-1].set_xlabel("time (s)")
    handles = [
        Line2D([], [], color=ZMP_COLOR, lw=1.0, marker="o", ms=3,
               label="ZMP (dots: sample times)"),
        Line2D([], [], color=COM_COLOR, lw=1.6, ls="--", label=com_label),
        Patch(color=BOS_BAND_COLOR, label="BOS extent"),
    ]
    fig.legend(handles=handles, loc="outside lower center", ncol=3, frameon=False)
    fig.suptitle("ZMP and COM against the base of support")
    return _save(fig, path)


# ----------------------------------------------------------------------------
# Fig. 11: stage durations
# ----------------------------------------------------------------------------

@_styled
def plot_durations(res, path, d_min: float | None = 0.1) -> list[Path]:
    """Fig. 11: bar chart of the stage durations ``diff(stage_time)`` [s].

    Double-support bars grey, single-support bars in the stance foot's colour;
    a dashed line at `d_min` (None: no line); each bar labelled with its value.
    """
    from matplotlib.patches import Patch

    d = _require(res, ("stage_names", "stage_time"), "plot_durations")
    names = [str(n) for n in d["stage_names"]]
    dur = np.diff(np.asarray(d["stage_time"], float))
    kinds = [_stage_kind(n) for n in names]
    colors = [DS_COLOR if k == "DS" else LEFT_COLOR if k == "LSS" else RIGHT_COLOR
              if k == "RSS" else "tab:olive" for k in kinds]
    fig = _figure((max(5.5, 0.75 * len(names) + 2.5), 4.2))
    ax = fig.add_subplot()
    x = np.arange(len(names))
    bars = ax.bar(x, dur, color=colors, width=0.7, edgecolor="0.2", linewidth=0.6, zorder=2)
    for b, v in zip(bars, dur, strict=True):
        ax.annotate(f"{v:.2f}", (b.get_x() + b.get_width() / 2, v), xytext=(0, 2),
                    textcoords="offset points", ha="center", va="bottom", fontsize=8.5)
    ax.set_xticks(x, [f"{n}\n{i + 1}" for i, n in enumerate(names)])
    ax.set_xlim(-0.6, len(names) - 0.4)
    top = float(np.nanmax(dur)) if len(dur) else 1.0
    handles = []
    if "DS" in kinds:
        handles.append(Patch(fc=DS_COLOR, ec="0.2", lw=0.6, label="double support"))
    if "LSS" in kinds:
        handles.append(Patch(fc=LEFT_COLOR, ec="0.2", lw=0.6, label="single support, left"))
    if "RSS" in kinds:
        handles.append(Patch(fc=RIGHT_COLOR, ec="0.2", lw=0.6, label="single support, right"))
    if d_min is not None:
        line = ax.axhline(d_min, color="black", ls="--", lw=1.0, zorder=3,
                          label=f"minimum duration ({_fmt_s(d_min)} s)")
        handles.append(line)
        top = max(top, d_min)
    ax.set_ylim(0, top * 1.28)
    ax.set_ylabel("duration (s)")
    ax.set_xlabel("stage")
    ax.set_title(f"Stage durations (total {float(np.nansum(dur)):.2f} s)")
    ax.grid(True, axis="y", color="0.92", lw=0.6, zorder=0)
    ax.legend(handles=handles, loc="upper right", ncol=2, frameon=False)
    return _save(fig, path)


# ----------------------------------------------------------------------------
# Fig. 12: joint angle histories
# ----------------------------------------------------------------------------

def _nice_floor(x: float) -> float:
    """Largest 1, 2 or 5 times a power of ten not above x (x > 0)."""
    if not np.isfinite(x) or x <= 0:
        return 1.0
    e = math.floor(math.log10(x))
    for m in (5, 2, 1):
        if m * 10.0 ** e <= x * (1 + 1e-9):
            return m * 10.0 ** e
    return 10.0 ** e


def _fmt_scale(s: float) -> str:
    if s >= 1:
        return f"{s:g}"
    inv = 1.0 / s
    if abs(inv - round(inv)) < 1e-6:
        return f"1/{int(round(inv))}"
    return f"{s:g}"


_ANGLE_DOFS = (("hip_extension", "hip extension"),
               ("knee_extension", "knee extension"),
               ("ankle_plantarflexion", "ankle plantar flexion"))


@_styled
def plot_joint_angles(res, path, side: str = "r") -> list[Path]:
    """Fig. 12: right hip extension, knee extension and ankle plantar flexion.

    Each panel: the angle [deg], its velocity and acceleration scaled by a
    1-2-5 factor so they fit the angle's range (the factor is in the legend);
    stage boundaries dotted, stage names on the top panel.
    """
    d = _require(res, ("time", "q", "qd", "qdd", "dof_names", "stage_names", "stage_time"),
                  "plot_joint_angles")
    names = [str(n) for n in d["dof_names"]]
    side = side.lower()
    col = LEFT_COLOR if side == "l" else RIGHT_COLOR
    t = d["time"]
    fig = _figure((9.5, 8.4))
    axes = fig.subplots(3, 1, sharex=True)
    for i, (ax, (dof, label)) in enumerate(zip(axes, _ANGLE_DOFS, strict=True)):
        key = f"{dof}_{side}"
        if key not in names:
            raise ValueError(f"dof_names has no '{key}' (needed by plot_joint_angles)")
        j = names.index(key)
        q, qd, qdd = (np.degrees(d[k][:, j]) for k in ("q", "qd", "qdd"))
        amp = max(float(np.nanmax(np.abs(q))), 1e-6)
        s1 = _nice_floor(amp / max(float(np.nanmax(np.abs(qd))), 1e-12))
        s2 = _nice_floor(amp / max(float(np.nanmax(np.abs(qdd))), 1e-12))
        ax.axhline(0, color="0.8", lw=0.6, zorder=0.4)
        ax.plot(t, q, color=col, lw=2.0, label="angle (deg)", zorder=3)
        ax.plot(t, qd * s1, color="black", lw=1.1, ls="--",
                label=f"velocity × {_fmt_scale(s1)} (deg/s)", zorder=2.5)
        ax.plot(t, qdd * s2, color="0.45", lw=1.0, ls="-.",
                label=f"acceleration × {_fmt_scale(s2)} (deg/s²)", zorder=2)
        _stage_lines(ax, d, labels=(i == 0))
        ax.set_ylabel(f"{label} (deg)")
        ax.set_xlim(t[0], t[-1])
        ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), frameon=False,
                  title=f"{label}, {'left' if side == 'l' else 'right'}",
                  title_fontsize=8.5, alignment="left")
    axes[-1].set_xlabel("time (s)")
    fig.suptitle(f"{'Left' if side == 'l' else 'Right'} leg joint angles")
    return _save(fig, path)


# ----------------------------------------------------------------------------
# Fig. 6: film strip of stick figures
# ----------------------------------------------------------------------------

def _pose_lines(d: dict, body: _Body, k: int) -> dict:
    com = d.get("segment_com")
    com = com[k] if com is not None and com.shape == d["joint_position"].shape else None
    return body.lines(d["joint_position"][k], d["foot_point"][k], com)


def _extent(lines: dict, axis: int) -> tuple[float, float]:
    v = np.concatenate([p[:, axis] for s in lines for p in lines[s]] or [np.zeros(1)])
    return float(np.nanmin(v)), float(np.nanmax(v))


@_styled
def plot_stick_strip(res, path, n: int = 9, offset: float | None = None) -> list[Path]:
    """Fig. 6: `n` stick figures equally spaced in time, side (x-z) and top (x-y).

    Left limbs blue, right red, trunk grey; feet drawn as the heel-ball-toe
    outline of their foot points (plus an ankle-heel line); points in contact
    black; the top view also shades each pose's BOS. When consecutive poses
    would overlap, pose k is shifted along x by k·Δ with the smallest Δ that
    separates them (`offset` forces Δ; 0 draws true positions); Δ is stated in the
    x label.
    """
    from matplotlib.patches import Polygon

    d = _require(res, ("time", "joint_position", "joint_parent", "foot_point", "contact"),
                 "plot_stick_strip")
    T = len(d["time"])
    n = int(max(1, min(n, T)))
    frames = np.unique(np.round(np.linspace(0, T - 1, n)).astype(int))
    body = _Body.from_results(d)
    poses = [_pose_lines(d, body, k) for k in frames]
    ext = [_extent(p, 0) for p in poses]
    if offset is None:
        gap = 0.06
        need = [ext[i][1] + gap - ext[i + 1][0] for i in range(len(ext) - 1)]
        offset = max([0.0] + need)
        offset = math.ceil(offset * 20) / 20 if offset > 0 else 0.0  # 5 cm steps
    shifts = offset * np.arange(len(frames))
    xs = [(e[0] + s, e[1] + s) for e, s in zip(ext, shifts, strict=True)]
    x0, x1 = min(a for a, _ in xs), max(b for _, b in xs)
    zs = [_extent(p, 2) for p in poses]
    ys = [_extent(p, 1) for p in poses]
    z0, z1 = min(0.0, min(a for a, _ in zs)), max(b for _, b in zs)
    y0, y1 = min(a for a, _ in ys), max(b for _, b in ys)
    padx, padz, pady = 0.05 * (x1 - x0) + 0.05, 0.08, 0.08
    wx = x1 - x0 + 2 * padx
    hz, hy = z1 - z0 + padz + 0.1, y1 - y0 + 2 * pady
    width = float(np.clip(1.7 * wx, 8.0, 16.0))
    scale = (width - 1.0) / wx  # inches per metre on both panels
    height = float(np.clip(scale * (hz + hy) + 1.5, 4.0, 12.0))
    fig = _figure((width, height))
    gs = fig.add_gridspec(2, 1, height_ratios=[hz, hy])
    side_ax, top_ax = fig.add_subplot(gs[0]), fig.add_subplot(gs[1])

    fp, c = d["foot_point"], d["contact"].astype(bool)
    side_ax.axhline(0.0, color="0.35", lw=1.2, zorder=1)
    side_ax.fill_between([x0 - padx, x1 + padx], -1, 0, color="0.93", zorder=0.5)
    for k, lines, sx in zip(frames, poses, shifts, strict=True):
        _draw_stick(side_ax, lines, (0, 2), (sx, 0.0), order="LCR")
        _draw_stick(top_ax, lines, (0, 1), (sx, 0.0), lw=1.5, order="LRC")
        on = fp[k][c[k]]
        side_ax.plot(on[:, 0] + sx, on[:, 2], ls="none", marker="o", ms=2.5, color="black",
                     zorder=5)
        top_ax.plot(on[:, 0] + sx, on[:, 1], ls="none", marker="o", ms=2.5, color="black",
                    zorder=5)
        hull = convex_hull(on[:, :2]) if len(on) else np.zeros((0, 2))
        if len(hull) >= 3:
            top_ax.add_patch(Polygon(hull + [sx, 0.0], closed=True, fc="0.6", alpha=0.3,
                                     ec="none", zorder=1))
        cx = 0.5 * (_extent(lines, 0)[0] + _extent(lines, 0)[1]) + sx
        side_ax.text(cx, z0 - 0.03, f"{d['time'][k]:.2f} s", ha="center", va="top",
                     fontsize=8, color="0.25")
    for ax in (side_ax, top_ax):
        ax.set_xlim(x0 - padx, x1 + padx)
        ax.set_aspect("equal", adjustable="box")
    side_ax.set_ylim(z0 - 0.1, z1 + padz)
    side_ax.set_yticks([v for v in side_ax.get_yticks() if z0 - 1e-9 <= v <= z1 + padz])
    top_ax.set_ylim(y0 - pady, y1 + pady)
    side_ax.set_ylabel("z, up (m)")
    top_ax.set_ylabel("y, left (m)")
    side_ax.set_title("side view (from the right)", loc="left")
    top_ax.set_title("top view", loc="left")
    if offset > 0:
        # shifted poses: absolute x ticks would mislead, so show a scale bar instead
        for ax in (side_ax, top_ax):
            ax.set_xticks([])
            ax.spines["bottom"].set_visible(ax is top_ax)
        top_ax.set_xlabel(f"x, anterior: pose k drawn shifted by k × {offset:.2f} m "
                          "for clarity (scale bar 0.5 m)")
        bx = x1 + padx - 0.55
        by = y0 - pady + 0.25 * pady
        top_ax.plot([bx, bx + 0.5], [by, by], color="black", lw=2.5, solid_capstyle="butt",
                    zorder=6)
        top_ax.text(bx + 0.25, by + 0.01, "0.5 m", ha="center", va="bottom", fontsize=8)
    else:
        top_ax.set_xlabel("x, anterior (m)")
        side_ax.tick_params(labelbottom=True)
    from matplotlib.lines import Line2D

    handles = [Line2D([], [], color=LEFT_COLOR, lw=1.8, label="left"),
               Line2D([], [], color=RIGHT_COLOR, lw=1.8, label="right"),
               Line2D([], [], color=CENTRE_COLOR, lw=1.8, label="trunk"),
               Line2D([], [], ls="none", marker="o", ms=3, color="black",
                      label="foot points in contact")]
    side_ax.legend(handles=handles, loc="upper right", ncol=4, frameon=False,
                   bbox_to_anchor=(1.0, 1.12))
    title = "Stick figures"
    slope = _gravity_slope(d)
    if slope is not None:  # gravity's direction in the side view
        g = np.asarray(d["gravity"], float)
        u = g[[0, 2]] / max(float(np.hypot(g[0], g[2])), 1e-12)
        gx, gz = x0 - padx + 0.12, z1 - 0.05
        side_ax.annotate("", xy=(gx + 0.3 * u[0], gz + 0.3 * u[1]), xytext=(gx, gz),
                         arrowprops={"arrowstyle": "-|>", "color": "0.2", "lw": 1.4})
        side_ax.text(gx + 0.3 * u[0] + 0.03, gz + 0.15 * u[1], "g", fontsize=10,
                     style="italic", color="0.2", va="center")
        title += (f"  (ground slope {math.degrees(abs(slope)):.1f}° "
                  f"{'uphill' if slope > 0 else 'downhill'}, as tilted gravity; ground frame drawn level)")
    fig.suptitle(title)
    return _save(fig, path)


# ----------------------------------------------------------------------------
# animated GIF
# ----------------------------------------------------------------------------

def _blit_writer_class():
    from matplotlib.animation import PillowWriter

    class BlitPillowWriter(PillowWriter):
        """PillowWriter whose grab_frame takes the canvas as already drawn (blitted).

        The stock grab_frame re-renders the whole figure for every frame
        (~0.17 s at 80 dpi); here only the moving artists are redrawn over a cached
        background, and the finished canvas buffer becomes the frame.
        """

        def grab_frame(self, **savefig_kwargs):
            frames = getattr(self, "_frames", None)
            if frames is None or savefig_kwargs:  # unknown PillowWriter internals
                return super().grab_frame(**savefig_kwargs)
            from PIL import Image

            canvas = self.fig.canvas
            w, h = canvas.get_width_height(physical=True)
            im = Image.frombuffer("RGBA", (w, h), bytes(canvas.buffer_rgba()), "raw", "RGBA",
                                  0, 1)
            # quantize here with the fast octree (GIF needs a palette anyway; Pillow's
            # default median cut at save time costs ~40 ms a frame)
            frames.append(im.convert("RGB").quantize(
                colors=255, method=Image.Quantize.FASTOCTREE, dither=Image.Dither.NONE))

    return BlitPillowWriter


def _BlitPillowWriter(fps):
    return _blit_writer_class()(fps=fps)


@_styled
def plot_gif(res, path, fps: int = 20, max_frames: int = 100, dpi: int = 80) -> list[Path]:
    """Animated GIF of the walk: side view (x-z) above a top view (x-y).

    At most `max_frames` frames, subsampled evenly (both ends kept); `fps` frames
    per second of GIF (so playback is slower or faster than real time: the
    caption shows the gait time). The top view also shows the BOS, the ZMP
    (black) and the COM projection (green square).
    """
    from matplotlib.patches import Polygon

    d = _require(res, ("time", "joint_position", "joint_parent", "foot_point", "contact",
                       "zmp", "com", "stage_names", "stage_time"), "plot_gif")
    T = len(d["time"])
    m = int(max(2, min(max_frames, T)))
    frames = np.unique(np.round(np.linspace(0, T - 1, m)).astype(int))
    body = _Body.from_results(d)
    jp, fp = d["joint_position"], d["foot_point"]
    c = d["contact"].astype(bool)
    lo = np.nanmin(np.concatenate([jp.reshape(-1, 3), fp.reshape(-1, 3)]), axis=0)
    hi = np.nanmax(np.concatenate([jp.reshape(-1, 3), fp.reshape(-1, 3)]), axis=0)
    com_sc = d.get("segment_com")
    if com_sc is not None and com_sc.shape != jp.shape:
        com_sc = None
    if com_sc is not None and body.tips:
        tips = (2.0 * com_sc[:, body.tips] - jp[:, body.tips]).reshape(-1, 3)
        lo, hi = np.minimum(lo, tips.min(0)), np.maximum(hi, tips.max(0))
    lo[2] = min(lo[2], 0.0)
    pad = 0.08
    wx = hi[0] - lo[0] + 2 * pad
    hz, hy = hi[2] - lo[2] + 2 * pad, hi[1] - lo[1] + 2 * pad
    width = float(np.clip(2.6 * wx, 6.0, 12.0))
    scale = (width - 0.9) / wx
    height = float(np.clip(scale * (hz + hy) + 1.0, 3.5, 10.0))

    import matplotlib
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(width, height), dpi=dpi, layout="constrained")
    FigureCanvasAgg(fig)
    gs = fig.add_gridspec(2, 1, height_ratios=[hz, hy])
    side_ax, top_ax = fig.add_subplot(gs[0]), fig.add_subplot(gs[1])
    for ax in (side_ax, top_ax):
        ax.set_xlim(lo[0] - pad, hi[0] + pad)
        ax.set_aspect("equal", adjustable="box")
    side_ax.set_ylim(lo[2] - pad, hi[2] + pad)
    top_ax.set_ylim(lo[1] - pad, hi[1] + pad)
    side_ax.axhline(0.0, color="0.35", lw=1.2, zorder=1)
    side_ax.fill_between([lo[0] - pad, hi[0] + pad], lo[2] - pad, 0, color="0.93", zorder=0.5)
    side_ax.set_ylabel("z (m)")
    top_ax.set_ylabel("y, left (m)")
    top_ax.set_xlabel("x, anterior (m)")
    artists = {}
    for ax, key in ((side_ax, "side"), (top_ax, "top")):
        artists[key] = {s: ax.plot([], [], color=SIDE_COLOR[s], lw=2.0,
                                   solid_capstyle="round", zorder=3 + 0.1 * i)[0]
                        for i, s in enumerate("LCR" if key == "side" else "LRC")}
    on_side, = side_ax.plot([], [], ls="none", marker="o", ms=3, color="black", zorder=5)
    bos = Polygon(np.zeros((3, 2)), closed=True, fc="0.6", alpha=0.35, ec="0.3", lw=0.8,
                  zorder=1)
    top_ax.add_patch(bos)
    zmp_pt, = top_ax.plot([], [], ls="none", marker="o", ms=5, color=ZMP_COLOR, zorder=6,
                          label="ZMP")
    com_pt, = top_ax.plot([], [], ls="none", marker="s", ms=6, mfc="none", mec=COM_COLOR,
                          mew=1.5, zorder=6, label="COM")
    top_ax.legend(loc="upper left", ncol=2, frameon=False, fontsize=8)
    caption = side_ax.text(0.01, 0.97, "", transform=side_ax.transAxes, ha="left", va="top",
                           fontsize=10)
    st, names = d["stage_time"], d["stage_names"]
    com_g, _ = _com_ground(d)

    animated = [a for v in artists.values() for a in v.values()]
    animated += [on_side, bos, zmp_pt, com_pt, caption]
    for a in animated:
        a.set_animated(True)

    path = Path(path)
    tmp = _tmp_path(path)
    writer = _BlitPillowWriter(fps=fps)
    try:
        with matplotlib.rc_context(_STYLE):
            writer.setup(fig, str(tmp), dpi=dpi)
            fig.canvas.draw()  # static background, laid out once (constrained) ...
            fig.set_layout_engine("none")  # ... then frozen
            background = fig.canvas.copy_from_bbox(fig.bbox)
            for k in frames:
                lines = body.lines(jp[k], fp[k], None if com_sc is None else com_sc[k])
                for key, dims in (("side", (0, 2)), ("top", (0, 1))):
                    for s, art in artists[key].items():
                        art.set_data(*_nan_join(lines[s], dims))
                on = fp[k][c[k]]
                on_side.set_data(on[:, 0], on[:, 2])
                hull = convex_hull(on[:, :2]) if len(on) else np.zeros((0, 2))
                bos.set_visible(len(hull) >= 3)
                if len(hull) >= 3:
                    bos.set_xy(hull)
                zmp_pt.set_data([d["zmp"][k, 0]], [d["zmp"][k, 1]])
                com_pt.set_data([com_g[k, 0]], [com_g[k, 1]])
                g = int(np.clip(np.searchsorted(st, d["time"][k], side="right") - 1, 0,
                                len(names) - 1))
                caption.set_text(f"t = {d['time'][k]:.2f} s   stage {g + 1}: {names[g]}")
                fig.canvas.restore_region(background)
                for a in animated:
                    a.axes.draw_artist(a)
                writer.grab_frame()
            writer.finish()
        os.replace(tmp, path)
        _fix_mode(path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    finally:
        fig.clear()
    return [path]


# ----------------------------------------------------------------------------
# one posture
# ----------------------------------------------------------------------------

@_styled
def draw_posture(joint_position, joint_parent, foot_point, path, title=None,
                 joint_names=None, foot_point_names=None, segment_com=None) -> list[Path]:
    """Front (y-z, seen from the front) and side (x-z, from the right) views of one posture.

    `joint_position` (J, 3), `joint_parent` (J,), `foot_point` (12, 3) or None.
    Left / right are taken from `joint_names` (``*_l`` / ``*_r``) when given, else
    from the sign of y relative to the root. With `joint_names` and `segment_com`
    (S=J, 3) the forearms are drawn through their COM.
    """
    jp = np.asarray(joint_position, float)
    par = np.asarray(joint_parent, int)
    if jp.ndim != 2 or jp.shape[1] != 3 or par.shape != (len(jp),):
        raise ValueError(f"joint_position must be (J, 3) and joint_parent (J,), got "
                         f"{jp.shape} and {par.shape}")
    fp = None if foot_point is None else np.asarray(foot_point, float).reshape(-1, 3)
    com = None if segment_com is None else np.asarray(segment_com, float)
    if com is not None and com.shape != jp.shape:
        com = None
    body = _Body(par, joint_names, foot_point_names, 0 if fp is None else len(fp), jp)
    lines = body.lines(jp, fp, com)
    pts = np.vstack([p for s in lines for p in lines[s]] or [jp])
    lo, hi = pts.min(0), pts.max(0)
    lo[2] = min(lo[2], 0.0)
    pad = 0.1
    h = hi[2] - lo[2] + 2 * pad
    half_w = {d_: 0.5 * max(hi[d_] - lo[d_] + 2 * pad, 0.6) for d_ in (0, 1)}
    width = 7.5
    scale = (width - 1.1) / (2 * half_w[1] + 2 * half_w[0])  # inches per metre
    fig = _figure((width, float(np.clip(scale * h + 1.0, 4.0, 10.0))))
    gs = fig.add_gridspec(1, 2, width_ratios=[half_w[1], half_w[0]])
    front = fig.add_subplot(gs[0])
    side = fig.add_subplot(gs[1], sharey=front)
    views = ((front, (1, 2), "front view (left on the right)", "y, left (m)", "LRC"),
             (side, (0, 2), "side view (from the right)", "x, anterior (m)", "LCR"))
    for ax, dims, ttl, xl, order in views:
        half = half_w[dims[0]]
        ax.axhline(0.0, color="0.35", lw=1.2, zorder=1)
        mid = 0.5 * (lo[dims[0]] + hi[dims[0]])
        ax.fill_between([mid - half, mid + half], lo[2] - pad, 0, color="0.93", zorder=0.5)
        _draw_stick(ax, lines, dims, order=order, lw=2.2)
        ax.plot(jp[:, dims[0]], jp[:, dims[1]], ls="none", marker="o", ms=3.5, mfc="white",
                mec="0.2", mew=0.8, zorder=6)
        if fp is not None:
            ax.plot(fp[:, dims[0]], fp[:, dims[1]], ls="none", marker=".", ms=3, color="black",
                    zorder=6)
        ax.set_xlim(mid - half, mid + half)
        ax.set_ylim(lo[2] - pad, hi[2] + pad)
        ax.set_aspect("equal", adjustable="box")
        ax.set_title(ttl, fontsize=9.5)
        ax.set_xlabel(xl)
    front.set_ylabel("z, up (m)")
    side.tick_params(labelleft=False)
    if title:
        fig.suptitle(str(title))
    return _save(fig, path)


# ----------------------------------------------------------------------------
# everything
# ----------------------------------------------------------------------------

def plot_all(res_path, out_dir) -> list[Path]:
    """All figures of one result into `out_dir`: zmp_plan.png, zmp_time.png,
    durations.png, joint_angles.png, stick_figures.png and walk.gif."""
    d = _as_dict(res_path)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    written: list[Path] = []
    written += plot_zmp_plan(d, out / "zmp_plan.png")
    written += plot_zmp_time(d, out / "zmp_time.png")
    written += plot_durations(d, out / "durations.png")
    written += plot_joint_angles(d, out / "joint_angles.png")
    written += plot_stick_strip(d, out / "stick_figures.png")
    written += plot_gif(d, out / "walk.gif")
    return written
