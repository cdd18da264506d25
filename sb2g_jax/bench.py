"""``sb2g bench``: the one benchmark runner. Each part is compiled first, then timed (median of
``--repeats`` calls, each ended by ``block_until_ready``; compile time reported apart), against a
baseline timed in the same run.

Parts (``--parts``, default all):

* ``peak``: the device's own limits, measured in this run: a large device copy (``x + 1`` over
  ``--peak-mb`` MB: read + write bytes per second) and a large float32 matmul (``--peak-matmul``
  squared: ``2 n^3`` FLOP per call). The roofline rows of the other parts are fractions of these.
* ``belief``: single-object detection updates per second (``belief.detection_update`` vmapped
  over ``--belief-batch`` objects, ``--reps`` successive updates fused in one ``fori_loop``) against
  a loop-free NumPy float64 implementation of the same equations (DESIGN section 4). The two are
  checked to agree. A second row times ``belief_soa.detection_update_soa`` (the same update with
  one ``[B]`` array per component) on the same batch, converted by ``to_soa`` before timing (the
  conversion's time is in the row's note), also checked against NumPy.
* ``entropy``: ``entropy.expected_entropy`` sample-steps per second (``S`` sequences x ``K``
  samples x ``T`` steps, open space) against a NumPy float64 implementation of the same objective
  on the same uniforms (checked to agree).
* ``planner``: latency of one active-search decision (``bnb.search`` with the episode's
  ``PlannerConfig``, a room with a wall and a door, ``--planner-beliefs`` random target beliefs)
  against brute force over all ``n^T`` sequences (``bnb.exhaustive``, same primitives and samples),
  with the share of decisions that branch and bound proved optimal.
* ``sim``: MJX simulator control steps and physics steps per second (physics, LIDAR, cameras,
  detector) for a batch of ``--sim-batch`` procedural offices against batch 1.
* ``episode``: one short batch of closed-loop episodes (``--episode-batch`` episodes of
  ``--episode-decisions`` decisions, methods cycling through ``episode.METHODS``, as a study runs
  them): simulated robot-seconds per wall second, i.e. against real time; ``--episode-baseline``
  also times batch 1 (one more compilation).

Roofline (belief, entropy, sim): bytes moved and FLOP per evaluation. Bytes: for belief and
entropy the compulsory traffic, the inputs and outputs of one evaluation (``roofline_belief``:
164 bytes per float32 detection update); for the simulator XLA's ``bytes accessed`` (its state is
re-read by many fusions; there is no simple compulsory count). FLOP: XLA's cost analysis of the
compiled program (``flops + transcendentals``; the simulator's solver loops are counted once, so
its FLOP and bytes are lower bounds). Achieved GB/s and GFLOP/s are reported as fractions of the
``peak`` part's copy bandwidth and matmul rate; the binding resource is the one whose fraction is
larger (arithmetic intensity against the measured machine balance).

``--json OUT.json`` writes the rows (``benchmark, metric, device, value, unit, baseline,
baseline_value, ratio`` plus ``compile_s`` and ``note``); ``--record`` appends a dated entry (card,
jax / jaxlib / mujoco versions, load average, the command, the table) to benchmarks/RESULTS.md;
``--curves DIR`` writes throughput curves as PNG (belief against batch; entropy against S, T and K;
the simulator against batch).

The defaults take a few minutes on a 2-core CPU, most of it compiling the episode and the
planner; the numbers that matter come from a GPU (``benchmarks/`` has the full sweeps).

This module: the runner (``run``) and its output (table, JSON, RESULTS.md entry). The parts live in
``bench_core`` (settings, rows, timing, ``peak`` and the roofline), ``bench_kernels`` (belief, entropy,
planner) and ``bench_rollout`` (sim, episode).
"""

from __future__ import annotations

import dataclasses
import datetime
import json
import math
import os
import pathlib
import time
from typing import Callable

import jax

from sb2g_jax.bench_core import _PEAK, PARTS, BenchConfig, Row, bench_peak, device_name, roofline_rows
from sb2g_jax.bench_core import _cost  # noqa: F401  (re-exported: tests use bench._cost)
from sb2g_jax.bench_kernels import (belief_batch, bench_belief, bench_entropy, bench_planner, entropy_case,
                                    numpy_detection_update, numpy_expected_entropy, roofline_belief,
                                    roofline_entropy)
from sb2g_jax.bench_rollout import bench_episode, bench_sim

