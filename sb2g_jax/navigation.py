"""Grid navigation: traversable cells, geodesic distance fields, field following, coverage and stand-off goals.

The SB2G behaviours (coverage, approach an object's stand-off pose, align with a staircase) drive
the robot with these kernels inside a jitted, vmapped episode ``lax.scan``. Everything is written
for one robot and one grid, uses fixed shapes (static window sizes, static iteration caps, no
Python loop over cells or steps; the Python loops below unroll over a handful of static shifts),
does not call ``jax.jit`` itself, and works under ``vmap`` over robots with different grids.

Pipeline of one behaviour step::

    passable = traversable(grid, clearance=0.4, radius_cells=2)     # [H, W] bool
    goal_mask, has_goal = frontier_goal(grid, pose, passable, frontier_cells(grid), max_iters=64)
    field = distance_field(passable, goal_mask, max_iters=64)        # [H, W] float32, cells
    control = follow(field, passable, grid, pose, lookahead_cells=4, max_forward=1.0,
                     max_lateral=0.5, max_yaw_rate=1.0)               # [3] (vx, vy, wz)

Choices (DESIGN.md leaves them open; written down here):

* **Clearance** (:func:`traversable`). A free cell is traversable if its centre is at least
  ``clearance`` metres from every blocked cell's *square* (its nearest point, not its centre) and
  from the grid edge -- the convention of ``world.reachability``, so a world's reachable set and
  the planner's traversable set agree. Blocked means occupied or unknown (``unknown_is_free``
  makes unknown count as free); off-grid always counts as blocked (robots cannot leave the grid,
  DESIGN.md section 5). ``resolution`` is a traced leaf of ``OccupancyGrid``, so the dilation
  kernel's half-width ``radius_cells`` is a static int; the disc inside that square is computed
  from the traced resolution and clearance, so ``clearance`` may be traced (swept, vmapped). The
  kernel is exact when ``radius_cells >= clearance_cells(clearance, resolution)``.
* **Distance unit.** :func:`distance_field` works on masks alone, so it is in *cells*:
  orthogonal steps cost 1, diagonal steps ``sqrt(2)``; multiply by ``grid.resolution`` for metres.
  A diagonal step is allowed only if both orthogonal cells it cuts past are passable (no corner
  cutting). Blocked cells that are not goals are ``inf``; so is every cell with no path to a goal.
* **Goals inside obstacles.** A goal cell seeds the field with 0 whether or not it is passable,
  and passable neighbours relax from it (a stand-off cell next to a wall, an object's own cell).
  Nothing relaxes *through* a blocked goal (its value is already 0). A follower therefore stops on
  the passable cell next to a blocked goal (field value 1 or sqrt(2)), which :func:`at_goal`
  accepts when ``tol_m >= sqrt(2) * resolution``.
* **Algorithm.** Bellman-Ford to a fixed point, accelerated: one iteration of the
  ``lax.while_loop`` runs, for each of the 8 directions in turn, a min-plus prefix scan along that
  direction (Hillis-Steele doubling with shifts 1, 2, 4, ... up to the grid size; the "every step
  of this run is allowed" masks are precomputed once per call), so a straight run of any length
  relaxes in one iteration and the loop needs about as many iterations as the shortest paths have
  turns. The loop stops when an iteration changes nothing (then every single-step Bellman
  inequality holds, so the field is the exact geodesic distance up to float rounding) or after
  ``max_iters`` iterations (then it is an upper bound: every finite value is the length of a real
  path). Improvements below ``1e-5`` relative count as no change: the same path summed in
  different groupings (2^j sqrt(2) at once versus step by step) differs by float32 rounding, and
  chasing those ulps took as many iterations again. Measured on the shared 2-core CPU (jax 0.10.2,
  80 x 152 office floor, one random goal cell, clearance 0.4 m): median 6 to 8 ms per field
  (p90 13 ms; 4 to 6 iterations of about 1 ms plus the masks), 0.5 to 1 s to compile. Plain
  8-neighbour Jacobi relaxation with an early exit needs 110 to 200 iterations there and took
  23 ms; the doubling chain unrolled in Python (instead of ``lax.scan``) took 10 s to compile.
  Other costs there: ``traversable`` 0.3 ms, ``follow`` 0.4 ms, ``standoff_goal`` 4 ms,
  ``frontier_goal`` 5 ms (one field from the robot). Under ``vmap`` the while loop runs until the
  slowest robot's field has converged (the others are masked).
* **Following** (:func:`follow`). The robot looks at every cell in a static square window of
  half-width ``lookahead_cells`` around its cell, keeps those whose centre it can reach along a
  straight segment through passable cells (exact traversal, the robot's own cell not checked so
  that a robot pushed into the inflated margin can leave it) and whose field value is lower than
  its own, and heads for the lowest (ties: the nearest). Since the segment was checked and the
  commanded body velocity keeps its direction (uniform scaling to the limits, speed capped so one
  control period ends at most at the target), a robot that integrates ``pose += R(yaw) v dt``
  stays in passable cells. It turns in place when the heading error exceeds ``turn_threshold``,
  otherwise walks forward and sideways at once (legged robot) while turning to the direction of
  travel; it slows down linearly within ``slow_radius`` metres of the goal. With no lower
  reachable cell in view and a finite own value it has *arrived*: it centres itself in its cell
  and turns to ``goal_yaw`` (if given). With no finite value anywhere in reach (goal unreachable,
  or off the grid) the control is zero.
* **Coverage goal** (:func:`frontier_goal`). Frontier cells are next to unknown, so they are not
  traversable when unknown is blocked. Their *approach cells* are the passable cells within
  Chebyshev distance ``reach_cells`` of a frontier cell. The geodesic field from the robot's cell
  picks the nearest approach cell; the goal is the approach cells within ``cluster_m`` metres
  (Euclidean) of it, so the target stays put between replans.
* **Stand-off goal** (:func:`standoff_goal`). The preferred cell holds the point ``standoff_m``
  in front of the object along its facing direction; the robot should face the object
  (``goal_yaw = facing_yaw + pi``). If that cell is not allowed (not passable, or the object is
  out of sight from it), the fallback is the one allowed cell of the ring of cells whose centre is
  within ``ring_halfwidth_cells`` cells of ``standoff_m`` from the object, in sight of it and
  closest in angle to the facing direction; ``goal_yaw`` then points from that cell's centre to
  the object. Only cells within a static window of ``window_cells`` around the object are looked
  at. An empty mask means no stand-off cell exists; the field is then ``inf`` and ``follow``
  returns zeros.
"""

