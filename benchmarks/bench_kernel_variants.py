"""The belief detection update and the expected-entropy kernel against their alternative
formulations, timed in one run (issue 21 point 3), so one GPU run picks the winner.

Belief (``B`` objects, ``--reps`` successive updates fused in one ``fori_loop``, as ``sb2g bench``):

* ``main: vmap, Cholesky Kalman`` - the single-object update as main had it up to issue 21,
  vmapped over ``[B, ...]`` arrays: ``linalg3._kalman`` with the full ``R`` (the baseline: ratio 1).
* ``library: vmap detection_update`` - ``belief.detection_update`` now, vmapped: the same with
  ``linalg3.kalman_isotropic`` (``R = r I3``: no products with R's zeros, six covariance entries,
  ``L D L^T`` instead of a Cholesky factor).
* ``SoA detection_update_soa`` - ``belief_soa.detection_update_soa``: one ``[B]`` array per component
  (LDL^T Kalman). Its inputs are converted by ``belief_soa.to_soa`` before timing; that one-off
  conversion is timed apart and printed. It reads and writes 6 covariance entries, not 9 (bytes
  column).
* ``SoA, Cholesky`` - the SoA update with the Cholesky (sqrt) factor of ``_kalman`` instead of LDL^T.

Entropy (``S`` sequences, horizon ``T``, ``K`` samples; ``expected_entropy`` semantics):

* ``gathers, shift per step`` - the formulation of main up to issue 21: ``take_along_axis`` style
  outcome gathers over ``[S, K, L+1]`` and a max-shift of ``[S, K, L]`` log weights every step
  (``entropy.sample_step``; the baseline: ratio 1).
* ``library: accumulated, no gathers`` - ``entropy.expected_entropy`` now: ``where`` selections, one
  ``[S, K]`` array per quantity, log-likelihood sums and label counts, normalised once.
* ``no gathers, shift per step`` - one-hot selections on ``[S, K, L]`` arrays, the per-step shift kept.

Every variant is checked against its baseline (max |difference| over all outputs, printed; the
script fails above ``--tol``). Rates: the median over ``--rounds`` round-robin passes over the
variants of the median of ``--repeats`` calls, after a compile call.
The device copy peak (``x + 1`` on ``--peak-mb`` MB) is measured in the same run for the belief
bandwidth fraction.

    python benchmarks/bench_kernel_variants.py            # GPU sizes: B = 1e6 x 20, S = 1e5, T = 8, K = 32
    python benchmarks/bench_kernel_variants.py --cpu      # CPU sizes: B = 2e4 x 20, S = 1000
"""

from __future__ import annotations

import argparse
import statistics
import sys

import jax
import jax.numpy as jnp

from sb2g_jax import SensorParams, belief, belief_soa, entropy
from sb2g_jax.bench_kernels import belief_batch, entropy_case
from sb2g_jax.linalg3 import _kalman
from sb2g_jax.measure import timed

_SOA_BYTES = 4 * ((3 + 6 + 4 + 4 + 3 + 1 + 1) + (3 + 6 + 4))  # L = 4, float32


# ------------------------------------------------------------------------------------ belief


def _vmapped(kalman):
    def one(mean, cov, probs, pose, z, label, score, params):
        distance, beta = belief._distance_off_axis(params, pose, mean)
        new_probs = belief._bayes(probs, belief.detection_log_likelihood(params, distance, label, score))
        sigma_p, _ = belief.obs.noise_std(params, distance, beta, label)
        new_mean, new_cov = kalman(mean, cov, z, sigma_p * sigma_p)
        ok = (label >= 0) & (label < probs.shape[-1])
        return tuple(jnp.where(ok, a, jnp.nan) for a in (new_mean, new_cov, new_probs))
    return jax.vmap(one, in_axes=(0,) * 7 + (None,))


