"""The geo-semantic observation model (paper section IV-A, DESIGN.md section 4).

All functions are written for one robot pose and one object; ``vmap`` them for batches.
Robot pose ``x = (px, py, pz, yaw)``; object position ``(ox, oy, oz)``.

Geometry: ``d`` is the 3-D distance, the bearing is planar,
``bearing = atan2(oy - py, ox - px) - yaw`` (0 at ``d = 0``), and
``beta = min_c |wrap(bearing - cam_yaw[c])|`` is the angle off the nearest camera axis.
An object is in the field of view iff ``d <= max_range`` and it lies inside some camera's
half field of view (limits inclusive) and, when a grid is given, line of sight is clear.

Classes and labels may be Python ints or int32 arrays.
"""

from __future__ import annotations

import math
from typing import NamedTuple, Optional

import chex
import jax
import jax.numpy as jnp

from sb2g_jax.config import SensorParams
from sb2g_jax.grid import OccupancyGrid, line_of_sight

_LOG_SQRT_2PI = 0.5 * math.log(2.0 * math.pi)


def wrap_angle(angle: chex.Array) -> chex.Array:
    """Wraps angles to ``[-pi, pi)``."""
    return jnp.mod(angle + jnp.pi, 2.0 * jnp.pi) - jnp.pi


def atan2(y: chex.Array, x: chex.Array) -> chex.Array:
    """``atan2(y, x)`` in ``[-pi, pi]`` from element-wise arithmetic (Cephes ``atanf``), for hot loops.

    XLA on CPUs lowers ``jnp.arctan2`` to one scalar libm call per element (about 20 ns, twenty
    times an ``exp``); this polynomial vectorises like any other arithmetic. Accuracy: within
    3e-7 rad of the float64 value for float32 inputs (a few ulp, as ``jnp.arctan2`` in float32);
    ``atan2(0, 0) = 0``. Octant reduction to ``|t| <= tan(pi / 8)``, then Cephes' degree-9 odd
    polynomial. Not used by ``geometry`` (whose results the rest of the library reproduces);
    the batched single-object updates use it.
    """
    ax, ay = jnp.abs(x), jnp.abs(y)
    hi, lo = jnp.maximum(ax, ay), jnp.minimum(ax, ay)
    a = lo / jnp.where(hi > 0, hi, 1.0)  # in [0, 1]
    big = a > 0.41421356237309503  # tan(pi / 8)
    t = jnp.where(big, (a - 1.0) / (a + 1.0), a)
    z = t * t
    r = (((8.05374449538e-2 * z - 1.38776856032e-1) * z + 1.99777106478e-1) * z - 3.33329491539e-1) * z * t + t
    r = jnp.where(big, r + 0.25 * math.pi, r)
    r = jnp.where(ay > ax, 0.5 * math.pi - r, r)
    r = jnp.where(x < 0, math.pi - r, r)
    return jnp.where(y < 0, -r, r)


def _safe_norm(v: chex.Array) -> chex.Array:
    """Euclidean norm with a finite gradient at zero (calibration differentiates through it)."""
    sq = jnp.sum(v * v, axis=-1)
    pos = sq > 0
    return jnp.where(pos, jnp.sqrt(jnp.where(pos, sq, 1.0)), 0.0)


class Geometry(NamedTuple):
    """Robot-object geometry."""

    distance: chex.Array  # [] 3-D distance d (m)
    bearing: chex.Array  # [] planar bearing relative to the robot heading (rad), 0 at d = 0
    beta: chex.Array  # [] angle to the nearest camera axis (rad), in [0, pi]
    in_cone: chex.Array  # [] bool: within range and inside some camera's half FoV (no occlusion)


def geometry(params: SensorParams, robot_pose: chex.Array, obj_pos: chex.Array) -> Geometry:
    """Distance, bearing, off-axis angle and the range/cone test (no line of sight)."""
    delta = obj_pos[:3] - robot_pose[:3]
    d = _safe_norm(delta)
    bearing = jnp.where(d > 0, jnp.arctan2(delta[1], delta[0]) - robot_pose[3], 0.0)
    off_axis = jnp.abs(wrap_angle(bearing - params.cam_yaw))  # [C]
    beta = jnp.min(off_axis)
    in_cone = (d <= params.max_range) & jnp.any(off_axis <= params.cam_half_fov)
    return Geometry(distance=d, bearing=bearing, beta=beta, in_cone=in_cone)


