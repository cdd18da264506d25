"""Throughput of the MJX simulator on the default office, sensing at 10 Hz included.

For each batch size, ``--steps`` control steps (each ``SimConfig.substeps`` physics steps plus a
sensing frame: LIDAR rays, a line-of-sight ray per object, the detector, clutter and odometry)
run in one jitted ``lax.scan`` over a ``vmap`` of different procedural offices (one padded size
class). Reported: physics steps per second (batch x control steps x substeps / wall time),
control steps per second, and the ratio against batch 1 measured in the same run.

Usage:
  python benchmarks/bench_sim.py --sizes 1 16 256 4096 --steps 100
  python benchmarks/bench_sim.py --quick          # CPU-sized run
``--record`` appends the table, with card, date and command, to benchmarks/RESULTS.md.
"""

from __future__ import annotations

import argparse
import datetime
import pathlib
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

from sb2g_jax import sim, world
from sb2g_jax.measure import timed


def _batch_of_offices(n: int, distinct: int, seed: int):
    """``n`` offices (``distinct`` different ones repeated), stacked along a new leading axis."""
    keys = jax.random.split(jax.random.PRNGKey(seed), distinct)
    worlds = [world.office(k) for k in keys]
    worlds = world.stack_worlds(worlds)
    idx = np.arange(n) % distinct
    return jax.tree.map(lambda x: x[idx], worlds)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[1, 16, 256, 1024, 4096])
    ap.add_argument("--steps", type=int, default=100, help="control steps per timed call (10 Hz)")
    ap.add_argument("--distinct", type=int, default=8, help="different offices in a batch")
    ap.add_argument("--quick", action="store_true", help="small CPU run: sizes 1 8 32, 20 steps")
    ap.add_argument("--sense-every", type=int, default=1, help="sensing every k control steps (1 = 10 Hz)")
    ap.add_argument("--lidar-beams", type=int, default=sim.SimConfig.lidar_beams)
    ap.add_argument("--physics-dt", type=float, default=sim.SimConfig.physics_dt)
    ap.add_argument("--contact-boxes", type=int, default=sim.SimConfig.contact_boxes)
    ap.add_argument("--solver-iterations", type=int, default=sim.SimConfig.solver_iterations,
                    help="MuJoCo solver Newton iterations (MuJoCo's default: 100)")
    ap.add_argument("--solver-ls-iterations", type=int, default=sim.SimConfig.solver_ls_iterations,
                    help="MuJoCo solver line-search iterations (MuJoCo's default: 50)")
    ap.add_argument("--repeats", type=int, default=1, help="timed calls per batch size (median reported)")
    ap.add_argument("--record", action="store_true", help="append the table to benchmarks/RESULTS.md")
    args = ap.parse_args(argv)
    if args.quick:
        args.sizes, args.steps = [1, 8, 32], 20

    config = sim.SimConfig(sense_every=args.sense_every, lidar_beams=args.lidar_beams, physics_dt=args.physics_dt,
                           contact_boxes=args.contact_boxes, solver_iterations=args.solver_iterations,
                           solver_ls_iterations=args.solver_ls_iterations).validate()
    device = jax.devices()[0].device_kind

    @jax.jit
    def run(worlds, keys, velocity):
        states = jax.vmap(lambda w, k: sim.reset(w, k, config=config))(worlds, keys)

        def body(s, _):
            s, sensor = jax.vmap(lambda w, st, v: sim.step(w, st, v, config=config))(worlds, s, velocity)
            return s, sensor.detections.mask.sum()

        s, counts = jax.lax.scan(body, states, None, length=args.steps)
        return s.time, counts.sum()

    header = "| batch | compile (s) | wall (s) | physics steps/s | control steps/s | speed-up vs batch 1 |"
    rows = [header, "|---|---|---|---|---|---|"]
    print(f"bench_sim on {device} ({jax.default_backend()}), jax {jax.__version__}, {args.steps} control steps "
          f"x {config.substeps} physics steps (dt {config.physics_dt} s), sensing every {config.sense_every} control "
          f"step(s), {config.lidar_beams} LIDAR beams, contact boxes {config.contact_boxes}", flush=True)
    print(header, flush=True)
    base = None
    for n in args.sizes:
        worlds = _batch_of_offices(n, min(args.distinct, n), seed=0)
        keys = jax.random.split(jax.random.PRNGKey(1), n)
        rng = np.random.default_rng(n)
        velocity = jnp.asarray(rng.uniform([-0.5, -0.5, -1.0], [1.0, 0.5, 1.0], (n, 3)), jnp.float32)
        t = timed(lambda: run(worlds, keys, velocity), repeats=args.repeats)
        t_compile, wall = t.compile_s, t.run_s
        _, count = run(worlds, keys, velocity)
        phys = n * args.steps * config.substeps / wall
        ctrl = n * args.steps / wall
        base = phys if base is None else base
        row = f"| {n} | {t_compile:.1f} | {wall:.3f} | {phys:.3e} | {ctrl:.3e} | {phys / base:.1f}x |"
        rows.append(row)
        print(row + f"  ({int(count)} detections)", flush=True)
    if args.record:
        cmd = "python benchmarks/bench_sim.py " + " ".join(sys.argv[1:] if argv is None else argv)
        stamp = datetime.date.today().isoformat()
        text = (f"\n### bench_sim — {device}, {stamp}\n\nCommand: `{cmd}`; jax {jax.__version__}, "
                f"backend {jax.default_backend()}.\n\n" + "\n".join(rows) + "\n")
        with open(pathlib.Path(__file__).with_name("RESULTS.md"), "a") as f:
            f.write(text)


if __name__ == "__main__":
    main()
