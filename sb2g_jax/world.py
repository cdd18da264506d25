"""Worlds: true floor plans (procedural office, ROS map_server maps) and the objects in them.

A ``World`` is the simulator's ground truth (DESIGN.md sections 3 and 8), unknown to the robot: a
binary occupancy grid per floor, wall boxes for the physics model, and up to ``O`` objects with
their hidden attributes. All fields are arrays of fixed, padded shapes, so worlds of one size class
stack and ``vmap``; ``pad_world`` / ``stack_worlds`` bring different floor plans to one size.

Generation and loading run in NumPy, outside ``jit`` (they build data, they are not kernels). They
are driven by a JAX key: the key's bits seed a ``numpy.random.Generator``, so the same key gives
the same world bit for bit and the key is consumed.

Choices (the paper and DESIGN.md leave these open):

* **Truth has no unknown.** ``occupancy`` holds 0 (free) and 1 (occupied). Unknown cells of a ROS
  map become occupied: the robot can neither see nor go where the map maker never saw.
* **Reachability.** The robot (Spot, about 1.1 m x 0.5 m) is a disc of radius ``clearance``
  (default 0.35 m) for connectivity: a free cell is *traversable* if no occupied cell (or the grid
  edge) comes closer than ``clearance`` to its centre. The *reachable set* of a floor is the
  4-connected component of traversable cells containing the start pose (floor 0) or the top or
  bottom of a staircase whose other end is reachable. An object is *reachable* if its cell is
  free and within ``REACH_M`` = 1 m (counted as 4-connected steps through free cells, so never
  through a wall) of the reachable set. ``reachability(world)`` computes all of this; the
  generators verify it and regenerate (office) or raise (maps).
* **Objects.** Slots ``[0, O)`` in class order: fire extinguishers, doors, stairs, distractors
  (class ``OTHER``, placed like extinguishers), then padding (``obj_mask`` False, class ``OTHER``,
  zeros). ``obj_pos`` z is ``floor * floor_height`` plus the mounting height: 1.0 m for an
  extinguisher and a door's centre, 0.5 to 1.5 m for a distractor, 0 for a stair's bottom.
  An extinguisher or distractor hangs on a wall: its cell is free with exactly one occupied
  4-neighbour on a straight wall, its xy lies in that free cell 0.1 cell from the wall face, and
  ``obj_yaw`` is the wall normal pointing into the free space. A door stands in a doorway (free
  cells, centred in the gap), ``obj_yaw`` is the door's normal (office: out of the room into the
  corridor; maps: one of the two normals, by key). Doors do not block motion: in the simulation a
  door is an object to inspect, its state (``door_open``, ``door_width``) a hidden attribute;
  ``door_open_prob`` defaults to 0 (the paper's closed doors). A staircase object is its bottom
  (z = floor's height), ``obj_yaw`` the climbing direction, ``stair_top`` the pose (x, y, z, yaw)
  reached on the next floor, ``stair_length`` the horizontal run and ``stair_width`` its width.
  The simulator's detector also shows the top end from the floor above (``sim``), so a staircase
  can be found and traversed downwards as well.
  The stairwell (the stair's rectangle) is free on every floor, so the floor above can be walked
  over it: a 2-D abstraction. ``gauge_pressure`` (bar) is drawn in the green zone [12, 15] with
  probability 0.8, else in [0, 10] (under-charged); 0 for non-extinguishers.
* **Wall boxes.** ``wall_boxes[f]`` are axis-aligned rectangles (x0, y0, x1, y1) whose union is
  exactly the occupied cells of floor ``f`` (disjoint): maximal runs of occupied cells along rows
  merged across consecutive rows when identical, or the same along columns, whichever gives fewer.
* **ROS maps.** See ``from_ros_map``; the YAML parser reads map_server's flat ``key: value`` files
  (comments, quoted strings, inline lists), so PyYAML is not needed.
"""

from __future__ import annotations

import math
import os
import pathlib
import warnings
from typing import Any, Sequence

import chex
import jax
import jax.numpy as jnp
import numpy as np

from sb2g_jax.config import CLASS_NAMES, DOOR, FIRE_EXTINGUISHER, OTHER, STAIRS
from sb2g_jax.grid import OccupancyGrid

# Robot clearance radius for connectivity (m): Spot is about 1.1 m x 0.5 m.
ROBOT_CLEARANCE = 0.35
# An object is reachable if it lies within this many metres (through free cells) of where the robot can be.
REACH_M = 1.0
# Mounting heights (m above the floor).
EXTINGUISHER_HEIGHT = 1.0
DOOR_HEIGHT = 1.0
DISTRACTOR_HEIGHT_RANGE = (0.5, 1.5)
# Gauge readings (bar): green zone, and the under-charged range drawn with probability 1 - GAUGE_OK_PROB.
GAUGE_OK_RANGE = (12.0, 15.0)
GAUGE_LOW_RANGE = (0.0, 10.0)
GAUGE_OK_PROB = 0.8
# Minimum distance between two wall-mounted objects, and from a wall object to a doorway or stairwell (m).
WALL_OBJECT_SPACING = 2.0
DOORWAY_KEEPOUT = 1.0
# Default padded sizes.
MAX_OBJECTS = 16
OFFICE_MAX_WALL_BOXES = 96
# ROS map defaults.
# Default world cell size for ROS maps (m): the office's. The closed loop's cell counts are tuned at
# 0.25 m (episode.config_for scales them for finer worlds), and a finer grid costs its square in
# cells and 3-10x the wall boxes the simulator ray-casts (willow_garage_office: 4601 boxes a floor
# at 0.1 m, 1450 at 0.25 m); thin walls survive the resampling (any occupied pixel occupies its cell).
ROS_DEFAULT_RESOLUTION = 0.25
ROS_CROP_MARGIN = 0.5
ROS_DOOR_WIDTH_RANGE = (0.8, 1.6)
ROS_FALLBACK_DOOR_WIDTH = (0.8, 2.5)  # m: fallback door sites (room entrances, corridors)
ROS_STAIR_LENGTH = 3.0
ROS_STAIR_WIDTH = 1.2

_FREE, _OCC, _UNKNOWN = 0, 1, -1
_SHARED_MAPS = pathlib.Path(__file__).resolve().parents[2] / "shared" / "maps"


@chex.dataclass(frozen=True)
class World:
    """Ground truth of one building. ``F`` floors of ``H x W`` cells, ``O`` object slots, ``NB`` boxes per floor.

    Structural sizes live in the shapes; every field is an array, so worlds stack and vmap.
    """

    occupancy: chex.Array  # [F, H, W] int8: 0 free, 1 occupied (no unknown in the truth)
    floor_mask: chex.Array  # [F] bool: real floor (False: padding floor, all occupied)
    resolution: chex.Array  # [] metres per cell, shared by floors
    origin: chex.Array  # [2] world (x, y) of the corner of cell (0, 0), shared by floors
    floor_height: chex.Array  # [] metres from one floor to the next; floor f has z = f * floor_height
    start_pose: chex.Array  # [4] robot start (x, y, z, yaw), on floor 0
    obj_pos: chex.Array  # [O, 3] object position (x, y, z); z = floor * floor_height + mounting height
    obj_yaw: chex.Array  # [O] extinguisher facing (wall normal into free space), door normal, stair climbing direction
    obj_class: chex.Array  # [O] int32 class (FIRE_EXTINGUISHER, DOOR, STAIRS, OTHER); OTHER for padding
    obj_floor: chex.Array  # [O] int32 floor of the object (a stair's bottom floor)
    obj_mask: chex.Array  # [O] bool: slot holds an object
    gauge_pressure: chex.Array  # [O] extinguisher gauge reading (bar); 0 for other slots
    door_open: chex.Array  # [O] bool: door state (False for other slots)
    door_width: chex.Array  # [O] doorway width (m); 0 for other slots
    stair_top: chex.Array  # [O, 4] pose (x, y, z, yaw) at the top landing after climbing; 0 for other slots
    stair_length: chex.Array  # [O] horizontal run of the staircase (m); 0 for other slots
    stair_width: chex.Array  # [O] width of the staircase (m); 0 for other slots
    wall_boxes: chex.Array  # [F, NB, 4] (x0, y0, x1, y1) rectangles covering exactly the occupied cells
    wall_mask: chex.Array  # [F, NB] bool: box in use (padding boxes are zeros)

    @property
    def num_floors(self) -> int:
        return int(self.occupancy.shape[-3])

    @property
    def shape(self) -> tuple[int, int]:
        return tuple(self.occupancy.shape[-2:])

    @property
    def max_objects(self) -> int:
        return int(self.obj_mask.shape[-1])

    @property
    def max_wall_boxes(self) -> int:
        return int(self.wall_mask.shape[-1])

    def grid(self, floor) -> OccupancyGrid:
        """The ``OccupancyGrid`` of one floor; ``floor`` may be a traced integer."""
        return OccupancyGrid(data=jnp.asarray(self.occupancy)[floor], resolution=jnp.asarray(self.resolution),
                             origin=jnp.asarray(self.origin))


# ----------------------------------------------------------------------------------------------
# Randomness


def _rng(key) -> np.random.Generator:
    """A NumPy generator seeded by the bits of a JAX key (typed or raw uint32), or by an int."""
    if isinstance(key, (int, np.integer)):
        return np.random.default_rng(int(key))
    key = jnp.asarray(key) if not hasattr(key, "dtype") else key
    if jnp.issubdtype(key.dtype, jax.dtypes.prng_key):
        key = jax.random.key_data(key)
    bits = np.asarray(key).astype(np.uint32).ravel()
    if bits.size == 0:
        raise ValueError("key must be a JAX PRNG key")
    return np.random.default_rng([int(b) for b in bits])


# ----------------------------------------------------------------------------------------------
# Grid algorithms (NumPy, vectorised; no SciPy)


def _components(mask: np.ndarray) -> np.ndarray:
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


def _shift(a: np.ndarray, dr: int, dc: int, fill) -> np.ndarray:
    """``out[r, c] = a[r + dr, c + dc]`` with ``fill`` beyond the edges."""
    h, w = a.shape
    out = np.full_like(a, fill)
    r0, r1 = max(0, -dr), min(h, h - dr)
    c0, c1 = max(0, -dc), min(w, w - dc)
    if r0 < r1 and c0 < c1:
        out[r0:r1, c0:c1] = a[r0 + dr:r1 + dr, c0 + dc:c1 + dc]
    return out


def _erode(free: np.ndarray, radius_m: float, res: float) -> np.ndarray:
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


