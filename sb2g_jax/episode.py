"""Algorithm 1 as one episode: the robot's stages and the referee, closed loop in the MJX simulator.

``run_episode(world, key, flags, *, params, config)`` runs one episode of ``config.duration``
seconds for one world as a nested ``lax.scan`` (decisions at ``1 / planner.dt`` Hz, each followed
by ``decision_dt / sim.control_dt`` simulator steps at which the robot senses, updates its belief
and maps, and follows its plan); ``vmap`` it over worlds and keys for a batch.

A decision (``decide``) is a short pipeline of named stages, each a pure function of one robot
usable alone and traced under a ``jax.named_scope`` of its name:

1. ``view`` (``agent.view``): the robot's map of its floor, where it may go, its cell.
2. ``prepare`` (``graph.prepare``): every behaviour's precomputed inputs (coverage's targets and
   goal, ``coverage``); the stair traversal rule (``agent.traversal_allowed``) on coverage's.
3. ``transition`` (``graph.done``, ``graph.transition``, ``agent.reopen_rejected``,
   ``agent.on_the_way``): the transition policy and the belief-status rules.
4. ``referee`` (``referee.inspection``, ``referee.passes``): readings scored against the truth.
5. ``enter``, ``plan``, ``policy``: the entered node's memory reset (``graph.enter``), branch and
   bound where the behaviour asks for it (``agent.plan``), the behaviour's plan and its distance
   field.
6. ``simulate``: ``decision_steps`` control steps of ``agent.command``, ``sim.step``,
   ``agent.perceive`` and ``referee.step``.
7. ``track`` (``agent.track``, ``referee.climbs``) and ``memory`` (``graph.update``,
   ``agent.monitor``): end-of-decision track management, the behaviours' memories, the progress
   monitor of semantic goals.

Methods (DESIGN.md section 8) share everything but their graph edges: the SB2G graph
(``sb2g_graph``) holds every edge, and a traced ``MethodFlags`` record switches edges on or off, so
the four methods compile once. The oracle knows the objects (its belief starts with every true
object of interest, exact and certain), the floor plan and where it is (perfect odometry), and
ignores clutter. A traversal, up or down, counts as inspecting the staircase (DESIGN section 7).
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Any, Callable, NamedTuple

import chex
import jax
import jax.numpy as jnp
import numpy as np

from sb2g_jax import agent, referee, sim
from sb2g_jax import behaviors as beh
from sb2g_jax import belief as bel
from sb2g_jax import checks, mapping
from sb2g_jax import coverage as cov
from sb2g_jax import graph as gr
from sb2g_jax import navigation as nav
from sb2g_jax.agent import drift_growth, mark_arrival, reopen_rejected, traversal_allowed
from sb2g_jax.config import NUM_CLASSES, STAIRS, SensorParams, TransitionThresholds
from sb2g_jax.coverage import coverage_exclusion, drop_blocked_goal, goal_progress, no_motion
from sb2g_jax.grid import world_to_cell
from sb2g_jax.observation import wrap_angle
from sb2g_jax.episode_config import (ACCELERATOR_LOOP_PLANNER, CPU_LOOP_PLANNER, EPISODE_PARAMS, EpisodeConfig,
                                     EpisodeParams, config_for, loop_planner)
from sb2g_jax.referee import CLOSEST_CAP, Metrics, Trace, interest_mask
from sb2g_jax.sb2g_graph import NODES, build_graph

METHODS = ("sb2g", "coverage", "coverage_inspect", "oracle")  # the built-in methods (methods.BUILTIN)


# The stair traversal rule's defaults (DESIGN section 7): a staircase is taken once the floor's
# camera coverage of its known free space reaches this fraction (or no coverage target is left) ...
TRAVERSE_COVERAGE = 0.8
# ... or once the nearest coverage target is farther than this (m, geodesic; inf: never by distance).
TRAVERSE_FRONTIER = float("inf")
# The coverage share does not count while a reachable exploration frontier (known free space next to
# unknown space) is nearer than this (m, geodesic; 0: never held, inf: held until the floor is explored).
TRAVERSE_HOLD = 0.0


@chex.dataclass(frozen=True)
class MethodFlags:
    """Traced switches and settings that turn the shared graph into one of the methods.

    ``traverse_coverage`` and ``traverse_frontier`` are the stair traversal rule (DESIGN section 7):
    the floor counts as covered, so a confirmed staircase may be taken, when its camera coverage
    reaches ``traverse_coverage`` (0: as soon as the staircase is confirmed), when no coverage
    target is left, or when the nearest one is farther than ``traverse_frontier`` metres along the
    robot's passable cells. ``traverse_hold`` qualifies the first: the coverage share counts only
    while no reachable exploration frontier is nearer than ``traverse_hold`` metres (on a floor just
    reached, the known free space is what the robot has seen, so its share is high long before the
    floor is explored). Traced, so rules are compared on the same worlds in one compilation.
    """

    search: chex.Array  # [] bool active semantic search edges
    inspect: chex.Array  # [] bool semantic behaviours
    unconfirmed: chex.Array  # [] bool inspect on entering B^search-l (no search; the oracle, whose belief is certain)
    on_the_way: chex.Array  # [] bool count B^l passes as inspections (coverage baseline)
    oracle: chex.Array  # [] bool start from the true objects and map, ignore clutter
    traverse: chex.Array  # [] bool stair edges out of coverage (every built-in method: the other floor is space to cover)
    traverse_coverage: chex.Array  # [] float32 camera coverage of the floor before a stair traversal
    traverse_frontier: chex.Array  # [] float32 m: or the nearest coverage target this far away
    traverse_hold: chex.Array  # [] float32 m: the coverage share counts with no exploration frontier this near


def method_flags(method: str, *, traverse_coverage: float = TRAVERSE_COVERAGE,
                 traverse_frontier: float = TRAVERSE_FRONTIER, traverse_hold: float = TRAVERSE_HOLD) -> MethodFlags:
    """The flags of a registered method (``methods.names()``: the built-in ``METHODS`` and users'
    own), with a stair traversal rule (``MethodFlags``).

    Raises ``ValueError`` for an unknown method, ``traverse_coverage`` outside [0, 1] or a negative
    or NaN ``traverse_frontier`` or ``traverse_hold``.
    """
    from sb2g_jax import methods  # the registry imports this module
    flags = methods.get(method).flags
    if not 0.0 <= float(traverse_coverage) <= 1.0:
        raise ValueError(f"traverse_coverage must be in [0, 1], got {traverse_coverage}")
    if not float(traverse_frontier) >= 0.0:
        raise ValueError(f"traverse_frontier must be >= 0 m (inf: off), got {traverse_frontier}")
    if not float(traverse_hold) >= 0.0:
        raise ValueError(f"traverse_hold must be >= 0 m (0: off, inf: until the floor is explored), got {traverse_hold}")
    return flags.replace(traverse_coverage=jnp.float32(traverse_coverage), traverse_frontier=jnp.float32(traverse_frontier),
                         traverse_hold=jnp.float32(traverse_hold))


# ---------------------------------------------------------------------------------------------
# Episode state.


@dataclasses.dataclass(frozen=True)
class Stages:
    """The stage functions ``decide`` calls (static): replace one to time the decision without it,
    or to try another implementation, without editing the library
    (``dataclasses.replace(STAGES, plan=my_plan)``). Signatures as in ``agent`` / ``sim``."""

    view: Callable = agent.view
    plan: Callable = agent.plan
    command: Callable = agent.command
    step: Callable = sim.step
    perceive: Callable = agent.perceive
    track: Callable = agent.track


STAGES = Stages()


class EpisodeState(NamedTuple):
    sim: sim.SimState
    belief: bel.Belief
    maps: mapping.MapState  # leading axis F: one map per floor
    node: chex.Array  # [] int32
    target: chex.Array  # [] int32
    goal_reachable: chex.Array  # [] bool the last decision's goal had a path from the robot (and progress)
    progress: agent.Progress  # the progress monitor of a semantic behaviour's goal
    memory: dict[str, Any]  # behaviour name -> the state it owns (graph.Memory)
    rejections: chex.Array  # [N, L] int32 times each slot was given up as each class (reopen_rejected)
    metrics: Metrics
    key: chex.PRNGKey


def _certain_slots(o: bel.ObjectBelief, start: int, on, pos, yaw, cls, floor, source) -> bel.ObjectBelief:
    """Slots ``start .. start + len(on)`` set, where ``on``, to known objects (exact and certain)."""
    sl = slice(start, start + on.shape[0])
    probs = jax.nn.one_hot(cls, NUM_CLASSES) * (1 - 1e-4) + 1e-4 / NUM_CLASSES

    def put(arr, val):
        mask = on.reshape(on.shape + (1,) * (arr.ndim - 1))
        return arr.at[sl].set(jnp.where(mask, jnp.asarray(val, arr.dtype), arr[sl]))

    return o.replace(mean=put(o.mean, pos), cov=put(o.cov, 1e-3 * jnp.eye(3)), yaw=put(o.yaw, yaw),
                     yaw_var=put(o.yaw_var, 1e-4), class_probs=put(o.class_probs, probs),
                     active=o.active.at[sl].set(on), source_id=o.source_id.at[sl].set(jnp.where(on, source, -1)),
                     floor=o.floor.at[sl].set(jnp.where(on, floor, 0)))


def _oracle_belief(world, b: bel.Belief, num_slots: int) -> bel.Belief:
    """Every true object of interest as a certain slot (first ``num_slots``), then the staircases'
    top ends (to descend them) in the slots after the objects, as far as they fit."""
    o = b.objects
    n = o.mean.shape[0]
    k = min(n, world.obj_pos.shape[0])
    keep = interest_mask(world)[:k]
    o = _certain_slots(o, 0, keep, world.obj_pos[:k], world.obj_yaw[:k], world.obj_class[:k], world.obj_floor[:k],
                       jnp.arange(k))
    j = min(k, n - k)
    if j > 0:
        top = keep[:j] & (world.obj_class[:j] == STAIRS)
        top_floor = world.obj_floor[:j] + 1
        top_pos = jnp.concatenate([world.stair_top[:j, :2], (top_floor * world.floor_height)[:, None]], -1)
        o = _certain_slots(o, k, top, top_pos, wrap_angle(world.stair_top[:j, 3] + jnp.pi),
                           jnp.full(j, STAIRS), top_floor, k + jnp.arange(j))
    return b.replace(objects=o)


def init_episode(world, key, flags: MethodFlags, config: EpisodeConfig, graph: Callable = build_graph) -> EpisodeState:
    """The episode's initial state (``graph``: the method's graph builder, whose behaviours'
    memories it initialises). Consumes ``key``."""
    k_sim, k_ep = jax.random.split(key)
    s = sim.reset(world, k_sim, config=config.sim)
    b0 = bel.init_belief(config.num_slots, s.odom_pose)
    b = jax.tree.map(lambda a, c: jnp.where(flags.oracle, a, c), _oracle_belief(world, b0, config.num_slots), b0)
    f, h, w = world.occupancy.shape
    blank = mapping.MapState(log_odds=jnp.zeros((f, h, w)), coverage=jnp.zeros((f, h, w), bool),
                             trail=jnp.zeros((f, h, w), bool),
                             resolution=jnp.broadcast_to(world.resolution, (f,)),
                             origin=jnp.broadcast_to(world.origin, (f, 2)))
    truth = jnp.where(world.occupancy == 1, mapping.L_MAX, mapping.L_MIN)
    maps = blank.replace(log_odds=jnp.where(flags.oracle, truth, blank.log_odds))
    memory = gr.init_memory(graph(config), beh.MemoryShape(num_floors=f, height=h, width=w))
    return EpisodeState(sim=s, belief=b, maps=maps, node=jnp.int32(0), target=jnp.int32(gr.NO_TARGET),
                        goal_reachable=jnp.ones((), bool), progress=agent.init_progress(), memory=memory,
                        rejections=jnp.zeros(b.objects.class_probs.shape, jnp.int32),
                        metrics=referee.init_metrics(world), key=k_ep)


def _check_episode_inputs(world, flags, params, belief_params, thresholds, config, behavior=None,
                          episode_params=None) -> None:
    where = "episode.run_episode"
    checks.validated(where, "config", config, EpisodeConfig)
    if not isinstance(flags, MethodFlags):
        raise TypeError(f"{where}: flags must be MethodFlags (method_flags(name)), got {type(flags).__name__}")
    if np.ndim(getattr(world, "occupancy", None)) != 3:
        raise ValueError(f"{where}: world must be one World with occupancy [F, H, W] (vmap for a batch), got "
                         f"occupancy of shape {np.shape(getattr(world, 'occupancy', None))}")
    for name, p in (("params", params), ("belief_params", belief_params)):
        if p is not None:
            checks.sensor_params(f"{where}: {name}", p)
    _validate_concrete(where, "thresholds", thresholds)
    if behavior is not None:
        if not isinstance(behavior, beh.BehaviorParams):
            raise TypeError(f"{where}: behavior must be BehaviorParams, got {type(behavior).__name__}")
        for name in ("standoff_window", "near_goal_cells"):
            if getattr(behavior, name) != getattr(config.behavior, name):
                raise ValueError(f"{where}: behavior.{name} ({getattr(behavior, name)}) must equal "
                                 f"config.behavior.{name} ({getattr(config.behavior, name)}): cell counts are static")
        _validate_concrete(where, "behavior", behavior)
    if episode_params is not None:
        if not isinstance(episode_params, EpisodeParams):
            raise TypeError(f"{where}: episode_params must be EpisodeParams (EpisodeConfig.params()), got "
                            f"{type(episode_params).__name__}")
        _validate_concrete(where, "episode_params", episode_params)


def _validate_concrete(where: str, name: str, value) -> None:
    """``value.validate()`` for a concrete record (traced values are not checked), the error naming
    the argument."""
    if value is not None and not checks.is_traced(value):
        try:
            value.validate()
        except ValueError as err:
            raise ValueError(f"{where}: {name}: {err}") from None

def run_episode(world, key, flags: MethodFlags, *, params: SensorParams | None = None,
                belief_params: SensorParams | None = None, thresholds: TransitionThresholds | None = None,
                config: EpisodeConfig | None = None, stages: Stages = STAGES, graph: Callable = build_graph,
                behavior: beh.BehaviorParams | None = None, episode_params: EpisodeParams | None = None):
    """Runs one episode (Algorithm 1) and returns ``(final EpisodeState, Trace)``. Consumes ``key``.

    Args:
      world: a ``World`` (one element of a vmapped batch).
      key: PRNG key of the episode (simulator noise, planner primitives and samples).
      flags: ``method_flags(name)`` (traced, so methods share one compilation).
      params: the true sensor model of the simulated detector (and, by default, the robot's model).
      belief_params: the sensor model the robot believes in (belief updates, planner, camera
        coverage), e.g. one fitted by ``calibrate``; default ``params``.
      thresholds: the belief-set thresholds (default Table I).
      config: static episode settings (default ``EpisodeConfig()``: the backend's planner,
        ``episode_config.loop_planner``).
      stages: the stage functions (``Stages``; default the library's).
      graph: ``graph(config) -> graph.Graph``, the method's behaviours and edges (``methods.Method.graph``;
        default the SB2G graph of the built-in methods).
      behavior: traced behaviour settings replacing ``config.behavior`` (``BehaviorParams``: its
        floats traced, e.g. one stand-off distance per episode of a vmapped sweep, compiled once;
        its cell counts must equal ``config.behavior``'s); default ``config.behavior`` as constants.
      episode_params: traced episode settings replacing ``config``'s fields of the same names
        (``EpisodeParams``, e.g. ``config.params()`` with one visit radius per episode of a vmapped
        sweep, compiled once); default ``config``'s values as constants.

    Equivalent to ``init_episode`` followed by ``config.num_decisions`` calls of ``decide`` (a
    ``lax.scan``); call those two directly to run an episode in chunks (e.g. to report progress).

    Raises:
      ValueError / TypeError (at trace time, naming the argument): an invalid ``config``
      (``EpisodeConfig.validate``), a ``world`` that is not one World (``occupancy [F, H, W]``; vmap
      over a stacked World for a batch), ``flags`` not ``MethodFlags``, or concrete sensor models or
      thresholds out of range.
    """
    config = EpisodeConfig() if config is None else config
    _check_episode_inputs(world, flags, params, belief_params, thresholds, config, behavior, episode_params)
    state = init_episode(world, key, flags, config, graph)
    step = functools.partial(decide, world, flags=flags, params=params, belief_params=belief_params,
                             thresholds=thresholds, config=config, stages=stages, graph=graph, behavior=behavior,
                             episode_params=episode_params)
    return jax.lax.scan(lambda s, _: step(s), state, None, length=config.num_decisions)


def decide(world, state: EpisodeState, *, flags: MethodFlags, params: SensorParams | None = None,
           belief_params: SensorParams | None = None, thresholds: TransitionThresholds | None = None,
           config: EpisodeConfig | None = None, stages: Stages = STAGES, graph: Callable = build_graph,
           behavior: beh.BehaviorParams | None = None, episode_params: EpisodeParams | None = None):
    """One decision period of Algorithm 1: the stages of the module docstring, in order.

    Returns ``(next EpisodeState, Trace record of this decision)`` (the record's fields without the
    leading ``[D]`` axis). Arguments as in ``run_episode``.

    Traced with float32 matrix products at full precision (``jax.default_matmul_precision
    ("highest")``): on GPUs XLA's default may use TF32 (10-bit mantissa), too coarse for the 3x3
    covariance algebra of the belief and the physics; the products here are tiny, so it costs
    nothing measurable.
    """
    params = SensorParams.default() if params is None else params
    belief_params = params if belief_params is None else belief_params
    thresholds = TransitionThresholds.default() if thresholds is None else thresholds
    config = EpisodeConfig() if config is None else config
    if behavior is not None:  # traced settings in place of the config's constants
        config = dataclasses.replace(config, behavior=behavior)
    if episode_params is not None:
        config = episode_params.apply(config)
    with jax.default_matmul_precision("highest"):
        return _decide(world, state, flags, params, belief_params, thresholds, config, stages, graph(config))


def decision_context(world, state: EpisodeState, flags, thresholds, cfg: EpisodeConfig, st: Stages,
                     graph: gr.Graph) -> gr.Context:
    """The context the transition reads at the start of a decision: the view, every behaviour's prepared
    inputs, the stair traversal rule (``floor_covered``) and the active behaviour's completion
    (``behavior_done``). ``decide``'s first stages, for tools that evaluate the edges from a state
    (``benchmarks/check_batched_loop.py``); call it under ``jax.default_matmul_precision("highest")``
    as ``decide`` does."""
    fh, num_floors = world.floor_height, world.occupancy.shape[0]
    pose, o = state.belief.robot.mean, state.belief.objects
    floor = agent.floor_of(pose[2], fh, num_floors)
    with jax.named_scope("view"):
        v = st.view(state.maps, pose, floor, floor_height=fh, climbing=state.sim.climbing,
                       goal_reachable=state.goal_reachable, flags=flags, config=cfg,
                       squeeze=state.memory[cov.NAME].squeeze > 0, wedged=state.memory[cov.NAME].wedge > 0)
    ctx = gr.Context(objects=o, robot_pose=pose, floor=floor, floor_covered=jnp.zeros((), bool),
                     behavior_done=jnp.zeros((), bool), thresholds=thresholds, extra=v)
    with jax.named_scope("prepare"):
        memory, inputs = gr.prepare(graph, state.memory, ctx)
        start: cov.CoverageInputs = inputs[cov.NAME]
        covered = traversal_allowed(start.covered_fraction, start.has_target, start.target_dist, flags,
                                    passes=start.passes, explore_dist=start.explore_dist)
        ctx = ctx._replace(floor_covered=covered, memory=memory, inputs=inputs)
    with jax.named_scope("transition"):
        return ctx._replace(behavior_done=gr.done(graph, state.node, state.target, ctx))


def _decide(world, state: EpisodeState, flags, params, belief_params, thresholds, cfg: EpisodeConfig, st: Stages,
            graph: gr.Graph):
    fh, num_floors = world.floor_height, world.occupancy.shape[0]
    key, k_plan, k_pol = jax.random.split(state.key, 3)
    ctx = decision_context(world, state, flags, thresholds, cfg, st, graph)
    pose, o, floor, v, memory = ctx.robot_pose, ctx.objects, ctx.floor, ctx.extra, ctx.memory
    start: cov.CoverageInputs = ctx.inputs[cov.NAME]
    done_now = ctx.behavior_done
    with jax.named_scope("transition"):
        node, target, objects = gr.transition(graph, state.node, state.target, ctx)
        # REJECTED is a verdict on one class at one time (reopen_rejected).
        objects, rejections = reopen_rejected(objects, o, state.rejections, jnp.asarray(graph.labels)[state.node],
                                              thresholds, cfg.max_rejections)
        objects, passing = agent.on_the_way(objects, pose, floor, thresholds, flags.on_the_way)
    with jax.named_scope("referee"):
        reach = jnp.maximum(cfg.behavior.standoff_fe, cfg.behavior.standoff_door) + beh.READ_MARGIN
        metrics = referee.inspection(world, state.metrics, o, state.target, jnp.asarray(graph.inspected_labels)[state.node],
                                     floor, done_now & (node != state.node), state.sim.time, state.sim, pose,
                                     tolerance=cfg.inspect_tolerance, reach=reach)
        metrics = referee.passes(world, metrics, objects, passing, floor, state.sim.time, state.sim, pose,
                                 tolerance=cfg.inspect_tolerance)
    belief = state.belief.replace(objects=objects)
    with jax.named_scope("enter"):
        memory = gr.enter(graph, memory, state.node, node, ctx)
        ctx = ctx._replace(objects=objects, memory=memory)
    with jax.named_scope("plan"):
        ctx = ctx._replace(extra=v._replace(plan=st.plan(graph, node, target, ctx, belief_params, cfg, k_plan)))
    with jax.named_scope("policy"):
        plan = gr.policy(graph, node, target, ctx, k_pol)
        field = nav.distance_field(v.path_passable, plan.goal, max_iters=cfg.nav_iters)
        goal_reachable = (plan.mode != beh.NAVIGATE) | jnp.isfinite(field[v.cell[0], v.cell[1]])
    with jax.named_scope("simulate"):
        s, b, maps, metrics = _simulate(world, state, belief, metrics, plan, field, v, flags, params, belief_params, cfg,
                                        st)
    with jax.named_scope("track"):
        b, new_target, rejections, f_end = st.track(b, belief, target, rejections, state.sim, s, floor_height=fh,
                                                       num_floors=num_floors, config=cfg)
        metrics = referee.climbs(metrics, s)
    with jax.named_scope("memory"):
        goal_xy = jnp.where((plan.mode == beh.NAVIGATE) & jnp.any(plan.goal), beh.mask_centre(v.grid, plan.goal), jnp.nan)
        end_cell = jnp.clip(world_to_cell(v.grid, b.robot.mean[:2]), 0, jnp.array(v.grid.data.shape) - 1)
        out = beh.Outcome(plan=plan, field=field, goal_xy=goal_xy, cell=v.cell, end_cell=end_cell, start_pose=pose,
                          end_pose=b.robot.mean, on_floor=~s.climbing & (f_end == floor), dt=cfg.planner.dt)
        memory = gr.update(graph, memory, node, target, ctx, out)
        progress, stuck = agent.monitor(state.progress, node, out, stuck_progress=cfg.stuck_progress,
                                        stall_decisions=cfg.stuck_target_decisions, resolution=v.grid.resolution)
    maps = cov.next_pass(maps, start.next_pass)
    new = EpisodeState(sim=s, belief=b, maps=maps, node=node, target=new_target, goal_reachable=goal_reachable & ~stuck,
                       progress=progress, memory=memory, rejections=rejections, metrics=metrics, key=key)
    return new, referee.record(world, metrics, s, node, new_target, plan.mode, goal_xy, b.robot.mean,
                               start.covered_fraction)


def _simulate(world, state: EpisodeState, belief, metrics, plan, field, v: beh.AgentView, flags, params, belief_params,
              cfg: EpisodeConfig, st: Stages):
    """The decision's ``decision_steps`` control steps: ``(sim, belief, maps, metrics)`` after them."""
    fh = world.floor_height

    def inner(carry, i, sense_step: bool):
        s, b, maps, m = carry
        control = st.command(plan, field, v, b.robot.mean, i, cfg)
        true_before = sim.true_pose(s)
        s, sensor = st.step(world, s, control, params=params, config=cfg.sim,
                             odom_noise_scale=jnp.where(flags.oracle, 0.0, 1.0), sense=sense_step)
        b, maps = st.perceive(b, maps, sensor, state.sim.odom_cov, flags=flags, belief_params=belief_params,
                                 floor_height=fh, config=cfg, sense_step=sense_step)
        return s, b, maps, referee.step(world, m, true_before, sensor)

    carry = (state.sim, belief, state.maps, metrics)
    every = cfg.sim.sense_every
    if cfg.decision_steps % every == 0:
        # A decision starts on a sensing step (``step_count`` is a multiple of ``decision_steps``,
        # hence of ``sense_every``): the schedule is known statically, so only the first step of
        # each group of ``sense_every`` casts rays and updates the belief and the maps.
        def group(c, g):
            for j in range(every):
                c = inner(c, g * every + j, sense_step=j == 0)
            return c, None

        carry, _ = jax.lax.scan(group, carry, jnp.arange(cfg.decision_steps // every))
    else:
        carry, _ = jax.lax.scan(lambda c, i: (inner(c, i, sense_step=True), None), carry,
                                jnp.arange(cfg.decision_steps))
    return carry


__all__ = ["METHODS", "MethodFlags", "method_flags", "TRAVERSE_COVERAGE", "TRAVERSE_FRONTIER", "TRAVERSE_HOLD", "traversal_allowed",
           "EpisodeConfig", "EpisodeParams", "decision_context", "EPISODE_PARAMS", "config_for", "ACCELERATOR_LOOP_PLANNER", "CPU_LOOP_PLANNER", "loop_planner", "Stages", "STAGES", "NODES", "build_graph", "Metrics", "EpisodeState", "Trace", "interest_mask",
           "init_episode", "run_episode", "decide", "mark_arrival", "drift_growth", "reopen_rejected",
           "coverage_exclusion", "drop_blocked_goal", "no_motion", "goal_progress", "CLOSEST_CAP"]
