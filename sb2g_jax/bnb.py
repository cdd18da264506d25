"""Motion primitives, pose rollout, exhaustive search and branch and bound (DESIGN.md section 5).

The planning problem: from ``robot_pose``, choose a sequence of ``T`` primitive indices out of
``n`` (the same ``n`` primitives at every node, so the tree has ``n^T`` leaves) minimising the
CRN objective ``J_K`` of ``sb2g_jax.entropy.expected_entropy``; a sequence with a step through an
occupied or unknown cell, or off the grid, has value ``+inf``.

Keys: ``search`` and ``exhaustive`` split ``key_prim, key_obs = jax.random.split(key)``; the
primitives come from ``key_prim`` and the objective's uniforms from ``key_obs``, so both see the
same tree and the same samples, and the value they report is
``expected_entropy(mean, cov, class_probs, poses[None], params, key_obs, K, grid,
w_pose=config.w_pose, w_class=config.w_class)[0]`` for the returned ``poses`` (recomputed that way).

Choices DESIGN leaves open:

* **Primitives.** ``(vx, vy, wz)`` uniform in ``[-max_backward, max_forward] x [-max_lateral,
  max_lateral] x [-max_yaw_rate, max_yaw_rate]``; primitive 0 is ``(0, 0, 0)`` when
  ``config.include_stop`` (standing still is then always a valid step for a robot on the grid, so
  "every step blocked" needs ``include_stop=False`` or a start off the grid).
* **Kinematics.** A body-frame twist held for ``dt`` is integrated exactly:
  ``dp = dt * sinc(wz dt / 2) * Rot(yaw + wz dt / 2) (vx, vy)``, ``yaw += wz dt`` (wrapped), ``pz``
  unchanged. The motion check is on the straight segment between consecutive poses (DESIGN), with
  ``grid.segment_free``. ``grid=None`` means no motion check and no occlusion.
* **Infeasible.** When every sequence is invalid: ``feasible=False``, ``value=inf``,
  ``lower_bound=inf``, ``optimal=True``, ``indices = -1`` (``NO_PRIMITIVE``) and ``poses`` = the start
  pose repeated. A search that ran out of budget before finding any valid leaf reports
  ``feasible=False``, ``value=inf``, ``optimal=False`` and the lower bound it has.

Lower bound (valid for every completion of a node; ``node_lower_bound`` exposes it):

Fix a node at depth ``k`` (poses ``x_1..x_k`` fixed). With common random numbers, sample ``s`` has a
fixed class ``c_s`` and fixed uniforms, so its outcomes on the prefix, hence its posterior after
``k`` steps (added precision ``A_k``, class weights ``q_k``), are determined: the node carries them
exactly. ``J_K`` of a completion is the sample mean of ``w_pose H_pose + w_class H_class`` of the
final posteriors, so with ``w_pose, w_class >= 0`` it suffices to bound both terms per sample,
whatever the completion's poses and outcomes are.

*Reachable distances.* A step moves the robot by at most ``l_max = max_i |dp_i|`` (the displacement
length of primitive ``i`` does not depend on the heading), and ``pz`` is fixed. Let ``rho`` be the
planar distance from the node's pose to the belief mean and ``dz`` the vertical offset. At step
``m > k`` the 3-D distance lies in ``[d_lo(m), d_hi(m)]`` with
``d_lo = hypot(max(rho - (m-k) l_max, 0), dz)`` and ``d_hi = hypot(rho + (m-k) l_max, dz)``
(triangle inequality). A detection at step ``m`` needs the object in the FoV, so
``d <= max_range``: if ``d_lo(m) > max_range`` step ``m`` can only be a miss with ``p_d = 0`` for
every class, which changes nothing.

*Outcomes a sample can still have (CRN).* With ``p_bar(m) = max p_d[c_s](d)`` over the reachable
distances (``p0 exp(-dist(m0, [d_lo, d_hi]) / v0)``), sample ``s`` detects at step ``m`` only if
``u[s, m] >= 1 - p_d[c_s](x_m) >= 1 - p_bar(m)``; otherwise step ``m`` is a miss whatever the pose.
The inverse-CDF outcome index is non-decreasing in ``p_d`` for a fixed ``u`` (the detection label is
drawn at ``1 - (1 - u) / p_d``), so a detection's label is at most ``j_hi``, the label drawn at
``p_bar``. A detection also needs ``p_d[c_s](d) >= 1 - u``, i.e. ``d >= m0[c_s] - v0[c_s] log(p0[c_s] /
(1 - u))``. All of these are widened by small margins (``_MARGIN``, ``_LABEL_MARGIN``) against
float32 rounding.

*Pose part.* A detection with label ``j`` adds precision ``1/sigma^2``, ``sigma = sigma_pd d +
sigma_pb beta + sigma_pl gamma_j >= sigma_pd d_det + sigma_pl min_{j <= j_hi} gamma_j`` (``beta >= 0``,
``d >= d_det = max(d_lo, m0 - window)``). Information only adds, so ``A_T <= A_k + sum over the
remaining steps where sample s can detect of 1 / that^2``, and ``H_pose`` (see ``entropy``:
``0.5 sum log(lam / (1 + lam A))``) is decreasing in ``A``; ``H_pose`` at that largest ``A`` is a
lower bound.

*Class part.* ``q_T(c) = q_k(c) L_c / sum_c' q_k(c') L_c'`` with ``L_c = prod_{m>k} P(o_m | c, x_m)``.
For every outcome ``o`` that has positive probability under ``c`` at step ``m``, the ratio
``P(o | c', x_m) / P(o | c, x_m) >= rho_m(c', c)`` with
``rho_m = min(1, rho_det, rho_miss)``:

* detection with label ``j`` (only where sample ``s`` can detect, and only ``j <= j_hi``):
  ``(p_d[c'](d) / p_d[c](d)) * (C[c', j] / C[c, j])``; the first factor
  is ``exp(g(d))`` with ``g`` piecewise linear in ``d`` with kinks at ``m0[c], m0[c']``, so its
  minimum over ``[d_lo, min(d_hi, max_range)]`` is attained at an end point or a kink (we take the
  minimum over the end points and every class's ``m0`` clipped into the interval); the second
  factor is at least ``min_{j <= j_hi, C[c,j] > 0} C[c', j] / C[c, j]``;
* miss in the FoV: ``(1 - p_d[c'](d)) / (1 - p_d[c](d)) >= 1 - max_d p_d[c'](d)`` (zero, hence a
  useless but valid bound, when ``p_d[c']`` can reach 1);
* miss out of the FoV (or occluded): ratio 1.

Hence (per sample) ``L_c' / L_c >= R(c', c) = prod_{m>k} rho_m(c', c)`` whenever ``L_c > 0`` and
``q_T(c) <= b_c = q_k(c) / sum_c' q_k(c') R(c', c)`` (``R(c, c) = 1``; ``b_c = 0`` if ``q_k(c) = 0``).
Shannon entropy is Schur-concave, and among distributions with ``p_c <= b_c`` the greedy one
(sort ``b`` descending, give each class ``min(b_c, 1 - mass so far)``) majorises all others (its
partial sums are ``min(1, sum of the largest caps)``, an upper bound on any feasible partial sum).
Its entropy is a lower bound on ``H_class(q_T)``. At a leaf (``k = T``) both bounds are exact.

Finally ``LB = mean_s [w_pose LB_pose(s) + w_class LB_class(s)] - slack`` with
``slack = _LB_SLACK * (1 + |LB|)``, which absorbs float32 rounding so that the bound also holds for
values computed in floating point; ``optimal`` is therefore "optimal up to that slack".

Search: best-first branch and bound on fixed-size arrays (mctx style). The incumbent comes first
from a beam rollout (width ``config.beam_width``, children ranked by the mean of their current
objective and their lower bound). The frontier is ``frontier_capacity`` slots with a sentinel
``lb = inf`` / ``active = False``; each ``lax.while_loop`` iteration prunes nodes with
``LB >= incumbent``, takes the ``expansion_batch`` open nodes with the smallest bounds, computes
all their ``n`` children at once (``vmap``; a child's per-sample posterior is its parent's plus
one step), updates the incumbent from valid leaves and writes the surviving non-leaf children into
free slots. Children that find no free slot are dropped and their smallest bound is remembered,
so the reported ``lower_bound = min(open bounds, dropped bounds, value)`` stays valid. The loop
stops when nothing open can beat the incumbent (``optimal``) or once ``nodes_expanded >=
node_budget`` (checked before each batch; the beam's expansions count too).
"""

