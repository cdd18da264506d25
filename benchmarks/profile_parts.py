"""What each part of a decision costs at a given batch: the parts timed alone on warm episode states.

A batch of default offices runs ``--warmup`` decisions of one method (flags shared by the batch,
as in a ``sb2g study`` batch), then each part of ``episode.decide`` (its stage functions in
``agent``, called as the decision calls them) is jitted under ``vmap`` on those states and timed (best of ``--repeats``): the whole decision, one distance field, the
search planner on the current target, one simulator step with and without sensing, the belief
update on that step's detections, and the two map updates. Parts timed alone miss the fusion
across part boundaries, so their sum need not equal the decision; what they show is which part
to make cheaper. ``sweeps`` is the number of distance-field sweeps the batch's while loop ran
(the slowest episode sets it under ``vmap``).

Usage:
  python benchmarks/profile_parts.py --batch 16                 # CPU: a few minutes
  python benchmarks/profile_parts.py --batch 1000 --method sb2g # GPU
"""

from __future__ import annotations

import argparse
import datetime
import time

import jax
import jax.numpy as jnp
import numpy as np

from sb2g_jax import agent, bnb, sim, world
from sb2g_jax import episode as ep
from sb2g_jax import navigation as nav
from sb2g_jax.config import SensorParams
from sb2g_jax.measure import timed


def _best_time(fn, args, repeats):
    """(output, first call seconds, median seconds) through ``measure.timed``."""
    t = timed(lambda: fn(*args), repeats=repeats)
    return fn(*args), t.first_s, t.run_s


