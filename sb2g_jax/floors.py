"""Which floor a height is on: the one rule, for the simulator, the belief, the closed loop and plots.

``floor_index(z, floor_height) = floor(z / floor_height + FLOOR_TOLERANCE)`` (DESIGN.md section 3
with a tolerance): a height a float rounding below a floor's level, as at the end of a stair climb,
counts as that floor. Robots stand at floor level plus their radius (``sim``), far from the
boundary. This module imports neither JAX nor MuJoCo, so host-side code (``plots``) can use it.
"""

from __future__ import annotations

import sys

import numpy as np

FLOOR_TOLERANCE = 1e-3  # in floor heights (5 mm at 5 m)


def floor_index(z, floor_height):
    """The floor of height ``z`` (m).

    Args:
      z: ``[...]`` heights (a pose's ``pz``); floor_height: ``[]`` metres from floor to floor.

    Returns:
      ``[...]`` int32 under JAX (traced or JAX arrays in); int64 NumPy for NumPy or Python input
      (host-side analysis of saved traces), computed in float64.
    """
    jax = sys.modules.get("jax")  # no JAX imported: the input cannot be a JAX array
    if jax is not None and (isinstance(z, jax.Array) or isinstance(floor_height, jax.Array)):
        import jax.numpy as jnp

        return jnp.floor(z / floor_height + FLOOR_TOLERANCE).astype(jnp.int32)
    return np.floor(np.asarray(z, np.float64) / float(floor_height) + FLOOR_TOLERANCE).astype(np.int64)


__all__ = ["FLOOR_TOLERANCE", "floor_index"]
