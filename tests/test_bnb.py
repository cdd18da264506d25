"""Branch and bound (``bnb.search``) against brute force (``bnb.exhaustive_values``), DESIGN.md section 5.

50 random instances (random beliefs, robot poses, grids with walls, a door gap, random blocks and
unknown regions), grouped by (n, T) so each group compiles once and runs as one ``vmap``:
(n, T) = (3, 4) x 17, (5, 3) x 17, (6, 2) x 16. Special cases ride along in the (5, 3) batch.

Tolerances:

* ``_VALUE_RTOL = 2e-5``: search and exhaustive compute J_K of the same sequence with the same
  samples in float32 but through differently fused programs; values are O(1-10) nats.
* ``_RECOMPUTE_ATOL = 1e-6``: the reported value against ``expected_entropy(poses[None])`` jitted
  separately (same arithmetic, different compilation).
* ``_LB_ATOL = 0``: lower bounds must not exceed any completion's value at all; the library
  subtracts its own relative slack (``bnb._LB_SLACK``) for float rounding, so no test slack is given.
"""

from __future__ import annotations


import itertools

import chex
import jax
from hypothesis import given, settings
from hypothesis import strategies as st
import jax.numpy as jnp
import numpy as np
import pytest

from sb2g_jax import SensorParams, bnb, bnb_bounds, bnb_frame, bnb_tree, entropy
from sb2g_jax.config import PlannerConfig
from sb2g_jax.grid import OccupancyGrid

import reference as ref  # tests/ is on sys.path (rootdir conftest)

_VALUE_RTOL = 2e-5
_RECOMPUTE_ATOL = 1e-6
_LB_ATOL = 0.0
_H, _W, _RES = 24, 32, 0.25  # every grid has this shape (one compilation per config)
# These tests run small programs once or twice, so compile time dominates: LLVM optimisation
# level 0 compiles ~4x faster on the 2-core CI machine and runs fast enough at these sizes.
_FAST = {"xla_backend_optimization_level": 0}


def _jit(fn, **kw):
    return jax.jit(fn, compiler_options=_FAST, **kw)

_PARAMS = SensorParams.default()
_GROUPS = ((3, 4, 17), (5, 3, 17), (6, 2, 16))  # (n, T, instances): 50 in all


def _config(n, horizon, **kw):
    # Few random sequences and a mixed selection (2 dives + 6 best-first), so the loop does the work here.
    base = dict(horizon=horizon, num_primitives=n, num_samples=16, node_budget=100_000, expansion_batch=8,
                dive_batch=2, shooting_samples=8, frontier_capacity=512, beam_width=3)
    base.update(kw)
    return PlannerConfig(**base).validate()


def _random_grid(rng):
    data = np.zeros((_H, _W), np.int8)
    data[0, :] = data[-1, :] = data[:, 0] = data[:, -1] = 1
    col = rng.randint(8, 24)
    gap = rng.randint(3, _H - 7)
    data[1:-1, col] = 1
    data[gap:gap + 4, col] = 0  # a door of 1 m
    for _ in range(rng.randint(0, 4)):  # random blocks, occupied or unknown
        r, c = rng.randint(1, _H - 3), rng.randint(1, _W - 3)
        data[r:r + 2, c:c + 2] = rng.choice([1, -1])
    return data


def _free_point(rng, data, lo=(0.6, 0.6), hi=(_W * _RES - 0.6, _H * _RES - 0.6)):
    while True:
        xy = rng.uniform(lo, hi)
        r, c = int(xy[1] / _RES), int(xy[0] / _RES)
        if np.all(data[max(r - 1, 0):r + 2, max(c - 1, 0):c + 2] == 0):
            return xy


def _instances(rng, num):
    grids, means, covs, probs, poses = [], [], [], [], []
    for _ in range(num):
        data = _random_grid(rng)
        start = _free_point(rng, data)
        obj = start + rng.uniform(-3.0, 3.0, 2)
        a = rng.normal(size=(3, 3)) * rng.uniform(0.2, 0.9)
        p = rng.dirichlet(np.ones(4) * rng.uniform(0.3, 2.0))
        grids.append(data)
        means.append([obj[0], obj[1], rng.uniform(0.0, 1.0)])
        covs.append(a @ a.T + 0.05 * np.eye(3))
        probs.append(p)
        poses.append([start[0], start[1], 0.5, rng.uniform(-np.pi, np.pi)])
    return grids, means, covs, probs, poses


def _special_instances(rng):
    """Off-grid start (all steps invalid), boxed-in start, and a wall between robot and object (twice:
    with the wall and with the same layout free)."""
    grids, means, covs, probs, poses = [], [], [], [], []
    cov = np.diag([0.6, 0.6, 0.1])
    prob = np.array([0.5, 0.2, 0.1, 0.2])
    free = np.zeros((_H, _W), np.int8)
    # 1. off the grid
    grids.append(free); means.append([1.0, 1.0, 0.5]); covs.append(cov); probs.append(prob)
    poses.append([-3.0, -2.0, 0.5, 0.0])
    # 2. boxed in: every cell occupied except the robot's own
    boxed = np.ones((_H, _W), np.int8)
    boxed[12, 8] = 0
    grids.append(boxed); means.append([3.5, 3.0, 0.5]); covs.append(cov); probs.append(prob)
    poses.append([8 * _RES + 0.11, 12 * _RES + 0.13, 0.5, 0.0])
    # 3./4. a full-height wall at x in [3.5, 3.75) between robot (x=2.6) and object (x=6.8)
    walled = free.copy()
    walled[:, 14] = 1
    for g in (walled, free):
        grids.append(g); means.append([6.8, 3.0, 0.5]); covs.append(cov); probs.append(prob)
        poses.append([2.6, 3.0, 0.5, 0.0])
    return grids, means, covs, probs, poses