from __future__ import annotations

import functools
from typing import NamedTuple, Optional

import chex
import jax
import jax.numpy as jnp
import numpy as np

from sb2g_jax import checks, entropy
from sb2g_jax.batching import where_needed
from sb2g_jax.config import PlannerConfig, SensorParams
from sb2g_jax.grid import OccupancyGrid, segment_free
from sb2g_jax.observation import wrap_angle
from sb2g_jax.robot import velocity_bounds

NO_PRIMITIVE = -1  # sentinel index in paths and in the indices of an infeasible result
# Relative slack subtracted from every lower bound: float32 rounding of the objective (a few
# hundred operations on values of order 1-10 nats) stays well below 1e-5 relative.
_LB_SLACK = 1e-5
# Geometric / probability margins (m, relative) that keep the reachable-set reasoning of the bound
# conservative under float32 rounding of poses, distances and detection probabilities.
_MARGIN = 1e-5
# Slack on the label inverse CDF of the bound (a larger label range is always valid).
_LABEL_MARGIN = 1e-4
# Largest n^T that exhaustive() enumerates (memory of all sequences at once).
_MAX_EXHAUSTIVE = 2_000_000


@chex.dataclass(frozen=True)
class SearchResult:
    """Outcome of one planning call."""

    indices: chex.Array  # [T] int32 primitive index per step (NO_PRIMITIVE if infeasible)
    poses: chex.Array  # [T, 4] poses x_1..x_T of the returned sequence
    value: chex.Array  # [] J_K of the returned sequence (inf if none is feasible)
    lower_bound: chex.Array  # [] smallest open lower bound (== value when optimal)
    nodes_expanded: chex.Array  # [] int32 nodes whose n children were computed
    optimal: chex.Array  # [] bool: no sequence is better than value (up to the bound slack)
    feasible: chex.Array  # [] bool: a valid sequence was found