def in_fov(params: SensorParams, robot_pose: chex.Array, obj_pos: chex.Array,
           grid: Optional[OccupancyGrid] = None) -> chex.Array:
    """``y in FoV(x)``: in range, inside a camera cone and (with a grid) in line of sight."""
    visible = geometry(params, robot_pose, obj_pos).in_cone
    if grid is not None:
        visible = visible & line_of_sight(grid, robot_pose[:2], obj_pos[:2])
    return visible


def detection_probability_ungated(params: SensorParams, distance: chex.Array) -> chex.Array:
    """``p0[l] * exp(-|m0[l] - d| / v0[l])`` for every class, ignoring the field of view. ``[L]``."""
    return params.p0 * jnp.exp(-jnp.abs(params.m0 - distance) / params.v0)


def detection_probabilities(params: SensorParams, robot_pose: chex.Array, obj_pos: chex.Array,
                            grid: Optional[OccupancyGrid] = None) -> chex.Array:
    """Gated detection probability of the object for each hypothesised class. ``[L]``.

    Zero for every class when the object is outside the field of view (or occluded).
    """
    d = geometry(params, robot_pose, obj_pos).distance
    return jnp.where(in_fov(params, robot_pose, obj_pos, grid),
                     detection_probability_ungated(params, d), 0.0)


def detection_probability(params: SensorParams, robot_pose: chex.Array, obj_pos: chex.Array,
                          obj_class, grid: Optional[OccupancyGrid] = None) -> chex.Array:
    """``p_d(y, x)`` of DESIGN.md section 4 for an object of class ``obj_class``. Scalar.

    Args:
      params: the sensor model.
      robot_pose: ``[4]`` robot pose ``(px, py, pz, yaw)``.
      obj_pos: ``[3]`` object position.
      obj_class: class index (int or int32 array).
      grid: optional occupancy grid for line of sight.
    """
    return detection_probabilities(params, robot_pose, obj_pos, grid)[obj_class]


def noise_std(params: SensorParams, distance: chex.Array, beta: chex.Array, label) -> tuple[chex.Array, chex.Array]:
    """Position and yaw noise standard deviations for a detection with label ``label``."""
    g = params.gamma[label]
    sigma_p = params.sigma_pd * distance + params.sigma_pb * beta + params.sigma_pl * g
    sigma_q = params.sigma_qd * distance + params.sigma_qb * beta + params.sigma_ql * g
    return sigma_p, sigma_q


def position_covariance(params: SensorParams, robot_pose: chex.Array, obj_pos: chex.Array, label) -> chex.Array:
    """Measurement noise ``R = sigma^2 I3`` of a detected position with label ``label``. ``[3, 3]``."""
    geo = geometry(params, robot_pose, obj_pos)
    sigma_p, _ = noise_std(params, geo.distance, geo.beta, label)
    return (sigma_p ** 2) * jnp.eye(3, dtype=jnp.result_type(sigma_p, jnp.float32))


def yaw_variance(params: SensorParams, robot_pose: chex.Array, obj_pos: chex.Array, label) -> chex.Array:
    """Measurement noise variance of a detected yaw with label ``label``. Scalar."""
    geo = geometry(params, robot_pose, obj_pos)
    _, sigma_q = noise_std(params, geo.distance, geo.beta, label)
    return sigma_q ** 2


def class_likelihood(params: SensorParams, z_label) -> chex.Array:
    """``p(z_label | class l) = C[l, z_label]`` for every class ``l``. ``[L]``."""
    return params.confusion[:, z_label]


def score_mean(params: SensorParams, distance: chex.Array) -> chex.Array:
    """Mean detection score ``mu_s[l](d)`` for every class. ``[L]``."""
    return params.score_p * jnp.exp(-jnp.abs(params.score_m - distance) / params.score_v)


def score_log_likelihood(params: SensorParams, distance: chex.Array, z_score: chex.Array) -> chex.Array:
    """Log of the plain Gaussian density ``N(z_s; mu_s[l](d), score_sigma^2)``. ``[L]``."""
    r = (z_score - score_mean(params, distance)) / params.score_sigma
    return -0.5 * r * r - jnp.log(params.score_sigma) - _LOG_SQRT_2PI


