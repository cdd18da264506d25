"""The shared pieces of ``sb2g bench`` (see ``bench``): its settings (``BenchConfig``), a result
row (``Row``), timing and XLA cost analysis, the ``peak`` part with the roofline rows that are
fractions of it, and the throughput curves."""

from __future__ import annotations

import dataclasses
import math
import pathlib
from typing import Callable, Optional

import jax
import jax.numpy as jnp
import numpy as np

from sb2g_jax.measure import timed

PARTS = ("peak", "belief", "entropy", "planner", "sim", "episode")


def _on_cpu() -> bool:
    return jax.default_backend() == "cpu"


@dataclasses.dataclass(frozen=True)
class BenchConfig:
    """Sizes of ``sb2g bench``. ``None``: chosen for the backend (CPU sizes finish in minutes)."""

    parts: tuple = PARTS
    peak_mb: Optional[int] = None  # copy size (MB) for the bandwidth peak (CPU 64, GPU 1024)
    peak_matmul: Optional[int] = None  # n of the n x n float32 matmul peak (CPU 1024, GPU 8192)
    belief_batch: int = 20_000  # objects updated at once
    reps: int = 20  # fused successive updates per timed belief call
    entropy_sequences: int = 1000  # S
    entropy_horizon: int = 8  # T
    entropy_samples: int = 32  # K
    numpy_max_entropy: int = 2000  # largest S timed in NumPy (larger: the NumPy rate at this S)
    planner_beliefs: int = 5  # random target beliefs (one decision each)
    sim_batch: int = 8  # offices stepped at once (baseline: 1)
    sim_steps: int = 20  # control steps per timed simulator call
    episode_batch: int = 4  # episodes in the timed batch
    episode_decisions: int = 10  # decisions of each timed episode
    episode_baseline: bool = False  # also time batch 1 (one more compilation)
    repeats: int = 3  # timed calls per measurement (median reported)
    seed: int = 0
    curves: Optional[str] = None  # folder for the throughput curves (PNG); None: none

    def validate(self) -> "BenchConfig":
        """Raises ``ValueError`` naming the setting when one is invalid."""
        unknown = [p for p in self.parts if p not in PARTS]
        if unknown or not self.parts:
            raise ValueError(f"parts must be a non-empty subset of {','.join(PARTS)}, got {','.join(self.parts)}")
        for name in ("belief_batch", "reps", "entropy_sequences", "entropy_horizon", "entropy_samples",
                     "numpy_max_entropy", "planner_beliefs", "sim_batch", "sim_steps", "episode_batch",
                     "episode_decisions", "repeats"):
            value = getattr(self, name)
            if not isinstance(value, int) or isinstance(value, bool) or value < 1:
                raise ValueError(f"{name.replace('_', '-')} must be an int >= 1, got {value!r}")
        for name in ("peak_mb", "peak_matmul"):
            value = getattr(self, name)
            if value is not None and (not isinstance(value, int) or value < 1):
                raise ValueError(f"{name.replace('_', '-')} must be an int >= 1, got {value!r}")
        n = jax.local_device_count()
        if self.episode_batch % n:
            raise ValueError(f"episode-batch ({self.episode_batch}) must be a multiple of the local device count ({n})")
        return self


@dataclasses.dataclass(frozen=True)
class Row:
    """One measured number with its same-run baseline (``ratio = value / baseline_value`` for rates,
    ``baseline_value / value`` for latencies: always "times better than the baseline")."""

    benchmark: str
    metric: str
    value: float
    unit: str
    baseline: str  # what the ratio compares against
    baseline_value: float
    ratio: float
    compile_s: float = math.nan
    note: str = ""
    device: str = ""

    def to_json(self) -> dict:
        d = dataclasses.asdict(self)
        return {k: (None if isinstance(v, float) and not math.isfinite(v) else v) for k, v in d.items()}


def device_name() -> str:
    dev = jax.devices()[0]
    return f"{dev.device_kind} ({dev.platform})"


def _median_time(fn: Callable, repeats: int) -> tuple[float, float]:
    """(compile seconds, median run seconds) of ``fn()`` through ``measure.timed``."""
    t = timed(fn, repeats=repeats)
    return t.compile_s, t.run_s


def _cost(compiled) -> dict:
    """XLA's cost analysis of a compiled program: flops, transcendentals, bytes accessed."""
    ca = compiled.cost_analysis()
    ca = ca[0] if isinstance(ca, (list, tuple)) else ca
    return {k: float(ca.get(k, 0.0)) for k in ("flops", "transcendentals", "bytes accessed")}


