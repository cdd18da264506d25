"""Beliefs over the robot pose and the semantic objects, and the belief update ``tau``.

Paper section IV-A, DESIGN.md sections 3, 4 and 7.

* ``RobotBelief``: Gaussian over ``x = (px, py, pz, yaw)``.
* ``ObjectBelief``: ``N`` fixed slots, each a Gaussian position, a yaw with its variance, a
  categorical class belief, an inspection status and bookkeeping (active mask, detection count,
  the simulator id of the detection that opened the slot).
* ``detection_update`` / ``miss_update``: the single-object Bayes updates of DESIGN section 4.
* ``update`` (the paper's ``tau``): one frame of padded detections; association, new slots,
  robot-pose uncertainty folded into the noise, negative information for unseen slots.
* Belief-set predicates of DESIGN section 7 (``in_search_set``, ``in_behavior_set``,
  ``in_reject_set``) for one slot, and ``belief_sets`` for all slots at once.

Choices DESIGN leaves open, made here:

* Detections are in the world frame (the detector reports positions through the robot's pose
  estimate). Folding the pose uncertainty uses the Jacobian of ``z = p + Rz(yaw) z_robot`` with
  respect to the pose, evaluated at the detection: ``J = [I3 | (-(zy - py), zx - px, 0)]``.
* Detections of one frame are processed in order (``lax.scan``); a slot takes at most one
  detection per frame (one object gives one detection per camera frame), so a second detection
  near an already-updated slot opens a slot of its own or joins another one.
* A slot's floor is the robot's floor (``floor(pz / floor_height)`` of its mean) when the slot
  was opened: the detector only reports objects on the robot's floor, and a noisy height of an
  object near floor level must not move it to another floor. Association and negative
  information consider only slots on the robot's floor. (The two ends of a staircase, seen from
  its two floors, are two slots.)
* A new slot starts at the detection: ``mean = z``, ``cov = R + J P J^T`` (the update of an
  uninformative position prior), ``yaw = z_yaw``, class prior (default uniform) times this
  detection's class likelihood.
* ``association="known"``: a detection with ``object_id >= 0`` joins the active slot opened by
  the same id, else opens a new slot; ``object_id < 0`` (clutter, source unknown to the
  simulator) is associated by gating as in ``"gated"`` mode. ``source_id`` is bookkeeping for
  studies; gated association never reads it.
* ``E[d]`` (expected robot-object distance) is computed with a 27-point Gauss-Hermite cubature
  over the position Gaussian (exact for polynomials up to degree 5 in each axis), not the
  ``sqrt(E[d^2])`` upper bound.
"""

from __future__ import annotations

from typing import NamedTuple, Optional

import chex
import jax
import jax.numpy as jnp

from sb2g_jax import checks
from sb2g_jax.belief_soa import distance_off_axis
from sb2g_jax import observation as obs
from sb2g_jax.config import INSPECTED, OTHER, TO_INSPECT, SensorParams
from sb2g_jax.floors import floor_index  # noqa: F401 (belief.floor_index: the one rule)
from sb2g_jax.grid import OccupancyGrid
from sb2g_jax.linalg3 import _kalman, chol3, kalman_isotropic, mahalanobis_sq, spd_solve3  # noqa: F401 (re-exported)
# The detection type lives in observation; belief re-exports it (belief.Detections is the same class).
from sb2g_jax.observation import NO_SOURCE, Detections, empty_detections  # noqa: F401

CHI2_3DOF_99 = 11.344866730144373  # chi-square 99% quantile, 3 degrees of freedom
DEFAULT_FLOOR_HEIGHT = 5.0  # metres floor to floor (DESIGN section 8)
ASSOCIATIONS = ("gated", "known")


@chex.dataclass(frozen=True)
class RobotBelief:
    """Gaussian belief over the robot pose."""

    mean: chex.Array  # [4] (px, py, pz, yaw)
    cov: chex.Array  # [4, 4]


