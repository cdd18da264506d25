"""The robot's own stages (``sb2g_jax.agent``): the arrival end of a staircase marked traversed,
odometry drift grown into the belief, rejected slots reopened."""

import jax
import jax.numpy as jnp
import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from sb2g_jax import agent
from sb2g_jax import belief as bel
from sb2g_jax.config import DOOR, FIRE_EXTINGUISHER, INSPECTED, REJECTED, STAIRS, TO_INSPECT, TransitionThresholds

from belief_slots import N, slots  # tests/ is on sys.path (rootdir conftest)


def test_arrival_marks_the_staircase_end_the_robot_came_by():
    """After a traversal, a stair slot at the arrival pose is inspected; with none, one is opened."""
    from sb2g_jax.config import STAIRS
    pose = jnp.array([3.0, 2.0, 5.4, 0.5])
    o = bel.init_objects(4)
    stair = jnp.array([0.0, 0.0, 1.0, 0.0])
    o_near = o.replace(active=o.active.at[:2].set(True), floor=o.floor.at[:2].set(1),
                       mean=o.mean.at[0].set(jnp.array([3.5, 2.5, 5.0])).at[1].set(jnp.array([9.0, 2.0, 5.0])),
                       class_probs=o.class_probs.at[0].set(stair).at[1].set(stair))
    out = agent.mark_arrival(o_near, pose, 1, 2.0, 5.0)
    assert int(out.status[0]) == INSPECTED and int(out.status[1]) == 0  # the far staircase stays to do
    assert int(out.active.sum()) == 2  # nothing opened
    out = agent.mark_arrival(o, pose, 1, 2.0, 5.0)
    assert bool(out.active[0]) and int(out.status[0]) == INSPECTED and int(out.floor[0]) == 1
    np.testing.assert_allclose(np.asarray(out.mean[0]), [3.0, 2.0, 5.0])
    assert float(out.class_probs[0, STAIRS]) > 0.9 and abs(float(out.class_probs[0].sum()) - 1) < 1e-6
    np.testing.assert_allclose(float(jnp.cos(out.yaw[0] - (0.5 + np.pi))), 1.0, atol=1e-6)
    assert int(out.active.sum()) == 1


def test_drift_growth_is_larger_far_from_the_robot_and_keeps_covariances_spd():
    """Odometry drift grows object covariances by ``q_xy + d^2 q_yaw`` (planar, isotropic)."""
    o = bel.init_objects(4)
    means = jnp.array([[1.0, 0.0, 0.5], [0.0, 8.0, 0.5], [3.0, 4.0, 0.5], [9.0, 9.0, 0.5]])
    o = o.replace(active=jnp.array([True, True, True, False]), mean=means, cov=jnp.broadcast_to(0.01 * jnp.eye(3), (4, 3, 3)))
    d_cov = jnp.diag(jnp.array([2e-3, 4e-3, 0.0, 1e-4]))
    out = agent.drift_growth(o, jnp.zeros(4), d_cov)
    d2 = np.array([1.0, 64.0, 25.0])
    expect = 3e-3 + d2 * 1e-4
    np.testing.assert_allclose(np.asarray(out.cov[:3, 0, 0]) - 0.01, expect, rtol=1e-5)
    np.testing.assert_allclose(np.asarray(out.cov[:3, 1, 1]) - 0.01, expect, rtol=1e-5)
    np.testing.assert_allclose(np.asarray(out.cov[:, 2, 2]), 0.01)  # the height does not drift
    np.testing.assert_allclose(np.asarray(out.cov[3]), 0.01 * np.eye(3))  # free slots untouched
    np.testing.assert_allclose(np.asarray(out.yaw_var - o.yaw_var), [1e-4, 1e-4, 1e-4, 0.0], rtol=1e-3, atol=1e-9)
    assert np.all(np.linalg.eigvalsh(np.asarray(out.cov)) > 0)


