"""The coverage behaviour's bookkeeping (``sb2g_jax.coverage``): targets near the robot and where it
has been, on a small synthetic floor; a blocked goal dropped with the targets it served; the stall
rules (no motion, no progress to the goal)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from sb2g_jax import behaviors as beh
from sb2g_jax import coverage
from sb2g_jax import episode as ep
from sb2g_jax import navigation as nav
from sb2g_jax.grid import FREE, OCCUPIED, OccupancyGrid, world_to_cell

RES = 0.25
H, W = 14, 60
REACH = 4  # EpisodeConfig.frontier_reach_cells


def corridor_floor():
    """A 1.5 m corridor (rows 0-5) under a wall (row 6); behind it two pockets of free space the
    cameras have not covered (rows 7-10, columns 4-13 and 44-53): free on the map, out of the
    robot's reach and sight, as where a drifted map lacks a wall."""
    data = np.full((H, W), FREE, np.int8)
    data[6, :] = OCCUPIED
    data[11:, :] = OCCUPIED
    targets = np.zeros((H, W), bool)
    targets[7:11, 4:14] = True
    targets[7:11, 44:54] = True
    return OccupancyGrid.create(data, RES), jnp.asarray(targets)


def pocket(goal):
    """Which pocket a goal mask serves (0 left, 1 right)."""
    cols = np.nonzero(np.asarray(goal).any(0))[0]
    return int(cols.mean() > W / 2)


def run_coverage(visit_radius, decisions=80, min_dist=2.0):
    """Toy coverage loop: each decision drops targets as ``_decide`` does, picks the nearest
    target's approach cells (``nav.frontier_goal``) and walks up to 1 m straight to their centre.
    Returns the pocket served at each decision that had a goal."""
    grid, targets = corridor_floor()
    passable = nav.traversable(grid, clearance=0.3, radius_cells=1)

    @jax.jit
    def decide(visited, pose):
        visited, excluded = coverage.coverage_exclusion(visited, world_to_cell(grid, pose[:2]), grid.resolution,
                                                  min_dist=min_dist, visit_radius=visit_radius)
        goal, has = nav.frontier_goal(grid, pose, passable, targets & ~excluded, max_iters=120, reach_cells=REACH)
        step = beh.mask_centre(grid, goal) - pose[:2]
        step = step * jnp.minimum(1.0, 1.0 / jnp.maximum(jnp.linalg.norm(step), 1e-9))
        return visited, pose.at[:2].add(jnp.where(has, step, 0.0)), goal, has

    visited = jnp.zeros((H, W), bool)
    pose = jnp.array([7.5, 0.75, 0.0, 0.0])  # corridor centre, between the pockets
    served = []
    for _ in range(decisions):
        visited, pose, goal, has = decide(visited, pose)
        if not bool(has):
            break
        served.append(pocket(goal))
    return served


def switches(served):
    return sum(a != b for a, b in zip(served, served[1:]))


def test_the_default_visits_each_pocket_once_and_then_has_no_target():
    cfg = ep.EpisodeConfig()
    served = run_coverage(cfg.visit_radius, min_dist=cfg.frontier_min_dist)
    assert len(served) < 80, "coverage still had a goal after 80 decisions"
    assert set(served) == {0, 1}
    assert switches(served) == 1


def test_a_visit_radius_below_the_near_radius_walks_back_and_forth():
    # Evidence (benchmarks/RESULTS.md, "Incidents behind the closed loop's rules"): at 1 m, 4 of 20
    # coverage_inspect episodes lost 110-350 s walking between two clusters.
    # The rule the default replaced: the far rows of each pocket (1-2 m from the corridor) are
    # ignored only while the robot stands near them.
    served = run_coverage(1.0)
    assert len(served) == 80
    assert switches(served) >= 6


@settings(max_examples=40, deadline=None)
@given(r=st.integers(0, 13), c=st.integers(-3, 62), radius=st.floats(0.0, 3.0), near=st.floats(0.0, 3.0),
       seed=st.integers(0, 2 ** 16))