def _stack(grids, means, covs, probs, poses):
    f32 = lambda x: jnp.asarray(np.asarray(x), jnp.float32)  # noqa: E731
    grid = OccupancyGrid(data=jnp.asarray(np.stack(grids), jnp.int8),
                         resolution=jnp.full((len(grids),), _RES, jnp.float32),
                         origin=jnp.zeros((len(grids), 2), jnp.float32))
    return grid, f32(means), f32(covs), f32(probs), f32(poses)


def _batched(fn, config):
    return jax.vmap(lambda m, c, p, r, g, k: fn(m, c, p, r, g, _PARAMS, config, k))


def _prefixes(n, horizon):
    pref, depth = [], []
    for k in range(horizon + 1):
        for pr in itertools.product(range(n), repeat=k):
            pref.append(list(pr) + [0] * (horizon - k))
            depth.append(k)
    return np.array(pref, np.int32), np.array(depth, np.int32)


_RESULTS = {}
_BOUNDS_FNS = {}


def _bounds_fn(n, horizon):
    """Jitted ``(instances..., refs [B, 2, T], params) -> (exhaustive values [B, n^T], bounds [B, 2, P])``:
    every prefix's bound with the supporting lines anchored at each of two reference sequences (one
    compilation per group, shared with the property test; ``params`` is traced, so random sensor models
    reuse it)."""
    if (n, horizon) not in _BOUNDS_FNS:
        config = _config(n, horizon)
        pref, depth = (jnp.asarray(a) for a in _prefixes(n, horizon))

        def one(m, c, p, r, g, k, refs, params):
            _, _, values = bnb.exhaustive_values(m, c, p, r, g, params, config, k)
            lb = lambda pr, d, ref: bnb.node_lower_bound(m, c, p, r, g, params, config, k, pr, d,  # noqa: E731
                                                          reference=ref)
            return values, jax.vmap(lambda ref: jax.vmap(lambda pr, d: lb(pr, d, ref))(pref, depth))(refs)

        _BOUNDS_FNS[(n, horizon)] = _jit(jax.vmap(one, in_axes=(0, 0, 0, 0, 0, 0, 0, None)))
    return _BOUNDS_FNS[(n, horizon)]


def _run_group(n, horizon, num):
    """Runs search, exhaustive and every prefix bound for one (n, T) group; cached per module."""
    if (n, horizon) in _RESULTS:
        return _RESULTS[(n, horizon)]
    rng = np.random.RandomState(100 * n + horizon)
    parts = _instances(rng, num)
    num_special = 0
    if (n, horizon) == (5, 3):
        special = _special_instances(rng)
        parts = tuple(a + b for a, b in zip(parts, special))
        num_special = len(special[0])
    grid, means, covs, probs, poses = _stack(*parts)
    keys = jax.random.split(jax.random.PRNGKey(n * 10 + horizon), means.shape[0])
    config = _config(n, horizon)
    batched = _batched(bnb.search, config)
    chex.clear_trace_counter()
    search = _jit(chex.assert_max_traces(lambda *args: batched(*args), n=1))
    res = search(means, covs, probs, poses, grid, keys)
    res_again = search(means, covs, probs, poses, grid, keys)  # a second call must not retrace
    pref, depth = _prefixes(n, horizon)
    # Anchors: the plan search returned (its loop anchors at its first incumbent, a nearby sequence) and a
    # random sequence.
    refs = jnp.stack([jnp.maximum(res.indices, 0),
                      jnp.asarray(rng.randint(0, n, (means.shape[0], horizon)), jnp.int32)], axis=1)
    values, both = _bounds_fn(n, horizon)(means, covs, probs, poses, grid, keys, refs, _PARAMS)
    bounds, ref_bounds = both[:, 0], both[:, 1]
    key_obs = jax.vmap(lambda k: jax.random.split(k)[1])(keys)
    recompute = _jit(jax.vmap(lambda m, c, p, x, g, k: entropy.expected_entropy(
        m, c, p, x[None], _PARAMS, k, config.num_samples, g)[0]))(means, covs, probs, res.poses, grid, key_obs)
    out = dict(res=jax.tree_util.tree_map(np.asarray, res), again=jax.tree_util.tree_map(np.asarray, res_again),
               values=np.asarray(values), bounds=np.asarray(bounds), ref_bounds=np.asarray(ref_bounds),
               depth=depth, pref=pref,
               recompute=np.asarray(recompute), grids=parts[0], poses=np.asarray(poses), means=means, covs=covs,
               probs=probs, grid=grid, keys=keys, num_random=num, num_special=num_special)
    _RESULTS[(n, horizon)] = out
    return out