# ----------------------------------------------------------------------------- primitives, rollout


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


# ----------------------------------------------------------------------------- planning problem


class _Problem(NamedTuple):
    """Arrays shared by every node of one planning call."""

    mean: chex.Array  # [3]
    eig: chex.Array  # [3] prior covariance eigenvalues
    classes: chex.Array  # [K] CRN class of each sample
    u: chex.Array  # [K, T+1] CRN uniforms
    primitives: chex.Array  # [n, 3]
    step_max: chex.Array  # [] largest planar displacement of one step (m)
    log_conf_ratio: chex.Array  # [L, L, L] min over labels j' <= j with C[c, j'] > 0 of log C[c', j'] / C[c, j'], [c', c, j]


class _Node(NamedTuple):
    """One tree node (a prefix of length ``depth``) with its per-sample posteriors."""

    pose: chex.Array  # [4] last pose of the prefix
    depth: chex.Array  # [] int32
    added: chex.Array  # [K] precision added per sample
    log_w: chex.Array  # [K, L] log class weights per sample (max 0)
    path: chex.Array  # [T] int32 primitive indices, NO_PRIMITIVE beyond depth
    valid: chex.Array  # [] bool: every step of the prefix is valid


def _make_problem(mean, cov, class_probs, params: SensorParams, config: PlannerConfig, key) -> _Problem:
    key_prim, key_obs = jax.random.split(key)
    prims = motion_primitives(key_prim, config)
    u = entropy.crn_uniforms(key_obs, config.num_samples, config.horizon)
    disp = jax.vmap(lambda c: step_pose(jnp.zeros(4), c, config.dt))(prims)
    log_c = jnp.log(params.confusion)  # [c, j]
    ratio = log_c[:, None, :] - log_c[None, :, :]  # [c', c, j]
    ratio = jnp.where(params.confusion[None, :, :] > 0, ratio, jnp.inf)
    ratio = jax.lax.cummin(ratio, axis=2)  # [c', c, j]: min over labels 0..j
    return _Problem(mean=mean, eig=entropy.prior_eigenvalues(cov),
                    classes=entropy.sample_classes(u[:, 0], class_probs), u=u, primitives=prims,
                    step_max=jnp.max(jnp.linalg.norm(disp[:, :2], axis=-1)),
                    log_conf_ratio=ratio)


def _root(robot_pose, class_probs, config: PlannerConfig) -> _Node:
    k, num_classes = config.num_samples, class_probs.shape[-1]
    return _Node(pose=robot_pose, depth=jnp.array(0, jnp.int32), added=jnp.zeros((k,), jnp.float32),
                 log_w=jnp.broadcast_to(jnp.log(class_probs), (k, num_classes)),
                 path=jnp.full((config.horizon,), NO_PRIMITIVE, jnp.int32), valid=jnp.array(True))


