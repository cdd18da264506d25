"""``sb2g bench``: a quick, packaged benchmark of the four hot paths, each against a baseline timed in the same run.

Parts (``--parts``, default all), each compiled first and then timed (best of ``--repeats`` calls,
every call ended by ``block_until_ready``):

* ``belief``: single-object detection updates per second (``belief.detection_update`` vmapped
  over ``--belief-batch`` objects, ``--reps`` successive updates fused in one ``fori_loop``) against
  a loop-free NumPy float64 implementation of the same equations (DESIGN section 4). The two are
  checked to agree.
* ``planner``: latency of one active-search decision (``bnb.search`` with the episode's
  ``PlannerConfig``, a room with a wall and a door, ``--planner-beliefs`` random target beliefs)
  against brute force over all ``n^T`` sequences (``bnb.exhaustive``, same primitives and samples),
  with the share of decisions that branch and bound proved optimal.
* ``sim``: MJX simulator control steps per second (physics, LIDAR, cameras, detector) for a batch
  of ``--sim-batch`` procedural offices against batch 1.
* ``episode``: one short batch of closed-loop episodes (``--episode-batch`` episodes of
  ``--episode-decisions`` decisions, methods cycling through ``episode.METHODS``, as a study runs
  them): simulated robot-seconds per wall second, i.e. against real time; ``--episode-baseline``
  also times batch 1 (one more compilation).

The defaults take about a minute or two on a 2-core CPU, most of it compiling the episode; the
numbers that matter come from a GPU (``benchmarks/`` has the full sweeps).
"""

from __future__ import annotations

import dataclasses
import datetime
import math
import time
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np

PARTS = ("belief", "planner", "sim", "episode")


@dataclasses.dataclass(frozen=True)
class BenchConfig:
    """Sizes of ``sb2g bench`` (defaults finish in about a minute or two on a 2-core CPU)."""

    parts: tuple = PARTS
    belief_batch: int = 20_000  # objects updated at once
    reps: int = 20  # fused successive updates per timed belief call
    planner_beliefs: int = 5  # random target beliefs (one decision each)
    sim_batch: int = 8  # offices stepped at once (baseline: 1)
    sim_steps: int = 20  # control steps per timed simulator call
    episode_batch: int = 4  # episodes in the timed batch
    episode_decisions: int = 10  # decisions of each timed episode
    episode_baseline: bool = False  # also time batch 1 (one more compilation)
    repeats: int = 3  # timed calls per measurement (best is reported)
    seed: int = 0

    def validate(self) -> "BenchConfig":
        """Raises ``ValueError`` naming the setting when one is invalid."""
        unknown = [p for p in self.parts if p not in PARTS]
        if unknown or not self.parts:
            raise ValueError(f"parts must be a non-empty subset of {','.join(PARTS)}, got {','.join(self.parts)}")
        for name in ("belief_batch", "reps", "planner_beliefs", "sim_batch", "sim_steps", "episode_batch",
                     "episode_decisions", "repeats"):
            value = getattr(self, name)
            if not isinstance(value, int) or value < 1:
                raise ValueError(f"{name.replace('_', '-')} must be an int >= 1, got {value!r}")
        n = jax.local_device_count()
        if self.episode_batch % n:
            raise ValueError(f"episode-batch ({self.episode_batch}) must be a multiple of the local device count ({n})")
        return self


@dataclasses.dataclass(frozen=True)
class Row:
    part: str
    what: str
    compile_s: float
    value: float  # the measured rate or latency
    unit: str
    baseline: str  # what the ratio compares against
    baseline_value: float
    ratio: float  # how many times faster than the baseline
    note: str = ""


def _best(fn: Callable, repeats: int) -> float:
    best = math.inf
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn())
        best = min(best, time.perf_counter() - t0)
    return best


def _compile_and_time(fn: Callable, repeats: int) -> tuple[float, float]:
    t0 = time.perf_counter()
    jax.block_until_ready(fn())
    return time.perf_counter() - t0, _best(fn, repeats)


# ------------------------------------------------------------------------------------------ belief


