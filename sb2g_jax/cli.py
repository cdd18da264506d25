"""The ``sb2g`` command.

Subcommands: ``demo`` (the four methods on the default office, then the figures), ``study`` (a
batched, resumable Monte Carlo study), ``plot`` (the figures of a study folder), ``bench`` (a quick
benchmark with baselines), ``maps`` (built-in worlds; validates a user's map), ``collect``
(detection logs from the simulator), ``calibrate`` (fit the observation model to a log). Wrong
flags or inputs print one clear line and exit with status 2, touching no existing result.
"""

from __future__ import annotations

import argparse
import pathlib
import sys


_DEMO_DURATION = 200.0  # = demo.DEFAULT_DURATION (kept here so that --help does not import JAX)


class _UsageError(Exception):
    """A bad input detected after parsing: reported in one line, exit status 2."""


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
    except (ValueError, TypeError, KeyError) as err:
        raise _UsageError(f"--sensor {p}: {err}") from err


def _load_world(spec: str, seed: int):
    import jax

    from sb2g_jax import world

    key = jax.random.PRNGKey(seed)
    if spec == "office":
        return world.office(key)
    p = pathlib.Path(spec)
    if p.suffix.lower() not in (".yaml", ".yml") or not p.is_file():
        raise _UsageError(f"--world must be 'office' or an existing ROS map YAML file, got {spec!r}")
    try:
        return world.from_ros_map(p, key)
    except (ValueError, FileNotFoundError) as err:
        raise _UsageError(f"--world {p}: {err}") from err


def _methods(text: str) -> tuple:
    from sb2g_jax import episode as ep

    methods = tuple(m.strip() for m in text.split(","))
    bad = [m for m in methods if m not in ep.METHODS]
    if bad or not methods or len(set(methods)) != len(methods):
        raise _UsageError(f"--methods must be distinct names from {','.join(ep.METHODS)}, got {text!r}")
    return methods


def _cmd_demo(args: argparse.Namespace) -> int:
    from sb2g_jax import demo

    if args.belief:
        demo.run_belief(seed=args.seed if args.seed is not None else 0)
        return 0
    if not args.duration > 0:
        raise _UsageError(f"--duration must be > 0 seconds, got {args.duration}")
    if args.seed is not None and args.seed < 0:
        raise _UsageError(f"--seed must be >= 0, got {args.seed}")
    out = pathlib.Path(args.out)
    if out.exists() and not out.is_dir():
        raise _UsageError(f"--out {out} exists and is not a folder")
    try:
        demo.run(duration=args.duration, seed=args.seed or 0, out_dir=out, methods=_methods(args.methods))
    except ValueError as err:
        text = str(err)
        if "different study" in text:
            text = (f"{out} holds other results (a different study or demo settings); "
                    "use another --out or the same flags")
        raise _UsageError(text) from err
    return 0


def _cmd_plot(args: argparse.Namespace) -> int:
    from sb2g_jax import plots

    out = pathlib.Path(args.out) if args.out else None
    if out is not None and out.exists() and not out.is_dir():
        raise _UsageError(f"--out {out} exists and is not a folder")
    try:
        data = plots.load(args.results)
    except plots.NotAStudyError as err:
        raise _UsageError(str(err)) from err
    k = data.details["world/occupancy"].shape[0]
    if not 0 <= args.episode < k:
        raise _UsageError(f"--episode must be in 0..{k - 1} (the episodes whose paths the study kept)")
    for p in plots.write_figures(args.results, out, episode=args.episode):
        print(p)
    return 0


def _cmd_bench(args: argparse.Namespace) -> int:
    from sb2g_jax import bench

    parts = bench.PARTS if args.parts == "all" else tuple(p.strip() for p in args.parts.split(","))
    cfg = bench.BenchConfig(parts=parts, belief_batch=args.belief_batch, reps=args.reps,
                            planner_beliefs=args.planner_beliefs, sim_batch=args.sim_batch, sim_steps=args.sim_steps,
                            episode_batch=args.episode_batch, episode_decisions=args.episode_decisions,
                            episode_baseline=args.episode_baseline, repeats=args.repeats, seed=args.seed)
    try:
        cfg.validate()
    except ValueError as err:
        raise _UsageError(str(err)) from err
    bench.run(cfg)
    return 0


def _cmd_collect(args: argparse.Namespace) -> int:
    import jax

    from sb2g_jax import collect

    out = pathlib.Path(args.out)
    if out.suffix.lower() not in (".npz", ".csv"):
        raise _UsageError(f"--out must end in .npz or .csv, got {out}")
    if args.frames < 1:
        raise _UsageError(f"--frames must be >= 1, got {args.frames}")
    params = _load_sensor(args.sensor)
    w = _load_world(args.world, args.seed)
    out.parent.mkdir(parents=True, exist_ok=True)
    return collect.main(w, jax.random.PRNGKey(args.seed + 1), params, args.frames, out)