def _kalman_iso_cholesky(mean, c, z, r):
    """``linalg3.kalman_isotropic_entries`` with the Cholesky (sqrt) factor of ``_kalman`` instead of LDL^T."""
    s00, s11, s22 = c[0][0] + r, c[1][1] + r, c[2][2] + r
    s10, s20, s21 = 0.5 * (c[1][0] + c[0][1]), 0.5 * (c[2][0] + c[0][2]), 0.5 * (c[2][1] + c[1][2])
    l00 = jnp.sqrt(s00)
    l10, l20 = s10 / l00, s20 / l00
    l11 = jnp.sqrt(s11 - l10 * l10)
    l21 = (s21 - l20 * l10) / l11
    l22 = jnp.sqrt(s22 - l20 * l20 - l21 * l21)
    k = [[None] * 3 for _ in range(3)]
    for j in range(3):
        y0 = c[0][j] / l00
        y1 = (c[1][j] - l10 * y0) / l11
        y2 = (c[2][j] - l20 * y0 - l21 * y1) / l22
        x2 = y2 / l22
        x1 = (y1 - l21 * x2) / l11
        k[j] = ((y0 - l10 * x1 - l20 * x2) / l00, x1, x2)
    a = [[(1.0 - k[i][j]) if i == j else -k[i][j] for j in range(3)] for i in range(3)]
    ac = [[sum(a[i][m] * c[m][j] for m in range(3)) for j in range(3)] for i in range(3)]
    upper = [sum(ac[i][m] * a[j][m] for m in range(3)) + sum((r * k[i][m]) * k[j][m] for m in range(3))
             for i, j in belief_soa._UPPER]
    innov = [z[i] - mean[i] for i in range(3)]
    return [mean[i] + sum(k[i][m] * innov[m] for m in range(3)) for i in range(3)], upper


def _soa_cholesky(objs, pose, z, label, score, params):
    """``detection_update_soa`` with ``_kalman_iso_cholesky``."""
    num_classes = len(objs.class_probs)
    distance, beta = belief_soa.distance_off_axis(params, pose, objs.mean)
    probs = belief_soa._class_posterior(params, objs.class_probs, distance, label, score)
    sigma_p, _ = belief.obs.noise_std(params, distance, beta, jnp.clip(label, 0, num_classes - 1))
    mean, upper = _kalman_iso_cholesky(objs.mean, belief_soa._full(objs.cov), z, sigma_p * sigma_p)
    ok = (label >= 0) & (label < num_classes)
    nan = lambda a: jnp.where(ok, a, jnp.nan)  # noqa: E731
    return belief_soa.ObjectsSoA(mean=tuple(map(nan, mean)), cov=tuple(map(nan, upper)),
                                 class_probs=tuple(map(nan, probs)))


def _interleaved(calls, repeats: int, rounds: int):
    """Median seconds of each call over ``rounds`` round-robin passes of ``timed(..., repeats)``, and
    each call's compile time (its first call less a run). Interleaving spreads a shared machine's
    load changes over all variants alike."""
    first = [timed(c, repeats=1) for c in calls]  # compiles every variant
    runs = [[] for _ in calls]
    for _ in range(rounds):
        for c, r in zip(calls, runs):
            r.append(timed(c, repeats=repeats).run_s)
    return [statistics.median(r) for r in runs], [max(f.first_s - statistics.median(r), 0.0) for f, r in zip(first, runs)]


def _fused(update, reps):
    @jax.jit
    def run(state, pose, z, label, score, params):
        return jax.lax.fori_loop(0, reps, lambda _, s: update(s, pose, z, label, score, params), state)
    return run


