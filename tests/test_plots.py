"""Figures of a study folder (plots.write_figures, sb2g plot) and what bad folders give.

The study is test_study's tiny one (2 methods x 2 episodes x 3 s, batch 2, chunks of 2 decisions),
so its compiled program is shared with test_study and test_cli in one pytest process.
"""

import json
import pathlib

import matplotlib.legend
from matplotlib.backends.backend_agg import FigureCanvasAgg
import numpy as np

import pytest

from sb2g_jax import cli, plots
from sb2g_jax import episode as ep
from sb2g_jax import study as st

SPEC = st.StudySpec(methods=("sb2g", "coverage"), worlds=("office", "office"), episodes=2, duration=3.0, seed=0,
                    batch_size=2)
CONFIG = ep.EpisodeConfig(duration=3.0)
NAMES = {f"{name}.{fmt}" for name in plots.FIGURES for fmt in plots.FORMATS}


@pytest.fixture(scope="module")
def study_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("plots_study")
    st.run_study(SPEC, out, progress=None, config=CONFIG, chunk=2)
    return out


def _check_files(paths):
    assert {p.name for p in paths} == NAMES
    for p in paths:
        data = p.read_bytes()
        assert len(data) > 1000, p
        if p.suffix == ".png":
            assert data[:8] == b"\x89PNG\r\n\x1a\n"
        else:
            assert b"<svg" in data[:2000]


def test_write_figures(study_dir):
    paths = plots.write_figures(study_dir)
    assert all(p.parent == study_dir / "figures" for p in paths)
    _check_files(paths)
    text = plots.caption(plots.load(study_dir))
    assert "sb2g, coverage" in text and "2 episodes" in text and "3 s" in text and "office" in text


def test_cli_plot_writes_and_prints_paths(study_dir, tmp_path, capsys):
    out = tmp_path / "figs"
    assert cli.main(["plot", str(study_dir), "--out", str(out), "--episode", "1"]) == 0
    printed = capsys.readouterr().out.split()
    assert {pathlib_name(p) for p in printed} == NAMES
    _check_files(sorted(out.iterdir()))


def pathlib_name(p: str) -> str:
    return p.rsplit("/", 1)[-1]


