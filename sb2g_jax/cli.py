"""The ``sb2g`` command.

Subcommands: ``demo`` (the four methods on the default office, then the figures), ``study`` (a
batched, resumable Monte Carlo study), ``plot`` (the figures of a study folder), ``bench`` (a quick
benchmark with baselines), ``maps`` (the usable worlds; validates a user's map), ``collect``
(detection logs from the simulator), ``calibrate`` (fit the observation model to a log).

Conventions:

* A wrong flag or input prints ONE line ``sb2g CMD: error: ...`` naming the flag (or the TOML key
  and file) and its allowed range, exits with status 2, and writes nothing: every input (values,
  files, worlds, memory, output folder writability and free space) is checked before the work
  starts, and before JAX compiles anything.
* ``sb2g study`` as one of several processes (``--coordinator`` ...): a process that joins, finds
  its inputs bad, or refuses the study reports it as above and tells the others, which stop with
  one line ``sb2g study: error: process I of N: ...`` and exit status 3 (likewise a disagreement
  between the processes or one that does not answer in time).
* Ctrl-C prints one line saying how to go on (a study or demo resumes from its last checkpoint
  when the same command is rerun) and exits with status 130, the shell's code for SIGINT.
* Progress goes to stderr (one stream); results, tables and the final line with the wall time
  go to stdout.
* Commands that compile (demo, study, collect, calibrate) use JAX's persistent compilation cache
  in a user cache folder (``compile_cache.default_dir()``; ``--no-cache`` turns it off), so a
  repeat or a resume skips the compile. ``bench`` does not: it reports compile times.
"""

from __future__ import annotations

import argparse
import contextlib
import math
import os
import pathlib
import sys
import time

# Kept here (and checked equal to study's by a test) so that bad values are refused before JAX loads.
_DEMO_DURATION = 200.0  # = demo.DEFAULT_DURATION
_MAX_DURATION = 86400.0  # = study.MAX_DURATION
_MAX_SEED = 2**32 - 2  # = study.MAX_SEED
_MAX_FRAMES = 10_000_000  # collect: about 20 rows a frame at most, ~3 KB of log per frame
_LOG_BYTES_PER_FRAME = 500  # collect: a typical log (a few in-view candidates a frame, 17 columns)

# What the user typed for each StudySpec field, for messages.
_FLAGS = {"methods": "--methods", "worlds": "--world", "episodes": "--episodes", "duration": "--duration",
          "seed": "--seed", "batch_size": "--batch-size", "mix_methods": "--mix-methods", "floors": "--floors",
          "episode_config": "episode settings", "spec": "spec.json"}
# The TOML keys of sb2g study --config and the StudySpec field each sets.
_STUDY_KEYS = {"methods": "methods", "episodes": "episodes", "duration": "duration", "world": "worlds",
               "seed": "seed", "batch_size": "batch_size", "mix_methods": "mix_methods", "floors": "floors"}
_TOML_TYPES = {"methods": "names", "world": "names", "episodes": "int", "seed": "int", "batch_size": "int",
               "duration": "number", "mix_methods": "bool", "floors": "int"}


class _UsageError(Exception):
    """A bad input detected after parsing: reported in one line, exit status 2."""


class _JobError(Exception):
    """A multi-process study that cannot go on (distributed.DistributedError): one line, exit status 3."""


class _Parser(argparse.ArgumentParser):
    """argparse with a one-line error (no usage block): ``sb2g study: error: ...; see sb2g study --help``."""

    def error(self, message):
        self.exit(2, f"{self.prog}: error: {message}; see {self.prog} --help\n")


def _version() -> str:
    from importlib import metadata

    def v(name):
        try:
            return metadata.version(name)
        except metadata.PackageNotFoundError:
            return "?"

    return f"sb2g {v('sb2g_jax')} (jax {v('jax')}, mujoco-mjx {v('mujoco-mjx')}, python {sys.version.split()[0]})"


# ------------------------------------------------------------------------------- input checks


def _check_seed(value, flag: str = "--seed") -> int:
    if not 0 <= value <= _MAX_SEED:
        raise _UsageError(f"{flag} must be an integer in [0, {_MAX_SEED}], got {value}")
    return value


