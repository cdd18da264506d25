"""The referee: the only code of an episode that reads the world's true objects.

It scores what the robot does against the truth: an inspection behaviour that completes reads the
nearest true object of its class where the robot believes the target is (``inspection``), the
coverage baseline's ``B^l`` passes are scored the same way (``passes``), staircases climbed count
as inspected (``climbs``), and every control step adds to the path length and the closest
distance reached to each object (``step``). ``record`` is the per-decision ``Trace``.

Inspection outcome: when an inspection behaviour completes on slot ``i`` of class ``l``, the
nearest true object of class ``l`` on the robot's floor within ``inspect_tolerance`` of where the
slot is relative to the robot (its mean relative to the odometry pose, placed at the true pose:
what the robot reads is what stands in front of it, however far its odometry has drifted) is
inspected (its hidden attribute is read); none there is a false inspection.
"""

from __future__ import annotations

from typing import NamedTuple

import chex
import jax
import jax.numpy as jnp

from sb2g_jax import belief as bel
from sb2g_jax import sim
from sb2g_jax.config import DOOR, FIRE_EXTINGUISHER, OTHER, STAIRS
from sb2g_jax.floors import floor_index

CLOSEST_CAP = 5.0  # m: each object's closest-distance metric is capped here


class Metrics(NamedTuple):
    inspected: chex.Array  # [O] bool true object inspected
    inspect_time: chex.Array  # [O] s when it was inspected (inf if not)
    inspect_path: chex.Array  # [O] m travelled when it was inspected (inf if not)
    false_inspections: chex.Array  # [] int32
    closest: chex.Array  # [O] closest planar distance reached so far on the object's floor (m)
    path_length: chex.Array  # [] m travelled
    failed: chex.Array  # [] bool
    detections: chex.Array  # [O] int32 camera detections of the object so far (a staircase: of either end)


class Trace(NamedTuple):
    """Recorded once per decision."""

    time: chex.Array  # [D] s
    pose: chex.Array  # [D, 4] true pose
    node: chex.Array  # [D] int32
    target: chex.Array  # [D] int32
    mode: chex.Array  # [D] int32 the plan's mode (behaviors.IDLE / NAVIGATE / VELOCITY / CLIMB)
    goal: chex.Array  # [D, 2] centroid of the navigation goal cells (nan when the plan does not navigate)
    odom_pose: chex.Array  # [D, 4] the robot's own pose estimate
    inspected: chex.Array  # [D] int32 objects inspected so far
    closest_sum: chex.Array  # [D] m sum of capped closest distances
    path_length: chex.Array  # [D] m
    false_inspections: chex.Array  # [D] int32
    failed: chex.Array  # [D] bool
    covered: chex.Array  # [D] camera coverage of the known free space of the robot's floor (0..1), at the decision


def interest_mask(world) -> chex.Array:
    """Objects that count: real slots of class extinguisher, door or stairs. ``[O]``."""
    return world.obj_mask & (world.obj_class != OTHER)


def truth_check(world, metrics: Metrics, objects: bel.ObjectBelief, slot, label, floor, fire, time, tol, near=True,
                 frame=None):
    """Inspection of ``slot`` (believed class ``label``): read the nearest true object there, or count a false one.

    ``near`` ``[O]`` (or True) restricts the objects the robot can physically read from where it is.
    ``frame``: ``(odom_pose [4], true_pose [4])``: the slot is where the robot believes it is
    *relative to itself*, placed in the world from the robot's true pose (what it reads is what is
    in front of it, whatever its odometry drift); ``None``: the slot's mean as a world position.
    """
    t = jnp.maximum(slot, 0)
    xy = objects.mean[t, :2]
    if frame is not None:
        odom, true = frame
        xy = sim.to_odom_frame(odom, true, objects.mean[t], 0.0)[0][:2]  # odometry frame -> world
    d_bottom = jnp.linalg.norm(world.obj_pos[:, :2] - xy, axis=-1)
    # A staircase is also what its top end on the floor above shows (sim: both ends are seen).
    d_top = jnp.linalg.norm(world.stair_top[:, :2] - xy, axis=-1)
    at_bottom = (world.obj_floor == floor) & (d_bottom <= tol)
    at_top = (world.obj_class == STAIRS) & (world.obj_floor + 1 == floor) & (d_top <= tol)
    d = jnp.where(at_bottom, d_bottom, d_top)
    ok = world.obj_mask & (world.obj_class == label) & (at_bottom | at_top) & near
    best = jnp.argmin(jnp.where(ok, d, jnp.inf))
    hit = fire & jnp.any(ok)
    new = hit & ~metrics.inspected[best]
    inspected = metrics.inspected.at[best].set(metrics.inspected[best] | hit)
    inspect_time = metrics.inspect_time.at[best].set(jnp.where(new, time, metrics.inspect_time[best]))
    inspect_path = metrics.inspect_path.at[best].set(jnp.where(new, metrics.path_length, metrics.inspect_path[best]))
    false = metrics.false_inspections + (fire & ~jnp.any(ok)).astype(jnp.int32)
    return metrics._replace(inspected=inspected, inspect_time=inspect_time, inspect_path=inspect_path,
                            false_inspections=false)