from __future__ import annotations

import math
from typing import NamedTuple, Optional

import chex
import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from sb2g_jax.grid import FREE, OCCUPIED, UNKNOWN, OccupancyGrid, local_segment_cells, world_to_cell
from sb2g_jax.robot import ROBOT

SQRT2 = math.sqrt(2.0)
# The 8 propagation directions (dr, dc): value flows from cell (r - dr, c - dc) into (r, c).
_DIRECTIONS = ((0, 1), (0, -1), (1, 0), (-1, 0), (1, 1), (1, -1), (-1, 1), (-1, -1))
# Tie-break weight (field cells per cell of Euclidean distance) favouring the nearer of equal cells.
_TIE_WEIGHT = 1e-3
# Relative improvement (of 1 + value) below which a sweep iteration counts as no change.
_CONVERGED_TOL = 1e-5


class NavInfo(NamedTuple):
    """What :func:`follow_info` decided, next to the control (for behaviours and debugging)."""

    control: chex.Array  # [3] (vx, vy, wz) robot frame
    target_xy: chex.Array  # [2] world point the robot heads for (its own cell centre when arrived)
    arrived: chex.Array  # [] bool: finite field and no lower cell in reach
    reachable: chex.Array  # [] bool: some finite field value in reach (else control is zero)


# ----------------------------------------------------------------------------------------------
# Helpers


def _check_static_int(name: str, value, minimum: int) -> int:
    if not isinstance(value, (int, np.integer)) or isinstance(value, bool) or value < minimum:
        raise ValueError(f"{name} must be a static Python int >= {minimum}, got {value!r}")
    return int(value)


def _shift(a: chex.Array, dr: int, dc: int, fill) -> chex.Array:
    """``out[r, c] = a[r - dr, c - dc]`` (static shifts), ``fill`` where that is off the array."""
    fill = jnp.asarray(fill, a.dtype)
    return lax.pad(a, fill, ((dr, -dr, 0), (dc, -dc, 0)))


