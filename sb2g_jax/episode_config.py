"""The episode's settings: ``EpisodeConfig`` (static: sizes, cell counts, the simulator's and the
planner's configs; changing one recompiles), ``EpisodeParams`` (its tunable floats as traced leaves,
for sweeps in one compilation) and ``config_for`` (a config's cell counts fitted to a world's
resolution)."""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import jax
import numpy as np

from sb2g_jax import behaviors as beh
from sb2g_jax import belief as bel
from sb2g_jax import navigation as nav
from sb2g_jax import sim
from sb2g_jax.config import NUM_CLASSES, PlannerConfig
from sb2g_jax.robot import ROBOT


# The closed loop's planner on a CPU backend: T = 4, n = 12, K = 16 (a 2-core CPU runs the 20-office
# study with it in minutes; Table I's planner takes seconds a decision there). No dives, no random
# sequences: at this size the beams and the local search give the start incumbent and the loop proves
# most plans optimal (bench_planner_peers).
CPU_LOOP_PLANNER = PlannerConfig(horizon=4, num_primitives=12, num_samples=16, node_budget=256, expansion_batch=32,
                                 frontier_capacity=2048, beam_width=4, dive_batch=0, shooting_samples=0)


# The closed loop's planner on an accelerator: Table I's (T = 8, n = 20, K = 32, budget 8192) with
# the branch and bound's loop capped at 32 iterations (2048 expansions). A GPU pays an iteration
# whether it expands 64 nodes or 1, and a vmapped batch of searches runs its longest search's
# iterations: the cap bounds a decision's time (benchmarks/RESULTS.md, "Session 17").
ACCELERATOR_LOOP_PLANNER = PlannerConfig(max_iterations=32)


def loop_planner(backend: str | None = None) -> PlannerConfig:
    """The closed loop's default planner on ``backend`` (default ``jax.default_backend()``).

    On an accelerator, ``ACCELERATOR_LOOP_PLANNER``: Table I's ``PlannerConfig()`` (T = 8, n = 20,
    K = 32) with ``max_iterations=32``. On the 20 default offices (H100, 700 s) it inspected 9.60 of 10
    (all ten in 12 of 20) against 9.20 (9 of 20) uncapped and 9.20 (8 of 20) at the CPU setting, and its
    decision at 1000 episodes took 0.65 s against 1.77 s uncapped (benchmarks/RESULTS.md, "Session 17").
    On a CPU, ``CPU_LOOP_PLANNER`` (T = 4, n = 12, K = 16), the setting for the 2-core CI machine and
    laptops. Pass ``EpisodeConfig(planner=...)`` to choose any planner anywhere.
    """
    backend = jax.default_backend() if backend is None else backend
    return CPU_LOOP_PLANNER if backend == "cpu" else ACCELERATOR_LOOP_PLANNER


