"""The ``sb2g`` command: its entry point ``main`` and ``build_parser``. The commands and their
subcommand parsers are in ``cli_study`` (demo, study, plot) and ``cli_tools`` (bench, maps, collect,
calibrate); the checks they share in ``cli_common``.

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
import sys

from sb2g_jax.cli_common import _JobError, _Parser, _UsageError
# Re-exported: names the tests use as ``cli.X``.
from sb2g_jax.cli_common import _DEMO_DURATION, _MAX_DURATION, _MAX_SEED, _enable_cache, _resolve_world  # noqa: F401
from sb2g_jax.cli_study import _add_demo, _add_plot, _add_study
from sb2g_jax.cli_study import _study_spec, _summary_line  # noqa: F401
from sb2g_jax.cli_tools import _add_bench, _add_calibrate, _add_collect, _add_maps
from sb2g_jax.cli_tools import _fit_table  # noqa: F401


def _version() -> str:
    from importlib import metadata

    def v(name):
        try:
            return metadata.version(name)
        except metadata.PackageNotFoundError:
            return "?"

    return f"sb2g {v('sb2g_jax')} (jax {v('jax')}, mujoco-mjx {v('mujoco-mjx')}, python {sys.version.split()[0]})"


# --------------------------------------------------------------------------------------- parser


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
