"""Single-object belief updates (DESIGN.md section 4): ``belief.detection_update`` and
``belief.miss_update`` against the float64 reference, plus hypothesis property tests.

The library runs in float32 (JAX default). Every jitted function here has fixed input shapes and
is built once at module level, so each compiles once however many examples hypothesis draws.

Tolerances:

* ``_RTOL = 1e-5`` relative: float32 round-off (6e-8) times the few hundred operations of a
  log-space Bayes update / a 3x3 Kalman update.
* ``_ATOL = 1e-6`` absolute for class probabilities (values near 0 carry absolute float32 error of
  ~1e-7 after renormalisation, and tiny float64 posteriors may flush to 0 in float32).
* Covariances and means are compared with an absolute floor scaled by the size of the reference
  (``_ATOL_REL_SCALE * max|ref|``): off-diagonal entries that are ~0 carry the round-off of the
  largest entries, and Joseph-form products in float32 leave tiny asymmetries. With a prior much
  larger than R the posterior is a cancellation, so an extra ``_COV_INPUT_TOL * max|prior cov|``
  absolute slack is allowed (float32 error of the inputs' magnitude).
* ``_SYM_TOL`` / ``_EIG_TOL``: symmetry and positive (semi-)definiteness are checked relative to
  the largest eigenvalue, as float32 cannot resolve eigenvalues below ~1e-7 of the largest.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from sb2g_jax import SensorParams
from sb2g_jax import belief
from sb2g_jax.grid import OccupancyGrid

import reference as ref  # tests/ is on sys.path (rootdir conftest)

_RTOL = 1e-5
_ATOL = 1e-6
_ATOL_REL_SCALE = 1e-5
_COV_INPUT_TOL = 1e-6
_SYM_TOL = 1e-5
_EIG_TOL = 1e-6
_N = 200
L = ref.NUM_CLASSES
OTHER = 3

_SETTINGS = dict(deadline=None, suppress_health_check=[HealthCheck.too_slow])


# ----------------------------------------------------------------------------- helpers


def _to_sensor_params(plist):
    fields = {k: jnp.asarray(np.stack([np.asarray(p[k]) for p in plist]).astype(np.float32))
              for k in ref.PARAM_FIELDS}
    return SensorParams.default().replace(**fields)


def _one_params(p):
    return SensorParams.default().replace(**{k: jnp.asarray(np.asarray(p[k], np.float32)) for k in ref.PARAM_FIELDS})


def _random_spd(rng, lo=1e-3, hi=10.0):
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    ev = np.exp(rng.uniform(math.log(lo), math.log(hi), 3))
    c = (q * ev) @ q.T
    return 0.5 * (c + c.T)


def _random_probs(rng):
    p = rng.dirichlet(np.ones(L) * 0.8)
    if rng.rand() < 0.2:  # some classes excluded a priori
        p[rng.randint(L)] = 0.0
        p = p / p.sum()
    return p


def _f32(x):
    return jnp.asarray(np.asarray(x, np.float32))


def _cov_close(got, want, prior_scale=0.0):
    """``prior_scale``: largest entry of the prior covariance. When the prior is much larger than R
    the posterior comes from a cancellation (cov - cov S^-1 cov), so its float32 error is relative
    to the prior's scale (``_COV_INPUT_TOL``), not to the small result."""
    got = np.asarray(got, np.float64)
    want = np.asarray(want, np.float64)
    scale = np.max(np.abs(want))
    atol = _ATOL_REL_SCALE * scale + _COV_INPUT_TOL * prior_scale + 1e-30
    return np.all(np.isfinite(got)) and np.allclose(got, want, rtol=_RTOL, atol=atol)


def _assert_psd(c, where="", scale_hint=0.0):
    """Symmetric PSD up to float32 round-off. ``scale_hint``: size of the inputs the covariance was
    computed from (e.g. the prior's largest eigenvalue); round-off is relative to it, not to the
    possibly much smaller result (a rank-deficient prior keeps an exactly-zero direction that
    float32 resolves only to ~1e-7 of the prior's scale)."""
    c = np.asarray(c, np.float64)
    assert np.all(np.isfinite(c)), f"non-finite covariance {where}: {c}"
    scale = max(np.max(np.abs(c)), 1e-38)
    asym = np.max(np.abs(c - c.T))
    assert asym <= _SYM_TOL * scale + 1e-38, f"asymmetric covariance {where}: |C - C^T| = {asym}, C = {c}"
    ev = np.linalg.eigvalsh(0.5 * (c + c.T))
    assert ev[0] >= -_EIG_TOL * max(ev[-1], scale_hint, 0.0) - 1e-38, f"covariance not PSD {where}: eigenvalues {ev}"


