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
      after each decision) and "<method>/node" [K, D] (index into "<method>/nodes", the names of
      that method's graph's behaviours; "nodes" is the SB2G graph's) of episodes 0..K-1,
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

Modules, by job (this one runs the study and re-exports the others' names): ``study_spec`` (the
spec, its errors and constants, the episodes' worlds and fingerprints, spec.json and the resume
checks), ``study_memory`` (the memory estimate and check), ``study_results`` (the results and the
output files, ``load_results``) and ``study_progress`` (the progress line).
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import json
import pathlib
import time
from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import orbax.checkpoint as ocp
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P

from sb2g_jax import compile_cache
from sb2g_jax import episode as ep
from sb2g_jax import methods as registry
from sb2g_jax import behaviors as beh
from sb2g_jax import checks
from sb2g_jax.config import SensorParams, TransitionThresholds

# The parts of a study (the module docstring's "Modules"), re-exported so that ``study.NAME`` works as
# before the split: ``__all__``, and the private names that tests and benchmarks use.
from sb2g_jax.outputs import check_writable
from sb2g_jax.study_spec import (  # noqa: F401
    CHUNK_DECISIONS, MAX_DURATION, MAX_SEED, MIN_REACHABLE_AREA, OFFICE, RESULT_KEYS, SCALARS, SERIES,
    TRACED_EPISODES, DifferentStudyError, NotEmptyError, SpecError, StudySpec, _build_worlds, _check_out,
    _prepare_out, _same_record, _spec_record, _write_record, check_reachable, check_resume,
    chunking, study_worlds, world_fingerprint)
from sb2g_jax.study_memory import (  # noqa: F401
    MEMORY_FRACTION, _BATCH_BYTES_FIXED, _gib, available_memory, check_memory, episode_bytes, memory_plan,
    output_bytes, results_bytes)
from sb2g_jax.study_results import (  # noqa: F401
    _empty_results, _reduce, _write_outputs, details, load_results, summarize, timeseries)
from sb2g_jax.study_progress import ProgressLine, _bar, _batch_label, _clock, _eta

EPISODE_AXIS = "episodes"
TRACE_FIELDS = ("time", "pose", "node", "inspected", "closest_sum", "path_length")  # Trace fields kept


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


class StudyParams(NamedTuple):
    """The traced settings of a study's episodes: shared by all, or one value per episode (sweeps,
    domain randomisation). A field ``None`` is the episode's default, compiled in as a constant
    (``SensorParams.default()``, ``sensor`` for the belief, Table I, ``EpisodeConfig.behavior``, the
    config's ``EpisodeParams``)."""

    sensor: SensorParams | None = None  # the simulated detector (episode.run_episode's params)
    belief_sensor: SensorParams | None = None  # the model the robot believes in (belief_params)
    thresholds: TransitionThresholds | None = None
    behavior: beh.BehaviorParams | None = None
    episode: ep.EpisodeParams | None = None  # the episode's tunable floats (run_episode's episode_params)


# Fields added after studies were first written: hashed only when given, so that the fingerprint of
# an older spec.json (which hashed every other field's name) still matches on resume.
_LATER_FIELDS = ("episode",)
NO_AXES = (None,) * len(StudyParams._fields)


def study_params(spec: StudySpec, *, sensor=None, belief_sensor=None, thresholds=None, behavior=None,
                 episode=None, config: ep.EpisodeConfig | None = None):
    """``(StudyParams, axes)``: the given settings (``None`` where not given: the default), and per
    field ``0`` where it holds one value per episode (every leaf with a leading axis of ``spec.episodes``, the same for
    every method) or ``None`` where it is shared. Concrete values are validated (each episode's).

    ``config`` (default ``EpisodeConfig()``) gives the reference an ``episode`` must match in shape.

    Raises ``SpecError`` naming the field for a wrong type, shape or value.
    """
    params = StudyParams(sensor=sensor, belief_sensor=belief_sensor, thresholds=thresholds, behavior=behavior,
                         episode=episode)
    refs = StudyParams(sensor=SensorParams.default(), belief_sensor=SensorParams.default(),
                       thresholds=TransitionThresholds.default(), behavior=beh.BehaviorParams(),
                       episode=(config or ep.EpisodeConfig()).params())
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
        if value is None and name in _LATER_FIELDS:
            continue
        h.update(name.encode())
        for leaf in jax.tree.leaves(value):
            a = np.ascontiguousarray(np.asarray(leaf, np.float64))
            h.update(str(a.shape).encode() + a.tobytes())
    return h.hexdigest()


@functools.lru_cache(maxsize=8)
def _programs(config: ep.EpisodeConfig, length: int, graph=ep.build_graph, axes=NO_AXES):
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
                                     thresholds=p.thresholds, config=config, graph=graph, behavior=p.behavior,
                                     episode_params=p.episode)
                # Decisions past the episode's end (the last chunk's padding) leave the state as it is.
                s = jax.tree.map(lambda a, b: jnp.where(i < valid, a, b), new, s)
                return s, {k: getattr(rec, k) for k in TRACE_FIELDS}
            return jax.lax.scan(body, state, jnp.arange(length))
        return jax.vmap(one, in_axes=(0, 0, flag_axis(flags), StudyParams(*axes)))(worlds, states, flags, params)

    return jax.jit(init), jax.jit(chunk)


