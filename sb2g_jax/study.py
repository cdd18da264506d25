"""Monte Carlo studies: methods x worlds x seeds x duration, as batches of vmapped episodes (issue 6, part 1).

A study (``StudySpec``) runs ``episodes`` episodes per method. Episode ``i`` (the same for every
method) runs in world ``worlds[i % len(worlds)]``: ``"office"`` is the procedural office generated
with key ``fold_in(PRNGKey(seed), i)``, any other string is a ROS map_server YAML path whose
objects are placed with that same key (``world.from_ros_map``). The episode key is
``fold_in(PRNGKey(seed + 1), i)``. Every world of the study is built once and stacked
(``stack_worlds``, i.e. padded to one common shape) before the first batch, so one compiled
``jit(vmap(run_episode))`` of fixed batch size serves every batch and every method (methods differ
only by traced ``MethodFlags``); the last batch is padded by repeating its first episode and the
padding is dropped. Episodes are independent, so results do not depend on the batch size, on
interruptions or on the number of devices (up to XLA's float reassociation).

``run_study(spec, out_dir)`` writes::

  out_dir/spec.json          the spec (plus the EpisodeConfig repr); a rerun must match it
  out_dir/checkpoints/step_N orbax checkpoint after N batches: all results so far + next batch index
  out_dir/summary.json       per method: inspected_mean, inspected_ci95, time_to_all_mean, path_length_mean,
                             false_inspections_mean, failures_mean, episodes
  out_dir/episodes.csv       one row per method x episode
  out_dir/timeseries.npz     "time" [D] (s, the decision times) and per method "<method>/<series>_mean",
                             "_lo", "_hi" [D] for series inspected, closest_sum, path_length

Choices (DESIGN.md is silent): the 95% intervals are normal-approximation intervals of the mean over
episodes (mean +- 1.96 sd / sqrt(n), sd with ddof=1; NaN/null for n = 1) — the same as
``benchmarks/study_methods.py``; ``time_to_all_mean`` is the mean over the episodes that inspected every
object of interest (null if none did); ``failures`` is 1 for an episode that ended in a failed climb.

Sharding: the episode axis of each batch is split over a 1-D ``Mesh`` of all local devices
(``NamedSharding(P('episodes'))``); ``batch_size`` must be a multiple of the local device count.
``maybe_initialize_distributed()`` calls ``jax.distributed.initialize`` when ``SB2G_COORDINATOR``,
``SB2G_NUM_PROCESSES`` and ``SB2G_PROCESS_ID`` are set; ``run_study`` itself still shards over local
devices only (each process would run the whole study: splitting work across processes is not done yet).

Resume: on start, if ``out_dir/spec.json`` exists and equals the requested spec, the study continues
from the latest complete checkpoint (orbax writes a step to a temporary directory and renames it,
so a process killed mid-write leaves the previous step); if it differs, ``ValueError`` and nothing
in ``out_dir`` is touched.
"""

from __future__ import annotations

import csv
import dataclasses
import functools
import json
import math
import os
import pathlib
import time
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np
import orbax.checkpoint as ocp
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P

from sb2g_jax import episode as ep
from sb2g_jax import world as wd

OFFICE = "office"
EPISODE_AXIS = "episodes"
SERIES = ("inspected", "closest_sum", "path_length")  # per-decision series kept per episode
SCALARS = ("inspected", "objects", "time_to_all", "path_length", "false_inspections", "failures")