@chex.dataclass(frozen=True)
class ObjectBelief:
    """``N`` object slots; inactive slots are padding."""

    mean: chex.Array  # [N, 3] position mean
    cov: chex.Array  # [N, 3, 3] position covariance
    yaw: chex.Array  # [N] yaw mean (facing / normal / climbing direction), wrapped
    yaw_var: chex.Array  # [N] yaw variance
    class_probs: chex.Array  # [N, L] categorical class belief
    status: chex.Array  # [N] int32 TO_INSPECT / INSPECTED / REJECTED
    active: chex.Array  # [N] bool slot in use
    num_detections: chex.Array  # [N] int32 detections joined so far
    source_id: chex.Array  # [N] int32 id of the detection that opened the slot, NO_SOURCE if unknown
    floor: chex.Array  # [N] int32 floor the slot was opened on

    @property
    def num_slots(self) -> int:
        return int(self.mean.shape[-2])


@chex.dataclass(frozen=True)
class Belief:
    """The belief ``b_k``: robot pose, object slots, and the count of detections dropped."""

    robot: RobotBelief
    objects: ObjectBelief
    dropped: chex.Array  # [] int32 detections dropped because every slot was in use


def init_objects(num_slots: int, num_classes: int = 4) -> ObjectBelief:
    """Empty object slots (all inactive)."""
    n, l = int(num_slots), int(num_classes)
    if n < 1:
        raise ValueError(f"num_slots must be >= 1, got {num_slots}")
    if l < 2:
        raise ValueError(f"num_classes must be >= 2, got {num_classes}")
    return ObjectBelief(
        mean=jnp.zeros((n, 3)), cov=jnp.tile(jnp.eye(3), (n, 1, 1)), yaw=jnp.zeros(n),
        yaw_var=jnp.ones(n), class_probs=jnp.full((n, l), 1.0 / l), status=jnp.full(n, TO_INSPECT, jnp.int32),
        active=jnp.zeros(n, bool), num_detections=jnp.zeros(n, jnp.int32), source_id=jnp.full(n, NO_SOURCE, jnp.int32),
        floor=jnp.zeros(n, jnp.int32))


def init_belief(num_slots: int, robot_pose, robot_cov=None, num_classes: int = 4) -> Belief:
    """A belief with a known robot pose (``robot_cov`` default zero) and no objects."""
    pose = jnp.asarray(robot_pose, dtype=jnp.float32)
    chex.assert_shape(pose, (4,))
    cov = jnp.zeros((4, 4)) if robot_cov is None else jnp.asarray(robot_cov, dtype=jnp.float32)
    chex.assert_shape(cov, (4, 4))
    return Belief(robot=RobotBelief(mean=pose, cov=cov), objects=init_objects(num_slots, num_classes),
                  dropped=jnp.zeros((), jnp.int32))


# --------------------------------------------------------------------------------------------
# Single-object updates (DESIGN section 4).


def _bayes(class_probs: chex.Array, log_likelihood: chex.Array) -> chex.Array:
    """Posterior ``class_probs * exp(log_likelihood)`` renormalised in log space.

    Returns the prior unchanged when every class's posterior mass is zero (or underflows).
    """
    logp = jnp.log(class_probs) + log_likelihood
    top = jnp.max(logp)
    ok = jnp.isfinite(top)
    post = jnp.exp(logp - jnp.where(ok, top, 0.0))
    post = post / jnp.sum(post)
    return jnp.where(ok, post, class_probs)


def detection_log_likelihood(params: SensorParams, distance: chex.Array, z_label, z_score) -> chex.Array:
    """Log of ``p_d[l](d) * C[l, z_l] * N(z_s; mu_s[l](d), score_sigma^2)`` per class (ungated). ``[L]``."""
    # log p_d taken in log space: exp(-|m0 - d| / v0) underflows in float32 far beyond range.
    log_pd = jnp.log(params.p0) - jnp.abs(params.m0 - distance) / params.v0
    return (log_pd + jnp.log(obs.class_likelihood(params, z_label))
            + obs.score_log_likelihood(params, distance, z_score))


