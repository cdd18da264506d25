"""The other ``sb2g`` commands: ``bench`` (the benchmark runner's flags), ``collect`` and
``calibrate`` (detection logs and the sensor model's fit), ``maps`` (the usable worlds), each with
its subcommand parser."""

from __future__ import annotations

import argparse
import math
import pathlib
import sys
import time

from sb2g_jax.cli_common import (_MAX_SEED, _UsageError, _check_seed, _clock, _enable_cache, _load_sensor,
                                 _load_world, _quiet_mjx_import, _record_compile, _use_maps_dir, _writable)

_MAX_FRAMES = 10_000_000  # collect: about 20 rows a frame at most, ~3 KB of log per frame
_LOG_BYTES_PER_FRAME = 500  # collect: a typical log (a few in-view candidates a frame, 17 columns)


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


