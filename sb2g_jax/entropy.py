"""Entropies and the expected entropy ``J`` of active semantic search (DESIGN.md section 5).

``J(X) = E[w_pose * H_pose(cov_T) + w_class * H_class(p_T)]`` for a pose sequence
``X = (x_1..x_T)``, the expectation over the outcome of every step (miss, or a detection with
label ``j``) under the single-object belief ``(mean, cov, class_probs)``.

Choices made here (DESIGN leaves them open; all are exact, none approximates the objective):

* **Outcome order and inverse CDF.** Outcomes are ``[miss, detect 0, ..., detect L-1]`` with
  ``P(miss | c, x) = 1 - p_d[c](x)`` and ``P(detect j | c, x) = p_d[c](x) * C[c, j]``, ``p_d`` gated
  (FoV, and line of sight when a grid is given) at the belief mean. A uniform ``u`` picks outcome
  ``#{i < L : cdf[i] <= u}``, clamped to the last outcome of positive probability (so rounding of
  the CDF can never pick an impossible outcome). The class of a sample is drawn the same way from
  ``class_probs``.
* **Common random numbers.** ``crn_uniforms(key, K, T)`` is ``jax.random.uniform(key, (K, T + 1))``:
  column 0 picks sample ``s``'s class ``c_s``, column ``k`` (1-based step) its step-``k`` outcome.
  Every sequence of a call sees the same uniforms, so ``J_K(X; key)`` is deterministic and the
  branch and bound of ``bnb`` scores prefixes with exactly these numbers.
* **Covariance rollout in the eigenbasis.** The detection noise is isotropic,
  ``R(x, j) = r(x, j) I3`` (``observation.position_covariance``), and the mean is fixed in planning.
  With ``cov_0 = U diag(lam) U^T`` the Kalman (Joseph-form) update with ``H = I`` and ``R = r I``
  keeps ``U`` and maps ``1/lam -> 1/lam + 1/r``: so after any outcome sequence
  ``cov_T = U diag(1 / (1/lam + A)) U^T`` with ``A = sum over detections of 1/r``, exactly (the
  tests check this against a float64 Joseph-form rollout). A sample's pose state is then the one
  scalar ``A``, and ``H_pose = 0.5 * (3 log(2 pi e) + sum_i [log lam_i - log1p(lam_i A)])``, which
  is stable in float32 (no subtraction of nearly equal determinants) and always finite for a
  positive definite prior. If a future noise model makes ``R`` anisotropic this module must carry
  the full information matrix instead.
* **Class rollout in log space.** ``sample_step`` (the tree search's step) carries ``log`` class
  weights, shifted so their maximum is 0 after every step; the step adds ``log P(o | c, x_k)`` for
  every class ``c``. If every class gets probability 0 the step leaves the belief unchanged (DESIGN
  section 4's rule). ``H_class`` is Shannon entropy in nats with ``0 log 0 = 0``.
* **Accumulated rollout (``sample_entropies``).** The same posterior without a shift per step:
  ``log w_T[c] = log p_0[c] + sum_k log P(o_k | c, x_k)``, where a miss adds ``log(1 - p_d[c])``, a
  detection with label ``j`` adds ``log p_d[c] + log C[c, j]``; the label terms are collected as
  counts ``n_j`` and added once at the end (``n_j log C[c, j]``, 0 when ``n_j = 0``). Exact: a
  sampled outcome has positive probability under the sample's own class, so that class's weight
  stays finite, no step can zero every class (the rule above never fires) and the final
  log-sum-exp normalises; weights stay above ``T log(min P)``, far from float32 limits. Agrees
  with ``sample_step`` to float32 rounding (the shift only moves rounding).
* **Shared work.** ``p_d``, ``r`` and the outcome tables depend on the pose only, so they are
  computed once per (sequence, step) (``step_tables``) and broadcast over the ``K`` samples.
  ``sample_entropies`` selects outcomes without gathers: a sample's class picks its row of the
  thresholds by ``where`` on a one-hot computed once, and ``o > i`` flags pick the outcome's
  values; its per-sample state is one ``[S, K]`` array per quantity (structure of arrays).

Functions are written for one belief and ``vmap`` over sequences and samples internally; batch
beliefs with ``jax.vmap``. The library does not ``jit``; callers do (``num_samples`` static).
"""

