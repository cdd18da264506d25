"""Raster algorithms on boolean cell masks (NumPy, vectorised; no SciPy), for building worlds.

Connected components, shifts, erosion by a disc, bounded dilation, row runs and the box cover of
occupied cells (the simulator's wall boxes). They run outside ``jit``: worlds are data built once,
not kernels. Cell ``(r, c)`` covers ``x in origin[0] + c * res + [0, res)``, ``y in origin[1] + r *
res + [0, res)`` (DESIGN.md section 6).
"""

from __future__ import annotations

import math

import numpy as np

def components(mask: np.ndarray) -> np.ndarray:
    """4-connected component labels of ``mask [H, W]``: the smallest flat index of the component, -1 off mask.

    Label propagation with pointer jumping (hook roots to the smaller root across every edge, then
    compress), which converges in a few rounds; fully vectorised.
    """
    h, w = mask.shape
    idx = np.arange(h * w, dtype=np.int64).reshape(h, w)
    eh = mask[:, :-1] & mask[:, 1:]
    ev = mask[:-1, :] & mask[1:, :]
    u = np.concatenate([idx[:, :-1][eh], idx[:-1, :][ev]])
    v = np.concatenate([idx[:, 1:][eh], idx[1:, :][ev]])
    parent = idx.ravel().copy()
    while u.size:
        pu, pv = parent[u], parent[v]
        diff = pu != pv
        if not diff.any():
            break
        pu, pv = pu[diff], pv[diff]
        m = np.minimum(pu, pv)
        np.minimum.at(parent, pu, m)
        np.minimum.at(parent, pv, m)
        while True:
            nxt = parent[parent]
            if np.array_equal(nxt, parent):
                break
            parent = nxt
        u, v = u[diff], v[diff]
    labels = parent.reshape(h, w)
    return np.where(mask, labels, -1)


def shift(a: np.ndarray, dr: int, dc: int, fill) -> np.ndarray:
    """``out[r, c] = a[r + dr, c + dc]`` with ``fill`` beyond the edges."""
    h, w = a.shape
    out = np.full_like(a, fill)
    r0, r1 = max(0, -dr), min(h, h - dr)
    c0, c1 = max(0, -dc), min(w, w - dc)
    if r0 < r1 and c0 < c1:
        out[r0:r1, c0:c1] = a[r0 + dr:r1 + dr, c0 + dc:c1 + dc]
    return out


def erode(free: np.ndarray, radius_m: float, res: float) -> np.ndarray:
    """Free cells whose centre is at least ``radius_m`` from every non-free cell square and the grid edge."""
    k = int(math.ceil(radius_m / res + 0.5))
    blocked = np.pad(~free, k, constant_values=True)
    h, w = free.shape
    out = np.zeros_like(free)
    for dr in range(-k, k + 1):
        for dc in range(-k, k + 1):
            dist = res * math.hypot(max(0.0, abs(dr) - 0.5), max(0.0, abs(dc) - 0.5))
            if dist < radius_m:
                out |= blocked[k + dr:k + dr + h, k + dc:k + dc + w]
    return free & ~out


def dilate_within(seed: np.ndarray, allowed: np.ndarray, steps: int) -> np.ndarray:
    """Cells of ``allowed`` within ``steps`` 4-connected steps (through ``allowed``) of ``seed``."""
    cur = seed & allowed
    for _ in range(steps):
        grown = cur | shift(cur, 1, 0, False) | shift(cur, -1, 0, False) | shift(cur, 0, 1, False) \
            | shift(cur, 0, -1, False)
        grown &= allowed
        if np.array_equal(grown, cur):
            break
        cur = grown
    return cur


def runs_along_rows(mask: np.ndarray):
    """Maximal runs of True in each row: arrays (row, c0, c1) with c1 exclusive, row-major order."""
    h, w = mask.shape
    pad = np.zeros((h, w + 2), dtype=np.int8)
    pad[:, 1:-1] = mask
    d = np.diff(pad, axis=1)
    rs, c0 = np.nonzero(d == 1)
    _, c1 = np.nonzero(d == -1)
    return rs, c0, c1


