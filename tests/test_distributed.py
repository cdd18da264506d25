"""Multi-process studies (issue 23): 2 processes x 2 forced CPU devices on 127.0.0.1, against one process.

Tolerance: none. The study (one method, 16 offices of 2 s, batches of 8, so 2 episodes per device)
runs as a 2-process job and as one process with one device and batches of 2: every device of both
runs steps 2 episodes per batch with the same per-device computation (the job's batch is split
into 4 blocks of 2), so summary.json, episodes.csv and timeseries.npz must be equal byte for byte.
(One process with 4 forced devices and batches of 8 gives the same bytes as well, checked by hand
on 2026-12-18, see benchmarks/RESULTS.md; it costs one more compile, so it is not a test.) The
batch size is no part of the results (study.py), and batches of 2 on one device are the program
that test_cli, test_plots and test_study compile in this pytest process.

Cost (2-core CPU): the job's programs compile once, in process 0 of the first job (module fixture
``runs``; the reference's program is the one test_study compiles in this process anyway, and the
cheap failure cases, which stop before compiling, run meanwhile: a different spec, other map files
under the same path, a start that one process refuses, a missing process); the later launches
load them from the session's persistent compilation cache. Two test-only
measures make that possible, applied by ``_PRELUDE`` in the launched processes (sb2g_jax is not
involved): on CPU, jax 0.10 gives the processes different cache keys for one program (its topology
fingerprint is per process) and only process 0 writes the cache, so process 1 would compile afresh
at every launch; the prelude keys the cache by the global device list instead, and lets process 0
send its binary to process 1 (``jax_share_binary_between_hosts``, which needs equal keys). Every
subprocess has a hard timeout.
"""

import json
import os
import pathlib
import signal
import socket
import subprocess
import sys
import threading
import time

import numpy as np
import pytest

from sb2g_jax import cli
from sb2g_jax import distributed as dist
from sb2g_jax import study as st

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
# test kills it mid-study, process 1 waiting for it in batch 2); a restarted run resumes at batch 2
# and never pauses.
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


_PORTS = set()  # the coordinator ports handed out so far


def _free_port() -> int:
    """A free port on 127.0.0.1 that no other job of this module got: the OS may hand a closed port out
    again, and two jobs on one port become one job (seen once: a 2-device process of one pair and a
    1-device process of another joined as "3 = 2 processes x 2" devices)."""
    while True:
        with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
            s.bind(("127.0.0.1", 0))
            port = s.getsockname()[1]
        if port not in _PORTS:
            _PORTS.add(port)
            return port


def _env(devices: int) -> dict:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(_REPO), env.get("PYTHONPATH", "")]).rstrip(os.pathsep)
    env.update(XLA_FLAGS=f"--xla_force_host_platform_device_count={devices}", JAX_PLATFORMS="cpu",
               JAX_SHARE_BINARY_BETWEEN_HOSTS="true")
    return env


class _Run:
    """A launched process: its command, and (after ``wait``) its exit status, output and run time
    (measured when it exits, by a reaper thread, whenever the test looks)."""

    def __init__(self, code: str, args: list, devices: int, cwd=None):
        self.args = args
        self.t0 = time.monotonic()
        self.proc = subprocess.Popen([sys.executable, "-c", code, *args], env=_env(devices), text=True, cwd=cwd,
                                     stdout=subprocess.PIPE, stderr=subprocess.PIPE)
        self.rc = self.out = self.err = self.seconds = None
        self._reaper = threading.Thread(target=self._reap, daemon=True)
        self._reaper.start()

    def _reap(self):
        self.out, self.err = self.proc.communicate()
        self.seconds = time.monotonic() - self.t0

    def wait(self, timeout: float) -> "_Run":
        """Waits until ``timeout`` s after the launch at most; kills the process and fails the test then."""
        self._reaper.join(max(0.0, timeout - (time.monotonic() - self.t0)))
        if self._reaper.is_alive():
            self.proc.kill()
            self._reaper.join(30)
            pytest.fail(f"no exit within {timeout} s: {self}")
        self.rc = self.proc.returncode
        return self

    def __str__(self):
        return f"{self.args}: rc {self.rc} after {self.seconds} s\nstdout:\n{self.out}\nstderr:\n{self.err}"


def _cli_pair(out, *, study=STUDY, extra=(), extra1=(), devices=2, cwds=(None, None)):
    """``sb2g study`` as processes 0 and 1 of a 2-process job on a free port (``extra1``: process 1 only;
    ``cwds``: each process's working folder, as on two hosts)."""
    port = _free_port()
    common = ["study", *study, "--out", str(out), "--coordinator", f"127.0.0.1:{port}", "--num-processes", "2",
              "--heartbeat-timeout", str(HEARTBEAT_S), *extra]
    return [_Run(_CLI, [*common, "--process-id", "0"], devices, cwds[0]),
            _Run(_CLI, [*common, "--process-id", "1", *extra1], devices, cwds[1])]