def _dilate_within(seed: np.ndarray, allowed: np.ndarray, steps: int) -> np.ndarray:
    """Cells of ``allowed`` within ``steps`` 4-connected steps (through ``allowed``) of ``seed``."""
    cur = seed & allowed
    for _ in range(steps):
        grown = cur | _shift(cur, 1, 0, False) | _shift(cur, -1, 0, False) | _shift(cur, 0, 1, False) \
            | _shift(cur, 0, -1, False)
        grown &= allowed
        if np.array_equal(grown, cur):
            break
        cur = grown
    return cur


def _runs_along_rows(mask: np.ndarray):
    """Maximal runs of True in each row: arrays (row, c0, c1) with c1 exclusive, row-major order."""
    h, w = mask.shape
    pad = np.zeros((h, w + 2), dtype=np.int8)
    pad[:, 1:-1] = mask
    d = np.diff(pad, axis=1)
    rs, c0 = np.nonzero(d == 1)
    _, c1 = np.nonzero(d == -1)
    return rs, c0, c1


def _boxes_rows(mask: np.ndarray) -> np.ndarray:
    """Cell boxes (r0, c0, r1, c1), exclusive ends: row runs merged across rows when identical."""
    r, c0, c1 = _runs_along_rows(mask)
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


def _boxes_to_world(cells: np.ndarray, res: float, origin) -> np.ndarray:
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


# ----------------------------------------------------------------------------------------------
# Reachability


def _cell_of(xy, res, origin) -> tuple[int, int]:
    return (int(math.floor((xy[1] - origin[1]) / res)), int(math.floor((xy[0] - origin[0]) / res)))


def _reachable_sets(occ: np.ndarray, res: float, origin, start_xy, stairs, clearance: float):
    """Per-floor reachable traversable cells ``[F, H, W]`` and free cells near them (the approach region).

    ``stairs``: list of (floor, bottom_xy, top_xy); the top lies on ``floor + 1``. Seeds propagate across
    staircases both ways until nothing changes.
    """
    f_count = occ.shape[0]
    free = occ == _FREE
    trav = np.stack([_erode(free[f], clearance, res) for f in range(f_count)])
    labels = np.stack([_components(trav[f]) for f in range(f_count)])
    reach = np.zeros_like(trav)

    def add(f, xy):
        if not 0 <= f < f_count:
            return False
        r, c = _cell_of(xy, res, origin)
        if not (0 <= r < occ.shape[1] and 0 <= c < occ.shape[2]) or labels[f, r, c] < 0 or reach[f, r, c]:
            return False
        reach[f] |= labels[f] == labels[f, r, c]
        return True

    def at(f, xy):
        r, c = _cell_of(xy, res, origin)
        return 0 <= r < occ.shape[1] and 0 <= c < occ.shape[2] and bool(reach[f, r, c])

    add(0, start_xy)
    changed = True
    while changed:
        changed = False
        for f, bottom, top in stairs:
            if at(f, bottom):
                changed |= add(f + 1, top)
            if f + 1 < f_count and at(f + 1, top):
                changed |= add(f, bottom)
    steps = int(math.ceil(REACH_M / res))
    near = np.stack([_dilate_within(reach[f], free[f], steps) for f in range(f_count)])
    return reach, near


def reachability(world: World, *, clearance: float = ROBOT_CLEARANCE):
    """Which objects the robot can reach from the start pose (see the module docstring).

    Returns ``(reach [F, H, W] bool, objects [O] bool)`` as NumPy arrays: the traversable cells reachable from
    the start (through staircases), and, per slot, whether the object is reachable (False for padding). A
    staircase counts as reachable when its bottom and its top both lie in the reachable set.
    """
    occ = np.asarray(world.occupancy)
    res = float(world.resolution)
    origin = np.asarray(world.origin, dtype=np.float64)
    cls = np.asarray(world.obj_class)
    mask = np.asarray(world.obj_mask)
    pos = np.asarray(world.obj_pos, dtype=np.float64)
    floors = np.asarray(world.obj_floor)
    tops = np.asarray(world.stair_top, dtype=np.float64)
    stairs = [(int(floors[i]), pos[i, :2], tops[i, :2]) for i in np.nonzero(mask & (cls == STAIRS))[0]]
    reach, near = _reachable_sets(occ, res, origin, np.asarray(world.start_pose)[:2], stairs, clearance)
    ok = np.zeros(mask.shape, dtype=bool)
    h, w = occ.shape[1:]
    for i in np.nonzero(mask)[0]:
        f = int(floors[i])
        r, c = _cell_of(pos[i], res, origin)
        inside = 0 <= r < h and 0 <= c < w
        ok[i] = inside and bool(near[f, r, c])
        if cls[i] == STAIRS:
            rt, ct = _cell_of(tops[i], res, origin)
            ok[i] = inside and bool(reach[f, r, c]) and f + 1 < occ.shape[0] and 0 <= rt < h and 0 <= ct < w \
                and bool(reach[f + 1, rt, ct])
    return reach, ok


# ----------------------------------------------------------------------------------------------
# Object placement (shared by the office and ROS maps)


class _Objects:
    """Python-side object list before packing into padded arrays."""

    def __init__(self):
        self.items: list[dict[str, Any]] = []

    def add(self, cls, floor, pos, yaw, **attrs):
        self.items.append(dict(cls=cls, floor=floor, pos=pos, yaw=yaw, **attrs))

    def xy(self, floor):
        return [it["pos"][:2] for it in self.items if it["floor"] == floor]


def _wall_candidates(occ_f: np.ndarray, near_f: np.ndarray, exclude_f: np.ndarray,
                     wall_f: np.ndarray | None = None):
    """Free cells on a straight wall: one occupied 4-neighbour, its two lateral neighbours also on the wall.

    ``wall_f [H, W]`` (default: the occupied cells) says which occupied cells are real walls an object can hang
    on (a ROS map's occupied pixels, not its unknown space). Returns (rows, cols, dr, dc) with (dr, dc) the
    step from the cell to its wall cell.
    """
    free = occ_f == _FREE
    occ = ~free
    wall_f = occ if wall_f is None else (wall_f & occ)
    out = []
    for dr, dc in ((0, -1), (0, 1), (-1, 0), (1, 0)):
        wall = _shift(wall_f, dr, dc, False)
        ldr, ldc = dc, dr  # lateral direction
        others = [_shift(occ, a, b, True) for a, b in ((-dr, -dc), (ldr, ldc), (-ldr, -ldc))]
        lateral_free = _shift(free, ldr, ldc, False) & _shift(free, -ldr, -ldc, False)
        lateral_wall = _shift(occ, ldr + dr, ldc + dc, True) & _shift(occ, -ldr + dr, -ldc + dc, True)
        front_free = _shift(free, -dr, -dc, False) & _shift(free, -2 * dr, -2 * dc, False)
        ok = free & near_f & ~exclude_f & wall & ~others[0] & ~others[1] & ~others[2] & lateral_free \
            & lateral_wall & front_free
        rr, cc = np.nonzero(ok)
        out.append((rr, cc, np.full(rr.size, dr), np.full(rr.size, dc)))
    return tuple(np.concatenate(parts) for parts in zip(*out))


def _place_on_walls(rng, objs: _Objects, cls, floor, count, occ_f, near_f, exclude_f, res, origin, fh,
                    wall_f=None):
    """Places up to ``count`` wall objects of class ``cls`` on ``floor``; returns how many it placed."""
    rows, cols, drs, dcs = _wall_candidates(occ_f, near_f, exclude_f, wall_f)
    order = rng.permutation(rows.size)
    placed = 0
    taken = [np.asarray(p) for p in objs.xy(floor)]
    for k in order:
        if placed == count:
            break
        r, c, dr, dc = rows[k], cols[k], drs[k], dcs[k]
        x = origin[0] + (c + 0.5 + 0.4 * dc) * res
        y = origin[1] + (r + 0.5 + 0.4 * dr) * res
        if any(math.hypot(x - p[0], y - p[1]) < WALL_OBJECT_SPACING for p in taken):
            continue
        yaw = math.atan2(-dr, -dc)
        if cls == FIRE_EXTINGUISHER:
            z = EXTINGUISHER_HEIGHT
            lo, hi = GAUGE_OK_RANGE if rng.random() < GAUGE_OK_PROB else GAUGE_LOW_RANGE
            attrs = dict(gauge=float(rng.uniform(lo, hi)))
        else:
            z = float(rng.uniform(*DISTRACTOR_HEIGHT_RANGE))
            attrs = {}
        objs.add(cls, floor, (x, y, floor * fh + z), yaw, **attrs)
        taken.append(np.array([x, y]))
        placed += 1
    return placed


def _spread(rng, count: int, floors: Sequence[int]) -> list[int]:
    """Balanced assignment of ``count`` objects to ``floors`` (round-robin from a random offset, shuffled)."""
    floors = list(floors)
    off = int(rng.integers(len(floors)))
    out = [floors[(off + i) % len(floors)] for i in range(count)]
    rng.shuffle(out)
    return out


