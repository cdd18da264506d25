"""MuJoCo MJX simulator of a World: batched physics, ray-cast LIDAR and cameras, a lying detector.

Functional API for one world (callers ``vmap`` over worlds of the same padded size):

* ``reset(world, key, *, config) -> SimState``
* ``step(world, state, control, *, params, config) -> (SimState, SensorData)``

Models. Two MJCF templates, filled from ``world.wall_boxes`` (traced arrays) at every step by
writing the MJX models' ``geom_pos`` / ``geom_size`` / ``geom_rbound``, so one compiled step serves
every world of a padded size class and a batch of different floor plans is just a ``vmap`` over
worlds: the *physics* model holds the robot and the ``contact_boxes`` wall boxes of its floor
nearest to it (exact point-to-rectangle distance, re-chosen every control step: the narrow phase
against a whole building's boxes is what makes a naive model slow, and a robot moving at most
0.1 m per control step cannot reach a farther box); the *sensing* model holds every box of the
world (``F * NB`` geoms) for ``mjx.ray``. Unused boxes are parked 1 km below the building, out of
every contact and ray. The MJCFs carry one material (``mjx.ray`` needs one, DESIGN section 9).

Robot. A Spot-sized robot (1.1 m x 0.5 m) as a sphere of radius ``robot_radius`` (the robot
model's ``radius``, ``robot.ROBOT``: 0.3 m, Spot's half width plus 5 cm) for contacts: MJX sphere-box contacts are several times cheaper than box-box
(DESIGN section 9), and the sphere is the robot's clearance disc. It must fit inside the clearance
the planner keeps (``EpisodeConfig.clearance``) and the world's reachability assumes
(``world.ROBOT_CLEARANCE``): with 0.4 m the sphere did not pass the 0.7-0.8 m doorways that the
world counted as reachable, and on real floor plans robots stood pushing at them. Joints: slide x, slide y, slide z, hinge yaw; no
gravity (legged locomotion is abstracted to planar velocity control). Each physics step the
commanded body-frame velocity ``(vx, vy, wz)`` (clipped to the robot's limits) is written to
``qvel`` and MJX resolves wall contacts, so a robot driven into a wall slides along it and stops
at it. The height is kinematic: ``z = floor * floor_height + robot_radius`` except while climbing.

Stairs. ``Control.climb`` with ``Control.stair`` (an object index) starts the kinematic stair
mode: the robot must stand at the staircase's approach pose (bottom: the stair object's position
facing its climbing direction; top: ``stair_top`` facing down) within ``stair_pos_tolerance`` and
``stair_yaw_tolerance``; otherwise the climb fails, ``failed`` is set and the robot stops for the
rest of the episode (catastrophic, as in the paper). A climb moves the robot linearly to the
other end over ``stair_length / climb_speed`` seconds.

Sensing (every ``sense_every`` control steps, default 10 Hz): a planar LIDAR by ``mjx.ray``; for
every object of the robot's floor inside a camera cone (``observation.geometry`` at the true
pose) one ``mjx.ray`` towards it checks the line of sight (clear when nothing is hit closer than
``distance - los_margin``); a detection is drawn from the observation model
(``observation.sample_detection``); plus clutter: ``max_clutter`` slots, each a false positive
with probability ``clutter_rate / max_clutter`` (so ``clutter_rate`` is the expected number of
clutter detections per frame), placed in a random camera's cone on the visible free space (a
uniform fraction of the free distance along a random bearing, capped at ``max_range``), labelled
by the confusion row of ``OTHER`` and scored by the ``OTHER`` score model. A staircase is seen
from both of its ends: from its bottom floor as the stair object (its position, yaw the climbing
direction) and from the floor above as its top end (``stair_top``'s position at that floor's
height, yaw the direction *down* the stairs, class ``STAIRS``), so a robot can find a staircase
to descend as it finds one to climb. Detections are reported in the world frame *through the
odometry estimate* (what a robot's detector would report), in the ``observation.Detections`` format
with ``object_id`` the world's object index ``i`` for an object, ``O + i`` for the top end of
staircase ``i`` (``O`` = ``obj_pos.shape[0]``) and ``-1`` for clutter; ``M = 2 O + max_clutter``.

Odometry. The true body-frame increment of each control step is corrupted with Gaussian noise
(``odom_trans_noise`` per metre travelled and ``odom_rot_noise`` per radian turned, plus a small
floor) and integrated into ``odom_pose``; ``odom_cov`` is propagated to first order. Everything
random comes from ``SimState.key``: the same key gives the same trajectory and detections bit for
bit.
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import io
import logging
from typing import NamedTuple, Optional, Union

import chex
import jax
import jax.numpy as jnp
import mujoco

from sb2g_jax import observation as obs
from sb2g_jax.config import OTHER, STAIRS, SensorParams
from sb2g_jax.floors import floor_index
from sb2g_jax.observation import Detections, empty_detections, wrap_angle
from sb2g_jax.robot import ROBOT, RobotModel, clip_velocity, limits_of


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
    # converges in a handful of Newton steps; under vmap the solver's loops run for the slowest
    # robot of the batch, so the caps set the cost: with 4 / 8 the physics is 3.3x faster on the
    # CPU and its trajectories are bit-identical (64 robots x 100 steps into walls).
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


class _Template(NamedTuple):
    model: mjx.Model
    num_boxes: int


def _box_geoms(num_boxes: int) -> str:
    return "\n".join(
        f'    <geom name="wall{i}" type="box" pos="0 0 {PARK_DEPTH - 10.0 * i}" size="0.1 0.1 0.1" material="wall"/>'
        for i in range(num_boxes))


def _contact_mjcf(config: SimConfig) -> str:
    """The physics model: the robot and ``contact_boxes`` wall boxes (the nearest ones, set every step)."""
    r = config.robot_radius
    return f"""<mujoco model="sb2g_robot">
  <option timestep="{config.physics_dt}" gravity="0 0 0" integrator="implicitfast"
          iterations="{config.solver_iterations}" ls_iterations="{config.solver_ls_iterations}"/>
  <asset><material name="wall" rgba="0.7 0.7 0.7 1"/></asset>
  <worldbody>
{_box_geoms(config.contact_boxes)}
    <body name="robot" pos="0 0 {r}">
      <joint name="x" type="slide" axis="1 0 0" damping="0"/>
      <joint name="y" type="slide" axis="0 1 0" damping="0"/>
      <joint name="z" type="slide" axis="0 0 1" damping="0"/>
      <joint name="yaw" type="hinge" axis="0 0 1" damping="0"/>
      <geom name="robot" type="sphere" size="{r}" mass="32" material="wall"/>
    </body>
  </worldbody>