def _child(prob: _Problem, node: _Node, index, grid, params: SensorParams, config: PlannerConfig) -> _Node:
    """The child of ``node`` by primitive ``index``: one more pose and one more step per sample."""
    pose = step_pose(node.pose, prob.primitives[index], config.dt)
    valid = node.valid & step_valid(grid, node.pose, pose)
    tables = entropy.step_tables(prob.mean, pose, params, grid)
    u_k = jnp.take(prob.u, node.depth + 1, axis=1)  # [K]
    added, log_w = jax.vmap(entropy.sample_step, in_axes=(0, 0, 0, 0, None))(
        node.added, node.log_w, prob.classes, u_k, tables)
    return _Node(pose=pose, depth=node.depth + 1, added=added, log_w=log_w,
                 path=node.path.at[node.depth].set(index, mode="drop"), valid=valid)


def _children(prob, node, grid, params, config) -> _Node:
    idx = jnp.arange(config.num_primitives, dtype=jnp.int32)
    return jax.vmap(lambda i: _child(prob, node, i, grid, params, config))(idx)


def _value(prob: _Problem, node: _Node, config: PlannerConfig) -> chex.Array:
    """``J_K`` of the node's prefix taken as a full sequence (exact at a leaf); inf if invalid."""
    v = jnp.mean(entropy.sample_value(prob.eig, node.added, node.log_w, config.w_pose, config.w_class))
    return jnp.where(node.valid, v, jnp.inf)


def _min_entropy_given_caps(caps: chex.Array) -> chex.Array:
    """Smallest Shannon entropy of a distribution with ``p_c <= caps_c`` (greedy fill). ``[..., L]``."""
    b = -jnp.sort(-caps, axis=-1)
    before = jnp.cumsum(b, axis=-1) - b
    return entropy.categorical_entropy(jnp.clip(jnp.minimum(b, 1.0 - before), 0.0, 1.0))