def run_extent(mask: np.ndarray):
    """Per cell of ``mask [H, W]``, the start and (exclusive) end column of its row run; -1 off the mask."""
    r, c0, c1 = runs_along_rows(mask)
    lens = c1 - c0
    start = np.full(mask.shape, -1, np.int64)
    end = np.full(mask.shape, -1, np.int64)
    if lens.size:
        rows = np.repeat(r, lens)
        first = np.repeat(c0, lens)
        cols = first + np.arange(lens.sum()) - np.repeat(np.cumsum(lens) - lens, lens)
        start[rows, cols] = first
        end[rows, cols] = np.repeat(c1, lens)
    return start, end


def _boxes_rows(mask: np.ndarray) -> np.ndarray:
    """Cell boxes (r0, c0, r1, c1), exclusive ends: row runs merged across rows when identical."""
    r, c0, c1 = runs_along_rows(mask)
    if r.size == 0:
        return np.zeros((0, 4), dtype=np.int64)
    order = np.lexsort((r, c1, c0))
    r, c0, c1 = r[order], c0[order], c1[order]
    new = np.ones(r.size, dtype=bool)
    new[1:] = (c0[1:] != c0[:-1]) | (c1[1:] != c1[:-1]) | (r[1:] != r[:-1] + 1)
    first = np.nonzero(new)[0]
    last = np.r_[first[1:] - 1, r.size - 1]
    return np.stack([r[first], c0[first], r[last] + 1, c1[first]], axis=1)


def wall_boxes_cells(occupied: np.ndarray) -> np.ndarray:
    """Disjoint cell rectangles ``[N, 4]`` (r0, c0, r1, c1), ends exclusive, whose union is ``occupied [H, W]``."""
    occupied = np.asarray(occupied, dtype=bool)
    by_rows = _boxes_rows(occupied)
    by_cols = _boxes_rows(occupied.T)[:, [1, 0, 3, 2]]
    boxes = by_rows if len(by_rows) <= len(by_cols) else by_cols
    return boxes[np.lexsort((boxes[:, 1], boxes[:, 0]))]


def boxes_to_world(cells: np.ndarray, res: float, origin) -> np.ndarray:
    """Cell rectangles (r0, c0, r1, c1) -> metric (x0, y0, x1, y1)."""
    ox, oy = float(origin[0]), float(origin[1])
    return np.stack([ox + cells[:, 1] * res, oy + cells[:, 0] * res, ox + cells[:, 3] * res,
                     oy + cells[:, 2] * res], axis=1)


def rasterize_boxes(boxes, mask, shape, resolution, origin) -> np.ndarray:
    """Cells ``[H, W]`` bool covered by the boxes ``[NB, 4]`` where ``mask [NB]`` (the inverse of the box cover)."""
    out = np.zeros(shape, dtype=bool)
    res = float(resolution)
    ox, oy = float(np.asarray(origin)[0]), float(np.asarray(origin)[1])
    for x0, y0, x1, y1 in np.asarray(boxes, dtype=np.float64)[np.asarray(mask, dtype=bool)]:
        c0, c1 = int(round((x0 - ox) / res)), int(round((x1 - ox) / res))
        r0, r1 = int(round((y0 - oy) / res)), int(round((y1 - oy) / res))
        out[r0:r1, c0:c1] = True
    return out


def cell_of(xy, res, origin) -> tuple[int, int]:
    """The cell ``(row, col)`` holding the point ``xy`` (may lie off the grid)."""
    return (int(math.floor((xy[1] - origin[1]) / res)), int(math.floor((xy[0] - origin[0]) / res)))


__all__ = ["components", "shift", "erode", "dilate_within", "runs_along_rows", "run_extent", "wall_boxes_cells",
           "boxes_to_world", "rasterize_boxes", "cell_of"]
