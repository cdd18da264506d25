"""The paper's figures from a study's results folder (``study.run_study`` or ``sb2g demo``).

Three figures, each as PNG and SVG, each with a caption line saying what was run:

* ``paths``: the robot's path over the floor plan, one row per method and one column per floor,
  coloured by the active behaviour (``episode.NODES``); objects marked by class, filled when that
  method inspected them, hollow when not (the paper's figure of robot paths). One of the first
  ``study.TRACED_EPISODES`` episodes (the same world and seed for every method).
* ``progress``: objects inspected over time and the sum over objects of the closest distance
  reached so far (each capped at 5 m), mean and 95% interval over episodes, one line per method
  (the paper's figure of inspection performance; from timeseries.npz).
* ``objects``: for the k-th object each episode inspected, the time it took and the distance
  travelled until then, mean and 95% interval over the episodes that got that far, one series per
  method; single episodes as faint markers shaped by object class (the paper's figure of
  inspection time and travel distance per object; from details.npz).

``write_figures(results_dir, out_dir)`` writes ``paths.png``, ``paths.svg``, ``progress.png``, ...
and returns their paths. Only the object-oriented matplotlib API is used (no pyplot), so nothing
here touches a user's global matplotlib state or needs a display.
"""

from __future__ import annotations

import json
import math
import pathlib
import textwrap
import zipfile
import zlib
from dataclasses import dataclass
from types import SimpleNamespace

import numpy as np
from matplotlib.collections import LineCollection
from matplotlib.figure import Figure
from matplotlib.lines import Line2D

from sb2g_jax import measure
from sb2g_jax.floors import floor_index

FIGURES = ("paths", "progress", "objects")
FORMATS = ("png", "svg")
REQUIRED = ("spec.json", "summary.json", "timeseries.npz", "details.npz")

METHOD_STYLE = {  # colour, line style, label
    "sb2g": ("#d62728", "-", "SB2G"),
    "coverage_inspect": ("#1f77b4", "-", "coverage + inspection"),
    "coverage": ("#7f7f7f", "-", "coverage only"),
    "oracle": ("#2ca02c", "--", "oracle (upper bound)"),
}
NODE_COLOR = {
    "coverage": "#4c72b0", "search_fe": "#ff7f0e", "search_door": "#e6ab02", "search_stairs": "#e377c2",
    "inspect_fe": "#d62728", "inspect_door": "#8c564b", "climb_stairs": "#17becf",
}
NODE_LABEL = {
    "coverage": "coverage", "search_fe": "search: extinguisher", "search_door": "search: door",
    "search_stairs": "search: stairs", "inspect_fe": "inspect extinguisher", "inspect_door": "inspect door",
    "climb_stairs": "climb stairs",
}
CLASS_STYLE = {  # marker, colour, label
    0: ("o", "#d62728", "fire extinguisher"),
    1: ("s", "#8c564b", "door"),
    2: ("^", "#17becf", "stairs"),
    3: ("x", "#555555", "distractor"),
}


class NotAStudyError(ValueError):
    """The folder is not a finished study (a file is missing or unreadable)."""


@dataclass(frozen=True)
class StudyData:
    """What the figures read from a results folder."""

    path: pathlib.Path
    spec: dict  # spec.json's "spec"
    summary: dict  # summary.json
    series: dict  # timeseries.npz arrays
    details: dict  # details.npz arrays

    @property
    def methods(self) -> list[str]:
        return list(self.spec["methods"])


