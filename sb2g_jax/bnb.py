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

Lower bound: ``sb2g_jax.bnb_bounds`` derives it (valid for every completion of a node;
``node_lower_bound`` exposes it). Nodes, primitives and the problem's tables: ``sb2g_jax.bnb_tree``.

Search: best-first branch and bound on fixed-size arrays (mctx style). The first incumbent: a beam
(width ``config.beam_width``) ranked by the prefixes' own ``J_K``; its per-sample informations anchor
the supporting lines of a second beam ranked by the lower bound (which looks past the prefix); the
better of the two (the second on a tie), or the best of ``config.shooting_samples`` uniform random
sequences (key ``fold_in(key, 1)``) if better still, is the incumbent, refined by
``config.local_search_rounds`` rounds of local search (every sequence one step away), and the loop's
supporting lines are anchored at it (the root's bound is the smallest of its children's, computed by the
second beam). The frontier is ``frontier_capacity`` slots with a sentinel ``lb = inf`` / ``active =
False``; each ``lax.while_loop`` iteration prunes nodes with ``LB >= incumbent``, takes the
``expansion_batch`` open nodes to expand (``min(dive_batch, expansion_batch)`` of the deepest, the rest
with the smallest bounds: ``_select``), computes all their ``n`` children at once (``vmap``; a child's
per-sample posterior is its parent's plus one step), updates the incumbent from valid leaves (and from
children that can see nothing more, completed by standing still at their own value) and writes the
surviving non-leaf children into free slots. When the open nodes and the new children do not fit, those
with the largest bounds among both are dropped (best-first would open them last) and the smallest
dropped bound is remembered, so the reported ``lower_bound = min(open bounds, dropped bounds, value)``
stays valid. The loop stops when nothing open can beat the incumbent (``optimal``), once
``nodes_expanded >= node_budget`` or after ``config.max_iterations`` iterations when that is set (checked
before each batch; the start's beams count too, ``2 T
beam_width`` expansions at most; the random sequences and the local search's ``T n`` sequences per round
are not counted).