def run_batch(config: ep.EpisodeConfig, worlds, keys, flags: ep.MethodFlags, *, chunk: int = CHUNK_DECISIONS,
              on_chunk: Callable[[int, int], None] | None = None, graph: Callable = ep.build_graph,
              params: StudyParams | None = None, axes: tuple = NO_AXES, cluster=None):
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


def run_study(spec: StudySpec, out_dir, *, progress: Callable[[str], None] | None = print,
              config: ep.EpisodeConfig | None = None, live: Callable[..., None] | None = None,
              chunk: int = CHUNK_DECISIONS, force: bool = False, memory_limit: int | None = None,
              cluster=None, sensor: SensorParams | None = None, belief_sensor: SensorParams | None = None,
              thresholds: TransitionThresholds | None = None, behavior: beh.BehaviorParams | None = None,
              episode: ep.EpisodeParams | None = None) -> dict:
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
      sensor, belief_sensor, thresholds, behavior, episode: the traced settings of the episodes
        (``study_params``): the simulated detector (e.g. one fitted by ``sb2g calibrate``), the model
        the robot believes in (default ``sensor``), the belief-set thresholds, the behaviour settings
        (default ``config.behavior``) and the episode's tunable floats (``episode.EpisodeParams``,
        default ``config.params()``); each shared by all episodes or with a leading axis of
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
                          belief_sensor=belief_sensor, thresholds=thresholds, behavior=behavior, episode=episode)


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


class _Run(NamedTuple):
    """A checked study, ready to run (``_start``): what its batches share."""

    spec: StudySpec
    config: ep.EpisodeConfig  # fitted to the worlds' resolution (episode.config_for)
    chunk: int
    params: StudyParams
    axes: tuple
    batches: list  # spec.batches()
    padded: list  # each batch padded to batch_size by repeating its first episode
    worlds: object  # this process's worlds (_build_worlds)
    rows: dict  # episode -> its row in worlds
    plan: dict  # check_memory's estimate


class _Host(NamedTuple):
    """This process's per-episode inputs as numpy, indexed per batch."""

    interest: np.ndarray
    obj_class: np.ndarray
    worlds: object
    keys: np.ndarray


def _run_study(spec: StudySpec, out: pathlib.Path, job, *, progress, config, live, chunk, force,
               memory_limit, sensor, belief_sensor, thresholds, behavior, episode) -> dict:
    given = dict(sensor=sensor, belief_sensor=belief_sensor, thresholds=thresholds, behavior=behavior, episode=episode)
    run = _start(spec, out, job, config=config, chunk=chunk, force=force, memory_limit=memory_limit, given=given)
    say = progress or (lambda _: None)
    if live is None:
        live = ProgressLine() if progress is not None else (lambda text, done=False: None)

    mngr, start, results = _open_checkpoints(out, spec, job, say)
    start = int(job.broadcast("resume point", str(start) if job.is_writer else None))
    if start < len(run.batches):
        results = _run_batches(run, job, mngr, start, results, say=say, live=live)
    if not job.is_writer:  # process 0's summary, once its outputs are written
        return json.loads(job.broadcast("summary", None))
    mngr.close()
    summary = _write_outputs(out, spec, results, node_names(spec, run.config))
    job.broadcast("summary", json.dumps(summary))
    say(f"study done: {out / 'summary.json'}")
    return summary


