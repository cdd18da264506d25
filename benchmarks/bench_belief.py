"""Throughput of the single-object belief updates (``detection_update``, ``miss_update``).

Prints, for batch sizes 1e3 .. 1e6, the number of single-object updates per second of the
jitted, vmapped JAX functions and of a loop-free float32 NumPy implementation of the same
equations measured in the same run, and their ratio. Two JAX timings are given:

* ``call``: one jitted call per batch (includes dispatch), the way a user calls it;
* ``fused``: ``--reps`` successive updates of the whole batch inside one ``lax.fori_loop``
  (a detection stream), which measures the device's throughput without host overhead.

Usage:
  python benchmarks/bench_belief.py                  # 1e3 .. 1e6
  python benchmarks/bench_belief.py --sizes 1000 10000 --reps 10 --record
``--record`` appends the table, with card, date and command, to benchmarks/RESULTS.md.
"""

from __future__ import annotations

import argparse
import datetime
import pathlib
import sys

import jax
import jax.numpy as jnp
import numpy as np

from sb2g_jax import SensorParams
from sb2g_jax import belief as bel
from sb2g_jax import bench
from sb2g_jax.bench import numpy_detection_update
from sb2g_jax.measure import timed


def make_batch(n, seed=0):
    return bench.belief_batch(n, seed, np.float32)


_VUPDATE = jax.vmap(bel.detection_update, in_axes=(0, 0, 0, 0, 0, 0, 0, None))
_VMISS = jax.vmap(bel.miss_update, in_axes=(0, 0, 0, None))


@jax.jit
def _call(mean, cov, probs, pose, z, label, score, params):
    return _VUPDATE(mean, cov, probs, pose, z, label, score, params)


def _fused(reps):
    @jax.jit
    def run(mean, cov, probs, pose, z, label, score, params):
        def body(_, carry):
            m, c, p = carry
            return _VUPDATE(m, c, p, pose, z, label, score, params)
        return jax.lax.fori_loop(0, reps, body, (mean, cov, probs))
    return run


@jax.jit
def _call_miss(mean, probs, pose, params):
    return _VMISS(mean, probs, pose, params)


def _time(fn, args, repeats):
    return timed(lambda: fn(*args), repeats=repeats).run_s


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[1_000, 10_000, 100_000, 1_000_000])
    ap.add_argument("--reps", type=int, default=20, help="updates per fused call")
    ap.add_argument("--repeats", type=int, default=5, help="timed repetitions (median is reported)")
    ap.add_argument("--numpy-max", type=int, default=1_000_000, help="largest batch for the NumPy baseline")
    ap.add_argument("--record", action="store_true", help="append the table to benchmarks/RESULTS.md")
    args = ap.parse_args(argv)

    params = SensorParams.default()
    p_np = {k: np.asarray(v) for k, v in params.items()}
    device = jax.devices()[0].device_kind
    fused = _fused(args.reps)
    header = (f"| batch | JAX call (upd/s) | JAX fused x{args.reps} (upd/s) | JAX miss call (upd/s) "
              f"| NumPy (upd/s) | fused / NumPy |")
    rows = [header, "|" + "---|" * 6]
    print(f"bench_belief on {device} ({jax.default_backend()}), jax {jax.__version__}", flush=True)
    print(header, flush=True)
    for n in args.sizes:
        host = make_batch(n)
        dev = tuple(jnp.asarray(x) for x in host)
        t_call = _time(_call, dev + (params,), args.repeats)
        t_fused = _time(fused, dev + (params,), args.repeats)
        t_miss = _time(_call_miss, (dev[0], dev[2], dev[3], params), args.repeats)
        # Correctness guard: the JAX and NumPy updates agree on this batch.
        got = _call(*dev, params)
        if n <= args.numpy_max:
            want = numpy_detection_update(*host, p_np)
            np.testing.assert_allclose(np.asarray(got[2]), want[2], rtol=2e-3, atol=1e-5)
            np.testing.assert_allclose(np.asarray(got[0]), want[0], rtol=2e-3, atol=1e-4)
            t_np = timed(lambda: numpy_detection_update(*host, p_np), repeats=max(1, args.repeats // 2)).run_s
            np_rate = n / t_np
            ratio = f"{n * args.reps / t_fused / np_rate:.1f}x"
            np_col = f"{np_rate:.3e}"
        else:
            np_col, ratio = "-", "-"
        row = (f"| {n:.0e} | {n / t_call:.3e} | {n * args.reps / t_fused:.3e} | {n / t_miss:.3e} "
               f"| {np_col} | {ratio} |")
        rows.append(row)
        print(row, flush=True)
    if args.record:
        cmd = "python benchmarks/bench_belief.py " + " ".join(sys.argv[1:] if argv is None else argv)
        stamp = datetime.date.today().isoformat()
        text = (f"\n### bench_belief — {device}, {stamp}\n\nCommand: `{cmd}`; jax {jax.__version__}, "
                f"backend {jax.default_backend()}.\n\n" + "\n".join(rows) + "\n")
        path = pathlib.Path(__file__).with_name("RESULTS.md")
        with open(path, "a") as f:
            f.write(text)
        print(f"recorded in {path}")


if __name__ == "__main__":
    main()