@dataclasses.dataclass(frozen=True)
class EpisodeConfig:
    """Static episode settings. ``planner.dt`` is the decision period.

    ``planner`` left ``None`` becomes ``loop_planner()`` (the backend's: Table I's on a GPU, ``T = 4`` on a
    CPU) when the config is made, so ``EpisodeConfig()`` asks JAX for its backend: make configs after
    ``jax.distributed.initialize`` in a multi-process job.
    """

    duration: float = 700.0  # s (DESIGN section 8)
    num_slots: int = 32  # object slots of the belief
    # Sensing at 5 Hz. Odometry: the yaw drift of a legged robot's visual-inertial odometry (about
    # 1 degree over an episode); SimConfig's default (10x more) is a wheel-odometry worst case.
    sim: sim.SimConfig = sim.SimConfig(sense_every=2, lidar_beams=128, odom_floor_noise=2e-4)
    # The closed loop's planner; None: the backend's (``loop_planner``), resolved when the config is made.
    planner: PlannerConfig | None = None
    behavior: beh.BehaviorParams = beh.BehaviorParams()
    clearance: float = ROBOT.radius  # m: planned paths keep cell centres this far from mapped walls (see decide)
    clearance_cells: int = 1  # static dilation half-width (cells); exact for clearance <= 1.5 cells
    # m: the world resolution the cell counts above and in behavior are meant for, and the ray
    # sampling density (every cell a LIDAR or coverage ray crosses is sampled); config_for fits a
    # config to a finer world.
    cell_size: float = 0.25
    escape_cells: int = 2  # free cells this close to the robot stay passable (it may stand in a margin)
    # m: cells whose centre lies this close to the robot's pose estimate at a control step join its
    # trail (agent.update_trail), which stays passable in its map unless mapped occupied (agent.view):
    # the body fitted there. Below sim.robot_radius (the body covers the cells); 0: no trail.
    trail_radius: float = 0.2
    frontier_min_cells: int = 4  # frontier cells a 5x5 window needs to count (mapping.informative_frontier)
    uncovered_window: int = 2  # camera-uncovered free cells count as coverage targets where a
    uncovered_min_cells: int = 12  # (2 w + 1)^2 window holds at least this many of them
    # m: coverage targets this close to any decision pose so far are dropped (coverage_exclusion).
    # As far as frontier_min_dist: a target the robot stood this close to without its cameras
    # covering it (behind a wall its drifted map lacks) is not covered by coming back, and with a
    # smaller radius the robot walks back and forth between two such clusters.
    visit_radius: float = 2.0
    # A coverage goal the robot made no progress to in a whole decision (odometry moved less than
    # this and turned less than stuck_turn) is dropped too: a robot caught on a wall corner would
    # push against it for good.
    stuck_move: float = 0.05  # m
    stuck_turn: float = 0.1  # rad
    # A coverage goal the robot got no closer to (geodesically, by stuck_progress m beyond the best
    # it reached) in stuck_decisions decisions in a row is dropped as well: against a wall missing
    # from its drifted map a robot rocks between two poses, moving and turning in every decision.
    stuck_progress: float = 0.25  # m
    stuck_decisions: int = 5
    # A search, inspection or stair goal the robot got no closer to in this many decisions in a row
    # is unreachable (the graph gives the target up; reopen_rejected may give it back): a robot
    # must not stand in NAVIGATE against a passage its body does not fit.
    stuck_target_decisions: int = 10
    nav_iters: int = 48  # distance-field sweeps per decision
    # Decisions a squeeze lasts once coverage finds targets left but none reachable (coverage.prepare):
    # paths then keep squeeze_clearance (one cell less than the body's, at least half a cell).
    squeeze_decisions: int = 10
    # Decisions after a wedge (a navigating decision without motion, coverage.wedge_count) whose
    # escape cells keep off the walls (agent.escape_cells): long enough to walk round the gap.
    wedge_decisions: int = 10
    # rad: heading error above which path following stops to turn before it moves on. pi: never;
    # the legged robot walks sideways and backwards while it turns (within the velocity limits),
    # so stopping to turn only costs time.
    turn_in_place: float = float(np.pi)
    lookahead_cells: int = 4
    frontier_reach_cells: int = 4
    frontier_min_dist: float = 2.0  # m: frontier cells closer to the robot are ignored by coverage
    # m: cameras "cover" free cells this close. 6 m: the detector's per-frame probability there is
    # still >= 1/3 for each class of interest (FE 0.33, door 0.57, stairs 0.42 by DESIGN's
    # defaults), so a few frames find what is there; a room is covered from its doorway and the
    # robot need not walk to its far end.
    coverage_range: float = 6.0
    coverage_rays: int = 13  # rays per camera for coverage (about 0.7 m apart at 6 m)
    # m: coverage drives to the nearest camera-unseen target instead of the nearest frontier when
    # the unseen one is nearer by more than this (coverage.prepare); inf: every frontier first, then
    # the space the cameras have not seen (the LIDAR maps rooms through their doorways from afar).
    unseen_penalty: float = float("inf")
    inspect_tolerance: float = 1.0  # m: a true object this close to the inspected slot is the one read
    arrival_radius: float = 2.0  # m: stair slots this close to where a traversal ends are that staircase
    association: str = "gated"
    recycle_prob: float | None = 0.95  # a full belief reuses slots this certainly OTHER (belief.update)
    # Duplicate slots of one object (bel.merge_duplicates, once per decision): m per class
    # (extinguisher, door, stairs, other), below the 2 m the world keeps wall objects apart; a
    # staircase's twin slot had sent the climb 0.5 m off.
    merge_radius: tuple = (1.0, 1.0, 1.5, 0.0)
    merge_prob: float = 0.7  # both slots this certain of the class
    # m: a detection joins a slot only this near it in the plane (belief.update's gate_m; inf: the
    # chi-square gate alone, through which a slot grown by the drift takes a neighbour's detections).
    gate_radius: float = float("inf")
    max_rejections: int = 2  # a slot is given up as one class at most this often (reopen_rejected)
    # Under vmap the planner runs on sub-batches of this fraction of the batch, holding the
    # episodes that search at that decision (bnb.search_where); speed only, not results.
    search_fraction: float = 0.25
    # Passes of the whole building coverage makes before the robot stands (coverage's docstring);
    # inf: it tours until the episode ends. A robot that had covered everything it knew of stood for
    # the rest of its episode while objects it had lost remained (benchmarks/RESULTS.md, "Session 18").
    coverage_passes: float = float("inf")

    def __post_init__(self):
        if self.planner is None:
            object.__setattr__(self, "planner", loop_planner())

    @property
    def decision_steps(self) -> int:
        return int(round(self.planner.dt / self.sim.control_dt))

    @property
    def num_decisions(self) -> int:
        return int(round(self.duration / self.planner.dt))

    def params(self) -> "EpisodeParams":
        """This config's tunable floats as an ``EpisodeParams`` (float32 leaves)."""
        return EpisodeParams(**{n: np.asarray(getattr(self, n), np.float32) for n in EPISODE_PARAMS})

    def validate(self) -> "EpisodeConfig":
        """Raises ``ValueError`` naming the field when a setting is inconsistent."""
        self.sim.validate()
        self.planner.validate()
        if not self.sim.robot_radius <= self.clearance:
            raise ValueError(f"EpisodeConfig.clearance ({self.clearance} m) must be at least sim.robot_radius "
                             f"({self.sim.robot_radius} m): planned paths must keep the robot's body off the walls")
        if not (self.cell_size > 0 and math.isfinite(self.cell_size)):
            raise ValueError(f"EpisodeConfig.cell_size must be > 0 m, got {self.cell_size}")
        if not self.duration > 0:
            raise ValueError(f"EpisodeConfig.duration must be > 0 seconds, got {self.duration}")
        ratio = self.planner.dt / self.sim.control_dt
        if abs(ratio - round(ratio)) > 1e-6 or round(ratio) < 1:
            raise ValueError(f"EpisodeConfig.planner.dt ({self.planner.dt}) must be a multiple of "
                             f"sim.control_dt ({self.sim.control_dt})")
        if self.num_slots < 1:
            raise ValueError(f"EpisodeConfig.num_slots must be >= 1, got {self.num_slots}")
        if self.frontier_reach_cells <= self.clearance_cells:
            raise ValueError("EpisodeConfig.frontier_reach_cells must exceed clearance_cells")
        if len(self.merge_radius) != NUM_CLASSES or any(not r >= 0 for r in self.merge_radius):
            raise ValueError(f"EpisodeConfig.merge_radius must be {NUM_CLASSES} radii >= 0 m (one per class), "
                             f"got {self.merge_radius}")
        if not self.gate_radius > 0:
            raise ValueError(f"EpisodeConfig.gate_radius must be > 0 m (inf: no distance gate), got {self.gate_radius}")
        if not 0.5 <= self.merge_prob < 1:
            raise ValueError(f"EpisodeConfig.merge_prob must be in [0.5, 1), got {self.merge_prob}")
        if not (self.visit_radius >= 0 and self.frontier_min_dist >= 0):
            raise ValueError(f"EpisodeConfig.visit_radius and frontier_min_dist must be >= 0 m, got {self.visit_radius}, "
                             f"{self.frontier_min_dist}")
        if not self.unseen_penalty >= 0:  # inf: frontiers first
            raise ValueError(f"EpisodeConfig.unseen_penalty must be >= 0 m (inf: every frontier first), "
                             f"got {self.unseen_penalty}")
        if not self.coverage_passes >= 1:  # inf: tour until the episode ends
            raise ValueError(f"EpisodeConfig.coverage_passes must be >= 1 (passes of the building; inf: no limit), "
                             f"got {self.coverage_passes}")
        if not 0 <= self.trail_radius < self.sim.robot_radius:
            raise ValueError(f"EpisodeConfig.trail_radius must be in [0, sim.robot_radius = {self.sim.robot_radius}) m "
                             f"(cells the robot's body covers), got {self.trail_radius}")
        if not (self.stuck_move >= 0 and self.stuck_turn >= 0):
            raise ValueError(f"EpisodeConfig.stuck_move and stuck_turn must be >= 0, got {self.stuck_move}, "
                             f"{self.stuck_turn}")
        if not self.stuck_progress > 0:
            raise ValueError(f"EpisodeConfig.stuck_progress must be > 0 m, got {self.stuck_progress}")
        if not (isinstance(self.stuck_target_decisions, int) and self.stuck_target_decisions >= 1):
            raise ValueError(f"EpisodeConfig.stuck_target_decisions must be an int >= 1, got "
                             f"{self.stuck_target_decisions!r}")
        for name in ("squeeze_decisions", "wedge_decisions"):
            value = getattr(self, name)
            if not (isinstance(value, int) and not isinstance(value, bool) and value >= 0):
                raise ValueError(f"EpisodeConfig.{name} must be an int >= 0 (0: none), got {value!r}")
        if not (isinstance(self.stuck_decisions, int) and self.stuck_decisions >= 1):
            raise ValueError(f"EpisodeConfig.stuck_decisions must be an int >= 1, got {self.stuck_decisions!r}")
        if not (isinstance(self.max_rejections, int) and self.max_rejections >= 1):
            raise ValueError(f"EpisodeConfig.max_rejections must be an int >= 1, got {self.max_rejections!r}")
        if not 0 <= self.turn_in_place <= np.pi + 1e-6:  # (pi as float32 rounds up)
            raise ValueError(f"EpisodeConfig.turn_in_place must be in [0, pi] rad, got {self.turn_in_place}")
        if not 0 < self.search_fraction <= 1:
            raise ValueError(f"EpisodeConfig.search_fraction must be in (0, 1], got {self.search_fraction}")
        if self.association not in bel.ASSOCIATIONS:
            raise ValueError(f"EpisodeConfig.association must be one of {bel.ASSOCIATIONS}")
        return self


