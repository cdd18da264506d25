"""The ``sb2g`` commands that run and draw studies: ``demo``, ``study`` (its TOML config, the
flags to a StudySpec, joining a multi-process job) and ``plot``, each with its subcommand parser."""

from __future__ import annotations

import argparse
import pathlib
import time

from sb2g_jax.cli_common import (_DEMO_DURATION, _FLAGS, _MAX_DURATION, _MAX_SEED, _JobError, _UsageError,
                                 _check_duration, _check_out_folder, _check_seed, _check_study_out, _clock,
                                 _enable_cache, _import_modules, _load_sensor, _methods, _quiet_mjx_import,
                                 _record_compile, _resolve_world, _spec_message, _use_maps_dir, _writable)

# The TOML keys of sb2g study --config and the StudySpec field each sets.
_STUDY_KEYS = {"methods": "methods", "episodes": "episodes", "duration": "duration", "world": "worlds",
               "seed": "seed", "batch_size": "batch_size", "mix_methods": "mix_methods", "floors": "floors"}
_TOML_TYPES = {"methods": "names", "world": "names", "episodes": "int", "seed": "int", "batch_size": "int",
               "duration": "number", "mix_methods": "bool", "floors": "int"}


# ----------------------------------------------------------------------------------------- demo


def _cmd_demo(args: argparse.Namespace) -> int:
    if args.belief:
        from sb2g_jax import demo

        demo.run_belief(seed=_check_seed(args.seed) if args.seed is not None else 0)
        return 0
    _check_duration(args.duration)
    seed = _check_seed(args.seed) if args.seed is not None else 0
    out = pathlib.Path(args.out)
    _check_out_folder(out)
    methods = _methods(args.methods)
    _check_study_out(out, args.force, "demo")
    _enable_cache(args)
    from sb2g_jax import compile_cache, demo, study

    clock = compile_cache.CompileClock()
    try:
        result = demo.run(duration=args.duration, seed=seed, out_dir=out, methods=methods, force=args.force)
    except study.SpecError as err:
        raise _UsageError(_spec_message(err)) from err
    except study.DifferentStudyError as err:
        what = "; ".join(f"{_FLAGS.get(f, f)}: {d}" for f, d in err.differences)
        raise _UsageError(f"{out} holds other results ({what}); use another --out or the same flags") from err
    except study.NotEmptyError as err:
        raise _UsageError(f"--out {out} is not empty and holds no demo; use another --out, or --force to write "
                          "into it") from err
    except OSError as err:
        raise _UsageError(f"--out {out}: {err.strerror or err}") from err
    _record_compile(clock)
    print(f"done in {_clock(result['wall'])} wall ({compile_cache.summary(clock)})")
    return 0


# ----------------------------------------------------------------------------------------- plot


def _cmd_plot(args: argparse.Namespace) -> int:
    from sb2g_jax import plots

    out = pathlib.Path(args.out) if args.out else None
    if out is not None:
        _check_out_folder(out)
    try:
        data = plots.load(args.results)
    except plots.NotAStudyError as err:
        raise _UsageError(str(err)) from err
    k = data.details["world/occupancy"].shape[0]
    if not 0 <= args.episode < k:
        raise _UsageError(f"--episode must be in 0..{k - 1} (the episodes whose paths the study kept)")
    _writable(out if out is not None else data.path / "figures", 2**20, "--out")
    try:
        written = plots.write_figures(args.results, out, episode=args.episode)
    except OSError as err:
        raise _UsageError(f"--out: cannot write the figures ({err.strerror or err})") from err
    for p in written:
        print(p)
    return 0


# ---------------------------------------------------------------------------------------- study


def _toml_kind(value) -> str:
    kinds = ((bool, "a boolean"), (int, "an integer"), (float, "a float"), (str, "a string"), (list, "an array"),
             (dict, "a table"))
    return next((name for t, name in kinds if isinstance(value, t)), type(value).__name__)


