"""Tests of the study harness: outputs, kill-and-resume, device sharding, spec mismatch, chunked batches.

Tolerances: a resumed run must equal the uninterrupted one exactly (same compiled program, same
keys, batches independent); so must a chunked batch and the same episodes run unchunked by a
direct ``jit(vmap(run_episode))`` (the same ``init_episode`` / ``decide`` calls; the chunk's mask
only selects), and a batch that mixes methods (vmap lanes are independent). The 4-device run
(batch 4, one episode per device) may differ from the 1-device run (batch 2) only by XLA float
reassociation: _SHARD_TOL = 1e-6 absolute on the summaries and series (values are O(1..10)).

Each study is 2 methods x 2 episodes ("office" x 2 seeds) x 3 s in chunks of CHUNK = 2 decisions
(so the second chunk is masked past the episode's end). One compile is about a minute or two on a
2-core CPU; the module compiles the chunk program once in-process (shared with test_cli and
test_plots: same EpisodeConfig, batch 2, chunk length 2), the direct run_episode once, and twice in
subprocesses, so it runs in about 5 to 7 minutes.
"""

import json
import os
import pathlib
import signal
import subprocess
import sys
import time

import io

import jax
import numpy as np
import pytest

from sb2g_jax import episode as ep
from sb2g_jax import study as st

_SHARD_TOL = 1e-6
_REPO = pathlib.Path(__file__).resolve().parents[1]
SPEC = st.StudySpec(methods=("sb2g", "coverage"), worlds=("office", "office"), episodes=2, duration=3.0, seed=0,
                    batch_size=2)
CONFIG = ep.EpisodeConfig(duration=3.0)
CHUNK = 2
SUMMARY_KEYS = {"inspected_mean", "inspected_ci95", "time_to_all_mean", "path_length_mean",
                "false_inspections_mean", "failures_mean", "episodes"}


def _env(**extra):
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(_REPO), env.get("PYTHONPATH", "")]).rstrip(os.pathsep)
    env.update(extra)
    return env


def _script(spec, out_dir, *, sleep_after_batch=0.0):
    return ("import time\n"
            "from sb2g_jax import study as st, episode as ep\n"
            f"spec = st.StudySpec.from_json({spec.to_json()!r})\n"
            "def progress(line):\n"
            "    print(line, flush=True)\n"
            f"    time.sleep({sleep_after_batch})\n"
            f"st.run_study(spec, {str(out_dir)!r}, progress=progress, config=ep.EpisodeConfig(duration=3.0), "
            f"chunk={CHUNK})\n")


def _load(out_dir):
    out_dir = pathlib.Path(out_dir)
    summary = json.loads((out_dir / "summary.json").read_text())
    with np.load(out_dir / "timeseries.npz") as z:
        series = {k: z[k] for k in z.files}
    return summary, series


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    out = tmp_path_factory.mktemp("study_ref")
    st.run_study(SPEC, out, progress=None, config=CONFIG, chunk=CHUNK)
    return out


def test_spec_validate():
    with pytest.raises(ValueError, match="methods"):
        st.StudySpec(methods=("nope",)).validate()
    with pytest.raises(ValueError, match="worlds"):
        st.StudySpec(worlds=("missing.yaml",)).validate()
    with pytest.raises(ValueError, match="episodes"):
        st.StudySpec(episodes=0).validate()
    with pytest.raises(ValueError, match="batch_size"):
        st.StudySpec(batch_size=0).validate()
    with pytest.raises(ValueError, match="duration"):
        st.StudySpec(duration=-1.0).validate()
    assert st.StudySpec.from_json(SPEC.to_json()) == SPEC


def test_outputs(reference):
    summary, series = _load(reference)
    assert set(summary) == set(SPEC.methods)
    for m, s in summary.items():
        assert SUMMARY_KEYS <= set(s)
        assert s["episodes"] == SPEC.episodes
        assert 0.0 <= s["inspected_mean"] <= s["objects_mean"]
        assert s["path_length_mean"] >= 0.0
    d = CONFIG.num_decisions
    assert series["time"].shape == (d,)
    np.testing.assert_allclose(series["time"], (np.arange(d) + 1) * CONFIG.planner.dt, atol=1e-4)
    for m in SPEC.methods:
        for s in st.SERIES:
            for suffix in ("mean", "lo", "hi"):
                assert series[f"{m}/{s}_{suffix}"].shape == (d,)
    rows = (reference / "episodes.csv").read_text().strip().splitlines()
    assert rows[0].startswith("method,episode,world,inspected")
    assert len(rows) == 1 + len(SPEC.methods) * SPEC.episodes
    assert (reference / "checkpoints" / f"step_{len(SPEC.methods) * SPEC.num_batches}").is_dir()


