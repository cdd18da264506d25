"""Geometric coverage (paper section IV-B): the start behaviour, its targets, and the state it keeps.

Coverage drives to the nearest coverage target: the informative frontier of the robot's occupancy
map (``mapping.informative_frontier``) or, once no frontier is left or when it is nearer by more
than ``unseen_penalty`` (``EpisodeParams``; default inf: frontiers first), free space its cameras
have not yet covered, leaving out targets within ``frontier_min_dist`` of the robot and, for good,
those within ``visit_radius`` of a pose it decided at (``coverage_exclusion``), and dropping a goal
it makes no progress to (``no_motion``, ``goal_progress``, ``drop_blocked_goal``). It keeps driving
to its previous goal while that is still a target and was reachable (commitment), instead of
switching whenever another target becomes marginally nearer.

Passes. When the robot knows of no coverage target anywhere (none on its floor, or none it can reach
with the squeeze clearance, and no other floor open, or its floor covered and no staircase of it
certain) and the building has had fewer than
``coverage_passes`` passes (``EpisodeParams``; default inf: no limit; 1: one pass, then the robot
stands), coverage starts another pass of the whole building: the robot forgets which free cells its
cameras covered (``next_pass`` clears them on every floor at the end of the decision) and where it
has been, and every floor opens again. It tours the building once more with the map it has, and
objects its belief lost (a slot recycled or merged away) or gave up (``REJECTED``;
``agent.reopen_rejected``) are seen again on the way; the stair transfer (``sb2g_graph``) takes it
to the other floors once its own is done. After a pass every floor counts as covered for the stair
traversal rule (``CoverageInputs.passes``).

The behaviour owns its state (``CoverageMemory``: the goal it drove to, the progress made to it,
the visited cells per floor, which floors still had a target when the robot last stood there, and
the decisions left in a squeeze: planning with less clearance once the robot's map seals it in, and
those left after a wedge: escape cells that keep off the walls once the body stuck in a gap) and
prepares, at every decision whatever node is active, its inputs (``CoverageInputs``: the goal
cells, whether any target is left, the floor's camera coverage and the distance to the nearest
target), which the episode's stair traversal rule reads too.
"""

from __future__ import annotations

from typing import NamedTuple

import chex
import jax
import jax.numpy as jnp

from sb2g_jax import mapping
from sb2g_jax.belief_sets import certain
from sb2g_jax.config import REJECTED, STAIRS
from sb2g_jax import navigation as nav
from sb2g_jax.behaviors import IDLE, NAVIGATE, AgentView, MemoryShape, Outcome, plan_of
from sb2g_jax.graph import Behavior, Context, Memory
from sb2g_jax.grid import FREE
from sb2g_jax.observation import wrap_angle

NAME = "coverage"


class CoverageMemory(NamedTuple):
    """What coverage keeps from one decision to the next."""

    goal: chex.Array  # [2] xy of its goal at the last decision (nan: it did not drive to one)
    best: chex.Array  # [] cells: nearest geodesic distance to that goal reached so far (goal_progress)
    stall: chex.Array  # [] int32 decisions in a row without getting nearer to it (goal_progress)
    visited: chex.Array  # [F, H, W] bool cells within visit_radius of where the robot decided
    open_floors: chex.Array  # [F] bool the floor had a coverage target at the robot's last decision there (True: not yet stood on)
    squeeze: chex.Array  # [] int32 decisions left that plan with the squeeze clearance (agent.view)
    passes: chex.Array  # [] int32 passes of the building finished that another pass followed
    wedge: chex.Array  # [] int32 decisions left whose escape cells keep off the walls (agent.view's wedged)