def test_rejection_is_per_class_and_bounded():
    th = TransitionThresholds.default()
    st_probs = lambda p: jnp.array([0.0, 0.0, p, 1.0 - p])  # noqa: E731
    before = slots([((2.0, 2.0), STAIRS, 0.75, 0, 4, TO_INSPECT), ((6.0, 2.0), DOOR, 0.8, 0, 4, REJECTED)])
    # The stair search gives slot 0 up (B^a as a staircase).
    after = before.replace(status=before.status.at[0].set(REJECTED))
    rej0 = jnp.zeros((N, 4), jnp.int32)
    o1, rej1 = agent.reopen_rejected(after, before, rej0, jnp.int32(STAIRS), th)
    assert int(rej1[0, STAIRS]) == 1 and int(jnp.sum(rej1)) == 1
    assert int(o1.status[0]) == REJECTED
    # Slot 1 was rejected as no class (never by a behaviour): its door belief reopens it.
    assert int(o1.status[1]) == TO_INSPECT
    # Believed a staircase at 0.75 again: not enough for a class it was rejected as (needs > 0.9).
    o2 = o1.replace(class_probs=o1.class_probs.at[0].set(st_probs(0.75)))
    o2, rej2 = agent.reopen_rejected(o2, o2, rej1, jnp.int32(-1), th)
    assert int(o2.status[0]) == REJECTED and bool(jnp.all(rej2 == rej1))
    # The detections show slot 0 is an extinguisher: another class's candidate at 0.85 > 0.7.
    o3 = o2.replace(class_probs=o2.class_probs.at[0].set(jnp.array([0.85, 0.05, 0.05, 0.05])))
    o4, rej4 = agent.reopen_rejected(o3, o3, rej2, jnp.int32(-1), th)
    assert int(o4.status[0]) == TO_INSPECT
    # Given up as an extinguisher too, then certain of it (0.95 > 0.9): reopened once more.
    o5 = o4.replace(status=o4.status.at[0].set(REJECTED))
    o6, rej6 = agent.reopen_rejected(o5, o4, rej4, jnp.int32(FIRE_EXTINGUISHER), th)
    assert int(rej6[0, STAIRS]) == 1 and int(rej6[0, FIRE_EXTINGUISHER]) == 1 and int(o6.status[0]) == REJECTED
    o7 = o6.replace(class_probs=o6.class_probs.at[0].set(jnp.array([0.95, 0.0, 0.0, 0.05])))
    o7, rej7 = agent.reopen_rejected(o7, o7, rej6, jnp.int32(-1), th)
    assert int(o7.status[0]) == TO_INSPECT
    # The second rejection as an extinguisher is final (max_rejections = 2), however certain.
    o8 = o7.replace(status=o7.status.at[0].set(REJECTED), class_probs=o7.class_probs.at[0].set(
        jnp.array([0.999, 0.0, 0.0, 0.001])))
    o9, rej9 = agent.reopen_rejected(o8, o7, rej7, jnp.int32(FIRE_EXTINGUISHER), th)
    assert int(rej9[0, FIRE_EXTINGUISHER]) == 2
    o10, _ = agent.reopen_rejected(o9, o9, rej9, jnp.int32(-1), th)
    assert int(o10.status[0]) == REJECTED
    # Clutter (most probably OTHER) is never reopened.
    o11 = o10.replace(class_probs=o10.class_probs.at[0].set(jnp.array([0.02, 0.02, 0.02, 0.94])))
    o12, _ = agent.reopen_rejected(o11, o11, jnp.zeros((N, 4), jnp.int32), jnp.int32(-1), th)
    assert int(o12.status[0]) == REJECTED


def test_trail_cells_are_the_cells_whose_centre_is_within_the_radius():
    """``mapping.trail_cells`` against brute force over a grid (float64 NumPy), points anywhere in a cell."""
    from hypothesis import given, settings, strategies as hs

    from sb2g_jax import mapping

    res, origin, h, w = 0.25, np.array([-1.0, 2.0]), 12, 10
    rr, cc = np.meshgrid(np.arange(h), np.arange(w), indexing="ij")
    centres = np.stack([origin[0] + (cc + 0.5) * res, origin[1] + (rr + 0.5) * res], -1)

    @settings(max_examples=40, deadline=None)
    @given(hs.floats(-1.2, 1.7), hs.floats(1.8, 5.2), hs.floats(0.0, 0.29))
    def check(x, y, radius):
        rows, cols, inside = mapping.trail_cells(jnp.array([x, y]), res, jnp.asarray(origin), radius, window=2)
        got = np.zeros((h, w), bool)
        for r, c, i in zip(np.asarray(rows), np.asarray(cols), np.asarray(inside)):
            if i and r < h and c < w:
                got[r, c] = True
        d = np.hypot(centres[..., 0] - x, centres[..., 1] - y)
        want = d <= radius
        # Float32 rounding may flip a centre lying on the circle.
        assert np.all((got == want) | (np.abs(d - radius) < 1e-5))

    check()


