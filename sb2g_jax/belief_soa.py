"""The detection update of ``belief.detection_update`` for a batch in structure-of-arrays form.

Every component of the batch is its own contiguous ``[B]`` array (``mean``: 3 arrays, ``cov``: the
six entries ``xx, xy, xz, yy, yz, zz`` of a symmetric matrix, ``class_probs``: ``L`` arrays, ...), so
XLA vectorises each step of the update along the batch. Same equations as
``belief.detection_update`` (DESIGN section 4; ``linalg3.kalman_isotropic_entries`` for the
position); results agree with it to float32 rounding. Why a second entry point: on a CPU, XLA
emits one loop per output array and, for stacked ``[B, 3, 3]`` / ``[B, L]`` outputs, recomputes the
shared parts of the update for every stacked component; with one array per component each value
is computed once (measured: ``benchmarks/bench_kernel_variants.py``). ``to_soa`` / ``from_soa``
convert a batch once, outside a loop of updates.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import chex
import jax.numpy as jnp

from sb2g_jax import observation as obs
from sb2g_jax.config import SensorParams
from sb2g_jax.linalg3 import kalman_isotropic_entries

_LOG_SQRT_2PI = 0.5 * math.log(2.0 * math.pi)
_UPPER = ((0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2))  # the six stored covariance entries


class ObjectsSoA(NamedTuple):
    """A batch of single-object beliefs, one ``[B]`` array per component."""

    mean: tuple  # 3 x [B]
    cov: tuple  # 6 x [B]: xx, xy, xz, yy, yz, zz (symmetric)
    class_probs: tuple  # L x [B]


def to_soa(mean: chex.Array, cov: chex.Array, class_probs: chex.Array) -> ObjectsSoA:
    """``mean [B, 3]``, ``cov [B, 3, 3]`` (symmetric: the upper triangle is read), ``class_probs [B, L]``."""
    return ObjectsSoA(mean=tuple(mean[:, i] for i in range(3)), cov=tuple(cov[:, i, j] for i, j in _UPPER),
                      class_probs=tuple(class_probs[:, l] for l in range(class_probs.shape[-1])))


def from_soa(objs: ObjectsSoA) -> tuple[chex.Array, chex.Array, chex.Array]:
    """Inverse of ``to_soa``: ``(mean [B, 3], cov [B, 3, 3], class_probs [B, L])``."""
    c = _full(objs.cov)
    return (jnp.stack(objs.mean, -1), jnp.stack([jnp.stack(c[i], -1) for i in range(3)], -2),
            jnp.stack(objs.class_probs, -1))


def _full(upper) -> list:
    """3 x 3 nested lists from the six stored entries (``[i][j]`` and ``[j][i]`` the same array)."""
    e = dict(zip(_UPPER, upper))
    return [[e[min(i, j), max(i, j)] for j in range(3)] for i in range(3)]


def distance_off_axis(params: SensorParams, robot_pose, obj_pos):
    """``(d, beta)`` of ``observation.geometry`` on components: ``robot_pose`` 4 and ``obj_pos`` 3 arrays.

    Scalar per coordinate and per camera, the bearing from the element-wise ``observation.atan2``
    and the wrap from ``floor`` (``jnp.mod`` is a libm ``fmodf`` per element on CPUs). Equal to
    ``geometry``'s values to float32 round-off.
    """
    dx, dy, dz = (obj_pos[i] - robot_pose[i] for i in range(3))
    sq = dx * dx + dy * dy + dz * dz
    pos = sq > 0
    distance = jnp.where(pos, jnp.sqrt(jnp.where(pos, sq, 1.0)), 0.0)
    bearing = jnp.where(distance > 0, obs.atan2(dy, dx) - robot_pose[3], 0.0)
    beta = None
    for c in range(params.num_cameras):
        off = bearing - params.cam_yaw[..., c]
        off = jnp.abs(off - (2.0 * math.pi) * jnp.floor((off + math.pi) * (0.5 / math.pi)))
        beta = off if beta is None else jnp.minimum(beta, off)
    return distance, beta


def _class_posterior(params: SensorParams, class_probs, distance, z_label, z_score) -> list:
    """``belief._bayes(class_probs, detection_log_likelihood(...))`` with one array per class."""
    num_classes = len(class_probs)
    logp = []
    for l in range(num_classes):
        log_pd = jnp.log(params.p0[l]) - jnp.abs(params.m0[l] - distance) / params.v0[l]
        log_c = jnp.log(jnp.take(params.confusion[l], z_label, mode="clip"))
        mu = params.score_p[l] * jnp.exp(-jnp.abs(params.score_m[l] - distance) / params.score_v[l])
        r = (z_score - mu) / params.score_sigma
        score = -0.5 * r * r - jnp.log(params.score_sigma) - _LOG_SQRT_2PI
        logp.append(jnp.log(class_probs[l]) + (log_pd + log_c + score))
    top = logp[0]
    for v in logp[1:]:
        top = jnp.maximum(top, v)
    ok = jnp.isfinite(top)  # every class zero (or underflowed): the prior, unchanged
    post = [jnp.exp(v - jnp.where(ok, top, 0.0)) for v in logp]
    total = post[0]
    for v in post[1:]:
        total = total + v
    return [jnp.where(ok, v / total, p) for v, p in zip(post, class_probs)]


def detection_update_soa(objs: ObjectsSoA, robot_pose, z_pos, z_label: chex.Array, z_score: chex.Array,
                         params: SensorParams) -> ObjectsSoA:
    """``belief.detection_update`` of ``B`` objects, one detection each, structure of arrays.

    Args:
      objs: the prior beliefs (``ObjectsSoA``, every component ``[B]``).
      robot_pose: 4 ``[B]`` arrays ``(px, py, pz, yaw)`` (or scalars: one pose for all).
      z_pos: 3 ``[B]`` arrays, the detected positions (world frame).
      z_label: ``[B]`` int32 detected classes.
      z_score: ``[B]`` detection scores.
      params: the sensor model (not batched).

    Returns:
      The posterior ``ObjectsSoA``. A label outside ``[0, L)`` makes that object's outputs NaN (as in
      ``detection_update``; values are not checked here: this is the inner loop).
    """
    num_classes = len(objs.class_probs)
    distance, beta = distance_off_axis(params, robot_pose, objs.mean)
    probs = _class_posterior(params, objs.class_probs, distance, z_label, z_score)
    sigma_p, _ = obs.noise_std(params, distance, beta, jnp.clip(z_label, 0, num_classes - 1))
    mean, cov = kalman_isotropic_entries(objs.mean, _full(objs.cov), z_pos, sigma_p * sigma_p)
    ok = (z_label >= 0) & (z_label < num_classes)
    nan = lambda a: jnp.where(ok, a, jnp.nan)  # noqa: E731
    return ObjectsSoA(mean=tuple(map(nan, mean)), cov=tuple(nan(cov[i][j]) for i, j in _UPPER),
                      class_probs=tuple(map(nan, probs)))


__all__ = ["ObjectsSoA", "to_soa", "from_soa", "distance_off_axis", "detection_update_soa"]
