"""The observation model (DESIGN.md section 4) against the independent float64 reference.

Every library function is evaluated once per test under ``jax.jit(jax.vmap(...))`` over a batch
of random draws (fixed shapes, so it compiles once and is checked for vmap-ability), then compared
draw by draw with ``tests/reference.py``. The reference is fed the float32-rounded inputs, so the
only differences are float32 arithmetic inside the library.

Tolerances:

* ``_RTOL = 1e-5``: float32 has a unit round-off of 6e-8; the longest chains here (norm, atan2,
  wrap, exp of arguments up to ~50) lose at most a few hundred ulps, i.e. ~1e-5 relative.
* ``_ATOL = 1e-5``: for quantities that are (near) zero, relative error is meaningless. Absolute
  float32 errors of O(1)-magnitude intermediates are ~1e-7..1e-6 (e.g. ``beta`` close to 0 comes out
  of ``wrap(bearing - cam_yaw)`` with |bearing| up to ~3 pi, so its absolute error is ~1e-6; a
  Gaussian score density that underflows float32 is 0 vs a tiny float64 value).

Knife edges: draws whose FoV boolean could flip within float32 rounding are masked out (within
``_EDGE_RAD`` of a camera cone limit, within ``_EDGE_M`` of ``max_range``, or -- with a grid -- a
segment within ``_EDGE_M`` of a cell corner or an endpoint within ``_EDGE_M`` of a grid line).
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from sb2g_jax import SensorParams
from sb2g_jax import observation as obs
from sb2g_jax.grid import OccupancyGrid, line_of_sight, segment_free

import reference as ref  # tests/ is on sys.path (rootdir conftest)

_RTOL = 1e-5
_ATOL = 1e-5
_EDGE_RAD = 1e-4
_EDGE_M = 1e-4
_N = 200  # draws per comparison test
L = ref.NUM_CLASSES


# ----------------------------------------------------------------------------- helpers


def _to_sensor_params(plist):
    """Stacks a list of float64 parameter dicts into one batched float32 SensorParams."""
    fields = {k: jnp.asarray(np.stack([np.asarray(p[k]) for p in plist]).astype(np.float32))
              for k in ref.PARAM_FIELDS}
    return SensorParams.default().replace(**fields)


def _stack_grids(grids):
    return jax.tree_util.tree_map(lambda *xs: jnp.stack(xs), *grids)


def _lib_grid(g: ref.Grid):
    return OccupancyGrid.create(g.data.astype(np.int8), g.res, tuple(g.origin))


def _ref_grid_f32(data, res, origin):
    """Reference grid with the float32-rounded resolution/origin the library stores."""
    return ref.Grid(data, float(ref.as_f32(res)), ref.as_f32(origin))


def _random_grid_data(rng, h=12, w=16):
    data = rng.choice([-1, 0, 1], size=(h, w), p=[0.1, 0.72, 0.18])
    # A wall (full row or column) with a one-cell door gap.
    if rng.rand() < 0.5:
        r = rng.randint(h)
        data[r, :] = 1
        data[r, rng.randint(w)] = 0
    else:
        c = rng.randint(w)
        data[:, c] = 1
        data[rng.randint(h), c] = 0
    return data.astype(np.int64)


def _draw_params(rng, n):
    """Half the draws use the DESIGN defaults, half a random valid sensor model."""
    out = []
    for i in range(n):
        p = ref.default_params() if i % 2 == 0 else ref.random_params(rng)
        out.append(ref.params_f32(p))
    return out


def _draw_pose_obj(rng, n, max_dist=12.0):
    poses = np.empty((n, 4))
    objs = np.empty((n, 3))
    for i in range(n):
        pose = np.array([rng.uniform(-5, 5), rng.uniform(-4, 4), rng.uniform(0, 2), rng.uniform(-math.pi, math.pi)])
        ang = rng.uniform(-math.pi, math.pi)
        r = rng.uniform(0.05, max_dist)
        obj = np.array([pose[0] + r * math.cos(ang), pose[1] + r * math.sin(ang), pose[2] + rng.uniform(-1.5, 1.5)])
        poses[i], objs[i] = pose, obj
    return ref.as_f32(poses), ref.as_f32(objs)


def _cone_knife_edge(p, pose, obj):
    d = ref.distance(pose, obj)
    if abs(d - float(p["max_range"])) < _EDGE_M:
        return True
    off = ref.camera_offsets(p, pose, obj)
    return bool(np.any(np.abs(off - np.asarray(p["cam_half_fov"])) < _EDGE_RAD))


def _los_knife_edge(g: ref.Grid, a, b):
    return (ref.min_distance_to_vertices(g, a, b) < _EDGE_M
            or ref.min_distance_to_grid_lines(g, a) < _EDGE_M
            or ref.min_distance_to_grid_lines(g, b) < _EDGE_M)


def _close(got, want, rtol=_RTOL, atol=_ATOL):
    got = np.asarray(got, np.float64)
    want = np.asarray(want, np.float64)
    return np.all(np.isfinite(got)) and np.allclose(got, want, rtol=rtol, atol=atol)


def _assert_batch_close(name, got, want, mask=None, rtol=_RTOL, atol=_ATOL):
    got = np.asarray(got, np.float64)
    want = np.asarray(want, np.float64)
    n = want.shape[0]
    bad = []
    for i in range(n):
        if mask is not None and not mask[i]:
            continue
        if not _close(got[i], want[i], rtol, atol):
            bad.append(i)
    if bad:
        i = bad[0]
        raise AssertionError(f"{name}: {len(bad)}/{n} draws differ; first draw {i}: got {got[i]}, want {want[i]}")


def _vjit(f, in_axes=0):
    return jax.jit(jax.vmap(f, in_axes=in_axes))


@pytest.fixture(scope="module")
def draws():
    """One shared batch of random inputs (float32-rounded) for the no-grid comparisons."""
    rng = np.random.RandomState(1234)
    plist = _draw_params(rng, _N)
    poses, objs = _draw_pose_obj(rng, _N)
    classes = rng.randint(0, L, _N)
    labels = rng.randint(0, L, _N)
    scores = ref.as_f32(rng.uniform(-0.2, 1.2, _N))
    dists = ref.as_f32(rng.uniform(0.0, 15.0, _N))
    edge = np.array([_cone_knife_edge(plist[i], poses[i], objs[i]) for i in range(_N)])
    return dict(plist=plist, params=_to_sensor_params(plist), poses=poses, objs=objs, classes=classes,
                labels=labels, scores=scores, dists=dists, ok=~edge)


@pytest.fixture(scope="module")
def grid_draws():
    """Random inputs with a random occupancy grid per draw (12x16 cells around the robot)."""
    rng = np.random.RandomState(4321)
    plist = _draw_params(rng, _N)
    poses, objs = _draw_pose_obj(rng, _N)
    rgrids = []
    for i in range(_N):
        res = [0.5, 0.37, 0.25][i % 3]
        origin = (rng.uniform(-6, -2), rng.uniform(-5, -1))
        rgrids.append(_ref_grid_f32(_random_grid_data(rng), res, origin))
    classes = rng.randint(0, L, _N)
    ok = np.array([not _cone_knife_edge(plist[i], poses[i], objs[i])
                   and not _los_knife_edge(rgrids[i], poses[i, :2], objs[i, :2]) for i in range(_N)])
    return dict(plist=plist, params=_to_sensor_params(plist), poses=poses, objs=objs, rgrids=rgrids,
                grids=_stack_grids([_lib_grid(g) for g in rgrids]), classes=classes, ok=ok)


# ----------------------------------------------------------------------------- geometry / FoV


def test_geometry_matches_reference(draws):
    geo = _vjit(obs.geometry)(draws["params"], jnp.asarray(draws["poses"], jnp.float32),
                              jnp.asarray(draws["objs"], jnp.float32))
    plist, poses, objs = draws["plist"], draws["poses"], draws["objs"]
    d_ref = np.array([ref.distance(poses[i], objs[i]) for i in range(_N)])
    b_ref = np.array([ref.bearing(poses[i], objs[i]) for i in range(_N)])
    beta_ref = np.array([ref.beta(plist[i], poses[i], objs[i]) for i in range(_N)])
    cone_ref = np.array([ref.in_cone(plist[i], poses[i], objs[i]) for i in range(_N)])
    _assert_batch_close("distance", geo.distance, d_ref)
    # The bearing's representative (wrapped or not) is not fixed by DESIGN: compare modulo 2 pi.
    _assert_batch_close("bearing (mod 2pi)", ref.wrap(np.asarray(geo.bearing, np.float64) - b_ref), np.zeros(_N))
    _assert_batch_close("beta", geo.beta, beta_ref)
    assert np.all(np.asarray(geo.beta) >= 0) and np.all(np.asarray(geo.beta) <= math.pi + 1e-6)
    ok = draws["ok"]
    mism = np.nonzero((np.asarray(geo.in_cone) != cone_ref) & ok)[0]
    assert mism.size == 0, f"in_cone differs on draws {mism.tolist()}"
    # The draws exercise both outcomes (and some out-of-range objects).
    assert 0.2 < cone_ref[ok].mean() < 0.9
    assert np.any(d_ref > 10.0)


def test_geometry_at_zero_distance():
    p = ref.default_params()
    params = SensorParams.default()
    pose = jnp.asarray([1.0, 2.0, 0.5, 0.7], jnp.float32)
    geo = jax.jit(obs.geometry)(params, pose, pose[:3])
    assert float(geo.distance) == 0.0
    assert float(geo.bearing) == 0.0  # DESIGN: bearing 0 at d = 0
    assert abs(float(geo.beta) - ref.beta(p, np.asarray(pose), np.asarray(pose[:3]))) < _ATOL
    assert bool(geo.in_cone)  # default camera 0 looks along the heading, bearing 0 is inside
    for v in jax.tree_util.tree_leaves(geo):
        assert np.all(np.isfinite(np.asarray(v, np.float64)))


def test_in_fov_without_grid(draws):
    got = np.asarray(_vjit(obs.in_fov)(draws["params"], jnp.asarray(draws["poses"], jnp.float32),
                                       jnp.asarray(draws["objs"], jnp.float32)))
    want = np.array([ref.in_fov(draws["plist"][i], draws["poses"][i], draws["objs"][i]) for i in range(_N)])
    mism = np.nonzero((got != want) & draws["ok"])[0]
    assert mism.size == 0, f"in_fov differs on draws {mism.tolist()}"


def test_in_fov_with_grid(grid_draws):
    gd = grid_draws
    got = np.asarray(_vjit(obs.in_fov)(gd["params"], jnp.asarray(gd["poses"], jnp.float32),
                                       jnp.asarray(gd["objs"], jnp.float32), gd["grids"]))
    want = np.array([ref.in_fov(gd["plist"][i], gd["poses"][i], gd["objs"][i], gd["rgrids"][i]) for i in range(_N)])
    cone = np.array([ref.in_cone(gd["plist"][i], gd["poses"][i], gd["objs"][i]) for i in range(_N)])
    mism = np.nonzero((got != want) & gd["ok"])[0]
    assert mism.size == 0, f"in_fov(grid) differs on draws {mism.tolist()}"
    # Some draws are in the cone but occluded, some in the cone and visible.
    assert np.sum(cone & ~want & gd["ok"]) >= 5 and np.sum(want & gd["ok"]) >= 5


# ----------------------------------------------------------------------------- detection probability


def test_detection_probabilities_without_grid(draws):
    args = (draws["params"], jnp.asarray(draws["poses"], jnp.float32), jnp.asarray(draws["objs"], jnp.float32))
    got_all = _vjit(obs.detection_probabilities)(*args)
    got_one = _vjit(obs.detection_probability)(*args, jnp.asarray(draws["classes"], jnp.int32))
    want_all = np.array([ref.detection_probabilities(draws["plist"][i], draws["poses"][i], draws["objs"][i])
                         for i in range(_N)])
    want_one = want_all[np.arange(_N), draws["classes"]]
    assert np.asarray(got_all).shape == (_N, L)
    _assert_batch_close("detection_probabilities", got_all, want_all, draws["ok"])
    _assert_batch_close("detection_probability", got_one, want_one, draws["ok"])
    assert np.all(np.asarray(got_all) >= 0) and np.all(np.asarray(got_all) <= 1)


def test_detection_probabilities_with_grid(grid_draws):
    gd = grid_draws
    args = (gd["params"], jnp.asarray(gd["poses"], jnp.float32), jnp.asarray(gd["objs"], jnp.float32))
    got_all = _vjit(obs.detection_probabilities)(*args, gd["grids"])
    got_one = _vjit(obs.detection_probability)(*args, jnp.asarray(gd["classes"], jnp.int32), gd["grids"])
    want_all = np.array([ref.detection_probabilities(gd["plist"][i], gd["poses"][i], gd["objs"][i], gd["rgrids"][i])
                         for i in range(_N)])
    _assert_batch_close("detection_probabilities(grid)", got_all, want_all, gd["ok"])
    _assert_batch_close("detection_probability(grid)", got_one, want_all[np.arange(_N), gd["classes"]], gd["ok"])


def test_detection_probability_python_int_class():
    """Classes may be Python ints (DESIGN 6)."""
    params = SensorParams.default()
    pose = np.array([0.0, 0.0, 0.0, 0.0])
    obj = np.array([2.0, 0.5, 0.3])
    p = ref.default_params()
    for c in range(L):
        got = float(obs.detection_probability(params, jnp.asarray(pose, jnp.float32), jnp.asarray(obj, jnp.float32), c))
        want = ref.detection_probability(ref.params_f32(p), ref.as_f32(pose), ref.as_f32(obj), c)
        assert _close(got, want), (c, got, want)


# ----------------------------------------------------------------------------- noise model


def test_position_covariance_and_yaw_variance(draws):
    args = (draws["params"], jnp.asarray(draws["poses"], jnp.float32), jnp.asarray(draws["objs"], jnp.float32),
            jnp.asarray(draws["labels"], jnp.int32))
    cov = _vjit(obs.position_covariance)(*args)
    yv = _vjit(obs.yaw_variance)(*args)
    want_cov = np.array([ref.position_covariance(draws["plist"][i], draws["poses"][i], draws["objs"][i],
                                                 draws["labels"][i]) for i in range(_N)])
    want_yv = np.array([ref.yaw_variance(draws["plist"][i], draws["poses"][i], draws["objs"][i],
                                         draws["labels"][i]) for i in range(_N)])
    assert np.asarray(cov).shape == (_N, 3, 3)
    _assert_batch_close("position_covariance", cov, want_cov)
    _assert_batch_close("yaw_variance", yv, want_yv)


def test_class_likelihood(draws):
    got = _vjit(obs.class_likelihood)(draws["params"], jnp.asarray(draws["labels"], jnp.int32))
    want = np.array([ref.class_likelihood(draws["plist"][i], draws["labels"][i]) for i in range(_N)])
    _assert_batch_close("class_likelihood", got, want)


def test_score_mean_and_likelihood(draws):
    got_mean = _vjit(obs.score_mean)(draws["params"], jnp.asarray(draws["dists"], jnp.float32))
    want_mean = np.array([ref.score_mean(draws["plist"][i], draws["dists"][i]) for i in range(_N)])
    _assert_batch_close("score_mean", got_mean, want_mean)
    got_lik = _vjit(obs.score_likelihood)(draws["params"], jnp.asarray(draws["poses"], jnp.float32),
                                          jnp.asarray(draws["objs"], jnp.float32),
                                          jnp.asarray(draws["scores"], jnp.float32))
    want_lik = np.array([ref.score_likelihood(draws["plist"][i], draws["poses"][i], draws["objs"][i],
                                              draws["scores"][i]) for i in range(_N)])
    assert np.asarray(got_lik).shape == (_N, L)
    _assert_batch_close("score_likelihood", got_lik, want_lik)


# ----------------------------------------------------------------------------- grids


def _segment_draws(seed, n):
    rng = np.random.RandomState(seed)
    rgrids, starts, ends = [], [], []
    for i in range(n):
        res = [0.5, 0.5, 0.37][i % 3]
        origin = (rng.uniform(-3, 3), rng.uniform(-3, 3)) if i % 2 else (-2.0, -1.5)
        g = _ref_grid_f32(_random_grid_data(rng), res, origin)
        h, w = g.shape
        lo = g.origin - 0.5
        hi = g.origin + np.array([w, h]) * g.res + 0.5
        a = ref.as_f32(rng.uniform(lo, hi))
        # Mix of short (often free) and long segments.
        if rng.rand() < 0.4:
            b = ref.as_f32(a + rng.normal(0, 1.0, 2))
        else:
            b = ref.as_f32(rng.uniform(lo, hi))
        rgrids.append(g)
        starts.append(a)
        ends.append(b)
    starts, ends = np.array(starts), np.array(ends)
    ok = np.array([not _los_knife_edge(rgrids[i], starts[i], ends[i]) for i in range(n)])
    return rgrids, _stack_grids([_lib_grid(g) for g in rgrids]), starts, ends, ok


def test_line_of_sight_matches_brute_force():
    n = 400
    rgrids, grids, starts, ends, ok = _segment_draws(7, n)
    got = np.asarray(_vjit(line_of_sight)(grids, jnp.asarray(starts, jnp.float32), jnp.asarray(ends, jnp.float32)))
    want = np.array([ref.line_of_sight(rgrids[i], starts[i], ends[i]) for i in range(n)])
    mism = np.nonzero((got != want) & ok)[0]
    assert mism.size == 0, (f"line_of_sight differs on {mism.size} draws, e.g. draw {mism[0]}: "
                            f"start {starts[mism[0]]}, end {ends[mism[0]]}, got {got[mism[0]]}")
    assert ok.mean() > 0.9
    assert 0.15 < want[ok].mean() < 0.85  # both outcomes exercised


def test_segment_free_matches_brute_force():
    n = 400
    rgrids, grids, starts, ends, ok = _segment_draws(11, n)
    got = np.asarray(_vjit(segment_free)(grids, jnp.asarray(starts, jnp.float32), jnp.asarray(ends, jnp.float32)))
    want = np.array([ref.segment_free(rgrids[i], starts[i], ends[i]) for i in range(n)])
    mism = np.nonzero((got != want) & ok)[0]
    assert mism.size == 0, (f"segment_free differs on {mism.size} draws, e.g. draw {mism[0]}: "
                            f"start {starts[mism[0]]}, end {ends[mism[0]]}, got {got[mism[0]]}")
    assert want[ok].sum() >= 20 and (~want[ok]).sum() >= 20


def test_line_of_sight_own_cells_and_unknown():
    """Hand cases: own cells never block, unknown/off-grid never block sight, a wall does."""
    data = np.zeros((4, 8), np.int64)
    data[:, 4] = 1  # wall column x in [2, 2.5)
    data[0, 2] = -1
    g = _lib_grid(ref.Grid(data, 0.5, (0.0, 0.0)))
    los = jax.jit(line_of_sight)
    f = lambda a, b: bool(los(g, jnp.asarray(a, jnp.float32), jnp.asarray(b, jnp.float32)))  # noqa: E731
    assert not f([0.3, 1.1], [3.7, 1.1])  # through the wall
    assert f([0.3, 1.1], [2.2, 1.1])  # object inside the wall cell (extinguisher on the wall)
    assert f([2.3, 1.1], [3.7, 1.1])  # robot in the wall cell
    assert f([0.1, 0.2], [1.9, 0.3])  # through unknown cell (0, 2)
    assert f([-3.0, 1.1], [1.9, 5.0])  # off-grid part does not block


# ----------------------------------------------------------------------------- sampling


def test_sample_detection_statistics():
    """Empirical statistics of sample_detection match the model within 4 standard errors."""
    n = 20000
    p = ref.params_f32(ref.default_params())
    params = SensorParams.default()
    data = np.zeros((12, 16), np.int64)
    data[:, 10] = 1  # wall at x in [1.0, 1.5) with origin (-4, -3)
    rgrid = _ref_grid_f32(data, 0.5, (-4.0, -3.0))
    grid = _lib_grid(rgrid)
    # (pose, object, class): clear view at various ranges / bearings, behind the wall, out of range.
    configs = [
        ([-2.1, 0.1, 0.5, 0.0], [0.2, 0.4, 0.8], 0, True),
        ([-2.1, 0.1, 0.5, 0.3], [-2.6, 2.9, 1.1], 3, True),   # side camera, off-axis
        ([-3.1, -1.1, 0.0, 0.0], [-0.6, -0.3, 0.5], 1, True),
        ([-3.1, -2.1, 0.0, 0.2], [0.1, 1.1, 0.0], 2, True),
        ([-2.1, 0.1, 0.5, 0.0], [3.1, 0.2, 0.5], 0, False),   # behind the wall
        ([-2.1, 0.1, 0.5, 0.0], [8.9, 0.2, 0.5], 1, False),   # out of range (d = 11)
    ]
    poses = ref.as_f32([c[0] for c in configs])
    objs = ref.as_f32([c[1] for c in configs])
    classes = np.array([c[2] for c in configs])
    k = len(configs)
    keys = jax.random.split(jax.random.PRNGKey(0), k * n).reshape(k, n, -1)
    obj_yaw = jnp.float32(2.5)

    def one(key, pose, obj, cls):
        return obs.sample_detection(key, params, pose, obj, obj_yaw, cls, grid)

    f = jax.jit(jax.vmap(jax.vmap(one, in_axes=(0, None, None, None)), in_axes=(0, 0, 0, 0)))
    det = f(keys, jnp.asarray(poses, jnp.float32), jnp.asarray(objs, jnp.float32), jnp.asarray(classes, jnp.int32))
    detected = np.asarray(det.mask)
    pos = np.asarray(det.pos, np.float64)
    yaw = np.asarray(det.yaw, np.float64)
    label = np.asarray(det.label)
    score = np.asarray(det.score, np.float64)
    assert detected.shape == (k, n) and pos.shape == (k, n, 3)
    assert np.all(np.isfinite(pos)) and np.all(np.isfinite(yaw)) and np.all(np.isfinite(score))
    assert np.all((score >= 0.0) & (score <= 1.0))
    assert np.all((label >= 0) & (label < L))

    def within(name, est, want, se, nsig=4.0):
        assert abs(est - want) <= nsig * se + 1e-12, f"{name}: empirical {est:.5f}, model {want:.5f}, SE {se:.5f}"

    for j, (_, _, cls, visible) in enumerate(configs):
        pose, obj = poses[j], objs[j]
        assert ref.in_fov(p, pose, obj, rgrid) == visible  # the configs are what they claim
        pd = ref.detection_probability(p, pose, obj, cls, rgrid)
        rate = detected[j].mean()
        within(f"config {j} detection rate", rate, pd, math.sqrt(max(pd * (1 - pd), 1e-12) / n))
        if not visible:
            assert rate == 0.0
            continue
        m = detected[j]
        nd = int(m.sum())
        row = p["confusion"][cls]
        for lab in range(L):
            q = row[lab]
            freq = float(np.mean(label[j][m] == lab))
            within(f"config {j} label {lab} freq", freq, q, math.sqrt(max(q * (1 - q), 1e-12) / nd))
            sel = m & (label[j] == lab)
            cnt = int(sel.sum())
            if cnt < 200:
                continue
            sig = ref.position_sigma(p, pose, obj, lab)
            resid = (pos[j][sel] - obj[None, :]).ravel()
            within(f"config {j} label {lab} pos mean", resid.mean(), 0.0, sig / math.sqrt(resid.size))
            within(f"config {j} label {lab} pos std", resid.std(), sig, sig / math.sqrt(2 * resid.size))
            sq = ref.yaw_sigma(p, pose, obj, lab)
            yres = ref.wrap(yaw[j][sel] - 2.5)
            within(f"config {j} label {lab} yaw std", yres.std(), sq, sq / math.sqrt(2 * cnt))
        # Score: N(mu_s[true class](d), score_sigma^2) clipped to [0, 1].
        mu = ref.score_mean(p, ref.distance(pose, obj))[cls]
        s = float(p["score_sigma"])
        within(f"config {j} score mean", score[j][m].mean(), ref.clipped_normal_mean(mu, s), s / math.sqrt(nd))