def _pack(objs: _Objects, occ, res, origin, fh, start_pose, max_objects, max_wall_boxes, name) -> World:
    """Packs occupancy, objects and wall boxes into a padded ``World``."""
    order = {FIRE_EXTINGUISHER: 0, DOOR: 1, STAIRS: 2, OTHER: 3}
    items = sorted(objs.items, key=lambda it: order[it["cls"]])  # stable: keeps placement order per class
    if len(items) > max_objects:
        raise ValueError(f"{name}: {len(items)} objects do not fit max_objects={max_objects}; raise max_objects")
    f_count = occ.shape[0]
    cell_boxes = [wall_boxes_cells(occ[f] == _OCC) for f in range(f_count)]
    nb_needed = max(len(b) for b in cell_boxes)
    if max_wall_boxes is None:
        max_wall_boxes = int(64 * math.ceil(max(nb_needed, 1) / 64))
    if nb_needed > max_wall_boxes:
        raise ValueError(f"{name}: a floor needs {nb_needed} wall boxes but max_wall_boxes={max_wall_boxes}; "
                         "raise max_wall_boxes (or use a coarser resolution)")
    o = max_objects
    pos = np.zeros((o, 3), np.float32)
    yaw = np.zeros(o, np.float32)
    cls = np.full(o, OTHER, np.int32)
    floor = np.zeros(o, np.int32)
    mask = np.zeros(o, bool)
    gauge = np.zeros(o, np.float32)
    door_open = np.zeros(o, bool)
    door_width = np.zeros(o, np.float32)
    stair_top = np.zeros((o, 4), np.float32)
    stair_length = np.zeros(o, np.float32)
    stair_width = np.zeros(o, np.float32)
    for i, it in enumerate(items):
        pos[i], yaw[i], cls[i], floor[i], mask[i] = it["pos"], it["yaw"], it["cls"], it["floor"], True
        gauge[i] = it.get("gauge", 0.0)
        door_open[i] = it.get("open", False)
        door_width[i] = it.get("width", 0.0) if it["cls"] == DOOR else 0.0
        if it["cls"] == STAIRS:
            stair_top[i] = it["top"]
            stair_length[i] = it["length"]
            stair_width[i] = it["width"]
    boxes = np.zeros((f_count, max_wall_boxes, 4), np.float32)
    bmask = np.zeros((f_count, max_wall_boxes), bool)
    for f, cb in enumerate(cell_boxes):
        boxes[f, :len(cb)] = _boxes_to_world(cb, res, origin)
        bmask[f, :len(cb)] = True
    f32 = lambda a: jnp.asarray(a, jnp.float32)  # noqa: E731
    return World(occupancy=jnp.asarray(occ, jnp.int8), floor_mask=jnp.ones(f_count, bool),
                 resolution=f32(res), origin=f32(origin), floor_height=f32(fh), start_pose=f32(start_pose),
                 obj_pos=f32(pos), obj_yaw=f32(yaw), obj_class=jnp.asarray(cls), obj_floor=jnp.asarray(floor),
                 obj_mask=jnp.asarray(mask), gauge_pressure=f32(gauge), door_open=jnp.asarray(door_open),
                 door_width=f32(door_width), stair_top=f32(stair_top), stair_length=f32(stair_length),
                 stair_width=f32(stair_width), wall_boxes=f32(boxes), wall_mask=jnp.asarray(bmask))


def _check_counts(num_floors, num_extinguishers, num_doors, num_stairs, num_distractors, max_objects, floor_height):
    if int(num_floors) != num_floors or num_floors < 1:
        raise ValueError(f"num_floors must be an integer >= 1, got {num_floors}")
    for name, v in (("num_extinguishers", num_extinguishers), ("num_doors", num_doors),
                    ("num_stairs", num_stairs), ("num_distractors", num_distractors)):
        if int(v) != v or v < 0:
            raise ValueError(f"{name} must be an integer >= 0, got {v}")
    if num_floors == 1 and num_stairs > 0:
        raise ValueError(f"num_stairs={num_stairs} needs num_floors >= 2 (a staircase joins two floors)")
    if num_floors > 1 and num_stairs < num_floors - 1:
        raise ValueError(f"num_floors={num_floors} needs num_stairs >= {num_floors - 1} to connect every floor")
    total = num_extinguishers + num_doors + num_stairs + num_distractors
    if total > max_objects:
        raise ValueError(f"{total} objects requested but max_objects={max_objects}")
    if not (np.isfinite(floor_height) and floor_height > 0):
        raise ValueError(f"floor_height must be a positive number of metres, got {floor_height}")


def _stair_floors(num_stairs: int, num_floors: int) -> list[int]:
    """Bottom floor of each staircase: every gap between floors gets one, the rest go round-robin from floor 0."""
    return [i % (num_floors - 1) for i in range(num_stairs)] if num_floors > 1 else []


def _verify(world: World) -> bool:
    """Every placed object is reachable from the start."""
    _, ok = reachability(world)
    return bool(np.all(ok[np.asarray(world.obj_mask)]))


# ----------------------------------------------------------------------------------------------
# Procedural office


def _partition(rng, length: int, min_w: int, max_w: int, wall: int) -> list[int]:
    """Widths of rooms (cells) filling ``length`` with ``wall`` cells between consecutive rooms."""
    lo = max(1, math.ceil((length + wall) / (max_w + wall)))
    hi = (length + wall) // (min_w + wall)
    if hi < lo:
        return [length]
    n = int(rng.integers(lo, hi + 1))
    inner = length - (n - 1) * wall
    extra = inner - n * min_w
    cuts = np.sort(rng.integers(0, extra + 1, size=n - 1))
    parts = np.diff(np.r_[0, cuts, extra])
    widths = [min_w + int(p) for p in parts]
    # Clamp to max_w by moving the excess to the next rooms (keeps the sum).
    for i in range(n - 1):
        if widths[i] > max_w:
            widths[i + 1] += widths[i] - max_w
            widths[i] = max_w
    return widths


def _office_layout(rng, w_cells, h_cells, res, num_floors, num_stairs):
    """Corridors, rooms, doorways and stairwells of every floor, in cells.

    The corridor skeleton and the stairwells are shared by all floors (buildings stack them); rooms and
    their doorways are drawn per floor.
    """
    m = lambda x: int(round(x / res))  # noqa: E731
    wt = max(1, m(0.25))
    # Main corridor (horizontal), kept near the middle so that both bands are deep enough for stairs.
    cw = int(rng.integers(m(2.0), m(3.0) + 1))
    mid = h_cells // 2 + int(rng.integers(-m(1.5), m(1.5) + 1))
    cr0 = mid - cw // 2
    cr1 = cr0 + cw
    bands = [("low", wt, cr0 - wt), ("high", cr1 + wt, h_cells - wt)]  # room row ranges [r0, r1)
    # Vertical corridors split the bands into blocks.
    inner_w = w_cells - 2 * wt
    min_block = m(7.0)
    n_v = int(rng.choice([0, 1, 1, 2]))
    while n_v > 0:
        vws = [int(rng.integers(m(2.0), m(2.5) + 1)) for _ in range(n_v)]
        free_len = inner_w - sum(vws) - 2 * wt * n_v
        if free_len >= (n_v + 1) * min_block:
            break
        n_v -= 1
    if n_v == 0:
        vws, free_len = [], inner_w
    block_w = [free_len]
    if n_v:
        extra = free_len - (n_v + 1) * min_block
        cuts = np.sort(rng.integers(0, extra + 1, size=n_v))
        block_w = [min_block + int(p) for p in np.diff(np.r_[0, cuts, extra])]
    blocks, vcorr = [], []
    x = wt
    for i, bw in enumerate(block_w):
        blocks.append((x, x + bw))
        x += bw
        if i < n_v:
            vcorr.append((x + wt, x + wt + vws[i]))
            x += 2 * wt + vws[i]
    # Stairwells: shared rectangles (band, block, c0, c1), each with a wide opening to the main corridor.
    stairwells = []
    sw_w = (m(2.5), m(3.5))
    slots = [(b, k) for b in range(2) for k in range(len(blocks))]
    rng.shuffle(slots)
    for b, k in slots:
        if len(stairwells) == num_stairs:
            break
        a, z = blocks[k]
        width = int(rng.integers(sw_w[0], sw_w[1] + 1))
        taken = [(s["c0"], s["c1"]) for s in stairwells if s["band"] == b and s["block"] == k]
        if z - a - sum(t1 - t0 + wt for t0, t1 in taken) < width + 2 * wt:
            continue
        at_end = rng.random() < 0.5
        c0 = a if at_end and not any(t0 == a for t0, _ in taken) else None
        if c0 is None:
            c0 = z - width if not any(t1 == z for _, t1 in taken) else None
        if c0 is None:
            continue
        opening = int(rng.integers(m(1.5), min(m(2.0), width - 2) + 1))
        oc0 = c0 + int(rng.integers(1, width - opening))
        stairwells.append(dict(band=b, block=k, c0=c0, c1=c0 + width, oc0=oc0, oc1=oc0 + opening))
    if len(stairwells) < num_stairs:
        raise ValueError(f"office: could not fit {num_stairs} stairwells in this size; use a larger size")

    floors = []
    for _ in range(num_floors):
        occ = np.ones((h_cells, w_cells), np.int8)
        occ[cr0:cr1, wt:w_cells - wt] = _FREE
        for v0, v1 in vcorr:
            occ[wt:h_cells - wt, v0:v1] = _FREE
        rooms, doorways = [], []
        for b, (_, r0, r1) in enumerate(bands):
            wall_rows = (cr0 - wt, cr0) if b == 0 else (cr1, cr1 + wt)
            for k, (a, z) in enumerate(blocks):
                sws = sorted([s for s in stairwells if s["band"] == b and s["block"] == k], key=lambda s: s["c0"])
                segments, x0 = [], a
                for s in sws:
                    if s["c0"] - wt - x0 > 0:
                        segments.append((x0, s["c0"] - wt))
                    x0 = s["c1"] + wt
                if z - x0 > 0:
                    segments.append((x0, z))
                for s in sws:
                    occ[r0:r1, s["c0"]:s["c1"]] = _FREE
                    occ[wall_rows[0]:wall_rows[1], s["oc0"]:s["oc1"]] = _FREE
                for s0, s1 in segments:
                    x = s0
                    for rw in _partition(rng, s1 - s0, m(3.0), m(6.0), wt):
                        if rw < m(2.0):  # a sliver: leave it solid
                            x += rw + wt
                            continue
                        occ[r0:r1, x:x + rw] = _FREE
                        dw = int(rng.integers(m(1.0), m(1.5) + 1))
                        dw = min(dw, rw - 2)
                        d0 = x + int(rng.integers(1, rw - dw))
                        occ[wall_rows[0]:wall_rows[1], d0:d0 + dw] = _FREE
                        yaw = math.pi / 2 if b == 0 else -math.pi / 2  # out of the room, into the corridor
                        doorways.append(dict(rows=wall_rows, cols=(d0, d0 + dw), yaw=yaw, width=dw * res))
                        rooms.append((r0, r1, x, x + rw))
                        # A second doorway onto an adjacent vertical corridor, sometimes.
                        for v0, v1 in vcorr:
                            if x + rw + wt == v0 and rng.random() < 0.3:
                                cols, dyaw = (x + rw, v0), 0.0
                            elif x - wt == v1 and rng.random() < 0.3:
                                cols, dyaw = (v1, x), math.pi
                            else:
                                continue
                            dh = min(int(rng.integers(m(1.0), m(1.5) + 1)), (r1 - r0) - 2)
                            e0 = r0 + int(rng.integers(1, (r1 - r0) - dh))
                            occ[e0:e0 + dh, cols[0]:cols[1]] = _FREE
                            doorways.append(dict(rows=(e0, e0 + dh), cols=cols, yaw=dyaw, width=dh * res))
                        x += rw + wt
        floors.append(dict(occ=occ, doorways=doorways, rooms=rooms))
    return dict(floors=floors, stairwells=stairwells, bands=bands, corridor=(cr0, cr1), wall=wt)


