"""The simulator's sensing: the planar LIDAR, the camera detections of the world's objects (line of
sight by one ray each) and clutter false positives, reported through the odometry
(``sim``'s docstring, "Sensing").
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import chex

from sb2g_jax import observation as obs
from sb2g_jax.config import OTHER, STAIRS, SensorParams
from sb2g_jax.floors import floor_index
from sb2g_jax.observation import Detections, empty_detections, wrap_angle
from sb2g_jax.sim_config import SimConfig, mjx
from sb2g_jax.sim_model import _ray_data, world_model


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
    floor = floor_index(pose1[2], world.floor_height)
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
