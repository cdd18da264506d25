"""A ``World`` from ROS map_server maps: crop and resample, connect floors, place objects.

``from_ros_map`` reads the maps (``ros_map``), puts them on one grid, draws a start pose, joins the
floors by straight staircases, fills free islands the robot cannot reach, and places doors in
doorways and extinguishers and distractors on walls, only where they are reachable
(``world_reach``). A door stands in a doorway (free cells, centred in the gap), ``obj_yaw`` one of
the two normals, by key. Doors do not block motion: in the simulation a door is an object to
inspect, its state (``door_open``, ``door_width``) a hidden attribute.
"""

from __future__ import annotations

import math
import pathlib
import warnings

import numpy as np

from sb2g_jax.config import CLASS_NAMES, DOOR, FIRE_EXTINGUISHER, OTHER, STAIRS
from sb2g_jax.raster import components, dilate_within, erode, run_extent, shift
from sb2g_jax.ros_map import load_ros_map
from sb2g_jax.world_objects import (DOOR_HEIGHT, DOORWAY_KEEPOUT, WALL_OBJECT_SPACING, ObjectList, check_counts,
                                    pack, place_on_walls, spread, stair_floors)
from sb2g_jax.world_pytree import _FREE, _OCC, _UNKNOWN, MAX_OBJECTS, World, numpy_rng
from sb2g_jax.world_reach import REACH_M, ROBOT_CLEARANCE, all_reachable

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
        start, end = run_extent(fr)
        length = np.where(start >= 0, end - start, 0)
        wstart, wend = run_extent(~fr)  # jambs continue through non-free cells ...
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
                    path &= shift(fr, sgn * d, 0, False)
                    ok_any |= path & (shift(length, sgn * d, 0, 0) >= length + wider)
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
        labels = components(cand | shift(cand, 0, 1, False) | shift(cand, 0, -1, False))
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


class _MapBuild:
    """What the placement steps of one ``from_ros_map`` call share (NumPy, mutated step by step)."""

    def __init__(self, name, plans, res, origin, fh, rng, clearance):
        self.name, self.plans, self.res, self.origin, self.fh, self.rng = name, plans, res, origin, fh, rng
        self.num_floors = plans.shape[0]
        self.free = plans == _FREE  # [F, H, W] free in the source plan
        self.trav = np.stack([erode(self.free[f], clearance, res) for f in range(self.num_floors)])
        self.labels = np.stack([components(self.trav[f]) for f in range(self.num_floors)])
        self.reach = np.zeros_like(self.trav)  # [F, H, W] reachable traversable cells, grown floor by floor
        self.exclude = np.zeros(plans.shape, bool)  # [F, H, W] no wall object here (doorways, stairs)
        self.keep = int(math.ceil(DOORWAY_KEEPOUT / res))  # cells of keep-out around a doorway
        self.objs = ObjectList()

    def biggest(self, f):
        """``[H, W]`` the largest traversable component of floor ``f``."""
        vals, counts = np.unique(self.labels[f][self.trav[f]], return_counts=True)
        return self.labels[f] == vals[np.argmax(counts)] if vals.size else np.zeros_like(self.trav[f])

    def block(self, f, rc0, rc1, pad):
        """Excludes the cells from ``rc0`` to ``rc1`` (inclusive) of floor ``f`` and ``pad`` cells around them."""
        self.exclude[f, max(0, rc0[0] - pad):rc1[0] + pad + 1, max(0, rc0[1] - pad):rc1[1] + pad + 1] = True

    def cell_xy(self, r, c):
        """The world (x, y) of the centre of cell (r, c)."""
        return self.origin[0] + (c + 0.5) * self.res, self.origin[1] + (r + 0.5) * self.res


def _map_start(mb: _MapBuild, clearance):
    """The start pose: among the roomiest cells (clearance >= 0.5 m where possible) of floor 0's largest
    traversable component, which becomes floor 0's reachable set; a uniform heading."""
    mb.reach[0] = mb.biggest(0)
    roomy = mb.reach[0] & erode(mb.free[0], max(0.5, clearance), mb.res)
    pool = roomy if roomy.any() else mb.reach[0]
    rs, cs = np.nonzero(pool)
    k = int(mb.rng.integers(rs.size))
    x, y = mb.cell_xy(rs[k], cs[k])
    return (x, y, 0.0, float(mb.rng.uniform(-math.pi, math.pi)))