from __future__ import annotations

import itertools
import math
from typing import NamedTuple, Optional

import chex
import jax
import jax.numpy as jnp
import numpy as np

from sb2g_jax import checks, observation
from sb2g_jax.config import SensorParams
from sb2g_jax.grid import OccupancyGrid

_LOG_2PI_E = math.log(2.0 * math.pi * math.e)
# Eigenvalues of the prior covariance are clipped here (m^2) so that log stays finite.
_MIN_EIG = 1e-12
# enumerate (L+1)^T outcome sequences only up to this many (memory of the exact objective).
_MAX_EXACT_SEQUENCES = 200_000


# ----------------------------------------------------------------------------- entropies


def gaussian_entropy(cov: chex.Array) -> chex.Array:
    """Differential entropy ``0.5 * log det(2 pi e cov)`` (nats) of a Gaussian. ``cov [..., D, D]``.

    Uses a Cholesky factor of the symmetrised covariance (stable in float32 for positive definite
    input; NaN for an indefinite one).
    """
    dim = cov.shape[-1]
    chol = jnp.linalg.cholesky(0.5 * (cov + jnp.swapaxes(cov, -1, -2)))
    logdet = 2.0 * jnp.sum(jnp.log(jnp.diagonal(chol, axis1=-2, axis2=-1)), axis=-1)
    return 0.5 * (dim * _LOG_2PI_E + logdet)


def categorical_entropy(probs: chex.Array) -> chex.Array:
    """Shannon entropy ``-sum p log p`` (nats) over the last axis, with ``0 log 0 = 0``."""
    pos = probs > 0
    return -jnp.sum(jnp.where(pos, probs * jnp.log(jnp.where(pos, probs, 1.0)), 0.0), axis=-1)


def log_categorical_entropy(log_weights: chex.Array) -> chex.Array:
    """Shannon entropy of ``softmax(log_weights)`` (last axis); ``-inf`` weights are probability 0."""
    log_p = log_weights - jax.scipy.special.logsumexp(log_weights, axis=-1, keepdims=True)
    p = jnp.exp(log_p)
    return -jnp.sum(jnp.where(p > 0, p * jnp.where(p > 0, log_p, 0.0), 0.0), axis=-1)


def pose_entropy_from_information(eig: chex.Array, added_information: chex.Array) -> chex.Array:
    """``H_pose`` of ``cov = U diag(1 / (1/eig + A)) U^T`` (see the module docstring).

    Args:
      eig: ``[D]`` eigenvalues of the prior covariance (clipped at ``_MIN_EIG``).
      added_information: ``[...]`` scalar precision ``A`` added isotropically by detections.
    """
    eig = jnp.maximum(eig, _MIN_EIG)
    a = jnp.asarray(added_information)[..., None]
    log_post = jnp.log(eig) - jnp.log1p(eig * a)
    return 0.5 * (eig.shape[-1] * _LOG_2PI_E + jnp.sum(log_post, axis=-1))


def prior_eigenvalues(cov: chex.Array) -> chex.Array:
    """Eigenvalues ``[D]`` of the symmetrised covariance, clipped at ``_MIN_EIG``."""
    return jnp.maximum(jnp.linalg.eigvalsh(0.5 * (cov + jnp.swapaxes(cov, -1, -2))), _MIN_EIG)


# ----------------------------------------------------------------------------- per-step tables


class StepTables(NamedTuple):
    """Everything one planning step needs about one pose (shared by all samples)."""

    log_lik: chex.Array  # [L, L+1] log P(outcome | class) ; outcomes [miss, detect 0..L-1]
    cdf: chex.Array  # [L, L+1] cumulative outcome probabilities per class
    last: chex.Array  # [L] int32 index of the last outcome with positive probability per class
    info: chex.Array  # [L+1] precision 1/r added by each outcome (0 for a miss)