def _assert_probs(p, where=""):
    p = np.asarray(p, np.float64)
    assert np.all(np.isfinite(p)), f"non-finite class probs {where}: {p}"
    assert np.all(p >= 0.0) and np.all(p <= 1.0 + 1e-6), f"class probs out of [0, 1] {where}: {p}"
    assert abs(p.sum() - 1.0) <= 1e-5, f"class probs not normalised {where}: sum {p.sum()}, {p}"


def _detection_draws(seed, n=_N):
    rng = np.random.RandomState(seed)
    plist, poses, means, covs, probs, zs, labels, scores = [], [], [], [], [], [], [], []
    for i in range(n):
        p = ref.params_f32(ref.default_params() if i % 2 == 0 else ref.random_params(rng))
        pose = np.array([rng.uniform(-5, 5), rng.uniform(-5, 5), rng.uniform(0, 2), rng.uniform(-math.pi, math.pi)])
        ang, r = rng.uniform(-math.pi, math.pi), rng.uniform(0.05, 12.0)
        mean = pose[:3] + np.array([r * math.cos(ang), r * math.sin(ang), rng.uniform(-1.5, 1.5)])
        cov = _random_spd(rng)
        z = mean + rng.normal(0, 1.0, 3)
        plist.append(p)
        poses.append(pose)
        means.append(mean)
        covs.append(cov)
        probs.append(_random_probs(rng))
        zs.append(z)
        labels.append(rng.randint(L))
        scores.append(rng.uniform(0.0, 1.0))
    a = lambda x: ref.as_f32(np.array(x))  # noqa: E731
    return dict(plist=plist, params=_to_sensor_params(plist), poses=a(poses), means=a(means), covs=a(covs),
                probs=a(probs), zs=a(zs), labels=np.array(labels), scores=a(scores))


_det_batch = jax.jit(jax.vmap(belief.detection_update))
_miss_batch = jax.jit(jax.vmap(belief.miss_update))
_miss_batch_grid = jax.jit(jax.vmap(belief.miss_update))
_det_one = jax.jit(belief.detection_update)
_miss_one = jax.jit(belief.miss_update)


def _run_det_batch(dd):
    return _det_batch(_f32(dd["means"]), _f32(dd["covs"]), _f32(dd["probs"]), _f32(dd["poses"]), _f32(dd["zs"]),
                      jnp.asarray(dd["labels"], jnp.int32), _f32(dd["scores"]), dd["params"])


# ----------------------------------------------------------------------------- reference comparisons


def test_detection_update_matches_reference():
    dd = _detection_draws(2024)
    m, c, p = _run_det_batch(dd)
    m, c, p = (np.asarray(x, np.float64) for x in (m, c, p))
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


def test_detection_update_python_int_label():
    dd = _detection_draws(5, n=1)
    args = (_f32(dd["means"][0]), _f32(dd["covs"][0]), _f32(dd["probs"][0]), _f32(dd["poses"][0]), _f32(dd["zs"][0]))
    for lab in range(L):
        m, c, p = belief.detection_update(*args, lab, _f32(dd["scores"][0]), SensorParams.default())
        wm, wc, wp = ref.detection_update(dd["means"][0], dd["covs"][0], dd["probs"][0], dd["poses"][0], dd["zs"][0],
                                          lab, dd["scores"][0], ref.params_f32(ref.default_params()))
        assert np.allclose(np.asarray(p), wp, rtol=_RTOL, atol=_ATOL) and _cov_close(c, wc)