def detection_update(mean, cov, class_probs, robot_pose, z_pos, z_label, z_score, params: SensorParams):
    """Bayes update of one object's belief from one detection (DESIGN section 4).

    The class belief is multiplied by ``p_d[l] * C[l, z_l] * N(z_s; mu_s[l](d), score_sigma^2)``
    for every class ``l`` and renormalised; ``p_d`` is *not* gated by the field of view (the
    detection is the evidence of visibility). The position takes a Kalman update with ``H = I3``
    and the noise ``R`` of the detected label (Joseph form; ``linalg3.kalman_isotropic``, as
    ``R = r I3``). ``d``, ``beta``, ``p_d`` and ``R`` are all evaluated at the prior mean. Yaw is not touched. For large batches on a CPU see
    ``belief_soa.detection_update_soa`` (the same update, one array per component).

    Args:
      mean: ``[3]`` prior position mean.
      cov: ``[3, 3]`` prior position covariance (symmetric positive semi-definite).
      class_probs: ``[L]`` prior class belief (normalised).
      robot_pose: ``[4]`` robot pose ``(px, py, pz, yaw)``.
      z_pos: ``[3]`` detected position (world frame).
      z_label: detected class (int or int32 array).
      z_score: detection score.
      params: the sensor model.

    Returns:
      ``(mean [3], cov [3, 3], class_probs [L])``.

    Raises:
      ValueError (naming the argument): shapes that are not one object's, concrete ``params`` out of
      range, or a concrete ``z_label`` outside ``[0, L)``. A traced ``z_label`` outside ``[0, L)`` is
      not clamped to a class: all three outputs are NaN (``sb2g_jax.checks``).
    """
    where = "belief.detection_update"
    checks.sensor_params(where, params)
    checks.target_belief(where, mean, cov, class_probs, params)
    checks.shape(where, "robot_pose", robot_pose, (4,))
    checks.shape(where, "z_pos", z_pos, (3,))
    ok = checks.label_ok(where, "z_label", z_label, params.num_classes)
    distance, beta = _distance_off_axis(params, robot_pose, mean)
    new_probs = _bayes(class_probs, detection_log_likelihood(params, distance, z_label, z_score))
    sigma_p, _ = obs.noise_std(params, distance, beta, z_label)
    new_mean, new_cov = kalman_isotropic(mean, cov, z_pos, sigma_p * sigma_p)  # R = sigma_p^2 I3
    return tuple(jnp.where(ok, a, jnp.nan) for a in (new_mean, new_cov, new_probs))


def _distance_off_axis(params: SensorParams, robot_pose: chex.Array, obj_pos: chex.Array):
    """``(d, beta)`` of ``observation.geometry``, written for speed under ``vmap`` (``belief_soa``'s)."""
    return distance_off_axis(params, [robot_pose[..., i] for i in range(4)], [obj_pos[..., i] for i in range(3)])


def miss_update(mean, class_probs, robot_pose, params: SensorParams, grid: Optional[OccupancyGrid] = None):
    """Negative information: class belief times ``1 - p_d[l]`` with the gated ``p_d``.

    No change when the object (its mean) is out of view. Returns ``class_probs [L]``. Shapes and
    concrete ``params`` are checked as in ``detection_update``.
    """
    where = "belief.miss_update"
    checks.sensor_params(where, params)
    checks.shape(where, "mean", mean, (3,))
    checks.shape(where, "class_probs", class_probs, (params.num_classes,))
    checks.shape(where, "robot_pose", robot_pose, (4,))
    p_d = obs.detection_probabilities(params, robot_pose, mean, grid)
    return _bayes(class_probs, jnp.log1p(-p_d))


def yaw_update(yaw, yaw_var, z_yaw, noise_var):
    """Scalar Kalman update of a wrapped angle. Returns ``(yaw, yaw_var)``."""
    innovation = obs.wrap_angle(z_yaw - yaw)
    gain = yaw_var / (yaw_var + noise_var)
    return obs.wrap_angle(yaw + gain * innovation), (1.0 - gain) * yaw_var