def load(results_dir) -> StudyData:
    """Reads a finished study folder; ``NotAStudyError`` (one line) when it is not one."""
    path = pathlib.Path(results_dir)
    if not path.is_dir():
        raise NotAStudyError(f"{path} is not a folder")
    missing = [name for name in REQUIRED if not (path / name).is_file()]
    if missing:
        hint = (" (written by an older sb2g_jax? rerun the study into a new folder)"
                if missing == ["details.npz"] else " (is the study finished?)")
        raise NotAStudyError(f"{path} is not a finished study: no {', '.join(missing)}{hint}")
    try:
        spec = json.loads((path / "spec.json").read_text())["spec"]
        summary = json.loads((path / "summary.json").read_text())
        with np.load(path / "timeseries.npz") as z:
            series = {k: z[k] for k in z.files}
        with np.load(path / "details.npz") as z:
            details = {k: z[k] for k in z.files}
        methods = list(spec["methods"])
    except (OSError, ValueError, KeyError, TypeError, EOFError, zipfile.BadZipFile, zlib.error) as err:
        # A truncated .npz (a copy cut short, a full disk) fails here or on reading an array.
        raise NotAStudyError(f"{path}: unreadable study files (truncated or damaged?): "
                             f"{type(err).__name__}: {err}") from None
    need = ["time", *(f"{m}/inspected_mean" for m in methods)]
    need_d = ["nodes", "obj_interest", "world/occupancy", *(f"{m}/{k}" for m in methods
                                                           for k in ("pose", "node", "inspect_time", "inspect_path"))]
    lacking = [k for k in need if k not in series] + [k for k in need_d if k not in details]
    if lacking:
        raise NotAStudyError(f"{path}: study files lack {lacking[:3]}{' ...' if len(lacking) > 3 else ''}")
    return StudyData(path=path, spec=spec, summary=summary, series=series, details=details)


def caption(data: StudyData) -> str:
    """One line: what was run."""
    s = data.spec
    names = dict.fromkeys(pathlib.Path(w).name if w != "office" else "procedural office" for w in s["worlds"])
    worlds = ", ".join(names)
    n = s["episodes"]
    return (f"methods: {', '.join(data.methods)} | {n} episode{'s' if n != 1 else ''} per method x "
            f"{s['duration']:g} s simulated | world: {worlds} | seed {s['seed']} | {data.path.name}")


def _style(method: str):
    return METHOD_STYLE.get(method, (None, "-", method))


def _label(method: str) -> str:
    return _style(method)[2]


def _figure(width: float, height: float, data: StudyData, extra: str = "") -> Figure:
    """A constrained-layout figure of ``width`` x ``height`` inches of content, plus the caption line(s)
    (what was run) in a band of their own at the bottom."""
    text = caption(data) + (f" | {extra}" if extra else "")
    lines = textwrap.wrap(text, int(width * 15))  # about 15 characters of 8 pt text per inch
    band = 0.08 + 0.15 * len(lines)  # inches
    fig = Figure(figsize=(width, height + band), layout="constrained")
    fig.get_layout_engine().set(rect=(0, band / (height + band), 1, height / (height + band)))
    fig.text(0.5, 0.02 / (height + band), "\n".join(lines), ha="center", va="bottom", fontsize=8, color="#333333")
    return fig


# ------------------------------------------------------------------------------------------ paths


def _object_marker(ax, xy, cls: int, inspected: bool, *, size=10.0):
    marker, color, _ = CLASS_STYLE.get(cls, CLASS_STYLE[3])
    if cls == 3:
        ax.plot(*xy, marker=marker, color=color, markersize=size * 0.7, mew=1.5, linestyle="none", zorder=6)
    else:
        ax.plot(*xy, marker=marker, markersize=size, mew=1.8, linestyle="none", zorder=6,
                markerfacecolor=color if inspected else "white", markeredgecolor="black" if inspected else color)


@dataclass(frozen=True)
class PathsLayout:
    """Sizes (inches) of the paths figure: ``rows`` x ``cols`` map panels, then a band for the legends.

    Each method is a block of ``block_rows`` x ``block_cols`` panels, its floors (side by side for a
    wide map, one above the other for a tall one); the blocks fill ``grid_cols`` columns, row by row.
    """

    rows: int
    cols: int
    block_rows: int
    block_cols: int
    grid_cols: int
    panel_w: float
    panel_h: float  # the map and its title line
    legend_h: float
    behaviour_cols: int
    object_cols: int
    width: float  # of the content (the caption band comes on top)
    height: float

    def cell(self, method: int, floor: int) -> tuple[int, int]:
        """Grid row and column of a method's floor panel."""
        br, bc = divmod(method, self.grid_cols)
        if self.block_rows > 1:
            return br * self.block_rows + floor, bc * self.block_cols
        return br * self.block_rows, bc * self.block_cols + floor