def _log_space_case(seed, n, make_params, dist_range, score_fn):
    rng = np.random.RandomState(seed)
    plist, poses, means, covs, probs, zs, labels, scores = [], [], [], [], [], [], [], []
    for _ in range(n):
        p = ref.params_f32(make_params())
        pose = np.array([0.0, 0.0, 0.0, rng.uniform(-math.pi, math.pi)])
        r, ang = rng.uniform(*dist_range), rng.uniform(-math.pi, math.pi)
        mean = np.array([r * math.cos(ang), r * math.sin(ang), 0.3])
        plist.append(p)
        poses.append(pose)
        means.append(mean)
        covs.append(_random_spd(rng))
        probs.append(rng.dirichlet(np.ones(L)))
        zs.append(mean + rng.normal(0, 0.3, 3))
        labels.append(rng.randint(L))
        scores.append(score_fn(rng))
    a = lambda x: ref.as_f32(np.array(x))  # noqa: E731
    dd = dict(plist=plist, params=_to_sensor_params(plist), poses=a(poses), means=a(means), covs=a(covs),
              probs=a(probs), zs=a(zs), labels=np.array(labels), scores=a(scores))
    _, _, got = _run_det_batch(dd)
    got = np.asarray(got, np.float64)
    bad = []
    for i in range(n):
        _, _, wp = ref.detection_update(dd["means"][i], dd["covs"][i], dd["probs"][i], dd["poses"][i], dd["zs"][i],
                                        dd["labels"][i], dd["scores"][i], dd["plist"][i])
        # The float64 posterior moved away from the prior, so returning the prior would be wrong.
        assert np.max(np.abs(wp - dd["probs"][i])) > 1e-3
        # Log-likelihood differences are O(100..1000) here; float32 log-space error ~1e-5 of that.
        if not np.allclose(got[i], wp, rtol=1e-3, atol=1e-4):
            bad.append((i, float(np.linalg.norm(dd["means"][i])), got[i], wp, dd["probs"][i]))
    assert not bad, (f"{len(bad)}/{n} posteriors wrong; first (draw, d, got, want, prior): {bad[0]}")


def test_detection_update_score_term_is_log_space():
    """Score densities that underflow float32 in linear space for EVERY class (score_sigma = 0.02,
    z_s = 1, mean scores <= 0.2: density ~ e^-1000) still give the exact posterior: DESIGN says the
    updates compute in log space; 'the prior is returned' is for likelihoods that are exactly 0."""
    def make():
        p = ref.default_params()
        return dict(p, score_sigma=np.float64(0.02), score_p=np.array([0.1, 0.2, 0.15, 0.05]))
    _log_space_case(3, 16, make, (0.5, 4.0), lambda rng: 1.0)


def test_detection_update_detection_term_is_log_space():
    """The ungated p_d = p0 exp(-|m0 - d| / v0) must enter in log space as well
    (log p0 - |m0 - d| / v0). At a prior mean ~1 km away with the default model (or ~60 m with
    v0 = 0.5), exp(-|m0 - d| / v0) underflows float32 for every class, yet the log-space posterior
    is well defined (it concentrates on the class with the largest v0, DOOR) and is not the prior."""
    def make_far():
        return ref.default_params()

    def make_short_v0():
        return dict(ref.default_params(), v0=np.array([0.5, 0.6, 0.55, 0.5]))
    _log_space_case(4, 8, make_far, (900.0, 1100.0), lambda rng: rng.uniform(0.0, 1.0))
    _log_space_case(5, 8, make_short_v0, (60.0, 70.0), lambda rng: rng.uniform(0.0, 1.0))


@pytest.mark.parametrize("lam", [10.0, 25.0, 100.0, 1000.0])
def test_detection_update_ill_conditioned_prior(lam):
    """A prior elongated along one axis (variance ``lam`` along u = (1,1,1)/sqrt 3, ~0 across) and a
    precise detection (robot at the mean: R = (sigma_pl gamma[FE])^2 I = 0.01 I) give
    cond(cov + R) = lam / 0.01 = 1e3..1e5. The Kalman update must still be accurate in float32
    (a float32 LU solve of the same 3x3 system is accurate to ~1e-7 here), and information only adds:
    the posterior variance along u is ~0.01, never more than the prior's ``lam``."""
    u = np.ones(3) / math.sqrt(3.0)
    cov = ref.as_f32(lam * np.outer(u, u))
    mean = ref.as_f32([1.0, 2.0, 0.5])
    pose = ref.as_f32(np.r_[mean, 0.0])
    z = ref.as_f32(mean + np.array([0.3, -0.2, 0.1]))
    prior = np.full(L, 0.25)
    m, c, _ = _det_one(_f32(mean), _f32(cov), _f32(prior), _f32(pose), _f32(z), jnp.int32(0), jnp.float32(0.5),
                       SensorParams.default())
    wm, wc, _ = ref.detection_update(mean, cov, prior, pose, z, 0, ref.as_f32(0.5), ref.params_f32(ref.default_params()))
    c = np.asarray(c, np.float64)
    _assert_psd(c, f"(lam={lam})", lam)
    top_got, top_want = np.linalg.eigvalsh(c)[-1], np.linalg.eigvalsh(wc)[-1]
    assert top_got <= lam, f"posterior variance {top_got} exceeds the prior's {lam}: information was lost"
    assert abs(top_got - top_want) <= 1e-3 * top_want, f"largest posterior variance {top_got}, want {top_want}"
    assert np.max(np.abs(c - wc)) <= 1e-3 * np.max(np.abs(wc)), (c, wc)
    assert np.max(np.abs(np.asarray(m, np.float64) - wm)) <= 1e-4, (np.asarray(m), wm)


