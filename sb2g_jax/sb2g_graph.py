"""The SB2G graph (paper section IV-D, DESIGN section 7): every method's nodes and edges in one graph.

One graph holds every edge, and the traced ``episode.MethodFlags`` switch edges on or off (the
``_gated`` edges read ``Context.extra.flags``), so the four methods compile once:

* ``sb2g``: coverage -> active search when a slot enters ``B^search-l``; search -> semantic
  behaviour in ``B^l``, -> coverage (``REJECTED``) in ``B^a``; coverage -> semantic behaviour
  directly when a slot is already in ``B^l``.
* ``coverage``: coverage only (the episode scores ``B^l`` passes as inspections), and like every
  method it takes a certain staircase once its floor is covered (``MethodFlags.traverse``): the
  other floor is space to cover too.
* ``coverage_inspect``: coverage + semantic behaviours without active search: coverage switches
  to the class's semantic behaviour when a slot is in ``B^l``, and climbs a staircase once it is
  certain and the floor is covered.
* ``oracle``: as ``coverage_inspect``, but it goes to inspect each object it knows of
  (``B^search-l`` holds for all of them from the start).

Stairs are a task choice as well as a belief condition: the robot searches for and traverses a
staircase only once its floor is covered (``Context.floor_covered``, the stair traversal rule), and
until the climb starts a slot of the floor entering ``B^l`` (or, with active search,
``B^search-l``) takes precedence, as it would over coverage. Two stair edges bound what the
traversal rule alone leaves open: a floor with nothing left to cover takes a staircase it
traversed before back to a floor the robot left with coverage targets (the transfer), and a climb
whose viewpoint never gives the precision the approach needs gives the staircase up after
``BehaviorParams.stair_wait`` decisions there. A user's own graph is built the same
way from ``graph`` records and this module's behaviours (see the README's "Your own behaviour").
"""

from __future__ import annotations

import chex
import jax
import jax.numpy as jnp

from sb2g_jax import behaviors as beh
from sb2g_jax import belief as bel
from sb2g_jax import coverage as cov
from sb2g_jax import graph as gr
from sb2g_jax.config import DOOR, FIRE_EXTINGUISHER, INSPECTED, STAIRS, TO_INSPECT

NODES = ("coverage", "search_fe", "search_door", "search_stairs", "inspect_fe", "inspect_door", "climb_stairs")
_SEARCH_NODE = {FIRE_EXTINGUISHER: "search_fe", DOOR: "search_door", STAIRS: "search_stairs"}
_SEMANTIC_NODE = {FIRE_EXTINGUISHER: "inspect_fe", DOOR: "inspect_door", STAIRS: "climb_stairs"}


def _gated(cond, *flags):
    """``cond`` switched by the method flags ``flags`` (fields of ``MethodFlags``), all of them on."""
    for flag in flags:
        cond = gr.also(cond, lambda ctx, flag=flag: getattr(ctx.extra.flags, flag))
    return cond


def _not_climbing(cond):
    return gr.also(cond, lambda ctx: ~ctx.extra.climbing)


def _confirmed_excluded(cond, label):
    """``enters_search_set`` restricted to slots whose class is not yet confirmed (p, s of B^l)."""
    def keep(ctx):
        return ~bel.certain(ctx.objects, label, ctx.thresholds)
    return gr.restrict_slots(cond, keep)


def _at_floor_level(ctx, tol) -> chex.Array:
    """``[N]`` bool: slots that may be at the robot's floor height, where a staircase starts: believed
    within ``tol`` m of it, widened by two standard deviations of the believed height (a staircase
    seen once from afar is not given up for a poor height)."""
    o = ctx.objects
    return jnp.abs(o.mean[:, 2] - ctx.extra.floor_z) <= tol + 2.0 * jnp.sqrt(jnp.maximum(o.cov[:, 2, 2], 0.0))


def _level_only(cond, tol):
    """``cond`` on the slots at floor level only (stair edges: a 'staircase' 1 m up is a door or an
    extinguisher taken for one, and a climb there fails)."""
    return gr.restrict_slots(cond, lambda ctx: _at_floor_level(ctx, tol))


def _target_off_floor_level(tol):
    """Stair search or climb -> coverage (``REJECTED``): the target's believed height is off the floor's."""
    def cond(ctx, target):
        t = jnp.maximum(target, 0)
        fire = (target >= 0) & ~_at_floor_level(ctx, tol)[t] & ~ctx.extra.climbing
        return gr.EdgeResult(fire=fire, target=jnp.int32(gr.NO_TARGET))
    return cond


