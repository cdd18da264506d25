"""Planner throughput: expected entropy J_K and branch-and-bound decisions (DESIGN.md section 5).

Prints one table per part, with the device kind and the date:

1. ``expected_entropy`` throughput in (sequence x sample x step) evaluations per second for batches
   of S pose sequences (T = 8, K = 32 by default), against a plain NumPy (float64, vectorised)
   implementation of the same objective on the same uniforms, measured in the same run; the max
   |JAX - NumPy| difference shows they compute the same thing. Open space (no grid: no occlusion),
   plus one JAX row with an occupancy grid (line of sight through it).
2. ``search`` latency and nodes expanded (as a fraction of n^T) for (n, T) = (8, 5), (20, 4),
   (20, 8), K = 32, in a room with walls, over several random beliefs; optimal fraction and the
   gap ``value - lower_bound`` when not proven. The NumPy reference is exhaustive evaluation of the
   same objective over all n^T sequences (open space) when n^T <= --numpy-max-seq, otherwise its
   time is extrapolated from its measured throughput (marked ``est.``).

Compilation is timed apart from running; every timed call ends in ``block_until_ready``.

Usage::

    python benchmarks/bench_planner.py            # full sizes (GPU): S up to 1e5, budgets of PlannerConfig
    python benchmarks/bench_planner.py --quick    # CPU-sized
"""

from __future__ import annotations

import argparse
import datetime
import math
import statistics
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

from sb2g_jax import SensorParams, bnb, entropy
from sb2g_jax.bench import numpy_expected_entropy
from sb2g_jax.measure import timed
from sb2g_jax.config import PlannerConfig
from sb2g_jax.grid import OccupancyGrid


# ----------------------------------------------------------------------------- helpers


def _timeit(fn, *args, repeats: int):
    """(compile seconds, list of run seconds, the jitted fn) through ``measure.timed``."""
    jitted = jax.jit(fn)
    t = timed(lambda: jitted(*args), repeats=repeats)
    return t.compile_s, list(t.runs), jitted


def _room(size_cells: int, res: float = 0.25) -> OccupancyGrid:
    data = np.zeros((size_cells, size_cells), np.int8)
    data[0, :] = data[-1, :] = data[:, 0] = data[:, -1] = 1
    mid = size_cells // 2
    data[1:-1, mid] = 1
    data[mid - 4:mid + 4, mid] = 0  # a 2 m door
    data[mid, 1:mid - 8] = 1
    return OccupancyGrid.create(data, res, (0.0, 0.0))


def _np_params(params: SensorParams) -> dict:
    return {k: np.asarray(getattr(params, k), np.float64) for k in params.__dataclass_fields__}


def _belief(rng, robot_xy):
    mean = np.array([*(robot_xy + rng.uniform(-4, 4, 2)), rng.uniform(0.2, 1.0)], np.float32)
    a = rng.normal(size=(3, 3)) * 0.5
    cov = (a @ a.T + 0.1 * np.eye(3)).astype(np.float32)
    probs = rng.dirichlet(np.ones(4)).astype(np.float32)
    return jnp.asarray(mean), jnp.asarray(cov), jnp.asarray(probs)


# ----------------------------------------------------------------------------- part 1