@pytest.mark.parametrize("n,horizon,num", _GROUPS)
def test_search_matches_exhaustive(n, horizon, num):
    out = _run_group(n, horizon, num)
    res, values = out["res"], out["values"][:num]
    best = values.min(axis=1)
    assert np.all(np.isfinite(best)), "every random instance has a feasible sequence"
    assert np.all(res.feasible[:num]) and np.all(res.optimal[:num])
    np.testing.assert_allclose(res.value[:num], best, rtol=_VALUE_RTOL)
    np.testing.assert_array_equal(res.lower_bound[:num], res.value[:num])
    # The returned indices name a sequence whose exhaustive value is the reported value.
    flat = np.ravel_multi_index(tuple(res.indices[:num].T), (n,) * horizon)
    np.testing.assert_allclose(values[np.arange(num), flat], res.value[:num], rtol=_VALUE_RTOL)
    # The value is J_K of the returned poses with key_obs, recomputable by anyone.
    np.testing.assert_allclose(out["recompute"][:num], res.value[:num], atol=_RECOMPUTE_ATOL)
    # Same answer on the second (cached) call.
    np.testing.assert_array_equal(out["again"].indices, res.indices)
    # The loop pruned something (nodes_expanded also counts the start: two beams of T * beam_width).
    internal = sum(n ** k for k in range(horizon))
    start = bnb._start_cost(_config(n, horizon))
    assert np.all(res.nodes_expanded[:num] >= 1)
    assert np.mean(res.nodes_expanded[:num]) < internal + start


def _subtree_minima(values, pref, depth, n, horizon):
    """``[B, P]``: the smallest completion value below every prefix (brute force)."""
    values = values.reshape((-1,) + (n,) * horizon)
    return np.array([[np.min(values[i][tuple(pref[j, :depth[j]])]) for j in range(len(depth))]
                     for i in range(values.shape[0])])


@pytest.mark.parametrize("n,horizon,num", _GROUPS)
def test_lower_bounds_below_every_completion(n, horizon, num):
    """Every prefix's bound (anchored at the search's plan, and at a random sequence) is below the best of its
    completions."""
    out = _run_group(n, horizon, num)
    bounds, pref, depth = out["bounds"], out["pref"], out["depth"]
    best = _subtree_minima(out["values"], pref, depth, n, horizon)
    for b in (bounds, out["ref_bounds"]):
        bad = np.argwhere(b > best + _LB_ATOL)
        assert bad.size == 0, [(i, pref[j, :depth[j]], b[i, j], best[i, j]) for i, j in bad[:5]]
    # The bound is not vacuous: below the root, most finite subtrees get within 1 nat of their best.
    finite = np.isfinite(best) & (depth[None, :] >= 1)
    assert np.mean(best[finite] - bounds[finite] < 1.0) > 0.5
    # Bounds are tight where they must be: at the leaves they equal the value up to the slack.
    leaves = depth == horizon
    finite = np.isfinite(out["values"])
    leaf_b = bounds[:, leaves]
    gap = out["values"][finite] - leaf_b[finite]
    assert np.all(gap >= 0) and np.all(gap <= 2 * bnb._LB_SLACK * (1 + np.abs(leaf_b[finite])) + 1e-6)
    assert np.all(np.isinf(leaf_b[~finite]))


@settings(max_examples=4, deadline=None, derandomize=True)
@given(seed=st.integers(0, 2 ** 31 - 1), random_model=st.booleans())
def test_property_no_completion_beats_its_bound(seed, random_model):
    """Hypothesis: random instances (grids, beliefs, poses), random anchors of the supporting lines and, half
    of the time, a random valid sensor model (fields of view, detection curves, noise, confusion): no
    completion of any prefix is better than the prefix's bound. Reuses the (3, 4) group's compilation."""
    n, horizon, num = _GROUPS[0]
    rng = np.random.RandomState(seed % (2 ** 32))
    grid, means, covs, probs, poses = _stack(*_instances(rng, num))
    keys = jax.random.split(jax.random.PRNGKey(seed % 100_003), num)
    refs = jnp.asarray(rng.randint(0, n, (num, 2, horizon)), jnp.int32)
    params = _PARAMS
    if random_model:
        params = SensorParams(**{k: jnp.asarray(v, jnp.float32) for k, v in ref.random_params(rng).items()})
    values, both = (np.asarray(a) for a in _bounds_fn(n, horizon)(means, covs, probs, poses, grid, keys, refs,
                                                                    params))
    pref, depth = _prefixes(n, horizon)
    best = _subtree_minima(values, pref, depth, n, horizon)
    for b in (both[:, 0], both[:, 1]):
        bad = np.argwhere(b > best + _LB_ATOL)
        assert bad.size == 0, [(i, pref[j, :depth[j]], b[i, j], best[i, j]) for i, j in bad[:5]]


def _trial_inputs(rng, trial):
    """A sensor model (the default on even trials, a random one on odd), a covariance factor ``[3, 3]`` and
    400 robot poses ``[400, 4]`` around the target."""
    params = _PARAMS if trial % 2 == 0 else SensorParams(
        **{k: jnp.asarray(v, jnp.float32) for k, v in ref.random_params(rng).items()})
    a = rng.normal(size=(3, 3))
    poses = np.concatenate([rng.uniform(-3, 9, (400, 2)), np.full((400, 1), 0.5),
                            rng.uniform(-np.pi, np.pi, (400, 1))], 1)
    return params, a, poses