def test_detection_update_all_zero_likelihood_returns_prior():
    p = ref.default_params()
    prior = np.array([0.1, 0.2, 0.3, 0.4])
    mean = np.array([2.0, 0.3, 0.0])
    pose = np.zeros(4)
    cov = np.eye(3) * 0.5
    z = mean + 0.1
    # (a) p0 = 0 for every class: every ungated p_d is 0.
    pa = dict(p, p0=np.zeros(L))
    # (b) a detected label no class can produce (confusion column 2 all zero; rows still sum to 1).
    conf = np.array(p["confusion"])
    conf[:, 3] += conf[:, 2]
    conf[:, 2] = 0.0
    pb = dict(p, confusion=conf)
    for params, label, pr in ((pa, 1, prior), (pb, 2, prior),
                              # (c) prior mass only on classes with zero likelihood (p0 = 0 there)
                              (dict(p, p0=np.array([0.0, 0.0, 0.9, 0.4])), 0, np.array([0.5, 0.5, 0.0, 0.0]))):
        pf = ref.params_f32(params)
        m, c, got = _det_one(_f32(mean), _f32(cov), _f32(pr), _f32(pose), _f32(z), jnp.int32(label), jnp.float32(0.7),
                             _one_params(pf))
        _, wc, want = ref.detection_update(ref.as_f32(mean), ref.as_f32(cov), ref.as_f32(pr), pose, ref.as_f32(z),
                                           label, ref.as_f32(0.7), pf)
        assert np.allclose(want, ref.as_f32(pr))
        assert np.allclose(np.asarray(got), ref.as_f32(pr), rtol=_RTOL, atol=_ATOL), (label, got)
        assert _cov_close(c, wc)  # the Kalman update still happens


def _miss_draws(seed, with_grid):
    rng = np.random.RandomState(seed)
    plist, poses, means, probs, grids, rgrids = [], [], [], [], [], []
    ok = []
    for i in range(_N):
        p = ref.default_params() if i % 2 == 0 else ref.random_params(rng)
        if i % 7 == 3:  # p0 = 1 for some class (1 - p_d can reach 0 at d = m0)
            p["p0"][rng.randint(L)] = 1.0
        p = ref.params_f32(p)
        pose = ref.as_f32([rng.uniform(-3, 3), rng.uniform(-2, 2), rng.uniform(0, 2), rng.uniform(-math.pi, math.pi)])
        ang, r = rng.uniform(-math.pi, math.pi), rng.uniform(0.05, 12.0)
        mean = ref.as_f32(pose[:3] + np.array([r * math.cos(ang), r * math.sin(ang), rng.uniform(-1.5, 1.5)]))
        edge = abs(ref.distance(pose, mean) - float(p["max_range"])) < 1e-4 or np.any(
            np.abs(ref.camera_offsets(p, pose, mean) - p["cam_half_fov"]) < 1e-4)
        if with_grid:
            data = rng.choice([-1, 0, 1], size=(12, 16), p=[0.1, 0.7, 0.2])
            g = ref.Grid(data, 0.5, ref.as_f32([rng.uniform(-6, -2), rng.uniform(-5, -1)]))
            edge = edge or (ref.min_distance_to_vertices(g, pose[:2], mean[:2]) < 1e-4
                            or ref.min_distance_to_grid_lines(g, pose[:2]) < 1e-4
                            or ref.min_distance_to_grid_lines(g, mean[:2]) < 1e-4)
            rgrids.append(g)
            grids.append(OccupancyGrid.create(data.astype(np.int8), 0.5, tuple(g.origin)))
        plist.append(p)
        poses.append(pose)
        means.append(mean)
        probs.append(ref.as_f32(_random_probs(rng)))
        ok.append(not edge)
    out = dict(plist=plist, params=_to_sensor_params(plist), poses=np.array(poses), means=np.array(means),
               probs=np.array(probs), ok=np.array(ok), rgrids=rgrids)
    if with_grid:
        out["grids"] = jax.tree_util.tree_map(lambda *xs: jnp.stack(xs), *grids)
    return out


