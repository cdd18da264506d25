"""Grid navigation (sb2g_jax.navigation) against brute-force references.

* ``traversable`` against a NumPy check of every cell against every blocked cell square.
* ``distance_field`` against Dijkstra (NumPy + heapq) with the same rules: 8-connected, diagonal
  ``sqrt(2)``, a step ends in a passable cell, a diagonal needs both cut-past cells passable,
  goals seed 0 even when blocked.
* ``follow`` drives a kinematic robot (``pose += R(yaw) (vx, vy) dt``, ``yaw += wz dt``,
  ``dt = 0.1`` s, inside ``lax.scan``) across the procedural office (``world.office``, floor 0 as
  a fully known map) between random reachable cells; every step's segment must stay in passable
  cells (checked exactly with ``grid.segment_free``).
* ``frontier_goal`` against Dijkstra from the robot cell; ``standoff_goal`` by geometry.

Everything batched runs as ``jax.jit(jax.vmap(...))`` over two robots with different grids.

Tolerances and why:

* ``_FIELD_ATOL = 1e-3`` cells: the field sums up to a few hundred steps of 1 and sqrt(2) in
  float32 in different groupings (a doubling sweep adds 2^j sqrt(2) at once); the rounding is
  ~1e-5 on values of ~200, and the loop stops once improvements fall below 1e-5 relative.
* ``_YAW_TOL = 0.05`` rad: the yaw controller is proportional (gain 2/s, 0.1 s steps), so it
  converges geometrically; 0.05 rad is reached well within the step budget.
"""

from __future__ import annotations

import heapq
import math

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from sb2g_jax import grid as grid_mod
from sb2g_jax import mapping, navigation as nav, world
from sb2g_jax.grid import FREE, OCCUPIED, UNKNOWN, OccupancyGrid, line_of_sight, segment_free

_FIELD_ATOL = 1e-3
_YAW_TOL = 0.05

_RES = 0.25
_ROBOT_CLEARANCE = 0.4  # a robot clearance (m), two cells at 0.25 m
_RADIUS_CELLS = nav.clearance_cells(_ROBOT_CLEARANCE, _RES)
_LIMITS = dict(max_forward=1.0, max_lateral=0.5, max_yaw_rate=1.0)  # sim.SimConfig velocity limits
_DT = 0.1


# ----------------------------------------------------------------------------------------------
# References


def _dijkstra(passable: np.ndarray, goals: np.ndarray) -> np.ndarray:
    h, w = passable.shape
    d = np.full((h, w), np.inf)
    heap = []
    for r, c in np.argwhere(goals):
        d[r, c] = 0.0
        heap.append((0.0, int(r), int(c)))
    heapq.heapify(heap)
    while heap:
        dv, r, c = heapq.heappop(heap)
        if dv > d[r, c]:
            continue
        for dr in (-1, 0, 1):
            for dc in (-1, 0, 1):
                rr, cc = r + dr, c + dc
                if (dr == 0 and dc == 0) or not (0 <= rr < h and 0 <= cc < w) or not passable[rr, cc]:
                    continue
                if dr and dc and not (passable[r, cc] and passable[rr, c]):
                    continue
                nd = dv + (math.sqrt(2.0) if dr and dc else 1.0)
                if nd < d[rr, cc]:
                    d[rr, cc] = nd
                    heapq.heappush(heap, (nd, rr, cc))
    return d


def _traversable_ref(data: np.ndarray, res: float, clearance: float, unknown_is_free: bool) -> np.ndarray:
    h, w = data.shape
    free = (data == FREE) | ((data == UNKNOWN) & unknown_is_free)
    pad = int(math.ceil(clearance / res)) + 2
    blocked = np.pad(~free, pad, constant_values=True)
    br, bc = np.nonzero(blocked)
    br, bc = br - pad, bc - pad  # grid coordinates of blocked cells (off-grid ones too)
    out = np.zeros((h, w), bool)
    for r in range(h):
        for c in range(w):
            if not free[r, c]:
                continue
            cy, cx = r + 0.5, c + 0.5  # centre, in cells
            dy = np.maximum(0.0, np.maximum(br - cy, cy - (br + 1)))
            dx = np.maximum(0.0, np.maximum(bc - cx, cx - (bc + 1)))
            out[r, c] = np.min(res * np.hypot(dx, dy)) >= clearance
    return out