def office(key, *, num_floors: int = 2, size=(38.0, 20.0), resolution: float = 0.25, num_extinguishers: int = 5,
           num_doors: int = 3, num_stairs: int = 2, num_distractors: int = 4, max_objects: int = MAX_OBJECTS,
           max_wall_boxes: int = OFFICE_MAX_WALL_BOXES, floor_height: float = 5.0,
           door_open_prob: float = 0.0) -> World:
    """A procedural office (DESIGN.md section 8), random per key; the key is consumed.

    A main corridor (2 to 3 m wide) runs the length of each floor, 0 to 2 cross corridors split the two
    bands of rooms (3 to 6 m wide, one doorway of 1.0 to 1.5 m onto the corridor each, sometimes a second
    one onto a cross corridor). Walls are 0.25 m thick. Stairwells are rooms shared by all floors, with a
    1.5 to 2 m opening; their staircase climbs away from the corridor. Extinguishers and distractors hang
    on walls, doors stand in room doorways, objects are spread evenly over the floors (stair bottoms on
    the lower floor of each pair). Every object is reachable from the start (in the main corridor of floor
    0); a layout that fails the check is redrawn from the same generator, so the result stays a function
    of the key.

    Args:
      key: JAX PRNG key (or an int seed).
      num_floors, size (x, y extent in m), resolution (m per cell), object counts, max_objects,
      max_wall_boxes (padded sizes; a clear error if exceeded), floor_height (m), door_open_prob.

    Returns:
      A ``World`` with ``F = num_floors``, ``H, W = size / resolution``, ``O = max_objects``,
      ``NB = max_wall_boxes``.
    """
    _check_counts(num_floors, num_extinguishers, num_doors, num_stairs, num_distractors, max_objects, floor_height)
    sx, sy = float(size[0]), float(size[1])
    if not (0.05 <= resolution <= 0.5):
        raise ValueError(f"office: resolution must be in [0.05, 0.5] m, got {resolution}")
    if sx < 16.0 or sy < 14.0:
        raise ValueError(f"office: size must be at least 16 m x 14 m, got {size}")
    rng = _rng(key)
    res = float(resolution)
    w_cells, h_cells = int(round(sx / res)), int(round(sy / res))
    origin = np.zeros(2)
    fh = float(floor_height)
    for _attempt in range(32):
        lay = _office_layout(rng, w_cells, h_cells, res, num_floors, num_stairs)
        occ = np.stack([fl["occ"] for fl in lay["floors"]])
        objs = _Objects()
        cr0, cr1 = lay["corridor"]
        # Start: main corridor of floor 0, facing along it.
        start = (float(rng.uniform(3.0, sx - 3.0)), (cr0 + cr1) / 2 * res, 0.0, float(rng.choice([0.0, math.pi])))
        # Stairs.
        exclude = np.zeros_like(occ, dtype=bool)
        stair_list = []
        for sw, f in zip(lay["stairwells"], _stair_floors(num_stairs, num_floors)):
            _, r0, r1 = lay["bands"][sw["band"]]
            x = (sw["c0"] + sw["c1"]) / 2 * res
            width = min(1.5, (sw["c1"] - sw["c0"]) * res - 1.0)
            if sw["band"] == 0:  # corridor above: climb towards -y
                y_b, direction = r1 * res - 0.75, -1.0
                length = min(4.0, (r1 - r0) * res - 1.5)
            else:
                y_b, direction = r0 * res + 0.75, 1.0
                length = min(4.0, (r1 - r0) * res - 1.5)
            yaw = direction * math.pi / 2
            top = (x, y_b + direction * length, (f + 1) * fh, yaw)
            objs.add(STAIRS, f, (x, y_b, f * fh), yaw, top=top, length=length, width=width)
            stair_list.append((f, np.array([x, y_b]), np.array(top[:2])))
            keep = int(math.ceil(DOORWAY_KEEPOUT / res))
            exclude[:, max(0, r0 - keep):r1 + keep, max(0, sw["c0"] - keep):sw["c1"] + keep] = True
        reach, near = _reachable_sets(occ, res, origin, start[:2], stair_list, ROBOT_CLEARANCE)
        keep = int(math.ceil(DOORWAY_KEEPOUT / res))
        for f, fl in enumerate(lay["floors"]):
            for d in fl["doorways"]:
                exclude[f, max(0, d["rows"][0] - keep):d["rows"][1] + keep,
                        max(0, d["cols"][0] - keep):d["cols"][1] + keep] = True
        # Doors: in room doorways, spread over floors.
        floors_all = list(range(num_floors))
        ok = True
        for f in _spread(rng, num_doors, floors_all):
            used = {(it["pos"][0], it["pos"][1]) for it in objs.items if it["cls"] == DOOR}
            cands = [d for d in lay["floors"][f]["doorways"]
                     if ((d["cols"][0] + d["cols"][1]) / 2 * res, (d["rows"][0] + d["rows"][1]) / 2 * res) not in used]
            if not cands:
                ok = False
                break
            d = cands[int(rng.integers(len(cands)))]
            x, y = (d["cols"][0] + d["cols"][1]) / 2 * res, (d["rows"][0] + d["rows"][1]) / 2 * res
            objs.add(DOOR, f, (x, y, f * fh + DOOR_HEIGHT), d["yaw"], width=d["width"],
                     open=bool(rng.random() < door_open_prob))
        for cls, count in ((FIRE_EXTINGUISHER, num_extinguishers), (OTHER, num_distractors)):
            for f in _spread(rng, count, floors_all):
                if _place_on_walls(rng, objs, cls, f, 1, occ[f], near[f], exclude[f], res, origin, fh) != 1:
                    ok = False
        if not ok:
            continue
        world = _pack(objs, occ, res, origin, fh, start, max_objects, max_wall_boxes, "office")
        if _verify(world):
            return world
    raise RuntimeError("office: no connected layout in 32 attempts (please report this key)")


# ----------------------------------------------------------------------------------------------
# ROS map_server maps


def _parse_scalar(text: str, where: str):
    t = text.strip()
    if not t:
        return None
    if t[0] in "\"'":
        if len(t) < 2 or t[-1] != t[0]:
            raise ValueError(f"{where}: unterminated quoted string {text.strip()!r}")
        return t[1:-1]
    low = t.lower()
    if low in ("true", "yes", "on"):
        return True
    if low in ("false", "no", "off"):
        return False
    if low in ("null", "~"):
        return None
    try:
        return int(t)
    except ValueError:
        pass
    try:
        return float(t)
    except ValueError:
        return t


def _strip_comment(line: str) -> str:
    quote = None
    for i, ch in enumerate(line):
        if quote:
            if ch == quote:
                quote = None
        elif ch in "\"'":
            quote = ch
        elif ch == "#" and (i == 0 or line[i - 1] in " \t"):
            return line[:i]
    return line


def parse_map_yaml(path) -> dict[str, Any]:
    """Parses a ROS map_server YAML file (flat ``key: value`` lines, comments, quoted strings, inline lists).

    Raises:
      FileNotFoundError: the file does not exist. ValueError: a line is not ``key: value``, a key repeats,
      or the file uses YAML this parser does not read (nesting, block lists); the message names the file.
    """
    path = pathlib.Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: map YAML file not found")
    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as e:
        raise ValueError(f"{path}: cannot read map YAML ({e})") from e
    out: dict[str, Any] = {}
    for n, raw in enumerate(text.splitlines(), 1):
        line = _strip_comment(raw).rstrip()
        if not line.strip() or line.strip() in ("---", "..."):
            continue
        where = f"{path}:{n}"
        if line[0] in " \t" or line.lstrip().startswith("- "):
            raise ValueError(f"{where}: nested YAML is not supported in a map file: {raw.strip()!r}")
        if ":" not in line:
            raise ValueError(f"{where}: expected 'key: value', got {raw.strip()!r}")
        k, v = line.split(":", 1)
        k = k.strip().strip("\"'")
        if not k:
            raise ValueError(f"{where}: empty key")
        if k in out:
            raise ValueError(f"{where}: duplicate key {k!r}")
        v = v.strip()
        if v.startswith("["):
            if not v.endswith("]"):
                raise ValueError(f"{where}: unterminated list for key {k!r}")
            inner = v[1:-1].strip()
            out[k] = [_parse_scalar(p, where) for p in inner.split(",")] if inner else []
        else:
            out[k] = _parse_scalar(v, where)
    return out


def _read_pgm(path: pathlib.Path) -> np.ndarray:
    """Reads a binary (P5, 8 or 16 bit) or ASCII (P2) PGM as uint8 ``[h, w]`` (16-bit scaled to 0..255)."""
    data = path.read_bytes()
    magic = data[:2]
    if magic not in (b"P5", b"P2"):
        raise ValueError(f"{path}: not a PGM image (header {data[:2]!r}, expected P5 or P2)")
    fields, i = [], 2
    while len(fields) < 3:
        while i < len(data) and data[i:i + 1].isspace():
            i += 1
        if i < len(data) and data[i:i + 1] == b"#":
            while i < len(data) and data[i:i + 1] not in (b"\n", b"\r"):
                i += 1
            continue
        j = i
        while j < len(data) and not data[j:j + 1].isspace() and data[j:j + 1] != b"#":
            j += 1
        if j == i:
            raise ValueError(f"{path}: truncated PGM header")
        try:
            fields.append(int(data[i:j]))
        except ValueError:
            raise ValueError(f"{path}: bad PGM header field {data[i:j]!r}") from None
        i = j
    w, h, maxval = fields
    if w < 1 or h < 1 or not 1 <= maxval <= 65535:
        raise ValueError(f"{path}: bad PGM header (width {w}, height {h}, maxval {maxval})")
    if magic == b"P5":
        i += 1  # exactly one whitespace byte after maxval
        dtype = np.dtype(">u2") if maxval > 255 else np.dtype(np.uint8)
        n = w * h * dtype.itemsize
        if len(data) - i < n:
            raise ValueError(f"{path}: truncated PGM data ({len(data) - i} bytes, expected {n})")
        pix = np.frombuffer(data, dtype=dtype, count=w * h, offset=i).reshape(h, w).astype(np.float64)
    else:
        tokens = data[i:].split()
        if len(tokens) < w * h:
            raise ValueError(f"{path}: truncated PGM data ({len(tokens)} values, expected {w * h})")
        try:
            pix = np.array([int(t) for t in tokens[:w * h]], dtype=np.float64).reshape(h, w)
        except ValueError:
            raise ValueError(f"{path}: non-integer value in ASCII PGM data") from None
    if pix.max(initial=0) > maxval:
        raise ValueError(f"{path}: pixel value above maxval {maxval}")
    if maxval != 255:
        pix = np.round(pix * 255.0 / maxval)
    return pix.astype(np.uint8)