def config_for(config: EpisodeConfig, world) -> EpisodeConfig:
    """``config`` with its resolution-dependent static sizes fitted to ``world`` (a concrete ``World``
    or a stacked batch: its finest resolution ``res``; or ``res`` itself, in m).

    The cell counts of a config mean metres at ``config.cell_size`` (0.25 m, the office's cells they
    were tuned on). On a finer world each is scaled by ``cell_size / res`` (rounded up; areas by its
    square): ``escape_cells``, ``uncovered_window`` / ``uncovered_min_cells``, ``lookahead_cells``,
    ``frontier_reach_cells``, and the behaviours' ``standoff_window`` and ``near_goal_cells``;
    ``clearance_cells`` becomes at least ``navigation.clearance_cells(clearance, res)`` (exact
    clearance); ``cell_size`` becomes ``res`` (the rays then sample every cell they cross). Counts
    kept at their 0.25 m values would shrink every distance they stand for on a finer grid (the
    clearance kept from walls, the stand-off search window, "at the stand-off"). A world no finer
    than ``cell_size`` returns ``config`` unchanged (the office keeps its compiled program).
    """
    res = float(np.min(np.asarray(getattr(world, "resolution", world))))
    if not (math.isfinite(res) and res > 0):
        raise ValueError(f"config_for: the world's resolution must be > 0 m, got {res}")
    cells = max(config.clearance_cells, nav.clearance_cells(config.clearance, res))
    if res >= config.cell_size * (1 - 1e-6):
        return config if cells == config.clearance_cells else dataclasses.replace(config, clearance_cells=cells)
    f = config.cell_size / res
    up = lambda n: int(math.ceil(n * f - 1e-6))  # noqa: E731
    behavior = dataclasses.replace(config.behavior, standoff_window=up(config.behavior.standoff_window),
                                   near_goal_cells=up(config.behavior.near_goal_cells))
    return dataclasses.replace(
        config, clearance_cells=cells, cell_size=res, escape_cells=up(config.escape_cells),
        uncovered_window=up(config.uncovered_window),
        uncovered_min_cells=int(math.ceil(config.uncovered_min_cells * f * f - 1e-6)),
        lookahead_cells=up(config.lookahead_cells),
        frontier_reach_cells=max(up(config.frontier_reach_cells), cells + 1), behavior=behavior)


