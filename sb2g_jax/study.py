"""Monte Carlo studies: methods x worlds x seeds x duration, as batches of vmapped episodes (issue 6).

A study (``StudySpec``) runs ``episodes`` episodes per method. Episode ``i`` (the same for every
method) runs in world ``worlds[i % len(worlds)]``: ``"office"`` is the procedural office generated
with key ``fold_in(PRNGKey(seed), i)``, any other string is a ROS map_server YAML path whose
objects are placed with that same key (``world.from_ros_map``). The episode key is
``fold_in(PRNGKey(seed + 1), i)``. Every world of the study is built once and stacked
(``stack_worlds``, i.e. padded to one common shape) before the first batch, so one compiled program
of fixed batch size serves every batch and every method (methods differ only by traced
``MethodFlags``, given per episode, so with ``mix_methods`` one batch may hold several methods); the
last batch is padded by repeating its first episode and the padding is dropped. Episodes are
independent, so results do not depend on the batch size, on the mixing, on interruptions or on the
number of devices (up to XLA's float reassociation).

A batch runs in chunks (``run_batch``): ``init_episode``, then a host loop over compiled calls of
``vmap(scan(decide))`` over about ``CHUNK_DECISIONS`` decisions each (the last chunk masks the
decisions past the episode's end), which is exactly ``vmap(run_episode)`` cut into pieces; between
chunks a progress line (bar, episodes, simulated seconds, wall time, ETA) goes to stderr.

``run_study(spec, out_dir)`` writes::

  out_dir/spec.json          the spec (plus the EpisodeConfig repr); a rerun must match it
  out_dir/checkpoints/step_N orbax checkpoint after N batches: all results so far + next batch index
  out_dir/summary.json       per method: inspected_mean, inspected_ci95, time_to_all_mean, path_length_mean,
                             false_inspections_mean, failures_mean, episodes
  out_dir/episodes.csv       one row per method x episode
  out_dir/timeseries.npz     "time" [D] (s, the decision times) and per method "<method>/<series>_mean",
                             "_lo", "_hi" [D] for series inspected, closest_sum, path_length
  out_dir/details.npz        per object and the paths of the first episodes (for the figures, ``plots``):
      "methods" [M], "nodes" [7] (episode.NODES), "classes" [4] (config.CLASS_NAMES), "time" [D];
      "obj_class" [E, O] int32, "obj_interest" [E, O] bool (episode.interest_mask) per episode and
      object slot; per method "<method>/inspect_time" [E, O] (s) and "<method>/inspect_path" [E, O]
      (m travelled) when each object was inspected (inf: never), "<method>/pose" [K, D, 4] (true pose
      after each decision) and "<method>/node" [K, D] (index into "nodes") of episodes 0..K-1,
      K = min(TRACED_EPISODES, episodes) = 2 at most; the floor plans of those K episodes:
      "world/occupancy" [K, F, H, W] int8 (0 free, 1 occupied), "world/floor_mask" [K, F],
      "world/resolution" [K], "world/origin" [K, 2], "world/floor_height" [K], "world/start_pose" [K, 4],
      "world/obj_pos" [K, O, 3], "world/obj_class" [K, O], "world/obj_floor" [K, O],
      "world/obj_mask" [K, O], "world/stair_top" [K, O, 4] (a staircase's top landing), "world/name" [K].

``load_results(out_dir)`` returns the per-episode results of the latest checkpoint: per method the
scalars ``SCALARS`` [E], "series_<s>" [E, D] for ``SERIES`` and "time", "inspect_time",
"inspect_path", "obj_class", "obj_interest" [E, O], "trace_pose" [K, D, 4], "trace_node" [K, D].

Choices (DESIGN.md is silent): the 95% intervals are normal-approximation intervals of the mean over
episodes (mean +- 1.96 sd / sqrt(n), sd with ddof=1; NaN/null for n = 1) — the same as
``benchmarks/study_methods.py``; ``time_to_all_mean`` is the mean over the episodes that inspected every
object of interest (null if none did); ``failures`` is 1 for an episode that ended in a failed climb.
Only ``TRACED_EPISODES`` episodes per method keep their path, so a study of thousands of episodes
stays small on disk.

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
import sys
import time
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np
import orbax.checkpoint as ocp
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P

from sb2g_jax import episode as ep
from sb2g_jax.config import CLASS_NAMES, OTHER
from sb2g_jax import world as wd

OFFICE = "office"
EPISODE_AXIS = "episodes"
SERIES = ("inspected", "closest_sum", "path_length")  # per-decision series kept per episode
SCALARS = ("inspected", "objects", "time_to_all", "path_length", "false_inspections", "failures")
TRACED_EPISODES = 2  # episodes 0 .. TRACED_EPISODES - 1 of each method keep their path (details.npz)
CHUNK_DECISIONS = 50  # decisions per compiled call of a batch (progress is reported between calls)
RESULT_KEYS = (*SCALARS, *(f"series_{k}" for k in (*SERIES, "time")), "inspect_time", "inspect_path", "obj_class",
               "obj_interest", "trace_pose", "trace_node")  # per-method arrays of the results (checkpoints)
TRACE_FIELDS = ("time", "pose", "node", "inspected", "closest_sum", "path_length")  # Trace fields kept


@dataclasses.dataclass(frozen=True)
class StudySpec:
    """What a study runs. JSON-serialisable (``to_json`` / ``from_json``)."""

    methods: tuple = ep.METHODS  # method names (episode.METHODS)
    worlds: tuple = (OFFICE,)  # "office" or ROS map yaml paths; episode i uses worlds[i % len(worlds)]
    episodes: int = 20  # episodes per method
    duration: float = 700.0  # s per episode
    seed: int = 0
    batch_size: int = 20  # episodes per vmapped batch
    mix_methods: bool = False  # a batch may hold episodes of several methods (one vmapped call for all)
    floors: int | None = None  # floors of every world (None: the office's 2, a map's 1; world.build_world)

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
            plans = w.split("+")
            if w != OFFICE and not all(p.endswith((".yaml", ".yml")) and pathlib.Path(p).is_file() for p in plans):
                raise ValueError(f"StudySpec.worlds: {w!r} is neither 'office' nor an existing map yaml "
                                 "(or several joined by '+', one per floor)")
            if len(plans) > 1 and self.floors is not None and self.floors != len(plans):
                raise ValueError(f"StudySpec.floors ({self.floors}) differs from the {len(plans)} floor plans of {w!r}")
        if self.floors is not None and (isinstance(self.floors, bool) or not isinstance(self.floors, int)
                                        or self.floors < 1):
            raise ValueError(f"StudySpec.floors must be an int >= 1 or None, got {self.floors!r}")
        if not isinstance(self.episodes, int) or self.episodes < 1:
            raise ValueError(f"StudySpec.episodes must be an int >= 1, got {self.episodes!r}")
        if not (isinstance(self.duration, (int, float)) and self.duration > 0):
            raise ValueError(f"StudySpec.duration must be > 0 seconds, got {self.duration!r}")
        if not isinstance(self.seed, int) or self.seed < 0:
            raise ValueError(f"StudySpec.seed must be an int >= 0, got {self.seed!r}")
        if not isinstance(self.batch_size, int) or self.batch_size < 1:
            raise ValueError(f"StudySpec.batch_size must be an int >= 1, got {self.batch_size!r}")
        if not isinstance(self.mix_methods, bool):
            raise ValueError(f"StudySpec.mix_methods must be a bool, got {self.mix_methods!r}")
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
        """Batches per method when methods are not mixed."""
        return -(-self.episodes // self.batch_size)

    def batches(self) -> list[list[tuple[str, int]]]:
        """The study's work, in order: batches of ``(method, episode)`` pairs (at most ``batch_size`` each).

        Without ``mix_methods``: method by method, episodes in order, ``num_batches`` per method.
        With it: every (method, episode) pair, episode by episode (all methods of episode 0 first),
        cut into batches of ``batch_size``.
        """
        bs = self.batch_size
        if not self.mix_methods:
            return [[(m, i) for i in range(b * bs, min((b + 1) * bs, self.episodes))]
                    for m in self.methods for b in range(self.num_batches)]
        pairs = [(m, i) for i in range(self.episodes) for m in self.methods]
        return [pairs[lo: lo + bs] for lo in range(0, len(pairs), bs)]


def maybe_initialize_distributed() -> bool:
    """Calls ``jax.distributed.initialize`` from ``SB2G_COORDINATOR`` / ``SB2G_NUM_PROCESSES`` /
    ``SB2G_PROCESS_ID`` when all three are set; returns whether it did."""
    env = {k: os.environ.get(k) for k in ("SB2G_COORDINATOR", "SB2G_NUM_PROCESSES", "SB2G_PROCESS_ID")}
    if not all(env.values()):
        return False
    jax.distributed.initialize(coordinator_address=env["SB2G_COORDINATOR"],
                               num_processes=int(env["SB2G_NUM_PROCESSES"]), process_id=int(env["SB2G_PROCESS_ID"]))
    return True


def _episode_world(spec: StudySpec, i: int):
    name = spec.worlds[i % len(spec.worlds)]
    k = jax.random.fold_in(jax.random.PRNGKey(spec.seed), i)
    return wd.build_world(name, k, floors=spec.floors)


def study_worlds(spec: StudySpec, episodes=None):
    """The stacked ``World`` of the study's episodes (all by default, else those listed; leading axis
    ``episodes``), padded to one common shape."""
    return wd.stack_worlds([_episode_world(spec, i) for i in (range(spec.episodes) if episodes is None else episodes)])


def episode_keys(spec: StudySpec):
    """``[episodes, 2]`` episode keys: ``fold_in(PRNGKey(seed + 1), i)``."""
    base = jax.random.PRNGKey(spec.seed + 1)
    return jax.vmap(lambda i: jax.random.fold_in(base, i))(jnp.arange(spec.episodes))


def batch_sharding() -> NamedSharding:
    """The sharding of a batch: its leading (episode) axis split over all local devices."""
    return NamedSharding(Mesh(np.array(jax.local_devices()), (EPISODE_AXIS,)), P(EPISODE_AXIS))


def batch_put(tree):
    """``tree`` on the local devices, split along its leading (episode) axis (``batch_sharding``)."""
    return jax.device_put(tree, batch_sharding())


def stack_flags(methods) -> ep.MethodFlags:
    """``MethodFlags`` with a leading batch axis: one method name per episode of a batch."""
    flags = [ep.method_flags(m) for m in methods]
    return jax.tree.map(lambda *xs: jnp.stack(xs), *flags)


def chunking(num_decisions: int, chunk: int = CHUNK_DECISIONS) -> tuple[int, int]:
    """``(length, count)``: an episode of ``num_decisions`` runs as ``count`` chunks of ``length`` decisions
    (the last one masked where ``count * length > num_decisions``); lengths are as even as possible."""
    if chunk < 1:
        raise ValueError(f"chunk must be >= 1 decisions, got {chunk}")
    count = max(1, -(-num_decisions // chunk))
    return -(-num_decisions // count), count


@functools.lru_cache(maxsize=8)
def _programs(config: ep.EpisodeConfig, length: int):
    """The jitted ``(init, chunk)`` batch functions of one EpisodeConfig and chunk length.

    Neither reads ``config.duration`` (only ``num_decisions`` does, and the host loop of ``run_batch``
    handles that), so callers pass a config whose duration is normalised: studies of any duration then
    share one compilation per (settings, batch shape, chunk length).
    """
    def flag_axis(flags):
        # Flags of one method for the whole batch come unbatched (see ``run_batch``).
        return 0 if jnp.ndim(flags.search) else None

    def init(worlds, keys, flags):
        states = jax.vmap(lambda w, k, f: ep.init_episode(w, k, f, config),
                          in_axes=(0, 0, flag_axis(flags)))(worlds, keys, flags)
        # Strong types (init_episode has weakly typed constants; the chunk's outputs are strong), so
        # that the first and the later chunks hit one compilation.
        return jax.tree.map(lambda x: jax.lax.convert_element_type(x, x.dtype), states)

    def chunk(worlds, states, flags, valid):
        def one(world, state, f):
            def body(s, i):
                new, rec = ep.decide(world, s, flags=f, config=config)
                # Decisions past the episode's end (the last chunk's padding) leave the state as it is.
                s = jax.tree.map(lambda a, b: jnp.where(i < valid, a, b), new, s)
                return s, {k: getattr(rec, k) for k in TRACE_FIELDS}
            return jax.lax.scan(body, state, jnp.arange(length))
        return jax.vmap(one, in_axes=(0, 0, flag_axis(flags)))(worlds, states, flags)

    return jax.jit(init), jax.jit(chunk)


def run_batch(config: ep.EpisodeConfig, worlds, keys, flags: ep.MethodFlags, *, chunk: int = CHUNK_DECISIONS,
              on_chunk: Callable[[int, int], None] | None = None):
    """Runs a batch of episodes in chunks of decisions; returns ``(final Metrics, trace)`` as numpy.

    Equal to ``jax.vmap(run_episode)(worlds, keys, flags)`` (the same ``init_episode`` and ``decide``
    calls in the same order), but as a host loop over compiled chunks of about ``chunk`` decisions,
    so that progress can be reported between them.

    Args:
      config: episode settings; ``config.num_decisions`` decisions are run.
      worlds: a stacked ``World`` ``[B, ...]`` (may be sharded along the batch axis).
      keys: ``[B, 2]`` episode keys (consumed).
      flags: ``MethodFlags`` with leading axis ``B`` (``stack_flags``): methods may differ per episode;
        or one method's unbatched ``method_flags(m)`` for all ``B`` episodes (the same results, and
        work only some methods need, such as the search planner, is then skipped by the others).
      chunk: decisions per compiled call (the chunk length is ``chunking(num_decisions, chunk)[0]``).
      on_chunk: called as ``on_chunk(decisions_done, num_decisions)`` after each chunk.

    Returns:
      ``Metrics`` of the final states (numpy, leading axis ``B``) and a dict of the per-decision
      ``Trace`` fields ``TRACE_FIELDS``, each ``[B, D, ...]`` numpy.
    """
    total = config.num_decisions
    length, count = chunking(total, chunk)
    init, step = _programs(dataclasses.replace(config, duration=1.0), length)
    # Every chunk gets its state with the batch's sharding (that of ``keys``), so that the one
    # compiled chunk program serves them all (a jit is specialised on its inputs' shardings).
    place = functools.partial(jax.device_put, device=keys.sharding) if isinstance(keys, jax.Array) else (
        lambda tree: tree)
    states = place(init(worlds, keys, flags))
    parts = []
    for c in range(count):
        valid = min(length, total - c * length)
        states, rec = step(worlds, states, flags, jnp.int32(valid))
        states = place(states)
        parts.append({k: np.asarray(v)[:, :valid] for k, v in jax.device_get(rec).items()})
        if on_chunk is not None:
            on_chunk(c * length + valid, total)
    trace = {k: np.concatenate([p[k] for p in parts], axis=1) for k in TRACE_FIELDS}
    return jax.device_get(states.metrics), trace


def _reduce(metrics, trace: dict, interest: np.ndarray, obj_class: np.ndarray) -> dict:
    """Per-episode results of one batch (numpy): scalars, series and per-object inspection records."""
    inspected = np.asarray(metrics.inspected)
    count = np.sum(inspected & interest, -1)
    total = np.sum(interest, -1)
    t_all = np.max(np.where(interest, metrics.inspect_time, -np.inf), -1)
    return {
        "inspected": count.astype(np.float32), "objects": total.astype(np.float32),
        "time_to_all": np.where(count == total, t_all, np.nan).astype(np.float32),
        "path_length": np.asarray(metrics.path_length, np.float32),
        "false_inspections": np.asarray(metrics.false_inspections, np.float32),
        "failures": np.asarray(metrics.failed, np.float32),
        "series_inspected": trace["inspected"].astype(np.float32),
        "series_closest_sum": trace["closest_sum"].astype(np.float32),
        "series_path_length": trace["path_length"].astype(np.float32),
        "series_time": trace["time"].astype(np.float32),
        "inspect_time": np.asarray(metrics.inspect_time, np.float32),
        "inspect_path": np.asarray(metrics.inspect_path, np.float32),
        "obj_class": obj_class.astype(np.int32), "obj_interest": interest.astype(bool),
    }


def _empty_results(spec: StudySpec, num_decisions: int, num_objects: int) -> dict:
    e, d, o, k = spec.episodes, num_decisions, num_objects, min(TRACED_EPISODES, spec.episodes)
    one = {key: np.zeros((e,), np.float32) for key in SCALARS}
    one.update({f"series_{key}": np.zeros((e, d), np.float32) for key in (*SERIES, "time")})
    one.update({"inspect_time": np.full((e, o), np.inf, np.float32), "inspect_path": np.full((e, o), np.inf, np.float32),
                "obj_class": np.zeros((e, o), np.int32), "obj_interest": np.zeros((e, o), bool),
                "trace_pose": np.zeros((k, d, 4), np.float32), "trace_node": np.zeros((k, d), np.int32)})
    return {m: {key: v.copy() for key, v in one.items()} for m in spec.methods}


def _spec_record(spec: StudySpec, config: ep.EpisodeConfig) -> dict:
    return {"spec": spec.to_dict(), "episode_config": repr(config)}


def _same_record(old: dict, new: dict) -> bool:
    """Whether a spec.json record describes the requested study (fields added later take their defaults)."""
    try:
        spec = StudySpec(**old["spec"])
    except (KeyError, TypeError):
        return False
    return spec.to_dict() == new["spec"] and old.get("episode_config") == new["episode_config"]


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


def details(spec: StudySpec, results: dict) -> dict:
    """Arrays of details.npz: per-object inspection records of every episode, and the paths and floor
    plans of the first ``TRACED_EPISODES`` episodes (see the module docstring for the keys)."""
    first = next(iter(results.values()))
    k = min(TRACED_EPISODES, spec.episodes)
    num_objects = first["obj_class"].shape[1]
    out = {"methods": np.array(spec.methods), "nodes": np.array(ep.NODES), "classes": np.array(CLASS_NAMES),
           "time": np.asarray(first["series_time"][0], np.float64), "obj_class": first["obj_class"],
           "obj_interest": first["obj_interest"]}
    for m, r in results.items():
        out[f"{m}/inspect_time"], out[f"{m}/inspect_path"] = r["inspect_time"], r["inspect_path"]
        out[f"{m}/pose"], out[f"{m}/node"] = r["trace_pose"], r["trace_node"]
    w = jax.tree.map(np.asarray, study_worlds(spec, range(k)))
    pad = num_objects - w.obj_mask.shape[1]  # the study's worlds may have more slots than these k

    def slots(a, fill=0):
        return np.pad(a, [(0, 0), (0, pad)] + [(0, 0)] * (a.ndim - 2), constant_values=fill)

    out.update({"world/name": np.array([spec.worlds[i % len(spec.worlds)] for i in range(k)]),
                "world/occupancy": w.occupancy, "world/floor_mask": w.floor_mask, "world/resolution": w.resolution,
                "world/origin": w.origin, "world/floor_height": w.floor_height, "world/start_pose": w.start_pose,
                "world/obj_pos": slots(w.obj_pos), "world/obj_class": slots(w.obj_class, OTHER),
                "world/obj_floor": slots(w.obj_floor), "world/obj_mask": slots(w.obj_mask, False),
                "world/stair_top": slots(w.stair_top)})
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
    np.savez(out / "details.npz", **details(spec, results))
    return summary


class ProgressLine:
    """A live progress line on a stream (stderr by default): rewritten in place with ``\\r`` on a
    terminal, one plain line per update otherwise (logs, pipes)."""

    def __init__(self, stream=None):
        self.stream = sys.stderr if stream is None else stream
        self.tty = bool(getattr(self.stream, "isatty", lambda: False)())
        self._width = 0

    def __call__(self, text: str, *, done: bool = False):
        if self.tty:
            self.stream.write("\r" + text.ljust(self._width) + ("\n" if done else ""))
            self._width = 0 if done else len(text)
        else:
            self.stream.write(text + "\n")
        self.stream.flush()


def _bar(fraction: float, width: int = 20) -> str:
    n = int(round(max(0.0, min(1.0, fraction)) * width))
    return "[" + "#" * n + "." * (width - n) + "]"


def _clock(seconds: float) -> str:
    if not math.isfinite(seconds):
        return "?"
    seconds = int(round(seconds))
    return f"{seconds // 3600}h{seconds % 3600 // 60:02d}m" if seconds >= 3600 else (
        f"{seconds // 60}m{seconds % 60:02d}s" if seconds >= 60 else f"{seconds}s")


def _batch_label(items) -> str:
    methods = list(dict.fromkeys(m for m, _ in items))
    eps = sorted({i for _, i in items})
    span = f"{eps[0]}" if len(eps) == 1 else f"{eps[0]}-{eps[-1]}"
    return f"{'+'.join(methods)} episodes {span}"


def load_results(out_dir) -> dict:
    """The per-episode results of a study folder (its latest checkpoint): ``{method: {name: array}}``
    with the names of the module docstring's results; raises ``ValueError`` when there is none."""
    out = pathlib.Path(out_dir)
    spec_path = out / "spec.json"
    if not spec_path.is_file():
        raise ValueError(f"{out} is not a study folder (no spec.json)")
    spec = StudySpec(**json.loads(spec_path.read_text())["spec"])
    options = ocp.CheckpointManagerOptions(step_prefix="step", enable_async_checkpointing=False, create=False)
    mngr = ocp.CheckpointManager((out / "checkpoints").resolve(), options=options)
    latest = mngr.latest_step()
    if latest is None:
        raise ValueError(f"{out} has no checkpoint yet")
    restored = mngr.restore(latest, args=ocp.args.StandardRestore())
    mngr.close()
    return {m: jax.tree.map(np.asarray, restored["results"][m]) for m in spec.methods}


