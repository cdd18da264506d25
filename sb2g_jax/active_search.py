"""The active semantic search policy ``rho^l`` (paper IV-C, DESIGN.md section 5), receding horizon.

At every step: if the class and pose conditions of ``B^l`` already hold (``p(l) > behavior_prob``
and ``s < behavior_std``) the robot drives towards the stand-off point instead of planning
(DESIGN: the remaining condition ``E[d] < behavior_dist`` is geometric); otherwise it plans with
``bnb.search`` and executes the first pose of the plan. It then observes the true object with
``observation.sample_detection`` and updates the single-object belief with
``belief.detection_update`` or ``belief.miss_update``, and stops when the belief enters
``B_target = B^l U B^a`` (``belief.in_behavior_set`` / ``belief.in_reject_set``) or after
``max_steps`` steps.

Choices DESIGN leaves open (written down here):

* **Transition.** Deterministic (paper: ``w = 0``): the executed pose is the plan's first pose.
  If the search finds no feasible sequence the robot stays where it is.
* **Stand-off.** The stand-off point is on the line from the belief mean towards the robot, at
  ``standoff_distance`` (default 1.0 m) from the mean (planar). The approach step takes the valid
  primitive (same primitives the planner would draw, from the step's key) whose end point is
  closest to that point; staying is always a candidate.
* **Phantoms.** A "phantom" is a distractor: a real object of class ``OTHER`` detected with
  ``OTHER``'s detection model and confusion row (so it is often labelled an extinguisher). "Nothing
  there at all" is not modelled separately; pass ``true_class=OTHER`` for both.
* **Observations.** One detection draw per step of the true object at the new pose, with line of
  sight through ``grid``; the object's yaw is irrelevant here (0). Scores enter the belief update
  (``detection_update``) but not the planner (DESIGN).
* **Random walk baseline** (``policy="random_walk"``): the same loop, stand-off rule and stopping
  sets, but each step picks a uniformly random valid primitive instead of planning.

Everything is one ``lax.while_loop``; ``vmap`` it over seeds, beliefs and worlds. ``config`` and
``policy``, ``max_steps``, ``standoff_distance`` are static.
"""

from __future__ import annotations

from typing import Optional

import chex
import jax
import jax.numpy as jnp

from sb2g_jax import belief as belief_lib
from sb2g_jax import bnb, observation
from sb2g_jax.config import PlannerConfig, SensorParams, TransitionThresholds
from sb2g_jax.grid import OccupancyGrid

# Outcome codes of ``ActiveSearchResult.outcome``.
RUNNING = 0  # stopped by max_steps before reaching B_target
REACHED_BEHAVIOR = 1  # belief in B^l (switch to the semantic behaviour)
REACHED_REJECT = 2  # belief in B^a (give up on the target)

POLICIES = ("receding_horizon", "random_walk")


@chex.dataclass(frozen=True)
class ActiveSearchResult:
    """End state and history of one active-search episode."""

    outcome: chex.Array  # [] int32 RUNNING / REACHED_BEHAVIOR / REACHED_REJECT
    steps: chex.Array  # [] int32 steps executed
    mean: chex.Array  # [3] final belief mean
    cov: chex.Array  # [3, 3] final belief covariance
    class_probs: chex.Array  # [L] final class belief
    robot_pose: chex.Array  # [4] final robot pose
    trajectory: chex.Array  # [max_steps + 1, 4] poses (repeated after the stop)
    target_prob: chex.Array  # [max_steps + 1] class_probs[label] after each step (repeated after the stop)
    detections: chex.Array  # [] int32 number of steps with a detection


def _in_target(mean, cov, class_probs, robot_pose, label, thresholds) -> chex.Array:
    behave = belief_lib.in_behavior_set(mean, cov, class_probs, robot_pose, label, thresholds)
    reject = belief_lib.in_reject_set(class_probs, label, thresholds)
    return jnp.where(behave, REACHED_BEHAVIOR, jnp.where(reject, REACHED_REJECT, RUNNING)).astype(jnp.int32)


