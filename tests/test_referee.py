"""The referee (``sb2g_jax.referee``), the only code that reads the true objects: what the robot
inspects is what stands in front of it, a staircase read at either end."""

import jax
import jax.numpy as jnp
import numpy as np

from sb2g_jax import belief as bel
from sb2g_jax import referee
from sb2g_jax import world


def test_a_staircase_read_at_its_top_end_is_that_staircase():
    """``referee.truth_check``: a stair slot on the floor above at a staircase's top is that staircase."""
    from sb2g_jax.config import STAIRS
    w = world.office(jax.random.PRNGKey(0))
    i = int(np.flatnonzero((np.asarray(w.obj_class) == STAIRS) & np.asarray(w.obj_mask))[0])
    o = bel.init_objects(2)
    top = jnp.concatenate([w.stair_top[i, :2], jnp.array([5.0])])
    o = o.replace(active=o.active.at[0].set(True), mean=o.mean.at[0].set(top), floor=o.floor.at[0].set(1))
    m0 = referee.Metrics(inspected=jnp.zeros(w.obj_pos.shape[0], bool), inspect_time=jnp.full(w.obj_pos.shape[0], jnp.inf),
                    inspect_path=jnp.full(w.obj_pos.shape[0], jnp.inf), false_inspections=jnp.int32(0),
                    closest=jnp.full(w.obj_pos.shape[0], 5.0), path_length=jnp.float32(0.0),
                    failed=jnp.zeros((), bool), detections=jnp.zeros(w.obj_pos.shape[0], jnp.int32))
    m = referee.truth_check(w, m0, o, jnp.int32(0), STAIRS, jnp.int32(1), jnp.bool_(True), 12.0, 1.0)
    assert bool(m.inspected[i]) and int(m.inspected.sum()) == 1 and int(m.false_inspections) == 0
    m = referee.truth_check(w, m0, o, jnp.int32(0), STAIRS, jnp.int32(0), jnp.bool_(True), 12.0, 1.0)
    assert int(m.inspected.sum()) == 0 and int(m.false_inspections) == 1  # not on the bottom floor


def test_inspection_reads_what_stands_in_front_of_the_robot_despite_odometry_drift():
    """``referee.truth_check(frame=...)``: the slot is placed relative to the robot's true pose."""
    w = world.office(jax.random.PRNGKey(0))
    i = int(np.flatnonzero((np.asarray(w.obj_class) == 0) & np.asarray(w.obj_mask))[0])
    obj = np.asarray(w.obj_pos[i])
    true = jnp.array([obj[0] - 1.5, obj[1], 0.4, 0.0])  # 1.5 m in front of the extinguisher
    odom = jnp.array([obj[0] + 3.0, obj[1] - 2.0, 0.4, 0.6])  # drifted by 3.6 m and 0.6 rad
    rel = np.array([1.5, 0.0])  # the object as the robot sees it, in its own frame
    c, s = np.cos(0.6), np.sin(0.6)
    slot_xy = np.asarray(odom[:2]) + np.array([c * rel[0] - s * rel[1], s * rel[0] + c * rel[1]])
    o = bel.init_objects(2)
    o = o.replace(active=o.active.at[0].set(True), mean=o.mean.at[0].set(jnp.array([*slot_xy, obj[2]])),
                  floor=o.floor.at[0].set(int(w.obj_floor[i])))
    n = w.obj_pos.shape[0]
    m0 = referee.Metrics(inspected=jnp.zeros(n, bool), inspect_time=jnp.full(n, jnp.inf), inspect_path=jnp.full(n, jnp.inf),
                    false_inspections=jnp.int32(0), closest=jnp.full(n, 5.0), path_length=jnp.float32(0.0),
                    failed=jnp.zeros((), bool), detections=jnp.zeros(n, jnp.int32))
    args = (w, m0, o, jnp.int32(0), 0, jnp.int32(int(w.obj_floor[i])), jnp.bool_(True), 30.0, 1.0)
    m = referee.truth_check(*args, frame=(odom, true))
    assert bool(m.inspected[i]) and int(m.false_inspections) == 0
    m = referee.truth_check(*args)  # the drifted odometry-frame mean is 3.6 m off the truth
    assert not bool(m.inspected[i]) and int(m.false_inspections) == 1


def test_step_counts_each_objects_detections_staircase_tops_included():
    """``referee.step``'s ``detections`` metric: the real detections per source object (a top end
    counts for its staircase; clutter and padding for none), what tells "lost" from "never in view"."""
    from sb2g_jax import observation as obs
    from sb2g_jax.sim_config import SensorData
    w = world.office(jax.random.PRNGKey(0))
    n = w.obj_pos.shape[0]
    det = obs.empty_detections(6).replace(object_id=jnp.array([0, 1, n + 0, 3, obs.NO_SOURCE, 2 * n - 1], jnp.int32),
                                          mask=jnp.array([True, False, True, True, True, True]))
    pose = jnp.array([1.0, 1.0, 0.4, 0.0])
    sensor = SensorData(true_pose=pose, odom_pose=pose, odom_cov=jnp.eye(4), lidar_angles=jnp.zeros(4),
                        lidar_ranges=jnp.zeros(4), lidar_hit=jnp.zeros(4, bool), detections=det,
                        sensed=jnp.bool_(True), failed=jnp.bool_(False), climbing=jnp.bool_(False))
    m = referee.step(w, referee.init_metrics(w), pose, sensor)
    m = referee.step(w, m, pose, sensor)
    want = np.zeros(n, int)
    want[0], want[3], want[n - 1] = 4, 2, 2
    np.testing.assert_array_equal(np.asarray(m.detections), want)