def _shift_dyn(a: chex.Array, dr, dc, fill) -> chex.Array:
    """:func:`_shift` with traced shifts (a roll, then the wrapped part set to ``fill``)."""
    h, w = a.shape
    rolled = jnp.roll(jnp.roll(a, dr, 0), dc, 1)
    rows = lax.broadcasted_iota(jnp.int32, (h, w), 0) - dr
    cols = lax.broadcasted_iota(jnp.int32, (h, w), 1) - dc
    inside = (rows >= 0) & (rows < h) & (cols >= 0) & (cols < w)
    return jnp.where(inside, rolled, jnp.asarray(fill, a.dtype))


def _lookup(a: chex.Array, cells: chex.Array, off_value) -> chex.Array:
    """``a`` at integer cells ``[..., 2]`` (row, col), ``off_value`` off the array."""
    h, w = a.shape
    inside = (cells[..., 0] >= 0) & (cells[..., 0] < h) & (cells[..., 1] >= 0) & (cells[..., 1] < w)
    vals = a[jnp.clip(cells[..., 0], 0, h - 1), jnp.clip(cells[..., 1], 0, w - 1)]
    return jnp.where(inside, vals, jnp.asarray(off_value, a.dtype))


def _cell_coords(grid: OccupancyGrid, xy: chex.Array) -> chex.Array:
    """Continuous cell coordinates ``(x=col, y=row)`` of world points ``[..., 2]``."""
    return (xy - grid.origin) / grid.resolution


def _wrap(a):
    return (a + jnp.pi) % (2 * jnp.pi) - jnp.pi


# ----------------------------------------------------------------------------------------------
# Traversability


def clearance_cells(clearance: float, resolution: float) -> int:
    """Smallest static kernel half-width for which :func:`traversable` is exact (Python floats).

    An offset of ``k`` cells along an axis is within ``clearance`` of a cell centre when
    ``(k - 0.5) * resolution < clearance``.
    """
    clearance, resolution = float(clearance), float(resolution)
    if not (resolution > 0 and clearance >= 0):
        raise ValueError(f"clearance_cells: need clearance >= 0 and resolution > 0, got {clearance}, {resolution}")
    return max(0, int(math.ceil(clearance / resolution + 0.5)) - 1)


def traversable(grid: OccupancyGrid, *, clearance, radius_cells: Optional[int] = None,
                unknown_is_free: bool = False) -> chex.Array:
    """Free cells whose centre is at least ``clearance`` metres from every blocked cell and the edge.

    Args:
      grid: the occupancy grid (``data [H, W]``; ``resolution`` may be traced).
      clearance: metres (number or traced ``[]``): the robot's radius plus a margin.
      radius_cells: static int, half-width of the square dilation window. Must be at least
        ``clearance_cells(clearance, resolution)`` for an exact result (a larger window costs a
        little more and changes nothing). ``None``: computed from concrete ``clearance`` and
        ``grid.resolution`` (outside ``jit`` only; pass it explicitly under tracing).
      unknown_is_free: whether unknown cells count as free (else they block, as occupied ones).

    Returns:
      ``[H, W] bool``. A cell is blocked by a cell ``(dr, dc)`` away if the distance from its
      centre to that cell's square, ``res * hypot(max(0, |dr| - 0.5), max(0, |dc| - 0.5))``, is
      below ``clearance``; off-grid cells block.
    """
    if radius_cells is None:
        try:
            radius_cells = clearance_cells(float(clearance), float(grid.resolution))
        except (TypeError, jax.errors.ConcretizationTypeError) as e:
            raise ValueError("traversable: pass radius_cells (a static int) when clearance or the grid's "
                             "resolution is traced; see clearance_cells") from e
    k = _check_static_int("traversable: radius_cells", radius_cells, 0)
    data = grid.data
    free = (data == FREE) | ((data == UNKNOWN) & unknown_is_free)
    blocked = ~free
    near = blocked
    res = grid.resolution
    for dr in range(-k, k + 1):
        for dc in range(-k, k + 1):
            if dr == 0 and dc == 0:
                continue
            dist = res * math.hypot(max(0.0, abs(dr) - 0.5), max(0.0, abs(dc) - 0.5))
            near = near | (_shift(blocked, dr, dc, True) & (dist < clearance))
    return free & ~near


