"""``sb2g bench``: the one benchmark runner. Each part is compiled first, then timed (median of
``--repeats`` calls, each ended by ``block_until_ready``; compile time reported apart), against a
baseline timed in the same run.

Parts (``--parts``, default all):

* ``peak``: the device's own limits, measured in this run: a large device copy (``x + 1`` over
  ``--peak-mb`` MB: read + write bytes per second) and a large float32 matmul (``--peak-matmul``
  squared: ``2 n^3`` FLOP per call). The roofline rows of the other parts are fractions of these.
* ``belief``: single-object detection updates per second (``belief.detection_update`` vmapped
  over ``--belief-batch`` objects, ``--reps`` successive updates fused in one ``fori_loop``) against
  a loop-free NumPy float64 implementation of the same equations (DESIGN section 4). The two are
  checked to agree.
* ``entropy``: ``entropy.expected_entropy`` sample-steps per second (``S`` sequences x ``K``
  samples x ``T`` steps, open space) against a NumPy float64 implementation of the same objective
  on the same uniforms (checked to agree).
* ``planner``: latency of one active-search decision (``bnb.search`` with the episode's
  ``PlannerConfig``, a room with a wall and a door, ``--planner-beliefs`` random target beliefs)
  against brute force over all ``n^T`` sequences (``bnb.exhaustive``, same primitives and samples),
  with the share of decisions that branch and bound proved optimal.
* ``sim``: MJX simulator control steps and physics steps per second (physics, LIDAR, cameras,
  detector) for a batch of ``--sim-batch`` procedural offices against batch 1.
* ``episode``: one short batch of closed-loop episodes (``--episode-batch`` episodes of
  ``--episode-decisions`` decisions, methods cycling through ``episode.METHODS``, as a study runs
  them): simulated robot-seconds per wall second, i.e. against real time; ``--episode-baseline``
  also times batch 1 (one more compilation).

Roofline (belief, entropy, sim): bytes moved and FLOP per evaluation. Bytes: for belief and
entropy the compulsory traffic, the inputs and outputs of one evaluation (``roofline_belief``:
164 bytes per float32 detection update); for the simulator XLA's ``bytes accessed`` (its state is
re-read by many fusions; there is no simple compulsory count). FLOP: XLA's cost analysis of the
compiled program (``flops + transcendentals``; the simulator's solver loops are counted once, so
its FLOP and bytes are lower bounds). Achieved GB/s and GFLOP/s are reported as fractions of the
``peak`` part's copy bandwidth and matmul rate; the binding resource is the one whose fraction is
larger (arithmetic intensity against the measured machine balance).

``--json OUT.json`` writes the rows (``benchmark, metric, device, value, unit, baseline,
baseline_value, ratio`` plus ``compile_s`` and ``note``); ``--record`` appends a dated entry (card,
jax / jaxlib / mujoco versions, load average, the command, the table) to benchmarks/RESULTS.md;
``--curves DIR`` writes throughput curves as PNG (belief against batch; entropy against S, T and K;
the simulator against batch).

The defaults take a few minutes on a 2-core CPU, most of it compiling the episode and the
planner; the numbers that matter come from a GPU (``benchmarks/`` has the full sweeps).
"""

from __future__ import annotations

import dataclasses
import datetime
import json
import math
import os
import pathlib
import time
from typing import Callable, Optional

import jax
import jax.numpy as jnp
import numpy as np

from sb2g_jax.measure import timed

PARTS = ("peak", "belief", "entropy", "planner", "sim", "episode")
RESULTS_MD = pathlib.Path(__file__).resolve().parents[1] / "benchmarks" / "RESULTS.md"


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


# ------------------------------------------------------------------------------------------ belief