def _read_image(path: pathlib.Path) -> np.ndarray:
    """Reads a map image as uint8 greyscale ``[h, w]``, row 0 the top. Colour channels are averaged
    (as map_server does); an alpha channel is ignored."""
    if not path.is_file():
        raise FileNotFoundError(f"{path}: map image not found")
    if path.suffix.lower() in (".pgm", ".pnm"):
        return _read_pgm(path)
    try:
        from PIL import Image
        with Image.open(path) as im:
            im.load()
            mode = im.mode
            if mode == "P":
                im = im.convert("RGBA")
                mode = "RGBA"
            a = np.asarray(im)
    except Exception as e:  # Pillow raises several types for unreadable files
        raise ValueError(f"{path}: cannot read map image ({e})") from e
    if mode in ("I;16", "I;16B", "I;16L", "I"):
        return np.round(np.clip(a.astype(np.float64), 0, 65535) * 255.0 / 65535).astype(np.uint8)
    if a.ndim == 3:
        channels = a.shape[2] - 1 if mode in ("LA", "RGBA") else a.shape[2]
        a = np.round(a[..., :channels].astype(np.float64).mean(axis=2))
    if mode == "1":
        a = a.astype(np.uint8) * 255
    return np.asarray(a, dtype=np.uint8)


def _classify(pix: np.ndarray, negate: bool, occ_th: float, free_th: float, mode: str) -> np.ndarray:
    """map_server's pixel rule: int8 -1/0/1, same orientation as ``pix``."""
    p = pix.astype(np.float64)
    if negate:
        p = 255.0 - p
    if mode == "raw":
        # The pixel value is the occupancy in percent (0 free, 100 occupied); anything above 100 is unknown.
        occ = p / 100.0
        known = p <= 100
    else:
        occ = (255.0 - p) / 255.0
        known = np.ones(p.shape, bool)
    out = np.full(p.shape, _UNKNOWN, np.int8)
    out[known & (occ > occ_th)] = _OCC
    out[known & (occ < free_th)] = _FREE
    return out


def load_ros_map(yaml_path):
    """Reads a ROS map_server map: returns ``(tri [H, W] int8 -1/0/1 with row 0 at the smallest y, resolution,
    origin (x, y), meta)`` in the world frame. A nonzero origin yaw is rotated into the world frame
    (:func:`rotate_to_world`: exact for multiples of pi/2, else resampled at half the resolution,
    which is the ``resolution`` returned; ``meta["resolution"]`` keeps the file's). No cropping.
    Errors name the file and the problem."""
    yaml_path = pathlib.Path(yaml_path)
    meta = parse_map_yaml(yaml_path)
    for k in ("image", "resolution", "origin"):
        if k not in meta or meta[k] is None:
            raise ValueError(f"{yaml_path}: missing required key {k!r}")
    image = meta["image"]
    if not isinstance(image, str) or not image:
        raise ValueError(f"{yaml_path}: 'image' must be a file name, got {image!r}")
    res = meta["resolution"]
    if isinstance(res, bool) or not isinstance(res, (int, float)) or not math.isfinite(res) or res <= 0:
        raise ValueError(f"{yaml_path}: 'resolution' must be a positive number, got {res!r}")
    origin = meta["origin"]
    if not isinstance(origin, list) or len(origin) not in (2, 3) or \
            not all(isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) for v in origin):
        raise ValueError(f"{yaml_path}: 'origin' must be a list [x, y, yaw] of numbers, got {origin!r}")
    negate = meta.get("negate", 0)
    if negate not in (0, 1, True, False):
        raise ValueError(f"{yaml_path}: 'negate' must be 0 or 1, got {negate!r}")
    occ_th = meta.get("occupied_thresh", 0.65)
    free_th = meta.get("free_thresh", 0.196)
    for name, v in (("occupied_thresh", occ_th), ("free_thresh", free_th)):
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not 0.0 <= v <= 1.0:
            raise ValueError(f"{yaml_path}: {name!r} must be a number in [0, 1], got {v!r}")
    if free_th > occ_th:
        raise ValueError(f"{yaml_path}: free_thresh {free_th} is above occupied_thresh {occ_th}")
    mode = meta.get("mode", "trinary")
    if mode is None:
        mode = "trinary"
    if not isinstance(mode, str) or mode.lower() not in ("trinary", "scale", "raw"):
        raise ValueError(f"{yaml_path}: 'mode' must be trinary, scale or raw, got {mode!r}")
    img_path = pathlib.Path(image)
    if not img_path.is_absolute():
        img_path = yaml_path.parent / img_path
    pix = _read_image(img_path)
    tri = _classify(pix, bool(negate), float(occ_th), float(free_th), mode.lower())
    yaw = float(origin[2]) if len(origin) == 3 else 0.0
    tri, res_out, xy = rotate_to_world(np.flipud(tri), float(res), np.array(origin[:2], dtype=np.float64), yaw)
    return tri, res_out, xy, meta


def rotate_to_world(tri: np.ndarray, res: float, origin_xy, yaw: float):
    """A map whose lower-left pixel has the pose ``(origin_xy, yaw)`` (ROS map_server's ``origin``)
    as an axis-aligned grid of the world frame: ``(tri' [H', W'], resolution', origin')``.

    ``tri [H, W]`` has row 0 at the smallest map-frame y. Pixel ``(r, c)`` covers the map-frame square
    ``[c, c + 1) x [r, r + 1)`` times ``res``, placed in the world by ``origin + R(yaw) p``. The output
    covers the rotated image's bounding box; each of its cells takes the pixel under its centre
    (nearest neighbour), outside the image unknown. For yaws within 1e-6 rad of a multiple of pi/2
    the resolution is kept and every output cell is exactly one pixel (a lossless rotation). Other
    yaws are resampled at half the resolution, so that a wall one pixel thick stays connected
    (every point of a rotated pixel lies within half a pixel of an output centre it covers); the
    world's coarser cells then take any occupied pixel, as for any map.
    """
    origin_xy = np.asarray(origin_xy, np.float64)
    if not math.isfinite(yaw):
        raise ValueError(f"origin yaw must be finite, got {yaw}")
    quarter = yaw / (math.pi / 2)
    k = int(round(quarter))
    if abs(quarter - k) * (math.pi / 2) <= 1e-6:
        k %= 4
        if k == 0:
            return tri.copy(), res, origin_xy
        # Counter-clockwise quarter turns of the (y, x)-indexed array: np.rot90 on the flipped
        # (row 0 at the top) image is counter-clockwise in the plane.
        out = np.flipud(np.rot90(np.flipud(tri), k)).copy()
        h, w = tri.shape
        corner = {1: (-h, 0), 2: (-w, -h), 3: (0, -w)}[k]  # the rotated image's lower-left corner, in pixels
        return out, res, origin_xy + res * np.array(corner, np.float64)
    out_res = res / 2.0
    h, w = tri.shape
    c, s = math.cos(yaw), math.sin(yaw)
    corners = np.array([[0, 0], [w, 0], [0, h], [w, h]], np.float64) * res
    world = corners @ np.array([[c, s], [-s, c]])  # rows: R(yaw) p
    lo, hi = world.min(0), world.max(0)
    n_c, n_r = (int(math.ceil((hi[i] - lo[i]) / out_res - 1e-9)) for i in (0, 1))
    xs = lo[0] + (np.arange(n_c) + 0.5) * out_res
    ys = lo[1] + (np.arange(n_r) + 0.5) * out_res
    gx, gy = np.meshgrid(xs, ys)  # [n_r, n_c], offsets from the origin
    lx, ly = c * gx + s * gy, -s * gx + c * gy  # R(yaw)^T (X - origin)
    col, row = np.floor(lx / res).astype(np.int64), np.floor(ly / res).astype(np.int64)
    inside = (col >= 0) & (col < w) & (row >= 0) & (row < h)
    out = np.full((n_r, n_c), _UNKNOWN, np.int8)
    out[inside] = tri[row[inside], col[inside]]
    return out, out_res, origin_xy + lo


def _crop_resample(tri, map_res, origin, res, margin_m):
    """Crops to the known cells plus a margin (outside the image counts as unknown) and resamples to ``res``.

    A coarse cell is occupied if any fine pixel in it is occupied (thin walls survive), free if all are
    free, else unknown. Walls therefore thicken by less than one coarse cell on each side.
    """
    known = tri != _UNKNOWN
    if not known.any():
        raise ValueError("map has no known (free or occupied) cell")
    rows = np.nonzero(known.any(axis=1))[0]
    cols = np.nonzero(known.any(axis=0))[0]
    f = res / map_res
    margin = int(math.ceil(margin_m / map_res))
    r0, c0 = rows[0] - margin, cols[0] - margin
    n_r = int(math.ceil((rows[-1] + 1 + margin - r0) / f))
    n_c = int(math.ceil((cols[-1] + 1 + margin - c0) / f))
    # Fine pixel -> coarse cell by its centre.
    h, w = tri.shape
    rr = np.floor(((np.arange(h) - r0) + 0.5) / f).astype(np.int64)
    cc = np.floor(((np.arange(w) - c0) + 0.5) / f).astype(np.int64)
    vr = (rr >= 0) & (rr < n_r)
    vc = (cc >= 0) & (cc < n_c)
    sub = tri[np.ix_(vr, vc)]
    flat = (rr[vr][:, None] * n_c + cc[vc][None, :]).ravel()
    total = np.bincount(flat, minlength=n_r * n_c)
    n_occ = np.bincount(flat, weights=(sub == _OCC).ravel(), minlength=n_r * n_c)
    n_free = np.bincount(flat, weights=(sub == _FREE).ravel(), minlength=n_r * n_c)
    # Coarse cells also cover area beyond the image (counts as unknown): "all free" needs full coverage.
    full = int(round(f)) ** 2 if abs(f - round(f)) < 1e-9 else None
    out = np.full(n_r * n_c, _UNKNOWN, np.int8)
    all_free = (n_free == total) & (total > 0)
    if full is not None:
        all_free &= total == full
    out[all_free] = _FREE
    out[n_occ > 0] = _OCC
    new_origin = origin + np.array([c0 * map_res, r0 * map_res])
    return out.reshape(n_r, n_c), new_origin


def _run_extent(mask: np.ndarray):
    """Per cell of ``mask [H, W]``, the start and (exclusive) end column of its row run; -1 off the mask."""
    r, c0, c1 = _runs_along_rows(mask)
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


