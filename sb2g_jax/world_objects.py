"""Objects in a world: wall-mounted placement, spreading over floors, and packing into a ``World``.

Shared by the procedural office and ROS maps. Slots ``[0, O)`` are in class order: fire
extinguishers, doors, stairs, distractors (class ``OTHER``, placed like extinguishers), then
padding (``obj_mask`` False, class ``OTHER``, zeros). ``obj_pos`` z is ``floor * floor_height``
plus the mounting height: 1.0 m for an extinguisher and a door's centre, 0.5 to 1.5 m for a
distractor, 0 for a stair's bottom. An extinguisher or distractor hangs on a wall: its cell is free
with exactly one occupied 4-neighbour on a straight wall, its xy lies in that free cell 0.1 cell
from the wall face, and ``obj_yaw`` is the wall normal pointing into the free space.
``gauge_pressure`` (bar) is drawn in the green zone [12, 15] with probability 0.8, else in [0, 10]
(under-charged); 0 for non-extinguishers. Wall boxes: ``raster.wall_boxes_cells`` of each floor.
"""

from __future__ import annotations

import math
from typing import Any, Sequence

import jax.numpy as jnp
import numpy as np

from sb2g_jax.config import DOOR, FIRE_EXTINGUISHER, OTHER, STAIRS
from sb2g_jax.raster import boxes_to_world, shift, wall_boxes_cells
from sb2g_jax.world_pytree import _FREE, _OCC, World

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


class ObjectList:
    """Python-side object list before packing into padded arrays."""

    def __init__(self):
        self.items: list[dict[str, Any]] = []

    def add(self, cls, floor, pos, yaw, **attrs):
        self.items.append(dict(cls=cls, floor=floor, pos=pos, yaw=yaw, **attrs))

    def xy(self, floor):
        return [it["pos"][:2] for it in self.items if it["floor"] == floor]


def wall_candidates(occ_f: np.ndarray, near_f: np.ndarray, exclude_f: np.ndarray,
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
        wall = shift(wall_f, dr, dc, False)
        ldr, ldc = dc, dr  # lateral direction
        others = [shift(occ, a, b, True) for a, b in ((-dr, -dc), (ldr, ldc), (-ldr, -ldc))]
        lateral_free = shift(free, ldr, ldc, False) & shift(free, -ldr, -ldc, False)
        lateral_wall = shift(occ, ldr + dr, ldc + dc, True) & shift(occ, -ldr + dr, -ldc + dc, True)
        front_free = shift(free, -dr, -dc, False) & shift(free, -2 * dr, -2 * dc, False)
        ok = free & near_f & ~exclude_f & wall & ~others[0] & ~others[1] & ~others[2] & lateral_free \
            & lateral_wall & front_free
        rr, cc = np.nonzero(ok)
        out.append((rr, cc, np.full(rr.size, dr), np.full(rr.size, dc)))
    return tuple(np.concatenate(parts) for parts in zip(*out))


def place_on_walls(rng, objs: ObjectList, cls, floor, count, occ_f, near_f, exclude_f, res, origin, fh,
                    wall_f=None):
    """Places up to ``count`` wall objects of class ``cls`` on ``floor``; returns how many it placed."""
    rows, cols, drs, dcs = wall_candidates(occ_f, near_f, exclude_f, wall_f)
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


def spread(rng, count: int, floors: Sequence[int]) -> list[int]:
    """Balanced assignment of ``count`` objects to ``floors`` (round-robin from a random offset, shuffled)."""
    floors = list(floors)
    off = int(rng.integers(len(floors)))
    out = [floors[(off + i) % len(floors)] for i in range(count)]
    rng.shuffle(out)
    return out


def pack(objs: ObjectList, occ, res, origin, fh, start_pose, max_objects, max_wall_boxes, name) -> World:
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
        boxes[f, :len(cb)] = boxes_to_world(cb, res, origin)
        bmask[f, :len(cb)] = True
    f32 = lambda a: jnp.asarray(a, jnp.float32)  # noqa: E731
    return World(occupancy=jnp.asarray(occ, jnp.int8), floor_mask=jnp.ones(f_count, bool),
                 resolution=f32(res), origin=f32(origin), floor_height=f32(fh), start_pose=f32(start_pose),
                 obj_pos=f32(pos), obj_yaw=f32(yaw), obj_class=jnp.asarray(cls), obj_floor=jnp.asarray(floor),
                 obj_mask=jnp.asarray(mask), gauge_pressure=f32(gauge), door_open=jnp.asarray(door_open),
                 door_width=f32(door_width), stair_top=f32(stair_top), stair_length=f32(stair_length),
                 stair_width=f32(stair_width), wall_boxes=f32(boxes), wall_mask=jnp.asarray(bmask))


def check_counts(num_floors, num_extinguishers, num_doors, num_stairs, num_distractors, max_objects, floor_height):
    """Raises ``ValueError`` naming the argument when the floor and object counts cannot make a world."""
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


def stair_floors(num_stairs: int, num_floors: int) -> list[int]:
    """Bottom floor of each staircase: every gap between floors gets one, the rest go round-robin from floor 0."""
    return [i % (num_floors - 1) for i in range(num_stairs)] if num_floors > 1 else []


__all__ = ["EXTINGUISHER_HEIGHT", "DOOR_HEIGHT", "DISTRACTOR_HEIGHT_RANGE", "GAUGE_OK_RANGE", "GAUGE_LOW_RANGE",
           "GAUGE_OK_PROB", "WALL_OBJECT_SPACING", "DOORWAY_KEEPOUT", "ObjectList", "wall_candidates",
           "place_on_walls", "spread", "pack", "check_counts", "stair_floors"]
