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
exactly. ``J_K`` of a completion is ``w_pose mean_s H_pose(s) + w_class mean_s H_class(s)`` over the
final posteriors, so with ``w_pose, w_class >= 0`` it suffices to bound the two means separately:
``LB = w_pose max(P_sample, P_coupled) + w_class C_sample - slack``, each term a lower bound of its
mean whatever the completion's poses and outcomes are.

*Reachable distances.* A step moves the robot by at most ``l_max = max_i |dp_i|`` (the displacement
length of primitive ``i`` does not depend on the heading), and ``pz`` is fixed. Let ``rho`` be the
planar distance from the node's pose to the belief mean and ``dz`` the vertical offset. At step
``m > k`` the 3-D distance lies in ``[d_lo(m), d_hi(m)]`` with
``d_lo = hypot(max(rho - (m-k) l_max, 0), dz)`` and ``d_hi = hypot(rho + (m-k) l_max, dz)``
(triangle inequality), and consecutive distances differ by at most ``l_max``. A detection at step
``m`` needs the object in the FoV, so ``d <= max_range``: if ``d_lo(m) > max_range`` step ``m`` can
only be a miss with ``p_d = 0`` for every class, which changes nothing.

*Outcomes a sample can still have (CRN).* With ``p_bar(m) = max p_d[c_s](d)`` over the reachable
distances (``p0 exp(-dist(m0, [d_lo, d_hi]) / v0)``), sample ``s`` detects at step ``m`` only if
``u[s, m] >= 1 - p_d[c_s](x_m) >= 1 - p_bar(m)``; otherwise step ``m`` is a miss whatever the pose.
The inverse-CDF outcome index is non-decreasing in ``p_d`` for a fixed ``u`` (the detection label is
drawn at ``r = 1 - (1 - u) / p_d``, increasing in ``p_d``), so a detection's label lies between the
labels drawn at the smallest and the largest ``p_d`` the distances allow (at most ``j_hi``, the one
drawn at ``p_bar``). A detection also needs ``p_d[c_s](d) >= 1 - u``, i.e.
``|d - m0[c_s]| <= v0[c_s] log(p0[c_s] / (1 - u))``. All of these are widened by small margins
(``_MARGIN``, ``_LABEL_MARGIN``) against float32 rounding.

*Per-sample pose part ``P_sample``.* A detection with label ``j`` adds precision ``1/sigma^2``,
``sigma = sigma_pd d + sigma_pb beta + sigma_pl gamma_j >= sigma_pd d_det + sigma_pl min_{j <= j_hi}
gamma_j`` (``beta >= 0``, ``d >= d_det = max(d_lo, m0 - window)``). Information only adds, so
``A_T <= A_k + sum over the remaining steps where sample s can detect of 1 / that^2``, and ``H_pose``
(see ``entropy``: ``0.5 sum log(lam / (1 + lam A))``) is decreasing in ``A``; ``H_pose`` at that
largest ``A`` is a lower bound. This lets every sample pick its best distance at every step, which is
loose; the coupled part below is the one that prunes at ``T = 8``.

*Coupled pose part ``P_coupled``.* All samples see the same pose at each step. ``H_pose`` is convex in
``A``, so for any reference ``A0_s >= 0`` the supporting line gives ``H_pose(A) >= H_pose(A0_s) +
g_s (A - A0_s)`` with ``g_s = dH_pose/dA (A0_s) = -0.5 sum_i lam_i / (1 + lam_i A0_s) < 0``. With
``A_T,s = A_k,s + sum_{m>k} a_s,m(x_m)`` (``a`` the precision the outcome at ``x_m`` adds):
``mean_s H_pose(A_T,s) >= mean_s [H_pose(A0_s) + g_s (A_k,s - A0_s)] - sum_{m>k} G_m(x_m)`` with the
step gain ``G_m(x) = mean_s (-g_s) a_s,m(x)``, a sum over steps of a function of one pose each. The
distance axis ``[0, max_range]`` is cut into ``B = bound_bins`` bins; ``info_ub[s, m, b]`` is an upper
bound on ``a_s,m(x)`` over every pose whose distance lies in bin ``b`` (detection only if ``u >= 1 -
max p_d`` over the bin, ``sigma >= sigma_pd max(bin start, m0 - window) + sigma_pl`` times the
smallest ``gamma`` of the labels the bin's ``p_d`` range allows, ``beta >= 0``), whatever the bearing,
field of view or occlusion. ``F[m, b] = mean_s (-g_s) info_ub[s, m, b] >= G_m(x)`` for ``x`` in bin
``b``, and beyond ``max_range`` (bin ``B``) the gain is 0. The distances of a completion form a chain
in which consecutive bins differ by at most ``h = floor(l_max / w) + 2`` (the ``+2`` covers the
binning of both ends under rounding), so the most any completion can gain is bounded by the chain
cost-to-go ``Q_j(b) = max_{|b' - b| <= h} [F[j+1, b'] + Q_{j+1}(b')]``, ``Q_T = 0`` (a backward
pass over steps of windowed maxima, computed once per call), read at the node's own bin:
``P_coupled >= const - Q_k(bin(x_k))``. The first ``bound_lookahead`` (1 or 2) steps after the node
go through the exact end points of the primitives (and pairs of primitives) instead of the window,
each read with one bin of slack either side (``P_coupled`` takes the smaller of the two gains). The
references are ``A0 = scale * A(incumbent)`` for each of ``config.tangent_scales``; every one gives
a valid bound and the largest is kept. Any reference is valid; only the tightness depends on it.

*Class part ``C_sample``.* ``q_T(c) = q_k(c) L_c / sum_c' q_k(c') L_c'`` with ``L_c = prod_{m>k}
P(o_m | c, x_m)``. For every outcome ``o`` that has positive probability under ``c`` at step ``m``,
the ratio ``P(o | c', x_m) / P(o | c, x_m) >= rho_m(c', c)`` with ``rho_m = min(1, rho_det,
rho_miss)``:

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
Its entropy is a lower bound on ``H_class(q_T)``. At a leaf (``k = T``) both per-sample bounds are
exact.