</mujoco>"""


def _ray_mjcf(num_boxes: int) -> str:
    """The sensing model: every wall box of the world, no robot (rays start at the robot)."""
    return f"""<mujoco model="sb2g_walls">
  <asset><material name="wall" rgba="0.7 0.7 0.7 1"/></asset>
  <worldbody>
{_box_geoms(num_boxes)}
  </worldbody>
</mujoco>"""


def _device():
    # MJX's default device is jax.devices()[0], which in a multi-process job is process 0's: the
    # constants of another process's programs must live on its own devices (the same one otherwise).
    return jax.local_devices()[0]


def _put(xml: str, num_boxes: int) -> _Template:
    mjm = mujoco.MjModel.from_xml_string(xml)
    # Templates are cached across traces, so their arrays must be concrete even when the first
    # call happens inside jit.
    with jax.ensure_compile_time_eval():
        model = mjx.put_model(mjm, device=_device())
    return _Template(model=model, num_boxes=num_boxes)


@functools.lru_cache(maxsize=16)
def _contact_template(config: SimConfig) -> _Template:
    return _put(_contact_mjcf(config), config.contact_boxes)


@functools.lru_cache(maxsize=16)
def _ray_template(num_boxes: int) -> _Template:
    return _put(_ray_mjcf(num_boxes), num_boxes)


def mjcf(world, config: SimConfig = SimConfig()) -> tuple[str, str]:
    """The MJCF texts ``(physics, sensing)`` of a world's size class (boxes are placed at run time)."""
    return _contact_mjcf(config), _ray_mjcf(_num_boxes(world))


