"""The lower bound of ``sb2g_jax.bnb``: valid for every completion of a node.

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
labels drawn at the smallest and the largest ``p_d`` the distances allow (``j_lo``, drawn at
``max(p_low, 1 - u)`` with ``p_low(m) = min p_d[c_s](d)`` over the reachable distances, and ``j_hi``,
drawn at ``p_bar``). A miss in view needs ``u < 1 - p_d[c_s](d)`` at some reachable ``d``, so only
``u < 1 - p_low`` can miss in view; a sample above that detects whenever the target is in view. A detection also needs ``p_d[c_s](d) >= 1 - u``, i.e.
``|d - m0[c_s]| <= v0[c_s] log(p0[c_s] / (1 - u))``. All of these are widened by small margins
(``_MARGIN``, ``_LABEL_MARGIN``) against float32 rounding.

*Per-sample pose part ``P_sample``.* A detection with label ``j`` adds precision ``1/sigma^2``,
``sigma = sigma_pd d + sigma_pb beta + sigma_pl gamma_j >= sigma_pd d_det + sigma_pl min_{j_lo <= j <= j_hi}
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
references are ``A0 = scale * A(incumbent)`` for each of ``config.tangent_scales``, and one more where the
samples the incumbent never detected are anchored at ``config.fill_scale`` times the most precision they
can gain from the root (``supporting_lines``); every one gives a valid bound and the largest is kept. Any reference is valid; only the tightness depends on it.

*Class part ``C_sample``.* ``q_T(c) = q_k(c) L_c / sum_c' q_k(c') L_c'`` with ``L_c = prod_{m>k}
P(o_m | c, x_m)``. For every outcome ``o`` that has positive probability under ``c`` at step ``m``,
the ratio ``P(o | c', x_m) / P(o | c, x_m) >= rho_m(c', c)`` with ``rho_m = min(1, rho_det,
rho_miss)``:

* detection with label ``j`` (only where sample ``s`` can detect, and only ``j_lo <= j <= j_hi``):
  ``(p_d[c'](d) / p_d[c](d)) * (C[c', j] / C[c, j])``; the first factor
  is ``exp(g(d))`` with ``g`` piecewise linear in ``d`` with kinks at ``m0[c], m0[c']``, so its
  minimum over ``[d_lo, min(d_hi, max_range)]`` is attained at an end point or a kink (we take the
  minimum over the end points and every class's ``m0`` clipped into the interval); the second
  factor is at least ``min_{j_lo <= j <= j_hi, C[c,j] > 0} C[c', j] / C[c, j]`` (``Problem.log_conf_ratio``
  holds these minima for every label range);
* miss in the FoV (only where sample ``s`` can miss in view, ``u < 1 - p_low``):
  ``(1 - p_d[c'](d)) / (1 - p_d[c](d)) >= (1 - max_d p_d[c'](d)) / (1 - min_d p_d[c](d))`` (numerator and
  denominator bounded apart; zero, hence a useless but valid bound, when ``p_d[c']`` can reach 1);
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

The robot-frame programme (``sb2g_jax.bnb_frame``) and the occlusion map (``sb2g_jax.bnb_shadow``)
tighten the coupled pose part; a node from which nothing more can be seen is bounded by its own value.
"""

from __future__ import annotations

from typing import NamedTuple, Optional

import chex
import jax
import jax.numpy as jnp

from sb2g_jax import bnb_frame, bnb_shadow, entropy
from sb2g_jax.bnb_frame import window_max
from sb2g_jax.bnb_tree import MARGIN, Node, Problem, detection_range, label_range, node_value
from sb2g_jax.config import PlannerConfig, SensorParams

# Relative slack subtracted from every lower bound: float32 rounding of the objective (a few
# hundred operations on values of order 1-10 nats) stays well below 1e-5 relative.
LB_SLACK = 1e-5


class SampleTables(NamedTuple):
    """Per-sample reach bounds by node depth and planar-distance bin (``sample_reach_bounds``)."""

    extra: chex.Array  # [T+1, R, K] most precision the remaining steps can add
    ratio: chex.Array  # [T+1, R, K, L, L] lower bound R(c', c) on L_c' / L_c over the remaining steps
    width: chex.Array  # [] width of the planar-distance bins (m); the last bin is open-ended

