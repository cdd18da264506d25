"""The robot's side of Algorithm 1, stage by stage: what it sees, plans, commands and keeps track of.

Every stage is a pure function of one robot's state (``vmap`` for a batch) and is usable alone:

* ``view``: the robot's map of its floor at a decision (the grid, where it may go, its cell) as
  the ``behaviors.AgentView`` that edges and behaviours read.
* ``plan``: branch and bound on the active behaviour's target where the behaviour asks for it
  (``Behavior.wants_plan``), only for the robots of a batch that ask (``bnb.search_where``).
* ``command``: the simulator control that carries out a behaviour's plan at one control step.
* ``perceive``: a sensing step's belief and map updates (detections, LIDAR, camera coverage).
* ``track``: end-of-decision track management (duplicate slots merged, drift growth, the
  staircase end arrived at, rejection counts of renewed slots).
* ``monitor``: no geodesic progress to a semantic behaviour's goal makes it unreachable.
* ``reopen_rejected``, ``on_the_way``: belief-status rules of the transition.

None of these reads the world's true objects; the referee (``referee``) does.
"""

from __future__ import annotations

from typing import NamedTuple

import chex
import jax
import jax.numpy as jnp
import numpy as np

from sb2g_jax import behaviors as beh
from sb2g_jax.coverage import goal_progress
from sb2g_jax import belief as bel
from sb2g_jax import bnb, entropy, mapping, sim
from sb2g_jax import graph as gr
from sb2g_jax import navigation as nav
from sb2g_jax.config import DOOR, FIRE_EXTINGUISHER, INSPECTED, OTHER, REJECTED, STAIRS, TO_INSPECT, TransitionThresholds
from sb2g_jax.floors import floor_index
from sb2g_jax.grid import FREE, OCCUPIED, world_to_cell
from sb2g_jax.observation import wrap_angle


def floor_of(z, floor_height, num_floors: int) -> chex.Array:
    """``[]`` int32 floor of height ``z`` (``floors.floor_index``), clipped to the world's ``num_floors``."""
    return jnp.clip(floor_index(z, floor_height), 0, num_floors - 1)


def floor_map(maps: mapping.MapState, f) -> mapping.MapState:
    """The map of floor ``f`` from maps with a leading floor axis."""
    return jax.tree.map(lambda x: x[f], maps)


def set_floor_map(maps: mapping.MapState, f, m: mapping.MapState) -> mapping.MapState:
    return jax.tree.map(lambda a, b: a.at[f].set(b), maps, m)


def squeeze_clearance(clearance, resolution):
    """``[]`` m: the clearance of a squeeze, one cell less than ``clearance`` (occupied cells of the
    robot's map over-state a wall by up to a cell) but at least half a cell plus a millimetre (a
    cell next to a wall stays blocked)."""
    return jnp.maximum(clearance - resolution, 0.5 * resolution + 1e-3)


def escape_cells(occupied: chex.Array, cell: chex.Array, radius: int, reach: int, keep_off_walls=True) -> chex.Array:
    """``[H, W] bool``: the cells within ``radius`` (Chebyshev, static) of ``cell`` (``[2]`` int,
    in bounds); where ``keep_off_walls`` (``[]`` bool), only those no nearer a cell of ``occupied``
    (``[H, W] bool``) than ``cell`` is.

    Distances run between cell centres and are looked up within ``reach`` cells (static; farther
    walls count as infinitely far, and cells off the grid as occupied). A robot standing in a
    wall's margin leaves it through these cells, away from the wall or along it, and never
    deeper into a gap between two walls.
    """
    h, w = occupied.shape
    pad = radius + reach
    occ = jnp.pad(occupied, pad, constant_values=True)
    win = jax.lax.dynamic_slice(occ, (cell[0], cell[1]), (2 * pad + 1, 2 * pad + 1))  # centred on cell
    side = 2 * radius + 1
    wall = jnp.full((side, side), jnp.inf)
    for dr in range(-reach, reach + 1):
        for dc in range(-reach, reach + 1):
            d = float(np.hypot(dr, dc))
            if d > reach:
                continue
            hit = win[reach + dr:reach + dr + side, reach + dc:reach + dc + side]
            wall = jnp.minimum(wall, jnp.where(hit, d, jnp.inf))
    ok = wall >= wall[radius, radius]
    rr, cc = jnp.meshgrid(jnp.arange(h), jnp.arange(w), indexing="ij")
    dr_, dc_ = rr - cell[0], cc - cell[1]
    inside = (jnp.abs(dr_) <= radius) & (jnp.abs(dc_) <= radius)
    return inside & (ok[jnp.clip(dr_ + radius, 0, side - 1), jnp.clip(dc_ + radius, 0, side - 1)] | ~keep_off_walls)