def _lower_bound(prob: _Problem, node: _Node, params: SensorParams, config: PlannerConfig) -> chex.Array:
    """Lower bound on ``J_K`` of every completion of ``node`` (module docstring); inf if invalid."""
    horizon = config.horizon
    step = jnp.arange(1, horizon + 1)
    ahead = (step - node.depth).astype(jnp.float32)
    remaining = step > node.depth  # [T] steps m = depth+1..T
    rho = jnp.linalg.norm(node.pose[:2] - prob.mean[:2])
    dz = jnp.abs(node.pose[2] - prob.mean[2])
    reach = ahead * (prob.step_max * (1.0 + _MARGIN) + _MARGIN)
    d_lo = jnp.maximum(jnp.hypot(jnp.maximum(rho - reach, 0.0), dz) - _MARGIN, 0.0)
    d_hi = jnp.minimum(jnp.hypot(rho + reach, dz) + _MARGIN, params.max_range)
    visible = remaining & (d_lo <= params.max_range)  # [T]
    d_hi = jnp.maximum(d_hi, d_lo)

    # Largest detection probability per class over each step's reachable distances. [T, L]
    has_p0 = params.p0 > 0
    gap = jnp.maximum(jnp.maximum(d_lo[:, None] - params.m0, params.m0 - d_hi[:, None]), 0.0)
    p_max = jnp.where(has_p0, params.p0 * jnp.exp(-gap / params.v0), 0.0)
    p_max = jnp.minimum(p_max * (1.0 + _MARGIN) + _MARGIN, 1.0)

    # Which outcomes each sample can still have (CRN): a detection at step m needs u >= 1 - p_d[c_s]
    # and then its label is at most the one drawn at p_d = p_max; it also needs p_d[c_s](d) >= 1 - u,
    # i.e. |m0 - d| <= v0 log(p0 / (1 - u)).
    cls = prob.classes  # [K]
    u = prob.u[:, 1:]  # [K, T]
    p_bar = p_max[:, cls].T  # [K, T]
    can_detect = visible[None, :] & (u >= 1.0 - p_bar)
    r = (u - (1.0 - p_bar)) / jnp.maximum(p_bar, 1e-30)
    cum_conf = jnp.cumsum(params.confusion, axis=-1)[cls]  # [K, L]
    j_hi = jnp.sum(cum_conf[:, None, :-1] <= (r + _LABEL_MARGIN)[..., None], axis=-1)  # [K, T]
    window = params.v0[cls][:, None] * (jnp.log(jnp.where(has_p0[cls], params.p0[cls], 1.0))[:, None]
                                       - jnp.log(jnp.maximum(1.0 - u - _MARGIN, 1e-30))) + _MARGIN
    d_det = jnp.maximum(d_lo[None, :], params.m0[cls][:, None] - window)  # [K, T]

    # Pose part: the most precision the remaining steps can add, per sample.
    gamma_min = jax.lax.cummin(params.gamma)[j_hi]  # [K, T] smallest gamma among labels 0..j_hi
    s_min = params.sigma_pd * d_det + params.sigma_pl * gamma_min
    extra = jnp.sum(jnp.where(can_detect, 1.0 / (s_min * s_min), 0.0), axis=-1)  # [K]
    lb_pose = entropy.pose_entropy_from_information(prob.eig, node.added + extra)  # [K]

    # Class part: per-step lower bounds on likelihood ratios P(o | c') / P(o | c), indexed [.., c', c].
    pts = jnp.concatenate([d_lo[:, None], d_hi[:, None],
                           jnp.clip(params.m0[None, :], d_lo[:, None], d_hi[:, None])], axis=1)  # [T, P]
    log_p0 = jnp.log(jnp.where(has_p0, params.p0, 1.0))
    log_pd = jnp.where(has_p0, log_p0 - jnp.abs(params.m0 - pts[..., None]) / params.v0, -jnp.inf)  # [T, P, L]
    g = jnp.where(has_p0[None, None, None, :], log_pd[..., :, None] - log_pd[..., None, :], jnp.inf)
    log_pd_ratio = jnp.min(g, axis=1)  # [T, c', c]
    log_rho_det = log_pd_ratio[None] + jnp.moveaxis(prob.log_conf_ratio[:, :, j_hi], (2, 3), (0, 1))  # [K,T,c',c]
    log_rho_det = jnp.where(can_detect[..., None, None], log_rho_det, jnp.inf)
    log_rho_miss = jnp.log1p(-p_max)  # [T, c']
    log_rho = jnp.minimum(jnp.minimum(log_rho_det, log_rho_miss[None, :, :, None]), 0.0)
    log_rho = jnp.where(visible[None, :, None, None], log_rho, 0.0)
    num_classes = params.p0.shape[-1]
    log_r = jnp.where(jnp.eye(num_classes, dtype=bool), 0.0, jnp.sum(log_rho, axis=1))  # [K, c', c]
    denom = jax.scipy.special.logsumexp(node.log_w[:, :, None] + log_r, axis=1)  # [K, c]
    zero = node.log_w == -jnp.inf
    caps = jnp.where(zero, 0.0, jnp.exp(jnp.minimum(node.log_w - jnp.where(zero, 0.0, denom), 0.0)))
    lb_class = _min_entropy_given_caps(caps)  # [K]

    lb = jnp.mean(config.w_pose * lb_pose + config.w_class * lb_class)
    lb = lb - _LB_SLACK * (1.0 + jnp.abs(lb))
    return jnp.where(node.valid, lb, jnp.inf)


def _prefix_node(prob, robot_pose, class_probs, prefix, depth, grid, params, config) -> _Node:
    """The node of ``prefix[:depth]`` (``depth`` may be traced)."""
    def body(node, m):
        nxt = _child(prob, node, jnp.maximum(prefix[m], 0), grid, params, config)
        return jax.tree_util.tree_map(lambda a, b: jnp.where(m < depth, a, b), nxt, node), None

    node, _ = jax.lax.scan(body, _root(robot_pose, class_probs, config), jnp.arange(config.horizon))
    return node


def node_lower_bound(mean, cov, class_probs, robot_pose, grid, params: SensorParams, config: PlannerConfig,
                     key, prefix: chex.Array, depth) -> chex.Array:
    """The lower bound ``search`` uses for the node ``prefix[:depth]`` (``prefix [T]`` int32).

    Same problem (primitives and samples from ``key``) as ``search``; ``+inf`` if the prefix has an
    invalid step. Every completion's ``J_K`` (``exhaustive_values``) is ``>=`` this.
    """
    prob = _make_problem(mean, cov, class_probs, params, config, key)
    node = _prefix_node(prob, robot_pose, class_probs, prefix, depth, grid, params, config)
    return _lower_bound(prob, node, params, config)


# ----------------------------------------------------------------------------- exhaustive