*Tables.* The reach intervals depend on the node only through its depth and ``rho``, so the
per-sample quantities (the added precision bound and ``R``) are computed once per call for every
depth and every planar-distance bin of width ``(max_range + T l_max) / (distance_bins - 1)`` (the
last bin open-ended: nothing from there is ever in range), from the bin's whole ``rho`` interval,
and looked up per node.

Finally ``slack = _LB_SLACK * (1 + |LB|)`` absorbs float32 rounding so that the bound also holds for
values computed in floating point; ``optimal`` is therefore "optimal up to that slack".

Search: best-first branch and bound on fixed-size arrays (mctx style). The first incumbent: a beam
(width ``config.beam_width``) ranked by the prefixes' own ``J_K``; its per-sample informations anchor
the supporting lines of a second beam ranked by the lower bound (which looks past the prefix);
the better of the two is the incumbent, and the loop's supporting lines are anchored at it (the root's
bound is the smallest of its children's, computed by the second beam). The frontier is
``frontier_capacity`` slots with a sentinel ``lb = inf`` / ``active = False``; each ``lax.while_loop`` iteration prunes nodes with
``LB >= incumbent``, takes the ``expansion_batch`` open nodes with the smallest bounds, computes
all their ``n`` children at once (``vmap``; a child's per-sample posterior is its parent's plus
one step), updates the incumbent from valid leaves and writes the surviving non-leaf children into
free slots. When the open nodes and the new children do not fit, those with the largest bounds
among both are dropped (best-first would open them last) and the smallest dropped bound is
remembered, so the reported ``lower_bound = min(open bounds, dropped bounds, value)`` stays valid.
The loop stops when nothing open can beat the incumbent (``optimal``) or once ``nodes_expanded >=
node_budget`` (checked before each batch; the start's beams count too, ``2 T beam_width`` expansions
at most).

*Anytime.* The budget is a node count: a search with a larger budget runs the same iterations first
(everything is deterministic), so its incumbent is never worse and its ``value - lower_bound`` is a
certified gap at any budget.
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
from sb2g_jax import bnb_frame, bnb_shadow
from sb2g_jax.bnb_frame import window_max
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
    info_ub: chex.Array  # [K, T, B] most precision sample s can gain at step m from a distance in bin b
    bin_width: chex.Array  # [] width of the distance bins (m): bin b is [b w, (b + 1) w], B w = max_range
    ends1: chex.Array  # [n, 2] planar end point of each primitive in the frame of the pose it starts from
    ends2: chex.Array  # [n, n, 2] planar end point of each two-primitive sequence, same frame
    robot_z: chex.Array  # [] height of every pose of the tree (primitives are planar)
    turns: chex.Array  # [n] heading change of each primitive (rad)
    frame_can: chex.Array  # [K, T, Bf] _detect_table on config.frame_distance_bins bins (robot-frame bound)
    frame_s0: chex.Array  # [K, T, Bf]
    frame_width: chex.Array  # [] their bin width (m)


class _SampleTables(NamedTuple):
    """Per-sample reach bounds by node depth and planar-distance bin (``_sample_reach_bounds``)."""

    extra: chex.Array  # [T+1, R, K] most precision the remaining steps can add
    ratio: chex.Array  # [T+1, R, K, L, L] lower bound R(c', c) on L_c' / L_c over the remaining steps
    width: chex.Array  # [] width of the planar-distance bins (m); the last bin is open-ended


class _Tangents(NamedTuple):
    """Supporting lines of each sample's ``H_pose`` and the cost-to-go of the coupled pose bound.

    ``G`` reference informations ``A0[g, s]``; ``H_pose(A) >= const + slope A`` for every ``A >= 0``.
    """

    const: chex.Array  # [G, K] H_pose(A0) - slope A0
    slope: chex.Array  # [G, K] dH_pose/dA at A0 (< 0)
    # Indexed [g, j, b] by the step j = 0..T+2 (zero outside 1..T) and the distance bin b (B: beyond range):
    to_go: chex.Array  # [G, T+3, B+1] most weighted gain of steps j+1..T from a pose at step j in bin b
    gain_near: chex.Array  # [G, T+3, B+1] max over bins b-1..b+1 of step j's weighted gain
    step_to_go_near: chex.Array  # [G, T+3, B+1] max over bins b-1..b+1 of step j's gain plus to_go
    frame: Optional[bnb_frame.FrameTables]  # the robot-frame programme (None when config.frame_cells == 0)
    to_go_max: chex.Array  # [G, T+3, LV, B+1] sparse range-max table of to_go along the bins


class _Bounds(NamedTuple):
    """Everything the lower bound of a node needs beyond the node (computed once per call)."""

    sample: _SampleTables
    tangent: _Tangents
    shadow: Optional[bnb_shadow.Sight]  # moves to a cell that may see the belief mean (None without a grid)