def node_names(spec: StudySpec, config: ep.EpisodeConfig) -> dict:
    """``{method: its graph's node names}`` (index order of the trace's ``node``)."""
    return {m: tuple(b.name for b in registry.get(m).graph(config).behaviors) for m in spec.methods}


def _start(spec: StudySpec, out: pathlib.Path, job, *, config, chunk, force, memory_limit, given) -> _Run:
    """Checks the study (the spec, the settings, the worlds and the memory in every process, the output
    folder in process 0); once every process has passed, process 0 writes spec.json unless the study
    resumes. A refusal anywhere writes nothing."""
    spec.validate()
    config = dataclasses.replace(config or ep.EpisodeConfig(), duration=float(spec.duration)).validate()
    chunking(config.num_decisions, chunk)  # validates chunk
    params, axes = study_params(spec, **given, config=config)
    record = _spec_record(spec, config)
    if any(v is not None for v in given.values()):
        record["parameters"] = _params_fingerprint(params)
    job.check_study({**record, "chunk": chunk})  # the same study (worlds' fingerprints included) everywhere
    if job.is_writer:  # only process 0 touches out_dir
        check_resume(out, record)  # before building worlds: a refusal costs nothing
    batches = spec.batches()
    bs = spec.batch_size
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
    return _Run(spec, config, chunk, params, axes, batches, padded_batches, worlds, rows, plan)


def _run_batches(run: _Run, job, mngr, start: int, results, *, say, live):
    """Runs batches ``start`` .. of the study, each checkpointed (process 0) before the next starts;
    returns the results (process 0's; ``None`` elsewhere)."""
    spec, plan, total = run.spec, run.plan, len(run.batches)
    say(f"memory: about {_gib(plan['episode'])} per episode, {_gib(plan['batch'])} per batch of {spec.batch_size} "
        f"({_gib(plan['limit'])} allowed, {MEMORY_FRACTION:.0%} of the {plan['where']})")
    if results is None and job.is_writer:
        results = _empty_results(spec, run.config.num_decisions, int(run.worlds.obj_mask.shape[1]))
    host = _Host(interest=np.asarray(jax.vmap(ep.interest_mask)(run.worlds)),
                 obj_class=np.asarray(run.worlds.obj_class), worlds=jax.tree.map(np.asarray, run.worlds),
                 keys=np.asarray(episode_keys(spec)))
    length, count = chunking(run.config.num_decisions, run.chunk)
    t0, chunk_walls = time.perf_counter(), []
    for step in range(start, total):
        items = run.batches[step]
        label = _batch_label(items)
        if step == start:
            live(f"batch {step + 1}/{total} {label}: {compile_cache.compiling_note()}, then "
                 f"{count} chunk(s) of {length} decisions")
        report = _chunk_reporter(run, step, label, live, t0, chunk_walls)
        r, trace = _batch(run, job, host, step, report)
        if job.is_writer:
            _store(results, items, r, trace)
            mngr.save(step + 1, args=ocp.args.StandardSave({"next_batch": np.asarray(step + 1, np.int64),
                                                            "results": results}))
            mngr.wait_until_finished()
        job.barrier(f"checkpoint of batch {step + 1}/{total}")  # nobody runs ahead of the checkpoint
        wall = time.perf_counter() - t0
        # As the live line: from the chunks after the first (which compiled), not the wall so far.
        eta = _eta(chunk_walls, (total - step - 1) * count)
        say(f"{label} (batch {step + 1}/{total}): {len(items) * spec.duration:.0f} simulated s "
            f"in this batch, wall {wall:.1f} s, ETA {_clock(eta)} (compile excluded)")
    return results


