"""Simulated detection logs: the detection columns sampled from the observation model.

``sample_log`` samples for given geometry (``sb2g collect`` passes the simulator's); ``simulate_log``
draws the geometry too, for tests and synthetic studies of the fit.
"""

from __future__ import annotations

from typing import Optional

import chex
import jax
import jax.numpy as jnp
import numpy as np

from sb2g_jax import observation as obs
from sb2g_jax.calib_log import UNKNOWN_CLASS
from sb2g_jax.config import SensorParams


def sample_log(key: chex.PRNGKey, params: SensorParams, robot_pose: chex.Array, obj_pos: chex.Array,
               obj_yaw: chex.Array, obj_class: chex.Array, in_fov: Optional[chex.Array] = None) -> dict:
    """Samples the detection columns of a log for given geometry with ``observation.sample_detection``.

    Pure and jit-able; consumes ``key``. Use it with geometry from the simulator (``sb2g collect``).

    Args:
      key: PRNG key.
      params: the true sensor model.
      robot_pose: ``[N, 4]``; obj_pos: ``[N, 3]``; obj_yaw: ``[N]``; obj_class: ``[N]`` int (true).
      in_fov: ``[N]`` bool, e.g. cone and line of sight from the simulator; default: the cone test of
        ``observation.geometry``. Detections happen only where it is true.

    Returns:
      dict of the log columns (jnp arrays); ``obj_class`` is the true class (set entries to -1 to
      make them unknown).
    """
    n = robot_pose.shape[0]
    keys = jax.random.split(key, n)
    det = jax.vmap(lambda k, x, y, q, c: obs.sample_detection(k, params, x, y, q, c))(
        keys, robot_pose, obj_pos, obj_yaw, obj_class)
    cone = jax.vmap(lambda x, y: obs.geometry(params, x, y).in_cone)(robot_pose, obj_pos)
    view = cone if in_fov is None else jnp.asarray(in_fov, bool)
    return {"robot_pose": robot_pose, "obj_pos": obj_pos, "obj_yaw": obj_yaw,
            "obj_class": jnp.asarray(obj_class, jnp.int32), "in_fov": view, "detected": det.mask & view,
            "det_pos": det.pos, "det_yaw": det.yaw, "label": det.label, "score": det.score}


def simulate_log(key: chex.PRNGKey, params: SensorParams, num_frames: int, *, candidates_per_frame: int = 1,
                 min_range: float = 0.3, distance_power: float = 1.0, class_probs: Optional[chex.Array] = None,
                 unknown_class_fraction: float = 0.0, world_size: float = 40.0) -> dict[str, np.ndarray]:
    """A synthetic log: ``num_frames`` frames with ``candidates_per_frame`` in-view candidates each.

    Geometry: per frame the robot anywhere in a ``world_size`` square with a uniform heading; per
    candidate a 3-D distance ``min_range + (max_range - min_range) * u ** distance_power``
    (``u`` uniform; power 1 is uniform in distance, larger powers favour short range), a height
    offset uniform in ``[-0.5, 1.5]`` m (bounded by the distance), a camera drawn uniformly and a
    bearing uniform across its cone (so ``beta`` spans ``[0, half_fov]``), a uniform yaw and a
    true class from ``class_probs`` (default uniform). A fraction ``unknown_class_fraction`` of rows
    has ``obj_class = -1`` in the log. Consumes ``key``.

    An entry point for tests and ``sb2g collect``-like scripts: it jits :func:`sample_log`.

    Returns:
      numpy columns (the format ``write_log`` and ``validate_log`` take) of
      ``num_frames * candidates_per_frame`` rows, plus an extra ``frame`` column (frame index).
    """
    l = params.num_classes
    k_xy, k_yaw, k_d, k_z, k_cam, k_off, k_oyaw, k_cls, k_unk, k_obs = jax.random.split(key, 10)
    n = num_frames * candidates_per_frame
    frame = jnp.repeat(jnp.arange(num_frames), candidates_per_frame)
    xy = jax.random.uniform(k_xy, (num_frames, 2), minval=-world_size / 2, maxval=world_size / 2)[frame]
    yaw = jax.random.uniform(k_yaw, (num_frames,), minval=-jnp.pi, maxval=jnp.pi)[frame]
    d = min_range + (params.max_range - min_range) * jax.random.uniform(k_d, (n,)) ** distance_power
    dz = jnp.clip(jax.random.uniform(k_z, (n,), minval=-0.5, maxval=1.5), -0.5 * d, 0.5 * d)
    cam = jax.random.randint(k_cam, (n,), 0, params.num_cameras)
    # Slightly inside the cone so float rounding cannot put a row on the wrong side of the limit.
    off = jax.random.uniform(k_off, (n,), minval=-1.0, maxval=1.0) * params.cam_half_fov[cam] * (1 - 1e-5)
    ang = yaw + params.cam_yaw[cam] + off
    r = jnp.sqrt(d * d - dz * dz)
    robot = jnp.concatenate([xy, jnp.zeros((n, 1)), yaw[:, None]], axis=1)
    obj = jnp.stack([xy[:, 0] + r * jnp.cos(ang), xy[:, 1] + r * jnp.sin(ang), dz], axis=1)
    oyaw = jax.random.uniform(k_oyaw, (n,), minval=-jnp.pi, maxval=jnp.pi)
    probs = jnp.full((l,), 1.0 / l) if class_probs is None else jnp.asarray(class_probs)
    cls = jax.random.categorical(k_cls, jnp.log(probs), shape=(n,)).astype(jnp.int32)
    cols = jax.jit(sample_log)(k_obs, params, robot, obj, oyaw, cls)
    unknown = jax.random.uniform(k_unk, (n,)) < unknown_class_fraction
    cols["obj_class"] = jnp.where(unknown, UNKNOWN_CLASS, cols["obj_class"])
    cols["frame"] = frame
    return {k: np.array(v) for k, v in cols.items()}  # writable copies


__all__ = ["sample_log", "simulate_log"]
