"""The robot-frame bound of ``sb2g_jax.bnb``: a dynamic programme over where the target lies in the robot's frame.

The geometry of an observation (distance, bearing, off-axis angle, field of view; not occlusion)
depends on the pose ``x`` only through ``z = Rot(-yaw) (mean - p)[:2]``, the belief mean in the
robot frame (the height difference ``dz`` is fixed: primitives are planar). A primitive with body
displacement ``e_i`` and turn ``psi_i`` maps it exactly to ``z' = Rot(-psi_i) (z - e_i)``, whatever
the pose. So the coupled pose bound's step gain ``G_m(x) = mean_s (-g_s) a_s,m(x)`` (``bnb`` module
docstring) is bounded by a function of ``z``, and the most the steps ``j+1..T`` can gain from a pose
at step ``j`` is bounded by a backward programme over a square grid of ``z`` cells (side ``c``,
``C x C`` cells centred on the robot):

* ``F_m(cell)``: an upper bound of ``G_m`` over every ``z`` of the cell: each sample's largest
  precision over the cell's distances ``[d_c - c/sqrt2, d_c + c/sqrt2]`` (``d_c`` its centre's 3-D
  distance; ``hypot`` is 1-Lipschitz in the planar distance) at the smallest off-axis angle of its
  bearings ``beta_lo = max(beta(phi_c) - delta, 0)``, ``delta = asin(min(1, (c/sqrt2) / |z_c|))``
  (``beta`` is 1-Lipschitz in the bearing), the angle rounded down to a table of ``Q`` angles;
  0 where no bearing of the cell is in a camera cone. The sigma of a detection is
  ``sigma_pd d + sigma_pb beta + sigma_pl gamma_j``, so this only adds ``sigma_pb beta_lo`` to the
  distance-only bound.
* ``V_T = 0``; ``V_j(cell) = max_i D_{j+1}(cell(z'_i))`` with ``z'_i`` the image of the cell centre,
  ``W = F + V`` and ``D`` its 3 x 3 dilation: the image of the cell is inside the disc of radius
  ``c/sqrt2 < c`` around ``z'_i``, which lies in the 3 x 3 cells around ``cell(z'_i)``. Images off
  the grid take ``max(outside, D(clipped cell))``.
* ``outside_j``: a bound for every ``z`` off the grid (planar distance ``>= C c / 2``), the
  distance-only chain of ``bnb`` (``F + Q`` maxed over its bins at or beyond that distance).

A node at depth ``k`` reads ``min(V_k(cell(z_k)), max_i W_{k+1}(cell(z'_i)))`` (one step through its
children's exact ``z``), or the chain's bound off the grid. Every piece is an upper bound of the
true gain, so the pose bound stays valid; only its tightness depends on ``c``, ``C`` and ``Q``.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import chex
import jax
import jax.numpy as jnp

_ANGLE_MARGIN = 1e-4  # rad, widens every bearing interval against float32 rounding
_DIST_MARGIN = 1e-4  # m


class FrameTables(NamedTuple):
    """The robot-frame programme of one planning call (module docstring). ``G`` supporting lines."""

    value: chex.Array  # [G, T+1, C, C] V_j: bound on the weighted gain of steps j+1..T
    total: chex.Array  # [G, T+1, C, C] W_j = F_j + V_j (F_0 = 0)
    outside: chex.Array  # [G, T+1] bound on W_j for every z off the grid
    cell: chex.Array  # [] cell side (m)


def relative_target(pose: chex.Array, mean: chex.Array) -> chex.Array:
    """The belief mean's planar position in the frame of ``pose [4]``. ``[2]``."""
    rel = mean[:2] - pose[:2]
    c, s = jnp.cos(pose[3]), jnp.sin(pose[3])
    return jnp.stack([c * rel[0] + s * rel[1], c * rel[1] - s * rel[0]])


def moved(z: chex.Array, ends: chex.Array, turns: chex.Array) -> chex.Array:
    """``z [..., 2]`` after each primitive (body displacement ``ends [n, 2]``, turn ``turns [n]``). ``[..., n, 2]``."""
    d = z[..., None, :] - ends
    c, s = jnp.cos(turns), jnp.sin(turns)
    return jnp.stack([c * d[..., 0] + s * d[..., 1], c * d[..., 1] - s * d[..., 0]], axis=-1)