def _cell(grid_np_origin, xy):
    return int(math.floor((xy[1] - grid_np_origin[1]) / _RES)), int(math.floor((xy[0] - grid_np_origin[0]) / _RES))


def _centre(origin, rc):
    return np.array([origin[0] + (rc[1] + 0.5) * _RES, origin[1] + (rc[0] + 0.5) * _RES], np.float32)


@pytest.fixture(scope="module")
def office():
    w = world.office(jax.random.PRNGKey(3))
    grid = w.grid(0)
    passable = np.asarray(nav.traversable(grid, clearance=_ROBOT_CLEARANCE, radius_cells=_RADIUS_CELLS))
    start = _cell(np.asarray(grid.origin), np.asarray(w.start_pose[:2]))
    seed = np.zeros_like(passable)
    seed[start] = True
    reach = np.isfinite(_dijkstra(passable, seed)) & passable
    return grid, passable, reach


# ----------------------------------------------------------------------------------------------
# traversable


@pytest.mark.parametrize("unknown_is_free", [False, True])
def test_traversable_matches_bruteforce(unknown_is_free):
    rng = np.random.default_rng(0)
    fn = jax.jit(lambda g, cl: nav.traversable(g, clearance=cl, radius_cells=3, unknown_is_free=unknown_is_free))
    for trial in range(6):
        data = rng.choice([UNKNOWN, FREE, OCCUPIED], size=(14, 17), p=[0.05, 0.9, 0.05]).astype(np.int8)
        clearance = [0.2, 0.35, 0.4, 0.5, 0.6, 0.25][trial]
        grid = OccupancyGrid.create(data, _RES, (1.0, -2.0))
        got = np.asarray(fn(grid, jnp.float32(clearance)))
        np.testing.assert_array_equal(got, _traversable_ref(data, _RES, clearance, unknown_is_free))


def test_traversable_matches_world_reachability_rule(office):
    grid, passable, _ = office
    ref = _traversable_ref(np.asarray(grid.data), _RES, _ROBOT_CLEARANCE, False)
    np.testing.assert_array_equal(passable, ref)
    assert nav.clearance_cells(0.35, 0.25) == 1 and nav.clearance_cells(0.4, 0.25) == 2


# ----------------------------------------------------------------------------------------------
# distance_field


_field = jax.jit(lambda p, g: nav.distance_field(p, g, max_iters=64))


def test_distance_field_matches_dijkstra_random_grids():
    rng = np.random.default_rng(1)
    for _ in range(12):
        passable = rng.random((20, 26)) < rng.uniform(0.55, 0.9)
        goals = np.zeros_like(passable)
        for _ in range(rng.integers(1, 4)):  # goals anywhere, also inside obstacles
            goals[rng.integers(20), rng.integers(26)] = True
        got = np.asarray(_field(passable, goals))
        ref = _dijkstra(passable, goals)
        np.testing.assert_array_equal(np.isfinite(got), np.isfinite(ref))
        fin = np.isfinite(ref)
        np.testing.assert_allclose(got[fin], ref[fin], atol=_FIELD_ATOL, rtol=0)


def test_distance_field_office_and_no_corner_cutting(office):
    grid, passable, reach = office
    rng = np.random.default_rng(2)
    fn = jax.jit(lambda p, g: nav.distance_field(p, g, max_iters=32))
    for _ in range(2):
        goals = np.zeros_like(passable)
        goals[tuple(np.argwhere(reach)[rng.integers(reach.sum())])] = True
        got, ref = np.asarray(fn(passable, goals)), _dijkstra(passable, goals)
        np.testing.assert_array_equal(np.isfinite(got), np.isfinite(ref))
        np.testing.assert_allclose(got[np.isfinite(ref)], ref[np.isfinite(ref)], atol=_FIELD_ATOL, rtol=0)
    # Two cells touching only at a corner between two blocked cells are not connected.
    p = np.array([[1, 0], [0, 1]], bool)
    g = np.array([[1, 0], [0, 0]], bool)
    np.testing.assert_array_equal(np.asarray(nav.distance_field(p, g, max_iters=4)),
                                  [[0, np.inf], [np.inf, np.inf]])