# The episode settings a study may vary without a recompile (EpisodeParams): floats that only enter
# arithmetic. The others stay static: sizes and cell counts, and floats that set an array size or a
# Python branch (coverage_range sets the coverage rays' samples, clearance the dilation, recycle_prob
# may be None, search_fraction the planner's sub-batch).
EPISODE_PARAMS = ("visit_radius", "frontier_min_dist", "stuck_move", "stuck_turn", "stuck_progress",
                  "turn_in_place", "inspect_tolerance", "arrival_radius", "merge_radius", "merge_prob", "gate_radius", "trail_radius",
                  "coverage_passes", "unseen_penalty")


@dataclasses.dataclass(frozen=True)
class EpisodeParams:
    """The traced part of the episode settings: ``EpisodeConfig``'s fields of the same names
    (``EPISODE_PARAMS``), as pytree leaves.

    ``run_episode(..., episode_params=...)`` (and ``study.run_study(..., episode=...)``) uses these
    values in place of the config's constants, so a sweep over them (``[B]`` leaves under ``vmap``,
    one value per episode; ``merge_radius`` ``[B, L]``) runs in one compilation. Make one from a
    config with ``EpisodeConfig.params()`` and change fields with ``dataclasses.replace``.
    """

    visit_radius: Any  # [] m: coverage targets this close to a decision pose are dropped
    frontier_min_dist: Any  # [] m: frontier cells closer to the robot are ignored by coverage
    stuck_move: Any  # [] m: a coverage decision that moved less (and turned less than stuck_turn) made no progress
    stuck_turn: Any  # [] rad
    stuck_progress: Any  # [] m: geodesic progress a goal needs beyond the best reached
    turn_in_place: Any  # [] rad: heading error above which path following stops to turn
    inspect_tolerance: Any  # [] m: a true object this close to the inspected slot is the one read
    arrival_radius: Any  # [] m: stair slots this close to where a traversal ends are that staircase
    merge_radius: Any  # [L] m per class: slots this close are one object
    merge_prob: Any  # []: class probability both slots need to merge
    gate_radius: Any  # [] m: a detection joins a slot only this near it in the plane (inf: no limit)
    trail_radius: Any  # [] m: cells this close to the pose estimate join the robot's trail
    coverage_passes: Any  # []: passes of the whole building coverage makes before the robot stands
    unseen_penalty: Any  # [] m: a camera-unseen target beats the nearest frontier when nearer by more

    def validate(self) -> "EpisodeParams":
        """Raises ``ValueError`` naming the field when a concrete value is out of range (the ranges
        of ``EpisodeConfig.validate``); returns ``self``."""
        values = {n: getattr(self, n) for n in EPISODE_PARAMS}
        values["merge_radius"] = tuple(float(r) for r in np.ravel(np.asarray(values["merge_radius"])))
        try:
            dataclasses.replace(EpisodeConfig(), **{n: (v if n == "merge_radius" else float(np.asarray(v)))
                                                   for n, v in values.items()}).validate()
        except ValueError as err:
            raise ValueError(str(err).replace("EpisodeConfig.", "EpisodeParams.")) from None
        return self

    def apply(self, config: "EpisodeConfig") -> "EpisodeConfig":
        """``config`` with these values in place of its constants (inside a trace: traced values)."""
        return dataclasses.replace(config, **{n: getattr(self, n) for n in EPISODE_PARAMS})


jax.tree_util.register_dataclass(EpisodeParams, data_fields=list(EPISODE_PARAMS), meta_fields=[])