def bench_belief(n: int, reps: int, repeats: int, rounds: int, params: SensorParams, peak: float):
    mean, cov, probs, pose, z, label, score = (jnp.asarray(x, jnp.int32 if x.dtype.kind == "i" else jnp.float32)
                                               for x in belief_batch(n, 0))
    aos_state = (mean, cov, probs)
    soa = jax.jit(belief_soa.to_soa)
    conv = timed(lambda: soa(mean, cov, probs), repeats=repeats)
    soa_state = soa(mean, cov, probs)
    soa_pose, soa_z = tuple(pose[:, i] for i in range(4)), tuple(z[:, i] for i in range(3))
    aos = lambda upd: _fused(lambda s, *a: upd(*s, *a), reps)  # noqa: E731
    full_r = lambda m, c, zz, r: _kalman(m, c, zz, r * jnp.eye(3, dtype=r.dtype))  # noqa: E731
    variants = [
        ("main: vmap, Cholesky Kalman", aos(_vmapped(full_r)), aos_state, (pose, z), 164, None),
        ("library: vmap detection_update", aos(jax.vmap(belief.detection_update, in_axes=(0,) * 7 + (None,))),
         aos_state, (pose, z), 164, None),
        ("SoA detection_update_soa", _fused(belief_soa.detection_update_soa, reps), soa_state, (soa_pose, soa_z),
         _SOA_BYTES, belief_soa.from_soa),
        ("SoA, Cholesky", _fused(_soa_cholesky, reps), soa_state, (soa_pose, soa_z), _SOA_BYTES, belief_soa.from_soa),
    ]
    calls = [lambda fn=fn, st=st, p_=p_, z_=z_: fn(st, p_, z_, label, score, params)
             for _, fn, st, (p_, z_), _, _ in variants]
    times, compiles = _interleaved(calls, repeats, rounds)
    rows, ref = [], None
    for (name, _, _, _, nbytes, back), call, t, comp in zip(variants, calls, times, compiles):
        out = back(call()) if back else call()
        ref = out if ref is None else ref
        diff = max(float(jnp.max(jnp.abs(a - b))) for a, b in zip(out, ref))
        rows.append((name, n * reps / t, diff, nbytes, comp))
    base = rows[0][1]
    print(f"\n### Belief detection update: B = {n} x {reps} fused, {jax.devices()[0].device_kind}\n")
    print("| variant | updates/s | ratio | max abs diff | bytes/update | GB/s | of copy peak | compile s |")
    print("|---|---:|---:|---:|---:|---:|---:|---:|")
    for name, rate, diff, nbytes, comp in rows:
        print(f"| {name} | {rate:.3e} | {rate / base:.2f}x | {diff:.1e} | {nbytes} | {rate * nbytes / 1e9:.1f} | "
              f"{rate * nbytes / peak:.0%} | {comp:.1f} |")
    print(f"\nto_soa conversion of the batch (once, outside the timed loop): {conv.run_s * 1e3:.2f} ms "
          f"({conv.run_s / (n * reps) * 1e9:.2f} ns per fused update)")
    return rows


# ----------------------------------------------------------------------------------- entropy


def _gathers_shift(mean, cov, class_probs, poses, params, key, k):
    """``expected_entropy`` as main computed it: gathered outcomes, log weights shifted every step."""
    horizon = poses.shape[1]
    u = entropy.crn_uniforms(key, k, horizon)
    classes = entropy.sample_classes(u[:, 0], class_probs)
    eig = entropy.prior_eigenvalues(cov)
    tables = entropy._tables_for(mean, poses, params, None)
    log_w0 = jnp.broadcast_to(jnp.log(class_probs), (k, class_probs.shape[-1]))
    step = jax.vmap(entropy.sample_step, in_axes=(0, 0, 0, 0, None))

    def one_sequence(seq_tables):
        def body(carry, xs):
            tab, u_k = xs
            return step(*carry, classes, u_k, tab), None
        (added, log_w), _ = jax.lax.scan(body, (jnp.zeros((k,), u.dtype), log_w0), (seq_tables, u[:, 1:].T),
                                         unroll=True)
        return entropy.sample_value(eig, added, log_w, 1.0, 1.0)

    return jnp.mean(jax.vmap(one_sequence)(tables), axis=-1)


def _onehot_shift(mean, cov, class_probs, poses, params, key, k):
    """No gathers (one-hot ``where`` sums over ``[S, K, L]``), the per-step shift of ``class_update`` kept."""
    num_s, horizon = poses.shape[:2]
    num_classes = class_probs.shape[-1]
    u = entropy.crn_uniforms(key, k, horizon)
    onehot = entropy.sample_classes(u[:, 0], class_probs)[:, None] == jnp.arange(num_classes)  # [K, L]
    per_step = jax.vmap(entropy.rollout_tables, in_axes=(None, 0, None, None))
    tab = jax.vmap(per_step, in_axes=(None, 0, None, None))(mean, poses, params, None)
    log_lik = entropy._tables_for(mean, poses, params, None).log_lik  # [S, T, L, L+1]
    log_w = jnp.broadcast_to(jnp.log(class_probs), (num_s, k, num_classes))
    added = jnp.zeros((num_s, k), u.dtype)
    for t in range(horizon):
        thr = jnp.sum(jnp.where(onehot[None, :, :, None], tab.thr[:, t][:, None], 0.0), axis=2)  # [S, K, L]
        o = jnp.sum(thr <= u[None, :, t + 1, None], axis=-1)[..., None] == jnp.arange(num_classes + 1)  # [S, K, L+1]
        added = added + jnp.sum(jnp.where(o, tab.info[:, t][:, None], 0.0), axis=-1)
        ll = jnp.sum(jnp.where(o[:, :, None, :], log_lik[:, t][:, None], 0.0), axis=-1)  # [S, K, L]
        log_w = entropy.class_update(log_w, ll)
    eig = entropy.prior_eigenvalues(cov)
    return jnp.mean(entropy.sample_value(eig, added, log_w, 1.0, 1.0), axis=-1)


