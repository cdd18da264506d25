"""Occupancy and camera-coverage grids built from ray casts (DESIGN.md sections 3, 4, 7).

A robot keeps a :class:`MapState` with the same geometry as the floor it is on:

* ``log_odds`` -- its own occupancy map, updated from LIDAR scans by the standard inverse sensor
  model (:func:`update_occupancy`) and read out as an :class:`~sb2g_jax.grid.OccupancyGrid`
  (:func:`occupancy_grid`: ``-1`` unknown, ``0`` free, ``1`` occupied);
* ``coverage`` -- which free cells some camera has seen within the coverage range
  (:func:`update_coverage`); :func:`coverage_fraction` is the "camera coverage of known free space"
  of DESIGN.md section 7.

:func:`frontier_cells` gives the free cells next to unknown space, and :func:`cast_rays` is a
pure-JAX reference LIDAR over a true grid (tests, and a fast simulator mode without MJX).

Every function is written for one robot and one map, uses fixed shapes (static numbers of beams,
rays and samples; no Python loop over beams or cells) and is ``jit``/``vmap`` safe; callers vmap
over robots or worlds and jit at the top. Everything is planar: the pose's ``pz`` is ignored.

Sampling (:func:`update_occupancy`, :func:`update_coverage`; :func:`cast_rays` is exact, see its
docstring). Rays are sampled at ``num_samples`` equally spaced distances
``t_j = j * length / (num_samples - 1)``, ``j = 0 .. num_samples - 1`` (so the robot's own
position and the far end are both samples). With ``num_samples >= length / (resolution / 2) + 1``
the spacing is at most half a cell, so every cell that a ray crosses along a chord of at least half
a cell receives a sample; only corner clips shorter than that can be skipped (harmless for mapping:
a neighbouring beam covers them). Sampled rays approximate the exact traversal of
:func:`sb2g_jax.grid.segment_cells`, which DESIGN.md section 4 allows for sight checks; sampling keeps
the work per ray independent of the grid size (``segment_cells`` costs ``H + W`` per segment).

Conventions chosen here (the paper leaves them open):

* The cell of a LIDAR return is the cell containing the point ``hit_depth * resolution`` beyond
  the measured end point (default ``HIT_DEPTH = 0.5`` cell). Walls built from occupied cells (the
  synthetic floors, ROS maps turned into MJX boxes) have their faces exactly on cell boundaries,
  so the true return is a knife edge between the wall cell and the free cell in front of it; with
  the end point itself, any negative range noise would mark the free cell occupied. Half a cell of
  depth keeps the return in the wall's cell for range errors up to half a cell (times the sine of
  the incidence angle, which only helps). The price, for a surface in the middle of a cell and
  thinner than half a cell, is that the return can land one cell behind it.
* A beam frees every sampled cell strictly before its end point; a beam without a return
  (``hit == False``, or a range beyond ``max_range`` or not finite) frees every sample up to
  ``max_range``. Each cell changes at most once per scan: the scan's free and occupied cells are
  boolean masks, and a cell that some beam hit and another beam traversed counts as occupied
  (so thin walls are not erased by grazing beams of the same scan).
* Samples off the grid are dropped (the map does not grow).
* Camera rays stop at the first occupied cell of the map they are cast through (the robot's own
  cell excepted, as in line of sight); unknown cells do not stop them unless ``block_unknown``
  (DESIGN.md section 4: unknown cells do not block sight). Only cells that are free in that map are
  marked covered, and coverage only ever grows.
"""

from __future__ import annotations

from typing import Optional, Sequence, Tuple, Union

import chex
import jax
import jax.numpy as jnp
import numpy as np

from sb2g_jax.config import SensorParams
from sb2g_jax.grid import FREE, OCCUPIED, UNKNOWN, OccupancyGrid, cell_value, on_grid, world_to_cell

# Depth (in cells) beyond a LIDAR end point at which the hit cell is looked up (see module doc).
HIT_DEPTH = 0.5
# Pieces of a ray step shorter than this (in cells) are touches of a line or corner, not crossings.
_PIECE_EPS = 1e-5

# Default inverse sensor model (log-odds) and read-out thresholds. One clean observation moves a
# cell to l_free = -0.4 or l_occ = 0.85, past free_threshold = -0.2 or occ_threshold = 0.5, so one
# scan marks a cell; a cell seen once free and once occupied (0.45) stays unknown.
L_FREE = -0.4
L_OCC = 0.85
L_MIN = -4.0
L_MAX = 4.0
OCC_THRESHOLD = 0.5
FREE_THRESHOLD = -0.2