# -------------------------------------------------------------------------------------------- peak


_PEAK: dict = {}  # filled by bench_peak: "bytes_per_s", "flop_per_s"


def bench_peak(cfg: BenchConfig) -> list[Row]:
    """The device's copy bandwidth and matmul FLOP rate, measured now (the roofline's ceilings)."""
    mb = cfg.peak_mb or (64 if _on_cpu() else 1024)
    n = cfg.peak_matmul or (1024 if _on_cpu() else 8192)
    x = jnp.ones((mb * 2 ** 20 // 4,), jnp.float32)
    copy = jax.jit(lambda v: v + 1.0)
    c_copy, t_copy = _median_time(lambda: copy(x), cfg.repeats)
    bw = 2 * x.nbytes / t_copy
    a = jax.random.normal(jax.random.PRNGKey(cfg.seed), (n, n), jnp.float32)
    mm = jax.jit(lambda p, q: p @ q)
    c_mm, t_mm = _median_time(lambda: mm(a, a), cfg.repeats)
    flops = 2.0 * n ** 3 / t_mm
    _PEAK.update(bytes_per_s=bw, flop_per_s=flops)
    # Baselines: one host-side NumPy copy and matmul of the same sizes (the host's own numbers).
    xh, ah = np.ones(x.shape, np.float32), np.asarray(a)
    t_copy_np = timed(lambda: np.add(xh, 1.0), repeats=cfg.repeats).run_s
    t_mm_np = timed(lambda: ah @ ah, repeats=cfg.repeats).run_s
    return [Row("peak", f"device copy x + 1, {mb} MB (read + write)", bw / 1e9, "GB/s", "NumPy on the host",
                2 * x.nbytes / t_copy_np / 1e9, t_copy_np / t_copy, c_copy, "the roofline's bandwidth ceiling"),
            Row("peak", f"float32 matmul {n}x{n} (default precision)", flops / 1e9, "GFLOP/s", "NumPy on the host",
                2.0 * n ** 3 / t_mm_np / 1e9, t_mm_np / t_mm, c_mm, "the roofline's FLOP ceiling")]


def roofline_rows(benchmark: str, what: str, rate: float, bytes_per: float, flop_per: float, note: str = "") -> list[Row]:
    """Achieved GB/s and GFLOP/s at ``rate`` evaluations/s, as fractions of the measured peaks.

    The fraction column (``ratio``) of the binding resource's row is marked "binding". Without the
    ``peak`` part in the run the fractions are NaN.
    """
    gbs, gfs = rate * bytes_per / 1e9, rate * flop_per / 1e9
    bw, fl = _PEAK.get("bytes_per_s", math.nan), _PEAK.get("flop_per_s", math.nan)
    f_bw, f_fl = gbs * 1e9 / bw, gfs * 1e9 / fl
    intensity = flop_per / bytes_per if bytes_per else math.inf
    balance = fl / bw
    mem_bound = not (intensity > balance) if math.isfinite(balance) else True
    tag = lambda b: " (binding)" if b else ""  # noqa: E731
    common = f"{bytes_per:.4g} B and {flop_per:.4g} FLOP per {what}, intensity {intensity:.3g} FLOP/B"
    if math.isfinite(balance):
        common += f", machine balance {balance:.3g} FLOP/B"
    return [Row(benchmark, f"roofline: memory traffic{tag(mem_bound)}", gbs, "GB/s", "device copy peak", bw / 1e9,
                f_bw, math.nan, common + (f"; {note}" if note else "")),
            Row(benchmark, f"roofline: FLOP rate{tag(not mem_bound)}", gfs, "GFLOP/s", "matmul peak", fl / 1e9,
                f_fl, math.nan, "ratio = fraction of the peak")]


# ------------------------------------------------------------------------------------------ curves


def _curve(folder: str, name: str, xlabel: str, xs, series: dict, ylabel: str, title: str) -> pathlib.Path:
    """One throughput curve (cost per evaluation against a size, log-log) as ``folder/name.png``."""
    from matplotlib.figure import Figure

    path = pathlib.Path(folder)
    path.mkdir(parents=True, exist_ok=True)
    fig = Figure(figsize=(5, 3.6))
    ax = fig.add_subplot()
    for label, ys in series.items():
        ax.plot(xs, ys, "o-", label=label)
    ax.set_xscale("log", base=2)
    ax.set_yscale("log")
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.set_title(f"{title}\n{device_name()}", fontsize=9)
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    out = path / f"{name}.png"
    fig.savefig(out, dpi=110)
    return out