def _hosts_with_maps(root):
    """Two working folders, as on two hosts, each with maps/lab.yaml (a walled room: the same YAML, other
    pixels) and maps/tiny.yaml (10 x 10 cells of 0.5 m: no room to move)."""
    from test_cli_errors import write_map

    hosts = [root / "host0", root / "host1"]
    for k, host in enumerate(hosts):
        write_map(host / "maps", name="lab", inner_wall=k == 1)
        write_map(host / "maps", name="tiny", size=(10, 10), inner_wall=False, res=0.5)
    return hosts


# The same study as STUDY, in this process on its one device: batches of 2 (module docstring).
SINGLE = st.StudySpec(methods=("coverage",), worlds=("office",), episodes=16, duration=2.0, seed=0, batch_size=2)


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """The runs: a pair whose process 1 has another spec and a process whose partner never starts
    (both light: they stop before compiling), the single-process reference in this process, then the
    2-process job. The job starts after the reference so that two compiles never hold memory at once
    (a compile takes GBs; this machine has 23 GB for 4 engineers' tests)."""
    root = tmp_path_factory.mktemp("distributed")
    hosts = _hosts_with_maps(root)
    launched = {
        "mismatch": _cli_pair(root / "mismatch", extra=["--sync-timeout", "60"], extra1=["--duration", "3"]),
        # The same flags, but maps/lab.yaml holds another plan on "host" 1.
        "other map": _cli_pair(root / "other_map", study=["--methods", "coverage", "--world", "maps/lab.yaml",
                                                          "--episodes", "4", "--duration", "2"],
                               extra=["--sync-timeout", "60"], devices=1, cwds=hosts),
        # Episodes 0-1 (office) are process 0's rows, 2-3 (tiny: no room to move) process 1's.
        "no room": _cli_pair(root / "no_room", study=["--methods", "coverage", "--world",
                                                      "office,office,maps/tiny.yaml,maps/tiny.yaml", "--episodes",
                                                      "4", "--duration", "2"],
                             extra=["--sync-timeout", "120"], devices=1, cwds=(hosts[0], hosts[0])),
        "alone": [_Run(_CLI, ["study", *STUDY, "--out", str(root / "alone"), "--coordinator",
                              f"127.0.0.1:{_free_port()}", "--num-processes", "2", "--process-id", "1",
                              "--init-timeout", "5"], 2)],
    }
    try:
        st.run_study(SINGLE, root / "single", progress=None)
        launched["pair"] = _cli_pair(root / "pair")
        for name in ("mismatch", "other map", "no room", "alone", "pair"):
            for r in launched[name]:
                r.wait(FAIL_WITHIN_S if name != "pair" else COMPILE_TIMEOUT_S)
    finally:  # nothing outlives a failed fixture
        for r in (r for group in launched.values() for r in group):
            if r.proc.poll() is None:
                r.proc.kill()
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


def _lines(text):
    """Output lines, less what the libraries print on import or connect (mujoco's warp notice, Gloo)."""
    return [line for line in text.strip().splitlines() if not line.startswith(("Failed to import", "[Gloo]"))]


def test_two_processes_match_one(runs):
    root, launched = runs
    p0, p1 = launched["pair"]
    for r in (p0, p1):
        assert r.rc == 0, str(r)
    _assert_same_outputs(root / "single", root / "pair")
    summary = json.loads((root / "pair" / "summary.json").read_text())
    assert summary["coverage"]["episodes"] == 16
    # What each process prints (README): its place in the job; process 0 the study's lines (progress on
    # stderr, results on stdout), process 1 only that it is done.
    lines0 = _lines(p0.out)
    assert lines0[0].startswith("process 0 of 2 on ") and "writes" in lines0[0], lines0
    assert lines0[1].startswith("  coverage: inspected") and lines0[-1].startswith("done in "), lines0
    assert "coverage episodes 8-15 (batch 2/2)" in p0.err and "memory: about" in p0.err, p0.err
    assert _lines(p1.err) == [], p1.err  # no progress from the others
    lines1 = _lines(p1.out)
    assert lines1[0].startswith("process 1 of 2 on ") and "process 0 writes" in lines1[0]
    assert lines1[-1] == f"process 1 of 2: done; process 0 wrote the results to {root / 'pair'}", lines1
    assert len(lines1) == 2, lines1