def test_distance_field_capped_iterations_are_upper_bounds():
    rng = np.random.default_rng(4)
    passable = rng.random((20, 26)) < 0.75
    goals = np.zeros_like(passable)
    goals[3, 4] = True
    ref = _dijkstra(passable, goals)
    got = np.asarray(nav.distance_field(passable, goals, max_iters=1))
    fin = np.isfinite(got)
    assert np.all(got[fin] >= ref[fin] - _FIELD_ATOL)


# ----------------------------------------------------------------------------------------------
# follow


_NUM_STEPS = 700


def _drive(grid, passable, goal_mask, start_pose, goal_yaw):
    field = nav.distance_field(passable, goal_mask, max_iters=32)

    def step(pose, _):
        u = nav.follow(field, passable, grid, pose, lookahead_cells=4, goal_yaw=goal_yaw, dt=_DT, **_LIMITS)
        c, s = jnp.cos(pose[3]), jnp.sin(pose[3])
        xy = pose[:2] + _DT * jnp.stack([c * u[0] - s * u[1], s * u[0] + c * u[1]])
        new = jnp.concatenate([xy, pose[2:3], (pose[3] + _DT * u[2])[None]])
        return new, (new, u)

    final, (poses, controls) = jax.lax.scan(step, start_pose, None, length=_NUM_STEPS)
    return final, poses, controls, field


_drive_batch = jax.jit(jax.vmap(_drive))


def test_follow_crosses_office_without_leaving_traversable_cells(office):
    grid, passable, reach = office
    rng = np.random.default_rng(5)
    cells = np.argwhere(reach)
    origin = np.asarray(grid.origin)
    starts, goals, yaws = [], [], []
    for _ in range(2):
        while True:  # a start and a goal at least 12 m apart along the floor
            a, b = cells[rng.integers(len(cells))], cells[rng.integers(len(cells))]
            seed = np.zeros_like(passable)
            seed[tuple(b)] = True
            if _dijkstra(passable, seed)[tuple(a)] * _RES > 12.0:
                break
        starts.append(np.concatenate([_centre(origin, a), [0.0, rng.uniform(-np.pi, np.pi)]]).astype(np.float32))
        goals.append(seed)
        yaws.append(np.float32(rng.uniform(-np.pi, np.pi)))
    batch = jax.tree_util.tree_map(lambda x: jnp.stack([x, x]), grid)
    final, poses, controls, field = _drive_batch(batch, jnp.stack([passable] * 2), jnp.asarray(np.stack(goals)),
                                                 jnp.asarray(np.stack(starts)), jnp.asarray(yaws))
    blocked_grid = OccupancyGrid(data=jnp.where(passable, FREE, OCCUPIED).astype(jnp.int8),
                                 resolution=grid.resolution, origin=grid.origin)
    ok_segment = jax.jit(jax.vmap(lambda a, b: segment_free(blocked_grid, a, b)))
    for i in range(2):
        chex.assert_tree_all_finite(poses[i])
        path = np.concatenate([starts[i][None, :2], np.asarray(poses[i][:, :2])])
        assert np.all(np.asarray(ok_segment(jnp.asarray(path[:-1]), jnp.asarray(path[1:]))))
        u = np.asarray(controls[i])
        assert np.all(u[:, 0] <= 1.0 + 1e-6) and np.all(np.abs(u[:, 1]) <= 0.5 + 1e-6)
        assert np.all(np.abs(u[:, 2]) <= 1.0 + 1e-6)
        assert bool(nav.at_goal(field[i], grid, final[i], 0.01))
        assert abs((float(final[i, 3]) - yaws[i] + np.pi) % (2 * np.pi) - np.pi) < _YAW_TOL
        # Stopped: the last command is (near) zero.
        assert np.abs(u[-1]).max() < 1e-2


