"""Nodes of the branch-and-bound tree of ``sb2g_jax.bnb``: primitives, rollout, the planning problem's arrays.

A node is a prefix of primitive indices with its last pose and every CRN sample's posterior after it
(precision added, class weights); a child adds one pose and one outcome per sample
(``entropy.sample_step``), so ``node_value`` of a leaf is exactly the ``J_K`` of its sequence. The
detection tables (``info_table``, ``detect_table``) are the per-bin building blocks of the bounds of
``sb2g_jax.bnb_bounds``. Public names are re-exported by ``sb2g_jax.bnb``.
"""

from __future__ import annotations

from typing import NamedTuple, Optional

import chex
import jax
import jax.numpy as jnp
import numpy as np

from sb2g_jax import entropy
from sb2g_jax.config import PlannerConfig, SensorParams
from sb2g_jax.grid import OccupancyGrid, segment_free
from sb2g_jax.observation import wrap_angle
from sb2g_jax.robot import velocity_bounds

NO_PRIMITIVE = -1  # sentinel index in paths and in the indices of an infeasible result
# Geometric / probability margins (m, relative) that keep the reachable-set reasoning of the bound
# conservative under float32 rounding of poses, distances and detection probabilities.
MARGIN = 1e-5
# Slack on the label inverse CDF of the bound (a larger label range is always valid).
LABEL_MARGIN = 1e-4


def motion_primitives(key: chex.PRNGKey, config: PlannerConfig) -> chex.Array:
    """``n`` body-frame controls ``(vx, vy, wz)`` uniform in the velocity box. ``[n, 3]``. Consumes ``key``."""
    lo, hi = velocity_bounds(config)
    prims = lo + jax.random.uniform(key, (config.num_primitives, 3)) * (hi - lo)
    if config.include_stop:
        prims = prims.at[0].set(0.0)
    return prims

def step_pose(pose: chex.Array, control: chex.Array, dt) -> chex.Array:
    """Pose ``[4]`` after holding body twist ``control = (vx, vy, wz)`` for ``dt`` (exact arc)."""
    vx, vy, wz = control[0], control[1], control[2]
    half = 0.5 * wz * dt
    heading = pose[3] + half
    scale = dt * jnp.sinc(half / jnp.pi)  # jnp.sinc(x) = sin(pi x) / (pi x)
    c, s = jnp.cos(heading), jnp.sin(heading)
    return jnp.stack([pose[0] + scale * (vx * c - vy * s), pose[1] + scale * (vx * s + vy * c), pose[2],
                      wrap_angle(pose[3] + wz * dt)])

def step_valid(grid: Optional[OccupancyGrid], start: chex.Array, end: chex.Array) -> chex.Array:
    """Whether the straight step ``start [>=2] -> end [>=2]`` is free (always True without a grid)."""
    if grid is None:
        return jnp.array(True)
    return segment_free(grid, start[:2], end[:2])

def rollout(robot_pose: chex.Array, primitives: chex.Array, indices: chex.Array,
            grid: Optional[OccupancyGrid], dt) -> tuple[chex.Array, chex.Array]:
    """Poses ``[T, 4]`` of a primitive index sequence ``[T]`` and whether every step so far is valid ``[T]``."""
    def body(carry, i):
        pose, ok = carry
        nxt = step_pose(pose, primitives[i], dt)
        ok = ok & step_valid(grid, pose, nxt)
        return (nxt, ok), (nxt, ok)

    _, (poses, valid) = jax.lax.scan(body, (robot_pose, jnp.array(True)), indices)
    return poses, valid

def all_sequences(num_primitives: int, horizon: int) -> np.ndarray:
    """All ``n^T`` index sequences in lexicographic order (reshape values to ``[n]*T``). ``[n^T, T]``."""
    grids = np.meshgrid(*[np.arange(num_primitives, dtype=np.int32)] * horizon, indexing="ij")
    return np.stack([g.reshape(-1) for g in grids], axis=-1)