def test_kill_and_resume(reference, tmp_path):
    out = tmp_path / "killed"
    proc = subprocess.Popen([sys.executable, "-c", _script(SPEC, out, sleep_after_batch=120.0)], env=_env(),
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    try:
        deadline = time.time() + 300
        while not (out / "checkpoints" / "step_1").is_dir():
            assert proc.poll() is None, proc.stdout.read().decode()
            assert time.time() < deadline, "no checkpoint within 300 s"
            time.sleep(0.2)
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == -signal.SIGKILL
    assert not (out / "summary.json").exists()
    assert not (out / "checkpoints" / "step_2").exists()
    lines = []
    st.run_study(SPEC, out, progress=lines.append, config=CONFIG, chunk=CHUNK)
    assert lines[0].startswith("resuming"), lines
    assert sum(1 for l in lines if "episodes" in l) == 1  # only the second batch ran
    s_ref, ts_ref = _load(reference)
    s_new, ts_new = _load(out)
    assert s_new == s_ref
    assert set(ts_new) == set(ts_ref)
    for k in ts_ref:
        np.testing.assert_array_equal(ts_new[k], ts_ref[k], err_msg=k)
    assert (out / "episodes.csv").read_text() == (reference / "episodes.csv").read_text()


def test_four_devices_match(reference, tmp_path):
    out = tmp_path / "four"
    spec4 = st.StudySpec(**{**SPEC.to_dict(), "batch_size": 4})
    code = "import jax; assert jax.local_device_count() == 4, jax.devices()\n" + _script(spec4, out)
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=600,
                       env=_env(XLA_FLAGS="--xla_force_host_platform_device_count=4", JAX_PLATFORMS="cpu"))
    assert r.returncode == 0, r.stdout + r.stderr
    s_ref, ts_ref = _load(reference)
    s4, ts4 = _load(out)
    for m in SPEC.methods:
        for k, v in s_ref[m].items():
            if v is None:
                assert s4[m][k] is None, (m, k)
            else:
                assert s4[m][k] == pytest.approx(v, abs=_SHARD_TOL, nan_ok=True), (m, k)
    for k in ts_ref:
        np.testing.assert_allclose(ts4[k], ts_ref[k], atol=_SHARD_TOL, err_msg=k)


def test_batch_size_must_divide_devices(monkeypatch):
    monkeypatch.setattr(st.jax, "device_count", lambda: 4)
    with pytest.raises(ValueError, match=r"batch_size \(2\) must be a multiple of the device count \(4\)$"):
        st.StudySpec(batch_size=2).validate()
    # In a job of 2 processes x 2 devices a batch is split over all 4 (every process's devices).
    monkeypatch.setattr(st.jax, "process_count", lambda: 2)
    monkeypatch.setattr(st.jax, "local_device_count", lambda: 2)
    with pytest.raises(ValueError, match=r"device count \(4 = 2 processes x 2\)"):
        st.StudySpec(batch_size=6).validate()
    st.StudySpec(batch_size=8).validate()


def test_mismatched_spec_touches_nothing(reference):
    def snapshot():
        return {p: (p.stat().st_mtime_ns, p.read_bytes()) for p in sorted(reference.rglob("*")) if p.is_file()}

    before = snapshot()
    other = st.StudySpec(**{**SPEC.to_dict(), "seed": 1})
    with pytest.raises(ValueError, match="different study"):
        st.run_study(other, reference, progress=None, config=CONFIG, chunk=CHUNK)
    assert snapshot() == before


def test_chunked_equals_unchunked(reference):
    """The study's chunked batches give exactly what one jit(vmap(run_episode)) call gives."""
    assert st.chunking(CONFIG.num_decisions, CHUNK) == (2, 2)  # two chunks, the second one masked
    results = st.load_results(reference)
    worlds, keys = st.study_worlds(SPEC), st.episode_keys(SPEC)
    direct = jax.jit(jax.vmap(lambda w, k, f: ep.run_episode(w, k, f, config=CONFIG), in_axes=(0, 0, None)))
    for m in SPEC.methods:
        final, trace = jax.device_get(direct(worlds, keys, ep.method_flags(m)))
        r = results[m]
        want = {"inspect_time": final.metrics.inspect_time, "inspect_path": final.metrics.inspect_path,
                "path_length": final.metrics.path_length, "false_inspections": final.metrics.false_inspections,
                "series_time": trace.time, "series_inspected": trace.inspected,
                "series_closest_sum": trace.closest_sum, "series_path_length": trace.path_length,
                "trace_pose": trace.pose[:st.TRACED_EPISODES], "trace_node": trace.node[:st.TRACED_EPISODES]}
        for k, v in want.items():
            np.testing.assert_array_equal(r[k], np.asarray(v).astype(r[k].dtype), err_msg=f"{m} {k}")


def test_mixed_methods_match(reference, tmp_path):
    """A study whose batches mix methods (one vmapped call for several) gives the same results."""
    mixed = st.StudySpec(**{**SPEC.to_dict(), "mix_methods": True})
    assert mixed.batches() == [[("sb2g", 0), ("coverage", 0)], [("sb2g", 1), ("coverage", 1)]]
    st.run_study(mixed, tmp_path, progress=None, config=CONFIG, chunk=CHUNK)
    a, b = st.load_results(reference), st.load_results(tmp_path)
    for m in SPEC.methods:
        for k in st.RESULT_KEYS:
            np.testing.assert_array_equal(a[m][k], b[m][k], err_msg=f"{m} {k}")
    assert json.loads((tmp_path / "summary.json").read_text()) == json.loads((reference / "summary.json").read_text())