def join_diagonals(passable: chex.Array, allowed: chex.Array) -> chex.Array:
    """``passable`` with the two other cells of every 2 x 2 block whose passable cells meet only
    diagonally added where ``allowed`` (e.g. not occupied).

    In a map built from LIDAR scans a doorway's jambs are rarely aligned with the grid: its cells
    with the body's clearance (:func:`traversable`) then form a chain that meets only at cell
    corners, which no diagonal step may cut (:func:`distance_field`) and no straight segment of
    :func:`follow` may cross, and the room behind is sealed although the robot fits. The cells
    added lie in the clearance margin, at least ``resolution * sqrt(2) / 2`` from the walls'
    squares; they are not walls (``allowed``). One pass: blocks made whole here are not examined
    again.

    Args:
      passable: ``[H, W] bool``.
      allowed: ``[H, W] bool`` cells that may be added.

    Returns:
      ``[H, W] bool``, a superset of ``passable``.
    """
    chex.assert_equal_shape([passable, allowed])
    p = passable.astype(bool)
    right, down, diag = _shift(p, 0, -1, False), _shift(p, -1, 0, False), _shift(p, -1, -1, False)
    main = p & diag & ~right & ~down  # block at (r, c): (r, c) and (r+1, c+1) passable, the others not
    anti = right & down & ~p & ~diag  # (r, c+1) and (r+1, c) passable, the others not
    add = (_shift(main, 0, 1, False) | _shift(main, 1, 0, False)  # main: add (r, c+1) and (r+1, c)
           | anti | _shift(anti, 1, 1, False))  # anti: add (r, c) and (r+1, c+1)
    return p | (add & allowed.astype(bool))


# ----------------------------------------------------------------------------------------------
# Distance field


def _num_levels(n: int) -> int:
    """Doubling levels so that shifts 1, 2, ..., 2^(L-1) cover runs of up to ``n - 1`` steps."""
    return max(1, int(math.ceil(math.log2(max(n, 2)))))


def distance_field(passable: chex.Array, goals: chex.Array, *, max_iters: int) -> chex.Array:
    """Geodesic distance (in cells) from every cell to the nearest goal cell, 8-connected.

    Orthogonal steps cost 1 and diagonal steps ``sqrt(2)``; a step must end in a passable cell
    and a diagonal step needs both cells it cuts past passable. Goal cells are 0 even when not
    passable (they seed the field; see the module docstring). Computed by accelerated
    Bellman-Ford sweeps inside ``lax.while_loop``.

    Args:
      passable: ``[H, W] bool`` cells the robot may occupy (e.g. :func:`traversable`).
      goals: ``[H, W] bool`` goal cells.
      max_iters: static int >= 1, cap on sweep iterations (each relaxes straight runs of any
        length in all 8 directions); an iteration that changes nothing stops the loop earlier.

    Returns:
      ``[H, W] float32``: distance in cells; ``inf`` where no goal is reachable (and at blocked
      non-goal cells). Exact (up to float rounding) when the loop converged within ``max_iters``,
      otherwise an upper bound whose finite values are lengths of real paths.
    """
    max_iters = _check_static_int("distance_field: max_iters", max_iters, 1)
    chex.assert_rank([passable, goals], 2)
    chex.assert_equal_shape([passable, goals])
    passable = passable.astype(bool)
    goals = goals.astype(bool)
    h, w = passable.shape
    inf = jnp.float32(jnp.inf)

    # One table row per (direction, doubling level j): value flows by (sr, sc) = 2^j (dr, dc) at
    # cost 2^j * step_cost into cells where run_ok says each of those 2^j steps is allowed. Both the
    # masks and the relaxation run as lax.scan over the rows with traced shifts: unrolled, XLA
    # fuses the chain of shifted minima into one loop nest that recomputes shared terms (seconds
    # of compile time and a 10x slower run on CPU).
    levels = _num_levels(max(h, w))
    dirs = np.asarray(_DIRECTIONS, np.int32)  # [8, 2]
    scale = (1 << np.arange(levels, dtype=np.int32))  # [L]
    shifts = (dirs[:, None, :] * scale[None, :, None]).reshape(-1, 2)  # [8 L, 2]
    step_cost = np.where(np.all(dirs != 0, -1), SQRT2, 1.0).astype(np.float32)  # [8]
    costs = (step_cost[:, None] * scale[None, :]).reshape(-1).astype(np.float32)  # [8 L]

    def step_ok(d):
        dr, dc = d[0], d[1]
        corners = _shift_dyn(passable, dr, 0, False) & _shift_dyn(passable, 0, dc, False)
        return passable & ((dr == 0) | (dc == 0) | corners)

    def run_masks(_, d):
        def level(ok, j):
            s = jnp.left_shift(jnp.int32(1), j)
            return ok & _shift_dyn(ok, s * d[0], s * d[1], False), ok

        return None, lax.scan(level, step_ok(d), jnp.arange(levels))[1]

    run_ok = lax.scan(run_masks, None, jnp.asarray(dirs))[1].reshape(-1, h, w)  # [8 L, H, W]
    # A run whose source cell is off the grid is not ok: then the sweeps may read the shifted field
    # as a plain roll (its wrapped-around part is never used), with no mask of their own.
    rows = lax.broadcasted_iota(jnp.int32, (h, w), 0)[None] - jnp.asarray(shifts[:, 0])[:, None, None]
    cols = lax.broadcasted_iota(jnp.int32, (h, w), 1)[None] - jnp.asarray(shifts[:, 1])[:, None, None]
    run_ok = run_ok & (rows >= 0) & (rows < h) & (cols >= 0) & (cols < w)
    # A row whose shift is as long as the grid is masked everywhere (a no-op min): left out of the sweeps
    # (on an 80 x 152 office grid 6 of 64 rows).
    keep = np.flatnonzero((np.abs(shifts[:, 0]) < h) & (np.abs(shifts[:, 1]) < w))
    table = (jnp.asarray(shifts[keep]), jnp.asarray(costs[keep]), run_ok[keep])

    def relax(d):
        def level(d, row):
            shift, cost, ok = row
            src = jnp.roll(jnp.roll(d, shift[0], 0), shift[1], 1)
            return jnp.minimum(d, jnp.where(ok, src + cost, inf)), None

        return lax.scan(level, d, table)[0]

    class Carry(NamedTuple):
        d: chex.Array  # [H, W] float32
        it: chex.Array  # [] int32
        changed: chex.Array  # [] bool

    def cond(c):
        return c.changed & (c.it < max_iters)

    def body(c):
        d = relax(c.d)
        # Different groupings of the same steps round differently; improvements below _CONVERGED_TOL
        # (relative) are that noise, not new paths.
        return Carry(d=d, it=c.it + 1, changed=jnp.any(c.d - d > _CONVERGED_TOL * (1.0 + d)))

    d0 = jnp.where(goals, jnp.float32(0.0), inf)
    out = lax.while_loop(cond, body, Carry(d=d0, it=jnp.int32(0), changed=jnp.any(goals)))
    return out.d