@chex.dataclass(frozen=True)
class MapState:
    """A robot's map of one floor: occupancy log-odds, camera coverage and the robot's trail (same
    geometry as the floor)."""

    log_odds: chex.Array  # [H, W] float32; 0 = unknown (p = 0.5), > 0 occupied, < 0 free
    coverage: chex.Array  # [H, W] bool; free cells some camera has seen within the coverage range
    trail: chex.Array  # [H, W] bool; cells the robot's body covered (agent.update_trail): it fits there
    resolution: chex.Array  # [] metres per cell
    origin: chex.Array  # [2] world (x, y) of the corner of cell (0, 0)

    @property
    def shape(self) -> tuple[int, int]:
        return tuple(self.log_odds.shape[-2:])


@chex.dataclass(frozen=True)
class LidarScan:
    """One planar LIDAR scan: the pose it was taken from and one range per beam."""

    pose: chex.Array  # [4] robot pose (px, py, pz, yaw) at the scan
    angles: chex.Array  # [B] beam angles relative to the robot heading (rad)
    ranges: chex.Array  # [B] measured range (m); max_range where there was no return
    hit: chex.Array  # [B] bool; False when the beam returned nothing within max range


def init_map(height: int, width: int, resolution=0.25, origin=(0.0, 0.0)) -> MapState:
    """An all-unknown, uncovered map of ``height x width`` cells.

    Args:
      height, width: static Python ints, the grid shape (rows, columns).
      resolution: metres per cell (number or [] array).
      origin: world ``(x, y)`` of the corner of cell ``(0, 0)`` ([2]).

    Returns:
      A :class:`MapState` with ``log_odds`` zero and ``coverage`` and ``trail`` False.
    """
    if not all(isinstance(n, (int, np.integer)) and not isinstance(n, bool) and n >= 1 for n in (height, width)):
        raise ValueError(f"init_map: height and width must be ints >= 1, got {height!r}, {width!r}")
    return MapState(log_odds=jnp.zeros((height, width), jnp.float32),
                    coverage=jnp.zeros((height, width), bool), trail=jnp.zeros((height, width), bool),
                    resolution=jnp.asarray(resolution, jnp.float32),
                    origin=jnp.asarray(origin, jnp.float32))


def init_map_like(grid: OccupancyGrid) -> MapState:
    """An all-unknown map with the geometry of ``grid`` (works on a batch of grids too)."""
    return MapState(log_odds=jnp.zeros(grid.data.shape, jnp.float32),
                    coverage=jnp.zeros(grid.data.shape, bool), trail=jnp.zeros(grid.data.shape, bool),
                    resolution=jnp.asarray(grid.resolution, jnp.float32),
                    origin=jnp.asarray(grid.origin, jnp.float32))


def trail_cells(xy: chex.Array, resolution, origin, radius, *, window: int):
    """The cells whose centre lies within ``radius`` of the point ``xy [2]``.

    Args:
      xy: ``[2]`` world point (the robot's pose estimate).
      resolution: ``[]`` metres per cell; origin: ``[2]`` world (x, y) of cell (0, 0)'s corner.
      radius: ``[]`` metres (may be traced); at most ``window * resolution`` for an exact answer.
      window: static int >= 0, half-width in cells of the square of candidate cells.

    Returns:
      ``(rows [K] int32, cols [K] int32, inside [K] bool)`` with ``K = (2 window + 1)^2``: the
      candidate cells around the point's cell (indices clipped to >= 0, not to the grid's far edge:
      the caller's scatter drops cells past it) and whether each one's centre is within ``radius``
      and on the near side of the grid.
    """
    if not (isinstance(window, int) and not isinstance(window, bool) and window >= 0):
        raise ValueError(f"trail_cells: window must be a static int >= 0, got {window!r}")
    rel = (xy - origin) / resolution  # [2] (x, y) in cells
    base = jnp.floor(rel[::-1]).astype(jnp.int32)  # (row, col)
    d = jnp.arange(-window, window + 1, dtype=jnp.int32)
    dr, dc = jnp.meshgrid(d, d, indexing="ij")
    rows, cols = base[0] + dr.ravel(), base[1] + dc.ravel()
    dx = (cols + 0.5 - rel[0]) * resolution
    dy = (rows + 0.5 - rel[1]) * resolution
    inside = (dx * dx + dy * dy <= radius * radius) & (rows >= 0) & (cols >= 0)
    return jnp.maximum(rows, 0), jnp.maximum(cols, 0), inside