def view(maps: mapping.MapState, pose, floor, *, floor_height, climbing, goal_reachable, flags, config,
         squeeze=False, wedged=False) -> beh.AgentView:
    """The robot's view of its floor at a decision (``plan`` left empty; ``agent.plan`` fills it).

    Args:
      maps: the robot's maps, leading axis F.
      pose: ``[4]`` its pose estimate; ``floor``: ``[]`` int32 its floor.
      config: the ``EpisodeConfig`` (clearance, escape cells).
      squeeze: ``[]`` bool, plan with :func:`squeeze_clearance` instead of ``config.clearance``
        (coverage's recovery once the robot's map seals it in; ``coverage.CoverageMemory.squeeze``).
      wedged: ``[]`` bool, the escape cells around the robot are only those no nearer a mapped wall
        than its own cell (:func:`escape_cells`; after the body stuck, ``coverage.wedge_count``).
    """
    cfg = config
    fmap = floor_map(maps, floor)
    grid = mapping.occupancy_grid(fmap)
    cell0 = world_to_cell(grid, pose[:2])
    cell = jnp.clip(cell0, 0, jnp.array(grid.data.shape) - 1)
    h, w = grid.data.shape
    rr, cc = jnp.meshgrid(jnp.arange(h), jnp.arange(w), indexing="ij")
    # The robot may stand in the inflated margin of a wall (contacts let it closer than the
    # planner's clearance): free cells right around it stay passable so that it can leave (and pass
    # a doorway its map narrowed). After a wedge only those no nearer a mapped wall than its own
    # cell (escape_cells): nearer ones had led the path into a gap narrower than the body, where
    # it stood between two walls for the rest of the episode.
    escape = escape_cells(grid.data == OCCUPIED, cell, cfg.escape_cells, cfg.clearance_cells + 1,
                          keep_off_walls=wedged) & (grid.data != OCCUPIED)
    escape = escape.at[cell[0], cell[1]].set(True)
    # Doorways whose passable cells meet only diagonally in the robot's map are joined (walls
    # excepted): without it a room the robot had walked into was sealed behind it.
    not_wall = grid.data != OCCUPIED
    clearance = jnp.where(squeeze, squeeze_clearance(cfg.clearance, grid.resolution), cfg.clearance)
    # The robot's trail stays passable where the map does not hold it occupied: its body fitted
    # there, however narrow the LIDAR has since made the passage (update_trail). Without it robots
    # stood for the rest of their episode in a room whose doorway their map had closed behind them
    # (benchmarks/RESULTS.md, "Incidents behind the closed loop's rules").
    trail = fmap.trail & not_wall
    known = nav.join_diagonals(nav.traversable(grid, clearance=clearance, radius_cells=cfg.clearance_cells) | trail,
                               grid.data == FREE) | (escape & (grid.data == FREE))
    known = known.at[cell[0], cell[1]].set(True)
    strict = nav.join_diagonals(nav.traversable(grid, clearance=clearance, radius_cells=cfg.clearance_cells,
                                                unknown_is_free=True) | trail, not_wall).at[cell[0], cell[1]].set(True)
    # Paths may start through the escape cells; goals (stand-offs) are chosen on the strict map,
    # where the robot's body fits.
    no_plan = beh.SearchPlan(velocity=jnp.zeros(3), feasible=jnp.zeros((), bool), gain=jnp.zeros(()))
    from_robot = nav.distance_field(known, (rr == cell[0]) & (cc == cell[1]), max_iters=cfg.nav_iters)
    return beh.AgentView(grid=grid, passable=strict, known_passable=known, path_passable=strict | escape, fmap=fmap,
                         cell0=cell0, cell=cell, floor_z=floor * floor_height, climbing=climbing,
                         goal_reachable=goal_reachable, flags=flags, plan=no_plan, from_robot=from_robot)