def numpy_detection_update(mean, cov, probs, pose, z, label, score, p):
    """Loop-free NumPy (float64) detection update over a batch, written from DESIGN section 4."""
    delta = mean - pose[:, :3]
    d = np.sqrt((delta ** 2).sum(-1))
    bearing = np.where(d > 0, np.arctan2(delta[:, 1], delta[:, 0]) - pose[:, 3], 0.0)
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
    noise = (sigma ** 2)[:, None, None] * np.eye(3)
    gain = np.linalg.solve(cov + noise, cov).transpose(0, 2, 1)
    a = np.eye(3) - gain
    new_cov = a @ cov @ a.transpose(0, 2, 1) + gain @ noise @ gain.transpose(0, 2, 1)
    new_mean = mean + (gain @ (z - mean)[..., None])[..., 0]
    return new_mean, new_cov, post


def _belief_batch(n: int, seed: int):
    rng = np.random.default_rng(seed)
    mean = rng.uniform(-5, 5, (n, 3))
    a = rng.normal(size=(n, 3, 3)) * 0.3
    cov = a @ a.transpose(0, 2, 1) + 0.05 * np.eye(3)
    probs = rng.dirichlet(np.ones(4), n)
    pose = np.concatenate([rng.uniform(-5, 5, (n, 3)), rng.uniform(-np.pi, np.pi, (n, 1))], -1)
    z = mean + rng.normal(size=(n, 3)) * 0.3
    label = rng.integers(0, 4, n)
    score = rng.uniform(0, 1, n)
    return mean, cov, probs, pose, z, label, score


def bench_belief(cfg: BenchConfig) -> list[Row]:
    from sb2g_jax import SensorParams
    from sb2g_jax import belief as bel

    params = SensorParams.default()
    host = _belief_batch(cfg.belief_batch, cfg.seed)
    dev = tuple(jnp.asarray(x, jnp.int32 if x.dtype.kind == "i" else jnp.float32) for x in host)
    update = jax.vmap(bel.detection_update, in_axes=(0, 0, 0, 0, 0, 0, 0, None))

    @jax.jit
    def fused(mean, cov, probs, pose, z, label, score):
        def body(_, carry):
            return update(*carry, pose, z, label, score, params)
        return jax.lax.fori_loop(0, cfg.reps, body, (mean, cov, probs))

    once = jax.jit(lambda *a: update(*a, params))
    compile_s, t_jax = _compile_and_time(lambda: fused(*dev), cfg.repeats)
    p_np = {k: np.asarray(v, np.float64) for k, v in params.items()}
    got = once(*dev)
    want = numpy_detection_update(*host, p_np)
    np.testing.assert_allclose(np.asarray(got[2]), want[2], rtol=2e-3, atol=1e-5)
    np.testing.assert_allclose(np.asarray(got[0]), want[0], rtol=2e-3, atol=1e-4)
    t_np = math.inf
    for _ in range(cfg.repeats):
        t0 = time.perf_counter()
        numpy_detection_update(*host, p_np)
        t_np = min(t_np, time.perf_counter() - t0)
    rate, np_rate = cfg.belief_batch * cfg.reps / t_jax, cfg.belief_batch / t_np
    return [Row("belief", f"detection updates, {cfg.belief_batch} objects x {cfg.reps} fused", compile_s, rate,
                "updates/s", "NumPy float64", np_rate, rate / np_rate, "agree to 2e-3")]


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
    c_search, _ = _compile_and_time(lambda: search(*cases[0]), 1)
    c_brute, _ = _compile_and_time(lambda: brute(*cases[0]), 1)
    t_s, t_b, optimal, agree = [], [], 0, 0
    for case in cases:
        t_s.append(_best(lambda: search(*case), cfg.repeats))
        t_b.append(_best(lambda: brute(*case), cfg.repeats))
        rs, rb = search(*case), brute(*case)
        optimal += bool(rs.optimal)
        agree += bool(~rs.optimal | (abs(float(rs.value) - float(rb.value)) <= 1e-4 * max(1.0, abs(float(rb.value)))))
    ms, ms_b = 1e3 * float(np.median(t_s)), 1e3 * float(np.median(t_b))
    note = (f"n={pc.num_primitives}, T={pc.horizon}, K={pc.num_samples}, budget {pc.node_budget}; "
            f"proven optimal {optimal}/{len(cases)}, optimal values equal brute force {agree}/{len(cases)}")
    return [Row("planner", "one active-search decision (bnb.search)", c_search, ms, "ms (median)",
                f"exhaustive {pc.num_primitives}^{pc.horizon}", ms_b, ms_b / ms, note + f"; brute force compile {c_brute:.1f} s")]