def _toml_type_error(key: str, value) -> str | None:
    """Why a TOML value has the wrong type for ``key`` (no conversions: 2.7 is not an int, true not 1), or None."""
    want = _TOML_TYPES[key]
    is_int = isinstance(value, int) and not isinstance(value, bool)
    if want == "int" and not is_int:
        return f"must be an integer, got {value!r} ({_toml_kind(value)})"
    if want == "number" and not (is_int or isinstance(value, float)):
        return f"must be a number of seconds, got {value!r} ({_toml_kind(value)})"
    if want == "bool" and not isinstance(value, bool):
        return f"must be true or false, got {value!r} ({_toml_kind(value)})"
    if want == "names" and not (isinstance(value, str) or (
            isinstance(value, list) and value and all(isinstance(v, str) for v in value))):
        return f"must be a string (comma separated) or an array of strings, got {value!r} ({_toml_kind(value)})"
    return None


def _read_toml(path: pathlib.Path) -> dict:
    import tomllib

    if not path.is_file():
        raise _UsageError(f"--config: no such file: {path}")
    try:
        text = path.read_bytes().decode("utf-8")
    except UnicodeDecodeError as err:
        raise _UsageError(f"--config {path}: not UTF-8 text (byte {err.start}); a TOML file must be UTF-8") from err
    except OSError as err:
        raise _UsageError(f"--config {path}: cannot read it ({err.strerror})") from err
    try:
        values = tomllib.loads(text)
    except tomllib.TOMLDecodeError as err:
        raise _UsageError(f"--config {path}: not valid TOML: {err}") from err
    unknown = sorted(set(values) - set(_STUDY_KEYS))
    if unknown:
        raise _UsageError(f"--config {path}: unknown keys {unknown}; allowed: {list(_STUDY_KEYS)}")
    for key, value in values.items():
        why = _toml_type_error(key, value)
        if why:
            raise _UsageError(f"--config {path}: {key} {why}")
    return values


def _names(value) -> tuple:
    return tuple(v.strip() for v in value.split(",")) if isinstance(value, str) else tuple(value)


def _study_spec(args: argparse.Namespace):
    """The StudySpec from flags over an optional TOML file (flags win); one-line errors name the flag
    or the TOML key that was given."""
    values, names = {}, dict(_FLAGS)
    if args.config:
        path = pathlib.Path(args.config)
        values = _read_toml(path)
        names.update({field: f"--config {path}: {key}" for key, field in _STUDY_KEYS.items() if key in values})
    for key, field in _STUDY_KEYS.items():
        flag = getattr(args, key)
        if flag is not None:
            values[key] = flag
            names[field] = _FLAGS[field]
    # Range checks that need no JAX first (StudySpec.validate repeats them), so that a bad value is
    # refused in a moment.
    ranges = {"episodes": (1, None, "an integer >= 1"), "batch_size": (1, None, "an integer >= 1"),
              "floors": (1, None, "an integer >= 1"),
              "seed": (0, _MAX_SEED, f"an integer in [0, {_MAX_SEED}]"),
              "duration": (0, _MAX_DURATION, f"a number of seconds in (0, {_MAX_DURATION:g}]")}
    for key, (lo, hi, allowed) in ranges.items():
        v = values.get(key)
        if v is not None and not ((v > lo if key == "duration" else v >= lo) and (hi is None or v <= hi)):
            raise _UsageError(f"{names[_STUDY_KEYS[key]]} must be {allowed}, got {v:g}"
                              if isinstance(v, float) else f"{names[_STUDY_KEYS[key]]} must be {allowed}, got {v}")
    _use_maps_dir(args)
    _quiet_mjx_import()
    from sb2g_jax import episode as ep
    from sb2g_jax import study

    _import_modules(getattr(args, "imports", None))
    methods = _names(values.get("methods", ",".join(ep.METHODS)))
    worlds = tuple(_resolve_world(w, names["worlds"]) for w in _names(values.get("world", "office")))
    episodes = values.get("episodes", 20)
    batch = values.get("batch_size", min(episodes, 20) if isinstance(episodes, int) else 20)
    spec = study.StudySpec(methods=methods, worlds=worlds, episodes=episodes, duration=values.get("duration", 700.0),
                           seed=values.get("seed", 0), batch_size=batch, mix_methods=values.get("mix_methods", False),
                           floors=values.get("floors"))
    try:
        return spec.validate(), names
    except study.SpecError as err:
        raise _UsageError(_spec_message(err, names)) from err