def _num_boxes(world) -> int:
    f, nb = world.wall_boxes.shape[-3], world.wall_boxes.shape[-2]
    return int(f * nb)


def _box_arrays(world, config: SimConfig):
    """Centres ``[F*NB, 3]``, half sizes ``[F*NB, 3]``, mask and floor of every wall box."""
    boxes = world.wall_boxes.reshape(-1, 4)  # (x0, y0, x1, y1)
    mask = world.wall_mask.reshape(-1)
    num_floors = world.wall_boxes.shape[-3]
    floor_of_box = jnp.repeat(jnp.arange(num_floors), world.wall_boxes.shape[-2])
    half_h = 0.5 * config.wall_height
    centre = jnp.stack([0.5 * (boxes[:, 0] + boxes[:, 2]), 0.5 * (boxes[:, 1] + boxes[:, 3]),
                        floor_of_box * world.floor_height + half_h], -1)
    half = jnp.stack([0.5 * jnp.abs(boxes[:, 2] - boxes[:, 0]), 0.5 * jnp.abs(boxes[:, 3] - boxes[:, 1]),
                      jnp.full(boxes.shape[0], half_h)], -1)
    return centre, jnp.maximum(half, 1e-3), mask, floor_of_box


def _place(m: mjx.Model, n: int, centre, half, mask) -> mjx.Model:
    parked = jnp.stack([jnp.zeros(n), jnp.zeros(n), PARK_DEPTH - 10.0 * jnp.arange(n)], -1)
    pos = jnp.where(mask[:, None], centre, parked)
    size = jnp.where(mask[:, None], half, 0.1)
    geom_pos = m.geom_pos.at[:n].set(pos.astype(m.geom_pos.dtype))
    geom_size = m.geom_size.at[:n].set(size.astype(m.geom_size.dtype))
    geom_rbound = m.geom_rbound.at[:n].set(jnp.linalg.norm(size, axis=-1).astype(m.geom_rbound.dtype))
    return m.replace(geom_pos=geom_pos, geom_size=geom_size, geom_rbound=geom_rbound)


def world_model(world, config: SimConfig = SimConfig()) -> mjx.Model:
    """The sensing model of one world: every wall box, placed (``world`` may be traced)."""
    centre, half, mask, _ = _box_arrays(world, config)
    return _place(_ray_template(_num_boxes(world)).model, _num_boxes(world), centre, half, mask)


def _ray_data(m: mjx.Model) -> mjx.Data:
    """Data for ray casts against the static boxes (positions are the model's, orientations identity)."""
    d = mjx.make_data(m, device=_device())
    n = m.geom_pos.shape[0]
    return d.replace(geom_xpos=m.geom_pos, geom_xmat=jnp.broadcast_to(jnp.eye(3, dtype=m.geom_pos.dtype), (n, 3, 3)))


def contact_model(world, pose: chex.Array, config: SimConfig = SimConfig()) -> mjx.Model:
    """The physics model around ``pose``: the ``contact_boxes`` wall boxes of its floor nearest to it.

    A narrow phase against every box of a building is what makes a naive MJX model slow; the
    robot moves at most ``max_forward_speed * control_dt`` per control step, so boxes beyond the
    ``contact_boxes``-th nearest (exact planar point-to-rectangle distance) cannot be touched
    within it unless that many boxes crowd within the robot's reach (``contact_boxes`` default 8;
    the simulator tests check walls hold).
    """
    centre, half, mask, floor_of_box = _box_arrays(world, config)
    floor = floor_of(world, pose)
    dx = jnp.maximum(jnp.abs(pose[0] - centre[:, 0]) - half[:, 0], 0.0)
    dy = jnp.maximum(jnp.abs(pose[1] - centre[:, 1]) - half[:, 1], 0.0)
    dist = jnp.where(mask & (floor_of_box == floor), jnp.hypot(dx, dy), jnp.inf)
    k = config.contact_boxes
    neg, idx = jax.lax.top_k(-dist, k)
    near = jnp.isfinite(neg)
    return _place(_contact_template(config).model, k, centre[idx], half[idx], near)