def pose_jacobian(robot_pose: chex.Array, z_pos: chex.Array) -> chex.Array:
    """Jacobian ``[3, 4]`` of a world-frame detection with respect to the robot pose."""
    dx, dy = z_pos[0] - robot_pose[0], z_pos[1] - robot_pose[1]
    col_yaw = jnp.stack([-dy, dx, jnp.zeros_like(dx)])
    return jnp.concatenate([jnp.eye(3, dtype=z_pos.dtype), col_yaw[:, None]], axis=1)


def detection_noise(params: SensorParams, robot: RobotBelief, at: chex.Array, z_pos: chex.Array, z_label):
    """``(R + J P J^T [3, 3], r_yaw + P_yaw)``: detection noise with the robot pose uncertainty folded in.

    ``R`` and the yaw noise are evaluated at ``at`` (the slot's prior mean); ``J`` at the detection.
    """
    jac = pose_jacobian(robot.mean, z_pos)
    noise = obs.position_covariance(params, robot.mean, at, z_label) + jac @ robot.cov @ jac.T
    noise_yaw = obs.yaw_variance(params, robot.mean, at, z_label) + robot.cov[3, 3]
    return 0.5 * (noise + noise.T), noise_yaw


# --------------------------------------------------------------------------------------------
# Robot prediction.


def predict_robot(robot: RobotBelief, control: chex.Array, dt, process_std: chex.Array) -> RobotBelief:
    """Unicycle prediction with lateral velocity (legged robot): ``control = (vx, vy, wz)`` in the body frame.

    Midpoint integration of ``p' = p + Rz(yaw + wz dt / 2) (vx, vy) dt``, ``yaw' = yaw + wz dt``;
    the covariance is propagated with the Jacobian plus ``diag(process_std * dt)^2``.
    """
    vx, vy, wz = control[0], control[1], control[2]
    yaw_mid = robot.mean[3] + 0.5 * wz * dt
    c, s = jnp.cos(yaw_mid), jnp.sin(yaw_mid)
    dx = (c * vx - s * vy) * dt
    dy = (s * vx + c * vy) * dt
    mean = robot.mean + jnp.stack([dx, dy, jnp.zeros_like(dx), wz * dt])
    mean = mean.at[3].set(obs.wrap_angle(mean[3]))
    jac = jnp.eye(4, dtype=robot.cov.dtype).at[0, 3].set(-dy).at[1, 3].set(dx)
    q = jnp.diag((jnp.asarray(process_std) * dt) ** 2)
    cov = jac @ robot.cov @ jac.T + q
    return RobotBelief(mean=mean, cov=0.5 * (cov + cov.T))


# --------------------------------------------------------------------------------------------
# The full update tau.


def _validate_detections(detections: Detections, num_classes: int) -> None:
    if not isinstance(detections, Detections):
        raise TypeError(f"detections must be a sb2g_jax.observation.Detections, got {type(detections).__name__}")
    pos = detections.pos
    if pos.ndim != 2 or pos.shape[-1] != 3:
        raise ValueError(f"Detections.pos must have shape (M, 3), got {tuple(pos.shape)}")
    m = pos.shape[0]
    for name in ("yaw", "label", "score", "mask", "object_id"):
        got = tuple(getattr(detections, name).shape)
        if got != (m,):
            raise ValueError(f"Detections.{name} must have shape ({m},) to match Detections.pos, got {got}")
    for name in ("label", "object_id"):
        if not jnp.issubdtype(getattr(detections, name).dtype, jnp.integer):
            raise TypeError(f"Detections.{name} must be an integer array, got {getattr(detections, name).dtype}")
    if detections.mask.dtype != jnp.bool_:
        raise TypeError(f"Detections.mask must be a bool array, got {detections.mask.dtype}")
    del num_classes


class _ScanCarry(NamedTuple):
    objects: ObjectBelief
    dropped: chex.Array  # [] int32
    joined: chex.Array  # [N] bool: slot already took a detection this frame