def plan(graph: gr.Graph, node, target, ctx: gr.Context, belief_params, config, key) -> beh.SearchPlan:
    """Branch and bound on the target's belief where the active behaviour asks for a plan.

    Under vmap only the episodes that need a plan are planned (``bnb.search_where``): a select
    would run the planner for every episode of a batch at every decision. ``config``: the
    ``EpisodeConfig`` (its ``planner`` and ``search_fraction``). The plan's gain is the prior
    objective of the target's belief less the plan's expected value.
    """
    cfg = config
    objects = ctx.objects
    t = jnp.maximum(target, 0)
    need = gr.wants_plan(graph, node, target, ctx)
    res = bnb.search_where(need, objects.mean[t], objects.cov[t], objects.class_probs[t], ctx.robot_pose, ctx.extra.grid,
                           belief_params, cfg.planner, key, fraction=cfg.search_fraction)
    k_prim, _ = jax.random.split(key)
    prims = bnb.motion_primitives(k_prim, cfg.planner)
    prior_j = (cfg.planner.w_pose * entropy.gaussian_entropy(objects.cov[t])
               + cfg.planner.w_class * entropy.categorical_entropy(objects.class_probs[t]))
    return beh.SearchPlan(velocity=jnp.where(res.feasible, prims[jnp.clip(res.indices[0], 0, prims.shape[0] - 1)], 0.0),
                          feasible=res.feasible, gain=jnp.where(res.feasible, prior_j - res.value, 0.0))


def command(plan_: beh.Plan, field, v: beh.AgentView, pose, i, config) -> sim.Control:
    """The control of control step ``i`` of a decision that carries out ``plan_`` from ``pose`` (``[4]``).

    NAVIGATE follows ``field`` (the distance field to the goal cells) on ``v.path_passable``;
    VELOCITY applies the plan's body velocity; APPROACH drives to its point; CLIMB starts the climb
    at the first step; IDLE stands.
    """
    cfg = config
    follow = nav.follow(field, v.path_passable, v.grid, pose, lookahead_cells=cfg.lookahead_cells,
                        max_forward=cfg.sim.max_forward_speed, max_lateral=cfg.sim.max_lateral_speed,
                        max_yaw_rate=cfg.sim.max_yaw_rate,
                        goal_yaw=jnp.where(jnp.isnan(plan_.goal_yaw), 0.0, plan_.goal_yaw),
                        dt=cfg.sim.control_dt, turn_threshold=cfg.turn_in_place)
    approach = beh.approach_velocity(pose, plan_.point, plan_.goal_yaw, cfg.sim, cfg.behavior)
    velocity = jnp.where(plan_.mode == beh.NAVIGATE, follow,
                         jnp.where(plan_.mode == beh.VELOCITY, plan_.velocity,
                                   jnp.where(plan_.mode == beh.APPROACH, approach, 0.0)))
    return sim.Control(velocity=velocity, climb=(plan_.mode == beh.CLIMB) & (i == 0), stair=jnp.int32(-1))


def update_belief(b: bel.Belief, sensor, maps: mapping.MapState, *, flags, belief_params, floor_height,
                  config) -> bel.Belief:
    """The object belief after a sensing step's detections (``belief.update`` on the floor's map).

    Only a camera frame actually taken is evidence, missed detections included (no frame between
    sensing steps, none while climbing); the oracle's belief does not change, and it ignores
    clutter (detections of no object).
    """
    cfg = config
    dets = sensor.detections
    dets = dets.replace(mask=dets.mask & ~(flags.oracle & (dets.object_id < 0)))
    fm = floor_map(maps, floor_of(sensor.odom_pose[2], floor_height, maps.log_odds.shape[0]))
    b_new = bel.update(b, dets, belief_params, mapping.occupancy_grid(fm), association=cfg.association,
                       floor_height=floor_height, recycle_prob=cfg.recycle_prob, gate_m=cfg.gate_radius)
    take = sensor.sensed & ~sensor.climbing & ~sensor.failed & ~flags.oracle
    return jax.tree.map(lambda old, new: jnp.where(take, new, old), b, b_new)


def update_maps(maps: mapping.MapState, sensor, *, flags, belief_params, floor_height, config) -> mapping.MapState:
    """The floor's occupancy (LIDAR) and camera coverage maps after a sensing step."""
    cfg = config
    lidar_samples = int(np.ceil(cfg.sim.lidar_range / (cfg.cell_size / 2))) + 1  # every cell a ray crosses
    cov_samples = int(np.ceil(cfg.coverage_range / (cfg.cell_size / 2))) + 1
    f_now = floor_of(sensor.odom_pose[2], floor_height, maps.log_odds.shape[0])
    fm = floor_map(maps, f_now)
    scan = mapping.LidarScan(pose=sensor.odom_pose, angles=sensor.lidar_angles, ranges=sensor.lidar_ranges,
                             hit=sensor.lidar_hit)
    fm_new = mapping.update_occupancy(fm, scan, max_range=cfg.sim.lidar_range, num_samples=lidar_samples)
    fm_new = mapping.update_coverage(fm_new, sensor.odom_pose, belief_params, coverage_range=cfg.coverage_range,
                                     num_rays_per_camera=cfg.coverage_rays, num_samples=cov_samples)
    fm_new = jax.tree.map(lambda a, c: jnp.where(sensor.sensed, a, c), fm_new, fm)
    # The oracle's occupancy map is the floor plan itself, not what its LIDAR makes of it: beams
    # grazing a wall corner mark the free cell beyond it occupied (half a cell past the hit), and
    # such phantom cells closed a corridor behind an oracle on a real floor plan.
    fm_new = fm_new.replace(log_odds=jnp.where(flags.oracle, fm.log_odds, fm_new.log_odds))
    return set_floor_map(maps, f_now, fm_new)


