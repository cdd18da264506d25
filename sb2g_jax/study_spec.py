"""What a study is and where it writes: ``StudySpec`` and its checks, each episode's world, and the
spec.json record that a resume must match (``sb2g_jax.study`` describes the study as a whole).

The errors a refused start raises (``SpecError``, ``DifferentStudyError``, ``NotEmptyError``), the
study's constants, the worlds of its episodes (``study_worlds``) and their fingerprints
(``world_fingerprint``), the resume checks (``check_resume``) and ``check_reachable``.
"""

from __future__ import annotations

import dataclasses
import hashlib
import inspect
import json
import pathlib

import jax
import numpy as np

from sb2g_jax.outputs import check_writable
from sb2g_jax import episode as ep
from sb2g_jax import methods as registry
from sb2g_jax import world as wd

OFFICE = "office"
SERIES = ("inspected", "closest_sum", "path_length")  # per-decision series kept per episode
SCALARS = ("inspected", "objects", "time_to_all", "path_length", "false_inspections", "failures")
TRACED_EPISODES = 2  # episodes 0 .. TRACED_EPISODES - 1 of each method keep their path (details.npz)
CHUNK_DECISIONS = 50  # decisions per compiled call of a batch (progress is reported between calls)
RESULT_KEYS = (*SCALARS, *(f"series_{k}" for k in (*SERIES, "time")), "inspect_time", "inspect_path", "obj_class",
               "obj_interest", "trace_pose", "trace_node")  # per-method arrays of the results (checkpoints)
MAX_DURATION = 86400.0  # s: one simulated day; the per-decision results grow with it (host memory)
MAX_SEED = 2**32 - 2  # PRNGKey(seed + 1) must fit 32 bits: larger seeds wrap and collide with small ones
# A start whose traversable component is smaller than this (m^2) leaves no method room to move.
MIN_REACHABLE_AREA = 4.0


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


def chunking(num_decisions: int, chunk: int = CHUNK_DECISIONS) -> tuple[int, int]:
    """``(length, count)``: an episode of ``num_decisions`` runs as ``count`` chunks of ``length`` decisions
    (the last one masked where ``count * length > num_decisions``); lengths are as even as possible."""
    if chunk < 1:
        raise ValueError(f"chunk must be >= 1 decisions, got {chunk}")
    count = max(1, -(-num_decisions // chunk))
    return -(-num_decisions // count), count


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


# ----------------------------------------------------------------------------- spec.json and resume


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
