"""Input checks at the public entry points (``bnb.search``, ``entropy.expected_entropy``, ``belief.update``, ...).

What is checked, and when:

* **Static structure, always** (it is known while tracing): array shapes, ``PlannerConfig`` and
  other static settings (``validate()``). A wrong one raises ``ValueError`` naming the function,
  the argument and the expected shape or range, at trace time, so also under ``jit``/``vmap``
  (where shapes are those of one batch element).
* **Values, when they are concrete** (eager calls, or constants closed over by a jitted
  function): ``SensorParams.validate()`` (ranges of every field) and integer labels in range.
  Under tracing values are unknown, so nothing is checked there and nothing is paid at run time.
* **Traced values are made safe, not checked**: a non-finite belief (NaN or inf mean, covariance,
  class probabilities or pose) makes ``bnb.search`` / ``bnb.exhaustive`` report ``value`` and
  ``lower_bound`` NaN and ``optimal`` False (``poison_search``); an out-of-range traced label
  makes the belief it would update NaN (``label_ok``) instead of being clamped to the nearest
  class by JAX's gather. NaN propagates, so the corruption shows wherever the result is used;
  ``jnp.isnan`` finds it, and ``jax.debug_nans`` stops at the first one.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np


def is_traced(tree) -> bool:
    """Whether any leaf of ``tree`` is a tracer (inside ``jit``, ``vmap``, ``grad``, ...)."""
    return any(isinstance(x, jax.core.Tracer) for x in jax.tree_util.tree_leaves(tree))


def shape(where: str, name: str, x, expected: tuple) -> None:
    """Raises ``ValueError`` unless ``x`` has exactly ``expected`` shape (``None`` entries: any size >= 1)."""
    got = tuple(np.shape(x))
    ok = len(got) == len(expected) and all(e is None and g >= 1 or g == e for g, e in zip(got, expected))
    if not ok:
        want = "(" + ", ".join("n" if e is None else str(e) for e in expected) + (",)" if len(expected) == 1 else ")")
        raise ValueError(f"{where}: {name} must have shape {want} (one instance; vmap for a batch), got {got}")


def positive_int(where: str, name: str, value) -> None:
    if not (isinstance(value, (int, np.integer)) and not isinstance(value, bool) and value >= 1):
        raise ValueError(f"{where}: {name} must be a static int >= 1, got {value!r}")


def sensor_params(where: str, params) -> None:
    """``params.validate()`` when its values are concrete (ranges of every field), prefixed by ``where``."""
    from sb2g_jax.config import SensorParams

    if not isinstance(params, SensorParams):
        raise TypeError(f"{where}: params must be a SensorParams, got {type(params).__name__}")
    if is_traced(params):
        return
    try:
        params.validate()
    except (ValueError, TypeError) as err:
        raise type(err)(f"{where}: params: {err}") from None


def validated(where: str, name: str, value, cls) -> None:
    """``TypeError`` unless ``value`` is a ``cls``; its ``validate()``'s ``ValueError`` prefixed with
    ``where: name:``."""
    if not isinstance(value, cls):
        raise TypeError(f"{where}: {name} must be {cls.__name__}, got {type(value).__name__}")
    try:
        value.validate()
    except ValueError as err:
        raise ValueError(f"{where}: {name}: {err}") from None


def planner_config(where: str, config) -> None:
    from sb2g_jax.config import PlannerConfig

    validated(where, "config", config, PlannerConfig)


def grid(where: str, g) -> None:
    from sb2g_jax.grid import OccupancyGrid

    if g is None:
        return
    if not isinstance(g, OccupancyGrid):
        raise TypeError(f"{where}: grid must be an OccupancyGrid or None, got {type(g).__name__}")
    if np.ndim(g.data) != 2:
        raise ValueError(f"{where}: grid.data must have shape (H, W) (one grid; vmap for a batch), "
                         f"got {tuple(np.shape(g.data))}")


def target_belief(where: str, mean, cov, class_probs, params) -> None:
    """Shapes of one object's belief: ``mean (3,)``, ``cov (3, 3)``, ``class_probs (L,)`` with ``L`` from params."""
    shape(where, "mean", mean, (3,))
    shape(where, "cov", cov, (3, 3))
    shape(where, "class_probs", class_probs, (int(np.shape(params.p0)[-1]),))


def planner_inputs(where: str, mean, cov, class_probs, robot_pose, g, params, config) -> None:
    """Everything ``bnb.search`` / ``bnb.exhaustive`` can check before tracing the search."""
    planner_config(where, config)
    sensor_params(where, params)
    target_belief(where, mean, cov, class_probs, params)
    shape(where, "robot_pose", robot_pose, (4,))
    grid(where, g)


def all_finite(*arrays) -> jax.Array:
    """``[]`` bool: every entry of every array is finite."""
    return jnp.all(jnp.stack([jnp.all(jnp.isfinite(jnp.asarray(a))) for a in arrays]))


def poison_search(result, *inputs):
    """A ``SearchResult`` that cannot pass for a valid plan when ``inputs`` are not finite or the
    value is NaN: ``value`` and ``lower_bound`` NaN, ``optimal`` False (indices and poses kept)."""
    bad = ~all_finite(*inputs) | jnp.isnan(result.value)
    nan = jnp.asarray(jnp.nan, jnp.result_type(result.value))
    return result.replace(value=jnp.where(bad, nan, result.value),
                          lower_bound=jnp.where(bad, nan, result.lower_bound),
                          optimal=result.optimal & ~bad)


def label_ok(where: str, name: str, label, num_classes: int, mask=None) -> jax.Array:
    """``[...]`` bool: ``0 <= label < num_classes``. Concrete labels out of range (where ``mask``) raise
    ``ValueError``; traced ones come back False, for the caller to turn its result into NaN."""
    if not is_traced((label, mask)):
        lab = np.asarray(label)
        real = np.ones(lab.shape, bool) if mask is None else np.asarray(mask, bool)
        bad = real & ((lab < 0) | (lab >= num_classes))
        if np.any(bad):
            first = lab[bad].ravel()[0]
            raise ValueError(f"{where}: {name} must be a class in [0, {num_classes}), got {first}")
    lab = jnp.asarray(label)
    return (lab >= 0) & (lab < num_classes)


__all__ = ["is_traced", "shape", "positive_int", "sensor_params", "planner_config", "grid", "target_belief",
           "planner_inputs", "all_finite", "poison_search", "label_ok"]