# ----------------------------------------------------------------------------------------------
# Following a field


def _window_offsets(radius: int) -> np.ndarray:
    r = np.arange(-radius, radius + 1)
    return np.stack(np.meshgrid(r, r, indexing="ij"), -1).reshape(-1, 2).astype(np.int32)


def follow_info(distance_field: chex.Array, passable: chex.Array, grid: OccupancyGrid, pose: chex.Array, *,
                lookahead_cells: int, max_forward=ROBOT.max_forward_speed, max_lateral=ROBOT.max_lateral_speed,
                max_yaw_rate=ROBOT.max_yaw_rate, goal_yaw=None, dt=0.1,
                slow_radius=1.0, turn_threshold=math.pi / 4, yaw_gain=2.0) -> NavInfo:
    """:func:`follow` with what it decided (target point, arrived, reachable); same arguments."""
    span = _check_static_int("follow: lookahead_cells", lookahead_cells, 1)
    field = distance_field
    chex.assert_rank([field, passable], 2)
    res = grid.resolution
    inf = jnp.float32(jnp.inf)
    p = _cell_coords(grid, pose[:2])  # (x=col, y=row) in cells
    yaw = pose[3]
    own = jnp.floor(p[::-1]).astype(jnp.int32)
    own_val = _lookup(field, own, inf)
    own_centre = own[::-1].astype(jnp.float32) + 0.5

    cand = own + jnp.asarray(_window_offsets(span))  # [K, 2] (row, col)
    cand_val = _lookup(field, cand, inf)
    centre = cand[:, ::-1].astype(jnp.float32) + 0.5  # [K, 2] (x, y) cells

    def clear(end):
        cells, valid = local_segment_cells(p, end, span)
        ok = _lookup(passable, cells, False) | jnp.all(cells == own, -1)
        return jnp.all(ok | ~valid)

    dist = jnp.linalg.norm(centre - p, axis=-1)
    ok = jnp.isfinite(cand_val) & (cand_val < own_val) & jax.vmap(clear)(centre)
    score = jnp.where(ok, cand_val + _TIE_WEIGHT * dist, inf)
    best = jnp.argmin(score)
    moving = jnp.any(ok)
    arrived = jnp.isfinite(own_val) & ~moving
    reachable = moving | arrived

    target = jnp.where(moving, centre[best], own_centre)
    to_target = (target - p) * res  # metres, world frame
    dist_m = jnp.linalg.norm(to_target)
    direction = to_target / jnp.maximum(dist_m, 1e-9)
    remaining_m = jnp.where(moving, cand_val[best] * res, 0.0) + dist_m

    # Travel: face the direction of motion, slow down near the goal, never overshoot the target.
    heading = jnp.arctan2(direction[1], direction[0])
    err = _wrap(heading - yaw)
    speed = jnp.minimum(max_forward, jnp.maximum(0.1 * max_forward, max_forward * remaining_m / slow_radius))
    speed = jnp.minimum(speed, dist_m / dt)
    speed = jnp.where(jnp.abs(err) > turn_threshold, 0.0, speed)
    wz_travel = jnp.clip(yaw_gain * err, -max_yaw_rate, max_yaw_rate)
    # Arrived: centre in the cell (halve the offset each period) and turn to goal_yaw.
    centre_speed = jnp.minimum(max_lateral, 0.5 * dist_m / dt)
    if goal_yaw is None:
        wz_arrived = jnp.zeros(())
    else:
        wz_arrived = jnp.clip(yaw_gain * _wrap(goal_yaw - yaw), -max_yaw_rate, max_yaw_rate)

    v_world = direction * jnp.where(moving, speed, centre_speed)
    c, s = jnp.cos(yaw), jnp.sin(yaw)
    vx = c * v_world[0] + s * v_world[1]
    vy = -s * v_world[0] + c * v_world[1]
    # Uniform scaling keeps the direction of the checked segment.
    scale_x = jnp.where(vx > max_forward, max_forward / jnp.maximum(vx, 1e-9), 1.0)
    scale_x = jnp.where(vx < -max_lateral, max_lateral / jnp.maximum(-vx, 1e-9), scale_x)
    scale_y = jnp.where(jnp.abs(vy) > max_lateral, max_lateral / jnp.maximum(jnp.abs(vy), 1e-9), 1.0)
    scale = jnp.minimum(scale_x, scale_y)
    wz = jnp.where(moving, wz_travel, wz_arrived)
    control = jnp.stack([vx * scale, vy * scale, wz])
    control = jnp.where(reachable, control, jnp.zeros(3))
    target_xy = grid.origin + target * res
    return NavInfo(control=control.astype(jnp.float32), target_xy=target_xy, arrived=arrived, reachable=reachable)