def cell_index(z: chex.Array, cells: int, cell: chex.Array) -> tuple[chex.Array, chex.Array]:
    """Flat cell index ``[...]`` of ``z [..., 2]`` (clipped to the grid) and whether it is on the grid."""
    ij = jnp.floor(z / cell + cells / 2).astype(jnp.int32)
    on = jnp.all((ij >= 0) & (ij < cells), axis=-1)
    ij = jnp.clip(ij, 0, cells - 1)
    return ij[..., 0] * cells + ij[..., 1], on


def _cell_centres(cells: int, cell: chex.Array) -> chex.Array:
    idx = (jnp.arange(cells, dtype=jnp.float32) + 0.5 - cells / 2) * cell
    x, y = jnp.meshgrid(idx, idx, indexing="ij")
    return jnp.stack([x.reshape(-1), y.reshape(-1)], axis=-1)  # [C*C, 2], flat index i * C + j


def _off_axis_lo(params, z: chex.Array, cell: chex.Array) -> tuple[chex.Array, chex.Array]:
    """Smallest off-axis angle over the cells centred at ``z [M, 2]`` and whether any bearing is in a cone."""
    r = jnp.linalg.norm(z, axis=-1)
    half_diag = cell / math.sqrt(2.0)
    delta = jnp.arcsin(jnp.clip(half_diag / jnp.maximum(r, 1e-9), 0.0, 1.0)) + _ANGLE_MARGIN
    delta = jnp.where(r <= half_diag, math.pi, delta)  # the cell holds the robot: any bearing
    phi = jnp.arctan2(z[:, 1], z[:, 0])
    off = jnp.abs(jnp.mod(phi[:, None] - params.cam_yaw + math.pi, 2 * math.pi) - math.pi)  # [M, C]
    off_lo = jnp.maximum(off - delta[:, None], 0.0)
    return jnp.min(off_lo, axis=-1), jnp.any(off_lo <= params.cam_half_fov, axis=-1)


def step_gains(params, neg_slope: chex.Array, can: chex.Array, s0: chex.Array, width: chex.Array,
               cells: int, cell: chex.Array, dz: chex.Array, num_angles: int) -> chex.Array:
    """``F [G, T, C*C]``: the most weighted gain of each step from any ``z`` of each cell (module docstring).

    ``neg_slope [G, K]`` the supporting lines' ``-g_s``; ``can [K, T, B]`` / ``s0 [K, T, B]`` whether sample
    ``s`` can detect at step ``m`` from a distance in bin ``b`` (width ``width``, over ``[0, max_range]``)
    and the smallest ``sigma_pd d + sigma_pl gamma`` there.
    """
    fov = jnp.max(params.cam_half_fov)
    angles = fov * jnp.arange(num_angles, dtype=jnp.float32) / num_angles  # lower ends of the angle bins
    sig = s0[..., None] + params.sigma_pb * angles  # [K, T, B, Q]
    info = jnp.where(can[..., None], 1.0 / (sig * sig), 0.0)
    table = jnp.einsum("gk,ktbq->gtbq", neg_slope, info) / can.shape[0]  # [G, T, B, Q]
    half = jnp.ceil((cell / math.sqrt(2.0) + _DIST_MARGIN) / width).astype(jnp.int32) + 1
    table = _window_max_axis(table, half, axis=2)
    table = jnp.concatenate([table, jnp.zeros_like(table[:, :, :1])], axis=2)  # bin B: beyond range
    z = _cell_centres(cells, cell)
    d = jnp.hypot(jnp.linalg.norm(z, axis=-1), dz)
    b = jnp.minimum(jnp.floor(d / width), table.shape[2] - 1).astype(jnp.int32)
    beta_lo, in_cone = _off_axis_lo(params, z, cell)
    q = jnp.clip(jnp.floor(beta_lo / fov * num_angles), 0, num_angles - 1).astype(jnp.int32)
    return jnp.where(in_cone, table[:, :, b, q], 0.0)  # [G, T, M]


def sparse_max(values: chex.Array) -> chex.Array:
    """Sparse table of range maxima along the last axis: ``[..., B] -> [..., LV, B]``, level ``l`` holding
    ``max(values[..., i : i + 2^l])`` (clipped at the end)."""
    levels, span = [values], 1
    while span < values.shape[-1]:
        prev = levels[-1]
        shifted = jnp.concatenate([prev[..., span:], jnp.broadcast_to(prev[..., -1:], prev.shape[:-1] + (span,))],
                                  axis=-1)
        levels.append(jnp.maximum(prev, shifted))
        span *= 2
    return jnp.stack(levels, axis=-2)


