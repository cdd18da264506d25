"""Detection logs from the simulator (``sb2g collect``), in the format ``calibrate`` reads.

The robot drives random piecewise-constant velocity commands through a world in the MJX simulator
(walls hold it). At every sensing frame, every object (extinguishers, doors, stairs and
distractors) on the robot's floor becomes a candidate row; ``in_fov`` is the simulator's
visibility: inside a camera cone and range at the true pose, and line of sight through the true
floor plan (``grid.line_of_sight``, DESIGN section 4). The detection columns are drawn from the
observation model for the given sensor parameters (``calibrate.sample_log``), so a log made with
``--sensor TRUE.json`` is a sample of exactly the model the fit estimates. Only in-view rows are
written (a camera logs what it could see).
"""

from __future__ import annotations

import time

import jax
import jax.numpy as jnp
import numpy as np

from sb2g_jax import calibrate as cal
from sb2g_jax import grid as gridlib
from sb2g_jax import observation as obs
from sb2g_jax import sim
from sb2g_jax.config import SensorParams

_COMMAND_PERIOD = 10  # control steps a random velocity command is held (1 s)
_DRIVE_STEPS = 40  # sensing frames per drive
_DRIVES = 50  # drives run in parallel (vmap) per chunk


def _drive(world, start, key, config: sim.SimConfig):
    """One drive of ``_DRIVE_STEPS`` frames from ``start`` under random velocity commands; true poses ``[T, 4]``."""
    k_reset, k_cmd = jax.random.split(key)
    n_cmd = -(-_DRIVE_STEPS // _COMMAND_PERIOD)
    lo = jnp.array([0.0, -0.5, -1.0])
    hi = jnp.array([1.0, 0.5, 1.0])
    cmds = lo + jax.random.uniform(k_cmd, (n_cmd, 3)) * (hi - lo)
    controls = jnp.repeat(cmds, _COMMAND_PERIOD, axis=0)[:_DRIVE_STEPS]
    w = world.replace(start_pose=start)
    _, sensor = sim.rollout(w, sim.reset(w, k_reset, config=config), controls, config=config)
    return sensor.true_pose


def _random_starts(world, rng: np.random.Generator, n: int) -> np.ndarray:
    """``n`` start poses in reachable cells of every floor (uniform over cells), random headings."""
    from sb2g_jax import world as worldlib

    reach, _ = worldlib.reachability(world)
    cells = np.argwhere(reach)  # (floor, row, col)
    pick = cells[rng.integers(0, len(cells), n)]
    res, origin = float(world.resolution), np.asarray(world.origin)
    xy = origin + (pick[:, [2, 1]] + 0.5) * res
    z = pick[:, 0] * float(world.floor_height)
    return np.stack([xy[:, 0], xy[:, 1], z, rng.uniform(-np.pi, np.pi, n)], -1).astype(np.float32)


def _candidates(world, poses, params: SensorParams):
    """In-view flags ``[T, O]`` of every object from every pose ``[T, 4]``."""
    def one(pose):
        floor = sim.floor_of(world, pose)
        grid = world.grid(floor)

        def obj(y, f, m):
            cone = obs.geometry(params, pose, y).in_cone
            return cone & m & (f == floor) & gridlib.line_of_sight(grid, pose[:2], y[:2])

        return jax.vmap(obj)(world.obj_pos, world.obj_floor, world.obj_mask)

    return jax.vmap(one)(poses)


def collect(world, key, params: SensorParams, num_frames: int, *, config: sim.SimConfig = sim.SimConfig(),
            out=print) -> dict:
    """Drives ``num_frames`` sensing frames and returns the log columns (only in-view candidate rows).

    Frames come from parallel drives of ``_DRIVE_STEPS`` frames each, started at random reachable
    cells of every floor, so the log covers the building's geometry rather than one corridor.
    """
    if num_frames < 1:
        raise ValueError(f"num_frames must be >= 1, got {num_frames}")
    drive = jax.jit(jax.vmap(lambda w, st, k: _drive(w, st, k, config), in_axes=(None, 0, 0)))
    cands = jax.jit(jax.vmap(lambda w, p: _candidates(w, p, params), in_axes=(None, 0)))
    sample = jax.jit(lambda k, *a: cal.sample_log(k, params, *a))
    seed = int(jax.random.randint(key, (), 0, 2**31 - 1))
    rng = np.random.default_rng(seed)
    rows, frames, t0 = [], 0, time.perf_counter()
    while frames < num_frames:
        key, k_drive, k_det = jax.random.split(key, 3)
        starts = jnp.asarray(_random_starts(world, rng, _DRIVES))
        poses = drive(world, starts, jax.random.split(k_drive, _DRIVES))  # [D, T, 4]
        view = np.asarray(cands(world, poses))  # [D, T, O]
        poses_np = np.asarray(poses).reshape(-1, 4)
        view = view.reshape(-1, view.shape[-1])
        take = min(len(poses_np), num_frames - frames)
        t_idx, o_idx = np.nonzero(view[:take])
        # Pad the rows to a power of two so the sampler compiles for a few sizes only.
        n = len(t_idx)
        size = 1 << max(n - 1, 1).bit_length()
        pt, po = np.zeros(size, int), np.zeros(size, int)
        pt[:n], po[:n] = t_idx, o_idx
        cols = sample(k_det, jnp.asarray(poses_np[pt]), world.obj_pos[po], world.obj_yaw[po],
                      world.obj_class[po], jnp.ones(size, bool))
        cols = {k: np.asarray(v)[:n] for k, v in cols.items()}
        cols["frame"] = frames + t_idx
        rows.append(cols)
        frames += take
        rate = frames / max(time.perf_counter() - t0, 1e-9)
        out(f"  collected {frames}/{num_frames} frames, {sum(len(r['frame']) for r in rows)} rows "
            f"({rate:.0f} frames/s, ETA {(num_frames - frames) / max(rate, 1e-9):.0f} s)")
    return {k: np.concatenate([r[k] for r in rows]) for k in rows[0]}


def main(world, key, params: SensorParams, num_frames: int, out_path, *, out=print) -> int:
    columns = collect(world, key, params, num_frames, out=out)
    cal.write_log(out_path, columns)
    out(f"wrote {len(columns['frame'])} rows from {num_frames} frames to {out_path}")
    return 0


__all__ = ["collect", "main"]