*Anytime.* The budget is a node count (and, when set, an iteration count): a search with a larger budget
runs the same iterations first (everything is deterministic), so its incumbent is never worse and its
``value - lower_bound`` is a certified gap at any budget. On a GPU an iteration's cost does not depend on
how many of its ``expansion_batch`` slots hold open nodes, and a vmapped batch of searches runs as many
iterations as its longest search: a search whose frontier thins out (strong pruning, few open nodes)
expands few nodes an iteration and can run ``node_budget`` iterations where ``node_budget /
expansion_batch`` were meant. ``config.max_iterations`` bounds that cost.
"""

from __future__ import annotations

import functools
from typing import NamedTuple, Optional

import chex
import jax
import jax.numpy as jnp

from sb2g_jax import checks, entropy
from sb2g_jax.batching import where_needed
from sb2g_jax.bnb_bounds import (LB_SLACK, SampleTables, lower_bound, make_bounds, reachable_added, sample_tables,
                                 sees_nothing, sight_map)
from sb2g_jax.bnb_tree import (NO_PRIMITIVE, Node, all_sequences, children, make_problem, motion_primitives,
                               node_values, prefix_node, rollout, root_node, step_pose, step_valid)
from sb2g_jax.config import PlannerConfig, SensorParams

_LB_SLACK = LB_SLACK  # the bound's relative float slack (tests and benchmarks read it from here)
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
    iterations: chex.Array  # [] int32 branch-and-bound loop iterations (0 for exhaustive; the cost on a GPU)
    optimal: chex.Array  # [] bool: no sequence is better than value (up to the bound slack)
    feasible: chex.Array  # [] bool: a valid sequence was found


# ----------------------------------------------------------------------------- primitives, rollout

def node_lower_bound(mean, cov, class_probs, robot_pose, grid, params: SensorParams, config: PlannerConfig,
                     key, prefix: chex.Array, depth, *, reference: Optional[chex.Array] = None) -> chex.Array:
    """A lower bound on ``J_K`` of every completion of the node ``prefix[:depth]`` (``prefix [T]`` int32).

    Same problem (primitives and samples from ``key``) as ``search``; ``+inf`` if the prefix has an
    invalid step. Every completion's ``J_K`` (``exhaustive_values``) is ``>=`` this, whatever the
    ``reference`` ``[T]`` (the index sequence whose per-sample informations anchor the supporting lines of
    the coupled pose bound); by default it is the incumbent ``search`` starts its loop with, so the bound is
    the one ``search`` computes for that node.
    """
    prob = make_problem(mean, cov, class_probs, robot_pose, params, config, key)
    sample = sample_tables(prob, params, config)
    shadow = sight_map(prob, grid, params, config)
    root = root_node(robot_pose, class_probs, config)
    root_added = reachable_added(prob, sample, root)
    if reference is None:
        inc, _, _ = _first_incumbent(prob, root, grid, params, config, sample, shadow, root_added, _shooting_key(key))
        ref_added = inc.added
    else:
        ref_added = prefix_node(prob, robot_pose, class_probs, reference, config.horizon, grid, params,
                                 config).added
    node = prefix_node(prob, robot_pose, class_probs, prefix, depth, grid, params, config)
    return lower_bound(prob, make_bounds(prob, sample, ref_added, shadow, params, config, root_added), node, config)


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
            nodes_expanded, iterations=0) -> SearchResult:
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
        nodes_expanded=jnp.asarray(nodes_expanded, jnp.int32), iterations=jnp.asarray(iterations, jnp.int32),
        optimal=jnp.asarray(optimal), feasible=jnp.asarray(found))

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

    nodes: Node  # leaves [F, ...]: the frontier slots
    lb: chex.Array  # [F] lower bound per slot (inf for empty slots)
    active: chex.Array  # [F] bool: slot holds an open node
    best_value: chex.Array  # [] incumbent J_K
    best_path: chex.Array  # [T] int32 incumbent indices
    dropped_lb: chex.Array  # [] smallest bound of children dropped for lack of slots
    nodes_expanded: chex.Array  # [] int32
    iterations: chex.Array  # [] int32 loop iterations run

def _beam(prob, root, grid, params, config, width: int, score) -> tuple[_Incumbent, chex.Array, chex.Array]:
    """Beam rollout of ``width`` nodes ranked by ``score(children [W, n]) -> [W, n]``: ``(incumbent, expansions,
    smallest score of the root's valid children)`` (the last is a lower bound of the root when ``score`` is
    one)."""
    n = config.num_primitives
    beam = jax.tree_util.tree_map(lambda x: jnp.broadcast_to(x, (width,) + x.shape), root)
    alive = jnp.arange(width) == 0

    def body(carry, _):
        nodes, alive = carry
        kids = jax.vmap(lambda nd: children(prob, nd, grid, params, config))(nodes)  # [W, n]
        ok = alive[:, None] & kids.valid
        ranked = jnp.where(ok, score(kids), jnp.inf).reshape(-1)
        top, idx = jax.lax.top_k(-ranked, width)
        flat = jax.tree_util.tree_map(lambda x: x.reshape((width * n,) + x.shape[2:])[idx], kids)
        return (flat, top > -jnp.inf), (jnp.sum(alive), jnp.min(ranked))

    (leaves, alive), (counts, smallest) = jax.lax.scan(body, (beam, alive), None, length=config.horizon)
    values = jnp.where(alive, node_values(prob, leaves, config), jnp.inf)
    best = jnp.argmin(values)
    return (_Incumbent(value=values[best], path=leaves.path[best], added=leaves.added[best]),
            jnp.sum(counts).astype(jnp.int32), smallest[0])

def _shooting_key(key):
    """The random sequences' key, apart from ``split(key)``'s primitives and samples."""
    return jax.random.fold_in(key, 1)

def _start_cost(config: PlannerConfig) -> int:
    """Expansions ``_first_incumbent`` takes at most: two beams."""
    return 2 * config.horizon * config.beam_width

def _shoot(prob, root, key, grid, params, config) -> _Incumbent:
    """The best of ``config.shooting_samples`` uniform random sequences (the beams rank prefixes, and where no
    short prefix sees the target, as behind a wall, every beam stands in the dark; a few hundred random
    sequences nearly always include one that walks into sight)."""
    horizon, n = config.horizon, config.num_primitives
    paths = jax.random.randint(key, (config.shooting_samples, horizon), 0, n, jnp.int32)
    leaves = jax.vmap(lambda path: prefix_node(prob, None, None, path, horizon, grid, params, config,
                                               root=root))(paths)
    values = node_values(prob, leaves, config)
    j = jnp.argmin(values)
    return _Incumbent(value=values[j], path=leaves.path[j], added=leaves.added[j])

def _first_incumbent(prob, root, grid, params, config, sample: SampleTables, shadow, root_added,
                     key) -> tuple[_Incumbent, chex.Array, chex.Array]:
    """The incumbent the loop starts from, the expansions it took and a lower bound of the root.

    A beam ranked by the prefix's own ``J_K`` gives a first sequence; its per-sample informations anchor
    the supporting lines of a second beam ranked by the lower bound (optimistic: it looks past the
    horizon of the prefix); the better of the two (the second on a tie), or the best of
    ``config.shooting_samples`` random sequences (drawn from ``key``) when that is better still, is the
    incumbent, refined by ``_local_search``. The root's bound is the smallest bound of its children, which the second beam
    computes anyway."""
    width = config.beam_width
    first, c1, _ = _beam(prob, root, grid, params, config, width, lambda kids: node_values(prob, kids, config))
    bounds = make_bounds(prob, sample, first.added, shadow, params, config, root_added)
    bound = jax.vmap(jax.vmap(lambda nd: lower_bound(prob, bounds, nd, config)))
    second, c2, root_lb = _beam(prob, root, grid, params, config, width, bound)
    # Ties go to the bound-ranked beam: among equal values (nothing seen either way, say) it heads to where the
    # bound says information may be, where the value-ranked one stands still (primitive 0 comes first).
    inc = jax.tree_util.tree_map(lambda a, b: jnp.where(second.value <= first.value, a, b), second, first)
    if config.shooting_samples > 0:
        shot = _shoot(prob, root, key, grid, params, config)
        inc = jax.tree_util.tree_map(lambda a, b: jnp.where(shot.value < inc.value, a, b), shot, inc)
    return _local_search(prob, root, inc, grid, params, config), c1 + c2, root_lb

def _local_search(prob, root, inc: _Incumbent, grid, params, config) -> _Incumbent:
    """``config.local_search_rounds`` rounds of coordinate descent on the incumbent: every sequence that differs
    from it in one step (``T n`` of them) is scored and the best replaces it when better."""
    horizon, n = config.horizon, config.num_primitives
    steps, prims = jnp.arange(horizon), jnp.arange(n, dtype=jnp.int32)
    leaf = lambda path: prefix_node(prob, None, None, path, horizon, grid, params, config, root=root)  # noqa: E731

    def round_(_, cur: _Incumbent) -> _Incumbent:
        paths = jnp.where(steps[None, None, :] == steps[:, None, None], prims[None, :, None], cur.path[None, None, :])
        leaves = jax.vmap(leaf)(paths.reshape(horizon * n, horizon))
        values = node_values(prob, leaves, config)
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

def _select(lb: chex.Array, active: chex.Array, depth: chex.Array, batch: int, dive: int):
    """The open nodes one iteration expands: ``dive`` of the deepest (smallest bound among equals), then the
    ``batch - dive`` smallest bounds of the rest. Returns ``(idx [batch], selected [batch] bool)``.

    Diving is what finds leaves: with bounds far below the incumbent (a first incumbent that sees nothing,
    say), pure best-first opens the shallow levels (``n + n^2 + n^3`` nodes) and never completes a sequence.
    The order of expansion never affects validity, only how soon the incumbent improves.
    """
    if dive > 0:
        # Lexicographic (depth, -lb) in one float key; |lb| stays far below the clip (bounds are in nats).
        key = jnp.where(active, depth.astype(lb.dtype) * 4096.0 - jnp.clip(lb, -2000.0, 2000.0), -jnp.inf)
        dtop, didx = jax.lax.top_k(key, dive)
        dsel = dtop > -jnp.inf
        active = active.at[didx].set(False)
    if dive >= batch:
        return didx, dsel
    top, idx = jax.lax.top_k(jnp.where(active, -lb, -jnp.inf), batch - dive)
    sel = top > -jnp.inf
    if dive > 0:
        return jnp.concatenate([didx, idx]), jnp.concatenate([dsel, sel])
    return idx, sel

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
    prob = make_problem(mean, cov, class_probs, robot_pose, params, config, key)
    root = root_node(robot_pose, class_probs, config)
    sample = sample_tables(prob, params, config)
    shadow = sight_map(prob, grid, params, config)
    root_added = reachable_added(prob, sample, root)  # [K] anchors the filled supporting line
    inc, start_count, root_lb = _first_incumbent(prob, root, grid, params, config, sample, shadow, root_added,
                                                      _shooting_key(key))
    bounds = make_bounds(prob, sample, inc.added, shadow, params, config, root_added)
    bound = jax.vmap(jax.vmap(lambda nd: lower_bound(prob, bounds, nd, config)))

    empty = jax.tree_util.tree_map(lambda x: jnp.zeros((cap,) + x.shape, x.dtype), root)
    nodes = jax.tree_util.tree_map(lambda f, x: f.at[0].set(x), empty, root)
    lb = jnp.full((cap,), jnp.inf).at[0].set(root_lb)
    state = _LoopState(nodes=nodes, lb=lb, active=jnp.zeros((cap,), bool).at[0].set(True),
                       best_value=inc.value, best_path=inc.path, dropped_lb=jnp.array(jnp.inf),
                       nodes_expanded=start_count, iterations=jnp.int32(0))
    max_iterations = config.max_iterations if config.max_iterations > 0 else jnp.iinfo(jnp.int32).max

    def cond(st: _LoopState):
        return (jnp.any(st.active & (st.lb < st.best_value)) & (st.nodes_expanded < config.node_budget)
                & (st.iterations < max_iterations))

    def body(st: _LoopState) -> _LoopState:
        active = st.active & (st.lb < st.best_value)  # prune
        idx, selected = _select(st.lb, active, st.nodes.depth, batch, min(config.dive_batch, batch))
        parent_lb = jnp.where(selected, st.lb[idx], jnp.inf)
        parents = jax.tree_util.tree_map(lambda x: x[idx], st.nodes)
        with jax.named_scope("bnb_expand"):
            kids = jax.vmap(lambda nd: children(prob, nd, grid, params, config))(parents)  # [E, n]
            ok = selected[:, None] & kids.valid
            leaf = kids.depth == horizon
            values = node_values(prob, kids, config)
            # A child's completions are its parent's: the parent's bound holds for them too (and keeps the
            # smallest open bound, so the certified gap, monotone in the budget).
            kid_lb = jnp.maximum(bound(kids), parent_lb[:, None])
            # A child that can see nothing more is closed: standing still completes it at its own value.
            dark = jax.vmap(jax.vmap(lambda nd: sees_nothing(prob, bounds, nd, config)))(kids)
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
            nodes_expanded=st.nodes_expanded + jnp.sum(selected).astype(jnp.int32), iterations=st.iterations + 1)

    st = jax.lax.while_loop(cond, body, state)
    open_lb = jnp.min(jnp.where(st.active & (st.lb < st.best_value), st.lb, jnp.inf))
    open_lb = jnp.minimum(open_lb, st.dropped_lb)
    found = st.best_value < jnp.inf
    optimal = open_lb >= st.best_value
    return checks.poison_search(_result(mean, cov, class_probs, robot_pose, grid, params, config, key, st.best_path,
                                        found, optimal, open_lb, st.nodes_expanded, st.iterations), mean, cov, class_probs,
                                robot_pose)

def no_plan(robot_pose: chex.Array, config: PlannerConfig) -> SearchResult:
    """The result of a planning call that was not made (``search_where`` where nothing is needed).

    ``indices`` all ``NO_PRIMITIVE``, ``poses`` the start pose ``[4]`` repeated, ``value`` inf,
    ``lower_bound`` -inf (nothing is known), ``nodes_expanded`` and ``iterations`` 0, ``optimal`` and
    ``feasible`` False.
    """
    h = config.horizon
    return SearchResult(indices=jnp.full(h, NO_PRIMITIVE, jnp.int32),
                        poses=jnp.broadcast_to(jnp.asarray(robot_pose, jnp.float32), (h, 4)),
                        value=jnp.float32(jnp.inf), lower_bound=jnp.float32(-jnp.inf),
                        nodes_expanded=jnp.int32(0), iterations=jnp.int32(0), optimal=jnp.zeros((), bool),
                        feasible=jnp.zeros((), bool))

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
