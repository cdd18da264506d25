"""The log-likelihood of a detection log under ``SensorParams`` (``sb2g_jax.calibrate`` states it).

Pure, differentiable kernels: jit, vmap and grad them at will.
"""

from __future__ import annotations

import math
from typing import Optional

import chex
import jax
import jax.numpy as jnp
from jax.scipy.special import logsumexp
from jax.scipy.stats import norm

from sb2g_jax import observation as obs
from sb2g_jax.calib_log import DetectionLog
from sb2g_jax.config import SensorParams

_LOG_2PI = math.log(2.0 * math.pi)


def log_likelihood(params: SensorParams, log: DetectionLog, class_prior: Optional[chex.Array] = None) -> chex.Array:
    """Per-row log-likelihood of a validated log under ``params`` (module docstring). ``[N]``.

    Pure, differentiable, jit/vmap-able. ``class_prior`` ``[L]`` mixes the class-dependent factors of
    rows with unknown class (default uniform).
    """
    distance, beta = log_geometry(params, log)
    return log_likelihood_given_geometry(params, log, distance, beta, class_prior)


def log_geometry(params: SensorParams, log: DetectionLog) -> tuple[chex.Array, chex.Array]:
    """Distance ``d`` and off-axis angle ``beta`` of every row (camera layout of ``params``). ``[N]`` each."""
    geo = jax.vmap(lambda x, y: obs.geometry(params, x, y))(log.robot_pose, log.obj_pos)
    return geo.distance, geo.beta


def _class_terms(params: SensorParams, cls, d, det, label, zs):
    """Class-dependent log factors (detection, label, censored score) for classes ``cls``.

    Broadcasts: ``cls`` is ``[N]`` (one class per row) or ``[1, L]`` (every class); ``d``, ``det``,
    ``label``, ``zs`` are ``[N]`` or ``[N, 1]`` to match.
    """
    log_pd = jnp.log(params.p0[cls]) - jnp.abs(params.m0[cls] - d) / params.v0[cls]
    log_miss = jnp.log1p(-jnp.exp(log_pd))
    mu = params.score_p[cls] * jnp.exp(-jnp.abs(params.score_m[cls] - d) / params.score_v[cls])
    s = params.score_sigma
    # Censored at 0 and 1 like the sampler's clip: one logcdf with the argument of the right tail.
    tail = norm.logcdf(jnp.where(zs <= 0.0, -mu, mu - 1.0) / s)
    dens = -0.5 * ((zs - mu) / s) ** 2 - jnp.log(s) - 0.5 * _LOG_2PI
    score_ll = jnp.where((zs <= 0.0) | (zs >= 1.0), tail, dens)
    log_conf = jnp.log(params.confusion[cls, label])
    return jnp.where(det, log_pd + log_conf + score_ll, log_miss)


def log_likelihood_given_geometry(params: SensorParams, log: DetectionLog, distance: chex.Array, beta: chex.Array,
                                  class_prior: Optional[chex.Array] = None, *, mixture: bool = True) -> chex.Array:
    """:func:`log_likelihood` with precomputed ``distance``, ``beta`` ``[N]`` (they do not depend on
    the fitted constants, so the fit computes them once). ``[N]``.

    ``mixture=False`` (static) skips the mixture over classes: only correct when no row has an
    unknown class (the fit uses it then, as it is several times cheaper).
    """
    l = params.num_classes
    det = log.detected
    known = log.obj_class >= 0
    ll_class = _class_terms(params, jnp.maximum(log.obj_class, 0), distance, det, log.label, log.score)
    if mixture:
        prior = jnp.full((l,), 1.0 / l) if class_prior is None else class_prior
        every = _class_terms(params, jnp.arange(l)[None, :], distance[:, None], det[:, None], log.label[:, None],
                             log.score[:, None])  # [N, L]
        ll_class = jnp.where(known, ll_class, logsumexp(jnp.log(prior) + every, axis=1))
    g = params.gamma[log.label]
    sp = params.sigma_pd * distance + params.sigma_pb * beta + params.sigma_pl * g
    sq = params.sigma_qd * distance + params.sigma_qb * beta + params.sigma_ql * g
    r2 = jnp.sum((log.det_pos - log.obj_pos) ** 2, axis=1)
    pos_ll = -3.0 * jnp.log(sp) - 0.5 * r2 / sp ** 2 - 1.5 * _LOG_2PI
    e = obs.wrap_angle(log.det_yaw - log.obj_yaw)[:, None] + 2.0 * jnp.pi * jnp.arange(-1.0, 2.0)  # [N, 3]
    yaw_ll = logsumexp(-0.5 * (e / sq[:, None]) ** 2, axis=1) - jnp.log(sq) - 0.5 * _LOG_2PI
    return ll_class + jnp.where(det, pos_ll + jnp.where(log.yaw_known, yaw_ll, 0.0), 0.0)


def normalise_gamma(params: SensorParams) -> SensorParams:
    """The same model with ``gamma[0] = 1`` (``gamma /= gamma[0]``, ``sigma_pl, sigma_ql *= gamma[0]``)."""
    g0 = params.gamma[..., :1]
    return params.replace(gamma=params.gamma / g0, sigma_pl=params.sigma_pl * g0[..., 0],
                          sigma_ql=params.sigma_ql * g0[..., 0])


__all__ = ["log_likelihood", "log_geometry", "log_likelihood_given_geometry", "normalise_gamma"]
