"""The simulator-side parts of ``sb2g bench`` (see ``bench``): MJX simulator steps of a batch of
procedural offices against batch 1, and a batch of closed-loop episodes against real time."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from sb2g_jax.bench_core import BenchConfig, Row, _cost, _curve, _median_time, roofline_rows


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


