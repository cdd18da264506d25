"""Per-batch overhead of a multi-process study (issue 23): P processes x L devices against 1 process x P*L.

Runs the same study twice, each in fresh subprocesses: once as one process with ``P * L`` devices,
once as ``P`` processes of ``L`` devices on 127.0.0.1 (``sb2g_jax.distributed``). Both split every
batch into the same ``P * L`` blocks, one per device, so they do the same work; the difference is
the multi-process machinery: the per-batch gather to process 0 and the barrier after its
checkpoint (through the coordination service), cross-process collectives inside the programs,
and building global arrays from each process's rows. The first batch (compilation) is not timed:
a batch's wall time is the time between the end of the previous batch and its own (progress line
of process 0, after the checkpoint), so it includes the checkpoint in both runs. Printed: the median
and min/max over the timed batches, the median time process 0 spent waiting at sync points, and
the ratio distributed / single.

On a CPU the devices are forced (``--xla_force_host_platform_device_count``) and share the cores,
so the run measures overhead, not speed-up. On a GPU host, ``--platform gpu`` runs ``P`` processes
with ``L`` GPUs each (``JAX_LOCAL_DEVICE_IDS``) against one process with all ``P * L``.

Usage:
  python benchmarks/bench_distributed.py                         # CPU: 2 processes x 2 devices, 4 batches of 8
  python benchmarks/bench_distributed.py --batches 6 --duration 20
  python benchmarks/bench_distributed.py --platform gpu --processes 2 --devices 4 --batch-size 512 --duration 60
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import pathlib
import socket
import statistics
import subprocess
import sys
import tempfile
import time

_WORKER = """
import json, sys, time
from sb2g_jax import distributed as dist, study as st
args = json.loads(sys.argv[1])
cluster = None
if args["processes"] > 1:
    cluster = dist.initialize(dist.DistributedConfig(coordinator=args["coordinator"], num_processes=args["processes"],
                                                     process_id=args["process_id"]))
import jax
spec = st.StudySpec(methods=(args["method"],), episodes=args["batch_size"] * args["batches"],
                    duration=args["duration"], seed=0, batch_size=args["batch_size"])
marks = []

def progress(line):
    if "(batch " in line:
        marks.append((time.perf_counter(), cluster.sync_seconds if cluster else 0.0))

st.run_study(spec, args["out"], progress=progress, cluster=cluster, chunk=args["chunk"])
if cluster is None or cluster.is_writer:
    pathlib = __import__("pathlib")
    pathlib.Path(args["timings"]).write_text(json.dumps({"marks": marks, "device": jax.devices()[0].device_kind,
                                                          "devices": jax.device_count(), "jax": jax.__version__}))
"""


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _launch(args: dict, env: dict) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-c", _WORKER, json.dumps(args)], env=env)


def run_config(opts, processes: int, root: pathlib.Path) -> dict:
    """Runs the study as ``processes`` processes (1: one process with every device); returns the
    timings written by process 0."""
    devices = opts.devices * opts.processes // processes  # per process
    name = "single" if processes == 1 else "distributed"
    base = {"processes": processes, "coordinator": f"127.0.0.1:{_free_port()}", "method": opts.method,
            "batch_size": opts.batch_size, "batches": opts.batches, "duration": opts.duration, "chunk": opts.chunk,
            "out": str(root / name), "timings": str(root / f"{name}.json")}
    procs = []
    for pid in range(processes):
        env = dict(os.environ)
        if opts.platform == "cpu":
            env.update(JAX_PLATFORMS="cpu", XLA_FLAGS=f"--xla_force_host_platform_device_count={devices}")
        else:
            env["JAX_LOCAL_DEVICE_IDS"] = ",".join(str(pid * devices + i) for i in range(devices))
        procs.append(_launch({**base, "process_id": pid}, env))
    deadline = time.monotonic() + opts.timeout
    for p in procs:
        try:
            p.wait(timeout=max(1.0, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            for q in procs:
                q.kill()
            raise SystemExit(f"{name}: no exit within {opts.timeout} s")
        if p.returncode:
            for q in procs:
                q.kill()
            raise SystemExit(f"{name}: a process exited with status {p.returncode}")
    return json.loads((root / f"{name}.json").read_text())


def batch_stats(marks: list) -> dict:
    """Per-batch wall and sync seconds of batches 2.. (``marks``: (time, sync seconds) after each batch)."""
    walls = [b[0] - a[0] for a, b in zip(marks, marks[1:])]
    syncs = [b[1] - a[1] for a, b in zip(marks, marks[1:])]
    return {"median": statistics.median(walls), "min": min(walls), "max": max(walls),
            "sync": statistics.median(syncs), "n": len(walls)}


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--processes", type=int, default=2, help="processes of the distributed run (default 2)")
    parser.add_argument("--devices", type=int, default=2, help="devices per process (default 2)")
    parser.add_argument("--batch-size", dest="batch_size", type=int, default=8, help="episodes per batch (default 8)")
    parser.add_argument("--batches", type=int, default=4, help="batches (default 4; the first is not timed)")
    parser.add_argument("--duration", type=float, default=10.0, help="simulated s per episode (default 10)")
    parser.add_argument("--chunk", type=int, default=2,
                        help="decisions per compiled call (default 2: the tests' program, often in the cache)")
    parser.add_argument("--method", default="coverage", help="method (default coverage)")
    parser.add_argument("--platform", choices=("cpu", "gpu"), default="cpu")
    parser.add_argument("--timeout", type=float, default=3600, help="hard limit per run, s (default 3600)")
    opts = parser.parse_args(argv)
    if opts.batches < 3 or opts.batch_size % (opts.processes * opts.devices):
        parser.error("need --batches >= 3 and --batch-size a multiple of processes x devices")
    root = pathlib.Path(tempfile.mkdtemp(prefix="bench_distributed_"))
    t0 = time.perf_counter()
    single = run_config(opts, 1, root)
    dist = run_config(opts, opts.processes, root)
    s, d = batch_stats(single["marks"]), batch_stats(dist["marks"])
    same = (root / "single" / "summary.json").read_text() == (root / "distributed" / "summary.json").read_text()
    print(f"bench_distributed on {dist['device']} ({opts.platform}), jax {dist['jax']}, "
          f"{datetime.datetime.now().isoformat(timespec='seconds')}, total {time.perf_counter() - t0:.0f} s")
    print(f"study: {opts.method}, {opts.batches} batches of {opts.batch_size} episodes x {opts.duration:g} s, "
          f"chunks of {opts.chunk} decisions; {d['n']} batches timed; summary.json equal: {same}")
    print()
    print("| run | devices | per batch (median s) | min..max s | waiting at sync points (median s/batch) | x single |")
    print("|---|---|---:|---:|---:|---:|")
    print(f"| 1 process | {opts.processes * opts.devices} | {s['median']:.3f} | {s['min']:.3f}..{s['max']:.3f} | - | 1.00 |")
    print(f"| {opts.processes} processes | {opts.processes} x {opts.devices} | {d['median']:.3f} | "
          f"{d['min']:.3f}..{d['max']:.3f} | {d['sync']:.3f} | {d['median'] / s['median']:.2f} |")


if __name__ == "__main__":
    main()
