"""Tests of the study harness: outputs, kill-and-resume, device sharding, spec mismatch.

Tolerances: a resumed run must equal the uninterrupted one exactly (same compiled program, same
keys, batches independent). The 4-device run (batch 4, one episode per device) may differ from the
1-device run (batch 2) only by XLA float reassociation: _SHARD_TOL = 1e-6 absolute on the summaries
and series (values are O(1..10)).

Each study is 2 methods x 2 episodes ("office" x 2 seeds) x 3 s; one compile is about a minute on
a 2-core CPU, so the module runs in about 3 to 4 minutes.
"""

import json
import os
import pathlib
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from sb2g_jax import episode as ep
from sb2g_jax import study as st

_SHARD_TOL = 1e-6
_REPO = pathlib.Path(__file__).resolve().parents[1]
SPEC = st.StudySpec(methods=("sb2g", "coverage"), worlds=("office", "office"), episodes=2, duration=3.0, seed=0,
                    batch_size=2)
CONFIG = ep.EpisodeConfig(duration=3.0)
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
            f"st.run_study(spec, {str(out_dir)!r}, progress=progress, config=ep.EpisodeConfig(duration=3.0))\n")


def _load(out_dir):
    out_dir = pathlib.Path(out_dir)
    summary = json.loads((out_dir / "summary.json").read_text())
    with np.load(out_dir / "timeseries.npz") as z:
        series = {k: z[k] for k in z.files}
    return summary, series


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    out = tmp_path_factory.mktemp("study_ref")
    st.run_study(SPEC, out, progress=None, config=CONFIG)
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
    st.run_study(SPEC, out, progress=lines.append, config=CONFIG)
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
    monkeypatch.setattr(st.jax, "local_device_count", lambda: 4)
    with pytest.raises(ValueError, match="batch_size"):
        st.StudySpec(batch_size=2).validate()


def test_mismatched_spec_touches_nothing(reference):
    def snapshot():
        return {p: (p.stat().st_mtime_ns, p.read_bytes()) for p in sorted(reference.rglob("*")) if p.is_file()}

    before = snapshot()
    other = st.StudySpec(**{**SPEC.to_dict(), "seed": 1})
    with pytest.raises(ValueError, match="different study"):
        st.run_study(other, reference, progress=None, config=CONFIG)
    assert snapshot() == before