# Inches: the longer side of a map panel; the smallest figure width (title and legends need it);
# the largest figure; one legend entry; one legend row; the margins for axis labels and titles.
_PANEL_SIDE, _MIN_WIDTH, _MAX_WIDTH, _MAX_HEIGHT = 6.0, 8.5, 20.0, 18.0
_ENTRY_W, _ROW_H, _LABEL_W, _LABEL_H, _TITLE_H = 2.1, 0.27, 1.0, 0.9, 0.45
_TARGET_RATIO = 0.8  # height / width the grid of blocks aims for (a landscape page)


def paths_layout(aspect: float, num_methods: int, num_floors: int, num_behaviours: int,
                 num_objects: int) -> PathsLayout:
    """The layout of the paths figure for maps of ``aspect`` = height / width (1:3 to 3:1 and beyond).

    Panels keep the map's aspect, the longer side ``_PANEL_SIDE`` inches at most. A method's floors
    form a block (side by side for a wide map, stacked for a tall one); the number of block columns
    is the one that gives the largest panels within ``_MAX_WIDTH`` x ``_MAX_HEIGHT``; among those
    within 10%, the fewest empty grid slots, then the figure closest to ``_TARGET_RATIO``. The figure is at least ``_MIN_WIDTH``
    wide (the title, the caption and the legends need it); legend entries wrap into as many rows
    as that width needs.
    """
    tall = aspect > 1.0
    block_r, block_c = (num_floors, 1) if tall else (1, num_floors)
    pw0 = _PANEL_SIDE / aspect if tall else _PANEL_SIDE
    ph0 = pw0 * aspect
    best = None
    for gc in range(1, num_methods + 1):
        gr = -(-num_methods // gc)
        rows, cols = gr * block_r, gc * block_c
        width0 = max(_MIN_WIDTH, cols * pw0 + _LABEL_W)
        per_row = max(1, int(width0 // _ENTRY_W))
        legend_rows = -(-num_behaviours // min(num_behaviours, per_row)) + -(-num_objects // min(num_objects, per_row))
        legend_h = 2 * 0.3 + _ROW_H * legend_rows + 0.2
        scale = min(1.0, (_MAX_WIDTH - _LABEL_W) / (cols * pw0),
                    (_MAX_HEIGHT - _LABEL_H - legend_h) / (rows * (ph0 + _TITLE_H)))
        width = max(_MIN_WIDTH, cols * pw0 * scale + _LABEL_W)
        height = rows * (ph0 * scale + _TITLE_H) + legend_h + _LABEL_H
        empty = gr * gc - num_methods
        key = (round(math.log(scale) / math.log(1.1)), -empty, -abs(math.log(height / width / _TARGET_RATIO)), -gc)
        if best is None or key > best[0]:
            per_row = max(1, int(width // _ENTRY_W))
            balanced = lambda n: -(-n // -(-n // per_row))  # noqa: E731 (as many columns, rows equally full)
            best = (key, PathsLayout(rows=rows, cols=cols, block_rows=block_r, block_cols=block_c, grid_cols=gc,
                                     panel_w=pw0 * scale,
                                     panel_h=ph0 * scale + _TITLE_H, legend_h=legend_h,
                                     behaviour_cols=balanced(num_behaviours), object_cols=balanced(num_objects),
                                     width=width, height=height))
    return best[1]


def _episode_world(d, episode: int) -> SimpleNamespace:
    """The traced episode's world as the paths figure draws it: the floor plans of the floors in use,
    their extent, the behaviour names and the objects."""
    occ = d["world/occupancy"][episode]
    res = float(d["world/resolution"][episode])
    ox, oy = (float(v) for v in d["world/origin"][episode])
    h, w = occ.shape[1:]
    extent = (ox, ox + w * res, oy, oy + h * res)
    return SimpleNamespace(
        occ=occ, floors=[f for f in range(occ.shape[0]) if bool(d["world/floor_mask"][episode][f])],
        fh=float(d["world/floor_height"][episode]), extent=extent, nodes=[str(n) for n in d["nodes"]],
        obj_pos=d["world/obj_pos"][episode], obj_cls=d["world/obj_class"][episode],
        obj_floor=d["world/obj_floor"][episode], obj_mask=d["world/obj_mask"][episode],
        stair_top=d["world/stair_top"][episode] if "world/stair_top" in d else None,
        start=d["world/start_pose"][episode])


def node_names(d, m: str) -> list[str]:
    """The behaviour names that method ``m``'s trace indexes (its graph's; older study folders hold
    only the SB2G graph's ``nodes``)."""
    return [str(n) for n in d[f"{m}/nodes"]] if f"{m}/nodes" in d else [str(n) for n in d["nodes"]]


def _paths_handles(d, episode: int, methods) -> tuple[list, list]:
    """The legend entries: the behaviours the paths show (their colours), then the object markers."""
    used = list(dict.fromkeys(node_names(d, m)[int(n)] for m in methods for n in np.unique(d[f"{m}/node"][episode])))
    order = {n: i for i, n in enumerate(str(n) for n in d["nodes"])}  # the SB2G graph's order first
    used.sort(key=lambda n: (order.get(n, len(order)), n))
    behaviour = [Line2D([], [], color=NODE_COLOR.get(n, "k"), lw=3, label=NODE_LABEL.get(n, n)) for n in used]
    objects = [Line2D([], [], marker=CLASS_STYLE[c][0], color=CLASS_STYLE[c][1], linestyle="none", markersize=9,
                      mew=1.8, markeredgecolor="black", label=CLASS_STYLE[c][2]) for c in (0, 1, 2)]
    objects += [Line2D([], [], marker="o", color="#d62728", markerfacecolor="white", mew=1.8, linestyle="none",
                       markersize=9, label="hollow: not inspected"),
                Line2D([], [], marker="x", color=CLASS_STYLE[3][1], mew=1.5, linestyle="none", markersize=7,
                       label="distractor (look-alike)"),
                Line2D([], [], marker="*", color="k", linestyle="none", markersize=12, label="start"),
                Line2D([], [], marker="o", color="k", markerfacecolor="white", linestyle="none", markersize=8,
                       label="end")]
    return behaviour, objects


def _paths_panel(ax, wd: SimpleNamespace, f: int, pose, xy, fl, node, inspected) -> None:
    """One floor's panel of one method: the floor plan, the path on that floor coloured by behaviour,
    the start and end, the objects (and the staircases' top landings)."""
    extent = wd.extent
    ax.imshow(np.where(wd.occ[f] == 1, 1.0, 0.0), cmap="Greys", vmin=0.0, vmax=1.4, origin="lower",
              extent=extent, interpolation="nearest")
    seg_ok = (fl[:-1] == f) & (fl[1:] == f)
    segs = np.stack([xy[:-1], xy[1:]], axis=1)[seg_ok]
    colors = [NODE_COLOR.get(wd.nodes[int(n)], "k") for n in node[seg_ok]]  # wd.nodes: this method's
    ax.add_collection(LineCollection(segs, colors=colors, linewidths=2.4, capstyle="round", zorder=4))
    if f == fl[0]:
        ax.plot(wd.start[0], wd.start[1], marker="*", color="k", markersize=14, linestyle="none", zorder=7)
    if len(pose) and fl[-1] == f:
        ax.plot(xy[-1, 0], xy[-1, 1], marker="o", markerfacecolor="white", markeredgecolor="k",
                markersize=8, mew=1.5, linestyle="none", zorder=7)
    for j in np.flatnonzero(wd.obj_mask & (wd.obj_floor == f)):
        _object_marker(ax, wd.obj_pos[j, :2], int(wd.obj_cls[j]), bool(inspected[j]))
    if wd.stair_top is not None:  # a staircase also shows at its top landing, one floor up
        for j in np.flatnonzero(wd.obj_mask & (wd.obj_cls == 2) & (wd.obj_floor + 1 == f)):
            _object_marker(ax, wd.stair_top[j, :2], 2, bool(inspected[j]), size=8.0)
    ax.set_xlim(extent[0], extent[1])
    ax.set_ylim(extent[2], extent[3])
    ax.set_aspect("equal")


def _paths_method(d, episode: int, wd: SimpleNamespace, m: str, r: int, axes: dict, cells: dict,
                  lay: PathsLayout) -> None:
    """Method ``m``'s block (row ``r`` of ``cells``): a panel per floor, titled with the objects it
    inspected; axis labels on the figure's outer panels only."""
    pose = d[f"{m}/pose"][episode]
    node = d[f"{m}/node"][episode]
    wd = SimpleNamespace(**{**vars(wd), "nodes": node_names(d, m)})  # the colours of this method's graph
    inspected = np.isfinite(d[f"{m}/inspect_time"][episode][: wd.obj_mask.shape[0]])
    xy = np.concatenate([wd.start[None, :2], pose[:, :2]])
    fl = floor_index(np.concatenate([wd.start[None, 2], pose[:, 2]]), wd.fh)
    real = wd.obj_mask & (wd.obj_cls != 3)
    count, total = int(np.sum(inspected & real)), int(np.sum(real))
    taken = set(cells.values())
    for c, f in enumerate(wd.floors):
        ax = axes[r, c]
        _paths_panel(ax, wd, f, pose, xy, fl, node, inspected)
        ax.tick_params(labelsize=8)
        floor = f", floor {f}" if len(wd.floors) > 1 else ""
        # At most two lines within the panel's width (about 14 characters of 9 pt text an inch).
        title = textwrap.wrap(f"{_label(m)}{floor}: inspected {count}/{total}", max(12, int(lay.panel_w * 14)))
        ax.set_title("\n".join(title[:2]), fontsize=9)
        gr, gc = cells[r, c]
        # Axis labels on the outer panels only (the maps share their axes).
        if gc == 0:
            ax.set_ylabel("y (m)", fontsize=9)
        else:
            ax.tick_params(labelleft=False)
        if (gr + 1, gc) not in taken:
            ax.set_xlabel("x (m)", fontsize=9)
        else:
            ax.tick_params(labelbottom=False)


def _paths_legend(fig, spec, lay: PathsLayout, behaviour: list, objects: list) -> None:
    """The band under the panels: the behaviours' colours above, the object markers below."""
    lax = fig.add_subplot(spec)
    lax.axis("off")
    first = lax.legend(handles=behaviour, loc="upper center", ncol=lay.behaviour_cols, fontsize=9, frameon=False,
                       title="path colour: active behaviour", title_fontsize=9)
    lax.add_artist(first)
    lax.legend(handles=objects, loc="lower center", ncol=lay.object_cols, fontsize=9, frameon=False,
               title="objects (filled: inspected by that method)", title_fontsize=9)


def paths_figure(data: StudyData, episode: int = 0) -> Figure:
    """Robot paths of one traced episode over the floor plan, coloured by behaviour: one panel per
    method and floor, laid out by ``paths_layout`` (methods in rows for wide maps, in columns for
    tall ones)."""
    d = data.details
    k = d["world/occupancy"].shape[0]
    if not 0 <= episode < k:
        raise ValueError(f"episode must be in 0..{k - 1} (the traced episodes), got {episode}")
    wd = _episode_world(d, episode)
    methods = data.methods
    aspect = (wd.extent[3] - wd.extent[2]) / max(wd.extent[1] - wd.extent[0], 1e-9)
    behaviour, objects = _paths_handles(d, episode, methods)
    lay = paths_layout(aspect, len(methods), len(wd.floors), max(len(behaviour), 1), len(objects))
    fig = _figure(lay.width, lay.height, data)
    gs = fig.add_gridspec(lay.rows + 1, lay.cols, height_ratios=[lay.panel_h] * lay.rows + [lay.legend_h])
    cells = {(r, c): lay.cell(r, c) for r in range(len(methods)) for c in range(len(wd.floors))}
    axes = {}
    for (r, c), (gr, gc) in cells.items():
        axes[r, c] = fig.add_subplot(gs[gr, gc], sharex=axes.get((0, 0)), sharey=axes.get((0, 0)))
    for r, m in enumerate(methods):
        _paths_method(d, episode, wd, m, r, axes, cells, lay)
    _paths_legend(fig, gs[lay.rows, :], lay, behaviour, objects)
    name = pathlib.Path(str(d["world/name"][episode])).name
    fig.suptitle(textwrap.fill(f"Robot paths per method (episode {episode}, {name})", int(lay.width * 7)),
                 fontsize=13)
    return fig


# --------------------------------------------------------------------------------------- progress


def progress_figure(data: StudyData) -> Figure:
    """Objects inspected and the sum of closest distances over time, mean and 95% interval per method."""
    ts = data.series
    t = ts["time"]
    n = data.spec["episodes"]
    banded = n > 1 and all(np.all(np.isfinite(ts[f"{m}/inspected_lo"])) for m in data.methods)
    band = "shaded: 95% interval of the mean" if banded else "no interval (one episode)"
    fig = _figure(12.0, 4.6, data, f"mean over {n} episode{'s' if n != 1 else ''}, {band}; "
                                   "closest distance capped at 5 m")
    axes = fig.subplots(1, 2)
    panels = (("inspected", "objects inspected", "Objects inspected over time"),
              ("closest_sum", "sum of closest distances (m)", "Sum over objects of the closest distance reached"))
    for ax, (series, ylabel, title) in zip(axes, panels):
        for m in data.methods:
            color, ls, label = _style(m)
            mean = ts[f"{m}/{series}_mean"]
            lo, hi = ts[f"{m}/{series}_lo"], ts[f"{m}/{series}_hi"]
            ax.plot(t, mean, color=color, linestyle=ls, lw=2.0, label=label)
            if banded:
                ax.fill_between(t, lo, hi, color=color, alpha=0.18, lw=0)
        ax.set_xlabel("time (s)")
        ax.set_ylabel(ylabel)
        ax.set_title(title, fontsize=11)
        ax.grid(alpha=0.3)
        ax.set_xlim(0, float(t[-1]) if len(t) else 1.0)
    objects = max((v.get("objects_mean") or 0.0) for v in data.summary.values()) if data.summary else 0.0
    if objects:
        axes[0].set_ylim(0, objects + 0.5)
        axes[0].axhline(objects, color="k", lw=0.8, ls=":")
        axes[1].set_ylim(0, None)
    axes[0].legend(loc="upper left", fontsize=9)
    fig.suptitle("Inspection progress", fontsize=13)
    return fig


# ---------------------------------------------------------------------------------------- objects


def _mean_ci(x: np.ndarray):
    if len(x) == 0:
        return math.nan, math.nan
    return measure.interval95(x)


def objects_figure(data: StudyData) -> Figure:
    """Time and distance travelled until the k-th inspected object, per method.

    With several episodes: the mean over the episodes that inspected at least k objects (diamonds)
    with its 95% interval (bars), and each episode's object as a faint marker shaped by its class
    (up to 50 episodes). With one episode: that episode's objects, shaped by class.
    """
    d = data.details
    interest = d["obj_interest"]
    n_obj = int(interest.sum(-1).max()) if interest.size else 0
    methods = data.methods
    episodes = interest.shape[0]
    single = episodes == 1
    note = ("markers: the objects of the one episode, shaped by class" if single else
            "diamonds: mean over the episodes that inspected k objects, bars: 95% interval, faint: single episodes")
    fig = _figure(12.0, 4.8, data, note)
    axes = fig.subplots(1, 2, sharex=True)
    offsets = np.linspace(-0.24, 0.24, len(methods)) if len(methods) > 1 else np.zeros(1)
    rng = np.random.default_rng(0)
    show_points = 1 < episodes <= 50
    any_inspected = False
    for ax, key, ylabel in zip(axes, ("inspect_time", "inspect_path"), ("time of inspection (s)",
                                                                         "distance travelled (m)")):
        for off, m in zip(offsets, methods):
            color = _style(m)[0]
            val = np.where(interest, d[f"{m}/{key}"], np.inf)
            order = np.argsort(val, axis=1)
            srt = np.take_along_axis(val, order, axis=1)
            cls = np.take_along_axis(d["obj_class"], order, axis=1)
            ks, means, cis = [], [], []
            for k in range(n_obj):
                col = srt[:, k]
                ok = np.isfinite(col)
                if not ok.any():
                    break
                any_inspected = True
                mean, ci = _mean_ci(col[ok])
                ks.append(k + 1 + off)
                means.append(mean)
                cis.append(0.0 if not math.isfinite(ci) else ci)
                if single:
                    ax.plot(k + 1 + off, col[0], marker=CLASS_STYLE.get(int(cls[0, k]), CLASS_STYLE[3])[0],
                            color=color, markersize=8, markeredgecolor="black", mew=0.8, linestyle="none", zorder=3)
                elif show_points:
                    for c in np.unique(cls[ok, k]):
                        sel = ok & (cls[:, k] == c)
                        marker = CLASS_STYLE.get(int(c), CLASS_STYLE[3])[0]
                        jitter = rng.uniform(-0.05, 0.05, sel.sum())
                        ax.scatter(k + 1 + off + jitter, col[sel], marker=marker, s=16, color=color, alpha=0.35,
                                   lw=0, zorder=2)
            if ks and single:
                ax.plot(ks, means, color=color, lw=1.6, zorder=2)
            elif ks:
                ax.errorbar(ks, means, yerr=cis, color=color, marker="D", markersize=5, lw=1.6, capsize=3, zorder=3)
        ax.set_xlabel("k-th object inspected in the episode")
        ax.set_ylabel(ylabel)
        finite = np.where(interest, np.stack([d[f"{m}/{key}"] for m in methods]), np.inf)
        finite = finite[np.isfinite(finite)]
        ax.set_ylim(0, 1.15 * float(finite.max()) + 1e-3 if finite.size else 1.0)
        ax.grid(alpha=0.3)
        if not any_inspected:
            ax.text(0.5, 0.5, "no object inspected", transform=ax.transAxes, ha="center", va="center",
                    color="#777777")
    axes[0].set_title("Time until the k-th inspection", fontsize=11)
    axes[1].set_title("Distance travelled until the k-th inspection", fontsize=11)
    if n_obj:
        axes[0].set_xlim(0.4, n_obj + 0.6)
        axes[0].set_xticks(range(1, n_obj + 1))
    handles = [Line2D([], [], color=_style(m)[0], marker=None if single else "D", lw=1.6, label=_label(m))
               for m in methods]
    if (single or show_points) and any_inspected:
        handles += [Line2D([], [], marker=CLASS_STYLE[c][0], color="#999999", markeredgecolor="black" if single else
                           None, linestyle="none", label=CLASS_STYLE[c][2]) for c in (0, 1, 2)]
    axes[0].legend(handles=handles, loc="best", fontsize=8)
    fig.suptitle("Inspection time and travel distance per object", fontsize=13)
    return fig


# ------------------------------------------------------------------------------------------ write


def write_figures(results_dir, out_dir=None, *, episode: int = 0, formats=FORMATS) -> list[pathlib.Path]:
    """Writes the three figures (PNG and SVG) of a finished study; returns the paths written.

    Args:
      results_dir: a study folder (spec.json, summary.json, timeseries.npz, details.npz).
      out_dir: where to write (default ``results_dir/figures``; created).
      episode: which traced episode the paths figure shows (0 .. TRACED_EPISODES - 1).
      formats: file formats.
    """
    data = load(results_dir)
    out = pathlib.Path(out_dir) if out_dir is not None else data.path / "figures"
    figs = {"paths": paths_figure(data, episode), "progress": progress_figure(data), "objects": objects_figure(data)}
    out.mkdir(parents=True, exist_ok=True)
    written = []
    for name, fig in figs.items():
        for fmt in formats:
            p = out / f"{name}.{fmt}"
            fig.savefig(p, dpi=110 if fmt == "png" else None)
            written.append(p)
    return written


__all__ = ["FIGURES", "NotAStudyError", "StudyData", "load", "caption", "PathsLayout", "paths_layout", "paths_figure", "progress_figure",
           "objects_figure", "write_figures"]