class Problem(NamedTuple):
    """Arrays shared by every node of one planning call."""

    mean: chex.Array  # [3]
    eig: chex.Array  # [3] prior covariance eigenvalues
    classes: chex.Array  # [K] CRN class of each sample
    u: chex.Array  # [K, T+1] CRN uniforms
    primitives: chex.Array  # [n, 3]
    step_max: chex.Array  # [] largest planar displacement of one step (m)
    # [c', c, a, b]: min over labels a <= j <= b with C[c, j] > 0 of log C[c', j] / C[c, j] (inf if none)
    log_conf_ratio: chex.Array  # [L, L, L, L]
    info_ub: chex.Array  # [K, T, B] most precision sample s can gain at step m from a distance in bin b
    bin_width: chex.Array  # [] width of the distance bins (m): bin b is [b w, (b + 1) w], B w = max_range
    ends1: chex.Array  # [n, 2] planar end point of each primitive in the frame of the pose it starts from
    ends2: chex.Array  # [n, n, 2] planar end point of each two-primitive sequence, same frame
    robot_z: chex.Array  # [] height of every pose of the tree (primitives are planar)
    turns: chex.Array  # [n] heading change of each primitive (rad)
    frame_can: chex.Array  # [K, T, Bf] detect_table on config.frame_distance_bins bins (robot-frame bound)
    frame_s0: chex.Array  # [K, T, Bf]
    frame_width: chex.Array  # [] their bin width (m)

class Node(NamedTuple):
    """One tree node (a prefix of length ``depth``) with its per-sample posteriors."""

    pose: chex.Array  # [4] last pose of the prefix
    depth: chex.Array  # [] int32
    added: chex.Array  # [K] precision added per sample
    log_w: chex.Array  # [K, L] log class weights per sample (max 0)
    path: chex.Array  # [T] int32 primitive indices, NO_PRIMITIVE beyond depth
    valid: chex.Array  # [] bool: every step of the prefix is valid

def detection_window(params: SensorParams, cls: chex.Array, u: chex.Array) -> chex.Array:
    """Half width (m) of the distances around ``m0`` at which a sample of class ``cls`` with uniform ``u``
    detects: ``p_d(d) >= 1 - u`` iff ``|m0 - d| <= v0 log(p0 / (1 - u))`` (widened by ``MARGIN``)."""
    p0 = jnp.where(params.p0[cls] > 0, params.p0[cls], 1.0)
    return params.v0[cls] * (jnp.log(p0) - jnp.log(jnp.maximum(1.0 - u - MARGIN, 1e-30))) + MARGIN

def detection_range(p0, m0, v0, lo, hi):
    """Smallest and largest ``p_d = p0 exp(-|d - m0| / v0)`` over ``d`` in ``[lo, hi]`` (shapes broadcast), each
    widened by ``MARGIN`` against float32 rounding: ``(p_lo, p_hi)``."""
    gap = jnp.maximum(jnp.maximum(lo - m0, m0 - hi), 0.0)
    far = jnp.maximum(jnp.abs(lo - m0), jnp.abs(hi - m0))
    p_hi = jnp.minimum(p0 * jnp.exp(-gap / v0) * (1.0 + MARGIN) + MARGIN, 1.0)
    p_lo = jnp.maximum(p0 * jnp.exp(-far / v0) * (1.0 - MARGIN) - MARGIN, 0.0)
    return p_lo, p_hi

def label_range(params: SensorParams, cls: chex.Array, u: chex.Array, p_lo: chex.Array, p_hi: chex.Array):
    """Smallest and largest detection label a sample can draw when its ``p_d`` lies in ``[p_lo, p_hi]``.

    The detection label is the inverse CDF of ``r = 1 - (1 - u) / p_d`` in the confusion row, and ``r`` is
    increasing in ``p_d`` (module docstring). Shapes broadcast; ``p_lo`` is clipped to ``1 - u`` (below it
    the outcome is a miss).
    """
    cum = jnp.cumsum(params.confusion, axis=-1)[cls][..., :-1]  # [..., L-1]
    p_lo = jnp.maximum(p_lo, 1.0 - u)
    r_lo = 1.0 - (1.0 - u) / jnp.maximum(p_lo, 1e-30) - LABEL_MARGIN
    r_hi = 1.0 - (1.0 - u) / jnp.maximum(p_hi, 1e-30) + LABEL_MARGIN
    j_lo = jnp.sum(cum <= r_lo[..., None], axis=-1)
    j_hi = jnp.sum(cum <= r_hi[..., None], axis=-1)
    # entropy.inverse_cdf clamps to the last label of positive probability.
    labels = jnp.arange(params.confusion.shape[-1])
    last = jnp.max(jnp.where(params.confusion[cls] > 0, labels, 0), axis=-1)
    return jnp.minimum(j_lo, last), j_hi

