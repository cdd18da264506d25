"""The SB2G graph: behaviour nodes, edges whose trigger conditions are sets in belief space.

Paper section IV-D and Algorithm 1; DESIGN.md section 7.

A graph is built in Python from small records of functions and compiled into two jittable
functions (STYLE.md: extension through typed callables):

* ``transition(graph, node, target, ctx) -> (node, target, objects)`` — the transition policy
  ``pi^t``: the first out-edge of ``node`` (in the order the edges were given) whose condition
  holds fires; its ``effect`` may update the object beliefs (for example mark a slot
  ``REJECTED``). No edge fires: ``(node, target)`` stay.
* ``policy(graph, node, target, ctx, key) -> BehaviorOutput`` — the graph policy ``pi^g``: the
  active node's behaviour policy, chosen with ``lax.switch``.

A condition is a predicate on the belief (and the robot's own map and pose in ``ctx``), never on
elapsed time. Users add nodes, classes and edges by building their own ``Graph`` from these
records; no library code changes.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Callable, NamedTuple, Sequence

import chex
import jax
import jax.numpy as jnp

from sb2g_jax import belief as bel
from sb2g_jax.config import INSPECTED, REJECTED, TO_INSPECT, TransitionThresholds

NO_TARGET = -1


class Context(NamedTuple):
    """What edges and behaviours see at a decision (one robot)."""

    objects: bel.ObjectBelief  # the object slots
    robot_pose: chex.Array  # [4] the robot's pose estimate
    floor: chex.Array  # [] int32 the robot's floor
    floor_covered: chex.Array  # [] bool camera coverage of known free space >= threshold, or no frontier left
    behavior_done: chex.Array  # [] bool the active behaviour reports completion
    thresholds: TransitionThresholds
    extra: Any = None  # behaviour-specific data (maps, memories); opaque to the graph


class EdgeResult(NamedTuple):
    fire: chex.Array  # [] bool
    target: chex.Array  # [] int32 slot the new node works on (NO_TARGET for none)


Condition = Callable[[Context, chex.Array], EdgeResult]  # (ctx, current target) -> EdgeResult
Effect = Callable[[bel.ObjectBelief, chex.Array, chex.Array], bel.ObjectBelief]  # (objects, old, new target)


@dataclasses.dataclass(frozen=True)
class Edge:
    """A directed edge ``source -> dest`` with a trigger condition and an optional effect."""

    source: str
    dest: str
    condition: Condition
    effect: Effect | None = None


@dataclasses.dataclass(frozen=True)
class Behavior:
    """A node: a name, a policy ``pi(ctx, target, key) -> output`` and a completion test.

    ``policy``'s output type is the episode's choice (it must be the same pytree structure for every
    behaviour of a graph, since ``lax.switch`` selects among them).
    """

    name: str
    policy: Callable[[Context, chex.Array, chex.PRNGKey], Any]
    done: Callable[[Context, chex.Array], chex.Array]


@dataclasses.dataclass(frozen=True)
class Graph:
    """A compiled SB2G graph. Node 0 is the start node (geometric coverage in SB2G)."""

    behaviors: tuple[Behavior, ...]
    edges: tuple[Edge, ...]

    def __post_init__(self):
        names = [b.name for b in self.behaviors]
        if len(set(names)) != len(names):
            raise ValueError(f"Graph: behaviour names must be unique, got {names}")
        for e in self.edges:
            for end in (e.source, e.dest):
                if end not in names:
                    raise ValueError(f"Graph: edge {e.source!r} -> {e.dest!r} names an unknown behaviour {end!r}; "
                                     f"known: {names}")

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(b.name for b in self.behaviors)

    def index(self, name: str) -> int:
        try:
            return self.names.index(name)
        except ValueError:
            raise ValueError(f"Graph has no behaviour {name!r}; known: {self.names}") from None

    def out_edges(self, name: str) -> tuple[Edge, ...]:
        return tuple(e for e in self.edges if e.source == name)


def transition(graph: Graph, node: chex.Array, target: chex.Array, ctx: Context):
    """``pi^t``: returns ``(node, target, objects)`` after at most one edge fires.

    Args:
      graph: the graph.
      node: ``[]`` int32 active node index.
      target: ``[]`` int32 slot the active node works on (``NO_TARGET`` for none).
      ctx: the decision context.
    """

    def branch_for(name):
        out = graph.out_edges(name)

        def branch(operand):
            node_, target_, objects = operand
            new_node, new_target, new_objects = node_, target_, objects
            fired = jnp.zeros((), bool)
            # First edge (in order) that fires wins.
            for e in out:
                res = e.condition(ctx._replace(objects=objects), target_)
                take = res.fire & ~fired
                dest = jnp.int32(graph.index(e.dest))
                new_node = jnp.where(take, dest, new_node)
                new_target = jnp.where(take, res.target.astype(jnp.int32), new_target)
                if e.effect is not None:
                    changed = e.effect(objects, target_, res.target.astype(jnp.int32))
                    new_objects = jax.tree.map(lambda a, b: jnp.where(take, a, b), changed, new_objects)
                fired = fired | res.fire
            return new_node, new_target, new_objects

        return branch

    branches = [branch_for(b.name) for b in graph.behaviors]
    return jax.lax.switch(node, branches, (node.astype(jnp.int32), target.astype(jnp.int32), ctx.objects))


def policy(graph: Graph, node: chex.Array, target: chex.Array, ctx: Context, key: chex.PRNGKey):
    """``pi^g``: the active behaviour's policy output."""
    branches = [lambda op, b=b: b.policy(op[0], op[1], op[2]) for b in graph.behaviors]
    return jax.lax.switch(node, branches, (ctx, target, key))


