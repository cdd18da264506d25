"""Receding-horizon active search rho^l (DESIGN.md section 5) against a random walk.

A simulated detection stream from the observation model (no simulator): 20 seeds with a true fire
extinguisher and 20 with a phantom (a distractor of class OTHER), the search looking for class
FIRE_EXTINGUISHER from a belief in B^search (p = 0.75, std 1.5 m, mean off by ~0.7 m), in a room
with a partial wall. Both policies share the stand-off rule and the stopping sets; only the
planning differs. Each policy compiles once: the 40 episodes run as one vmap.

Thresholds (not tolerances: outcome counts of a stochastic process with fixed seeds):

* ``_MIN_CORRECT = 12`` of 20: the planner must end in the right set (B^l for the true object,
  B^a for the phantom) in most seeds; measured 15/20 and 17/20 on this setup, the random walk
  at most 6/20 within ``_MAX_STEPS``.
* the planner must need fewer steps on average, and fewer or equal steps in most seeds, in both cases.
"""

from __future__ import annotations


import jax
import jax.numpy as jnp
import numpy as np
import pytest

from sb2g_jax import SensorParams, TransitionThresholds
from sb2g_jax import active_search as asearch
from sb2g_jax.config import FIRE_EXTINGUISHER, OTHER, PlannerConfig
from sb2g_jax.grid import OccupancyGrid

_SEEDS = 20
_MAX_STEPS = 30
_MIN_CORRECT = 12
_PARAMS = SensorParams.default()
_THRESHOLDS = TransitionThresholds.default()
_CONFIG = PlannerConfig(horizon=3, num_primitives=8, num_samples=16, node_budget=48, expansion_batch=16,
                        frontier_capacity=256, beam_width=4).validate()


def _world():
    data = np.zeros((32, 40), np.int8)
    data[0, :] = data[-1, :] = data[:, 0] = data[:, -1] = 1
    data[8:24, 20] = 1  # a wall in the middle of the room, passable above and below
    return OccupancyGrid.create(data, 0.25, (0.0, 0.0))


def _episodes():
    rng = np.random.RandomState(0)
    true_pos = np.array([7.5, 4.0, 0.5], np.float32)
    offsets = rng.normal(0.0, 0.7, (_SEEDS, 3)) * [1.0, 1.0, 0.3]
    starts = np.c_[np.full(_SEEDS, 2.0), rng.uniform(2, 6, _SEEDS), np.full(_SEEDS, 0.5),
                   rng.uniform(-np.pi, np.pi, _SEEDS)]
    # Each seed is run twice: true object (FE) and phantom (OTHER), same start and prior.
    means = np.tile(true_pos + offsets, (2, 1)).astype(np.float32)
    poses = np.tile(starts, (2, 1)).astype(np.float32)
    classes = np.r_[np.full(_SEEDS, FIRE_EXTINGUISHER), np.full(_SEEDS, OTHER)].astype(np.int32)
    keys = jnp.tile(jax.random.split(jax.random.PRNGKey(0), _SEEDS), (2, 1))
    return jnp.asarray(means), jnp.asarray(poses), jnp.asarray(true_pos), jnp.asarray(classes), keys


_COV = jnp.diag(jnp.array([1.5 ** 2, 1.5 ** 2, 0.3 ** 2], jnp.float32))
_PROBS = jnp.array([0.75, 0.25 / 3, 0.25 / 3, 0.25 / 3], jnp.float32)


def _runner(policy):
    grid = _world()

    def one(mean, pose, true_pos, true_class, key):
        return asearch.run_active_search(mean, _COV, _PROBS, pose, true_pos, true_class, FIRE_EXTINGUISHER, grid,
                                         _PARAMS, _CONFIG, _THRESHOLDS, key, max_steps=_MAX_STEPS, policy=policy)

    return jax.jit(jax.vmap(one, in_axes=(0, 0, None, 0, 0)))


_RESULTS = {}


def _result(policy):
    if policy not in _RESULTS:
        _RESULTS[policy] = jax.tree_util.tree_map(np.asarray, _runner(policy)(*_episodes()))
    return _RESULTS[policy]


def test_planner_beats_random_walk():
    plan, walk = _result("receding_horizon"), _result("random_walk")
    for name, sl, good in (("true object", slice(0, _SEEDS), asearch.REACHED_BEHAVIOR),
                           ("phantom", slice(_SEEDS, 2 * _SEEDS), asearch.REACHED_REJECT)):
        correct_plan = int(np.sum(plan.outcome[sl] == good))
        correct_walk = int(np.sum(walk.outcome[sl] == good))
        steps_plan, steps_walk = plan.steps[sl], walk.steps[sl]
        assert correct_plan >= _MIN_CORRECT, (name, correct_plan, plan.outcome[sl])
        assert correct_plan > correct_walk, (name, correct_plan, correct_walk)
        assert steps_plan.mean() < steps_walk.mean(), (name, steps_plan, steps_walk)
        assert np.sum(steps_plan <= steps_walk) > _SEEDS // 2, (name, steps_plan, steps_walk)


def test_episode_bookkeeping():
    plan = _result("receding_horizon")
    grid = _world()
    for i in range(2 * _SEEDS):
        steps = int(plan.steps[i])
        assert 1 <= steps <= _MAX_STEPS
        traj = plan.trajectory[i]
        np.testing.assert_array_equal(traj[steps:], np.broadcast_to(plan.robot_pose[i], traj[steps:].shape))
        # Stopped because the belief is in the target set, or at the step cap.
        if plan.outcome[i] == asearch.RUNNING:
            assert steps == _MAX_STEPS
        p = plan.target_prob[i, steps]
        if plan.outcome[i] == asearch.REACHED_REJECT:
            assert p < float(_THRESHOLDS.reject_prob)
        if plan.outcome[i] == asearch.REACHED_BEHAVIOR:
            assert p > float(_THRESHOLDS.behavior_prob)
        np.testing.assert_allclose(plan.class_probs[i, FIRE_EXTINGUISHER], p)
        # The robot only ever stood on free cells.
        cells = np.floor(traj[:, :2] / 0.25).astype(int)
        assert np.all(np.asarray(grid.data)[cells[:, 1], cells[:, 0]] == 0)


def test_rejects_unknown_policy():
    with pytest.raises(ValueError, match="policy"):
        asearch.run_active_search(jnp.zeros(3), _COV, _PROBS, jnp.zeros(4), jnp.zeros(3), 0, 0, None, _PARAMS,
                                  _CONFIG, _THRESHOLDS, jax.random.PRNGKey(0), policy="teleport")
