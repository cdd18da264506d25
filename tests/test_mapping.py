"""Occupancy and coverage mapping (sb2g_jax.mapping) on a small synthetic floor.

The true floor is 40 x 40 cells at 0.25 m (10 m x 10 m, origin (-2, 1)): border walls, an interior
wall with a door, and a square pillar. Two robots drive fixed routes; at every pose the reference
caster ``cast_rays`` produces a 90-beam scan (plus Gaussian range noise of a fifth of a cell), ``update_occupancy`` folds it into the robot's map and
``update_coverage`` marks what the cameras see. The whole route is one ``lax.scan``, compiled once
as ``jax.jit(jax.vmap(route))`` over the two robots and once as ``jax.jit(route)`` for one robot
(the vmap-equals-separate-calls check).

Tolerances and why:

* ``_RANGE_ATOL = 1e-4`` m: the reference caster refines a hit to the exact ray/box entry in
  float32; positions are O(10 m), so the error is a few ulps of 10 m (~1e-6), far below 1e-4.
* ``_MIN_AGREEMENT = 0.95``: sampled rays can skip a corner clip or free a wall cell's corner with
  a grazing beam, so a few known cells next to walls may be wrong; everywhere else the map must
  match the truth (DESIGN of the task: >= 95% of the known cells).
* ``_MIN_KNOWN = 0.6``: the routes see most of the floor with a 4 m LIDAR; 0.6 of all cells known
  is a loose lower bound on that.
* Covered cells lie within ``coverage_range + resolution / sqrt(2)`` of the robot: the covering
  sample is within range and the cell centre is at most half a cell diagonal away from it.
"""

from __future__ import annotations

import math

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from sb2g_jax import mapping
from sb2g_jax.config import SensorParams
from sb2g_jax.grid import FREE, OCCUPIED, UNKNOWN, OccupancyGrid, empty_grid

_RANGE_ATOL = 1e-4
_MIN_AGREEMENT = 0.95
_MIN_KNOWN = 0.6

H = W = 40
RES = 0.25
ORIGIN = (-2.0, 1.0)
MAX_RANGE = 4.0
NUM_BEAMS = 90
NUM_STEPS = 64  # max_range / (res / 4)
NUM_SAMPLES = 33  # max_range / (res / 2) + 1
RANGE_NOISE = 0.05  # m, std of the Gaussian LIDAR range noise along the routes
COVERAGE_RANGE = 2.0
NUM_CAM_RAYS = 27  # 2 * (pi / 4) * 2.0 / (res / 2) + 1, rounded up
NUM_CAM_SAMPLES = 17  # coverage_range / (res / 2) + 1
ANGLES = jnp.asarray(np.linspace(-math.pi, math.pi, NUM_BEAMS, endpoint=False), jnp.float32)
CAMERAS = SensorParams.default()


def _true_data() -> np.ndarray:
    d = np.zeros((H, W), np.int8)
    d[0, :] = d[-1, :] = d[:, 0] = d[:, -1] = OCCUPIED
    d[:, 20] = OCCUPIED  # interior wall at x in [3, 3.25)
    d[18:22, 20] = FREE  # door at y in [5.5, 6.5)
    d[8:12, 8:12] = OCCUPIED  # pillar at x in [0, 1), y in [3, 4)
    return d


TRUE = OccupancyGrid.create(_true_data(), RES, ORIGIN)

# (x, y, yaw) of two routes: A starts in the left room and crosses the door; B is the right room first.
_ROUTE_A = [(0.5, 6.0, 0.0), (1.5, 6.5, 0.5), (1.5, 8.5, 1.5), (0.0, 9.0, 3.0), (-1.0, 6.0, -1.5),
            (-1.0, 2.5, -0.5), (1.5, 2.0, 0.0), (2.5, 4.5, 1.0), (3.1, 6.0, 0.0), (4.5, 6.0, 0.0),
            (6.0, 8.0, 1.5), (7.0, 3.0, -1.5)]
_ROUTE_B = [(6.0, 3.0, 2.0), (5.0, 5.0, 1.0), (7.0, 8.5, 3.0), (4.0, 9.5, -2.0), (3.1, 6.0, 3.1),
            (1.5, 6.0, 3.1), (0.0, 8.0, -1.0), (-1.0, 4.0, 0.5), (0.5, 2.0, 0.0), (2.0, 3.0, 1.5),
            (2.0, 9.5, 2.5), (-1.5, 10.0, -1.0)]


