"""SB2G behaviours: active semantic search, inspection, stair climbing, and the contract all behaviours share.

Paper sections IV-B and IV-C. A behaviour's policy maps the decision ``Context`` to a ``Plan``
(what to do for the next decision period, ``EpisodeConfig.decision_dt``): navigate to a goal
set on the robot's own map, apply a body-frame velocity directly, climb a staircase, or stand.
What every behaviour of an episode reads is ``Context.extra``, an ``AgentView`` (the robot's map
of its floor, the method's settings, the planner's result); what a behaviour keeps from one
decision to the next is its own ``graph.Memory`` (the inspection's hold timer, the floor a climb
started on; coverage's goal and visited cells in ``coverage``). The expensive kernels are
computed once per decision by the episode, not inside the policies: under ``vmap`` a
``lax.switch`` evaluates every branch, so computing them inside the branches would pay for each
of them on every robot.

Stand-off poses: an extinguisher is inspected from ``standoff_fe`` in front of it (its yaw is
the wall normal), facing it; a door from ``standoff_door`` along its normal (either side); a
staircase is climbed from its believed bottom pose, facing its believed climbing direction.
"""

from __future__ import annotations

import dataclasses
from typing import Any, NamedTuple

import chex
import jax
import jax.numpy as jnp

from sb2g_jax import belief as bel
from sb2g_jax import navigation as nav
from sb2g_jax.config import DOOR, FIRE_EXTINGUISHER, STAIRS
from sb2g_jax.graph import Behavior, Context, Memory
from sb2g_jax.grid import OccupancyGrid, world_to_cell
from sb2g_jax.observation import wrap_angle

# Plan modes.
IDLE = 0
NAVIGATE = 1
VELOCITY = 2
CLIMB = 3
APPROACH = 4  # closed-loop drive to an exact point and yaw (the last metres before a staircase)


class Plan(NamedTuple):
    """What a behaviour asks for over the next decision period."""

    mode: chex.Array  # [] int32 IDLE / NAVIGATE / VELOCITY / CLIMB
    goal: chex.Array  # [H, W] bool goal cells (NAVIGATE)
    goal_yaw: chex.Array  # [] yaw to take at the goal (nan: any)
    velocity: chex.Array  # [3] body-frame (vx, vy, wz) (VELOCITY)
    stair: chex.Array  # [] int32 slot of the staircase (CLIMB), or -1
    point: chex.Array  # [2] world xy to reach exactly (APPROACH)


# m: the referee reads an inspection from up to the larger stand-off plus this (``episode.decide``).
READ_MARGIN = 1.0


