"""sb2g_jax: the Semantic Belief Behavior Graph (SB2G) in JAX.

Modules: ``config`` (parameter pytrees), ``grid`` (occupancy grids, segment traversal),
``observation`` (the detection model), ``belief`` (beliefs and the update tau), ``world`` (floor
plans and objects; by job in ``world_pytree``, ``raster``, ``world_reach``, ``world_objects``,
``world_office``, ``ros_map``, ``world_from_map``), ``robot`` (the one robot model), ``floors``
(the floor rule), ``sim`` (the MJX simulator), ``mapping`` (occupancy and coverage), ``entropy``
(expected entropy of a plan), ``bnb`` (branch-and-bound planner), ``active_search`` (the
receding-horizon search policy), ``navigation`` (grid planning and following), ``calibrate`` /
``collect`` (fitting the observation model to detection logs; by job in ``calib_log``,
``calib_sim``, ``calib_likelihood``, ``calib_fit``, ``calib_plot``, ``sensor_io``), ``graph`` (the
SB2G graph machinery: behaviours, their memories, belief-set edges), ``behaviors`` (search,
inspection, stairs, and the behaviours' contract), ``coverage`` (the coverage behaviour),
``sb2g_graph`` (the SB2G graph of every method), ``methods`` (methods registered by name),
``agent`` (the robot's stages of a decision), ``referee`` (scoring against the truth),
``batching`` (an expensive step only where a batch needs it), ``episode`` (Algorithm 1 closed loop
in the simulator, the four methods), ``study`` (batched, checkpointed, device-sharded Monte Carlo
studies), ``distributed`` (a study as several processes on ``jax.distributed``), ``checks`` (input
checks at the entry points).

Submodules and the names below load on first use (PEP 562): ``import sb2g_jax`` alone does not
import JAX, MuJoCo or orbax, so the ``sb2g`` command answers ``--help``, ``--version`` and a bad
flag in a moment instead of seconds. ``sb2g_jax.bnb``, ``from sb2g_jax import SensorParams`` and
``import sb2g_jax.bnb`` all work as with eager imports.
"""

import importlib

__version__ = "0.1.0"

_SUBMODULES = ("active_search", "agent", "batching", "behaviors", "belief", "belief_soa", "bnb", "calib_fit", "calib_likelihood",
               "calib_log", "calib_plot", "calib_sim", "calibrate", "checks", "collect", "compile_cache", "config",
               "coverage", "distributed", "entropy", "episode", "floors", "graph", "grid", "linalg3", "mapping", "methods", "navigation",
               "observation", "raster", "referee", "robot", "ros_map", "sb2g_graph", "sensor_io", "sim", "study",
               "world", "world_from_map", "world_objects", "world_office", "world_pytree", "world_reach")
_NAMES = {  # exported name -> the submodule that defines it
    "PlannerConfig": "config", "SensorParams": "config", "TransitionThresholds": "config", "CLASS_NAMES": "config",
    "FIRE_EXTINGUISHER": "config", "DOOR": "config", "STAIRS": "config", "OTHER": "config",
    "NUM_CLASSES": "config", "TO_INSPECT": "config", "INSPECTED": "config", "REJECTED": "config",
    "SearchResult": "bnb", "OccupancyGrid": "grid",
    "Belief": "belief", "Detections": "observation", "ObjectBelief": "belief", "RobotBelief": "belief",
}


def __getattr__(name):
    if name in _SUBMODULES:
        return importlib.import_module(f"sb2g_jax.{name}")
    if name in _NAMES:
        value = getattr(importlib.import_module(f"sb2g_jax.{_NAMES[name]}"), name)
        globals()[name] = value  # later lookups skip this function
        return value
    raise AttributeError(f"module 'sb2g_jax' has no attribute {name!r}")


def __dir__():
    return sorted(set(globals()) | set(_SUBMODULES) | set(_NAMES))


__all__ = [
    "active_search", "agent", "batching", "behaviors", "belief", "belief_soa", "bnb", "calibrate", "checks", "distributed", "episode", "graph",
    "collect", "config", "coverage", "entropy", "floors", "grid", "methods", "referee", "robot", "sb2g_graph", "mapping",
    "navigation", "observation", "sim", "study", "world",
    "PlannerConfig", "SearchResult",
    "Belief", "Detections", "ObjectBelief", "RobotBelief", "SensorParams", "TransitionThresholds",
    "OccupancyGrid", "CLASS_NAMES", "FIRE_EXTINGUISHER", "DOOR", "STAIRS", "OTHER", "NUM_CLASSES",
    "TO_INSPECT", "INSPECTED", "REJECTED",
]
