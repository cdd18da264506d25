"""SB2G behaviours: geometric coverage, active semantic search, inspection, stair climbing.

Paper sections IV-B and IV-C. A behaviour's policy maps the decision ``Context`` to a ``Plan``
(what to do for the next decision period, ``EpisodeConfig.decision_dt``): navigate to a goal
set on the robot's own map, apply a body-frame velocity directly, climb a staircase, or stand.
The expensive kernels a decision needs (the frontier goal, the branch-and-bound plan of the
target) are computed once per decision by the episode and handed to every policy in
``Context.extra`` (``DecisionData``): under ``vmap`` a ``lax.switch`` evaluates every branch, so
computing them inside the branches would pay for each of them on every robot.

Stand-off poses: an extinguisher is inspected from ``standoff_fe`` in front of it (its yaw is
the wall normal), facing it; a door from ``standoff_door`` along its normal (either side); a
staircase is climbed from its believed bottom pose, facing its believed climbing direction.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import chex
import jax
import jax.numpy as jnp

from sb2g_jax import belief as bel
from sb2g_jax import navigation as nav
from sb2g_jax.config import DOOR, FIRE_EXTINGUISHER, STAIRS
from sb2g_jax.graph import Behavior, Context
from sb2g_jax.grid import OccupancyGrid, world_to_cell
from sb2g_jax.observation import wrap_angle

# Plan modes.
IDLE = 0
NAVIGATE = 1
VELOCITY = 2
CLIMB = 3


class Plan(NamedTuple):
    """What a behaviour asks for over the next decision period."""

    mode: chex.Array  # [] int32 IDLE / NAVIGATE / VELOCITY / CLIMB
    goal: chex.Array  # [H, W] bool goal cells (NAVIGATE)
    goal_yaw: chex.Array  # [] yaw to take at the goal (nan: any)
    velocity: chex.Array  # [3] body-frame (vx, vy, wz) (VELOCITY)
    stair: chex.Array  # [] int32 slot of the staircase (CLIMB), or -1


@dataclasses.dataclass(frozen=True)
class BehaviorParams:
    """Static behaviour settings."""

    standoff_fe: float = 1.5  # m in front of an extinguisher
    standoff_door: float = 1.5  # m in front of a door
    inspect_hold: float = 3.0  # s standing at the stand-off pose to read a gauge / measure a door
    arrive_tol: float = 0.45  # m: at the goal
    yaw_tol: float = 0.2  # rad: facing the object
    stair_pos_tol: float = 0.15  # m: aligned with the believed stair pose before climbing
    stair_yaw_tol: float = 0.08  # rad
    standoff_window: int = 12  # cells searched around an object for a stand-off cell
    min_gain: float = 1e-3  # nats: a search plan expecting less walks to the stand-off instead


class DecisionData(NamedTuple):
    """Per-decision data shared by all behaviour policies (computed once by the episode)."""

    grid: OccupancyGrid  # the robot's map of its floor
    passable: chex.Array  # [H, W] bool
    frontier_goal: chex.Array  # [H, W] bool approach cells of the nearest frontier
    has_frontier: chex.Array  # [] bool
    search_velocity: chex.Array  # [3] first primitive of the target's branch-and-bound plan
    search_feasible: chex.Array  # [] bool
    search_gain: chex.Array  # [] expected entropy reduction of the plan over the horizon (nats)
    goal_reachable: chex.Array  # [] bool the active behaviour's goal was reachable at the last decision
    at_goal_time: chex.Array  # [] s the robot has stood at its inspection goal
    floor_at_start: chex.Array  # [] int32 floor when the active behaviour started
    climbing: chex.Array  # [] bool


def _plan(grid_shape, mode, goal=None, goal_yaw=jnp.nan, velocity=None, stair=-1) -> Plan:
    h, w = grid_shape
    return Plan(mode=jnp.int32(mode), goal=jnp.zeros((h, w), bool) if goal is None else goal,
                goal_yaw=jnp.asarray(goal_yaw, jnp.float32),
                velocity=jnp.zeros(3) if velocity is None else velocity, stair=jnp.asarray(stair, jnp.int32))


def _standoff(ctx: Context, target, standoff_m, params: BehaviorParams):
    data: DecisionData = ctx.extra
    t = jnp.maximum(target, 0)
    o = ctx.objects
    goal, yaw = nav.standoff_goal(data.grid, o.mean[t, :2], o.yaw[t], standoff_m, passable=data.passable,
                                  window_cells=params.standoff_window)
    # No stand-off cell fits (e.g. the object is in unexplored space): head for the object itself.
    cell = _stair_goal(data.grid, o.mean[t])
    empty = ~jnp.any(goal)
    to_obj = jnp.arctan2(o.mean[t, 1] - ctx.robot_pose[1], o.mean[t, 0] - ctx.robot_pose[0])
    return jnp.where(empty, cell, goal), jnp.where(empty, to_obj, yaw)


def at_standoff(ctx: Context, target, standoff_m, params: BehaviorParams) -> chex.Array:
    """Whether the robot stands in (or next to) its stand-off goal cell, facing the object's believed position."""
    data: DecisionData = ctx.extra
    goal, yaw = _standoff(ctx, target, standoff_m, params)
    cell = world_to_cell(data.grid, ctx.robot_pose[:2])
    h, w = goal.shape
    r, c = jnp.clip(cell[0], 0, h - 1), jnp.clip(cell[1], 0, w - 1)
    near = jax.lax.reduce_window(goal.astype(jnp.int32), 0, jax.lax.max, (3, 3), (1, 1), "SAME")[r, c] > 0
    # Facing the object itself (its bearing from where the robot stands, not the goal cell's yaw).
    t = jnp.maximum(target, 0)
    bearing = jnp.arctan2(ctx.objects.mean[t, 1] - ctx.robot_pose[1], ctx.objects.mean[t, 0] - ctx.robot_pose[0])
    del yaw
    facing = jnp.abs(wrap_angle(ctx.robot_pose[3] - bearing)) <= params.yaw_tol
    return near & facing & jnp.any(goal)