def exhaustive_values(mean, cov, class_probs, robot_pose, grid, params: SensorParams, config: PlannerConfig,
                      key) -> tuple[chex.Array, chex.Array, chex.Array]:
    """Every sequence: indices ``[n^T, T]``, poses ``[n^T, T, 4]``, values ``[n^T]`` (inf if invalid)."""
    n, horizon = config.num_primitives, config.horizon
    if n ** horizon > _MAX_EXHAUSTIVE:
        raise ValueError(f"exhaustive enumerates n^T = {n}^{horizon} sequences, more than {_MAX_EXHAUSTIVE}")
    key_prim, key_obs = jax.random.split(key)
    prims = motion_primitives(key_prim, config)
    indices = jnp.asarray(all_sequences(n, horizon))
    poses, valid = jax.vmap(lambda idx: rollout(robot_pose, prims, idx, grid, config.dt))(indices)
    values = entropy.expected_entropy(mean, cov, class_probs, poses, params, key_obs, config.num_samples, grid,
                                      w_pose=config.w_pose, w_class=config.w_class)
    return indices, poses, jnp.where(valid[:, -1], values, jnp.inf)


def _result(mean, cov, class_probs, robot_pose, grid, params, config, key, path, found, optimal, lower,
            nodes_expanded) -> SearchResult:
    key_prim, key_obs = jax.random.split(key)
    prims = motion_primitives(key_prim, config)
    poses, _ = rollout(robot_pose, prims, jnp.maximum(path, 0), grid, config.dt)
    value = entropy.expected_entropy(mean, cov, class_probs, poses[None], params, key_obs, config.num_samples,
                                     grid, w_pose=config.w_pose, w_class=config.w_class)[0]
    value = jnp.where(found, value, jnp.inf)
    return SearchResult(
        indices=jnp.where(found, path, NO_PRIMITIVE).astype(jnp.int32),
        poses=jnp.where(found, poses, jnp.broadcast_to(robot_pose, poses.shape)),
        value=value, lower_bound=jnp.where(optimal, value, jnp.minimum(lower, value)),
        nodes_expanded=jnp.asarray(nodes_expanded, jnp.int32), optimal=jnp.asarray(optimal),
        feasible=jnp.asarray(found))


def exhaustive(mean, cov, class_probs, robot_pose, grid, params: SensorParams, config: PlannerConfig,
               key) -> SearchResult:
    """The best of all ``n^T`` sequences by brute force (same primitives and samples as ``search``).

    ``nodes_expanded`` is the number of internal tree nodes, ``(n^T - 1) / (n - 1)``. Inputs are
    checked as in ``search``.
    """
    checks.planner_inputs("bnb.exhaustive", mean, cov, class_probs, robot_pose, grid, params, config)
    n, horizon = config.num_primitives, config.horizon
    indices, _, values = exhaustive_values(mean, cov, class_probs, robot_pose, grid, params, config, key)
    best = jnp.argmin(values)
    found = values[best] < jnp.inf
    internal = sum(n ** k for k in range(horizon))
    return checks.poison_search(_result(mean, cov, class_probs, robot_pose, grid, params, config, key, indices[best],
                                        found, jnp.array(True), jnp.inf, internal), mean, cov, class_probs, robot_pose)


# ----------------------------------------------------------------------------- branch and bound


class _LoopState(NamedTuple):
    """Carry of the branch-and-bound ``lax.while_loop``."""

    nodes: _Node  # leaves [F, ...]: the frontier slots
    lb: chex.Array  # [F] lower bound per slot (inf for empty slots)
    active: chex.Array  # [F] bool: slot holds an open node
    best_value: chex.Array  # [] incumbent J_K
    best_path: chex.Array  # [T] int32 incumbent indices
    dropped_lb: chex.Array  # [] smallest bound of children dropped for lack of slots
    nodes_expanded: chex.Array  # [] int32


def _beam(prob, root, grid, params, config) -> tuple[chex.Array, chex.Array, chex.Array]:
    """Incumbent ``(value, path, nodes expanded)`` from a beam rollout of width ``beam_width``."""
    width, n = config.beam_width, config.num_primitives
    beam = jax.tree_util.tree_map(lambda x: jnp.broadcast_to(x, (width,) + x.shape), root)
    alive = jnp.arange(width) == 0

    def body(carry, _):
        nodes, alive = carry
        kids = jax.vmap(lambda nd: _children(prob, nd, grid, params, config))(nodes)  # [W, n]
        ok = alive[:, None] & kids.valid
        score = 0.5 * (jax.vmap(jax.vmap(lambda nd: _value(prob, nd, config)))(kids)
                       + jax.vmap(jax.vmap(lambda nd: _lower_bound(prob, nd, params, config)))(kids))
        score = jnp.where(ok, score, jnp.inf).reshape(-1)
        top, idx = jax.lax.top_k(-score, width)
        flat = jax.tree_util.tree_map(lambda x: x.reshape((width * n,) + x.shape[2:])[idx], kids)
        return (flat, top > -jnp.inf), jnp.sum(alive)

    (leaves, alive), counts = jax.lax.scan(body, (beam, alive), None, length=config.horizon)
    values = jnp.where(alive, jax.vmap(lambda nd: _value(prob, nd, config))(leaves), jnp.inf)
    best = jnp.argmin(values)
    return values[best], leaves.path[best], jnp.sum(counts).astype(jnp.int32)