def _poses(route):
    return jnp.asarray([(x, y, 0.0, yaw) for x, y, yaw in route], jnp.float32)


def _route(map_state, true_grid, poses, key):
    """Drives ``poses [T, 4]`` with noisy LIDAR ranges (``key`` consumed); returns the final map and
    the per-step (log_odds, coverage, coverage fraction) history."""

    def step(ms, inputs):
        pose, key_noise = inputs
        scan = mapping.cast_rays(true_grid, pose, ANGLES, MAX_RANGE, NUM_STEPS)
        noise = RANGE_NOISE * jax.random.normal(key_noise, scan.ranges.shape)
        scan = scan.replace(ranges=jnp.where(scan.hit, jnp.maximum(scan.ranges + noise, 0.0), scan.ranges))
        ms = mapping.update_occupancy(ms, scan, max_range=MAX_RANGE, num_samples=NUM_SAMPLES)
        ms = mapping.update_coverage(ms, pose, CAMERAS, coverage_range=COVERAGE_RANGE,
                                     num_rays_per_camera=NUM_CAM_RAYS, num_samples=NUM_CAM_SAMPLES)
        return ms, (ms.log_odds, ms.coverage, mapping.coverage_fraction(ms))

    return jax.lax.scan(step, map_state, (poses, jax.random.split(key, poses.shape[0])))


_route_single = jax.jit(chex.assert_max_traces(_route, n=1))
_route_batch = jax.jit(jax.vmap(_route))
_cast_batch = jax.jit(jax.vmap(mapping.cast_rays, in_axes=(None, 0, None, None, None)), static_argnums=4)
_frontier_batch = jax.jit(jax.vmap(mapping.frontier_cells))
# Single-call versions for the small unit tests (jitted: eager op-by-op dispatch is slower on CPU).
_cast = jax.jit(mapping.cast_rays, static_argnums=4)
_update_occupancy = jax.jit(mapping.update_occupancy, static_argnames=("num_samples",))
_update_coverage = jax.jit(mapping.update_coverage,
                           static_argnames=("num_rays_per_camera", "num_samples", "block_unknown"))


def _stack(*trees):
    return jax.tree_util.tree_map(lambda *xs: jnp.stack(xs), *trees)


def _near_wall(truth: np.ndarray) -> np.ndarray:
    """Cells that are occupied or have an occupied 8-neighbour."""
    occ = np.pad(truth == OCCUPIED, 1)
    out = np.zeros_like(truth, bool)
    for dr in (-1, 0, 1):
        for dc in (-1, 0, 1):
            out |= occ[1 + dr:1 + dr + truth.shape[0], 1 + dc:1 + dc + truth.shape[1]]
    return out


def _cell_centres():
    c, r = np.meshgrid(np.arange(W), np.arange(H))
    return np.stack([ORIGIN[0] + (c + 0.5) * RES, ORIGIN[1] + (r + 0.5) * RES], -1)


@pytest.fixture(scope="module")
def batch_run():
    """Both robots' routes under jit(vmap)."""
    maps = _stack(mapping.init_map(H, W, RES, ORIGIN), mapping.init_map_like(TRUE))
    truths = _stack(TRUE, TRUE)
    poses = jnp.stack([_poses(_ROUTE_A), _poses(_ROUTE_B)])
    final, history = _route_batch(maps, truths, poses, jax.random.split(jax.random.PRNGKey(0), 2))
    return final, jax.tree_util.tree_map(np.asarray, history), np.asarray(poses)


# ----------------------------------------------------------------------------- cast_rays


def test_cast_rays_exact_in_a_box_room():
    data = np.zeros((H, W), np.int8)
    data[0, :] = data[-1, :] = data[:, 0] = data[:, -1] = OCCUPIED
    box = OccupancyGrid.create(data, RES, ORIGIN)
    # Interior faces of the border walls.
    xmin, xmax = ORIGIN[0] + RES, ORIGIN[0] + (W - 1) * RES
    ymin, ymax = ORIGIN[1] + RES, ORIGIN[1] + (H - 1) * RES
    poses = jnp.asarray([[3.0, 6.0, 0.0, 0.0], [-1.3, 2.2, 1.0, 0.7], [7.1, 9.6, 0.0, -2.5]], jnp.float32)
    scans = _cast_batch(box, poses, ANGLES, 20.0, 4 * 20 * 4)
    for pose, ranges, hit in zip(np.asarray(poses, np.float64), np.asarray(scans.ranges), np.asarray(scans.hit)):
        world = pose[3] + np.asarray(ANGLES, np.float64)
        dx, dy = np.cos(world), np.sin(world)
        with np.errstate(divide="ignore"):
            tx = np.where(dx > 0, (xmax - pose[0]) / dx, (xmin - pose[0]) / dx)
            ty = np.where(dy > 0, (ymax - pose[1]) / dy, (ymin - pose[1]) / dy)
        expected = np.minimum(np.where(dx == 0, np.inf, tx), np.where(dy == 0, np.inf, ty))
        assert hit.all()
        np.testing.assert_allclose(ranges, expected, atol=_RANGE_ATOL)
    # Out of range: no return, range = max_range.
    short = _cast_batch(box, poses, ANGLES, 0.2, 4 * 20 * 4)
    assert not np.asarray(short.hit).any()
    np.testing.assert_allclose(np.asarray(short.ranges), 0.2)


