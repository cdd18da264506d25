"""The full update tau: association, new slots, dropped detections, known ids, batching, errors.

Detections are sampled from the observation model itself, so these tests exercise the same
generative model the planner and simulator use.
"""

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from sb2g_jax import belief as bel
from sb2g_jax import observation as obs
from sb2g_jax.config import DOOR, FIRE_EXTINGUISHER, INSPECTED, OTHER, STAIRS, TO_INSPECT, SensorParams, TransitionThresholds

PARAMS = SensorParams.default()
MAX_DET = 3


def frame(poses, labels, scores=None, object_ids=None, yaws=None, m=MAX_DET):
    """A padded Detections frame from lists."""
    k = len(poses)
    d = bel.empty_detections(m)
    pos = d.pos.at[:k].set(jnp.asarray(poses, jnp.float32))
    lab = d.label.at[:k].set(jnp.asarray(labels, jnp.int32))
    sc = d.score.at[:k].set(jnp.asarray(scores if scores is not None else [0.8] * k, jnp.float32))
    oid = d.object_id.at[:k].set(jnp.asarray(object_ids if object_ids is not None else [-1] * k, jnp.int32))
    yw = d.yaw.at[:k].set(jnp.asarray(yaws if yaws is not None else [0.0] * k, jnp.float32))
    return d.replace(pos=pos, label=lab, score=sc, object_id=oid, yaw=yw, mask=d.mask.at[:k].set(True))


def _sample_frame(key, pose, objects, classes):
    keys = jax.random.split(key, objects.shape[0])
    det = jax.vmap(lambda kk, y, c: obs.sample_detection(kk, PARAMS, pose, y, 0.0, c))(keys, objects, classes)
    return bel.Detections(pos=det.pos, yaw=det.yaw, label=det.label, score=det.score, mask=det.mask,
                          object_id=jnp.arange(objects.shape[0], dtype=jnp.int32))


@jax.jit
def _alternate(key):
    """Two objects 3 m apart (an extinguisher and a door), observed in alternation for 30 frames.

    The robot stands between them and turns to face one, then the other: the object behind it is
    in the cameras' blind sector, so each frame sees one object (and misses it when undetected).
    """
    objects = jnp.array([[3.0, -1.5, 0.5], [3.0, 1.5, 0.5]])
    classes = jnp.array([FIRE_EXTINGUISHER, DOOR])

    def step(b, inp):
        k, which = inp
        pose = jnp.array([3.0, 0.0, 0.0, jnp.where(which == 0, -jnp.pi / 2, jnp.pi / 2)])
        b = b.replace(robot=b.robot.replace(mean=pose))
        return bel.update(b, _sample_frame(k, pose, objects, classes), PARAMS), None

    b0 = bel.init_belief(6, jnp.array([3.0, 0.0, 0.0, 0.0]))
    b, _ = jax.lax.scan(step, b0, (jax.random.split(key, 30), jnp.arange(30) % 2))
    return b


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_two_objects_in_alternation_end_in_two_slots(seed):
    b = _alternate(jax.random.PRNGKey(seed))
    active = np.asarray(b.objects.active)
    assert active.sum() == 2, active
    means = np.asarray(b.objects.mean)[active]
    probs = np.asarray(b.objects.class_probs)[active]
    order = np.argsort(means[:, 1])
    np.testing.assert_allclose(means[order, :2], [[3.0, -1.5], [3.0, 1.5]], atol=0.5)
    assert probs[order[0]].argmax() == FIRE_EXTINGUISHER and probs[order[0]].max() > 0.9
    assert probs[order[1]].argmax() == DOOR and probs[order[1]].max() > 0.9
    assert int(b.dropped) == 0


UPDATE = jax.jit(lambda b, f: bel.update(b, f, PARAMS))
UPDATE_KNOWN = jax.jit(lambda b, f: bel.update(b, f, PARAMS, association="known"))


def test_far_false_detection_opens_a_new_slot():
    b = bel.init_belief(4, [0.0, 0.0, 0.0, 0.0])
    b = UPDATE(b, frame([[3.0, 0.0, 0.5]], [FIRE_EXTINGUISHER]))
    b = UPDATE(b, frame([[3.05, 0.02, 0.5]], [FIRE_EXTINGUISHER]))
    assert np.asarray(b.objects.active).sum() == 1
    assert int(b.objects.num_detections[0]) == 2
    # A clutter detection 6 m away from the only slot: far outside its gate.
    b = UPDATE(b, frame([[-1.0, 5.0, 0.5]], [FIRE_EXTINGUISHER]))
    assert np.asarray(b.objects.active).tolist() == [True, True, False, False]
    np.testing.assert_allclose(b.objects.mean[1], [-1.0, 5.0, 0.5], atol=1e-6)
    assert int(b.objects.num_detections[1]) == 1