@dataclasses.dataclass(frozen=True)
class BehaviorParams:
    """Behaviour settings: a pytree whose float fields are traced leaves and whose cell counts
    (``standoff_window``, ``near_goal_cells``: array sizes) are static.

    Passed as ``run_episode(..., behavior=...)`` or ``study.run_study(..., behavior=...)`` a record
    of floats (or of ``[B]`` arrays under ``vmap``, one value per episode) is traced, so a sweep over
    a stand-off distance or a tolerance runs in one compiled program; inside an ``EpisodeConfig``
    (its default, a static setting) the values are compile-time constants.
    """

    standoff_fe: float = 1.5  # m in front of an extinguisher
    standoff_door: float = 1.5  # m in front of a door
    inspect_hold: float = 3.0  # s standing at the stand-off pose to read a gauge / measure a door
    arrive_tol: float = 0.45  # m: at the goal
    yaw_tol: float = 0.2  # rad: facing the object
    # Aligned with the believed stair pose before climbing. Tight: the errors of the alignment
    # and of the belief add up against the simulator's 0.3 m / 0.25 rad, and the APPROACH
    # controller (gain 2/s) closes the last centimetres in about a second.
    stair_pos_tol: float = 0.08  # m
    stair_yaw_tol: float = 0.05  # rad
    # m: when no cell of the stand-off ring is reachable (a wall object in a pocket behind a gap the
    # body does not fit), a reachable cell up to this much nearer or farther than the stand-off that
    # sees the object; below READ_MARGIN less the goal tolerance (the referee reads an inspection from
    # up to the stand-off + READ_MARGIN).
    standoff_band: float = 0.6
    standoff_window: int = 12  # cells searched around an object for a stand-off cell
    near_goal_cells: int = 1  # cells: a robot this close (Chebyshev) to its goal cells stands there
    min_gain: float = 1e-3  # nats: a search plan expecting less walks to the stand-off instead
    stair_view: float = 1.5  # m before the stair bottom: where the robot looks at the staircase before it
    stair_pos_std: float = 0.1  # m: believed stair position precise enough to commit to the approach
    stair_yaw_std: float = 0.05  # rad: same for its yaw
    # Once on the final approach (closer to the bottom than the viewpoint), the approach goes on,
    # and the climb may start, while the belief stays within this factor of the precision that
    # started it: the covariance grows with the odometry as the robot moves, and without the
    # margin it hovers around the threshold and the robot shuttles between viewpoint and approach.
    # The climb needs the band too: at the bottom the cameras no longer see the staircase, so a
    # belief just above the strict precision never gets below it again. Outside the band the
    # robot goes back to the viewpoint, where its detections refine the belief.
    stair_std_hysteresis: float = 1.25
    # m: a staircase starts and ends at a floor, so its believed height must be this close to the
    # floor's (a door or extinguisher taken for a staircase hangs about 1 m higher: climbs at doors
    # failed, and a failed climb ends the episode).
    stair_height_tol: float = 0.5
    # m: this close to the viewpoint the robot walks to it facing the staircase (APPROACH) instead of
    # following a path, which turns it to its direction of travel and the staircase out of view.
    stair_view_hold: float = 1.0
    # Decisions at the viewpoint without a better stair precision before the climb gives the
    # staircase up (REJECTED as stairs; ``reopen_rejected`` gives it back once): from some viewpoints
    # (a top landing seen from the passable cell nearest to a viewpoint the body does not fit) the
    # detections and the odometry's drift balance above the precision a safe climb needs.
    stair_wait: float = 20.0
    approach_gain: float = 2.0  # 1/s, proportional gain of the APPROACH controller
    approach_speed: float = 0.4  # m/s cap of the APPROACH controller

    def validate(self) -> "BehaviorParams":
        """Raises ``ValueError`` naming the field when a (concrete) value is out of range; returns ``self``.

        Every float must be finite and >= 0 (``> 0`` for the stand-offs, ``inspect_hold``, the
        tolerances and the controller's gain and speed); the cell counts ints >= 1 (``near_goal_cells``
        >= 0). Arrays (one value per episode) are checked element-wise.
        """
        import numpy as np  # noqa: PLC0415 (validation of concrete values only)
        positive = {"standoff_fe", "standoff_door", "inspect_hold", "arrive_tol", "yaw_tol", "stair_pos_tol",
                    "stair_yaw_tol", "stair_pos_std", "stair_yaw_std", "approach_gain", "approach_speed",
                    "stair_wait"}
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if f.name in _BEHAVIOR_STATIC:
                lo = 0 if f.name == "near_goal_cells" else 1
                if not (isinstance(v, int) and not isinstance(v, bool) and v >= lo):
                    raise ValueError(f"BehaviorParams.{f.name} must be an int >= {lo} (cells), got {v!r}")
                continue
            a = np.asarray(v, dtype=np.float64)
            ok = np.isfinite(a) & ((a > 0) if f.name in positive else (a >= 0))
            if not np.all(ok):
                raise ValueError(f"BehaviorParams.{f.name} must be finite and {'> 0' if f.name in positive else '>= 0'}, "
                                 f"got {v!r}")
        if not np.all(np.asarray(self.standoff_band) < READ_MARGIN):
            raise ValueError(f"BehaviorParams.standoff_band must be < {READ_MARGIN:g} m (the referee reads an inspection "
                             f"from up to the stand-off + {READ_MARGIN:g} m), got {self.standoff_band!r}")
        if not np.all(np.asarray(self.stair_std_hysteresis) >= 1):
            raise ValueError(f"BehaviorParams.stair_std_hysteresis must be >= 1, got {self.stair_std_hysteresis!r}")
        return self