def _candidates(robot_pose, grid, config: PlannerConfig, key) -> tuple[chex.Array, chex.Array]:
    """End poses ``[n, 4]`` of the primitives drawn from ``key`` and whether each step is valid ``[n]``."""
    key_prim, _ = jax.random.split(key)
    prims = bnb.motion_primitives(key_prim, config)
    ends = jax.vmap(lambda c: bnb.step_pose(robot_pose, c, config.dt))(prims)
    valid = jax.vmap(lambda e: bnb.step_valid(grid, robot_pose, e))(ends)
    return ends, valid


def approach_pose(mean, robot_pose, grid, config: PlannerConfig, key, standoff_distance=1.0) -> chex.Array:
    """Next pose towards the stand-off point ``standoff_distance`` from ``mean`` (planar). ``[4]``."""
    ends, valid = _candidates(robot_pose, grid, config, key)
    away = robot_pose[:2] - mean[:2]
    dist = jnp.linalg.norm(away)
    unit = jnp.where(dist > 0, away / jnp.where(dist > 0, dist, 1.0), jnp.array([1.0, 0.0]))
    goal = mean[:2] + standoff_distance * unit
    cost = jnp.where(valid, jnp.linalg.norm(ends[:, :2] - goal, axis=-1), jnp.inf)
    best = jnp.argmin(cost)
    stay_cost = jnp.linalg.norm(robot_pose[:2] - goal)
    return jnp.where(cost[best] < stay_cost, ends[best], robot_pose)


def random_walk_pose(robot_pose, grid, config: PlannerConfig, key) -> chex.Array:
    """A uniformly random valid primitive's end pose (or the current pose if none is valid). ``[4]``."""
    ends, valid = _candidates(robot_pose, grid, config, key)
    _, key_pick = jax.random.split(key)
    logits = jnp.where(valid, 0.0, -jnp.inf)
    pick = jax.random.categorical(key_pick, jnp.where(jnp.any(valid), logits, 0.0))
    return jnp.where(valid[pick], ends[pick], robot_pose)


def plan_step(mean, cov, class_probs, robot_pose, label, grid, params: SensorParams, config: PlannerConfig,
              thresholds: TransitionThresholds, key, *, policy: str = "receding_horizon",
              standoff_distance: float = 1.0) -> chex.Array:
    """The pose ``rho^l`` executes next from the current belief. ``[4]``. Consumes ``key``.

    Stand-off approach when ``B^l``'s class and pose conditions hold, else the first pose of
    ``bnb.search`` (``policy="receding_horizon"``) or a random valid primitive (``"random_walk"``).
    """
    if policy not in POLICIES:
        raise ValueError(f"policy must be one of {POLICIES}, got {policy!r}")
    close_enough = ((class_probs[label] > thresholds.behavior_prob)
                    & (belief_lib.max_std(cov) < thresholds.behavior_std))

    def planned(_):
        if policy == "random_walk":
            return random_walk_pose(robot_pose, grid, config, key)
        res = bnb.search(mean, cov, class_probs, robot_pose, grid, params, config, key)
        return jnp.where(res.feasible, res.poses[0], robot_pose)

    def approach(_):
        return approach_pose(mean, robot_pose, grid, config, key, standoff_distance)

    return jax.lax.cond(close_enough, approach, planned, None)


def observe_and_update(mean, cov, class_probs, robot_pose, true_pos, true_class, grid, params: SensorParams,
                       key):
    """Samples a real detection of the true object and applies tau (detection or miss update).

    Returns ``(mean, cov, class_probs, detected)``.
    """
    det = observation.sample_detection(key, params, robot_pose, true_pos, jnp.zeros((), true_pos.dtype),
                                       true_class, grid)
    d_mean, d_cov, d_probs = belief_lib.detection_update(mean, cov, class_probs, robot_pose, det.pos, det.label,
                                                         det.score, params)
    m_probs = belief_lib.miss_update(mean, class_probs, robot_pose, params, grid)
    return (jnp.where(det.mask, d_mean, mean), jnp.where(det.mask, d_cov, cov),
            jnp.where(det.mask, d_probs, m_probs), det.mask)