def test_unreachable_goal_gives_inf_field_and_zero_control():
    data = np.zeros((20, 30), np.int8)
    data[:, 14:16] = OCCUPIED  # a wall splitting the floor in two
    grid = OccupancyGrid.create(data, _RES)
    goal = np.zeros((20, 30), bool)
    goal[10, 25] = True
    pose = jnp.array([1.5, 2.5, 0.0, 0.3])

    @jax.jit
    def run(grid, goal, pose):
        passable = nav.traversable(grid, clearance=0.3, radius_cells=1)
        field = nav.distance_field(passable, goal, max_iters=16)
        u = nav.follow(field, passable, grid, pose, lookahead_cells=4, goal_yaw=jnp.float32(1.0), **_LIMITS)
        return field, u, nav.at_goal(field, grid, pose, 10.0)

    field, u, arrived = run(grid, goal, pose)
    assert np.all(np.isinf(np.asarray(field)[:, :14]))
    np.testing.assert_array_equal(np.asarray(u), np.zeros(3))
    assert not bool(arrived)
    # No goal at all: inf everywhere.
    field, u, arrived = run(grid, np.zeros_like(goal), pose)
    assert np.all(np.isinf(np.asarray(field))) and not np.asarray(u).any() and not bool(arrived)


# ----------------------------------------------------------------------------------------------
# frontier_goal


def _partial_map(grid, centre_xy, radius_m):
    """The true grid known only within ``radius_m`` of ``centre_xy`` (unknown elsewhere)."""
    data = np.asarray(grid.data)
    h, w = data.shape
    rr, cc = np.mgrid[:h, :w]
    xy = np.stack([(cc + 0.5) * _RES, (rr + 0.5) * _RES], -1) + np.asarray(grid.origin)
    known = np.linalg.norm(xy - centre_xy, axis=-1) <= radius_m
    return OccupancyGrid(data=jnp.asarray(np.where(known, data, UNKNOWN).astype(np.int8)),
                         resolution=grid.resolution, origin=grid.origin)


def test_frontier_goal_picks_the_geodesically_nearest_frontier(office):
    grid, _, reach = office
    rng = np.random.default_rng(6)
    cells = np.argwhere(reach)
    origin = np.asarray(grid.origin)
    maps, poses = [], []
    for radius in (5.0, 7.0):
        rc = cells[rng.integers(len(cells))]
        xy = _centre(origin, rc)
        maps.append(_partial_map(grid, xy, radius))
        poses.append(np.array([xy[0], xy[1], 0.0, 0.0], np.float32))
    batch = jax.tree_util.tree_map(lambda *x: jnp.stack(x), *maps)

    def one(g, pose):
        passable = nav.traversable(g, clearance=_ROBOT_CLEARANCE, radius_cells=_RADIUS_CELLS)
        frontier = mapping.frontier_cells(g)
        mask, has = nav.frontier_goal(g, pose, passable, frontier, max_iters=64, reach_cells=3, cluster_m=1.0)
        return mask, has, passable, frontier

    masks, has, passables, frontiers = jax.jit(jax.vmap(one))(batch, jnp.asarray(np.stack(poses)))
    for i in range(2):
        passable, frontier, mask = np.asarray(passables[i]), np.asarray(frontiers[i]), np.asarray(masks[i])
        assert bool(has[i]) and mask.any()
        seed = np.zeros_like(passable)
        seed[_cell(origin, poses[i][:2])] = True
        d = _dijkstra(passable, seed)
        near_frontier = np.zeros_like(frontier)
        for r, c in np.argwhere(frontier):
            near_frontier[max(0, r - 3):r + 4, max(0, c - 3):c + 4] = True
        approach = passable & near_frontier
        best = np.min(np.where(approach, d, np.inf))
        assert np.isfinite(best)
        assert np.all(approach[mask]) and np.all(np.isfinite(d[mask]))
        np.testing.assert_allclose(np.min(d[mask]), best, atol=_FIELD_ATOL)
        # The cluster is within 1 m of a nearest approach cell.
        anchors = np.argwhere(approach & (np.abs(d - best) <= _FIELD_ATOL))
        for r, c in np.argwhere(mask):
            assert np.min(np.hypot(anchors[:, 0] - r, anchors[:, 1] - c)) * _RES <= 1.0 + 1e-6


