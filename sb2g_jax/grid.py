"""Occupancy grids and exact segment traversal (line of sight, motion checks).

Convention (DESIGN.md sections 3 and 6, ROS map_server): ``data[r, c]`` is ``-1`` unknown,
``0`` free, ``1`` occupied, and cell ``(r, c)`` covers
``x in origin[0] + c * res + [0, res)``, ``y in origin[1] + r * res + [0, res)``.

Segments are traversed exactly rather than sampled: besides its start cell, a segment passes
through exactly the cells it enters where it crosses a vertical or horizontal grid line, one per
crossing (``segment_cells``); a segment that only grazes a cell's corner does not "pass through"
it. The number of candidate crossings is ``H + W + 2``, a static function of the grid shape, so
the traversal is ``jit``/``vmap`` safe for any resolution and segment length. This is finer than
sampling every ``resolution / 4`` (which DESIGN allows), and it is exact.
"""

from __future__ import annotations

from typing import NamedTuple

import chex
import jax.numpy as jnp
import numpy as np

# Intervals of a segment shorter than this (in segment parameter) are touches of a line or corner
# (local_segment_cells).
T_EPS = 1e-6

UNKNOWN = -1
FREE = 0
OCCUPIED = 1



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
    """Cells whose interior a segment passes through, padded to a static length ``M = H + W + 3``."""

    cells: chex.Array  # [M, 2] int32 (row, col); may lie off the grid
    valid: chex.Array  # [M] bool, False for padding


def segment_cells(grid: OccupancyGrid, start: chex.Array, end: chex.Array) -> SegmentCells:
    """Exact traversal of the planar segment ``start [2] -> end [2]`` through the grid's cells.

    The segment leaves a cell only by crossing a vertical or a horizontal grid line, so the cells
    it passes through are its start cell and, for every grid line it crosses at ``t in (0, 1)``,
    the cell it enters there: across a vertical line the column is the line's far side and the row
    is that of the crossing point nudged ``1e-4`` cell onwards along the segment (so a crossing
    exactly through a corner enters the diagonal cell and the two cells it only touches are not
    listed). No sort is needed: the work is ``H + W`` independent element-wise evaluations, which
    fuse on accelerators. Entries are not in order along the segment (callers reduce over them).
    """
    h, w = grid.data.shape[-2:]
    res, origin = grid.resolution, grid.origin
    delta = end - start
    step = jnp.sign(delta)
    nudge = 1e-4 * res * step  # onwards along each axis

    def entered(k_max, axis):
        other = 1 - axis
        lines = origin[axis] + res * jnp.arange(k_max + 1, dtype=jnp.float32)
        d = delta[axis]
        safe = jnp.where(d == 0, 1.0, d)
        t = (lines - start[axis]) / safe
        inside = (d != 0) & (t > 0) & (t < 1)
        cross_other = start[other] + t * delta[other] + nudge[other]
        idx_other = jnp.floor((cross_other - origin[other]) / res).astype(jnp.int32)
        idx_axis = jnp.arange(k_max + 1, dtype=jnp.int32) - (d < 0).astype(jnp.int32)
        cell = jnp.stack([idx_other, idx_axis], -1) if axis == 0 else jnp.stack([idx_axis, idx_other], -1)
        return cell, inside

    c_x, v_x = entered(w, 0)  # vertical lines x = origin_x + k res: (row from y, col k or k - 1)
    c_y, v_y = entered(h, 1)  # horizontal lines
    first = world_to_cell(grid, start)[None]
    cells = jnp.concatenate([first, c_x, c_y], 0)
    valid = jnp.concatenate([jnp.ones(1, bool), v_x, v_y])
    return SegmentCells(cells=cells, valid=valid)


def merge_ascending(a: chex.Array, b: chex.Array) -> chex.Array:
    """The sorted concatenation of two ascending ``[N]`` and ``[M]`` arrays (ties: ``a``'s first). ``[N + M]``."""
    rank_a = jnp.arange(a.shape[0]) + jnp.sum(b[None, :] < a[:, None], axis=1)
    rank_b = jnp.arange(b.shape[0]) + jnp.sum(a[None, :] <= b[:, None], axis=1)
    out = jnp.zeros(a.shape[0] + b.shape[0], a.dtype)
    return out.at[rank_a].set(a, unique_indices=True).at[rank_b].set(b, unique_indices=True)


def local_segment_cells(start: chex.Array, end: chex.Array, span: int):
    """Exact traversal of a short segment in continuous cell coordinates ``(x=col, y=row)``.

    Like :func:`segment_cells` but with a static number of candidate crossings
    (``2 * span + 2`` per axis), valid when ``|end - start| <= span + 1`` cells on each axis.
    Returns ``(cells [M, 2] (row, col) int32, valid [M] bool)``.
    """
    delta = end - start

    def crossings(axis):
        # Ascending: the grid lines' parameters run with the lines (reversed when the step is negative),
        # clipped to [0, 1]; clipping keeps the order, and the crossings outside (0, 1) only add
        # zero-length intervals at either end, which ``valid`` drops.
        lines = jnp.floor(start[axis]) + jnp.arange(-span, span + 2, dtype=jnp.float32)
        step = delta[axis]
        safe = jnp.where(step == 0, 1.0, step)
        t = jnp.clip((lines - start[axis]) / safe, 0.0, 1.0)
        return jnp.where(step == 0, 1.0, jnp.where(step < 0, t[::-1], t))

    # Merging the two ascending lists (ranks by comparison) gives the sorted parameters without a sort,
    # which on a CPU cost more than the rest of the stand-off search.
    t = jnp.concatenate([jnp.zeros(1), merge_ascending(crossings(0), crossings(1)), jnp.ones(1)])
    t_lo, t_hi = t[:-1], t[1:]
    valid = (t_hi - t_lo) > T_EPS
    valid = jnp.where(jnp.any(delta != 0), valid, jnp.arange(valid.shape[0]) == 0)
    mid = start + 0.5 * (t_lo + t_hi)[:, None] * delta
    return jnp.floor(mid[:, ::-1]).astype(jnp.int32), valid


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
    "cell_value", "segment_cells", "local_segment_cells", "merge_ascending", "line_of_sight", "segment_free", "empty_grid",
]
