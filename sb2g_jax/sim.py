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
model's ``radius``, ``robot.ROBOT``: 0.3 m, Spot's half width plus 5 cm) for contacts: MJX
sphere-box contacts are several times cheaper than box-box (DESIGN section 9), and the sphere is
the robot's clearance disc. It must fit inside the clearance the planner keeps
(``EpisodeConfig.clearance``) and the world's reachability assumes (``world.ROBOT_CLEARANCE``), or
it would not pass doorways the world counts as reachable (``robot``). Joints: slide x, slide y,
slide z, hinge yaw; no gravity (legged locomotion is abstracted to planar velocity control). Each
physics step the commanded body-frame velocity ``(vx, vy, wz)`` (clipped to the robot's limits)
is written to ``qvel`` and MJX resolves wall contacts, so a robot driven into a wall slides along
it and stops at it. The height is kinematic: ``z = floor * floor_height + robot_radius`` except while climbing.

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

from typing import Optional, Union

import chex
import jax
import jax.numpy as jnp

from sb2g_jax.config import STAIRS, SensorParams
from sb2g_jax.floors import floor_index
from sb2g_jax.observation import wrap_angle
from sb2g_jax.robot import clip_velocity
# The records, the models and the sensing live in their own modules; their public names are
# this module's too (``sim.SimConfig``, ``sim.world_model``, ...).
from sb2g_jax.sim_config import PARK_DEPTH, Control, SensorData, SimConfig, SimState, mjx
from sb2g_jax.sim_model import _device, contact_model, mjcf, world_model
from sb2g_jax.sim_sensing import _sense, lidar_angles, to_odom_frame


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


def _kinematic_height(world, m, d, pose0, climbing, climb_from, climb_to, elapsed, duration, climbs, stair,
                      config: SimConfig):
    """After the physics: the height is the floor's (kinematic), and a climb interpolates the whole
    pose from ``climb_from`` to ``climb_to``. Returns ``(data, elapsed, climbing, climbs)``; a climb
    that arrives counts one traversal of staircase ``stair``."""
    elapsed = jnp.where(climbing, elapsed + config.control_dt, elapsed)
    frac = jnp.clip(elapsed / duration, 0.0, 1.0)
    climb_pose = climb_from + frac * (climb_to - climb_from)
    climb_pose = climb_pose.at[3].set(wrap_angle(climb_from[3] + frac * wrap_angle(climb_to[3] - climb_from[3])))
    floor_z = floor_of(world, pose0) * world.floor_height + config.robot_radius
    qpos = jnp.where(climbing, climb_pose, d.qpos.at[2].set(floor_z))
    qvel = jnp.where(climbing, 0.0, d.qvel)
    d = d.replace(qpos=qpos.astype(d.qpos.dtype), qvel=qvel.astype(d.qvel.dtype))
    done_climb = climbing & (frac >= 1.0)
    climbs = climbs.at[stair].add(jnp.where(done_climb, 1, 0))
    climbing = climbing & ~done_climb
    return mjx.kinematics(m, d), elapsed, climbing, climbs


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

    d, elapsed, climbing, climbs = _kinematic_height(world, m, d, pose0, climbing, climb_from, climb_to, elapsed,
                                                     duration, state.climbs, stair, config)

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