_BEHAVIOR_STATIC = ("standoff_window", "near_goal_cells")
jax.tree_util.register_dataclass(
    BehaviorParams, data_fields=[f.name for f in dataclasses.fields(BehaviorParams) if f.name not in _BEHAVIOR_STATIC],
    meta_fields=list(_BEHAVIOR_STATIC))


class SearchPlan(NamedTuple):
    """The planner's answer for the active behaviour's target (zeros / False where none was asked for)."""

    velocity: chex.Array  # [3] first primitive of the branch-and-bound plan
    feasible: chex.Array  # [] bool
    gain: chex.Array  # [] expected entropy reduction of the plan over the horizon (nats)


class AgentView(NamedTuple):
    """``Context.extra`` of an episode: what every behaviour and edge may read at a decision."""

    grid: OccupancyGrid  # the robot's map of its floor
    passable: chex.Array  # [H, W] bool where goals may lie (the body fits; unknown counts as free)
    known_passable: chex.Array  # [H, W] bool passable on the known map (coverage's reach)
    path_passable: chex.Array  # [H, W] bool where paths may run (passable, plus escape cells around the robot)
    fmap: Any  # mapping.MapState of the robot's floor (log-odds and camera coverage)
    cell0: chex.Array  # [2] int32 the robot's cell (possibly off the grid)
    cell: chex.Array  # [2] int32 the same, clipped to the grid
    floor_z: chex.Array  # [] m height of the robot's floor (floor index x floor height)
    climbing: chex.Array  # [] bool
    goal_reachable: chex.Array  # [] bool the active behaviour's goal was reachable at the last decision
    flags: Any  # the method's traced settings (episode.MethodFlags)
    plan: SearchPlan  # the planner's answer (Behavior.wants_plan), this decision
    from_robot: Any = None  # [H, W] cells: distance field from the robot over known_passable (None: not given)


class MemoryShape(NamedTuple):
    """The static sizes a behaviour's ``Memory.init`` may allocate for."""

    num_floors: int
    height: int
    width: int


class Outcome(NamedTuple):
    """What one decision did, for ``Memory.update`` (the robot's own estimates, not the truth)."""

    plan: "Plan"  # the active behaviour's plan
    field: chex.Array  # [H, W] cells: distance field to the plan's goal cells
    goal_xy: chex.Array  # [2] centroid of the navigation goal (nan when the plan does not navigate)
    cell: chex.Array  # [2] int32 the robot's cell at the decision (clipped)
    end_cell: chex.Array  # [2] int32 its cell after the decision (clipped, on the decision's grid)
    start_pose: chex.Array  # [4] pose estimate at the decision
    end_pose: chex.Array  # [4] after it
    on_floor: chex.Array  # [] bool the decision ended on its floor, not climbing
    dt: float  # s, the decision period


def plan_of(grid_shape, mode, goal=None, goal_yaw=jnp.nan, velocity=None, stair=-1, point=None) -> Plan:
    """A ``Plan`` of ``mode`` on a grid of ``grid_shape`` (H, W); fields not given are empty."""
    h, w = grid_shape
    return Plan(mode=jnp.int32(mode), goal=jnp.zeros((h, w), bool) if goal is None else goal,
                goal_yaw=jnp.asarray(goal_yaw, jnp.float32),
                velocity=jnp.zeros(3) if velocity is None else velocity, stair=jnp.asarray(stair, jnp.int32),
                point=jnp.zeros(2) if point is None else jnp.asarray(point, jnp.float32))