def test_exclusion_matches_brute_force(r, c, radius, near, seed):
    before = np.random.default_rng(seed).random((H, W)) < 0.2
    visited, excluded = coverage.coverage_exclusion(jnp.asarray(before), jnp.array([r, c]), RES, min_dist=near,
                                              visit_radius=radius)
    ref_v = before.copy()
    ref_e = before.copy()
    for i in range(H):
        for j in range(W):
            d = RES * np.hypot(i - r, j - c)
            ref_v[i, j] |= d <= radius + 1e-9
            ref_e[i, j] |= d <= radius + 1e-9 or d <= near + 1e-9
    # Cells exactly on a radius may round either way in float32: compare away from the boundary.
    d = RES * np.hypot(*np.meshgrid(np.arange(H) - r, np.arange(W) - c, indexing="ij"))
    safe = (np.abs(d - radius) > 1e-4) & (np.abs(d - near) > 1e-4)
    np.testing.assert_array_equal(np.asarray(visited)[safe], ref_v[safe])
    np.testing.assert_array_equal(np.asarray(excluded)[safe], ref_e[safe])
    assert np.all(np.asarray(visited) >= before) and np.all(np.asarray(excluded) >= np.asarray(visited))


@pytest.mark.parametrize("field,value", [("visit_radius", -0.5), ("frontier_min_dist", -1.0)])
def test_negative_radii_are_refused(field, value):
    with pytest.raises(ValueError, match=field):
        ep.EpisodeConfig(**{field: value}).validate()


def test_blocked_coverage_goal_drops_the_targets_it_served():
    # Evidence (benchmarks/RESULTS.md, "Incidents behind the closed loop's rules"): the same frontier kept
    # regenerating a dropped goal.

    visited = jnp.zeros((9, 9), bool)
    goal = jnp.zeros((9, 9), bool).at[4, 4].set(True)
    dropped = coverage.drop_blocked_goal(visited, goal, jnp.asarray(True), 2)
    # The goal and every cell within 2 (Chebyshev) of it: the frontier cells it was the approach of.
    rr, cc = np.meshgrid(np.arange(9), np.arange(9), indexing="ij")
    np.testing.assert_array_equal(np.asarray(dropped), (np.abs(rr - 4) <= 2) & (np.abs(cc - 4) <= 2))
    assert not bool(jnp.any(coverage.drop_blocked_goal(visited, goal, jnp.asarray(False), 2)))
    # Visited cells stay visited.
    assert bool(coverage.drop_blocked_goal(visited.at[0, 0].set(True), goal, jnp.asarray(False), 2)[0, 0])


def test_no_motion_is_neither_moving_nor_turning():
    # Evidence (benchmarks/RESULTS.md, "Incidents behind the closed loop's rules"): a robot caught on a wall
    # corner pushed against it for 460 s.

    before = jnp.array([1.0, 1.0, 0.0, 0.3])
    still = lambda after: bool(coverage.no_motion(before, jnp.asarray(after), 0.05, 0.1))  # noqa: E731
    assert still([1.01, 1.0, 0.0, 0.32])  # caught on a corner
    assert not still([1.3, 1.0, 0.0, 0.3])  # moved
    assert not still([1.0, 1.0, 0.0, 0.9])  # turned in place towards it
    assert not still([1.0, 1.0, 0.0, 0.3 + 2 * np.pi - 0.5])  # turned the other way (wrapped)


def _progress_run(distances, goals, navigating=None, progress=1.0, stall=3):
    """Runs goal_progress over decisions whose robot cell lies ``distances[t]`` cells from the goal.

    The field is one row whose value at column c is c: decision t starts at ``distances[t]`` and
    ends at ``distances[t + 1]``. Returns the blocked flags."""

    field = jnp.arange(64, dtype=jnp.float32)[None, :]
    best, count, out = jnp.inf, jnp.int32(0), []
    prev = jnp.full(2, jnp.nan)
    for t in range(len(distances) - 1):
        nav = True if navigating is None else navigating[t]
        g = jnp.asarray(goals[t], jnp.float32)
        best, count, blocked = coverage.goal_progress(field, jnp.array([0, distances[t]]), jnp.array([0, distances[t + 1]]),
                                                g, prev, best, count, jnp.asarray(nav), progress_cells=progress,
                                                stall_decisions=stall)
        prev = jnp.where(nav, g, jnp.nan)
        out.append(bool(blocked))
    return out


