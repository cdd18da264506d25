"""Track management: ``belief.merge_duplicates`` keeps one slot per object seen twice."""

import jax
import jax.numpy as jnp
import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from sb2g_jax import belief as bel
from sb2g_jax.config import DOOR, FIRE_EXTINGUISHER, INSPECTED, OTHER, REJECTED, STAIRS, TO_INSPECT

from belief_slots import N, slots  # tests/ is on sys.path (rootdir conftest)

RADIUS = jnp.array([1.0, 1.0, 1.5, 0.0])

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