class _Node(NamedTuple):
    """One tree node (a prefix of length ``depth``) with its per-sample posteriors."""

    pose: chex.Array  # [4] last pose of the prefix
    depth: chex.Array  # [] int32
    added: chex.Array  # [K] precision added per sample
    log_w: chex.Array  # [K, L] log class weights per sample (max 0)
    path: chex.Array  # [T] int32 primitive indices, NO_PRIMITIVE beyond depth
    valid: chex.Array  # [] bool: every step of the prefix is valid


def _detection_window(params: SensorParams, cls: chex.Array, u: chex.Array) -> chex.Array:
    """Half width (m) of the distances around ``m0`` at which a sample of class ``cls`` with uniform ``u``
    detects: ``p_d(d) >= 1 - u`` iff ``|m0 - d| <= v0 log(p0 / (1 - u))`` (widened by ``_MARGIN``)."""
    p0 = jnp.where(params.p0[cls] > 0, params.p0[cls], 1.0)
    return params.v0[cls] * (jnp.log(p0) - jnp.log(jnp.maximum(1.0 - u - _MARGIN, 1e-30))) + _MARGIN


def _label_range(params: SensorParams, cls: chex.Array, u: chex.Array, p_lo: chex.Array, p_hi: chex.Array):
    """Smallest and largest detection label a sample can draw when its ``p_d`` lies in ``[p_lo, p_hi]``.

    The detection label is the inverse CDF of ``r = 1 - (1 - u) / p_d`` in the confusion row, and ``r`` is
    increasing in ``p_d`` (module docstring). Shapes broadcast; ``p_lo`` is clipped to ``1 - u`` (below it
    the outcome is a miss).
    """
    cum = jnp.cumsum(params.confusion, axis=-1)[cls][..., :-1]  # [..., L-1]
    p_lo = jnp.maximum(p_lo, 1.0 - u)
    r_lo = 1.0 - (1.0 - u) / jnp.maximum(p_lo, 1e-30) - _LABEL_MARGIN
    r_hi = 1.0 - (1.0 - u) / jnp.maximum(p_hi, 1e-30) + _LABEL_MARGIN
    j_lo = jnp.sum(cum <= r_lo[..., None], axis=-1)
    j_hi = jnp.sum(cum <= r_hi[..., None], axis=-1)
    # entropy.inverse_cdf clamps to the last label of positive probability.
    labels = jnp.arange(params.confusion.shape[-1])
    last = jnp.max(jnp.where(params.confusion[cls] > 0, labels, 0), axis=-1)
    return jnp.minimum(j_lo, last), j_hi


def _info_table(params: SensorParams, classes: chex.Array, u: chex.Array, num_bins: int) -> tuple[chex.Array, chex.Array]:
    """``info_ub [K, T, B]``: the most precision sample ``s`` can add at step ``m`` from any pose whose distance
    to the belief mean lies in bin ``b`` (0 where it cannot detect there), and the bin width ``[]``.

    Valid for every pose of the bin whatever its bearing, field of view or occlusion (module docstring,
    *coupled pose bound*). ``classes [K]``, ``u [K, T]`` (the step uniforms).
    """
    can, s0, width = _detect_table(params, classes, u, num_bins)
    return jnp.where(can, 1.0 / (s0 * s0), 0.0), width


def _detect_table(params: SensorParams, classes: chex.Array, u: chex.Array, num_bins: int):
    """``(can [K, T, B], s0 [K, T, B], width [])``: whether sample ``s`` can detect at step ``m`` from a distance in
    bin ``b`` and the smallest ``sigma_pd d + sigma_pl gamma`` of such a detection (``_info_table``)."""
    width = params.max_range / num_bins
    lo = width * jnp.arange(num_bins, dtype=jnp.float32) - _MARGIN  # [B]
    hi = width * jnp.arange(1, num_bins + 1, dtype=jnp.float32) + _MARGIN
    p0, m0, v0 = params.p0[classes][:, None], params.m0[classes][:, None], params.v0[classes][:, None]  # [K, 1]
    gap = jnp.maximum(jnp.maximum(lo - m0, m0 - hi), 0.0)  # [K, B]
    p_hi = jnp.minimum(p0 * jnp.exp(-gap / v0) * (1.0 + _MARGIN) + _MARGIN, 1.0)
    p_lo = jnp.minimum(p0 * jnp.exp(-jnp.abs(m0 - lo) / v0), p0 * jnp.exp(-jnp.abs(m0 - hi) / v0))
    p_lo = jnp.maximum(p_lo * (1.0 - _MARGIN) - _MARGIN, 0.0)
    p_hi, p_lo = p_hi[:, None, :], p_lo[:, None, :]  # [K, 1, B]
    uu = u[:, :, None]  # [K, T, 1]
    can = (params.p0[classes] > 0)[:, None, None] & (uu >= 1.0 - p_hi)  # [K, T, B]
    j_lo, j_hi = _label_range(params, classes[:, None, None], uu, p_lo, p_hi)
    labels = jnp.arange(params.gamma.shape[-1])
    in_range = (labels >= j_lo[..., None]) & (labels <= j_hi[..., None])
    gamma_min = jnp.min(jnp.where(in_range, params.gamma, jnp.inf), axis=-1)  # [K, T, B]
    d_det = jnp.maximum(jnp.maximum(lo, 0.0), (m0 - _detection_window(params, classes[:, None], u))[:, :, None])
    sigma = params.sigma_pd * d_det + params.sigma_pl * gamma_min
    return can, jnp.where(can, sigma, 1.0), width


def _step_bins(prob: _Problem) -> chex.Array:
    """Bins ``[]`` int32 the distance to the mean can move in one step (``|d' - d| <= step_max``), plus two for
    the rounding of the binning."""
    step = prob.step_max * (1.0 + _MARGIN) + _MARGIN
    return jnp.floor(step / prob.bin_width).astype(jnp.int32) + 2