def true_pose(state: SimState) -> chex.Array:
    """The robot's true pose ``[4]`` (x, y, z, yaw)."""
    q = state.data.qpos
    return jnp.stack([q[0], q[1], q[2], wrap_angle(q[3])])


def floor_of(world, pose: chex.Array) -> chex.Array:
    """Floor index of a pose (int32)."""
    return floor_index(pose[2], world.floor_height)


def reset(world, key: chex.PRNGKey, *, config: SimConfig = SimConfig()) -> SimState:
    """Places the robot at ``world.start_pose`` (known odometry start). Consumes ``key``."""
    start = world.start_pose
    floor = floor_of(world, start)
    z = floor * world.floor_height + config.robot_radius
    m = contact_model(world, start, config)
    qpos = jnp.stack([start[0], start[1], z, start[3]]).astype(m.qpos0.dtype)
    d = mjx.make_data(m, device=_device()).replace(qpos=qpos)
    d = mjx.kinematics(m, d)
    pose = jnp.stack([start[0], start[1], z, start[3]])
    num_obj = world.obj_pos.shape[-2]
    return SimState(data=d, odom_pose=pose, odom_cov=jnp.zeros((4, 4)), key=key, time=jnp.zeros(()),
                    step_count=jnp.zeros((), jnp.int32), climbing=jnp.zeros((), bool), climb_from=pose,
                    climb_to=pose, climb_elapsed=jnp.zeros(()), climb_duration=jnp.ones(()),
                    climbs=jnp.zeros(num_obj, jnp.int32), failed=jnp.zeros((), bool))


def _as_control(control: Union[Control, chex.Array]) -> Control:
    if isinstance(control, Control):
        return control
    v = jnp.asarray(control)
    if v.shape[-1:] != (3,):
        raise ValueError(f"control must be a sim.Control or a (vx, vy, wz) array of shape (3,), got shape {v.shape}")
    return Control.move(v)


def _start_climb(world, state: SimState, pose: chex.Array, control: Control, config: SimConfig):
    """Checks the approach pose and returns (start, fail, from, to, duration)."""
    floor = floor_of(world, pose)
    # stair < 0: the staircase whose end on this floor is nearest (the robot does not know the
    # world's object indices, only where it believes a staircase is).
    is_stair_all = (world.obj_class == STAIRS) & world.obj_mask
    end_xy = jnp.where((world.obj_floor == floor)[:, None], world.obj_pos[:, :2], world.stair_top[:, :2])
    end_ok = is_stair_all & ((world.obj_floor == floor) | (world.obj_floor + 1 == floor))
    nearest = jnp.argmin(jnp.where(end_ok, jnp.linalg.norm(end_xy - pose[:2], axis=-1), jnp.inf))
    s = jnp.where(control.stair < 0, nearest, jnp.clip(control.stair, 0, world.obj_pos.shape[-2] - 1))
    is_stair = (world.obj_class[s] == STAIRS) & world.obj_mask[s]
    bottom_floor = world.obj_floor[s]
    bottom = jnp.concatenate([world.obj_pos[s, :2], (bottom_floor * world.floor_height + config.robot_radius)[None],
                              world.obj_yaw[s][None]])
    top = world.stair_top[s]
    top = top.at[2].set((bottom_floor + 1) * world.floor_height + config.robot_radius)
    going_up = floor == bottom_floor
    going_down = floor == bottom_floor + 1
    approach = jnp.where(going_up, bottom, top.at[3].set(wrap_angle(top[3] + jnp.pi)))
    goal = jnp.where(going_up, top, bottom.at[3].set(wrap_angle(bottom[3] + jnp.pi)))
    pos_err = jnp.linalg.norm(pose[:2] - approach[:2])
    yaw_err = jnp.abs(wrap_angle(pose[3] - approach[3]))
    aligned = (pos_err <= config.stair_pos_tolerance) & (yaw_err <= config.stair_yaw_tolerance)
    request = control.climb & ~state.climbing & ~state.failed
    ok = request & is_stair & (going_up | going_down) & aligned
    fail = request & ~ok
    duration = jnp.maximum(world.stair_length[s], 1e-3) / config.climb_speed
    return ok, fail, pose, goal, duration, s


