"""The ``sb2g`` command.

Subcommands: ``demo`` (the built-in default), ``collect`` (detection logs from the simulator),
``calibrate`` (fit the observation model to a log). Wrong flags or inputs print one clear line
and exit with status 2, touching no existing result.
"""

from __future__ import annotations

import argparse
import pathlib
import sys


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


def _cmd_demo(args: argparse.Namespace) -> int:
    from sb2g_jax import demo

    demo.run(seed=args.seed)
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


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="sb2g", description="SB2G: semantic belief behavior graph inspection in JAX")
    sub = parser.add_subparsers(dest="command", required=True)

    demo = sub.add_parser("demo", help="run the built-in default demo and print what happens")
    demo.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    demo.set_defaults(func=_cmd_demo)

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