@pytest.mark.parametrize("with_grid", [False, True])
def test_miss_update_matches_reference(with_grid):
    md = _miss_draws(77 + with_grid, with_grid)
    args = (_f32(md["means"]), _f32(md["probs"]), _f32(md["poses"]), md["params"])
    got = np.asarray(_miss_batch_grid(*args, md["grids"]) if with_grid else _miss_batch(*args), np.float64)
    changed = 0
    bad = []
    for i in range(_N):
        g = md["rgrids"][i] if with_grid else None
        want = ref.miss_update(md["means"][i], md["probs"][i], md["poses"][i], md["plist"][i], g)
        changed += int(np.max(np.abs(want - md["probs"][i])) > 1e-4)
        if md["ok"][i] and not (np.all(np.isfinite(got[i])) and np.allclose(got[i], want, rtol=_RTOL, atol=_ATOL)):
            bad.append((i, got[i], want))
    assert not bad, f"{len(bad)}/{_N} draws differ; first: {bad[0]}"
    assert 20 <= changed <= _N - 20  # both in-view and out-of-view draws exercised


def test_miss_update_all_zero_returns_prior():
    """p0 = 1 for every class and the object at d = m0 (same for all) in view: 1 - p_d = 0 for
    every class, so the prior is returned."""
    p = ref.default_params()
    p = dict(p, p0=np.ones(L), m0=np.full(L, 2.0))
    prior = np.array([0.1, 0.2, 0.3, 0.4], np.float32)
    got = _miss_one(_f32([2.0, 0.0, 0.0]), _f32(prior), _f32([0.0, 0.0, 0.0, 0.0]), _one_params(ref.params_f32(p)))
    assert np.allclose(np.asarray(got), prior, rtol=_RTOL, atol=_ATOL), got
    # p0 = 1 for one class only: that class is ruled out by the miss.
    p1 = dict(ref.default_params(), p0=np.array([1.0, 0.95, 0.9, 0.4]))
    got = np.asarray(_miss_one(_f32([2.0, 0.0, 0.0]), _f32(prior), _f32([0.0, 0.0, 0.0, 0.0]),
                               _one_params(ref.params_f32(p1))))
    want = ref.miss_update(ref.as_f32([2.0, 0.0, 0.0]), ref.as_f32(prior), np.zeros(4), ref.params_f32(p1))
    assert want[0] == 0.0 and np.allclose(got, want, rtol=_RTOL, atol=_ATOL), (got, want)


# ----------------------------------------------------------------------------- hypothesis properties

_T = 12  # fixed sequence length: one compile for all examples


def _det_sequence(mean, cov, probs, poses, zs, labels, scores, params):
    def step(carry, x):
        m, c, p = carry
        pose, z, lab, s = x
        m, c, p = belief.detection_update(m, c, p, pose, z, lab, s, params)
        return (m, c, p), (m, c, p)

    _, hist = jax.lax.scan(step, (mean, cov, probs), (poses, zs, labels, scores))
    return hist


def _mixed_sequence(mean, cov, probs, poses, zs, labels, scores, is_det, params, grid):
    def step(carry, x):
        m, c, p = carry
        pose, z, lab, s, det = x
        m_d, c_d, p_d = belief.detection_update(m, c, p, pose, z, lab, s, params)
        p_m = belief.miss_update(m, p, pose, params, grid)
        m = jnp.where(det, m_d, m)
        c = jnp.where(det, c_d, c)
        p = jnp.where(det, p_d, p_m)
        return (m, c, p), p

    _, hist = jax.lax.scan(step, (mean, cov, probs), (poses, zs, labels, scores, is_det))
    return hist