def info_table(params: SensorParams, classes: chex.Array, u: chex.Array,
               num_bins: int) -> tuple[chex.Array, chex.Array]:
    """``info_ub [K, T, B]``: the most precision sample ``s`` can add at step ``m`` from any pose whose distance
    to the belief mean lies in bin ``b`` (0 where it cannot detect there), and the bin width ``[]``.

    Valid for every pose of the bin whatever its bearing, field of view or occlusion (module docstring,
    *coupled pose bound*). ``classes [K]``, ``u [K, T]`` (the step uniforms).
    """
    can, s0, width = detect_table(params, classes, u, num_bins)
    return jnp.where(can, 1.0 / (s0 * s0), 0.0), width

def detect_table(params: SensorParams, classes: chex.Array, u: chex.Array, num_bins: int):
    """``(can [K, T, B], s0 [K, T, B], width [])``: whether sample ``s`` can detect at step ``m`` from a distance in
    bin ``b`` and the smallest ``sigma_pd d + sigma_pl gamma`` of such a detection (``info_table``)."""
    width = params.max_range / num_bins
    lo = width * jnp.arange(num_bins, dtype=jnp.float32) - MARGIN  # [B]
    hi = width * jnp.arange(1, num_bins + 1, dtype=jnp.float32) + MARGIN
    p0, m0, v0 = params.p0[classes][:, None], params.m0[classes][:, None], params.v0[classes][:, None]  # [K, 1]
    p_lo, p_hi = detection_range(p0, m0, v0, lo, hi)  # [K, B]
    p_hi, p_lo = p_hi[:, None, :], p_lo[:, None, :]  # [K, 1, B]
    uu = u[:, :, None]  # [K, T, 1]
    can = (params.p0[classes] > 0)[:, None, None] & (uu >= 1.0 - p_hi)  # [K, T, B]
    j_lo, j_hi = label_range(params, classes[:, None, None], uu, p_lo, p_hi)
    labels = jnp.arange(params.gamma.shape[-1])
    in_range = (labels >= j_lo[..., None]) & (labels <= j_hi[..., None])
    gamma_min = jnp.min(jnp.where(in_range, params.gamma, jnp.inf), axis=-1)  # [K, T, B]
    d_det = jnp.maximum(jnp.maximum(lo, 0.0), (m0 - detection_window(params, classes[:, None], u))[:, :, None])
    sigma = params.sigma_pd * d_det + params.sigma_pl * gamma_min
    return can, jnp.where(can, sigma, 1.0), width

