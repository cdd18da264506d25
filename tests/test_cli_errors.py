"""Every bad input of the sb2g command: exit status 2, ONE line on stderr naming the flag (or TOML key)
and its allowed range, and nothing written (the hash of every file under the test's folder is the same
before and after).

Each case runs the command in a subprocess (``python -m sb2g_jax.cli``), as a user would. All of them
fail before JAX compiles anything, most before JAX is even imported (``import sb2g_jax`` is lazy), so
each takes well under a second to a few seconds.
"""

import json
import os
import pathlib
import subprocess
import sys

import numpy as np
import pytest
from helpers import tree_hash  # tests/ is on sys.path (rootdir conftest)

MAPS_DIR = pathlib.Path(__file__).resolve().parents[1].parent / "shared" / "maps"

_TIMEOUT = 180


def sb2g(args, cwd, *, prelude: str = "", env=None):
    """Runs the command; ``prelude`` is Python run first in the same process (to patch a fault in)."""
    code = prelude + "\nimport sys\nfrom sb2g_jax import cli\nsys.exit(cli.main(sys.argv[1:]))\n"
    full_env = {**os.environ, **(env or {})}
    return subprocess.run([sys.executable, "-c", code, *map(str, args)], cwd=cwd, capture_output=True, text=True,
                          timeout=_TIMEOUT, env=full_env)




def assert_refused(r, *needles):
    lines = r.stderr.strip().splitlines()
    assert r.returncode == 2, (r.returncode, r.stderr[-3000:])
    assert len(lines) == 1, lines
    assert lines[0].startswith("sb2g ") and ": error: " in lines[0], lines
    for n in needles:
        assert n in lines[0], (n, lines[0])
    assert "Traceback" not in r.stderr


