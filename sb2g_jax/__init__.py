"""sb2g_jax: the Semantic Belief Behavior Graph (SB2G) in JAX.

Modules: ``config`` (parameter pytrees), ``grid`` (occupancy grids, segment traversal),
``observation`` (the detection model), ``belief`` (beliefs and the update tau), ``world``
(floor plans and objects), ``sim`` (the MJX simulator), ``mapping`` (occupancy and coverage),
``entropy`` (expected entropy of a plan), ``bnb`` (branch-and-bound planner), ``active_search``
(the receding-horizon search policy), ``navigation`` (grid planning and following),
``calibrate`` / ``collect`` (fitting the observation model to detection logs), ``graph`` (the
SB2G graph: behaviours, belief-set edges), ``behaviors`` (coverage, search, inspection, stairs),
``episode`` (Algorithm 1 closed loop in the simulator, the four methods), ``study`` (batched,
checkpointed, device-sharded Monte Carlo studies), ``distributed`` (a study as several processes on
``jax.distributed``).
"""

from sb2g_jax import (active_search, behaviors, belief, bnb, calibrate, collect, config, distributed, entropy, episode,
                      graph, grid, mapping, navigation, observation, sim, study, world)
from sb2g_jax.belief import Belief, Detections, ObjectBelief, RobotBelief
from sb2g_jax.config import (
    CLASS_NAMES, DOOR, FIRE_EXTINGUISHER, INSPECTED, NUM_CLASSES, OTHER, REJECTED, STAIRS, TO_INSPECT,
    PlannerConfig, SensorParams, TransitionThresholds)
from sb2g_jax.bnb import SearchResult
from sb2g_jax.grid import OccupancyGrid

__version__ = "0.1.0"

__all__ = [
    "active_search", "behaviors", "belief", "bnb", "calibrate", "distributed", "episode", "graph", "collect", "config", "entropy", "grid", "mapping", "navigation",
    "observation", "sim", "study", "world",
    "PlannerConfig", "SearchResult",
    "Belief", "Detections", "ObjectBelief", "RobotBelief", "SensorParams", "TransitionThresholds",
    "OccupancyGrid", "CLASS_NAMES", "FIRE_EXTINGUISHER", "DOOR", "STAIRS", "OTHER", "NUM_CLASSES",
    "TO_INSPECT", "INSPECTED", "REJECTED",
]
