"""Algorithm 1 as one episode: observe, update the belief, transition, act — closed loop in the MJX simulator.

``run_episode(world, key, method, *, params, config)`` runs one episode of ``config.duration``
seconds for one world as a nested ``lax.scan`` (decisions at ``1 / planner.dt`` Hz, each followed
by ``decision_dt / sim.control_dt`` simulator steps at which the robot senses, updates its belief
and maps, and follows its plan); ``vmap`` it over worlds and keys for a batch.

Methods (DESIGN.md section 8) share everything but their graph: one graph holds every edge, and a
traced ``MethodFlags`` record switches edges on or off, so the four methods compile once:

* ``sb2g``: coverage -> active search when a slot enters ``B^search-l``; search -> semantic
  behaviour in ``B^l``, -> coverage (``REJECTED``) in ``B^a``; coverage -> semantic behaviour
  directly when a slot is already in ``B^l``.
* ``coverage``: coverage only; an object counts as inspected when its belief passes through
  ``B^l`` on the way (checked against the truth: a slot in ``B^l`` with no true object of that
  class nearby is a false inspection).
* ``coverage_inspect``: coverage + semantic behaviours without active search: coverage switches
  to the class's semantic behaviour when a slot is in ``B^l`` (the paper: "when the robot has
  high confidence in performing the inspection (b in B^l)"), and climbs a staircase once it is
  certain and the floor is covered; nothing steers the robot towards a detection that is not yet
  confirmed.
Coverage drives to the nearest coverage target: the informative frontier of the robot's
occupancy map (``mapping.informative_frontier``) or free space its cameras have not yet covered,
leaving out targets within ``frontier_min_dist`` of the robot and, for good, those within
``visit_radius`` of a pose it decided at (``coverage_exclusion``), and dropping a goal it makes no
progress to (``no_motion``, ``goal_progress``, ``drop_blocked_goal``).

* ``oracle``: knows the objects (its belief starts with every true object of interest, exact and
  certain), the floor plan and where it is (perfect odometry, so that what it knows stays in its
  frame), ignores clutter; otherwise as ``coverage_inspect``, except that it goes to inspect each
  object it knows of (``B^search-l`` holds for all of them from the start). An upper bound.

Stairs are a task choice as well as a belief condition: the robot searches for and traverses a
staircase only once its floor is covered (camera coverage of known free space >= 0.8, or no
frontier left), and until the climb starts a slot of the floor entering ``B^l`` (or, with active
search, ``B^search-l``) takes precedence, as it would over coverage. A traversal, up or down,
counts as inspecting the staircase (DESIGN section 7).
Both ends of a staircase are seen (its bottom from its floor, its top end from the floor above;
``sim``), so after climbing one staircase and covering the floor above, the robot can go down
another. When a traversal ends, the end the robot arrived at is marked traversed in its belief
(``mark_arrival``), so that it does not take the same staircase back.

Inspection outcome: when an inspection behaviour completes on slot ``i`` of class ``l``, the
nearest true object of class ``l`` on the robot's floor within ``inspect_tolerance`` of where the
slot is relative to the robot (its mean relative to the odometry pose, placed at the true pose:
what the robot reads is what stands in front of it, however far its odometry has drifted) is
inspected (its hidden attribute is read); none there is a false inspection. Time is wasted
either way. Metrics per decision: objects inspected, the sum over objects of the closest distance
reached so far (each capped at 5 m), path length, false inspections, failures.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from typing import NamedTuple

import chex
import jax
import jax.numpy as jnp
import numpy as np

from sb2g_jax import behaviors as beh
from sb2g_jax import belief as bel
from sb2g_jax import bnb, checks, entropy, mapping, sim
from sb2g_jax import graph as gr
from sb2g_jax import navigation as nav
from sb2g_jax.grid import FREE, OCCUPIED, world_to_cell
from sb2g_jax.config import (DOOR, FIRE_EXTINGUISHER, INSPECTED, NUM_CLASSES, OTHER, REJECTED, STAIRS, TO_INSPECT, PlannerConfig,
                             SensorParams, TransitionThresholds)
from sb2g_jax.floors import floor_index
from sb2g_jax.robot import ROBOT
from sb2g_jax.observation import wrap_angle

METHODS = ("sb2g", "coverage", "coverage_inspect", "oracle")
CLOSEST_CAP = 5.0  # m: each object's closest-distance metric is capped here


# The stair traversal rule's defaults (DESIGN section 7): a staircase is taken once the floor's
# camera coverage of its known free space reaches this fraction (or no coverage target is left) ...
TRAVERSE_COVERAGE = 0.8
# ... or once the nearest coverage target is farther than this (m, geodesic; inf: never by distance).
TRAVERSE_FRONTIER = float("inf")


@chex.dataclass(frozen=True)
class MethodFlags:
    """Traced switches and settings that turn the shared graph into one of the methods.

    ``traverse_coverage`` and ``traverse_frontier`` are the stair traversal rule (DESIGN section 7):
    the floor counts as covered, so a confirmed staircase may be taken, when its camera coverage
    reaches ``traverse_coverage`` (0: as soon as the staircase is confirmed), when no coverage
    target is left, or when the nearest one is farther than ``traverse_frontier`` metres along the
    robot's passable cells. Traced, so rules are compared on the same worlds in one compilation.
    """

    search: chex.Array  # [] bool active semantic search edges
    inspect: chex.Array  # [] bool semantic behaviours
    unconfirmed: chex.Array  # [] bool inspect on entering B^search-l (no search; the oracle, whose belief is certain)
    on_the_way: chex.Array  # [] bool count B^l passes as inspections (coverage baseline)
    oracle: chex.Array  # [] bool start from the true objects and map, ignore clutter
    traverse_coverage: chex.Array  # [] float32 camera coverage of the floor before a stair traversal
    traverse_frontier: chex.Array  # [] float32 m: or the nearest coverage target this far away


def method_flags(method: str, *, traverse_coverage: float = TRAVERSE_COVERAGE,
                 traverse_frontier: float = TRAVERSE_FRONTIER) -> MethodFlags:
    """The flags of a method name in ``METHODS``, with a stair traversal rule (``MethodFlags``).

    Raises ``ValueError`` for an unknown method, ``traverse_coverage`` outside [0, 1] or a negative
    or NaN ``traverse_frontier``.
    """
    table = {"sb2g": (1, 1, 0, 0, 0), "coverage": (0, 0, 0, 1, 0), "coverage_inspect": (0, 1, 0, 0, 0),
             "oracle": (0, 1, 1, 0, 1)}
    if method not in table:
        raise ValueError(f"method must be one of {METHODS}, got {method!r}")
    if not 0.0 <= float(traverse_coverage) <= 1.0:
        raise ValueError(f"traverse_coverage must be in [0, 1], got {traverse_coverage}")
    if not float(traverse_frontier) >= 0.0:
        raise ValueError(f"traverse_frontier must be >= 0 m (inf: off), got {traverse_frontier}")
    flags = {k: jnp.asarray(bool(v)) for k, v in zip(("search", "inspect", "unconfirmed", "on_the_way", "oracle"),
                                                     table[method])}
    return MethodFlags(**flags, traverse_coverage=jnp.float32(traverse_coverage),
                       traverse_frontier=jnp.float32(traverse_frontier))


@dataclasses.dataclass(frozen=True)
class EpisodeConfig:
    """Static episode settings. ``planner.dt`` is the decision period."""

    duration: float = 700.0  # s (DESIGN section 8)
    num_slots: int = 32  # object slots of the belief
    # Sensing at 5 Hz. Odometry: the yaw drift of a legged robot's visual-inertial odometry (about
    # 1 degree over an episode); SimConfig's default (10x more) is a wheel-odometry worst case.
    sim: sim.SimConfig = sim.SimConfig(sense_every=2, lidar_beams=128, odom_floor_noise=2e-4)
    planner: PlannerConfig = PlannerConfig(horizon=4, num_primitives=12, num_samples=16, node_budget=256,
                                           expansion_batch=32, frontier_capacity=2048, beam_width=4)
    behavior: beh.BehaviorParams = beh.BehaviorParams()
    clearance: float = ROBOT.radius  # m: planned paths keep cell centres this far from mapped walls (see decide)
    clearance_cells: int = 1  # static dilation half-width (cells); exact for clearance <= 1.5 cells
    # m: the world resolution the cell counts above and in behavior are meant for, and the ray
    # sampling density (every cell a LIDAR or coverage ray crosses is sampled); config_for fits a
    # config to a finer world.
    cell_size: float = 0.25
    escape_cells: int = 2  # free cells this close to the robot stay passable (it may stand in a margin)
    frontier_min_cells: int = 4  # frontier cells a 5x5 window needs to count (mapping.informative_frontier)
    uncovered_window: int = 2  # camera-uncovered free cells count as coverage targets where a
    uncovered_min_cells: int = 12  # (2 w + 1)^2 window holds at least this many of them
    # m: coverage targets this close to any decision pose so far are dropped (coverage_exclusion).
    # As far as frontier_min_dist: a target the robot stood this close to without its cameras
    # covering it (behind a wall its drifted map lacks) is not covered by coming back. At 1 m,
    # targets 1-2 m away were ignored only while the robot stood near them, and it walked back and
    # forth between two such clusters (4 of 20 coverage_inspect episodes lost 110-350 s).
    visit_radius: float = 2.0
    # A coverage goal the robot made no progress to in a whole decision (odometry moved less than
    # this and turned less than stuck_turn) is dropped too: a robot caught on a wall corner had
    # pushed against it for 460 s.
    stuck_move: float = 0.05  # m
    stuck_turn: float = 0.1  # rad
    # A coverage goal the robot got no closer to (geodesically, by stuck_progress m beyond the best
    # it reached) in stuck_decisions decisions in a row is dropped as well: against a wall missing
    # from its map (the odometry had drifted 0.8 m) a robot rocked between two poses 0.45 m apart
    # for 230 s, moving and turning in every decision.
    stuck_progress: float = 0.25  # m
    stuck_decisions: int = 5
    # A search, inspection or stair goal the robot got no closer to in this many decisions in a row
    # is unreachable (the graph gives the target up; reopen_rejected may give it back): on real
    # floor plans robots stood in NAVIGATE against a passage their body did not fit for the rest of
    # the episode, the oracle too (2 of 6 oracle episodes on small SLAM maps, 250 s each).
    stuck_target_decisions: int = 10
    nav_iters: int = 48  # distance-field sweeps per decision
    # rad: heading error above which path following stops to turn before it moves on. pi: never;
    # the legged robot walks sideways and backwards while it turns (within the velocity limits),
    # where stopping to turn had taken 16% of the coverage behaviour's time.
    turn_in_place: float = float(np.pi)
    lookahead_cells: int = 4
    frontier_reach_cells: int = 4
    frontier_min_dist: float = 2.0  # m: frontier cells closer to the robot are ignored by coverage
    # m: cameras "cover" free cells this close. 6 m: the detector's per-frame probability there is
    # still >= 1/3 for each class of interest (FE 0.33, door 0.57, stairs 0.42 by DESIGN's
    # defaults), so a few frames find what is there; a room is covered from its doorway and the
    # robot need not walk to its far end (on four offices, 700 s: sb2g inspected 3.0 of 10 with
    # 4 m, 4.5 with 6 m).
    coverage_range: float = 6.0
    coverage_rays: int = 13  # rays per camera for coverage (about 0.7 m apart at 6 m)
    inspect_tolerance: float = 1.0  # m: a true object this close to the inspected slot is the one read
    arrival_radius: float = 2.0  # m: stair slots this close to where a traversal ends are that staircase
    association: str = "gated"
    recycle_prob: float | None = 0.95  # a full belief reuses slots this certainly OTHER (belief.update)
    # Duplicate slots of one object (bel.merge_duplicates, once per decision): m per class
    # (extinguisher, door, stairs, other), below the 2 m the world keeps wall objects apart; a
    # staircase's twin slot had sent the climb 0.5 m off.
    merge_radius: tuple = (1.0, 1.0, 1.5, 0.0)
    merge_prob: float = 0.7  # both slots this certain of the class
    max_rejections: int = 2  # a slot is given up as one class at most this often (reopen_rejected)
    # Under vmap the planner runs on sub-batches of this fraction of the batch, holding the
    # episodes that search at that decision (bnb.search_where); speed only, not results.
    search_fraction: float = 0.25

    @property
    def decision_steps(self) -> int:
        return int(round(self.planner.dt / self.sim.control_dt))

    @property
    def num_decisions(self) -> int:
        return int(round(self.duration / self.planner.dt))

    def validate(self) -> "EpisodeConfig":
        """Raises ``ValueError`` naming the field when a setting is inconsistent."""
        self.sim.validate()
        self.planner.validate()
        if not self.sim.robot_radius <= self.clearance:
            raise ValueError(f"EpisodeConfig.clearance ({self.clearance} m) must be at least sim.robot_radius "
                             f"({self.sim.robot_radius} m): planned paths must keep the robot's body off the walls")
        if not (self.cell_size > 0 and math.isfinite(self.cell_size)):
            raise ValueError(f"EpisodeConfig.cell_size must be > 0 m, got {self.cell_size}")
        if not self.duration > 0:
            raise ValueError(f"EpisodeConfig.duration must be > 0 seconds, got {self.duration}")
        ratio = self.planner.dt / self.sim.control_dt
        if abs(ratio - round(ratio)) > 1e-6 or round(ratio) < 1:
            raise ValueError(f"EpisodeConfig.planner.dt ({self.planner.dt}) must be a multiple of "
                             f"sim.control_dt ({self.sim.control_dt})")
        if self.num_slots < 1:
            raise ValueError(f"EpisodeConfig.num_slots must be >= 1, got {self.num_slots}")
        if self.frontier_reach_cells <= self.clearance_cells:
            raise ValueError("EpisodeConfig.frontier_reach_cells must exceed clearance_cells")
        if len(self.merge_radius) != NUM_CLASSES or any(not r >= 0 for r in self.merge_radius):
            raise ValueError(f"EpisodeConfig.merge_radius must be {NUM_CLASSES} radii >= 0 m (one per class), "
                             f"got {self.merge_radius}")
        if not 0.5 <= self.merge_prob < 1:
            raise ValueError(f"EpisodeConfig.merge_prob must be in [0.5, 1), got {self.merge_prob}")
        if not (self.visit_radius >= 0 and self.frontier_min_dist >= 0):
            raise ValueError(f"EpisodeConfig.visit_radius and frontier_min_dist must be >= 0 m, got {self.visit_radius}, "
                             f"{self.frontier_min_dist}")
        if not (self.stuck_move >= 0 and self.stuck_turn >= 0):
            raise ValueError(f"EpisodeConfig.stuck_move and stuck_turn must be >= 0, got {self.stuck_move}, "
                             f"{self.stuck_turn}")
        if not self.stuck_progress > 0:
            raise ValueError(f"EpisodeConfig.stuck_progress must be > 0 m, got {self.stuck_progress}")
        if not (isinstance(self.stuck_target_decisions, int) and self.stuck_target_decisions >= 1):
            raise ValueError(f"EpisodeConfig.stuck_target_decisions must be an int >= 1, got "
                             f"{self.stuck_target_decisions!r}")
        if not (isinstance(self.stuck_decisions, int) and self.stuck_decisions >= 1):
            raise ValueError(f"EpisodeConfig.stuck_decisions must be an int >= 1, got {self.stuck_decisions!r}")
        if not (isinstance(self.max_rejections, int) and self.max_rejections >= 1):
            raise ValueError(f"EpisodeConfig.max_rejections must be an int >= 1, got {self.max_rejections!r}")
        if not 0 <= self.turn_in_place <= np.pi:
            raise ValueError(f"EpisodeConfig.turn_in_place must be in [0, pi] rad, got {self.turn_in_place}")
        if not 0 < self.search_fraction <= 1:
            raise ValueError(f"EpisodeConfig.search_fraction must be in (0, 1], got {self.search_fraction}")
        if self.association not in bel.ASSOCIATIONS:
            raise ValueError(f"EpisodeConfig.association must be one of {bel.ASSOCIATIONS}")
        return self


def config_for(config: EpisodeConfig, world) -> EpisodeConfig:
    """``config`` with its resolution-dependent static sizes fitted to ``world`` (a concrete ``World``
    or a stacked batch: its finest resolution ``res``).

    The cell counts of a config mean metres at ``config.cell_size`` (0.25 m, the office's cells they
    were tuned on). On a finer world each is scaled by ``cell_size / res`` (rounded up; areas by its
    square): ``escape_cells``, ``uncovered_window`` / ``uncovered_min_cells``, ``lookahead_cells``,
    ``frontier_reach_cells``, and the behaviours' ``standoff_window`` and ``near_goal_cells``;
    ``clearance_cells`` becomes at least ``navigation.clearance_cells(clearance, res)`` (exact
    clearance); ``cell_size`` becomes ``res`` (the rays then sample every cell they cross). Kept at
    0.25 m counts on 0.1 m cells, planned paths kept 0.15 m from walls (the robot's sphere hit them),
    the stand-off ring of 1.5 m lay outside the 1.2 m search window (the robot pushed against the wall
    next to an extinguisher for 200 s) and "at the stand-off" meant within 0.1 m. A world no finer
    than ``cell_size`` returns ``config`` unchanged (the office keeps its compiled program).
    """
    res = float(np.min(np.asarray(world.resolution)))
    if not (math.isfinite(res) and res > 0):
        raise ValueError(f"config_for: the world's resolution must be > 0 m, got {res}")
    cells = max(config.clearance_cells, nav.clearance_cells(config.clearance, res))
    if res >= config.cell_size * (1 - 1e-6):
        return config if cells == config.clearance_cells else dataclasses.replace(config, clearance_cells=cells)
    f = config.cell_size / res
    up = lambda n: int(math.ceil(n * f - 1e-6))  # noqa: E731
    behavior = dataclasses.replace(config.behavior, standoff_window=up(config.behavior.standoff_window),
                                   near_goal_cells=up(config.behavior.near_goal_cells))
    return dataclasses.replace(
        config, clearance_cells=cells, cell_size=res, escape_cells=up(config.escape_cells),
        uncovered_window=up(config.uncovered_window),
        uncovered_min_cells=int(math.ceil(config.uncovered_min_cells * f * f - 1e-6)),
        lookahead_cells=up(config.lookahead_cells),
        frontier_reach_cells=max(up(config.frontier_reach_cells), cells + 1), behavior=behavior)


# ---------------------------------------------------------------------------------------------
# The shared graph.

NODES = ("coverage", "search_fe", "search_door", "search_stairs", "inspect_fe", "inspect_door", "climb_stairs")
_SEARCH_NODE = {FIRE_EXTINGUISHER: "search_fe", DOOR: "search_door", STAIRS: "search_stairs"}
_SEMANTIC_NODE = {FIRE_EXTINGUISHER: "inspect_fe", DOOR: "inspect_door", STAIRS: "climb_stairs"}
# The class each node works on (-1: coverage), from the two tables above.
_NODE_LABEL = np.array([next((label for label, n in (*_SEARCH_NODE.items(), *_SEMANTIC_NODE.items()) if n == name), -1)
                        for name in NODES], np.int32)


def _also(cond, pred):
    """``cond`` that fires only where ``pred(ctx)`` (a ``[]`` bool) holds too."""
    def wrapped(ctx, target):
        res = cond(ctx, target)
        return res._replace(fire=res.fire & pred(ctx))
    return wrapped


def _gated(cond, flag):
    """``cond`` switched by the method flag ``flag``."""
    return _also(cond, lambda ctx: getattr(ctx.extra.flags, flag))


def _when_covered(cond):
    return _also(cond, lambda ctx: ctx.floor_covered)


def _not_climbing(cond):
    return _also(cond, lambda ctx: ~ctx.extra.climbing)


def _confirmed_excluded(cond, label):
    """``enters_search_set`` restricted to slots whose class is not yet confirmed (p, s of B^l)."""
    def wrapped(ctx, target):
        o = ctx.objects
        th = ctx.thresholds
        confirmed = (o.class_probs[:, label] > th.behavior_prob) & (jax.vmap(bel.max_std)(o.cov) < th.behavior_std)
        res = cond(ctx._replace(objects=o.replace(active=o.active & ~confirmed)), target)
        return res
    return wrapped


def _at_floor_level(ctx, tol) -> chex.Array:
    """``[N]`` bool: slots that may be at the robot's floor height, where a staircase starts: believed
    within ``tol`` m of it, widened by two standard deviations of the believed height (a staircase
    seen once from afar is not given up for a poor height)."""
    o = ctx.objects
    return jnp.abs(o.mean[:, 2] - ctx.extra.floor_z) <= tol + 2.0 * jnp.sqrt(jnp.maximum(o.cov[:, 2, 2], 0.0))


def _level_only(cond, tol):
    """``cond`` on the slots at floor level only (stair edges: a 'staircase' 1 m up is a door or an
    extinguisher taken for one, and a climb there fails)."""
    def wrapped(ctx, target):
        o = ctx.objects
        return cond(ctx._replace(objects=o.replace(active=o.active & _at_floor_level(ctx, tol))), target)
    return wrapped


def _target_off_floor_level(tol):
    """Stair search or climb -> coverage (``REJECTED``): the target's believed height is off the floor's."""
    def cond(ctx, target):
        t = jnp.maximum(target, 0)
        fire = (target >= 0) & ~_at_floor_level(ctx, tol)[t] & ~ctx.extra.climbing
        return gr.EdgeResult(fire=fire, target=jnp.int32(gr.NO_TARGET))
    return cond


def _stairs_confirmed(ctx, target):
    """A stair slot whose class and position are certain (B^STAIRS less the distance condition)."""
    del target
    o = ctx.objects
    th = ctx.thresholds
    ok = (o.active & (o.status == 0) & (o.floor == ctx.floor) & (o.class_probs[:, STAIRS] > th.behavior_prob)
          & (jax.vmap(bel.max_std)(o.cov) < th.behavior_std))
    dist = jax.vmap(lambda m, c: bel.expected_distance(m, c, ctx.robot_pose))(o.mean, o.cov)
    best = jnp.argmin(jnp.where(ok, dist, jnp.inf)).astype(jnp.int32)
    return gr.EdgeResult(fire=jnp.any(ok), target=jnp.where(jnp.any(ok), best, gr.NO_TARGET))


def _goal_unreachable(ctx, target):
    """Search gives up (``REJECTED``) when no path through the known and unknown space leads to the
    target's stand-off: the object cannot be observed from anywhere the robot can go."""
    return gr.EdgeResult(fire=~ctx.extra.goal_reachable, target=jnp.int32(gr.NO_TARGET))


def build_graph(params: beh.BehaviorParams = beh.BehaviorParams()) -> gr.Graph:
    """The graph shared by all methods (edges gated by ``MethodFlags``; first firing edge wins)."""
    behaviors = (beh.coverage(params), beh.active_search(FIRE_EXTINGUISHER, params), beh.active_search(DOOR, params),
                 beh.active_search(STAIRS, params), beh.inspection(FIRE_EXTINGUISHER, params),
                 beh.inspection(DOOR, params), beh.stair_climbing(params))
    edges = []
    for label in (FIRE_EXTINGUISHER, DOOR):
        edges.append(gr.Edge("coverage", _SEMANTIC_NODE[label], _gated(gr.enters_behavior_set(label), "inspect")))
    for label in (FIRE_EXTINGUISHER, DOOR):
        edges.append(gr.Edge("coverage", _SEMANTIC_NODE[label],
                             _gated(gr.enters_search_set_for_inspection(label), "unconfirmed")))
    # Stairs last: climb once the floor is covered and the staircase is certain (the behaviour walks
    # there); the edges above come first, so every object of this floor is dealt with before leaving it.
    tol = params.stair_height_tol
    edges.append(gr.Edge("coverage", "climb_stairs", _gated(_when_covered(_level_only(_stairs_confirmed, tol)), "inspect")))
    edges.append(gr.Edge("coverage", "climb_stairs",
                         _gated(gr.enters_search_set_for_inspection(STAIRS, require_floor_covered=True), "unconfirmed")))
    for label in (FIRE_EXTINGUISHER, DOOR):
        # A slot in B^search-l (confirmed or not): the search behaviour refines it or, once its class
        # and position are certain, walks to the stand-off until B^l holds.
        edges.append(gr.Edge("coverage", _SEARCH_NODE[label], _gated(gr.enters_search_set(label), "search")))
    edges.append(gr.Edge("coverage", "search_stairs", _gated(_when_covered(
        _level_only(_confirmed_excluded(gr.enters_search_set(STAIRS), STAIRS), tol)), "search")))
    for label in (FIRE_EXTINGUISHER, DOOR, STAIRS):
        node = _SEARCH_NODE[label]
        edges.append(gr.Edge(node, "coverage", gr.target_lost))
        if label == STAIRS:
            edges.append(gr.Edge(node, "coverage", _target_off_floor_level(tol), effect=gr.mark_rejected))
        edges.append(gr.Edge(node, _SEMANTIC_NODE[label],
                             gr.target_in_behavior_set(label, require_floor_covered=label == STAIRS)))
        edges.append(gr.Edge(node, "coverage", gr.target_in_reject_set(label), effect=gr.mark_rejected))
        edges.append(gr.Edge(node, "coverage", _goal_unreachable, effect=gr.mark_rejected))
    for label in (FIRE_EXTINGUISHER, DOOR, STAIRS):
        node = _SEMANTIC_NODE[label]
        if label == STAIRS:
            # A traversal that ended is done before anything else: on the new floor the staircase's
            # far end lies a floor away and the off-level edge below would reject it, after which
            # reopen_rejected gave it back on the robot's return and the robot climbed it again
            # (6 of 20 episodes traversed the same staircase twice; one left an extinguisher).
            edges.append(gr.Edge(node, "coverage", gr.behavior_done, effect=gr.mark_inspected))
        edges.append(gr.Edge(node, "coverage", gr.target_lost))
        if label == STAIRS:
            edges.append(gr.Edge(node, "coverage", _target_off_floor_level(tol), effect=gr.mark_rejected))
        # What the robot sees on the way may show the target is no such object (B^a): give it up.
        edges.append(gr.Edge(node, "coverage", gr.target_in_reject_set(label), effect=gr.mark_rejected))
        # No path to the stand-off (or the staircase's viewpoint): give the target up.
        edges.append(gr.Edge(node, "coverage", _goal_unreachable, effect=gr.mark_rejected))
        edges.append(gr.Edge(node, "coverage", gr.behavior_done, effect=gr.mark_inspected))
    # On the way to a staircase (before the climb starts; after the edges above, so that an arrival
    # is marked done first) the floor's objects still come first: a slot that enters B^l or
    # B^search-l interrupts the stair behaviour as it would coverage (without this, an
    # extinguisher confirmed while the robot walked to the stairs was left behind).
    for label in (FIRE_EXTINGUISHER, DOOR):
        edges.append(gr.Edge("climb_stairs", _SEMANTIC_NODE[label],
                             _not_climbing(_gated(gr.enters_behavior_set(label), "inspect"))))
        edges.append(gr.Edge("climb_stairs", _SEARCH_NODE[label],
                             _not_climbing(_gated(gr.enters_search_set(label), "search"))))
    return gr.Graph(behaviors=behaviors, edges=tuple(edges))


# ---------------------------------------------------------------------------------------------
# Episode state and metrics.


class Metrics(NamedTuple):
    inspected: chex.Array  # [O] bool true object inspected
    inspect_time: chex.Array  # [O] s when it was inspected (inf if not)
    inspect_path: chex.Array  # [O] m travelled when it was inspected (inf if not)
    false_inspections: chex.Array  # [] int32
    closest: chex.Array  # [O] closest planar distance reached so far on the object's floor (m)
    path_length: chex.Array  # [] m travelled
    failed: chex.Array  # [] bool


class EpisodeState(NamedTuple):
    sim: sim.SimState
    belief: bel.Belief
    maps: mapping.MapState  # leading axis F: one map per floor
    node: chex.Array  # [] int32
    target: chex.Array  # [] int32
    at_goal_time: chex.Array  # [] s at the inspection stand-off
    goal_reachable: chex.Array  # [] bool the last decision's goal had a path from the robot
    coverage_goal: chex.Array  # [2] xy of the coverage behaviour's goal at the last decision (nan: none)
    goal_best: chex.Array  # [] cells: nearest geodesic distance to that goal reached so far (goal_progress)
    goal_stall: chex.Array  # [] int32 decisions in a row without getting nearer to it (goal_progress)
    target_goal: chex.Array  # [2] xy of a semantic behaviour's navigation goal at the last decision (nan: none)
    target_best: chex.Array  # [] cells: as goal_best, for that goal
    target_stall: chex.Array  # [] int32: as goal_stall, for that goal
    visited: chex.Array  # [F, H, W] bool cells within visit_radius of where the robot has been
    floor_at_start: chex.Array  # [] int32
    rejections: chex.Array  # [N, L] int32 times each slot was given up as each class (reopen_rejected)
    metrics: Metrics
    key: chex.PRNGKey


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


def _floor(pose, floor_height):
    return floor_index(pose[2], floor_height)


def _floor_map(maps: mapping.MapState, f) -> mapping.MapState:
    return jax.tree.map(lambda x: x[f], maps)


def _set_floor_map(maps: mapping.MapState, f, m: mapping.MapState) -> mapping.MapState:
    return jax.tree.map(lambda a, b: a.at[f].set(b), maps, m)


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


def mark_arrival(objects: bel.ObjectBelief, pose: chex.Array, floor, radius: float,
                 floor_height=bel.DEFAULT_FLOOR_HEIGHT) -> bel.ObjectBelief:
    """After a stair traversal: the staircase end the robot stands on is traversed, on its floor too.

    Slots of ``floor`` believed to be stairs (``p(STAIRS) > 0.5``) within ``radius`` of ``pose``
    (the arrival pose, ``[4]``) become ``INSPECTED``; when there is none, the first free slot is
    opened there as an inspected staircase end (at the floor's height ``floor * floor_height``,
    position certain to 0.25 m, yaw pointing back down or up the stairs, i.e. opposite to the
    arrival heading). Without this the robot, once its new floor is covered, would take the
    staircase it just came by back instead of another one.
    """
    near = (objects.active & (objects.floor == floor) & (objects.class_probs[:, STAIRS] > 0.5)
            & (jnp.linalg.norm(objects.mean[:, :2] - pose[:2], axis=-1) <= radius))
    status = jnp.where(near, INSPECTED, objects.status)
    free = ~objects.active
    slot = jnp.argmax(free)
    opened = ~jnp.any(near) & jnp.any(free)
    cls = jax.nn.one_hot(STAIRS, objects.class_probs.shape[-1]) * 0.99 + 0.01 / objects.class_probs.shape[-1]

    def put(arr, val):
        return arr.at[slot].set(jnp.where(opened, jnp.asarray(val, arr.dtype), arr[slot]))

    return objects.replace(
        status=put(status, INSPECTED), mean=put(objects.mean, jnp.stack([pose[0], pose[1], floor * floor_height])),
        cov=put(objects.cov, 0.0625 * jnp.eye(3)),
        yaw=put(objects.yaw, wrap_angle(pose[3] + jnp.pi)), yaw_var=put(objects.yaw_var, 0.01),
        class_probs=put(objects.class_probs, cls), active=put(objects.active, True),
        num_detections=put(objects.num_detections, 1), source_id=put(objects.source_id, -1),
        floor=put(objects.floor, floor))


def coverage_exclusion(visited: chex.Array, cell: chex.Array, resolution, *, min_dist, visit_radius):
    """Coverage targets the robot ignores at one decision, and the visited cells it keeps for good.

    Frontier and camera-unseen cells within ``min_dist`` of the robot are gaps between LIDAR beams
    or its own blind spot, not space worth driving to: ignored at this decision. Cells within
    ``visit_radius`` of where it stands join ``visited``: targets where the robot has already been
    are what its sensors cannot resolve (corners the camera rays miss, space behind a wall its map
    lacks), and going back would only repeat the visit. With ``visit_radius < min_dist`` the cells
    between the two radii are ignored only while the robot is near; a robot between two such
    clusters can walk back and forth between them for as long as the episode lasts.

    Args:
      visited: ``[H, W] bool`` targets dropped at earlier decisions on this floor.
      cell: ``[2]`` int (row, col) of the robot's cell; may lie off the grid.
      resolution: ``[]`` metres per cell.
      min_dist: metres (``EpisodeConfig.frontier_min_dist``).
      visit_radius: metres (``EpisodeConfig.visit_radius``).

    Returns:
      ``(visited [H, W] bool, excluded [H, W] bool)``: the visited cells after this decision, and
      those together with the cells within ``min_dist``.
    """
    h, w = visited.shape
    rr, cc = jnp.meshgrid(jnp.arange(h), jnp.arange(w), indexing="ij")
    dist2 = ((rr - cell[0]) ** 2 + (cc - cell[1]) ** 2) * jnp.asarray(resolution) ** 2
    visited = visited | (dist2 <= visit_radius ** 2)
    return visited, visited | (dist2 <= min_dist ** 2)


def drop_blocked_goal(visited: chex.Array, goal: chex.Array, blocked, reach_cells: int) -> chex.Array:
    """Coverage targets the robot cannot get to: ``visited`` plus the targets ``goal`` served.

    When ``blocked`` (``[]`` bool), the cells within ``reach_cells`` (static int, the coverage
    goals' ``frontier_reach_cells``) of the goal cells (``[H, W]`` bool) join ``visited``
    (``[H, W]`` bool), which coverage no longer targets: the goal cells are the *approach* cells of
    frontier or camera-uncovered cells up to ``reach_cells`` away, and marking only the goal cells
    left those targets in place, so the next decision chose the same goal again.
    """
    return visited | (nav.dilate(goal, reach_cells) & blocked)


def no_motion(pose_before: chex.Array, pose_after: chex.Array, stuck_move, stuck_turn) -> chex.Array:
    """``[]`` bool: the robot's odometry (``[4]`` poses) moved less than ``stuck_move`` m and turned
    less than ``stuck_turn`` rad. Turning in place is motion; a robot caught on a wall corner
    neither moves nor turns."""
    moved = jnp.linalg.norm(pose_after[:2] - pose_before[:2])
    turned = jnp.abs(wrap_angle(pose_after[3] - pose_before[3]))
    return (moved < stuck_move) & (turned < stuck_turn)


def goal_progress(field: chex.Array, start_cell: chex.Array, end_cell: chex.Array, goal_xy: chex.Array,
                  prev_goal_xy: chex.Array, best, stall, navigating, *, progress_cells, stall_decisions: int,
                  same_goal_m=1.0):
    """Whether coverage is getting anywhere with its goal: ``(best, stall, blocked)``.

    ``field`` (``[H, W]`` cells) is the distance field to this decision's goal; ``start_cell`` and
    ``end_cell`` (``[2]`` int, in bounds) are the robot's cells at the decision's start and end;
    ``goal_xy`` / ``prev_goal_xy`` (``[2]`` m, nan: none) the goal's centroid now and at the
    previous decision (the same goal while they are within ``same_goal_m``: the coverage
    commitment keeps a goal within 1 m of the last one), and ``best`` (``[]`` cells) / ``stall``
    (``[]`` int32) the state carried since that goal was set.

    The robot makes progress when its end cell is ``progress_cells`` nearer the goal than the best
    it had reached for this goal (the start cell for a new goal); ``stall`` counts decisions in a
    row without progress and ``blocked`` is ``stall >= stall_decisions`` (then both reset). A robot
    rocking between two poses (each decision moves and turns, none gets nearer) is caught as well
    as one that stands still; one that gets ``progress_cells`` nearer at least every
    ``stall_decisions`` decisions is not, however slowly it walks. Not navigating to a coverage
    goal resets the count (``best`` inf, ``stall`` 0), and so does a block: the next decision
    measures from its own start. An end cell off the field (inf) is no progress.
    """
    d_start = field[start_cell[0], start_cell[1]]
    d_end = field[end_cell[0], end_cell[1]]
    same = navigating & (jnp.linalg.norm(goal_xy - prev_goal_xy) <= same_goal_m)  # nan: False
    best_prev = jnp.where(same & jnp.isfinite(best), best, d_start)
    improved = jnp.isfinite(d_end) & (d_end <= best_prev - progress_cells)
    stall = jnp.where(improved, 0, jnp.where(same, stall, 0) + 1)
    best = jnp.where(improved, d_end, best_prev)
    blocked = navigating & (stall >= stall_decisions)
    reset = blocked | ~navigating
    return (jnp.where(reset, jnp.inf, best), jnp.where(reset, 0, stall).astype(jnp.int32), blocked)


def reopen_rejected(objects: bel.ObjectBelief, before: bel.ObjectBelief, rejections: chex.Array, label,
                    thresholds: TransitionThresholds, max_rejections: int = 2) -> tuple[bel.ObjectBelief, chex.Array]:
    """Per-class rejection: a slot given up as one class may still be another, or turn out that class after all.

    ``B^a`` (``p < reject_prob``) and an unreachable goal reject a slot *as the class of the
    behaviour that gave it up* (``label``, ``-1`` for coverage). ``rejections`` counts, per slot and
    class, how often that happened (``decide`` clears a slot's row when the slot is freed or taken
    over by a new detection, i.e. its detection count drops). A ``REJECTED`` slot whose most
    probable class ``l`` (not ``OTHER``) was rejected fewer than ``max_rejections`` times is
    ``TO_INSPECT`` again once ``p_l > search_prob`` (never rejected as ``l``: a new hypothesis, e.g. a
    slot given up as a staircase that the detections show is an extinguisher) or ``p_l >
    behavior_prob`` (rejected as ``l`` before: new detections make it certain, e.g. a real
    extinguisher whose probability had dropped while it hid behind a wall the map did not have yet).
    Each reopening needs the belief to change, and a slot is searched as one class at most
    ``max_rejections`` times: no loop between rejection and search, no transition on elapsed time.

    Args:
      objects: the belief's slots after the transition (``N`` slots, ``L`` classes).
      before: the slots before it (a rejection is the status change to ``REJECTED``).
      rejections: ``[N, L]`` int32 so far.
      label: ``[]`` int32 class of the behaviour active before the transition (``-1``: none).
      thresholds: ``TransitionThresholds``.
      max_rejections: static, >= 1.

    Returns:
      ``(objects, rejections)``.
    """
    num_classes = objects.class_probs.shape[-1]
    now = (objects.status == REJECTED) & (before.status != REJECTED)
    mark = now[:, None] & (jnp.arange(num_classes) == label)[None, :] & (label >= 0)
    rejections = rejections + mark.astype(rejections.dtype)
    best = jnp.argmax(objects.class_probs, axis=-1)
    p_best = jnp.max(objects.class_probs, axis=-1)
    count = jnp.take_along_axis(rejections, best[:, None], -1)[:, 0]
    needed = jnp.where(count == 0, thresholds.search_prob, thresholds.behavior_prob)
    again = ((objects.status == REJECTED) & ~now & objects.active & (best != OTHER) & (count < max_rejections)
             & (p_best > needed))
    return objects.replace(status=jnp.where(again, TO_INSPECT, objects.status)), rejections


def traversal_allowed(coverage, has_target, target_dist, flags: MethodFlags) -> chex.Array:
    """``[]`` bool: the stair traversal rule of ``flags`` (``MethodFlags``) holds on this floor.

    Args:
      coverage: ``[]`` camera coverage of the floor's known free space (0..1).
      has_target: ``[]`` bool, a coverage target is left on the floor.
      target_dist: ``[]`` m, geodesic distance to the nearest one (inf: none reachable).
    The oracle knows the building: it may always traverse.
    """
    return ((coverage >= flags.traverse_coverage) | ~has_target | (target_dist > flags.traverse_frontier)
            | flags.oracle)


def init_episode(world, key, flags: MethodFlags, config: EpisodeConfig) -> EpisodeState:
    """The episode's initial state. Consumes ``key``."""
    k_sim, k_ep = jax.random.split(key)
    s = sim.reset(world, k_sim, config=config.sim)
    b0 = bel.init_belief(config.num_slots, s.odom_pose)
    b = jax.tree.map(lambda a, c: jnp.where(flags.oracle, a, c), _oracle_belief(world, b0, config.num_slots), b0)
    f, h, w = world.occupancy.shape
    blank = mapping.MapState(log_odds=jnp.zeros((f, h, w)), coverage=jnp.zeros((f, h, w), bool),
                             resolution=jnp.broadcast_to(world.resolution, (f,)),
                             origin=jnp.broadcast_to(world.origin, (f, 2)))
    truth = jnp.where(world.occupancy == 1, mapping.L_MAX, mapping.L_MIN)
    maps = blank.replace(log_odds=jnp.where(flags.oracle, truth, blank.log_odds))
    o = world.obj_pos.shape[0]
    metrics = Metrics(inspected=jnp.zeros(o, bool), inspect_time=jnp.full(o, jnp.inf), inspect_path=jnp.full(o, jnp.inf),
                      false_inspections=jnp.zeros((), jnp.int32), closest=jnp.full(o, CLOSEST_CAP),
                      path_length=jnp.zeros(()), failed=jnp.zeros((), bool))
    return EpisodeState(sim=s, belief=b, maps=maps, node=jnp.int32(0), target=jnp.int32(gr.NO_TARGET),
                        at_goal_time=jnp.zeros(()), goal_reachable=jnp.ones((), bool), coverage_goal=jnp.full(2, jnp.nan),
                        goal_best=jnp.full((), jnp.inf), goal_stall=jnp.zeros((), jnp.int32),
                        target_goal=jnp.full(2, jnp.nan), target_best=jnp.full((), jnp.inf),
                        target_stall=jnp.zeros((), jnp.int32), visited=jnp.zeros(world.occupancy.shape, bool), floor_at_start=jnp.int32(0),
                        rejections=jnp.zeros(b.objects.class_probs.shape, jnp.int32), metrics=metrics, key=k_ep)


def _truth_check(world, metrics: Metrics, objects: bel.ObjectBelief, slot, label, floor, fire, time, tol, near=True,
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


def drift_growth(objects: bel.ObjectBelief, robot_pose: chex.Array, d_odom_cov: chex.Array) -> bel.ObjectBelief:
    """Object covariances grown by the odometry drift of one decision.

    Objects are believed in the odometry frame, which drifts from the world: what was seen long
    ago is known less precisely now, relative to where the robot now believes it is. Over the
    decision the odometry's position variance grew by ``q_xy`` (the mean of the planar diagonal
    of ``d_odom_cov [4, 4]``, the growth of the robot's pose covariance) and its heading variance
    by ``q_yaw``; a heading error turns everything the robot believes about its surroundings
    about the robot, so an object at planar distance ``d`` from ``robot_pose [4]`` moves by ``d``
    times it. Active slots' planar covariances grow by ``(q_xy + d^2 q_yaw) I2`` and their yaw
    variances by ``q_yaw`` (isotropic additions, so covariances stay SPD; the height is not
    affected), so that old estimates get re-observed (e.g. a staircase before its climb) instead
    of trusted. Without the distance term a staircase was believed to 3 cm while 0.4 m off, and
    the climb from it failed.
    """
    q_xy = jnp.maximum(0.0, 0.5 * (d_odom_cov[0, 0] + d_odom_cov[1, 1]))
    q_yaw = jnp.maximum(0.0, d_odom_cov[3, 3])
    d2 = jnp.sum((objects.mean[:, :2] - robot_pose[None, :2]) ** 2, axis=-1)  # [N]
    grow = (objects.active * (q_xy + d2 * q_yaw))[:, None, None] * jnp.diag(jnp.array([1.0, 1.0, 0.0]))[None]
    return objects.replace(cov=objects.cov + grow, yaw_var=objects.yaw_var + jnp.where(objects.active, q_yaw, 0.0))


def _check_episode_inputs(world, flags, params, belief_params, thresholds, config) -> None:
    where = "episode.run_episode"
    if not isinstance(config, EpisodeConfig):
        raise TypeError(f"{where}: config must be an EpisodeConfig, got {type(config).__name__}")
    try:
        config.validate()
    except ValueError as err:
        raise ValueError(f"{where}: config: {err}") from None
    if not isinstance(flags, MethodFlags):
        raise TypeError(f"{where}: flags must be MethodFlags (method_flags(name)), got {type(flags).__name__}")
    if np.ndim(getattr(world, "occupancy", None)) != 3:
        raise ValueError(f"{where}: world must be one World with occupancy [F, H, W] (vmap for a batch), got "
                         f"occupancy of shape {np.shape(getattr(world, 'occupancy', None))}")
    for name, p in (("params", params), ("belief_params", belief_params)):
        if p is not None:
            checks.sensor_params(f"{where}: {name}", p)
    if thresholds is not None and not checks.is_traced(thresholds):
        try:
            thresholds.validate()
        except ValueError as err:
            raise ValueError(f"{where}: thresholds: {err}") from None


def run_episode(world, key, flags: MethodFlags, *, params: SensorParams | None = None,
                belief_params: SensorParams | None = None, thresholds: TransitionThresholds | None = None,
                config: EpisodeConfig = EpisodeConfig()):
    """Runs one episode (Algorithm 1) and returns ``(final EpisodeState, Trace)``. Consumes ``key``.

    Args:
      world: a ``World`` (one element of a vmapped batch).
      key: PRNG key of the episode (simulator noise, planner primitives and samples).
      flags: ``method_flags(name)`` (traced, so methods share one compilation).
      params: the true sensor model of the simulated detector (and, by default, the robot's model).
      belief_params: the sensor model the robot believes in (belief updates, planner, camera
        coverage), e.g. one fitted by ``calibrate``; default ``params``.
      thresholds: the belief-set thresholds (default Table I).
      config: static episode settings.

    Equivalent to ``init_episode`` followed by ``config.num_decisions`` calls of ``decide`` (a
    ``lax.scan``); call those two directly to run an episode in chunks (e.g. to report progress).

    Raises:
      ValueError / TypeError (at trace time, naming the argument): an invalid ``config``
      (``EpisodeConfig.validate``), a ``world`` that is not one World (``occupancy [F, H, W]``; vmap
      over a stacked World for a batch), ``flags`` not ``MethodFlags``, or concrete sensor models or
      thresholds out of range.
    """
    _check_episode_inputs(world, flags, params, belief_params, thresholds, config)
    state = init_episode(world, key, flags, config)
    step = functools.partial(decide, world, flags=flags, params=params, belief_params=belief_params,
                             thresholds=thresholds, config=config)
    return jax.lax.scan(lambda s, _: step(s), state, None, length=config.num_decisions)


def decide(world, state: EpisodeState, *, flags: MethodFlags, params: SensorParams | None = None,
           belief_params: SensorParams | None = None, thresholds: TransitionThresholds | None = None,
           config: EpisodeConfig = EpisodeConfig()):
    """One decision period of Algorithm 1: transition, plan, then ``config.decision_steps`` simulator steps.

    Returns ``(next EpisodeState, Trace record of this decision)`` (the record's fields without the
    leading ``[D]`` axis). Arguments as in ``run_episode``.

    Traced with float32 matrix products at full precision (``jax.default_matmul_precision
    ("highest")``): on GPUs XLA's default may use TF32 (10-bit mantissa), too coarse for the 3x3
    covariance algebra of the belief and the physics; the products here are tiny, so it costs
    nothing measurable.
    """
    with jax.default_matmul_precision("highest"):
        return _decide(world, state, flags=flags, params=params, belief_params=belief_params,
                       thresholds=thresholds, config=config)


def _decide(world, state: EpisodeState, *, flags: MethodFlags, params: SensorParams | None,
            belief_params: SensorParams | None, thresholds: TransitionThresholds | None, config: EpisodeConfig):
    params = SensorParams.default() if params is None else params
    belief_params = params if belief_params is None else belief_params
    thresholds = TransitionThresholds.default() if thresholds is None else thresholds
    graph = build_graph(config.behavior)
    cfg = config
    fh = world.floor_height
    interest = interest_mask(world)
    cams = belief_params
    lidar_samples = int(np.ceil(cfg.sim.lidar_range / (cfg.cell_size / 2))) + 1  # every cell a ray crosses
    cov_samples = int(np.ceil(cfg.coverage_range / (cfg.cell_size / 2))) + 1
    idx = {name: i for i, name in enumerate(NODES)}
    semantic_label = jnp.array([-1, -1, -1, -1, FIRE_EXTINGUISHER, DOOR, -1])

    key, k_plan, k_pol = jax.random.split(state.key, 3)
    pose = state.belief.robot.mean
    floor = jnp.clip(_floor(pose, fh), 0, world.occupancy.shape[0] - 1)
    fmap = _floor_map(state.maps, floor)
    grid = mapping.occupancy_grid(fmap)
    cell0 = world_to_cell(grid, pose[:2])
    cell = jnp.clip(cell0, 0, jnp.array(grid.data.shape) - 1)
    h, w = grid.data.shape
    rr, cc = jnp.meshgrid(jnp.arange(h), jnp.arange(w), indexing="ij")
    # The robot may stand in the inflated margin of a wall (contacts let it closer than the
    # planner's clearance): free cells right around it stay passable so that it can leave.
    escape = (jnp.maximum(jnp.abs(rr - cell[0]), jnp.abs(cc - cell[1])) <= cfg.escape_cells) & (
        grid.data != OCCUPIED)
    escape = escape.at[cell[0], cell[1]].set(True)
    passable = nav.traversable(grid, clearance=cfg.clearance, radius_cells=cfg.clearance_cells) | (
        escape & (grid.data == FREE))
    passable = passable.at[cell[0], cell[1]].set(True)
    # Coverage targets: the informative frontier of the occupancy map and the free space the
    # cameras have not yet seen (objects hang on walls the LIDAR mapped from afar).
    uncovered = (grid.data == FREE) & ~fmap.coverage
    k = 2 * cfg.uncovered_window + 1
    n_unc = jax.lax.reduce_window(uncovered.astype(jnp.int32), 0, jax.lax.add, (k, k), (1, 1), "SAME")
    explore = mapping.informative_frontier(grid, min_cells=cfg.frontier_min_cells)
    unseen = uncovered & (n_unc >= cfg.uncovered_min_cells)
    # Targets right around the robot, or where it has been, are not worth driving to.
    visited, excluded = coverage_exclusion(state.visited[floor], cell0, grid.resolution,
                                           min_dist=cfg.frontier_min_dist, visit_radius=cfg.visit_radius)
    # Exploration first (the LIDAR maps rooms through their doorways from the corridor), then the
    # space the cameras have not seen; both goals come from one distance field from the robot.
    from_robot = nav.distance_field(passable, (rr == cell[0]) & (cc == cell[1]), max_iters=cfg.nav_iters)
    g_explore, has_explore = nav.frontier_goal(grid, pose, passable, explore & ~excluded, max_iters=cfg.nav_iters,
                                               reach_cells=cfg.frontier_reach_cells, from_robot=from_robot)
    g_unseen, has_unseen = nav.frontier_goal(grid, pose, passable, unseen & ~excluded, max_iters=cfg.nav_iters,
                                             reach_cells=cfg.frontier_reach_cells, from_robot=from_robot)
    f_goal = jnp.where(has_explore, g_explore, g_unseen)
    has_frontier = has_explore | has_unseen
    # Commitment: keep driving to the previous coverage goal while it is still a target and was
    # reachable, instead of switching whenever another target becomes marginally nearer.
    prev = state.coverage_goal
    d_prev = jnp.hypot((cc + 0.5) * grid.resolution + grid.origin[0] - prev[0],
                       (rr + 0.5) * grid.resolution + grid.origin[1] - prev[1])
    targets = jnp.where(has_explore, explore, unseen) & ~excluded
    kept = passable & nav.dilate(targets, cfg.frontier_reach_cells) & (d_prev <= 1.0)
    keep = (state.node == 0) & state.goal_reachable & jnp.any(kept) & jnp.isfinite(prev[0])
    f_goal = jnp.where(keep, kept, f_goal)
    # The oracle knows the floor plan and its objects: there is nothing to discover.
    covered_frac = mapping.coverage_fraction(fmap)
    # The stair traversal rule (MethodFlags): coverage reached, nothing left to cover, or the
    # nearest coverage target far away.
    approach = passable & nav.dilate((explore | unseen) & ~excluded, cfg.frontier_reach_cells)
    d_target = jnp.min(jnp.where(approach, from_robot, jnp.inf)) * grid.resolution
    covered = traversal_allowed(covered_frac, has_frontier, d_target, flags)
    o = state.belief.objects
    nav_strict = nav.traversable(grid, clearance=cfg.clearance, radius_cells=cfg.clearance_cells,
                                 unknown_is_free=True).at[cell[0], cell[1]].set(True)
    # Paths may start through the escape cells; goals (stand-offs) are chosen on the strict map,
    # where the robot's body fits.
    nav_passable = nav_strict | escape
    data = beh.DecisionData(grid=grid, passable=nav_strict, frontier_goal=f_goal, has_frontier=has_frontier,
                            search_velocity=jnp.zeros(3), search_feasible=jnp.zeros((), bool),
                            search_gain=jnp.zeros(()), goal_reachable=state.goal_reachable,
                            at_goal_time=state.at_goal_time, floor_at_start=state.floor_at_start,
                            climbing=state.sim.climbing, floor_z=floor * fh)
    ctx = gr.Context(objects=o, robot_pose=pose, floor=floor, floor_covered=covered,
                     behavior_done=jnp.zeros((), bool), thresholds=thresholds, extra=_Extra(data, flags))
    done_now = gr.done(graph, state.node, state.target, ctx)
    ctx = ctx._replace(behavior_done=done_now)
    node, target, objects = gr.transition(graph, state.node, state.target, ctx)
    # REJECTED is a verdict on one class at one time: a slot given up as a staircase had stayed
    # rejected once it was an extinguisher, and real extinguishers given up while they hid behind
    # unmapped walls stayed rejected once seen well (8 of 50 missed objects on 20 offices).
    objects, rejections = reopen_rejected(objects, o, state.rejections, jnp.asarray(_NODE_LABEL)[state.node], thresholds,
                                          cfg.max_rejections)

    # Inspection outcomes (truth), then the coverage baseline's "inspected on the way".
    label_old = semantic_label[state.node]
    finished = (label_old >= 0) & done_now & (node == idx["coverage"])
    # The reading is of a real object only if the robot actually stands near it.
    true_now = sim.true_pose(state.sim)
    near = jnp.linalg.norm(world.obj_pos[:, :2] - true_now[:2], axis=-1) <= (
        max(cfg.behavior.standoff_fe, cfg.behavior.standoff_door) + 1.0)
    frame = (pose, true_now)
    metrics = _truth_check(world, state.metrics, o, state.target, label_old, floor, finished, state.sim.time,
                           cfg.inspect_tolerance, near=near, frame=frame)
    for label in (FIRE_EXTINGUISHER, DOOR, STAIRS):
        sets = bel.belief_sets(objects, pose, label, thresholds)
        passing = sets.behavior & (objects.status == 0) & (objects.floor == floor) & flags.on_the_way

        def check(m, i, passing=passing, label=label):
            return _truth_check(world, m, objects, i, label, floor, passing[i], state.sim.time,
                                cfg.inspect_tolerance, frame=frame), None

        metrics, _ = jax.lax.scan(check, metrics, jnp.arange(objects.mean.shape[0]))
        objects = objects.replace(status=jnp.where(passing, INSPECTED, objects.status))

    changed = node != state.node
    at_goal_time = jnp.where(changed, 0.0, state.at_goal_time)
    floor_at_start = jnp.where(changed, floor, state.floor_at_start)
    belief = state.belief.replace(objects=objects)

    # Branch and bound on the target of a search node whose class and position are not yet certain
    # (the only plans the search behaviours follow; a certain target is walked to its stand-off).
    # Under vmap only the episodes that need a plan are planned (``bnb.search_where``): a select
    # would run the planner for every episode of a batch at every decision.
    t = jnp.maximum(target, 0)
    label_new = jnp.asarray(_NODE_LABEL)[node]
    searching = jnp.isin(node, jnp.array([idx[n] for n in _SEARCH_NODE.values()]))
    certain = beh.target_certain(objects, t, jnp.maximum(label_new, 0), thresholds)
    need = flags.search & searching & (target >= 0) & ~certain
    res = bnb.search_where(need, objects.mean[t], objects.cov[t], objects.class_probs[t], pose, grid, belief_params,
                           cfg.planner, k_plan, fraction=cfg.search_fraction)
    k_prim, _ = jax.random.split(k_plan)
    prims = bnb.motion_primitives(k_prim, cfg.planner)
    prior_j = (cfg.planner.w_pose * entropy.gaussian_entropy(objects.cov[t])
               + cfg.planner.w_class * entropy.categorical_entropy(objects.class_probs[t]))
    data = data._replace(at_goal_time=at_goal_time, floor_at_start=floor_at_start,
                         search_velocity=jnp.where(res.feasible, prims[jnp.clip(res.indices[0], 0, prims.shape[0] - 1)], 0.0),
                         search_feasible=res.feasible, search_gain=jnp.where(res.feasible, prior_j - res.value, 0.0))
    ctx = ctx._replace(objects=objects, extra=_Extra(data, flags))
    plan = gr.policy(graph, node, target, ctx, k_pol)
    field = nav.distance_field(nav_passable, plan.goal, max_iters=cfg.nav_iters)
    goal_reachable = (plan.mode != beh.NAVIGATE) | jnp.isfinite(field[cell[0], cell[1]])
    # Inspection: the hold timer runs while the robot stands at its stand-off facing the object.
    standing = jnp.zeros((), bool)
    for label, name in ((FIRE_EXTINGUISHER, "inspect_fe"), (DOOR, "inspect_door")):
        standoff = cfg.behavior.standoff_fe if label == FIRE_EXTINGUISHER else cfg.behavior.standoff_door
        standing = standing | ((node == idx[name]) & beh.at_standoff(ctx._replace(objects=objects), target,
                                                                     standoff, cfg.behavior))
    at_goal_time = jnp.where(standing, at_goal_time + cfg.planner.dt, at_goal_time)

    def inner(carry, i, sense_step: bool):
        s, b, maps, m = carry
        p = b.robot.mean
        follow = nav.follow(field, nav_passable, grid, p, lookahead_cells=cfg.lookahead_cells,
                            max_forward=cfg.sim.max_forward_speed, max_lateral=cfg.sim.max_lateral_speed,
                            max_yaw_rate=cfg.sim.max_yaw_rate,
                            goal_yaw=jnp.where(jnp.isnan(plan.goal_yaw), 0.0, plan.goal_yaw),
                            dt=cfg.sim.control_dt, turn_threshold=cfg.turn_in_place)
        approach = beh.approach_velocity(p, plan.point, plan.goal_yaw, cfg.sim, cfg.behavior)
        velocity = jnp.where(plan.mode == beh.NAVIGATE, follow,
                             jnp.where(plan.mode == beh.VELOCITY, plan.velocity,
                                       jnp.where(plan.mode == beh.APPROACH, approach, 0.0)))
        control = sim.Control(velocity=velocity, climb=(plan.mode == beh.CLIMB) & (i == 0),
                              stair=jnp.int32(-1))
        true_before = sim.true_pose(s)
        s, sensor = sim.step(world, s, control, params=params, config=cfg.sim,
                             odom_noise_scale=jnp.where(flags.oracle, 0.0, 1.0), sense=sense_step)
        # Objects are believed in the odometry frame and are moved to the present by drift_growth at
        # the end of every decision, so what a detection's robot-pose uncertainty adds (belief.update's
        # R + J P J^T) is the odometry's drift since the decision started, not since the episode
        # started: that one double-counts the drift, reaches square metres after a few hundred
        # seconds, and then no staircase got known to the 0.1 m its climb needs (robots stood up
        # to 150 s at a staircase's viewpoint).
        drift = jnp.diag(jnp.maximum(jnp.diag(sensor.odom_cov - state.sim.odom_cov), 0.0))
        b = b.replace(robot=bel.RobotBelief(mean=sensor.odom_pose, cov=drift))
        if sense_step:
            dets = sensor.detections
            dets = dets.replace(mask=dets.mask & ~(flags.oracle & (dets.object_id < 0)))
            f_now = jnp.clip(_floor(sensor.odom_pose, fh), 0, world.occupancy.shape[0] - 1)
            fm = _floor_map(maps, f_now)
            b_new = bel.update(b, dets, belief_params, mapping.occupancy_grid(fm), association=cfg.association,
                               floor_height=fh, recycle_prob=cfg.recycle_prob)
            # Only a camera frame actually taken is evidence, missed detections included (no frame
            # between sensing steps, none while climbing); the oracle's belief does not change.
            take = sensor.sensed & ~sensor.climbing & ~sensor.failed & ~flags.oracle
            b = jax.tree.map(lambda old, new: jnp.where(take, new, old), b, b_new)
            scan = mapping.LidarScan(pose=sensor.odom_pose, angles=sensor.lidar_angles, ranges=sensor.lidar_ranges,
                                     hit=sensor.lidar_hit)
            fm_new = mapping.update_occupancy(fm, scan, max_range=cfg.sim.lidar_range, num_samples=lidar_samples)
            fm_new = mapping.update_coverage(fm_new, sensor.odom_pose, cams, coverage_range=cfg.coverage_range,
                                             num_rays_per_camera=cfg.coverage_rays, num_samples=cov_samples)
            fm_new = jax.tree.map(lambda a, c: jnp.where(sensor.sensed, a, c), fm_new, fm)
            # The oracle's occupancy map is the floor plan itself, not what its LIDAR makes of it:
            # beams grazing a wall corner mark the free cell beyond it occupied (half a cell past
            # the hit), and such phantom cells closed a 1 m corridor behind an oracle on a real
            # floor plan, which then had no path to any object for the rest of the episode.
            fm_new = fm_new.replace(log_odds=jnp.where(flags.oracle, fm.log_odds, fm_new.log_odds))
            maps = _set_floor_map(maps, f_now, fm_new)
        true_after = sensor.true_pose
        step_len = jnp.where(sensor.climbing, 0.0, jnp.linalg.norm(true_after[:2] - true_before[:2]))
        f_true = _floor(true_after, fh)
        dist = jnp.linalg.norm(world.obj_pos[:, :2] - true_after[:2], axis=-1)
        dist = jnp.where((world.obj_floor == f_true) & interest, dist, jnp.inf)
        m = m._replace(path_length=m.path_length + step_len, closest=jnp.minimum(m.closest, dist),
                       failed=m.failed | sensor.failed)
        return s, b, maps, m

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
    s, b, maps, metrics = carry
    # One object seen twice (a detection outside its slot's gate opened another): keep one slot.
    fresh = b.objects.num_detections != state.belief.objects.num_detections
    merged, into = bel.merge_duplicates(b.objects, fresh, cfg.merge_radius, cfg.merge_prob)
    b = b.replace(objects=merged)
    target = jnp.where(target >= 0, into[jnp.maximum(target, 0)], target)
    # A slot freed (merged) or taken over by a new detection (recycled) is a new object.
    renewed = ~b.objects.active | (b.objects.num_detections < belief.objects.num_detections)
    rejections = jnp.where(renewed[:, None], 0, rejections)
    b = b.replace(objects=drift_growth(b.objects, b.robot.mean, s.odom_cov - state.sim.odom_cov))
    # A traversal ended in this decision: the end the robot arrived at is traversed too.
    arrived = jnp.sum(s.climbs) > jnp.sum(state.sim.climbs)
    f_arr = jnp.clip(_floor(b.robot.mean, fh), 0, world.occupancy.shape[0] - 1)
    marked = mark_arrival(b.objects, b.robot.mean, f_arr, cfg.arrival_radius, fh)
    b = b.replace(objects=jax.tree.map(lambda new, old: jnp.where(arrived, new, old), marked, b.objects))
    # Staircases climbed count as inspected (the simulator knows which one).
    climbed = (s.climbs > 0) & ~metrics.inspected
    metrics = metrics._replace(inspected=metrics.inspected | (s.climbs > 0),
                               inspect_time=jnp.where(climbed, s.time, metrics.inspect_time),
                               inspect_path=jnp.where(climbed, metrics.path_length, metrics.inspect_path))
    goal_xy = jnp.where((plan.mode == beh.NAVIGATE) & jnp.any(plan.goal), beh.mask_centre(grid, plan.goal), jnp.nan)
    # No progress to the coverage goal: in this decision the robot neither moved nor turned (caught
    # on a corner), or in stuck_decisions decisions it got no nearer (rocking against a wall its
    # map lacks). The goal and the targets it served join the visited cells (dropped).
    navigating = (node == 0) & (plan.mode == beh.NAVIGATE) & ~s.climbing & (f_arr == floor)
    caught = navigating & no_motion(pose, b.robot.mean, cfg.stuck_move, cfg.stuck_turn)
    end_cell = jnp.clip(world_to_cell(grid, b.robot.mean[:2]), 0, jnp.array(grid.data.shape) - 1)
    goal_best, goal_stall, stalled = goal_progress(
        field, cell, end_cell, goal_xy, state.coverage_goal, state.goal_best, state.goal_stall, navigating,
        progress_cells=cfg.stuck_progress / grid.resolution, stall_decisions=cfg.stuck_decisions)
    visited = drop_blocked_goal(visited, plan.goal, caught | stalled, cfg.frontier_reach_cells)
    # The same for a semantic behaviour's goal (stand-off, viewpoint): no progress in
    # stuck_target_decisions decisions makes it unreachable, and the graph gives the target up.
    to_target = (node != 0) & (plan.mode == beh.NAVIGATE) & ~s.climbing & (f_arr == floor)
    target_best, target_stall, target_stuck = goal_progress(
        field, cell, end_cell, goal_xy, state.target_goal, state.target_best, state.target_stall, to_target,
        progress_cells=cfg.stuck_progress / grid.resolution, stall_decisions=cfg.stuck_target_decisions)
    goal_reachable = goal_reachable & ~target_stuck
    new = EpisodeState(sim=s, belief=b, maps=maps, node=node, target=target, at_goal_time=at_goal_time,
                       goal_reachable=goal_reachable, coverage_goal=jnp.where(node == 0, goal_xy, jnp.nan),
                       goal_best=goal_best, goal_stall=goal_stall,
                       target_goal=jnp.where(to_target, goal_xy, jnp.nan), target_best=target_best,
                       target_stall=target_stall,
                       visited=state.visited.at[floor].set(visited),
                       floor_at_start=floor_at_start, rejections=rejections, metrics=metrics, key=key)
    rec = Trace(time=s.time, pose=sim.true_pose(s), node=node, target=target, mode=plan.mode, goal=goal_xy, odom_pose=b.robot.mean,
                inspected=jnp.sum(metrics.inspected & interest).astype(jnp.int32),
                closest_sum=jnp.sum(jnp.where(interest, jnp.minimum(metrics.closest, CLOSEST_CAP), 0.0)),
                path_length=metrics.path_length, false_inspections=metrics.false_inspections,
                failed=metrics.failed, covered=covered_frac.astype(jnp.float32))
    return new, rec


class _Extra(NamedTuple):
    """``Context.extra`` of this episode: the behaviours' data plus the method flags for the edges."""

    data: beh.DecisionData
    flags: MethodFlags

    def __getattr__(self, name):  # behaviours read DecisionData fields directly
        return getattr(self.data, name)


__all__ = ["METHODS", "MethodFlags", "method_flags", "TRAVERSE_COVERAGE", "TRAVERSE_FRONTIER", "traversal_allowed", "EpisodeConfig", "config_for", "NODES", "build_graph", "Metrics",
           "EpisodeState", "Trace", "interest_mask", "init_episode", "run_episode", "decide", "mark_arrival",
           "drift_growth", "reopen_rejected", "coverage_exclusion", "drop_blocked_goal", "no_motion", "goal_progress",
           "CLOSEST_CAP"]