def _brute_ranges(data, pose, angles, max_range):
    """Float64 exact ranges: the smallest entry parameter over all occupied cells a beam enters."""
    rows, cols = np.nonzero(data == OCCUPIED)
    lo = np.stack([ORIGIN[0] + cols * RES, ORIGIN[1] + rows * RES], -1)  # [N, 2]
    world = pose[3] + angles
    d = np.stack([np.cos(world), np.sin(world)], -1)[:, None, :]  # [B, 1, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        ta, tb = (lo - pose[:2]) / d, (lo + RES - pose[:2]) / d
    inside = (lo <= pose[:2]) & (pose[:2] < lo + RES)  # axis-parallel beams: inside the slab or not
    t_in = np.where(d == 0, np.where(inside, -np.inf, np.inf), np.minimum(ta, tb)).max(-1)
    t_out = np.where(d == 0, np.where(inside, np.inf, -np.inf), np.maximum(ta, tb)).min(-1)
    enters = (t_out - t_in > 1e-3) & (t_out > 0) & (t_in <= max_range)  # [B, N]; grazes < 1 mm skipped
    ranges = np.where(enters, np.maximum(t_in, 0.0), np.inf).min(-1)
    # Beams that graze some cell by less than 1 mm, or end within 1 mm of max_range, are knife edges.
    edge = ((np.abs(t_out - t_in) <= 1e-3) & (t_out > 0) & (t_in <= max_range)).any(-1)
    edge |= np.abs(ranges - max_range) < 1e-3
    return np.where(np.isfinite(ranges), ranges, max_range), np.isfinite(ranges), edge


def test_cast_rays_exact_on_the_floor():
    """Random poses on the true floor: cast_rays is the exact traversal, corner clips included."""
    rng = np.random.default_rng(1)
    truth = np.asarray(TRUE.data)
    free = np.argwhere(truth == FREE)
    cells = free[rng.choice(len(free), 8, replace=False)]
    xy = np.stack([ORIGIN[0] + (cells[:, 1] + rng.uniform(size=8)) * RES,
                   ORIGIN[1] + (cells[:, 0] + rng.uniform(size=8)) * RES], -1)
    poses = np.concatenate([xy, np.zeros((8, 1)), rng.uniform(-math.pi, math.pi, (8, 1))], -1).astype(np.float32)
    scans = _cast_batch(TRUE, jnp.asarray(poses), ANGLES, MAX_RANGE, NUM_STEPS)
    for pose, ranges, hit in zip(poses.astype(np.float64), np.asarray(scans.ranges), np.asarray(scans.hit)):
        expected, expected_hit, edge = _brute_ranges(truth, pose, np.asarray(ANGLES, np.float64), MAX_RANGE)
        assert (~edge).sum() >= 0.9 * len(edge)
        np.testing.assert_array_equal(hit[~edge], expected_hit[~edge])
        np.testing.assert_allclose(ranges[~edge], expected[~edge], atol=_RANGE_ATOL)


def test_cast_rays_off_grid_is_empty():
    open_grid = empty_grid(H, W, RES, ORIGIN)
    scan = _cast(open_grid, jnp.asarray([3.0, 6.0, 0.0, 0.3]), ANGLES, MAX_RANGE * 3, NUM_STEPS * 3)
    assert not np.asarray(scan.hit).any()
    np.testing.assert_allclose(np.asarray(scan.ranges), MAX_RANGE * 3)


# ----------------------------------------------------------------------------- occupancy