def numpy_detection_update(mean, cov, probs, pose, z, label, score, p):
    """Loop-free NumPy detection update over a batch, written from DESIGN section 4.

    Computes in the dtype of ``mean`` (the runner's baseline: float64; ``bench_belief.py``: float32).
    """
    dt = mean.dtype
    p = {k: np.asarray(v, dt) for k, v in p.items()}
    delta = mean - pose[:, :3]
    d = np.sqrt((delta ** 2).sum(-1))
    bearing = np.where(d > 0, np.arctan2(delta[:, 1], delta[:, 0]) - pose[:, 3], 0.0).astype(dt)
    off = np.abs(np.mod(bearing[:, None] - p["cam_yaw"][None] + np.pi, 2 * np.pi) - np.pi)
    beta = off.min(-1)
    pd = p["p0"] * np.exp(-np.abs(p["m0"] - d[:, None]) / p["v0"])
    mu = p["score_p"] * np.exp(-np.abs(p["score_m"] - d[:, None]) / p["score_v"])
    r = (score[:, None] - mu) / p["score_sigma"]
    with np.errstate(divide="ignore"):
        logp = np.log(probs) + np.log(pd) + np.log(p["confusion"][:, label].T) - 0.5 * r * r
    post = np.exp(logp - logp.max(-1, keepdims=True))
    post /= post.sum(-1, keepdims=True)
    sigma = p["sigma_pd"] * d + p["sigma_pb"] * beta + p["sigma_pl"] * p["gamma"][label]
    noise = (sigma ** 2)[:, None, None] * np.eye(3, dtype=dt)
    gain = np.linalg.solve(cov + noise, cov).transpose(0, 2, 1)
    a = np.eye(3, dtype=dt) - gain
    new_cov = a @ cov @ a.transpose(0, 2, 1) + gain @ noise @ gain.transpose(0, 2, 1)
    new_mean = mean + (gain @ (z - mean)[..., None])[..., 0]
    return new_mean, new_cov, post


def belief_batch(n: int, seed: int, dtype=np.float64):
    """A random batch ``(mean, cov, probs, pose, z, label, score)`` of ``n`` detection updates."""
    rng = np.random.default_rng(seed)
    mean = rng.uniform(-5, 5, (n, 3))
    a = rng.normal(size=(n, 3, 3)) * 0.3
    cov = a @ a.transpose(0, 2, 1) + 0.05 * np.eye(3)
    probs = rng.dirichlet(np.ones(4), n)
    pose = np.concatenate([rng.uniform(-5, 5, (n, 3)), rng.uniform(-np.pi, np.pi, (n, 1))], -1)
    z = mean + rng.normal(size=(n, 3)) * 0.3
    label = rng.integers(0, 4, n).astype(np.int32)
    score = rng.uniform(0, 1, n)
    return tuple(x if x.dtype.kind == "i" else x.astype(dtype) for x in (mean, cov, probs, pose, z, label, score))


def roofline_belief(num_classes: int = 4, word: int = 4) -> int:
    """Compulsory bytes of one detection update: reads mean 3, cov 9, probs L, pose 4, z 3, label,
    score; writes mean 3, cov 9, probs L (``word``-byte numbers). 164 bytes for L = 4, float32."""
    return word * ((3 + 9 + num_classes + 4 + 3 + 1 + 1) + (3 + 9 + num_classes))


def _belief_programs(params, reps: int):
    from sb2g_jax import belief as bel

    update = jax.vmap(bel.detection_update, in_axes=(0, 0, 0, 0, 0, 0, 0, None))

    @jax.jit
    def fused(mean, cov, probs, pose, z, label, score):
        def body(_, carry):
            return update(*carry, pose, z, label, score, params)
        return jax.lax.fori_loop(0, reps, body, (mean, cov, probs))

    once = jax.jit(lambda *a: update(*a, params))
    return fused, once


def _belief_rate(params, n: int, reps: int, repeats: int, seed: int):
    fused, once = _belief_programs(params, reps)
    dev = tuple(jnp.asarray(x, jnp.int32 if x.dtype.kind == "i" else jnp.float32) for x in belief_batch(n, seed))
    compile_s, t = _median_time(lambda: fused(*dev), repeats)
    return n * reps / t, compile_s, once, dev


