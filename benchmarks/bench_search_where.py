"""The planner in a batch of episodes: ``bnb.search_where`` (only the searching episodes) vs planning for all.

In a study batch only some episodes are in a search node at a given decision. A per-episode
``lax.cond`` under ``vmap`` becomes a select, which plans for every episode of the batch; that is
the baseline here (``vmap(bnb.search)`` over all ``B`` beliefs). ``bnb.search_where`` gathers the
episodes that need a plan into sub-batches of ``ceil(fraction * B)``. Both use the episode's
planner (``EpisodeConfig().planner``) on ``B`` random beliefs in a two-room grid of the default
office's size; the needing episodes are a random subset of each given share. Printed: ms per
call (best of ``--repeats``), the speed-up over planning for all measured in the same run, and
whether the needing episodes' plans are identical to the baseline's.

Usage:
  python benchmarks/bench_search_where.py --batch 1000            # GPU
  python benchmarks/bench_search_where.py --batch 32 --repeats 2  # CPU, about a minute
"""

from __future__ import annotations

import argparse
import datetime

import jax
import jax.numpy as jnp
import numpy as np

from sb2g_jax import SensorParams, bnb
from sb2g_jax import episode as ep
from sb2g_jax.grid import OccupancyGrid

from profile_parts import _best_time  # benchmarks/ is on sys.path when a script in it runs


def _grid(h=80, w=152, res=0.25) -> OccupancyGrid:
    data = np.zeros((h, w), np.int8)
    data[0, :] = data[-1, :] = data[:, 0] = data[:, -1] = 1
    data[1:-1, w // 2] = 1
    data[h // 2 - 4:h // 2 + 4, w // 2] = 0  # a 2 m doorway
    return OccupancyGrid.create(data, res, (0.0, 0.0))


def _beliefs(rng, b, grid: OccupancyGrid):
    w_m = grid.data.shape[1] * float(grid.resolution)
    h_m = grid.data.shape[0] * float(grid.resolution)
    robot = np.stack([rng.uniform(1.0, w_m / 2 - 1.0, b), rng.uniform(1.0, h_m - 1.0, b),
                      np.full(b, 0.5), rng.uniform(-np.pi, np.pi, b)], -1)
    mean = np.concatenate([robot[:, :2] + rng.uniform(-4, 4, (b, 2)), rng.uniform(0.2, 1.0, (b, 1))], -1)
    a = rng.normal(size=(b, 3, 3)) * 0.5
    cov = a @ np.swapaxes(a, -1, -2) + 0.1 * np.eye(3)
    probs = rng.dirichlet(np.ones(4), b)
    f32 = lambda x: jnp.asarray(x, jnp.float32)  # noqa: E731
    return f32(mean), f32(cov), f32(probs), f32(robot)


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--batch", type=int, default=1000, help="episodes in the batch (default 1000)")
    ap.add_argument("--shares", type=float, nargs="+", default=[0.1, 0.25, 0.5],
                    help="shares of the batch that need a plan (default 0.1 0.25 0.5)")
    ap.add_argument("--fraction", type=float, default=ep.EpisodeConfig().search_fraction,
                    help="search_where's sub-batch fraction (default: EpisodeConfig's)")
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args(argv)
    b = args.batch
    planner = ep.EpisodeConfig().planner
    params = SensorParams.default()
    grid = _grid()
    grids = jax.tree.map(lambda x: jnp.broadcast_to(x, (b,) + jnp.shape(x)), grid)
    rng = np.random.RandomState(0)
    mean, cov, probs, robot = _beliefs(rng, b, grid)
    keys = jax.random.split(jax.random.PRNGKey(0), b)

    everyone = jax.jit(jax.vmap(lambda m, c, p, r, g, k: bnb.search(m, c, p, r, g, params, planner, k)))
    masked = jax.jit(jax.vmap(lambda n, m, c, p, r, g, k: bnb.search_where(n, m, c, p, r, g, params, planner, k,
                                                                           fraction=args.fraction)))
    ref, first, base = _best_time(everyone, (mean, cov, probs, robot, grids, keys), args.repeats)
    device = jax.devices()[0].device_kind
    print(f"bench_search_where on {device}, {datetime.date.today()}: batch {b}, planner (n, T, K, budget) = "
          f"({planner.num_primitives}, {planner.horizon}, {planner.num_samples}, {planner.node_budget}), "
          f"fraction {args.fraction}")
    print("\n| episodes needing a plan | ms per call | speed-up over planning for all | plans identical | first call (s) |")
    print("|---|---|---|---|---|")
    print(f"| all {b} (vmap(search): what a select costs) | {base * 1e3:.1f} | 1.00x | - | {first:.1f} |")
    for share in args.shares:
        need = jnp.asarray(rng.permutation(b) < round(share * b))
        out, first_m, t = _best_time(masked, (need, mean, cov, probs, robot, grids, keys), args.repeats)
        nd = np.asarray(need)
        same = bool(np.array_equal(np.asarray(out.indices)[nd], np.asarray(ref.indices)[nd]))
        print(f"| {int(nd.sum())} ({share:.0%}) | {t * 1e3:.1f} | {base / t:.2f}x | {same} | {first_m:.1f} |")
    none, _, t0 = _best_time(masked, (jnp.zeros(b, bool), mean, cov, probs, robot, grids, keys), args.repeats)
    print(f"| 0 | {t0 * 1e3:.1f} | {base / t0:.1f}x | - | - |")


if __name__ == "__main__":
    main()