def _make_problem(mean, cov, class_probs, robot_pose, params: SensorParams, config: PlannerConfig, key) -> _Problem:
    key_prim, key_obs = jax.random.split(key)
    prims = motion_primitives(key_prim, config)
    u = entropy.crn_uniforms(key_obs, config.num_samples, config.horizon)
    disp = jax.vmap(lambda c: step_pose(jnp.zeros(4), c, config.dt))(prims)
    log_c = jnp.log(params.confusion)  # [c, j]
    ratio = log_c[:, None, :] - log_c[None, :, :]  # [c', c, j]
    ratio = jnp.where(params.confusion[None, :, :] > 0, ratio, jnp.inf)
    ratio = jax.lax.cummin(ratio, axis=2)  # [c', c, j]: min over labels 0..j
    classes = entropy.sample_classes(u[:, 0], class_probs)
    info_ub, width = _info_table(params, classes, u[:, 1:], config.bound_bins)
    ends2 = jax.vmap(lambda d: jax.vmap(lambda c: step_pose(d, c, config.dt))(prims))(disp)  # [n, n, 4]
    f_can, f_s0, f_width = _detect_table(params, classes, u[:, 1:], config.frame_distance_bins)
    return _Problem(mean=mean, eig=entropy.prior_eigenvalues(cov), classes=classes, u=u, primitives=prims,
                    step_max=jnp.max(jnp.linalg.norm(disp[:, :2], axis=-1)), log_conf_ratio=ratio,
                    info_ub=info_ub, bin_width=width, ends1=disp[:, :2], ends2=ends2[..., :2],
                    robot_z=jnp.asarray(robot_pose)[2], turns=disp[:, 3], frame_can=f_can, frame_s0=f_s0,
                    frame_width=f_width)


def _tangents(prob: _Problem, reference_added: chex.Array, params: SensorParams, config: PlannerConfig) -> _Tangents:
    """Supporting lines of each sample's ``H_pose`` at ``A0 = scale * reference_added [K]`` for every scale of
    ``config.tangent_scales``, and the cost-to-go tables of the coupled pose bound (module docstring)."""
    scales = jnp.asarray(config.tangent_scales, jnp.float32)[:, None]
    a0 = scales * jnp.maximum(reference_added, 0.0)[None, :]  # [G, K]
    h0 = entropy.pose_entropy_from_information(prob.eig, a0)
    slope = -0.5 * jnp.sum(prob.eig / (1.0 + prob.eig * a0[..., None]), axis=-1)  # [G, K]
    gains = jnp.einsum("gk,ktb->gtb", -slope, prob.info_ub) / prob.u.shape[0]  # [G, T, B]
    gains = jnp.concatenate([gains, jnp.zeros(gains.shape[:-1] + (1,))], axis=-1)  # bin B: beyond max_range
    half = _step_bins(prob)

    def back(nxt, gain_m):  # nxt [G, B+1]: to_go of the next step
        here = window_max(gain_m + nxt, half)
        return here, here

    last = jnp.zeros(gains.shape[:1] + gains.shape[2:])  # [G, B+1]
    _, to_go = jax.lax.scan(back, last, jnp.moveaxis(gains, 1, 0), reverse=True)  # [T, G, B+1]: steps 0..T-1
    zeros = jnp.zeros((gains.shape[0], 3, gains.shape[-1]))
    to_go = jnp.concatenate([jnp.moveaxis(to_go, 0, 1), zeros], axis=1)  # [G, T+3, B+1]
    step_gain = jnp.concatenate([zeros[:, :1], gains, zeros[:, :2]], axis=1)  # [G, T+3, B+1]
    one = jnp.int32(1)
    return _Tangents(const=h0 - slope * a0, slope=slope, to_go=to_go, gain_near=window_max(step_gain, one),
                     step_to_go_near=window_max(step_gain + to_go, one), to_go_max=bnb_frame.sparse_max(to_go),
                     frame=_frame(prob, -slope, step_gain + to_go, params, config))


def _frame(prob: _Problem, neg_slope, chain_total, params: SensorParams, config: PlannerConfig) -> Optional[bnb_frame.FrameTables]:
    """The robot-frame programme (``bnb_frame``); off its grid, the distance chain ``chain_total [G, T+3, B+1]``
    (step gain plus cost-to-go by step and bin) maxed over the bins at or beyond the grid's half side."""
    if config.frame_cells == 0:
        return None
    cells, cell = config.frame_cells, jnp.float32(config.frame_cell)
    dz = jnp.abs(prob.robot_z - prob.mean[2])
    edge = jnp.floor(jnp.hypot(0.5 * cells * cell, dz) * (1.0 - _MARGIN) / prob.bin_width).astype(jnp.int32)
    bins = jnp.arange(chain_total.shape[-1])
    outside = jnp.max(jnp.where(bins >= jnp.minimum(edge, bins[-1]), chain_total, -jnp.inf), axis=-1)
    outside = outside[:, :config.horizon + 1]  # [G, T+1]
    gains = bnb_frame.step_gains(params, neg_slope, prob.frame_can, prob.frame_s0, prob.frame_width,
                                 cells, cell, dz, config.frame_angles)
    return bnb_frame.frame_tables(gains, outside, prob.ends1, prob.turns, cells, cell)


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
    """Smallest Shannon entropy of a distribution with ``p_c <= caps_c`` (greedy fill). ``[..., L]``.

    The greedy fill gives the classes, largest cap first, ``min(cap, 1 - caps before it)``; written with
    pairwise ranks instead of a sort (the entropy does not depend on the order, and ``L`` is small).
    """
    b, other = caps[..., :, None], caps[..., None, :]  # [..., c, 1], [..., 1, c']
    idx = jnp.arange(caps.shape[-1])
    ahead = (other > b) | ((other == b) & (idx[None, :] < idx[:, None]))  # c' comes before c
    before = jnp.sum(jnp.where(ahead, other, 0.0), axis=-1)
    return entropy.categorical_entropy(jnp.clip(jnp.minimum(caps, 1.0 - before), 0.0, 1.0))