def _check_duration(value, flag: str = "--duration") -> float:
    if not (math.isfinite(value) and 0 < value <= _MAX_DURATION):
        raise _UsageError(f"{flag} must be a number of seconds in (0, {_MAX_DURATION:g}], got {value:g}")
    return value


def _check_out_folder(path: pathlib.Path, flag: str = "--out") -> None:
    if path.exists() and not path.is_dir():
        raise _UsageError(f"{flag} {path} exists and is not a folder")


def _check_study_out(out: pathlib.Path, force: bool, what: str = "study") -> None:
    """The output folder checks of ``study.run_study`` that need no JAX (it repeats them): a file, a
    non-empty folder holding no study (unless ``force``), checkpoints without a spec.json, not writable."""
    _check_out_folder(out)
    if out.is_dir() and not (out / "spec.json").is_file():
        entries = sorted(p.name for p in out.iterdir() if p.name != ".spec.json.tmp")
        shown = ", ".join(entries[:4]) + (" ..." if len(entries) > 4 else "")
        if "checkpoints" in entries:
            raise _UsageError(f"--out {out} holds checkpoints but no spec.json (an unknown {what}); use another --out")
        if entries and not force:
            raise _UsageError(f"--out {out} is not empty ({shown}) and holds no {what}; use another --out, or --force "
                              f"to write the {what}'s files into it")
    _writable(out, 2**20, "--out")


def _writable(folder: pathlib.Path, need_bytes: int, flag: str) -> None:
    """Refuses (one line) an output place that cannot be written or lacks ``need_bytes`` free, before the work."""
    from sb2g_jax.outputs import check_writable

    try:
        check_writable(folder, need_bytes)
    except OSError as err:
        raise _UsageError(f"{flag}: {err.strerror or err}") from err


def _use_maps_dir(args) -> None:
    if getattr(args, "maps_dir", None):
        d = pathlib.Path(args.maps_dir)
        if not d.is_dir():
            raise _UsageError(f"--maps-dir {d} is not a folder")
        os.environ["SB2G_MAPS_DIR"] = str(d)


def _resolve_world(name: str, flag: str = "--world") -> str:
    """A registered world ('office', users' own), an existing map YAML path, or the name of a map
    folder in the maps dir (-> its YAML);
    several joined by '+' are one world with one plan per floor (each resolved)."""
    from sb2g_jax import world

    if name in world.world_generators():  # office and users' registered worlds (--import)
        return name
    if "+" in name:
        return "+".join(_resolve_world(part.strip(), flag) for part in name.split("+"))
    p = pathlib.Path(name)
    if p.suffix.lower() in (".yaml", ".yml"):
        if not p.is_file():
            raise _UsageError(f"{flag}: no such map YAML file: {p}")
        return str(p)
    yaml = world.builtin_map_yaml(name)
    if yaml is None:
        raise _UsageError(f"{flag} must be 'office', a map name listed by sb2g maps, or a ROS map YAML file, "
                          f"got {name!r}")
    return str(yaml)


def _load_world(spec: str, seed: int, flag: str = "--world"):
    import jax

    from sb2g_jax import world

    path = _resolve_world(spec, flag)
    key = jax.random.PRNGKey(seed)
    if path == "office":
        return world.office(key)
    try:
        return world.from_ros_map(path, key)
    except (ValueError, FileNotFoundError) as err:
        raise _UsageError(f"{flag} {spec}: {err}") from err


def _load_sensor(path):
    from sb2g_jax import SensorParams
    from sb2g_jax import calibrate as cal

    if path is None:
        return SensorParams.default()
    p = pathlib.Path(path)
    if not p.is_file():
        raise _UsageError(f"--sensor: no such file: {p}")
    try:
        return cal.read_sensor_json(p)
    except (ValueError, TypeError, KeyError, OSError) as err:
        raise _UsageError(f"--sensor {p}: {err}") from err