def done(graph: Graph, node: chex.Array, target: chex.Array, ctx: Context) -> chex.Array:
    """The active behaviour's completion test."""
    branches = [lambda op, b=b: jnp.asarray(b.done(op[0], op[1]), bool) for b in graph.behaviors]
    return jax.lax.switch(node, branches, (ctx, target))


# ---------------------------------------------------------------------------------------------
# Belief-set conditions and effects (DESIGN section 7).


def _nearest(mask: chex.Array, ctx: Context) -> EdgeResult:
    """Among slots in ``mask``, the one with the smallest expected distance (ties by slot index)."""
    dist = jax.vmap(lambda m, c: bel.expected_distance(m, c, ctx.robot_pose))(ctx.objects.mean, ctx.objects.cov)
    dist = jnp.where(mask, dist, jnp.inf)
    best = jnp.argmin(dist).astype(jnp.int32)  # argmin returns the first minimum: ties by index
    fire = jnp.any(mask)
    return EdgeResult(fire=fire, target=jnp.where(fire, best, NO_TARGET))


def _candidates(ctx: Context) -> chex.Array:
    """Active, uninspected slots on the robot's floor."""
    o = ctx.objects
    return o.active & (o.status == TO_INSPECT) & (o.floor == ctx.floor)


def enters_search_set(label: int) -> Condition:
    """Coverage -> active search: an uninspected slot is in ``B^search-l``; target the nearest."""
    def cond(ctx: Context, target):
        del target
        sets = bel.belief_sets(ctx.objects, ctx.robot_pose, label, ctx.thresholds)
        return _nearest(_candidates(ctx) & sets.search & ~sets.behavior, ctx)
    return cond


def enters_behavior_set(label: int, *, require_floor_covered: bool = False) -> Condition:
    """Coverage -> semantic behaviour directly: an uninspected slot is already in ``B^l``.

    With ``require_floor_covered`` (stairs: a task choice too) it also waits for the floor to be covered.
    """
    def cond(ctx: Context, target):
        del target
        sets = bel.belief_sets(ctx.objects, ctx.robot_pose, label, ctx.thresholds)
        res = _nearest(_candidates(ctx) & sets.behavior, ctx)
        if require_floor_covered:
            res = res._replace(fire=res.fire & ctx.floor_covered)
        return res
    return cond


def enters_search_set_for_inspection(label: int, *, require_floor_covered: bool = False) -> Condition:
    """Coverage -> semantic behaviour without active search (the ``coverage_inspect`` baseline):
    an uninspected slot is in ``B^search-l`` and the robot goes to inspect it unconfirmed."""
    def cond(ctx: Context, target):
        del target
        sets = bel.belief_sets(ctx.objects, ctx.robot_pose, label, ctx.thresholds)
        res = _nearest(_candidates(ctx) & (sets.search | sets.behavior), ctx)
        if require_floor_covered:
            res = res._replace(fire=res.fire & ctx.floor_covered)
        return res
    return cond


def target_in_behavior_set(label: int, *, require_floor_covered: bool = False) -> Condition:
    """Active search -> semantic behaviour: the target is in ``B^l``."""
    def cond(ctx: Context, target):
        t = jnp.maximum(target, 0)
        o = ctx.objects
        inside = bel.in_behavior_set(o.mean[t], o.cov[t], o.class_probs[t], ctx.robot_pose, label, ctx.thresholds)
        fire = (target >= 0) & inside
        if require_floor_covered:
            fire = fire & ctx.floor_covered
        return EdgeResult(fire=fire, target=target)
    return cond


def target_in_reject_set(label: int) -> Condition:
    """Active search -> coverage: the target is in ``B^a`` (confidently not of class ``l``)."""
    def cond(ctx: Context, target):
        t = jnp.maximum(target, 0)
        fire = (target >= 0) & bel.in_reject_set(ctx.objects.class_probs[t], label, ctx.thresholds)
        return EdgeResult(fire=fire, target=jnp.int32(NO_TARGET))
    return cond


def target_lost(ctx: Context, target) -> EdgeResult:
    """Any node -> coverage: the target slot is no longer usable (inactive or no longer to inspect)."""
    t = jnp.maximum(target, 0)
    o = ctx.objects
    gone = (target < 0) | ~o.active[t] | (o.status[t] != TO_INSPECT)
    return EdgeResult(fire=gone, target=jnp.int32(NO_TARGET))


def behavior_done(ctx: Context, target) -> EdgeResult:
    """Semantic behaviour -> coverage: the behaviour reports completion."""
    del target
    return EdgeResult(fire=ctx.behavior_done, target=jnp.int32(NO_TARGET))


def set_status(status: int, *, which: str = "old") -> Effect:
    """Effect that sets the status of the old (or new) target slot."""
    def effect(objects: bel.ObjectBelief, old, new):
        t = old if which == "old" else new
        ok = t >= 0
        idx = jnp.maximum(t, 0)
        return objects.replace(status=objects.status.at[idx].set(jnp.where(ok, jnp.int32(status), objects.status[idx])))
    return effect


mark_rejected = set_status(REJECTED)
mark_inspected = set_status(INSPECTED)


def sequence(edges: Sequence[Edge]) -> tuple[Edge, ...]:
    """Edges in priority order (a helper to make the order explicit at call sites)."""
    return tuple(edges)


__all__ = [
    "NO_TARGET", "Context", "EdgeResult", "Edge", "Behavior", "Graph", "transition", "policy", "done",
    "enters_search_set", "enters_behavior_set", "enters_search_set_for_inspection", "target_in_behavior_set",
    "target_in_reject_set", "target_lost", "behavior_done", "set_status", "mark_rejected", "mark_inspected",
    "sequence",
]