def _check_update_inputs(belief: Belief, detections: Detections, params, association, gate, gate_m, floor_height,
                         class_prior) -> chex.Array:
    """``update``'s argument checks (ValueError / TypeError naming the argument); the new slots' class prior ``[L]``."""
    checks.sensor_params("belief.update", params)
    if association not in ASSOCIATIONS:
        raise ValueError(f"association must be one of {ASSOCIATIONS}, got {association!r}")
    num_classes = belief.objects.class_probs.shape[-1]
    _validate_detections(detections, num_classes)
    checks.label_ok("belief.update", "Detections.label", detections.label, num_classes, detections.mask)
    if isinstance(gate, (int, float)) and not gate > 0:
        raise ValueError(f"gate must be > 0, got {gate}")
    if isinstance(gate_m, (int, float)) and not gate_m > 0:
        raise ValueError(f"gate_m must be > 0 m (inf: no distance gate), got {gate_m}")
    if isinstance(floor_height, (int, float)) and not floor_height > 0:
        raise ValueError(f"floor_height must be > 0 (metres), got {floor_height}")
    prior = jnp.full((num_classes,), 1.0 / num_classes) if class_prior is None else jnp.asarray(class_prior)
    if prior.shape != (num_classes,):
        raise ValueError(f"class_prior must have shape ({num_classes},), got {prior.shape}")
    return prior


def _associate(objs: ObjectBelief, joined, robot_floor, z, noise, oid, gate, known: bool, gate_m=jnp.inf):
    """``(slot, found)``: the open slot on the robot's floor a detection at ``z`` joins (``[N, 3, 3]``
    ``noise`` at each slot): the nearest by Mahalanobis distance within ``gate`` and less than
    ``gate_m`` metres away in the plane, or (``known``) the slot its simulator id ``oid`` opened."""
    open_slot = objs.active & (objs.floor == robot_floor) & ~joined
    innov = z - objs.mean
    s = objs.cov + noise
    d2 = mahalanobis_sq(s, innov)
    gated_ok = open_slot & (d2 < gate) & (jnp.linalg.norm(innov[:, :2], axis=-1) < gate_m)
    d2_masked = jnp.where(gated_ok, d2, jnp.inf)
    best_gated = jnp.argmin(d2_masked)
    found_gated = gated_ok[best_gated]
    if not known:
        return best_gated, found_gated
    id_match = open_slot & (objs.source_id == oid)
    by_id = oid >= 0
    return jnp.where(by_id, jnp.argmax(id_match), best_gated), jnp.where(by_id, jnp.any(id_match), found_gated)


def _slot_to_open(objs: ObjectBelief, joined, recycle_prob):
    """``(slot, can_open)``: the first free slot, or (``recycle_prob``) the active slot most certainly
    ``OTHER`` above it that is neither inspected nor joined this frame."""
    free = ~objs.active
    if recycle_prob is None:
        return jnp.argmax(free), jnp.any(free)
    p_other = objs.class_probs[:, OTHER]
    recyclable = objs.active & ~joined & (objs.status != INSPECTED) & (p_other > recycle_prob)
    pick = jnp.where(free, 2.0, jnp.where(recyclable, p_other, -1.0))  # a free slot first
    return jnp.argmax(pick), jnp.any(free | recyclable)


def _write_slot(objs: ObjectBelief, slot, write, do_join, *, joined, opened, oid, floor) -> ObjectBelief:
    """Slot ``slot`` after a detection, where ``write``: the joined slot's posterior (``do_join``) or a
    slot opened at the detection; each of ``joined`` / ``opened`` is ``(mean, cov, yaw, yaw_var,
    class_probs)`` (the opened yaw is the detection's, wrapped here)."""
    opened = (opened[0], opened[1], obs.wrap_angle(opened[2]), *opened[3:])
    sel = lambda a, b: jnp.where(do_join, a, b)  # noqa: E731
    upd = lambda arr, val: arr.at[slot].set(jnp.where(write, val, arr[slot]))  # noqa: E731
    (m_j, c_j, yaw_j, yaw_var_j, p_j), (m_o, c_o, yaw_o, yaw_var_o, p_o) = joined, opened
    return objs.replace(
        mean=upd(objs.mean, sel(m_j, m_o)),
        cov=upd(objs.cov, sel(c_j, c_o)),
        yaw=upd(objs.yaw, sel(yaw_j, yaw_o)),
        yaw_var=upd(objs.yaw_var, sel(yaw_var_j, yaw_var_o)),
        class_probs=upd(objs.class_probs, sel(p_j, p_o)),
        status=upd(objs.status, sel(objs.status[slot], jnp.int32(TO_INSPECT))),
        active=upd(objs.active, True),
        num_detections=upd(objs.num_detections, sel(objs.num_detections[slot] + 1, 1)),
        source_id=upd(objs.source_id, sel(objs.source_id[slot], oid.astype(jnp.int32))),
        floor=upd(objs.floor, sel(objs.floor[slot], floor)),
    )