def _methods(text: str) -> tuple:
    _quiet_mjx_import()
    from sb2g_jax import methods as registry

    methods = tuple(m.strip() for m in text.split(","))
    known = registry.names()
    bad = [m for m in methods if m not in known]
    if bad or not methods or len(set(methods)) != len(methods):
        raise _UsageError(f"--methods must be distinct names from {','.join(known)}, got {text!r}")
    return methods


def _import_modules(modules) -> None:
    """``--import``: the user's modules, where their own methods are registered (``methods.register``)."""
    import importlib

    for name in modules or ():
        try:
            importlib.import_module(name)
        except Exception as err:  # any failure of the user's module is a one-line usage error
            raise _UsageError(f"--import {name}: {type(err).__name__}: {err}") from err


def _quiet_mjx_import() -> None:
    """Imports MuJoCo MJX the way ``sim`` does, with its notices about optional backends it did not
    find ("Failed to import warp", printed to stdout) kept off the command's output, which holds
    results. Before any other import of MJX: a later one finds the module loaded and prints nothing."""
    from sb2g_jax import sim  # noqa: F401


def _enable_cache(args) -> None:
    from sb2g_jax import compile_cache

    _quiet_mjx_import()

    if getattr(args, "no_cache", False):
        import jax

        jax.config.update("jax_enable_compilation_cache", False)
        jax.config.update("jax_compilation_cache_dir", None)
    else:
        compile_cache.enable()


def _clock(seconds: float) -> str:
    from sb2g_jax.study_progress import _clock as clock

    return clock(seconds)


def _spec_message(err, names=_FLAGS) -> str:
    return f"{names.get(err.field, err.field)} {err.detail}"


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


def _record_compile(clock) -> None:
    """Remembers this run's tracing + compile time for the next "compiling (first run: about N s ...)"."""
    from sb2g_jax import compile_cache

    if clock.seconds > 5:
        compile_cache.record(clock.seconds, cached=clock.cache_hits > 0)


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


# ---------------------------------------------------------------------------------------- bench


def _cmd_bench(args: argparse.Namespace) -> int:
    _quiet_mjx_import()
    from sb2g_jax import bench

    _check_seed(args.seed)
    parts = bench.PARTS if args.parts == "all" else tuple(p.strip() for p in args.parts.split(","))
    cfg = bench.BenchConfig(parts=parts, peak_mb=args.peak_mb, peak_matmul=args.peak_matmul,
                            belief_batch=args.belief_batch, reps=args.reps, entropy_sequences=args.entropy_sequences,
                            entropy_horizon=args.entropy_horizon, entropy_samples=args.entropy_samples,
                            numpy_max_entropy=args.numpy_max_entropy,
                            planner_beliefs=args.planner_beliefs, sim_batch=args.sim_batch, sim_steps=args.sim_steps,
                            episode_batch=args.episode_batch, episode_decisions=args.episode_decisions,
                            episode_baseline=args.episode_baseline, repeats=args.repeats, seed=args.seed,
                            curves=args.curves)
    try:
        cfg.validate()
    except ValueError as err:
        raise _UsageError(f"--{err}") from err
    if args.json is not None and not str(args.json).endswith(".json"):
        raise _UsageError(f"--json must name a .json file, got {args.json}")
    if args.record and not bench.RESULTS_MD.exists():
        raise _UsageError(f"--record appends to {bench.RESULTS_MD}, which does not exist (run from a source checkout)")
    command = "sb2g " + " ".join(args.argv) if getattr(args, "argv", None) else "sb2g bench"
    rows = bench.run(cfg)
    if args.json is not None:
        bench.write_json(rows, args.json, command)
        print(f"rows written to {args.json}")
    if args.record:
        print(f"recorded in {bench.record(rows, command)}")
    return 0


# -------------------------------------------------------------------------------------- collect


