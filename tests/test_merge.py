"""Track management: ``belief.merge_duplicates`` keeps one slot per object seen twice."""

import jax
import jax.numpy as jnp
import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from sb2g_jax import belief as bel
from sb2g_jax.config import DOOR, FIRE_EXTINGUISHER, INSPECTED, OTHER, REJECTED, STAIRS, TO_INSPECT

N = 6
RADIUS = jnp.array([1.0, 1.0, 1.5, 0.0])


def slots(entries):
    """An ObjectBelief of N slots from ``(xy, class, p, floor, detections, status)`` entries."""
    o = bel.init_objects(N)
    for i, (xy, cls, p, floor, ndet, status) in enumerate(entries):
        probs = np.full(4, (1 - p) / 3)
        probs[cls] = p
        o = o.replace(mean=o.mean.at[i].set(jnp.array([xy[0], xy[1], 5.0 * floor])),
                      cov=o.cov.at[i].set(0.01 * (i + 1) * jnp.eye(3)), yaw=o.yaw.at[i].set(0.1 * i),
                      class_probs=o.class_probs.at[i].set(jnp.asarray(probs, jnp.float32)),
                      active=o.active.at[i].set(True), floor=o.floor.at[i].set(floor),
                      num_detections=o.num_detections.at[i].set(ndet), status=o.status.at[i].set(status))
    return o


merge = jax.jit(bel.merge_duplicates)


def fresh_mask(*idx):
    return jnp.zeros(N, bool).at[jnp.array(idx, jnp.int32)].set(True) if idx else jnp.zeros(N, bool)


def test_stale_twin_is_merged_into_the_fresh_slot():
    # Slot 0: a staircase believed long ago (many detections, stale); slot 1: its twin 0.5 m away
    # that the recent detections join. The fresh one is kept, with its own position and yaw.
    o = slots([((14.0, 8.0), STAIRS, 0.99, 0, 40, TO_INSPECT), ((14.4, 8.3), STAIRS, 0.8, 0, 3, TO_INSPECT)])
    m, into = merge(o, fresh_mask(1), RADIUS, 0.7)
    assert not bool(m.active[0]) and bool(m.active[1])
    np.testing.assert_allclose(m.mean[1], o.mean[1])
    np.testing.assert_allclose(m.cov[1], o.cov[1])
    np.testing.assert_allclose(float(m.yaw[1]), float(o.yaw[1]))
    # Class evidence of both: the normalised product.
    prod = np.asarray(o.class_probs[0]) * np.asarray(o.class_probs[1])
    np.testing.assert_allclose(m.class_probs[1], prod / prod.sum(), rtol=1e-5)
    assert int(m.num_detections[1]) == 43
    assert into.tolist() == [1, 1, 2, 3, 4, 5]
    # The freed slot is reset like an empty one.
    empty = bel.init_objects(N)
    for field in ("mean", "cov", "class_probs", "status", "num_detections", "floor"):
        np.testing.assert_allclose(np.asarray(getattr(m, field))[0], np.asarray(getattr(empty, field))[0])


def test_without_fresh_slot_the_one_with_more_detections_stays_and_inspected_carries_over():
    o = slots([((3.0, 2.0), FIRE_EXTINGUISHER, 0.95, 0, 2, TO_INSPECT),
               ((3.6, 2.3), FIRE_EXTINGUISHER, 0.9, 0, 9, INSPECTED)])
    m, into = merge(o, fresh_mask(), RADIUS, 0.7)
    assert m.active.tolist()[:2] == [False, True]
    assert int(m.status[1]) == INSPECTED
    assert int(into[0]) == 1
    # And the other way round: the kept slot becomes INSPECTED when its twin was.
    o = slots([((3.0, 2.0), DOOR, 0.95, 0, 2, INSPECTED), ((3.5, 2.0), DOOR, 0.9, 0, 9, TO_INSPECT)])
    m, _ = merge(o, fresh_mask(), RADIUS, 0.7)
    assert int(m.status[1]) == INSPECTED and not bool(m.active[0])


def test_nothing_merges_across_classes_floors_radius_or_uncertain_class():
    o = slots([
        ((0.0, 0.0), FIRE_EXTINGUISHER, 0.95, 0, 5, TO_INSPECT),
        ((0.5, 0.0), DOOR, 0.95, 0, 5, TO_INSPECT),          # other class
        ((0.2, 0.2), FIRE_EXTINGUISHER, 0.95, 1, 5, TO_INSPECT),  # other floor
        ((1.2, 0.0), FIRE_EXTINGUISHER, 0.95, 0, 5, TO_INSPECT),  # 1.2 m > 1.0 m
        ((0.3, -0.3), FIRE_EXTINGUISHER, 0.5, 0, 5, TO_INSPECT),  # class not certain
        ((8.0, 8.0), OTHER, 0.99, 0, 5, TO_INSPECT),
    ])
    o = o.replace(class_probs=o.class_probs.at[5].set(o.class_probs[5]))
    m, into = merge(o, fresh_mask(0, 1, 2, 3, 4, 5), RADIUS, 0.7)
    assert m.active.tolist() == [True] * N
    assert into.tolist() == list(range(N))
    # OTHER has radius 0: two clutter slots on top of each other stay two slots.
    o = slots([((8.0, 8.0), OTHER, 0.99, 0, 5, TO_INSPECT), ((8.1, 8.0), OTHER, 0.99, 0, 5, TO_INSPECT)])
    m, _ = merge(o, fresh_mask(), RADIUS, 0.7)
    assert m.active.tolist()[:2] == [True, True]