class Tangents(NamedTuple):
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

class Bounds(NamedTuple):
    """Everything the lower bound of a node needs beyond the node (computed once per call)."""

    sample: SampleTables
    tangent: Tangents
    shadow: Optional[bnb_shadow.Sight]  # moves to a cell that may see the belief mean (None without a grid)

def step_bins(prob: Problem) -> chex.Array:
    """Bins ``[]`` int32 the distance to the mean can move in one step (``|d' - d| <= step_max``), plus two for
    the rounding of the binning."""
    step = prob.step_max * (1.0 + MARGIN) + MARGIN
    return jnp.floor(step / prob.bin_width).astype(jnp.int32) + 2

def supporting_lines(prob: Problem, reference_added: chex.Array, params: SensorParams,
                     config: PlannerConfig, root_added: chex.Array) -> Tangents:
    """Supporting lines of each sample's ``H_pose`` at ``A0 = scale * reference_added [K]`` for every scale of
    ``config.tangent_scales``, and the cost-to-go tables of the coupled pose bound (module docstring).

    With ``config.fill_scale > 0``, one more line anchors the samples with ``reference_added = 0`` at
    ``fill_scale * root_added`` (``root_added [K]``: the most precision each sample can gain from the root,
    ``reachable_added``; the others at ``reference_added``): at ``A0 = 0`` a sample's line is as
    steep as ``H_pose`` gets, and a sample the incumbent never detected but the chain lets detect drags the
    whole bound down (a dark incumbent's coupled bound fell to -46 nats where the per-sample one gave -4)."""
    ref = jnp.maximum(reference_added, 0.0)
    a0 = jnp.asarray(config.tangent_scales, jnp.float32)[:, None] * ref[None, :]  # [G, K]
    if config.fill_scale > 0:
        fill = jnp.where(ref > 0, ref, config.fill_scale * jnp.maximum(root_added, 0.0))
        a0 = jnp.concatenate([a0, fill[None, :]])
    h0 = entropy.pose_entropy_from_information(prob.eig, a0)
    slope = -0.5 * jnp.sum(prob.eig / (1.0 + prob.eig * a0[..., None]), axis=-1)  # [G, K]
    gains = jnp.einsum("gk,ktb->gtb", -slope, prob.info_ub) / prob.u.shape[0]  # [G, T, B]
    gains = jnp.concatenate([gains, jnp.zeros(gains.shape[:-1] + (1,))], axis=-1)  # bin B: beyond max_range
    half = step_bins(prob)

    def back(nxt, gain_m):  # nxt [G, B+1]: to_go of the next step
        here = window_max(gain_m + nxt, half)
        return here, here

    last = jnp.zeros(gains.shape[:1] + gains.shape[2:])  # [G, B+1]
    _, to_go = jax.lax.scan(back, last, jnp.moveaxis(gains, 1, 0), reverse=True)  # [T, G, B+1]: steps 0..T-1
    zeros = jnp.zeros((gains.shape[0], 3, gains.shape[-1]))
    to_go = jnp.concatenate([jnp.moveaxis(to_go, 0, 1), zeros], axis=1)  # [G, T+3, B+1]
    step_gain = jnp.concatenate([zeros[:, :1], gains, zeros[:, :2]], axis=1)  # [G, T+3, B+1]
    one = jnp.int32(1)
    return Tangents(const=h0 - slope * a0, slope=slope, to_go=to_go, gain_near=window_max(step_gain, one),
                     step_to_go_near=window_max(step_gain + to_go, one), to_go_max=bnb_frame.sparse_max(to_go),
                     frame=frame_programme(prob, -slope, step_gain + to_go, params, config))