def _odometry(key, state: SimState, pose0, pose1, config: SimConfig, scale=1.0):
    """Noisy body-frame increment integrated into the odometry estimate (first-order covariance)."""
    c0, s0 = jnp.cos(pose0[3]), jnp.sin(pose0[3])
    dxw, dyw = pose1[0] - pose0[0], pose1[1] - pose0[1]
    d_body = jnp.stack([c0 * dxw + s0 * dyw, -s0 * dxw + c0 * dyw])
    d_yaw = wrap_angle(pose1[3] - pose0[3])
    dist = jnp.linalg.norm(d_body)
    std_t = scale * (config.odom_trans_noise * dist + config.odom_floor_noise)
    std_r = scale * (config.odom_rot_noise * jnp.abs(d_yaw) + config.odom_floor_noise)
    n = jax.random.normal(key, (3,))
    d_body_n = d_body + std_t * n[:2]
    d_yaw_n = d_yaw + std_r * n[2]
    est = state.odom_pose
    ce, se = jnp.cos(est[3]), jnp.sin(est[3])
    dx = ce * d_body_n[0] - se * d_body_n[1]
    dy = se * d_body_n[0] + ce * d_body_n[1]
    new = jnp.stack([est[0] + dx, est[1] + dy, pose1[2], wrap_angle(est[3] + d_yaw_n)])
    jac = jnp.eye(4).at[0, 3].set(-dy).at[1, 3].set(dx)
    rot = jnp.array([[ce, -se], [se, ce]])
    q_xy = rot @ (jnp.eye(2) * std_t ** 2) @ rot.T
    q = jnp.zeros((4, 4)).at[:2, :2].set(q_xy).at[3, 3].set(std_r ** 2)
    cov = jac @ state.odom_cov @ jac.T + q
    return new, 0.5 * (cov + cov.T)


def to_odom_frame(true_p, odom_p, z_pos, z_yaw):
    """Re-expresses a world point ``z_pos [3]`` and yaw seen from pose ``true_p`` through pose ``odom_p``.

    (The same point relative to the robot, placed at the other pose; swapping the poses undoes it.)
    Returns ``(pos [3], yaw [])``.
    """
    c, s = jnp.cos(true_p[3]), jnp.sin(true_p[3])
    rel = z_pos[:2] - true_p[:2]
    body = jnp.stack([c * rel[0] + s * rel[1], -s * rel[0] + c * rel[1]])
    ce, se = jnp.cos(odom_p[3]), jnp.sin(odom_p[3])
    xy = odom_p[:2] + jnp.stack([ce * body[0] - se * body[1], se * body[0] + ce * body[1]])
    z = z_pos[2] - true_p[2] + odom_p[2]
    return jnp.concatenate([xy, z[None]]), wrap_angle(z_yaw - true_p[3] + odom_p[3])


def lidar_angles(config: SimConfig) -> chex.Array:
    """Beam angles ``[B]`` relative to the heading, evenly over 360 degrees."""
    return jnp.arange(config.lidar_beams) * (2.0 * jnp.pi / config.lidar_beams) - jnp.pi


def _lidar(m, d, pose, floor_z, config: SimConfig):
    angles = lidar_angles(config)
    origin = jnp.stack([pose[0], pose[1], floor_z + config.lidar_height])
    vecs = jnp.stack([jnp.cos(angles + pose[3]), jnp.sin(angles + pose[3]), jnp.zeros_like(angles)], -1)
    dist, _ = jax.vmap(lambda v: mjx.ray(m, d, origin, v))(vecs)
    hit = (dist >= 0) & (dist <= config.lidar_range)
    return angles, jnp.where(hit, dist, config.lidar_range), hit