def write_map(folder: pathlib.Path, *, name="map", size=(120, 200), inner_wall=True, image=None, res=0.05):
    """A small ROS map_server map: a walled room (size pixels at ``res`` m), optionally split by a wall."""
    folder.mkdir(parents=True, exist_ok=True)
    h, w = size
    pix = np.full((h, w), 254, np.uint8)
    pix[:3, :] = pix[-3:, :] = pix[:, :3] = pix[:, -3:] = 0
    if inner_wall:
        pix[h // 2 - 1:h // 2 + 2, : w // 2] = 0
    img = folder / (image or f"{name}.pgm")
    img.write_bytes(f"P5\n{w} {h}\n255\n".encode() + pix.tobytes())
    yaml = folder / f"{name}.yaml"
    yaml.write_text(f"image: {img.name}\nresolution: {res}\norigin: [0.0, 0.0, 0.0]\nnegate: 0\n"
                    "occupied_thresh: 0.65\nfree_thresh: 0.196\n")
    return yaml


@pytest.fixture
def place(tmp_path):
    """A working folder with an output folder holding someone's results (a non-study folder)."""
    out = tmp_path / "results"
    out.mkdir()
    (out / "summary.json").write_text(json.dumps({"sb2g": {"inspected_mean": 9.0}}))
    (out / "episodes.csv").write_text("method,episode\nsb2g,0\n")
    return tmp_path


def toml(place, text: bytes) -> pathlib.Path:
    p = place / "study.toml"
    p.write_bytes(text)
    return p


# ------------------------------------------------------------------------------ study values

@pytest.mark.parametrize("args,needles", [
    (["--duration", "inf"], ["--duration", "(0, 86400]", "inf"]),
    (["--duration", "1e9"], ["--duration", "(0, 86400]"]),
    (["--duration", "nan"], ["--duration"]),
    (["--seed", str(2**64)], ["--seed", "[0, 4294967294]"]),
    (["--seed", "-1"], ["--seed"]),
    (["--episodes", "0"], ["--episodes", ">= 1"]),
    (["--episodes", "2.7"], ["--episodes", "invalid int"]),
    (["--batch-size", "0"], ["--batch-size"]),
    (["--methods", "sb2g,teleport"], ["--methods", "teleport"]),
    (["--frobnicate"], ["--frobnicate", "--help"]),
])
def test_study_bad_values(place, args, needles):
    before = tree_hash(place)
    r = sb2g(["study", *args, "--out", place / "new"], place)
    assert_refused(r, *needles)
    assert tree_hash(place) == before and not (place / "new").exists()


@pytest.mark.parametrize("text,needles", [
    (b'episodes = "abc"\n', ["episodes", "must be an integer", "'abc'", "a string"]),
    (b"methods = 5\n", ["methods", "an array of strings", "an integer"]),
    (b"world = 3\n", ["world", "an array of strings"]),
    (b"episodes = 2.7\n", ["episodes", "must be an integer", "2.7", "a float"]),
    (b"episodes = true\n", ["episodes", "must be an integer", "a boolean"]),
    (b"duration = true\n", ["duration", "must be a number", "a boolean"]),
    (b"seed = 1.9\n", ["seed", "must be an integer", "1.9"]),
    (b"episodes = 0\n", ["study.toml: episodes", ">= 1"]),
    (b"mix_methods = 1\n", ["mix_methods", "true or false"]),
    (b"speed = 'fast'\n", ["speed", "unknown keys"]),
    (b"episodes = \xff\xfe2\n", ["not UTF-8", "byte"]),
    (b"episodes = [\n", ["not valid TOML"]),
])
def test_study_bad_toml(place, text, needles):
    cfg = toml(place, text)
    before = tree_hash(place)
    r = sb2g(["study", "--config", cfg, "--out", place / "new"], place)
    assert_refused(r, "--config", *needles)
    assert tree_hash(place) == before


def test_flag_wins_over_toml_and_names_the_flag(place):
    cfg = toml(place, b"episodes = 3\nduration = 5.0\n")
    r = sb2g(["study", "--config", cfg, "--duration", "-1", "--out", place / "new"], place)
    assert_refused(r, "--duration")
    assert "study.toml" not in r.stderr


# ------------------------------------------------------------------------------ study worlds and folders

def test_map_without_image_is_refused_and_no_spec_written(place):
    yaml = write_map(place / "maps" / "room")
    (yaml.parent / "map.pgm").unlink()
    before = tree_hash(place)
    r = sb2g(["study", "--world", yaml, "--episodes", "1", "--out", place / "new"], place)
    assert_refused(r, "--world", "map.pgm")
    assert tree_hash(place) == before and not (place / "new").exists()  # no spec.json left behind


def test_too_small_map_is_refused(place):
    # 10 x 10 cells of 0.5 m, walled: the robot's 0.35 m clearance leaves no room to move.
    yaml = write_map(place / "maps" / "tiny", size=(10, 10), inner_wall=False, res=0.5)
    before = tree_hash(place)
    r = sb2g(["study", "--world", yaml, "--episodes", "1", "--out", place / "new"], place)
    assert r.returncode == 2, r.stderr
    errors = [l for l in r.stderr.splitlines() if ": error: " in l]
    assert len(errors) == 1 and "--world" in errors[0], r.stderr
    assert "free space" in errors[0] or "traversable area" in errors[0], errors
    assert all(": warning: " in l for l in r.stderr.strip().splitlines() if l not in errors)  # one line each
    assert tree_hash(place) == before


def test_resume_with_another_map_or_settings_is_refused_naming_them(place):
    from sb2g_jax import episode as ep
    from sb2g_jax import study as st

    yaml = write_map(place / "maps" / "lab")
    out = place / "study"
    spec = st.StudySpec(methods=("coverage",), worlds=(str(yaml),), episodes=1, duration=2.0, seed=0, batch_size=1)
    st._prepare_out(out, st._spec_record(spec, ep.EpisodeConfig(duration=2.0)), force=False, need_bytes=0)
    write_map(yaml.parent, size=(160, 160), inner_wall=False)  # another map under the same names
    args = ["study", "--methods", "coverage", "--world", yaml, "--duration", "2", "--batch-size", "1", "--out", out]
    before = tree_hash(place)
    r = sb2g([*args, "--episodes", "1"], place)
    assert_refused(r, "holds a different study", "--world", "map image map.pgm differs", "another --out")
    r = sb2g([*args, "--episodes", "3"], place)
    assert_refused(r, "--episodes: 1 in the folder's study, 3 requested")
    assert tree_hash(place) == before


def test_into_a_non_study_folder_is_refused_without_force(place):
    before = tree_hash(place)
    r = sb2g(["study", "--episodes", "1", "--duration", "2", "--out", place / "results"], place)
    assert_refused(r, "--out", "not empty", "summary.json", "--force")
    assert tree_hash(place) == before


def test_out_that_is_a_file(place):
    before = tree_hash(place)
    r = sb2g(["study", "--episodes", "1", "--out", place / "results" / "summary.json"], place)
    assert_refused(r, "--out", "not a folder")
    assert tree_hash(place) == before


def test_read_only_output_folder(place):
    ro = place / "ro"
    ro.mkdir()
    ro.chmod(0o555)
    try:
        if os.access(ro, os.W_OK):  # root writes anyway: use a folder no one may write
            ro = pathlib.Path("/sys")
            if os.access(ro, os.W_OK) and _can_create(ro):
                pytest.skip("no unwritable folder available")
        before = tree_hash(place)
        r = sb2g(["study", "--episodes", "1", "--duration", "2", "--out", ro / "new"], place)
        assert_refused(r, "--out", "cannot write")
        r = sb2g(["collect", "--frames", "10", "--out", ro / "log.npz"], place)
        assert_refused(r, "--out", "cannot write")
        log = place / "log.npz"
        log.write_bytes(b"x")
        r = sb2g(["calibrate", log, "--out", ro / "fit.json"], place)
        assert_refused(r, "--out", "cannot write")
        log.unlink()
        assert tree_hash(place) == before
    finally:
        (place / "ro").chmod(0o755)


def _can_create(folder):
    try:
        (folder / ".sb2g_probe").write_text("")
        (folder / ".sb2g_probe").unlink()
        return True
    except OSError:
        return False


_FULL_DISK = ("import shutil, collections\n"
              "shutil.disk_usage = lambda p: collections.namedtuple('u', 'total used free')(10**9, 10**9, 4096)\n")


@pytest.mark.parametrize("args", [
    ["collect", "--frames", "1000", "--out", "OUT/log.npz"],
    ["calibrate", "LOG", "--out", "OUT/fit.json"],
    ["study", "--episodes", "1", "--duration", "2", "--out", "OUT/study"],
])
def test_full_output_folder_is_refused_before_the_work(place, args):
    log = place / "log.csv"
    log.write_text("x\n")
    args = [a.replace("OUT", str(place / "new")).replace("LOG", str(log)) for a in args]
    before = tree_hash(place)
    r = sb2g(args, place, prelude=_FULL_DISK)
    assert_refused(r, "--out", "MiB free")
    assert tree_hash(place) == before


def test_memory_over_the_device_is_refused_with_a_batch_size(place):
    prelude = ("from sb2g_jax import study_memory\n"  # where memory_plan reads it
               "study_memory.available_memory = lambda: (100 * 2**20, 'test memory')\n")
    before = tree_hash(place)
    r = sb2g(["study", "--episodes", "40", "--batch-size", "40", "--out", place / "new"], place, prelude=prelude)
    assert_refused(r, "--batch-size 40", "a batch needs about", "per episode", "80 MiB", "use a batch size of")
    suggested = int(r.stderr.split("use a batch size of ")[1].split()[0])
    assert 1 <= suggested < 40
    assert tree_hash(place) == before


def test_ctrl_c_prints_how_to_resume(place):
    # A real SIGINT while the command works (patched in where the study is set up, so that no import of
    # JAX or compile is needed to get there).
    # Python's own SIGINT handler is set explicitly: a process started in the background of a
    # non-interactive shell inherits SIGINT ignored, and would sleep through the signal.
    prelude = ("import os, signal, time\n"
               "signal.signal(signal.SIGINT, signal.default_int_handler)\n"
               "from sb2g_jax import cli_study\n"
               "def interrupted(args):\n"
               "    os.kill(os.getpid(), signal.SIGINT)\n"
               "    time.sleep(30)\n"
               "cli_study._study_spec = interrupted\n")
    r = sb2g(["study", "--episodes", "1", "--duration", "2", "--out", place / "new"], place, prelude=prelude)
    lines = r.stderr.strip().splitlines()
    assert r.returncode == 130, r.stderr[-2000:]
    assert len(lines) == 1 and "interrupted" in lines[0] and "rerun the same command to resume" in lines[0], lines
    assert "Traceback" not in r.stderr


# ---------------------------------------------------------------------------- other commands

def test_collect_negative_seed(place):
    before = tree_hash(place)
    assert_refused(sb2g(["collect", "--seed", "-1", "--out", place / "log.npz"], place), "--seed", "[0,")
    assert tree_hash(place) == before


def test_demo_bad_duration(place):
    before = tree_hash(place)
    assert_refused(sb2g(["demo", "--duration", "inf", "--out", place / "d"], place), "--duration", "(0, 86400]")
    assert tree_hash(place) == before


def _fake_study(folder: pathlib.Path, details: bytes):
    folder.mkdir()
    (folder / "spec.json").write_text(json.dumps({"spec": {"methods": ["sb2g"], "worlds": ["office"], "episodes": 1,
                                                           "duration": 2.0, "seed": 0}}))
    (folder / "summary.json").write_text("{}")
    np.savez(folder / "timeseries.npz", time=np.arange(2.0), **{"sb2g/inspected_mean": np.zeros(2)})
    (folder / "details.npz").write_bytes(details)


def test_plot_truncated_details(place):
    good = place / "good.npz"
    np.savez(good, nodes=np.array(["coverage"]), obj_interest=np.zeros((1, 3), bool),
             **{"world/occupancy": np.zeros((1, 1, 40, 40), np.int8)})
    data = good.read_bytes()
    good.unlink()
    _fake_study(place / "study", data[: len(data) // 2])
    before = tree_hash(place)
    assert_refused(sb2g(["plot", place / "study"], place), "details", "truncated")
    assert tree_hash(place) == before


@pytest.mark.parametrize("content,needle", [
    (b"", "empty file"),
    ("truncated", "truncated"),
    ("pickled", "object arrays"),
])
def test_calibrate_bad_npz(place, content, needle):
    log = place / "log.npz"
    if content == "truncated":
        np.savez(log, robot_pose=np.zeros((100, 4)))
        content = log.read_bytes()[:300]
    elif content == "pickled":
        np.savez(log, robot_pose=np.array([{"a": 1}], dtype=object))
        content = log.read_bytes()
    log.write_bytes(content)
    before = tree_hash(place)
    r = sb2g(["calibrate", log, "--out", place / "fit.json"], place)
    assert_refused(r, "log.npz", needle)
    assert "allow_pickle" not in r.stderr
    assert tree_hash(place) == before


def test_calibrate_nan_rows_name_the_flag(place):
    log = place / "log.csv"
    header = ("robot_x,robot_y,robot_z,robot_yaw,obj_x,obj_y,obj_z,obj_yaw,obj_class,in_fov,detected,"
              "det_x,det_y,det_z,det_yaw,label,score")
    log.write_text(header + "\n" + "0,0,0,0,1,0,0,0,0,1,0,,,,,,\n" + ",0,0,0,1,0,0,0,0,1,0,,,,,,\n")
    before = tree_hash(place)
    r = sb2g(["calibrate", log, "--out", place / "fit.json"], place)
    assert_refused(r, "NaN row", "--nan-policy skip")
    assert "nan_policy=" not in r.stderr
    assert tree_hash(place) == before


# --------------------------------------------------------------------------------------- maps

def test_maps_lists_only_usable_names_and_they_work(place):
    maps = place / "maps"
    write_map(maps / "good_room")
    bad = write_map(maps / "no_image")
    (bad.parent / "map.pgm").unlink()
    r = sb2g(["maps", "--maps-dir", maps], place)
    assert r.returncode == 0, r.stderr
    listed = [l.split()[0] for l in r.stdout.splitlines() if l.startswith("  ")]
    assert listed == ["office", "good_room"], r.stdout
    assert "no_image" in r.stderr and "skipped" in r.stderr
    # A listed name is accepted where a world is: sb2g maps NAME builds it.
    r = sb2g(["maps", "good_room", "--maps-dir", maps], place)
    assert r.returncode == 0 and "World:" in r.stdout, r.stderr
    assert_refused(sb2g(["maps", "no_such_room", "--maps-dir", maps], place), "no_such_room", "sb2g maps")


def test_maps_without_a_maps_folder_says_how_to_add_one(place):
    r = sb2g(["maps"], place, env={"SB2G_MAPS_DIR": str(place / "nowhere")})
    assert r.returncode == 0
    assert "office" in r.stdout and "--maps-dir" in r.stdout and "SB2G_MAPS_DIR" in r.stdout


@pytest.mark.skipif(not MAPS_DIR.is_dir(), reason="shared maps not available")
def test_maps_lists_the_shared_maps():
    r = sb2g(["maps", "--maps-dir", MAPS_DIR], MAPS_DIR)
    assert r.returncode == 0, r.stderr
    listed = {l.split()[0] for l in r.stdout.splitlines() if l.startswith("  ")}
    assert {"office", "aces_ut_austin", "willow_garage_office"} <= listed


# --------------------------------------------------------------------------------- finishing

def test_version_and_help(place):
    r = sb2g(["--version"], place)
    assert r.returncode == 0 and r.stdout.startswith("sb2g 0.") and "jax" in r.stdout
    r = sb2g(["study", "--help"], place)
    assert r.returncode == 0
    text = " ".join(r.stdout.split())
    assert "checkpointed" in text and "resumes" in text and "--no-cache" in text and "--force" in text


def test_one_episode_summary_prints_no_interval_where_summary_json_has_null():
    from sb2g_jax import cli

    assert cli._summary_line("sb2g", {"inspected_ci95": None, "inspected_mean": 4.0, "episodes": 1}) == \
        "  sb2g: inspected 4.00 (no interval: one episode) over 1 episode"
    assert "(+-0.50)" in cli._summary_line("sb2g", {"inspected_ci95": 0.5, "inspected_mean": 4.0, "episodes": 5})