def _load_plans(paths, resolution, crop_margin):
    """The floor plans of ``paths`` (one per floor) on one common grid: ``(plans [F, H, W] int8 -1/0/1,
    res, origin)``. Each map is cropped to its known cells plus ``crop_margin`` and resampled
    (``_crop_resample``), then pasted at its own origin, rounded to the common grid's nearest cell
    (maps of one building share their frame; a shift of under half a cell is the price of one grid);
    the rest of the grid is unknown."""
    loaded = [load_ros_map(p) for p in paths]
    file_res = [float(meta["resolution"]) for _, _, _, meta in loaded]
    res = max(max(file_res), ROS_DEFAULT_RESOLUTION) if resolution is None else float(resolution)
    for p, (_, map_res, _, _), fr in zip(paths, loaded, file_res):
        if not (math.isfinite(res) and res >= min(map_res, fr) * (1 - 1e-9)):
            raise ValueError(f"{p}: resolution {resolution} must be >= the map's {fr} m")
    crops = []
    for p, (tri, map_res, origin, _) in zip(paths, loaded):
        try:
            crops.append(_crop_resample(tri, map_res, origin, res, crop_margin))
        except ValueError as e:
            raise ValueError(f"{p}: {e}") from None
    origin = np.min([o for _, o in crops], axis=0)
    offsets = [np.round((o - origin) / res).astype(int) for _, o in crops]
    h = max(int(off[1]) + c.shape[0] for (c, _), off in zip(crops, offsets))
    w = max(int(off[0]) + c.shape[1] for (c, _), off in zip(crops, offsets))
    plans = np.full((len(crops), h, w), _UNKNOWN, np.int8)
    for f, ((c, _), off) in enumerate(zip(crops, offsets)):
        plans[f, off[1]:off[1] + c.shape[0], off[0]:off[0] + c.shape[1]] = c
    return plans, res, origin