def run_active_search(mean, cov, class_probs, robot_pose, true_pos, true_class, label,
                      grid: Optional[OccupancyGrid], params: SensorParams, config: PlannerConfig,
                      thresholds: TransitionThresholds, key, *, max_steps: int = 50,
                      policy: str = "receding_horizon", standoff_distance: float = 1.0) -> ActiveSearchResult:
    """Runs ``rho^l`` for target class ``label`` until ``B^l U B^a`` or ``max_steps``.

    Args:
      mean, cov, class_probs: ``[3]``, ``[3, 3]``, ``[L]`` initial belief of the target object.
      robot_pose: ``[4]`` initial robot pose.
      true_pos: ``[3]`` the object's true position (simulated observations come from it).
      true_class: its true class (``OTHER`` for a phantom / distractor).
      label: the class ``l`` the search is for.
      grid: occupancy grid (motion checks, line of sight) or None.
      params, config, thresholds: sensor model, static planner config, belief-set thresholds.
      key: consumed; split once per step into planning and observation keys.
      max_steps, policy, standoff_distance: static settings (module docstring).

    Returns:
      ``ActiveSearchResult``.
    """
    if policy not in POLICIES:
        raise ValueError(f"policy must be one of {POLICIES}, got {policy!r}")
    if max_steps < 0:
        raise ValueError(f"max_steps must be >= 0, got {max_steps}")
    traj0 = jnp.broadcast_to(robot_pose, (max_steps + 1, 4))
    prob0 = jnp.broadcast_to(class_probs[label], (max_steps + 1,))
    init = dict(mean=mean, cov=cov, class_probs=class_probs, robot_pose=robot_pose,
                outcome=_in_target(mean, cov, class_probs, robot_pose, label, thresholds),
                steps=jnp.array(0, jnp.int32), key=key, trajectory=traj0, target_prob=prob0,
                detections=jnp.array(0, jnp.int32))

    def cond(st):
        return (st["outcome"] == RUNNING) & (st["steps"] < max_steps)

    def body(st):
        key, k_plan, k_obs = jax.random.split(st["key"], 3)
        pose = plan_step(st["mean"], st["cov"], st["class_probs"], st["robot_pose"], label, grid, params, config,
                         thresholds, k_plan, policy=policy, standoff_distance=standoff_distance)
        m, c, p, detected = observe_and_update(st["mean"], st["cov"], st["class_probs"], pose, true_pos,
                                               true_class, grid, params, k_obs)
        steps = st["steps"] + 1
        tail = jnp.arange(max_steps + 1) >= steps
        return dict(mean=m, cov=c, class_probs=p, robot_pose=pose,
                    outcome=_in_target(m, c, p, pose, label, thresholds), steps=steps, key=key,
                    trajectory=jnp.where(tail[:, None], pose, st["trajectory"]),
                    target_prob=jnp.where(tail, p[label], st["target_prob"]),
                    detections=st["detections"] + detected.astype(jnp.int32))

    st = jax.lax.while_loop(cond, body, init)
    return ActiveSearchResult(outcome=st["outcome"], steps=st["steps"], mean=st["mean"], cov=st["cov"],
                              class_probs=st["class_probs"], robot_pose=st["robot_pose"],
                              trajectory=st["trajectory"], target_prob=st["target_prob"],
                              detections=st["detections"])


__all__ = [
    "RUNNING", "REACHED_BEHAVIOR", "REACHED_REJECT", "POLICIES", "ActiveSearchResult", "approach_pose",
    "random_walk_pose", "plan_step", "observe_and_update", "run_active_search",
]