def frame_programme(prob: Problem, neg_slope, chain_total, params: SensorParams,
                    config: PlannerConfig) -> Optional[bnb_frame.FrameTables]:
    """The robot-frame programme (``bnb_frame``); off its grid, the distance chain ``chain_total [G, T+3, B+1]``
    (step gain plus cost-to-go by step and bin) maxed over the bins at or beyond the grid's half side."""
    if config.frame_cells == 0:
        return None
    cells, cell = config.frame_cells, jnp.float32(config.frame_cell)
    dz = jnp.abs(prob.robot_z - prob.mean[2])
    edge = jnp.floor(jnp.hypot(0.5 * cells * cell, dz) * (1.0 - MARGIN) / prob.bin_width).astype(jnp.int32)
    bins = jnp.arange(chain_total.shape[-1])
    outside = jnp.max(jnp.where(bins >= jnp.minimum(edge, bins[-1]), chain_total, -jnp.inf), axis=-1)
    outside = outside[:, :config.horizon + 1]  # [G, T+1]
    gains = bnb_frame.step_gains(params, neg_slope, prob.frame_can, prob.frame_s0, prob.frame_width,
                                 cells, cell, dz, config.frame_angles)
    return bnb_frame.frame_tables(gains, outside, prob.ends1, prob.turns, cells, cell)

def min_entropy_given_caps(caps: chex.Array) -> chex.Array:
    """Smallest Shannon entropy of a distribution with ``p_c <= caps_c`` (greedy fill). ``[..., L]``.

    The greedy fill gives the classes, largest cap first, ``min(cap, 1 - caps before it)``; written with
    pairwise ranks instead of a sort (the entropy does not depend on the order, and ``L`` is small).
    """
    b, other = caps[..., :, None], caps[..., None, :]  # [..., c, 1], [..., 1, c']
    idx = jnp.arange(caps.shape[-1])
    ahead = (other > b) | ((other == b) & (idx[None, :] < idx[:, None]))  # c' comes before c
    before = jnp.sum(jnp.where(ahead, other, 0.0), axis=-1)
    return entropy.categorical_entropy(jnp.clip(jnp.minimum(caps, 1.0 - before), 0.0, 1.0))

def reach_intervals(prob: Problem, depth, rho_lo, rho_hi, params: SensorParams, config: PlannerConfig):
    """Distances ``[T]`` the remaining steps of a node at ``depth`` whose planar distance to the mean lies in
    ``[rho_lo, rho_hi]`` can reach: ``(d_lo, d_hi, visible)`` (module docstring, *reachable distances*)."""
    step = jnp.arange(1, config.horizon + 1)
    ahead = (step - depth).astype(jnp.float32)
    remaining = step > depth  # [T] steps m = depth+1..T
    dz = jnp.abs(prob.robot_z - prob.mean[2])
    reach = ahead * (prob.step_max * (1.0 + MARGIN) + MARGIN)
    d_lo = jnp.maximum(jnp.hypot(jnp.maximum(rho_lo - reach, 0.0), dz) - MARGIN, 0.0)
    d_hi = jnp.minimum(jnp.hypot(rho_hi + reach, dz) + MARGIN, params.max_range)
    visible = remaining & (d_lo <= params.max_range)  # [T]
    return d_lo, jnp.maximum(d_hi, d_lo), visible