def window_max(values: chex.Array, half: chex.Array) -> chex.Array:
    """``out[..., b] = max(values[..., b - half : b + half + 1])`` (clipped to the axis). ``[..., B]``; ``half``
    a traced int32 ``[]``."""
    size = values.shape[-1]
    table = sparse_max(values)  # [..., LV, B]
    idx = jnp.arange(size)
    lo, hi = jnp.maximum(idx - half, 0), jnp.minimum(idx + half, size - 1)
    level = jnp.sum((hi - lo + 1)[:, None] >= 2 ** jnp.arange(1, table.shape[-2]), axis=-1)  # floor(log2(len)) [B]
    return jnp.maximum(table[..., level, lo], table[..., level, hi - 2 ** level + 1])


def _window_max_axis(values: chex.Array, half: chex.Array, axis: int) -> chex.Array:
    return jnp.moveaxis(window_max(jnp.moveaxis(values, axis, -1), half), -1, axis)


def _dilate(w: chex.Array, pad: chex.Array, cells: int) -> chex.Array:
    """3 x 3 max-dilation of ``w [G, C*C]``, cells off the grid counting as ``pad [G]``."""
    grid = w.reshape(w.shape[0], cells, cells)
    padded = jnp.pad(grid, ((0, 0), (1, 1), (1, 1)))
    padded = padded.at[:, 0, :].set(pad[:, None]).at[:, -1, :].set(pad[:, None])
    padded = padded.at[:, :, 0].set(pad[:, None]).at[:, :, -1].set(pad[:, None])
    out = jax.lax.reduce_window(padded, -jnp.inf, jax.lax.max, (1, 3, 3), (1, 1, 1), "VALID")
    return out.reshape(w.shape)


def frame_tables(gains: chex.Array, outside: chex.Array, ends: chex.Array, turns: chex.Array, cells: int,
                 cell: chex.Array) -> FrameTables:
    """The backward programme (module docstring) from ``gains = F [G, T, C*C]`` (steps 1..T) and
    ``outside [G, T+1]`` (bound on ``W_j`` off the grid, ``j = 0..T``)."""
    z = _cell_centres(cells, cell)
    img, on = cell_index(moved(z, ends, turns), cells, cell)  # [M, n]
    num_g, horizon, m = gains.shape

    def back(nxt_total, j):  # nxt_total: W_{j+1} [G, M]
        dil = _dilate(nxt_total, outside[:, j + 1], cells)
        reach = jnp.where(on[None], dil[:, img], jnp.maximum(dil[:, img], outside[:, j + 1, None, None]))
        value = jnp.max(reach, axis=-1)  # V_j [G, M]
        step = jnp.where(j > 0, gains[:, jnp.maximum(j - 1, 0)], 0.0)
        return value + step, (value, value + step)

    last = gains[:, -1]  # W_T = F_T
    _, (values, totals) = jax.lax.scan(back, last, jnp.arange(horizon - 1, -1, -1))
    values = jnp.concatenate([values[::-1], jnp.zeros((1, num_g, m))], axis=0)  # j = 0..T
    totals = jnp.concatenate([totals[::-1], last[None]], axis=0)
    return FrameTables(value=jnp.moveaxis(values, 0, 1).reshape(num_g, horizon + 1, cells, cells),
                       total=jnp.moveaxis(totals, 0, 1).reshape(num_g, horizon + 1, cells, cells),
                       outside=outside, cell=jnp.asarray(cell, jnp.float32))


def node_gain(tables: FrameTables, z: chex.Array, depth, ends: chex.Array, turns: chex.Array,
              fallback: chex.Array) -> chex.Array:
    """The most weighted gain ``[G]`` of the steps after a node at ``depth`` whose target is at ``z [2]``.

    ``fallback [G]`` is the distance chain's bound, used when ``z`` is off the grid."""
    cells = tables.value.shape[-1]
    num_g = tables.value.shape[0]
    flat_v = tables.value.reshape(num_g, tables.value.shape[1], -1)
    flat_w = tables.total.reshape(num_g, tables.total.shape[1], -1)
    i, on = cell_index(z, cells, tables.cell)
    here = jnp.where(on, flat_v[:, depth, i], fallback)
    nxt = jnp.minimum(depth + 1, tables.value.shape[1] - 1)
    j, on_j = cell_index(moved(z, ends, turns), cells, tables.cell)  # [n]
    ahead = jnp.where(on_j[None], flat_w[:, nxt, j], tables.outside[:, nxt, None])
    return jnp.minimum(here, jnp.max(ahead, axis=-1))