@pytest.mark.parametrize("make", ["missing", "empty", "spec_only", "file"])
def test_cli_plot_bad_folder_exits_2(tmp_path, capsys, make):
    target = tmp_path / "results"
    if make == "empty":
        target.mkdir()
    elif make == "spec_only":
        target.mkdir()
        (target / "spec.json").write_text(json.dumps({"spec": SPEC.to_dict(), "episode_config": "x"}))
    elif make == "file":
        target.write_text("not a folder")
    before = sorted(p.name for p in tmp_path.rglob("*"))
    assert cli.main(["plot", str(target)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "sb2g plot: error:" in err[0] and str(target) in err[0], err
    assert sorted(p.name for p in tmp_path.rglob("*")) == before  # nothing written


def test_cli_plot_bad_episode_exits_2(study_dir, capsys):
    assert cli.main(["plot", str(study_dir), "--episode", "7", "--out", str(study_dir / "nope")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--episode" in err[0]
    assert not (study_dir / "nope").exists()


# ------------------------------------------------------------------------------- paths layout


def _synthetic(aspect: float, floors: int, methods=("sb2g", "coverage_inspect", "coverage", "oracle"),
               long_side: int = 60, res: float = 0.5) -> plots.StudyData:
    """A StudyData of one episode over a walled map of ``aspect`` = height / width (no study run needed)."""
    h, w = (long_side, int(long_side / aspect)) if aspect > 1 else (int(long_side * aspect), long_side)
    occ = np.zeros((1, floors, h, w), np.int8)
    occ[..., 0, :] = occ[..., -1, :] = occ[..., :, 0] = occ[..., :, -1] = 1
    o, t = 6, np.linspace(0.0, 1.0, 30)
    rng = np.random.default_rng(0)
    pos = np.concatenate([rng.uniform([1, 1], [w * res - 1, h * res - 1], (o, 2)), np.ones((o, 1))], 1)
    d = {"methods": np.array(methods), "nodes": np.array(ep.NODES), "world/occupancy": occ,
         "world/floor_mask": np.ones((1, floors), bool), "world/resolution": np.array([res]),
         "world/origin": np.zeros((1, 2)), "world/floor_height": np.array([5.0]),
         "world/start_pose": np.array([[1.0, 1.0, 0.0, 0.0]]), "world/obj_pos": pos[None],
         "world/obj_class": np.array([[0, 0, 1, 2, 3, 3]]), "world/obj_floor": (np.arange(o) % floors)[None],
         "world/obj_mask": np.ones((1, o), bool), "world/stair_top": np.zeros((1, o, 4)),
         "world/name": np.array(["maps/lab/map.yaml"]), "obj_interest": np.ones((1, o), bool),
         "obj_class": np.zeros((1, o), int)}
    for i, m in enumerate(methods):
        z = np.where(t > 0.5, 5.0, 0.0) if floors > 1 else np.zeros_like(t)
        d[f"{m}/pose"] = np.stack([1 + (w * res - 2) * t, 1 + (h * res - 2) * t, z, t], -1)[None]
        d[f"{m}/node"] = (np.arange(len(t)) % len(ep.NODES))[None]
        d[f"{m}/inspect_time"] = np.where(np.arange(o) < i, 10.0, np.inf)[None]
    spec = {"methods": list(methods), "worlds": ["maps/lab/map.yaml"], "episodes": 1, "duration": 30.0, "seed": 0}
    return plots.StudyData(path=pathlib.Path("synthetic"), spec=spec, summary={}, series={}, details=d)


@pytest.mark.parametrize("aspect,floors", [(1 / 3, 2), (1.0, 1), (3.0, 1), (3.0, 2)])
def test_paths_figure_layout(aspect, floors):
    """Every aspect ratio from 1:3 to 3:1, one or two floors: no text leaves the figure, no panels overlap
    and the maps are not thumbnails (they cover a good share of the figure; each is 1.8 in or more)."""
    fig = plots.paths_figure(_synthetic(aspect, floors))
    fig.set_dpi(40)  # layout is in inches: a coarse raster checks it as well, faster
    canvas = FigureCanvasAgg(fig)
    canvas.draw()
    renderer = canvas.get_renderer()
    box = fig.bbox
    texts = [fig._suptitle] + [t for ax in fig.axes for t in (ax.title, ax.xaxis.label, ax.yaxis.label)]
    texts += [leg for ax in fig.axes for leg in ax.findobj(matplotlib.legend.Legend)]
    for t in texts:
        if t is None or (hasattr(t, "get_text") and not t.get_text()):
            continue
        b = t.get_window_extent(renderer)
        assert b.x0 >= box.x0 - 1 and b.x1 <= box.x1 + 1 and b.y0 >= box.y0 - 1 and b.y1 <= box.y1 + 1, t
    maps = [ax for ax in fig.axes if ax.images]
    assert len(maps) == 4 * floors
    dpi = fig.dpi
    areas = []
    for i, a in enumerate(maps):
        ba = a.get_window_extent(renderer)
        assert min(ba.width, ba.height) / dpi >= 0.6 and max(ba.width, ba.height) / dpi >= 1.8, (aspect, floors)
        areas.append(ba.width * ba.height)
        for b in maps[i + 1:]:
            assert not ba.overlaps(b.get_window_extent(renderer))
    assert sum(areas) / (box.width * box.height) > 0.3, (aspect, floors, sum(areas) / (box.width * box.height))


def test_paths_layout_puts_tall_maps_side_by_side():
    tall, wide = plots.paths_layout(3.0, 4, 1, 7, 7), plots.paths_layout(1 / 3, 4, 2, 7, 7)
    assert tall.block_rows == 1 and tall.grid_cols == 4  # four tall panels in a row
    assert wide.block_cols == 2 and wide.grid_cols == 1  # per method a row of its two floors
    assert {tall.cell(m, 0) for m in range(4)} == {(0, c) for c in range(4)}
    assert wide.cell(2, 1) == (2, 1)