def _detect_objects(key, m, d, world, pose, floor, params, config: SimConfig):
    """Detections of the world's objects from the true pose (before the odometry re-expression)."""
    num_obj = world.obj_pos.shape[-2]
    # Objects keep the key stream they always had; staircase top ends get their own.
    keys = jnp.concatenate([jax.random.split(key, num_obj), jax.random.split(jax.random.fold_in(key, 1), num_obj)])
    cam = jnp.stack([pose[0], pose[1], floor * world.floor_height + config.camera_height])

    def one(k, y, yaw, cls, on_floor):
        geo = obs.geometry(params, pose, y)
        vec = y - cam
        dist_cam = jnp.linalg.norm(vec)
        hit, _ = mjx.ray(m, d, cam, vec / jnp.maximum(dist_cam, 1e-6))
        clear = (hit < 0) | (hit >= dist_cam - config.los_margin)
        det = obs.sample_detection(k, params, pose, y, yaw, cls)
        return det.replace(mask=det.mask & clear & on_floor & geo.in_cone)

    on_floor = world.obj_mask & (world.obj_floor == floor)
    # Top ends of the staircases, seen from the floor above their bottom.
    top_on = world.obj_mask & (world.obj_class == STAIRS) & (world.obj_floor + 1 == floor)
    top_pos = jnp.concatenate([world.stair_top[:, :2], ((world.obj_floor + 1) * world.floor_height)[:, None]], -1)
    top_yaw = wrap_angle(world.stair_top[:, 3] + jnp.pi)
    pos = jnp.concatenate([world.obj_pos, top_pos.astype(world.obj_pos.dtype)])
    yaw = jnp.concatenate([world.obj_yaw, top_yaw.astype(world.obj_yaw.dtype)])
    cls = jnp.concatenate([world.obj_class, jnp.full(num_obj, STAIRS, world.obj_class.dtype)])
    return jax.vmap(one)(keys, pos, yaw, cls, jnp.concatenate([on_floor, top_on]))


def _clutter(key, m, d, pose, floor_base, params: SensorParams, clutter_rate, config: SimConfig):
    """``max_clutter`` false-positive slots, each real with probability ``clutter_rate / max_clutter``.

    A false positive appears on something the camera sees: at a uniform fraction of the free
    distance along a random bearing in a random camera's cone (one ray, capped at ``max_range``).
    """
    k = config.max_clutter
    k_on, k_cam, k_bear, k_dist, k_z, k_lab, k_score, k_yaw = jax.random.split(key, 8)
    on = jax.random.uniform(k_on, (k,)) < (clutter_rate / k)
    cam = jax.random.randint(k_cam, (k,), 0, params.cam_yaw.shape[-1])
    bearing = params.cam_yaw[cam] + jax.random.uniform(k_bear, (k,), minval=-1.0, maxval=1.0) * params.cam_half_fov[cam]
    ang = pose[3] + bearing
    origin = jnp.stack([pose[0], pose[1], floor_base + config.camera_height])
    vecs = jnp.stack([jnp.cos(ang), jnp.sin(ang), jnp.zeros_like(ang)], -1)
    free, _ = jax.vmap(lambda v: mjx.ray(m, d, origin, v))(vecs)
    reach = jnp.where(free >= 0, jnp.minimum(free, params.max_range), params.max_range)
    dist = jnp.maximum(jax.random.uniform(k_dist, (k,)) * reach, jnp.minimum(0.5, reach))
    z = floor_base + jax.random.uniform(k_z, (k,), minval=0.2, maxval=2.0)
    pos = jnp.stack([pose[0] + dist * jnp.cos(ang), pose[1] + dist * jnp.sin(ang), z], -1)
    label = jax.random.categorical(k_lab, jnp.log(params.confusion[OTHER]), shape=(k,)).astype(jnp.int32)
    d3 = jnp.linalg.norm(pos - pose[:3], axis=-1)
    mu = jax.vmap(lambda dd: obs.score_mean(params, dd)[OTHER])(d3)
    score = jnp.clip(mu + params.score_sigma * jax.random.normal(k_score, (k,)), 0.0, 1.0)
    yaw = jax.random.uniform(k_yaw, (k,), minval=-jnp.pi, maxval=jnp.pi)
    return on, pos, yaw, label, score