def test_details(reference):
    with np.load(reference / "details.npz") as z:
        d = {k: z[k] for k in z.files}
    e, dd, k = SPEC.episodes, CONFIG.num_decisions, min(st.TRACED_EPISODES, SPEC.episodes)
    o = d["obj_class"].shape[1]
    assert list(d["methods"]) == list(SPEC.methods) and list(d["nodes"]) == list(ep.NODES)
    assert d["obj_interest"].shape == (e, o) and d["obj_interest"].dtype == bool
    for m in SPEC.methods:
        assert d[f"{m}/inspect_time"].shape == d[f"{m}/inspect_path"].shape == (e, o)
        assert d[f"{m}/pose"].shape == (k, dd, 4) and d[f"{m}/node"].shape == (k, dd)
        assert np.all((d[f"{m}/node"] >= 0) & (d[f"{m}/node"] < len(ep.NODES)))
        # inspected <=> finite inspection time and path
        assert np.array_equal(np.isfinite(d[f"{m}/inspect_time"]), np.isfinite(d[f"{m}/inspect_path"]))
    f, h, w = d["world/occupancy"].shape[1:]
    assert d["world/occupancy"].shape[0] == k and d["world/obj_pos"].shape == (k, o, 3)
    assert d["world/origin"].shape == (k, 2) and d["world/stair_top"].shape == (k, o, 4)
    assert set(np.unique(d["world/occupancy"])) <= {0, 1}
    # The traced worlds are the study's episodes 0..k-1 (object classes agree slot by slot).
    np.testing.assert_array_equal(np.where(d["world/obj_mask"], d["world/obj_class"], -1),
                                  np.where(d["world/obj_mask"], d["obj_class"][:k], -1))


def test_batches_cover_every_episode_once():
    for mix in (False, True):
        spec = st.StudySpec(methods=("sb2g", "coverage", "oracle"), episodes=5, batch_size=2, mix_methods=mix)
        batches = spec.batches()
        flat = [p for b in batches for p in b]
        assert sorted(flat) == sorted((m, i) for m in spec.methods for i in range(5))
        assert all(1 <= len(b) <= 2 for b in batches)
        if not mix:
            assert len(batches) == 3 * spec.num_batches and all(len({m for m, _ in b}) == 1 for b in batches)
    assert len(st.StudySpec(methods=("sb2g", "coverage"), episodes=3, batch_size=6, mix_methods=True).batches()) == 1
    with pytest.raises(ValueError, match="mix_methods"):
        st.StudySpec(mix_methods="yes").validate()


def test_chunking():
    assert st.chunking(700, 50) == (50, 14)
    assert st.chunking(3, 50) == (3, 1)
    length, count = st.chunking(710, 50)
    assert length * count >= 710 and length * (count - 1) < 710 and length <= 50
    with pytest.raises(ValueError, match="chunk"):
        st.chunking(10, 0)


class _Tty(io.StringIO):
    def isatty(self):
        return True


def test_progress_line():
    plain = io.StringIO()
    line = st.ProgressLine(plain)
    line("a")
    line("b", done=True)
    assert plain.getvalue() == "a\nb\n"
    tty = _Tty()
    line = st.ProgressLine(tty)
    line("long text")
    line("short", done=True)
    assert tty.getvalue() == "\rlong text\rshort    \n"


def test_old_spec_json_without_new_fields_resumes():
    record = {"spec": {k: v for k, v in SPEC.to_dict().items() if k != "mix_methods"}, "episode_config": "x"}
    assert st._same_record(record, {"spec": SPEC.to_dict(), "episode_config": "x"})
    assert not st._same_record({"spec": {"bogus": 1}}, {"spec": SPEC.to_dict(), "episode_config": "x"})


def test_floors_of_map_worlds():
    from conftest import MAPS_DIR

    small = str(MAPS_DIR / "aws_small_house" / "map.yaml")
    two = st.StudySpec(worlds=(small,), floors=2, episodes=1, batch_size=1).validate()
    w = st.study_worlds(two)
    assert w.occupancy.shape[:2] == (1, 2)
    assert int((np.asarray(w.obj_class[0])[np.asarray(w.obj_mask[0])] == 2).sum()) == 2  # two staircases
    stacked = st.StudySpec(worlds=(f"{small}+{small}",), episodes=1, batch_size=1).validate()
    np.testing.assert_array_equal(np.asarray(st.study_worlds(stacked).occupancy), np.asarray(w.occupancy))
    assert st.study_worlds(st.StudySpec(worlds=(small,), episodes=1, batch_size=1)).occupancy.shape[1] == 1
    with pytest.raises(ValueError, match="floors"):
        st.StudySpec(worlds=(f"{small}+{small}",), floors=3).validate()
    with pytest.raises(ValueError, match="floors"):
        st.StudySpec(floors=0).validate()