def test_bound_tables_hold_at_sampled_poses():
    """The two building blocks of the coupled pose bound, checked directly at 400 random poses per sensor
    model: (1) the precision a sample's outcome adds at a pose never exceeds the bin table's entry for that
    pose's distance; (2) the supporting lines of ``H_pose`` stay below it for every ``A >= 0``; and (3) the
    windowed maximum of the distance chain is the brute-force one."""
    config = _config(4, 3, num_samples=32)
    grid_a = jnp.asarray(np.concatenate([[0.0], np.geomspace(1e-3, 1e5, 60)]), jnp.float32)

    @_jit
    def check(params, key, mean, cov, probs, poses, steps, ref_added):
        prob = bnb_tree.make_problem(mean, cov, probs, poses[0], params, config, key)

        def gained(pose, m):
            tables = entropy.step_tables(mean, pose, params, None)
            added, _ = jax.vmap(entropy.sample_step, in_axes=(0, 0, 0, 0, None))(
                jnp.zeros(32), jnp.zeros((32, 4)), prob.classes, prob.u[:, m], tables)
            b = jnp.floor(jnp.linalg.norm(pose[:3] - mean) / prob.bin_width).astype(jnp.int32)
            num_bins = prob.info_ub.shape[-1]
            return added, jnp.where(b < num_bins, prob.info_ub[:, m - 1, jnp.minimum(b, num_bins - 1)], 0.0)

        added, ub = jax.vmap(gained)(poses, steps)
        ref_added = jnp.where(jnp.arange(ref_added.shape[0]) % 3 == 0, 0.0, ref_added)  # some samples never detected
        tangents = bnb_bounds.supporting_lines(prob, ref_added, params, config, root_added=3.0 * ref_added[::-1])
        h = jax.vmap(lambda x: entropy.pose_entropy_from_information(prob.eig, x))(grid_a)  # [A]
        line = tangents.const[..., None] + tangents.slope[..., None] * grid_a  # [G, K, A]
        return added, ub, line, h

    rng = np.random.RandomState(5)
    detections = 0
    for trial in range(4):
        params, a, poses = _trial_inputs(rng, trial)
        added, ub, line, h = (np.asarray(x) for x in check(
            params, jax.random.PRNGKey(trial), jnp.asarray([3.0, 3.0, rng.uniform(0, 1)], jnp.float32),
            jnp.asarray(a @ a.T + 0.05 * np.eye(3), jnp.float32), jnp.asarray(rng.dirichlet(np.ones(4)), jnp.float32),
            jnp.asarray(poses, jnp.float32), jnp.asarray(rng.randint(1, config.horizon + 1, 400)),
            jnp.asarray(rng.uniform(0, 200, 32), jnp.float32)))
        assert np.all(added <= ub * (1 + 1e-5) + 1e-6)
        assert np.all(line <= h + 1e-4 * (1 + np.abs(h)))
        detections += int(np.sum(added > 0))
    assert detections > 200, "too few detections to test the table"
    for size, half in ((1, 0), (7, 2), (40, 3), (33, 40)):
        v = rng.normal(size=(2, size)).astype(np.float32)
        got = np.asarray(bnb_frame.window_max(jnp.asarray(v), jnp.int32(half)))
        want = np.stack([[v[g, max(0, b - half):b + half + 1].max() for b in range(size)] for g in range(2)])
        np.testing.assert_array_equal(got, want)


def test_frame_gains_and_sight_map_hold_at_sampled_poses():
    """The robot-frame programme and the occlusion map, checked directly: (1) at random poses and steps, the
    weighted precision the samples' outcomes add never exceeds the step-gain table's entry for the pose's
    robot-frame cell (bearing, field of view and off-axis noise included); (2) no point of a cell the sight map
    calls dark (``dist > 0``) sees the belief mean by ``grid.line_of_sight``."""
    from sb2g_jax import bnb_shadow
    from sb2g_jax.grid import line_of_sight

    config = _config(5, 3, num_samples=32)
    rng = np.random.RandomState(11)

    @_jit
    def gains_check(params, key, mean, cov, probs, poses, steps, neg_slope):
        prob = bnb_tree.make_problem(mean, cov, probs, poses[0], params, config, key)
        cell = jnp.float32(config.frame_cell)
        dz = jnp.abs(prob.robot_z - mean[2])
        table = bnb_frame.step_gains(params, neg_slope, prob.frame_can, prob.frame_s0, prob.frame_width,
                                     config.frame_cells, cell, dz, config.frame_angles)  # [G, T, M]

        def one(pose, m):
            tables = entropy.step_tables(mean, pose, params, None)
            added, _ = jax.vmap(entropy.sample_step, in_axes=(0, 0, 0, 0, None))(
                jnp.zeros(32), jnp.zeros((32, 4)), prob.classes, prob.u[:, m], tables)
            i, on = bnb_frame.cell_index(bnb_frame.relative_target(pose, mean), config.frame_cells, cell)
            return neg_slope @ added / 32, table[:, m - 1, i], on

        return jax.vmap(one)(poses, steps)

    hits = 0
    for trial in range(4):
        params, a, poses = _trial_inputs(rng, trial)
        gain, ub, on = (np.asarray(x) for x in gains_check(
            params, jax.random.PRNGKey(trial), jnp.asarray([3.0, 3.0, rng.uniform(0, 1)], jnp.float32),
            jnp.asarray(a @ a.T + 0.05 * np.eye(3), jnp.float32), jnp.asarray(rng.dirichlet(np.ones(4)), jnp.float32),
            jnp.asarray(poses, jnp.float32), jnp.asarray(rng.randint(1, config.horizon + 1, 400)),
            jnp.asarray(rng.uniform(0.01, 2.0, (2, 32)), jnp.float32)))
        assert np.all(gain[on] <= ub[on] * (1 + 1e-5) + 1e-6)
        hits += int(np.sum(on & (gain.max(axis=-1) > 0)))
    assert hits > 100, "too few detections on the frame grid to test it"

    sight_fn = _jit(lambda g, t: bnb_shadow.sight_distance(g, t, jnp.float32(0.3), _PARAMS.max_range, 1024, 24))
    los = _jit(jax.vmap(line_of_sight, in_axes=(None, 0, None)))
    dark_cells = 0
    for trial in range(6):
        data = _random_grid(rng)
        grid = OccupancyGrid.create(data, _RES)
        target = jnp.asarray(rng.uniform((0.0, 0.0), (_W * _RES, _H * _RES)), jnp.float32)
        dist = np.asarray(sight_fn(grid, target).dist)
        rows, cols = np.nonzero(dist > 0)
        dark_cells += rows.size
        pts = np.stack([cols, rows], -1)[:, None, :] + rng.uniform(0, 1, (rows.size, 16, 2))
        seen = np.asarray(los(grid, jnp.asarray(pts.reshape(-1, 2) * _RES, jnp.float32), target))
        assert not np.any(seen), "a dark cell has a point in sight of the target"
    assert dark_cells > 100, "too few dark cells to test the sight map"


