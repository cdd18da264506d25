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

  out_dir/spec.json          the spec, the EpisodeConfig repr and a fingerprint of every world
                             (``world_fingerprint``); a rerun must match it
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

Sharding: the episode axis of each batch is split over a 1-D ``Mesh`` of all devices
(``NamedSharding(P('episodes'))``); ``batch_size`` must be a multiple of the device count. Several
processes (``run_study(..., cluster=distributed.initialize(...))``, or any job that called
``jax.distributed.initialize``) split each batch over all their devices, each builds only its rows'
worlds, and process 0 alone writes ``out_dir``: ``sb2g_jax.distributed`` says how, and how failures
stop the job. One process runs the same code as a job of one (``distributed.Local``).

Resume: on start, if ``out_dir/spec.json`` exists and describes the requested study, the study
continues from the latest complete checkpoint (orbax writes a step to a temporary directory and
renames it, so a process killed mid-write leaves the previous step). "Describes" means the same
settings, the same EpisodeConfig and the same worlds, where a map world is identified by the
SHA-256 of its YAML and image files and both kinds by the generator's parameters (keyword
defaults and world.py's constants), not by its path: a map edited or replaced under the same path
is refused, the same files moved elsewhere resume. (A spec.json written before fingerprints
existed is compared by path.) Otherwise ``DifferentStudyError`` names each difference and nothing
in ``out_dir`` is touched. A folder without spec.json must be empty or absent (``NotEmptyError``
unless ``force``).