def test_chain_of_duplicates_collapses_into_one_and_targets_follow():
    o = slots([((5.0, 5.0), STAIRS, 0.9, 0, 1, TO_INSPECT), ((5.6, 5.0), STAIRS, 0.9, 0, 2, REJECTED),
               ((6.2, 5.0), STAIRS, 0.9, 0, 3, TO_INSPECT)])
    m, into = merge(o, fresh_mask(), RADIUS, 0.7)
    assert int(jnp.sum(m.active)) == 1 and bool(m.active[2])
    assert into.tolist()[:3] == [2, 2, 2]
    assert int(m.status[2]) == TO_INSPECT  # a rejection of a twin does not carry over
    assert int(m.num_detections[2]) == 6


@settings(max_examples=30, deadline=None)
@given(st.lists(st.tuples(st.floats(0, 4), st.floats(0, 4), st.sampled_from([0, 1, 2, 3]), st.floats(0.3, 1.0),
                          st.integers(0, 1), st.integers(1, 20), st.booleans()), min_size=1, max_size=N))
def test_merge_invariants(entries):
    o = slots([((x, y), c, p, f, nd, TO_INSPECT) for x, y, c, p, f, nd, _ in entries])
    fresh = jnp.zeros(N, bool).at[: len(entries)].set(jnp.array([e[6] for e in entries]))
    m, into = merge(o, fresh, RADIUS, 0.7)
    probs = np.asarray(m.class_probs)
    assert np.all(np.isfinite(probs)) and np.all(probs >= 0)
    np.testing.assert_allclose(probs.sum(-1), 1.0, rtol=1e-5)
    active = np.asarray(m.active)
    into = np.asarray(into)
    # Every slot's object is in an active slot of the merged belief (or was never active).
    was = np.asarray(o.active)
    assert np.all(active[into[was]])
    assert np.all(into[~was] == np.nonzero(~was)[0])
    # Detections are conserved; no slot becomes active.
    assert int(np.asarray(m.num_detections).sum()) == int(np.asarray(o.num_detections).sum())
    assert np.all(~active | was)
    # What stays active is pairwise not a duplicate any more.
    mean = np.asarray(m.mean)
    for i in np.nonzero(active)[0]:
        for j in np.nonzero(active)[0]:
            if i < j and int(m.floor[i]) == int(m.floor[j]):
                d = np.linalg.norm(mean[i, :2] - mean[j, :2])
                both = (probs[i] > 0.7) & (probs[j] > 0.7) & (np.asarray(RADIUS) > 0)
                assert not np.any(both & (d < np.asarray(RADIUS)))