def _gap_maps(trail_cols=()):
    """One floor of 0.25 m cells: two rooms joined by a passage two cells high (0.5 m: narrower
    than the body's 0.6 m in the map, as LIDAR returns make a doorway), the robot in the west room;
    the trail along row 6 through the passage where ``trail_cols`` says."""
    from sb2g_jax import mapping

    h, w = 13, 24
    lo = np.full((h, w), mapping.L_MIN, np.float32)
    lo[[0, -1], :] = lo[:, [0, -1]] = mapping.L_MAX
    lo[:, 11:13] = mapping.L_MAX  # the wall between the rooms
    lo[5:7, 11:13] = mapping.L_MIN  # the passage: rows 5 and 6
    trail = np.zeros((h, w), bool)
    trail[6, list(trail_cols)] = True
    m = mapping.init_map(h, w, 0.25).replace(log_odds=jnp.asarray(lo), trail=jnp.asarray(trail))
    return jax.tree.map(lambda x: x[None], m), lo


def _view(maps):
    from sb2g_jax import episode as ep

    cfg = ep.EpisodeConfig().validate()
    pose = jnp.array([1.375, 1.625, 0.3, 0.0])  # cell (6, 5), in the west room
    return agent.view(maps, pose, 0, floor_height=5.0, climbing=False, goal_reachable=jnp.ones((), bool),
                      flags=ep.method_flags("sb2g"), config=cfg)


def test_a_passage_the_map_narrowed_stays_passable_along_the_robots_trail():
    """The incident of the trail rule: a robot walked east to west through a doorway its map then
    narrowed to two cells (the body's clearance needs more), and every target beyond it became
    unreachable; with the cells its body covered kept passable it can go back."""
    sealed, _ = _gap_maps()
    v = _view(sealed)
    assert not np.isfinite(np.asarray(v.from_robot)[6, 18])  # the east room is cut off
    walked, lo = _gap_maps(trail_cols=range(4, 20))
    v = _view(walked)
    field = np.asarray(v.from_robot)
    assert np.isfinite(field[6, 18]) and np.isfinite(field[3, 20])  # the east room, off the trail too
    # A trail cell the map now holds occupied stays a wall.
    maps, _ = _gap_maps(trail_cols=range(4, 20))
    maps = maps.replace(log_odds=maps.log_odds.at[0, 5:7, 11].set(4.0))
    assert not np.isfinite(np.asarray(_view(maps).from_robot)[6, 18])


def test_update_trail_marks_the_floor_under_the_robot_and_not_mid_climb():
    from types import SimpleNamespace

    from sb2g_jax import episode as ep, mapping

    cfg = ep.EpisodeConfig().validate()
    maps = jax.tree.map(lambda *x: jnp.stack(x), mapping.init_map(8, 8, 0.25), mapping.init_map(8, 8, 0.25))
    sensor = SimpleNamespace(odom_pose=jnp.array([1.0, 1.0, 5.3, 0.0]), climbing=jnp.zeros((), bool))
    out = agent.update_trail(maps, sensor, floor_height=5.0, config=cfg)
    assert not np.asarray(out.trail[0]).any()
    assert set(zip(*np.nonzero(np.asarray(out.trail[1])))) == {(3, 3), (3, 4), (4, 3), (4, 4)}  # a cell corner
    mid = agent.update_trail(maps, SimpleNamespace(odom_pose=sensor.odom_pose, climbing=jnp.ones((), bool)),
                             floor_height=5.0, config=cfg)
    assert not np.asarray(mid.trail).any()
    off = agent.update_trail(maps, SimpleNamespace(odom_pose=jnp.array([-3.0, 9.0, 0.3, 0.0]), climbing=jnp.zeros((), bool)),
                             floor_height=5.0, config=cfg)
    assert not np.asarray(off.trail).any()  # off the grid: nothing marked, nothing wrapped