def _reach(prob: _Problem, depth, rho_lo, rho_hi, params: SensorParams, config: PlannerConfig):
    """Distances ``[T]`` the remaining steps of a node at ``depth`` whose planar distance to the mean lies in
    ``[rho_lo, rho_hi]`` can reach: ``(d_lo, d_hi, visible)`` (module docstring, *reachable distances*)."""
    step = jnp.arange(1, config.horizon + 1)
    ahead = (step - depth).astype(jnp.float32)
    remaining = step > depth  # [T] steps m = depth+1..T
    dz = jnp.abs(prob.robot_z - prob.mean[2])
    reach = ahead * (prob.step_max * (1.0 + _MARGIN) + _MARGIN)
    d_lo = jnp.maximum(jnp.hypot(jnp.maximum(rho_lo - reach, 0.0), dz) - _MARGIN, 0.0)
    d_hi = jnp.minimum(jnp.hypot(rho_hi + reach, dz) + _MARGIN, params.max_range)
    visible = remaining & (d_lo <= params.max_range)  # [T]
    return d_lo, jnp.maximum(d_hi, d_lo), visible


def _sample_reach_bounds(prob: _Problem, depth, rho_lo, rho_hi, params: SensorParams,
                         config: PlannerConfig) -> tuple[chex.Array, chex.Array]:
    """Per-sample reach bounds of the steps after ``depth`` from planar distances in ``[rho_lo, rho_hi]``:
    the most precision they can add ``[K]`` and ``log R(c', c)`` ``[K, L, L]`` (module docstring)."""
    d_lo, d_hi, visible = _reach(prob, depth, rho_lo, rho_hi, params, config)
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
    return extra, log_r


def _sample_tables(prob: _Problem, params: SensorParams, config: PlannerConfig) -> _SampleTables:
    """``_sample_reach_bounds`` for every depth and every planar-distance bin (computed once per call)."""
    num = config.distance_bins
    far = params.max_range + config.horizon * (prob.step_max * (1.0 + _MARGIN) + _MARGIN)
    width = far / (num - 1)  # bin num - 1 starts at ``far``: nothing after it is ever in range
    lo = width * jnp.arange(num, dtype=jnp.float32)
    hi = jnp.where(jnp.arange(num) == num - 1, jnp.inf, lo + width)
    depths = jnp.arange(config.horizon + 1)
    fn = lambda k, a, b: _sample_reach_bounds(prob, k, a, b, params, config)  # noqa: E731
    extra, log_r = jax.vmap(lambda k: jax.vmap(lambda a, b: fn(k, a, b))(lo, hi))(depths)
    return _SampleTables(extra=extra, ratio=jnp.exp(log_r), width=width)


def _per_sample_bounds(prob: _Problem, tables: _SampleTables, node: _Node) -> tuple[chex.Array, chex.Array]:
    """Per-sample lower bounds ``(H_pose [K], H_class [K])`` of every completion of ``node`` (module docstring)."""
    rho = jnp.linalg.norm(node.pose[:2] - prob.mean[:2])
    b = jnp.minimum(jnp.floor(rho / tables.width).astype(jnp.int32), tables.extra.shape[1] - 1)
    extra, ratio = tables.extra[node.depth, b], tables.ratio[node.depth, b]
    lb_pose = entropy.pose_entropy_from_information(prob.eig, node.added + extra)  # [K]
    # q_T(c) <= q_k(c) / sum_c' q_k(c') R(c', c); weights max-shifted to 1, R(c, c) = 1 so the cap is <= 1.
    w = jnp.exp(node.log_w)  # [K, L]
    denom = jnp.einsum("kd,kdc->kc", w, ratio)
    caps = jnp.where(w > 0, jnp.minimum(w / jnp.where(w > 0, denom, 1.0), 1.0), 0.0)
    return lb_pose, _min_entropy_given_caps(caps)


def _distance_bin(prob: _Problem, planar: chex.Array) -> chex.Array:
    """Bin of the 3-D distance to the belief mean of poses ``planar [...]`` m away from it in the plane
    (``B``: beyond ``max_range``). ``[...]``."""
    d = jnp.hypot(planar, prob.robot_z - prob.mean[2])
    return jnp.minimum(jnp.floor(d / prob.bin_width), prob.info_ub.shape[-1]).astype(jnp.int32)