def _joined_slot(objs: ObjectBelief, slot, params: SensorParams, robot, det, noise, noise_yaw):
    """A detection joined to ``slot``: the full update of the slot at its prior mean. Returns
    ``((mean, cov, yaw, yaw_var, class_probs), label_ok)``; a label outside ``[0, L)`` gives NaN
    class probabilities, not a clamped class (``sb2g_jax.checks``)."""
    z, z_yaw, z_label, z_score = det[:4]
    m0, c0, p0 = objs.mean[slot], objs.cov[slot], objs.class_probs[slot]
    dist = obs.geometry(params, robot.mean, m0).distance
    loglik = detection_log_likelihood(params, dist, z_label, z_score)
    m_j, c_j = _kalman(m0, c0, z, noise[slot])
    label_ok = (z_label >= 0) & (z_label < objs.class_probs.shape[-1])
    p_j = jnp.where(label_ok, _bayes(p0, loglik), jnp.nan)
    yaw_j, yaw_var_j = yaw_update(objs.yaw[slot], objs.yaw_var[slot], z_yaw, noise_yaw[slot])
    return (m_j, c_j, yaw_j, yaw_var_j, p_j), label_ok


def _opened_slot(params: SensorParams, robot, det, prior, label_ok):
    """A detection that opens a slot: the detection itself is the position belief (its noise the
    covariance), the class prior times its likelihood the class belief. Returns
    ``(mean, cov, yaw, yaw_var, class_probs)`` with the detection's yaw as it came (``_write_slot``
    wraps it)."""
    z, z_yaw, z_label, z_score = det[:4]
    noise_new, noise_yaw_new = detection_noise(params, robot, z, z, z_label)
    dist_new = obs.geometry(params, robot.mean, z).distance
    p_new = jnp.where(label_ok, _bayes(prior, detection_log_likelihood(params, dist_new, z_label, z_score)), jnp.nan)
    return z, noise_new, z_yaw, noise_yaw_new, p_new