def _stair_candidates(mb: _MapBuild, wide, f, n):
    """Straight runs of ``n`` cells from a reachable cell of floor ``f``, free and wide on both floors:
    ``[(r, c, dr, dc)]``, those landing in floor ``f + 1``'s reachable set (or, before it has one,
    preferably in its largest component)."""
    both = wide[f] & wide[f + 1]
    cands = []
    for dr, dc in ((0, 1), (0, -1), (1, 0), (-1, 0)):
        ok = both & mb.reach[f]
        for s_ in range(1, n + 1):
            ok &= shift(both, dr * s_, dc * s_, False)
        rr, cc = np.nonzero(ok)
        cands += [(r, c, dr, dc) for r, c in zip(rr, cc)]
    if mb.reach[f + 1].any():
        return [cnd for cnd in cands if mb.reach[f + 1][cnd[0] + cnd[2] * n, cnd[1] + cnd[3] * n]]
    top_big = mb.biggest(f + 1)
    on_big = [cnd for cnd in cands if top_big[cnd[0] + cnd[2] * n, cnd[1] + cnd[3] * n]]
    return on_big or cands


def _place_stair(mb: _MapBuild, cands, f, n) -> bool:
    """Places one staircase from floor ``f`` at a random candidate clear of the keep-outs; False if none is."""
    for j in mb.rng.permutation(len(cands)):
        r, c, dr, dc = cands[j]
        rt, ct = r + dr * n, c + dc * n
        mid = ((r + rt) // 2, (c + ct) // 2)
        if any(mb.exclude[g][cell] for g in (f, f + 1) for cell in ((r, c), (rt, ct), mid)):
            continue
        yaw = math.atan2(dr, dc)
        top = mb.cell_xy(rt, ct) + ((f + 1) * mb.fh, yaw)
        mb.objs.add(STAIRS, f, mb.cell_xy(r, c) + (f * mb.fh,), yaw, top=top, length=n * mb.res,
                    width=ROS_STAIR_WIDTH)
        pad = int(math.ceil((ROS_STAIR_WIDTH / 2 + WALL_OBJECT_SPACING) / mb.res))
        lo, hi = (min(r, rt), min(c, ct)), (max(r, rt), max(c, ct))
        mb.block(f, lo, hi, pad)
        mb.block(f + 1, lo, hi, pad)
        if not mb.reach[f + 1].any():
            mb.reach[f + 1] = mb.labels[f + 1] == mb.labels[f + 1][rt, ct]
        return True
    return False


def _map_stairs(mb: _MapBuild, num_stairs):
    """Staircases: a straight run of ``ROS_STAIR_LENGTH`` along an axis, its ``ROS_STAIR_WIDTH``-wide
    rectangle free on both floors; floor f + 1 becomes reachable from where the first staircase onto
    it lands. Raises ``ValueError`` when one does not fit."""
    n = int(math.ceil(ROS_STAIR_LENGTH / mb.res))
    wide = np.stack([erode(mb.free[f], ROS_STAIR_WIDTH / 2, mb.res) for f in range(mb.num_floors)])
    for placed, f in enumerate(stair_floors(num_stairs, mb.num_floors)):
        if not _place_stair(mb, _stair_candidates(mb, wide, f, n), f, n):
            raise ValueError(f"{mb.name}: room for only {placed} of {num_stairs} staircases; "
                             "floors would not all be connected")


def _fill_islands(mb: _MapBuild):
    """The truth ``[F, H, W]`` int8 (unknown occupied) and the approach region ``near`` of the reachable set.

    Free islands the reachable part cannot reach through free cells are enclosed by occupied cells
    (unknown counts as occupied), so neither sight nor motion can enter them: filling them changes
    nothing observable and removes most of a SLAM map's wall boxes.
    """
    truth = (mb.plans != _FREE).astype(np.int8)
    for f in range(mb.num_floors):
        fl = components(mb.free[f])
        kept = np.unique(fl[mb.reach[f] & (fl >= 0)])
        truth[f] = np.where(mb.free[f] & ~np.isin(fl, kept), np.int8(_OCC), truth[f])
    free = truth == _FREE
    steps = int(math.ceil(REACH_M / mb.res))
    near = np.stack([dilate_within(mb.reach[f], free[f], steps) for f in range(mb.num_floors)])
    return truth, near


def _door_sites(mb: _MapBuild, truth, near) -> list[list]:
    """Per floor, door sites in random order: detected doorways first, then fallback gaps. Every
    detected doorway gets a keep-out for wall objects, not only those that get a door."""
    free = truth == _FREE
    door_sites = []
    for f in range(mb.num_floors):
        sites = _find_doorways(free[f], near[f] & ~mb.exclude[f], mb.plans[f] == _OCC, mb.res, ROS_DOOR_WIDTH_RANGE)
        sites = [sites[j] for j in mb.rng.permutation(len(sites))]
        for xc, yc, _, _ in sites:
            mb.block(f, (int(yc), int(xc)), (int(yc), int(xc)), mb.keep)
        fallback = _fallback_doorways(free[f], near[f] & ~mb.exclude[f], mb.res, ROS_FALLBACK_DOOR_WIDTH, sites,
                                      WALL_OBJECT_SPACING)
        door_sites.append(sites + [fallback[j] for j in mb.rng.permutation(len(fallback))])
    return door_sites


def _map_doors(mb: _MapBuild, door_sites, num_doors, door_open_prob) -> int:
    """Doors spread over floors, each at the floor's next site outside earlier doors' keep-out, facing
    one of the site's two normals; returns how many were placed."""
    placed_doors = 0
    used = [0] * mb.num_floors
    door_keepout = np.zeros(mb.plans.shape, bool)
    keep = mb.keep
    for f in spread(mb.rng, num_doors, range(mb.num_floors)):
        while used[f] < len(door_sites[f]):
            xc, yc, yaw, width = door_sites[f][used[f]]
            used[f] += 1
            r, c = int(yc), int(xc)
            if door_keepout[f, r, c]:  # within the keep-out of a door placed before
                continue
            if mb.rng.random() < 0.5:
                yaw = yaw - math.pi if yaw > 0 else yaw + math.pi
            mb.objs.add(DOOR, f, (mb.origin[0] + xc * mb.res, mb.origin[1] + yc * mb.res, f * mb.fh + DOOR_HEIGHT),
                        yaw, width=width, open=bool(mb.rng.random() < door_open_prob))
            mb.block(f, (r, c), (r, c), keep)
            door_keepout[f, max(0, r - keep):r + keep + 1, max(0, c - keep):c + keep + 1] = True
            placed_doors += 1
            break
    return placed_doors


def _map_wall_objects(mb: _MapBuild, truth, near, counts) -> list[str]:
    """Extinguishers and distractors on walls of the source map (occupied pixels, never unknown space);
    returns what fell short, as phrases for the warning."""
    short = []
    for cls, count in counts:
        got = 0
        for f in spread(mb.rng, count, range(mb.num_floors)):
            got += place_on_walls(mb.rng, mb.objs, cls, f, 1, truth[f], near[f], mb.exclude[f], mb.res, mb.origin,
                                  mb.fh, wall_f=mb.plans[f] == _OCC)
        if got < count:
            short.append(f"{got} of {count} {CLASS_NAMES[cls]} objects")
    return short


def _plan_paths(yaml_path, num_floors, num_stairs):
    """The map paths, ``num_floors`` and ``num_stairs`` with their defaults (``from_ros_map``)."""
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
    return paths, num_floors, num_stairs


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
    paths, num_floors, num_stairs = _plan_paths(yaml_path, num_floors, num_stairs)
    check_counts(num_floors, num_extinguishers, num_doors, num_stairs, num_distractors, max_objects, floor_height)
    plans, res, origin = _load_plans(paths, resolution, crop_margin)
    if len(paths) == 1:
        plans = np.repeat(plans, num_floors, axis=0)
    name = "+".join(str(p) for p in paths)
    mb = _MapBuild(name, plans, res, origin, float(floor_height), numpy_rng(key), clearance)
    if not mb.trav[0].any():
        raise ValueError(f"{name}: no free space with {clearance} m clearance at resolution {res}")
    start = _map_start(mb, clearance)
    _map_stairs(mb, num_stairs)
    truth, near = _fill_islands(mb)
    door_sites = _door_sites(mb, truth, near)
    placed_doors = _map_doors(mb, door_sites, num_doors, door_open_prob)
    short = [f"{placed_doors} of {num_doors} doors"] if placed_doors < num_doors else []
    short += _map_wall_objects(mb, truth, near, ((FIRE_EXTINGUISHER, num_extinguishers), (OTHER, num_distractors)))
    items = mb.objs.items
    if short:
        warnings.warn(f"{name}: room for only " + ", ".join(short) + f" (placed {len(items)} objects: "
                      + ", ".join(f"{sum(it['cls'] == c for it in items)} {CLASS_NAMES[c]}"
                                  for c in range(len(CLASS_NAMES))) + ")", UserWarning, stacklevel=2)
    world = pack(mb.objs, truth, res, origin, mb.fh, start, max_objects, max_wall_boxes, name)
    if not all_reachable(world):
        raise RuntimeError(f"{name}: placed an unreachable object (bug; please report)")
    return world


__all__ = ["ROS_DEFAULT_RESOLUTION", "ROS_CROP_MARGIN", "ROS_DOOR_WIDTH_RANGE", "ROS_FALLBACK_DOOR_WIDTH",
           "ROS_STAIR_LENGTH", "ROS_STAIR_WIDTH", "from_ros_map"]
