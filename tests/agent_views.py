"""Shared builders for the graph, behaviour and agent tests: an ``AgentView`` on an open grid, a
one-slot belief and a transition ``Context``; the SB2G graph and its jitted transition (one
compilation shared by the test modules that import it)."""

import jax
import jax.numpy as jnp

from sb2g_jax import behaviors as beh
from sb2g_jax import belief as bel
from sb2g_jax import episode as ep
from sb2g_jax import graph as gr
from sb2g_jax.config import TransitionThresholds
from sb2g_jax.grid import empty_grid

GRAPH = ep.build_graph()
IDX = {n: i for i, n in enumerate(ep.NODES)}
TH = TransitionThresholds.default()
H, W = 16, 16


def view(**kw):
    """An ``AgentView`` on an open 16 x 16 grid (flags: sb2g's unless given)."""
    grid = empty_grid(H, W, resolution=0.5, origin=(-4.0, -4.0))
    base = dict(grid=grid, passable=jnp.ones((H, W), bool), known_passable=jnp.ones((H, W), bool),
                path_passable=jnp.ones((H, W), bool), fmap=None, cell0=jnp.zeros(2, jnp.int32),
                cell=jnp.zeros(2, jnp.int32), floor_z=jnp.float32(0.0), climbing=jnp.zeros((), bool),
                goal_reachable=jnp.ones((), bool), flags=ep.method_flags("sb2g"),
                plan=beh.SearchPlan(velocity=jnp.zeros(3), feasible=jnp.ones((), bool), gain=jnp.ones(())))
    base.update(kw)
    return beh.AgentView(**base)


def one_slot(p_fe, std=0.2, mean=(1.0, 0.0, 0.5)):
    o = bel.init_objects(4)
    probs = jnp.array([p_fe, 0.0, 0.0, 1.0 - p_fe])
    return o.replace(active=o.active.at[0].set(True), mean=o.mean.at[0].set(jnp.array(mean)),
                     cov=o.cov.at[0].set(std ** 2 * jnp.eye(3)), class_probs=o.class_probs.at[0].set(probs))


def context(objects, flags="sb2g", covered=False, done=False, data=None):
    return gr.Context(objects=objects, robot_pose=jnp.zeros(4), floor=jnp.int32(0),
                      floor_covered=jnp.asarray(covered), behavior_done=jnp.asarray(done), thresholds=TH,
                      extra=(view() if data is None else data)._replace(flags=ep.method_flags(flags)))


TRANSITION = jax.jit(lambda node, target, ctx: gr.transition(GRAPH, node, target, ctx))
