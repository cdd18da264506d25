"""One robot model (``robot.RobotModel``) behind the planner, the simulator, navigation and the
world's reachability. Exact comparisons: the configs copy the record's floats."""

import dataclasses

import jax
import numpy as np
import pytest

from sb2g_jax import PlannerConfig, bnb, episode, navigation, robot, sim, world
from sb2g_jax.robot import ROBOT, RobotModel


def test_every_default_comes_from_the_robot_model():
    planner, simc = PlannerConfig(), sim.SimConfig()
    for name in robot.LIMIT_FIELDS:
        assert getattr(planner, name) == getattr(ROBOT, name) == getattr(simc, name), name
    assert simc.robot_radius == ROBOT.radius == episode.EpisodeConfig().clearance
    assert world.ROBOT_CLEARANCE == ROBOT.clearance >= ROBOT.radius
    import inspect

    params = inspect.signature(navigation.follow).parameters
    assert params["max_forward"].default == ROBOT.max_forward_speed
    assert params["max_yaw_rate"].default == ROBOT.max_yaw_rate


def test_configs_for_another_robot():
    fast = RobotModel(radius=0.25, clearance=0.3, max_forward_speed=1.5, max_backward_speed=0.4,
                      max_lateral_speed=0.3, max_yaw_rate=2.0)
    planner, simc = PlannerConfig.for_robot(fast, horizon=4), sim.SimConfig.for_robot(fast, lidar_beams=32)
    assert planner.horizon == 4 and simc.lidar_beams == 32 and simc.robot_radius == 0.25
    assert robot.limits_of(fast) == {k: getattr(planner, k) for k in robot.LIMIT_FIELDS} \
        == {k: getattr(simc, k) for k in robot.LIMIT_FIELDS}
    prims = np.asarray(bnb.motion_primitives(jax.random.key(0), planner))
    lo, hi = (np.asarray(b) for b in robot.velocity_bounds(fast))
    assert np.all(prims >= lo) and np.all(prims <= hi)


@pytest.mark.parametrize("field, value, match", [("radius", 0.0, "radius"), ("clearance", 0.2, "clearance"),
                                                 ("max_yaw_rate", float("nan"), "max_yaw_rate"),
                                                 ("max_forward_speed", -1.0, "max_forward_speed")])
def test_validation_names_the_field(field, value, match):
    with pytest.raises(ValueError, match=match):
        dataclasses.replace(ROBOT, **{field: value}).validate()


def test_clip_velocity_is_the_box():
    v = np.array([3.0, -2.0, 5.0], np.float32)
    out = np.asarray(robot.clip_velocity(v, ROBOT))
    np.testing.assert_array_equal(out, [ROBOT.max_forward_speed, -ROBOT.max_lateral_speed, ROBOT.max_yaw_rate])
