"""Whether a change moves any result: every array of the episodes' traces, saved and compared.

``save``: every method (``episode.METHODS``) on a few worlds, all in one ``jit(vmap(run_episode))``
call, and every field of the per-decision ``Trace`` and of the final ``Metrics`` saved to an npz.
``compare``: two such files, array by array (``np.array_equal``, NaN equal); prints the first
differing indices. Run ``save`` at two trees (``PYTHONPATH=TREE``) with the same arguments.

Usage:
  python benchmarks/trace_identity.py save before.npz --duration 200                   # 3 default offices
  python benchmarks/trace_identity.py save before.npz --duration 200 --world MAP.yaml --floors 2
  python benchmarks/trace_identity.py compare before.npz after.npz
  python benchmarks/trace_identity.py compare runs/before runs/after   # study_methods.py --out folders:
                                                                      # every {method}.npz of both
"""

from __future__ import annotations

import argparse
import sys
import time
import warnings

import numpy as np


def save(args) -> int:
    import jax
    import jax.numpy as jnp

    from sb2g_jax import episode as ep
    from sb2g_jax import world

    methods = list(ep.METHODS)
    flags = jax.tree.map(lambda *x: jnp.stack(x), *[ep.method_flags(m) for m in methods])
    if args.world == "office":
        ws = [world.office(k) for k in jax.random.split(jax.random.PRNGKey(0), args.worlds)]
    else:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            ws = [world.from_ros_map(args.world, jax.random.PRNGKey(i), num_floors=args.floors)
                  for i in range(args.worlds)]
    n, m = len(ws), len(methods)
    worlds = world.stack_worlds(ws)
    cfg = ep.config_for(ep.EpisodeConfig(duration=args.duration), worlds).validate()
    keys = jax.random.split(jax.random.PRNGKey(1), n)
    wb = jax.tree.map(lambda x: jnp.concatenate([x] * m), worlds)  # [M * N] episodes, method-major
    fb = jax.tree.map(lambda x: jnp.repeat(x, n, axis=0), flags)
    run = jax.jit(jax.vmap(lambda w, k, f: ep.run_episode(w, k, f, config=cfg)))
    t0 = time.perf_counter()
    final, trace = jax.block_until_ready(run(wb, jnp.concatenate([keys] * m), fb))
    arrays = {f"trace_{k}": np.asarray(v) for k, v in trace._asdict().items()}
    arrays.update({f"metrics_{k}": np.asarray(v) for k, v in final.metrics._asdict().items()})
    np.savez(args.out, **arrays)
    count = np.asarray(trace.inspected[:, -1]).reshape(m, n)
    print(f"{time.perf_counter() - t0:.0f} s; inspected at {args.duration:g} s: "
          + ", ".join(f"{name} {'/'.join(map(str, c))}" for name, c in zip(methods, count)))
    return 0


def compare(args) -> int:
    import os
    if os.path.isdir(args.first) and os.path.isdir(args.second):  # study_methods.py --out folders
        names = sorted(f for f in os.listdir(args.first) if f.endswith(".npz"))
        missing = [f for f in names if not os.path.exists(os.path.join(args.second, f))]
        if not names or missing:
            print(f"nothing to compare: {args.first} holds {names}, {args.second} lacks {missing}")
            return 2
        codes = []
        for f in names:
            print(f"{f}:")
            codes.append(compare(argparse.Namespace(first=os.path.join(args.first, f),
                                                    second=os.path.join(args.second, f))))
        return max(codes)
    a, b = np.load(args.first), np.load(args.second)
    bad = sorted(set(a.files) ^ set(b.files))
    for k in bad:
        print(f"{k}: only in {args.first if k in a.files else args.second}")
    for k in sorted(set(a.files) & set(b.files)):
        x, y = a[k], b[k]
        if x.shape != y.shape:
            bad.append(k)
            print(f"{k}: shape {x.shape} vs {y.shape}")
            continue
        same = (x == y) | (np.isnan(x) & np.isnan(y)) if x.dtype.kind == "f" else (x == y)
        if not np.all(same):
            bad.append(k)
            rows = np.flatnonzero(~same.reshape(same.shape[0], -1).all(1)) if same.ndim else []
            print(f"{k}: {int(np.sum(~same))} entries differ, first at {np.argwhere(~same)[:3].tolist()}"
                  f" (rows, i.e. episodes: {list(rows)[:20]})")
    print("identical" if not bad else f"{len(bad)} of {len(a.files)} arrays differ", f"({len(a.files)} arrays)")
    return 1 if bad else 0


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    s = sub.add_parser("save")
    s.add_argument("out")
    s.add_argument("--duration", type=float, default=200.0)
    s.add_argument("--world", default="office", help="'office' (keys 0..N-1) or a ROS map yaml (placements 0..N-1)")
    s.add_argument("--worlds", type=int, default=None, help="worlds (default 3 offices, 2 map placements)")
    s.add_argument("--floors", type=int, default=2)
    c = sub.add_parser("compare")
    c.add_argument("first")
    c.add_argument("second")
    args = ap.parse_args(argv)
    if args.cmd == "save":
        args.worlds = args.worlds or (3 if args.world == "office" else 2)
        return save(args)
    return compare(args)


if __name__ == "__main__":
    sys.exit(main())
