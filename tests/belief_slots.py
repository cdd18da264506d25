"""A hand-built ``ObjectBelief`` of ``N`` slots, shared by the track-management and agent tests."""

import jax.numpy as jnp
import numpy as np

from sb2g_jax import belief as bel

N = 6


def slots(entries):
    """An ObjectBelief of N slots from ``(xy, class, p, floor, detections, status)`` entries."""
    o = bel.init_objects(N)
    for i, (xy, cls, p, floor, ndet, status) in enumerate(entries):
        probs = np.full(4, (1 - p) / 3)
        probs[cls] = p
        o = o.replace(mean=o.mean.at[i].set(jnp.array([xy[0], xy[1], 5.0 * floor])),
                      cov=o.cov.at[i].set(0.01 * (i + 1) * jnp.eye(3)), yaw=o.yaw.at[i].set(0.1 * i),
                      class_probs=o.class_probs.at[i].set(jnp.asarray(probs, jnp.float32)),
                      active=o.active.at[i].set(True), floor=o.floor.at[i].set(floor),
                      num_detections=o.num_detections.at[i].set(ndet), status=o.status.at[i].set(status))
    return o