def _cmd_collect(args: argparse.Namespace) -> int:
    out = pathlib.Path(args.out)
    if out.suffix.lower() not in (".npz", ".csv"):
        raise _UsageError(f"--out must end in .npz or .csv, got {out}")
    if not 1 <= args.frames <= _MAX_FRAMES:
        raise _UsageError(f"--frames must be an integer in [1, {_MAX_FRAMES}], got {args.frames}")
    _check_seed(args.seed)
    if out.is_dir():
        raise _UsageError(f"--out {out} is a folder; give a file name ending in .npz or .csv")
    _use_maps_dir(args)
    _writable(out.parent, args.frames * _LOG_BYTES_PER_FRAME * (3 if out.suffix.lower() == ".csv" else 1), "--out")
    params = _load_sensor(args.sensor)
    w = _load_world(args.world, args.seed)
    _enable_cache(args)
    import jax

    from sb2g_jax import calibrate as cal
    from sb2g_jax import collect, compile_cache

    t0, clock = time.perf_counter(), compile_cache.CompileClock()
    print(f"sb2g collect: {args.frames} frames; {compile_cache.compiling_note()} first", file=sys.stderr)
    columns = collect.collect(w, jax.random.PRNGKey(args.seed + 1), params, args.frames,
                              out=lambda s: print(s, file=sys.stderr))
    tmp = out.with_name(f".{out.name}.partial{out.suffix}")
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
        cal.write_log(tmp, columns)
        tmp.replace(out)  # a log is either complete or absent
    except OSError as err:
        tmp.unlink(missing_ok=True)
        raise _UsageError(f"--out {out}: the log could not be written ({err.strerror or err})") from err
    _record_compile(clock)
    print(f"wrote {len(columns['frame'])} rows from {args.frames} frames to {out}")
    print(f"done in {_clock(time.perf_counter() - t0)} wall ({compile_cache.summary(clock)})")
    return 0


# ------------------------------------------------------------------------------------ calibrate


def _fit_table(doc: dict) -> list[str]:
    """The fitted parameters with standard errors, one line per field; unidentified ones flagged."""
    report = doc.get("report", {})
    values, errors = report.get("values", {}), report.get("std_errors", {})
    unidentified = set(report.get("hessian", {}).get("unidentified", []))

    def flat(x):
        return [x] if not isinstance(x, list) else [v for item in x for v in flat(item)]

    def cell(v, s):
        if not isinstance(s, (int, float)) or not math.isfinite(s):
            return f"{v:.4g} +- ?"
        return f"{v:.4g} +- {s:.2g}"

    lines = []
    for name, value in values.items():
        vals, ses = flat(value), flat(errors.get(name, [None] * len(flat(value))))
        mark = "   <- unidentified (the log does not constrain it)" if name in unidentified else ""
        lines.append(f"  {name:<15} " + ", ".join(cell(v, s) for v, s in zip(vals, ses)) + mark)
    return lines


def _cmd_calibrate(args: argparse.Namespace) -> int:
    from sb2g_jax import calibrate as cal

    log = pathlib.Path(args.log)
    if not log.is_file():
        raise _UsageError(f"no such log file: {log}")
    out = pathlib.Path(args.out)
    if out.suffix.lower() != ".json":
        raise _UsageError(f"--out must end in .json, got {out}")
    if args.max_steps < 1:
        raise _UsageError(f"--max-steps must be an integer >= 1, got {args.max_steps}")
    _writable(out.parent, 2**20, "--out")
    if args.checkpoint:
        _writable(pathlib.Path(args.checkpoint), 2**20, "--checkpoint")
    init = _load_sensor(args.init) if args.init else None
    # Read and validate the log before anything compiles or is written.
    try:
        cal.read_log(log, nan_policy=args.nan_policy, num_classes=4 if init is None else init.num_classes)
    except cal.NanRowsError as err:
        raise _UsageError(f"{err.base}; pass --nan-policy skip (or report) to drop them") from err
    except (ValueError, TypeError, OSError) as err:
        raise _UsageError(str(err)) from err
    _enable_cache(args)
    from sb2g_jax import compile_cache

    t0, clock = time.perf_counter(), compile_cache.CompileClock()
    print(f"sb2g calibrate: fitting {log}; {compile_cache.compiling_note()} first", file=sys.stderr)
    try:
        doc = cal.calibrate_main(log, out, nan_policy=args.nan_policy, init=init, max_steps=args.max_steps,
                                 checkpoint_dir=args.checkpoint)
    except (ValueError, TypeError) as err:
        raise _UsageError(f"{log}: {err}") from err
    except OSError as err:
        raise _UsageError(f"--out {out}: the fit could not be written ({err.strerror or err})") from err
    _record_compile(clock)
    report = doc.get("report", {})
    rows = report.get("rows", "?")
    print(f"fitted SensorParams to {log} ({rows} rows, {report.get('detections', '?')} detections; "
          f"log-likelihood {report.get('log_likelihood', float('nan')):.1f}); value +- standard error:")
    for line in _fit_table(doc):
        print(line)
    unidentified = report.get("hessian", {}).get("unidentified", [])
    if unidentified:
        print(f"unidentified (no finite standard error; the log holds too little of what they describe): "
              f"{', '.join(unidentified)}")
    print(f"fit written to {out} (sb2g study/collect --sensor {out} uses it)")
    if report.get("reliability_plot"):
        print(f"reliability plot (predicted vs observed detection rate by distance): {report['reliability_plot']}")
    if report.get("checkpoint"):
        print(f"orbax checkpoint: {report['checkpoint']}")
    print(f"done in {_clock(time.perf_counter() - t0)} wall ({compile_cache.summary(clock)})")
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