def sample_reach_bounds(prob: Problem, depth, rho_lo, rho_hi, params: SensorParams,
                         config: PlannerConfig) -> tuple[chex.Array, chex.Array]:
    """Per-sample reach bounds of the steps after ``depth`` from planar distances in ``[rho_lo, rho_hi]``:
    the most precision they can add ``[K]`` and ``log R(c', c)`` ``[K, L, L]`` (module docstring)."""
    d_lo, d_hi, visible = reach_intervals(prob, depth, rho_lo, rho_hi, params, config)
    # Largest and smallest detection probability per class over each step's reachable distances. [T, L]
    has_p0 = params.p0 > 0
    p_min, p_max = detection_range(params.p0, params.m0, params.v0, d_lo[:, None], d_hi[:, None])

    # Which outcomes each sample can still have (CRN): a detection at step m needs u >= 1 - p_d[c_s],
    # and then its label lies between the ones drawn at the smallest and the largest p_d of the reach;
    # it also needs p_d[c_s](d) >= 1 - u, i.e. |m0 - d| <= v0 log(p0 / (1 - u)). A miss in view needs
    # u < 1 - p_d[c_s](d) at some reachable d.
    cls = prob.classes  # [K]
    u = prob.u[:, 1:]  # [K, T]
    p_bar, p_low = p_max[:, cls].T, p_min[:, cls].T  # [K, T]
    can_detect = visible[None, :] & (u >= 1.0 - p_bar)
    can_miss_in_view = u < 1.0 - p_low
    j_lo, j_hi = label_range(params, cls[:, None], u, p_low, p_bar)  # [K, T]
    window = params.v0[cls][:, None] * (jnp.log(jnp.where(has_p0[cls], params.p0[cls], 1.0))[:, None]
                                       - jnp.log(jnp.maximum(1.0 - u - MARGIN, 1e-30))) + MARGIN
    d_det = jnp.maximum(d_lo[None, :], params.m0[cls][:, None] - window)  # [K, T]

    # Pose part: the most precision the remaining steps can add, per sample.
    labels = jnp.arange(params.gamma.shape[-1])
    in_range = (labels >= j_lo[..., None]) & (labels <= j_hi[..., None])
    gamma_min = jnp.min(jnp.where(in_range, params.gamma, jnp.inf), axis=-1)  # [K, T] smallest gamma of the labels
    s_min = params.sigma_pd * d_det + params.sigma_pl * gamma_min
    extra = jnp.sum(jnp.where(can_detect, 1.0 / (s_min * s_min), 0.0), axis=-1)  # [K]

    # Class part: per-step lower bounds on likelihood ratios P(o | c') / P(o | c), indexed [.., c', c].
    pts = jnp.concatenate([d_lo[:, None], d_hi[:, None],
                           jnp.clip(params.m0[None, :], d_lo[:, None], d_hi[:, None])], axis=1)  # [T, P]
    log_p0 = jnp.log(jnp.where(has_p0, params.p0, 1.0))
    log_pd = jnp.where(has_p0, log_p0 - jnp.abs(params.m0 - pts[..., None]) / params.v0, -jnp.inf)  # [T, P, L]
    g = jnp.where(has_p0[None, None, None, :], log_pd[..., :, None] - log_pd[..., None, :], jnp.inf)
    log_pd_ratio = jnp.min(g, axis=1)  # [T, c', c]
    log_conf = jnp.moveaxis(prob.log_conf_ratio[:, :, j_lo, j_hi], (2, 3), (0, 1))  # [K, T, c', c]
    log_rho_det = jnp.where(can_detect[..., None, None], log_pd_ratio[None] + log_conf, jnp.inf)
    # A miss in view: (1 - p_d[c'](d)) / (1 - p_d[c](d)) >= (1 - max p_d[c']) / (1 - min p_d[c]).
    log_rho_miss = jnp.log1p(-p_max)[:, :, None] - jnp.log1p(-p_min)[:, None, :]  # [T, c', c]
    log_rho_miss = jnp.where(can_miss_in_view[..., None, None], log_rho_miss[None], jnp.inf)
    log_rho = jnp.minimum(jnp.minimum(log_rho_det, log_rho_miss), 0.0)
    log_rho = jnp.where(visible[None, :, None, None], log_rho, 0.0)
    num_classes = params.p0.shape[-1]
    log_r = jnp.where(jnp.eye(num_classes, dtype=bool), 0.0, jnp.sum(log_rho, axis=1))  # [K, c', c]
    return extra, log_r

def sample_tables(prob: Problem, params: SensorParams, config: PlannerConfig) -> SampleTables:
    """``sample_reach_bounds`` for every depth and every planar-distance bin (computed once per call)."""
    num = config.distance_bins
    far = params.max_range + config.horizon * (prob.step_max * (1.0 + MARGIN) + MARGIN)
    width = far / (num - 1)  # bin num - 1 starts at ``far``: nothing after it is ever in range
    lo = width * jnp.arange(num, dtype=jnp.float32)
    hi = jnp.where(jnp.arange(num) == num - 1, jnp.inf, lo + width)
    depths = jnp.arange(config.horizon + 1)
    fn = lambda k, a, b: sample_reach_bounds(prob, k, a, b, params, config)  # noqa: E731
    extra, log_r = jax.vmap(lambda k: jax.vmap(lambda a, b: fn(k, a, b))(lo, hi))(depths)
    return SampleTables(extra=extra, ratio=jnp.exp(log_r), width=width)