def _coupled_pose_bound(prob: _Problem, tangents: _Tangents, node: _Node, config: PlannerConfig,
                        first: chex.Array) -> chex.Array:
    """Lower bound on the mean ``H_pose`` of every completion, all samples sharing one pose per step (``[]``).

    The first ``config.bound_lookahead`` steps go through the primitives' exact end points (open space), the
    rest through the distance chain of ``to_go``."""
    k = node.depth
    rel = prob.mean[:2] - node.pose[:2]
    gain = tangents.to_go[:, k, _distance_bin(prob, jnp.linalg.norm(rel))]  # [G]
    if config.bound_lookahead >= 1:
        c, s = jnp.cos(node.pose[3]), jnp.sin(node.pose[3])
        obj = jnp.stack([c * rel[0] + s * rel[1], c * rel[1] - s * rel[0]])  # the mean in the node's frame
        b1 = _distance_bin(prob, jnp.linalg.norm(prob.ends1 - obj, axis=-1))  # [n]
        if config.bound_lookahead == 1:
            ahead = jnp.max(tangents.step_to_go_near[:, k + 1, b1], axis=-1)
        else:
            b2 = _distance_bin(prob, jnp.linalg.norm(prob.ends2 - obj, axis=-1))  # [n, n]
            ahead = jnp.max(tangents.gain_near[:, k + 1, b1][:, :, None] + tangents.step_to_go_near[:, k + 2, b2],
                            axis=(-2, -1))
        gain = jnp.minimum(gain, ahead)
    if tangents.frame is not None:  # both are upper bounds of the same gain
        z = bnb_frame.relative_target(node.pose, prob.mean)
        gain = jnp.minimum(gain, bnb_frame.node_gain(tangents.frame, z, k, prob.ends1, prob.turns, gain))
    gain = jnp.minimum(gain, _dark_chain_gain(prob, tangents, node, first))
    bounds = jnp.mean(tangents.const + tangents.slope * node.added[None, :], axis=-1) - gain
    return jnp.max(bounds)


def _dark_chain_gain(prob: _Problem, tangents: _Tangents, node: _Node, first: chex.Array) -> chex.Array:
    """The distance chain's gain ``[G]`` when nothing can be seen before step ``first``: the largest ``to_go``
    at step ``first - 1`` over the bins reachable by then (``_step_bins`` per step)."""
    k = node.depth
    j = jnp.clip(first - 1, k, tangents.to_go.shape[1] - 1)
    b = _distance_bin(prob, jnp.linalg.norm(prob.mean[:2] - node.pose[:2]))
    size = tangents.to_go.shape[-1]
    reach = (j - k) * _step_bins(prob)
    lo, hi = jnp.maximum(b - reach, 0), jnp.minimum(b + reach, size - 1)
    levels = tangents.to_go_max.shape[2]
    level = jnp.sum((hi - lo + 1) >= 2 ** jnp.arange(1, levels))  # floor(log2(length))
    return jnp.maximum(tangents.to_go_max[:, j, level, lo], tangents.to_go_max[:, j, level, hi - 2 ** level + 1])


def _lower_bound(prob: _Problem, bounds: _Bounds, node: _Node, config: PlannerConfig) -> chex.Array:
    """Lower bound on ``J_K`` of every completion of ``node`` (module docstring); inf if invalid."""
    lb_pose, lb_class = _per_sample_bounds(prob, bounds.sample, node)
    first = _first_visible_step(prob, bounds.shadow, node, config)
    coupled = _coupled_pose_bound(prob, bounds.tangent, node, config, first)
    pose = jnp.maximum(jnp.mean(lb_pose), coupled)
    lb = config.w_pose * pose + config.w_class * jnp.mean(lb_class)
    lb = jnp.where(first > config.horizon, _value(prob, node, config), lb)  # nothing more can be seen: exact
    lb = lb - _LB_SLACK * (1.0 + jnp.abs(lb))
    return jnp.where(node.valid, lb, jnp.inf)


def _sees_nothing(prob: _Problem, bounds: _Bounds, node: _Node, config: PlannerConfig) -> chex.Array:
    """Whether no step after the node can see the target, so that every completion has the node's own value
    (``[]`` bool; always False without ``include_stop``, the completion by standing still)."""
    if not config.include_stop:
        return jnp.array(False)
    return _first_visible_step(prob, bounds.shadow, node, config) > config.horizon


def _first_visible_step(prob: _Problem, sight, node: _Node, config: PlannerConfig) -> chex.Array:
    """The first step ``m > depth`` from which the target may be in sight (``T + 1``: none), ``[]`` int32
    (``bnb_shadow.first_visible_step``; ``depth + 1`` without a grid)."""
    if sight is None:
        return node.depth + 1
    return bnb_shadow.first_visible_step(sight, node.pose[:2], node.depth, prob.step_max, config.horizon)


def _prefix_node(prob, robot_pose, class_probs, prefix, depth, grid, params, config, *, root=None) -> _Node:
    """The node of ``prefix[:depth]`` (``depth`` may be traced; ``root`` replaces the one built from
    ``robot_pose`` and ``class_probs``)."""
    def body(node, m):
        nxt = _child(prob, node, jnp.maximum(prefix[m], 0), grid, params, config)
        return jax.tree_util.tree_map(lambda a, b: jnp.where(m < depth, a, b), nxt, node), None

    start = _root(robot_pose, class_probs, config) if root is None else root
    node, _ = jax.lax.scan(body, start, jnp.arange(config.horizon))
    return node


def node_lower_bound(mean, cov, class_probs, robot_pose, grid, params: SensorParams, config: PlannerConfig,
                     key, prefix: chex.Array, depth, *, reference: Optional[chex.Array] = None) -> chex.Array:
    """A lower bound on ``J_K`` of every completion of the node ``prefix[:depth]`` (``prefix [T]`` int32).

    Same problem (primitives and samples from ``key``) as ``search``; ``+inf`` if the prefix has an
    invalid step. Every completion's ``J_K`` (``exhaustive_values``) is ``>=`` this, whatever the
    ``reference`` ``[T]`` (the index sequence whose per-sample informations anchor the supporting lines of
    the coupled pose bound); by default it is the incumbent ``search`` starts its loop with, so the bound is
    the one ``search`` computes for that node.
    """
    prob = _make_problem(mean, cov, class_probs, robot_pose, params, config, key)
    sample = _sample_tables(prob, params, config)
    if reference is None:
        inc, _, _ = _first_incumbent(prob, _root(robot_pose, class_probs, config), grid, params, config, sample)
        ref_added = inc.added
    else:
        ref_added = _prefix_node(prob, robot_pose, class_probs, reference, config.horizon, grid, params,
                                 config).added
    node = _prefix_node(prob, robot_pose, class_probs, prefix, depth, grid, params, config)
    return _lower_bound(prob, _Bounds(sample=sample, tangent=_tangents(prob, ref_added, params, config), shadow=_shadow(prob, grid, params, config)), node, config)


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