def run_study(spec: StudySpec, out_dir, *, progress: Callable[[str], None] | None = print,
              config: ep.EpisodeConfig | None = None, live: Callable[..., None] | None = None,
              chunk: int = CHUNK_DECISIONS) -> dict:
    """Runs (or resumes) a study and writes its outputs to ``out_dir``; returns the summary dict.

    Args:
      spec: the study.
      out_dir: output folder (created). If it holds a spec.json, it must equal this study's.
      progress: called with one line per batch (``None`` for silence).
      config: episode settings other than the duration (default ``EpisodeConfig()``);
        ``spec.duration`` replaces its duration.
      live: called as ``live(text, done=bool)`` after every chunk of a batch with a progress line
        (bar, episodes, simulated seconds, wall time, ETA); default a ``ProgressLine`` on stderr,
        or nothing when ``progress`` is ``None``.
      chunk: decisions per compiled call (``run_batch``); results do not depend on it.
    """
    spec.validate()
    config = dataclasses.replace(config or ep.EpisodeConfig(), duration=float(spec.duration)).validate()
    chunking(config.num_decisions, chunk)  # validates chunk
    out = pathlib.Path(out_dir)
    record = _spec_record(spec, config)
    spec_path = out / "spec.json"
    if spec_path.exists():
        old = json.loads(spec_path.read_text())
        if not _same_record(old, record):
            raise ValueError(f"{out} holds a different study (spec.json differs from the requested spec): "
                             f"{old} != {record}; use another out_dir")
    else:
        out.mkdir(parents=True, exist_ok=True)
        spec_path.write_text(json.dumps(record, indent=2, sort_keys=True))
    say = progress or (lambda _: None)
    if live is None:
        live = ProgressLine() if progress is not None else (lambda text, done=False: None)

    options = ocp.CheckpointManagerOptions(max_to_keep=2, step_prefix="step", enable_async_checkpointing=False,
                                           create=True)
    mngr = ocp.CheckpointManager((out / "checkpoints").resolve(), options=options)
    start, results = 0, None
    latest = mngr.latest_step()
    if latest is not None:
        restored = mngr.restore(latest, args=ocp.args.StandardRestore())
        start = int(restored["next_batch"])
        results = {m: jax.tree.map(np.asarray, restored["results"][m]) for m in spec.methods}  # spec order
        missing = sorted(set(RESULT_KEYS) - set(results[spec.methods[0]]))
        if missing:
            raise ValueError(f"{out}: its checkpoints were written by an older sb2g_jax (no {missing}); "
                             "use another out_dir")
        say(f"resuming {out} at batch {start} (checkpoint step {latest})")

    batches = spec.batches()
    total, bs = len(batches), spec.batch_size
    if start < total:
        worlds = study_worlds(spec)
        # Cell-based settings exact at the worlds' resolution (a no-op on the 0.25 m office).
        config = ep.config_for(config, worlds)
        if results is None:
            results = _empty_results(spec, config.num_decisions, int(worlds.obj_mask.shape[1]))
        interest = np.asarray(jax.vmap(ep.interest_mask)(worlds))
        obj_class = np.asarray(worlds.obj_class)
        keys = episode_keys(spec)
        sharding = batch_sharding()
        length, count = chunking(config.num_decisions, chunk)
        t0, chunk_walls = time.perf_counter(), []
        for step in range(start, total):
            items = batches[step]
            padded = items + [items[0]] * (bs - len(items))  # pad by repetition
            idx = np.array([i for _, i in padded])
            w_b = jax.device_put(jax.tree.map(lambda a: a[idx], worlds), sharding)
            k_b = jax.device_put(keys[idx], sharding)
            if len({m for m, _ in padded}) == 1:
                # One method: its flags are shared by the batch, so per-method work (the search
                # planner) is a real branch instead of a per-episode select.
                f_b = ep.method_flags(padded[0][0])
            else:
                f_b = jax.device_put(stack_flags([m for m, _ in padded]), sharding)
            label = _batch_label(items)
            if step == start:
                live(f"batch {step + 1}/{total} {label}: compiling (a minute or more on a CPU), then "
                     f"{count} chunk(s) of {length} decisions")
            t_chunk = [time.perf_counter()]

            def report(done, num, step=step, label=label, items=items, t_chunk=t_chunk):
                now = time.perf_counter()
                chunk_walls.append(now - t_chunk[0])
                t_chunk[0] = now
                # The first chunk of this process includes compilation: estimate from the others.
                timed = chunk_walls[1:]
                left = (count - -(-done // length)) + (total - step - 1) * count
                eta = (sum(timed) / len(timed) * left) if timed else (0.0 if left == 0 else float("nan"))
                sim_s = done * config.planner.dt
                live(f"batch {step + 1}/{total} {_bar(done / num)} {label}: {sim_s:.0f}/{spec.duration:.0f} "
                     f"simulated s x {len(items)} episodes, wall {_clock(now - t0)}, ETA {_clock(eta)}",
                     done=done == num)

            metrics, trace = run_batch(config, w_b, k_b, f_b, chunk=chunk, on_chunk=report)
            r = _reduce(metrics, trace, interest[idx], obj_class[idx])
            for j, (m, i) in enumerate(items):
                for key, v in r.items():
                    results[m][key][i] = v[j]
                if i < TRACED_EPISODES:
                    results[m]["trace_pose"][i] = trace["pose"][j]
                    results[m]["trace_node"][i] = trace["node"][j]
            mngr.save(step + 1, args=ocp.args.StandardSave({"next_batch": np.asarray(step + 1, np.int64),
                                                            "results": results}))
            mngr.wait_until_finished()
            wall = time.perf_counter() - t0
            eta = wall / (step + 1 - start) * (total - step - 1)
            say(f"{label} (batch {step + 1}/{total}): {len(items) * spec.duration:.0f} simulated s "
                f"in this batch, wall {wall:.1f} s, ETA {eta:.0f} s")
    mngr.close()
    summary = _write_outputs(out, spec, results)
    say(f"study done: {out / 'summary.json'}")
    return summary


__all__ = ["StudySpec", "run_study", "run_batch", "stack_flags", "batch_sharding", "batch_put", "chunking", "load_results", "ProgressLine",
           "maybe_initialize_distributed", "study_worlds", "episode_keys", "summarize", "timeseries", "details",
           "TRACED_EPISODES", "CHUNK_DECISIONS"]