Before anything is written, ``run_study`` checks what would make the start fail or mislead: the
spec's values (``SpecError`` naming the field and the allowed range), that every world builds,
that a map leaves the robot room to move (``check_reachable``), that a batch fits in memory
(``check_memory``, which suggests a batch size), that the output folder is writable with room
for the results. So a refused start leaves no spec.json behind. In a job of several processes
each runs these checks (those on worlds on the worlds it built, the output folder's on process 0),
the world fingerprints are part of what the processes must agree on (``Cluster.check_study``), and
process 0 writes spec.json only once every process has passed (a barrier that a process's refusal
turns into an error in all of them).
"""

from __future__ import annotations

import csv
import dataclasses
import functools
import hashlib
import inspect
import json
import math
import os
import pathlib
import sys
import time
from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import orbax.checkpoint as ocp
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P

from sb2g_jax import compile_cache, measure
from sb2g_jax.outputs import check_writable
from sb2g_jax import episode as ep
from sb2g_jax import methods as registry
from sb2g_jax import behaviors as beh
from sb2g_jax import checks
from sb2g_jax.config import CLASS_NAMES, OTHER, SensorParams, TransitionThresholds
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
MAX_DURATION = 86400.0  # s: one simulated day; the per-decision results grow with it (host memory)
MAX_SEED = 2**32 - 2  # PRNGKey(seed + 1) must fit 32 bits: larger seeds wrap and collide with small ones
# A start whose traversable component is smaller than this (m^2) leaves no method room to move.
MIN_REACHABLE_AREA = 4.0
# Share of the device memory (host memory on a CPU) a batch may be estimated to take.
MEMORY_FRACTION = 0.8


class SpecError(ValueError):
    """A study setting is invalid or does not fit: ``field`` is the ``StudySpec`` field, ``detail``
    says what is allowed (``str(err)`` is ``"StudySpec.<field> <detail>"``)."""

    def __init__(self, field: str, detail: str):
        self.field, self.detail = field, detail
        super().__init__(f"StudySpec.{field} {detail}")


class DifferentStudyError(ValueError):
    """``out_dir`` holds another study: ``differences`` lists ``(field, detail)`` for each setting that
    differs (``field`` a ``StudySpec`` field, or "episode_config")."""

    def __init__(self, out, differences):
        self.out, self.differences = out, list(differences)
        what = "; ".join(f"{f}: {d}" for f, d in self.differences)
        super().__init__(f"{out} holds a different study ({what}); use another out_dir")


class NotEmptyError(ValueError):
    """``out_dir`` is not empty and holds no study (pass ``force=True`` to write into it)."""

    def __init__(self, out, entries):
        self.out, self.entries = out, list(entries)
        shown = ", ".join(self.entries[:4]) + (" ..." if len(self.entries) > 4 else "")
        super().__init__(f"{out} is not empty ({shown}) and holds no study; use another out_dir or force=True")


@dataclasses.dataclass(frozen=True)
class StudySpec:
    """What a study runs. JSON-serialisable (``to_json`` / ``from_json``)."""

    methods: tuple = ep.METHODS  # registered method names (methods.names(): the built-in four and users' own)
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
        """Checks every setting; returns ``self``. Raises ``SpecError`` (a ``ValueError``) naming the field.

        Allowed: ``methods`` distinct registered names (``methods.names()``; with ``mix_methods``, of
        methods sharing one graph builder); ``worlds`` "office" or existing
        map YAML files; ``episodes`` and ``batch_size`` ints >= 1 (``batch_size`` a multiple of the
        device count: every process's devices in a multi-process job); ``duration`` a number in
        (0, ``MAX_DURATION``] s; ``seed`` an int in [0, ``MAX_SEED``]; ``mix_methods`` a bool. Ints
        must be ints (not bools or floats).
        """
        def is_int(v):
            return isinstance(v, (int, np.integer)) and not isinstance(v, (bool, np.bool_))

        if not self.methods:
            raise SpecError("methods", "must name at least one method")
        known = registry.names()
        for m in self.methods:
            if m not in known:
                raise SpecError("methods", f"{m!r} is not one of {', '.join(known)} (register your own with "
                                "sb2g_jax.methods.register)")
        if len(set(self.methods)) != len(self.methods):
            raise SpecError("methods", f"has duplicates: {', '.join(self.methods)}")
        if self.mix_methods and len({registry.get(m).graph for m in self.methods}) > 1:
            raise SpecError("mix_methods", "needs methods with one graph builder (a batch runs one compiled "
                            f"graph); {', '.join(self.methods)} have several")
        if not self.worlds:
            raise SpecError("worlds", "must name at least one world")
        for w in self.worlds:
            plans = w.split("+")
            if w not in wd.world_generators() and not all(p.endswith((".yaml", ".yml")) and pathlib.Path(p).is_file()
                                                          for p in plans):
                raise SpecError("worlds", f"{w!r} is neither a registered world ({', '.join(wd.world_generators())}; "
                                "world.register_world) nor an existing map yaml (or several joined by '+', one plan "
                                "per floor)")
            if len(plans) > 1 and self.floors is not None and self.floors != len(plans):
                raise SpecError("floors", f"must equal the {len(plans)} floor plans of {w!r}, got {self.floors}")
        if self.floors is not None and (not is_int(self.floors) or self.floors < 1):
            raise SpecError("floors", f"must be an integer >= 1 (or unset), got {self.floors!r}")
        if not is_int(self.episodes) or self.episodes < 1:
            raise SpecError("episodes", f"must be an integer >= 1, got {self.episodes!r}")
        if isinstance(self.duration, (bool, np.bool_)) or not isinstance(self.duration, (int, float, np.number)) \
                or not 0 < self.duration <= MAX_DURATION:
            raise SpecError("duration", f"must be a number of seconds in (0, {MAX_DURATION:g}], got {self.duration!r}")
        if not is_int(self.seed) or not 0 <= self.seed <= MAX_SEED:
            raise SpecError("seed", f"must be an integer in [0, {MAX_SEED}], got {self.seed!r}")
        if not is_int(self.batch_size) or self.batch_size < 1:
            raise SpecError("batch_size", f"must be an integer >= 1, got {self.batch_size!r}")
        if not isinstance(self.mix_methods, bool):
            raise SpecError("mix_methods", f"must be a bool, got {self.mix_methods!r}")
        n = jax.device_count()  # a batch is split over every process's devices
        if self.batch_size % n:
            job = "" if jax.process_count() == 1 else f" = {jax.process_count()} processes x {jax.local_device_count()}"
            raise SpecError("batch_size", f"({self.batch_size}) must be a multiple of the device count ({n}{job})")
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
    """Joins a multi-process job (``distributed.initialize``) from ``SB2G_COORDINATOR`` /
    ``SB2G_NUM_PROCESSES`` / ``SB2G_PROCESS_ID`` when all three are set; returns whether it did.
    ``run_study`` then splits its batches over every process (``distributed.current``)."""
    from sb2g_jax import distributed

    config = distributed.DistributedConfig.from_env()
    if config is None:
        return False
    distributed.initialize(config)
    return True


def _episode_world(spec: StudySpec, i: int):
    name = spec.worlds[i % len(spec.worlds)]
    k = jax.random.fold_in(jax.random.PRNGKey(spec.seed), i)
    return wd.build_world(name, k, floors=spec.floors)


def study_worlds(spec: StudySpec, episodes=None):
    """The stacked ``World`` of the study's episodes (all by default, else those listed; leading axis
    ``episodes``), padded to one common shape."""
    return wd.stack_worlds([_episode_world(spec, i) for i in (range(spec.episodes) if episodes is None else episodes)])


def _build_worlds(spec: StudySpec, job, batches):
    """This process's worlds: ``(worlds, rows, resolution)``.

    ``worlds`` stacks the worlds of the episodes in this process's rows of ``batches`` (the padded
    batches; all episodes in a single process), padded to the sizes of every process's worlds
    (``world.stack_sizes``, agreed through ``job``), so they are the single-process study's worlds;
    ``rows`` maps an episode to its index in ``worlds``; ``resolution`` is the finest cell size of
    all processes' worlds (``episode.config_for``). A missing or unreadable map is a
    ``SpecError("worlds", ...)``. Every process of the job must call it.
    """
    mine = sorted({i for items in batches for _, i in items[job.rows(spec.batch_size)]})
    try:
        built = [_episode_world(spec, i) for i in mine]
    except (FileNotFoundError, ValueError) as err:
        raise SpecError("worlds", f"cannot be built: {err}") from err
    own = {"sizes": wd.stack_sizes(built), "resolution": min(float(w.resolution) for w in built)}
    found = [json.loads(t) for t in job.allgather("world sizes", json.dumps(own))]
    sizes = {k: max(f["sizes"][k] for f in found) for k in own["sizes"]}
    return (wd.stack_worlds(built, sizes=sizes), {i: j for j, i in enumerate(mine)},
            min(f["resolution"] for f in found))


# ----------------------------------------------------------------------------- world fingerprints
#
# A resume must run the same worlds as the start, and a map is more than its path: the same path
# may hold another (or an edited) map, and the same map may move. So spec.json records, per entry
# of spec.worlds, the SHA-256 of the map's YAML and image bytes and the generator's parameters
# (its keyword defaults and world.py's constants); paths are not compared. The generator's code
# itself is not hashed (the sb2g_jax version is recorded beside it).


def _sha256(path: pathlib.Path) -> str:
    return hashlib.sha256(pathlib.Path(path).read_bytes()).hexdigest()


def _json_value(v):
    return json.loads(json.dumps(v, default=repr))  # tuples -> lists, anything else -> its repr


def _generator_params(fn) -> dict:
    params = {k: _json_value(p.default) for k, p in inspect.signature(fn).parameters.items()
              if p.default is not inspect.Parameter.empty}
    consts = {f"world.{k}": _json_value(v) for k, v in sorted(vars(wd).items())
              if k.isupper() and not k.startswith("_") and isinstance(v, (int, float, tuple))}
    return {**params, **consts}


def _map_image(yaml_path: pathlib.Path) -> pathlib.Path:
    image = pathlib.Path(str(wd.parse_map_yaml(yaml_path).get("image", "")))
    return image if image.is_absolute() else yaml_path.parent / image


def world_fingerprint(name: str) -> dict:
    """What identifies a study world: for a map, the SHA-256 of its YAML and image files; for both
    kinds, the generator's parameters. JSON-ready; equal dicts mean the same worlds for every key."""
    if name == OFFICE:
        return {"kind": OFFICE, "generator": _generator_params(wd.office)}
    generator = wd.world_generators().get(name)
    if generator is not None:  # a user's registered world: its name and the function (not its code)
        return {"kind": "registered", "name": name,
                "function": f"{getattr(generator, '__module__', '?')}.{getattr(generator, '__qualname__', '?')}"}
    if "+" in name:  # one plan per floor: each plan's files
        return {"kind": "ros_map_floors", "plans": [world_fingerprint(p) for p in name.split("+")],
                "generator": _generator_params(wd.from_ros_map)}
    path = pathlib.Path(name)
    image = _map_image(path)
    return {"kind": "ros_map", "yaml": path.name, "yaml_sha256": _sha256(path), "image": image.name,
            "image_sha256": _sha256(image), "generator": _generator_params(wd.from_ros_map)}