class CoverageInputs(NamedTuple):
    """What coverage prepares at every decision (``Context.inputs["coverage"]``)."""

    goal: chex.Array  # [H, W] bool approach cells of the chosen target
    has_target: chex.Array  # [] bool a coverage target is left on the floor
    covered_fraction: chex.Array  # [] camera coverage of the floor's known free space (0..1)
    target_dist: chex.Array  # [] m geodesic distance to the nearest target (inf: none reachable)
    passes: chex.Array  # [] int32 building passes finished that another followed (>= 1: every floor covered)
    next_pass: chex.Array  # [] bool nothing is left anywhere and another pass starts (``next_pass``)
    explore_dist: chex.Array = float("inf")  # [] m geodesic distance to the exploration frontier's goal (inf: none reachable)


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


def open_elsewhere(open_floors: chex.Array, floor) -> chex.Array:
    """``[]`` bool: a floor other than ``floor`` still had a coverage target when the robot last
    stood there (``open_floors [F]``, ``CoverageMemory.open_floors``)."""
    return jnp.any(open_floors & (jnp.arange(open_floors.shape[0]) != floor))


def init_memory(shape: MemoryShape) -> CoverageMemory:
    return CoverageMemory(goal=jnp.full(2, jnp.nan), best=jnp.full((), jnp.inf), stall=jnp.zeros((), jnp.int32),
                          visited=jnp.zeros((shape.num_floors, shape.height, shape.width), bool),
                          open_floors=jnp.ones(shape.num_floors, bool), squeeze=jnp.zeros((), jnp.int32),
                          passes=jnp.zeros((), jnp.int32), wedge=jnp.zeros((), jnp.int32))