def test_full_belief_drops_and_counts():
    b = bel.init_belief(2, [0.0, 0.0, 0.0, 0.0])
    b = UPDATE(b, frame([[3.0, -3.0, 0.5], [3.0, 3.0, 0.5], [-3.0, 0.0, 0.5]], [0, 1, 2]))
    assert np.asarray(b.objects.active).all()
    assert int(b.dropped) == 1
    b = UPDATE(b, frame([[-3.0, 0.0, 0.5], [-6.0, 5.0, 0.5]], [2, 2]))
    assert int(b.dropped) == 3


UPDATE_RECYCLE = jax.jit(lambda b, f: bel.update(b, f, PARAMS, recycle_prob=0.95))


def test_full_belief_recycles_the_most_certain_other_slot():
    b = bel.init_belief(3, [0.0, 0.0, 0.0, 0.0])
    b = UPDATE(b, frame([[3.0, -3.0, 0.5], [3.0, 3.0, 0.5], [-3.0, 0.0, 0.5]], [0, 1, 2]))
    o = b.objects
    # Slot 0 most certainly OTHER, slot 1 inspected (kept even though OTHER), slot 2 uncertain.
    probs = jnp.array([[0.005, 0.005, 0.0, 0.99], [0.0, 0.01, 0.0, 0.99], [0.3, 0.2, 0.2, 0.3]])
    b = b.replace(objects=o.replace(class_probs=probs, status=o.status.at[1].set(INSPECTED)))
    new_det = frame([[-6.0, 5.0, 0.5]], [FIRE_EXTINGUISHER])
    dropped = UPDATE(b, new_det)
    assert int(dropped.dropped) == int(b.dropped) + 1
    rec = UPDATE_RECYCLE(b, new_det)
    assert int(rec.dropped) == int(b.dropped)
    np.testing.assert_allclose(rec.objects.mean[0], [-6.0, 5.0, 0.5], atol=1e-5)
    assert int(rec.objects.num_detections[0]) == 1 and int(rec.objects.status[0]) == TO_INSPECT
    np.testing.assert_allclose(float(jnp.sum(rec.objects.class_probs[0])), 1.0, rtol=1e-5)
    np.testing.assert_array_equal(rec.objects.mean[1:], b.objects.mean[1:])
    # Nothing certain enough: dropped as before.
    b2 = b.replace(objects=b.objects.replace(class_probs=jnp.full((3, 4), 0.25)))
    assert int(UPDATE_RECYCLE(b2, new_det).dropped) == int(b.dropped) + 1


def test_one_detection_per_slot_per_frame():
    b = bel.init_belief(4, [0.0, 0.0, 0.0, 0.0])
    b = UPDATE(b, frame([[3.0, 0.0, 0.5]], [0]))
    b = UPDATE(b, frame([[3.0, 0.0, 0.5], [3.1, 0.0, 0.5]], [0, 0]))
    assert np.asarray(b.objects.num_detections).tolist() == [2, 1, 0, 0]


def test_other_floor_is_not_associated_or_missed():
    b = bel.init_belief(3, [0.0, 0.0, 0.0, 0.0])
    b = UPDATE(b, frame([[3.0, 0.0, 0.5]], [0]))
    upstairs = b.replace(robot=b.robot.replace(mean=jnp.array([0.0, 0.0, 5.0, 0.0])))
    before = np.asarray(upstairs.objects.class_probs[0])
    # Same x, y one floor up: a new slot, and the slot downstairs gets no negative information.
    after = UPDATE(upstairs, frame([[3.0, 0.0, 5.5]], [0]))
    assert np.asarray(after.objects.active).tolist() == [True, True, False]
    assert np.asarray(after.objects.floor).tolist()[:2] == [0, 1]
    np.testing.assert_array_equal(after.objects.class_probs[0], before)