def search(mean, cov, class_probs, robot_pose, grid, params: SensorParams, config: PlannerConfig,
           key) -> SearchResult:
    """Branch and bound over the ``n^T`` primitive sequences, minimising ``J_K`` (module docstring).

    Args:
      mean: ``[3]`` target belief mean.
      cov: ``[3, 3]`` target belief covariance.
      class_probs: ``[L]`` target class belief.
      robot_pose: ``[4]`` start pose.
      grid: ``OccupancyGrid`` for motion checks and line of sight (or None: neither).
      params: sensor model.
      config: static ``PlannerConfig``.
      key: consumed; ``key_prim, key_obs = jax.random.split(key)``.

    Returns:
      ``SearchResult``; ``value`` equals ``expected_entropy(..., poses[None], ..., key_obs, K, grid)[0]``.

    Raises:
      ValueError / TypeError (at trace time, naming the argument): a shape that is not one instance's
      (``mean (3,)``, ``cov (3, 3)``, ``class_probs (L,)``, ``robot_pose (4,)``, ``grid.data (H, W)``),
      an invalid ``config``, or concrete ``params`` out of range (``SensorParams.validate``). A
      non-finite belief or pose (traced values are not checked) gives ``value`` and ``lower_bound``
      NaN and ``optimal`` False (``checks.poison_search``), never a finite value called optimal.
    """
    checks.planner_inputs("bnb.search", mean, cov, class_probs, robot_pose, grid, params, config)
    horizon, n, batch = config.horizon, config.num_primitives, config.expansion_batch
    cap = config.frontier_capacity
    prob = _make_problem(mean, cov, class_probs, params, config, key)
    root = _root(robot_pose, class_probs, config)
    best_value, best_path, beam_count = _beam(prob, root, grid, params, config)

    empty = jax.tree_util.tree_map(lambda x: jnp.zeros((cap,) + x.shape, x.dtype), root)
    nodes = jax.tree_util.tree_map(lambda f, x: f.at[0].set(x), empty, root)
    lb = jnp.full((cap,), jnp.inf).at[0].set(_lower_bound(prob, root, params, config))
    state = _LoopState(nodes=nodes, lb=lb, active=jnp.zeros((cap,), bool).at[0].set(True),
                       best_value=best_value, best_path=best_path, dropped_lb=jnp.array(jnp.inf),
                       nodes_expanded=beam_count)

    def cond(st: _LoopState):
        return jnp.any(st.active & (st.lb < st.best_value)) & (st.nodes_expanded < config.node_budget)

    def body(st: _LoopState) -> _LoopState:
        active = st.active & (st.lb < st.best_value)  # prune
        top, idx = jax.lax.top_k(jnp.where(active, -st.lb, -jnp.inf), batch)
        selected = top > -jnp.inf
        parents = jax.tree_util.tree_map(lambda x: x[idx], st.nodes)
        with jax.named_scope("bnb_expand"):
            kids = jax.vmap(lambda nd: _children(prob, nd, grid, params, config))(parents)  # [E, n]
            ok = selected[:, None] & kids.valid
            leaf = kids.depth == horizon
            values = jax.vmap(jax.vmap(lambda nd: _value(prob, nd, config)))(kids)
            bounds = jax.vmap(jax.vmap(lambda nd: _lower_bound(prob, nd, params, config)))(kids)
        leaf_values = jnp.where(ok & leaf, values, jnp.inf).reshape(-1)
        j = jnp.argmin(leaf_values)
        better = leaf_values[j] < st.best_value
        best_value = jnp.where(better, leaf_values[j], st.best_value)
        best_path = jnp.where(better, kids.path.reshape(-1, horizon)[j], st.best_path)

        with jax.named_scope("bnb_insert"):
            bounds = bounds.reshape(-1)
            keep = (ok & ~leaf).reshape(-1) & (bounds < best_value)
            active = active.at[idx].set(False)
            free = jnp.nonzero(~active, size=batch * n, fill_value=cap)[0]
            rank = jnp.cumsum(keep) - 1
            target = jnp.where(keep, free[jnp.clip(rank, 0, batch * n - 1)], cap)
            dropped = keep & (target >= cap)
            flat = jax.tree_util.tree_map(lambda x: x.reshape((batch * n,) + x.shape[2:]), kids)
            nodes = jax.tree_util.tree_map(lambda f, c: f.at[target].set(c, mode="drop"), st.nodes, flat)
        return _LoopState(
            nodes=nodes, lb=st.lb.at[target].set(bounds, mode="drop"),
            active=active.at[target].set(True, mode="drop"), best_value=best_value, best_path=best_path,
            dropped_lb=jnp.minimum(st.dropped_lb, jnp.min(jnp.where(dropped, bounds, jnp.inf))),
            nodes_expanded=st.nodes_expanded + jnp.sum(selected).astype(jnp.int32))

    st = jax.lax.while_loop(cond, body, state)
    open_lb = jnp.min(jnp.where(st.active & (st.lb < st.best_value), st.lb, jnp.inf))
    open_lb = jnp.minimum(open_lb, st.dropped_lb)
    found = st.best_value < jnp.inf
    optimal = open_lb >= st.best_value
    return checks.poison_search(_result(mean, cov, class_probs, robot_pose, grid, params, config, key, st.best_path,
                                        found, optimal, open_lb, st.nodes_expanded), mean, cov, class_probs, robot_pose)


