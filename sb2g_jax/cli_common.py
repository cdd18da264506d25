"""Shared pieces of the ``sb2g`` command modules (``cli``, ``cli_study``, ``cli_tools``): the
one-line errors and parser, the input checks that need no JAX, loading worlds and sensor models,
the compile cache switch. Heavy imports stay inside the functions (``--help`` loads no JAX).
"""

from __future__ import annotations

import argparse
import math
import os
import pathlib

# Kept here (and checked equal to study's by a test) so that bad values are refused before JAX loads.
_DEMO_DURATION = 200.0  # = demo.DEFAULT_DURATION
_MAX_DURATION = 86400.0  # = study.MAX_DURATION
_MAX_SEED = 2**32 - 2  # = study.MAX_SEED

# What the user typed for each StudySpec field, for messages.
_FLAGS = {"methods": "--methods", "worlds": "--world", "episodes": "--episodes", "duration": "--duration",
          "seed": "--seed", "batch_size": "--batch-size", "mix_methods": "--mix-methods", "floors": "--floors",
          "episode_config": "episode settings", "spec": "spec.json"}


class _UsageError(Exception):
    """A bad input detected after parsing: reported in one line, exit status 2."""


class _JobError(Exception):
    """A multi-process study that cannot go on (distributed.DistributedError): one line, exit status 3."""


class _Parser(argparse.ArgumentParser):
    """argparse with a one-line error (no usage block): ``sb2g study: error: ...; see sb2g study --help``."""

    def error(self, message):
        self.exit(2, f"{self.prog}: error: {message}; see {self.prog} --help\n")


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


def _record_compile(clock) -> None:
    """Remembers this run's tracing + compile time for the next "compiling (first run: about N s ...)"."""
    from sb2g_jax import compile_cache

    if clock.seconds > 5:
        compile_cache.record(clock.seconds, cached=clock.cache_hits > 0)

