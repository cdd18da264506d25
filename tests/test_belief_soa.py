"""``belief_soa.detection_update_soa`` (structure of arrays) against the float64 reference and
against ``belief.detection_update``; ``to_soa`` / ``from_soa`` round trip.

Tolerances: those of ``test_single_updates`` for the reference comparison (same draws, half with
random sensor parameters); ``_AGREE_RTOL = 1e-5`` / ``_AGREE_ATOL = 1e-6`` against the vmapped
``detection_update``: the same equations in float32, differently fused (round-off only).
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from sb2g_jax import SensorParams, belief, belief_soa

import reference as ref  # tests/ is on sys.path (rootdir conftest)
from test_single_updates import _ATOL, _ATOL_REL_SCALE, _N, _RTOL, _cov_close, _detection_draws, _f32

_AGREE_RTOL = 1e-5
_AGREE_ATOL = 1e-6


def _soa_args(dd):
    objs = belief_soa.to_soa(_f32(dd["means"]), _f32(dd["covs"]), _f32(dd["probs"]))
    pose, z = _f32(dd["poses"]), _f32(dd["zs"])
    return objs, tuple(pose[:, i] for i in range(4)), tuple(z[:, i] for i in range(3)), \
        jnp.asarray(dd["labels"], jnp.int32), _f32(dd["scores"])


# Per-draw sensor parameters: vmapped, every component is a scalar inside (the update is element-wise).
_soa_per_draw = jax.jit(jax.vmap(belief_soa.detection_update_soa))


def test_soa_matches_reference():
    dd = _detection_draws(2025)
    m, c, p = (np.asarray(x, np.float64) for x in belief_soa.from_soa(_soa_per_draw(*_soa_args(dd), dd["params"])))
    bad = []
    for i in range(_N):
        wm, wc, wp = ref.detection_update(dd["means"][i], dd["covs"][i], dd["probs"][i], dd["poses"][i], dd["zs"][i],
                                          dd["labels"][i], dd["scores"][i], dd["plist"][i])
        ok_m = np.all(np.isfinite(m[i])) and np.allclose(m[i], wm, rtol=_RTOL, atol=_ATOL_REL_SCALE * np.max(np.abs(wm)))
        ok_c = _cov_close(c[i], wc, np.max(np.abs(dd["covs"][i])))
        ok_p = np.all(np.isfinite(p[i])) and np.allclose(p[i], wp, rtol=_RTOL, atol=_ATOL)
        if not (ok_m and ok_c and ok_p):
            bad.append((i, (m[i], wm), (c[i], wc), (p[i], wp)))
    assert not bad, f"{len(bad)}/{_N} draws differ; first: {bad[0]}"
    assert np.array_equal(c, np.swapaxes(c, 1, 2))  # symmetric by construction


def test_soa_agrees_with_detection_update_and_bad_label_is_nan():
    dd = _detection_draws(7)
    dd["labels"][5] = 9  # out of range (traced): that object's outputs are NaN in both
    params = SensorParams.default()
    objs, pose, z, label, score = _soa_args(dd)
    got = belief_soa.from_soa(jax.jit(belief_soa.detection_update_soa)(objs, pose, z, label, score, params))
    want = jax.jit(jax.vmap(belief.detection_update, in_axes=(0,) * 7 + (None,)))(
        _f32(dd["means"]), _f32(dd["covs"]), _f32(dd["probs"]), _f32(dd["poses"]), _f32(dd["zs"]), label,
        _f32(dd["scores"]), params)
    for g, w in zip(got, want):
        g, w = np.asarray(g), np.asarray(w)
        assert np.all(np.isnan(g[5])) and np.all(np.isnan(w[5]))
        keep = np.arange(len(g)) != 5
        np.testing.assert_allclose(g[keep], w[keep], rtol=_AGREE_RTOL, atol=_AGREE_ATOL * max(1.0, np.max(np.abs(w[keep]))))


def test_to_soa_round_trip():
    rng = np.random.default_rng(0)
    a = rng.normal(size=(5, 3, 3))
    cov = jnp.asarray(a @ np.swapaxes(a, 1, 2), jnp.float32)
    mean, probs = jnp.asarray(rng.normal(size=(5, 3)), jnp.float32), jnp.asarray(rng.dirichlet(np.ones(4), 5), jnp.float32)
    objs = belief_soa.to_soa(mean, cov, probs)
    assert len(objs.mean) == 3 and len(objs.cov) == 6 and len(objs.class_probs) == 4
    for x, y in zip(belief_soa.from_soa(objs), (mean, cov, probs)):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


@pytest.mark.parametrize("lam", [10.0, 100.0, 1000.0])
def test_soa_ill_conditioned_prior(lam):
    """``test_single_updates.test_detection_update_ill_conditioned_prior``'s case and bounds: a prior
    of variance ``lam`` along (1,1,1)/sqrt 3 and ~0 across, R = 0.01 I (condition up to 1e5)."""
    u = np.ones(3) / math.sqrt(3.0)
    cov, mean = ref.as_f32(lam * np.outer(u, u)), ref.as_f32([1.0, 2.0, 0.5])
    pose, z = ref.as_f32(np.r_[mean, 0.0]), ref.as_f32(mean + np.array([0.3, -0.2, 0.1]))
    prior = np.full(4, 0.25)
    objs = belief_soa.to_soa(_f32(mean)[None], _f32(cov)[None], _f32(prior)[None])
    one = lambda v: tuple(_f32(v)[i][None] for i in range(len(v)))  # noqa: E731
    out = jax.jit(belief_soa.detection_update_soa)(objs, one(pose), one(z), jnp.zeros(1, jnp.int32),
                                                   jnp.full(1, 0.5, jnp.float32), SensorParams.default())
    m, c, _ = (np.asarray(x[0], np.float64) for x in belief_soa.from_soa(out))
    wm, wc, _ = ref.detection_update(mean, cov, prior, pose, z, 0, ref.as_f32(0.5), ref.params_f32(ref.default_params()))
    assert np.linalg.eigvalsh(c)[0] >= -1e-6 * lam and np.linalg.eigvalsh(c)[-1] <= lam
    assert np.max(np.abs(c - wc)) <= 1e-3 * np.max(np.abs(wc)), (c, wc)
    assert np.max(np.abs(m - wm)) <= 1e-4, (m, wm)
