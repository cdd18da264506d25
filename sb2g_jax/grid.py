"""Occupancy grids and exact segment traversal (line of sight, motion checks).

Convention (DESIGN.md sections 3 and 6, ROS map_server): ``data[r, c]`` is ``-1`` unknown,
``0`` free, ``1`` occupied, and cell ``(r, c)`` covers
``x in origin[0] + c * res + [0, res)``, ``y in origin[1] + r * res + [0, res)``.

Segments are traversed exactly rather than sampled: the parameters ``t in (0, 1)`` at which the
segment crosses every vertical and horizontal grid line are sorted, and each open interval between
consecutive crossings lies in the interior of exactly one cell, found from the interval's
midpoint. Zero-length intervals (the segment touching a corner or running along a grid line) are
skipped, so a segment that only grazes a cell's boundary does not "pass through" it. The number of
candidate crossings is ``H + W + 2``, a static function of the grid shape, so the traversal is
``jit``/``vmap`` safe for any resolution and segment length. This is finer than sampling every
``resolution / 4`` (which DESIGN allows), and it is exact.
"""

from __future__ import annotations

from typing import NamedTuple

import chex
import jax.numpy as jnp
import numpy as np

UNKNOWN = -1
FREE = 0
OCCUPIED = 1

# Relative length (in segment parameter t) below which an interval is a boundary touch.
_T_EPS = 1e-6


@chex.dataclass(frozen=True)
class OccupancyGrid:
    """One floor's occupancy grid. A pytree: all three fields are arrays, so grids batch under vmap."""

    data: chex.Array  # [H, W] int8: -1 unknown, 0 free, 1 occupied
    resolution: chex.Array  # [] metres per cell
    origin: chex.Array  # [2] world (x, y) of the corner of cell (0, 0)

    @classmethod
    def create(cls, data, resolution, origin=(0.0, 0.0)) -> "OccupancyGrid":
        """Builds a grid from array-likes, validating values, with clear errors."""
        data_np = np.asarray(data)
        if data_np.ndim != 2 or min(data_np.shape) < 1:
            raise ValueError(f"OccupancyGrid.data must have shape (H, W) with H, W >= 1, got {data_np.shape}")
        if not np.issubdtype(data_np.dtype, np.integer):
            if not np.all(np.isin(data_np, (-1, 0, 1))):
                raise ValueError("OccupancyGrid.data must hold only -1 (unknown), 0 (free), 1 (occupied)")
        elif not np.all(np.isin(data_np, (-1, 0, 1))):
            raise ValueError("OccupancyGrid.data must hold only -1 (unknown), 0 (free), 1 (occupied)")
        res = float(np.asarray(resolution))
        if not np.isfinite(res) or res <= 0:
            raise ValueError(f"OccupancyGrid.resolution must be a positive number of metres, got {resolution}")
        origin_np = np.asarray(origin, dtype=np.float64)
        if origin_np.shape != (2,) or not np.all(np.isfinite(origin_np)):
            raise ValueError(f"OccupancyGrid.origin must be a finite (x, y) pair, got {origin}")
        return cls(data=jnp.asarray(data_np, dtype=jnp.int8),
                   resolution=jnp.asarray(res, dtype=jnp.float32),
                   origin=jnp.asarray(origin_np, dtype=jnp.float32))

    @property
    def shape(self) -> tuple[int, int]:
        return tuple(self.data.shape[-2:])


def world_to_cell(grid: OccupancyGrid, xy: chex.Array) -> chex.Array:
    """Cell ``(row, col)`` (int32, possibly off the grid) containing world point ``xy [..., 2]``."""
    rel = (xy - grid.origin) / grid.resolution
    return jnp.floor(rel[..., ::-1]).astype(jnp.int32)


def on_grid(grid: OccupancyGrid, cell: chex.Array) -> chex.Array:
    """Whether integer cells ``[..., 2]`` (row, col) lie on the grid."""
    h, w = grid.data.shape[-2:]
    return (cell[..., 0] >= 0) & (cell[..., 0] < h) & (cell[..., 1] >= 0) & (cell[..., 1] < w)