def _sense(world, pose1, odom_pose, frame, k_det, k_clut, params, clutter_rate, config: SimConfig, sense: bool):
    """The step's LIDAR scan and camera detections from the true pose ``pose1``: ``(angles, ranges,
    hit, Detections)``; detections in the odometry frame, real where ``frame`` (a frame was taken:
    on the schedule, not climbing, not failed). ``sense`` False (static): no ray is cast."""
    floor = floor_of(world, pose1)
    floor_base = floor * world.floor_height
    num_obj = world.obj_pos.shape[-2]
    ids = jnp.concatenate([jnp.arange(2 * num_obj, dtype=jnp.int32), jnp.full(config.max_clutter, obs.NO_SOURCE, jnp.int32)])
    if not sense:
        angles = lidar_angles(config)
        return (angles, jnp.full(angles.shape, config.lidar_range, jnp.float32), jnp.zeros(angles.shape, bool),
                empty_detections(ids.shape[0]).replace(object_id=ids))
    m_ray = world_model(world, config)
    d_ray = _ray_data(m_ray)
    with jax.named_scope("sim_sense"):
        angles, ranges, hit = _lidar(m_ray, d_ray, pose1, floor_base, config)
        det = _detect_objects(k_det, m_ray, d_ray, world, pose1, floor, params, config)
        c_on, c_pos, c_yaw, c_label, c_score = _clutter(k_clut, m_ray, d_ray, pose1, floor_base, params, clutter_rate,
                                                         config)
        pos = jnp.concatenate([det.pos, c_pos])
        yaw = jnp.concatenate([det.yaw, c_yaw])
        pos, yaw = jax.vmap(lambda p, y: to_odom_frame(pose1, odom_pose, p, y))(pos, yaw)
        detections = Detections(
            pos=pos, yaw=yaw, label=jnp.concatenate([det.label, c_label]),
            score=jnp.concatenate([det.score, c_score]),
            mask=jnp.concatenate([det.mask, c_on]) & frame, object_id=ids)
    return angles, ranges, hit, detections