def prepare(memory: CoverageMemory, ctx: Context[AgentView], config) -> tuple[CoverageMemory, CoverageInputs]:
    """This decision's coverage targets and goal (``config``: the ``EpisodeConfig``'s coverage fields)."""
    cfg = config
    v = ctx.extra
    grid, cell, pose, floor = v.grid, v.cell, ctx.robot_pose, ctx.floor
    h, w = grid.data.shape
    rr, cc = jnp.meshgrid(jnp.arange(h), jnp.arange(w), indexing="ij")
    # Coverage targets: the informative frontier of the occupancy map and the free space the
    # cameras have not yet seen (objects hang on walls the LIDAR mapped from afar).
    uncovered = (grid.data == FREE) & ~v.fmap.coverage
    k = 2 * cfg.uncovered_window + 1
    n_unc = jax.lax.reduce_window(uncovered.astype(jnp.int32), 0, jax.lax.add, (k, k), (1, 1), "SAME")
    explore = mapping.informative_frontier(grid, min_cells=cfg.frontier_min_cells)
    unseen = uncovered & (n_unc >= cfg.uncovered_min_cells)
    # Targets right around the robot, or where it has been, are not worth driving to.
    visited, excluded = coverage_exclusion(memory.visited[floor], v.cell0, grid.resolution,
                                           min_dist=cfg.frontier_min_dist, visit_radius=cfg.visit_radius)
    # Exploration first (the LIDAR maps rooms through their doorways from the corridor), then the
    # space the cameras have not seen; both goals come from one distance field from the robot.
    passable = v.known_passable
    from_robot = (nav.distance_field(passable, (rr == cell[0]) & (cc == cell[1]), max_iters=cfg.nav_iters)
                  if v.from_robot is None else v.from_robot)  # (agent.view computes it on known_passable)
    g_explore, has_explore = nav.frontier_goal(grid, pose, passable, explore & ~excluded, max_iters=cfg.nav_iters,
                                               reach_cells=cfg.frontier_reach_cells, from_robot=from_robot)
    g_unseen, has_unseen = nav.frontier_goal(grid, pose, passable, unseen & ~excluded, max_iters=cfg.nav_iters,
                                             reach_cells=cfg.frontier_reach_cells, from_robot=from_robot)
    # The nearest frontier first, unless camera-unseen space is nearer by more than unseen_penalty
    # (the default inf: every frontier first, then the unseen space).
    d_explore = jnp.min(jnp.where(g_explore, from_robot, jnp.inf)) * grid.resolution
    d_unseen = jnp.min(jnp.where(g_unseen, from_robot, jnp.inf)) * grid.resolution
    use_explore = has_explore & ~(has_unseen & (d_unseen + cfg.unseen_penalty < d_explore))
    f_goal = jnp.where(use_explore, g_explore, g_unseen)
    has_frontier = has_explore | has_unseen
    # Commitment: keep driving to the previous goal (set only while coverage was active) while it
    # is still a target and was reachable.
    prev = memory.goal
    d_prev = jnp.hypot((cc + 0.5) * grid.resolution + grid.origin[0] - prev[0],
                       (rr + 0.5) * grid.resolution + grid.origin[1] - prev[1])
    targets = jnp.where(use_explore, explore, unseen) & ~excluded
    kept = passable & nav.dilate(targets, cfg.frontier_reach_cells) & (d_prev <= 1.0)
    keep = v.goal_reachable & jnp.any(kept) & jnp.isfinite(prev[0])
    f_goal = jnp.where(keep, kept, f_goal)
    approach = passable & nav.dilate((explore | unseen) & ~excluded, cfg.frontier_reach_cells)
    d_target = jnp.min(jnp.where(approach, from_robot, jnp.inf)) * grid.resolution
    # A floor is open until the robot decides there with no target left (mid-climb the floor
    # under the robot is neither: its map is not the one the climb leads to).
    open_floors = memory.open_floors.at[floor].set(jnp.where(v.climbing, memory.open_floors[floor], has_frontier))
    # Sealed in: targets are left on the floor but none is reachable with the body's clearance.
    # The robot's map over-states walls (a LIDAR return marks its whole cell; returns grazing a
    # corner mark the free cell beyond it), which narrows doorways it walked through until no path
    # leads back: plan with the squeeze clearance for the next squeeze_decisions decisions.
    left = jnp.any((explore | unseen) & ~excluded)
    sealed = ~has_frontier & left & ~v.climbing
    squeeze = jnp.where(memory.squeeze > 0, memory.squeeze - 1, jnp.where(sealed, cfg.squeeze_decisions, 0))
    # Nothing left anywhere the robot knows of, or only targets it cannot reach even in a squeeze
    # (this decision's view had the squeeze clearance): another pass of the building while passes
    # are left. Free cells a map holds where no robot can go (seen through a window, beyond a
    # wall, LIDAR streaks outside the building) would otherwise keep it standing for good.
    unreachable_only = ~has_frontier & (~left | (memory.squeeze > 0))
    # Another floor open waits for the stairs, unless this floor is covered (the stair traversal
    # rule's share) and has no staircase the robot is certain of (B^STAIRS less the distance; not
    # given up): then it cannot leave, and standing there finds nothing where another pass may find
    # the staircase. (Before the floor is covered a robot sealed in waits for the squeeze instead.)
    o, th = ctx.objects, ctx.thresholds
    way_out = (jnp.zeros((), bool) if o is None else  # a hand-built context without objects
               jnp.any(o.active & (o.floor == floor) & (o.status != REJECTED) & certain(o, STAIRS, th)))
    covered = mapping.coverage_fraction(v.fmap)
    stranded = ~way_out & (covered >= v.flags.traverse_coverage)
    again = (unreachable_only & (~open_elsewhere(open_floors, floor) | stranded) & ~v.climbing
             & (memory.passes + 1 < cfg.coverage_passes))
    passes = memory.passes + again.astype(jnp.int32)
    squeeze = jnp.where(again, 0, squeeze)  # the new pass's targets lie where the body went
    inputs = CoverageInputs(goal=f_goal, has_target=has_frontier, covered_fraction=covered,
                            target_dist=d_target, passes=passes, next_pass=again,
                            explore_dist=jnp.where(has_explore, d_explore, jnp.inf))
    visited = memory.visited.at[floor].set(visited) & ~again
    open_floors = open_floors | again
    return memory._replace(visited=visited, open_floors=open_floors, squeeze=squeeze.astype(jnp.int32),
                           passes=passes), inputs


