"""Figures of a study folder (plots.write_figures, sb2g plot) and what bad folders give.

The study is test_study's tiny one (2 methods x 2 episodes x 3 s, batch 2, chunks of 2 decisions),
so its compiled program is shared with test_study and test_cli in one pytest process.
"""

import json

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
