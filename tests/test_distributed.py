"""Multi-process studies (issue 23): 2 processes x 2 forced CPU devices on 127.0.0.1, against one process.

Tolerance: none. The study (one method, 16 offices, 2 s each, batches of 8) runs as one process with
4 forced CPU devices and as 2 processes with 2 devices each: both split every batch into the same
4 row blocks of 2 episodes, one per device, and run the same per-device programs on them, so
summary.json, episodes.csv and timeseries.npz must be equal byte for byte / bit for bit.

Cost (2-core CPU): the programs compile once for the 4-device process and once for the 2-process
job, at the same time (module fixture ``runs``); the later launches load them from the session's
persistent compilation cache. Two test-only measures make that possible, both applied by
``_PRELUDE`` in the launched processes and neither touching sb2g_jax: on CPU, jax 0.10 gives the
processes different cache keys for one program (its topology fingerprint is per process) and only
process 0 writes the cache, so process 1 would compile afresh at every launch; the prelude keys the
cache by the global device list instead, and lets process 0 send its binary to process 1
(``jax_share_binary_between_hosts``, which needs equal keys). The cheap failure cases (a different
spec, a missing process) run during that compile. Every subprocess has a hard timeout.
"""

import json
import os
import pathlib
import signal
import socket
import subprocess
import sys
import time

import numpy as np
import pytest

from sb2g_jax import cli
from sb2g_jax import distributed as dist

_REPO = pathlib.Path(__file__).resolve().parents[1]
# 2 episodes per device of 4; 2 batches, so that a run can be killed between them.
STUDY = ["--methods", "coverage", "--world", "office", "--episodes", "16", "--batch-size", "8", "--duration", "2",
         "--seed", "0"]
HEARTBEAT_S = 10  # a killed process is noticed within this
COMPILE_TIMEOUT_S = 1500  # hard limit of a launch that compiles (about 3-6 minutes here)
RUN_TIMEOUT_S = 400  # hard limit of a launch that loads its programs from the cache
FAIL_WITHIN_S = 150  # a failing launch ends within this (imports take 10-40 s on a loaded 2-core CPU)

_PRELUDE = """
import sys
from jax._src import cache_key

def _global_devices(hash_obj, devices):  # test-only: one cache key for every process (module docstring)
    for d in devices.flat:
        cache_key._hash_string(hash_obj, f"{d.platform}:{d.device_kind}:{d.id}:{d.process_index}")

cache_key._hash_accelerator_config = _global_devices
"""

_CLI = _PRELUDE + "from sb2g_jax import cli\nsys.exit(cli.main(sys.argv[1:]))\n"

# The Python API, as the kill test runs it: process 0 pauses after batch 1 (a window in which the
# test kills a process mid-study); a restarted run resumes at batch 2 and never pauses.
_API = _PRELUDE + """
import time
from sb2g_jax import distributed as dist, study as st
pid, port, out = int(sys.argv[1]), sys.argv[2], sys.argv[3]
cluster = dist.initialize(dist.DistributedConfig(coordinator=f"127.0.0.1:{port}", num_processes=2, process_id=pid,
                                                 init_timeout=120, sync_timeout=300, heartbeat_timeout=%d))
spec = st.StudySpec(methods=("coverage",), worlds=("office",), episodes=16, duration=2.0, seed=0, batch_size=8)

def progress(line):
    print(line, flush=True)
    if "(batch 1/2)" in line:
        time.sleep(300)

st.run_study(spec, out, progress=progress, cluster=cluster)
print(f"{cluster.label}: finished", flush=True)
""" % HEARTBEAT_S


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _env(devices: int) -> dict:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(_REPO), env.get("PYTHONPATH", "")]).rstrip(os.pathsep)
    env.update(XLA_FLAGS=f"--xla_force_host_platform_device_count={devices}", JAX_PLATFORMS="cpu",
               JAX_SHARE_BINARY_BETWEEN_HOSTS="true")
    return env


class _Run:
    """A launched process: its command, start time, and (after ``wait``) exit status and output."""

    def __init__(self, code: str, args: list, devices: int):
        self.args = args
        self.t0 = time.monotonic()
        self.proc = subprocess.Popen([sys.executable, "-c", code, *args], env=_env(devices), text=True,
                                     stdout=subprocess.PIPE, stderr=subprocess.PIPE)
        self.rc = self.out = self.err = self.seconds = None

    def wait(self, timeout: float) -> "_Run":
        if self.rc is None:
            try:
                self.out, self.err = self.proc.communicate(timeout=max(1.0, timeout - (time.monotonic() - self.t0)))
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.out, self.err = self.proc.communicate()
                pytest.fail(f"no exit within {timeout} s: {self.args}\n{self.out}\n{self.err}")
            self.rc, self.seconds = self.proc.returncode, time.monotonic() - self.t0
        return self

    def __str__(self):
        return f"{self.args}: rc {self.rc} after {self.seconds} s\nstdout:\n{self.out}\nstderr:\n{self.err}"