def approach_velocity(pose, point, goal_yaw, sim_config, params: "BehaviorParams") -> chex.Array:
    """Body-frame ``(vx, vy, wz)`` driving ``pose`` straight to ``point`` (xy) while turning to ``goal_yaw``.

    A proportional controller run at every control step (the APPROACH mode): the staircase's
    approach tolerances are finer than a map cell, which cell-based navigation cannot meet.
    """
    d = point - pose[:2]
    c, s = jnp.cos(pose[3]), jnp.sin(pose[3])
    body = jnp.stack([c * d[0] + s * d[1], -s * d[0] + c * d[1]]) * params.approach_gain
    body = body * jnp.minimum(1.0, params.approach_speed / jnp.maximum(jnp.linalg.norm(body), 1e-9))
    vx = jnp.clip(body[0], -sim_config.max_backward_speed, sim_config.max_forward_speed)
    vy = jnp.clip(body[1], -sim_config.max_lateral_speed, sim_config.max_lateral_speed)
    yaw = jnp.where(jnp.isnan(goal_yaw), pose[3], goal_yaw)
    wz = jnp.clip(params.approach_gain * wrap_angle(yaw - pose[3]), -sim_config.max_yaw_rate, sim_config.max_yaw_rate)
    return jnp.stack([vx, vy, wz])


def target_certain(objects, t, label, thresholds) -> chex.Array:
    """``[]`` bool: slot ``t``'s class ``label`` and position meet ``B^l`` (the distance condition aside)."""
    return ((objects.class_probs[t, label] > thresholds.behavior_prob)
            & (bel.max_std(objects.cov[t]) < thresholds.behavior_std))


def _bearing(ctx: Context, target) -> chex.Array:
    """``[]`` direction (rad) from the robot's position to the target's believed position."""
    t = jnp.maximum(target, 0)
    d = ctx.objects.mean[t, :2] - ctx.robot_pose[:2]
    return jnp.arctan2(d[1], d[0])


class Hold(NamedTuple):
    """An inspection behaviour's memory."""

    time: chex.Array  # [] s the robot has stood at its stand-off since the behaviour started


class StartFloor(NamedTuple):
    """The stair behaviour's memory."""

    floor: chex.Array  # [] int32 the floor the behaviour started on
    best: chex.Array  # [] the best stair precision reached at the viewpoint (stair_precision; inf: none yet)
    wait: chex.Array  # [] int32 decisions at the viewpoint since it last improved


def stair_precision(objects, target, params: BehaviorParams) -> chex.Array:
    """``[]``: how far the believed stair pose of slot ``target`` is from the precision the approach
    needs, as the larger of ``pos_std / stair_pos_std`` and ``yaw_std / stair_yaw_std`` (< 1: precise)."""
    t = jnp.maximum(target, 0)
    pos_std, yaw_std = bel.max_std(objects.cov[t, :2, :2]), jnp.sqrt(objects.yaw_var[t])
    return jnp.maximum(pos_std / params.stair_pos_std, yaw_std / params.stair_yaw_std)