RESULTS_MD = pathlib.Path(__file__).resolve().parents[1] / "benchmarks" / "RESULTS.md"


# ------------------------------------------------------------------------------------------ report

_BENCHES = {"peak": bench_peak, "belief": bench_belief, "entropy": bench_entropy, "planner": bench_planner,
            "sim": bench_sim, "episode": bench_episode}


def versions() -> str:
    """jax / jaxlib / mujoco / mujoco-mjx versions (``-`` for a package that is not installed)."""
    from importlib import metadata

    got = []
    for pkg in ("jax", "jaxlib", "mujoco", "mujoco-mjx"):
        try:
            got.append(f"{pkg} {metadata.version(pkg)}")
        except metadata.PackageNotFoundError:
            got.append(f"{pkg} -")
    return ", ".join(got)


def load_average() -> str:
    try:
        return " ".join(f"{v:.2f}" for v in os.getloadavg()) + f" on {os.cpu_count()} cores"
    except OSError:
        return "unknown"


def header() -> str:
    return (f"sb2g bench on {device_name()}, {jax.local_device_count()} device(s), {versions()}, "
            f"{datetime.datetime.now().isoformat(timespec='seconds')}, load average {load_average()}")


def _fmt(v: float) -> str:
    return "-" if v is None or not math.isfinite(v) else f"{v:.4g}"


def table(rows: list[Row]) -> str:
    """A Markdown table of the rows."""
    lines = ["| benchmark | metric | compile s | measured | baseline (same run) | ratio | notes |",
             "|---|---|---:|---:|---:|---:|---|"]
    for r in rows:
        comp = "" if not math.isfinite(r.compile_s) else f"{r.compile_s:.1f}"
        lines.append(f"| {r.benchmark} | {r.metric} | {comp} | {_fmt(r.value)} {r.unit} | {r.baseline}: "
                     f"{_fmt(r.baseline_value)} {r.unit} | {_fmt(r.ratio)}x | {r.note} |")
    return "\n".join(lines)


def write_json(rows: list[Row], path, command: str = "") -> None:
    """The rows and the run's context as JSON (``rows``: benchmark, metric, device, value, unit, ...)."""
    doc = {"device": device_name(), "versions": versions(), "load_average": load_average(),
           "date": datetime.datetime.now().isoformat(timespec="seconds"), "command": command,
           "rows": [r.to_json() for r in rows]}
    path = pathlib.Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(doc, indent=1) + "\n")


def record(rows: list[Row], command: str, path=None) -> pathlib.Path:
    """Appends a dated entry (card, versions, load average, command, table) to ``path`` (default RESULTS_MD)."""
    path = pathlib.Path(RESULTS_MD if path is None else path)
    if not path.exists():
        raise FileNotFoundError(f"no RESULTS.md at {path} (run from a source checkout, or pass the file)")
    text = (f"\n### sb2g bench — {device_name()}, {datetime.date.today().isoformat()}\n\n"
            f"Command: `{command}`; {versions()}; load average {load_average()}.\n\n{table(rows)}\n")
    with open(path, "a") as f:
        f.write(text)
    return path


def run(cfg: BenchConfig = BenchConfig(), out: Callable[[str], None] = print) -> list[Row]:
    """Runs the selected parts (``peak`` first, so the roofline rows have ceilings), printing a
    progress line per part, then the header and the table."""
    cfg.validate()
    _PEAK.clear()
    out(header())
    rows = []
    dev = device_name()
    for part in PARTS:
        if part in cfg.parts:
            t0 = time.perf_counter()
            got = [dataclasses.replace(r, device=dev) for r in _BENCHES[part](cfg)]
            rows += got
            out(f"  {part}: done in {time.perf_counter() - t0:.1f} s")
    out("")
    out(table(rows))
    out("ratio: times better than the baseline measured in this run (rates: value / baseline; latencies: "
        "baseline / value; the episode without --episode-baseline: against real time); roofline rows: the "
        "fraction of the measured peak, the binding resource marked")
    return rows


__all__ = ["PARTS", "BenchConfig", "Row", "run", "table", "header", "write_json", "record", "versions",
           "bench_peak", "bench_belief", "bench_entropy", "bench_planner", "bench_sim", "bench_episode",
           "roofline_rows", "roofline_belief", "roofline_entropy", "numpy_detection_update",
           "numpy_expected_entropy", "belief_batch", "entropy_case"]