def _last_positive(probs: chex.Array) -> chex.Array:
    """Index of the last positive entry along the last axis (0 if none)."""
    idx = jnp.arange(probs.shape[-1], dtype=jnp.int32)
    return jnp.max(jnp.where(probs > 0, idx, 0), axis=-1)


def inverse_cdf(cdf: chex.Array, last: chex.Array, u: chex.Array) -> chex.Array:
    """Index ``#{i < M-1 : cdf[i] <= u}`` clamped to ``last``: inverse CDF of ``u in [0, 1)``."""
    count = jnp.sum(cdf[..., :-1] <= u[..., None], axis=-1).astype(jnp.int32)
    return jnp.minimum(count, last)


def outcome_probabilities(p_d: chex.Array, confusion: chex.Array) -> chex.Array:
    """``P(o | c)`` for outcomes ``[miss, detect 0..L-1]``. ``p_d [L]`` -> ``[L, L+1]``."""
    p_d = jnp.clip(p_d, 0.0, 1.0)
    return jnp.concatenate([(1.0 - p_d)[:, None], p_d[:, None] * confusion], axis=-1)


def step_tables(mean: chex.Array, pose: chex.Array, params: SensorParams,
                grid: Optional[OccupancyGrid] = None) -> StepTables:
    """Outcome tables of one planning step from ``pose [4]`` for an object at ``mean [3]``."""
    geo = observation.geometry(params, pose, mean)
    p_d = observation.detection_probabilities(params, pose, mean, grid)  # [L], gated
    num_classes = p_d.shape[-1]
    sigma_p, _ = observation.noise_std(params, geo.distance, geo.beta, jnp.arange(num_classes))
    info = jnp.concatenate([jnp.zeros((1,), sigma_p.dtype), 1.0 / (sigma_p * sigma_p)])
    probs = outcome_probabilities(p_d, params.confusion)
    return StepTables(log_lik=jnp.log(probs), cdf=jnp.cumsum(probs, axis=-1),
                      last=_last_positive(probs), info=info)


# ----------------------------------------------------------------------------- one sample


def crn_uniforms(key: chex.PRNGKey, num_samples: int, horizon: int) -> chex.Array:
    """The common random numbers ``[K, T+1]`` of one planning call. Consumes ``key``."""
    return jax.random.uniform(key, (num_samples, horizon + 1))


def sample_classes(u0: chex.Array, class_probs: chex.Array) -> chex.Array:
    """Class ``c_s ~ class_probs`` of each sample by inverse CDF of ``u0 [K]``. ``[K]`` int32."""
    cdf = jnp.cumsum(class_probs)
    return inverse_cdf(cdf, _last_positive(class_probs), u0)


def class_update(log_w: chex.Array, log_lik: chex.Array) -> chex.Array:
    """Bayes in log space, max-shifted; unchanged if every class gets probability 0. ``[L]``."""
    new = log_w + log_lik
    top = jnp.max(new, axis=-1, keepdims=True)
    ok = top > -jnp.inf
    return jnp.where(ok, new - jnp.where(ok, top, 0.0), log_w)


def sample_step(added_info: chex.Array, log_w: chex.Array, cls: chex.Array, u: chex.Array,
                tables: StepTables) -> tuple[chex.Array, chex.Array]:
    """One step of one sample: draw its outcome from ``u`` and update ``(A, log_w)``.

    Args:
      added_info: ``[]`` precision ``A`` added so far.
      log_w: ``[L]`` log class weights (max 0).
      cls: ``[]`` the sample's class ``c_s``.
      u: ``[]`` the step's uniform.
      tables: the step's ``StepTables`` (unbatched).
    """
    outcome = inverse_cdf(tables.cdf[cls], tables.last[cls], u)
    return added_info + tables.info[outcome], class_update(log_w, tables.log_lik[:, outcome])


def sample_value(eig: chex.Array, added_info: chex.Array, log_w: chex.Array, w_pose, w_class) -> chex.Array:
    """``w_pose * H_pose + w_class * H_class`` of a sample's posterior."""
    return (w_pose * pose_entropy_from_information(eig, added_info)
            + w_class * log_categorical_entropy(log_w))