def init_metrics(world) -> Metrics:
    """No object inspected, nothing travelled. ``[O]`` per-object fields."""
    o = world.obj_pos.shape[0]
    return Metrics(inspected=jnp.zeros(o, bool), inspect_time=jnp.full(o, jnp.inf), inspect_path=jnp.full(o, jnp.inf),
                   false_inspections=jnp.zeros((), jnp.int32), closest=jnp.full(o, CLOSEST_CAP),
                   path_length=jnp.zeros(()), failed=jnp.zeros((), bool), detections=jnp.zeros(o, jnp.int32))


def inspection(world, metrics: Metrics, objects: bel.ObjectBelief, slot, label, floor, finished, time, sim_state,
               odom_pose, *, tolerance, reach) -> Metrics:
    """An inspection of ``slot`` as class ``label`` (``-1``: none) that ``finished`` (``[]`` bool) at this decision.

    The reading is of a real object only if the robot actually stands near it (true planar
    distance <= ``reach``); the slot is placed from the robot's true pose (``truth_check``).
    """
    true_now = sim.true_pose(sim_state)
    near = jnp.linalg.norm(world.obj_pos[:, :2] - true_now[:2], axis=-1) <= reach
    return truth_check(world, metrics, objects, slot, label, floor, (label >= 0) & finished, time, tolerance,
                       near=near, frame=(odom_pose, true_now))


def passes(world, metrics: Metrics, objects: bel.ObjectBelief, passing, floor, time, sim_state, odom_pose, *,
           tolerance) -> Metrics:
    """The coverage baseline's ``B^l`` passes (``passing [3, N]``, rows extinguisher, door, stairs:
    ``agent.on_the_way``), each scored as an inspection of that slot."""
    frame = (odom_pose, sim.true_pose(sim_state))
    for row, label in enumerate((FIRE_EXTINGUISHER, DOOR, STAIRS)):
        def check(m, i, row=row, label=label):
            return truth_check(world, m, objects, i, label, floor, passing[row, i], time, tolerance, frame=frame), None

        metrics, _ = jax.lax.scan(check, metrics, jnp.arange(objects.mean.shape[0]))
    return metrics


def step(world, metrics: Metrics, true_before, sensor) -> Metrics:
    """Path length, closest distances (objects of interest on the robot's true floor), detections
    and failure after one simulator step (``sensor``: its ``sim.SensorData``)."""
    true_after = sensor.true_pose
    step_len = jnp.where(sensor.climbing, 0.0, jnp.linalg.norm(true_after[:2] - true_before[:2]))
    f_true = floor_index(true_after[2], world.floor_height)
    dist = jnp.linalg.norm(world.obj_pos[:, :2] - true_after[:2], axis=-1)
    dist = jnp.where((world.obj_floor == f_true) & interest_mask(world), dist, jnp.inf)
    # Detections name their source (objects 0..O-1, staircase top ends O..2O-1, clutter NO_SOURCE):
    # what the cameras reported of each object, for the miss diagnostics (seen, or never in view).
    o = world.obj_pos.shape[0]
    det = sensor.detections
    real = det.mask & (det.object_id >= 0) & (det.object_id < 2 * o)
    seen = jnp.zeros(o, jnp.int32).at[jnp.where(real, det.object_id % o, 0)].add(real.astype(jnp.int32))
    return metrics._replace(path_length=metrics.path_length + step_len, closest=jnp.minimum(metrics.closest, dist),
                            failed=metrics.failed | sensor.failed, detections=metrics.detections + seen)


def climbs(metrics: Metrics, sim_state) -> Metrics:
    """Staircases climbed count as inspected (the simulator knows which one)."""
    climbed = (sim_state.climbs > 0) & ~metrics.inspected
    return metrics._replace(inspected=metrics.inspected | (sim_state.climbs > 0),
                            inspect_time=jnp.where(climbed, sim_state.time, metrics.inspect_time),
                            inspect_path=jnp.where(climbed, metrics.path_length, metrics.inspect_path))


def record(world, metrics: Metrics, sim_state, node, target, plan_mode, goal_xy, odom_pose, covered) -> Trace:
    """The decision's ``Trace`` record (fields without the leading ``[D]`` axis)."""
    interest = interest_mask(world)
    return Trace(time=sim_state.time, pose=sim.true_pose(sim_state), node=node, target=target, mode=plan_mode,
                 goal=goal_xy, odom_pose=odom_pose, inspected=jnp.sum(metrics.inspected & interest).astype(jnp.int32),
                 closest_sum=jnp.sum(jnp.where(interest, jnp.minimum(metrics.closest, CLOSEST_CAP), 0.0)),
                 path_length=metrics.path_length, false_inspections=metrics.false_inspections,
                 failed=metrics.failed, covered=covered.astype(jnp.float32))


__all__ = ["CLOSEST_CAP", "Metrics", "Trace", "interest_mask", "init_metrics", "truth_check", "inspection", "passes",
           "step", "climbs", "record"]
