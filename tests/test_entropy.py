"""Entropies and the expected entropy J (DESIGN.md section 5) against independent references.

* ``expected_entropy_exact`` vs an independent float64 enumeration written here: recursive over
  outcomes, with the full 3x3 Joseph-form Kalman update and the observation model of
  ``tests/reference.py`` (including line of sight through a grid with walls).
* ``expected_entropy`` with many samples vs ``expected_entropy_exact`` within Monte Carlo error.

Tolerances:

* ``_EXACT_RTOL = 2e-4``, ``_EXACT_ATOL = 2e-4`` (nats): the library runs in float32; J sums up to
  (L+1)^T = 125 terms of entropies of order 1-5 nats, each from a short chain of logs/exps, so
  float32 rounding stays well below 1e-4; the reference is float64.
* ``_MC_SIGMAS = 4.5``: |J_K - J| must be within 4.5 estimated standard errors (sample std / sqrt(K))
  of the exact value; with ~12 comparisons the chance of a false failure is ~1e-4, while a wrong
  outcome distribution (e.g. an off-by-one in the inverse CDF) moves J_K by many errors at K = 8192.
* ``_MC_FLOOR = 1e-4``: absolute floor for sequences whose sample spread is ~0 (object never seen).
* ``_BATCH_ATOL = 1e-6``: the same sequence scored in two batches of different size (float32).
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from sb2g_jax import SensorParams, entropy
from sb2g_jax.grid import OccupancyGrid

import reference as ref  # tests/ is on sys.path (rootdir conftest)

_EXACT_RTOL = 2e-4
_EXACT_ATOL = 2e-4
_MC_SIGMAS = 4.5
_MC_FLOOR = 1e-4
_BATCH_ATOL = 1e-6
_MC_SAMPLES = 8192
_NUM_INSTANCES = 4  # random beliefs per horizon in the enumeration tests
_SEQS = 3  # pose sequences per instance

# These tests run small programs once or twice, so compile time dominates: LLVM optimisation
# level 0 compiles ~4x faster on the 2-core CI machine and runs fast enough at these sizes.
_FAST = {"xla_backend_optimization_level": 0}


def _jit(fn, **kw):
    return jax.jit(fn, compiler_options=_FAST, **kw)

_PARAMS = SensorParams.default()
_GRID_DATA = np.zeros((24, 32), np.int8)
_GRID_DATA[4:20, 14] = 1  # a wall with no gap between x = 3.5 and 3.75 m
_GRID_DATA[0, :] = 1
_GRID = OccupancyGrid.create(_GRID_DATA, 0.25, (0.0, 0.0))
_REF_GRID = ref.Grid(_GRID_DATA, 0.25, (0.0, 0.0))

# Module-level jitted functions (each compiles once per shape).
_exact = _jit(jax.vmap(entropy.expected_entropy_exact, in_axes=(0, 0, 0, 0, None, None)))
_exact_weighted = _jit(jax.vmap(
    lambda m, c, p, x, g, wp, wc: entropy.expected_entropy_exact(m, c, p, x, _PARAMS, g, w_pose=wp, w_class=wc),
    in_axes=(0, 0, 0, 0, None, None, None)))
_samples = _jit(jax.vmap(entropy.sample_entropies, in_axes=(0, 0, 0, 0, None, 0, None, None)),
                   static_argnums=6)
_expected = _jit(entropy.expected_entropy, static_argnums=6)


def _instances(rng: np.random.RandomState, num: int, horizon: int):
    """Random beliefs near the wall and pose sequences on both sides of it (float32-rounded)."""
    means, covs, probs, poses = [], [], [], []
    for _ in range(num):
        mean = np.array([rng.uniform(4.2, 7.0), rng.uniform(1.5, 4.5), rng.uniform(0.0, 1.0)])
        a = rng.normal(size=(3, 3)) * rng.uniform(0.2, 0.8)
        cov = a @ a.T + 0.05 * np.eye(3)
        p = rng.dirichlet(np.ones(4))
        if rng.rand() < 0.3:
            p[rng.randint(4)] = 0.0  # a class with zero probability
            p /= p.sum()
        seqs = []
        for _ in range(_SEQS):
            start = np.array([rng.uniform(0.5, 7.5), rng.uniform(0.5, 5.5)])
            xy = start + np.cumsum(rng.normal(0, 0.6, (horizon, 2)), axis=0)
            z = np.full((horizon, 1), rng.uniform(0.0, 1.0))
            yaw = rng.uniform(-math.pi, math.pi, (horizon, 1))
            seqs.append(np.concatenate([xy, z, yaw], axis=1))
        means.append(mean); covs.append(cov); probs.append(p); poses.append(np.stack(seqs))
    f32 = lambda x: np.asarray(np.stack(x), np.float32)  # noqa: E731
    return f32(means), f32(covs), f32(probs), f32(poses)


def _reference_exact(mean, cov, probs, poses, params, grid, w_pose=1.0, w_class=1.0) -> float:
    """Float64 J by recursion over outcomes, Joseph-form covariance, from DESIGN.md section 5 only."""
    num_classes = len(probs)
    conf = np.asarray(params["confusion"], np.float64)

    def step_probs(pose):
        pd = ref.detection_probabilities(params, pose, mean, grid)  # gated [L]
        out = np.zeros((num_classes, num_classes + 1))
        out[:, 0] = 1.0 - pd
        out[:, 1:] = pd[:, None] * conf
        return out

    tables = [step_probs(x) for x in poses]
    noise = [[ref.position_sigma(params, x, mean, j) ** 2 for j in range(num_classes)] for x in poses]

    def value(p_cov, q):
        sign, logdet = np.linalg.slogdet(2 * math.pi * math.e * p_cov)
        assert sign > 0
        nz = q[q > 0]
        return w_pose * 0.5 * logdet + w_class * float(-np.sum(nz * np.log(nz)))

    def recurse(k, p_cov, q, path_prob):
        # path_prob[c] = P(outcomes so far | class c)
        if k == len(poses):
            return float(np.sum(probs * path_prob)) * value(p_cov, q)
        total = 0.0
        for o in range(num_classes + 1):
            lik = tables[k][:, o]
            new_path = path_prob * lik
            if float(np.sum(probs * new_path)) == 0.0:
                continue
            post = q * lik
            q_new = post / post.sum() if post.sum() > 0 else q
            if o == 0:
                c_new = p_cov
            else:
                r = noise[k][o - 1] * np.eye(3)
                gain = p_cov @ np.linalg.inv(p_cov + r)
                a = np.eye(3) - gain
                c_new = a @ p_cov @ a.T + gain @ r @ gain.T
            total += recurse(k + 1, c_new, q_new, new_path)
        return total

    return recurse(0, np.asarray(cov, np.float64), np.asarray(probs, np.float64), np.ones(num_classes))


def test_entropies_closed_form():
    sig = np.array([0.3, 1.2, 2.0])
    cov = jnp.asarray(np.diag(sig ** 2), jnp.float32)
    want = 0.5 * np.sum(np.log(2 * math.pi * math.e * sig ** 2))
    np.testing.assert_allclose(entropy.gaussian_entropy(cov), want, rtol=1e-6)
    np.testing.assert_allclose(entropy.categorical_entropy(jnp.array([0.5, 0.0, 0.5, 0.0])), math.log(2), rtol=1e-6)
    np.testing.assert_allclose(entropy.categorical_entropy(jnp.full((4,), 0.25)), math.log(4), rtol=1e-6)
    np.testing.assert_allclose(entropy.log_categorical_entropy(jnp.log(jnp.array([0.2, 0.8, 0.0]))),
                               -(0.2 * math.log(0.2) + 0.8 * math.log(0.8)), rtol=1e-6)
    # The spectral pose entropy equals the Gaussian entropy of the information-form posterior.
    a = 7.0
    post = np.linalg.inv(np.linalg.inv(np.diag(sig ** 2)) + a * np.eye(3))
    np.testing.assert_allclose(entropy.pose_entropy_from_information(jnp.asarray(sig ** 2, jnp.float32), a),
                               0.5 * np.linalg.slogdet(2 * math.pi * math.e * post)[1], rtol=1e-5)


@pytest.mark.parametrize("horizon", [1, 2, 3])
def test_exact_matches_float64_enumeration(horizon):
    rng = np.random.RandomState(10 + horizon)
    means, covs, probs, poses = _instances(rng, _NUM_INSTANCES, horizon)
    params_ref = ref.params_f32(ref.default_params())
    for use_grid in (False, True):
        got = np.asarray(_exact(means, covs, probs, poses, _PARAMS, _GRID if use_grid else None))
        for i in range(_NUM_INSTANCES):
            for s in range(_SEQS):
                want = _reference_exact(means[i].astype(np.float64), covs[i].astype(np.float64),
                                        probs[i].astype(np.float64), poses[i, s].astype(np.float64), params_ref,
                                        _REF_GRID if use_grid else None)
                np.testing.assert_allclose(got[i, s], want, rtol=_EXACT_RTOL, atol=_EXACT_ATOL,
                                           err_msg=f"T={horizon} instance {i} sequence {s} grid={use_grid}")
        # Not a vacuous comparison: some sequences do see the object and change the entropy.
        prior = np.asarray(jax.vmap(entropy.gaussian_entropy)(covs) + jax.vmap(entropy.categorical_entropy)(probs))
        assert np.any(np.abs(got - prior[:, None]) > 0.05)


def test_exact_weights_and_information_never_hurts():
    rng = np.random.RandomState(3)
    means, covs, probs, poses = _instances(rng, _NUM_INSTANCES, 2)
    j = lambda wp, wc: np.asarray(_exact_weighted(means, covs, probs, poses, _GRID, wp, wc))  # noqa: E731
    j_pose, j_class, j_mix = j(1.0, 0.0), j(0.0, 1.0), j(2.0, 0.5)
    np.testing.assert_allclose(j_mix, 2.0 * j_pose + 0.5 * j_class, rtol=1e-5, atol=1e-5)
    w_ref = _reference_exact(means[0].astype(np.float64), covs[0].astype(np.float64), probs[0].astype(np.float64),
                             poses[0, 0].astype(np.float64), ref.params_f32(ref.default_params()), _REF_GRID,
                             w_pose=2.0, w_class=0.5)
    np.testing.assert_allclose(j_mix[0, 0], w_ref, rtol=_EXACT_RTOL, atol=_EXACT_ATOL)
    # Expected posterior entropy never exceeds the prior's (covariances shrink; conditioning
    # reduces Shannon entropy in expectation).
    prior_pose = np.asarray(jax.vmap(entropy.gaussian_entropy)(covs))
    prior_class = np.asarray(jax.vmap(entropy.categorical_entropy)(probs))
    assert np.all(j_pose <= prior_pose[:, None] + 1e-5)
    assert np.all(j_class <= prior_class[:, None] + 1e-5)
    # ... and strictly below it somewhere (the instances do see the object).
    assert np.any(j_class < prior_class[:, None] - 1e-2)


@pytest.mark.parametrize("horizon", [1, 2, 3])
def test_monte_carlo_matches_exact(horizon):
    rng = np.random.RandomState(20 + horizon)
    means, covs, probs, poses = _instances(rng, _NUM_INSTANCES, horizon)
    keys = jax.random.split(jax.random.PRNGKey(horizon), _NUM_INSTANCES)
    exact = np.asarray(_exact(means, covs, probs, poses, _PARAMS, _GRID))
    samples = np.asarray(_samples(means, covs, probs, poses, _PARAMS, keys, _MC_SAMPLES, _GRID))  # [N, S, K]
    mc = samples.mean(-1)
    se = samples.std(-1, ddof=1) / math.sqrt(_MC_SAMPLES)
    assert np.all(np.abs(mc - exact) <= _MC_SIGMAS * se + _MC_FLOOR), (mc, exact, se)
    assert np.any(se > 1e-3)  # the comparison is not trivial: outcomes do vary


def test_crn_determinism_and_batch_independence():
    rng = np.random.RandomState(5)
    means, covs, probs, poses = _instances(rng, 1, 3)
    key = jax.random.PRNGKey(7)
    seqs = poses[0]  # [3, T, 4]
    a = np.asarray(_expected(means[0], covs[0], probs[0], seqs, _PARAMS, key, 64, _GRID))
    b = np.asarray(_expected(means[0], covs[0], probs[0], seqs, _PARAMS, key, 64, _GRID))
    np.testing.assert_array_equal(a, b)
    # Scoring a sequence alone or next to others (reversed, duplicated) gives the same value.
    bigger = np.concatenate([seqs[::-1], seqs], axis=0)
    c = np.asarray(_jit(entropy.expected_entropy, static_argnums=6)(
        means[0], covs[0], probs[0], bigger, _PARAMS, key, 64, _GRID))
    np.testing.assert_allclose(c[3:], a, atol=_BATCH_ATOL)
    np.testing.assert_allclose(c[:3], a[::-1], atol=_BATCH_ATOL)
    # A different key gives different samples.
    d = np.asarray(_expected(means[0], covs[0], probs[0], seqs, _PARAMS, jax.random.PRNGKey(8), 64, _GRID))
    assert not np.allclose(a, d)


def test_object_out_of_view_keeps_prior():
    mean = jnp.array([2.0, 3.0, 0.5])
    cov = jnp.diag(jnp.array([0.4, 0.2, 0.1]))
    probs = jnp.array([0.7, 0.1, 0.0, 0.2])
    # Far beyond max_range (10 m), and behind the wall (occluded) in the grid case.
    far = jnp.tile(jnp.array([[30.0, 30.0, 0.5, 0.0]]), (1, 3, 1))
    prior = float(entropy.gaussian_entropy(cov) + entropy.categorical_entropy(probs))
    got_mc = float(_expected(mean, cov, probs, far, _PARAMS, jax.random.PRNGKey(0), 64, _GRID)[0])
    got_exact = float(_jit(entropy.expected_entropy_exact)(mean, cov, probs, far, _PARAMS, _GRID)[0])
    np.testing.assert_allclose([got_mc, got_exact], prior, rtol=1e-5)
    behind = jnp.tile(jnp.array([[6.0, 3.0, 0.5, math.pi]]), (1, 3, 1))  # faces the object through the wall
    occluded = float(_expected(mean, cov, probs, behind, _PARAMS, jax.random.PRNGKey(0), 64, _GRID)[0])
    seen = float(_expected(mean, cov, probs, behind, _PARAMS, jax.random.PRNGKey(0), 64, None)[0])
    np.testing.assert_allclose(occluded, prior, rtol=1e-5)
    assert seen < prior - 0.1


def test_rejects_bad_shapes():
    with pytest.raises(ValueError, match="poses"):
        entropy.expected_entropy(jnp.zeros(3), jnp.eye(3), jnp.full(4, 0.25), jnp.zeros((3, 4)), _PARAMS,
                                 jax.random.PRNGKey(0), 4)
    with pytest.raises(ValueError, match="outcome sequences"):
        entropy.outcome_sequences(5, 9)