class _Incumbent(NamedTuple):
    """The best complete sequence found so far."""

    value: chex.Array  # [] J_K (inf if none is valid)
    path: chex.Array  # [T] int32 primitive indices
    added: chex.Array  # [K] per-sample precision it adds (anchors the supporting lines of the bound)


class _LoopState(NamedTuple):
    """Carry of the branch-and-bound ``lax.while_loop``."""

    nodes: _Node  # leaves [F, ...]: the frontier slots
    lb: chex.Array  # [F] lower bound per slot (inf for empty slots)
    active: chex.Array  # [F] bool: slot holds an open node
    best_value: chex.Array  # [] incumbent J_K
    best_path: chex.Array  # [T] int32 incumbent indices
    dropped_lb: chex.Array  # [] smallest bound of children dropped for lack of slots
    nodes_expanded: chex.Array  # [] int32


def _values(prob, nodes: _Node, config) -> chex.Array:
    """``_value`` over any leading batch shape of ``nodes``."""
    flat = jax.tree_util.tree_map(lambda x: x.reshape((-1,) + x.shape[nodes.depth.ndim:]), nodes)
    return jax.vmap(lambda nd: _value(prob, nd, config))(flat).reshape(nodes.depth.shape)


def _beam(prob, root, grid, params, config, width: int, score) -> tuple[_Incumbent, chex.Array, chex.Array]:
    """Beam rollout of ``width`` nodes ranked by ``score(children [W, n]) -> [W, n]``: ``(incumbent, expansions,
    smallest score of the root's valid children)`` (the last is a lower bound of the root when ``score`` is
    one)."""
    n = config.num_primitives
    beam = jax.tree_util.tree_map(lambda x: jnp.broadcast_to(x, (width,) + x.shape), root)
    alive = jnp.arange(width) == 0

    def body(carry, _):
        nodes, alive = carry
        kids = jax.vmap(lambda nd: _children(prob, nd, grid, params, config))(nodes)  # [W, n]
        ok = alive[:, None] & kids.valid
        ranked = jnp.where(ok, score(kids), jnp.inf).reshape(-1)
        top, idx = jax.lax.top_k(-ranked, width)
        flat = jax.tree_util.tree_map(lambda x: x.reshape((width * n,) + x.shape[2:])[idx], kids)
        return (flat, top > -jnp.inf), (jnp.sum(alive), jnp.min(ranked))

    (leaves, alive), (counts, smallest) = jax.lax.scan(body, (beam, alive), None, length=config.horizon)
    values = jnp.where(alive, _values(prob, leaves, config), jnp.inf)
    best = jnp.argmin(values)
    return (_Incumbent(value=values[best], path=leaves.path[best], added=leaves.added[best]),
            jnp.sum(counts).astype(jnp.int32), smallest[0])


def _start_cost(config: PlannerConfig) -> int:
    """Expansions ``_first_incumbent`` takes at most: two beams."""
    return 2 * config.horizon * config.beam_width


def _shadow(prob: _Problem, grid, params: SensorParams, config: PlannerConfig) -> Optional[bnb_shadow.Sight]:
    """The moves-to-sight map of the call (``bnb_shadow``); None without a grid or with ``shadow_bins == 0``."""
    if grid is None or config.shadow_bins == 0:
        return None
    dz = jnp.abs(prob.robot_z - prob.mean[2])
    return bnb_shadow.sight_distance(grid, prob.mean[:2], dz, params.max_range, config.shadow_bins,
                                     config.shadow_moves)


def _first_incumbent(prob, root, grid, params, config,
                     sample: _SampleTables) -> tuple[_Incumbent, chex.Array, chex.Array]:
    """The incumbent the loop starts from, the expansions it took and a lower bound of the root.

    A beam ranked by the prefix's own ``J_K`` gives a first sequence; its per-sample informations anchor
    the supporting lines of a second beam ranked by the lower bound (optimistic: it looks past the
    horizon of the prefix); the better of the two is the incumbent. The root's bound is the smallest
    bound of its children, which the second beam computes anyway."""
    width = config.beam_width
    first, c1, _ = _beam(prob, root, grid, params, config, width, lambda kids: _values(prob, kids, config))
    bounds = _Bounds(sample=sample, tangent=_tangents(prob, first.added, params, config),
                     shadow=_shadow(prob, grid, params, config))
    bound = jax.vmap(jax.vmap(lambda nd: _lower_bound(prob, bounds, nd, config)))
    second, c2, root_lb = _beam(prob, root, grid, params, config, width, bound)
    inc = jax.tree_util.tree_map(lambda a, b: jnp.where(second.value < first.value, a, b), second, first)
    return _local_search(prob, root, inc, grid, params, config), c1 + c2, root_lb