def _world_differences(old_names, old_prints, new_names, new_prints) -> list[tuple[str, str]]:
    if len(old_names) != len(new_names):
        return [("worlds", f"{len(old_names)} world(s) in the folder's study, {len(new_names)} requested")]
    if old_prints is None or new_prints is None:  # spec.json of an sb2g_jax without fingerprints: paths only
        return [] if list(old_names) == list(new_names) else [
            ("worlds", f"{', '.join(old_names)} in the folder's study, {', '.join(new_names)} requested")]
    found = []
    for name, old, new in zip(new_names, old_prints, new_prints):
        if old.get("kind") != new["kind"]:
            found.append(f"{name} is a {new['kind']} world, the folder's study had a {old.get('kind')} world there")
            continue
        if new["kind"] == "ros_map_floors" and old.get("plans") != new["plans"]:
            found.append(f"{name}: a floor plan's map files differ from the ones the study started with")
        for part, label in (("yaml_sha256", "map YAML"), ("image_sha256", f"map image {new.get('image')}")):
            if part in new and old.get(part) != new[part]:
                found.append(f"{name}: the {label} differs from the one the study started with "
                             f"(sha256 {str(old.get(part))[:12]} in spec.json, {new[part][:12]} now)")
        g_old, g_new = old.get("generator", {}), new["generator"]
        changed = [f"{k} {g_old.get(k)!r} -> {g_new.get(k)!r}" for k in sorted(set(g_old) | set(g_new))
                   if g_old.get(k) != g_new.get(k)]
        if changed:
            found.append(f"{name}: the world generator's parameters differ ({', '.join(changed[:4])}"
                         f"{' ...' if len(changed) > 4 else ''})")
    return [("worlds", d) for d in dict.fromkeys(found)]


def _record_differences(old: dict, new: dict) -> list[tuple[str, str]]:
    """``(field, detail)`` for each setting of the spec.json record ``old`` that differs from ``new``."""
    try:
        spec = StudySpec(**old["spec"]).to_dict()  # fields added later take their defaults
    except (KeyError, TypeError):
        return [("spec", "the folder's spec.json is not a study record")]
    diffs = [(k, f"{spec[k]!r} in the folder's study, {v!r} requested") for k, v in new["spec"].items()
             if k != "worlds" and spec.get(k) != v]
    if old.get("episode_config") != new["episode_config"]:
        diffs.append(("episode_config", "the episode settings (EpisodeConfig) differ from the folder's study "
                                        "(other settings, or another sb2g_jax version)"))
    if old.get("parameters") != new.get("parameters"):
        diffs.append(("parameters", "the traced settings (sensor model, thresholds, behaviour settings: "
                                    "run_study's sensor / belief_sensor / thresholds / behavior, sb2g study --sensor) "
                                    "differ from the folder's study"))
    return diffs + _world_differences(spec["worlds"], old.get("worlds"), new["spec"]["worlds"], new.get("worlds"))


def check_resume(out: pathlib.Path, record: dict) -> bool:
    """Whether ``out`` holds the study of spec.json ``record`` (resume); raises ``DifferentStudyError``
    naming each setting that differs when it holds another one. Reads only."""
    spec_path = pathlib.Path(out) / "spec.json"
    if not spec_path.is_file():
        return False
    try:
        old = json.loads(spec_path.read_text())
    except (OSError, ValueError) as err:
        raise ValueError(f"{spec_path}: unreadable ({err}); use another out_dir") from err
    diffs = _record_differences(old, record) if isinstance(old, dict) else [("spec", "not a study record")]
    if diffs:
        raise DifferentStudyError(out, diffs)
    return True