def _summary_line(method: str, row: dict) -> str:
    """One method's line of the study summary; no interval where summary.json has null (one episode)."""
    ci = row["inspected_ci95"]
    spread = f"+-{ci:.2f}" if ci is not None else "no interval: one episode"
    n = row["episodes"]
    return f"  {method}: inspected {row['inspected_mean']:.2f} ({spread}) over {n} episode{'s' if n != 1 else ''}"


def _cmd_study(args: argparse.Namespace) -> int:
    cluster = _join(args)  # first: jax.distributed.initialize must precede every other JAX call
    writer = cluster is None or cluster.is_writer  # only process 0 touches --out
    out = pathlib.Path(args.out)
    try:
        if writer:
            _check_out_folder(out)
        spec, names = _study_spec(args)  # the flags first, then the folder
        sensor = _load_sensor(args.sensor) if args.sensor is not None else None
        if writer:
            _check_study_out(out, args.force)
    except _UsageError as err:
        if cluster is not None:  # the other processes stop at their next sync point
            cluster.abort(str(err))
        raise
    _enable_cache(args)
    from sb2g_jax import compile_cache, distributed, study

    if cluster is not None:
        print(_process_line(cluster, out), flush=True)
    line = study.ProgressLine()
    t0, clock = time.perf_counter(), compile_cache.CompileClock()
    try:
        summary = study.run_study(spec, out, progress=lambda s: line(s, done=True), live=line, force=args.force,
                                  cluster=cluster, sensor=sensor)
    except study.SpecError as err:
        raise _UsageError(_spec_message(err, names)) from err
    except study.DifferentStudyError as err:
        what = "; ".join(f"{names.get(f, f)}: {d}" for f, d in err.differences)
        raise _UsageError(f"{out} holds a different study ({what}); use another --out, or the settings it was "
                          "started with to resume it") from err
    except study.NotEmptyError as err:
        shown = ", ".join(err.entries[:4]) + (" ..." if len(err.entries) > 4 else "")
        hint = ("it holds checkpoints of an unknown study: use another --out" if "checkpoints" in err.entries else
                "use another --out, or --force to write the study's files into it")
        raise _UsageError(f"--out {out} is not empty ({shown}) and holds no study; {hint}") from err
    except OSError as err:
        started = (out / "spec.json").is_file()  # else it was refused before the start: nothing to resume
        hint = " (rerunning the same command resumes from the last finished batch)" if started else ""
        raise _UsageError(f"--out: {err.strerror or err}{hint}") from err
    except distributed.DistributedError as err:
        raise _JobError(str(err)) from err
    if not writer:
        print(f"{cluster.label}: done; process 0 wrote the results to {out}")
        return 0
    _record_compile(clock)
    for method, row in summary.items():
        print(_summary_line(method, row))
    print(f"results in {out}/summary.json, episodes.csv, timeseries.npz, details.npz; figures: sb2g plot {out}")
    print(f"done in {_clock(time.perf_counter() - t0)} wall ({compile_cache.summary(clock)})")
    return 0


_JOIN_FLAGS = {"coordinator": "--coordinator", "num_processes": "--num-processes", "process_id": "--process-id",
               "init_timeout": "--init-timeout", "sync_timeout": "--sync-timeout",
               "heartbeat_timeout": "--heartbeat-timeout"}


def _join(args: argparse.Namespace):
    """Joins the multi-process job that the flags, ``SB2G_*`` variables or a SLURM / Open MPI step
    describe (``distributed.initialize``) and returns its ``Cluster``; ``None`` for one process."""
    import dataclasses

    from sb2g_jax import distributed as dist

    try:
        base = dist.DistributedConfig.from_env()
    except ValueError as err:
        raise _UsageError(str(err)) from err
    given = {k: getattr(args, k) for k in _JOIN_FLAGS if getattr(args, k) is not None}
    explicit = any(k in given for k in ("coordinator", "num_processes", "process_id"))
    if not (explicit or args.distributed or base is not None or dist.cluster_env_detected()):
        return None
    config = dataclasses.replace(base or dist.DistributedConfig(), **given)
    try:
        config.validate()
    except ValueError as err:
        text = str(err)
        for field, flag in _JOIN_FLAGS.items():
            text = text.replace(field, flag)
        raise _UsageError(text) from err
    try:
        return dist.initialize(config)
    except (ValueError, RuntimeError) as err:  # no cluster environment to fill in what the flags leave out
        raise _UsageError(f"cannot join a multi-process job: {err} (give --coordinator, --num-processes and "
                          "--process-id, or run under srun / mpirun)") from err