def _cmd_calibrate(args: argparse.Namespace) -> int:
    from sb2g_jax import calibrate as cal

    log = pathlib.Path(args.log)
    if not log.is_file():
        raise _UsageError(f"no such log file: {log}")
    out = pathlib.Path(args.out)
    if out.suffix.lower() != ".json":
        raise _UsageError(f"--out must end in .json, got {out}")
    init = _load_sensor(args.init) if args.init else None
    try:
        doc = cal.calibrate_main(log, out, nan_policy=args.nan_policy, init=init, max_steps=args.max_steps,
                                 checkpoint_dir=args.checkpoint)
    except (ValueError, TypeError) as err:
        raise _UsageError(f"{log}: {err}") from err
    report = doc.get("report", {})
    print(f"fitted {log} -> {out} (log-likelihood {report.get('log_likelihood', float('nan')):.1f})")
    return 0


_STUDY_KEYS = ("methods", "episodes", "duration", "world", "seed", "batch_size", "mix_methods", "floors")


def _study_spec(args: argparse.Namespace):
    """The StudySpec from flags, over an optional TOML file (flags win); clear one-line errors."""
    import tomllib

    from sb2g_jax import study

    values = {}
    if args.config:
        path = pathlib.Path(args.config)
        if not path.is_file():
            raise _UsageError(f"--config: no such file: {path}")
        try:
            values = tomllib.loads(path.read_text())
        except tomllib.TOMLDecodeError as err:
            raise _UsageError(f"--config {path}: not valid TOML: {err}") from err
        unknown = sorted(set(values) - set(_STUDY_KEYS))
        if unknown:
            raise _UsageError(f"--config {path}: unknown keys {unknown}; allowed: {list(_STUDY_KEYS)}")
    for key in _STUDY_KEYS:
        flag = getattr(args, key)
        if flag is not None:
            values[key] = flag
    methods = values.get("methods", ",".join(study.ep.METHODS))
    methods = tuple(m.strip() for m in methods.split(",")) if isinstance(methods, str) else tuple(methods)
    worlds = values.get("world", "office")
    worlds = tuple(w.strip() for w in worlds.split(",")) if isinstance(worlds, str) else tuple(worlds)
    episodes = int(values.get("episodes", 20))
    try:
        spec = study.StudySpec(methods=methods, worlds=worlds, episodes=episodes,
                               duration=float(values.get("duration", 700.0)), seed=int(values.get("seed", 0)),
                               batch_size=int(values.get("batch_size", min(episodes, 20))),
                               mix_methods=values.get("mix_methods", False), floors=values.get("floors"))
        return spec.validate()
    except (ValueError, TypeError) as err:
        raise _UsageError(str(err)) from err


def _cmd_study(args: argparse.Namespace) -> int:
    from sb2g_jax import study

    spec = _study_spec(args)
    out = pathlib.Path(args.out)
    study.maybe_initialize_distributed()
    try:
        summary = study.run_study(spec, out)
    except ValueError as err:  # e.g. a different study already in the output folder
        text = str(err)
        if "different study" in text:
            text = (f"{out} holds a different study (its spec.json differs from these flags); "
                    "use another --out or the same flags to resume")
        raise _UsageError(text) from err
    for method, row in summary.items():
        print(f"  {method}: inspected {row['inspected_mean']:.2f} (+-{row['inspected_ci95'] or 0:.2f}) "
              f"over {row['episodes']} episodes")
    print(f"results in {out}/summary.json, episodes.csv, timeseries.npz, details.npz; figures: sb2g plot {out}")
    return 0