def _standoff(ctx: Context[AgentView], target, standoff_m, params: BehaviorParams):
    data = ctx.extra
    t = jnp.maximum(target, 0)
    o = ctx.objects
    goal, yaw = nav.standoff_goal(data.grid, o.mean[t, :2], o.yaw[t], standoff_m, passable=data.passable,
                                  window_cells=params.standoff_window)
    if data.from_robot is not None:
        # A stand-off the robot can walk to through known space first: the ring around a wall-mounted
        # object also holds cells of pockets no path reaches (a corner of the next room, a niche), and
        # the unreachable goal made the oracle give real extinguishers up in one decision. With no
        # reachable ring cell, a reachable cell of the band (``standoff_band``) that sees the object.
        # The unrestricted choice stays for objects whose ring lies in unexplored space.
        reach = jnp.isfinite(data.from_robot)
        goal_r, yaw_r = nav.standoff_goal(data.grid, o.mean[t, :2], o.yaw[t], standoff_m,
                                          passable=data.passable & reach, window_cells=params.standoff_window,
                                          band_halfwidth_cells=params.standoff_band / data.grid.resolution)
        found = jnp.any(goal_r)
        goal, yaw = jnp.where(found, goal_r, goal), jnp.where(found, yaw_r, yaw)
    # No stand-off cell fits (e.g. the object is in unexplored space, or its believed position and
    # facing are still poor -- a mean off the map or inside a wall): head for the passable cell
    # nearest to it, from where it is seen better; the object's own cell when none is passable.
    # (Heading for the object's cell itself made such a target unreachable, and search gave up on
    # a real extinguisher.)
    cell = _nearest_cell(data.grid, data.passable, o.mean[t, :2])
    empty = ~jnp.any(goal)
    return jnp.where(empty, cell, goal), jnp.where(empty, _bearing(ctx, target), yaw)


def _near_goal(grid: OccupancyGrid, goal: chex.Array, pose: chex.Array, cells: int = 1) -> chex.Array:
    """``[]`` bool: the robot's cell is within ``cells`` (Chebyshev, static) of a cell of ``goal [H, W]``."""
    cell = world_to_cell(grid, pose[:2])
    h, w = goal.shape
    r, c = jnp.clip(cell[0], 0, h - 1), jnp.clip(cell[1], 0, w - 1)
    k = 2 * cells + 1
    return jax.lax.reduce_window(goal.astype(jnp.int32), 0, jax.lax.max, (k, k), (1, 1), "SAME")[r, c] > 0


def at_standoff(ctx: Context[AgentView], target, standoff_m, params: BehaviorParams) -> chex.Array:
    """Whether the robot stands in (or next to) its stand-off goal cell, facing the object's believed position."""
    data = ctx.extra
    goal, _ = _standoff(ctx, target, standoff_m, params)
    near = _near_goal(data.grid, goal, ctx.robot_pose, params.near_goal_cells)
    # Facing the object itself (its bearing from where the robot stands, not the goal cell's yaw).
    facing = jnp.abs(wrap_angle(ctx.robot_pose[3] - _bearing(ctx, target))) <= params.yaw_tol
    return near & facing & jnp.any(goal)


# ---------------------------------------------------------------------------------------------


def active_search(label: int, params: BehaviorParams = BehaviorParams()) -> Behavior:
    """``rho^l``: follow the first step of the branch-and-bound plan on the target's belief.

    When the class and pose conditions of ``B^l`` already hold but ``E[d] >= behavior_dist`` (entropy is
    low, the planner has nothing to gain), drive to the class's stand-off pose instead; also when the
    plan is infeasible or expects to gain less than ``min_gain`` nats over its horizon (the object is
    out of sight from everywhere within reach: get closer first).
    """
    standoff = {FIRE_EXTINGUISHER: params.standoff_fe, DOOR: params.standoff_door}.get(label, 0.0)

    def policy(ctx: Context[AgentView], target, key):
        del key
        data = ctx.extra
        t = jnp.maximum(target, 0)
        o = ctx.objects
        th = ctx.thresholds
        certain = target_certain(o, t, label, th)
        if label == STAIRS:
            goal = _stair_goal(data.grid, o.mean[t])
            yaw = o.yaw[t]
        else:
            goal, yaw = _standoff(ctx, target, standoff, params)
        go_near = (certain | ~data.plan.feasible | (data.plan.gain < params.min_gain)) & jnp.any(goal)
        nav_plan = plan_of(goal.shape, NAVIGATE, goal=goal, goal_yaw=yaw)
        vel_plan = plan_of(goal.shape, VELOCITY, velocity=data.plan.velocity)
        return jax.tree.map(lambda a, b: jnp.where(go_near, a, b), nav_plan, vel_plan)

    def wants_plan(ctx: Context[AgentView], target):
        # Plans only while the target's class or position is uncertain; a certain one is walked to.
        return (target >= 0) & ~target_certain(ctx.objects, jnp.maximum(target, 0), label, ctx.thresholds)

    return Behavior(name=f"search_{_NAMES[label]}", policy=policy, done=lambda ctx, target: jnp.zeros((), bool),
                    label=label, wants_plan=wants_plan)


