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
import time

import jax
import jax.numpy as jnp
import numpy as np

from sb2g_jax import SensorParams
from sb2g_jax import belief as bel


def numpy_detection_update(mean, cov, probs, pose, z, label, score, p):
    """Loop-free NumPy (float32) detection update over a batch, written from DESIGN section 4."""
    delta = mean - pose[:, :3]
    d = np.sqrt((delta ** 2).sum(-1))
    bearing = np.where(d > 0, np.arctan2(delta[:, 1], delta[:, 0]) - pose[:, 3], 0.0)
    off = np.abs(np.mod(bearing[:, None] - p["cam_yaw"][None] + np.pi, 2 * np.pi) - np.pi)
    beta = off.min(-1)
    pd = p["p0"] * np.exp(-np.abs(p["m0"] - d[:, None]) / p["v0"])
    mu = p["score_p"] * np.exp(-np.abs(p["score_m"] - d[:, None]) / p["score_v"])
    r = (score[:, None] - mu) / p["score_sigma"]
    with np.errstate(divide="ignore"):
        logp = (np.log(probs) + np.log(pd) + np.log(p["confusion"][:, label].T) - 0.5 * r * r)
    top = logp.max(-1, keepdims=True)
    post = np.exp(logp - top)
    post /= post.sum(-1, keepdims=True)
    sigma = p["sigma_pd"] * d + p["sigma_pb"] * beta + p["sigma_pl"] * p["gamma"][label]
    noise = (sigma ** 2)[:, None, None] * np.eye(3, dtype=np.float32)
    s = cov + noise
    gain = np.linalg.solve(s, cov).transpose(0, 2, 1)
    a = np.eye(3, dtype=np.float32) - gain
    new_cov = a @ cov @ a.transpose(0, 2, 1) + gain @ noise @ gain.transpose(0, 2, 1)
    new_mean = mean + (gain @ (z - mean)[..., None])[..., 0]
    return new_mean, new_cov, post


def make_batch(n, seed=0):
    rng = np.random.default_rng(seed)
    mean = rng.uniform(-5, 5, (n, 3)).astype(np.float32)
    a = rng.normal(size=(n, 3, 3)).astype(np.float32) * 0.3
    cov = a @ a.transpose(0, 2, 1) + 0.05 * np.eye(3, dtype=np.float32)
    probs = rng.dirichlet(np.ones(4), n).astype(np.float32)
    pose = np.concatenate([rng.uniform(-5, 5, (n, 3)), rng.uniform(-np.pi, np.pi, (n, 1))], -1).astype(np.float32)
    z = (mean + rng.normal(size=(n, 3)) * 0.3).astype(np.float32)
    label = rng.integers(0, 4, n).astype(np.int32)
    score = rng.uniform(0, 1, n).astype(np.float32)
    return mean, cov, probs, pose, z, label, score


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
    out = fn(*args)
    jax.block_until_ready(out)  # compile + warm-up
    best = np.inf
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        best = min(best, time.perf_counter() - t0)
    return best


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[1_000, 10_000, 100_000, 1_000_000])
    ap.add_argument("--reps", type=int, default=20, help="updates per fused call")
    ap.add_argument("--repeats", type=int, default=5, help="timed repetitions (best is reported)")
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
            t_np = min(_timed_numpy(host, p_np) for _ in range(max(1, args.repeats // 2)))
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


def _timed_numpy(host, p_np):
    t0 = time.perf_counter()
    numpy_detection_update(*host, p_np)
    return time.perf_counter() - t0


if __name__ == "__main__":
    main()