_det_sequence_jit = jax.jit(_det_sequence)
_mixed_sequence_jit = jax.jit(_mixed_sequence)
_miss_sequence_jit = jax.jit(lambda mean, probs, pose, params: jax.lax.scan(
    lambda p, _: (belief.miss_update(mean, p, pose, params), belief.miss_update(mean, p, pose, params)),
    probs, None, length=20)[1])


def _cov_of_mode(rng, mode):
    if mode == "normal":
        return _random_spd(rng)
    if mode == "tiny":
        return 1e-12 * np.eye(3)
    if mode == "zero":
        return np.zeros((3, 3))
    if mode == "rank1":
        v = rng.normal(size=3)
        return np.outer(v, v)
    if mode == "rank2":
        a = rng.normal(size=(3, 2))
        return a @ a.T
    if mode == "huge":
        return 1e6 * _random_spd(rng, 0.1, 1.0)
    raise ValueError(mode)


def _random_sequence(rng, mean0, length, dist_mode="normal"):
    poses, zs = [], []
    for _ in range(length):
        pose = np.array([rng.uniform(-5, 5), rng.uniform(-5, 5), rng.uniform(0, 2), rng.uniform(-math.pi, math.pi)])
        if dist_mode == "zero":
            pose[:3] = mean0
        elif dist_mode == "far":
            ang = rng.uniform(-math.pi, math.pi)
            pose[:2] = mean0[:2] + 1e3 * np.array([math.cos(ang), math.sin(ang)])
        poses.append(pose)
        zs.append(mean0 + rng.normal(0, 0.5, 3))
    return (np.array(poses), np.array(zs), rng.randint(0, L, length), rng.uniform(0, 1, length))


@settings(max_examples=40, **_SETTINGS)
@given(seed=st.integers(0, 2**31 - 1),
       cov_mode=st.sampled_from(["normal", "tiny", "zero", "rank1", "rank2", "huge"]),
       random_params=st.booleans())
def test_covariance_stays_spd_over_detection_sequences(seed, cov_mode, random_params):
    rng = np.random.RandomState(seed)
    p = ref.params_f32(ref.random_params(rng) if random_params else ref.default_params())
    mean = rng.uniform(-5, 5, 3)
    cov0 = _cov_of_mode(rng, cov_mode)
    poses, zs, labels, scores = _random_sequence(rng, mean, _T)
    probs = _random_probs(rng)
    ms, cs, ps = _det_sequence_jit(_f32(mean), _f32(cov0), _f32(probs), _f32(poses), _f32(zs),
                                   jnp.asarray(labels, jnp.int32), _f32(scores), _one_params(p))
    cs = np.asarray(cs, np.float64)
    assert np.all(np.isfinite(np.asarray(ms)))
    for k in range(_T):
        _assert_psd(cs[k], f"after {k + 1} detections (cov_mode={cov_mode})", np.max(np.abs(cov0)))
        _assert_probs(np.asarray(ps)[k], f"after {k + 1} detections")
    if cov_mode in ("normal", "huge"):
        # Full-rank prior and R > 0: strictly positive definite, and information only adds.
        ev = np.linalg.eigvalsh(cs[-1])
        assert ev[0] > 0.0
        assert np.trace(cs[-1]) <= np.trace(cov0) * (1 + 1e-5)
    # Rank-deficient priors stay positive semi-definite and do not gain spurious variance.
    assert np.max(np.linalg.eigvalsh(cs[-1])) <= np.max(np.linalg.eigvalsh(cov0)) * (1 + 1e-4) + 1e-30


@settings(max_examples=40, **_SETTINGS)
@given(seed=st.integers(0, 2**31 - 1), random_params=st.booleans(), det_frac=st.floats(0.0, 1.0),
       p0_mode=st.sampled_from(["as_is", "one_zero", "one_one", "all_one"]))