def bench_entropy(args, params):
    rng = np.random.RandomState(0)
    horizon, k = args.horizon, args.samples
    mean, cov, probs = _belief(rng, np.array([8.0, 8.0]))
    grid = _room(64)
    key = jax.random.PRNGKey(0)
    p_np = _np_params(params)
    u = np.asarray(entropy.crn_uniforms(key, k, horizon))
    rows = []
    for s in args.entropy_batches:
        xy = 8.0 + np.cumsum(rng.normal(0, 0.7, (s, horizon, 2)), axis=1)
        poses = np.concatenate([xy, np.full((s, horizon, 1), 0.5), rng.uniform(-np.pi, np.pi, (s, horizon, 1))],
                               axis=2).astype(np.float32)
        poses_j = jnp.asarray(poses)
        for with_grid in (False, True):
            if with_grid and s != max(args.entropy_batches):
                continue
            g = grid if with_grid else None
            fn = lambda m, c, pr, x, kk, gg=g: entropy.expected_entropy(m, c, pr, x, params, kk, k, gg)  # noqa: E731
            comp, runs, compiled = _timeit(fn, mean, cov, probs, poses_j, key, repeats=args.repeats)
            t = statistics.median(runs)
            rate = s * k * horizon / t
            row = dict(S=s, grid="room" if with_grid else "none", compile_s=comp, jax_s=t, jax_rate=rate)
            if not with_grid and s <= args.numpy_max_entropy:
                t_np = timed(lambda: numpy_expected_entropy(mean, cov, probs, poses, p_np, u), repeats=1).run_s
                ref = numpy_expected_entropy(mean, cov, probs, poses, p_np, u)
                row.update(np_s=t_np, np_rate=s * k * horizon / t_np, speedup=t_np / t,
                           max_diff=float(np.max(np.abs(np.asarray(compiled(mean, cov, probs, poses_j, key)) - ref))))
            rows.append(row)
            print(f"  entropy S={s:>7} grid={row['grid']:<4} compile {comp:6.2f}s  run {t * 1e3:9.3f} ms  "
                  f"{rate:10.3e} sample-steps/s", flush=True)
    print(f"\n### expected_entropy throughput (T={horizon}, K={k})\n")
    print("| S sequences | grid | compile s | JAX ms | JAX sample-steps/s | NumPy ms | NumPy sample-steps/s | "
          "JAX/NumPy | max abs diff |")
    print("|---:|---|---:|---:|---:|---:|---:|---:|---:|")
    for r in rows:
        np_part = (f"{r['np_s'] * 1e3:.1f} | {r['np_rate']:.3e} | {r['speedup']:.1f}x | {r['max_diff']:.1e}"
                   if "np_s" in r else "- | - | - | -")
        print(f"| {r['S']} | {r['grid']} | {r['compile_s']:.2f} | {r['jax_s'] * 1e3:.3f} | {r['jax_rate']:.3e} | "
              f"{np_part} |")
    numpy_rate = max((r["np_rate"] for r in rows if "np_rate" in r), default=float("nan"))
    return numpy_rate


# ----------------------------------------------------------------------------- part 2