def _local_search(prob, root, inc: _Incumbent, grid, params, config) -> _Incumbent:
    """``config.local_search_rounds`` rounds of coordinate descent on the incumbent: every sequence that differs
    from it in one step (``T n`` of them) is scored and the best replaces it when better."""
    horizon, n = config.horizon, config.num_primitives
    steps, prims = jnp.arange(horizon), jnp.arange(n, dtype=jnp.int32)
    leaf = lambda path: _prefix_node(prob, None, None, path, horizon, grid, params, config, root=root)  # noqa: E731

    def round_(_, cur: _Incumbent) -> _Incumbent:
        paths = jnp.where(steps[None, None, :] == steps[:, None, None], prims[None, :, None], cur.path[None, None, :])
        leaves = jax.vmap(leaf)(paths.reshape(horizon * n, horizon))
        values = _values(prob, leaves, config)
        j = jnp.argmin(values)
        better = values[j] < cur.value
        return _Incumbent(value=jnp.where(better, values[j], cur.value),
                          path=jnp.where(better, leaves.path[j], cur.path),
                          added=jnp.where(better, leaves.added[j], cur.added))

    return jax.lax.fori_loop(0, config.local_search_rounds, round_, inc)


def _evict(lb: chex.Array, active: chex.Array, bounds: chex.Array, keep: chex.Array):
    """Makes room for the kept children: when open nodes plus kept children exceed the frontier, the ones
    with the largest bounds among both go (a best-first search would open them last).

    Args: frontier bounds ``lb [F]`` and ``active [F]``; children ``bounds [M]`` and ``keep [M]``.
    Returns ``(active, keep, smallest evicted bound)`` (``inf`` if none was evicted).
    """
    cap, m = lb.shape[0], bounds.shape[0]
    need = jnp.sum(keep) - (cap - jnp.sum(active))  # <= m: at most the kept children must go

    def evict(args):
        active, keep = args
        pool = jnp.concatenate([jnp.where(active, lb, -jnp.inf), jnp.where(keep, bounds, -jnp.inf)])
        worst, where = jax.lax.top_k(pool, m)  # largest first; the first ``need`` are finite
        out = jnp.arange(m) < need
        active = active.at[jnp.where(out & (where < cap), where, cap)].set(False, mode="drop")
        keep = keep.at[jnp.where(out & (where >= cap), where - cap, m)].set(False, mode="drop")
        return active, keep, jnp.min(jnp.where(out, worst, jnp.inf))

    return jax.lax.cond(need > 0, evict, lambda args: (*args, jnp.array(jnp.inf, lb.dtype)), (active, keep))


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
    prob = _make_problem(mean, cov, class_probs, robot_pose, params, config, key)
    root = _root(robot_pose, class_probs, config)
    sample = _sample_tables(prob, params, config)
    inc, start_count, root_lb = _first_incumbent(prob, root, grid, params, config, sample)
    bounds = _Bounds(sample=sample, tangent=_tangents(prob, inc.added, params, config), shadow=_shadow(prob, grid, params, config))
    bound = jax.vmap(jax.vmap(lambda nd: _lower_bound(prob, bounds, nd, config)))

    empty = jax.tree_util.tree_map(lambda x: jnp.zeros((cap,) + x.shape, x.dtype), root)
    nodes = jax.tree_util.tree_map(lambda f, x: f.at[0].set(x), empty, root)
    lb = jnp.full((cap,), jnp.inf).at[0].set(root_lb)
    state = _LoopState(nodes=nodes, lb=lb, active=jnp.zeros((cap,), bool).at[0].set(True),
                       best_value=inc.value, best_path=inc.path, dropped_lb=jnp.array(jnp.inf),
                       nodes_expanded=start_count)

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
            values = _values(prob, kids, config)
            # A child's completions are its parent's: the parent's bound holds for them too (and keeps the
            # smallest open bound, so the certified gap, monotone in the budget).
            kid_lb = jnp.maximum(bound(kids), -top[:, None])  # top: minus the parents' bounds
            # A child that can see nothing more is closed: standing still completes it at its own value.
            dark = jax.vmap(jax.vmap(lambda nd: _sees_nothing(prob, bounds, nd, config)))(kids)
            leaf = leaf | dark
        leaf_values = jnp.where(ok & leaf, values, jnp.inf).reshape(-1)
        j = jnp.argmin(leaf_values)
        better = leaf_values[j] < st.best_value
        best_value = jnp.where(better, leaf_values[j], st.best_value)
        path_j = kids.path.reshape(-1, horizon)[j]
        best_path = jnp.where(better, jnp.where(path_j == NO_PRIMITIVE, 0, path_j), st.best_path)

        with jax.named_scope("bnb_insert"):
            kid_lb = kid_lb.reshape(-1)
            keep = (ok & ~leaf).reshape(-1) & (kid_lb < best_value)
            active = active.at[idx].set(False)
            active, keep, evicted_lb = _evict(st.lb, active, kid_lb, keep)
            free = jnp.nonzero(~active, size=batch * n, fill_value=cap)[0]
            rank = jnp.cumsum(keep) - 1
            target = jnp.where(keep, free[jnp.clip(rank, 0, batch * n - 1)], cap)
            flat = jax.tree_util.tree_map(lambda x: x.reshape((batch * n,) + x.shape[2:]), kids)
            nodes = jax.tree_util.tree_map(lambda f, c: f.at[target].set(c, mode="drop"), st.nodes, flat)
        return _LoopState(
            nodes=nodes, lb=st.lb.at[target].set(kid_lb, mode="drop"),
            active=active.at[target].set(True, mode="drop"), best_value=best_value, best_path=best_path,
            dropped_lb=jnp.minimum(st.dropped_lb, evicted_lb),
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