def test_route_map_agrees_with_truth(batch_run):
    final, (log_odds, _, _), _ = batch_run
    truth = np.asarray(TRUE.data)
    near_wall = _near_wall(truth)
    for k in range(2):
        built = np.asarray(jax.tree_util.tree_map(lambda x: x[k], mapping.occupancy_grid(final)).data)
        known = built != UNKNOWN
        assert known.mean() >= _MIN_KNOWN, known.mean()
        agreement = (built[known] == truth[known]).mean()
        assert agreement >= _MIN_AGREEMENT, agreement
        # A truly free cell is never marked occupied, except right next to a wall.
        false_occ = (built == OCCUPIED) & (truth == FREE)
        assert not (false_occ & ~near_wall).any(), np.argwhere(false_occ & ~near_wall)
        # Cells on the far side of the pillar from every pose stay unknown or correct (no leaks).
        assert (built[truth == OCCUPIED] != FREE).mean() >= _MIN_AGREEMENT
    chex.assert_tree_all_finite(final.log_odds)
    assert np.all(log_odds >= mapping.L_MIN) and np.all(log_odds <= mapping.L_MAX)


def test_single_scan_changes_each_cell_once():
    ms = mapping.init_map_like(TRUE)
    pose = jnp.asarray([0.5, 6.0, 0.0, 0.0])
    dense = jnp.asarray(np.linspace(-math.pi, math.pi, 720, endpoint=False), jnp.float32)
    scan = _cast(TRUE, pose, dense, MAX_RANGE, NUM_STEPS)
    out = np.asarray(_update_occupancy(ms, scan, max_range=MAX_RANGE, num_samples=NUM_SAMPLES).log_odds)
    assert set(np.unique(out)) <= {np.float32(0.0), np.float32(mapping.L_FREE), np.float32(mapping.L_OCC)}
    assert (out == np.float32(mapping.L_OCC)).any() and (out == np.float32(mapping.L_FREE)).any()


def test_occupied_takes_precedence_and_no_hit_frees_to_max_range():
    grid = empty_grid(8, 8, 1.0, (0.0, 0.0))
    ms = mapping.init_map_like(grid)
    # Beam 0 returns at 2.5 m (cell (0, 3)); beam 1, same direction, has no return (range inf).
    scan = mapping.LidarScan(pose=jnp.asarray([0.5, 0.5, 0.0, 0.0]), angles=jnp.zeros(2),
                             ranges=jnp.asarray([2.5, jnp.inf]), hit=jnp.asarray([True, False]))
    out = np.asarray(_update_occupancy(ms, scan, max_range=6.0, num_samples=13).log_odds)
    expected = np.zeros((8, 8), np.float32)
    expected[0, :7] = mapping.L_FREE  # samples 0 .. 6 m from x = 0.5 reach cell column 6
    expected[0, 3] = mapping.L_OCC
    np.testing.assert_array_equal(out, expected)


def test_log_odds_clipped():
    ms = mapping.init_map_like(TRUE)
    scan = _cast(TRUE, jnp.asarray([0.5, 6.0, 0.0, 0.0]), ANGLES, MAX_RANGE, NUM_STEPS)

    def repeat(ms, _):
        return _update_occupancy(ms, scan, max_range=MAX_RANGE, l_min=-2.0, l_max=3.0,
                                        num_samples=NUM_SAMPLES), None

    out = np.asarray(jax.jit(lambda m: jax.lax.scan(repeat, m, None, length=12)[0])(ms).log_odds)
    assert out.min() == np.float32(-2.0) and out.max() == np.float32(3.0)
    assert np.all((out >= -2.0) & (out <= 3.0))


def test_occupancy_grid_thresholds():
    ms = mapping.init_map(1, 5, RES, ORIGIN).replace(log_odds=jnp.asarray([[-0.4, -0.1, 0.0, 0.45, 0.85]]))
    np.testing.assert_array_equal(np.asarray(mapping.occupancy_grid(ms).data), [[FREE, UNKNOWN, UNKNOWN, UNKNOWN, OCCUPIED]])


# ----------------------------------------------------------------------------- coverage


def test_coverage_free_monotone_within_range(batch_run):
    _, (log_odds, coverage, fraction), poses = batch_run
    centres = _cell_centres()
    truth = np.asarray(TRUE.data)
    for k in range(2):
        previous = np.zeros((H, W), bool)
        for t in range(poses.shape[1]):
            cov = coverage[k, t]
            known = np.asarray(mapping.occupancy_grid(
                mapping.init_map(H, W, RES, ORIGIN).replace(log_odds=jnp.asarray(log_odds[k, t]))).data)
            assert not (previous & ~cov).any(), "coverage shrank"
            new = cov & ~previous
            assert new.any()
            assert np.all(known[new] == FREE), "covered a cell that is not free in the map"
            dist = np.linalg.norm(centres[new] - poses[k, t, :2], axis=-1)
            assert dist.max() <= COVERAGE_RANGE + RES / math.sqrt(2) + 1e-5
            previous = cov
        assert np.all(truth[previous] == FREE)  # at the end every covered cell is truly free here
        assert 0.3 < fraction[k, -1] <= 1.0