def _geometry(map_state: MapState, data: chex.Array) -> OccupancyGrid:
    return OccupancyGrid(data=data, resolution=map_state.resolution, origin=map_state.origin)


def _check_samples(name: str, num: int, minimum: int = 2) -> None:
    if not isinstance(num, (int, np.integer)) or isinstance(num, bool) or num < minimum:
        raise ValueError(f"{name} must be a static Python int >= {minimum}, got {num!r}")


def _sample_points(pose: chex.Array, world_angles: chex.Array, t: chex.Array) -> chex.Array:
    """Points ``[..., S, 2]`` at distances ``t [S]`` along rays from ``pose[:2]`` at ``world_angles [...]``."""
    direction = jnp.stack([jnp.cos(world_angles), jnp.sin(world_angles)], -1)  # [..., 2]
    return pose[:2] + t[:, None] * direction[..., None, :]


def _mark(shape: tuple[int, int], grid: OccupancyGrid, cells: chex.Array, mask: chex.Array) -> chex.Array:
    """Boolean ``[H, W]`` mask, True at the on-grid ``cells [..., 2]`` where ``mask [...]``.

    Dropped entries (mask False or off the grid) are routed to one extra dump slot, so the scatter
    never sees a negative (wrapping) index. Each cell is set once however many samples fall in it.
    """
    h, w = shape
    keep = mask & on_grid(grid, cells)
    flat = jnp.where(keep, cells[..., 0] * w + cells[..., 1], h * w).reshape(-1)
    marked = jnp.zeros(h * w + 1, bool).at[flat].max(keep.reshape(-1))
    return marked[:-1].reshape(h, w)


def cast_rays(true_grid: OccupancyGrid, pose: chex.Array, angles: chex.Array, max_range,
              num_steps: int) -> LidarScan:
    """Reference planar LIDAR: distance along each beam to the first occupied cell of ``true_grid``.

    Each beam (world angle ``pose[3] + angles[b]``) is marched from the robot position to
    ``max_range`` in ``num_steps`` equal steps. Within a step the beam crosses at most one vertical
    and one horizontal grid line when the step is at most one cell, so every step is split at those
    crossings into up to three pieces, each inside one cell; the range is where the first piece
    inside an occupied cell begins. With ``num_steps >= max_range / resolution`` this is the exact
    traversal (float32 rounding aside): every cell whose interior the beam enters is checked,
    corner clips included, and the range is the exact distance to the face or corner of the cell
    (so grid-aligned walls give exact ranges). DESIGN.md section 4 samples sight every
    ``resolution / 4``; ``num_steps = 4 * max_range / resolution`` is a safe default. Cells off the
    grid and unknown cells are empty (beams leave the map). A robot standing in an occupied cell
    gets range 0.

    Args:
      true_grid: the floor's true :class:`OccupancyGrid`.
      pose: [4] robot pose ``(px, py, pz, yaw)``.
      angles: [B] beam angles relative to the robot heading (rad).
      max_range: [] (or number) LIDAR range (m).
      num_steps: static Python int >= 1, steps per beam (at most one cell long each for exactness).

    Returns:
      A :class:`LidarScan`; ``ranges`` is ``max_range`` and ``hit`` False for beams without a return.
    """
    _check_samples("cast_rays: num_steps", num_steps, minimum=1)
    pose = jnp.asarray(pose, jnp.float32)
    angles = jnp.asarray(angles, jnp.float32)
    max_range = jnp.asarray(max_range, jnp.float32)
    res, origin = true_grid.resolution, true_grid.origin
    world = pose[3] + angles  # [B]
    direction = jnp.stack([jnp.cos(world), jnp.sin(world)], -1)  # [B, 2]
    t = max_range * jnp.arange(num_steps + 1, dtype=jnp.float32) / num_steps  # [S + 1]
    t0, t1 = t[:-1], t[1:]  # [S] step bounds
    points = _sample_points(pose, world, t)  # [B, S + 1, 2]
    index = jnp.floor((points - origin) / res)  # [B, S + 1, 2] (col, row) as floats

    # Parameter at which step s crosses a grid line of each axis (t1 when it crosses none).
    safe = jnp.where(direction == 0, 1.0, direction)[:, None, :]  # [B, 1, 2]
    k0, k1 = index[:, :-1], index[:, 1:]
    line = origin + res * jnp.maximum(k0, k1)  # the line between cell k0 and cell k1
    t_cross = jnp.clip((line - pose[:2]) / safe, t0[:, None], t1[:, None])
    t_cross = jnp.where(k0 != k1, t_cross, t1[:, None])  # [B, S, 2]
    first_cross, second_cross = jnp.min(t_cross, -1), jnp.max(t_cross, -1)  # [B, S]
    lo = jnp.stack([jnp.broadcast_to(t0, first_cross.shape), first_cross, second_cross], -1)  # [B, S, 3]
    hi = jnp.stack([first_cross, second_cross, jnp.broadcast_to(t1, first_cross.shape)], -1)
    piece_ok = (hi - lo) > _PIECE_EPS * res  # empty pieces (no crossing, or a corner touch) are skipped
    mid_t = 0.5 * (lo + hi)  # [B, S, 3]
    mid_xy = pose[:2] + mid_t[..., None] * direction[:, None, None, :]  # [B, S, 3, 2]
    occupied = piece_ok & (cell_value(true_grid, world_to_cell(true_grid, mid_xy), off_grid_value=FREE) == OCCUPIED)
    occupied = occupied.reshape(occupied.shape[0], -1)  # [B, 3S] in order along the beam
    hit = jnp.any(occupied, axis=-1)
    first = jnp.argmax(occupied, axis=-1)  # [B]; 0 where no hit (masked below)
    entry = jnp.take_along_axis(lo.reshape(lo.shape[0], -1), first[:, None], axis=-1)[:, 0]
    ranges = jnp.where(hit, entry, max_range)
    return LidarScan(pose=pose, angles=angles, ranges=ranges, hit=hit)