# ----------------------------------------------------------------------------- objective


def _check_poses(poses: chex.Array) -> None:
    if poses.ndim != 3 or poses.shape[-1] != 4:
        raise ValueError(f"poses must have shape (S, T, 4), got {poses.shape}")


def _check_inputs(where, mean, cov, class_probs, poses, params, grid, w_pose, w_class) -> None:
    """Static shapes (always), concrete parameters and weights (eagerly); see ``sb2g_jax.checks``."""
    checks.sensor_params(where, params)
    checks.target_belief(where, mean, cov, class_probs, params)
    checks.shape(where, "poses", poses, (None, None, 4))
    checks.grid(where, grid)
    for name, w in (("w_pose", w_pose), ("w_class", w_class)):
        if not checks.is_traced(w) and not (np.all(np.isfinite(np.asarray(w))) and np.all(np.asarray(w) >= 0)):
            raise ValueError(f"{where}: {name} must be finite and >= 0, got {w}")


def _tables_for(mean, poses, params, grid) -> StepTables:
    per_step = jax.vmap(step_tables, in_axes=(None, 0, None, None))
    return jax.vmap(per_step, in_axes=(None, 0, None, None))(mean, poses, params, grid)  # [S, T, ...]


class RolloutTables(NamedTuple):
    """What ``sample_entropies`` needs of one planning step (one pose), shared by all samples."""

    thr: chex.Array  # [L, L] outcome > i iff thr[c, i] <= u (cdf[c, i]; 2 at i >= last[c]: the clamp)
    log_pd: chex.Array  # [L] log p_d[c] (gated; -inf where p_d = 0)
    log_miss: chex.Array  # [L] log P(miss | c) = log(1 - p_d[c])
    info: chex.Array  # [L+1] precision 1/r added by each outcome (0 for a miss)


def rollout_tables(mean: chex.Array, pose: chex.Array, params: SensorParams,
                   grid: Optional[OccupancyGrid] = None) -> RolloutTables:
    """``RolloutTables`` of one step from ``pose [4]``, built on ``step_tables`` (same CDF and clamp)."""
    tab = step_tables(mean, pose, params, grid)
    num_classes = tab.last.shape[-1]
    # #{i < L : cdf[i] <= u} clamped to last == #{i < L : i < last and cdf[i] <= u} (cdf nondecreasing:
    # a sequential cumsum of p >= 0; cummax keeps the flags o > i monotone should a cumsum not be).
    thr = jnp.where(jnp.arange(num_classes) < tab.last[:, None], tab.cdf[:, :num_classes], 2.0)
    thr = jax.lax.cummax(thr, axis=1)
    p_d = jnp.clip(observation.detection_probabilities(params, pose, mean, grid), 0.0, 1.0)
    return RolloutTables(thr=thr, log_pd=jnp.log(p_d), log_miss=tab.log_lik[:, 0], info=tab.info)


def _pick(flags, values):
    """``values[#true flags]`` for flags ``f_i = (o > i)``; a ``where`` chain, no gather."""
    out = values[0]
    for i, f in enumerate(flags):
        out = jnp.where(f, values[i + 1], out)
    return out