def _stairs_confirmed(ctx, target):
    """A stair slot whose class and position are certain (B^STAIRS less the distance condition)."""
    del target
    o = ctx.objects
    th = ctx.thresholds
    ok = o.active & (o.status == 0) & (o.floor == ctx.floor) & bel.certain(o, STAIRS, th)
    dist = jax.vmap(lambda m, c: bel.expected_distance(m, c, ctx.robot_pose))(o.mean, o.cov)
    best = jnp.argmin(jnp.where(ok, dist, jnp.inf)).astype(jnp.int32)
    return gr.EdgeResult(fire=jnp.any(ok), target=jnp.where(jnp.any(ok), best, gr.NO_TARGET))


def _transfer(tol):
    """Coverage -> climb a staircase taken before (a transfer): this floor has no coverage target
    left, another floor still had one when the robot last stood there, and a staircase end of
    this floor at floor level was traversed (``INSPECTED``, class certain): the nearest one.

    Without it a robot that had taken both staircases stood on a covered floor for the rest of
    the episode while the floor it had left early held objects it never saw. Each transfer
    starts from a floor that has just closed (no target), so with two floors it cannot repeat
    unless the floor it leads to reopens."""
    def cond(ctx, target):
        del target
        o, th = ctx.objects, ctx.thresholds
        mem, inputs = _owned(ctx.memory, cov.NAME), _owned(ctx.inputs, cov.NAME)
        if mem is None or inputs is None:
            return gr.EdgeResult(fire=jnp.zeros((), bool), target=jnp.int32(gr.NO_TARGET))
        elsewhere = cov.open_elsewhere(mem.open_floors, ctx.floor)
        ok = (o.active & (o.status == INSPECTED) & (o.floor == ctx.floor) & (o.class_probs[:, STAIRS] > th.behavior_prob)
              & _at_floor_level(ctx, tol))
        fire = ~inputs.has_target & elsewhere & jnp.any(ok) & ~ctx.extra.climbing
        dist = jax.vmap(lambda m, c: bel.expected_distance(m, c, ctx.robot_pose))(o.mean, o.cov)
        best = jnp.argmin(jnp.where(ok, dist, jnp.inf)).astype(jnp.int32)
        return gr.EdgeResult(fire=fire, target=jnp.where(fire, best, gr.NO_TARGET))
    return cond


def _goal_unreachable(ctx, target):
    """Search gives up (``REJECTED``) when no path through the known and unknown space leads to the
    target's stand-off: the object cannot be observed from anywhere the robot can go."""
    return gr.EdgeResult(fire=~ctx.extra.goal_reachable, target=jnp.int32(gr.NO_TARGET))


def _stair_wait_over(wait):
    """Climb -> coverage (``REJECTED``): the robot held at the staircase's viewpoint for ``wait``
    decisions without its stair precision improving (``behaviors.stair_climbing``'s memory)."""
    def cond(ctx, target):
        del target
        mem = _owned(ctx.memory, "climb_stairs")
        fire = jnp.zeros((), bool) if mem is None else (mem.wait >= wait) & ~ctx.extra.climbing
        return gr.EdgeResult(fire=fire, target=jnp.int32(gr.NO_TARGET))
    return cond


def _owned(store, name):
    """``store[name]`` (a behaviour's memory or inputs), or ``None`` in a context built without them
    (a hand-built ``Context``): the edges that read them then cannot fire."""
    return None if store is None else store.get(name)