# --------------------------------------------------------------------------------------------- sim


def _offices(n: int, seed: int):
    from sb2g_jax import world as wd

    keys = [jax.random.fold_in(jax.random.PRNGKey(seed), i) for i in range(n)]
    return wd.stack_worlds([wd.office(k) for k in keys])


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

    rates, compiles = {}, {}
    for n in (1, cfg.sim_batch):
        worlds = _offices(n, cfg.seed)
        keys = jax.random.split(jax.random.PRNGKey(cfg.seed + 2), n)
        velocity = jnp.tile(jnp.array([[0.6, 0.1, 0.2]], jnp.float32), (n, 1))
        compiles[n], t = _compile_and_time(lambda: run(worlds, keys, velocity), cfg.repeats)
        rates[n] = n * steps / t
    b = cfg.sim_batch
    return [Row("sim", f"control steps ({config.control_dt} s each, sensing every {config.sense_every}), "
                       f"batch {b} x {steps}", compiles[b], rates[b], "steps/s", "batch 1", rates[1],
                rates[b] / rates[1], f"{config.lidar_beams} LIDAR beams, {config.substeps} physics steps each")]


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

        compiles[n], t = _compile_and_time(call, cfg.repeats)
        rates[n] = n * decisions * config.planner.dt / t  # simulated robot-seconds per wall second
    b = cfg.episode_batch
    row_note = f"{decisions} decisions x {config.decision_steps} sim steps, methods {','.join(ep.METHODS)} cycling"
    if len(sizes) > 1:
        return [Row("episode", f"closed-loop episodes, batch {b}", compiles[b], rates[b], "robot-s/s", "batch 1",
                    rates[1], rates[b] / rates[1], row_note)]
    return [Row("episode", f"closed-loop episodes, batch {b}", compiles[b], rates[b], "robot-s/s", "real time",
                1.0, rates[b], row_note)]


# ------------------------------------------------------------------------------------------ report

_BENCHES = {"belief": bench_belief, "planner": bench_planner, "sim": bench_sim, "episode": bench_episode}


def header() -> str:
    dev = jax.devices()[0]
    return (f"sb2g bench on {dev.device_kind} ({jax.default_backend()}, {jax.local_device_count()} device(s)), "
            f"jax {jax.__version__}, {datetime.datetime.now().isoformat(timespec='seconds')}")


def table(rows: list[Row]) -> str:
    """A Markdown table of the rows."""
    lines = ["| part | what | compile s | measured | baseline (same run) | x baseline | notes |",
             "|---|---|---:|---:|---:|---:|---|"]
    for r in rows:
        lines.append(f"| {r.part} | {r.what} | {r.compile_s:.1f} | {r.value:.4g} {r.unit} | {r.baseline}: "
                     f"{r.baseline_value:.4g} {r.unit} | {r.ratio:.3g}x | {r.note} |")
    return "\n".join(lines)


def run(cfg: BenchConfig = BenchConfig(), out: Callable[[str], None] = print) -> list[Row]:
    """Runs the selected parts, printing a progress line per part, then the header and the table."""
    cfg.validate()
    out(header())
    rows = []
    for part in PARTS:
        if part in cfg.parts:
            t0 = time.perf_counter()
            got = _BENCHES[part](cfg)
            rows += got
            out(f"  {part}: done in {time.perf_counter() - t0:.1f} s")
    out("")
    out(table(rows))
    out("x baseline: how many times faster than the baseline measured in this run (for the episode "
        "without --episode-baseline: than real time)")
    return rows


__all__ = ["PARTS", "BenchConfig", "Row", "run", "table", "header", "bench_belief", "bench_planner", "bench_sim",
           "bench_episode", "numpy_detection_update"]