def score_likelihood(params: SensorParams, robot_pose: chex.Array, obj_pos: chex.Array,
                     z_score: chex.Array) -> chex.Array:
    """Gaussian score density for every class at the robot-object distance. ``[L]``."""
    d = geometry(params, robot_pose, obj_pos).distance
    return jnp.exp(score_log_likelihood(params, d, z_score))


# object_id of a detection whose source is unknown (clutter, or not known to the caller).
NO_SOURCE = -1


@chex.dataclass(frozen=True)
class Detections:
    """Detections ``z = (z_p, z_q, z_l, z_s)``: one (all fields unbatched) or a padded frame of ``M``.

    The one detection type: ``sample_detection`` returns one, the simulator emits frames of them and
    ``belief.update`` consumes frames. ``M`` is static; ``mask`` marks real entries.
    """

    pos: chex.Array  # [..., 3] measured position, world frame
    yaw: chex.Array  # [...] measured yaw, world frame, wrapped
    label: chex.Array  # [...] int32 detected class
    score: chex.Array  # [...] detection score in [0, 1]
    mask: chex.Array  # [...] bool: a real detection (False: padding, or not detected)
    object_id: chex.Array  # [...] int32 simulator id of the source, NO_SOURCE for clutter / unknown


def empty_detections(max_detections: int) -> Detections:
    """A frame of ``max_detections`` entries, all padding."""
    m = int(max_detections)
    return Detections(pos=jnp.zeros((m, 3)), yaw=jnp.zeros(m), label=jnp.zeros(m, jnp.int32),
                      score=jnp.zeros(m), mask=jnp.zeros(m, bool), object_id=jnp.full(m, NO_SOURCE, jnp.int32))


def sample_detection(key: chex.PRNGKey, params: SensorParams, robot_pose: chex.Array,
                     obj_pos: chex.Array, obj_yaw: chex.Array, obj_class,
                     grid: Optional[OccupancyGrid] = None) -> Detections:
    """Samples a detection of a true object from the observation model. Consumes ``key``.

    The object is detected with the gated ``p_d``; the label is drawn from the confusion row of
    the true class; position and yaw get Gaussian noise with the standard deviations of the
    *detected* label at the true geometry; the score is drawn around ``mu_s[true class](d)`` and
    clipped to ``[0, 1]``. ``mask`` says whether it was detected; the other fields are filled even
    when not (so the output has a fixed shape). ``object_id`` is ``NO_SOURCE``: the caller knows
    the object. ``vmap`` over objects gives a frame.
    """
    k_det, k_lab, k_pos, k_yaw, k_score = jax.random.split(key, 5)
    geo = geometry(params, robot_pose, obj_pos)
    p_d = detection_probability(params, robot_pose, obj_pos, obj_class, grid)
    detected = jax.random.uniform(k_det) < p_d
    row = params.confusion[obj_class]
    label = jax.random.categorical(k_lab, jnp.log(row)).astype(jnp.int32)  # log 0 = -inf: never drawn
    sigma_p, sigma_q = noise_std(params, geo.distance, geo.beta, label)
    pos = obj_pos[:3] + sigma_p * jax.random.normal(k_pos, (3,), dtype=obj_pos.dtype)
    yaw = wrap_angle(obj_yaw + sigma_q * jax.random.normal(k_yaw, (), dtype=obj_pos.dtype))
    mu = score_mean(params, geo.distance)[obj_class]
    score = jnp.clip(mu + params.score_sigma * jax.random.normal(k_score, (), dtype=obj_pos.dtype), 0.0, 1.0)
    return Detections(pos=pos, yaw=yaw, label=label, score=score, mask=detected,
                      object_id=jnp.full((), NO_SOURCE, jnp.int32))


__all__ = [
    "Geometry", "Detections", "NO_SOURCE", "empty_detections", "wrap_angle", "atan2", "geometry", "in_fov", "detection_probability_ungated",
    "detection_probabilities", "detection_probability", "noise_std", "position_covariance",
    "yaw_variance", "class_likelihood", "score_mean", "score_log_likelihood", "score_likelihood",
    "sample_detection",
]