def _process_line(cluster, out) -> str:
    import socket

    import jax

    role = f"writes {out}" if cluster.is_writer else f"process 0 writes {out}"
    return (f"{cluster.label} on {socket.gethostname()}: {jax.local_device_count()} of {jax.device_count()} "
            f"{jax.default_backend()} devices; {role}")


# --------------------------------------------------------------------------------------- parser


def _add_demo(sub, cache) -> None:
    """The ``sb2g demo`` subcommand."""
    demo = sub.add_parser(
        "demo", parents=[cache], help="the four methods on the default office in one vmapped call, then figures "
                                      "and a table",
        description="One episode of the default two-floor office per method (sb2g, coverage, coverage_inspect, "
                    "oracle), all four in ONE vmapped batch (one compilation), then the three figures (robot paths, "
                    "inspection progress, per-object time and distance) and a table of the per-method metrics. "
                    f"About 4-5 minutes on a 2-core CPU at the default --duration ({_DEMO_DURATION:g} s simulated), "
                    "half of it compiling; a second run takes the compiled program from the cache. What it shows: "
                    "how each method explores and what it inspects in one office. What it cannot show: the paper's "
                    "comparison, which needs 700 s episodes over many offices (sb2g study runs those, checkpointed). "
                    "The output folder is a study folder: sb2g plot redraws its figures.")
    demo.add_argument("--duration", type=float, default=_DEMO_DURATION,
                      help=f"simulated seconds per episode, in (0, {_MAX_DURATION:g}] (default {_DEMO_DURATION:g}; "
                           "the paper's are 700)")
    demo.add_argument("--seed", type=int, default=None,
                      help=f"random seed of the office and the episodes, in [0, {_MAX_SEED}] (default 0)")
    demo.add_argument("--out", default="sb2g_demo", help="output folder (default ./sb2g_demo); rerunning reuses it")
    demo.add_argument("--methods", default="sb2g,coverage,coverage_inspect,oracle",
                      help="comma list of the methods to run (default all four)")
    demo.add_argument("--force", action="store_true", help="write into a non-empty --out that holds no demo")
    demo.add_argument("--belief", action="store_true",
                      help="instead: the scripted demo of the belief core alone (a corridor walk, a few seconds)")
    demo.set_defaults(func=_cmd_demo)