def next_pass(maps: mapping.MapState, again) -> mapping.MapState:
    """The robot's maps (leading floor axis) with the camera coverage of every floor forgotten
    where ``again`` (``[]`` bool: a new coverage pass starts; ``CoverageInputs.next_pass``)."""
    return maps.replace(coverage=maps.coverage & ~again)


def update(memory: CoverageMemory, ctx: Context[AgentView], target, out: Outcome, active, config) -> CoverageMemory:
    """No progress to the goal: in this decision the robot neither moved nor turned (caught on a
    corner), or in ``stuck_decisions`` decisions it got no nearer (rocking against a wall its map
    lacks). The goal and the targets it served join the visited cells (dropped)."""
    cfg = config
    del target
    navigating = active & (out.plan.mode == NAVIGATE) & out.on_floor
    caught = navigating & no_motion(out.start_pose, out.end_pose, cfg.stuck_move, cfg.stuck_turn)
    best, stall, stalled = goal_progress(
        out.field, out.cell, out.end_cell, out.goal_xy, memory.goal, memory.best, memory.stall, navigating,
        progress_cells=cfg.stuck_progress / ctx.extra.grid.resolution, stall_decisions=cfg.stuck_decisions)
    visited = drop_blocked_goal(memory.visited[ctx.floor], out.plan.goal, caught | stalled, cfg.frontier_reach_cells)
    return CoverageMemory(goal=jnp.where(active, out.goal_xy, jnp.nan), best=best, stall=stall,
                          visited=memory.visited.at[ctx.floor].set(visited), open_floors=memory.open_floors,
                          squeeze=memory.squeeze, passes=memory.passes, wedge=wedge_count(memory.wedge, out, cfg))


def wedge_count(wedge, out: Outcome, config) -> chex.Array:
    """``[]`` int32: decisions left whose escape cells keep off the walls (``agent.view``'s ``wedged``).

    Whatever behaviour was active: a decision that navigated on its floor towards a goal it had not
    reached (more than a cell to go) without moving or turning (``no_motion``) starts
    ``config.wedge_decisions`` of them; otherwise the count runs down. The robot's body did not fit
    where the path led: a gap its escape cells opened between two walls, narrower than the body.
    """
    cfg = config
    to_go = out.field[out.cell[0], out.cell[1]]
    wedged = ((out.plan.mode == NAVIGATE) & out.on_floor & (to_go > 1.0)
              & no_motion(out.start_pose, out.end_pose, cfg.stuck_move, cfg.stuck_turn))
    return jnp.where(wedged, cfg.wedge_decisions, jnp.maximum(wedge - 1, 0)).astype(jnp.int32)


def coverage(config) -> Behavior:
    """Geometric coverage: go to the chosen coverage target (stand when none is left).

    ``config``: the episode's ``EpisodeConfig`` (its coverage fields: windows, radii, stall rules).
    """
    def policy(ctx: Context[AgentView], target, key):
        del target, key
        inputs: CoverageInputs = ctx.inputs[NAME]
        return plan_of(inputs.goal.shape, jnp.where(inputs.has_target, NAVIGATE, IDLE), goal=inputs.goal)

    memory = Memory(init=init_memory, prepare=lambda m, ctx: prepare(m, ctx, config),
                    update=lambda m, ctx, t, out, active: update(m, ctx, t, out, active, config))
    return Behavior(name=NAME, policy=policy, done=lambda ctx, target: jnp.zeros((), bool), memory=memory)


__all__ = ["NAME", "CoverageMemory", "CoverageInputs", "init_memory", "open_elsewhere", "prepare", "next_pass", "update", "coverage",
           "coverage_exclusion", "drop_blocked_goal", "no_motion", "goal_progress", "wedge_count"]
