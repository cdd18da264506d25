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

A behaviour may own state (``Memory``): initialised by the behaviour, prepared at every decision
(its precomputed inputs, e.g. coverage's goal), reset when the graph enters its node and updated
at the end of every decision; the episode carries the states of all behaviours by name
(``init_memory``, ``prepare``, ``enter``, ``update``) and hands them to edges and behaviours in
``Context.memory`` / ``Context.inputs``.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Callable, Generic, Mapping, NamedTuple, Sequence, TypeVar

import chex
import jax
import jax.numpy as jnp

from sb2g_jax import belief as bel
from sb2g_jax.config import INSPECTED, REJECTED, TO_INSPECT, TransitionThresholds

NO_TARGET = -1

D = TypeVar("D")  # the episode's per-decision data for behaviours (e.g. ``agent.AgentView``)
S = TypeVar("S")  # a behaviour's own state


class Context(NamedTuple, Generic[D]):
    """What edges and behaviours see at a decision (one robot).

    ``extra`` is the episode's data for this decision (its type ``D`` is the episode's choice, the
    same for every behaviour: the robot's map of its floor, the method's settings, the planner's
    result); ``memory`` and ``inputs`` hold, by behaviour name, the state each behaviour with a
    ``Memory`` owns and the inputs its ``prepare`` computed at this decision.
    """

    objects: bel.ObjectBelief  # the object slots
    robot_pose: chex.Array  # [4] the robot's pose estimate
    floor: chex.Array  # [] int32 the robot's floor
    floor_covered: chex.Array  # [] bool camera coverage of known free space >= threshold, or no frontier left
    behavior_done: chex.Array  # [] bool the active behaviour reports completion
    thresholds: TransitionThresholds
    extra: D = None  # the episode's data for behaviours; opaque to the graph
    memory: Mapping[str, Any] | None = None  # behaviour name -> the state it owns
    inputs: Mapping[str, Any] | None = None  # behaviour name -> what its Memory.prepare computed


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
class Memory(Generic[S]):
    """The state a behaviour owns, and how the behaviour keeps it.

    * ``init(shape) -> S``: the initial state (``shape``: the episode's sizes, e.g.
      ``agent.MemoryShape``; fixed shapes, so the state is a pytree of arrays).
    * ``prepare(state, ctx) -> (state, inputs)``: at every decision, before the transition, whether
      the node is active or not (edges of other nodes may read the inputs); ``inputs`` land in
      ``ctx.inputs[name]``.
    * ``enter(state, ctx) -> state``: the graph has just entered this behaviour's node (a reset).
    * ``update(state, ctx, target, outcome, active) -> state``: at the end of every decision;
      ``outcome`` is the episode's record of what the decision did (e.g. ``agent.Outcome``),
      ``active`` (``[]`` bool) whether this node was the one that acted.
    Any hook may be ``None`` (no change).
    """

    init: Callable[[Any], S]
    prepare: Callable[[S, Context], tuple[S, Any]] | None = None
    enter: Callable[[S, Context], S] | None = None
    update: Callable[[S, Context, chex.Array, Any, chex.Array], S] | None = None


@dataclasses.dataclass(frozen=True)
class Behavior:
    """A node: a name, a policy ``pi(ctx, target, key) -> output`` and a completion test.

    ``policy``'s output type is the episode's choice (it must be the same pytree structure for every
    behaviour of a graph, since ``lax.switch`` selects among them).

    Optional: ``label``, the object class the behaviour works on (``-1``: none; a target it gives up
    is rejected as that class); ``inspects``, the class whose object the behaviour reads when it
    completes (``-1``: it reads nothing; the referee scores the reading); ``memory``, the state it
    owns (``Memory``); ``wants_plan(ctx, target) -> [] bool``, whether it asks the episode's planner
    (branch and bound on the target's belief) for a plan at this decision, which the planner makes
    only for the robots that ask (``batching.where_needed``).
    """

    name: str
    policy: Callable[[Context, chex.Array, chex.PRNGKey], Any]
    done: Callable[[Context, chex.Array], chex.Array]
    label: int = -1
    inspects: int = -1
    memory: Memory | None = None
    wants_plan: Callable[[Context, chex.Array], chex.Array] | None = None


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

    @property
    def labels(self) -> tuple[int, ...]:
        """Each node's ``Behavior.label``, in node order."""
        return tuple(b.label for b in self.behaviors)

    @property
    def inspected_labels(self) -> tuple[int, ...]:
        """Each node's ``Behavior.inspects``, in node order."""
        return tuple(b.inspects for b in self.behaviors)


def transition(graph: Graph, node: chex.Array, target: chex.Array, ctx: Context):
    """``pi^t``: returns ``(node, target, objects)`` after at most one edge fires.

    Args:
      graph: the graph.
      node: ``[]`` int32 active node index.
      target: ``[]`` int32 slot the active node works on (``NO_TARGET`` for none).
      ctx: the decision context.

    One pass over all edges in order, each masked by ``node == source``: the first firing out-edge
    of the active node wins. Not a ``lax.switch`` over per-node branches: under ``vmap`` on an
    H100 (jax 0.11.2, XLA GPU) that form took the right edge out of the last node
    (``climb_stairs``) but kept the old target for its later edges (``search_fe`` searched the
    staircase), a miscompile that a debug callback in the function made disappear; this pass
    gives the same result on every backend (under ``vmap`` the switch evaluated every branch too).
    """
    node, target = node.astype(jnp.int32), target.astype(jnp.int32)
    new_node, new_target, objects = node, target, ctx.objects
    fired = jnp.zeros((), bool)
    for e in graph.edges:
        active = node == graph.index(e.source)
        res = e.condition(ctx, target)
        take = res.fire & active & ~fired
        new_node = jnp.where(take, jnp.int32(graph.index(e.dest)), new_node)
        new_target = jnp.where(take, res.target.astype(jnp.int32), new_target)
        if e.effect is not None:
            changed = e.effect(ctx.objects, target, res.target.astype(jnp.int32))
            objects = jax.tree.map(lambda a, b: jnp.where(take, a, b), changed, objects)
        fired = fired | take
    return new_node, new_target, objects


def policy(graph: Graph, node: chex.Array, target: chex.Array, ctx: Context, key: chex.PRNGKey):
    """``pi^g``: the active behaviour's policy output."""
    branches = [lambda op, b=b: b.policy(op[0], op[1], op[2]) for b in graph.behaviors]
    return jax.lax.switch(node, branches, (ctx, target, key))


def done(graph: Graph, node: chex.Array, target: chex.Array, ctx: Context) -> chex.Array:
    """The active behaviour's completion test."""
    branches = [lambda op, b=b: jnp.asarray(b.done(op[0], op[1]), bool) for b in graph.behaviors]
    return jax.lax.switch(node, branches, (ctx, target))


def wants_plan(graph: Graph, node: chex.Array, target: chex.Array, ctx: Context) -> chex.Array:
    """``[]`` bool: the active behaviour asks for a plan (``Behavior.wants_plan``; ``False`` without one)."""
    def branch(b):
        if b.wants_plan is None:
            return lambda op: jnp.zeros((), bool)
        return lambda op: jnp.asarray(b.wants_plan(op[0], op[1]), bool)
    return jax.lax.switch(node, [branch(b) for b in graph.behaviors], (ctx, target))


# ---------------------------------------------------------------------------------------------
# Behaviour memories (the states behaviours own).


def _with_memory(graph: Graph):
    return [(i, b) for i, b in enumerate(graph.behaviors) if b.memory is not None]


def init_memory(graph: Graph, shape) -> dict[str, Any]:
    """Every behaviour's initial state, by name (behaviours without a ``Memory`` have none)."""
    return {b.name: b.memory.init(shape) for _, b in _with_memory(graph)}


def prepare(graph: Graph, memory: Mapping[str, Any], ctx: Context) -> tuple[dict[str, Any], dict[str, Any]]:
    """``Memory.prepare`` of every behaviour: ``(memory, inputs)`` by name."""
    memory, inputs = dict(memory), {}
    for _, b in _with_memory(graph):
        if b.memory.prepare is not None:
            memory[b.name], inputs[b.name] = b.memory.prepare(memory[b.name], ctx)
    return memory, inputs


def enter(graph: Graph, memory: Mapping[str, Any], old_node, new_node, ctx: Context) -> dict[str, Any]:
    """``Memory.enter`` of the node the transition entered (``new_node != old_node``), the rest unchanged."""
    memory = dict(memory)
    for i, b in _with_memory(graph):
        if b.memory.enter is not None:
            entered = (new_node == i) & (old_node != i)
            new = b.memory.enter(memory[b.name], ctx)
            memory[b.name] = jax.tree.map(lambda a, c: jnp.where(entered, a, c), new, memory[b.name])
    return memory


def update(graph: Graph, memory: Mapping[str, Any], node, target, ctx: Context, outcome) -> dict[str, Any]:
    """``Memory.update`` of every behaviour at the end of a decision (``active``: ``node`` is its own)."""
    memory = dict(memory)
    for i, b in _with_memory(graph):
        if b.memory.update is not None:
            memory[b.name] = b.memory.update(memory[b.name], ctx, target, outcome, node == i)
    return memory


# ---------------------------------------------------------------------------------------------
# Edge combinators: conditions built from conditions.


def also(cond: Condition, pred: Callable[[Context], chex.Array]) -> Condition:
    """``cond`` that fires only where ``pred(ctx)`` (a ``[]`` bool) holds too."""
    def wrapped(ctx: Context, target):
        res = cond(ctx, target)
        return res._replace(fire=res.fire & pred(ctx))
    return wrapped


def when_floor_covered(cond: Condition) -> Condition:
    """``cond`` that fires only once the robot's floor counts as covered (``Context.floor_covered``)."""
    return also(cond, lambda ctx: ctx.floor_covered)


def restrict_slots(cond: Condition, keep: Callable[[Context], chex.Array]) -> Condition:
    """``cond`` evaluated on the slots where ``keep(ctx)`` (``[N]`` bool) holds only (the rest inactive)."""
    def wrapped(ctx: Context, target):
        o = ctx.objects
        return cond(ctx._replace(objects=o.replace(active=o.active & keep(ctx))), target)
    return wrapped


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
    "NO_TARGET", "Context", "EdgeResult", "Edge", "Memory", "Behavior", "Graph", "transition", "policy", "done",
    "wants_plan", "init_memory", "prepare", "enter", "update", "also", "when_floor_covered", "restrict_slots",
    "enters_search_set", "enters_behavior_set", "enters_search_set_for_inspection", "target_in_behavior_set",
    "target_in_reject_set", "target_lost", "behavior_done", "set_status", "mark_rejected", "mark_inspected",
    "sequence",
]