@pytest.mark.parametrize("n,horizon,num", _GROUPS)
def test_returned_paths_never_cross_walls(n, horizon, num):
    out = _run_group(n, horizon, num)
    res = out["res"]
    for i in range(len(out["grids"])):
        if not res.feasible[i]:
            continue
        g = ref.Grid(out["grids"][i], _RES, (0.0, 0.0))
        prev = out["poses"][i]
        for k in range(horizon):
            assert ref.segment_free(g, prev[:2].astype(np.float64), res.poses[i, k, :2].astype(np.float64)), (i, k)
            prev = res.poses[i, k]


def test_blocked_and_walled_special_cases():
    n, horizon, num = _GROUPS[1]
    out = _run_group(n, horizon, num)
    res, values = out["res"], out["values"]
    off, boxed, walled, open_ = num, num + 1, num + 2, num + 3
    # Off the grid: every step is invalid; the result says so.
    assert not res.feasible[off] and res.optimal[off]
    assert np.isinf(res.value[off]) and np.isinf(res.lower_bound[off])
    np.testing.assert_array_equal(res.indices[off], bnb.NO_PRIMITIVE)
    np.testing.assert_array_equal(res.poses[off], np.tile(out["poses"][off], (horizon, 1)))
    assert np.all(np.isinf(values[off]))
    # Boxed in: only sequences that stay in the start cell are valid (standing still is one).
    assert res.feasible[boxed] and res.optimal[boxed]
    cell = np.floor(out["poses"][boxed, :2] / _RES)
    assert np.all(np.floor(res.poses[boxed, :, :2] / _RES) == cell)
    assert 0 < np.sum(np.isfinite(values[boxed])) < values.shape[1]
    # Wall between robot and object: without the wall the best plan goes through x = 3.5..3.75 m,
    # with it no returned step does (and the result is still optimal among valid sequences).
    assert np.any(res.poses[open_, :, 0] > 3.5), "the open-space optimum should cross the wall line"
    assert np.all(res.poses[walled, :, 0] < 3.5)
    assert res.optimal[walled] and np.isclose(res.value[walled], np.min(values[walled]), rtol=_VALUE_RTOL)


def test_budget_small_frontier_and_anytime():
    """Cut short by its node budget or its iteration cap (and with a frontier of 8 slots that overflows) the
    search still reports a valid certified gap, and a larger budget never gives a worse plan or a looser gap
    (same key, same tree)."""
    n, horizon, num = _GROUPS[1]
    out = _run_group(n, horizon, num)
    sub = lambda x: jax.tree_util.tree_map(lambda a: a[:num], x)  # noqa: E731
    args = (out["means"][:num], out["covs"][:num], out["probs"][:num], out["poses"][:num], sub(out["grid"]),
            out["keys"][:num])
    best = out["values"][:num].min(axis=1)  # same (n, T, K, limits): same primitives and samples
    small = dict(expansion_batch=2, dive_batch=1, frontier_capacity=8, beam_width=1)
    start = bnb._start_cost(_config(n, horizon, **small))
    cap = 4
    results = {}
    for name, extra, iters in (("tiny", 6, 0), ("capped", 60, cap), ("more", 60, 0)):
        config = _config(n, horizon, node_budget=start + extra, max_iterations=iters, **small)
        res = jax.tree_util.tree_map(np.asarray, _jit(_batched(bnb.search, config))(*args))
        assert np.all(res.lower_bound <= best + _VALUE_RTOL * np.abs(best))  # == value when optimal
        assert np.all(res.value >= best - _VALUE_RTOL * np.abs(best))
        assert np.all(res.lower_bound <= res.value)
        opt = res.optimal
        np.testing.assert_allclose(res.value[opt], best[opt], rtol=_VALUE_RTOL)
        assert np.all(res.nodes_expanded <= config.node_budget + config.expansion_batch - 1)
        # Each iteration expands at most expansion_batch nodes; the start's beams are counted apart.
        assert np.all(res.nodes_expanded - start <= res.iterations * config.expansion_batch)
        assert np.all(res.iterations >= 1)
        results[name] = res
    tiny, capped, more = results["tiny"], results["capped"], results["more"]
    assert np.all(capped.iterations <= cap) and np.any(more.iterations > cap), "the cap should bind somewhere"
    assert np.any(~tiny.optimal), "the tiny budget should leave some instances unproven"

    def never_worse(larger, less, where=True):  # anytime: more budget, never a worse plan or a looser gap
        assert np.all((larger.value <= less.value) | ~where)
        assert np.all((larger.lower_bound >= less.lower_bound - 1e-6) | ~where)

    never_worse(more, tiny)
    never_worse(more, capped)
    never_worse(capped, tiny, tiny.iterations <= cap)  # the capped search ran tiny's iterations first
    # Where the cap does not bind, it changes nothing.
    free = more.iterations <= cap
    for field in ("indices", "value", "lower_bound", "nodes_expanded", "iterations", "optimal"):
        np.testing.assert_array_equal(getattr(capped, field)[free], getattr(more, field)[free])
    assert np.sum(more.optimal) > np.sum(tiny.optimal)


