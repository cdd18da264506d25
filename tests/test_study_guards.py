"""What a study refuses before it runs, so that results cannot be silently corrupted: a resume whose worlds
differ (maps are identified by their bytes and the generator's parameters, not their paths), a non-empty
folder that holds no study, settings that differ (named), a start that cannot succeed (nothing written),
a batch that does not fit in memory, a map with no room to move. Nothing here compiles.
"""

import json
import pathlib
import shutil

import numpy as np
import pytest
from helpers import tree_hash  # tests/ is on sys.path (rootdir conftest)

from sb2g_jax import episode as ep
from sb2g_jax import study as st
from sb2g_jax import world as wd

CONFIG = ep.EpisodeConfig(duration=2.0)


def write_map(folder: pathlib.Path, *, size=(120, 200), wall_row=None):
    """A walled room at 0.05 m (``size`` pixels); ``wall_row`` adds an inner wall there."""
    folder.mkdir(parents=True, exist_ok=True)
    h, w = size
    pix = np.full((h, w), 254, np.uint8)
    pix[:3, :] = pix[-3:, :] = pix[:, :3] = pix[:, -3:] = 0
    if wall_row is not None:
        pix[wall_row:wall_row + 3, : w // 2] = 0
    (folder / "map.pgm").write_bytes(f"P5\n{w} {h}\n255\n".encode() + pix.tobytes())
    yaml = folder / "map.yaml"
    yaml.write_text("image: map.pgm\nresolution: 0.05\norigin: [0.0, 0.0, 0.0]\nnegate: 0\n"
                    "occupied_thresh: 0.65\nfree_thresh: 0.196\n")
    return yaml




def spec_for(yaml, **changes):
    base = dict(methods=("coverage",), worlds=(str(yaml),), episodes=1, duration=2.0, seed=0, batch_size=1)
    return st.StudySpec(**{**base, **changes})


def started(out: pathlib.Path, spec) -> None:
    """``out`` as a study leaves it once started: its spec.json written (no batch needed)."""
    assert st._prepare_out(out, st._spec_record(spec, CONFIG), force=False, need_bytes=0) is False
    assert (out / "spec.json").is_file()


@pytest.fixture
def study_of_a_map(tmp_path):
    yaml = write_map(tmp_path / "maps" / "lab", wall_row=60)
    out = tmp_path / "study"
    started(out, spec_for(yaml))
    return tmp_path, yaml, out


def test_resume_with_a_different_map_of_the_same_name_is_refused(study_of_a_map):
    root, yaml, out = study_of_a_map
    shutil.rmtree(yaml.parent)
    write_map(yaml.parent, size=(160, 160))  # another map, same path and file names
    before = tree_hash(out)
    with pytest.raises(st.DifferentStudyError) as exc:
        st.run_study(spec_for(yaml), out, progress=None, config=CONFIG)
    details = " ".join(d for _, d in exc.value.differences)
    assert "map image map.pgm differs" in details and "sha256" in details, details
    assert all(f == "worlds" for f, _ in exc.value.differences)
    assert tree_hash(out) == before


def test_resume_after_editing_the_map_file_is_refused(study_of_a_map):
    root, yaml, out = study_of_a_map
    img = yaml.parent / "map.pgm"
    data = bytearray(img.read_bytes())
    data[-3000] = 254 - data[-3000]  # one pixel turns free <-> wall
    img.write_bytes(bytes(data))
    with pytest.raises(st.DifferentStudyError, match="map image map.pgm differs"):
        st.check_resume(out, st._spec_record(spec_for(yaml), CONFIG))
    yaml.write_text(yaml.read_text().replace("negate: 0", "negate: 1"))
    with pytest.raises(st.DifferentStudyError, match="map YAML differs"):
        st.check_resume(out, st._spec_record(spec_for(yaml), CONFIG))


def test_resume_with_the_same_map_from_another_path_is_accepted(study_of_a_map):
    root, yaml, out = study_of_a_map
    moved = root / "elsewhere" / "copy_of_lab"
    shutil.copytree(yaml.parent, moved)
    shutil.rmtree(yaml.parent)
    assert st.check_resume(out, st._spec_record(spec_for(moved / "map.yaml"), CONFIG)) is True


def test_generator_parameters_are_part_of_the_fingerprint(study_of_a_map, monkeypatch):
    root, yaml, out = study_of_a_map
    monkeypatch.setattr(wd, "WALL_OBJECT_SPACING", wd.WALL_OBJECT_SPACING + 1.0)
    with pytest.raises(st.DifferentStudyError, match="world generator's parameters differ.*WALL_OBJECT_SPACING"):
        st.check_resume(out, st._spec_record(spec_for(yaml), CONFIG))


def test_different_settings_are_named(study_of_a_map):
    root, yaml, out = study_of_a_map
    with pytest.raises(st.DifferentStudyError) as exc:
        st.check_resume(out, st._spec_record(spec_for(yaml, episodes=3, seed=4), CONFIG))
    assert [f for f, _ in exc.value.differences] == ["episodes", "seed"]
    assert "1 in the folder's study, 3 requested" in exc.value.differences[0][1]
    with pytest.raises(st.DifferentStudyError) as exc:
        st.check_resume(out, st._spec_record(spec_for(yaml), ep.EpisodeConfig(duration=2.0, num_slots=8)))
    assert [f for f, _ in exc.value.differences] == ["episode_config"]


def test_old_spec_json_without_fingerprints_compares_paths(tmp_path):
    yaml = write_map(tmp_path / "lab")
    record = st._spec_record(spec_for(yaml), CONFIG)
    legacy = {"spec": {k: v for k, v in record["spec"].items() if k != "mix_methods"},
              "episode_config": record["episode_config"]}
    assert st._same_record(legacy, record)
    other = st._spec_record(spec_for(tmp_path / "lab" / ".." / "lab" / "map.yaml"), CONFIG)
    assert not st._same_record(legacy, other)


def test_non_study_folder_is_refused_unless_forced(tmp_path):
    yaml = write_map(tmp_path / "lab")
    out = tmp_path / "results"
    out.mkdir()
    (out / "summary.json").write_text('{"mine": 1}')
    (out / "episodes.csv").write_text("a,b\n")
    before = tree_hash(out)
    record = st._spec_record(spec_for(yaml), CONFIG)
    with pytest.raises(st.NotEmptyError, match="summary.json"):
        st._prepare_out(out, record, force=False, need_bytes=0)
    with pytest.raises(st.NotEmptyError):
        st.run_study(spec_for(yaml), out, progress=None, config=CONFIG)
    assert tree_hash(out) == before
    assert st._prepare_out(out, record, force=True, need_bytes=0) is False
    assert json.loads((out / "spec.json").read_text()) == record and (out / "summary.json").is_file()
    # Checkpoints without a spec.json belong to an unknown study: refused even with force.
    other = tmp_path / "orphan"
    (other / "checkpoints").mkdir(parents=True)
    with pytest.raises(st.NotEmptyError):
        st._prepare_out(other, record, force=True, need_bytes=0)


def test_a_start_that_fails_writes_nothing(tmp_path):
    yaml = write_map(tmp_path / "lab")
    (yaml.parent / "map.pgm").unlink()
    out = tmp_path / "study"
    with pytest.raises(st.SpecError) as exc:
        st.run_study(spec_for(yaml), out, progress=None, config=CONFIG)
    assert exc.value.field == "worlds" and "map.pgm" in str(exc.value)
    assert not out.exists()


def test_memory_estimate_refuses_with_a_batch_size(tmp_path):
    spec = st.StudySpec(methods=("coverage",), episodes=8, duration=2.0, batch_size=8)
    worlds = st.study_worlds(spec, range(1))
    plan = st.memory_plan(spec, CONFIG, worlds, limit=10**12)
    assert plan["episode"] > 0 and plan["batch"] > 8 * plan["episode"]  # a fixed part plus one per episode
    limit = plan["batch"] - plan["episode"] // 2  # room for 7 episodes, not 8
    with pytest.raises(st.SpecError) as exc:
        st.check_memory(spec, CONFIG, worlds, limit=limit)
    assert exc.value.field == "batch_size" and "use a batch size of 7 or less" in exc.value.detail
    assert st.check_memory(st.StudySpec(**{**spec.to_dict(), "batch_size": 7}), CONFIG, worlds, limit=limit)
    # Bigger worlds need more: a map of four times the cells.
    big = worlds.replace(occupancy=np.zeros((1, 2, 160, 304), np.int8))
    assert st.episode_bytes(CONFIG, big) > 3 * st.episode_bytes(CONFIG, worlds) // 2


def test_a_map_with_no_room_to_move_is_refused(tmp_path):
    # 4 m x 1.2 m of free space at 0.05 m, eroded by the robot's clearance: a narrow strip.
    yaml = write_map(tmp_path / "corridor", size=(30, 80))
    spec = spec_for(yaml)
    worlds = st.study_worlds(spec)
    with pytest.raises(st.SpecError, match="traversable area"):
        st.check_reachable(spec, worlds)
    roomy = spec_for(write_map(tmp_path / "room", wall_row=60))
    st.check_reachable(roomy, st.study_worlds(roomy))


def test_cli_constants_match_the_library():
    from sb2g_jax import cli, demo

    assert cli._MAX_DURATION == st.MAX_DURATION and cli._MAX_SEED == st.MAX_SEED
    assert cli._DEMO_DURATION == demo.DEFAULT_DURATION
