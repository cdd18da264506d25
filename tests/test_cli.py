"""The sb2g command: bad flags and configs exit 2 with one clear line and touch no results."""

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
    for sub in ("demo", "study", "maps", "collect", "calibrate"):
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