def test_class_probs_stay_normalised_over_mixed_sequences(seed, random_params, det_frac, p0_mode):
    rng = np.random.RandomState(seed)
    p = ref.random_params(rng) if random_params else ref.default_params()
    if p0_mode == "one_zero":
        p["p0"][rng.randint(L)] = 0.0
    elif p0_mode == "one_one":
        p["p0"][rng.randint(L)] = 1.0
    elif p0_mode == "all_one":
        p["p0"][:] = 1.0
    p = ref.params_f32(p)
    mean = rng.uniform(-3, 3, 3)
    poses, zs, labels, scores = _random_sequence(rng, mean, _T)
    # Put the robots close to the object so that misses are mostly in view (and informative).
    poses[:, :2] = mean[:2] + rng.normal(0, 2.0, (_T, 2))
    is_det = rng.rand(_T) < det_frac
    data = rng.choice([-1, 0, 1], size=(12, 16), p=[0.1, 0.75, 0.15]).astype(np.int8)
    grid = OccupancyGrid.create(data, 0.5, (float(mean[0]) - 4.0, float(mean[1]) - 3.0))
    probs = _random_probs(rng)
    hist = _mixed_sequence_jit(_f32(mean), _f32(_random_spd(rng)), _f32(probs), _f32(poses), _f32(zs),
                               jnp.asarray(labels, jnp.int32), _f32(scores), jnp.asarray(is_det), _one_params(p), grid)
    hist = np.asarray(hist, np.float64)
    for k in range(_T):
        _assert_probs(hist[k], f"after step {k + 1}")
        # A class excluded a priori stays excluded (Bayes multiplies).
        assert np.all(hist[k][probs == 0.0] == 0.0)


def _in_view_pose(rng, obj, dist, cam_half=math.pi / 4 - 0.05):
    """A robot pose at planar distance ``dist`` from ``obj`` looking at it through camera 0 (default params)."""
    ang = rng.uniform(-math.pi, math.pi)
    px, py = obj[0] - dist * math.cos(ang), obj[1] - dist * math.sin(ang)
    yaw = ang - rng.uniform(-cam_half, cam_half)  # bearing = ang - yaw within camera 0's half FoV
    return np.array([px, py, obj[2], yaw])


@settings(max_examples=30, **_SETTINGS)
@given(seed=st.integers(0, 2**31 - 1), label=st.integers(0, L - 1), dist=st.floats(1.0, 3.0))
def test_repeated_true_detections_converge_to_label(seed, label, dist):
    rng = np.random.RandomState(seed)
    p = ref.params_f32(ref.default_params())
    obj = np.array([rng.uniform(-5, 5), rng.uniform(-5, 5), rng.uniform(0, 2)])
    poses, zs, scores = [], [], []
    for _ in range(_T):
        pose = _in_view_pose(rng, obj, dist)
        assert ref.in_fov(p, pose, obj)
        sig = ref.position_sigma(p, pose, obj, label)
        mu = ref.score_mean(p, ref.distance(pose, obj))[label]
        poses.append(pose)
        zs.append(obj + sig * rng.normal(size=3))
        scores.append(np.clip(mu + rng.uniform(-0.05, 0.05), 0.0, 1.0))
    mean0 = obj + rng.normal(0, 0.3, 3)
    ms, cs, ps = _det_sequence_jit(_f32(mean0), _f32(0.25 * np.eye(3)), _f32(np.full(L, 1.0 / L)), _f32(poses),
                                   _f32(zs), jnp.full((_T,), label, jnp.int32), _f32(scores), SensorParams.default())
    ps = np.asarray(ps, np.float64)
    _assert_probs(ps[-1])
    assert ps[-1][label] > 0.9, (label, dist, ps[-1])
    # The position converges towards the object.
    assert np.linalg.norm(np.asarray(ms)[-1] - obj) < np.linalg.norm(mean0 - obj) + 0.5


@settings(max_examples=30, **_SETTINGS)
@given(seed=st.integers(0, 2**31 - 1), dist=st.floats(0.5, 8.0), uniform_prior=st.booleans())
def test_repeated_misses_in_view_raise_other(seed, dist, uniform_prior):
    rng = np.random.RandomState(seed)
    obj = np.array([rng.uniform(-5, 5), rng.uniform(-5, 5), rng.uniform(0, 2)])
    pose = _in_view_pose(rng, obj, dist)
    prior = np.full(L, 1.0 / L) if uniform_prior else rng.dirichlet(np.ones(L) * 2.0)
    hist = np.asarray(_miss_sequence_jit(_f32(obj), _f32(prior), _f32(pose), SensorParams.default()), np.float64)
    other = np.concatenate([[ref.as_f32(prior)[OTHER]], hist[:, OTHER]])
    # With the default model OTHER has the smallest p_d at every distance, so every miss raises it.
    assert np.all(np.diff(other) >= -1e-6), other
    # Per miss, (1 - p_d[OTHER]) / (1 - p_d[c]) >= 1.18 for every c at d in [0.5, 8] (smallest at
    # d = 8 against FE), so 20 misses multiply the odds of OTHER by at least 1.18^20 ~ 27.
    with np.errstate(divide="ignore"):  # p(OTHER) may round to 1 in float32: odds = inf passes
        odds = other / (1.0 - other)
    assert odds[-1] >= 20.0 * odds[0], other
    if uniform_prior:
        assert other[-1] > 0.8, other
    _assert_probs(hist[-1])