def build_graph(config=None) -> gr.Graph:
    """The graph shared by all methods (edges gated by ``MethodFlags``; first firing edge wins).

    ``config``: the ``EpisodeConfig`` whose ``behavior`` settings and coverage fields the behaviours
    use (default ``EpisodeConfig()``).
    """
    if config is None:
        from sb2g_jax.episode import EpisodeConfig  # the default only; episode imports this module
        config = EpisodeConfig()
    params = config.behavior
    behaviors = (cov.coverage(config), beh.active_search(FIRE_EXTINGUISHER, params), beh.active_search(DOOR, params),
                 beh.active_search(STAIRS, params), beh.inspection(FIRE_EXTINGUISHER, params),
                 beh.inspection(DOOR, params), beh.stair_climbing(params))
    edges = []
    for label in (FIRE_EXTINGUISHER, DOOR):
        edges.append(gr.Edge("coverage", _SEMANTIC_NODE[label], _gated(gr.enters_behavior_set(label), "inspect")))
    for label in (FIRE_EXTINGUISHER, DOOR):
        edges.append(gr.Edge("coverage", _SEMANTIC_NODE[label],
                             _gated(gr.enters_search_set_for_inspection(label), "unconfirmed")))
    # Stairs last: climb once the floor is covered and the staircase is certain (the behaviour walks
    # there); the edges above come first, so every object of this floor is dealt with before leaving it.
    tol = params.stair_height_tol
    edges.append(gr.Edge("coverage", "climb_stairs", _gated(gr.when_floor_covered(_level_only(_stairs_confirmed, tol)), "traverse")))
    edges.append(gr.Edge("coverage", "climb_stairs", _gated(
        gr.enters_search_set_for_inspection(STAIRS, require_floor_covered=True), "unconfirmed", "traverse")))
    for label in (FIRE_EXTINGUISHER, DOOR):
        # A slot in B^search-l (confirmed or not): the search behaviour refines it or, once its class
        # and position are certain, walks to the stand-off until B^l holds.
        edges.append(gr.Edge("coverage", _SEARCH_NODE[label], _gated(gr.enters_search_set(label), "search")))
    edges.append(gr.Edge("coverage", "search_stairs", _gated(gr.when_floor_covered(
        _level_only(_confirmed_excluded(gr.enters_search_set(STAIRS), STAIRS), tol)), "search", "traverse")))
    # Last: nothing left here, another floor left early: back by a staircase taken before.
    # The end becomes a traversal to do again (TO_INSPECT), so the climb's rules apply to it as to
    # any staircase: done -> INSPECTED, a goal it cannot reach or a wait too long -> REJECTED.
    edges.append(gr.Edge("coverage", "climb_stairs", _gated(_transfer(tol), "traverse"),
                         effect=gr.set_status(TO_INSPECT, which="new")))
    for label in (FIRE_EXTINGUISHER, DOOR, STAIRS):
        node = _SEARCH_NODE[label]
        edges.append(gr.Edge(node, "coverage", gr.target_lost))
        if label == STAIRS:
            edges.append(gr.Edge(node, "coverage", _target_off_floor_level(tol), effect=gr.mark_rejected))
        edges.append(gr.Edge(node, _SEMANTIC_NODE[label],
                             gr.target_in_behavior_set(label, require_floor_covered=label == STAIRS)))
        edges.append(gr.Edge(node, "coverage", gr.target_in_reject_set(label), effect=gr.mark_rejected))
        edges.append(gr.Edge(node, "coverage", _goal_unreachable, effect=gr.mark_rejected))
    for label in (FIRE_EXTINGUISHER, DOOR, STAIRS):
        node = _SEMANTIC_NODE[label]
        if label == STAIRS:
            # A traversal that ended is done before anything else: on the new floor the staircase's
            # far end lies a floor away and the off-level edge below would reject it, after which
            # reopen_rejected would give it back on the robot's return and the robot climb it again.
            edges.append(gr.Edge(node, "coverage", gr.behavior_done, effect=gr.mark_inspected))
        edges.append(gr.Edge(node, "coverage", gr.target_lost))
        if label == STAIRS:
            edges.append(gr.Edge(node, "coverage", _target_off_floor_level(tol), effect=gr.mark_rejected))
        # What the robot sees on the way may show the target is no such object (B^a): give it up.
        edges.append(gr.Edge(node, "coverage", gr.target_in_reject_set(label), effect=gr.mark_rejected))
        # No path to the stand-off (or the staircase's viewpoint): give the target up.
        edges.append(gr.Edge(node, "coverage", _goal_unreachable, effect=gr.mark_rejected))
        if label == STAIRS:
            # A viewpoint from which the climb's precision never comes: give the staircase up.
            edges.append(gr.Edge(node, "coverage", _stair_wait_over(params.stair_wait), effect=gr.mark_rejected))
        edges.append(gr.Edge(node, "coverage", gr.behavior_done, effect=gr.mark_inspected))
    # On the way to a staircase (before the climb starts; after the edges above, so that an arrival
    # is marked done first) the floor's objects still come first: a slot that enters B^l or
    # B^search-l interrupts the stair behaviour as it would coverage (without this, an
    # extinguisher confirmed while the robot walked to the stairs was left behind).
    for label in (FIRE_EXTINGUISHER, DOOR):
        edges.append(gr.Edge("climb_stairs", _SEMANTIC_NODE[label],
                             _not_climbing(_gated(gr.enters_behavior_set(label), "inspect"))))
        edges.append(gr.Edge("climb_stairs", _SEARCH_NODE[label],
                             _not_climbing(_gated(gr.enters_search_set(label), "search"))))
    return gr.Graph(behaviors=behaviors, edges=tuple(edges))


__all__ = ["NODES", "build_graph"]