def test_primitives_and_kinematics():
    config = PlannerConfig()
    prims = np.asarray(bnb.motion_primitives(jax.random.PRNGKey(0), config))
    assert prims.shape == (20, 3)
    np.testing.assert_array_equal(prims[0], 0.0)
    assert np.all(prims[:, 0] <= config.max_forward_speed) and np.all(prims[:, 0] >= -config.max_backward_speed)
    assert np.all(np.abs(prims[:, 1]) <= config.max_lateral_speed)
    assert np.all(np.abs(prims[:, 2]) <= config.max_yaw_rate)
    # Exact arc against a fine Euler integration of the body twist.
    pose = np.array([1.0, 2.0, 0.4, 0.7])
    for control in ([0.8, 0.3, 0.9], [0.5, -0.4, 0.0], [-0.3, 0.2, -1.0]):
        x, y, yaw = pose[0], pose[1], pose[3]
        steps = 20000
        h = 1.5 / steps
        for _ in range(steps):
            x += h * (control[0] * np.cos(yaw) - control[1] * np.sin(yaw))
            y += h * (control[0] * np.sin(yaw) + control[1] * np.cos(yaw))
            yaw += h * control[2]
        got = np.asarray(bnb.step_pose(jnp.asarray(pose, jnp.float32), jnp.asarray(control, jnp.float32), 1.5))
        np.testing.assert_allclose(got[:2], [x, y], atol=1e-4)
        assert got[2] == np.float32(pose[2])
        np.testing.assert_allclose(np.cos(got[3] - yaw), 1.0, atol=1e-6)
    seqs = bnb.all_sequences(3, 2)
    np.testing.assert_array_equal(seqs[:4], [[0, 0], [0, 1], [0, 2], [1, 0]])


def test_config_validation():
    PlannerConfig().validate()
    hash(PlannerConfig())  # static argument of jit
    small = PlannerConfig.cpu_small(node_budget=64).validate()
    assert (small.horizon, small.num_primitives, small.num_samples, small.node_budget) == (4, 12, 16, 64)
    for field, bad in (("horizon", 0), ("num_primitives", 2.5), ("dt", -1.0), ("w_pose", -0.1),
                       ("max_lateral_speed", float("nan")), ("include_stop", 1), ("expansion_batch", 0),
                       ("dive_batch", -1), ("shooting_samples", 1.5), ("max_iterations", -1), ("max_iterations", 2.0),
                       ("fill_scale", -0.5), ("fill_scale", float("inf"))):
        with pytest.raises(ValueError, match=f"PlannerConfig.{field}"):
            PlannerConfig(**{field: bad}).validate()
    with pytest.raises(ValueError, match="frontier_capacity"):
        PlannerConfig(frontier_capacity=4, expansion_batch=8).validate()


def test_search_where_plans_only_where_needed():
    """``search_where`` under vmap: the needing elements get exactly their own ``search`` result
    (gathered into sub-batches: 21 instances, fraction 0.25 -> 6 a sub-batch, 2 sub-batches for
    the 9 needing ones), the others ``no_plan``; unbatched it is a cond; nobody needing plans nothing."""
    n, horizon, num = 5, 3, 17
    out = _run_group(n, horizon, num)
    config = _config(n, horizon)
    b = out["means"].shape[0]
    need = jnp.asarray(np.random.RandomState(3).permutation(b) < 9)
    masked = _jit(jax.vmap(lambda nd, m, c, p, r, g, k: bnb.search_where(nd, m, c, p, r, g, _PARAMS, config, k,
                                                                          fraction=0.25)))
    res = jax.tree_util.tree_map(np.asarray, masked(need, out["means"], out["covs"], out["probs"], out["poses"],
                                                    out["grid"], out["keys"]))
    ref_res, nd = out["res"], np.asarray(need)
    np.testing.assert_array_equal(res.indices[nd], ref_res.indices[nd])
    np.testing.assert_allclose(res.value[nd], ref_res.value[nd], rtol=_VALUE_RTOL)
    np.testing.assert_array_equal(res.feasible[nd], ref_res.feasible[nd])
    np.testing.assert_array_equal(res.nodes_expanded[nd], ref_res.nodes_expanded[nd])
    assert np.all(res.indices[~nd] == bnb.NO_PRIMITIVE) and np.all(res.nodes_expanded[~nd] == 0)
    assert np.all(np.isinf(res.value[~nd])) and not np.any(res.feasible[~nd])
    np.testing.assert_array_equal(res.poses[~nd], np.broadcast_to(out["poses"][~nd][:, None], (int((~nd).sum()), horizon, 4)))
    none = masked(jnp.zeros(b, bool), out["means"], out["covs"], out["probs"], out["poses"], out["grid"], out["keys"])
    assert np.all(np.asarray(none.nodes_expanded) == 0)
    # Unbatched: a cond.
    i = int(np.argmax(nd))
    one = _jit(lambda nd1: bnb.search_where(nd1, out["means"][i], out["covs"][i], out["probs"][i], out["poses"][i],
                                            jax.tree_util.tree_map(lambda x: x[i], out["grid"]), _PARAMS, config,
                                            out["keys"][i]))
    np.testing.assert_array_equal(np.asarray(one(True).indices), ref_res.indices[i])
    assert int(one(False).nodes_expanded) == 0
    with pytest.raises(ValueError, match="fraction"):
        bnb.search_where(True, out["means"][i], out["covs"][i], out["probs"][i], out["poses"][i], None, _PARAMS,
                         config, out["keys"][i], fraction=0.0)