def follow(distance_field: chex.Array, passable: chex.Array, grid: OccupancyGrid, pose: chex.Array, *,
           lookahead_cells: int, max_forward=ROBOT.max_forward_speed, max_lateral=ROBOT.max_lateral_speed,
           max_yaw_rate=ROBOT.max_yaw_rate, goal_yaw=None, dt=0.1,
           slow_radius=1.0, turn_threshold=math.pi / 4, yaw_gain=2.0) -> chex.Array:
    """Body-frame velocity command ``(vx, vy, wz) [3]`` that descends a distance field.

    Args:
      distance_field: ``[H, W]`` field in cells (:func:`distance_field`).
      passable: ``[H, W] bool`` the mask the field was computed on.
      grid: geometry (only ``resolution`` and ``origin`` are used).
      pose: ``[4]`` robot pose ``(px, py, pz, yaw)``.
      lookahead_cells: static int >= 1, half-width of the square window searched for the target.
      max_forward, max_lateral, max_yaw_rate: limits (m/s, m/s, rad/s), default the robot model's
        (``robot.ROBOT``): ``0 <= vx <= max_forward``
        while travelling, ``|vy| <= max_lateral``, ``|wz| <= max_yaw_rate``; when centring on
        arrival the step is at most ``max_lateral`` in any direction (so ``vx >= -max_lateral``).
      goal_yaw: ``[]`` yaw to turn to once arrived, or ``None`` (do not turn).
      dt: control period (s); the speed is capped so one period ends at most at the target.
      slow_radius: metres to go below which the speed ramps down linearly (to 10% of max_forward).
      turn_threshold: heading error (rad) above which the robot turns in place.
      yaw_gain: proportional gain (1/s) of the yaw controller.

    Returns:
      ``[3] float32``; zeros when no goal is reachable from the robot (see the module docstring).
    """
    return follow_info(distance_field, passable, grid, pose, lookahead_cells=lookahead_cells,
                       max_forward=max_forward, max_lateral=max_lateral, max_yaw_rate=max_yaw_rate,
                       goal_yaw=goal_yaw, dt=dt, slow_radius=slow_radius, turn_threshold=turn_threshold,
                       yaw_gain=yaw_gain).control