def _reach_bin(prob: Problem, tables: SampleTables, node: Node) -> chex.Array:
    rho = jnp.linalg.norm(node.pose[:2] - prob.mean[:2])
    return jnp.minimum(jnp.floor(rho / tables.width).astype(jnp.int32), tables.extra.shape[1] - 1)

def reachable_added(prob: Problem, tables: SampleTables, node: Node) -> chex.Array:
    """The most precision each sample can gain after ``node`` ``[K]`` (the per-sample pose bound's table)."""
    return tables.extra[node.depth, _reach_bin(prob, tables, node)]

def per_sample_bounds(prob: Problem, tables: SampleTables, node: Node) -> tuple[chex.Array, chex.Array]:
    """Per-sample lower bounds ``(H_pose [K], H_class [K])`` of every completion of ``node`` (module docstring)."""
    b = _reach_bin(prob, tables, node)
    extra, ratio = tables.extra[node.depth, b], tables.ratio[node.depth, b]
    lb_pose = entropy.pose_entropy_from_information(prob.eig, node.added + extra)  # [K]
    # q_T(c) <= q_k(c) / sum_c' q_k(c') R(c', c); weights max-shifted to 1, R(c, c) = 1 so the cap is <= 1.
    w = jnp.exp(node.log_w)  # [K, L]
    denom = jnp.einsum("kd,kdc->kc", w, ratio)
    caps = jnp.where(w > 0, jnp.minimum(w / jnp.where(w > 0, denom, 1.0), 1.0), 0.0)
    return lb_pose, min_entropy_given_caps(caps)

def distance_bin(prob: Problem, planar: chex.Array) -> chex.Array:
    """Bin of the 3-D distance to the belief mean of poses ``planar [...]`` m away from it in the plane
    (``B``: beyond ``max_range``). ``[...]``."""
    d = jnp.hypot(planar, prob.robot_z - prob.mean[2])
    return jnp.minimum(jnp.floor(d / prob.bin_width), prob.info_ub.shape[-1]).astype(jnp.int32)

def coupled_pose_bound(prob: Problem, tangents: Tangents, node: Node, config: PlannerConfig,
                        first: chex.Array) -> chex.Array:
    """Lower bound on the mean ``H_pose`` of every completion, all samples sharing one pose per step (``[]``).

    The first ``config.bound_lookahead`` steps go through the primitives' exact end points (open space), the
    rest through the distance chain of ``to_go``."""
    k = node.depth
    rel = prob.mean[:2] - node.pose[:2]
    gain = tangents.to_go[:, k, distance_bin(prob, jnp.linalg.norm(rel))]  # [G]
    if config.bound_lookahead >= 1:
        c, s = jnp.cos(node.pose[3]), jnp.sin(node.pose[3])
        obj = jnp.stack([c * rel[0] + s * rel[1], c * rel[1] - s * rel[0]])  # the mean in the node's frame
        b1 = distance_bin(prob, jnp.linalg.norm(prob.ends1 - obj, axis=-1))  # [n]
        if config.bound_lookahead == 1:
            ahead = jnp.max(tangents.step_to_go_near[:, k + 1, b1], axis=-1)
        else:
            b2 = distance_bin(prob, jnp.linalg.norm(prob.ends2 - obj, axis=-1))  # [n, n]
            ahead = jnp.max(tangents.gain_near[:, k + 1, b1][:, :, None] + tangents.step_to_go_near[:, k + 2, b2],
                            axis=(-2, -1))
        gain = jnp.minimum(gain, ahead)
    if tangents.frame is not None:  # both are upper bounds of the same gain
        z = bnb_frame.relative_target(node.pose, prob.mean)
        gain = jnp.minimum(gain, bnb_frame.node_gain(tangents.frame, z, k, prob.ends1, prob.turns, gain))
    gain = jnp.minimum(gain, dark_chain_gain(prob, tangents, node, first))
    bounds = jnp.mean(tangents.const + tangents.slope * node.added[None, :], axis=-1) - gain
    return jnp.max(bounds)

