"""The procedural office (DESIGN.md section 8): corridors, rooms, doorways, stairwells and objects.

Generation runs in NumPy, outside ``jit``; a JAX key seeds the generator (``numpy_rng``), so the
same key gives the same world bit for bit. Doors stand in room doorways (free cells, centred in
the gap) with ``obj_yaw`` the normal out of the room into the corridor; a staircase is its bottom
(z = floor's height) with ``obj_yaw`` the climbing direction, ``stair_top`` the pose reached on the
next floor. The stairwell (the stair's rectangle) is free on every floor, so the floor above can
be walked over it: a 2-D abstraction.
"""

from __future__ import annotations

import math

import numpy as np

from sb2g_jax.config import DOOR, FIRE_EXTINGUISHER, OTHER, STAIRS
from sb2g_jax.world_objects import (DOOR_HEIGHT, DOORWAY_KEEPOUT, ObjectList, check_counts, pack, place_on_walls,
                                    spread, stair_floors)
from sb2g_jax.world_pytree import _FREE, MAX_OBJECTS, World, numpy_rng
from sb2g_jax.world_reach import ROBOT_CLEARANCE, all_reachable, reachable_sets

# Default padded wall boxes per floor of the office.
OFFICE_MAX_WALL_BOXES = 96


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


def _metres_to_cells(res):
    return lambda x: int(round(x / res))


def _office_skeleton(rng, w_cells, h_cells, res) -> dict:
    """The corridors every floor shares: the main corridor's rows ``corridor``, the two room ``bands``
    (name, r0, r1), the ``blocks`` (c0, c1) of rooms between cross corridors ``vcorr`` (c0, c1), ``wall``
    thickness; all in cells."""
    m = _metres_to_cells(res)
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
    return dict(wall=wt, corridor=(cr0, cr1), bands=bands, blocks=blocks, vcorr=vcorr)


def _office_stairwells(rng, sk: dict, res, num_stairs) -> list[dict]:
    """Stairwells shared by all floors: rectangles (band, block, c0, c1) at an end of a block, each with
    a wide opening (oc0, oc1) onto the main corridor."""
    m = _metres_to_cells(res)
    wt, blocks = sk["wall"], sk["blocks"]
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
    return stairwells


def _office_rooms(rng, occ, sk: dict, res, b: int, rows, wall_rows, segment, rooms: list, doorways: list) -> None:
    """Rooms side by side across ``segment`` (c0, c1) of band ``b`` (``rows`` r0, r1), each with a doorway
    through ``wall_rows`` onto the main corridor and sometimes one onto an adjacent cross corridor.
    Carves ``occ`` and appends to ``rooms`` and ``doorways``."""
    m = _metres_to_cells(res)
    wt = sk["wall"]
    r0, r1 = rows
    s0, s1 = segment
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
        for v0, v1 in sk["vcorr"]:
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


def _office_floor(rng, sk: dict, stairwells: list[dict], w_cells, h_cells, res) -> dict:
    """One floor: the shared corridors and stairwells, and rooms of its own. ``occ [H, W]`` int8,
    ``doorways`` (rows, cols, yaw, width), ``rooms`` (r0, r1, c0, c1)."""
    wt = sk["wall"]
    cr0, cr1 = sk["corridor"]
    occ = np.ones((h_cells, w_cells), np.int8)
    occ[cr0:cr1, wt:w_cells - wt] = _FREE
    for v0, v1 in sk["vcorr"]:
        occ[wt:h_cells - wt, v0:v1] = _FREE
    rooms, doorways = [], []
    for b, (_, r0, r1) in enumerate(sk["bands"]):
        wall_rows = (cr0 - wt, cr0) if b == 0 else (cr1, cr1 + wt)
        for k, (a, z) in enumerate(sk["blocks"]):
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
            for segment in segments:
                _office_rooms(rng, occ, sk, res, b, (r0, r1), wall_rows, segment, rooms, doorways)
    return dict(occ=occ, doorways=doorways, rooms=rooms)


def _office_layout(rng, w_cells, h_cells, res, num_floors, num_stairs):
    """Corridors, rooms, doorways and stairwells of every floor, in cells.

    The corridor skeleton and the stairwells are shared by all floors (buildings stack them); rooms and
    their doorways are drawn per floor.
    """
    sk = _office_skeleton(rng, w_cells, h_cells, res)
    stairwells = _office_stairwells(rng, sk, res, num_stairs)
    floors = [_office_floor(rng, sk, stairwells, w_cells, h_cells, res) for _ in range(num_floors)]
    return dict(floors=floors, stairwells=stairwells, bands=sk["bands"], corridor=sk["corridor"], wall=sk["wall"])