def _check_out(out: pathlib.Path, record: dict, *, force: bool, need_bytes: int) -> bool:
    """Checks that ``out`` can take the study; returns whether it resumes. Reads only.

    Refuses a folder whose spec.json differs (``DifferentStudyError``), a non-empty folder without
    spec.json unless ``force`` (``NotEmptyError``; even with ``force``, one that holds checkpoints:
    they belong to an unknown study), and one that cannot be written (``OSError``).
    """
    if check_resume(out, record):
        check_writable(out, need_bytes)
        return True
    if out.exists() and not out.is_dir():
        raise NotADirectoryError(f"{out} exists and is not a folder")
    entries = sorted(p.name for p in out.iterdir() if p.name != ".spec.json.tmp") if out.is_dir() else []
    if entries and (not force or "checkpoints" in entries):
        raise NotEmptyError(out, entries)
    check_writable(out, need_bytes)
    return False


def _write_record(out: pathlib.Path, record: dict) -> None:
    out.mkdir(parents=True, exist_ok=True)
    tmp = out / ".spec.json.tmp"
    tmp.write_text(json.dumps(record, indent=2, sort_keys=True))
    tmp.replace(out / "spec.json")  # a killed start leaves no half-written spec.json


def _prepare_out(out: pathlib.Path, record: dict, *, force: bool, need_bytes: int) -> bool:
    """``_check_out``, then spec.json written unless the study resumes (nothing written on a refusal)."""
    resume = _check_out(out, record, force=force, need_bytes=need_bytes)
    if not resume:
        _write_record(out, record)
    return resume


def check_reachable(spec: StudySpec, worlds, rows: dict | None = None) -> None:
    """Raises ``SpecError("worlds")`` when the start of a map world has less than ``MIN_REACHABLE_AREA``
    m^2 of traversable cells (with the robot's clearance) to move in: every method would stand still.

    Checks each map's first episode. ``rows`` maps an episode to its index in ``worlds`` (default: row
    ``i`` is episode ``i``); a first episode not among them is left to the process that built it.
    """
    for name in dict.fromkeys(spec.worlds):
        i = spec.worlds.index(name)  # the first episode in this world
        row = i if rows is None else rows.get(i)
        if name == OFFICE or i >= spec.episodes or row is None:  # the office always leaves rooms to explore
            continue
        w = jax.tree.map(lambda a: np.asarray(a[row]), worlds)
        reach, _ = wd.reachability(w)
        res = float(w.resolution)
        area = float(reach.sum()) * res * res
        if area < MIN_REACHABLE_AREA:
            raise SpecError("worlds", f"{name}: the start's traversable area is {area:.1f} m^2 at {res:g} m cells "
                                      f"(robot clearance {wd.ROBOT_CLEARANCE} m), under {MIN_REACHABLE_AREA:g} m^2: "
                                      "no method could move; use a map with more free space or finer cells")


# ------------------------------------------------------------------------------------- memory
#
# Device memory of a batch: a linear fit to XLA's memory analysis (arguments + outputs +
# temporaries) of the compiled chunk program for four worlds (two offices of 8512 and 34048 cells,
# the aws_small_house and intel_lab_seattle maps: 24477 cells / 128 wall boxes and 134112 cells /
# 2496 boxes; CPU, default EpisodeConfig, batch 1; residuals under 0.6 MB): 5.1 MB + 66 B per cell
# (floors x rows x columns: the belief's maps, the distance fields) + 9.5 KB per wall box of a floor
# (the simulator's geoms, which every LIDAR ray tests). A second episode in the batch added less
# than that (0.5 MB of the 1.5 MB predicted at 8512 cells), so counting every term but the fixed one
# per episode is on the safe side. Measured on a CPU; a GPU's temporaries may differ.
_BATCH_BYTES_FIXED = 5 * 2**20
_EPISODE_BYTES_PER_CELL = 66
_EPISODE_BYTES_PER_BOX = 9500
_TRACE_BYTES_PER_DECISION = 64


def episode_bytes(config: ep.EpisodeConfig, worlds, chunk: int = CHUNK_DECISIONS) -> int:
    """Estimated device bytes one episode adds to a batch (``worlds`` stacked or one World)."""
    f, h, w = (int(n) for n in worlds.occupancy.shape[-3:])
    boxes = int(worlds.wall_boxes.shape[-2])
    length, _ = chunking(config.num_decisions, chunk)
    return (_EPISODE_BYTES_PER_CELL * f * h * w + _EPISODE_BYTES_PER_BOX * boxes
            + _TRACE_BYTES_PER_DECISION * length)


def results_bytes(spec: StudySpec, num_decisions: int, num_objects: int) -> int:
    """Host bytes of the per-episode results (``_empty_results``) of the whole study."""
    e, d, o, k = spec.episodes, num_decisions, num_objects, min(TRACED_EPISODES, spec.episodes)
    per_method = 4 * e * (len(SCALARS) + 4 * d + 3 * o) + e * o + k * d * 20
    return per_method * len(spec.methods)


def output_bytes(spec: StudySpec, config: ep.EpisodeConfig, worlds) -> int:
    """Disk bytes a study writes, roughly: two checkpoints of the results, the details and the rest."""
    f, h, w = (int(n) for n in worlds.occupancy.shape[-3:])
    results = results_bytes(spec, config.num_decisions, int(worlds.obj_mask.shape[-1]))
    return 3 * results + min(TRACED_EPISODES, spec.episodes) * f * h * w + 2**20


def available_memory() -> tuple[int, str]:
    """``(bytes, where)``: the first local device's memory limit, or on a CPU the host's available memory."""
    dev = jax.local_devices()[0]
    try:  # None on backends that keep no statistics (the CPU); an XLA runtime error on some plugins
        stats = dev.memory_stats() or {}
    except RuntimeError:
        stats = {}
    if stats.get("bytes_limit"):
        return int(stats["bytes_limit"]), f"{dev.device_kind} memory"
    try:
        with open("/proc/meminfo") as f:
            info = dict(line.split(":", 1) for line in f)
        return int(info["MemAvailable"].split()[0]) * 1024, "available host memory"
    except (OSError, KeyError, ValueError):
        return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES"), "host memory"