def update(belief: Belief, detections: Detections, params: SensorParams, grid: Optional[OccupancyGrid] = None,
           *, association: str = "gated", floor_height=DEFAULT_FLOOR_HEIGHT, gate=CHI2_3DOF_99,
           class_prior: Optional[chex.Array] = None, recycle_prob=None, gate_m=jnp.inf) -> Belief:
    """The belief update ``tau`` for one frame of padded detections.

    For each real detection (in order): the noise ``R(label)`` at each candidate slot's mean plus
    the folded robot-pose uncertainty gives the innovation covariance ``S = cov + R``; the
    detection joins the active, not-yet-joined slot on the robot's floor with the smallest
    Mahalanobis distance below ``gate`` (``association="gated"``) or the slot opened by the same
    simulator id (``"known"``); the slot gets ``detection_update`` (with the folded noise) and a
    yaw update. Otherwise it opens the first free slot, or, when every slot is in use, is dropped
    and counted in ``belief.dropped``. Finally active slots on the robot's floor that no detection
    joined get ``miss_update`` (a no-op for slots out of view).

    Args:
      belief: the prior belief.
      detections: ``Detections`` with ``M`` padded entries (``mask`` marks real ones).
      params: the sensor model.
      grid: optional occupancy grid of the robot's floor, for line of sight in the miss update.
      association: ``"gated"`` (Mahalanobis gating) or ``"known"`` (simulator ids).
      floor_height: metres floor to floor, for the same-floor rule.
      gate: chi-square gate on the squared Mahalanobis distance (default 99%, 3 dof).
      gate_m: and a planar distance gate (m, default inf: none): a slot whose covariance grew (the
        odometry's drift since it was seen) would otherwise take the detections of another object
        metres away and blur the two into one slot between them; a detection outside it opens a
        slot, and ``merge_duplicates`` joins it to its twin if it is the same object.
      class_prior: ``[L]`` class prior of a new slot (default uniform).
      recycle_prob: when every slot is in use, a new detection may take over the active slot most
        certainly ``OTHER`` (``class_probs[OTHER] > recycle_prob``, not inspected, not joined this
        frame): clutter and rejected look-alikes would otherwise fill the belief and shut out real
        objects. ``None`` (default): never; the detection is dropped.

    Returns:
      The posterior ``Belief``.

    Raises:
      ValueError / TypeError (naming the argument): detections of the wrong shapes or types, concrete
      ``params`` out of range, a concrete label outside ``[0, L)`` on a real detection. A traced
      out-of-range label is not clamped to a class: the slot it joins or opens gets NaN class
      probabilities (``sb2g_jax.checks``).
    """
    prior = _check_update_inputs(belief, detections, params, association, gate, gate_m, floor_height, class_prior)
    objects = belief.objects
    robot = belief.robot
    robot_floor = floor_index(jnp.asarray(robot.mean[2]), floor_height)
    known = association == "known"

    def one_detection(carry: _ScanCarry, det):
        z, z_yaw, z_label, z_score, real, oid = det
        objs = carry.objects
        noise, noise_yaw = jax.vmap(lambda m: detection_noise(params, robot, m, z, z_label))(objs.mean)
        best, found = _associate(objs, carry.joined, robot_floor, z, noise, oid, gate, known, gate_m)
        new_slot, can_open = _slot_to_open(objs, carry.joined, recycle_prob)
        do_join = real & found
        do_open = real & ~found & can_open
        do_drop = real & ~found & ~can_open
        slot = jnp.where(do_join, best, new_slot)

        joined, label_ok = _joined_slot(objs, slot, params, robot, det, noise, noise_yaw)
        opened = _opened_slot(params, robot, det, prior, label_ok)
        write = do_join | do_open
        objs = _write_slot(objs, slot, write, do_join, joined=joined, opened=opened, oid=oid, floor=robot_floor)
        joined = carry.joined.at[slot].set(carry.joined[slot] | write)
        return _ScanCarry(objs, carry.dropped + do_drop.astype(jnp.int32), joined), None

    xs = (detections.pos, detections.yaw, detections.label, detections.score, detections.mask,
          detections.object_id)
    init = _ScanCarry(objects, belief.dropped, jnp.zeros(objects.active.shape, bool))
    with jax.named_scope("belief_update"):
        carry, _ = jax.lax.scan(one_detection, init, xs)
        objs = carry.objects
        same_floor = objs.floor == robot_floor
        missed = objs.active & same_floor & ~carry.joined
        miss_probs = jax.vmap(lambda m, p: miss_update(m, p, robot.mean, params, grid))(objs.mean, objs.class_probs)
        objs = objs.replace(class_probs=jnp.where(missed[:, None], miss_probs, objs.class_probs))
    return belief.replace(objects=objs, dropped=carry.dropped)


