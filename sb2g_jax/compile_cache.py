"""The persistent XLA compilation cache of the ``sb2g`` command, and what compiling costs.

A closed-loop episode program takes a minute or more to compile on a CPU and about as long on a
GPU; without a persistent cache every resume and every repeat of a command pays that again. The
``sb2g`` command therefore turns on JAX's persistent compilation cache (``enable``) in a user
cache folder (``default_dir``), unless ``--no-cache`` is given or the user set
``JAX_COMPILATION_CACHE_DIR`` (then that folder is used, as JAX itself would). The library does
not turn it on by itself: a program that imports ``sb2g_jax`` keeps its own JAX settings.

``CompileClock`` adds up, from JAX's monitoring events, how long this process spent tracing,
lowering and compiling (a persistent cache saves only the compile: tracing a closed-loop episode
takes tens of seconds on every run) and how many programs came from the cache, so that a command can say what the compile
cost and estimate it for next time (``record`` / ``expected_seconds``, kept per device kind in a
small JSON file in the cache folder).
"""

from __future__ import annotations

import json
import math
import os
import pathlib
import threading
import time

ENV_DIR = "SB2G_CACHE_DIR"  # overrides the default cache folder
JAX_ENV_DIR = "JAX_COMPILATION_CACHE_DIR"  # JAX's own variable: when set, it wins
TIMES_FILE = "sb2g_compile_seconds.json"  # measured first-run compile seconds per device kind
# A first compile of one episode batch program when nothing was measured on this device yet:
# about 70 s on a 2-core CPU and 68 s on an H200 (README, benchmarks/RESULTS.md).
DEFAULT_SECONDS = 70.0
# Programs that compile faster than this are not written to the cache (JAX's setting; the
# small helper programs would only add files).
MIN_COMPILE_SECONDS = 1.0

# Tracing to a jaxpr, lowering to MLIR, and XLA's compile (or the cache read that replaces it).
_COMPILE_EVENTS = ("/jax/core/compile/jaxpr_trace_duration", "/jax/core/compile/jaxpr_to_mlir_module_duration",
                   "/jax/core/compile/backend_compile_duration")
_HIT_EVENT = "/jax/compilation_cache/cache_hits"


def default_dir() -> pathlib.Path:
    """``$SB2G_CACHE_DIR``, else ``$XDG_CACHE_HOME/sb2g_jax/xla``, else ``~/.cache/sb2g_jax/xla``."""
    if os.environ.get(ENV_DIR):
        return pathlib.Path(os.environ[ENV_DIR]).expanduser()
    base = os.environ.get("XDG_CACHE_HOME") or str(pathlib.Path.home() / ".cache")
    return pathlib.Path(base).expanduser() / "sb2g_jax" / "xla"


def enable(directory=None) -> pathlib.Path | None:
    """Turns on JAX's persistent compilation cache; returns its folder, or ``None`` if it cannot be used.

    ``directory`` (default ``default_dir()``) is created. When ``JAX_COMPILATION_CACHE_DIR`` is set,
    JAX already uses that folder and it is returned unchanged. A folder that cannot be created or
    written leaves the cache off (compiling still works, only nothing is kept).
    """
    import jax

    if os.environ.get(JAX_ENV_DIR):
        return pathlib.Path(os.environ[JAX_ENV_DIR])
    path = pathlib.Path(directory) if directory is not None else default_dir()
    try:
        path.mkdir(parents=True, exist_ok=True)
        if not os.access(path, os.W_OK):
            return None
    except OSError:
        return None
    jax.config.update("jax_compilation_cache_dir", str(path))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", MIN_COMPILE_SECONDS)
    return path


def active_dir() -> pathlib.Path | None:
    """The folder JAX's persistent cache writes to in this process, or ``None`` when it is off."""
    import jax

    d = jax.config.jax_compilation_cache_dir
    return pathlib.Path(d) if d else None