def at_goal(distance_field: chex.Array, grid: OccupancyGrid, pose: chex.Array, tol_m) -> chex.Array:
    """Whether the field value at the robot's cell is within ``tol_m`` metres (False off the grid or at inf)."""
    val = _lookup(distance_field, world_to_cell(grid, pose[:2]), jnp.inf)
    return jnp.isfinite(val) & (val * grid.resolution <= tol_m)


# ----------------------------------------------------------------------------------------------
# Goals


def _dilate_square(mask: chex.Array, radius: int) -> chex.Array:
    """Cells within Chebyshev distance ``radius`` (static) of a True cell (separable)."""
    out = mask
    for d in range(1, radius + 1):
        out = out | _shift(mask, d, 0, False) | _shift(mask, -d, 0, False)
    rows = out
    for d in range(1, radius + 1):
        out = out | _shift(rows, 0, d, False) | _shift(rows, 0, -d, False)
    return out


def dilate(mask: chex.Array, radius: int) -> chex.Array:
    """``[H, W] bool``: cells within Chebyshev distance ``radius`` (static int >= 0) of a True cell."""
    return _dilate_square(mask.astype(bool), _check_static_int("dilate: radius", radius, 0))


def frontier_goal(grid: OccupancyGrid, robot_pose: chex.Array, passable: chex.Array, frontier: chex.Array, *,
                  max_iters: int, reach_cells: int = 3, cluster_m=1.0, from_robot=None):
    """Coverage target: the approach cells of the geodesically nearest frontier.

    Args:
      grid: geometry of the map (``resolution``, ``origin``).
      robot_pose: ``[4]`` robot pose.
      passable: ``[H, W] bool`` (usually ``traversable`` with unknown blocked).
      frontier: ``[H, W] bool`` (e.g. ``mapping.frontier_cells(grid)``).
      max_iters: static cap of the distance field from the robot's cell.
      reach_cells: static int >= 0; passable cells within this Chebyshev distance of a frontier cell
        are its approach cells. Must exceed the clearance kernel (``radius_cells + 1``) for any
        approach cell to exist.
      cluster_m: metres; the goal is the approach cells within this Euclidean distance of the
        nearest one.
      from_robot: optional ``[H, W]`` field ``distance_field(passable, robot cell)`` already computed
        (several target sets on one map share it); ``None`` computes it.

    Returns:
      ``(goal_mask [H, W] bool, has_goal [] bool)``; ``has_goal`` False (and an empty mask) when no
      approach cell is reachable from the robot.
    """
    reach_cells = _check_static_int("frontier_goal: reach_cells", reach_cells, 0)
    h, w = passable.shape
    robot_cell = world_to_cell(grid, robot_pose[:2])
    rr, cc = jnp.meshgrid(jnp.arange(h), jnp.arange(w), indexing="ij")
    seed = (rr == robot_cell[0]) & (cc == robot_cell[1])
    if from_robot is None:
        from_robot = distance_field(passable, seed, max_iters=max_iters)
    approach = passable & _dilate_square(frontier.astype(bool), reach_cells)
    score = jnp.where(approach, from_robot, jnp.inf).reshape(-1)
    best = jnp.argmin(score)
    has_goal = jnp.isfinite(score[best])
    br, bc = best // w, best % w
    near = (rr - br) ** 2 + (cc - bc) ** 2 <= (cluster_m / grid.resolution) ** 2
    goal = approach & near & jnp.isfinite(from_robot) & has_goal
    return goal, has_goal