def memory_plan(spec: StudySpec, config: ep.EpisodeConfig, worlds, *, limit: int | None = None,
                chunk: int = CHUNK_DECISIONS) -> dict:
    """The memory estimate of a study: ``episode`` (``episode_bytes``) and ``batch`` bytes on one device
    (a fixed part plus one ``episode`` per episode of the batch's share of that device), ``results``
    bytes on the host, the ``limit`` they are held to (``MEMORY_FRACTION`` of ``available_memory()``,
    one device's, unless given), ``where`` that limit comes from and the largest batch size that
    ``fits`` (a multiple of the device count)."""
    avail, where = available_memory()
    limit = int(MEMORY_FRACTION * avail) if limit is None else int(limit)
    per = episode_bytes(config, worlds, chunk)
    n = jax.device_count()  # a batch is split over all devices (every process's): each holds batch_size / n
    return {"episode": per, "batch": _BATCH_BYTES_FIXED + per * (spec.batch_size // n), "limit": limit,
            "where": where, "results": results_bytes(spec, config.num_decisions, int(worlds.obj_mask.shape[-1])),
            "fits": max(0, limit - _BATCH_BYTES_FIXED) // per * n}


def _gib(b: float) -> str:
    return f"{b / 2**30:.1f} GiB" if b >= 2**30 else f"{b / 2**20:.0f} MiB"


def check_memory(spec: StudySpec, config: ep.EpisodeConfig, worlds, *, limit: int | None = None,
                 chunk: int = CHUNK_DECISIONS) -> dict:
    """``memory_plan``, raising ``SpecError`` (``batch_size``, or ``episodes`` for the host-side results)
    when the study would not fit, with the batch size that would."""
    plan = memory_plan(spec, config, worlds, limit=limit, chunk=chunk)
    f, h, w = (int(n) for n in worlds.occupancy.shape[-3:])
    if plan["batch"] > plan["limit"]:
        size = f"{f} floor(s) of {h} x {w} cells"
        hint = (f"use a batch size of {plan['fits']} or less" if plan["fits"] >= 1 else
                "even one episode does not fit: use a smaller map or coarser cells")
        raise SpecError("batch_size", f"{spec.batch_size}: a batch needs about {_gib(plan['batch'])} a device "
                                      f"({_gib(plan['episode'])} per episode of {size}), over the {_gib(plan['limit'])} "
                                      f"it may take ({MEMORY_FRACTION:.0%} of the {plan['where']}); {hint}")
    if plan["results"] > plan["limit"]:
        raise SpecError("episodes", f"{spec.episodes} x {spec.duration:g} s: the per-decision results need about "
                                    f"{_gib(plan['results'])} of host memory, over {_gib(plan['limit'])}; "
                                    "run fewer episodes or shorter ones")
    return plan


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


class StudyParams(NamedTuple):
    """The traced settings of a study's episodes: shared by all, or one value per episode (sweeps,
    domain randomisation). A field ``None`` is the episode's default, compiled in as a constant
    (``SensorParams.default()``, ``sensor`` for the belief, Table I, ``EpisodeConfig.behavior``)."""

    sensor: SensorParams | None = None  # the simulated detector (episode.run_episode's params)
    belief_sensor: SensorParams | None = None  # the model the robot believes in (belief_params)
    thresholds: TransitionThresholds | None = None
    behavior: beh.BehaviorParams | None = None


def study_params(spec: StudySpec, *, sensor=None, belief_sensor=None, thresholds=None, behavior=None):
    """``(StudyParams, axes)``: the given settings (``None`` where not given: the default), and per
    field ``0`` where it holds one value per episode (every leaf with a leading axis of ``spec.episodes``, the same for
    every method) or ``None`` where it is shared. Concrete values are validated (each episode's).

    Raises ``SpecError`` naming the field for a wrong type, shape or value.
    """
    params = StudyParams(sensor=sensor, belief_sensor=belief_sensor, thresholds=thresholds, behavior=behavior)
    refs = StudyParams(sensor=SensorParams.default(), belief_sensor=SensorParams.default(),
                       thresholds=TransitionThresholds.default(), behavior=beh.BehaviorParams())
    axes = []
    for name, value, ref in zip(StudyParams._fields, params, refs):
        if value is None:
            axes.append(None)
            continue
        if type(value) is not type(ref):
            raise SpecError(name, f"must be {type(ref).__name__}, got {type(value).__name__}")
        if jax.tree.structure(value) != jax.tree.structure(ref):
            raise SpecError(name, "has another structure than the default (other fields or cell counts)")
        extra = {np.ndim(v) - np.ndim(r) for v, r in zip(jax.tree.leaves(value), jax.tree.leaves(ref))}
        lead = {np.shape(v)[0] for v, r in zip(jax.tree.leaves(value), jax.tree.leaves(ref)) if np.ndim(v) > np.ndim(r)}
        if extra == {0}:
            axes.append(None)
        elif extra == {1} and lead == {spec.episodes}:
            axes.append(0)
        else:
            raise SpecError(name, f"leaves must all have the default's shapes (shared) or all a leading axis of "
                            f"{spec.episodes} episodes (one value per episode)")
        for i in range(spec.episodes if axes[-1] == 0 else 1):
            one = value if axes[-1] is None else jax.tree.map(lambda x, i=i: np.asarray(x)[i], value)
            try:
                if isinstance(ref, SensorParams):
                    checks.sensor_params(f"study {name}", one)
                else:
                    one.validate()
            except ValueError as err:
                raise SpecError(name, f"episode {i}: {err}" if axes[-1] == 0 else str(err)) from None
    return params, tuple(axes)


def _params_fingerprint(params: StudyParams) -> str:
    """SHA-256 of the settings' values (spec.json, so that a resumed study runs with the same ones)."""
    h = hashlib.sha256()
    for name, value in zip(StudyParams._fields, params):
        h.update(name.encode())
        for leaf in jax.tree.leaves(value):
            a = np.ascontiguousarray(np.asarray(leaf, np.float64))
            h.update(str(a.shape).encode() + a.tobytes())
    return h.hexdigest()


@functools.lru_cache(maxsize=8)
def _programs(config: ep.EpisodeConfig, length: int, graph=ep.build_graph, axes=(None, None, None, None)):
    """The jitted ``(init, chunk)`` batch functions of one EpisodeConfig, chunk length, graph builder
    and ``StudyParams`` batch axes (``study_params``; the settings' values are traced).

    Neither reads ``config.duration`` (only ``num_decisions`` does, and the host loop of ``run_batch``
    handles that), so callers pass a config whose duration is normalised: studies of any duration then
    share one compilation per (settings, batch shape, chunk length).
    """
    def flag_axis(flags):
        # Flags of one method for the whole batch come unbatched (see ``run_batch``).
        return 0 if jnp.ndim(flags.search) else None

    def init(worlds, keys, flags):
        states = jax.vmap(lambda w, k, f: ep.init_episode(w, k, f, config, graph),
                          in_axes=(0, 0, flag_axis(flags)))(worlds, keys, flags)
        # Strong types (init_episode has weakly typed constants; the chunk's outputs are strong), so
        # that the first and the later chunks hit one compilation.
        return jax.tree.map(lambda x: jax.lax.convert_element_type(x, x.dtype), states)

    def chunk(worlds, states, flags, valid, params):
        def one(world, state, f, p):
            def body(s, i):
                new, rec = ep.decide(world, s, flags=f, params=p.sensor, belief_params=p.belief_sensor,
                                     thresholds=p.thresholds, config=config, graph=graph, behavior=p.behavior)
                # Decisions past the episode's end (the last chunk's padding) leave the state as it is.
                s = jax.tree.map(lambda a, b: jnp.where(i < valid, a, b), new, s)
                return s, {k: getattr(rec, k) for k in TRACE_FIELDS}
            return jax.lax.scan(body, state, jnp.arange(length))
        return jax.vmap(one, in_axes=(0, 0, flag_axis(flags), StudyParams(*axes)))(worlds, states, flags, params)

    return jax.jit(init), jax.jit(chunk)


def run_batch(config: ep.EpisodeConfig, worlds, keys, flags: ep.MethodFlags, *, chunk: int = CHUNK_DECISIONS,
              on_chunk: Callable[[int, int], None] | None = None, graph: Callable = ep.build_graph,
              params: StudyParams | None = None, axes: tuple = (None, None, None, None), cluster=None):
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
      graph: the methods' graph builder (``methods.Method.graph``; one for the whole batch).
      params: the traced settings (``StudyParams``; default the defaults), with ``axes`` per field:
        ``0`` where the field holds one value per episode of the batch (leading axis ``B``).
      cluster: the job (a ``distributed.Cluster``, or ``distributed.Local``) whose global arrays the
        inputs are (``Cluster.put``): the results are then this process's rows (``Cluster.local``), and
        before a program's first run the processes compile it and meet (``Cluster.ready``).

    Returns:
      ``Metrics`` of the final states (numpy, leading axis ``B``) and a dict of the per-decision
      ``Trace`` fields ``TRACE_FIELDS``, each ``[B, D, ...]`` numpy.
    """
    total = config.num_decisions
    length, count = chunking(total, chunk)
    init, step = _programs(dataclasses.replace(config, duration=1.0), length, graph, tuple(axes))
    params = StudyParams() if params is None else params
    # Every chunk gets its state with the batch's sharding (that of ``keys``), so that the one
    # compiled chunk program serves them all (a jit is specialised on its inputs' shardings).
    place = functools.partial(jax.device_put, device=keys.sharding) if isinstance(keys, jax.Array) else (
        lambda tree: tree)
    get = jax.device_get if cluster is None else functools.partial(jax.tree.map, cluster.local)
    ready = (lambda program, *args: None) if cluster is None else cluster.ready
    ready(init, worlds, keys, flags)
    states = place(init(worlds, keys, flags))
    parts = []
    for c in range(count):
        valid = min(length, total - c * length)
        ready(step, worlds, states, flags, jnp.int32(valid), params)
        states, rec = step(worlds, states, flags, jnp.int32(valid), params)
        states = place(states)
        parts.append({k: np.asarray(v)[:, :valid] for k, v in get(rec).items()})
        if on_chunk is not None:
            on_chunk(c * length + valid, total)
    trace = {k: np.concatenate([p[k] for p in parts], axis=1) for k in TRACE_FIELDS}
    return get(states.metrics), trace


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
    """spec.json: the spec, the EpisodeConfig repr, the world fingerprints and the writer's version."""
    from sb2g_jax import __version__

    try:
        prints = [world_fingerprint(w) for w in spec.worlds]
    except (OSError, ValueError) as err:  # a map YAML or image that cannot be read
        raise SpecError("worlds", f"cannot be read: {err}") from err
    return {"spec": spec.to_dict(), "episode_config": repr(config), "worlds": prints, "sb2g_jax": __version__}


def _same_record(old: dict, new: dict) -> bool:
    """Whether a spec.json record describes the requested study (fields added later take their defaults)."""
    return not _record_differences(old, new)


def _ci(x: np.ndarray) -> float:
    return measure.interval95(x)[1]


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
            mean, half = measure.interval95(x, axis=0)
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
              chunk: int = CHUNK_DECISIONS, force: bool = False, memory_limit: int | None = None,
              cluster=None, sensor: SensorParams | None = None, belief_sensor: SensorParams | None = None,
              thresholds: TransitionThresholds | None = None, behavior: beh.BehaviorParams | None = None) -> dict:
    """Runs (or resumes) a study and writes its outputs to ``out_dir``; returns the summary dict.

    Everything is checked before anything is written: the spec, the episode settings, the worlds
    (maps readable, room to move: ``check_reachable``), the memory a batch needs
    (``check_memory``), the output folder (writable, free space; a spec.json there must describe
    this study, worlds included: ``world_fingerprint``). A refused start leaves ``out_dir`` as it was.

    Args:
      spec: the study.
      out_dir: output folder (created). If it holds a spec.json, it must describe this study (same
        settings and the same world files, wherever they now lie): the study resumes. Otherwise it
        must be empty or absent, unless ``force``.
      progress: called with one line per batch (``None`` for silence).
      config: episode settings other than the duration (default ``EpisodeConfig()``);
        ``spec.duration`` replaces its duration.
      live: called as ``live(text, done=bool)`` after every chunk of a batch with a progress line
        (bar, episodes, simulated seconds, wall time, ETA); default a ``ProgressLine`` on stderr,
        or nothing when ``progress`` is ``None``.
      chunk: decisions per compiled call (``run_batch``); results do not depend on it.
      force: write into a non-empty folder that holds no study (its files of the study's names are
        replaced; a folder with a checkpoints/ folder but no spec.json is refused even then).
      memory_limit: bytes a batch may take (default ``MEMORY_FRACTION`` of the device's memory).
      cluster: a ``distributed.Cluster`` (``distributed.initialize``) to run the study as one of several
        processes, each calling ``run_study`` with the same arguments; default ``distributed.current()``,
        or a job of one (``distributed.Local``) in a single process. Process 0 checks and writes
        ``out_dir`` and reports progress; every process returns the summary.
      sensor, belief_sensor, thresholds, behavior: the traced settings of the episodes
        (``study_params``): the simulated detector (e.g. one fitted by ``sb2g calibrate``), the model
        the robot believes in (default ``sensor``), the belief-set thresholds and the behaviour
        settings (default ``config.behavior``); each shared by all episodes or with a leading axis of
        ``spec.episodes`` (one value per episode, the same for every method: a sweep runs in one
        compiled program). Given ones are fingerprinted in spec.json.

    Raises:
      SpecError: a setting is invalid, a world cannot be built or leaves no room to move, or a batch
        would not fit in memory (the message suggests a batch size).
      DifferentStudyError, NotEmptyError, OSError: the output folder cannot take this study.
      distributed.DistributedError: (several processes) they disagree, one did not arrive in time, or
        another process stopped (its reason in the message).
    """
    from sb2g_jax import distributed

    job = cluster or distributed.current() or distributed.Local()
    if not job.is_writer:
        progress = live = None
    with job.abort_on_error():  # so that the others stop at their next sync point, not at a timeout
        return _run_study(spec, pathlib.Path(out_dir), job, progress=progress, config=config, live=live,
                          chunk=chunk, force=force, memory_limit=memory_limit, sensor=sensor,
                          belief_sensor=belief_sensor, thresholds=thresholds, behavior=behavior)


def _open_checkpoints(out: pathlib.Path, spec: StudySpec, job, say):
    """``(manager, next batch, results so far)`` of the study's orbax checkpoints (process 0 only:
    elsewhere ``(None, 0, None)``); ``ValueError`` for checkpoints of an older sb2g_jax."""
    if not job.is_writer:
        return None, 0, None
    options = ocp.CheckpointManagerOptions(max_to_keep=2, step_prefix="step", enable_async_checkpointing=False,
                                           create=True, **job.orbax_options())
    mngr = ocp.CheckpointManager((out / "checkpoints").resolve(), options=options)
    latest = mngr.latest_step()
    if latest is None:
        return mngr, 0, None
    restored = mngr.restore(latest, args=ocp.args.StandardRestore())
    results = {m: jax.tree.map(np.asarray, restored["results"][m]) for m in spec.methods}  # spec order
    missing = sorted(set(RESULT_KEYS) - set(results[spec.methods[0]]))
    if missing:
        raise ValueError(f"{out}: its checkpoints were written by an older sb2g_jax (no {missing}); "
                         "use another out_dir")
    start = int(restored["next_batch"])
    say(f"resuming {out} at batch {start} (checkpoint step {latest})")
    return mngr, start, results


def _run_study(spec: StudySpec, out: pathlib.Path, job, *, progress, config, live, chunk, force,
               memory_limit, sensor, belief_sensor, thresholds, behavior) -> dict:
    spec.validate()
    config = dataclasses.replace(config or ep.EpisodeConfig(), duration=float(spec.duration)).validate()
    chunking(config.num_decisions, chunk)  # validates chunk
    given = dict(sensor=sensor, belief_sensor=belief_sensor, thresholds=thresholds, behavior=behavior)
    params, axes = study_params(spec, **given)
    record = _spec_record(spec, config)
    if any(v is not None for v in given.values()):
        record["parameters"] = _params_fingerprint(params)
    job.check_study({**record, "chunk": chunk})  # the same study (worlds' fingerprints included) everywhere
    if job.is_writer:  # only process 0 touches out_dir
        check_resume(out, record)  # before building worlds: a refusal costs nothing
    batches = spec.batches()
    total, bs = len(batches), spec.batch_size
    padded_batches = [items + [items[0]] * (bs - len(items)) for items in batches]  # pad by repetition
    worlds, rows, resolution = _build_worlds(spec, job, padded_batches)
    # Cell-based settings fitted to the worlds' resolution (the 0.25 m office keeps its config); the
    # record above holds the config as given, and config_for is a function of the worlds.
    config = ep.config_for(config, resolution)
    check_reachable(spec, worlds, rows)
    plan = check_memory(spec, config, worlds, limit=memory_limit, chunk=chunk)
    # Process 0 checks the folder; the others write nothing.
    resume = _check_out(out, record, force=force, need_bytes=output_bytes(spec, config, worlds)) \
        if job.is_writer else True
    job.barrier("start checks")  # passed by every process: a refusal in one stops the others here
    if not resume:
        _write_record(out, record)
    say = progress or (lambda _: None)
    if live is None:
        live = ProgressLine() if progress is not None else (lambda text, done=False: None)

    mngr, start, results = _open_checkpoints(out, spec, job, say)
    start = int(job.broadcast("resume point", str(start) if job.is_writer else None))

    if start < total:
        say(f"memory: about {_gib(plan['episode'])} per episode, {_gib(plan['batch'])} per batch of {spec.batch_size} "
            f"({_gib(plan['limit'])} allowed, {MEMORY_FRACTION:.0%} of the {plan['where']})")
        if results is None and job.is_writer:
            results = _empty_results(spec, config.num_decisions, int(worlds.obj_mask.shape[1]))
        interest = np.asarray(jax.vmap(ep.interest_mask)(worlds))
        obj_class = np.asarray(worlds.obj_class)
        host_worlds, keys = jax.tree.map(np.asarray, worlds), np.asarray(episode_keys(spec))
        length, count = chunking(config.num_decisions, chunk)
        t0, chunk_walls = time.perf_counter(), []
        for step in range(start, total):
            items = batches[step]
            padded = padded_batches[step]
            mine = padded[job.rows(bs)]  # this process's rows (all of them in a single process)
            idx = np.array([rows[i] for _, i in mine])  # into this process's worlds (and interest, obj_class)
            k_b = job.put(keys[np.array([i for _, i in mine])], bs)
            w_b = job.put(jax.tree.map(lambda a: a[idx], host_worlds), bs)
            if len({m for m, _ in padded}) == 1:
                # One method: its flags are shared by the batch, so per-method work (the search
                # planner) is a real branch instead of a per-episode select.
                f_b = ep.method_flags(padded[0][0])
            else:
                f_b = job.put(jax.tree.map(np.asarray, stack_flags([m for m, _ in mine])), bs)
            label = _batch_label(items)
            if step == start:
                live(f"batch {step + 1}/{total} {label}: {compile_cache.compiling_note()}, then "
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

            episodes = np.array([i for _, i in mine])  # the settings are per episode, as the keys
            p_b = StudyParams(*[v if a is None else job.put(jax.tree.map(lambda x: np.asarray(x)[episodes], v), bs)
                                for v, a in zip(params, axes)])
            metrics, trace = run_batch(config, w_b, k_b, f_b, chunk=chunk, on_chunk=report, cluster=job,
                                       graph=registry.get(padded[0][0]).graph, params=p_b, axes=axes)
            r = _reduce(metrics, trace, interest[idx], obj_class[idx])
            # Process 0 gets the whole batch, the others None.
            r, trace = job.gather_batch(f"results of batch {step + 1}/{total}", r, trace, mine)
            for j, (m, i) in enumerate(items if job.is_writer else ()):
                for key, v in r.items():
                    results[m][key][i] = v[j]
                if i < TRACED_EPISODES:
                    results[m]["trace_pose"][i] = trace["pose"][j]
                    results[m]["trace_node"][i] = trace["node"][j]
            if job.is_writer:
                mngr.save(step + 1, args=ocp.args.StandardSave({"next_batch": np.asarray(step + 1, np.int64),
                                                                "results": results}))
                mngr.wait_until_finished()
            job.barrier(f"checkpoint of batch {step + 1}/{total}")  # nobody runs ahead of the checkpoint
            wall = time.perf_counter() - t0
            # As the live line: from the chunks after the first (which compiled), not the wall so far.
            timed, left = chunk_walls[1:], (total - step - 1) * count
            eta = sum(timed) / len(timed) * left if timed else (0.0 if left == 0 else float("nan"))
            say(f"{label} (batch {step + 1}/{total}): {len(items) * spec.duration:.0f} simulated s "
                f"in this batch, wall {wall:.1f} s, ETA {_clock(eta)} (compile excluded)")
    if not job.is_writer:  # process 0's summary, once its outputs are written
        return json.loads(job.broadcast("summary", None))
    mngr.close()
    summary = _write_outputs(out, spec, results)
    job.broadcast("summary", json.dumps(summary))
    say(f"study done: {out / 'summary.json'}")
    return summary


__all__ = ["StudySpec", "SpecError", "DifferentStudyError", "NotEmptyError", "world_fingerprint", "check_reachable",
           "check_resume", "check_memory", "memory_plan", "episode_bytes", "results_bytes", "output_bytes", "available_memory",
           "check_writable", "MAX_DURATION", "MAX_SEED", "MIN_REACHABLE_AREA", "MEMORY_FRACTION", "run_study", "run_batch", "StudyParams", "study_params", "stack_flags", "batch_sharding", "batch_put", "chunking", "load_results", "ProgressLine",
           "maybe_initialize_distributed", "study_worlds", "episode_keys", "summarize", "timeseries", "details",
           "TRACED_EPISODES", "CHUNK_DECISIONS"]