def inspection(label: int, params: BehaviorParams = BehaviorParams()) -> Behavior:
    """Extinguisher or door inspection: reach the stand-off pose facing the object, hold, measure.

    Done after ``inspect_hold`` s at the stand-off with the class still confirmed; a target that
    turns out to be no such object, or whose stand-off has no path, is left to the graph's edges.
    Its memory is the hold timer (``Hold``): reset on entry, advanced by the decision period at
    every decision the robot starts at the stand-off facing the object.
    """
    standoff = params.standoff_fe if label == FIRE_EXTINGUISHER else params.standoff_door
    name = f"inspect_{_NAMES[label]}"

    def hold_update(state: Hold, ctx: Context[AgentView], target, outcome: Outcome, active):
        standing = active & at_standoff(ctx, target, standoff, params)
        return Hold(time=jnp.where(standing, state.time + outcome.dt, state.time))

    memory = Memory(init=lambda shape: Hold(time=jnp.zeros(())), enter=lambda state, ctx: Hold(time=jnp.zeros(())),
                    update=hold_update)

    def policy(ctx: Context[AgentView], target, key):
        del key
        data = ctx.extra
        goal, _ = _standoff(ctx, target, standoff, params)
        # Turn to the object from where the robot stands (what ``at_standoff`` tests), not to the
        # stand-off's nominal yaw: from a goal cell off the nominal one the two differ by more than
        # ``yaw_tol``, and a robot facing past the object never finishes the inspection.
        yaw = _bearing(ctx, target)
        nav_plan = plan_of(goal.shape, NAVIGATE, goal=goal, goal_yaw=yaw)
        # Next to the goal cells (where ``at_standoff`` already accepts it), hold the position and
        # turn: path following turns to the goal yaw only once inside a goal cell, which a wall
        # can keep the robot out of.
        hold = plan_of(goal.shape, APPROACH, goal=goal, goal_yaw=yaw, point=ctx.robot_pose[:2])
        near = _near_goal(data.grid, goal, ctx.robot_pose, params.near_goal_cells) & jnp.any(goal)
        return jax.tree.map(lambda a, b: jnp.where(near, a, b), hold, nav_plan)

    def done(ctx: Context, target):
        # Measured after holding the stand-off with the class confirmed (p > behavior_prob): while
        # the robot stands facing a doubtful target its detections (or misses) settle the class,
        # and the graph's reject edge (B^a) or unreachable edge ends the behaviour instead.
        t = jnp.maximum(target, 0)
        confirmed = ctx.objects.class_probs[t, label] > ctx.thresholds.behavior_prob
        return (ctx.memory[name].time >= params.inspect_hold) & confirmed

    return Behavior(name=name, policy=policy, done=done, label=label, inspects=label, memory=memory)