def no_plan(robot_pose: chex.Array, config: PlannerConfig) -> SearchResult:
    """The result of a planning call that was not made (``search_where`` where nothing is needed).

    ``indices`` all ``NO_PRIMITIVE``, ``poses`` the start pose ``[4]`` repeated, ``value`` inf,
    ``lower_bound`` -inf (nothing is known), ``nodes_expanded`` 0, ``optimal`` and ``feasible``
    False.
    """
    h = config.horizon
    return SearchResult(indices=jnp.full(h, NO_PRIMITIVE, jnp.int32),
                        poses=jnp.broadcast_to(jnp.asarray(robot_pose, jnp.float32), (h, 4)),
                        value=jnp.float32(jnp.inf), lower_bound=jnp.float32(-jnp.inf),
                        nodes_expanded=jnp.int32(0), optimal=jnp.zeros((), bool), feasible=jnp.zeros((), bool))


def search_where(need, mean, cov, class_probs, robot_pose, grid, params: SensorParams, config: PlannerConfig,
                 key, *, fraction: float = 0.25) -> SearchResult:
    """``search`` where ``need`` (``[]`` bool), else ``no_plan``; under ``vmap`` only the needing elements are planned.

    Arguments as in ``search``. Unbatched it is a ``lax.cond``. Under ``jax.vmap`` (a batch of
    ``B`` episodes, say, of which few search at any moment) a plain ``cond`` would become a select
    that plans for every element; instead the elements whose ``need`` holds are gathered, in
    order, into sub-batches of ``ceil(fraction * B)`` (``fraction`` in (0, 1], static), each
    planned by one vmapped ``search``, as many sub-batches as needed (a ``while_loop``, none when
    no element needs a plan), and the results scattered back (``batching.where_needed``). Each
    element's result is that of its own ``search`` call, whatever the rest of the batch holds (up
    to XLA's float reassociation across batch shapes); ``fraction`` only trades the size of a
    sub-batch against their number.
    """
    if not 0 < fraction <= 1:
        raise ValueError(f"search_where: fraction must be in (0, 1], got {fraction!r}")
    fn = _search_where_fn(config, float(fraction), grid is None)
    return fn(jnp.asarray(need, bool), mean, cov, class_probs, robot_pose, grid, params, key)


@functools.lru_cache(maxsize=16)
def _search_where_fn(config: PlannerConfig, fraction: float, no_grid: bool):
    def plan(mean, cov, class_probs, robot_pose, grid, params, key):
        return search(mean, cov, class_probs, robot_pose, None if no_grid else grid, params, config, key)

    def none(mean, cov, class_probs, robot_pose, grid, params, key):
        del mean, cov, class_probs, grid, params, key
        return no_plan(robot_pose, config)

    return where_needed(plan, none, fraction=fraction)


__all__ = [
    "NO_PRIMITIVE", "SearchResult", "motion_primitives", "step_pose", "step_valid", "rollout", "all_sequences",
    "node_lower_bound", "exhaustive_values", "exhaustive", "search", "search_where", "no_plan",
]
