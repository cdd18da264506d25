"""The simulator's MJX models of a world: two MJCF templates (the physics model with the robot and
its nearest wall boxes, the sensing model with every wall box), filled from ``world.wall_boxes``
(traced arrays) by writing the models' geom positions and sizes, so one compiled step serves every
world of a padded size class (``sim``'s docstring, "Models").
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import chex
import jax
import jax.numpy as jnp
import mujoco

from sb2g_jax.floors import floor_index
from sb2g_jax.sim_config import PARK_DEPTH, SimConfig, mjx


class _Template(NamedTuple):
    model: mjx.Model
    num_boxes: int


def _box_geoms(num_boxes: int) -> str:
    return "\n".join(
        f'    <geom name="wall{i}" type="box" pos="0 0 {PARK_DEPTH - 10.0 * i}" size="0.1 0.1 0.1" material="wall"/>'
        for i in range(num_boxes))


def _contact_mjcf(config: SimConfig) -> str:
    """The physics model: the robot and ``contact_boxes`` wall boxes (the nearest ones, set every step)."""
    r = config.robot_radius
    return f"""<mujoco model="sb2g_robot">
  <option timestep="{config.physics_dt}" gravity="0 0 0" integrator="implicitfast"
          iterations="{config.solver_iterations}" ls_iterations="{config.solver_ls_iterations}"/>
  <asset><material name="wall" rgba="0.7 0.7 0.7 1"/></asset>
  <worldbody>
{_box_geoms(config.contact_boxes)}
    <body name="robot" pos="0 0 {r}">
      <joint name="x" type="slide" axis="1 0 0" damping="0"/>
      <joint name="y" type="slide" axis="0 1 0" damping="0"/>
      <joint name="z" type="slide" axis="0 0 1" damping="0"/>
      <joint name="yaw" type="hinge" axis="0 0 1" damping="0"/>
      <geom name="robot" type="sphere" size="{r}" mass="32" material="wall"/>
    </body>
  </worldbody>
</mujoco>"""


def _ray_mjcf(num_boxes: int) -> str:
    """The sensing model: every wall box of the world, no robot (rays start at the robot)."""
    return f"""<mujoco model="sb2g_walls">
  <asset><material name="wall" rgba="0.7 0.7 0.7 1"/></asset>
  <worldbody>
{_box_geoms(num_boxes)}
  </worldbody>
</mujoco>"""


def _device():
    # MJX's default device is jax.devices()[0], which in a multi-process job is process 0's: the
    # constants of another process's programs must live on its own devices (the same one otherwise).
    return jax.local_devices()[0]


def _put(xml: str, num_boxes: int) -> _Template:
    mjm = mujoco.MjModel.from_xml_string(xml)
    # Templates are cached across traces, so their arrays must be concrete even when the first
    # call happens inside jit.
    with jax.ensure_compile_time_eval():
        model = mjx.put_model(mjm, device=_device())
    return _Template(model=model, num_boxes=num_boxes)


@functools.lru_cache(maxsize=16)
def _contact_template(config: SimConfig) -> _Template:
    return _put(_contact_mjcf(config), config.contact_boxes)


@functools.lru_cache(maxsize=16)
def _ray_template(num_boxes: int) -> _Template:
    return _put(_ray_mjcf(num_boxes), num_boxes)


def mjcf(world, config: SimConfig = SimConfig()) -> tuple[str, str]:
    """The MJCF texts ``(physics, sensing)`` of a world's size class (boxes are placed at run time)."""
    return _contact_mjcf(config), _ray_mjcf(_num_boxes(world))


def _num_boxes(world) -> int:
    f, nb = world.wall_boxes.shape[-3], world.wall_boxes.shape[-2]
    return int(f * nb)


def _box_arrays(world, config: SimConfig):
    """Centres ``[F*NB, 3]``, half sizes ``[F*NB, 3]``, mask and floor of every wall box."""
    boxes = world.wall_boxes.reshape(-1, 4)  # (x0, y0, x1, y1)
    mask = world.wall_mask.reshape(-1)
    num_floors = world.wall_boxes.shape[-3]
    floor_of_box = jnp.repeat(jnp.arange(num_floors), world.wall_boxes.shape[-2])
    half_h = 0.5 * config.wall_height
    centre = jnp.stack([0.5 * (boxes[:, 0] + boxes[:, 2]), 0.5 * (boxes[:, 1] + boxes[:, 3]),
                        floor_of_box * world.floor_height + half_h], -1)
    half = jnp.stack([0.5 * jnp.abs(boxes[:, 2] - boxes[:, 0]), 0.5 * jnp.abs(boxes[:, 3] - boxes[:, 1]),
                      jnp.full(boxes.shape[0], half_h)], -1)
    return centre, jnp.maximum(half, 1e-3), mask, floor_of_box


def _place(m: mjx.Model, n: int, centre, half, mask) -> mjx.Model:
    parked = jnp.stack([jnp.zeros(n), jnp.zeros(n), PARK_DEPTH - 10.0 * jnp.arange(n)], -1)
    pos = jnp.where(mask[:, None], centre, parked)
    size = jnp.where(mask[:, None], half, 0.1)
    geom_pos = m.geom_pos.at[:n].set(pos.astype(m.geom_pos.dtype))
    geom_size = m.geom_size.at[:n].set(size.astype(m.geom_size.dtype))
    geom_rbound = m.geom_rbound.at[:n].set(jnp.linalg.norm(size, axis=-1).astype(m.geom_rbound.dtype))
    return m.replace(geom_pos=geom_pos, geom_size=geom_size, geom_rbound=geom_rbound)


def world_model(world, config: SimConfig = SimConfig()) -> mjx.Model:
    """The sensing model of one world: every wall box, placed (``world`` may be traced)."""
    centre, half, mask, _ = _box_arrays(world, config)
    return _place(_ray_template(_num_boxes(world)).model, _num_boxes(world), centre, half, mask)


def _ray_data(m: mjx.Model) -> mjx.Data:
    """Data for ray casts against the static boxes (positions are the model's, orientations identity)."""
    d = mjx.make_data(m, device=_device())
    n = m.geom_pos.shape[0]
    return d.replace(geom_xpos=m.geom_pos, geom_xmat=jnp.broadcast_to(jnp.eye(3, dtype=m.geom_pos.dtype), (n, 3, 3)))


def contact_model(world, pose: chex.Array, config: SimConfig = SimConfig()) -> mjx.Model:
    """The physics model around ``pose``: the ``contact_boxes`` wall boxes of its floor nearest to it.

    A narrow phase against every box of a building is what makes a naive MJX model slow; the
    robot moves at most ``max_forward_speed * control_dt`` per control step, so boxes beyond the
    ``contact_boxes``-th nearest (exact planar point-to-rectangle distance) cannot be touched
    within it unless that many boxes crowd within the robot's reach (``contact_boxes`` default 8;
    the simulator tests check walls hold).
    """
    centre, half, mask, floor_of_box = _box_arrays(world, config)
    floor = floor_index(pose[2], world.floor_height)
    dx = jnp.maximum(jnp.abs(pose[0] - centre[:, 0]) - half[:, 0], 0.0)
    dy = jnp.maximum(jnp.abs(pose[1] - centre[:, 1]) - half[:, 1], 0.0)
    dist = jnp.where(mask & (floor_of_box == floor), jnp.hypot(dx, dy), jnp.inf)
    k = config.contact_boxes
    neg, idx = jax.lax.top_k(-dist, k)
    near = jnp.isfinite(neg)
    return _place(_contact_template(config).model, k, centre[idx], half[idx], near)