def bench_belief(cfg: BenchConfig) -> list[Row]:
    from sb2g_jax import SensorParams

    params = SensorParams.default()
    n = cfg.belief_batch
    rate, compile_s, once, dev = _belief_rate(params, n, cfg.reps, cfg.repeats, cfg.seed)
    host = belief_batch(n, cfg.seed)
    p_np = {k: np.asarray(v, np.float64) for k, v in params.items()}
    got = once(*dev)
    want = numpy_detection_update(*host, p_np)
    np.testing.assert_allclose(np.asarray(got[2]), want[2], rtol=2e-3, atol=1e-5)
    np.testing.assert_allclose(np.asarray(got[0]), want[0], rtol=2e-3, atol=1e-4)
    t_np = timed(lambda: numpy_detection_update(*host, p_np), repeats=cfg.repeats).run_s
    np_rate = n / t_np
    flop = _cost(once.lower(*dev).compile())
    flop_per = (flop["flops"] + flop["transcendentals"]) / n
    rows = [Row("belief", f"detection updates, {n} objects x {cfg.reps} fused", rate, "updates/s", "NumPy float64",
                np_rate, rate / np_rate, compile_s, "agree to 2e-3")]
    rows += roofline_rows("belief", "update", rate, roofline_belief(params.num_classes), flop_per,
                          "FLOP: XLA cost analysis of one vmapped call")
    if cfg.curves:
        sizes = sorted({max(16, n // 16), max(16, n // 4), n, 4 * n})
        rates = [_belief_rate(params, m, cfg.reps, cfg.repeats, cfg.seed)[0] for m in sizes]
        _curve(cfg.curves, "belief_batch", "objects updated at once (batch)", sizes,
               {"detection_update": [1e9 / r for r in rates]}, "ns per update", f"belief detection update, {cfg.reps} fused")
    return rows


# ----------------------------------------------------------------------------------------- entropy


def numpy_expected_entropy(mean, cov, probs, poses, p, u):
    """Plain NumPy J_K (open space) of poses [S, T, 4] with uniforms u [K, T+1]. Same algorithm as
    sb2g_jax.entropy (CRN inverse CDF, spectral covariance update, log-space class update)."""
    mean, cov, probs, poses, u = (np.asarray(a, np.float64) for a in (mean, cov, probs, poses, u))
    s_num, horizon = poses.shape[:2]
    k_num, num_classes = u.shape[0], probs.shape[0]
    eig = np.maximum(np.linalg.eigvalsh(0.5 * (cov + cov.T)), 1e-12)

    def last_pos(pr):
        idx = np.arange(pr.shape[-1])
        return np.max(np.where(pr > 0, idx, 0), axis=-1)

    cls = np.minimum(np.sum(np.cumsum(probs)[None, :-1] <= u[:, :1], axis=1), last_pos(probs))  # [K]
    added = np.zeros((s_num, k_num))
    with np.errstate(divide="ignore"):
        log_w = np.broadcast_to(np.log(probs), (s_num, k_num, num_classes)).copy()
    conf = p["confusion"]
    for k in range(horizon):
        pose = poses[:, k]
        delta = mean[None, :] - pose[:, :3]
        d = np.sqrt(np.sum(delta ** 2, axis=1))
        bearing = np.where(d > 0, np.arctan2(delta[:, 1], delta[:, 0]) - pose[:, 3], 0.0)
        off = np.abs(np.mod(bearing[:, None] - p["cam_yaw"][None] + np.pi, 2 * np.pi) - np.pi)
        beta = off.min(axis=1)
        in_fov = (d <= p["max_range"]) & np.any(off <= p["cam_half_fov"][None], axis=1)
        pd = np.where(in_fov[:, None], p["p0"] * np.exp(-np.abs(p["m0"] - d[:, None]) / p["v0"]), 0.0)  # [S, L]
        sigma = p["sigma_pd"] * d[:, None] + p["sigma_pb"] * beta[:, None] + p["sigma_pl"] * p["gamma"][None]
        info = np.concatenate([np.zeros((s_num, 1)), 1.0 / sigma ** 2], axis=1)  # [S, L+1]
        prob_o = np.concatenate([(1 - pd)[:, :, None], pd[:, :, None] * conf[None]], axis=2)  # [S, L, L+1]
        cdf = np.cumsum(prob_o, axis=2)[:, cls]  # [S, K, L+1]
        last = last_pos(prob_o)[:, cls]  # [S, K]
        o = np.minimum(np.sum(cdf[..., :-1] <= u[None, :, k + 1, None], axis=2), last)  # [S, K]
        added += np.take_along_axis(info, o, axis=1)
        with np.errstate(divide="ignore"):
            log_lik = np.log(np.take_along_axis(prob_o, np.broadcast_to(o[:, None, :], (s_num, num_classes, k_num)),
                                                axis=2))  # [S, L, K]
        new = log_w + np.transpose(log_lik, (0, 2, 1))
        top = new.max(axis=2, keepdims=True)
        ok = top > -np.inf
        with np.errstate(invalid="ignore"):
            log_w = np.where(ok, new - np.where(ok, top, 0.0), log_w)
    h_pose = 0.5 * (3 * math.log(2 * math.pi * math.e) + np.sum(np.log(eig)[None, None] - np.log1p(eig * added[..., None]),
                                                                 axis=-1))
    log_p = log_w - np.log(np.sum(np.exp(log_w), axis=2, keepdims=True))
    pr = np.exp(log_p)
    h_class = -np.sum(np.where(pr > 0, pr * np.where(pr > 0, log_p, 0.0), 0.0), axis=2)
    return np.mean(h_pose + h_class, axis=1)




def entropy_case(s: int, horizon: int, seed: int):
    """A target belief and ``s`` random-walk pose sequences ``[S, T, 4]`` (float32) around it."""
    rng = np.random.RandomState(seed)
    mean = np.array([8.0 + rng.uniform(-3, 3), 8.0 + rng.uniform(-3, 3), 0.6], np.float32)
    a = rng.normal(size=(3, 3)) * 0.5
    cov = (a @ a.T + 0.1 * np.eye(3)).astype(np.float32)
    probs = rng.dirichlet(np.ones(4)).astype(np.float32)
    xy = 8.0 + np.cumsum(rng.normal(0, 0.7, (s, horizon, 2)), axis=1)
    poses = np.concatenate([xy, np.full((s, horizon, 1), 0.5), rng.uniform(-np.pi, np.pi, (s, horizon, 1))],
                           axis=2).astype(np.float32)
    return mean, cov, probs, poses


def roofline_entropy(s: int, horizon: int, samples: int, num_classes: int = 4, word: int = 4) -> float:
    """Compulsory bytes per sample-step of ``expected_entropy``: its inputs (the belief, the poses
    ``[S, T, 4]``, the uniforms ``[K, T+1]``) and its output ``[S]``, over ``S K T`` sample-steps."""
    total = word * (3 + 9 + num_classes + s * horizon * 4 + samples * (horizon + 1) + s)
    return total / (s * samples * horizon)


def _entropy_rate(params, s: int, horizon: int, k: int, repeats: int, seed: int):
    from sb2g_jax import entropy

    mean, cov, probs, poses = entropy_case(s, horizon, seed)
    key = jax.random.PRNGKey(seed)
    args = tuple(map(jnp.asarray, (mean, cov, probs, poses))) + (key,)
    fn = jax.jit(lambda m, c, p, x, kk: entropy.expected_entropy(m, c, p, x, params, kk, k))
    compile_s, t = _median_time(lambda: fn(*args), repeats)
    return s * k * horizon / t, compile_s, fn, args


def bench_entropy(cfg: BenchConfig) -> list[Row]:
    from sb2g_jax import SensorParams, entropy

    params = SensorParams.default()
    s, horizon, k = cfg.entropy_sequences, cfg.entropy_horizon, cfg.entropy_samples
    rate, compile_s, fn, args = _entropy_rate(params, s, horizon, k, cfg.repeats, cfg.seed)
    s_np = min(s, cfg.numpy_max_entropy)
    mean, cov, probs, poses = entropy_case(s, horizon, cfg.seed)
    u = np.asarray(entropy.crn_uniforms(args[-1], k, horizon))
    p_np = {k_: np.asarray(v, np.float64) for k_, v in params.items()}
    t_np = timed(lambda: numpy_expected_entropy(mean, cov, probs, poses[:s_np], p_np, u), repeats=1).run_s
    np_rate = s_np * k * horizon / t_np
    diff = float(np.max(np.abs(np.asarray(fn(*args))[:s_np] - numpy_expected_entropy(mean, cov, probs, poses[:s_np],
                                                                                       p_np, u))))
    if not diff < 1e-3:
        raise AssertionError(f"bench entropy: JAX and NumPy J_K differ by {diff}")
    cost = _cost(fn.lower(*args).compile())
    flop_per = (cost["flops"] + cost["transcendentals"]) / (s * k * horizon)
    rows = [Row("entropy", f"expected_entropy sample-steps, S={s} T={horizon} K={k}, open space", rate,
                "sample-steps/s", "NumPy float64" + (f" (at S={s_np})" if s_np < s else ""), np_rate, rate / np_rate,
                compile_s, f"max |JAX - NumPy| {diff:.1e} nats")]
    rows += roofline_rows("entropy", "sample-step", rate, roofline_entropy(s, horizon, k, params.num_classes),
                          flop_per, "FLOP: XLA cost analysis (the T loop is unrolled)")
    if cfg.curves:
        def sweep(values, make):
            return [1e9 / _entropy_rate(params, *make(v), cfg.repeats, cfg.seed)[0] for v in values]
        s_values = sorted({max(8, s // 16), max(8, s // 4), s, 4 * s})
        _curve(cfg.curves, "entropy_S", "pose sequences S", s_values,
               {f"T={horizon}, K={k}": sweep(s_values, lambda v: (v, horizon, k))}, "ns per sample-step",
               "expected entropy J_K")
        t_values = sorted({1, 2, 4, horizon, 2 * horizon})
        _curve(cfg.curves, "entropy_T", "horizon T", t_values,
               {f"S={s}, K={k}": sweep(t_values, lambda v: (s, v, k))}, "ns per sample-step", "expected entropy J_K")
        k_values = sorted({4, 8, k, 4 * k})
        _curve(cfg.curves, "entropy_K", "samples K", k_values,
               {f"S={s}, T={horizon}": sweep(k_values, lambda v: (s, horizon, v))}, "ns per sample-step",
               "expected entropy J_K")
    return rows


# ----------------------------------------------------------------------------------------- planner


def _room(size: int = 64, res: float = 0.25):
    from sb2g_jax.grid import OccupancyGrid

    data = np.zeros((size, size), np.int8)
    data[0, :] = data[-1, :] = data[:, 0] = data[:, -1] = 1
    mid = size // 2
    data[1:-1, mid] = 1
    data[mid - 4:mid + 4, mid] = 0  # a 2 m door
    return OccupancyGrid.create(data, res, (0.0, 0.0))


def bench_planner(cfg: BenchConfig) -> list[Row]:
    from sb2g_jax import SensorParams, bnb
    from sb2g_jax import episode as ep

    params = SensorParams.default()
    pc = ep.EpisodeConfig().planner
    grid = _room()
    rng = np.random.default_rng(cfg.seed + 1)
    cases = []
    for i in range(cfg.planner_beliefs):
        robot = np.array([rng.uniform(2, 6), rng.uniform(2, 14), 0.5, rng.uniform(-np.pi, np.pi)], np.float32)
        mean = np.array([*(robot[:2] + rng.uniform(-4, 4, 2)), 0.6], np.float32)
        a = rng.normal(size=(3, 3)) * 0.5
        cov = (a @ a.T + 0.1 * np.eye(3)).astype(np.float32)
        probs = rng.dirichlet(np.ones(4)).astype(np.float32)
        cases.append(tuple(map(jnp.asarray, (mean, cov, probs, robot))) + (jax.random.PRNGKey(100 + i),))
    search = jax.jit(lambda m, c, p, r, k: bnb.search(m, c, p, r, grid, params, pc, k))
    brute = jax.jit(lambda m, c, p, r, k: bnb.exhaustive(m, c, p, r, grid, params, pc, k))
    t_s, t_b, optimal, agree = [], [], 0, 0
    for i, case in enumerate(cases):
        ts, tb = timed(lambda: search(*case), repeats=cfg.repeats), timed(lambda: brute(*case), repeats=cfg.repeats)
        if i == 0:
            c_search, c_brute = ts.compile_s, tb.compile_s
        t_s.append(ts.run_s)
        t_b.append(tb.run_s)
        rs, rb = search(*case), brute(*case)
        optimal += bool(rs.optimal)
        agree += bool(~rs.optimal | (abs(float(rs.value) - float(rb.value)) <= 1e-4 * max(1.0, abs(float(rb.value)))))
    ms, ms_b = 1e3 * float(np.median(t_s)), 1e3 * float(np.median(t_b))
    note = (f"n={pc.num_primitives}, T={pc.horizon}, K={pc.num_samples}, budget {pc.node_budget}; "
            f"proven optimal {optimal}/{len(cases)}, optimal values equal brute force {agree}/{len(cases)}")
    return [Row("planner", "one active-search decision (bnb.search)", ms, "ms (median)",
                f"exhaustive {pc.num_primitives}^{pc.horizon}", ms_b, ms_b / ms, c_search,
                note + f"; brute force compile {c_brute:.1f} s")]


# --------------------------------------------------------------------------------------------- sim


def _offices(n: int, seed: int, distinct: int = 16):
    """``n`` procedural offices: ``min(n, distinct)`` different ones, repeated (building thousands of
    offices on the host would take longer than the benchmark)."""
    from sb2g_jax import world as wd

    keys = [jax.random.fold_in(jax.random.PRNGKey(seed), i) for i in range(min(n, distinct))]
    worlds = wd.stack_worlds([wd.office(k) for k in keys])
    return jax.tree.map(lambda x: x[np.arange(n) % len(keys)], worlds)


def bench_sim(cfg: BenchConfig) -> list[Row]:
    from sb2g_jax import episode as ep
    from sb2g_jax import sim

    config = ep.EpisodeConfig().sim
    steps = cfg.sim_steps

    @jax.jit
    def run(worlds, keys, velocity):
        states = jax.vmap(lambda w, k: sim.reset(w, k, config=config))(worlds, keys)

        def body(s, _):
            control = sim.Control(velocity=velocity, climb=jnp.zeros(velocity.shape[0], bool),
                                  stair=jnp.full(velocity.shape[0], -1, jnp.int32))
            s, sensor = jax.vmap(lambda w, st, c: sim.step(w, st, c, config=config))(worlds, s, control)
            return s, sensor.detections.mask.sum()

        s, counts = jax.lax.scan(body, states, None, length=steps)
        return s.time, counts.sum()

    def measure_batch(n):
        worlds = _offices(n, cfg.seed)
        keys = jax.random.split(jax.random.PRNGKey(cfg.seed + 2), n)
        velocity = jnp.tile(jnp.array([[0.6, 0.1, 0.2]], jnp.float32), (n, 1))
        compile_s, t = _median_time(lambda: run(worlds, keys, velocity), cfg.repeats)
        return n * steps / t, compile_s, (worlds, keys, velocity)

    b = cfg.sim_batch
    rate, compile_s, args = measure_batch(b)
    rate1 = measure_batch(1)[0] if b > 1 else rate  # --sim-batch 1: one compile, ratio 1
    sub = config.substeps
    rows = [Row("sim", f"control steps ({config.control_dt} s each, sensing every {config.sense_every}), "
                       f"batch {b} x {steps}", rate, "steps/s", "batch 1", rate1, rate / rate1, compile_s,
                f"{config.lidar_beams} LIDAR beams, {sub} physics steps each"),
            Row("sim", f"physics steps, batch {b}", rate * sub, "steps/s", "batch 1", rate1 * sub, rate / rate1,
                compile_s, f"{sub} physics steps per control step; sensing cost included")]
    cost = _cost(run.lower(*args).compile())
    per = b  # the scan over control steps is one loop: XLA counts its body once
    rows += roofline_rows("sim", "control step", rate, cost["bytes accessed"] / per,
                          (cost["flops"] + cost["transcendentals"]) / per,
                          "bytes and FLOP: XLA cost analysis, loops (solver, scan) counted once: lower bounds")
    if cfg.curves:
        sizes = sorted({1, max(1, b // 4), b, 4 * b})
        rates = [measure_batch(m)[0] * sub for m in sizes]
        _curve(cfg.curves, "sim_batch", "worlds stepped at once (batch)", sizes,
               {"physics step": [1e9 / r for r in rates]}, "ns per physics step", "MJX simulator with sensing")
    return rows


# ----------------------------------------------------------------------------------------- episode


def bench_episode(cfg: BenchConfig) -> list[Row]:
    from sb2g_jax import episode as ep
    from sb2g_jax import study

    decisions = cfg.episode_decisions
    config = dataclasses.replace(ep.EpisodeConfig(), duration=decisions * ep.EpisodeConfig().planner.dt)
    sizes = (cfg.episode_batch, 1) if cfg.episode_baseline and cfg.episode_batch > 1 else (cfg.episode_batch,)
    rates, compiles = {}, {}
    for n in sizes:
        put = study.batch_put if n % jax.local_device_count() == 0 else (lambda tree: tree)
        worlds = put(_offices(n, cfg.seed))
        keys = put(jax.vmap(lambda i: jax.random.fold_in(jax.random.PRNGKey(cfg.seed + 1), i))(jnp.arange(n)))
        flags = put(study.stack_flags([ep.METHODS[i % len(ep.METHODS)] for i in range(n)]))

        def call():
            return study.run_batch(config, worlds, keys, flags, chunk=decisions)[0].path_length

        compiles[n], t = _median_time(call, cfg.repeats)
        rates[n] = n * decisions * config.planner.dt / t  # simulated robot-seconds per wall second
    b = cfg.episode_batch
    row_note = f"{decisions} decisions x {config.decision_steps} sim steps, methods {','.join(ep.METHODS)} cycling"
    if len(sizes) > 1:
        return [Row("episode", f"closed-loop episodes, batch {b}", rates[b], "robot-s/s", "batch 1",
                    rates[1], rates[b] / rates[1], compiles[b], row_note)]
    return [Row("episode", f"closed-loop episodes, batch {b}", rates[b], "robot-s/s", "real time",
                1.0, rates[b], compiles[b], row_note)]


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


# ------------------------------------------------------------------------------------------ report

_BENCHES = {"peak": bench_peak, "belief": bench_belief, "entropy": bench_entropy, "planner": bench_planner,
            "sim": bench_sim, "episode": bench_episode}


def versions() -> str:
    """jax / jaxlib / mujoco / mujoco-mjx versions (``-`` for a package that is not installed)."""
    from importlib import metadata

    got = []
    for pkg in ("jax", "jaxlib", "mujoco", "mujoco-mjx"):
        try:
            got.append(f"{pkg} {metadata.version(pkg)}")
        except metadata.PackageNotFoundError:
            got.append(f"{pkg} -")
    return ", ".join(got)


def load_average() -> str:
    try:
        return " ".join(f"{v:.2f}" for v in os.getloadavg()) + f" on {os.cpu_count()} cores"
    except OSError:
        return "unknown"


def header() -> str:
    return (f"sb2g bench on {device_name()}, {jax.local_device_count()} device(s), {versions()}, "
            f"{datetime.datetime.now().isoformat(timespec='seconds')}, load average {load_average()}")


def _fmt(v: float) -> str:
    return "-" if v is None or not math.isfinite(v) else f"{v:.4g}"


def table(rows: list[Row]) -> str:
    """A Markdown table of the rows."""
    lines = ["| benchmark | metric | compile s | measured | baseline (same run) | ratio | notes |",
             "|---|---|---:|---:|---:|---:|---|"]
    for r in rows:
        comp = "" if not math.isfinite(r.compile_s) else f"{r.compile_s:.1f}"
        lines.append(f"| {r.benchmark} | {r.metric} | {comp} | {_fmt(r.value)} {r.unit} | {r.baseline}: "
                     f"{_fmt(r.baseline_value)} {r.unit} | {_fmt(r.ratio)}x | {r.note} |")
    return "\n".join(lines)


def write_json(rows: list[Row], path, command: str = "") -> None:
    """The rows and the run's context as JSON (``rows``: benchmark, metric, device, value, unit, ...)."""
    doc = {"device": device_name(), "versions": versions(), "load_average": load_average(),
           "date": datetime.datetime.now().isoformat(timespec="seconds"), "command": command,
           "rows": [r.to_json() for r in rows]}
    path = pathlib.Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(doc, indent=1) + "\n")


def record(rows: list[Row], command: str, path=None) -> pathlib.Path:
    """Appends a dated entry (card, versions, load average, command, table) to ``path`` (default RESULTS_MD)."""
    path = pathlib.Path(RESULTS_MD if path is None else path)
    if not path.exists():
        raise FileNotFoundError(f"no RESULTS.md at {path} (run from a source checkout, or pass the file)")
    text = (f"\n### sb2g bench — {device_name()}, {datetime.date.today().isoformat()}\n\n"
            f"Command: `{command}`; {versions()}; load average {load_average()}.\n\n{table(rows)}\n")
    with open(path, "a") as f:
        f.write(text)
    return path


def run(cfg: BenchConfig = BenchConfig(), out: Callable[[str], None] = print) -> list[Row]:
    """Runs the selected parts (``peak`` first, so the roofline rows have ceilings), printing a
    progress line per part, then the header and the table."""
    cfg.validate()
    _PEAK.clear()
    out(header())
    rows = []
    dev = device_name()
    for part in PARTS:
        if part in cfg.parts:
            t0 = time.perf_counter()
            got = [dataclasses.replace(r, device=dev) for r in _BENCHES[part](cfg)]
            rows += got
            out(f"  {part}: done in {time.perf_counter() - t0:.1f} s")
    out("")
    out(table(rows))
    out("ratio: times better than the baseline measured in this run (rates: value / baseline; latencies: "
        "baseline / value; the episode without --episode-baseline: against real time); roofline rows: the "
        "fraction of the measured peak, the binding resource marked")
    return rows


__all__ = ["PARTS", "BenchConfig", "Row", "run", "table", "header", "write_json", "record", "versions",
           "bench_peak", "bench_belief", "bench_entropy", "bench_planner", "bench_sim", "bench_episode",
           "roofline_rows", "roofline_belief", "roofline_entropy", "numpy_detection_update",
           "numpy_expected_entropy", "belief_batch", "entropy_case"]
