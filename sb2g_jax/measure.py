"""The one timing helper and the one interval helper of the benchmarks, the scripts and the study.

* ``timed(fn, repeats=...)``: calls ``fn()`` once (compilation and a first run), then ``repeats``
  more times, each ended by ``jax.block_until_ready``; returns the first call's seconds, the
  median of the timed calls, and all of them. ``compile_s`` is the first call less the median (an
  estimate of the compile time; the first call also runs once).
* ``interval95(x, axis=0)``: mean and the half-width of the normal-approximation 95% interval of
  the mean, ``1.96 sd / sqrt(n)`` with ``sd`` of ``ddof=1``; NaN half-width for ``n = 1`` (no
  interval from one sample), NaN for both when ``n = 0``.

Imports no JAX until ``timed`` runs (``import sb2g_jax`` loads no JAX).
"""

from __future__ import annotations

import math
import statistics
import time
from typing import Callable, NamedTuple

import numpy as np

Z95 = 1.96  # two-sided 95% normal quantile


class Timing(NamedTuple):
    """Seconds of one ``timed`` measurement."""

    first_s: float  # the first call: compilation (for a jitted fn) plus one run
    run_s: float  # median of the timed calls
    runs: tuple  # every timed call

    @property
    def compile_s(self) -> float:
        """The first call less one run: the compile time, estimated (0 for code that does not compile)."""
        return max(self.first_s - self.run_s, 0.0)


def _block(out):
    import jax

    return jax.block_until_ready(out)


def timed(fn: Callable[[], object], *, repeats: int = 3) -> Timing:
    """Times ``fn()``: one first call, then ``repeats`` calls (median reported); outputs are blocked on."""
    if not isinstance(repeats, int) or repeats < 1:
        raise ValueError(f"repeats must be an int >= 1, got {repeats!r}")
    t0 = time.perf_counter()
    _block(fn())
    first = time.perf_counter() - t0
    runs = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        _block(fn())
        runs.append(time.perf_counter() - t0)
    return Timing(first_s=first, run_s=float(statistics.median(runs)), runs=tuple(runs))


def interval95(x, axis: int = 0):
    """``(mean, half-width)`` of the 95% interval of the mean of ``x`` along ``axis``.

    Floats for a 1-D ``x``; arrays (the other axes) otherwise. Half-width NaN for one sample.
    """
    x = np.asarray(x, np.float64)
    n = x.shape[axis] if x.ndim else 1
    if n == 0:
        shape = np.delete(np.asarray(x.shape), axis) if x.ndim > 1 else ()
        nan = np.full(tuple(shape), math.nan)
        return (float(nan), float(nan)) if nan.ndim == 0 else (nan, nan.copy())
    mean = x.mean(axis=axis)
    half = Z95 * x.std(axis=axis, ddof=1) / math.sqrt(n) if n > 1 else np.full_like(mean, math.nan)
    if np.ndim(mean) == 0:
        return float(mean), float(half)
    return mean, half


__all__ = ["Z95", "Timing", "timed", "interval95"]
