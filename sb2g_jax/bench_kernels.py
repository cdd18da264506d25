"""The planner-side parts of ``sb2g bench`` (see ``bench``): belief detection updates, the
expected entropy J_K and one active-search decision, each against its baseline (NumPy float64
implementations of the same equations; brute force), with their roofline byte counts."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np

from sb2g_jax.bench_core import BenchConfig, Row, _cost, _curve, _median_time, roofline_rows
from sb2g_jax.measure import timed


# ------------------------------------------------------------------------------------------ belief


def numpy_detection_update(mean, cov, probs, pose, z, label, score, p):
    """Loop-free NumPy detection update over a batch, written from DESIGN section 4.

    Computes in the dtype of ``mean`` (the runner's baseline: float64; ``bench_belief.py``: float32).
    """
    dt = mean.dtype
    p = {k: np.asarray(v, dt) for k, v in p.items()}
    delta = mean - pose[:, :3]
    d = np.sqrt((delta ** 2).sum(-1))
    bearing = np.where(d > 0, np.arctan2(delta[:, 1], delta[:, 0]) - pose[:, 3], 0.0).astype(dt)
    off = np.abs(np.mod(bearing[:, None] - p["cam_yaw"][None] + np.pi, 2 * np.pi) - np.pi)
    beta = off.min(-1)
    pd = p["p0"] * np.exp(-np.abs(p["m0"] - d[:, None]) / p["v0"])
    mu = p["score_p"] * np.exp(-np.abs(p["score_m"] - d[:, None]) / p["score_v"])
    r = (score[:, None] - mu) / p["score_sigma"]
    with np.errstate(divide="ignore"):
        logp = np.log(probs) + np.log(pd) + np.log(p["confusion"][:, label].T) - 0.5 * r * r
    post = np.exp(logp - logp.max(-1, keepdims=True))
    post /= post.sum(-1, keepdims=True)
    sigma = p["sigma_pd"] * d + p["sigma_pb"] * beta + p["sigma_pl"] * p["gamma"][label]
    noise = (sigma ** 2)[:, None, None] * np.eye(3, dtype=dt)
    gain = np.linalg.solve(cov + noise, cov).transpose(0, 2, 1)
    a = np.eye(3, dtype=dt) - gain
    new_cov = a @ cov @ a.transpose(0, 2, 1) + gain @ noise @ gain.transpose(0, 2, 1)
    new_mean = mean + (gain @ (z - mean)[..., None])[..., 0]
    return new_mean, new_cov, post


def belief_batch(n: int, seed: int, dtype=np.float64):
    """A random batch ``(mean, cov, probs, pose, z, label, score)`` of ``n`` detection updates."""
    rng = np.random.default_rng(seed)
    mean = rng.uniform(-5, 5, (n, 3))
    a = rng.normal(size=(n, 3, 3)) * 0.3
    cov = a @ a.transpose(0, 2, 1) + 0.05 * np.eye(3)
    probs = rng.dirichlet(np.ones(4), n)
    pose = np.concatenate([rng.uniform(-5, 5, (n, 3)), rng.uniform(-np.pi, np.pi, (n, 1))], -1)
    z = mean + rng.normal(size=(n, 3)) * 0.3
    label = rng.integers(0, 4, n).astype(np.int32)
    score = rng.uniform(0, 1, n)
    return tuple(x if x.dtype.kind == "i" else x.astype(dtype) for x in (mean, cov, probs, pose, z, label, score))


def roofline_belief(num_classes: int = 4, word: int = 4) -> int:
    """Compulsory bytes of one detection update: reads mean 3, cov 9, probs L, pose 4, z 3, label,
    score; writes mean 3, cov 9, probs L (``word``-byte numbers). 164 bytes for L = 4, float32."""
    return word * ((3 + 9 + num_classes + 4 + 3 + 1 + 1) + (3 + 9 + num_classes))


def _belief_programs(params, reps: int):
    from sb2g_jax import belief as bel

    update = jax.vmap(bel.detection_update, in_axes=(0, 0, 0, 0, 0, 0, 0, None))

    @jax.jit
    def fused(mean, cov, probs, pose, z, label, score):
        def body(_, carry):
            return update(*carry, pose, z, label, score, params)
        return jax.lax.fori_loop(0, reps, body, (mean, cov, probs))

    once = jax.jit(lambda *a: update(*a, params))
    return fused, once


def _belief_rate(params, n: int, reps: int, repeats: int, seed: int):
    fused, once = _belief_programs(params, reps)
    dev = tuple(jnp.asarray(x, jnp.int32 if x.dtype.kind == "i" else jnp.float32) for x in belief_batch(n, seed))
    compile_s, t = _median_time(lambda: fused(*dev), repeats)
    return n * reps / t, compile_s, once, dev


def _belief_soa_rate(params, n: int, reps: int, repeats: int, seed: int, dev):
    """``belief_soa.detection_update_soa`` fused as ``_belief_programs``; the batch converted by
    ``to_soa`` before timing. Returns ``(rate, compile_s, conversion_s, one_call_outputs)``."""
    from sb2g_jax import belief_soa as soa

    mean, cov, probs, pose, z, label, score = dev
    to_soa = jax.jit(soa.to_soa)
    conv_s = timed(lambda: to_soa(mean, cov, probs), repeats=repeats).run_s
    objs = to_soa(mean, cov, probs)
    pose_c, z_c = tuple(pose[:, i] for i in range(4)), tuple(z[:, i] for i in range(3))

    @jax.jit
    def fused(o):
        return jax.lax.fori_loop(0, reps, lambda _, s: soa.detection_update_soa(s, pose_c, z_c, label, score, params), o)

    compile_s, t = _median_time(lambda: fused(objs), repeats)
    once = soa.from_soa(jax.jit(soa.detection_update_soa)(objs, pose_c, z_c, label, score, params))
    return n * reps / t, compile_s, conv_s, once


def bench_belief(cfg: BenchConfig) -> list[Row]:
    from sb2g_jax import SensorParams

    params = SensorParams.default()
    n = cfg.belief_batch
    rate, compile_s, once, dev = _belief_rate(params, n, cfg.reps, cfg.repeats, cfg.seed)
    host = belief_batch(n, cfg.seed)
    p_np = {k: np.asarray(v, np.float64) for k, v in params.items()}
    got = once(*dev)
    want = numpy_detection_update(*host, p_np)
    np.testing.assert_allclose(np.asarray(got[2]), want[2], rtol=2e-3, atol=1e-5)
    np.testing.assert_allclose(np.asarray(got[0]), want[0], rtol=2e-3, atol=1e-4)
    t_np = timed(lambda: numpy_detection_update(*host, p_np), repeats=cfg.repeats).run_s
    np_rate = n / t_np
    flop = _cost(once.lower(*dev).compile())
    flop_per = (flop["flops"] + flop["transcendentals"]) / n
    rows = [Row("belief", f"detection updates, {n} objects x {cfg.reps} fused", rate, "updates/s", "NumPy float64",
                np_rate, rate / np_rate, compile_s, "agree to 2e-3")]
    rows += roofline_rows("belief", "update", rate, roofline_belief(params.num_classes), flop_per,
                          "FLOP: XLA cost analysis of one vmapped call")
    soa_rate, soa_compile, conv_s, soa_got = _belief_soa_rate(params, n, cfg.reps, cfg.repeats, cfg.seed, dev)
    np.testing.assert_allclose(np.asarray(soa_got[2]), want[2], rtol=2e-3, atol=1e-5)
    np.testing.assert_allclose(np.asarray(soa_got[0]), want[0], rtol=2e-3, atol=1e-4)
    soa_bytes = roofline_belief(params.num_classes) - 4 * 6  # 6 covariance entries read and written, not 9
    rows.append(Row("belief", f"detection_update_soa (structure of arrays), {n} objects x {cfg.reps} fused", soa_rate,
                    "updates/s", "NumPy float64", np_rate, soa_rate / np_rate, soa_compile,
                    f"agree to 2e-3; input converted by to_soa before timing ({conv_s * 1e3:.3g} ms once); "
                    f"{soa_bytes} B per update: {soa_rate * soa_bytes / 1e9:.3g} GB/s"))
    if cfg.curves:
        sizes = sorted({max(16, n // 16), max(16, n // 4), n, 4 * n})
        rates = [_belief_rate(params, m, cfg.reps, cfg.repeats, cfg.seed)[0] for m in sizes]
        _curve(cfg.curves, "belief_batch", "objects updated at once (batch)", sizes,
               {"detection_update": [1e9 / r for r in rates]}, "ns per update", f"belief detection update, {cfg.reps} fused")
    return rows


# ----------------------------------------------------------------------------------------- entropy


def numpy_expected_entropy(mean, cov, probs, poses, p, u):
    """Plain NumPy J_K (open space) of poses [S, T, 4] with uniforms u [K, T+1]. Same algorithm as
    sb2g_jax.entropy (CRN inverse CDF, spectral covariance update, log-space class update)."""
    mean, cov, probs, poses, u = (np.asarray(a, np.float64) for a in (mean, cov, probs, poses, u))
    s_num, horizon = poses.shape[:2]
    k_num, num_classes = u.shape[0], probs.shape[0]
    eig = np.maximum(np.linalg.eigvalsh(0.5 * (cov + cov.T)), 1e-12)

    def last_pos(pr):
        idx = np.arange(pr.shape[-1])
        return np.max(np.where(pr > 0, idx, 0), axis=-1)

    cls = np.minimum(np.sum(np.cumsum(probs)[None, :-1] <= u[:, :1], axis=1), last_pos(probs))  # [K]
    added = np.zeros((s_num, k_num))
    with np.errstate(divide="ignore"):
        log_w = np.broadcast_to(np.log(probs), (s_num, k_num, num_classes)).copy()
    conf = p["confusion"]
    for k in range(horizon):
        pose = poses[:, k]
        delta = mean[None, :] - pose[:, :3]
        d = np.sqrt(np.sum(delta ** 2, axis=1))
        bearing = np.where(d > 0, np.arctan2(delta[:, 1], delta[:, 0]) - pose[:, 3], 0.0)
        off = np.abs(np.mod(bearing[:, None] - p["cam_yaw"][None] + np.pi, 2 * np.pi) - np.pi)
        beta = off.min(axis=1)
        in_fov = (d <= p["max_range"]) & np.any(off <= p["cam_half_fov"][None], axis=1)
        pd = np.where(in_fov[:, None], p["p0"] * np.exp(-np.abs(p["m0"] - d[:, None]) / p["v0"]), 0.0)  # [S, L]
        sigma = p["sigma_pd"] * d[:, None] + p["sigma_pb"] * beta[:, None] + p["sigma_pl"] * p["gamma"][None]
        info = np.concatenate([np.zeros((s_num, 1)), 1.0 / sigma ** 2], axis=1)  # [S, L+1]
        prob_o = np.concatenate([(1 - pd)[:, :, None], pd[:, :, None] * conf[None]], axis=2)  # [S, L, L+1]
        cdf = np.cumsum(prob_o, axis=2)[:, cls]  # [S, K, L+1]
        last = last_pos(prob_o)[:, cls]  # [S, K]
        o = np.minimum(np.sum(cdf[..., :-1] <= u[None, :, k + 1, None], axis=2), last)  # [S, K]
        added += np.take_along_axis(info, o, axis=1)
        with np.errstate(divide="ignore"):
            log_lik = np.log(np.take_along_axis(prob_o, np.broadcast_to(o[:, None, :], (s_num, num_classes, k_num)),
                                                axis=2))  # [S, L, K]
        new = log_w + np.transpose(log_lik, (0, 2, 1))
        top = new.max(axis=2, keepdims=True)
        ok = top > -np.inf
        with np.errstate(invalid="ignore"):
            log_w = np.where(ok, new - np.where(ok, top, 0.0), log_w)
    h_pose = 0.5 * (3 * math.log(2 * math.pi * math.e) + np.sum(np.log(eig)[None, None] - np.log1p(eig * added[..., None]),
                                                                 axis=-1))
    log_p = log_w - np.log(np.sum(np.exp(log_w), axis=2, keepdims=True))
    pr = np.exp(log_p)
    h_class = -np.sum(np.where(pr > 0, pr * np.where(pr > 0, log_p, 0.0), 0.0), axis=2)
    return np.mean(h_pose + h_class, axis=1)


def entropy_case(s: int, horizon: int, seed: int):
    """A target belief and ``s`` random-walk pose sequences ``[S, T, 4]`` (float32) around it."""
    rng = np.random.RandomState(seed)
    mean = np.array([8.0 + rng.uniform(-3, 3), 8.0 + rng.uniform(-3, 3), 0.6], np.float32)
    a = rng.normal(size=(3, 3)) * 0.5
    cov = (a @ a.T + 0.1 * np.eye(3)).astype(np.float32)
    probs = rng.dirichlet(np.ones(4)).astype(np.float32)
    xy = 8.0 + np.cumsum(rng.normal(0, 0.7, (s, horizon, 2)), axis=1)
    poses = np.concatenate([xy, np.full((s, horizon, 1), 0.5), rng.uniform(-np.pi, np.pi, (s, horizon, 1))],
                           axis=2).astype(np.float32)
    return mean, cov, probs, poses


def roofline_entropy(s: int, horizon: int, samples: int, num_classes: int = 4, word: int = 4) -> float:
    """Compulsory bytes per sample-step of ``expected_entropy``: its inputs (the belief, the poses
    ``[S, T, 4]``, the uniforms ``[K, T+1]``) and its output ``[S]``, over ``S K T`` sample-steps."""
    total = word * (3 + 9 + num_classes + s * horizon * 4 + samples * (horizon + 1) + s)
    return total / (s * samples * horizon)


def _entropy_rate(params, s: int, horizon: int, k: int, repeats: int, seed: int):
    from sb2g_jax import entropy

    mean, cov, probs, poses = entropy_case(s, horizon, seed)
    key = jax.random.PRNGKey(seed)
    args = tuple(map(jnp.asarray, (mean, cov, probs, poses))) + (key,)
    fn = jax.jit(lambda m, c, p, x, kk: entropy.expected_entropy(m, c, p, x, params, kk, k))
    compile_s, t = _median_time(lambda: fn(*args), repeats)
    return s * k * horizon / t, compile_s, fn, args


def bench_entropy(cfg: BenchConfig) -> list[Row]:
    from sb2g_jax import SensorParams, entropy

    params = SensorParams.default()
    s, horizon, k = cfg.entropy_sequences, cfg.entropy_horizon, cfg.entropy_samples
    rate, compile_s, fn, args = _entropy_rate(params, s, horizon, k, cfg.repeats, cfg.seed)
    s_np = min(s, cfg.numpy_max_entropy)
    mean, cov, probs, poses = entropy_case(s, horizon, cfg.seed)
    u = np.asarray(entropy.crn_uniforms(args[-1], k, horizon))
    p_np = {k_: np.asarray(v, np.float64) for k_, v in params.items()}
    t_np = timed(lambda: numpy_expected_entropy(mean, cov, probs, poses[:s_np], p_np, u), repeats=1).run_s
    np_rate = s_np * k * horizon / t_np
    diff = float(np.max(np.abs(np.asarray(fn(*args))[:s_np] - numpy_expected_entropy(mean, cov, probs, poses[:s_np],
                                                                                       p_np, u))))
    if not diff < 1e-3:
        raise AssertionError(f"bench entropy: JAX and NumPy J_K differ by {diff}")
    cost = _cost(fn.lower(*args).compile())
    flop_per = (cost["flops"] + cost["transcendentals"]) / (s * k * horizon)
    rows = [Row("entropy", f"expected_entropy sample-steps, S={s} T={horizon} K={k}, open space", rate,
                "sample-steps/s", "NumPy float64" + (f" (at S={s_np})" if s_np < s else ""), np_rate, rate / np_rate,
                compile_s, f"max |JAX - NumPy| {diff:.1e} nats")]
    rows += roofline_rows("entropy", "sample-step", rate, roofline_entropy(s, horizon, k, params.num_classes),
                          flop_per, "FLOP: XLA cost analysis (the T loop is unrolled)")
    if cfg.curves:
        def sweep(values, make):
            return [1e9 / _entropy_rate(params, *make(v), cfg.repeats, cfg.seed)[0] for v in values]
        s_values = sorted({max(8, s // 16), max(8, s // 4), s, 4 * s})
        _curve(cfg.curves, "entropy_S", "pose sequences S", s_values,
               {f"T={horizon}, K={k}": sweep(s_values, lambda v: (v, horizon, k))}, "ns per sample-step",
               "expected entropy J_K")
        t_values = sorted({1, 2, 4, horizon, 2 * horizon})
        _curve(cfg.curves, "entropy_T", "horizon T", t_values,
               {f"S={s}, K={k}": sweep(t_values, lambda v: (s, v, k))}, "ns per sample-step", "expected entropy J_K")
        k_values = sorted({4, 8, k, 4 * k})
        _curve(cfg.curves, "entropy_K", "samples K", k_values,
               {f"S={s}, T={horizon}": sweep(k_values, lambda v: (s, horizon, v))}, "ns per sample-step",
               "expected entropy J_K")
    return rows


# ----------------------------------------------------------------------------------------- planner


def _room(size: int = 64, res: float = 0.25):
    from sb2g_jax.grid import OccupancyGrid

    data = np.zeros((size, size), np.int8)
    data[0, :] = data[-1, :] = data[:, 0] = data[:, -1] = 1
    mid = size // 2
    data[1:-1, mid] = 1
    data[mid - 4:mid + 4, mid] = 0  # a 2 m door
    return OccupancyGrid.create(data, res, (0.0, 0.0))


def bench_planner(cfg: BenchConfig) -> list[Row]:
    from sb2g_jax import SensorParams, bnb
    from sb2g_jax import episode as ep

    params = SensorParams.default()
    pc = ep.CPU_LOOP_PLANNER  # the CPU setting on every backend: brute force checks it (n^T = 12^4)
    grid = _room()
    rng = np.random.default_rng(cfg.seed + 1)
    cases = []
    for i in range(cfg.planner_beliefs):
        robot = np.array([rng.uniform(2, 6), rng.uniform(2, 14), 0.5, rng.uniform(-np.pi, np.pi)], np.float32)
        mean = np.array([*(robot[:2] + rng.uniform(-4, 4, 2)), 0.6], np.float32)
        a = rng.normal(size=(3, 3)) * 0.5
        cov = (a @ a.T + 0.1 * np.eye(3)).astype(np.float32)
        probs = rng.dirichlet(np.ones(4)).astype(np.float32)
        cases.append(tuple(map(jnp.asarray, (mean, cov, probs, robot))) + (jax.random.PRNGKey(100 + i),))
    search = jax.jit(lambda m, c, p, r, k: bnb.search(m, c, p, r, grid, params, pc, k))
    brute = jax.jit(lambda m, c, p, r, k: bnb.exhaustive(m, c, p, r, grid, params, pc, k))
    t_s, t_b, optimal, agree = [], [], 0, 0
    for i, case in enumerate(cases):
        ts, tb = timed(lambda: search(*case), repeats=cfg.repeats), timed(lambda: brute(*case), repeats=cfg.repeats)
        if i == 0:
            c_search, c_brute = ts.compile_s, tb.compile_s
        t_s.append(ts.run_s)
        t_b.append(tb.run_s)
        rs, rb = search(*case), brute(*case)
        optimal += bool(rs.optimal)
        agree += bool(~rs.optimal | (abs(float(rs.value) - float(rb.value)) <= 1e-4 * max(1.0, abs(float(rb.value)))))
    ms, ms_b = 1e3 * float(np.median(t_s)), 1e3 * float(np.median(t_b))
    note = (f"n={pc.num_primitives}, T={pc.horizon}, K={pc.num_samples}, budget {pc.node_budget}; "
            f"proven optimal {optimal}/{len(cases)}, optimal values equal brute force {agree}/{len(cases)}")
    return [Row("planner", "one active-search decision (bnb.search)", ms, "ms (median)",
                f"exhaustive {pc.num_primitives}^{pc.horizon}", ms_b, ms_b / ms, c_search,
                note + f"; brute force compile {c_brute:.1f} s")]