@settings(max_examples=40, **_SETTINGS)
@given(seed=st.integers(0, 2**31 - 1),
       dist_mode=st.sampled_from(["zero", "far", "normal"]),
       p0_mode=st.sampled_from(["zero", "one", "as_is", "all_zero"]),
       cov_mode=st.sampled_from(["normal", "tiny", "zero", "rank1", "rank2", "huge"]))
def test_extreme_inputs_give_no_nan(seed, dist_mode, p0_mode, cov_mode):
    rng = np.random.RandomState(seed)
    p = ref.default_params()
    c = rng.randint(L)
    if p0_mode == "zero":
        p["p0"][c] = 0.0
    elif p0_mode == "one":
        p["p0"][c] = 1.0
        p["m0"][c] = 0.0 if dist_mode == "zero" else p["m0"][c]
    elif p0_mode == "all_zero":
        p["p0"][:] = 0.0
    p = ref.params_f32(p)
    mean = ref.as_f32(rng.uniform(-5, 5, 3))
    poses, zs, labels, scores = _random_sequence(rng, mean, _T, dist_mode)
    poses, zs, scores = ref.as_f32(poses), ref.as_f32(zs), ref.as_f32(scores)
    cov0 = ref.as_f32(_cov_of_mode(rng, cov_mode))
    probs = ref.as_f32(_random_probs(rng))
    params = _one_params(p)
    # Single steps against the reference, from the same prior.
    m1, c1, p1 = _det_batch(_f32(np.repeat(mean[None], _T, 0)), _f32(np.repeat(cov0[None], _T, 0)),
                            _f32(np.repeat(probs[None], _T, 0)), _f32(poses), _f32(zs), jnp.asarray(labels, jnp.int32),
                            _f32(scores), jax.tree_util.tree_map(lambda x: jnp.broadcast_to(x, (_T,) + x.shape), params))
    pm = _miss_batch(_f32(np.repeat(mean[None], _T, 0)), _f32(np.repeat(probs[None], _T, 0)), _f32(poses),
                     jax.tree_util.tree_map(lambda x: jnp.broadcast_to(x, (_T,) + x.shape), params))
    for k in range(_T):
        where = f"(dist_mode={dist_mode}, p0_mode={p0_mode}, cov_mode={cov_mode}, step {k})"
        assert np.all(np.isfinite(np.asarray(m1[k]))), where
        _assert_psd(c1[k], where, np.max(np.abs(cov0)))
        _assert_probs(p1[k], where)
        _assert_probs(pm[k], where)
        wm, wc, wp = ref.detection_update(mean, cov0, probs, poses[k], zs[k], labels[k], scores[k], p)
        if dist_mode != "far":  # far: see test_detection_update_detection_term_is_log_space
            assert np.allclose(np.asarray(p1[k]), wp, rtol=1e-4, atol=1e-5), (where, np.asarray(p1[k]), wp)
        r_k = ref.position_covariance(p, poses[k], mean, labels[k])
        if np.linalg.cond(cov0 + r_k) < 100.0:  # ill-conditioned: test_detection_update_ill_conditioned_prior
            assert _cov_close(c1[k], wc, np.max(np.abs(cov0))), (where, np.asarray(c1[k]), wc)
        wpm = ref.miss_update(mean, probs, poses[k], p)
        assert np.allclose(np.asarray(pm[k]), wpm, rtol=_RTOL, atol=_ATOL), (where, np.asarray(pm[k]), wpm)
    # And as a sequence.
    ms, cs, ps = _det_sequence_jit(_f32(mean), _f32(cov0), _f32(probs), _f32(poses), _f32(zs),
                                   jnp.asarray(labels, jnp.int32), _f32(scores), params)
    assert np.all(np.isfinite(np.asarray(ms)))
    for k in range(_T):
        _assert_psd(np.asarray(cs)[k], "", np.max(np.abs(cov0)))
        _assert_probs(np.asarray(ps)[k])