def _office_stairs(objs: ObjectList, lay: dict, res, fh, num_stairs, num_floors, exclude) -> list:
    """A staircase in each stairwell, climbing away from the corridor (deterministic); marks the
    stairwells and their keep-out in ``exclude [F, H, W]``. Returns ``[(floor, bottom_xy, top_xy)]``."""
    stair_list = []
    for sw, f in zip(lay["stairwells"], stair_floors(num_stairs, num_floors)):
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
    return stair_list


def _office_doors(rng, objs: ObjectList, lay: dict, res, fh, num_doors, num_floors, door_open_prob) -> bool:
    """Doors in distinct room doorways, spread over floors; False when a floor ran out of doorways."""
    for f in spread(rng, num_doors, list(range(num_floors))):
        used = {(it["pos"][0], it["pos"][1]) for it in objs.items if it["cls"] == DOOR}
        cands = [d for d in lay["floors"][f]["doorways"]
                 if ((d["cols"][0] + d["cols"][1]) / 2 * res, (d["rows"][0] + d["rows"][1]) / 2 * res) not in used]
        if not cands:
            return False
        d = cands[int(rng.integers(len(cands)))]
        x, y = (d["cols"][0] + d["cols"][1]) / 2 * res, (d["rows"][0] + d["rows"][1]) / 2 * res
        objs.add(DOOR, f, (x, y, f * fh + DOOR_HEIGHT), d["yaw"], width=d["width"],
                 open=bool(rng.random() < door_open_prob))
    return True


def _office_attempt(rng, size, res, fh, counts: dict, num_floors, max_objects, max_wall_boxes, door_open_prob):
    """One layout with its objects, or ``None`` when the objects did not fit (reachability unchecked)."""
    sx = float(size[0])
    w_cells, h_cells = int(round(sx / res)), int(round(float(size[1]) / res))
    origin = np.zeros(2)
    lay = _office_layout(rng, w_cells, h_cells, res, num_floors, counts["stairs"])
    occ = np.stack([fl["occ"] for fl in lay["floors"]])
    objs = ObjectList()
    cr0, cr1 = lay["corridor"]
    # Start: main corridor of floor 0, facing along it.
    start = (float(rng.uniform(3.0, sx - 3.0)), (cr0 + cr1) / 2 * res, 0.0, float(rng.choice([0.0, math.pi])))
    exclude = np.zeros_like(occ, dtype=bool)
    stair_list = _office_stairs(objs, lay, res, fh, counts["stairs"], num_floors, exclude)
    _, near = reachable_sets(occ, res, origin, start[:2], stair_list, ROBOT_CLEARANCE)
    keep = int(math.ceil(DOORWAY_KEEPOUT / res))
    for f, fl in enumerate(lay["floors"]):
        for d in fl["doorways"]:
            exclude[f, max(0, d["rows"][0] - keep):d["rows"][1] + keep,
                    max(0, d["cols"][0] - keep):d["cols"][1] + keep] = True
    ok = _office_doors(rng, objs, lay, res, fh, counts["doors"], num_floors, door_open_prob)
    # Wall objects are drawn even after a failure, so that the generator's stream (and hence the
    # world of every key) is what it always was.
    for cls, count in ((FIRE_EXTINGUISHER, counts["extinguishers"]), (OTHER, counts["distractors"])):
        for f in spread(rng, count, list(range(num_floors))):
            if place_on_walls(rng, objs, cls, f, 1, occ[f], near[f], exclude[f], res, origin, fh) != 1:
                ok = False
    if not ok:
        return None
    return pack(objs, occ, res, origin, fh, start, max_objects, max_wall_boxes, "office")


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
    check_counts(num_floors, num_extinguishers, num_doors, num_stairs, num_distractors, max_objects, floor_height)
    sx, sy = float(size[0]), float(size[1])
    if not (0.05 <= resolution <= 0.5):
        raise ValueError(f"office: resolution must be in [0.05, 0.5] m, got {resolution}")
    if sx < 16.0 or sy < 14.0:
        raise ValueError(f"office: size must be at least 16 m x 14 m, got {size}")
    rng = numpy_rng(key)
    counts = dict(extinguishers=num_extinguishers, doors=num_doors, stairs=num_stairs, distractors=num_distractors)
    for _attempt in range(32):
        world = _office_attempt(rng, (sx, sy), float(resolution), float(floor_height), counts, num_floors,
                                max_objects, max_wall_boxes, door_open_prob)
        if world is not None and all_reachable(world):
            return world
    raise RuntimeError("office: no connected layout in 32 attempts (please report this key)")


__all__ = ["OFFICE_MAX_WALL_BOXES", "office"]