def update_occupancy(map_state: MapState, scan: LidarScan, *, max_range, l_free=L_FREE, l_occ=L_OCC,
                     l_min=L_MIN, l_max=L_MAX, hit_depth=HIT_DEPTH, num_samples: int) -> MapState:
    """Log-odds occupancy update from one LIDAR scan (inverse sensor model).

    Every beam is sampled at ``num_samples`` distances from 0 to ``max_range`` (module docstring;
    choose ``num_samples >= max_range / (resolution / 2) + 1`` so every traversed cell is kept).
    Cells sampled strictly before a beam's end point are seen free; for a beam with a return, the
    cell ``hit_depth`` cells beyond the end point is seen occupied; a beam without a return
    (``hit`` False, a range above ``max_range`` or not finite) is free up to ``max_range``. Each cell changes at most once
    per scan, occupied taking precedence over free, and the result is clipped:
    ``log_odds' = clip(log_odds + l_occ * occ_seen + l_free * (free_seen & ~occ_seen), l_min, l_max)``.

    Args:
      map_state: the robot's map.
      scan: a :class:`LidarScan` with ``B`` beams.
      max_range: [] (or number) LIDAR range (m).
      l_free, l_occ: log-odds increments for a free / occupied observation (l_free < 0 < l_occ).
      l_min, l_max: clipping bounds of the log-odds (keep the map able to change its mind).
      hit_depth: the hit cell is looked up this many cells beyond the end point (module docstring).
      num_samples: static Python int >= 2, samples per beam.

    Returns:
      The map with ``log_odds`` updated (``coverage`` untouched).
    """
    _check_samples("update_occupancy: num_samples", num_samples)
    shape = map_state.log_odds.shape
    geom = _geometry(map_state, jnp.zeros(shape, jnp.int8))
    max_range = jnp.asarray(max_range, jnp.float32)
    pose = jnp.asarray(scan.pose, jnp.float32)
    ranges = jnp.asarray(scan.ranges, jnp.float32)
    returned = scan.hit & jnp.isfinite(ranges) & (ranges <= max_range)
    end = jnp.where(returned, jnp.maximum(ranges, 0.0), max_range)  # [B]
    world = pose[3] + scan.angles  # [B]

    t = max_range * jnp.arange(num_samples, dtype=jnp.float32) / (num_samples - 1)  # [S]
    free_cells = world_to_cell(geom, _sample_points(pose, world, t))  # [B, S, 2]
    free_mask = jnp.where(returned[:, None], t < end[:, None], t <= max_range)  # [B, S]
    free_seen = _mark(shape, geom, free_cells, free_mask)

    hit_xy = pose[:2] + (end + hit_depth * map_state.resolution)[:, None] * jnp.stack(
        [jnp.cos(world), jnp.sin(world)], -1)  # [B, 2]
    occ_seen = _mark(shape, geom, world_to_cell(geom, hit_xy), returned)

    delta = jnp.where(occ_seen, l_occ, jnp.where(free_seen, l_free, 0.0))
    log_odds = jnp.clip(map_state.log_odds + delta, l_min, l_max).astype(jnp.float32)
    return map_state.replace(log_odds=log_odds)