def test_known_association_uses_ids():
    b = bel.init_belief(4, [0.0, 0.0, 0.0, 0.0])
    b = UPDATE_KNOWN(b, frame([[3.0, 0.0, 0.5]], [0], object_ids=[7]))
    # Far away in position but the same id: joins slot 0 (gating would have opened a slot).
    b = UPDATE_KNOWN(b, frame([[3.0, 4.0, 0.5]], [0], object_ids=[7]))
    assert np.asarray(b.objects.active).sum() == 1 and int(b.objects.num_detections[0]) == 2
    assert int(b.objects.source_id[0]) == 7
    # A new id next to the slot opens its own slot; clutter (-1) is gated.
    b = UPDATE_KNOWN(b, frame([[3.0, 2.0, 0.5], [3.0, 2.0, 0.5]], [0, 0], object_ids=[8, -1]))
    assert np.asarray(b.objects.active).sum() == 2
    assert np.asarray(b.objects.num_detections).tolist()[:2] == [3, 1]


def test_joined_update_matches_single_detection_update():
    """With a certain robot pose, tau on a joined slot is exactly detection_update + yaw update."""
    pose = jnp.array([0.5, -0.2, 0.0, 0.3])
    b = bel.init_belief(3, pose)
    b = UPDATE(b, frame([[3.0, 0.5, 0.4]], [0], yaws=[0.2]))
    o = b.objects
    z = jnp.array([3.2, 0.4, 0.5])
    want = bel.detection_update(o.mean[0], o.cov[0], o.class_probs[0], pose, z, 0, 0.7, PARAMS)
    got = UPDATE(b, frame([z.tolist()], [0], scores=[0.7], yaws=[0.1])).objects
    np.testing.assert_allclose(got.mean[0], want[0], rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(got.cov[0], want[1], rtol=1e-5, atol=1e-7)
    np.testing.assert_allclose(got.class_probs[0], want[2], rtol=1e-5, atol=1e-7)
    r_yaw = obs.yaw_variance(PARAMS, pose, o.mean[0], 0)
    want_yaw = bel.yaw_update(o.yaw[0], o.yaw_var[0], 0.1, r_yaw)
    np.testing.assert_allclose([got.yaw[0], got.yaw_var[0]], want_yaw, rtol=1e-5)


def test_robot_pose_uncertainty_inflates_noise():
    pose = jnp.array([0.0, 0.0, 0.0, 0.0])
    certain = bel.init_belief(2, pose)
    unsure = bel.init_belief(2, pose, robot_cov=jnp.diag(jnp.array([0.04, 0.04, 0.0, 0.01])))
    f = frame([[3.0, 1.0, 0.5]], [0])
    c1 = np.asarray(UPDATE(certain, f).objects.cov[0])
    c2 = np.asarray(UPDATE(unsure, f).objects.cov[0])
    # R + J P J^T with J = [I | (-dy, dx, 0)]: x gains 0.04 + 1^2*0.01, y gains 0.04 + 3^2*0.01.
    np.testing.assert_allclose(c2[0, 0] - c1[0, 0], 0.05, rtol=1e-4)
    np.testing.assert_allclose(c2[1, 1] - c1[1, 1], 0.13, rtol=1e-4)
    np.testing.assert_allclose(c2[0, 1] - c1[0, 1], -0.03, rtol=1e-4)


def test_missed_slot_in_view_gets_negative_information_only_in_view():
    b = bel.init_belief(3, [0.0, 0.0, 0.0, 0.0])
    b = UPDATE(b, frame([[3.0, 0.0, 0.5], [-3.0, 0.2, 0.5]], [0, 0]))
    p_before = np.asarray(b.objects.class_probs)
    b2 = UPDATE(b, bel.empty_detections(MAX_DET))
    p_after = np.asarray(b2.objects.class_probs)
    assert not np.allclose(p_after[0], p_before[0])  # ahead: in the front camera, missed
    np.testing.assert_array_equal(p_after[1], p_before[1])  # behind: out of every camera
    assert p_after[0, OTHER] > p_before[0, OTHER]


def test_jit_vmap_over_beliefs_is_batch_independent():
    pose = jnp.array([0.0, 0.0, 0.0, 0.0])
    b = bel.init_belief(4, pose)
    frames = [frame([[3.0, 0.0, 0.5]], [0]), frame([[2.0, 2.0, 0.5], [4.0, -1.0, 0.5]], [1, STAIRS])]
    beliefs = jax.tree.map(lambda x: jnp.stack([x, x]), b)
    batch = jax.tree.map(lambda *x: jnp.stack(x), *frames)
    vupdate = jax.jit(jax.vmap(lambda bb, ff: bel.update(bb, ff, PARAMS)))
    out = vupdate(beliefs, batch)
    for i, f in enumerate(frames):
        single = UPDATE(b, f)
        chex.assert_trees_all_close(jax.tree.map(lambda x: x[i], out), single, rtol=1e-5, atol=1e-6)
    chex.assert_tree_all_finite(out.objects.cov)


def test_jit_vmap_over_sensor_params():
    """A study can sweep sensor models: params are traced leaves."""
    b = bel.init_belief(2, [0.0, 0.0, 0.0, 0.0])
    f = frame([[3.0, 0.0, 0.5]], [0])
    p2 = PARAMS.replace(sigma_pd=jnp.asarray(0.2))
    ps = jax.tree.map(lambda *x: jnp.stack(x), PARAMS, p2)
    out = jax.jit(jax.vmap(lambda p: bel.update(b, f, p)))(ps)
    assert float(out.objects.cov[1, 0, 0, 0]) > float(out.objects.cov[0, 0, 0, 0])


def test_wrong_shaped_detections_are_clear_errors():
    b = bel.init_belief(2, [0.0, 0.0, 0.0, 0.0])
    good = frame([[3.0, 0.0, 0.5]], [0])
    with pytest.raises(ValueError, match=r"Detections.pos must have shape \(M, 3\)"):
        bel.update(b, good.replace(pos=jnp.zeros((3, 2))), PARAMS)
    with pytest.raises(ValueError, match="Detections.label must have shape"):
        bel.update(b, good.replace(label=jnp.zeros(5, jnp.int32)), PARAMS)
    with pytest.raises(TypeError, match="Detections.mask must be a bool"):
        bel.update(b, good.replace(mask=jnp.zeros(MAX_DET)), PARAMS)
    with pytest.raises(TypeError, match="Detections.label must be an integer"):
        bel.update(b, good.replace(label=jnp.zeros(MAX_DET)), PARAMS)
    with pytest.raises(ValueError, match="association"):
        bel.update(b, good, PARAMS, association="nearest")
    with pytest.raises(TypeError, match="Detections"):
        bel.update(b, {"pos": good.pos}, PARAMS)


def test_belief_sets_thresholds():
    t = TransitionThresholds.default()
    objs = bel.init_objects(4)
    probs = jnp.array([[0.95, 0.02, 0.02, 0.01], [0.8, 0.1, 0.05, 0.05], [0.2, 0.3, 0.3, 0.2], [0.95, 0, 0, 0.05]])
    cov = jnp.stack([0.01 * jnp.eye(3), 0.01 * jnp.eye(3), jnp.eye(3), 0.01 * jnp.eye(3)])
    objs = objs.replace(class_probs=probs, cov=cov, active=jnp.array([True, True, True, False]),
                        mean=jnp.array([[1.0, 0, 0], [1.0, 0, 0], [1.0, 0, 0], [1.0, 0, 0]]))
    s = bel.belief_sets(objs, jnp.zeros(4), FIRE_EXTINGUISHER, t)
    assert np.asarray(s.search).tolist() == [True, True, False, False]
    assert np.asarray(s.behavior).tolist() == [True, False, False, False]
    assert np.asarray(s.reject).tolist() == [False, False, True, False]
    far = bel.belief_sets(objs, jnp.array([5.0, 0.0, 0.0, 0.0]), FIRE_EXTINGUISHER, t)
    assert not bool(far.behavior[0])


def test_expected_distance_against_monte_carlo():
    rng = np.random.default_rng(0)
    for _ in range(5):
        a = rng.normal(size=(3, 3))
        cov = a @ a.T * 0.3 + 0.01 * np.eye(3)
        mean = rng.normal(size=3) * 2
        pose = np.array([0.3, -0.2, 0.1, 0.0])
        samples = rng.multivariate_normal(mean, cov, size=200_000)
        mc = np.linalg.norm(samples - pose[:3], axis=1).mean()
        got = float(bel.expected_distance(jnp.asarray(mean, jnp.float32), jnp.asarray(cov, jnp.float32), jnp.asarray(pose, jnp.float32)))
        # Degree-5 exact cubature of a non-polynomial: a few percent where the Gaussian straddles the robot.
        assert abs(got - mc) < 0.03 * mc + 0.01, (got, mc)


# ---------------------------------------------------------------------------------------------
# Property: any stream of frames (true detections, clutter, misses, pose uncertainty) keeps every
# slot's covariance symmetric positive definite and every class belief normalised and finite.

from hypothesis import given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

_NUM_FRAMES = 12


@jax.jit
def _random_stream(key, pose_scale, clutter_rate, robot_var):
    objects = jnp.array([[2.0, 1.0, 0.5], [4.0, -2.0, 0.8], [-3.0, 0.5, 1.0]])
    classes = jnp.array([FIRE_EXTINGUISHER, OTHER, STAIRS])

    def step(b, k):
        k_pose, k_det, k_clut, k_mask = jax.random.split(k, 4)
        pose = jnp.concatenate([jax.random.normal(k_pose, (2,)) * pose_scale, jnp.zeros(1),
                                jax.random.uniform(k_pose, (1,), minval=-3.2, maxval=3.2)])
        f = _sample_frame(k_det, pose, objects, classes)
        clutter = bel.Detections(
            pos=jax.random.uniform(k_clut, (2, 3), minval=-6.0, maxval=6.0).at[:, 2].set(0.5),
            yaw=jnp.zeros(2), label=jax.random.randint(k_clut, (2,), 0, 4), score=jax.random.uniform(k_mask, (2,)),
            mask=jax.random.uniform(k_mask, (2,)) < clutter_rate, object_id=jnp.full(2, -1, jnp.int32))
        f = jax.tree.map(lambda a, c: jnp.concatenate([a, c]), f, clutter)
        b = b.replace(robot=bel.RobotBelief(mean=pose, cov=jnp.eye(4) * robot_var))
        return bel.update(b, f, PARAMS), None

    b, _ = jax.lax.scan(step, bel.init_belief(4, jnp.zeros(4)), jax.random.split(key, _NUM_FRAMES))
    return b


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), pose_scale=st.floats(0.0, 5.0), clutter_rate=st.floats(0.0, 1.0),
       robot_var=st.sampled_from([0.0, 1e-4, 0.05, 1.0]))