def test_select_dives_then_best_first():
    """``_select`` against a sort: the dive slots hold the deepest open nodes (smallest bound among equal
    depths), the others the smallest bounds of the remaining open nodes; never a closed node, never twice."""
    rng = np.random.RandomState(7)
    fn = _jit(bnb._select, static_argnums=(3, 4))
    for trial in range(6):
        cap, batch, dive = 40, 8, [0, 3, 8][trial % 3]
        lb = np.round(rng.normal(size=cap), 1).astype(np.float32)  # ties in the bound too
        depth = rng.randint(0, 5, cap).astype(np.int32)
        active = rng.rand(cap) < [0.1, 0.5, 0.9][trial // 2]
        idx, sel = (np.asarray(a) for a in fn(jnp.asarray(lb), jnp.asarray(active), jnp.asarray(depth), batch, dive))
        open_ = np.flatnonzero(active)
        chosen = idx[sel]
        assert len(set(chosen.tolist())) == len(chosen) and np.all(active[chosen])
        assert len(chosen) == min(batch, len(open_))
        by_depth = sorted(open_, key=lambda i: (-depth[i], lb[i]))
        d = min(dive, len(open_))
        np.testing.assert_array_equal(sorted((-depth[i], lb[i]) for i in idx[:dive][sel[:dive]]),
                                      sorted((-depth[i], lb[i]) for i in by_depth[:d]))
        rest = sorted(set(open_) - set(idx[:dive][sel[:dive]].tolist()), key=lambda i: lb[i])
        np.testing.assert_array_equal(np.sort(lb[idx[dive:][sel[dive:]]]), np.sort(lb[rest[:batch - dive]]))


def test_random_sequences_give_the_start_incumbent():
    """With the loop off (``node_budget`` 1) and one-wide beams without local search, the plan is never worse
    than the best of the ``shooting_samples`` random sequences (scored by brute force from the exhaustive
    table), and on some instance strictly better than the beams alone: the random sequences are used. The (5, 3)
    group with its special instances (a wall between robot and object: where the bound-ranked beam stands in the
    dark); on the (3, 4) group the beams find as much since the tighter class bound and the filled supporting line."""
    n, horizon, _ = _GROUPS[1]
    out = _run_group(n, horizon, _GROUPS[1][2])
    num = out["means"].shape[0]
    sub = lambda x: jax.tree_util.tree_map(lambda a: a[:num], x)  # noqa: E731
    args = (out["means"][:num], out["covs"][:num], out["probs"][:num], out["poses"][:num], sub(out["grid"]),
            out["keys"][:num])
    plans = {}
    for shots in (0, 24):
        config = _config(n, horizon, node_budget=1, beam_width=1, local_search_rounds=0, shooting_samples=shots)
        plans[shots] = jax.tree_util.tree_map(np.asarray, _jit(_batched(bnb.search, config))(*args))
    values = out["values"][:num]
    paths = np.stack([np.asarray(jax.random.randint(bnb._shooting_key(k), (24, horizon), 0, n, jnp.int32))
                      for k in out["keys"][:num]])  # [B, 24, T]: the draws search makes
    shot_best = np.min(np.take_along_axis(values, np.ravel_multi_index(tuple(np.moveaxis(paths, -1, 0)),
                                                                       (n,) * horizon), axis=1), axis=1)
    with_shots, without = plans[24].value, plans[0].value
    tol = _VALUE_RTOL * np.where(np.isfinite(shot_best), np.maximum(np.abs(shot_best), 1.0), 0.0)
    assert np.all(with_shots <= np.minimum(shot_best, without) + tol)
    assert np.any(with_shots < without - 1e-4), "the random sequences should beat a one-wide beam somewhere"


@pytest.mark.parametrize("which", ["cpu_loop", "table_1"])
def test_the_study_memory_estimate_of_a_search_covers_xla_memory_analysis(which):
    """``study_memory.planner_bytes`` (what a study counts per search it runs at once) is at least the
    temporaries XLA's memory analysis gives one search of four vmapped ones, and within 2.5x of them, for
    the closed loop's planners on both backends (the CPU setting and Table I's)."""
    from sb2g_jax import study_memory
    from sb2g_jax.episode_config import CPU_LOOP_PLANNER

    planner = {"cpu_loop": CPU_LOOP_PLANNER, "table_1": PlannerConfig()}[which]
    rng = np.random.RandomState(5)
    grid = OccupancyGrid.create(jnp.asarray(_random_grid(rng)), _RES, (0.0, 0.0))
    b = 4
    args = (jnp.tile(jnp.array([2.0, 2.0, 0.6]), (b, 1)), jnp.tile(0.3 * jnp.eye(3), (b, 1, 1)),
            jnp.full((b, 4), 0.25), jnp.tile(jnp.array([1.0, 1.0, 0.5, 0.0]), (b, 1)),
            jax.random.split(jax.random.PRNGKey(0), b))
    search = jax.vmap(lambda m, c, p, r, k: bnb.search(m, c, p, r, grid, _PARAMS, planner, k).value)
    temp = jax.jit(search).lower(*args).compile().memory_analysis().temp_size_in_bytes / b
    estimate = study_memory.planner_bytes(planner)
    assert temp <= estimate <= 2.5 * temp, (temp / 2**20, estimate / 2**20)


def test_per_sample_class_bound_is_close_to_each_samples_own_best():
    """The per-sample class bound against each sample's smallest class entropy over the node's completions
    (brute force, open space, 1-2 steps left): never above it, and at least 0.45 of it summed over nodes.
    The label range ``[j_lo, j_hi]`` and the in-view miss rule (``bnb_bounds`` docstring, *class part*) raised
    this from 0.33 (labels ``0..j_hi``, every sample able to miss in view) to 0.50 on these 96 nodes."""
    cfg = PlannerConfig(horizon=3, num_primitives=8, num_samples=32, frame_cells=0, shadow_bins=0).validate()
    rng = np.random.RandomState(0)
    seqs = jnp.asarray(list(itertools.product(range(8), repeat=3)), jnp.int32)

    @jax.jit
    def one(mean, cov, probs, robot, key, prefixes, depth):
        prob = bnb_tree.make_problem(mean, cov, probs, robot, _PARAMS, cfg, key)
        tables = bnb_bounds.sample_tables(prob, _PARAMS, cfg)
        leaves = jax.vmap(lambda pa: bnb_tree.prefix_node(prob, robot, probs, pa, 3, None, _PARAMS, cfg))(seqs)
        hc = jax.vmap(entropy.log_categorical_entropy)(leaves.log_w)  # [S, K]
        nodes = jax.vmap(lambda pa: bnb_tree.prefix_node(prob, robot, probs, pa, depth, None, _PARAMS, cfg))(prefixes)
        lbc = jax.vmap(lambda nd: bnb_bounds.per_sample_bounds(prob, tables, nd)[1])(nodes)  # [P, K]
        # [P, S]: the completions of each prefix (its first ``depth`` steps)
        below = jnp.all((seqs[None, :, :] == prefixes[:, None, :]) | (jnp.arange(3) >= depth), axis=-1)
        best = jnp.min(jnp.where(below[..., None], hc[None], jnp.inf), axis=1)  # [P, K]
        return lbc, best

    lbs, bests = [], []
    for i in range(12):
        robot = jnp.asarray([0.0, 0.0, 0.5, rng.uniform(-np.pi, np.pi)], jnp.float32)
        mean = jnp.asarray([*rng.uniform(-3, 3, 2), rng.uniform(0.2, 1.0)], jnp.float32)
        a = rng.normal(size=(3, 3)) * 0.5
        cov = jnp.asarray(a @ a.T + 0.1 * np.eye(3), jnp.float32)
        probs = jnp.asarray(rng.dirichlet(np.ones(4)), jnp.float32)
        for depth in (1, 2):
            prefixes = jnp.asarray(rng.randint(0, 8, (4, 3)), jnp.int32)
            lbc, best = one(mean, cov, probs, robot, jax.random.PRNGKey(i), prefixes, jnp.int32(depth))
            lbs.append(np.asarray(lbc))
            bests.append(np.asarray(best))
    lbs, bests = np.concatenate(lbs), np.concatenate(bests)
    assert np.all(lbs <= bests + 1e-5)
    assert lbs.sum() / bests.sum() >= 0.45, lbs.sum() / bests.sum()


def test_filled_supporting_line_lifts_the_bound_of_a_dark_reference():
    """Anchored at a reference that sees nothing (standing still, the target behind the robot), every sample's
    supporting line is the steepest one (``A0 = 0``); the filled line (``PlannerConfig.fill_scale``) anchors those
    samples at a share of what they can gain from the root. The root's bound rises from -3.22 to -2.56 nats and
    stays below the exhaustive optimum (-1.10)."""
    grid = OccupancyGrid.create(np.zeros((_H, _W), np.int8), _RES, (0.0, 0.0))
    mean, cov = jnp.asarray([5.0, 3.0, 0.5]), jnp.diag(jnp.asarray([0.5, 0.4, 0.1]))
    probs, robot = jnp.asarray([0.4, 0.3, 0.2, 0.1]), jnp.asarray([2.0, 3.0, 0.5, np.pi])
    key, stop = jax.random.PRNGKey(3), jnp.zeros(4, jnp.int32)
    got = {}
    for fill in (0.0, 0.25):
        config = _config(12, 4, fill_scale=fill, frame_cells=0)
        got[fill] = float(_jit(lambda: bnb.node_lower_bound(mean, cov, probs, robot, grid, _PARAMS, config, key, stop, 0,
                                                            reference=stop))())
    _, _, values = _jit(lambda: bnb.exhaustive_values(mean, cov, probs, robot, grid, _PARAMS, config, key))()
    assert got[0.0] <= got[0.25] <= float(jnp.min(values))
    assert got[0.25] >= got[0.0] + 0.5, got