def test_frontier_goal_none_when_fully_known(office):
    grid, passable, _ = office
    pose = jnp.array([5.9, 10.5, 0.0, 0.0])
    mask, has = jax.jit(lambda g, p, q: nav.frontier_goal(g, p, q, mapping.frontier_cells(g), max_iters=8))(
        grid, pose, jnp.asarray(passable))
    assert not bool(has) and not np.asarray(mask).any()


# ----------------------------------------------------------------------------------------------
# standoff_goal


def test_standoff_goal_in_front_and_fallback_ring():
    data = np.zeros((40, 40), np.int8)
    data[:, 0] = OCCUPIED  # wall on the left; objects hang on it facing +x
    data2 = data.copy()
    data2[18:23, 8:10] = OCCUPIED  # a pillar right where the preferred stand-off cell would be
    grids = [OccupancyGrid.create(d, _RES, (-1.0, 2.0)) for d in (data, data2)]
    batch = jax.tree_util.tree_map(lambda *x: jnp.stack(x), *grids)
    target = jnp.array([-1.0 + _RES + 0.025, 2.0 + 20.1 * _RES])  # on the wall face, row 20
    standoff = 2.0

    def one(g):
        passable = nav.traversable(g, clearance=0.3, radius_cells=1)
        return nav.standoff_goal(g, target, jnp.float32(0.0), jnp.float32(standoff), passable=passable,
                                 window_cells=12)

    masks, yaws = jax.jit(jax.vmap(one))(batch)
    origin = np.array([-1.0, 2.0])
    for i, g in enumerate(grids):
        cells = np.argwhere(np.asarray(masks[i]))
        assert len(cells) == 1
        xy = _centre(origin, cells[0])
        rel = xy - np.asarray(target)
        assert abs(np.linalg.norm(rel) - standoff) <= 0.75 * _RES + 1e-6
        assert rel[0] > 0  # in front (facing +x)
        to_obj = -rel
        want = math.atan2(to_obj[1], to_obj[0]) if i == 1 else math.pi
        assert abs((float(yaws[i]) - want + np.pi) % (2 * np.pi) - np.pi) < 1e-4
        if i == 0:
            assert abs(rel[1]) < _RES  # straight in front
        else:
            assert not (18 <= cells[0][0] < 23 and 7 <= cells[0][1] < 11)
            assert bool(jax.jit(line_of_sight)(g, jnp.asarray(xy), target))