def _nearest_cell(grid: OccupancyGrid, passable: chex.Array, xy: chex.Array) -> chex.Array:
    """``[H, W]`` mask of the passable cell whose centre is nearest to ``xy [2]`` (ties by index), or of
    the cell containing ``xy`` when no cell is passable (possibly none, off the grid)."""
    h, w = grid.data.shape
    rr, cc = jnp.meshgrid(jnp.arange(h), jnp.arange(w), indexing="ij")
    cx = grid.origin[0] + (cc + 0.5) * grid.resolution
    cy = grid.origin[1] + (rr + 0.5) * grid.resolution
    d2 = jnp.where(passable, (cx - xy[0]) ** 2 + (cy - xy[1]) ** 2, jnp.inf).reshape(-1)
    best = jnp.argmin(d2)
    nearest = (rr == best // w) & (cc == best % w)
    return jnp.where(jnp.isfinite(d2[best]), nearest, _stair_goal(grid, xy))


def mask_centre(grid: OccupancyGrid, mask: chex.Array) -> chex.Array:
    """``[2]`` world xy of the centroid of the cell centres of ``mask [H, W]`` (the origin if empty)."""
    h, w = mask.shape
    rr, cc = jnp.meshgrid(jnp.arange(h), jnp.arange(w), indexing="ij")
    n = jnp.maximum(jnp.sum(mask), 1)
    rc = jnp.stack([jnp.sum(mask * rr), jnp.sum(mask * cc)]) / n
    return grid.origin + (rc[::-1] + 0.5) * grid.resolution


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


def _stair_phase(ctx: Context, target, params: BehaviorParams):
    """``(to_bottom, precise)``: the robot's planar distance to the believed stair bottom (m), and
    whether the believed stair pose is precise enough to approach (strictly, or within the
    hysteresis band once past the viewpoint)."""
    t = jnp.maximum(target, 0)
    o = ctx.objects
    to_bottom = jnp.linalg.norm(ctx.robot_pose[:2] - o.mean[t, :2])
    started = to_bottom <= params.stair_view - 0.25  # past the viewpoint: on the final approach
    pos_std, yaw_std = bel.max_std(o.cov[t, :2, :2]), jnp.sqrt(o.yaw_var[t])
    strict = (pos_std < params.stair_pos_std) & (yaw_std < params.stair_yaw_std)
    slack = params.stair_std_hysteresis
    return to_bottom, strict | (started & (pos_std < params.stair_pos_std * slack) & (yaw_std < params.stair_yaw_std * slack))


def stair_climbing(params: BehaviorParams = BehaviorParams()) -> Behavior:
    """Look at the staircase, align with its believed bottom pose, switch gait and climb; done on the next floor.

    Phases: navigate to the viewpoint ``stair_view`` before the bottom (or the passable cell
    nearest to it), facing up the stairs, and stand there while the detections refine the belief
    (a climb from a pose error above the simulator's tolerance is catastrophic); once the
    believed planar position and yaw are precise (``stair_pos_std``, ``stair_yaw_std``; the height
    does not enter the alignment), drive the last
    metres closed-loop (APPROACH) to the exact bottom pose, and climb when aligned within
    ``stair_pos_tol`` / ``stair_yaw_tol``. The phase follows from where the robot stands, not from a
    clock: closer to the bottom than the viewpoint, the approach continues, and the climb starts
    once aligned, while the belief stays within ``stair_std_hysteresis`` times those precisions;
    outside that band the robot returns to the viewpoint. Where the viewpoint does not fit the body and
    its fallback cell is farther than the approach distance (``stair_view + 0.5``) from the bottom, a
    precise robot walks the map's path to the bottom's cell until it is near. The wait at the viewpoint is bounded:
    its memory counts the decisions held there since the precision last improved by 2 %
    (``StartFloor.wait``), and the graph gives the staircase up after ``stair_wait`` of them.
    """
    def policy(ctx: Context[AgentView], target, key):
        del key
        data = ctx.extra
        t = jnp.maximum(target, 0)
        o = ctx.objects
        yaw = o.yaw[t]
        heading = jnp.stack([jnp.cos(yaw), jnp.sin(yaw)])
        view_xy = o.mean[t, :2] - params.stair_view * heading
        view = _stair_goal(data.grid, jnp.concatenate([view_xy, o.mean[t, 2:]]))
        # A viewpoint the robot's body does not fit (a top landing by the building's wall): the
        # passable cell nearest to it, not the staircase's own cell, from which its cameras cannot
        # see the staircase and the precision the climb needs never comes.
        fits = jnp.any(view & data.passable)
        view = jnp.where(fits, view, _nearest_cell(data.grid, data.passable, view_xy))
        view_centre = mask_centre(data.grid, view)
        to_bottom, precise = _stair_phase(ctx, target, params)
        near = to_bottom <= params.stair_view + 0.5
        aligned = stair_aligned(ctx, target, params)
        nav_plan = plan_of(view.shape, NAVIGATE, goal=view, goal_yaw=yaw)
        # Near the viewpoint (arriving, or backing off from the final approach) walk to it facing the
        # staircase: the detections that refine the belief need it in view.
        hold_plan = plan_of(view.shape, APPROACH, goal=view, goal_yaw=yaw, point=view_centre)
        to_view = jnp.linalg.norm(ctx.robot_pose[:2] - view_centre)
        nav_plan = jax.tree.map(lambda a, b: jnp.where(to_view <= params.stair_view_hold, a, b), hold_plan, nav_plan)
        approach_plan = plan_of(view.shape, APPROACH, goal_yaw=yaw, point=o.mean[t, :2])
        climb_plan = plan_of(view.shape, CLIMB, stair=target)
        # From a fallback viewpoint beyond the approach distance a precise robot walks the map's path to
        # the bottom until it is near (a straight approach from there can run into the wall that made the
        # viewpoint not fit; holding there, it would wait for good).
        bottom_plan = plan_of(view.shape, NAVIGATE, goal=_stair_goal(data.grid, o.mean[t]), goal_yaw=yaw)
        nav_plan = jax.tree.map(lambda a, b: jnp.where(precise & ~fits, a, b), bottom_plan, nav_plan)
        plan = jax.tree.map(lambda a, b: jnp.where(precise & near, a, b), approach_plan, nav_plan)
        # Aligned implies started, so ``precise`` is the band here: a climb from a pose error above
        # the simulator's tolerance is catastrophic, and a looser belief sends the robot back to
        # the viewpoint (``precise`` is false, the navigation plan) rather than holding the bottom.
        return jax.tree.map(lambda a, b: jnp.where((aligned & precise) | data.climbing, a, b), climb_plan, plan)

    def done(ctx: Context[AgentView], target):
        return (ctx.floor != ctx.memory["climb_stairs"].floor) & ~ctx.extra.climbing

    # Memory: the floor the behaviour started on (done once the robot stands on another).
    def fresh(floor):
        return StartFloor(floor=jnp.asarray(floor, jnp.int32), best=jnp.full((), jnp.inf), wait=jnp.zeros((), jnp.int32))

    def update(state: StartFloor, ctx: Context[AgentView], target, out: Outcome, active):
        # Waiting: holding at the viewpoint (an APPROACH plan while the belief is not precise; a
        # precise one is the final approach) on the floor; the count restarts whenever the
        # precision improves by 2 %.
        _, precise = _stair_phase(ctx, target, params)
        waiting = active & (out.plan.mode == APPROACH) & out.on_floor & ~ctx.extra.climbing & ~precise
        prec = stair_precision(ctx.objects, target, params)
        better = prec < 0.98 * state.best
        best = jnp.where(waiting & better, prec, state.best)
        wait = jnp.where(waiting, jnp.where(better, 0, state.wait + 1), state.wait).astype(jnp.int32)
        return state._replace(best=best, wait=wait)

    memory = Memory(init=lambda shape: fresh(0), enter=lambda state, ctx: fresh(ctx.floor), update=update)
    return Behavior(name="climb_stairs", policy=policy, done=done, label=STAIRS, memory=memory)


_NAMES = {FIRE_EXTINGUISHER: "fe", DOOR: "door", STAIRS: "stairs"}

__all__ = ["IDLE", "NAVIGATE", "VELOCITY", "CLIMB", "APPROACH", "Plan", "plan_of", "approach_velocity", "BehaviorParams", "READ_MARGIN",
           "SearchPlan", "AgentView", "MemoryShape", "Outcome", "Hold", "StartFloor", "stair_precision", "target_certain", "mask_centre",
           "active_search", "inspection", "stair_climbing", "at_standoff", "stair_aligned"]
