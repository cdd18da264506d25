"""A scripted belief demo: a robot walks a corridor past a fire extinguisher and a look-alike.

It shows the belief core at work on the default sensor model: detections sampled from the
observation model (with the confusion that makes a distractor look like an extinguisher), the
update ``tau`` with gated data association, negative information from missed detections, and
the belief sets of DESIGN section 7. The whole walk is one jitted ``lax.scan``.
"""

from __future__ import annotations

import time

import jax
import jax.numpy as jnp
import numpy as np

from sb2g_jax import belief as bel
from sb2g_jax import observation as obs
from sb2g_jax.config import CLASS_NAMES, FIRE_EXTINGUISHER, OTHER, SensorParams, TransitionThresholds
from sb2g_jax.grid import OccupancyGrid

# A 20 m x 4 m corridor (0.25 m cells) walled on both long sides.
_RES = 0.25
_OBJECTS = np.array([[8.0, 1.9, 0.6], [14.0, -1.9, 0.6]], dtype=np.float32)  # extinguisher, distractor
_TRUE_CLASS = np.array([FIRE_EXTINGUISHER, OTHER], dtype=np.int32)


def corridor_grid() -> OccupancyGrid:
    data = np.zeros((18, 84), dtype=np.int8)
    data[0, :] = 1
    data[-1, :] = 1
    return OccupancyGrid.create(data, _RES, origin=(-1.0, -2.25))


def _walk(params, grid, key, num_steps: int):
    poses = jnp.stack([jnp.linspace(0.0, 19.0, num_steps), jnp.zeros(num_steps), jnp.zeros(num_steps),
                       jnp.zeros(num_steps)], -1)
    objects = jnp.asarray(_OBJECTS)
    classes = jnp.asarray(_TRUE_CLASS)

    def step(b, inputs):
        pose, k = inputs
        keys = jax.random.split(k, objects.shape[0])
        det = jax.vmap(lambda kk, y, c: obs.sample_detection(kk, params, pose, y, 0.0, c, grid))(keys, objects, classes)
        frame = bel.Detections(pos=det.pos, yaw=det.yaw, label=det.label, score=det.score, mask=det.detected,
                               object_id=jnp.full(det.label.shape, -1, jnp.int32))
        b = b.replace(robot=b.robot.replace(mean=pose))
        b = bel.update(b, frame, params, grid)
        return b, (det.detected, det.label, b.objects.class_probs, b.objects.active)

    b0 = bel.init_belief(4, poses[0])
    return jax.lax.scan(step, b0, (poses, jax.random.split(key, num_steps)))


def run(seed: int = 0, num_steps: int = 39, out=print) -> dict:
    """Runs the walk and prints what happens. Returns the final class beliefs of the opened slots."""
    params = SensorParams.default()
    thresholds = TransitionThresholds.default()
    grid = corridor_grid()
    out("sb2g demo: belief core on a scripted corridor walk (default sensor model)")
    out(f"  objects: fire extinguisher at {_OBJECTS[0, :2].tolist()}, FE-like distractor at {_OBJECTS[1, :2].tolist()}")
    t0 = time.perf_counter()
    final, (detected, labels, probs, active) = jax.jit(_walk, static_argnums=3)(params, grid, jax.random.PRNGKey(seed), num_steps)
    jax.block_until_ready(final)
    out(f"  {num_steps} steps jitted and run in {time.perf_counter() - t0:.2f} s on {jax.devices()[0].device_kind}")
    detected, labels, probs, active = map(np.asarray, (detected, labels, probs, active))
    for k in range(0, num_steps, 4):
        seen = [f"obj{i}->{CLASS_NAMES[labels[k, i]]}" for i in range(2) if detected[k, i]]
        slots = [f"slot{j} p(FE)={probs[k, j, FIRE_EXTINGUISHER]:.2f} p(other)={probs[k, j, OTHER]:.2f}"
                 for j in range(probs.shape[1]) if active[k, j]]
        out(f"  t={k:2d} x={19.0 * k / (num_steps - 1):5.1f} m  detections: {', '.join(seen) or '-':38s} {'; '.join(slots)}")
    result = {}
    robot_end = np.asarray(final.robot.mean)
    sets = bel.belief_sets(final.objects, final.robot.mean, FIRE_EXTINGUISHER, thresholds)
    for j in np.flatnonzero(np.asarray(final.objects.active)):
        mean = np.asarray(final.objects.mean[j])
        p = np.asarray(final.objects.class_probs[j])
        where = "search set (worth an active search)" if bool(sets.search[j]) else (
            "reject set (not an extinguisher)" if bool(sets.reject[j]) else "neither set yet")
        out(f"  final slot {j}: mean=({mean[0]:.2f}, {mean[1]:.2f}) "
            f"class={CLASS_NAMES[int(p.argmax())]} p={p.max():.2f} -> {where}")
        result[int(j)] = p
    out(f"  detections dropped for lack of slots: {int(final.dropped)}; robot ended at x={robot_end[0]:.1f} m")
    return result