def test_standoff_band_takes_the_nearest_allowed_distance_when_the_ring_has_no_allowed_cell():
    """A wall object whose ring (1.5 m) lies where the robot may not stand (here: everything nearer
    than 8 cells to the wall; on ipa_office_stuttgart a pocket behind a gap the body does not fit)
    gets no goal without the band; with it, the allowed cell nearest to the stand-off distance (a
    brute force over the window), in front of the object and seeing it. Where the ring has allowed
    cells the band changes nothing."""
    data = np.zeros((40, 40), np.int8)
    data[:, 0] = OCCUPIED
    g = OccupancyGrid.create(data, _RES, (-1.0, 2.0))
    target = jnp.array([-1.0 + _RES + 0.025, 2.0 + 20.1 * _RES])
    standoff, band = 1.5, 0.6
    far = np.zeros((40, 40), bool)
    far[:, 8:] = True  # the robot may stand only 8 or more cells from the wall
    free = np.asarray(nav.traversable(g, clearance=0.3, radius_cells=1))

    def goal(passable, band_cells):
        return jax.jit(lambda p: nav.standoff_goal(g, target, jnp.float32(0.0), jnp.float32(standoff), passable=p,
                                                   window_cells=12, band_halfwidth_cells=band_cells))(passable)

    none, _ = goal(jnp.asarray(free & far), None)
    assert not np.asarray(none).any()
    mask, yaw = goal(jnp.asarray(free & far), band / _RES)
    cells = np.argwhere(np.asarray(mask))
    assert len(cells) == 1
    origin = np.array([-1.0, 2.0])
    xy = _centre(origin, cells[0])
    rel = xy - np.asarray(target)
    # brute force: every allowed cell of the window (open space: all see the object)
    obj_cell = np.floor((np.asarray(target) - origin) / _RES)[::-1].astype(int)
    best = min(abs(np.linalg.norm(_centre(origin, (r, c)) - np.asarray(target)) - standoff)
               for r in range(obj_cell[0] - 12, obj_cell[0] + 13) for c in range(obj_cell[1] - 12, obj_cell[1] + 13)
               if 0 <= r < 40 and 0 <= c < 40 and free[r, c] and far[r, c])
    assert abs(abs(np.linalg.norm(rel) - standoff) - best) < 1e-5
    assert abs(np.linalg.norm(rel) - standoff) <= band + 1e-6
    assert rel[0] > 0 and abs(rel[1]) < _RES  # straight in front: the angle breaks the tie
    assert abs((float(yaw) - math.atan2(-rel[1], -rel[0]) + np.pi) % (2 * np.pi) - np.pi) < 1e-4
    assert bool(jax.jit(line_of_sight)(g, jnp.asarray(xy), target))
    # a reachable ring: the band is not used
    ring, ring_yaw = goal(jnp.asarray(free), None)
    ring_b, ring_yaw_b = goal(jnp.asarray(free), band / _RES)
    np.testing.assert_array_equal(np.asarray(ring), np.asarray(ring_b))
    assert float(ring_yaw) == float(ring_yaw_b)


def test_standoff_goal_none_when_everything_blocked():
    grid = OccupancyGrid.create(np.ones((20, 20), np.int8), _RES)
    mask, _ = jax.jit(lambda g: nav.standoff_goal(g, jnp.array([2.5, 2.5]), 0.0, 1.5))(grid)
    assert not np.asarray(mask).any()


# ----------------------------------------------------------------------------------------------
# JAX properties


def test_vmap_matches_separate_calls_and_no_retrace():
    rng = np.random.default_rng(7)
    passable = rng.random((2, 20, 26)) < 0.8
    goals = np.zeros_like(passable)
    goals[0, 2, 3] = goals[1, 15, 20] = True
    batched = np.asarray(jax.jit(jax.vmap(lambda p, g: nav.distance_field(p, g, max_iters=64)))(passable, goals))
    for i in range(2):
        np.testing.assert_array_equal(batched[i], np.asarray(_field(passable[i], goals[i])))

    @jax.jit
    @chex.assert_max_traces(n=1)
    def traced(p, g):
        return nav.distance_field(p, g, max_iters=8)

    traced(passable[0], goals[0])
    traced(passable[1], goals[1])


def test_static_argument_errors():
    grid = OccupancyGrid.create(np.zeros((5, 5), np.int8), _RES)
    with pytest.raises(ValueError, match="max_iters"):
        nav.distance_field(jnp.ones((5, 5), bool), jnp.ones((5, 5), bool), max_iters=0)
    with pytest.raises(ValueError, match="radius_cells"):
        jax.jit(lambda g: nav.traversable(g, clearance=0.3))(grid)
    assert np.asarray(nav.traversable(grid, clearance=0.3)).sum() == 9  # concrete: radius computed


def test_dilate_matches_bruteforce():
    rng = np.random.default_rng(3)
    mask = rng.random((13, 17)) < 0.05
    for radius in (0, 1, 3):
        got = np.asarray(nav.dilate(jnp.asarray(mask), radius))
        want = np.zeros_like(mask)
        for r, c in np.argwhere(mask):
            want[max(0, r - radius):r + radius + 1, max(0, c - radius):c + radius + 1] = True
        np.testing.assert_array_equal(got, want)
    with pytest.raises(ValueError, match="radius"):
        nav.dilate(jnp.asarray(mask), -1)