def cell_value(grid: OccupancyGrid, cell: chex.Array, off_grid_value: int = UNKNOWN) -> chex.Array:
    """Grid value at integer cells ``[..., 2]``; ``off_grid_value`` where off the grid."""
    h, w = grid.data.shape[-2:]
    r = jnp.clip(cell[..., 0], 0, h - 1)
    c = jnp.clip(cell[..., 1], 0, w - 1)
    return jnp.where(on_grid(grid, cell), grid.data[r, c], jnp.int8(off_grid_value))


class SegmentCells(NamedTuple):
    """Cells whose interior a segment passes through, padded to a static length ``M = H + W + 1``."""

    cells: chex.Array  # [M, 2] int32 (row, col); may lie off the grid
    valid: chex.Array  # [M] bool, False for padding and boundary touches


def segment_cells(grid: OccupancyGrid, start: chex.Array, end: chex.Array) -> SegmentCells:
    """Exact traversal of the planar segment ``start [2] -> end [2]`` through the grid's cells.

    Every cell (on or off the grid) whose open interior meets the segment appears once or more
    among the valid entries, in order from ``start``; the cells containing ``start`` and ``end``
    appear too (unless the segment has zero length, in which case only the start cell is valid).
    """
    h, w = grid.data.shape[-2:]
    res, origin = grid.resolution, grid.origin
    delta = end - start

    def crossings(k_max, axis):
        lines = origin[axis] + res * jnp.arange(k_max + 1, dtype=jnp.float32)
        step = delta[axis]
        safe = jnp.where(step == 0, 1.0, step)
        t = (lines - start[axis]) / safe
        inside = (step != 0) & (t > 0) & (t < 1)
        return jnp.where(inside, t, 1.0)

    t = jnp.concatenate([jnp.zeros(1), crossings(w, 0), crossings(h, 1), jnp.ones(1)])
    t = jnp.sort(t)
    t_lo, t_hi = t[:-1], t[1:]
    length = jnp.linalg.norm(delta)
    # Minimum interval is relative to t; a segment of zero length keeps only its first interval.
    valid = (t_hi - t_lo) > _T_EPS
    valid = jnp.where(length > 0, valid, jnp.arange(valid.shape[0]) == 0)
    mid = start + 0.5 * (t_lo + t_hi)[:, None] * delta
    return SegmentCells(cells=world_to_cell(grid, mid), valid=valid)


def line_of_sight(grid: OccupancyGrid, start: chex.Array, end: chex.Array) -> chex.Array:
    """Whether sight from ``start [2]`` to ``end [2]`` is clear (DESIGN.md section 4).

    An occupied cell blocks sight if the segment passes through its interior, except the cells
    containing ``start`` (the robot) and ``end`` (the object: an extinguisher hangs on a wall, a
    door stands in one). Unknown cells and cells off the grid do not block.
    """
    seg = segment_cells(grid, start, end)
    own = jnp.all(seg.cells == world_to_cell(grid, start), -1) | jnp.all(seg.cells == world_to_cell(grid, end), -1)
    blocked = seg.valid & ~own & (cell_value(grid, seg.cells, off_grid_value=FREE) == OCCUPIED)
    return ~jnp.any(blocked)


def segment_free(grid: OccupancyGrid, start: chex.Array, end: chex.Array) -> chex.Array:
    """Whether a robot may move along ``start [2] -> end [2]`` (DESIGN.md section 5).

    The step is invalid if it passes through an occupied or unknown cell or leaves the grid. The
    cell containing ``start`` is not checked (a robot standing in unknown space can leave it); a
    start off the grid counts as leaving it.
    """
    seg = segment_cells(grid, start, end)
    start_cell = world_to_cell(grid, start)
    is_start = jnp.all(seg.cells == start_cell, -1) & on_grid(grid, start_cell)
    bad = seg.valid & ~is_start & (cell_value(grid, seg.cells, off_grid_value=UNKNOWN) != FREE)
    return ~jnp.any(bad)


def empty_grid(height: int, width: int, resolution: float = 0.25, origin=(0.0, 0.0),
               value: int = FREE) -> OccupancyGrid:
    """A grid filled with one value (handy for tests and open-space planning)."""
    return OccupancyGrid.create(np.full((height, width), value, dtype=np.int8), resolution, origin)


__all__ = [
    "OccupancyGrid", "SegmentCells", "UNKNOWN", "FREE", "OCCUPIED", "world_to_cell", "on_grid",
    "cell_value", "segment_cells", "line_of_sight", "segment_free", "empty_grid",
]