# ----------------------------------------------------------------------------------------- maps


def _usable_maps(directory: pathlib.Path):
    """``(usable [(name, yaml)], skipped [(name, why)])``: the map folders from which a world can be built."""
    import warnings

    from sb2g_jax import world

    usable, skipped = [], []
    for name in world.builtin_worlds(directory)[1:]:
        yaml = world.builtin_map_yaml(name, directory)
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")  # fewer doorways than doors is fine for a listing
                world.from_ros_map(yaml, 0)
            usable.append((name, yaml))
        except (ValueError, FileNotFoundError, OSError) as err:
            skipped.append((name, str(err)))
    return usable, skipped


def _cmd_maps(args: argparse.Namespace) -> int:
    _use_maps_dir(args)
    from sb2g_jax import world

    if args.map is not None:
        w = _load_world(args.map, 0, flag="map")
        print(world.world_summary(w))
        return 0
    d = world.maps_dir()
    usable, skipped = _usable_maps(d) if d.is_dir() else ([], [])
    print("worlds (--world NAME in sb2g study and sb2g collect; a path to any ROS map YAML works too):")
    print(f"  {'office':<22} the procedural two-floor office (the default)")
    for name, yaml in usable:
        print(f"  {name:<22} {yaml}")
    if not d.is_dir():
        print(f"no maps folder at {d}: pass --maps-dir DIR or set SB2G_MAPS_DIR to a folder of map folders "
              "(each with a map_server YAML and its image) to list and use them by name")
    for name, why in skipped:
        print(f"sb2g maps: skipped {name} (cannot be used): {why}", file=sys.stderr)
    return 0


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