def test_approach_velocity_converges_to_the_point_and_yaw():
    from sb2g_jax import behaviors as beh
    from sb2g_jax import sim

    cfg, params = sim.SimConfig(), beh.BehaviorParams()
    point, yaw_goal = jnp.array([1.3, -0.4]), jnp.float32(2.0)
    pose = jnp.array([0.0, 0.0, 0.4, -0.5])
    for _ in range(100):  # 10 s of ideal kinematics at 10 Hz
        v = beh.approach_velocity(pose, point, yaw_goal, cfg, params)
        assert float(v[0]) <= cfg.max_forward_speed + 1e-6 and float(v[0]) >= -cfg.max_backward_speed - 1e-6
        assert abs(float(v[1])) <= cfg.max_lateral_speed + 1e-6 and abs(float(v[2])) <= cfg.max_yaw_rate + 1e-6
        c, s = jnp.cos(pose[3]), jnp.sin(pose[3])
        dxy = jnp.array([c * v[0] - s * v[1], s * v[0] + c * v[1]]) * cfg.control_dt
        pose = pose.at[:2].add(dxy).at[3].add(v[2] * cfg.control_dt)
    assert float(jnp.linalg.norm(pose[:2] - point)) < 0.02
    assert abs(float(pose[3] - yaw_goal)) < 0.02


def test_follow_walks_while_it_turns_with_turn_threshold_pi():
    """A goal to the robot's side: the default turns in place first (no translation), with
    ``turn_threshold = pi`` the legged robot walks towards it sideways while turning (within the
    lateral limit)."""
    from sb2g_jax.grid import empty_grid
    grid = empty_grid(16, 16, resolution=0.25)
    passable = jnp.ones((16, 16), bool)
    goal = jnp.zeros((16, 16), bool).at[8, 14].set(True)  # +x of the robot
    field = nav.distance_field(passable, goal, max_iters=32)
    pose = jnp.array([1.1, 2.1, 0.0, jnp.pi / 2])  # facing +y: 90 degrees off the direction of travel
    kw = dict(lookahead_cells=4, max_forward=1.0, max_lateral=0.5, max_yaw_rate=1.0, dt=0.1)
    stop = nav.follow(field, passable, grid, pose, **kw)
    walk = nav.follow(field, passable, grid, pose, turn_threshold=math.pi, **kw)
    assert abs(float(stop[0])) < 1e-6 and abs(float(stop[1])) < 1e-6 and float(stop[2]) < 0
    assert float(walk[1]) < -0.1 and abs(float(walk[1])) <= 0.5 + 1e-6  # sideways to the right = world +x
    assert float(walk[2]) == pytest.approx(float(stop[2]))  # and turns as before


def _join_diagonals_reference(passable, allowed):
    """Loop over every 2 x 2 block (float-free NumPy reference of ``join_diagonals``)."""
    p = np.asarray(passable, bool)
    out = p.copy()
    h, w = p.shape
    for r in range(h - 1):
        for c in range(w - 1):
            a, b, d_, e = p[r, c], p[r, c + 1], p[r + 1, c], p[r + 1, c + 1]
            if a and e and not b and not d_:
                cells = [(r, c + 1), (r + 1, c)]
            elif b and d_ and not a and not e:
                cells = [(r, c), (r + 1, c + 1)]
            else:
                continue
            for rr, cc in cells:
                out[rr, cc] |= bool(allowed[rr, cc])
    return out


@pytest.mark.parametrize("seed", range(6))
def test_join_diagonals_matches_the_block_loop(seed):
    rng = np.random.default_rng(seed)
    passable = rng.random((9, 11)) < 0.4
    allowed = rng.random((9, 11)) < 0.7
    got = np.asarray(nav.join_diagonals(jnp.asarray(passable), jnp.asarray(allowed)))
    np.testing.assert_array_equal(got, _join_diagonals_reference(passable, allowed))
    assert np.all(got >= passable) and np.all(got <= (passable | allowed))


