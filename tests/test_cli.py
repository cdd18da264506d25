"""The sb2g command: bad flags and configs exit 2 with one clear line and touch no results; the demo
and the quick benchmark run (tiny sizes).

The demo and bench runs use batch 2 and 2 decisions with the default EpisodeConfig, so they share
the compiled chunk program with test_plots and test_study (one compile per pytest process).
"""

import json

import pytest

from sb2g_jax import cli


def _run(argv, capsys):
    code = cli.main(argv)
    err = capsys.readouterr().err.strip().splitlines()
    return code, err


@pytest.mark.parametrize("argv,needle", [
    (["study", "--methods", "sb2g,teleport", "--episodes", "2", "--out", "OUT"], "teleport"),
    (["study", "--episodes", "0", "--out", "OUT"], "episodes"),
    (["study", "--duration", "-5", "--out", "OUT"], "duration"),
    (["study", "--world", "nowhere/map.yaml", "--out", "OUT"], "nowhere"),
    (["study", "--config", "missing.toml", "--out", "OUT"], "missing.toml"),
    (["collect", "--frames", "0", "--out", "OUT/log.npz"], "frames"),
    (["collect", "--out", "OUT/log.txt"], ".npz or .csv"),
    (["calibrate", "nope.npz", "--out", "OUT/fit.json"], "nope.npz"),
    (["maps", "nowhere.yaml"], "nowhere.yaml"),
    (["demo", "--duration", "0", "--out", "OUT"], "duration"),
    (["demo", "--methods", "sb2g,teleport", "--out", "OUT"], "teleport"),
    (["demo", "--seed", "-1", "--out", "OUT"], "seed"),
    (["demo", "--out", "OUT/summary.json"], "not a folder"),
    (["plot", "OUT"], "not a finished study"),
    (["plot", "OUT/nowhere"], "not a folder"),
    (["bench", "--parts", "belief,warp"], "parts"),
    (["bench", "--sim-batch", "0"], "sim-batch"),
    (["bench", "--reps", "-3"], "reps"),
])
def test_bad_input_exits_2_with_one_line_and_touches_nothing(tmp_path, capsys, argv, needle):
    out = tmp_path / "results"
    out.mkdir()
    keep = out / "summary.json"
    keep.write_text(json.dumps({"sb2g": {"inspected_mean": 9.0}}))
    before = keep.stat().st_mtime_ns
    argv = [a.replace("OUT", str(out)) for a in argv]
    code, err = _run(argv, capsys)
    assert code == 2
    assert len(err) == 1 and needle in err[0], err
    assert keep.stat().st_mtime_ns == before and sorted(p.name for p in out.iterdir()) == ["summary.json"]


def test_bad_toml_keys_exit_2(tmp_path, capsys):
    cfg = tmp_path / "study.toml"
    cfg.write_text('episodes = 2\nspeed = "fast"\n')
    code, err = _run(["study", "--config", str(cfg), "--out", str(tmp_path / "o")], capsys)
    assert code == 2 and "speed" in err[0]


def test_unknown_flag_exits_2(capsys):
    with pytest.raises(SystemExit) as exc:
        cli.main(["study", "--frobnicate"])
    assert exc.value.code == 2


def test_maps_lists_builtin_worlds(capsys):
    assert cli.main(["maps"]) == 0
    assert "office" in capsys.readouterr().out


def test_help_on_every_subcommand(capsys):
    for sub in ("demo", "study", "plot", "bench", "maps", "collect", "calibrate"):
        with pytest.raises(SystemExit) as exc:
            cli.main([sub, "--help"])
        assert exc.value.code == 0
        assert "usage: sb2g" in capsys.readouterr().out


def test_study_into_a_folder_holding_another_study_exits_2(tmp_path, capsys):
    out = tmp_path / "study"
    out.mkdir()
    spec = out / "spec.json"
    spec.write_text(json.dumps({"spec": {"methods": ["coverage"], "worlds": ["office"], "episodes": 1,
                                         "duration": 1.0, "seed": 9, "batch_size": 1}, "episode_config": "x"}))
    before = spec.read_bytes()
    code, err = _run(["study", "--methods", "sb2g", "--episodes", "2", "--duration", "2", "--out", str(out)], capsys)
    assert code == 2 and len(err) == 1 and "different study" in err[0]
    assert spec.read_bytes() == before and sorted(p.name for p in out.iterdir()) == ["spec.json"]


def test_demo_help_names_the_paper_duration(capsys):
    with pytest.raises(SystemExit):
        cli.main(["demo", "--help"])
    text = " ".join(capsys.readouterr().out.split())
    assert "700" in text and "sb2g study" in text and "vmapped" in text


def test_demo_tiny_writes_figures_and_a_table(tmp_path, capsys):
    out = tmp_path / "demo"
    argv = ["demo", "--methods", "sb2g,coverage", "--duration", "2", "--out", str(out)]
    assert cli.main(argv) == 0
    captured = capsys.readouterr()
    text = captured.out
    # Progress on stderr, one stream: the compile note, then the live line; results and the wall time on stdout.
    assert "compiling (first run: about" in captured.err and "simulated s x 2 episodes" in captured.err
    flat = " ".join(text.split())
    assert "what this shows" in flat and "cannot show: the paper's comparison" in flat
    assert text.strip().splitlines()[-1].startswith("done in")
    for name in ("paths", "progress", "objects"):
        for fmt in ("png", "svg"):
            p = out / "figures" / f"{name}.{fmt}"
            assert p.is_file() and p.stat().st_size > 1000 and str(p) in text
    assert "inspected" in text and "sb2g" in text and "coverage" in text
    spec = json.loads((out / "spec.json").read_text())["spec"]
    assert spec["mix_methods"] is True and spec["batch_size"] == 2 and spec["episodes"] == 1
    # The demo's folder is a study folder: sb2g plot redraws it.
    assert cli.main(["plot", str(out), "--out", str(tmp_path / "again")]) == 0
    assert len(capsys.readouterr().out.split()) == 6
    # Other settings into the same folder: refused, nothing touched.
    before = (out / "summary.json").stat().st_mtime_ns
    code, err = _run([*argv[:-4], "--duration", "3", "--out", str(out)], capsys)
    assert code == 2 and len(err) == 1 and "another --out" in err[0]
    assert (out / "summary.json").stat().st_mtime_ns == before


def test_bench_tiny(capsys):
    # The sim part is left out here only to save CI time (two more compilations, ~30 s on 2 cores).
    argv = ["bench", "--parts", "belief,planner,episode", "--belief-batch", "64", "--reps", "2",
            "--planner-beliefs", "1", "--episode-batch", "2", "--episode-decisions", "2", "--repeats", "1"]
    assert cli.main(argv) == 0
    text = capsys.readouterr().out
    assert "sb2g bench on" in text and "jax" in text
    rows = [line for line in text.splitlines() if line.startswith("| ") and not line.startswith("| benchmark")]
    parts = [r.split("|")[1].strip() for r in rows]
    assert sorted(set(parts), key=parts.index) == ["belief", "planner", "episode"]
    for r in rows:
        assert r.split("|")[6].strip().endswith("x")