def trail_window(config) -> int:
    """Static half-width (cells) of the trail's candidate square: ``trail_radius`` is below the
    robot's radius (``EpisodeConfig.validate``), so ``ceil(robot_radius / cell_size)`` cells hold it."""
    return int(np.ceil(config.sim.robot_radius / config.cell_size - 1e-6))


def update_trail(maps: mapping.MapState, sensor, *, floor_height, config) -> mapping.MapState:
    """The robot's trail after one control step: the cells within ``config.trail_radius`` of its
    pose estimate on the floor it believes it is on, except mid-climb (between two floors' maps).

    A doorway the robot walked through narrows in its map (a LIDAR return marks its whole cell,
    returns grazing a jamb mark the free cell beyond it), until no path with the body's clearance
    leads back through it; the trail keeps the cells its body covered passable (``view``).
    """
    f = floor_of(sensor.odom_pose[2], floor_height, maps.log_odds.shape[0])
    rows, cols, inside = mapping.trail_cells(sensor.odom_pose[:2], maps.resolution[f], maps.origin[f],
                                             config.trail_radius, window=trail_window(config))
    on = inside & ~sensor.climbing
    return maps.replace(trail=maps.trail.at[f, rows, cols].max(on, mode="drop"))


def perceive(b: bel.Belief, maps: mapping.MapState, sensor, odom_cov_at_decision, *, flags, belief_params,
             floor_height, config, sense_step: bool):
    """The robot's belief and maps after one control step's sensor output: ``(belief, maps)``.

    The robot's pose belief is the odometry with the drift since the decision started (objects are
    believed in the odometry frame and moved to the present by ``drift_growth`` at the end of
    every decision); every step adds the cells under the robot to its floor's trail
    (``update_trail``); on a sensing step (static ``sense_step``) the detections update the object
    belief (``update_belief``) and the LIDAR and cameras the floor's maps (``update_maps``).
    """
    # What a detection's robot-pose uncertainty adds (belief.update's R + J P J^T) is the
    # odometry's drift since the decision started, not since the episode started: the belief is
    # already moved to the present by drift_growth, so the episode's drift would count twice
    # (benchmarks/RESULTS.md, "Incidents behind the closed loop's rules").
    drift = jnp.diag(jnp.maximum(jnp.diag(sensor.odom_cov - odom_cov_at_decision), 0.0))
    b = b.replace(robot=bel.RobotBelief(mean=sensor.odom_pose, cov=drift))
    maps = update_trail(maps, sensor, floor_height=floor_height, config=config)
    if not sense_step:
        return b, maps
    kw = dict(flags=flags, belief_params=belief_params, floor_height=floor_height, config=config)
    return update_belief(b, sensor, maps, **kw), update_maps(maps, sensor, **kw)


def track(b: bel.Belief, before: bel.Belief, target, rejections, sim_before, sim_after, *, floor_height,
          num_floors: int, config):
    """End-of-decision track management: ``(belief, target, rejections, floor)`` (``floor``: where the
    robot believes it ended the decision).

    One object seen twice (a detection outside its slot's gate opened another) keeps one slot (the
    target follows its slot); a slot freed (merged) or taken over by a new detection (recycled) is a
    new object, with no rejections; the objects' covariances grow by the decision's odometry drift;
    after a stair traversal the end the robot arrived at is marked traversed.
    """
    cfg = config
    fresh = b.objects.num_detections != before.objects.num_detections
    merged, into = bel.merge_duplicates(b.objects, fresh, cfg.merge_radius, cfg.merge_prob)
    b = b.replace(objects=merged)
    target = jnp.where(target >= 0, into[jnp.maximum(target, 0)], target)
    renewed = ~b.objects.active | (b.objects.num_detections < before.objects.num_detections)
    rejections = jnp.where(renewed[:, None], 0, rejections)
    b = b.replace(objects=drift_growth(b.objects, b.robot.mean, sim_after.odom_cov - sim_before.odom_cov))
    arrived = jnp.sum(sim_after.climbs) > jnp.sum(sim_before.climbs)
    f_arr = floor_of(b.robot.mean[2], floor_height, num_floors)
    marked = mark_arrival(b.objects, b.robot.mean, f_arr, cfg.arrival_radius, floor_height)
    b = b.replace(objects=jax.tree.map(lambda new, old: jnp.where(arrived, new, old), marked, b.objects))
    return b, target, rejections, f_arr


