"""Parameter pytrees of SB2G and their validation.

Static structure (number of cameras ``C``, number of classes ``L``) is carried by array shapes;
every numeric constant is a traced leaf so that a study can ``vmap`` over sensor models.

Classes follow DESIGN.md section 3: ``FIRE_EXTINGUISHER=0, DOOR=1, STAIRS=2, OTHER=3`` where
``OTHER`` means "not an object of interest" (a distractor or nothing at all).
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import chex
import jax.numpy as jnp
import numpy as np

from sb2g_jax.robot import ROBOT, RobotModel, limits_of

# Semantic classes (DESIGN.md section 3).
FIRE_EXTINGUISHER = 0
DOOR = 1
STAIRS = 2
OTHER = 3
NUM_CLASSES = 4
CLASS_NAMES = ("fire_extinguisher", "door", "stairs", "other")

# Inspection status of an object slot.
TO_INSPECT = 0
INSPECTED = 1
REJECTED = 2

_DEFAULT_CONFUSION = (
    (0.85, 0.03, 0.02, 0.10),
    (0.03, 0.90, 0.02, 0.05),
    (0.02, 0.03, 0.90, 0.05),
    (0.35, 0.10, 0.05, 0.50),
)

# Tolerance for "rows of the confusion matrix sum to one" (float32 user input).
_ROW_SUM_TOL = 1e-4


@chex.dataclass(frozen=True)
class SensorParams:
    """Observation model of DESIGN.md section 4 (paper section IV-A).

    All leaves are arrays so the whole model can be traced, batched and differentiated
    (calibration fits it with optax). Shapes: ``C`` cameras, ``L`` classes.
    """

    cam_yaw: chex.Array  # [C] camera heading relative to the robot heading (rad)
    cam_half_fov: chex.Array  # [C] half field of view of each camera (rad), in (0, pi]
    max_range: chex.Array  # [] detection range (m)
    p0: chex.Array  # [L] base detection probability per class
    m0: chex.Array  # [L] best detection distance per class (m)
    v0: chex.Array  # [L] detection decay length per class (m)
    sigma_pd: chex.Array  # [] position noise per metre of distance
    sigma_pb: chex.Array  # [] position noise per radian of bearing off the camera axis
    sigma_pl: chex.Array  # [] position noise scale of the per-class term
    gamma: chex.Array  # [L] per-class noise factor, shared by position and yaw
    sigma_qd: chex.Array  # [] yaw noise per metre
    sigma_qb: chex.Array  # [] yaw noise per radian of bearing
    sigma_ql: chex.Array  # [] yaw noise scale of the per-class term
    confusion: chex.Array  # [L, L] C[true, detected], rows sum to 1
    score_sigma: chex.Array  # [] std of the detection score around its mean
    score_p: chex.Array  # [L] peak mean score per class
    score_m: chex.Array  # [L] distance of the peak mean score (m)
    score_v: chex.Array  # [L] decay length of the mean score (m)

    @classmethod
    def default(cls) -> "SensorParams":
        """The defaults of DESIGN.md section 4 (three cameras, four classes)."""
        f = lambda x: jnp.asarray(x, dtype=jnp.float32)  # noqa: E731
        return cls(
            cam_yaw=f([0.0, math.pi / 2, -math.pi / 2]),
            cam_half_fov=f([math.pi / 4] * 3),
            max_range=f(10.0),
            p0=f([0.90, 0.95, 0.90, 0.40]),
            m0=f([2.0, 3.0, 2.5, 2.0]),
            v0=f([4.0, 6.0, 4.0, 3.0]),
            sigma_pd=f(0.05),
            sigma_pb=f(0.30),
            sigma_pl=f(0.10),
            gamma=f([1.0, 2.0, 1.5, 1.0]),
            sigma_qd=f(0.02),
            sigma_qb=f(0.10),
            sigma_ql=f(0.05),
            confusion=f(_DEFAULT_CONFUSION),
            score_sigma=f(0.15),
            score_p=f([0.90, 0.90, 0.90, 0.70]),
            score_m=f([1.5, 2.5, 2.0, 1.5]),
            score_v=f([4.0, 6.0, 4.0, 3.0]),
        )

    @property
    def num_classes(self) -> int:
        return int(self.p0.shape[-1])

    @property
    def num_cameras(self) -> int:
        return int(self.cam_yaw.shape[-1])

    def validate(self) -> "SensorParams":
        """Checks shapes and ranges of every field; returns ``self`` when valid.

        Works on concrete values only (call it outside ``jit``). Leading batch dimensions are
        allowed (a batch of sensor models for a sweep), so only trailing shapes are checked.

        Raises:
          ValueError: naming the offending field and its allowed range or shape.
          TypeError: when a field is not numeric.
        """
        values = {}
        for name in self.__dataclass_fields__:
            raw = getattr(self, name)
            try:
                arr = np.asarray(raw, dtype=np.float64)
            except (TypeError, ValueError) as err:
                raise TypeError(f"SensorParams.{name} must be numeric, got {type(raw).__name__}") from err
            if not np.all(np.isfinite(arr)):
                raise ValueError(f"SensorParams.{name} must be finite, got {arr}")
            values[name] = arr

        conf = values["confusion"]
        if conf.ndim < 2 or conf.shape[-1] != conf.shape[-2] or conf.shape[-1] < 2:
            raise ValueError(f"SensorParams.confusion must have shape (L, L) with L >= 2 classes, got {conf.shape}")
        cam = values["cam_yaw"]
        if cam.ndim < 1 or cam.shape[-1] < 1:
            raise ValueError(f"SensorParams.cam_yaw must have shape (C,) with C >= 1 cameras, got {cam.shape}")
        c, l = cam.shape[-1], conf.shape[-1]
        batch = conf.shape[:-2]  # leading dimensions of a batch of sensor models
        expected = {
            "cam_yaw": (c,), "cam_half_fov": (c,), "max_range": (), "p0": (l,), "m0": (l,),
            "v0": (l,), "sigma_pd": (), "sigma_pb": (), "sigma_pl": (), "gamma": (l,),
            "sigma_qd": (), "sigma_qb": (), "sigma_ql": (), "confusion": (l, l),
            "score_sigma": (), "score_p": (l,), "score_m": (l,), "score_v": (l,),
        }
        for name, shape in expected.items():
            got = values[name].shape
            if got != batch + shape:
                raise ValueError(
                    f"SensorParams.{name} must have shape {batch + shape} (C={c} cameras from cam_yaw, L={l} classes from confusion"
                    f"{', batch ' + str(batch) if batch else ''}), got {got}")

        def check(name, ok, allowed):
            if not np.all(ok(values[name])):
                raise ValueError(f"SensorParams.{name} must be {allowed}, got {values[name]}")

        check("cam_half_fov", lambda v: (v > 0) & (v <= math.pi), "in (0, pi]")
        check("max_range", lambda v: v > 0, "> 0 (metres)")
        for name in ("p0", "score_p"):
            check(name, lambda v: (v >= 0) & (v <= 1), "a probability in [0, 1]")
        check("m0", lambda v: v >= 0, ">= 0 (metres)")
        check("score_m", lambda v: v >= 0, ">= 0 (metres)")
        for name in ("v0", "score_v", "score_sigma"):
            check(name, lambda v: v > 0, "> 0")
        for name in ("sigma_pd", "sigma_pb", "sigma_pl", "sigma_qd", "sigma_qb", "sigma_ql", "gamma"):
            check(name, lambda v: v >= 0, ">= 0")
        check("confusion", lambda v: (v >= 0) & (v <= 1), "entries in [0, 1]")
        row_sums = values["confusion"].sum(-1)
        if not np.all(np.abs(row_sums - 1.0) <= _ROW_SUM_TOL):
            raise ValueError(
                f"SensorParams.confusion rows must sum to 1 (within {_ROW_SUM_TOL}), got row sums {row_sums}")
        # A detection always has a positive position noise: at d = 0 and beta = 0 only the class
        # term is left, so it must be positive for every class that can be detected.
        floor = values["sigma_pl"][..., None] * values["gamma"]
        if not np.all(floor > 0):
            raise ValueError(
                "SensorParams.sigma_pl * SensorParams.gamma must be > 0 for every class "
                "(otherwise a detection at distance 0 has zero noise and the Kalman update is singular)")
        floor_q = values["sigma_ql"][..., None] * values["gamma"]
        if not np.all(floor_q > 0):
            raise ValueError("SensorParams.sigma_ql * SensorParams.gamma must be > 0 for every class")
        return self

    def replace_fields(self, **changes: Any) -> "SensorParams":
        """``replace`` that converts plain numbers and lists to float32 arrays."""
        return self.replace(**{k: jnp.asarray(v, dtype=jnp.float32) for k, v in changes.items()})


@chex.dataclass(frozen=True)
class TransitionThresholds:
    """Belief-set thresholds of DESIGN.md section 7 (paper Table I). Traced leaves."""

    search_prob: chex.Array  # [] B^search-l: p > search_prob
    search_std: chex.Array  # [] B^search-l: sqrt(max eig cov) < search_std (m)
    behavior_prob: chex.Array  # [] B^l: p > behavior_prob
    behavior_std: chex.Array  # [] B^l: sqrt(max eig cov) < behavior_std (m)
    behavior_dist: chex.Array  # [] B^l: E[d] < behavior_dist (m)
    reject_prob: chex.Array  # [] B^a: p < reject_prob

    @classmethod
    def default(cls) -> "TransitionThresholds":
        f = lambda x: jnp.asarray(x, dtype=jnp.float32)  # noqa: E731
        return cls(search_prob=f(0.7), search_std=f(5.0), behavior_prob=f(0.9),
                   behavior_std=f(1.0), behavior_dist=f(2.5), reject_prob=f(0.3))

    def validate(self) -> "TransitionThresholds":
        """Raises ``ValueError`` naming the field when a threshold is out of range."""
        v = {k: np.asarray(getattr(self, k), dtype=np.float64) for k in self.__dataclass_fields__}
        for name in ("search_prob", "behavior_prob", "reject_prob"):
            if not np.all((v[name] >= 0) & (v[name] <= 1)):
                raise ValueError(f"TransitionThresholds.{name} must be in [0, 1], got {v[name]}")
        for name in ("search_std", "behavior_std", "behavior_dist"):
            if not np.all(v[name] > 0):
                raise ValueError(f"TransitionThresholds.{name} must be > 0 (metres), got {v[name]}")
        if not np.all(v["reject_prob"] < v["search_prob"]):
            raise ValueError("TransitionThresholds.reject_prob must be < search_prob")
        return self


@dataclasses.dataclass(frozen=True)
class PlannerConfig:
    """Static settings of the active-search planner (DESIGN.md section 5; ``sb2g_jax.bnb``).

    Every field is a plain Python value, so a config is hashable and is passed to ``jax.jit`` as a
    static argument (changing it recompiles). Velocity limits default to the robot model's
    (``robot.ROBOT``, a Spot-like legged robot with lateral motion: forward up to 1.0 m/s, backward
    0.5 m/s, sideways 0.5 m/s, turning 1.0 rad/s); ``PlannerConfig.for_robot(robot)`` takes them
    from another. Primitives ``(vx, vy, wz)`` are drawn uniformly from this box (primitive 0 is
    "stand still" when ``include_stop``).
    """

    horizon: int = 8  # T: planning steps
    dt: float = 1.0  # seconds each primitive is held
    num_primitives: int = 20  # n: branching factor (same primitives at every node)
    num_samples: int = 32  # K: CRN outcome samples of the objective
    max_forward_speed: float = ROBOT.max_forward_speed  # vx <= this (m/s)
    max_backward_speed: float = ROBOT.max_backward_speed  # vx >= -this (m/s)
    max_lateral_speed: float = ROBOT.max_lateral_speed  # |vy| <= this (m/s)
    max_yaw_rate: float = ROBOT.max_yaw_rate  # |wz| <= this (rad/s)
    include_stop: bool = True  # primitive 0 is (0, 0, 0)
    w_pose: float = 1.0  # weight of the pose entropy in J (>= 0 for the lower bounds)
    w_class: float = 1.0  # weight of the class entropy in J (>= 0)
    node_budget: int = 8192  # branch and bound stops after expanding this many nodes (anytime)
    expansion_batch: int = 64  # nodes expanded together per while-loop iteration (each with n children)
    # Cap on the loop's iterations (0: none, the node budget alone). An iteration costs the same whether
    # its batch holds 1 or expansion_batch open nodes, and under vmap the batch runs its slowest search's
    # iterations: where open nodes are few, the cap bounds the cost the node budget does not.
    max_iterations: int = 0
    dive_batch: int = 16  # of those, up to this many deepest-first (the rest best-first): dives complete sequences
    frontier_capacity: int = 16384  # fixed size of the open-node arrays; overflow drops the worst, reported as a gap
    beam_width: int = 8  # width of the two beam rollouts that give the first incumbent
    shooting_samples: int = 1024  # random sequences scored at the start, the best a candidate incumbent (0: none)
    local_search_rounds: int = 4  # coordinate-descent rounds on the beams' incumbent (T n sequences each)
    bound_lookahead: int = 2  # steps of the coupled bound through the primitives' exact end points (0, 1, 2)
    distance_bins: int = 96  # planar-distance bins of the per-sample bound tables (bnb module docstring)
    bound_bins: int = 1024  # distance bins over [0, max_range] of the coupled pose bound (bnb module docstring)
    tangent_scales: tuple = (1.0, 0.7, 1.4)  # supporting lines of H_pose at these multiples of the incumbent's
    # One more supporting line where the samples the incumbent never detected are anchored at this multiple of
    # the most precision they can gain from the root (0: no such line).
    fill_scale: float = 0.25
    frame_cells: int = 128  # C: side of the robot-frame bound's grid in cells (0: no robot-frame bound)
    frame_cell: float = 0.125  # side of one robot-frame cell (m)
    frame_angles: int = 16  # off-axis angles of the robot-frame step-gain table
    shadow_bins: int = 2048  # bearing bins of the occlusion table seen from the belief mean (0: no occlusion bound)
    shadow_moves: int = 48  # cap of the moves-to-sight map (grid cells; its cost is this many 3 x 3 passes)
    frame_distance_bins: int = 256  # distance bins over [0, max_range] of the robot-frame step-gain table

    @classmethod
    def for_robot(cls, robot: RobotModel, **kwargs) -> "PlannerConfig":
        """A config whose velocity limits are ``robot``'s; ``kwargs`` set the other fields."""
        return cls(**limits_of(robot.validate()), **kwargs)

    @classmethod
    def cpu_small(cls, **changes) -> "PlannerConfig":
        """The CPU setting for short runs and tests: ``T = 4``, ``n = 12``, ``K = 16`` (a 2-core CPU plans this
        tree in tens of milliseconds and proves most decisions optimal; Table I's ``T = 8``, ``n = 20``,
        ``K = 32`` default is sized for a GPU). ``changes`` override fields."""
        small = dict(horizon=4, num_primitives=12, num_samples=16, node_budget=1024, expansion_batch=16,
                     frontier_capacity=2048, beam_width=4, bound_bins=256, distance_bins=48, bound_lookahead=1,
                     local_search_rounds=2, frame_cells=64, frame_distance_bins=128, shadow_bins=1024,
                     shadow_moves=24, dive_batch=4, shooting_samples=128)
        return dataclasses.replace(cls(**small), **changes)

    def validate(self) -> "PlannerConfig":
        """Checks every field; returns ``self``. Raises ``ValueError`` naming the field."""
        def need(name, ok, allowed):
            value = getattr(self, name)
            if not ok(value):
                raise ValueError(f"PlannerConfig.{name} must be {allowed}, got {value!r}")

        is_int = lambda v: isinstance(v, (int, np.integer)) and not isinstance(v, bool)  # noqa: E731
        is_num = lambda v: isinstance(v, (int, float, np.integer, np.floating)) and not isinstance(v, bool)  # noqa: E731
        for name in ("horizon", "num_primitives", "num_samples", "node_budget", "expansion_batch",
                     "frontier_capacity", "beam_width", "bound_bins"):
            need(name, lambda v: is_int(v) and v >= 1, "an int >= 1")
        need("distance_bins", lambda v: is_int(v) and v >= 2, "an int >= 2")
        for name in ("frame_cells", "shadow_bins"):
            need(name, lambda v: is_int(v) and v >= 0, "an int >= 0")
        for name in ("frame_angles", "frame_distance_bins", "shadow_moves"):
            need(name, lambda v: is_int(v) and v >= 1, "an int >= 1")
        need("frame_cell", lambda v: is_num(v) and math.isfinite(v) and v > 0, "a finite number > 0 (m)")
        need("local_search_rounds", lambda v: is_int(v) and v >= 0, "an int >= 0")
        for name in ("dive_batch", "shooting_samples", "max_iterations"):
            need(name, lambda v: is_int(v) and v >= 0, "an int >= 0")
        need("bound_lookahead", lambda v: is_int(v) and 0 <= v <= 2, "0, 1 or 2")
        need("dt", lambda v: is_num(v) and math.isfinite(v) and v > 0, "a finite number > 0 (seconds)")
        for name in ("max_forward_speed", "max_backward_speed", "max_lateral_speed", "max_yaw_rate"):
            need(name, lambda v: is_num(v) and math.isfinite(v) and v >= 0, "a finite number >= 0")
        for name in ("w_pose", "w_class"):
            need(name, lambda v: is_num(v) and math.isfinite(v) and v >= 0,
                 "a finite number >= 0 (the branch-and-bound lower bounds need non-negative weights)")
        need("include_stop", lambda v: isinstance(v, bool), "a bool")
        need("fill_scale", lambda v: is_num(v) and math.isfinite(v) and v >= 0, "a finite number >= 0")
        need("tangent_scales", lambda v: isinstance(v, tuple) and len(v) >= 1
             and all(is_num(x) and math.isfinite(x) and x >= 0 for x in v), "a non-empty tuple of finite numbers >= 0")
        if self.frontier_capacity < self.expansion_batch:
            raise ValueError(
                f"PlannerConfig.frontier_capacity must be >= expansion_batch ({self.expansion_batch}), "
                f"got {self.frontier_capacity}")
        return self


__all__ = [
    "FIRE_EXTINGUISHER", "DOOR", "STAIRS", "OTHER", "NUM_CLASSES", "CLASS_NAMES", "TO_INSPECT", "INSPECTED",
    "REJECTED", "SensorParams", "TransitionThresholds", "PlannerConfig",
]