# ---------------------------------------------------------------------------------------------


def coverage(params: BehaviorParams = BehaviorParams()) -> Behavior:
    """Geometric coverage: go to the nearest frontier of the robot's map (stand when none is left)."""
    def policy(ctx: Context, target, key):
        del target, key
        data: DecisionData = ctx.extra
        return _plan(data.grid.data.shape, jnp.where(data.has_frontier, NAVIGATE, IDLE), goal=data.frontier_goal)

    return Behavior(name="coverage", policy=policy, done=lambda ctx, target: jnp.zeros((), bool))


def active_search(label: int, params: BehaviorParams = BehaviorParams()) -> Behavior:
    """``rho^l``: follow the first step of the branch-and-bound plan on the target's belief.

    When the class and pose conditions of ``B^l`` already hold but ``E[d] >= behavior_dist`` (entropy is
    low, the planner has nothing to gain), drive to the class's stand-off pose instead; also when the
    plan is infeasible or expects to gain less than ``min_gain`` nats over its horizon (the object is
    out of sight from everywhere within reach: get closer first).
    """
    standoff = {FIRE_EXTINGUISHER: params.standoff_fe, DOOR: params.standoff_door}.get(label, 0.0)

    def policy(ctx: Context, target, key):
        del key
        data: DecisionData = ctx.extra
        t = jnp.maximum(target, 0)
        o = ctx.objects
        th = ctx.thresholds
        certain = (o.class_probs[t, label] > th.behavior_prob) & (bel.max_std(o.cov[t]) < th.behavior_std)
        if label == STAIRS:
            goal = _stair_goal(data.grid, o.mean[t])
            yaw = o.yaw[t]
        else:
            goal, yaw = _standoff(ctx, target, standoff, params)
        go_near = (certain | ~data.search_feasible | (data.search_gain < params.min_gain)) & jnp.any(goal)
        nav_plan = _plan(goal.shape, NAVIGATE, goal=goal, goal_yaw=yaw)
        vel_plan = _plan(goal.shape, VELOCITY, velocity=data.search_velocity)
        return jax.tree.map(lambda a, b: jnp.where(go_near, a, b), nav_plan, vel_plan)

    return Behavior(name=f"search_{_NAMES[label]}", policy=policy, done=lambda ctx, target: jnp.zeros((), bool))


def inspection(label: int, params: BehaviorParams = BehaviorParams()) -> Behavior:
    """Extinguisher or door inspection: reach the stand-off pose facing the object, hold, measure."""
    standoff = params.standoff_fe if label == FIRE_EXTINGUISHER else params.standoff_door

    def policy(ctx: Context, target, key):
        del key
        goal, yaw = _standoff(ctx, target, standoff, params)
        return _plan(goal.shape, NAVIGATE, goal=goal, goal_yaw=yaw)

    def done(ctx: Context, target):
        # Measured after holding the stand-off; or given up when no path leads there (time wasted).
        data: DecisionData = ctx.extra
        return (data.at_goal_time >= params.inspect_hold) | ~data.goal_reachable

    return Behavior(name=f"inspect_{_NAMES[label]}", policy=policy, done=done)


def _stair_goal(grid: OccupancyGrid, bottom: chex.Array) -> chex.Array:
    cell = world_to_cell(grid, bottom[:2])
    h, w = grid.data.shape
    rr, cc = jnp.meshgrid(jnp.arange(h), jnp.arange(w), indexing="ij")
    return (rr == cell[0]) & (cc == cell[1])


def stair_aligned(ctx: Context, target, params: BehaviorParams) -> chex.Array:
    """The robot's pose estimate matches the believed stair bottom pose within the behaviour's tolerances."""
    t = jnp.maximum(target, 0)
    o = ctx.objects
    pos_err = jnp.linalg.norm(ctx.robot_pose[:2] - o.mean[t, :2])
    yaw_err = jnp.abs(wrap_angle(ctx.robot_pose[3] - o.yaw[t]))
    return (pos_err <= params.stair_pos_tol) & (yaw_err <= params.stair_yaw_tol)


def stair_climbing(params: BehaviorParams = BehaviorParams()) -> Behavior:
    """Align with the believed stair pose, switch gait and climb; done once on the next floor."""
    def policy(ctx: Context, target, key):
        del key
        data: DecisionData = ctx.extra
        t = jnp.maximum(target, 0)
        o = ctx.objects
        goal = _stair_goal(data.grid, o.mean[t])
        aligned = stair_aligned(ctx, target, params)
        climb = aligned | data.climbing
        nav_plan = _plan(goal.shape, NAVIGATE, goal=goal, goal_yaw=o.yaw[t])
        climb_plan = _plan(goal.shape, CLIMB, stair=target)
        return jax.tree.map(lambda a, b: jnp.where(climb, a, b), climb_plan, nav_plan)

    def done(ctx: Context, target):
        data: DecisionData = ctx.extra
        return (ctx.floor != data.floor_at_start) & ~data.climbing

    return Behavior(name="climb_stairs", policy=policy, done=done)


_NAMES = {FIRE_EXTINGUISHER: "fe", DOOR: "door", STAIRS: "stairs"}

__all__ = ["IDLE", "NAVIGATE", "VELOCITY", "CLIMB", "Plan", "BehaviorParams", "DecisionData", "coverage",
           "active_search", "inspection", "stair_climbing", "at_standoff", "stair_aligned"]