def _batch(run: _Run, job, host: _Host, step: int, report):
    """Runs batch ``step`` on this process's rows; returns its reduced results and trace, the whole
    batch's on process 0 (``Cluster.gather_batch``) and ``None`` elsewhere."""
    bs, padded = run.spec.batch_size, run.padded[step]
    mine = padded[job.rows(bs)]  # this process's rows (all of them in a single process)
    idx = np.array([run.rows[i] for _, i in mine])  # into this process's worlds (and interest, obj_class)
    k_b = job.put(host.keys[np.array([i for _, i in mine])], bs)
    w_b = job.put(jax.tree.map(lambda a: a[idx], host.worlds), bs)
    if len({m for m, _ in padded}) == 1:
        # One method: its flags are shared by the batch, so per-method work (the search
        # planner) is a real branch instead of a per-episode select.
        f_b = ep.method_flags(padded[0][0])
    else:
        f_b = job.put(jax.tree.map(np.asarray, stack_flags([m for m, _ in mine])), bs)
    episodes = np.array([i for _, i in mine])  # the settings are per episode, as the keys
    p_b = StudyParams(*[v if a is None else job.put(jax.tree.map(lambda x: np.asarray(x)[episodes], v), bs)
                        for v, a in zip(run.params, run.axes)])
    metrics, trace = run_batch(run.config, w_b, k_b, f_b, chunk=run.chunk, on_chunk=report, cluster=job,
                               graph=registry.get(padded[0][0]).graph, params=p_b, axes=run.axes)
    r = _reduce(metrics, trace, host.interest[idx], host.obj_class[idx])
    # Process 0 gets the whole batch, the others None.
    return job.gather_batch(f"results of batch {step + 1}/{len(run.batches)}", r, trace, mine)


def _chunk_reporter(run: _Run, step: int, label: str, live, t0: float, chunk_walls: list):
    """``run_batch``'s ``on_chunk`` for batch ``step``: adds each chunk's wall time to ``chunk_walls``
    (shared by the study's batches) and updates the live line."""
    total, items = len(run.batches), run.batches[step]
    length, count = chunking(run.config.num_decisions, run.chunk)
    t_chunk = [time.perf_counter()]

    def report(done, num):
        now = time.perf_counter()
        chunk_walls.append(now - t_chunk[0])
        t_chunk[0] = now
        # The first chunk of this process includes compilation: estimate from the others.
        left = (count - -(-done // length)) + (total - step - 1) * count
        eta = _eta(chunk_walls, left)
        sim_s = done * run.config.planner.dt
        live(f"batch {step + 1}/{total} {_bar(done / num)} {label}: {sim_s:.0f}/{run.spec.duration:.0f} "
             f"simulated s x {len(items)} episodes, wall {_clock(now - t0)}, ETA {_clock(eta)}",
             done=done == num)

    return report


def _store(results: dict, items, r: dict, trace: dict) -> None:
    """Writes a gathered batch's rows into the study's results, in place (the padding rows are dropped)."""
    for j, (m, i) in enumerate(items):
        for key, v in r.items():
            results[m][key][i] = v[j]
        if i < TRACED_EPISODES:
            results[m]["trace_pose"][i] = trace["pose"][j]
            results[m]["trace_node"][i] = trace["node"][j]


__all__ = ["StudySpec", "SpecError", "DifferentStudyError", "NotEmptyError", "world_fingerprint",
           "check_reachable", "check_resume", "check_memory", "memory_plan", "episode_bytes", "results_bytes",
           "output_bytes", "available_memory", "check_writable", "MAX_DURATION", "MAX_SEED", "MIN_REACHABLE_AREA",
           "MEMORY_FRACTION", "run_study", "run_batch", "StudyParams", "study_params", "NO_AXES", "stack_flags",
           "batch_sharding", "batch_put", "chunking", "load_results", "ProgressLine",
           "maybe_initialize_distributed", "study_worlds", "episode_keys", "summarize", "timeseries", "details",
           "TRACED_EPISODES", "CHUNK_DECISIONS", "OFFICE", "SERIES", "SCALARS", "RESULT_KEYS"]