def test_rejection_is_per_class_and_bounded():
    from sb2g_jax import episode as ep
    from sb2g_jax.config import TransitionThresholds

    th = TransitionThresholds.default()
    st_probs = lambda p: jnp.array([0.0, 0.0, p, 1.0 - p])  # noqa: E731
    before = slots([((2.0, 2.0), STAIRS, 0.75, 0, 4, TO_INSPECT), ((6.0, 2.0), DOOR, 0.8, 0, 4, REJECTED)])
    # The stair search gives slot 0 up (B^a as a staircase).
    after = before.replace(status=before.status.at[0].set(REJECTED))
    rej0 = jnp.zeros((N, 4), jnp.int32)
    o1, rej1 = ep.reopen_rejected(after, before, rej0, jnp.int32(STAIRS), th)
    assert int(rej1[0, STAIRS]) == 1 and int(jnp.sum(rej1)) == 1
    assert int(o1.status[0]) == REJECTED
    # Slot 1 was rejected as no class (never by a behaviour): its door belief reopens it.
    assert int(o1.status[1]) == TO_INSPECT
    # Believed a staircase at 0.75 again: not enough for a class it was rejected as (needs > 0.9).
    o2 = o1.replace(class_probs=o1.class_probs.at[0].set(st_probs(0.75)))
    o2, rej2 = ep.reopen_rejected(o2, o2, rej1, jnp.int32(-1), th)
    assert int(o2.status[0]) == REJECTED and bool(jnp.all(rej2 == rej1))
    # The detections show slot 0 is an extinguisher: another class's candidate at 0.85 > 0.7.
    o3 = o2.replace(class_probs=o2.class_probs.at[0].set(jnp.array([0.85, 0.05, 0.05, 0.05])))
    o4, rej4 = ep.reopen_rejected(o3, o3, rej2, jnp.int32(-1), th)
    assert int(o4.status[0]) == TO_INSPECT
    # Given up as an extinguisher too, then certain of it (0.95 > 0.9): reopened once more.
    o5 = o4.replace(status=o4.status.at[0].set(REJECTED))
    o6, rej6 = ep.reopen_rejected(o5, o4, rej4, jnp.int32(FIRE_EXTINGUISHER), th)
    assert int(rej6[0, STAIRS]) == 1 and int(rej6[0, FIRE_EXTINGUISHER]) == 1 and int(o6.status[0]) == REJECTED
    o7 = o6.replace(class_probs=o6.class_probs.at[0].set(jnp.array([0.95, 0.0, 0.0, 0.05])))
    o7, rej7 = ep.reopen_rejected(o7, o7, rej6, jnp.int32(-1), th)
    assert int(o7.status[0]) == TO_INSPECT
    # The second rejection as an extinguisher is final (max_rejections = 2), however certain.
    o8 = o7.replace(status=o7.status.at[0].set(REJECTED), class_probs=o7.class_probs.at[0].set(
        jnp.array([0.999, 0.0, 0.0, 0.001])))
    o9, rej9 = ep.reopen_rejected(o8, o7, rej7, jnp.int32(FIRE_EXTINGUISHER), th)
    assert int(rej9[0, FIRE_EXTINGUISHER]) == 2
    o10, _ = ep.reopen_rejected(o9, o9, rej9, jnp.int32(-1), th)
    assert int(o10.status[0]) == REJECTED
    # Clutter (most probably OTHER) is never reopened.
    o11 = o10.replace(class_probs=o10.class_probs.at[0].set(jnp.array([0.02, 0.02, 0.02, 0.94])))
    o12, _ = ep.reopen_rejected(o11, o11, jnp.zeros((N, 4), jnp.int32), jnp.int32(-1), th)
    assert int(o12.status[0]) == REJECTED


def test_blocked_coverage_goal_drops_the_targets_it_served():
    from sb2g_jax import episode as ep

    visited = jnp.zeros((9, 9), bool)
    goal = jnp.zeros((9, 9), bool).at[4, 4].set(True)
    dropped = ep.drop_blocked_goal(visited, goal, jnp.asarray(True), 2)
    # The goal and every cell within 2 (Chebyshev) of it: the frontier cells it was the approach of.
    rr, cc = np.meshgrid(np.arange(9), np.arange(9), indexing="ij")
    np.testing.assert_array_equal(np.asarray(dropped), (np.abs(rr - 4) <= 2) & (np.abs(cc - 4) <= 2))
    assert not bool(jnp.any(ep.drop_blocked_goal(visited, goal, jnp.asarray(False), 2)))
    # Visited cells stay visited.
    assert bool(ep.drop_blocked_goal(visited.at[0, 0].set(True), goal, jnp.asarray(False), 2)[0, 0])


def test_no_motion_is_neither_moving_nor_turning():
    from sb2g_jax import episode as ep

    before = jnp.array([1.0, 1.0, 0.0, 0.3])
    still = lambda after: bool(ep.no_motion(before, jnp.asarray(after), 0.05, 0.1))  # noqa: E731
    assert still([1.01, 1.0, 0.0, 0.32])  # caught on a corner
    assert not still([1.3, 1.0, 0.0, 0.3])  # moved
    assert not still([1.0, 1.0, 0.0, 0.9])  # turned in place towards it
    assert not still([1.0, 1.0, 0.0, 0.3 + 2 * np.pi - 0.5])  # turned the other way (wrapped)


def _progress_run(distances, goals, navigating=None, progress=1.0, stall=3):
    """Runs goal_progress over decisions whose robot cell lies ``distances[t]`` cells from the goal.

    The field is one row whose value at column c is c: decision t starts at ``distances[t]`` and
    ends at ``distances[t + 1]``. Returns the blocked flags."""
    from sb2g_jax import episode as ep

    field = jnp.arange(64, dtype=jnp.float32)[None, :]
    best, count, out = jnp.inf, jnp.int32(0), []
    prev = jnp.full(2, jnp.nan)
    for t in range(len(distances) - 1):
        nav = True if navigating is None else navigating[t]
        g = jnp.asarray(goals[t], jnp.float32)
        best, count, blocked = ep.goal_progress(field, jnp.array([0, distances[t]]), jnp.array([0, distances[t + 1]]),
                                                g, prev, best, count, jnp.asarray(nav), progress_cells=progress,
                                                stall_decisions=stall)
        prev = jnp.where(nav, g, jnp.nan)
        out.append(bool(blocked))
    return out


def test_goal_progress_catches_rocking_and_standing_but_not_creeping():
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
    from sb2g_jax import episode as ep

    field = jnp.full((1, 4), jnp.inf)
    best, count, blocked = ep.goal_progress(field, jnp.array([0, 1]), jnp.array([0, 2]), jnp.zeros(2), jnp.zeros(2),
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