def dark_chain_gain(prob: Problem, tangents: Tangents, node: Node, first: chex.Array) -> chex.Array:
    """The distance chain's gain ``[G]`` when nothing can be seen before step ``first``: the largest ``to_go``
    at step ``first - 1`` over the bins reachable by then (``step_bins`` per step)."""
    k = node.depth
    j = jnp.clip(first - 1, k, tangents.to_go.shape[1] - 1)
    b = distance_bin(prob, jnp.linalg.norm(prob.mean[:2] - node.pose[:2]))
    size = tangents.to_go.shape[-1]
    reach = (j - k) * step_bins(prob)
    lo, hi = jnp.maximum(b - reach, 0), jnp.minimum(b + reach, size - 1)
    levels = tangents.to_go_max.shape[2]
    level = jnp.sum((hi - lo + 1) >= 2 ** jnp.arange(1, levels))  # floor(log2(length))
    return jnp.maximum(tangents.to_go_max[:, j, level, lo], tangents.to_go_max[:, j, level, hi - 2 ** level + 1])

def lower_bound(prob: Problem, bounds: Bounds, node: Node, config: PlannerConfig) -> chex.Array:
    """Lower bound on ``J_K`` of every completion of ``node`` (module docstring); inf if invalid."""
    lb_pose, lb_class = per_sample_bounds(prob, bounds.sample, node)
    first = first_visible_step(prob, bounds.shadow, node, config)
    coupled = coupled_pose_bound(prob, bounds.tangent, node, config, first)
    pose = jnp.maximum(jnp.mean(lb_pose), coupled)
    lb = config.w_pose * pose + config.w_class * jnp.mean(lb_class)
    lb = jnp.where(first > config.horizon, node_value(prob, node, config), lb)  # nothing more can be seen: exact
    lb = lb - LB_SLACK * (1.0 + jnp.abs(lb))
    return jnp.where(node.valid, lb, jnp.inf)

def sees_nothing(prob: Problem, bounds: Bounds, node: Node, config: PlannerConfig) -> chex.Array:
    """Whether no step after the node can see the target, so that every completion has the node's own value
    (``[]`` bool; always False without ``include_stop``, the completion by standing still)."""
    if not config.include_stop:
        return jnp.array(False)
    return first_visible_step(prob, bounds.shadow, node, config) > config.horizon

def first_visible_step(prob: Problem, sight, node: Node, config: PlannerConfig) -> chex.Array:
    """The first step ``m > depth`` from which the target may be in sight (``T + 1``: none), ``[]`` int32
    (``bnb_shadow.first_visible_step``; ``depth + 1`` without a grid)."""
    if sight is None:
        return node.depth + 1
    return bnb_shadow.first_visible_step(sight, node.pose[:2], node.depth, prob.step_max, config.horizon)

def sight_map(prob: Problem, grid, params: SensorParams, config: PlannerConfig) -> Optional[bnb_shadow.Sight]:
    """The moves-to-sight map of the call (``bnb_shadow``); None without a grid or with ``shadow_bins == 0``."""
    if grid is None or config.shadow_bins == 0:
        return None
    dz = jnp.abs(prob.robot_z - prob.mean[2])
    return bnb_shadow.sight_distance(grid, prob.mean[:2], dz, params.max_range, config.shadow_bins,
                                     config.shadow_moves)


def make_bounds(prob: Problem, sample: SampleTables, reference_added: chex.Array, shadow, params: SensorParams,
                config: PlannerConfig, root_added: chex.Array) -> Bounds:
    """The bound tables of one call, the supporting lines anchored at ``reference_added [K]`` (and the filled
    line at ``root_added [K]``, ``supporting_lines``); ``shadow`` is ``sight_map``'s (computed once per call)."""
    tangent = supporting_lines(prob, reference_added, params, config, root_added)
    return Bounds(sample=sample, tangent=tangent, shadow=shadow)
