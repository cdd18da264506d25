"""The simulator's records: its static settings (``SimConfig``), a control command, the simulated
state and what one control step senses; and the MJX import without its Warp notices.

The simulator itself is ``sim`` (its docstring describes the model); ``sim_model`` builds the MJX
models, ``sim_sensing`` casts the LIDAR and camera rays.
"""

from __future__ import annotations

import contextlib
import dataclasses
import io
import logging

import chex
import jax.numpy as jnp

from sb2g_jax.observation import Detections
from sb2g_jax.robot import ROBOT, RobotModel, limits_of


def _import_mjx():
    """``mujoco.mjx``, imported without its notices about optional backends it did not find.

    Importing MJX probes for the Warp backend and prints "Failed to import warp" and "Failed to
    import mujoco_warp" to stdout (mujoco-mjx 3.17), where a command's results go; this library
    never uses Warp. The notices go to this module's logger at DEBUG level instead.
    """
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        from mujoco import mjx
    if out.getvalue().strip():
        logging.getLogger(__name__).debug("importing mujoco.mjx: %s", out.getvalue().strip())
    return mjx


mjx = _import_mjx()

PARK_DEPTH = -1000.0  # z (m) of unused wall boxes


@dataclasses.dataclass(frozen=True)
class SimConfig:
    """Static simulator settings (hashable; changing one recompiles)."""

    physics_dt: float = 0.02  # s, MuJoCo timestep
    control_dt: float = 0.1  # s, one call of step(); a multiple of physics_dt
    sense_every: int = 1  # sensing frame every this many control steps (1 -> 10 Hz)
    robot_radius: float = ROBOT.radius  # m, contact sphere of the Spot-sized robot (module docstring)
    wall_height: float = 2.5  # m
    max_forward_speed: float = ROBOT.max_forward_speed  # m/s
    max_backward_speed: float = ROBOT.max_backward_speed  # m/s
    max_lateral_speed: float = ROBOT.max_lateral_speed  # m/s
    max_yaw_rate: float = ROBOT.max_yaw_rate  # rad/s
    lidar_beams: int = 64  # over 360 degrees
    lidar_range: float = 15.0  # m
    lidar_height: float = 0.5  # m above the floor
    camera_height: float = 0.7  # m above the floor
    los_margin: float = 0.25  # m: a ray hit this close to the object does not occlude it
    clutter_rate: float = 0.05  # expected clutter false positives per sensing frame
    max_clutter: int = 2  # clutter slots per frame
    odom_trans_noise: float = 0.02  # std of the translation error per metre travelled
    odom_rot_noise: float = 0.01  # std of the yaw error per radian turned
    odom_floor_noise: float = 1e-3  # std added every control step (m and rad)
    stair_pos_tolerance: float = 0.3  # m: largest approach error a climb survives
    stair_yaw_tolerance: float = 0.25  # rad
    climb_speed: float = 0.5  # m/s along the staircase
    contact_boxes: int = 8  # wall boxes in the physics model: the nearest ones to the robot, chosen every step
    # MuJoCo's constraint solver caps (its defaults are 100 and 50). A sphere against a few boxes
    # converges in a handful of Newton steps, so the caps do not change a trajectory; under vmap
    # the solver's loops run for the slowest robot of the batch, so the caps set the cost
    # (benchmarks/RESULTS.md, "Incidents behind the closed loop's rules").
    solver_iterations: int = 4
    solver_ls_iterations: int = 8

    @classmethod
    def for_robot(cls, robot: RobotModel, **kwargs) -> "SimConfig":
        """A config whose contact sphere (``robot.radius``) and velocity limits are ``robot``'s;
        ``kwargs`` set the other fields."""
        return cls(robot_radius=robot.validate().radius, **limits_of(robot), **kwargs)

    def validate(self) -> "SimConfig":
        """Raises ``ValueError`` naming the field when a setting is out of range."""
        positive = ("physics_dt", "control_dt", "robot_radius", "wall_height", "lidar_range", "climb_speed")
        for name in positive:
            if not getattr(self, name) > 0:
                raise ValueError(f"SimConfig.{name} must be > 0, got {getattr(self, name)!r}")
        for name in ("sense_every", "lidar_beams", "max_clutter", "contact_boxes", "solver_iterations",
                     "solver_ls_iterations"):
            v = getattr(self, name)
            if not (isinstance(v, int) and v >= 1):
                raise ValueError(f"SimConfig.{name} must be an int >= 1, got {v!r}")
        for name in ("max_forward_speed", "max_backward_speed", "max_lateral_speed", "max_yaw_rate", "clutter_rate",
                     "odom_trans_noise", "odom_rot_noise", "odom_floor_noise", "los_margin",
                     "stair_pos_tolerance", "stair_yaw_tolerance"):
            if not getattr(self, name) >= 0:
                raise ValueError(f"SimConfig.{name} must be >= 0, got {getattr(self, name)!r}")
        ratio = self.control_dt / self.physics_dt
        if abs(ratio - round(ratio)) > 1e-6:
            raise ValueError(f"SimConfig.control_dt ({self.control_dt}) must be a multiple of physics_dt ({self.physics_dt})")
        if self.clutter_rate > self.max_clutter:
            raise ValueError(f"SimConfig.clutter_rate must be <= max_clutter ({self.max_clutter}), got {self.clutter_rate}")
        return self

    @property
    def substeps(self) -> int:
        return int(round(self.control_dt / self.physics_dt))


@chex.dataclass(frozen=True)
class Control:
    """One control command."""

    velocity: chex.Array  # [3] (vx, vy, wz) in the robot frame
    climb: chex.Array  # [] bool: start climbing the staircase `stair`
    stair: chex.Array  # [] int32 object index of the staircase; -1: the nearest one

    @classmethod
    def move(cls, velocity) -> "Control":
        return cls(velocity=jnp.asarray(velocity, jnp.float32), climb=jnp.zeros((), bool), stair=jnp.zeros((), jnp.int32))


@chex.dataclass(frozen=True)
class SimState:
    """Dynamic state of one simulated world."""

    data: mjx.Data  # MuJoCo MJX physics state
    odom_pose: chex.Array  # [4] odometry estimate of the robot pose
    odom_cov: chex.Array  # [4, 4] its covariance
    key: chex.PRNGKey  # consumed by every step
    time: chex.Array  # [] s
    step_count: chex.Array  # [] int32
    climbing: chex.Array  # [] bool
    climb_from: chex.Array  # [4] pose at the start of the climb
    climb_to: chex.Array  # [4] pose at its end
    climb_elapsed: chex.Array  # [] s
    climb_duration: chex.Array  # [] s
    climbs: chex.Array  # [O] int32 completed traversals of each staircase
    failed: chex.Array  # [] bool: a climb failed (catastrophic; the robot stops)


@chex.dataclass(frozen=True)
class SensorData:
    """What one control step senses (masked out when no frame was taken)."""

    true_pose: chex.Array  # [4] ground truth (for metrics; a robot does not see it)
    odom_pose: chex.Array  # [4]
    odom_cov: chex.Array  # [4, 4]
    lidar_angles: chex.Array  # [B] beam angles relative to the heading
    lidar_ranges: chex.Array  # [B] m (lidar_range where nothing was hit)
    lidar_hit: chex.Array  # [B] bool
    detections: Detections  # [M = 2 O + max_clutter] padded (objects, stair tops, clutter), world frame through the odometry
    sensed: chex.Array  # [] bool: a sensing frame was taken this step
    failed: chex.Array  # [] bool
    climbing: chex.Array  # [] bool
