"""The paper's comparison (issue 5): SB2G vs baselines over many default offices, 700 s each.

For each method, ``--worlds`` procedural offices (keys 0..N-1, the same for every method) run one
episode each, all in one ``jit(vmap(run_episode))`` call (the four methods share the compiled
episode: their graphs differ only by traced edge flags). Printed per method: mean and 95%
interval (normal approximation, 1.96 standard errors) of objects inspected at the end, time to
inspect all objects (mean over the episodes that did), path length, false inspections and
failures; plus the wall time of the batch.

Usage:
  python benchmarks/study_methods.py --worlds 20 --duration 700        # the issue's study (GPU)
  python benchmarks/study_methods.py --worlds 2 --duration 60          # a CPU smoke run
  python benchmarks/study_methods.py --worlds 20 --out runs/methods    # also save per-episode arrays

With ``--out DIR`` each method's episodes are saved to ``DIR/{method}.npz`` for per-object analysis:
the per-decision trace (``trace_<field>``, ``[E, T, ...]``), the final per-slot metrics
(``inspected``, ``inspect_time``: ``[E, N]``), the final object beliefs (``belief_<field>``) and the
worlds' hidden objects (``world_<field>``).
"""

from __future__ import annotations

import argparse
import datetime
import os
import time

import jax
import numpy as np

from sb2g_jax import episode as ep
from sb2g_jax import world


def summarize(final, trace, worlds) -> dict:
    interest = np.asarray(ep.interest_mask(worlds))
    inspected = np.asarray(final.metrics.inspected) & interest
    count = inspected.sum(-1)
    total = interest.sum(-1)
    times = np.where(interest, np.asarray(final.metrics.inspect_time), -np.inf).max(-1)
    all_done = count == total
    n = len(count)

    def ci(x):
        x = np.asarray(x, float)
        return float(x.mean()), float(1.96 * x.std(ddof=1) / np.sqrt(len(x))) if len(x) > 1 else float("nan")

    return {
        "inspected": ci(count), "objects": float(total.mean()),
        "time_to_all": float(times[all_done].mean()) if all_done.any() else None, "all_done": int(all_done.sum()),
        "path_length": ci(np.asarray(final.metrics.path_length)),
        "false_inspections": ci(np.asarray(final.metrics.false_inspections)),
        "failures": ci(np.asarray(final.metrics.failed).astype(float)), "episodes": n,
    }


def save_episodes(path: str, final, trace, worlds) -> None:
    """Write one method's episodes (trace, final metrics and beliefs, hidden objects) to ``path``."""
    os.makedirs(os.path.dirname(path) or ".", exist_ok=True)
    arrays = {f"trace_{k}": np.asarray(v) for k, v in trace._asdict().items()}
    arrays.update(inspected=np.asarray(final.metrics.inspected), inspect_time=np.asarray(final.metrics.inspect_time))
    for k in ("mean", "cov", "class_probs", "status", "active", "floor"):
        arrays[f"belief_{k}"] = np.asarray(getattr(final.belief.objects, k))
    for k in ("obj_pos", "obj_class", "obj_floor", "obj_mask", "stair_top"):
        arrays[f"world_{k}"] = np.asarray(getattr(worlds, k))
    np.savez_compressed(path, **arrays)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--worlds", type=int, default=20)
    ap.add_argument("--duration", type=float, default=700.0)
    ap.add_argument("--methods", default=",".join(ep.METHODS))
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default=None, help="folder for per-episode arrays ({method}.npz); none by default")
    args = ap.parse_args(argv)
    methods = args.methods.split(",")
    for m in methods:
        ep.method_flags(m)  # validates the name
    cfg = ep.EpisodeConfig(duration=args.duration).validate()
    worlds = world.stack_worlds([world.office(k) for k in jax.random.split(jax.random.PRNGKey(args.seed), args.worlds)])
    keys = jax.random.split(jax.random.PRNGKey(args.seed + 1), args.worlds)
    run = jax.jit(jax.vmap(lambda w, k, f: ep.run_episode(w, k, f, config=cfg), in_axes=(0, 0, None)))
    device = jax.devices()[0].device_kind
    print(f"study_methods on {device}, {datetime.date.today()}: {args.worlds} offices x {args.duration:.0f} s, "
          f"methods {methods}", flush=True)
    rows = []
    for i, m in enumerate(methods):
        t0 = time.perf_counter()
        final, trace = jax.block_until_ready(run(worlds, keys, ep.method_flags(m)))
        wall = time.perf_counter() - t0
        s = summarize(final, trace, worlds)
        if args.out:
            save_episodes(os.path.join(args.out, f"{m}.npz"), final, trace, worlds)
        rows.append((m, s, wall))
        print(f"  {m}: {wall:.1f} s{' (includes compile)' if i == 0 else ''}: inspected {s['inspected'][0]:.2f} "
              f"± {s['inspected'][1]:.2f}, all inspected {s['all_done']}/{s['episodes']}, "
              f"false {s['false_inspections'][0]:.2f}, failures {s['failures'][0]:.2f}", flush=True)
    print("\n| method | inspected (of ~{:.0f}) | 95% CI | all inspected | time to all (s) | path (m) | false inspections | failures | wall (s) |".format(rows[0][1]["objects"]))
    print("|---|---|---|---|---|---|---|---|---|")
    for m, s, wall in rows:
        tta = "-" if s["time_to_all"] is None else f"{s['time_to_all']:.0f}"
        print(f"| {m} | {s['inspected'][0]:.2f} | ±{s['inspected'][1]:.2f} | {s['all_done']}/{s['episodes']} | {tta} "
              f"| {s['path_length'][0]:.0f} | {s['false_inspections'][0]:.2f} | {s['failures'][0]:.2f} | {wall:.1f} |")


if __name__ == "__main__":
    main()
