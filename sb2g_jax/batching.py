"""Run an expensive step only for the elements of a batch that need it (``where_needed``).

Under ``jax.vmap`` a ``lax.cond`` becomes a select: both branches run for every element. For a
step that few elements of a batch need at any moment (the branch-and-bound plan of the robots
that are searching, say 5 of 100), ``where_needed`` gathers the needing elements into fixed-size
sub-batches, runs the step on those only, and scatters the results back; unbatched it is a plain
``lax.cond``. Fixed shapes throughout (``jit``-safe): the number of sub-batches is a
``while_loop``'s trip count, none when no element needs the step.
"""

from __future__ import annotations

import math
from typing import Any, Callable

import jax
import jax.numpy as jnp
from jax.custom_batching import custom_vmap


def where_needed(fn: Callable[..., Any], otherwise: Callable[..., Any], *, fraction: float = 0.25) -> Callable[..., Any]:
    """``g(need, *args) = fn(*args) if need else otherwise(*args)``, with ``fn`` run only where needed under ``vmap``.

    Args:
      fn: the expensive step, a function of pytree arguments returning a pytree.
      otherwise: a cheap function of the same arguments with the same output structure (what an
        element that does not need ``fn`` gets).
      fraction: in (0, 1], static: under ``vmap`` over ``B`` elements the needing ones are run
        in sub-batches of ``ceil(fraction * B)`` (in batch order), as many as needed.

    Returns:
      ``g(need, *args)`` with ``need`` a ``[]`` bool. Each element's result is that of its own
      ``fn`` call whatever the rest of the batch holds (up to XLA's float reassociation across
      batch shapes); ``fraction`` only trades the size of a sub-batch against their number.
      Arguments that are not batched are passed to every sub-batch as they are.

    Raises:
      ValueError: ``fraction`` outside (0, 1].
    """
    if not 0 < fraction <= 1:
        raise ValueError(f"where_needed: fraction must be in (0, 1], got {fraction!r}")

    @custom_vmap
    def masked(need, *args):
        return jax.lax.cond(need, lambda: fn(*args), lambda: otherwise(*args))

    @masked.def_vmap
    def rule(axis_size, in_batched, need, *args):
        need_batched, *args_batched = in_batched
        axes = tuple(jax.tree.map(lambda b: 0 if b else None, ab) for ab in args_batched)
        none = jax.vmap(otherwise, in_axes=axes, axis_size=axis_size)(*args)
        if not need_batched:  # one answer for the whole batch
            out = jax.lax.cond(need, lambda: jax.vmap(fn, in_axes=axes, axis_size=axis_size)(*args), lambda: none)
            return out, jax.tree.map(lambda _: True, out)
        cap = max(1, min(axis_size, math.ceil(fraction * axis_size)))
        order = jnp.argsort(~need, stable=True).astype(jnp.int32)  # the needing elements first, in order
        count = jnp.sum(need.astype(jnp.int32))

        def body(carry):
            start, acc = carry
            pos = start + jnp.arange(cap, dtype=jnp.int32)
            idx = order[jnp.minimum(pos, axis_size - 1)]
            sub = [jax.tree.map(lambda x, b: x[idx] if b else x, a, ab) for a, ab in zip(args, args_batched)]
            out = jax.vmap(fn, in_axes=axes)(*sub)
            dest = jnp.where(pos < count, idx, axis_size)  # past the needing ones: dropped
            acc = jax.tree.map(lambda a, o: a.at[dest].set(o, mode="drop"), acc, out)
            return start + cap, acc

        _, out = jax.lax.while_loop(lambda c: c[0] < count, body, (jnp.int32(0), none))
        return out, jax.tree.map(lambda _: True, out)

    return masked


__all__ = ["where_needed"]