def occupancy_grid(map_state: MapState, *, occ_threshold=OCC_THRESHOLD,
                   free_threshold=FREE_THRESHOLD) -> OccupancyGrid:
    """The robot's map as an :class:`OccupancyGrid`.

    A cell is occupied (1) when ``log_odds > occ_threshold``, free (0) when
    ``log_odds < free_threshold``, else unknown (-1). The defaults (0.5, -0.2) sit between 0 and one
    default observation (``l_occ = 0.85``, ``l_free = -0.4``), so one clean scan marks a cell.
    """
    lo = map_state.log_odds
    data = jnp.where(lo > occ_threshold, jnp.int8(OCCUPIED),
                     jnp.where(lo < free_threshold, jnp.int8(FREE), jnp.int8(UNKNOWN)))
    return _geometry(map_state, data)


CameraSpec = Union[SensorParams, Tuple[chex.Array, chex.Array], Sequence[chex.Array]]


def _camera_arrays(cameras: CameraSpec) -> tuple[chex.Array, chex.Array]:
    if isinstance(cameras, SensorParams):
        return cameras.cam_yaw, cameras.cam_half_fov
    cam_yaw, cam_half_fov = cameras
    return jnp.asarray(cam_yaw, jnp.float32), jnp.asarray(cam_half_fov, jnp.float32)


def camera_ray_angles(cameras: CameraSpec, num_rays_per_camera: int) -> chex.Array:
    """Ray angles ``[C * R]`` relative to the robot heading, ``R`` spread evenly over each camera's
    cone ``cam_yaw[c] + [-cam_half_fov[c], +cam_half_fov[c]]`` (limits included; one ray is the axis)."""
    _check_samples("num_rays_per_camera", num_rays_per_camera, minimum=1)
    cam_yaw, cam_half_fov = _camera_arrays(cameras)
    if num_rays_per_camera == 1:
        spread = jnp.zeros(1, jnp.float32)
    else:
        spread = jnp.linspace(-1.0, 1.0, num_rays_per_camera, dtype=jnp.float32)
    return (cam_yaw[:, None] + cam_half_fov[:, None] * spread).reshape(-1)


def update_coverage(map_state: MapState, pose: chex.Array, cameras: CameraSpec, *, coverage_range,
                    num_rays_per_camera: int, num_samples: int, grid: Optional[OccupancyGrid] = None,
                    block_unknown: bool = False) -> MapState:
    """Marks the free cells the robot's cameras see from ``pose`` within ``coverage_range``.

    ``num_rays_per_camera`` rays per camera span its cone (:func:`camera_ray_angles`); each ray is
    sampled at ``num_samples`` distances from 0 to ``coverage_range`` and stops at the first
    occupied cell (the robot's own cell excepted; also at unknown cells when ``block_unknown``).
    Cells reached before that, on the grid and free in the map the rays are cast through, become
    covered; coverage is or-ed with the previous one, so it only grows. Choose
    ``num_samples >= coverage_range / (resolution / 2) + 1`` and enough rays that neighbouring rays
    are at most about half a cell apart at ``coverage_range``
    (``R >= 2 * half_fov * coverage_range / (resolution / 2) + 1``).

    Args:
      map_state: the robot's map.
      pose: [4] robot pose ``(px, py, pz, yaw)``.
      cameras: a :class:`~sb2g_jax.config.SensorParams` (its ``cam_yaw``, ``cam_half_fov``) or a pair
        ``(cam_yaw [C], cam_half_fov [C])``.
      coverage_range: [] (or number) range within which a camera view counts as coverage (m).
      num_rays_per_camera: static Python int >= 1.
      num_samples: static Python int >= 2, samples per ray.
      grid: the grid rays are cast through and whose free cells are marked; default the robot's own
        map read out by :func:`occupancy_grid` (pass the true grid for a map-free fast mode).
      block_unknown: static bool; when True unknown cells stop camera rays too (conservative).

    Returns:
      The map with ``coverage`` updated (``log_odds`` untouched).
    """
    _check_samples("update_coverage: num_samples", num_samples)
    known = occupancy_grid(map_state) if grid is None else grid
    pose = jnp.asarray(pose, jnp.float32)
    coverage_range = jnp.asarray(coverage_range, jnp.float32)
    world = pose[3] + camera_ray_angles(cameras, num_rays_per_camera)  # [K]
    t = coverage_range * jnp.arange(num_samples, dtype=jnp.float32) / (num_samples - 1)  # [S]
    cells = world_to_cell(known, _sample_points(pose, world, t))  # [K, S, 2]
    value = cell_value(known, cells, off_grid_value=FREE)  # [K, S]
    own = jnp.all(cells == world_to_cell(known, pose[:2]), axis=-1)
    stops = (value == OCCUPIED) | (value == UNKNOWN) if block_unknown else (value == OCCUPIED)
    blocked = jax.lax.cummax((stops & ~own).astype(jnp.int32), axis=1) > 0  # at or after the first stop
    seen = (value == FREE) & ~blocked
    newly = _mark(map_state.coverage.shape, known, cells, seen)
    return map_state.replace(coverage=map_state.coverage | newly)