def test_coverage_stops_at_walls_with_true_grid():
    ms = mapping.init_map_like(TRUE)
    pose = jnp.asarray([2.5, 3.0, 0.0, 0.0])  # 0.5 m left of the interior wall, facing it
    out = _update_coverage(ms, pose, CAMERAS, coverage_range=COVERAGE_RANGE,
                                  num_rays_per_camera=NUM_CAM_RAYS, num_samples=NUM_CAM_SAMPLES, grid=TRUE)
    cov = np.asarray(out.coverage)
    centres = _cell_centres()
    assert cov.any()
    assert np.all(np.asarray(TRUE.data)[cov] == FREE)
    assert not (cov & (centres[..., 0] > 3.25)).any(), "saw through the interior wall"
    # Explicit camera arrays are the same as SensorParams.
    explicit = _update_coverage(ms, pose, (CAMERAS.cam_yaw, CAMERAS.cam_half_fov),
                                       coverage_range=COVERAGE_RANGE, num_rays_per_camera=NUM_CAM_RAYS,
                                       num_samples=NUM_CAM_SAMPLES, grid=TRUE)
    np.testing.assert_array_equal(np.asarray(explicit.coverage), cov)


def test_unknown_blocks_only_when_asked():
    ms = mapping.init_map_like(TRUE)  # all unknown but the cells set below
    lo = np.zeros((H, W), np.float32)
    lo[5:35, 5:35] = mapping.L_FREE
    lo[15:25, 22] = 0.0  # an unknown stripe right of the robot (x in [3.5, 3.75))
    ms = ms.replace(log_odds=jnp.asarray(lo))
    pose = jnp.asarray([3.0, 6.0, 0.0, 0.0])
    kw = dict(coverage_range=COVERAGE_RANGE, num_rays_per_camera=NUM_CAM_RAYS, num_samples=NUM_CAM_SAMPLES)
    through = np.asarray(_update_coverage(ms, pose, CAMERAS, **kw).coverage)
    blocked = np.asarray(_update_coverage(ms, pose, CAMERAS, block_unknown=True, **kw).coverage)
    beyond = np.zeros((H, W), bool)
    beyond[18:22, 23:] = True  # right behind the stripe, straight ahead
    assert (through & beyond).any() and not (blocked & beyond).any()
    assert not (blocked & ~through).any()
    assert np.all(lo[through] < 0)


def test_coverage_fraction_empty_map_is_zero():
    assert float(mapping.coverage_fraction(mapping.init_map(4, 4))) == 0.0


# ----------------------------------------------------------------------------- frontiers


def _frontier_brute(data: np.ndarray) -> np.ndarray:
    h, w = data.shape
    out = np.zeros((h, w), bool)
    for r in range(h):
        for c in range(w):
            if data[r, c] != FREE:
                continue
            for dr, dc in ((1, 0), (-1, 0), (0, 1), (0, -1)):
                rr, cc = r + dr, c + dc
                if 0 <= rr < h and 0 <= cc < w and data[rr, cc] == UNKNOWN:
                    out[r, c] = True
    return out


def test_frontier_cells_match_brute_force(batch_run):
    rng = np.random.default_rng(0)
    data = rng.choice(np.array([UNKNOWN, FREE, OCCUPIED], np.int8), size=(6, H, W), p=[0.3, 0.5, 0.2])
    grids = _stack(*[OccupancyGrid.create(d, RES, ORIGIN) for d in data])
    got = np.asarray(_frontier_batch(grids))
    for d, g in zip(data, got):
        np.testing.assert_array_equal(g, _frontier_brute(d))
    # On the maps built along the routes (after the first scan, when much is still unknown).
    _, (log_odds, _, _), _ = batch_run
    built = mapping.occupancy_grid(_stack(*[mapping.init_map(H, W, RES, ORIGIN).replace(
        log_odds=jnp.asarray(log_odds[k, 0])) for k in range(2)]))
    got = np.asarray(_frontier_batch(built))
    assert got.any()
    for k in range(2):
        np.testing.assert_array_equal(got[k], _frontier_brute(np.asarray(built.data[k])))


