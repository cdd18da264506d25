"""The robot's own stages (``sb2g_jax.agent``): the arrival end of a staircase marked traversed,
odometry drift grown into the belief, rejected slots reopened."""

import jax.numpy as jnp
import numpy as np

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