def _cmd_maps(args: argparse.Namespace) -> int:
    import jax

    from sb2g_jax import world

    if args.map is None:
        print("built-in worlds:")
        for name in world.builtin_worlds():
            print(f"  {name}")
        return 0
    w = _load_world(args.map, 0)
    del jax
    print(world.world_summary(w))
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="sb2g", description="SB2G: semantic belief behavior graph inspection in JAX")
    sub = parser.add_subparsers(dest="command", required=True)

    demo = sub.add_parser(
        "demo", help="the four methods on the default office in one vmapped call, then figures and a table",
        description="One episode of the default two-floor office per method (sb2g, coverage, coverage_inspect, "
                    "oracle), all four in ONE vmapped batch (one compilation), then the three figures (robot paths, "
                    "inspection progress, per-object time and distance) and a table of the per-method metrics. "
                    f"About 4-5 minutes on a 2-core CPU at the default --duration ({_DEMO_DURATION:g} s simulated), "
                    "half of it compiling. The paper's episodes are 700 s: sb2g study runs those (many episodes, "
                    "checkpointed). The output folder is a study folder: sb2g plot redraws its figures.")
    demo.add_argument("--duration", type=float, default=_DEMO_DURATION,
                      help=f"simulated seconds per episode (default {_DEMO_DURATION:g}; the paper's are 700)")
    demo.add_argument("--seed", type=int, default=None, help="random seed of the office and the episodes (default 0)")
    demo.add_argument("--out", default="sb2g_demo", help="output folder (default ./sb2g_demo); rerunning reuses it")
    demo.add_argument("--methods", default="sb2g,coverage,coverage_inspect,oracle",
                      help="comma list of the methods to run (default all four)")
    demo.add_argument("--belief", action="store_true",
                      help="instead: the scripted demo of the belief core alone (a corridor walk, a few seconds)")
    demo.set_defaults(func=_cmd_demo)

    st = sub.add_parser("study", help="run a batched, checkpointed Monte Carlo study (resumes from --out)")
    st.add_argument("--methods", default=None, help="comma list of sb2g,coverage,coverage_inspect,oracle (default all)")
    st.add_argument("--episodes", type=int, default=None, help="episodes per method (default 20)")
    st.add_argument("--duration", type=float, default=None, help="seconds per episode (default 700)")
    st.add_argument("--world", default=None,
                    help="'office' or ROS map YAML paths, comma separated (default office); a.yaml+b.yaml is one "
                         "world with one plan per floor")
    st.add_argument("--floors", type=int, default=None,
                    help="floors of every world: a map's plan is copied on each, joined by staircases "
                         "(default: the office's 2, a map's 1)")
    st.add_argument("--seed", type=int, default=None, help="random seed (default 0)")
    st.add_argument("--batch-size", dest="batch_size", type=int, default=None,
                    help="episodes per vmapped batch (default min(episodes, 20))")
    st.add_argument("--mix-methods", dest="mix_methods", action="store_const", const=True, default=None,
                    help="let a batch hold episodes of several methods (e.g. --episodes 5 --batch-size 15 runs "
                         "three methods in one vmapped call)")
    st.add_argument("--config", default=None, help="TOML file with any of the keys above (flags win)")
    st.add_argument("--out", required=True, help="output folder; rerunning the same command resumes")
    st.set_defaults(func=_cmd_study)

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

    be = sub.add_parser("bench", help="quick benchmark: belief updates, a planner decision, simulator steps, an "
                                      "episode batch, each against a baseline timed in the same run",
                        description="Times (after compiling) belief detection updates/s against NumPy float64, one "
                                    "active-search decision (branch and bound) against brute force, simulator "
                                    "steps/s of a batch against batch 1, and a short batch of closed-loop episodes "
                                    "against real time (or batch 1 with --episode-baseline); prints a table with "
                                    "the device, date and jax version. About two minutes on a 2-core CPU with the "
                                    "defaults, most of it compiling the episode (--parts belief,planner,sim: under "
                                    "a minute).")
    be.add_argument("--parts", default="all", help="comma list of belief,planner,sim,episode (default all)")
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
    be.add_argument("--repeats", type=int, default=3, help="timed calls per measurement, best reported (default 3)")
    be.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    be.set_defaults(func=_cmd_bench)

    mp = sub.add_parser("maps", help="list the built-in worlds, or validate a ROS map YAML and summarise it")
    mp.add_argument("map", nargs="?", default=None, help="a ROS map_server YAML to validate")
    mp.set_defaults(func=_cmd_maps)

    col = sub.add_parser("collect", help="write a detection log from the simulator (for sb2g calibrate)")
    col.add_argument("--sensor", default=None, help="SensorParams JSON (default: the built-in defaults)")
    col.add_argument("--frames", type=int, default=20000, help="sensing frames to drive (default 20000)")
    col.add_argument("--world", default="office", help="'office' or a ROS map YAML (default office)")
    col.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    col.add_argument("--out", required=True, help="output log, .npz or .csv")
    col.set_defaults(func=_cmd_collect)

    fit = sub.add_parser("calibrate", help="fit SensorParams to a detection log by maximum likelihood")
    fit.add_argument("log", help="detection log (.npz or .csv)")
    fit.add_argument("--out", required=True, help="output JSON (accepted by --sensor)")
    fit.add_argument("--nan-policy", choices=("refuse", "skip", "report"), default="refuse",
                     help="rows with NaN: refuse the log (default), skip them, or skip and report")
    fit.add_argument("--init", default=None, help="initial SensorParams JSON (default: built-in defaults)")
    fit.add_argument("--max-steps", type=int, default=2000, help="optimiser steps (default 2000)")
    fit.add_argument("--checkpoint", default=None, help="also save the fit as an orbax checkpoint here")
    fit.set_defaults(func=_cmd_calibrate)
    return parser


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return args.func(args)
    except _UsageError as err:
        print(f"sb2g {args.command}: error: {err}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
