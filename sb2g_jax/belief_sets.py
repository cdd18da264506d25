"""The belief-set predicates of DESIGN section 7 for one slot (``in_search_set``, ``in_behavior_set``,
``in_reject_set``: Table I's thresholds on the class probability, the largest position std and the
expected distance) and ``belief_sets`` for every slot of an ``ObjectBelief`` at once (``belief``
re-exports them)."""

from __future__ import annotations

import itertools
import math
from typing import NamedTuple

import chex
import jax
import jax.numpy as jnp
import numpy as np

from sb2g_jax.config import TransitionThresholds


# Probabilists' Gauss-Hermite rule with 3 nodes, tensorised over 3 axes: 27 points.
_GH_NODES = np.array([-math.sqrt(3.0), 0.0, math.sqrt(3.0)])
_GH_WEIGHTS = np.array([1.0 / 6.0, 2.0 / 3.0, 1.0 / 6.0])
_CUBATURE_POINTS = np.array(list(itertools.product(_GH_NODES, repeat=3)), dtype=np.float32)  # [27, 3]
_CUBATURE_WEIGHTS = np.array([np.prod(w) for w in itertools.product(_GH_WEIGHTS, repeat=3)], dtype=np.float32)


def _sqrt_psd(cov: chex.Array) -> chex.Array:
    """A square root ``A`` with ``A A^T = cov`` for symmetric PSD ``cov`` (eigen-decomposition)."""
    vals, vecs = jnp.linalg.eigh(0.5 * (cov + cov.T))
    return vecs * jnp.sqrt(jnp.maximum(vals, 0.0))


def max_std(cov: chex.Array) -> chex.Array:
    """``s = sqrt(largest eigenvalue of cov)`` (m)."""
    return jnp.sqrt(jnp.maximum(jnp.linalg.eigvalsh(0.5 * (cov + cov.T))[-1], 0.0))


def expected_distance(mean: chex.Array, cov: chex.Array, robot_pose: chex.Array) -> chex.Array:
    """``E[||y - p_robot||]`` for ``y ~ N(mean, cov)`` (3-D), by 27-point Gauss-Hermite cubature."""
    pts = mean + jnp.asarray(_CUBATURE_POINTS) @ _sqrt_psd(cov).T  # [27, 3]
    dist = jnp.linalg.norm(pts - robot_pose[:3], axis=-1)
    return jnp.sum(jnp.asarray(_CUBATURE_WEIGHTS) * dist)


def in_search_set(mean, cov, class_probs, label, thresholds: TransitionThresholds):
    """``B^search-l``: ``p(l) > search_prob`` and ``s < search_std``. ``mean`` is unused (uniform API)."""
    del mean
    return (class_probs[label] > thresholds.search_prob) & (max_std(cov) < thresholds.search_std)


def in_behavior_set(mean, cov, class_probs, robot_pose, label, thresholds: TransitionThresholds):
    """``B^l``: ``p(l) > behavior_prob``, ``s < behavior_std`` and ``E[d] < behavior_dist``."""
    return ((class_probs[label] > thresholds.behavior_prob) & (max_std(cov) < thresholds.behavior_std)
            & (expected_distance(mean, cov, robot_pose) < thresholds.behavior_dist))


def certain(objects, label, thresholds: TransitionThresholds):
    """``[N]`` bool: slots whose class ``label`` and position are certain, ``B^l`` less the distance
    condition (``p(l) > behavior_prob`` and ``s < behavior_std``); activity and status not checked."""
    return ((objects.class_probs[:, label] > thresholds.behavior_prob)
            & (jax.vmap(max_std)(objects.cov) < thresholds.behavior_std))


def in_reject_set(class_probs, label, thresholds: TransitionThresholds):
    """``B^a``: ``p(l) < reject_prob`` (the object is confidently not of class ``l``)."""
    return class_probs[label] < thresholds.reject_prob


class BeliefSets(NamedTuple):
    """Membership of every slot in the belief sets for one class (inactive slots are False)."""

    search: chex.Array  # [N] bool
    behavior: chex.Array  # [N] bool
    reject: chex.Array  # [N] bool


def belief_sets(objects, robot_pose: chex.Array, label, thresholds: TransitionThresholds) -> BeliefSets:
    """``B^search-l``, ``B^l`` and ``B^a`` for every slot of ``objects`` and class ``label``."""
    search = jax.vmap(lambda m, c, p: in_search_set(m, c, p, label, thresholds))(objects.mean, objects.cov, objects.class_probs)
    behavior = jax.vmap(lambda m, c, p: in_behavior_set(m, c, p, robot_pose, label, thresholds))(
        objects.mean, objects.cov, objects.class_probs)
    reject = jax.vmap(lambda p: in_reject_set(p, label, thresholds))(objects.class_probs)
    act = objects.active
    return BeliefSets(search=search & act, behavior=behavior & act, reject=reject & act)