def _accumulate(tab: RolloutTables, is_class, u: chex.Array):
    """Outcome counts and log-likelihood sums of every sample over the horizon (no gathers).

    Args:
      tab: ``RolloutTables`` with leading ``[S, T]``.
      is_class: ``L`` bool ``[K]`` one-hots of the samples' classes (hoisted out of the step loop).
      u: ``[K, T+1]`` the uniforms (column ``k`` for step ``k``).

    Returns:
      ``(added [S, K], acc, above)``: precision added; ``acc[c]`` ``[S, K]`` the summed
      ``log p_d[c]`` (detections) or ``log(1 - p_d[c])`` (misses); ``above[i]`` ``[S, K]`` the number
      of steps with outcome ``> i`` (detections with label ``>= i``).
    """
    num_s, horizon, num_classes = tab.log_pd.shape
    shape = (num_s, u.shape[0])
    zeros = jnp.zeros(shape, u.dtype)
    added, acc, above = zeros, [zeros] * num_classes, [zeros] * num_classes
    for k in range(horizon):
        u_k = u[None, :, k + 1]
        col = lambda a, *i: a[(slice(None), k) + i][:, None]  # noqa: E731  [S, 1] column of step k
        flags = []  # o > i iff thr[c_s, i] <= u, thr of the sample's class (nondecreasing in i)
        for i in range(num_classes):
            thr_i = col(tab.thr, num_classes - 1, i)
            for c in range(num_classes - 2, -1, -1):
                thr_i = jnp.where(is_class[c][None, :], col(tab.thr, c, i), thr_i)
            flags.append(thr_i <= u_k)
        added = added + _pick(flags, [col(tab.info, o) for o in range(num_classes + 1)])
        acc = [a + jnp.where(flags[0], col(tab.log_pd, c), col(tab.log_miss, c)) for c, a in enumerate(acc)]
        above = [a + f.astype(u.dtype) for a, f in zip(above, flags)]
    return added, acc, above


def _final_log_weights(class_probs: chex.Array, confusion: chex.Array, acc, above) -> chex.Array:
    """``log w_T [S, K, L] = log p_0 + acc + sum_j n_j log C[:, j]`` with ``n_j = above[j] - above[j+1]``."""
    num_classes = class_probs.shape[-1]
    log_c = jnp.log(confusion)
    counts = [above[j] - above[j + 1] if j + 1 < num_classes else above[j] for j in range(num_classes)]
    out = []
    for c in range(num_classes):
        w = jnp.log(class_probs[c]) + acc[c]
        for j, n in enumerate(counts):
            w = w + jnp.where(n > 0, n * log_c[c, j], 0.0)  # 0 * log 0 would be NaN
        out.append(w)
    return jnp.stack(out, axis=-1)


def sample_entropies(mean: chex.Array, cov: chex.Array, class_probs: chex.Array, poses: chex.Array,
                     params: SensorParams, key: chex.PRNGKey, num_samples: int,
                     grid: Optional[OccupancyGrid] = None, *, w_pose=1.0, w_class=1.0) -> chex.Array:
    """Per-sample terminal values ``w_pose H_pose + w_class H_class`` of each sequence. ``[S, K]``.

    ``expected_entropy`` is their mean over samples; tests use the spread for standard errors.
    The rollout is the accumulated one of the module docstring (the same outcomes as
    ``sample_step``). Arguments as in ``expected_entropy``.
    """
    _check_poses(poses)
    horizon = poses.shape[1]
    u = crn_uniforms(key, num_samples, horizon)  # [K, T+1]
    classes = sample_classes(u[:, 0], class_probs)  # [K]
    is_class = [classes == c for c in range(class_probs.shape[-1])]
    per_step = jax.vmap(rollout_tables, in_axes=(None, 0, None, None))
    tab = jax.vmap(per_step, in_axes=(None, 0, None, None))(mean, poses, params, grid)  # [S, T, ...]
    added, acc, above = _accumulate(tab, is_class, u)
    log_w = _final_log_weights(class_probs, params.confusion, acc, above)
    return sample_value(prior_eigenvalues(cov), added, log_w, w_pose, w_class)


