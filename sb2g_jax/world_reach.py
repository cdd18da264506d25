"""Reachability: where the robot can go in a ``World`` and which objects it can reach.

The robot (Spot, about 1.1 m x 0.5 m) is a disc of radius ``clearance`` (default
``ROBOT_CLEARANCE``, the robot model's ``clearance``) for connectivity: a free cell is
*traversable* if no occupied cell (or the grid edge) comes closer than ``clearance`` to its centre.
The *reachable set* of a floor is the 4-connected component of traversable cells containing the
start pose (floor 0) or the top or bottom of a staircase whose other end is reachable. An object is
*reachable* if its cell is free and within ``REACH_M`` = 1 m (counted as 4-connected steps through
free cells, so never through a wall) of the reachable set. The generators verify it and regenerate
(office) or raise (maps).
"""

from __future__ import annotations

import math

import numpy as np

from sb2g_jax.config import STAIRS
from sb2g_jax.raster import cell_of, components, dilate_within, erode
from sb2g_jax.robot import ROBOT
from sb2g_jax.world_pytree import _FREE, World

# Robot clearance radius for connectivity (m): the robot model's (robot.ROBOT.clearance).
ROBOT_CLEARANCE = ROBOT.clearance
# An object is reachable if it lies within this many metres (through free cells) of where the robot can be.
REACH_M = 1.0


def reachable_sets(occ: np.ndarray, res: float, origin, start_xy, stairs, clearance: float):
    """Per-floor reachable traversable cells ``[F, H, W]`` and free cells near them (the approach region).

    ``stairs``: list of (floor, bottom_xy, top_xy); the top lies on ``floor + 1``. Seeds propagate across
    staircases both ways until nothing changes.
    """
    f_count = occ.shape[0]
    free = occ == _FREE
    trav = np.stack([erode(free[f], clearance, res) for f in range(f_count)])
    labels = np.stack([components(trav[f]) for f in range(f_count)])
    reach = np.zeros_like(trav)

    def add(f, xy):
        if not 0 <= f < f_count:
            return False
        r, c = cell_of(xy, res, origin)
        if not (0 <= r < occ.shape[1] and 0 <= c < occ.shape[2]) or labels[f, r, c] < 0 or reach[f, r, c]:
            return False
        reach[f] |= labels[f] == labels[f, r, c]
        return True

    def at(f, xy):
        r, c = cell_of(xy, res, origin)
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
    near = np.stack([dilate_within(reach[f], free[f], steps) for f in range(f_count)])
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
    reach, near = reachable_sets(occ, res, origin, np.asarray(world.start_pose)[:2], stairs, clearance)
    ok = np.zeros(mask.shape, dtype=bool)
    h, w = occ.shape[1:]
    for i in np.nonzero(mask)[0]:
        f = int(floors[i])
        r, c = cell_of(pos[i], res, origin)
        inside = 0 <= r < h and 0 <= c < w
        ok[i] = inside and bool(near[f, r, c])
        if cls[i] == STAIRS:
            rt, ct = cell_of(tops[i], res, origin)
            ok[i] = inside and bool(reach[f, r, c]) and f + 1 < occ.shape[0] and 0 <= rt < h and 0 <= ct < w \
                and bool(reach[f + 1, rt, ct])
    return reach, ok


def all_reachable(world: World) -> bool:
    """Every placed object is reachable from the start."""
    _, ok = reachability(world)
    return bool(np.all(ok[np.asarray(world.obj_mask)]))


__all__ = ["ROBOT_CLEARANCE", "REACH_M", "reachable_sets", "reachability", "all_reachable"]
