"""The robot, described once: its body radius, the clearance worlds assume, its velocity limits.

One frozen record (``RobotModel``) that the planner (``PlannerConfig``), the simulator
(``sim.SimConfig``), navigation (``navigation.follow``) and the world's reachability
(``world.ROBOT_CLEARANCE``) take their numbers from; ``ROBOT`` is the default, a Spot-sized legged
robot with lateral motion. The configs keep their own fields (they are static jit arguments and
study fingerprints record them), with defaults read from ``ROBOT``; build them from another robot
with ``PlannerConfig.for_robot(robot)`` / ``SimConfig.for_robot(robot)``, which set every field
the robot determines, so the planner and the simulator cannot disagree about it.

Three distances, each with its job (Spot is about 1.1 m x 0.5 m):

* ``radius`` 0.3 m: the body as a disc, Spot's half width plus 5 cm. It is the simulator's contact
  sphere and the least clearance a planned path may keep from mapped walls
  (``EpisodeConfig.clearance`` defaults to it and must not be smaller): a wider body would not
  pass doorways the world counts as reachable.
* ``clearance`` 0.35 m (>= ``radius``): the disc a world's reachability assumes when it decides
  which objects a robot can reach (``world.reachability``, the generators' placement, the
  study's episode length); 5 cm more than the body so that what counts as reachable is
  reachable with the controller's and the odometry's errors.
* The velocity limits bound the planner's motion primitives, the simulator's commanded
  velocity and the path follower's output.
"""

from __future__ import annotations

import dataclasses
import math

import chex
import jax.numpy as jnp


@dataclasses.dataclass(frozen=True)
class RobotModel:
    """A planar robot with lateral motion. Plain Python floats: hashable, a static jit argument."""

    radius: float = 0.3  # m: body disc (simulator contact sphere; least path clearance)
    clearance: float = 0.35  # m: disc that world reachability assumes (>= radius)
    max_forward_speed: float = 1.0  # m/s: vx <= this
    max_backward_speed: float = 0.5  # m/s: vx >= -this
    max_lateral_speed: float = 0.5  # m/s: |vy| <= this
    max_yaw_rate: float = 1.0  # rad/s: |wz| <= this

    def validate(self) -> "RobotModel":
        """Checks every field; returns ``self``. Raises ``ValueError`` naming the field."""
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v < 0:
                raise ValueError(f"RobotModel.{f.name} must be a finite number >= 0, got {v!r}")
        if not self.radius > 0:
            raise ValueError(f"RobotModel.radius must be > 0 m, got {self.radius!r}")
        if self.clearance < self.radius:
            raise ValueError(f"RobotModel.clearance ({self.clearance} m) must be at least radius ({self.radius} m)")
        return self


# The default robot (Spot-sized); every default of the configs that describes the robot comes from it.
ROBOT = RobotModel()

LIMIT_FIELDS = ("max_forward_speed", "max_backward_speed", "max_lateral_speed", "max_yaw_rate")


def limits_of(robot: RobotModel) -> dict:
    """The velocity-limit fields of ``robot`` by name (the names ``PlannerConfig`` and ``SimConfig`` share)."""
    return {name: getattr(robot, name) for name in LIMIT_FIELDS}


def velocity_bounds(limits) -> tuple[chex.Array, chex.Array]:
    """``(lo [3], hi [3])`` float32 bounds of ``(vx, vy, wz)``.

    Args:
      limits: anything with the four limit fields (``RobotModel``, ``PlannerConfig``, ``SimConfig``).
    """
    lo = jnp.array([-limits.max_backward_speed, -limits.max_lateral_speed, -limits.max_yaw_rate], jnp.float32)
    hi = jnp.array([limits.max_forward_speed, limits.max_lateral_speed, limits.max_yaw_rate], jnp.float32)
    return lo, hi


def clip_velocity(v: chex.Array, limits) -> chex.Array:
    """A body-frame command ``v [3] = (vx, vy, wz)`` clipped to ``limits`` (see ``velocity_bounds``)."""
    return jnp.stack([jnp.clip(v[0], -limits.max_backward_speed, limits.max_forward_speed),
                      jnp.clip(v[1], -limits.max_lateral_speed, limits.max_lateral_speed),
                      jnp.clip(v[2], -limits.max_yaw_rate, limits.max_yaw_rate)])


__all__ = ["RobotModel", "ROBOT", "LIMIT_FIELDS", "limits_of", "velocity_bounds", "clip_velocity"]