def _add_bench(sub) -> None:
    """The ``sb2g bench`` subcommand."""
    be = sub.add_parser("bench", help="quick benchmark: belief updates, a planner decision, simulator steps, an "
                                      "episode batch, each against a baseline timed in the same run",
                        description="Times (after compiling) belief detection updates/s against NumPy float64, one "
                                    "active-search decision (branch and bound) against brute force, simulator "
                                    "steps/s of a batch against batch 1, and a short batch of closed-loop episodes "
                                    "against real time (or batch 1 with --episode-baseline); prints a table with "
                                    "the device, date and jax version. About two minutes on a 2-core CPU with the "
                                    "defaults, most of it compiling the episode (--parts belief,planner,sim: under "
                                    "a minute). It reports compile times, so it does not use the persistent "
                                    "compilation cache.")
    be.add_argument("--parts", default="all",
                    help="comma list of peak,belief,entropy,planner,sim,episode (default all; peak gives the roofline "
                         "its ceilings)")
    be.add_argument("--json", default=None, help="write the rows (benchmark, metric, device, value, unit, baseline, "
                                                 "baseline_value, ratio, compile_s, note) to this .json file")
    be.add_argument("--record", action="store_true",
                    help="append a dated entry (card, versions, load average, command, table) to benchmarks/RESULTS.md")
    be.add_argument("--curves", default=None, help="folder for throughput curves as PNG (belief against batch, "
                                                   "entropy against S, T and K, simulator against batch)")
    be.add_argument("--peak-mb", dest="peak_mb", type=int, default=None,
                    help="MB copied for the bandwidth peak (default CPU 64, GPU 1024)")
    be.add_argument("--peak-matmul", dest="peak_matmul", type=int, default=None,
                    help="n of the n x n float32 matmul for the FLOP peak (default CPU 1024, GPU 8192)")
    be.add_argument("--entropy-sequences", dest="entropy_sequences", type=int, default=1000,
                    help="S, pose sequences of the expected-entropy part (default 1000)")
    be.add_argument("--entropy-horizon", dest="entropy_horizon", type=int, default=8, help="T (default 8)")
    be.add_argument("--entropy-samples", dest="entropy_samples", type=int, default=32, help="K (default 32)")
    be.add_argument("--numpy-max-entropy", dest="numpy_max_entropy", type=int, default=2000,
                    help="largest S the NumPy J_K baseline runs (its rate is taken there; default 2000)")
    be.add_argument("--belief-batch", dest="belief_batch", type=int, default=20_000,
                    help="objects updated at once (default 20000)")
    be.add_argument("--reps", type=int, default=20, help="fused successive belief updates per timed call (default 20)")
    be.add_argument("--planner-beliefs", dest="planner_beliefs", type=int, default=5,
                    help="random target beliefs, one planner decision each (default 5)")
    be.add_argument("--sim-batch", dest="sim_batch", type=int, default=8, help="offices stepped at once (default 8)")
    be.add_argument("--sim-steps", dest="sim_steps", type=int, default=20,
                    help="control steps per timed simulator call (default 20)")
    be.add_argument("--episode-batch", dest="episode_batch", type=int, default=4,
                    help="episodes in the timed batch (default 4)")
    be.add_argument("--episode-decisions", dest="episode_decisions", type=int, default=10,
                    help="decisions (1 s each) per timed episode (default 10)")
    be.add_argument("--episode-baseline", dest="episode_baseline", action="store_true",
                    help="also time an episode batch of 1 (one more compilation)")
    be.add_argument("--repeats", type=int, default=3, help="timed calls per measurement, median reported (default 3)")
    be.add_argument("--seed", type=int, default=0, help=f"random seed, in [0, {_MAX_SEED}] (default 0)")
    be.set_defaults(func=_cmd_bench)


def _add_maps(sub, maps_dir) -> None:
    """The ``sb2g maps`` subcommand."""
    mp = sub.add_parser("maps", parents=[maps_dir],
                        help="list the worlds --world accepts, or validate a ROS map YAML and summarise it",
                        description="Without an argument: the worlds --world accepts by name (office, and each map "
                                    "folder of the maps folder from which a world can be built; the others are "
                                    "named on stderr with the reason). With a map name or YAML path: builds its "
                                    "world and prints a summary.")
    mp.add_argument("map", nargs="?", default=None, help="a map name or a ROS map_server YAML to validate")
    mp.set_defaults(func=_cmd_maps)


def _add_collect(sub, cache, maps_dir) -> None:
    """The ``sb2g collect`` subcommand."""
    col = sub.add_parser("collect", parents=[cache, maps_dir],
                         help="write a detection log from the simulator (for sb2g calibrate)")
    col.add_argument("--sensor", default=None, help="SensorParams JSON (default: the built-in defaults)")
    col.add_argument("--frames", type=int, default=20000,
                     help=f"sensing frames to drive, in [1, {_MAX_FRAMES}] (default 20000)")
    col.add_argument("--world", default="office", help="'office', a map name (sb2g maps) or a ROS map YAML "
                                                        "(default office)")
    col.add_argument("--seed", type=int, default=0, help=f"random seed, in [0, {_MAX_SEED}] (default 0)")
    col.add_argument("--out", required=True, help="output log, .npz or .csv (written when complete)")
    col.set_defaults(func=_cmd_collect)