def _assert_disagree(pair, *needles):
    """Both processes of ``pair`` exit with ``EXIT_STATUS`` in bounded time, each with one error line
    saying that the processes disagree, holding ``needles``."""
    for pid, r in enumerate(pair):
        assert r.rc == dist.EXIT_STATUS and r.seconds < FAIL_WITHIN_S, str(r)
        lines = _error_lines(r)
        assert len(lines) == 1, str(r)
        assert lines[0].startswith(f"sb2g study: error: process {pid} of 2: the processes disagree ("), lines
        assert all(n in lines[0] for n in needles), (needles, lines)


def test_different_spec_fails_in_bounded_time_with_one_line(runs):
    root, launched = runs
    _assert_disagree(launched["mismatch"], "duration", "process 1 has 3.0")
    assert not (root / "mismatch").exists()  # checked before anything is written


def test_different_map_files_under_the_same_path_fail_the_agreement(runs):
    """The world fingerprints (the map files' SHA-256) are part of what the processes compare."""
    root, launched = runs
    _assert_disagree(launched["other map"], "(study.worlds differs", "image_sha256", "map files")
    assert not (root / "other_map").exists()


def test_a_check_on_one_process_worlds_stops_both_and_writes_nothing(runs):
    """Process 1 alone builds the map with no room to move: it refuses as one process would (exit 2,
    the flag named), process 0 stops at the start barrier quoting it, and --out is not created."""
    root, launched = runs
    p0, p1 = launched["no room"]
    assert p1.rc == 2 and p1.seconds < FAIL_WITHIN_S, str(p1)
    assert [line.split(": the start's")[0] for line in _error_lines(p1)] == [
        "sb2g study: error: --world maps/tiny.yaml"], str(p1)
    assert p0.rc == dist.EXIT_STATUS and p0.seconds < FAIL_WITHIN_S, str(p0)
    lines = _error_lines(p0)
    assert len(lines) == 1 and lines[0].startswith(
        "sb2g study: error: process 0 of 2: stopping because process 1 of 2 stopped: StudySpec.worlds maps/tiny.yaml: "
        "the start's traversable area"), str(p0)
    assert not (root / "no_room").exists()


def test_missing_process_fails_in_bounded_time_with_one_line(runs):
    _, launched = runs
    r = launched["alone"][0]
    assert r.rc == dist.EXIT_STATUS and r.seconds < FAIL_WITHIN_S, str(r)
    lines = _error_lines(r)
    assert len(lines) == 1 and lines[0].startswith("sb2g: error: process 1 of 2: joining the job at 127.0.0.1:"), str(r)
    assert "no answer within 5 s" in lines[0]


def test_kill_one_process_then_restart_both(runs, tmp_path):
    """Process 0 (the writer, and the coordination service) is killed after checkpoint 1; process 1
    stops on its own; both restarted with the same command finish the study: the same files."""
    root, _ = runs
    out = tmp_path / "killed"
    port = _free_port()
    job = [_Run(_API, [str(p), str(port), str(out)], 2) for p in (0, 1)]
    try:
        deadline = time.monotonic() + RUN_TIMEOUT_S
        while not (out / "checkpoints" / "step_1").is_dir():
            for r in job:
                assert r.proc.poll() is None, str(r.wait(time.monotonic() - r.t0 + 30))
            assert time.monotonic() < deadline, "no checkpoint in time"
            time.sleep(0.2)
        job[0].proc.send_signal(signal.SIGKILL)
        t_kill = time.monotonic() - job[1].t0
        job[0].wait(t_kill + 60)
        # JAX stops the survivor itself once the coordination service is gone (distributed.py).
        job[1].wait(t_kill + HEARTBEAT_S + 60)
    finally:
        for r in job:
            if r.proc.poll() is None:
                r.proc.kill()
    assert job[0].rc == -signal.SIGKILL
    assert job[1].rc != 0 and job[1].seconds - t_kill < HEARTBEAT_S + 60, str(job[1])
    assert "coordination service" in job[1].err, str(job[1])
    assert not (out / "summary.json").exists() and not (out / "checkpoints" / "step_2").exists()

    again = [_Run(_API, [str(p), str(port), str(out)], 2) for p in (0, 1)]
    for r in again:
        r.wait(RUN_TIMEOUT_S)
        assert r.rc == 0, str(r)
    lines = _lines(again[0].out)
    assert lines[0].startswith(f"resuming {out} at batch 1"), lines
    assert sum("(batch " in line for line in lines) == 1, lines  # only batch 2 ran again
    assert _lines(again[1].out) == ["process 1 of 2: finished"], str(again[1])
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