def bench_search(args, params, numpy_rate):
    rng = np.random.RandomState(1)
    grid = _room(64)
    p_np = _np_params(params)
    rows = []
    for n, horizon in args.trees:
        config = PlannerConfig(horizon=horizon, num_primitives=n, num_samples=args.samples,
                               node_budget=args.node_budget, expansion_batch=args.expansion_batch,
                               frontier_capacity=args.frontier, beam_width=args.beam_width).validate()
        fn = lambda m, c, pr, r, kk: bnb.search(m, c, pr, r, grid, params, config, kk)  # noqa: E731
        instances = []
        for i in range(args.search_instances):
            robot = np.array([rng.uniform(2, 6), rng.uniform(2, 14), 0.5, rng.uniform(-np.pi, np.pi)], np.float32)
            instances.append((*_belief(rng, robot[:2]), jnp.asarray(robot), jax.random.PRNGKey(100 + i)))
        compiled = jax.jit(fn)
        comp = timed(lambda: compiled(*instances[0]), repeats=1).compile_s
        times, frac, opt, gaps = [], [], [], []
        for inst in instances:
            times.append(timed(lambda: compiled(*inst), repeats=1).run_s)
            res = compiled(*inst)
            frac.append(int(res.nodes_expanded) / n ** horizon)
            opt.append(bool(res.optimal))
            gaps.append(float(res.value - res.lower_bound))
        # NumPy reference: exhaustive J_K over all n^T sequences, open space.
        total = n ** horizon
        if total <= args.numpy_max_seq:
            m, c, pr, robot, kk = instances[0]
            key_prim, key_obs = jax.random.split(kk)
            prims = np.asarray(bnb.motion_primitives(key_prim, config))
            u = np.asarray(entropy.crn_uniforms(key_obs, config.num_samples, horizon))
            t0 = time.perf_counter()
            poses = _numpy_rollout(np.asarray(robot, np.float64), prims, bnb.all_sequences(n, horizon), config.dt)
            vals = []
            for lo in range(0, total, 20000):
                vals.append(numpy_expected_entropy(m, c, pr, poses[lo:lo + 20000], p_np, u))
            np_time, np_note = time.perf_counter() - t0, ""
        else:
            np_time, np_note = total * config.num_samples * horizon / numpy_rate, " est."
        row = dict(n=n, T=horizon, compile_s=comp, median_ms=statistics.median(times) * 1e3,
                   max_ms=max(times) * 1e3, frac=statistics.mean(frac), optimal=sum(opt) / len(opt),
                   gap=max(gaps), np_s=np_time, np_note=np_note)
        rows.append(row)
        print(f"  search n={n} T={horizon}: compile {comp:.1f}s median {row['median_ms']:.1f} ms, "
              f"nodes/n^T {row['frac']:.2e}, optimal {row['optimal']:.0%}, NumPy {np_time:.2f}s{np_note}", flush=True)
    print(f"\n### search latency (K={args.samples}, node_budget={args.node_budget}, "
          f"expansion_batch={args.expansion_batch}, frontier={args.frontier}, beam={args.beam_width}, "
          f"{args.search_instances} beliefs, room with walls)\n")
    print("| n | T | n^T | compile s | median ms | max ms | nodes expanded / n^T | proven optimal | "
          "max gap (nats) | NumPy exhaustive s | NumPy / JAX median |")
    print("|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
    for r in rows:
        print(f"| {r['n']} | {r['T']} | {r['n'] ** r['T']:.3g} | {r['compile_s']:.1f} | {r['median_ms']:.2f} | "
              f"{r['max_ms']:.2f} | {r['frac']:.2e} | {r['optimal']:.0%} | {r['gap']:.3f} | "
              f"{r['np_s']:.3g}{r['np_note']} | {r['np_s'] / (r['median_ms'] / 1e3):.3g}x |")


def _numpy_rollout(robot, prims, seqs, dt):
    poses = np.zeros(seqs.shape + (4,))
    cur = np.broadcast_to(robot, (seqs.shape[0], 4)).copy()
    for k in range(seqs.shape[1]):
        c = prims[seqs[:, k]]
        half = 0.5 * c[:, 2] * dt
        heading = cur[:, 3] + half
        scale = dt * np.sinc(half / np.pi)
        cur = np.stack([cur[:, 0] + scale * (c[:, 0] * np.cos(heading) - c[:, 1] * np.sin(heading)),
                        cur[:, 1] + scale * (c[:, 0] * np.sin(heading) + c[:, 1] * np.cos(heading)), cur[:, 2],
                        np.mod(cur[:, 3] + c[:, 2] * dt + np.pi, 2 * np.pi) - np.pi], axis=1)
        poses[:, k] = cur
    return poses


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--quick", action="store_true", help="CPU-sized batches and budgets")
    parser.add_argument("--horizon", type=int, default=8)
    parser.add_argument("--samples", type=int, default=32)
    parser.add_argument("--entropy-batches", type=int, nargs="+", default=None)
    parser.add_argument("--trees", type=str, default="8x5,20x4,20x8", help="comma list of nxT")
    parser.add_argument("--node-budget", type=int, default=None)
    parser.add_argument("--expansion-batch", type=int, default=None)
    parser.add_argument("--frontier", type=int, default=None)
    parser.add_argument("--beam-width", type=int, default=None)
    parser.add_argument("--search-instances", type=int, default=None)
    parser.add_argument("--repeats", type=int, default=None)
    parser.add_argument("--numpy-max-seq", type=int, default=None, help="largest n^T for NumPy exhaustive")
    parser.add_argument("--numpy-max-entropy", type=int, default=None, help="largest S for the NumPy objective")
    parser.add_argument("--skip-entropy", action="store_true")
    parser.add_argument("--skip-search", action="store_true")
    args = parser.parse_args(argv)
    defaults = PlannerConfig()
    quick = dict(entropy_batches=[100, 1000, 10000], node_budget=1024, expansion_batch=32, frontier=8192,
                 beam_width=4, search_instances=5, repeats=3, numpy_max_seq=40000, numpy_max_entropy=10000)
    full = dict(entropy_batches=[1000, 10000, 100000], node_budget=defaults.node_budget,
                expansion_batch=defaults.expansion_batch, frontier=defaults.frontier_capacity,
                beam_width=defaults.beam_width, search_instances=10, repeats=10, numpy_max_seq=200000,
                numpy_max_entropy=100000)
    for name, value in (quick if args.quick else full).items():
        if getattr(args, name) is None:
            setattr(args, name, value)
    args.trees = [tuple(int(v) for v in t.split("x")) for t in args.trees.split(",")]
    params = SensorParams.default()
    print(f"## bench_planner — {jax.devices()[0].device_kind} ({jax.default_backend()}), "
          f"{datetime.datetime.now().isoformat(timespec='seconds')}")
    print(f"command: {' '.join([sys.argv[0]] + (argv if argv is not None else sys.argv[1:]))}", flush=True)
    numpy_rate = float("nan")
    if not args.skip_entropy:
        numpy_rate = bench_entropy(args, params)
    if not args.skip_search:
        if math.isnan(numpy_rate):
            numpy_rate = 1e7
        bench_search(args, params, numpy_rate)


if __name__ == "__main__":
    main()