def test_a_doorway_that_meets_only_diagonally_is_joined():
    # Evidence (benchmarks/RESULTS.md, "Issue 20 ... session 13"): on aws_small_house sb2g stood in a
    # room whose doorway its map had narrowed to a diagonal chain; every goal outside was unreachable.
    """Two rooms split by a diagonal wall with a doorway (its jambs 3 cells apart on each axis, as
    in that map): with the body's clearance the doorway's passable cells meet only at corners, so
    no path crosses it; joined, the far room is reachable. The wall without the doorway stays
    sealed, and a wall cell is never added."""
    def fields(gap):
        r, c = np.meshgrid(np.arange(16), np.arange(16), indexing="ij")
        g = np.where((r + c == 15) & ~(gap & (r >= 6) & (r < 8)), OCCUPIED, FREE).astype(np.int8)
        grid = OccupancyGrid(data=jnp.asarray(g), resolution=jnp.float32(0.25), origin=jnp.zeros(2))
        passable = nav.traversable(grid, clearance=0.3, radius_cells=1)
        goal = jnp.zeros((16, 16), bool).at[13, 13].set(True)
        joined = nav.join_diagonals(passable, grid.data != OCCUPIED)
        assert not np.any(np.asarray(joined) & (g == OCCUPIED))
        return (float(nav.distance_field(passable, goal, max_iters=48)[2, 2]),
                float(nav.distance_field(joined, goal, max_iters=48)[2, 2]))

    before, after = fields(gap=True)
    assert not np.isfinite(before) and np.isfinite(after)
    assert fields(gap=False) == (np.inf, np.inf)


def _segment_cells_reference(start, end, span):
    """The cells a segment crosses, from the sorted grid-line parameters (NumPy, float64): every
    interval of positive length between consecutive crossings in (0, 1), by its midpoint."""
    start, end = np.asarray(start, np.float64), np.asarray(end, np.float64)
    delta = end - start
    ts = [0.0, 1.0]
    for axis in (0, 1):
        if delta[axis] != 0:
            lines = np.floor(start[axis]) + np.arange(-span, span + 2)
            t = (lines - start[axis]) / delta[axis]
            ts += [x for x in t if 0 < x < 1]
    ts = np.sort(ts)
    if not np.any(delta != 0):
        ts = np.array([0.0, 1.0])
    cells = [np.floor((start + 0.5 * (a + b) * delta)[::-1]).astype(int) for a, b in zip(ts[:-1], ts[1:])
             if b - a > grid_mod.T_EPS]
    return np.array(cells).reshape(-1, 2)


def test_merge_and_segment_cells_match_a_sorted_reference():
    """``grid.merge_ascending`` is the sorted concatenation (ties and clipped ends included), and the cells of
    ``grid.local_segment_cells`` (sort-free) are, in order, those of the float64 sorted-crossings reference."""
    rng = np.random.default_rng(3)
    for _ in range(50):
        a = np.sort(rng.choice([0.0, 0.25, 0.5, 1.0, rng.uniform()], size=7)).astype(np.float32)
        b = np.sort(rng.choice([0.0, 0.25, 0.5, 1.0, rng.uniform()], size=5)).astype(np.float32)
        np.testing.assert_array_equal(np.asarray(grid_mod.merge_ascending(jnp.asarray(a), jnp.asarray(b))),
                                      np.sort(np.concatenate([a, b])))
    span = 6
    fn = jax.jit(jax.vmap(lambda s, e: grid_mod.local_segment_cells(s, e, span)))
    starts = rng.uniform(10, 20, (400, 2)).astype(np.float32)
    ends = starts + rng.uniform(-span, span, (400, 2)).astype(np.float32)
    ends[:20] = starts[:20]  # zero length
    ends[20:40, 0] = starts[20:40, 0]  # along a grid axis
    ends[40:60] = np.floor(starts[40:60]) + rng.integers(-span, span, (20, 2))  # through cell corners
    cells, valid = (np.asarray(x) for x in fn(jnp.asarray(starts), jnp.asarray(ends)))
    for i in range(len(starts)):
        ref = _segment_cells_reference(starts[i], ends[i], span)
        got = cells[i][valid[i]]
        assert got.shape == ref.shape and np.array_equal(got, ref), (i, starts[i], ends[i], got, ref)