def warm_states(batch: int, method: str, cfg: ep.EpisodeConfig):
    """``(worlds, flags, states)``: ``batch`` default offices after ``cfg.num_decisions`` decisions of
    ``method`` (one compiled call, the compile included in the printed time)."""
    worlds = world.stack_worlds([world.office(k) for k in jax.random.split(jax.random.PRNGKey(0), batch)])
    keys = jax.random.split(jax.random.PRNGKey(1), batch)
    flags = ep.method_flags(method)

    def warm(w, k):
        s = ep.init_episode(w, k, flags, cfg)
        return jax.lax.scan(lambda s, _: (ep.decide(w, s, flags=flags, config=cfg)[0], None), s, None,
                            length=cfg.num_decisions)[0]

    t0 = time.perf_counter()
    states = jax.block_until_ready(jax.jit(jax.vmap(warm))(worlds, keys))
    print(f"warm-up ({cfg.num_decisions} decisions, compile included): {time.perf_counter() - t0:.1f} s", flush=True)
    return worlds, flags, states


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--batch", type=int, default=16, help="episodes at once (default 16)")
    ap.add_argument("--method", default="sb2g", choices=ep.METHODS, help="method of the batch (default sb2g)")
    ap.add_argument("--warmup", type=int, default=30, help="decisions run before timing (default 30)")
    ap.add_argument("--repeats", type=int, default=3, help="timed calls per part, best kept (default 3)")
    args = ap.parse_args()

    cfg = ep.EpisodeConfig(duration=float(args.warmup))
    b = args.batch
    params = SensorParams.default()
    worlds, flags, states = warm_states(b, args.method, cfg)

    def view(w, s):
        # The decision's own view stage (agent.view): the robot's floor map and where it may go.
        pose = s.belief.robot.mean
        floor = agent.floor_of(pose[2], w.floor_height, w.occupancy.shape[0])
        return agent.view(s.maps, pose, floor, floor_height=w.floor_height, climbing=s.sim.climbing,
                          goal_reachable=s.goal_reachable, flags=flags, config=cfg)

    def passable_and_seed(w, s):
        v = view(w, s)
        seed = jnp.zeros(v.grid.data.shape, bool).at[v.cell[0], v.cell[1]].set(True)
        return v.known_passable, seed

    def sweeps(passable, seed):
        # The while loop's trip count: rerun with growing caps until the field stops changing.
        full = nav.distance_field(passable, seed, max_iters=cfg.nav_iters)
        counts = [nav.distance_field(passable, seed, max_iters=i) for i in (1, 2, 4, 8, 16, 32)]
        same = jnp.stack([jnp.all(jnp.where(jnp.isinf(full), jnp.isinf(c), jnp.abs(c - full) < 1e-3))
                          for c in counts])
        return jnp.where(jnp.any(same), jnp.array([1, 2, 4, 8, 16, 32])[jnp.argmax(same)], cfg.nav_iters)

    passable, seeds = jax.jit(jax.vmap(passable_and_seed))(worlds, states)

    def search(w, s):
        v = view(w, s)
        o = s.belief.objects
        t = jnp.maximum(s.target, 0)
        return bnb.search(o.mean[t], o.cov[t], o.class_probs[t], s.belief.robot.mean, v.grid, params, cfg.planner,
                          s.key).nodes_expanded

    def step(w, s, sense):
        control = sim.Control(velocity=jnp.array([0.5, 0.0, 0.2]), climb=jnp.zeros((), bool), stair=jnp.int32(-1))
        return sim.step(w, s.sim, control, params=params, config=cfg.sim, sense=sense)

    _, sensor = jax.jit(jax.vmap(lambda w, s: step(w, s, True)))(worlds, states)

    kw = dict(flags=flags, belief_params=params, config=cfg)

    def update(w, s, sensor):  # the perceive stage's belief part
        return agent.update_belief(s.belief, sensor, s.maps, floor_height=w.floor_height, **kw)

    def maps(w, s, sensor):  # the perceive stage's map part
        return agent.update_maps(s.maps, sensor, floor_height=w.floor_height, **kw)

    parts = [
        ("decide (whole decision)", jax.jit(jax.vmap(lambda w, s: ep.decide(w, s, flags=flags, config=cfg)[0])),
         (worlds, states)),
        ("distance_field (one field)", jax.jit(jax.vmap(lambda p, g: nav.distance_field(p, g, max_iters=cfg.nav_iters))),
         (passable, seeds)),
        ("bnb.search (planner)", jax.jit(jax.vmap(search)), (worlds, states)),
        ("sim.step, sensing", jax.jit(jax.vmap(lambda w, s: step(w, s, True))), (worlds, states)),
        ("sim.step, no sensing", jax.jit(jax.vmap(lambda w, s: step(w, s, False))), (worlds, states)),
        ("belief.update", jax.jit(jax.vmap(update)), (worlds, states, sensor)),
        ("map updates", jax.jit(jax.vmap(maps)), (worlds, states, sensor)),
    ]
    rows = []
    for name, fn, fargs in parts:
        _, first, best = _best_time(fn, fargs, args.repeats)
        rows.append((name, first, best * 1e3))
        print(f"  {name:28s} compile+run {first:6.1f} s, {best * 1e3:9.2f} ms", flush=True)
    n_sweeps = np.asarray(jax.jit(jax.vmap(sweeps))(passable, seeds))
    dev = jax.devices()[0]
    steps = cfg.decision_steps
    every = cfg.sim.sense_every
    print(f"\n## profile_parts — {dev.device_kind} ({dev.platform}), {datetime.date.today()}, jax {jax.__version__}")
    print(f"batch {b} of {args.method}, after {args.warmup} decisions, best of {args.repeats}; a decision = "
          f"4 distance fields, 1 planner call, {steps} simulator steps ({steps // every} sensing), "
          f"{steps // every} belief and map updates\n")
    print("| part | compile + first call (s) | ms per call of the batch |")
    print("|---|---|---|")
    for name, c, ms in rows:
        print(f"| {name} | {c:.1f} | {ms:.2f} |")
    print(f"\ndistance-field sweeps to converge from the robot: median {np.median(n_sweeps):.0f}, "
          f"max {n_sweeps.max()} (cap {cfg.nav_iters}; the batch runs the max)")


if __name__ == "__main__":
    main()
