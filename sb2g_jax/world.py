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

Modules, by job (this one is the public face; it re-exports their public names and builds worlds by
name): ``world_pytree`` (the ``World`` pytree, padding, stacking, summary), ``raster`` (raster
morphology and the wall-box cover), ``world_reach`` (reachability), ``world_objects`` (object
placement and packing), ``world_office`` (the procedural office), ``ros_map`` (reading map_server
maps), ``world_from_map`` (maps to a ``World``). The constants below are the generators'
parameters, which study fingerprints record (``study``).
"""

from __future__ import annotations

import math
import os
import pathlib

import numpy as np

# Re-exported: the names this module has always had (callers use ``world.X``); the upper-case ones
# are also the generator parameters that study fingerprints record, so the set must stay as it is.
from sb2g_jax.config import CLASS_NAMES, DOOR, FIRE_EXTINGUISHER, OTHER, STAIRS  # noqa: F401
from sb2g_jax.raster import rasterize_boxes, wall_boxes_cells  # noqa: F401
from sb2g_jax.ros_map import load_ros_map, parse_map_yaml, rotate_to_world  # noqa: F401
from sb2g_jax.world_from_map import (ROS_CROP_MARGIN, ROS_DEFAULT_RESOLUTION, ROS_DOOR_WIDTH_RANGE,  # noqa: F401
                                     ROS_FALLBACK_DOOR_WIDTH, ROS_STAIR_LENGTH, ROS_STAIR_WIDTH, from_ros_map)
from sb2g_jax.world_objects import (DISTRACTOR_HEIGHT_RANGE, DOOR_HEIGHT, DOORWAY_KEEPOUT,  # noqa: F401
                                    EXTINGUISHER_HEIGHT, GAUGE_LOW_RANGE, GAUGE_OK_PROB, GAUGE_OK_RANGE,
                                    WALL_OBJECT_SPACING)
from sb2g_jax.world_office import OFFICE_MAX_WALL_BOXES, office  # noqa: F401
from sb2g_jax.world_pytree import MAX_OBJECTS, World, pad_world, stack_sizes, stack_worlds, world_summary  # noqa: F401
from sb2g_jax.world_reach import REACH_M, ROBOT_CLEARANCE, reachability  # noqa: F401

_SHARED_MAPS = pathlib.Path(__file__).resolve().parents[2] / "shared" / "maps"


# ----------------------------------------------------------------------------------------------
# Worlds by name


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
    """Names of the built-in worlds: the registered generators (``"office"`` first) and every map
    folder (holding a YAML) in the maps dir."""
    d = pathlib.Path(directory) if directory is not None else maps_dir()
    names = list(_GENERATORS)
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
    if name in _GENERATORS:
        return _GENERATORS[name](key, **kwargs)
    d = pathlib.Path(directory) if directory is not None else maps_dir()
    folder = d / name
    yaml = _map_yaml(folder) if folder.is_dir() else None
    if yaml is None:
        raise ValueError(f"unknown world {name!r}; built-in worlds: {', '.join(builtin_worlds(d))}")
    return from_ros_map(yaml, key, **kwargs)


_GENERATORS: dict = {"office": office}  # name -> generator(key, **kw) -> World (register_world)


def register_world(name: str, generator, *, overwrite: bool = False):
    """Adds a world generator by name, for ``build_world``, ``sb2g study --world NAME`` (with
    ``--import MODULE``), ``study.StudySpec.worlds`` and ``sb2g maps``; returns ``generator``.

    ``generator(key, num_floors=None) -> World``: the key places the objects (a study's episode i
    passes ``fold_in(PRNGKey(seed), i)``), ``num_floors`` is ``--floors`` (``None``: its default).
    A study identifies such a world by its name and the generator's module and qualified name
    (spec.json): a changed generator under the same name is not detected.

    Raises ``ValueError`` for a name that is empty, holds ``+``, ``/``, ``,`` or whitespace, ends
    in ``.yaml`` / ``.yml``, is ``office``, or is registered already without ``overwrite``;
    ``TypeError`` for a generator that is not callable.
    """
    bad = (not isinstance(name, str) or not name or any(c in name for c in "+/, \t\n")
           or name.lower().endswith((".yaml", ".yml")) or name == "office")
    if bad:
        raise ValueError(f"world.register_world: name must be a non-empty string without '+', '/', ',' or spaces, "
                         f"not a .yaml path and not 'office', got {name!r}")
    if not callable(generator):
        raise TypeError(f"world.register_world: {name}: generator must be callable (key, num_floors=None) -> World")
    if name in _GENERATORS and not overwrite:
        raise ValueError(f"world.register_world: world {name!r} is already registered (overwrite=True replaces it)")
    _GENERATORS[name] = generator
    return generator


def world_generators() -> dict:
    """The registered world generators by name (``office`` first), a copy."""
    return dict(_GENERATORS)


def build_world(name: str, key, *, floors: int | None = None, directory=None) -> World:
    """A world by name, as the study and the command line accept it: ``"office"`` (the procedural
    office, ``floors`` default 2) or another registered generator (``register_world``), a ROS map YAML path (its plan copied on ``floors`` floors, default
    1), several YAML paths joined by ``+`` (one plan per floor from the ground up: ``a.yaml+b.yaml``;
    ``floors``, if given, must equal their number), or a built-in map folder name
    (``builtin_worlds``). The key places the objects.

    Raises ``ValueError`` naming the world when it is none of these or ``floors`` is not an int >= 1.
    """
    if floors is not None and (isinstance(floors, bool) or not isinstance(floors, int) or floors < 1):
        raise ValueError(f"floors must be an int >= 1, got {floors!r}")
    kw = {} if floors is None else {"num_floors": floors}
    if name in _GENERATORS:
        return _GENERATORS[name](key, **kw)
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


__all__ = [
    "World", "office", "from_ros_map", "load_ros_map", "rotate_to_world", "study_duration", "build_world", "register_world",
    "world_generators", "OFFICE_REACHABLE_M2",
    "parse_map_yaml", "pad_world", "stack_sizes", "stack_worlds",
    "reachability", "wall_boxes_cells", "rasterize_boxes", "world_summary", "builtin_worlds", "builtin_world",
    "builtin_map_yaml",
    "maps_dir", "ROBOT_CLEARANCE", "REACH_M", "MAX_OBJECTS", "OFFICE_MAX_WALL_BOXES",
]