def _gap_candidates(free, near, wall, res, width_range, *, jamb_m, depth_m, wider_m, cluster=True):
    """Doorway-like gaps on one floor (see ``_find_doorways``); ``wider_m = None`` drops the "opens into
    wider space" test; ``cluster=False`` keeps every candidate cell (a corridor is then a row of them)
    instead of the middle one of each cluster."""
    out = []
    w_lo, w_hi = int(math.ceil(width_range[0] / res - 1e-9)), int(math.floor(width_range[1] / res + 1e-9))
    depth = max(1, int(math.ceil(depth_m / res)))
    jamb = max(1, int(math.ceil(jamb_m / res)))
    for transpose in (False, True):
        fr, nr, wl = (free.T, near.T, wall.T) if transpose else (free, near, wall)
        h, w = fr.shape
        start, end = _run_extent(fr)
        length = np.where(start >= 0, end - start, 0)
        wstart, wend = _run_extent(~fr)  # jambs continue through non-free cells ...
        center = (start >= 0) & (np.arange(w)[None, :] == start + (length - 1) // 2)
        cand = center & (length >= w_lo) & (length <= w_hi) & nr
        rs, cs = np.nonzero(cand)
        a, b = start[rs, cs], end[rs, cs]
        al, br = np.maximum(a - 1, 0), np.minimum(b, w - 1)
        # ... but the jamb cells next to the gap must be real walls
        left_ok = (a - 1 >= 0) & wl[rs, al] & (a - wstart[rs, al] >= jamb)
        right_ok = (b < w) & wl[rs, br] & (wend[rs, br] - b >= jamb)
        cand[rs, cs] = left_ok & right_ok
        if wider_m is not None:
            wider = max(2, int(math.ceil(wider_m / res)))
            for sgn in (1, -1):
                ok_any = np.zeros_like(cand)
                path = np.ones_like(cand)
                for d in range(1, depth + 1):
                    path &= _shift(fr, sgn * d, 0, False)
                    ok_any |= path & (_shift(length, sgn * d, 0, 0) >= length + wider)
                cand &= ok_any
        if not cand.any():
            continue
        if not cluster:
            rs, cs = np.nonzero(cand)
            for rr, cc in zip(rs, cs):
                along, across = start[rr, cc] + length[rr, cc] / 2.0, rr + 0.5
                out.append((across, along, 0.0, length[rr, cc] * res) if transpose
                           else (along, across, math.pi / 2, length[rr, cc] * res))
            continue
        # Cluster candidates of one gap (consecutive rows, possibly off by a cell) and keep the middle one.
        labels = _components(cand | _shift(cand, 0, 1, False) | _shift(cand, 0, -1, False))
        rs, cs = np.nonzero(cand)
        lab = labels[rs, cs]
        for lval in np.unique(lab):
            sel = np.nonzero(lab == lval)[0]
            k = sel[np.argsort(rs[sel], kind="stable")[sel.size // 2]]
            rr, cc = rs[k], cs[k]
            along = start[rr, cc] + length[rr, cc] / 2.0
            across = rr + 0.5
            if transpose:  # rows of fr are the map's columns
                out.append((across, along, 0.0, length[rr, cc] * res))
            else:
                out.append((along, across, math.pi / 2, length[rr, cc] * res))
    return out


def _find_doorways(free: np.ndarray, near: np.ndarray, wall: np.ndarray, res: float, width_range):
    """Doorway centres on one floor.

    A doorway is a free gap of ``width_range`` (m) along a row (or column) whose two ends are wall cells
    (``wall``, e.g. a map's occupied pixels) from which non-free cells continue at least 0.3 m along the
    gap's line on each side (two wall segments, not a post), and which opens, within a
    wall thickness of 0.6 m, into free space at least 0.8 m wider on both sides. Candidates are the gap's
    centre cells in ``near``; one doorway is kept per cluster of candidates. Returns a list of
    (x, y in continuous cell units, yaw of one normal, width m).
    """
    return _gap_candidates(free, near, wall, res, width_range, jamb_m=0.3, depth_m=0.6, wider_m=0.8)


def _fallback_doorways(free: np.ndarray, near: np.ndarray, res: float, width_range, found, spacing: float):
    """Where a SLAM map shows too few clean doorways: narrow places a door plausibly spans.

    A free gap of ``width_range`` (m) between non-free cells (any: laser streaks and unknown specks
    count as wall) that continue at least one cell along the gap's line: a room entrance whose jambs
    are ragged, or a door across a corridor (fire doors). Gaps within ``spacing`` m of a doorway in
    ``found`` (cell units) or of one another are dropped, so fallbacks spread over the floor.
    """
    cands = _gap_candidates(free, near, ~free, res, width_range, jamb_m=res, depth_m=res, wider_m=None,
                            cluster=False)
    keep = []
    for c in sorted(cands, key=lambda d: (d[3], d[1], d[0])):  # narrowest first: most door-like
        if all(math.hypot(c[0] - d[0], c[1] - d[1]) * res >= spacing for d in list(found) + keep):
            keep.append(c)
    return keep


def from_ros_map(yaml_path, key, *, resolution: float | None = None, num_floors: int | None = None,
                 num_extinguishers: int = 5, num_doors: int = 3, num_distractors: int = 4,
                 num_stairs: int | None = None, max_objects: int = MAX_OBJECTS, max_wall_boxes: int | None = None,
                 floor_height: float = 5.0, door_open_prob: float = 0.0, clearance: float = ROBOT_CLEARANCE,
                 crop_margin: float = ROS_CROP_MARGIN) -> World:
    """A ``World`` from ROS map_server maps (YAML + PGM/PNG), objects placed by key; the key is consumed.

    ``yaml_path`` is one map (its floors are ``num_floors`` copies of the plan, default 1) or a sequence
    of maps, one plan per floor from the ground up (``num_floors`` defaults to their number and must
    equal it). Maps of one building share their frame: each is placed at its own origin on a common
    grid (the first map's resolution rule; the union of their crops).

    Reading follows map_server: pixel ``p`` has occupancy probability ``(255 - p) / 255`` (``p / 255`` with
    ``negate``), occupied if above ``occupied_thresh``, free if below ``free_thresh``, else unknown
    (``mode: trinary``, the default; ``scale`` reads the same, its intermediate greys are unknown here;
    ``raw`` reads the pixel as percent occupancy, above 100 unknown). Image row 0 is the largest y. A
    nonzero origin yaw rotates the map into the world frame (:func:`rotate_to_world`). Then each map is
    cropped to its known cells plus ``crop_margin`` m (outside the image counts as unknown, so the world is
    closed even when a map's free space reaches the image edge) and resampled to ``resolution`` (default
    ``max(map resolution, ROS_DEFAULT_RESOLUTION = 0.25 m)``, the office's cells: sizes and wall-box
    counts stay sane); unknown becomes occupied in the truth.

    The start pose is drawn among the roomiest traversable cells (clearance >= 0.5 m where possible) of the
    largest traversable component of floor 0. ``num_stairs`` (default 0 for one floor, else
    ``max(2, num_floors - 1)``) straight staircases of 3 m join floor ``f`` to ``f + 1``, each where its
    rectangle is free with room on both floors, in the part of floor ``f`` reachable from the start; the
    first one onto a floor lands in that floor's largest traversable component where it can. Objects are
    placed only where they are reachable from the start (through staircases). Free islands not connected
    to a floor's reachable part through free cells are filled (they are enclosed by occupied cells, so no
    sight line or motion enters them; filling them only saves wall boxes). Extinguishers and distractors
    hang only on cells occupied in the source map (a wall), never on unknown space. Doors go in detected
    doorways (free gaps of 0.8 to 1.6 m between walls that open into wider space on both sides), and where
    a floor has too few, in fallback gaps (``_fallback_doorways``: ragged room entrances, doors across
    corridors up to 2.5 m wide). A map with too little room for what is asked gets as many objects as fit
    and one ``UserWarning`` listing what was placed (the placed objects are in ``obj_mask``).

    Args:
      yaml_path: the map's YAML file (its ``image`` is relative to it), or a sequence of them (one per floor).
      key: JAX PRNG key (or int seed).
      resolution: cell size of the world (m), >= the maps'.
      max_wall_boxes: boxes per floor; ``None`` rounds the need up to a multiple of 64.
      clearance: robot radius for connectivity (m).

    Raises:
      FileNotFoundError / ValueError naming the file: missing or malformed YAML or image; a plan count that
      disagrees with ``num_floors``; no room for the staircases that connect the floors.
    """
    paths = [pathlib.Path(yaml_path)] if isinstance(yaml_path, (str, pathlib.Path)) else \
        [pathlib.Path(p) for p in yaml_path]
    if not paths:
        raise ValueError("from_ros_map: no map given")
    if num_floors is None:
        num_floors = len(paths)
    if len(paths) > 1 and num_floors != len(paths):
        raise ValueError(f"from_ros_map: {len(paths)} floor plans given but num_floors={num_floors}")
    if num_stairs is None:
        num_stairs = 0 if num_floors == 1 else max(2, num_floors - 1)
    _check_counts(num_floors, num_extinguishers, num_doors, num_stairs, num_distractors, max_objects, floor_height)
    plans, res, origin = _load_plans(paths, resolution, crop_margin)
    if len(paths) == 1:
        plans = np.repeat(plans, num_floors, axis=0)
    name = "+".join(str(p) for p in paths)
    rng = _rng(key)
    fh = float(floor_height)
    free = plans == _FREE
    trav = np.stack([_erode(free[f], clearance, res) for f in range(num_floors)])
    labels = np.stack([_components(trav[f]) for f in range(num_floors)])
    if not trav[0].any():
        raise ValueError(f"{name}: no free space with {clearance} m clearance at resolution {res}")

    def biggest(f):
        vals, counts = np.unique(labels[f][trav[f]], return_counts=True)
        return labels[f] == vals[np.argmax(counts)] if vals.size else np.zeros_like(trav[f])

    reach = np.zeros_like(trav)
    reach[0] = biggest(0)
    roomy = reach[0] & _erode(free[0], max(0.5, clearance), res)
    pool = roomy if roomy.any() else reach[0]
    rs, cs = np.nonzero(pool)
    k = int(rng.integers(rs.size))
    start = (origin[0] + (cs[k] + 0.5) * res, origin[1] + (rs[k] + 0.5) * res, 0.0,
             float(rng.uniform(-math.pi, math.pi)))
    objs = _Objects()
    exclude = np.zeros(plans.shape, bool)
    keep = int(math.ceil(DOORWAY_KEEPOUT / res))

    def block(f, rc0, rc1, pad):
        exclude[f, max(0, rc0[0] - pad):rc1[0] + pad + 1, max(0, rc0[1] - pad):rc1[1] + pad + 1] = True

    # Stairs: a straight run of ROS_STAIR_LENGTH along an axis, its ROS_STAIR_WIDTH-wide rectangle free on
    # both floors; floor f + 1 becomes reachable from where the first staircase onto it lands.
    n = int(math.ceil(ROS_STAIR_LENGTH / res))
    wide = np.stack([_erode(free[f], ROS_STAIR_WIDTH / 2, res) for f in range(num_floors)])
    stair_floors = _stair_floors(num_stairs, num_floors)
    placed = 0
    for i, f in enumerate(stair_floors):
        both = wide[f] & wide[f + 1]
        cands = []
        for dr, dc in ((0, 1), (0, -1), (1, 0), (-1, 0)):
            ok = both & reach[f]
            for s_ in range(1, n + 1):
                ok &= _shift(both, dr * s_, dc * s_, False)
            rr, cc = np.nonzero(ok)
            cands += [(r, c, dr, dc) for r, c in zip(rr, cc)]
        rt_of = lambda cnd: (cnd[0] + cnd[2] * n, cnd[1] + cnd[3] * n)  # noqa: E731
        if reach[f + 1].any():
            cands = [cnd for cnd in cands if reach[f + 1][rt_of(cnd)]]
        else:
            top_big = biggest(f + 1)
            on_big = [cnd for cnd in cands if top_big[rt_of(cnd)]]
            cands = on_big or cands
        done = False
        for j in rng.permutation(len(cands)):
            r, c, dr, dc = cands[j]
            rt, ct = rt_of(cands[j])
            mid = ((r + rt) // 2, (c + ct) // 2)
            if any(exclude[g][cell] for g in (f, f + 1) for cell in ((r, c), (rt, ct), mid)):
                continue
            x, y = origin[0] + (c + 0.5) * res, origin[1] + (r + 0.5) * res
            yaw = math.atan2(dr, dc)
            top = (origin[0] + (ct + 0.5) * res, origin[1] + (rt + 0.5) * res, (f + 1) * fh, yaw)
            objs.add(STAIRS, f, (x, y, f * fh), yaw, top=top, length=n * res, width=ROS_STAIR_WIDTH)
            pad = int(math.ceil((ROS_STAIR_WIDTH / 2 + WALL_OBJECT_SPACING) / res))
            lo, hi = (min(r, rt), min(c, ct)), (max(r, rt), max(c, ct))
            block(f, lo, hi, pad)
            block(f + 1, lo, hi, pad)
            if not reach[f + 1].any():
                reach[f + 1] = labels[f + 1] == labels[f + 1][rt, ct]
            placed += 1
            done = True
            break
        if not done:
            raise ValueError(f"{name}: room for only {placed} of {num_stairs} staircases; "
                             "floors would not all be connected")
    # Free islands the reachable part cannot reach through free cells are enclosed by occupied cells
    # (unknown counts as occupied), so neither sight nor motion can enter them: filling them changes
    # nothing observable and removes most of a SLAM map's wall boxes.
    truth = (plans != _FREE).astype(np.int8)
    for f in range(num_floors):
        fl = _components(free[f])
        kept = np.unique(fl[reach[f] & (fl >= 0)])
        truth[f] = np.where(free[f] & ~np.isin(fl, kept), np.int8(_OCC), truth[f])
    free = truth == _FREE
    steps = int(math.ceil(REACH_M / res))
    near = np.stack([_dilate_within(reach[f], free[f], steps) for f in range(num_floors)])
    # Doors in detected doorways, then in fallback gaps.
    door_sites = []
    for f in range(num_floors):
        sites = _find_doorways(free[f], near[f] & ~exclude[f], plans[f] == _OCC, res, ROS_DOOR_WIDTH_RANGE)
        sites = [sites[j] for j in rng.permutation(len(sites))]
        for xc, yc, _, _ in sites:  # wall objects keep out of every doorway, not only the doors'
            block(f, (int(yc), int(xc)), (int(yc), int(xc)), keep)
        fallback = _fallback_doorways(free[f], near[f] & ~exclude[f], res, ROS_FALLBACK_DOOR_WIDTH, sites,
                                      WALL_OBJECT_SPACING)
        door_sites.append(sites + [fallback[j] for j in rng.permutation(len(fallback))])
    placed_doors = 0
    used = [0] * num_floors
    door_keepout = np.zeros(plans.shape, bool)
    for f in _spread(rng, num_doors, range(num_floors)):
        while used[f] < len(door_sites[f]):
            xc, yc, yaw, width = door_sites[f][used[f]]
            used[f] += 1
            r, c = int(yc), int(xc)
            if door_keepout[f, r, c]:  # within the keep-out of a door placed before
                continue
            if rng.random() < 0.5:
                yaw = yaw - math.pi if yaw > 0 else yaw + math.pi
            objs.add(DOOR, f, (origin[0] + xc * res, origin[1] + yc * res, f * fh + DOOR_HEIGHT), yaw,
                     width=width, open=bool(rng.random() < door_open_prob))
            block(f, (r, c), (r, c), keep)
            door_keepout[f, max(0, r - keep):r + keep + 1, max(0, c - keep):c + keep + 1] = True
            placed_doors += 1
            break
    short = []
    if placed_doors < num_doors:
        short.append(f"{placed_doors} of {num_doors} doors")
    for cls, count in ((FIRE_EXTINGUISHER, num_extinguishers), (OTHER, num_distractors)):
        got = 0
        for f in _spread(rng, count, range(num_floors)):
            got += _place_on_walls(rng, objs, cls, f, 1, truth[f], near[f], exclude[f], res, origin, fh,
                                   wall_f=plans[f] == _OCC)
        if got < count:
            short.append(f"{got} of {count} {CLASS_NAMES[cls]} objects")
    if short:
        warnings.warn(f"{name}: room for only " + ", ".join(short) + f" (placed {len(objs.items)} objects: "
                      + ", ".join(f"{sum(it['cls'] == c for it in objs.items)} {CLASS_NAMES[c]}"
                                  for c in range(len(CLASS_NAMES))) + ")", UserWarning, stacklevel=2)
    world = _pack(objs, truth, res, origin, fh, start, max_objects, max_wall_boxes, name)
    if not _verify(world):
        raise RuntimeError(f"{name}: placed an unreachable object (bug; please report)")
    return world


# ----------------------------------------------------------------------------------------------
# Padding, stacking, listing, summary


def pad_world(world: World, *, height: int, width: int, max_objects: int, max_wall_boxes: int,
              num_floors: int | None = None) -> World:
    """Pads a world to ``[num_floors, height, width]`` cells, ``max_objects`` slots, ``max_wall_boxes`` boxes.

    New cells (added at the high row / column end, so the origin is unchanged) and new floors are occupied;
    existing wall boxes are kept and at most two boxes per floor cover the new cells (a new floor gets one
    box and ``floor_mask`` False); new slots and boxes are masked. Runs in NumPy (outside ``jit``).
    """
    f0, h0, w0 = world.occupancy.shape
    nf = f0 if num_floors is None else int(num_floors)
    o0 = world.max_objects
    if height < h0 or width < w0 or nf < f0 or max_objects < o0:
        raise ValueError(f"pad_world: cannot shrink a world of shape {(f0, h0, w0)} with {o0} slots to "
                         f"{(nf, height, width)} with {max_objects} slots")
    occ = np.ones((nf, height, width), np.int8)
    occ[:f0, :h0, :w0] = np.asarray(world.occupancy)
    res = float(world.resolution)
    origin = np.asarray(world.origin, dtype=np.float64)
    boxes_in = np.asarray(world.wall_boxes)
    mask_in = np.asarray(world.wall_mask)
    new_boxes = []
    for f in range(nf):
        if f < f0:
            b = list(boxes_in[f][mask_in[f]])
            extra = []
            if width > w0:
                extra.append((0, w0, h0, width))
            if height > h0:
                extra.append((h0, 0, height, width))
        else:
            b, extra = [], [(0, 0, height, width)]
        if extra:
            b += list(_boxes_to_world(np.array(extra), res, origin))
        new_boxes.append(b)
    need = max(len(b) for b in new_boxes)
    if need > max_wall_boxes:
        raise ValueError(f"pad_world: a floor needs {need} wall boxes but max_wall_boxes={max_wall_boxes}")
    boxes = np.zeros((nf, max_wall_boxes, 4), np.float32)
    bmask = np.zeros((nf, max_wall_boxes), bool)
    for f, b in enumerate(new_boxes):
        if b:
            boxes[f, :len(b)] = np.asarray(b)
            bmask[f, :len(b)] = True

    def pad_slots(a, fill=0):
        a = np.asarray(a)
        out = np.full((max_objects,) + a.shape[1:], fill, a.dtype)
        out[:o0] = a
        return jnp.asarray(out)

    floor_mask = np.zeros(nf, bool)
    floor_mask[:f0] = np.asarray(world.floor_mask)
    return world.replace(
        occupancy=jnp.asarray(occ), floor_mask=jnp.asarray(floor_mask), obj_pos=pad_slots(world.obj_pos),
        obj_yaw=pad_slots(world.obj_yaw), obj_class=pad_slots(world.obj_class, OTHER),
        obj_floor=pad_slots(world.obj_floor), obj_mask=pad_slots(world.obj_mask, False),
        gauge_pressure=pad_slots(world.gauge_pressure), door_open=pad_slots(world.door_open, False),
        door_width=pad_slots(world.door_width), stair_top=pad_slots(world.stair_top),
        stair_length=pad_slots(world.stair_length), stair_width=pad_slots(world.stair_width),
        wall_boxes=jnp.asarray(boxes), wall_mask=jnp.asarray(bmask))


def stack_sizes(worlds: Sequence[World]) -> dict:
    """The common size ``stack_worlds`` pads ``worlds`` to: the size keywords of ``pad_world`` (ints).

    Each is a maximum over the worlds, so the sizes of a union of lists are the element-wise maxima of
    the lists' sizes (a multi-process study merges its processes' sizes that way).
    """
    worlds = list(worlds)
    if not worlds:
        raise ValueError("stack_sizes: no worlds given")
    # Padding adds up to two boxes per floor (one for a new floor).
    nb = max(int(np.asarray(w.wall_mask).sum(-1).max()) + 2 for w in worlds)
    return {"num_floors": max(w.num_floors for w in worlds), "height": max(w.shape[0] for w in worlds),
            "width": max(w.shape[1] for w in worlds), "max_objects": max(w.max_objects for w in worlds),
            "max_wall_boxes": max(nb, max(w.max_wall_boxes for w in worlds))}


def stack_worlds(worlds: Sequence[World], *, sizes: dict | None = None) -> World:
    """Pads worlds to a common size (``pad_world``) and stacks them into one batched ``World`` (leading axis B).

    ``sizes`` (``pad_world``'s size keywords) defaults to ``stack_sizes(worlds)``; larger sizes are allowed.
    """
    worlds = list(worlds)
    if not worlds:
        raise ValueError("stack_worlds: no worlds given")
    sizes = stack_sizes(worlds) if sizes is None else sizes
    padded = [pad_world(w, **sizes) for w in worlds]
    return jax.tree.map(lambda *xs: jnp.asarray(np.stack([np.asarray(x) for x in xs])), *padded)


def maps_dir() -> pathlib.Path:
    """Folder of the shared ROS maps.

    ``$SB2G_MAPS_DIR`` if set; else the first existing of ``../shared/maps`` beside a source checkout
    of the package, ``../shared/maps`` and ``shared/maps`` relative to the working directory (an
    installed package lives in site-packages, so the working directory is the checkout's root).
    """
    env = os.environ.get("SB2G_MAPS_DIR")
    if env:
        return pathlib.Path(env)
    cwd = pathlib.Path.cwd()
    for candidate in (_SHARED_MAPS, cwd.parent / "shared" / "maps", cwd / "shared" / "maps"):
        if candidate.is_dir():
            return candidate
    return _SHARED_MAPS


def _map_yaml(folder: pathlib.Path) -> pathlib.Path | None:
    yamls = sorted(folder.glob("*.yaml")) + sorted(folder.glob("*.yml"))
    return yamls[0] if yamls else None


def builtin_worlds(directory=None) -> list[str]:
    """Names of the built-in worlds: ``"office"`` and every map folder (holding a YAML) in the maps dir."""
    d = pathlib.Path(directory) if directory is not None else maps_dir()
    names = ["office"]
    if d.is_dir():
        names += sorted(p.name for p in d.iterdir() if p.is_dir() and _map_yaml(p) is not None)
    return names


def builtin_map_yaml(name: str, directory=None) -> pathlib.Path | None:
    """The map YAML of the built-in map ``name`` (a folder of the maps dir), or ``None`` if there is none."""
    d = pathlib.Path(directory) if directory is not None else maps_dir()
    folder = d / name
    return _map_yaml(folder) if name and "/" not in name and folder.is_dir() else None


def builtin_world(name: str, key, *, directory=None, **kwargs) -> World:
    """Builds a built-in world by name (see ``builtin_worlds``): ``office(key, **kwargs)`` or the map folder's
    ``from_ros_map(yaml, key, **kwargs)``."""
    if name == "office":
        return office(key, **kwargs)
    d = pathlib.Path(directory) if directory is not None else maps_dir()
    folder = d / name
    yaml = _map_yaml(folder) if folder.is_dir() else None
    if yaml is None:
        raise ValueError(f"unknown world {name!r}; built-in worlds: {', '.join(builtin_worlds(d))}")
    return from_ros_map(yaml, key, **kwargs)


def build_world(name: str, key, *, floors: int | None = None, directory=None) -> World:
    """A world by name, as the study and the command line accept it: ``"office"`` (the procedural
    office, ``floors`` default 2), a ROS map YAML path (its plan copied on ``floors`` floors, default
    1), several YAML paths joined by ``+`` (one plan per floor from the ground up: ``a.yaml+b.yaml``;
    ``floors``, if given, must equal their number), or a built-in map folder name
    (``builtin_worlds``). The key places the objects.

    Raises ``ValueError`` naming the world when it is none of these or ``floors`` is not an int >= 1.
    """
    if floors is not None and (isinstance(floors, bool) or not isinstance(floors, int) or floors < 1):
        raise ValueError(f"floors must be an int >= 1, got {floors!r}")
    kw = {} if floors is None else {"num_floors": floors}
    if name == "office":
        return office(key, **kw)
    parts = [pathlib.Path(p.strip()) for p in str(name).split("+")]
    if all(p.suffix.lower() in (".yaml", ".yml") for p in parts):
        for p in parts:
            if not p.is_file():
                raise FileNotFoundError(f"world {name!r}: no such map file: {p}")
        if len(parts) > 1:
            if floors is not None and floors != len(parts):
                raise ValueError(f"world {name!r}: {len(parts)} floor plans but floors={floors}")
            return from_ros_map(parts, key)
        return from_ros_map(parts[0], key, **kw)
    return builtin_world(str(name), key, directory=directory, **kw)


# Reachable floor area of the default office, m^2 per floor (mean of office keys 0..19: 562 and 560
# on its two floors), in which the paper's 700 s episode is set.
OFFICE_REACHABLE_M2 = 561.0


def study_duration(world: World, *, base: float = 700.0, clearance: float = ROBOT_CLEARANCE) -> float:
    """The episode length for a building of this size: ``base`` seconds (the paper's 700 s for its
    38 m x 20 m office) times the world's reachable floor area per real floor over the default
    office's (``OFFICE_REACHABLE_M2``), never less than ``base``, rounded up to whole seconds.

    So that "inspected at the end" means the same on every map: the paper's episode buys a robot
    about 0.8 m^2 of reachable floor per second; a warehouse twice the office's size gets twice the
    time, a small house the paper's 700 s. (Reachable: ``reachability`` with ``clearance``.)
    """
    reach, _ = reachability(world, clearance=clearance)
    real = np.asarray(world.floor_mask, bool)
    area = float(np.asarray(reach)[real].sum(axis=(-2, -1)).mean()) * float(world.resolution) ** 2
    return float(math.ceil(base * max(1.0, area / OFFICE_REACHABLE_M2)))


def world_summary(world: World) -> str:
    """A human-readable description: size, floors, wall boxes, start, and every object with its hidden attributes."""
    occ = np.asarray(world.occupancy)
    f, h, w = occ.shape
    res = float(world.resolution)
    org = np.asarray(world.origin)
    lines = [f"World: {int(np.asarray(world.floor_mask).sum())} floor(s) of {h} x {w} cells at {res:g} m "
             f"({w * res:.1f} m x {h * res:.1f} m, origin ({org[0]:.2f}, {org[1]:.2f})), "
             f"floor height {float(world.floor_height):g} m"]
    nbm = np.asarray(world.wall_mask).sum(-1)
    for k in range(f):
        lines.append(f"  floor {k}: {100.0 * (occ[k] == 0).mean():.1f}% free, {int(nbm[k])} wall boxes "
                     f"(of {world.max_wall_boxes})")
    sp = np.asarray(world.start_pose)
    lines.append(f"  start pose: x={sp[0]:.2f} y={sp[1]:.2f} z={sp[2]:.2f} yaw={sp[3]:.2f}")
    mask = np.asarray(world.obj_mask)
    cls = np.asarray(world.obj_class)
    counts = ", ".join(f"{int((mask & (cls == c)).sum())} {n}" for c, n in enumerate(CLASS_NAMES))
    lines.append(f"  objects: {int(mask.sum())} of {world.max_objects} slots ({counts})")
    pos, yaw, fl = np.asarray(world.obj_pos), np.asarray(world.obj_yaw), np.asarray(world.obj_floor)
    for i in np.nonzero(mask)[0]:
        c = int(cls[i])
        s = (f"    [{i:2d}] {CLASS_NAMES[c]:<17} floor {fl[i]} at ({pos[i, 0]:6.2f}, {pos[i, 1]:6.2f}, "
             f"{pos[i, 2]:5.2f}) yaw {yaw[i]:+.2f}")
        if c == FIRE_EXTINGUISHER:
            s += f"  gauge {float(world.gauge_pressure[i]):.1f} bar"
        elif c == DOOR:
            s += f"  {'open' if bool(world.door_open[i]) else 'closed'}, width {float(world.door_width[i]):.2f} m"
        elif c == STAIRS:
            t = np.asarray(world.stair_top[i])
            s += (f"  top ({t[0]:.2f}, {t[1]:.2f}, {t[2]:.2f}) yaw {t[3]:+.2f}, "
                  f"length {float(world.stair_length[i]):.2f} m, width {float(world.stair_width[i]):.2f} m")
        lines.append(s)
    return "\n".join(lines)


__all__ = [
    "World", "office", "from_ros_map", "load_ros_map", "rotate_to_world", "study_duration", "build_world", "OFFICE_REACHABLE_M2",
    "parse_map_yaml", "pad_world", "stack_sizes", "stack_worlds",
    "reachability", "wall_boxes_cells", "rasterize_boxes", "world_summary", "builtin_worlds", "builtin_world",
    "builtin_map_yaml",
    "maps_dir", "ROBOT_CLEARANCE", "REACH_M", "MAX_OBJECTS", "OFFICE_MAX_WALL_BOXES",
]