class Progress(NamedTuple):
    """The progress monitor's state for a semantic behaviour's navigation goal."""

    goal: chex.Array  # [2] xy of the goal at the last decision (nan: none)
    best: chex.Array  # [] cells: nearest geodesic distance to it reached so far
    stall: chex.Array  # [] int32 decisions in a row without getting nearer


def init_progress() -> Progress:
    return Progress(goal=jnp.full(2, jnp.nan), best=jnp.full((), jnp.inf), stall=jnp.zeros((), jnp.int32))


def monitor(progress: Progress, node, out: beh.Outcome, *, stuck_progress, stall_decisions: int, resolution):
    """A semantic behaviour's goal (stand-off, viewpoint; any node but the start node 0) the robot got
    no nearer to in ``stall_decisions`` decisions is unreachable: ``(progress, stuck)``."""
    to_target = (node != 0) & (out.plan.mode == beh.NAVIGATE) & out.on_floor
    best, stall, stuck = goal_progress(out.field, out.cell, out.end_cell, out.goal_xy, progress.goal, progress.best,
                                       progress.stall, to_target, progress_cells=stuck_progress / resolution,
                                       stall_decisions=stall_decisions)
    return Progress(goal=jnp.where(to_target, out.goal_xy, jnp.nan), best=best, stall=stall), stuck


def on_the_way(objects: bel.ObjectBelief, pose, floor, thresholds: TransitionThresholds, on) -> tuple[bel.ObjectBelief, chex.Array]:
    """The coverage baseline's inspection on the way: ``(objects, passing [3, N] bool)``.

    Where ``on`` (``[]`` bool, ``MethodFlags.on_the_way``), an uninspected slot of the robot's floor
    in ``B^l`` of a class of interest (extinguisher, door, stairs, in that order) is inspected:
    marked ``INSPECTED``, and listed in that class's row of ``passing`` for the referee to score.
    """
    rows = []
    for label in (FIRE_EXTINGUISHER, DOOR, STAIRS):
        sets = bel.belief_sets(objects, pose, label, thresholds)
        passing = sets.behavior & (objects.status == 0) & (objects.floor == floor) & on
        rows.append(passing)
        objects = objects.replace(status=jnp.where(passing, INSPECTED, objects.status))
    return objects, jnp.stack(rows)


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


def traversal_allowed(coverage, has_target, target_dist, flags, passes=0, explore_dist=float("inf")) -> chex.Array:
    """``[]`` bool: the stair traversal rule of ``flags`` (``episode.MethodFlags``) holds on this floor.

    Args:
      coverage: ``[]`` camera coverage of the floor's known free space (0..1).
      has_target: ``[]`` bool, a coverage target is left on the floor.
      target_dist: ``[]`` m, geodesic distance to the nearest one (inf: none reachable).
      passes: ``[]`` int, coverage passes of the building finished (``CoverageInputs.passes``): after
        one every floor counts as covered (its camera coverage was forgotten, not its exploration).
      explore_dist: ``[]`` m, geodesic distance to the exploration frontier's goal
        (``CoverageInputs.explore_dist``; inf: none reachable). The coverage share counts only while
        it is at least ``flags.traverse_hold``.
    The oracle knows the building: it may always traverse.
    """
    held = explore_dist < flags.traverse_hold  # 0: never held; inf (none reachable) is never held
    share = (coverage >= flags.traverse_coverage) & ~held
    return share | ~has_target | (target_dist > flags.traverse_frontier) | (passes >= 1) | flags.oracle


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


__all__ = ["floor_of", "floor_map", "set_floor_map", "view", "plan", "command", "update_belief", "update_maps",
           "trail_window", "update_trail", "perceive", "track", "Progress",
           "init_progress", "monitor", "on_the_way", "mark_arrival", "reopen_rejected", "traversal_allowed",
           "drift_growth"]