def _cli_pair(out, *, extra=(), extra1=()):
    """``sb2g study`` as processes 0 and 1 of a 2-process job on a free port (``extra1``: process 1 only)."""
    port = _free_port()
    common = ["study", *STUDY, "--out", str(out), "--coordinator", f"127.0.0.1:{port}", "--num-processes", "2",
              "--heartbeat-timeout", str(HEARTBEAT_S), *extra]
    return [_Run(_CLI, [*common, "--process-id", "0"], 2), _Run(_CLI, [*common, "--process-id", "1", *extra1], 2)]


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """The runs launched at once: the reference (one process, 4 devices), the 2-process job, a pair
    whose process 1 has another spec, and a process whose partner never starts."""
    root = tmp_path_factory.mktemp("distributed")
    launched = {
        "single": [_Run(_CLI, ["study", *STUDY, "--out", str(root / "single")], 4)],
        "pair": _cli_pair(root / "pair"),
        "mismatch": _cli_pair(root / "mismatch", extra=["--sync-timeout", "60"], extra1=["--duration", "3"]),
        "alone": [_Run(_CLI, ["study", *STUDY, "--out", str(root / "alone"), "--coordinator",
                              f"127.0.0.1:{_free_port()}", "--num-processes", "2", "--process-id", "1",
                              "--init-timeout", "5"], 2)],
    }
    for name in ("mismatch", "alone", "single", "pair"):
        for r in launched[name]:
            r.wait(FAIL_WITHIN_S if name in ("mismatch", "alone") else COMPILE_TIMEOUT_S)
    return root, launched


def _outputs(folder):
    folder = pathlib.Path(folder)
    with np.load(folder / "timeseries.npz") as z:
        series = {k: z[k] for k in z.files}
    return (folder / "summary.json").read_bytes(), (folder / "episodes.csv").read_bytes(), series


def _assert_same_outputs(a, b):
    sa, ea, ta = _outputs(a)
    sb, eb, tb = _outputs(b)
    assert sa == sb, (json.loads(sa), json.loads(sb))
    assert ea == eb
    assert set(ta) == set(tb)
    for k in ta:
        np.testing.assert_array_equal(ta[k], tb[k], err_msg=k)


def _error_lines(run):
    return [line for line in run.err.splitlines() if "error:" in line]


def test_two_processes_match_one(runs):
    root, launched = runs
    single, (p0, p1) = launched["single"][0], launched["pair"]
    for r in (single, p0, p1):
        assert r.rc == 0, str(r)
    _assert_same_outputs(root / "single", root / "pair")
    summary = json.loads((root / "pair" / "summary.json").read_text())
    assert summary["coverage"]["episodes"] == 16
    # What each process prints (README): its place in the job; process 0 the study's lines, process 1
    # only that it is done.
    assert p0.out.splitlines()[0].startswith("process 0 of 2 on ") and "writes" in p0.out.splitlines()[0]
    assert "coverage episodes 8-15 (batch 2/2)" in p0.out and "coverage: inspected" in p0.out
    lines1 = p1.out.strip().splitlines()
    assert lines1[0].startswith("process 1 of 2 on ") and "process 0 writes" in lines1[0]
    assert lines1[-1] == f"process 1 of 2: done; process 0 wrote the results to {root / 'pair'}", lines1
    assert len(lines1) == 2, lines1


def test_different_spec_fails_in_bounded_time_with_one_line(runs):
    root, launched = runs
    for pid, r in enumerate(launched["mismatch"]):
        assert r.rc == dist.EXIT_STATUS and r.seconds < FAIL_WITHIN_S, str(r)
        lines = _error_lines(r)
        assert len(lines) == 1, str(r)
        assert lines[0].startswith(f"sb2g study: error: process {pid} of 2: the processes disagree"), lines
        assert "duration" in lines[0] and "process 1 has 3.0" in lines[0], lines
    assert not (root / "mismatch").exists()  # checked before anything is written


def test_missing_process_fails_in_bounded_time_with_one_line(runs):
    _, launched = runs
    r = launched["alone"][0]
    assert r.rc == dist.EXIT_STATUS and r.seconds < FAIL_WITHIN_S, str(r)
    lines = _error_lines(r)
    assert len(lines) == 1 and lines[0].startswith("sb2g: error: process 1 of 2: joining the job at 127.0.0.1:"), str(r)
    assert "no answer within 5 s" in lines[0]