class CompileClock:
    """Wall seconds spent tracing, lowering and compiling (or loading from the cache) since it started,
    and the programs loaded from the persistent cache.

    JAX reports each stage of every compilation through ``jax.monitoring`` as a time span; nested
    jits report spans inside their caller's, so a clock adds up the union of the spans that began
    after it started (a process-wide listener keeps them; clocks may overlap).
    """

    _lock = threading.Lock()
    _spans: list = []  # (start, end) in time.time() seconds
    _hits = 0
    _installed = False

    @classmethod
    def _install(cls):
        import jax

        with cls._lock:
            if cls._installed:
                return

            def on_span(event, start, end, **_):
                if event in _COMPILE_EVENTS:
                    with cls._lock:
                        cls._spans.append((float(start), float(end)))

            def on_event(event, **_):
                if event == _HIT_EVENT:
                    cls._hits += 1

            jax.monitoring.register_event_time_span_listener(on_span)
            jax.monitoring.register_event_listener(on_event)
            cls._installed = True

    def __init__(self):
        self._install()
        self._t0, self._h0 = time.time(), CompileClock._hits

    @property
    def seconds(self) -> float:
        """Wall seconds of tracing + lowering + compiling since the clock started (overlaps counted once)."""
        with CompileClock._lock:
            spans = sorted((max(a, self._t0), b) for a, b in CompileClock._spans if b > self._t0)
        total, reach = 0.0, -math.inf
        for a, b in spans:
            if b > reach:
                total += b - max(a, reach)
                reach = b
        return total

    @property
    def cache_hits(self) -> int:
        """Programs loaded from the persistent cache since the clock started."""
        return CompileClock._hits - self._h0


def _device_key() -> str:
    import jax

    d = jax.devices()[0]
    return f"{d.platform}/{d.device_kind}"


def _times_path() -> pathlib.Path | None:
    d = active_dir()
    return None if d is None else d / TIMES_FILE


def _times() -> dict:
    path = _times_path()
    try:
        times = json.loads(path.read_text()).get(_device_key()) if path is not None and path.is_file() else None
    except (OSError, ValueError, AttributeError):
        times = None
    return times if isinstance(times, dict) else {}


def expected_seconds(kind: str = "compile") -> float | None:
    """Seconds last measured on this device kind (``record``) for a first run's tracing + compile
    (``kind="compile"``, default ``DEFAULT_SECONDS`` when never measured) or for a rerun that
    loads the programs from the cache (``"cached"``, ``None`` when never measured)."""
    value = _times().get(kind)
    if isinstance(value, (int, float)) and value > 0:
        return float(value)
    return DEFAULT_SECONDS if kind == "compile" else None


def record(seconds: float, *, cached: bool) -> None:
    """Remembers a measured tracing + compile time (``cached``: of a run whose programs came from the
    cache) for this device kind, in the cache folder (best effort; without a cache nothing is kept)."""
    path = _times_path()
    if path is None or not seconds > 0:
        return
    try:
        doc = json.loads(path.read_text()) if path.is_file() else {}
        doc = doc if isinstance(doc, dict) else {}
        entry = doc.get(_device_key()) if isinstance(doc.get(_device_key()), dict) else {}
        entry["cached" if cached else "compile"] = round(float(seconds), 1)
        doc[_device_key()] = entry
        tmp = path.with_suffix(".tmp")
        tmp.write_text(json.dumps(doc, indent=1, sort_keys=True))
        tmp.replace(path)
    except (OSError, ValueError):
        pass


def compiling_note() -> str:
    """What a command says before its first compile, e.g. "compiling (first run: about 70 s; cached afterwards)"."""
    n = expected_seconds()
    if active_dir() is None:
        return f"compiling (about {n:.0f} s; no persistent cache, so every run compiles)"
    again = expected_seconds("cached")
    later = f": about {again:.0f} s" if again is not None else ""
    return f"compiling (first run: about {n:.0f} s; cached afterwards{later})"


def summary(clock: CompileClock) -> str:
    """One phrase on what compiling cost in a run, for the final line of a command."""
    if clock.cache_hits and clock.seconds < 0.5 * expected_seconds():
        return (f"{clock.seconds:.0f} s of it tracing, and loading {clock.cache_hits} compiled program(s) from "
                "the cache")
    where = active_dir()
    kept = f"; cached in {where}" if where is not None else "; no persistent cache"
    return f"{clock.seconds:.0f} s of it tracing and compiling{kept}"


__all__ = ["default_dir", "enable", "active_dir", "CompileClock", "expected_seconds", "record", "compiling_note",
           "summary", "ENV_DIR", "DEFAULT_SECONDS"]