def make_problem(mean, cov, class_probs, robot_pose, params: SensorParams, config: PlannerConfig, key) -> Problem:
    key_prim, key_obs = jax.random.split(key)
    prims = motion_primitives(key_prim, config)
    u = entropy.crn_uniforms(key_obs, config.num_samples, config.horizon)
    disp = jax.vmap(lambda c: step_pose(jnp.zeros(4), c, config.dt))(prims)
    log_c = jnp.log(params.confusion)  # [c, j]
    ratio = log_c[:, None, :] - log_c[None, :, :]  # [c', c, j]
    ratio = jnp.where(params.confusion[None, :, :] > 0, ratio, jnp.inf)
    labels = jnp.arange(ratio.shape[-1])
    span = (labels[:, None, None] <= labels[None, None, :]) & (labels[None, None, :] <= labels[None, :, None])  # [a, b, j]
    ratio = jnp.min(jnp.where(span, ratio[:, :, None, None, :], jnp.inf), axis=-1)  # [c', c, a, b]
    classes = entropy.sample_classes(u[:, 0], class_probs)
    info_ub, width = info_table(params, classes, u[:, 1:], config.bound_bins)
    ends2 = jax.vmap(lambda d: jax.vmap(lambda c: step_pose(d, c, config.dt))(prims))(disp)  # [n, n, 4]
    f_can, f_s0, f_width = detect_table(params, classes, u[:, 1:], config.frame_distance_bins)
    return Problem(mean=mean, eig=entropy.prior_eigenvalues(cov), classes=classes, u=u, primitives=prims,
                    step_max=jnp.max(jnp.linalg.norm(disp[:, :2], axis=-1)), log_conf_ratio=ratio,
                    info_ub=info_ub, bin_width=width, ends1=disp[:, :2], ends2=ends2[..., :2],
                    robot_z=jnp.asarray(robot_pose)[2], turns=disp[:, 3], frame_can=f_can, frame_s0=f_s0,
                    frame_width=f_width)

def root_node(robot_pose, class_probs, config: PlannerConfig) -> Node:
    k, num_classes = config.num_samples, class_probs.shape[-1]
    return Node(pose=robot_pose, depth=jnp.array(0, jnp.int32), added=jnp.zeros((k,), jnp.float32),
                 log_w=jnp.broadcast_to(jnp.log(class_probs), (k, num_classes)),
                 path=jnp.full((config.horizon,), NO_PRIMITIVE, jnp.int32), valid=jnp.array(True))

def child(prob: Problem, node: Node, index, grid, params: SensorParams, config: PlannerConfig) -> Node:
    """The child of ``node`` by primitive ``index``: one more pose and one more step per sample."""
    pose = step_pose(node.pose, prob.primitives[index], config.dt)
    valid = node.valid & step_valid(grid, node.pose, pose)
    tables = entropy.step_tables(prob.mean, pose, params, grid)
    u_k = jnp.take(prob.u, node.depth + 1, axis=1)  # [K]
    added, log_w = jax.vmap(entropy.sample_step, in_axes=(0, 0, 0, 0, None))(
        node.added, node.log_w, prob.classes, u_k, tables)
    return Node(pose=pose, depth=node.depth + 1, added=added, log_w=log_w,
                 path=node.path.at[node.depth].set(index, mode="drop"), valid=valid)

def children(prob, node, grid, params, config) -> Node:
    idx = jnp.arange(config.num_primitives, dtype=jnp.int32)
    return jax.vmap(lambda i: child(prob, node, i, grid, params, config))(idx)

def node_value(prob: Problem, node: Node, config: PlannerConfig) -> chex.Array:
    """``J_K`` of the node's prefix taken as a full sequence (exact at a leaf); inf if invalid."""
    v = jnp.mean(entropy.sample_value(prob.eig, node.added, node.log_w, config.w_pose, config.w_class))
    return jnp.where(node.valid, v, jnp.inf)

def node_values(prob, nodes: Node, config) -> chex.Array:
    """``node_value`` over any leading batch shape of ``nodes``."""
    flat = jax.tree_util.tree_map(lambda x: x.reshape((-1,) + x.shape[nodes.depth.ndim:]), nodes)
    return jax.vmap(lambda nd: node_value(prob, nd, config))(flat).reshape(nodes.depth.shape)

def prefix_node(prob, robot_pose, class_probs, prefix, depth, grid, params, config, *, root=None) -> Node:
    """The node of ``prefix[:depth]`` (``depth`` may be traced; ``root`` replaces the one built from
    ``robot_pose`` and ``class_probs``)."""
    def body(node, m):
        nxt = child(prob, node, jnp.maximum(prefix[m], 0), grid, params, config)
        return jax.tree_util.tree_map(lambda a, b: jnp.where(m < depth, a, b), nxt, node), None

    start = root_node(robot_pose, class_probs, config) if root is None else root
    node, _ = jax.lax.scan(body, start, jnp.arange(config.horizon))
    return node