def coverage_fraction(map_state: MapState, *, occ_threshold=OCC_THRESHOLD,
                      free_threshold=FREE_THRESHOLD) -> chex.Array:
    """Camera coverage of known free space ``[]``: covered free cells / free cells of the robot's map.

    "Free" is read out with :func:`occupancy_grid` and the given thresholds; a covered cell that has
    since turned occupied or unknown does not count. 0 when the map has no free cell.
    """
    free = occupancy_grid(map_state, occ_threshold=occ_threshold, free_threshold=free_threshold).data == FREE
    num_free = jnp.sum(free)
    covered = jnp.sum(free & map_state.coverage)
    return jnp.where(num_free > 0, covered / jnp.maximum(num_free, 1), 0.0).astype(jnp.float32)


def frontier_cells(grid: OccupancyGrid) -> chex.Array:
    """Frontier ``[H, W] bool``: free cells with at least one unknown 4-neighbour.

    The grid border is not a frontier by itself: off-grid neighbours count as not unknown (robots
    cannot leave the grid, DESIGN.md section 5).
    """
    unknown = jnp.pad(grid.data == UNKNOWN, 1, constant_values=False)
    near_unknown = unknown[:-2, 1:-1] | unknown[2:, 1:-1] | unknown[1:-1, :-2] | unknown[1:-1, 2:]
    return (grid.data == FREE) & near_unknown


def informative_frontier(grid: OccupancyGrid, *, min_cells: int = 4, window: int = 2) -> chex.Array:
    """Frontier cells worth driving to ``[H, W] bool``: the edge of open unknown space, not LIDAR gaps.

    A free cell qualifies when a 4-neighbour is unknown and not 8-adjacent to an occupied cell
    (unknown cells inside a wall line, left by beams grazing the wall, are not space to explore),
    and at least ``min_cells`` such cells lie in its ``(2 window + 1)^2`` neighbourhood (isolated
    cells between LIDAR beams are not either). ``min_cells`` and ``window`` are static ints >= 1.
    """
    if not (isinstance(min_cells, int) and min_cells >= 1 and isinstance(window, int) and window >= 1):
        raise ValueError(f"informative_frontier: min_cells and window must be ints >= 1, got {min_cells}, {window}")
    data = grid.data
    occ = jnp.pad(data == OCCUPIED, 1, constant_values=False)
    near_occ = jax.lax.reduce_window(occ, False, jax.lax.bitwise_or, (3, 3), (1, 1), "VALID")
    open_unknown = jnp.pad((data == UNKNOWN) & ~near_occ, 1, constant_values=False)
    near = open_unknown[:-2, 1:-1] | open_unknown[2:, 1:-1] | open_unknown[1:-1, :-2] | open_unknown[1:-1, 2:]
    cand = (data == FREE) & near
    k = 2 * window + 1
    count = jax.lax.reduce_window(cand.astype(jnp.int32), 0, jax.lax.add, (k, k), (1, 1), "SAME")
    return cand & (count >= min_cells)


__all__ = [
    "MapState", "LidarScan", "init_map", "init_map_like", "trail_cells", "cast_rays", "update_occupancy",
    "occupancy_grid", "camera_ray_angles", "update_coverage", "coverage_fraction", "frontier_cells", "informative_frontier",
    "HIT_DEPTH", "L_FREE", "L_OCC", "L_MIN", "L_MAX", "OCC_THRESHOLD", "FREE_THRESHOLD",
]