def step(world, state: SimState, control, *, params: Optional[SensorParams] = None,
         config: SimConfig = SimConfig(), clutter_rate=None, odom_noise_scale=None, sense: bool = True):
    """Advances one control period (``config.control_dt``) and senses.

    Args:
      world: the ``World`` (may be a vmapped batch element).
      state: the ``SimState``; its key is consumed.
      control: a ``Control`` or a ``(vx, vy, wz)`` array (robot frame, clipped to the limits).
      params: the sensor model of the simulated detector (default ``SensorParams.default()``).
      config: static simulator settings.
      clutter_rate: expected clutter detections per frame, overriding ``config.clutter_rate``; may be
        traced (a study can sweep it), must stay in ``[0, config.max_clutter]``.
      odom_noise_scale: factor on every odometry noise constant (default 1; may be traced; 0 gives
        perfect odometry, e.g. for an oracle that knows where it is).
      sense: static Python bool. ``True`` (default): a frame is taken when the schedule says so
        (``step_count % sense_every == 0``). ``False``: no frame this step whatever the schedule,
        and the ray casts are not computed at all (``sensed`` False, no LIDAR hits, no
        detections) -- for callers that know the step is off the schedule and want its cost saved.
        The physics, odometry and keys are the same either way.

    Returns:
      ``(new_state, SensorData)``.
    """
    if not isinstance(sense, bool):
        raise TypeError(f"sim.step: sense must be a Python bool (static), got {type(sense).__name__}")
    params = SensorParams.default() if params is None else params
    clutter_rate = config.clutter_rate if clutter_rate is None else clutter_rate
    control = _as_control(control)
    key, k_odom, k_det, k_clut = jax.random.split(state.key, 4)
    pose0 = true_pose(state)
    m = contact_model(world, pose0, config)

    with jax.named_scope("sim_climb"):
        start, fail, c_from, c_to, c_dur, stair = _start_climb(world, state, pose0, control, config)
        climbing = state.climbing | start
        climb_from = jnp.where(start, c_from, state.climb_from)
        climb_to = jnp.where(start, c_to, state.climb_to)
        duration = jnp.where(start, c_dur, state.climb_duration)
        elapsed = jnp.where(start, 0.0, state.climb_elapsed)
        failed = state.failed | fail

    velocity = jnp.where(climbing | failed, 0.0, clip_velocity(control.velocity, config))

    def physics(d, _):
        yaw = d.qpos[3]
        c, s = jnp.cos(yaw), jnp.sin(yaw)
        qvel = jnp.stack([c * velocity[0] - s * velocity[1], s * velocity[0] + c * velocity[1],
                          jnp.zeros(()), velocity[2]]).astype(d.qvel.dtype)
        return mjx.step(m, d.replace(qvel=qvel)), None

    with jax.named_scope("sim_step"):
        d, _ = jax.lax.scan(physics, state.data, None, length=config.substeps)

    # Kinematic height; climbing interpolates the whole pose.
    elapsed = jnp.where(climbing, elapsed + config.control_dt, elapsed)
    frac = jnp.clip(elapsed / duration, 0.0, 1.0)
    climb_pose = climb_from + frac * (climb_to - climb_from)
    climb_pose = climb_pose.at[3].set(wrap_angle(climb_from[3] + frac * wrap_angle(climb_to[3] - climb_from[3])))
    floor_z = floor_of(world, pose0) * world.floor_height + config.robot_radius
    qpos = jnp.where(climbing, climb_pose, d.qpos.at[2].set(floor_z))
    qvel = jnp.where(climbing, 0.0, d.qvel)
    d = d.replace(qpos=qpos.astype(d.qpos.dtype), qvel=qvel.astype(d.qvel.dtype))
    done_climb = climbing & (frac >= 1.0)
    climbs = state.climbs.at[stair].add(jnp.where(done_climb, 1, 0))
    climbing = climbing & ~done_climb
    d = mjx.kinematics(m, d)

    pose1 = true_pose(state.replace(data=d))
    odom_pose, odom_cov = _odometry(k_odom, state, pose0, pose1, config,
                                    1.0 if odom_noise_scale is None else odom_noise_scale)

    sensed = ((state.step_count % config.sense_every) == 0) & sense
    angles, ranges, hit, detections = _sense(world, pose1, odom_pose, sensed & ~climbing & ~failed, k_det, k_clut,
                                             params, clutter_rate, config, sense)

    new_state = state.replace(
        data=d, odom_pose=odom_pose, odom_cov=odom_cov, key=key, time=state.time + config.control_dt,
        step_count=state.step_count + 1, climbing=climbing, climb_from=climb_from, climb_to=climb_to,
        climb_elapsed=elapsed, climb_duration=duration, climbs=climbs, failed=failed)
    sensor = SensorData(true_pose=pose1, odom_pose=odom_pose, odom_cov=odom_cov, lidar_angles=angles,
                        lidar_ranges=ranges, lidar_hit=hit & sensed, detections=detections, sensed=sensed,
                        failed=failed, climbing=climbing)
    return new_state, sensor


def rollout(world, state: SimState, controls, *, params: Optional[SensorParams] = None,
            config: SimConfig = SimConfig(), clutter_rate=None, odom_noise_scale=None):
    """Applies a sequence of controls ``[T, 3]`` (or a ``Control`` with leading axis ``T``) with ``lax.scan``.

    Returns ``(final_state, SensorData)`` with the sensor data stacked over the ``T`` steps.
    """
    if not isinstance(controls, Control):
        controls = jnp.asarray(controls)
        controls = Control(velocity=controls, climb=jnp.zeros(controls.shape[:-1], bool),
                           stair=jnp.zeros(controls.shape[:-1], jnp.int32))

    def body(s, c):
        return step(world, s, c, params=params, config=config, clutter_rate=clutter_rate)

    return jax.lax.scan(body, state, controls)


__all__ = ["SimConfig", "Control", "SimState", "SensorData", "reset", "step", "rollout", "true_pose",
           "floor_of", "world_model", "contact_model", "mjcf", "lidar_angles", "to_odom_frame", "PARK_DEPTH"]
