"""The ``World`` pytree (a building's ground truth), its padding and stacking, and a summary.

A ``World`` is the simulator's ground truth (DESIGN.md sections 3 and 8), unknown to the robot: a
binary occupancy grid per floor, wall boxes for the physics model, and up to ``O`` objects with
their hidden attributes. All fields are arrays of fixed, padded shapes, so worlds of one size class
stack and ``vmap``; ``pad_world`` / ``stack_worlds`` bring different floor plans to one size. The
generators (``world_office``, ``world_from_map``) build them; ``sb2g_jax.world`` is the public face.
"""

from __future__ import annotations

from typing import Sequence

import chex
import jax
import jax.numpy as jnp
import numpy as np

from sb2g_jax.config import CLASS_NAMES, DOOR, FIRE_EXTINGUISHER, OTHER, STAIRS
from sb2g_jax.grid import OccupancyGrid
from sb2g_jax.raster import boxes_to_world

# Default padded number of object slots.
MAX_OBJECTS = 16

# Cell codes of the truth and of a ROS map read as trinary (-1 unknown only before it becomes truth).
# Private: ``sb2g_jax.world``'s public constants are the generators' parameters (study fingerprints).
_FREE, _OCC, _UNKNOWN = 0, 1, -1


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


def numpy_rng(key) -> np.random.Generator:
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
            b += list(boxes_to_world(np.array(extra), res, origin))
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


__all__ = ["World", "MAX_OBJECTS", "numpy_rng", "pad_world", "stack_sizes", "stack_worlds", "world_summary"]