def _escape_brute_force(occ, cell, radius, reach):
    """``agent.escape_cells`` from its definition, in NumPy float64."""
    h, w = occ.shape

    def wall_dist(r, c):
        best = np.inf
        for dr in range(-reach, reach + 1):
            for dc in range(-reach, reach + 1):
                d = np.hypot(dr, dc)
                if d > reach:
                    continue
                rr, cc = r + dr, c + dc
                wall = occ[rr, cc] if (0 <= rr < h and 0 <= cc < w) else True  # off the grid: occupied
                if wall:
                    best = min(best, d)
        return best

    own = wall_dist(*cell)
    out = np.zeros((h, w), bool)
    for r in range(max(cell[0] - radius, 0), min(cell[0] + radius, h - 1) + 1):
        for c in range(max(cell[1] - radius, 0), min(cell[1] + radius, w - 1) + 1):
            out[r, c] = wall_dist(r, c) >= own
    return out


@settings(max_examples=40, deadline=None)
@given(st.integers(0, 2**31 - 1), st.integers(0, 8), st.integers(0, 9), st.integers(1, 3), st.integers(1, 3),
       st.floats(0.0, 0.5))
def test_escape_cells_match_brute_force(seed, r, c, radius, reach, density):
    occ = np.random.default_rng(seed).random((9, 10)) < density
    got = np.asarray(agent.escape_cells(jnp.asarray(occ), jnp.array([r, c]), radius, reach))
    np.testing.assert_array_equal(got, _escape_brute_force(occ, (r, c), radius, reach))
    square = np.zeros(occ.shape, bool)
    square[max(r - radius, 0):r + radius + 1, max(c - radius, 0):c + radius + 1] = True
    off = np.asarray(agent.escape_cells(jnp.asarray(occ), jnp.array([r, c]), radius, reach, keep_off_walls=False))
    np.testing.assert_array_equal(off, square)  # before a wedge: every cell of the square


def test_a_gap_narrower_than_the_body_is_no_escape():
    # Evidence (benchmarks/RESULTS.md, "Session 19"): the oracle stood 100-290 s wedged between a
    # wall and a wall corner 0.5 m apart on aces_ut_austin (3 of 5 episodes, at one place) and
    # mit_building31, driving into the gap the escape cells opened.
    """The robot's cell touches a wall corner diagonally (up left) and has a wall two cells below.
    Before a wedge the free cells around it are escape cells, the gap between the walls included
    (a doorway the map narrowed may be wider than its map); after one (``wedged``) the cells nearer a
    wall than the robot are not passable (the gap is 0.5 m, the body 0.6 m), the cells behind it,
    no nearer a wall, are, and the way west runs round the walls."""
    from sb2g_jax import episode as ep, mapping

    h, w = 15, 15
    lo = np.full((h, w), mapping.L_MIN, np.float32)
    lo[8, 5:7] = lo[5, 6:8] = mapping.L_MAX  # walls: up left of the robot, and below it
    m = mapping.init_map(h, w, 0.25).replace(log_odds=jnp.asarray(lo))
    maps = jax.tree.map(lambda x: x[None], m)
    cfg = ep.EpisodeConfig().validate()
    pose = jnp.array([7.95 * 0.25, 7.2 * 0.25, 0.3, np.pi])  # cell (7, 7), heading west into the gap
    from sb2g_jax import navigation as nav

    def view(wedged):
        return agent.view(maps, pose, 0, floor_height=5.0, climbing=False, goal_reachable=jnp.ones((), bool),
                          flags=ep.method_flags("oracle"), config=cfg, wedged=wedged)

    before = np.asarray(view(False).path_passable)
    assert before[7, 6] and before[7, 5] and before[6, 6]
    v = view(True)
    path = np.asarray(v.path_passable)
    for cell in ((7, 6), (7, 5), (6, 6), (6, 7)):  # into the gap
        assert not path[cell], cell
    for cell in ((7, 8), (7, 9), (8, 8), (8, 9)):  # back out, east
        assert path[cell], cell
    assert path[7, 7]
    field = np.asarray(nav.distance_field(v.path_passable, jnp.zeros((h, w), bool).at[7, 7].set(True), max_iters=64))
    assert 8.0 < field[7, 3] < np.inf  # west of the gap: round the walls (11.4 cells), not 4 cells through it