def bench_entropy(s: int, horizon: int, k: int, repeats: int, rounds: int, params: SensorParams):
    mean, cov, probs, poses = map(jnp.asarray, entropy_case(s, horizon, 0))
    key = jax.random.PRNGKey(0)
    variants = [("gathers, shift per step", _gathers_shift),
                ("library: accumulated, no gathers",
                 lambda m, c, p, x, pr, kk, kn: entropy.expected_entropy(m, c, p, x, pr, kk, kn)),
                ("no gathers, shift per step", _onehot_shift)]
    calls = [lambda fn=jax.jit(lambda m, c, p, x, kk, f=f: f(m, c, p, x, params, kk, k)): fn(mean, cov, probs, poses,
                                                                                             key)
             for _, f in variants]
    times, compiles = _interleaved(calls, repeats, rounds)
    rows, ref = [], None
    for (name, _), call, t, comp in zip(variants, calls, times, compiles):
        out = call()
        ref = out if ref is None else ref
        diff = float(jnp.max(jnp.abs(out - ref)))
        rows.append((name, s * k * horizon / t, diff, comp))
    base = rows[0][1]
    print(f"\n### Expected entropy: S = {s}, T = {horizon}, K = {k}, open space, {jax.devices()[0].device_kind}\n")
    print("| variant | sample-steps/s | ratio | max abs diff (nats) | compile s |")
    print("|---|---:|---:|---:|---:|")
    for name, rate, diff, comp in rows:
        print(f"| {name} | {rate:.3e} | {rate / base:.2f}x | {diff:.1e} | {comp:.1f} |")
    return rows


def _peak(mb: int, repeats: int) -> float:
    x = jnp.ones((mb * 2 ** 20 // 4,), jnp.float32)
    copy = jax.jit(lambda v: v + 1.0)
    return 2 * x.nbytes / timed(lambda: copy(x), repeats=repeats).run_s


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--cpu", action="store_true", help="CPU sizes (B = 20000, S = 1000) unless given")
    ap.add_argument("--parts", default="belief,entropy", help="comma list of belief,entropy")
    ap.add_argument("--belief-batch", type=int, help="B (default 1e6; --cpu 20000)")
    ap.add_argument("--reps", type=int, default=20, help="fused belief updates per timed call")
    ap.add_argument("--entropy-sequences", type=int, help="S (default 1e5; --cpu 1000)")
    ap.add_argument("--entropy-horizon", type=int, default=8, help="T")
    ap.add_argument("--entropy-samples", type=int, default=32, help="K")
    ap.add_argument("--repeats", type=int, default=5, help="timed calls per variant and round (median)")
    ap.add_argument("--rounds", type=int, default=3, help="round-robin passes over the variants (median of rounds)")
    ap.add_argument("--peak-mb", type=int, help="MB of the device copy peak (default 1024; --cpu 64)")
    ap.add_argument("--tol", type=float, default=1e-3, help="largest max |variant - baseline| accepted")
    args = ap.parse_args(argv)
    parts = set(args.parts.split(","))
    if not parts or parts - {"belief", "entropy"}:
        ap.error(f"--parts must be a comma list of belief,entropy, got {args.parts!r}")
    params = SensorParams.default()
    print(f"bench_kernel_variants on {jax.devices()[0].device_kind} ({jax.default_backend()}), jax {jax.__version__}")
    worst = 0.0
    if "belief" in parts:
        peak = _peak(args.peak_mb or (64 if args.cpu else 1024), args.repeats)
        print(f"device copy peak: {peak / 1e9:.1f} GB/s")
        rows = bench_belief(args.belief_batch or (20_000 if args.cpu else 1_000_000), args.reps, args.repeats,
                            args.rounds, params, peak)
        worst = max(worst, max(r[2] for r in rows))
    if "entropy" in parts:
        rows = bench_entropy(args.entropy_sequences or (1000 if args.cpu else 100_000), args.entropy_horizon,
                             args.entropy_samples, args.repeats, args.rounds, params)
        worst = max(worst, max(r[2] for r in rows))
    if not worst <= args.tol:
        print(f"FAIL: a variant differs from its baseline by {worst:.2e} > --tol {args.tol}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