@dataclasses.dataclass(frozen=True)
class StudySpec:
    """What a study runs. JSON-serialisable (``to_json`` / ``from_json``)."""

    methods: tuple = ep.METHODS  # method names (episode.METHODS)
    worlds: tuple = (OFFICE,)  # "office" or ROS map yaml paths; episode i uses worlds[i % len(worlds)]
    episodes: int = 20  # episodes per method
    duration: float = 700.0  # s per episode
    seed: int = 0
    batch_size: int = 20  # episodes per vmapped batch

    def __post_init__(self):
        object.__setattr__(self, "methods", tuple(self.methods))
        object.__setattr__(self, "worlds", tuple(str(w) for w in self.worlds))

    def validate(self) -> "StudySpec":
        """Raises ``ValueError`` naming the field when a setting is invalid."""
        if not self.methods:
            raise ValueError("StudySpec.methods must name at least one method")
        for m in self.methods:
            if m not in ep.METHODS:
                raise ValueError(f"StudySpec.methods: {m!r} is not one of {ep.METHODS}")
        if len(set(self.methods)) != len(self.methods):
            raise ValueError(f"StudySpec.methods has duplicates: {self.methods}")
        if not self.worlds:
            raise ValueError("StudySpec.worlds must name at least one world")
        for w in self.worlds:
            if w != OFFICE and not (w.endswith((".yaml", ".yml")) and pathlib.Path(w).is_file()):
                raise ValueError(f"StudySpec.worlds: {w!r} is neither 'office' nor an existing map yaml")
        if not isinstance(self.episodes, int) or self.episodes < 1:
            raise ValueError(f"StudySpec.episodes must be an int >= 1, got {self.episodes!r}")
        if not (isinstance(self.duration, (int, float)) and self.duration > 0):
            raise ValueError(f"StudySpec.duration must be > 0 seconds, got {self.duration!r}")
        if not isinstance(self.seed, int) or self.seed < 0:
            raise ValueError(f"StudySpec.seed must be an int >= 0, got {self.seed!r}")
        if not isinstance(self.batch_size, int) or self.batch_size < 1:
            raise ValueError(f"StudySpec.batch_size must be an int >= 1, got {self.batch_size!r}")
        n = jax.local_device_count()
        if self.batch_size % n:
            raise ValueError(f"StudySpec.batch_size ({self.batch_size}) must be a multiple of the local "
                             f"device count ({n})")
        return self

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        return {**d, "methods": list(self.methods), "worlds": list(self.worlds), "duration": float(self.duration)}

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), indent=2, sort_keys=True)

    @classmethod
    def from_json(cls, text: str) -> "StudySpec":
        return cls(**json.loads(text))

    @property
    def num_batches(self) -> int:
        return -(-self.episodes // self.batch_size)


def maybe_initialize_distributed() -> bool:
    """Calls ``jax.distributed.initialize`` from ``SB2G_COORDINATOR`` / ``SB2G_NUM_PROCESSES`` /
    ``SB2G_PROCESS_ID`` when all three are set; returns whether it did."""
    env = {k: os.environ.get(k) for k in ("SB2G_COORDINATOR", "SB2G_NUM_PROCESSES", "SB2G_PROCESS_ID")}
    if not all(env.values()):
        return False
    jax.distributed.initialize(coordinator_address=env["SB2G_COORDINATOR"],
                               num_processes=int(env["SB2G_NUM_PROCESSES"]), process_id=int(env["SB2G_PROCESS_ID"]))
    return True


def study_worlds(spec: StudySpec):
    """The stacked ``World`` of every episode of the study (leading axis ``episodes``)."""
    base = jax.random.PRNGKey(spec.seed)
    out = []
    for i in range(spec.episodes):
        name = spec.worlds[i % len(spec.worlds)]
        k = jax.random.fold_in(base, i)
        out.append(wd.office(k) if name == OFFICE else wd.from_ros_map(name, k))
    return wd.stack_worlds(out)


def episode_keys(spec: StudySpec):
    """``[episodes, 2]`` episode keys: ``fold_in(PRNGKey(seed + 1), i)``."""
    base = jax.random.PRNGKey(spec.seed + 1)
    return jax.vmap(lambda i: jax.random.fold_in(base, i))(jnp.arange(spec.episodes))


def _reduce(final, trace, worlds) -> dict:
    """Per-episode summaries and series of one batch, as numpy (inside jit)."""
    interest = jax.vmap(ep.interest_mask)(worlds)
    m = final.metrics
    count = jnp.sum(m.inspected & interest, -1)
    total = jnp.sum(interest, -1)
    t_all = jnp.max(jnp.where(interest, m.inspect_time, -jnp.inf), -1)
    return {
        "inspected": count.astype(jnp.float32), "objects": total.astype(jnp.float32),
        "time_to_all": jnp.where(count == total, t_all, jnp.nan).astype(jnp.float32),
        "path_length": m.path_length.astype(jnp.float32),
        "false_inspections": m.false_inspections.astype(jnp.float32),
        "failures": m.failed.astype(jnp.float32),
        "series_inspected": trace.inspected.astype(jnp.float32),
        "series_closest_sum": trace.closest_sum.astype(jnp.float32),
        "series_path_length": trace.path_length.astype(jnp.float32),
        "series_time": trace.time.astype(jnp.float32),
    }


@functools.lru_cache(maxsize=8)
def _compiled(config: ep.EpisodeConfig):
    """One jitted batch function per EpisodeConfig, reused across batches, methods and studies."""
    def batch(worlds, keys, flags):
        final, trace = jax.vmap(lambda w, k: ep.run_episode(w, k, flags, config=config))(worlds, keys)
        return _reduce(final, trace, worlds)
    return jax.jit(batch)


def _empty_results(spec: StudySpec, num_decisions: int) -> dict:
    e, d = spec.episodes, num_decisions
    one = {k: np.zeros((e,), np.float32) for k in SCALARS}
    one.update({f"series_{k}": np.zeros((e, d), np.float32) for k in (*SERIES, "time")})
    return {m: {k: v.copy() for k, v in one.items()} for m in spec.methods}


def _spec_record(spec: StudySpec, config: ep.EpisodeConfig) -> dict:
    return {"spec": spec.to_dict(), "episode_config": repr(config)}


def _ci(x: np.ndarray) -> float:
    return float(1.96 * x.std(ddof=1) / math.sqrt(len(x))) if len(x) > 1 else float("nan")


def _json_num(v: float):
    return None if v is None or not math.isfinite(v) else float(v)


def summarize(results: dict) -> dict:
    """Per-method summary (summary.json) from the per-episode results."""
    out = {}
    for m, r in results.items():
        tta = r["time_to_all"][np.isfinite(r["time_to_all"])]
        out[m] = {
            "inspected_mean": _json_num(float(r["inspected"].mean())),
            "inspected_ci95": _json_num(_ci(r["inspected"].astype(np.float64))),
            "objects_mean": _json_num(float(r["objects"].mean())),
            "time_to_all_mean": _json_num(float(tta.mean())) if len(tta) else None,
            "all_inspected": int(len(tta)),
            "path_length_mean": _json_num(float(r["path_length"].mean())),
            "false_inspections_mean": _json_num(float(r["false_inspections"].mean())),
            "failures_mean": _json_num(float(r["failures"].mean())),
            "episodes": int(len(r["inspected"])),
        }
    return out


def timeseries(results: dict) -> dict:
    """Arrays of timeseries.npz: the time axis and, per method and series, mean and 95% interval."""
    first = next(iter(results.values()))
    out = {"time": np.asarray(first["series_time"][0], np.float64)}
    for m, r in results.items():
        for s in SERIES:
            x = np.asarray(r[f"series_{s}"], np.float64)
            mean = x.mean(0)
            half = 1.96 * x.std(0, ddof=1) / math.sqrt(len(x)) if len(x) > 1 else np.full_like(mean, np.nan)
            out[f"{m}/{s}_mean"], out[f"{m}/{s}_lo"], out[f"{m}/{s}_hi"] = mean, mean - half, mean + half
    return out


def _write_outputs(out: pathlib.Path, spec: StudySpec, results: dict) -> dict:
    summary = summarize(results)
    (out / "summary.json").write_text(json.dumps(summary, indent=2, sort_keys=True))
    with open(out / "episodes.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["method", "episode", "world", *SCALARS])
        for m, r in results.items():
            for i in range(spec.episodes):
                vals = [("" if not math.isfinite(float(r[k][i])) else repr(float(r[k][i]))) for k in SCALARS]
                w.writerow([m, i, spec.worlds[i % len(spec.worlds)], *vals])
    np.savez(out / "timeseries.npz", **timeseries(results))
    return summary


def run_study(spec: StudySpec, out_dir, *, progress: Callable[[str], None] | None = print,
              config: ep.EpisodeConfig | None = None) -> dict:
    """Runs (or resumes) a study and writes its outputs to ``out_dir``; returns the summary dict.

    Args:
      spec: the study.
      out_dir: output folder (created). If it holds a spec.json, it must equal this study's.
      progress: called with one line per batch (``None`` for silence).
      config: episode settings other than the duration (default ``EpisodeConfig()``);
        ``spec.duration`` replaces its duration.
    """
    spec.validate()
    config = dataclasses.replace(config or ep.EpisodeConfig(), duration=float(spec.duration)).validate()
    out = pathlib.Path(out_dir)
    record = _spec_record(spec, config)
    spec_path = out / "spec.json"
    if spec_path.exists():
        old = json.loads(spec_path.read_text())
        if old != record:
            raise ValueError(f"{out} holds a different study (spec.json differs from the requested spec): "
                             f"{old} != {record}; use another out_dir")
    else:
        out.mkdir(parents=True, exist_ok=True)
        spec_path.write_text(json.dumps(record, indent=2, sort_keys=True))
    say = progress or (lambda _: None)

    results = _empty_results(spec, config.num_decisions)
    template = {"next_batch": np.zeros((), np.int64), "results": results}
    options = ocp.CheckpointManagerOptions(max_to_keep=2, step_prefix="step", enable_async_checkpointing=False,
                                           create=True)
    mngr = ocp.CheckpointManager((out / "checkpoints").resolve(), options=options)
    start = 0
    latest = mngr.latest_step()
    if latest is not None:
        restored = mngr.restore(latest, args=ocp.args.StandardRestore(template))
        start = int(restored["next_batch"])
        results = {m: jax.tree.map(np.asarray, restored["results"][m]) for m in spec.methods}  # spec order
        say(f"resuming {out} at batch {start} (checkpoint step {latest})")

    nb, bs = spec.num_batches, spec.batch_size
    total = nb * len(spec.methods)
    if start < total:
        worlds = study_worlds(spec)
        keys = episode_keys(spec)
        mesh = Mesh(np.array(jax.local_devices()), (EPISODE_AXIS,))
        sharding = NamedSharding(mesh, P(EPISODE_AXIS))
        fn = _compiled(config)
        t0, done_here = time.perf_counter(), 0
        for step in range(start, total):
            m, b = spec.methods[step // nb], step % nb
            lo, hi = b * bs, min((b + 1) * bs, spec.episodes)
            idx = np.concatenate([np.arange(lo, hi), np.full(bs - (hi - lo), lo)])  # pad by repetition
            w_b = jax.device_put(jax.tree.map(lambda a: a[idx], worlds), sharding)
            k_b = jax.device_put(keys[idx], sharding)
            r = jax.device_get(fn(w_b, k_b, ep.method_flags(m)))
            for k, v in r.items():
                results[m][k][lo:hi] = np.asarray(v)[: hi - lo]
            mngr.save(step + 1, args=ocp.args.StandardSave({"next_batch": np.asarray(step + 1, np.int64),
                                                            "results": results}))
            mngr.wait_until_finished()
            done_here += 1
            wall = time.perf_counter() - t0
            eta = wall / done_here * (total - step - 1)
            say(f"{m}: episodes {hi}/{spec.episodes} (batch {step + 1}/{total}), "
                f"{(hi - lo) * spec.duration:.0f} simulated s in this batch, wall {wall:.1f} s, ETA {eta:.0f} s")
    mngr.close()
    summary = _write_outputs(out, spec, results)
    say(f"study done: {out / 'summary.json'}")
    return summary


__all__ = ["StudySpec", "run_study", "maybe_initialize_distributed", "study_worlds", "episode_keys", "summarize",
           "timeseries"]
