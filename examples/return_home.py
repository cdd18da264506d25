"""Your own behaviour, edge and method, without editing sb2g_jax: "return to the start when done".

SB2G's robot stands where it finished; this method adds a behaviour ``return_home`` (walk back to
where the episode started) and an edge from coverage to it that fires when nothing is left to do:
no coverage target on the floor and no slot of an object of interest waiting (uninspected, in
``B^search``) on it. It is registered as the method ``sb2g_home`` (SB2G's flags, this graph).

Run a two-episode study of it (20 s episodes; about 5 minutes on a 2-core CPU, most of it the
compile)::

    python examples/return_home.py runs/home
    # or, through the command line (this folder on the import path):
    PYTHONPATH=examples sb2g study --import return_home --methods sb2g_home,sb2g --episodes 2 \\
        --duration 20 --out runs/home
"""

from __future__ import annotations

import sys
from typing import NamedTuple

import jax.numpy as jnp

from sb2g_jax import behaviors as beh
from sb2g_jax import belief as bel
from sb2g_jax import graph as gr
from sb2g_jax import methods, sb2g_graph
from sb2g_jax.config import DOOR, FIRE_EXTINGUISHER, STAIRS, TO_INSPECT
from sb2g_jax.grid import world_to_cell

NAME = "return_home"
HOME_RADIUS = 1.0  # m: the robot is home this close to where it started


class Home(NamedTuple):
    """The behaviour's own state: where the episode started (recorded at the first decision)."""

    xy: jnp.ndarray  # [2] start position in the robot's odometry frame
    known: jnp.ndarray  # [] bool


def _prepare(home: Home, ctx: gr.Context) -> tuple[Home, None]:
    home = Home(xy=jnp.where(home.known, home.xy, ctx.robot_pose[:2]), known=jnp.ones((), bool))
    return home, None


def _away(ctx: gr.Context) -> jnp.ndarray:
    return jnp.linalg.norm(ctx.robot_pose[:2] - ctx.memory[NAME].xy) > HOME_RADIUS


def policy(ctx: gr.Context[beh.AgentView], target, key) -> beh.Plan:
    """Walk to the start cell on the robot's own map."""
    del target, key
    grid = ctx.extra.grid
    cell = world_to_cell(grid, ctx.memory[NAME].xy)
    h, w = grid.data.shape
    goal = jnp.zeros((h, w), bool).at[jnp.clip(cell[0], 0, h - 1), jnp.clip(cell[1], 0, w - 1)].set(True)
    return beh.plan_of((h, w), beh.NAVIGATE, goal=goal)


RETURN_HOME = gr.Behavior(name=NAME, policy=policy, done=lambda ctx, target: ~_away(ctx),
                          memory=gr.Memory(init=lambda shape: Home(xy=jnp.zeros(2), known=jnp.zeros((), bool)),
                                           prepare=_prepare))


def nothing_left(ctx: gr.Context, target) -> gr.EdgeResult:
    """Coverage -> return_home: no coverage target left on the floor and no object waiting on it."""
    del target
    o = ctx.objects
    waiting = jnp.zeros((), bool)
    for label in (FIRE_EXTINGUISHER, DOOR, STAIRS):
        sets = bel.belief_sets(o, ctx.robot_pose, label, ctx.thresholds)
        waiting = waiting | jnp.any(o.active & (o.status == TO_INSPECT) & (o.floor == ctx.floor) & sets.search)
    fire = ~ctx.inputs["coverage"].has_target & ~waiting & _away(ctx)
    return gr.EdgeResult(fire=fire, target=jnp.int32(gr.NO_TARGET))


def home_graph(config) -> gr.Graph:
    """The SB2G graph plus the behaviour and its edges (lowest priority: every other edge comes first)."""
    g = sb2g_graph.build_graph(config)
    return gr.Graph(behaviors=g.behaviors + (RETURN_HOME,),
                    edges=g.edges + (gr.Edge("coverage", NAME, nothing_left),
                                     gr.Edge(NAME, "coverage", gr.behavior_done)))


SB2G_HOME = methods.register(methods.Method(name="sb2g_home", flags=methods.get("sb2g").flags, graph=home_graph),
                             overwrite=True)


if __name__ == "__main__":
    from sb2g_jax import study

    out = sys.argv[1] if len(sys.argv) > 1 else "runs/home"
    spec = study.StudySpec(methods=("sb2g_home",), episodes=2, duration=20.0, batch_size=2)
    summary = study.run_study(spec, out)
    print(summary["sb2g_home"] if "sb2g_home" in summary else summary)