def expected_entropy(mean: chex.Array, cov: chex.Array, class_probs: chex.Array, poses: chex.Array,
                     params: SensorParams, key: chex.PRNGKey, num_samples: int,
                     grid: Optional[OccupancyGrid] = None, *, w_pose=1.0, w_class=1.0) -> chex.Array:
    """Monte Carlo ``J_K`` of a batch of pose sequences with common random numbers. ``[S]``.

    Args:
      mean: ``[3]`` belief mean of the target object.
      cov: ``[3, 3]`` belief covariance (positive definite).
      class_probs: ``[L]`` class belief (normalised).
      poses: ``[S, T, 4]`` robot pose sequences ``x_1..x_T`` (motion is not checked here).
      params: the sensor model.
      key: PRNG key; consumed (``crn_uniforms(key, num_samples, T)``).
      num_samples: ``K`` (static).
      grid: optional occupancy grid, used for line of sight in ``p_d``.
      w_pose, w_class: weights of the pose and class entropies.

    Returns:
      ``[S]`` the sample mean of ``w_pose H_pose(cov_T) + w_class H_class(p_T)`` (nats); every
      sequence sees the same samples.

    Raises:
      ValueError (naming the argument): ``num_samples`` not an int >= 1, a shape that is not one
      belief's (``mean (3,)``, ``cov (3, 3)``, ``class_probs (L,)``; ``poses (S, T, 4)``), or concrete
      ``params`` / weights out of range. Traced values are not checked: a NaN belief gives NaN.
    """
    checks.positive_int("entropy.expected_entropy", "num_samples", num_samples)
    _check_inputs("entropy.expected_entropy", mean, cov, class_probs, poses, params, grid, w_pose, w_class)
    return jnp.mean(sample_entropies(mean, cov, class_probs, poses, params, key, num_samples, grid,
                                     w_pose=w_pose, w_class=w_class), axis=-1)


def outcome_sequences(num_outcomes: int, horizon: int) -> np.ndarray:
    """All ``num_outcomes^horizon`` outcome index sequences, lexicographic. ``[M, T]`` int32."""
    if num_outcomes ** horizon > _MAX_EXACT_SEQUENCES:
        raise ValueError(
            f"expected_entropy_exact enumerates (L+1)^T = {num_outcomes}^{horizon} outcome sequences, "
            f"more than {_MAX_EXACT_SEQUENCES}; use expected_entropy for this horizon")
    return np.array(list(itertools.product(range(num_outcomes), repeat=horizon)), dtype=np.int32).reshape(
        -1, horizon)


def expected_entropy_exact(mean: chex.Array, cov: chex.Array, class_probs: chex.Array, poses: chex.Array,
                           params: SensorParams, grid: Optional[OccupancyGrid] = None, *,
                           w_pose=1.0, w_class=1.0) -> chex.Array:
    """Exact ``J`` by enumerating all ``(L+1)^T`` outcome sequences (small ``T``). ``[S]``.

    ``J = sum_c p_0(c) sum_o P(o | c, X) [w_pose H_pose + w_class H_class](posterior after o)``, the
    posterior after ``o`` being the same deterministic rollout the sampled objective uses.
    Arguments (and their checks) as in ``expected_entropy``.
    """
    _check_inputs("entropy.expected_entropy_exact", mean, cov, class_probs, poses, params, grid, w_pose, w_class)
    horizon = poses.shape[1]
    num_classes = class_probs.shape[-1]
    outcomes = jnp.asarray(outcome_sequences(num_classes + 1, horizon))  # [M, T]
    eig = prior_eigenvalues(cov)
    tables = _tables_for(mean, poses, params, grid)
    log_w0 = jnp.log(class_probs)
    steps = jnp.arange(horizon)

    def one_sequence(tab: StepTables) -> chex.Array:
        def one_outcome(o: chex.Array) -> tuple[chex.Array, chex.Array]:
            added = jnp.sum(tab.info[steps, o])
            step_lik = tab.log_lik[steps, :, o]  # [T, L]
            log_w, _ = jax.lax.scan(lambda w, ll: (class_update(w, ll), None), log_w0, step_lik)
            return sample_value(eig, added, log_w, w_pose, w_class), jnp.sum(step_lik, axis=0)

        values, log_p = jax.vmap(one_outcome)(outcomes)  # [M], [M, L]
        weights = class_probs[None, :] * jnp.exp(log_p)
        return jnp.sum(jnp.where(weights > 0, weights * values[:, None], 0.0))

    return jax.vmap(one_sequence)(tables)


__all__ = [
    "StepTables", "RolloutTables", "rollout_tables", "gaussian_entropy", "categorical_entropy", "log_categorical_entropy",
    "pose_entropy_from_information", "prior_eigenvalues", "outcome_probabilities", "step_tables",
    "crn_uniforms", "sample_classes", "inverse_cdf", "class_update", "sample_step", "sample_value",
    "sample_entropies", "expected_entropy", "outcome_sequences", "expected_entropy_exact",
]