def _add_study(sub, cache, maps_dir) -> None:
    """The ``sb2g study`` subcommand."""
    st = sub.add_parser(
        "study", parents=[cache, maps_dir], help="run a batched, checkpointed Monte Carlo study (resumes from --out)",
        description="Runs --episodes episodes of each method (each its own world and seed) as batches of vmapped "
                    "episodes, sharded over the devices (of several processes: see below) and checkpointed after "
                    "every batch, then writes summary.json, episodes.csv, timeseries.npz and details.npz to --out "
                    "(sb2g plot draws the figures). Every input is checked before anything runs or is written: "
                    "values, worlds (maps readable, room to move), the memory of a batch, the output folder. "
                    "Rerunning the same command "
                    "resumes an interrupted study; a folder holding another study (other settings, or other map "
                    "files: they are identified by their contents, not their paths) is refused. Example, the "
                    "paper's comparison: sb2g study --methods sb2g,coverage_inspect,coverage --episodes 5 "
                    "--duration 700 --out runs/paper")
    st.add_argument("--methods", default=None,
                    help="comma list of registered methods: sb2g,coverage,coverage_inspect,oracle (default all four) "
                         "and your own (see --import)")
    st.add_argument("--sensor", default=None, metavar="FIT.json",
                    help="the detector's sensor model for every episode (a SensorParams JSON, e.g. the fit "
                         "sb2g calibrate writes): simulated and believed (default DESIGN's)")
    st.add_argument("--import", dest="imports", action="append", default=None, metavar="MODULE",
                    help="import this Python module first (repeatable), e.g. one that registers your own methods "
                         "with sb2g_jax.methods.register")
    st.add_argument("--episodes", type=int, default=None, help="episodes per method, >= 1 (default 20)")
    st.add_argument("--duration", type=float, default=None,
                    help=f"seconds per episode, in (0, {_MAX_DURATION:g}] (default 700)")
    st.add_argument("--world", default=None,
                    help="comma list of 'office', map names (sb2g maps) or ROS map YAML paths (default office); "
                         "a.yaml+b.yaml is one world with one plan per floor")
    st.add_argument("--floors", type=int, default=None,
                    help="floors of every world, >= 1: a map's plan is copied on each, joined by staircases "
                         "(default: the office's 2, a map's 1)")
    st.add_argument("--seed", type=int, default=None, help=f"random seed, in [0, {_MAX_SEED}] (default 0)")
    st.add_argument("--batch-size", dest="batch_size", type=int, default=None,
                    help="episodes per vmapped batch, a multiple of the device count (default min(episodes, 20))")
    st.add_argument("--mix-methods", dest="mix_methods", action="store_const", const=True, default=None,
                    help="let a batch hold episodes of several methods (e.g. --episodes 5 --batch-size 15 runs "
                         "three methods in one vmapped call)")
    st.add_argument("--config", default=None,
                    help="UTF-8 TOML file with any of methods, episodes, duration, world, seed, batch_size, "
                         "mix_methods (flags win; values must have the right type: episodes = 5, not 5.0 or \"5\")")
    st.add_argument("--out", required=True, help="output folder; rerunning the same command resumes")
    st.add_argument("--force", action="store_true",
                    help="write into a non-empty --out that holds no study (files of the same names are replaced)")
    mp_ = st.add_argument_group(
        "several processes (jax.distributed)",
        "Run the study as N cooperating processes, each started with the same flags plus its --process-id: "
        "every batch is split over all processes' devices and process 0 writes --out. Under srun or mpirun "
        "with several tasks this happens without these flags.")
    mp_.add_argument("--coordinator", default=None, metavar="HOST:PORT",
                     help="address of process 0, which serves the coordination service there")
    mp_.add_argument("--num-processes", dest="num_processes", type=int, default=None, help="number of processes")
    mp_.add_argument("--process-id", dest="process_id", type=int, default=None, help="this process, 0..N-1")
    mp_.add_argument("--distributed", action="store_true",
                     help="join a job whose settings JAX detects from the cluster (SLURM, Open MPI, Cloud TPU, ...)")
    mp_.add_argument("--init-timeout", dest="init_timeout", type=float, default=None,
                     help="seconds for all processes to join (default 300)")
    mp_.add_argument("--sync-timeout", dest="sync_timeout", type=float, default=None,
                     help="seconds a process waits for the others once per batch (default 600)")
    mp_.add_argument("--heartbeat-timeout", dest="heartbeat_timeout", type=float, default=None,
                     help="seconds without heartbeats before a process counts as dead and the job stops (default 100)")
    st.set_defaults(func=_cmd_study)


def _add_plot(sub) -> None:
    """The ``sb2g plot`` subcommand."""
    pl = sub.add_parser("plot", help="write the figures of a finished study folder (PNG and SVG)",
                        description="Writes paths.png/.svg (robot paths per method over the floor plan, coloured by "
                                    "behaviour), progress.png/.svg (objects inspected and sum of closest distances "
                                    "over time, 95%% intervals) and objects.png/.svg (time and distance to the k-th "
                                    "inspected object) from a folder written by sb2g study or sb2g demo; prints "
                                    "their paths.")
    pl.add_argument("results", help="a finished study folder (spec.json, summary.json, timeseries.npz, details.npz)")
    pl.add_argument("--out", default=None, help="output folder (default RESULTS/figures)")
    pl.add_argument("--episode", type=int, default=0,
                    help="which of the episodes with kept paths the paths figure shows (default 0; a study keeps 2)")
    pl.set_defaults(func=_cmd_plot)