def merge_duplicates(objects: ObjectBelief, fresh: chex.Array, radius: chex.Array, prob=0.7
                     ) -> tuple[ObjectBelief, chex.Array]:
    """Track management: merge slots that are one object seen twice.

    Gated association opens a second slot for an object when a detection falls outside the
    gate of its slot (odometry drift between visits; an early slot overconfident about a far
    object). Both slots then become certain, and a behaviour may walk to the stale one (seen:
    a stair climb aligned with a staircase's stale twin 0.5 m off, and failed). Two active slots
    ``i, j`` on the same floor are one object when some class ``l`` has ``radius[l] > 0`` and
    ``class_probs > prob`` in both and their means are less than ``radius[l]`` apart in the
    plane (``radius`` below the closest two distinct objects of the class can stand: the world
    generator keeps wall objects 2 m apart).

    The slot kept is the preferred one by (joined a detection recently (``fresh``), more
    detections, lower index): its position and yaw stay (the fresher estimate is in the
    current odometry frame; fusing with a stale, drifted one would pull it back), its class
    belief becomes the normalised product of both (independent evidence under a uniform prior),
    detection counts add, and it is ``INSPECTED`` when either was. The other slot is freed
    (reset as in ``init_objects``). Slots are visited in index order against the slots still
    active, so a chain of duplicates collapses into one slot.

    Args:
      objects: ``ObjectBelief`` with ``N`` slots and ``L`` classes.
      fresh: ``[N]`` bool slots that joined a detection since the last merge.
      radius: ``[L]`` m merge radius per class (``0``: never merge on that class, e.g. ``OTHER``).
      prob: class probability both slots need.

    Returns:
      ``(objects, into)``: the merged belief and ``[N]`` int32, the slot each slot's object is in
      now (``into[i] == i`` for slots kept or inactive); use it to follow a behaviour's target.
    """
    n, num_classes = objects.class_probs.shape
    radius = jnp.asarray(radius, jnp.float32)
    if radius.shape != (num_classes,):
        raise ValueError(f"merge_duplicates: radius must have shape ({num_classes},) (one per class), got {radius.shape}")
    empty = init_objects(n, num_classes)
    idx = jnp.arange(n)
    # A strict total order on the slots: fresh first, then more detections, then lower index.
    rank = (fresh.astype(jnp.int32) * (n + 1) * (2 ** 20) + jnp.minimum(objects.num_detections, 2 ** 20 - 1) * (n + 1)
            + (n - idx))

    def visit(carry, j):
        o, into = carry
        d = jnp.linalg.norm(o.mean[:, :2] - o.mean[j, :2], axis=-1)
        both = (o.class_probs > prob) & (o.class_probs[j] > prob)[None, :] & (radius > 0)[None, :]
        same = jnp.any(both & (d[:, None] < radius[None, :]), axis=-1)
        cand = o.active & o.active[j] & (o.floor == o.floor[j]) & same & (idx != j) & (rank > rank[j])
        i = jnp.argmax(jnp.where(cand, rank, -1))
        go = jnp.any(cand)
        fused = o.class_probs[i] * o.class_probs[j]
        fused = fused / jnp.maximum(jnp.sum(fused), 1e-30)
        status_i = jnp.where((o.status[j] == INSPECTED) | (o.status[i] == INSPECTED), INSPECTED, o.status[i])

        def put(arr, at, val):
            return arr.at[at].set(jnp.where(go, jnp.asarray(val, arr.dtype), arr[at]))

        o = o.replace(class_probs=put(o.class_probs, i, fused), status=put(o.status, i, status_i),
                      num_detections=put(o.num_detections, i, o.num_detections[i] + o.num_detections[j]))
        o = jax.tree.map(lambda a, e: put(a, j, e[j]), o, empty)
        into = jnp.where(go & (into == j), i, into)
        return (o, into), None

    (merged, into), _ = jax.lax.scan(visit, (objects, idx.astype(jnp.int32)), idx)
    return merged, into


# --------------------------------------------------------------------------------------------
# Belief sets (DESIGN section 7).

# The belief-set predicates (DESIGN section 7) live in belief_sets; they are this module's names too.
from sb2g_jax.belief_sets import (BeliefSets, belief_sets, certain, expected_distance, in_behavior_set,  # noqa: E402
                                 in_reject_set, in_search_set, max_std)


__all__ = [
    "RobotBelief", "ObjectBelief", "chol3", "spd_solve3", "mahalanobis_sq", "Belief", "Detections", "BeliefSets", "NO_SOURCE", "CHI2_3DOF_99",
    "init_objects", "init_belief", "empty_detections", "detection_update", "miss_update", "yaw_update",
    "detection_log_likelihood", "pose_jacobian", "detection_noise", "predict_robot", "floor_index", "update",
    "merge_duplicates", "max_std", "certain", "expected_distance", "in_search_set", "in_behavior_set", "in_reject_set", "belief_sets",
]