def test_tau_keeps_beliefs_valid(seed, pose_scale, clutter_rate, robot_var):
    b = _random_stream(jax.random.PRNGKey(seed), pose_scale, clutter_rate, robot_var)
    chex.assert_tree_all_finite((b.objects.mean, b.objects.cov, b.objects.class_probs, b.objects.yaw_var))
    cov = np.asarray(b.objects.cov, np.float64)
    np.testing.assert_allclose(cov, np.swapaxes(cov, -1, -2), atol=1e-6)
    eig = np.linalg.eigvalsh(cov)
    assert np.all(eig > 0), eig
    np.testing.assert_allclose(np.asarray(b.objects.class_probs).sum(-1), 1.0, atol=1e-5)
    assert np.all(np.asarray(b.objects.yaw_var) > 0)
    assert int(b.dropped) >= 0


def test_a_distance_gate_keeps_a_slot_grown_by_drift_from_taking_a_neighbours_detection():
    """``belief.update(gate_m=...)``: a slot whose covariance grew to metres (drift since it was seen)
    passes the chi-square gate of a detection of another object 2.5 m away and would blur the two;
    with a planar gate of 1.5 m the detection opens a slot of its own instead."""
    b = bel.init_belief(4, jnp.array([0.0, 0.0, 0.4, 0.0]))
    o = b.objects
    o = o.replace(active=o.active.at[0].set(True), mean=o.mean.at[0].set(jnp.array([3.0, 0.0, 1.0])),
                  cov=o.cov.at[0].set(jnp.diag(jnp.array([1.7, 1.7, 0.1]) ** 2)), floor=o.floor.at[0].set(0),
                  class_probs=o.class_probs.at[0].set(jnp.array([0.7, 0.1, 0.1, 0.1])))
    b = b.replace(objects=o)
    det = bel.Detections(pos=jnp.array([[3.0, 2.5, 1.0]]), yaw=jnp.zeros(1), label=jnp.zeros(1, jnp.int32),
                         score=jnp.ones(1), mask=jnp.ones(1, bool), object_id=jnp.full(1, bel.NO_SOURCE, jnp.int32))
    params = SensorParams.default()
    joined = bel.update(b, det, params)
    assert int(joined.objects.active.sum()) == 1 and float(joined.objects.mean[0, 1]) > 0.3  # pulled towards it
    gated = bel.update(b, det, params, gate_m=1.5)
    assert int(gated.objects.active.sum()) == 2
    np.testing.assert_allclose(np.asarray(gated.objects.mean[0]), [3.0, 0.0, 1.0])  # the old slot untouched
    near = bel.Detections(pos=jnp.array([[3.5, 0.4, 1.0]]), yaw=jnp.zeros(1), label=jnp.zeros(1, jnp.int32),
                          score=jnp.ones(1), mask=jnp.ones(1, bool), object_id=jnp.full(1, bel.NO_SOURCE, jnp.int32))
    assert int(bel.update(b, near, params, gate_m=1.5).objects.active.sum()) == 1  # within the gate: joins
    with pytest.raises(ValueError, match="gate_m"):
        bel.update(b, det, params, gate_m=0.0)