def _add_calibrate(sub, cache) -> None:
    """The ``sb2g calibrate`` subcommand."""
    fit = sub.add_parser("calibrate", parents=[cache], help="fit SensorParams to a detection log by maximum likelihood")
    fit.add_argument("log", help="detection log (.npz or .csv)")
    fit.add_argument("--out", required=True, help="output JSON (accepted by --sensor)")
    fit.add_argument("--nan-policy", dest="nan_policy", choices=("refuse", "skip", "report"), default="refuse",
                     help="rows with NaN: refuse the log (default), skip them, or skip and report")
    fit.add_argument("--init", default=None, help="initial SensorParams JSON (default: built-in defaults)")
    fit.add_argument("--max-steps", dest="max_steps", type=int, default=2000, help="optimiser steps (default 2000)")
    fit.add_argument("--checkpoint", default=None, help="also save the fit as an orbax checkpoint here")
    fit.set_defaults(func=_cmd_calibrate)


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="sb2g", description="SB2G: semantic belief behavior graph inspection in JAX")
    parser.add_argument("--version", action="version", version=_version())
    sub = parser.add_subparsers(dest="command", required=True)
    cache = _Parser(add_help=False)
    cache.add_argument("--no-cache", dest="no_cache", action="store_true",
                       help="do not use the persistent compilation cache (default: on, in $SB2G_CACHE_DIR or "
                            "~/.cache/sb2g_jax/xla; a repeat or a resume then skips the compile)")
    maps_dir = _Parser(add_help=False)
    maps_dir.add_argument("--maps-dir", dest="maps_dir", default=None,
                          help="folder of ROS map folders whose names --world accepts (default $SB2G_MAPS_DIR or "
                               "the project's shared/maps)")
    _add_demo(sub, cache)
    _add_study(sub, cache, maps_dir)
    _add_plot(sub)
    _add_bench(sub)
    _add_maps(sub, maps_dir)
    _add_collect(sub, cache, maps_dir)
    _add_calibrate(sub, cache)
    parser.set_defaults(subparsers=sub.choices)
    return parser


_INTERRUPTED = {
    "study": "rerun the same command to resume from the last finished batch",
    "demo": "rerun the same command to resume from the last finished batch",
    "collect": "nothing was written; rerun to start again",
    "calibrate": "nothing was written; rerun to start again",
}


def _one_line_warnings(command: str):
    """Warnings (e.g. a map with fewer doorways than doors) as one line each on stderr, not two."""
    def show(message, category, filename, lineno, file=None, line=None):
        print(f"sb2g {command}: warning: {message}", file=sys.stderr if file is None else file)
    return show


def main(argv=None) -> int:
    import warnings

    parser = build_parser()
    args, extra = parser.parse_known_args(argv)
    args.argv = list(sys.argv[1:] if argv is None else argv)  # the command as typed (bench --record keeps it)
    if extra:  # name the subcommand in the error, as for its other flags
        args.subparsers[args.command].error(f"unrecognized arguments: {' '.join(extra)}")
    shown = warnings.showwarning
    warnings.showwarning = _one_line_warnings(args.command)
    try:
        return args.func(args)
    except _UsageError as err:
        print(f"sb2g {args.command}: error: {err}", file=sys.stderr)
        return 2
    except _JobError as err:
        print(f"sb2g {args.command}: error: {err}", file=sys.stderr)
        return 3  # = distributed.EXIT_STATUS (not imported here: --help stays free of JAX)
    except KeyboardInterrupt:
        with contextlib.suppress(Exception):
            if sys.stderr.isatty():  # end a live progress line first
                sys.stderr.write("\n")
        hint = _INTERRUPTED.get(args.command, "nothing was written")
        where = f" (results in {args.out})" if args.command in ("study", "demo") else ""
        print(f"sb2g {args.command}: interrupted; {hint}{where}", file=sys.stderr)
        return 130
    finally:
        warnings.showwarning = shown


if __name__ == "__main__":
    sys.exit(main())