def standoff_goal(grid: OccupancyGrid, target_xy: chex.Array, facing_yaw, standoff_m, *, passable=None,
                  window_cells: int = 12, ring_halfwidth_cells=0.75, band_halfwidth_cells=None):
    """Goal cell from which to inspect an object: ``standoff_m`` in front of it, facing it.

    Args:
      grid: the robot's map; occupied cells block the line of sight to the object (its own cell
        and the robot's excepted, DESIGN.md section 4); unknown cells do not.
      target_xy: ``[2]`` object position.
      facing_yaw: ``[]`` the object's facing direction (wall normal, door normal, stair direction
        reversed by the caller if the robot should stand at the stair's foot looking up).
      standoff_m: ``[]`` metres from the object.
      passable: ``[H, W] bool`` where the robot may stand; ``None``: the free cells of ``grid``.
      window_cells: static int, half-width of the square window (around the object's cell) searched
        for the fallback ring; should exceed ``standoff_m / resolution + 1``.
      ring_halfwidth_cells: ring cells have a centre within this many cells of ``standoff_m`` from
        the object.
      band_halfwidth_cells: ``None`` (no band), or cells (may be traced): when neither the
        preferred cell nor any ring cell is allowed, the allowed cell whose centre is within this
        many cells of ``standoff_m`` from the object and nearest to that distance (then nearest to
        the facing direction) is the goal. Must stay within ``window_cells`` to be searched whole.

    Returns:
      ``(goal_mask [H, W] bool, goal_yaw [])``: one cell (or none when nothing fits) and the yaw to
      take there (facing the object).
    """
    k = _check_static_int("standoff_goal: window_cells", window_cells, 1)
    if passable is None:
        passable = grid.data == FREE
    h, w = grid.data.shape
    res = grid.resolution
    facing = jnp.stack([jnp.cos(facing_yaw), jnp.sin(facing_yaw)])
    obj = _cell_coords(grid, target_xy)
    obj_cell = jnp.floor(obj[::-1]).astype(jnp.int32)
    occupied = grid.data == OCCUPIED

    def allowed(cell):
        centre = cell[::-1].astype(jnp.float32) + 0.5
        cells, valid = local_segment_cells(centre, obj, k + 1)
        own = jnp.all(cells == cell, -1) | jnp.all(cells == obj_cell, -1)
        blocked = valid & ~own & _lookup(occupied, cells, False)
        return _lookup(passable, cell, False) & ~jnp.any(blocked)

    preferred = jnp.floor(_cell_coords(grid, target_xy + standoff_m * facing)[::-1]).astype(jnp.int32)
    pref_ok = allowed(preferred)

    cand = obj_cell + jnp.asarray(_window_offsets(k))  # [K, 2]
    centre = cand[:, ::-1].astype(jnp.float32) + 0.5
    rel = centre - obj  # cells
    radial = jnp.linalg.norm(rel, axis=-1)
    off_ring = jnp.abs(radial - standoff_m / res)
    in_ring = off_ring <= ring_halfwidth_cells
    ang = jnp.abs(_wrap(jnp.arctan2(rel[:, 1], rel[:, 0]) - facing_yaw))
    seen = jax.vmap(allowed)(cand)
    score = jnp.where(in_ring & seen, ang + 1e-3 * off_ring, jnp.inf)
    best = jnp.argmin(score)
    ring_ok = jnp.isfinite(score[best])
    goal_cell = cand[best]
    has = pref_ok | ring_ok
    if band_halfwidth_cells is not None:
        # The band, nearest to the stand-off distance first: a narrow passage or a pocket can leave
        # the ring without an allowed cell while nearer or farther cells still see the object.
        score_b = jnp.where((off_ring <= band_halfwidth_cells) & seen, off_ring + 1e-3 * ang, jnp.inf)
        best_b = jnp.argmin(score_b)
        band_ok = jnp.isfinite(score_b[best_b])
        goal_cell = jnp.where(ring_ok, goal_cell, cand[best_b])
        has = has | band_ok

    goal_cell = jnp.where(pref_ok, preferred, goal_cell)
    rr, cc = jnp.meshgrid(jnp.arange(h), jnp.arange(w), indexing="ij")
    mask = (rr == goal_cell[0]) & (cc == goal_cell[1]) & has
    to_obj = obj - (goal_cell[::-1].astype(jnp.float32) + 0.5)
    goal_yaw = jnp.where(pref_ok, _wrap(facing_yaw + jnp.pi), jnp.arctan2(to_obj[1], to_obj[0]))
    return mask, goal_yaw


__all__ = [
    "NavInfo", "SQRT2", "clearance_cells", "traversable", "distance_field", "follow", "follow_info", "at_goal",
    "frontier_goal", "standoff_goal", "dilate", "join_diagonals",
]