def test_kill_one_process_then_restart_both(runs, tmp_path):
    root, _ = runs
    out = tmp_path / "killed"
    port = _free_port()
    job = [_Run(_API, [str(p), str(port), str(out)], 2) for p in (0, 1)]
    try:
        deadline = time.monotonic() + RUN_TIMEOUT_S
        while not (out / "checkpoints" / "step_1").is_dir():
            for r in job:
                assert r.proc.poll() is None, str(r.wait(1))
            assert time.monotonic() < deadline, "no checkpoint in time"
            time.sleep(0.2)
        job[1].proc.send_signal(signal.SIGKILL)
        t_kill = time.monotonic()
        job[1].wait(60)
        # JAX stops the survivor once the heartbeats stop (its own message, not ours: see distributed.py).
        job[0].wait(time.monotonic() - job[0].t0 + HEARTBEAT_S + 60)
    finally:
        for r in job:
            if r.proc.poll() is None:
                r.proc.kill()
    assert job[1].rc == -signal.SIGKILL
    assert job[0].rc != 0 and time.monotonic() - t_kill < HEARTBEAT_S + 60, str(job[0])
    assert "unhealthy" in job[0].err, str(job[0])
    assert not (out / "summary.json").exists() and not (out / "checkpoints" / "step_2").exists()

    again = [_Run(_API, [str(p), str(port), str(out)], 2) for p in (0, 1)]
    for r in again:
        r.wait(RUN_TIMEOUT_S)
        assert r.rc == 0, str(r)
    lines = again[0].out.splitlines()
    assert lines[0].startswith(f"resuming {out} at batch 1"), lines
    assert sum("(batch " in line for line in lines) == 1, lines  # only batch 2 ran again
    assert again[1].out.strip() == "process 1 of 2: finished", str(again[1])
    _assert_same_outputs(out, root / "pair")


# Cheap checks, in this process.

def test_config_validation():
    for bad, field in [(dict(coordinator="nohost"), "coordinator"), (dict(coordinator="h:0"), "coordinator"),
                       (dict(num_processes=0), "num_processes"), (dict(num_processes=2, process_id=2), "process_id"),
                       (dict(process_id=-1), "process_id"), (dict(sync_timeout=0), "sync_timeout"),
                       (dict(init_timeout=float("inf")), "init_timeout"), (dict(heartbeat_timeout=-1), "heartbeat")]:
        with pytest.raises(ValueError, match=field):
            dist.DistributedConfig(**bad).validate()
    dist.DistributedConfig(coordinator="10.0.0.1:1234", num_processes=2, process_id=1).validate()
    assert dist.DistributedConfig.from_env({}) is None
    cfg = dist.DistributedConfig.from_env({"SB2G_COORDINATOR": "h:1", "SB2G_NUM_PROCESSES": "4", "SB2G_PROCESS_ID": "3"})
    assert (cfg.coordinator, cfg.num_processes, cfg.process_id) == ("h:1", 4, 3)


def test_cluster_env_detected():
    slurm = {"SLURM_JOB_ID": "7", "SLURM_STEP_NODELIST": "n[1-2]", "SLURM_PROCID": "0", "SLURM_LOCALID": "0"}
    assert dist.cluster_env_detected({**slurm, "SLURM_NTASKS": "2"})
    assert not dist.cluster_env_detected({**slurm, "SLURM_NTASKS": "1"})  # a one-task job runs alone
    assert not dist.cluster_env_detected({"SLURM_JOB_ID": "7", "SLURM_NTASKS": "4"})  # sbatch script, no srun step
    assert dist.cluster_env_detected({"OMPI_MCA_orte_hnp_uri": "x", "OMPI_COMM_WORLD_SIZE": "3"})
    assert not dist.cluster_env_detected({})


def test_disagreement_names_the_odd_process_and_field():
    same = {"study": {"spec": {"duration": 2.0}}, "versions": {"jax": "0.10.2"}}
    assert dist.disagreement([same, same, same]) is None
    odd = {"study": {"spec": {"duration": 2.0}}, "versions": {"jax": "0.10.1"}}
    text = dist.disagreement([same, same, odd])
    assert text == "versions.jax differs: process 0 has '0.10.2', process 2 has '0.10.1'"
    assert "source" in " ".join(dist.versions()) and dist.versions()["jax"]


@pytest.mark.parametrize("argv,needle", [
    (["--coordinator", "nohost", "--num-processes", "2", "--process-id", "0"], "--coordinator"),
    (["--coordinator", "127.0.0.1:1", "--num-processes", "2", "--process-id", "2"], "--process-id"),
    (["--coordinator", "127.0.0.1:1", "--num-processes", "2", "--process-id", "0", "--sync-timeout", "0"],
     "--sync-timeout"),
    (["--distributed"], "cannot join"),
])
def test_bad_distributed_flags_exit_2_with_one_line(tmp_path, capsys, argv, needle):
    code = cli.main(["study", "--episodes", "2", "--out", str(tmp_path / "o"), *argv])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and needle in err[0], err
    assert not (tmp_path / "o").exists()