# ----------------------------------------------------------------------------- JAX properties


def test_vmap_equals_separate_calls_and_no_retrace(batch_run):
    final, (log_odds, coverage, fraction), _ = batch_run
    for k, route in enumerate((_ROUTE_A, _ROUTE_B)):
        key = jax.random.split(jax.random.PRNGKey(0), 2)[k]
        single, (lo_k, cov_k, frac_k) = _route_single(mapping.init_map_like(TRUE), TRUE, _poses(route), key)
        np.testing.assert_allclose(np.asarray(lo_k), log_odds[k], atol=1e-6)
        np.testing.assert_array_equal(np.asarray(cov_k), coverage[k])
        np.testing.assert_allclose(np.asarray(frac_k), fraction[k], atol=1e-6)
        np.testing.assert_array_equal(np.asarray(single.coverage), np.asarray(final.coverage[k]))
    chex.assert_tree_all_finite((final.log_odds, fraction))


def test_static_argument_validation():
    with pytest.raises(ValueError, match="num_samples"):
        _update_occupancy(mapping.init_map(4, 4), mapping.LidarScan(
            pose=jnp.zeros(4), angles=jnp.zeros(1), ranges=jnp.ones(1), hit=jnp.ones(1, bool)),
            max_range=1.0, num_samples=1)
    with pytest.raises(ValueError, match="height and width"):
        mapping.init_map(0, 4)


def _informative_reference(data: np.ndarray, min_cells: int, window: int) -> np.ndarray:
    """Loops over cells: the rule of ``mapping.informative_frontier`` written out directly."""
    h, w = data.shape

    def at(r, c):
        return data[r, c] if 0 <= r < h and 0 <= c < w else None

    def open_unknown(r, c):
        if at(r, c) != UNKNOWN:
            return False
        return not any(at(r + dr, c + dc) == OCCUPIED for dr in (-1, 0, 1) for dc in (-1, 0, 1))

    cand = np.zeros((h, w), bool)
    for r in range(h):
        for c in range(w):
            cand[r, c] = data[r, c] == FREE and any(open_unknown(r + dr, c + dc)
                                                    for dr, dc in ((1, 0), (-1, 0), (0, 1), (0, -1)))
    out = np.zeros((h, w), bool)
    for r in range(h):
        for c in range(w):
            win = cand[max(0, r - window):r + window + 1, max(0, c - window):c + window + 1]
            out[r, c] = cand[r, c] and win.sum() >= min_cells
    return out


@pytest.mark.parametrize("seed", range(4))
def test_informative_frontier_matches_loop_reference(seed):
    rng = np.random.default_rng(seed)
    data = rng.choice(np.array([UNKNOWN, FREE, OCCUPIED], np.int8), size=(17, 23), p=[0.3, 0.55, 0.15])
    grid = OccupancyGrid(data=jnp.asarray(data), resolution=jnp.float32(0.25), origin=jnp.zeros(2))
    for min_cells, window in ((1, 1), (4, 2), (6, 2)):
        got = np.asarray(mapping.informative_frontier(grid, min_cells=min_cells, window=window))
        np.testing.assert_array_equal(got, _informative_reference(data, min_cells, window))


def test_informative_frontier_ignores_gaps_in_a_wall_line():
    # A corridor (free) along a wall line with unknown gaps, unknown space behind the wall: the
    # gap cells touch wall cells, so the corridor next to them is not an exploration target; an
    # open doorway onto a wide unknown room is.
    data = np.full((12, 30), UNKNOWN, np.int8)
    data[:4, :] = FREE  # corridor, rows 0-3
    data[4, :] = OCCUPIED  # wall line
    data[4, 5] = UNKNOWN  # LIDAR gaps in the wall
    data[4, 12] = UNKNOWN
    data[4, 20:25] = FREE  # a doorway, open onto the unknown room (rows 5-11)
    grid = OccupancyGrid(data=jnp.asarray(data), resolution=jnp.float32(0.25), origin=jnp.zeros(2))
    got = np.asarray(mapping.informative_frontier(grid, min_cells=3))
    assert not got[3, 5] and not got[3, 12], "wall gaps are not frontiers"
    assert got[4, 21:24].all(), "the doorway is"
    assert np.asarray(mapping.frontier_cells(grid))[3, 5], "(the plain frontier does count the gap)"
    with pytest.raises(ValueError, match="min_cells"):
        mapping.informative_frontier(grid, min_cells=0)
