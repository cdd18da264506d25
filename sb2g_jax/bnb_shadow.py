"""Occlusion in the bounds of ``sb2g_jax.bnb``: the shadows the occupied cells cast from the belief mean.

``grid.line_of_sight`` blocks sight through the interior of an occupied cell (other than the
robot's and the object's own cells). Seen from the belief mean ``t``, an occupied cell ``O`` that
does not contain ``t`` subtends an open angle interval; a ray from ``t`` strictly inside it passes
through the interior of ``O`` (``O`` is convex), within ``r_far(O)`` (its farthest corner) of ``t``.
So every point ``p`` farther than ``r_far(O)`` from ``t`` on such a ray is out of sight of ``t``.

``shadow_table`` cuts the bearings from ``t`` into ``A`` equal bins and keeps, per bin, the smallest
``r_far`` of the cells whose interval (shrunk by a margin against float32 rounding) holds the whole
bin (``inf``: nothing known to block it). A robot whose position lies in the disc of radius ``R``
around a point ``rho`` away from ``t`` (``rho > R``) sees nothing if every bin the disc's bearings
touch is blocked nearer than ``rho - R`` (``shadowed``). Bins that straddle two cells' intervals
are left open, so the table only ever under-states the shadows, which keeps the bounds valid.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import chex
import jax
import jax.numpy as jnp
import numpy as np

from sb2g_jax.bnb_frame import sparse_max
from sb2g_jax.grid import OCCUPIED, OccupancyGrid

_INSIDE = 1e-3  # m: a ray counts as crossing a cell only if it passes this far inside its angle interval
_ANGLE = 1e-5  # rad: extra angular margin


class Sight(NamedTuple):
    """``sight_distance``'s moves-to-sight map with the grid's frame."""

    dist: chex.Array  # [H, W] int32
    origin: chex.Array  # [2]
    resolution: chex.Array  # []


class ShadowTable(NamedTuple):
    """Per-bin blocking distances around the belief mean (module docstring)."""

    table: chex.Array  # [LV, 2A] sparse range-max table of the blocking distance, bins repeated twice (wrap)
    target: chex.Array  # [2] planar belief mean
    bin_width: chex.Array  # [] rad


def shadow_table(grid: OccupancyGrid, target: chex.Array, num_bins: int) -> ShadowTable:
    """The blocking distance per bearing bin of ``target [2]`` (module docstring). ``num_bins`` static."""
    h, w = grid.data.shape[-2:]
    res = grid.resolution
    rows, cols = jnp.meshgrid(jnp.arange(h), jnp.arange(w), indexing="ij")
    x0 = grid.origin[0] + cols.reshape(-1) * res
    y0 = grid.origin[1] + rows.reshape(-1) * res
    corners = jnp.stack([jnp.stack([x0 + dx * res, y0 + dy * res], -1) for dx in (0, 1) for dy in (0, 1)], 1)
    rel = corners - target  # [M, 4, 2]
    dist = jnp.linalg.norm(rel, axis=-1)  # [M, 4]
    centre = jnp.stack([x0 + 0.5 * res, y0 + 0.5 * res], -1) - target
    a_c = jnp.arctan2(centre[:, 1], centre[:, 0])
    ang = jnp.mod(jnp.arctan2(rel[..., 1], rel[..., 0]) - a_c[:, None] + math.pi, 2 * math.pi) - math.pi
    near = jnp.maximum(jnp.min(dist, axis=-1) - res, 1e-3)  # below every interior point's distance
    shrink = _INSIDE / near + _ANGLE
    lo = a_c + jnp.min(ang, axis=-1) + shrink
    hi = a_c + jnp.max(ang, axis=-1) - shrink
    corner0 = jnp.stack([x0, y0], -1)
    inside = jnp.all((target >= corner0 - _INSIDE) & (target <= corner0 + res + _INSIDE), axis=-1)  # t's own cell
    occupied = (grid.data.reshape(-1) == OCCUPIED) & ~inside & (hi > lo)
    width = 2 * math.pi / num_bins
    # Bins [b w - pi, (b+1) w - pi] inside (lo, hi), with lo shifted into [-pi, pi) and bins counted on 2A.
    shift = jnp.where(lo < -math.pi, 2 * math.pi, 0.0)
    lo, hi = lo + shift, hi + shift
    first = jnp.ceil((lo + math.pi) / width).astype(jnp.int32)
    last = jnp.floor((hi + math.pi) / width).astype(jnp.int32) - 1  # inclusive
    ok = occupied & (last >= first)
    far = jnp.where(ok, jnp.max(dist, axis=-1) + _INSIDE, jnp.inf)
    blocked = _range_chmin(jnp.where(ok, first, 0), jnp.where(ok, last, -1), far, 2 * num_bins)
    blocked = jnp.minimum(blocked[:num_bins], blocked[num_bins:])
    doubled = jnp.concatenate([blocked, blocked])
    return ShadowTable(table=sparse_max(doubled), target=target, bin_width=jnp.float32(width))


def _range_chmin(first: chex.Array, last: chex.Array, value: chex.Array, size: int) -> chex.Array:
    """``out[b] = min(value[i] for i with first[i] <= b <= last[i])`` (``inf`` if none). ``[size]``.

    Each range is covered by two blocks of length ``2^l`` (``l = floor(log2(len))``), scattered into a
    table of levels and pushed down level by level."""
    levels = max(1, int(math.ceil(math.log2(size))) + 1)
    length = jnp.maximum(last - first + 1, 1)
    lvl = jnp.floor(jnp.log2(length.astype(jnp.float32))).astype(jnp.int32)
    lvl = jnp.where(2 ** (lvl + 1) <= length, lvl + 1, jnp.where(2 ** lvl > length, lvl - 1, lvl))  # float safety
    value = jnp.where(last >= first, value, jnp.inf)
    table = jnp.full((levels, size + 1), jnp.inf)
    table = table.at[lvl, jnp.clip(first, 0, size)].min(value)
    table = table.at[lvl, jnp.clip(last - 2 ** lvl + 1, 0, size)].min(value)
    for level in range(levels - 1, 0, -1):
        half = 2 ** (level - 1)
        top = table[level]
        below = jnp.minimum(table[level - 1], top)
        below = below.at[half:].min(top[:-half] if half < size + 1 else jnp.inf)
        table = table.at[level - 1].set(below)
    return table[0, :size]


def _dark_cells(grid: OccupancyGrid, shadow: ShadowTable, max_range: chex.Array, dz: chex.Array) -> chex.Array:
    """``[H, W]`` bool: no point of the cell sees the target (every bin its bearings touch is blocked nearer than
    its nearest point, or that point is beyond ``max_range``)."""
    h, w = grid.data.shape[-2:]
    res = grid.resolution
    rows, cols = jnp.meshgrid(jnp.arange(h), jnp.arange(w), indexing="ij")
    centre = jnp.stack([grid.origin[0] + (cols + 0.5) * res, grid.origin[1] + (rows + 0.5) * res], -1)
    return _disc_dark(shadow, centre.reshape(-1, 2), res / math.sqrt(2.0) + _INSIDE, max_range, dz).reshape(h, w)


def _disc_dark(shadow: ShadowTable, centre: chex.Array, radius, max_range, dz) -> chex.Array:
    """Whether no point of the discs (``centre [M, 2]``, ``radius``) sees the target. ``[M]``."""
    rel = centre - shadow.target
    rho = jnp.linalg.norm(rel, axis=-1)
    num = shadow.table.shape[-1] // 2
    half = jnp.arcsin(jnp.clip(radius / jnp.maximum(rho, 1e-9), 0.0, 1.0)) + _ANGLE
    a = jnp.arctan2(rel[:, 1], rel[:, 0])
    first = jnp.floor((a - half + math.pi) / shadow.bin_width).astype(jnp.int32)
    last = jnp.floor((a + half + math.pi) / shadow.bin_width).astype(jnp.int32)
    wrap = jnp.where(first < 0, num, 0)
    first, last = jnp.clip(first + wrap, 0, 2 * num - 1), jnp.clip(last + wrap, 0, 2 * num - 1)
    length = last - first + 1
    level = jnp.sum(length[:, None] >= 2 ** jnp.arange(1, shadow.table.shape[0]), axis=-1)  # floor(log2)
    worst = jnp.maximum(shadow.table[level, first], shadow.table[level, last - 2 ** level + 1])
    wide = (rho <= radius) | (half >= 0.5 * math.pi)
    far = jnp.hypot(jnp.maximum(rho - radius, 0.0), dz) > max_range * (1.0 + 1e-5) + _INSIDE
    return far | (~wide & (worst < rho - radius))


def sight_distance(grid: OccupancyGrid, target: chex.Array, dz: chex.Array, max_range: chex.Array,
                   num_bins: int, cap: int) -> Sight:
    """``[H, W]`` int32: the fewest 8-neighbour moves through free cells from each cell to a cell some point of
    which may see ``target [2]`` (0 for such a cell itself, free or not; ``cap`` meaning ``cap`` or more).

    A robot step of length ``<= l`` passes through a monotone chain of free cells (``segment_free``; its start
    cell is not checked), 4-connected but for exact corner crossings. Between two crossings of one axis's
    grid lines a straight segment crosses the other axis's at least once (or the roles swap), so merging
    each minority move with a neighbouring majority move leaves a path of king moves through chain cells of
    ``max(|di|, |dj|) <= floor(l / res) + 1`` moves: a node whose cell reads ``D`` sees nothing before its
    ``ceil(D / that)``-th step."""
    dark = _dark_cells(grid, shadow_table(grid, target, num_bins), max_range, dz)
    free = grid.data == 0
    big = jnp.int32(cap)
    dist = jnp.where(~dark & free, 0, big)

    def relax(d, _):
        padded = jnp.pad(d, 1, constant_values=cap)
        near = jax.lax.reduce_window(padded, np.int32(cap), jax.lax.min, (3, 3), (1, 1), "VALID")
        return jnp.where(free, jnp.minimum(d, jnp.minimum(near + 1, big)), d), None

    dist, _ = jax.lax.scan(relax, dist, None, length=cap)
    padded = jnp.pad(dist, 1, constant_values=cap)
    near = jax.lax.reduce_window(padded, np.int32(cap), jax.lax.min, (3, 3), (1, 1), "VALID")
    start = jnp.minimum(near + 1, big)  # a start cell that is not free can still be left
    return Sight(dist=jnp.where(~dark, 0, jnp.where(free, dist, start)), origin=grid.origin,
                 resolution=grid.resolution)


def first_visible_step(sight: Sight, position: chex.Array, depth, step_max: chex.Array, horizon: int) -> chex.Array:
    """The first step ``m > depth`` at which a robot at ``position [2]`` (step ``depth``) may see the target
    (``horizon + 1``: none), ``[]`` int32: at least ``ceil(D / per_step)`` steps with ``D`` its cell's
    ``sight.dist`` (a lower bound when ``D`` is the cap) and ``per_step = floor(l_max / res) + 1``."""
    per_step = jnp.floor(step_max * (1.0 + 1e-5) / sight.resolution).astype(jnp.int32) + 1
    rc = jnp.floor((position - sight.origin) / sight.resolution).astype(jnp.int32)[::-1]
    h, w = sight.dist.shape
    on = (rc[0] >= 0) & (rc[0] < h) & (rc[1] >= 0) & (rc[1] < w)
    d = jnp.where(on, sight.dist[jnp.clip(rc[0], 0, h - 1), jnp.clip(rc[1], 0, w - 1)], 0)
    steps = jnp.maximum(1, (d + per_step - 1) // per_step)
    return jnp.minimum(depth + steps, horizon + 1).astype(jnp.int32)