def test_goal_progress_catches_rocking_and_standing_but_not_creeping():
    # Evidence (benchmarks/RESULTS.md, "Incidents behind the closed loop's rules"): against a wall missing
    # from its map (0.8 m of drift) a robot rocked between two poses 0.45 m apart for 230 s.
    same = [(5.0, 0.0)] * 20
    # Rocking between two cells 2 apart: every decision moves, none gets nearer than the first.
    rock = _progress_run([10, 8, 10, 8, 10, 8, 10, 8], same)
    assert rock == [False, False, False, True, False, False, False]
    # Standing at the goal's approach without the goal going away.
    assert _progress_run([0, 0, 0, 0, 0], same) == [False, False, True, False]
    # Creeping on at half a cell per decision (progress needs 1 cell): never dropped.
    assert not any(_progress_run([int(20 - t // 2) for t in range(16)], same))
    # A new goal (the centroid moved more than 1 m) starts afresh.
    goals = [(5.0, 0.0)] * 2 + [(9.0, 0.0)] + [(5.0, 0.0)] * 5
    assert _progress_run([10, 10, 10, 10, 10, 10, 10, 10], goals) == [False, False, False, False, False, True, False]
    # Not navigating to a coverage goal resets the count.
    nav = [True, True, False, True, True, True]
    assert _progress_run([10, 10, 10, 10, 10, 10, 10], same, navigating=nav) == [False, False, False, False, False, True]
    # Ending off the field (a cell no path reaches: inf) is no progress, even from an inf start.

    field = jnp.full((1, 4), jnp.inf)
    best, count, blocked = coverage.goal_progress(field, jnp.array([0, 1]), jnp.array([0, 2]), jnp.zeros(2), jnp.zeros(2),
                                            jnp.inf, jnp.int32(0), jnp.asarray(True), progress_cells=1.0,
                                            stall_decisions=1)
    assert bool(blocked)


@settings(max_examples=40, deadline=None)
@given(st.lists(st.integers(0, 40), min_size=2, max_size=25), st.integers(1, 4))
def test_goal_progress_blocks_only_after_stall_decisions_without_a_new_best(distances, stall):
    """Brute force: blocked at t iff none of the last ``stall`` decisions (since the last block)
    ended a cell nearer than the best reached since the goal was set or last blocked."""
    blocked = _progress_run(distances, [(5.0, 0.0)] * len(distances), stall=stall)
    best, count = float(distances[0]), 0
    for t, b in enumerate(blocked):
        end = distances[t + 1]
        if end <= best - 1.0:
            best, count = end, 0
        else:
            count += 1
        want = count >= stall
        assert b == want, (t, distances, stall)
        if want:  # dropped: the next decision starts afresh from where it stands
            best, count = float(end), 0


def test_a_robot_sealed_in_by_its_map_squeezes_for_a_bounded_number_of_decisions():
    # Evidence (benchmarks/RESULTS.md, "Issue 20 ... session 13"): sb2g stood in a room of
    # aws_small_house for 450 s; its map had narrowed the doorway it came through (a phantom
    # return at each jamb) until no path with the body's clearance led out.
    """A doorway the robot's map narrowed below the body's clearance: coverage finds its targets
    beyond it unreachable (``sealed``) and starts a squeeze; the next view plans with the squeeze
    clearance, through which the targets are reachable; the squeeze counts down and ends."""
    import jax.numpy as jnp
    from sb2g_jax import agent, coverage as cov, episode as ep, graph as gr, mapping
    from sb2g_jax.grid import FREE, OCCUPIED, UNKNOWN
    from agent_views import TH

    cfg = ep.EpisodeConfig(squeeze_decisions=3).validate()
    h, w = 20, 20
    g = np.full((h, w), FREE, np.int8)
    g[10, :] = OCCUPIED
    g[10, 8:11] = FREE  # a 0.75 m doorway ...
    g[11, 8] = g[9, 10] = OCCUPIED  # ... narrowed by two phantom returns at its jambs
    g[17:, :] = UNKNOWN  # unexplored space beyond: coverage targets
    log_odds = np.where(g == OCCUPIED, 2.0, np.where(g == FREE, -2.0, 0.0)).astype(np.float32)
    fmap = mapping.init_map(h, w, resolution=0.25)
    fmap = fmap.replace(log_odds=jnp.asarray(log_odds), coverage=jnp.asarray(g == FREE))  # seen: only the unknown is left
    maps = jax.tree.map(lambda a: a[None], fmap)
    pose = jnp.array([1.125, 0.875, 0.25, 0.0])  # row 3, col 4: below the wall
    from sb2g_jax.behaviors import MemoryShape
    mem = cov.init_memory(MemoryShape(num_floors=1, height=h, width=w))
    for reachable, left in ((False, 3), (True, 2), (True, 1), (True, 0), (False, 3)):
        v = agent.view(maps, pose, jnp.int32(0), floor_height=5.0, climbing=jnp.zeros((), bool),
                       goal_reachable=jnp.ones((), bool), flags=ep.method_flags("sb2g"), config=cfg,
                       squeeze=mem.squeeze > 0)
        ctx = gr.Context(objects=None, robot_pose=pose, floor=jnp.int32(0), floor_covered=jnp.asarray(False),
                         behavior_done=jnp.asarray(False), thresholds=TH, extra=v)
        mem, inputs = cov.prepare(mem, ctx, cfg)
        assert bool(inputs.has_target) == reachable and int(mem.squeeze) == left


def test_a_covered_building_starts_another_pass_only_while_passes_are_left():
    """Nothing left to cover (every free cell mapped and seen) and no other floor open: with
    ``coverage_passes`` 2 the first time starts a second pass of the building (visited cells
    forgotten, every floor open again, the camera coverage of every floor cleared at the decision's
    end, every floor covered for the stair rule from then on); the second time, with another floor
    still open and a certain staircase to it (or its floor not yet covered), and with one pass, the
    robot does not start one; with the default (no limit) it always does."""
    from sb2g_jax import mapping
    from sb2g_jax.behaviors import MemoryShape

    from agent_views import context, one_slot, view  # tests/ is on sys.path (rootdir conftest)

    n = 16
    blank = mapping.init_map(n, n, resolution=0.5, origin=(-4.0, -4.0))
    fmap = blank.replace(log_odds=jnp.full((n, n), -5.0), coverage=jnp.ones((n, n), bool))  # mapped free, seen
    grid = mapping.occupancy_grid(fmap)
    ctx = context(one_slot(0.1), data=view(grid=grid, fmap=fmap))
    memory = coverage.init_memory(MemoryShape(num_floors=2, height=n, width=n))
    memory = memory._replace(visited=memory.visited.at[0].set(True).at[1, 3, 3].set(True),
                             open_floors=jnp.array([True, False]))
    two = ep.EpisodeConfig(coverage_passes=2.0).validate()
    m1, first = jax.jit(lambda m, c: coverage.prepare(m, c, two))(memory, ctx)
    assert not bool(first.has_target) and bool(first.next_pass) and int(first.passes) == 1
    assert int(m1.passes) == 1 and not bool(m1.visited.any()), "the new pass forgets where the robot has been"
    assert np.asarray(m1.open_floors).tolist() == [True, True]
    maps = jax.tree.map(lambda x: jnp.stack([x, x]), fmap)
    assert not bool(coverage.next_pass(maps, first.next_pass).coverage.any())  # every floor
    assert bool(coverage.next_pass(maps, jnp.zeros((), bool)).coverage.all())
    m2, second = coverage.prepare(m1._replace(open_floors=jnp.array([True, False])), ctx, two)
    assert not bool(second.next_pass) and int(m2.passes) == 1  # passes used up
    # Another floor open and a staircase of this floor certain: the stairs go there first. With no
    # certain staircase (never seen, or given up) the robot cannot leave: the new pass starts.
    both_open = memory._replace(open_floors=jnp.array([True, True]))
    stairs = one_slot(0.1)
    stairs = stairs.replace(active=stairs.active.at[1].set(True), mean=stairs.mean.at[1].set(jnp.array([2.0, 0.0, 0.05])),
                            cov=stairs.cov.at[1].set(0.01 * jnp.eye(3)),
                            class_probs=stairs.class_probs.at[1].set(jnp.array([0.0, 0.0, 0.99, 0.01])))
    _, open_elsewhere = coverage.prepare(both_open, ctx._replace(objects=stairs), two)
    assert not bool(open_elsewhere.next_pass)
    _, no_way = coverage.prepare(both_open, ctx, two)
    assert bool(no_way.next_pass) and int(no_way.passes) == 1
    _, given_up = coverage.prepare(both_open, ctx._replace(objects=stairs.replace(status=stairs.status.at[1].set(2))), two)
    assert bool(given_up.next_pass)
    vague = stairs.replace(class_probs=stairs.class_probs.at[1].set(jnp.array([0.0, 0.0, 0.6, 0.4])))
    _, unsure = coverage.prepare(both_open, ctx._replace(objects=vague), two)
    assert bool(unsure.next_pass)
    # ... but only once the floor is covered (the traversal rule's 0.8): half seen, the rest visited
    # (no target either), the robot waits.
    half = fmap.replace(coverage=fmap.coverage.at[: n // 2].set(False))
    _, early = coverage.prepare(both_open, context(one_slot(0.1), data=view(grid=grid, fmap=half)), two)
    assert not bool(early.has_target) and float(early.covered_fraction) < 0.8 and not bool(early.next_pass)
    _, once = coverage.prepare(memory, ctx, ep.EpisodeConfig(coverage_passes=1.0))
    assert not bool(once.next_pass) and int(once.passes) == 0
    many = memory._replace(passes=jnp.int32(1000))
    _, again = coverage.prepare(many, ctx, ep.EpisodeConfig())
    assert bool(again.next_pass) and int(again.passes) == 1001
    with pytest.raises(ValueError, match="coverage_passes"):
        ep.EpisodeConfig(coverage_passes=0.5).validate()


@pytest.mark.parametrize("penalty,want", [(float("inf"), "frontier"), (5.0, "frontier"), (0.0, "unseen"), (1.0, "unseen")])
def test_unseen_space_nearer_by_more_than_the_penalty_comes_before_the_frontier(penalty, want):
    """A floor mapped free but for an unexplored band 4.5 m east of the robot (a frontier whose
    approach cells start 2.5 m away) and a corner its cameras have not seen 0.5 m from the
    approach cells nearest the robot: with ``unseen_penalty`` inf (frontiers first) or 5 m the
    goal serves the frontier, with 0 or 1 m the unseen corner (nearer by 2 m)."""
    from sb2g_jax import graph as gr, mapping
    from sb2g_jax.behaviors import MemoryShape

    from agent_views import TH, view  # tests/ is on sys.path (rootdir conftest)

    n = 16
    log_odds = np.full((n, n), -5.0, np.float32)
    log_odds[:, 14:] = 0.0  # unknown: the frontier is column 13
    seen = np.ones((n, n), bool)
    seen[0:4, 0:4] = False  # 16 free cells the cameras have not covered (uncovered_min_cells 12)
    fmap = mapping.init_map(n, n, resolution=0.5, origin=(-4.0, -4.0))
    fmap = fmap.replace(log_odds=jnp.asarray(log_odds), coverage=jnp.asarray(seen))
    grid = mapping.occupancy_grid(fmap)
    cell = jnp.array([8, 4], jnp.int32)  # row 8, column 4
    pose = jnp.array([-4.0 + 4.5 * 0.5, -4.0 + 8.5 * 0.5, 0.0, 0.0])
    free = jnp.asarray(log_odds < 0)
    v = view(grid=grid, fmap=fmap, passable=free, known_passable=free, path_passable=free, cell=cell, cell0=cell)
    ctx = gr.Context(objects=None, robot_pose=pose, floor=jnp.int32(0), floor_covered=jnp.asarray(False),
                     behavior_done=jnp.asarray(False), thresholds=TH, extra=v)
    cfg = ep.EpisodeConfig(unseen_penalty=penalty).validate()
    mem = coverage.init_memory(MemoryShape(num_floors=1, height=n, width=n))
    _, inputs = coverage.prepare(mem, ctx, cfg)
    cols = np.nonzero(np.asarray(inputs.goal).any(0))[0]
    assert bool(inputs.has_target) and cols.size
    assert ("unseen" if cols.max() <= 7 else "frontier") == want, cols


def test_a_negative_unseen_penalty_is_refused():
    with pytest.raises(ValueError, match="unseen_penalty"):
        ep.EpisodeConfig(unseen_penalty=-1.0).validate()


def test_targets_out_of_reach_even_in_a_squeeze_do_not_stop_the_passes():
    # Evidence (benchmarks/RESULTS.md, "Session 19"): on the real maps coverage stood IDLE on
    # floors it had covered (camera coverage 0.90-0.97) for the rest of the episode, 5 of 5
    # coverage_inspect episodes on ipa_office_stuttgart, while free cells it could not reach remained.
    """A floor mapped and seen but for a walled-in pocket of free space the cameras never saw: the
    first decision finds no reachable target and starts a squeeze (no pass: the squeeze may reach
    it); the next one, planned with the squeeze clearance, reaches nothing either and starts
    another pass of the building."""
    from sb2g_jax import agent, graph as gr, mapping
    from sb2g_jax.behaviors import MemoryShape
    from sb2g_jax.grid import FREE, OCCUPIED

    from agent_views import TH  # tests/ is on sys.path (rootdir conftest)

    cfg = ep.EpisodeConfig().validate()
    h, w = 24, 24
    g = np.full((h, w), FREE, np.int8)
    g[[0, -1], :] = g[:, [0, -1]] = OCCUPIED
    g[8:23, 8:23] = OCCUPIED
    g[13:18, 13:18] = FREE  # the pocket: 25 free cells 5 cells deep in a block, beyond any approach cell
    seen = np.ones((h, w), bool)
    seen[13:18, 13:18] = False
    log_odds = np.where(g == OCCUPIED, 2.0, -2.0).astype(np.float32)
    fmap = mapping.init_map(h, w, resolution=0.25).replace(log_odds=jnp.asarray(log_odds), coverage=jnp.asarray(seen))
    maps = jax.tree.map(lambda a: a[None], fmap)
    pose = jnp.array([1.125, 1.125, 0.3, 0.0])  # cell (4, 4)
    mem = coverage.init_memory(MemoryShape(num_floors=1, height=h, width=w))
    prep = jax.jit(lambda m, c: coverage.prepare(m, c, cfg))
    started, targets = [], []
    for _ in range(3):
        v = agent.view(maps, pose, jnp.int32(0), floor_height=5.0, climbing=jnp.zeros((), bool),
                       goal_reachable=jnp.ones((), bool), flags=ep.method_flags("coverage_inspect"), config=cfg,
                       squeeze=mem.squeeze > 0)
        ctx = gr.Context(objects=None, robot_pose=pose, floor=jnp.int32(0), floor_covered=jnp.asarray(False),
                         behavior_done=jnp.asarray(False), thresholds=TH, extra=v)
        mem, inputs = prep(mem, ctx)
        targets.append(bool(inputs.has_target))
        started.append(bool(inputs.next_pass))
        maps = coverage.next_pass(maps, inputs.next_pass)
    assert started == [False, True, False] and int(mem.passes) == 1, started
    assert int(mem.squeeze) == 0  # the pass ends the squeeze
    assert targets == [False, False, True]  # the new pass: the floor's free space to see again


def test_a_wedge_is_a_navigating_decision_without_motion_short_of_its_goal():
    """``coverage.wedge_count``: whatever behaviour navigated, no motion (odometry) more than a cell
    from the goal starts ``wedge_decisions``; motion, arrival (a cell to go or less), another mode
    or a decision off the floor count down, never below zero."""
    cfg = ep.EpisodeConfig(wedge_decisions=7).validate()
    field = jnp.full((8, 8), 5.0).at[3, 3].set(0.5)
    plan = beh.plan_of((8, 8), beh.NAVIGATE, goal=jnp.zeros((8, 8), bool).at[0, 0].set(True))
    still = jnp.array([1.0, 1.0, 0.3, 0.2])
    moved = still.at[0].add(0.3)

    def out(end=still, cell=(1, 1), mode=beh.NAVIGATE, on_floor=True):
        return beh.Outcome(plan=plan._replace(mode=jnp.int32(mode)), field=field, goal_xy=jnp.zeros(2),
                           cell=jnp.array(cell), end_cell=jnp.array(cell), start_pose=still, end_pose=end,
                           on_floor=jnp.asarray(on_floor), dt=1.0)

    assert int(coverage.wedge_count(jnp.int32(0), out(), cfg)) == 7
    assert int(coverage.wedge_count(jnp.int32(3), out(), cfg)) == 7
    for o in (out(end=moved), out(cell=(3, 3)), out(mode=beh.IDLE), out(on_floor=False)):
        assert int(coverage.wedge_count(jnp.int32(3), o, cfg)) == 2
        assert int(coverage.wedge_count(jnp.int32(0), o, cfg)) == 0
    with pytest.raises(ValueError, match="wedge_decisions"):
        ep.EpisodeConfig(wedge_decisions=-1).validate()
