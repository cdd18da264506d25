"""The MJX simulator: walls hold, corridors are traversable, the detector sees only what it can,
clutter comes at the configured rate, LIDAR maps agree with the truth, every shared map steps,
and keys make runs reproducible.

Compile time dominates on CPU (about 30 s per distinct (world size, config) pair), so the tests
share a handful of jitted functions over worlds padded to the default office's size.
"""

import pathlib

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from sb2g_jax import grid as gridlib
from sb2g_jax import mapping, raster, sim, world
from sb2g_jax import observation as obs
from sb2g_jax.config import NUM_CLASSES, SensorParams

CONFIG = sim.SimConfig()
# MuJoCo contacts are soft: a robot pushed into a wall at full speed sinks in by a few millimetres.
_PENETRATION_TOL = 0.03  # m
_MAPS = pathlib.Path(__file__).resolve().parents[1].parent / "shared" / "maps"


def _offices(n, seed=0):
    return [world.office(k) for k in jax.random.split(jax.random.PRNGKey(seed), n)]


OFFICES = _offices(2)


def _like(template: world.World, occupancy: np.ndarray, start_pose) -> world.World:
    """A world with the template's shapes and objects but another floor plan."""
    res, origin = float(template.resolution), np.asarray(template.origin)
    boxes = np.zeros(template.wall_boxes.shape, np.float32)
    mask = np.zeros(template.wall_mask.shape, bool)
    for f in range(occupancy.shape[0]):
        b = raster.boxes_to_world(world.wall_boxes_cells(occupancy[f] == 1), res, origin)
        boxes[f, :len(b)] = b
        mask[f, :len(b)] = True
    return template.replace(occupancy=jnp.asarray(occupancy, jnp.int8), wall_boxes=jnp.asarray(boxes),
                            wall_mask=jnp.asarray(mask), start_pose=jnp.asarray(start_pose, jnp.float32))


# One compiled batched rollout serves most tests: batch B, T control steps, sensor model and
# clutter rate traced.
B, T = 8, 120
PARAMS = SensorParams.default()


@jax.jit
def _roll(worlds, keys, controls: sim.Control, params, clutter_rate):
    def run(w, key, c):
        return sim.rollout(w, sim.reset(w, key, config=CONFIG), c, params=params, config=CONFIG,
                           clutter_rate=clutter_rate)
    return jax.vmap(run)(worlds, keys, controls)


def roll(worlds, velocities, *, seed=0, params=PARAMS, clutter_rate=CONFIG.clutter_rate, climb=None, stair=None):
    """Runs ``len(worlds) <= B`` worlds (padded to B by repetition) for T steps."""
    n = len(worlds)
    velocities = np.asarray(velocities, np.float32)
    assert velocities.shape == (n, T, 3)
    idx = np.arange(B) % n
    batch = world.stack_worlds([worlds[i] for i in idx])
    climb = np.zeros((n, T), bool) if climb is None else np.asarray(climb)
    stair = np.zeros((n, T), np.int32) if stair is None else np.asarray(stair, np.int32)
    controls = sim.Control(velocity=jnp.asarray(velocities[idx]), climb=jnp.asarray(climb[idx]),
                           stair=jnp.asarray(stair[idx]))
    keys = jax.random.split(jax.random.PRNGKey(seed), B)
    final, sensor = _roll(batch, keys, controls, params, jnp.float32(clutter_rate))
    return jax.tree.map(lambda x: np.asarray(x)[:n], (final, sensor))


def _box_distance(boxes, mask, xy):
    """Distance from points ``xy [T, 2]`` to the nearest masked box ``[NB, 4]``."""
    b = np.asarray(boxes)[np.asarray(mask)]
    dx = np.maximum(np.maximum(b[None, :, 0] - xy[:, None, 0], 0.0), xy[:, None, 0] - b[None, :, 2])
    dy = np.maximum(np.maximum(b[None, :, 1] - xy[:, None, 1], 0.0), xy[:, None, 1] - b[None, :, 3])
    return np.sqrt(dx ** 2 + dy ** 2).min(-1)


def test_robot_never_ends_a_step_inside_a_wall():
    rng = np.random.default_rng(0)
    worlds, controls = [], []
    for w in OFFICES:
        reach, _ = world.reachability(w)
        free = np.argwhere(reach[0])
        for r, c in free[rng.choice(len(free), B // 2, replace=False)]:
            xy = np.asarray(w.origin) + (np.array([c, r]) + 0.5) * float(w.resolution)
            worlds.append(w.replace(start_pose=jnp.array([xy[0], xy[1], 0.0, rng.uniform(-np.pi, np.pi)], jnp.float32)))
            # Full speed ahead (and sideways), turning slowly: every robot meets a wall.
            controls.append(np.tile([CONFIG.max_forward_speed, rng.choice([-1, 1]) * CONFIG.max_lateral_speed,
                                     rng.uniform(-0.3, 0.3)], (T, 1)))
    _, sensor = roll(worlds, np.stack(controls), seed=1)
    poses = sensor.true_pose
    assert np.isfinite(poses).all()
    touched = 0
    for i, w in enumerate(worlds):
        dist = _box_distance(w.wall_boxes[0], w.wall_mask[0], poses[i, :, :2])
        assert dist.min() >= CONFIG.robot_radius - _PENETRATION_TOL, (i, dist.min())
        touched += dist.min() < CONFIG.robot_radius + 0.05
        cells = gridlib.world_to_cell(w.grid(0), jnp.asarray(poses[i, :, :2]))
        assert (np.asarray(gridlib.cell_value(w.grid(0), cells, off_grid_value=1)) == 0).all()
    assert touched >= len(worlds) // 2  # the test really drove robots into walls


def test_reaches_goal_down_a_free_corridor_and_stops_at_its_end():
    template = OFFICES[0]
    occ = np.ones(template.occupancy.shape, np.int8)
    origin = np.asarray(template.origin)
    y_mid = origin[1] + 40 * float(template.resolution)
    start = [origin[0] + 2.0, y_mid, 0.0, 0.0]
    occ[:, 36:44, 4:60] = 0  # a 2 m x 14 m corridor
    corridor = _like(template, occ, start)
    _, sensor = roll([corridor], np.tile([1.0, 0.0, 0.0], (1, T, 1)))
    x = sensor.true_pose[0, :, 0]
    y = sensor.true_pose[0, :, 1]
    goal_x = origin[0] + 10.0
    assert np.any(np.abs(x - goal_x) < 0.15)  # passes the goal 8 m down the corridor
    end_wall = origin[0] + 60 * float(template.resolution)
    assert x.max() <= end_wall - CONFIG.robot_radius + _PENETRATION_TOL  # and stops at the end wall
    np.testing.assert_allclose(y, y_mid, atol=0.05)


@pytest.fixture(scope="module")
def clean_detector_run():
    """Random drives through offices with clutter off and an identity confusion matrix."""
    params = SensorParams.default().replace(confusion=jnp.eye(NUM_CLASSES))
    rng = np.random.default_rng(3)
    worlds = [OFFICES[i % 2] for i in range(B)]
    controls = np.stack([np.tile(rng.uniform([0.2, -0.5, -1.0], [1.0, 0.5, 1.0]), (T, 1)) for _ in range(B)])
    _, sensor = roll(worlds, controls, seed=2, params=params, clutter_rate=0.0)
    return worlds, params, sensor


def test_no_detection_outside_view_or_behind_walls(clean_detector_run):
    worlds, params, sensor = clean_detector_run
    det = sensor.detections
    total = 0
    for i, w in enumerate(worlds):
        for t in np.argwhere(det.mask[i].any(-1)).ravel():
            pose = sensor.true_pose[i, t]
            for j in np.flatnonzero(det.mask[i, t]):
                oid = det.object_id[i, t, j]
                assert oid >= 0  # clutter is off
                obj = np.asarray(w.obj_pos[oid])
                geo = obs.geometry(params, jnp.asarray(pose), jnp.asarray(obj))
                assert bool(geo.in_cone), (i, t, oid)
                assert int(w.obj_floor[oid]) == int(sim.floor_of(w, jnp.asarray(pose)))
                assert det.label[i, t, j] == w.obj_class[oid]  # confusion is off
                # Not behind a wall: the sight line, short of the object's last los_margin + one cell,
                # passes through free cells only.
                d = np.linalg.norm(obj[:2] - pose[:2])
                keep = max(d - CONFIG.los_margin - float(w.resolution), 0.0)
                end = pose[:2] + (obj[:2] - pose[:2]) * (keep / max(d, 1e-9))
                g = w.grid(int(w.obj_floor[oid]))
                seg = gridlib.segment_cells(g, jnp.asarray(pose[:2]), jnp.asarray(end))
                vals = np.asarray(gridlib.cell_value(g, seg.cells, off_grid_value=0))[np.asarray(seg.valid)]
                assert (vals == 0).all(), (i, t, oid)
                total += 1
    assert total > 20  # the drive saw objects


def test_detection_noise_follows_the_observation_model(clean_detector_run):
    worlds, params, sensor = clean_detector_run
    det = sensor.detections
    errs, sigmas = [], []
    for i, w in enumerate(worlds):
        for t, j in np.argwhere(det.mask[i]):
            oid = det.object_id[i, t, j]
            # Detections come through the odometry: undo the drift to compare with the truth.
            true_p, odom_p = sensor.true_pose[i, t], sensor.odom_pose[i, t]
            pos, _ = sim.to_odom_frame(jnp.asarray(odom_p), jnp.asarray(true_p), jnp.asarray(det.pos[i, t, j]), 0.0)
            errs.append(np.asarray(pos) - np.asarray(w.obj_pos[oid]))
            sigmas.append(float(jnp.sqrt(obs.position_covariance(params, jnp.asarray(true_p), w.obj_pos[oid],
                                                                    det.label[i, t, j])[0, 0])))
    z = np.asarray(errs) / np.asarray(sigmas)[:, None]
    # Standardised errors are N(0, 1): their variance is 1 within sampling error.
    assert len(z) > 20
    assert abs(z.var() - 1.0) < 4 * np.sqrt(2.0 / z.size) + 0.05


def test_clutter_and_confusion_rates_match_configuration():
    rate = 0.8
    rng = np.random.default_rng(6)
    worlds = [OFFICES[i % 2] for i in range(B)]
    controls = np.stack([np.tile(rng.uniform([0.2, -0.5, -1.0], [1.0, 0.5, 1.0]), (T, 1)) for _ in range(B)])
    _, sensor = roll(worlds, controls, seed=5, clutter_rate=rate)
    det = sensor.detections
    clutter = det.mask & (det.object_id < 0)
    frames = B * T
    mean = clutter.sum() / frames
    # Binomial(max_clutter, rate / max_clutter) per frame: standard error sqrt(k p (1 - p) / frames).
    k = CONFIG.max_clutter
    p = rate / k
    assert abs(mean - rate) < 4 * np.sqrt(k * p * (1 - p) / frames), mean
    assert np.all(det.pos[clutter][:, 2] >= 0.0)
    # Confusion: a true object's detections carry a wrong label at the confusion matrix's rate.
    real = det.mask & (det.object_id >= 0)
    # Ids O + i are staircase i's top end (class STAIRS like the staircase).
    source = np.maximum(det.object_id, 0) % worlds[0].obj_pos.shape[0]
    true_cls = np.stack([np.asarray(w.obj_class) for w in worlds])[np.arange(B)[:, None, None], source]
    conf = np.asarray(PARAMS.confusion)
    expected = (1 - conf[true_cls[real], true_cls[real]]).mean()
    observed = (det.label[real] != true_cls[real]).mean()
    n_real = real.sum()
    assert n_real > 100
    assert abs(observed - expected) < 4 * np.sqrt(expected * (1 - expected) / n_real) + 0.01, (observed, expected)


def test_same_key_same_run_bit_for_bit_and_different_keys_differ():
    controls = np.tile([0.8, 0.2, 0.4], (2, T, 1))
    _, a = roll(OFFICES, controls, seed=7)
    _, b = roll(OFFICES, controls, seed=7)
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)):
        np.testing.assert_array_equal(x, y)
    _, c = roll(OFFICES, controls, seed=8)
    assert not np.array_equal(a.odom_pose, c.odom_pose)
    assert not np.array_equal(a.detections.mask, c.detections.mask) or not np.array_equal(a.detections.pos, c.detections.pos)


def test_sense_false_skips_the_frame_and_changes_nothing_else():
    """``step(sense=False)``: no frame (no hits, no detections, ``sensed`` False) on a step the
    schedule would sense, the same physics, odometry and keys as the sensing step."""
    w = OFFICES[0]
    cfg = sim.SimConfig(sense_every=1)
    s0 = sim.reset(w, jax.random.PRNGKey(3), config=cfg)
    control = jnp.array([0.6, 0.1, 0.3])

    @jax.jit
    def both(s):
        s_on, on = sim.step(w, s, control, config=cfg)
        s_off, off = sim.step(w, s, control, config=cfg, sense=False)
        return s_on, on, s_off, off

    s_on, on, s_off, off = both(s0)
    assert bool(on.sensed) and not bool(off.sensed)
    assert bool(np.any(on.lidar_hit)) and not bool(np.any(off.lidar_hit))
    assert not bool(np.any(off.detections.mask))
    assert off.detections.pos.shape == on.detections.pos.shape
    for a, b in zip(jax.tree.leaves(s_on), jax.tree.leaves(s_off)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    np.testing.assert_array_equal(np.asarray(on.odom_pose), np.asarray(off.odom_pose))
    with pytest.raises(TypeError, match="sense"):
        sim.step(w, s0, control, config=cfg, sense=jnp.bool_(True))


def test_lidar_map_agrees_with_truth():
    """Occupancy from MJX LIDAR along a fixed route agrees with the true map on >= 95% of known cells."""
    w = OFFICES[0]
    rng = np.random.default_rng(11)
    controls = np.concatenate([np.tile([0.8, 0.0, 0.35], (T // 2, 1)), np.tile([0.8, 0.2, -0.35], (T // 2, 1))])
    controls = controls[None] + rng.normal(0, 0.02, (1,) + controls.shape)
    _, sensor = roll([w], controls, seed=4)
    g = w.grid(0)
    state = mapping.init_map_like(g)
    num_samples = int(np.ceil(CONFIG.lidar_range / (float(w.resolution) / 2))) + 1

    @jax.jit
    def build(state, sensor):
        def body(m, s):
            # The true pose is used so the test measures the sensing, not the odometry drift.
            scan = mapping.LidarScan(pose=s.true_pose, angles=s.lidar_angles, ranges=s.lidar_ranges, hit=s.lidar_hit)
            return mapping.update_occupancy(m, scan, max_range=CONFIG.lidar_range, num_samples=num_samples), None
        return jax.lax.scan(body, state, sensor)[0]

    built = mapping.occupancy_grid(build(state, jax.tree.map(lambda x: jnp.asarray(x[0]), sensor)))
    known = np.asarray(built.data) != -1
    agree = (np.asarray(built.data) == np.asarray(g.data)) & known
    assert known.sum() > 500
    assert agree.sum() / known.sum() >= 0.95, agree.sum() / known.sum()


@pytest.mark.skipif(not _MAPS.is_dir(), reason="shared/maps is not beside the checkout")
def test_every_shared_map_loads_and_steps_in_batches_of_four():
    yamls = sorted(p for p in _MAPS.glob("*/*.yaml"))
    assert len(yamls) >= 4
    worlds = [world.from_ros_map(p, jax.random.PRNGKey(i)) for i, p in enumerate(yamls)]
    for p, w in zip(yamls, worlds):
        assert int(np.asarray(w.obj_mask).sum()) > 0, p
    batch = world.stack_worlds(worlds)
    n = len(worlds)
    pad = (-n) % 4
    idx = np.concatenate([np.arange(n), np.arange(pad)])
    batch = jax.tree.map(lambda x: x[idx].reshape((-1, 4) + x.shape[1:]), batch)
    controls = jnp.tile(jnp.array([0.7, 0.1, 0.3]), (4, 10, 1))
    roll4 = jax.jit(jax.vmap(lambda w, k, c: sim.rollout(w, sim.reset(w, k), c)))
    for g in range(batch.obj_mask.shape[0]):
        group = jax.tree.map(lambda x: x[g], batch)
        _, sensor = roll4(group, jax.random.split(jax.random.PRNGKey(g), 4), controls)
        assert np.isfinite(np.asarray(sensor.true_pose)).all()
        moved = np.linalg.norm(np.asarray(sensor.true_pose[:, -1, :2] - sensor.true_pose[:, 0, :2]), axis=-1)
        assert (moved > 0.1).all()


def test_stair_climb_aligned_succeeds_and_misaligned_fails():
    w = OFFICES[0]
    s_idx = int(np.flatnonzero((np.asarray(w.obj_class) == 2) & np.asarray(w.obj_mask))[0])
    bottom = np.asarray(w.obj_pos[s_idx])
    yaw = float(w.obj_yaw[s_idx])
    climb = np.zeros((2, T), bool)
    climb[:, 1] = True
    good = w.replace(start_pose=jnp.array([bottom[0], bottom[1], 0.0, yaw], jnp.float32))
    bad = w.replace(start_pose=jnp.array([bottom[0] + 0.6, bottom[1], 0.0, yaw], jnp.float32))
    final, sensor = roll([good, bad], np.zeros((2, T, 3)), climb=climb, stair=np.full((2, T), s_idx))
    assert not bool(final.failed[0]) and int(final.climbs[0, s_idx]) == 1
    np.testing.assert_allclose(np.asarray(sensor.true_pose[0, -1, :2]), np.asarray(w.stair_top[s_idx, :2]), atol=0.05)
    assert int(sim.floor_of(w, sensor.true_pose[0, -1])) == int(w.obj_floor[s_idx]) + 1
    assert bool(final.failed[1]) and int(final.climbs[1].sum()) == 0
    assert not np.asarray(sensor.detections.mask[1, 2:]).any()  # a failed robot stops; the episode is over


def test_stair_top_is_seen_from_the_floor_above_and_can_be_descended():
    """From the floor above, a staircase shows its top end (id ``O + i``, class STAIRS, yaw down the
    stairs); standing at the top facing down, a climb takes the robot back to the bottom floor."""
    w = OFFICES[0]
    num_obj = w.obj_pos.shape[0]
    s_idx = int(np.flatnonzero((np.asarray(w.obj_class) == 2) & np.asarray(w.obj_mask))[0])
    top = np.asarray(w.stair_top[s_idx])
    down = float(top[3]) + np.pi
    z1 = (int(w.obj_floor[s_idx]) + 1) * float(w.floor_height)
    back = top[:2] - 2.0 * np.array([np.cos(down), np.sin(down)])  # 2 m before the top, facing down
    look = w.replace(start_pose=jnp.array([back[0], back[1], z1, down], jnp.float32))
    descend = w.replace(start_pose=jnp.array([top[0], top[1], z1, down], jnp.float32))
    climb = np.zeros((2, T), bool)
    climb[1, 1] = True
    params = SensorParams.default().replace(confusion=jnp.eye(NUM_CLASSES))
    final, sensor = roll([look, descend], np.zeros((2, T, 3)), params=params, clutter_rate=0.0, climb=climb,
                         stair=np.full((2, T), -1))
    det = sensor.detections
    seen = det.mask[0] & (det.object_id[0] == num_obj + s_idx)
    assert seen.sum() > 5  # a stationary robot 2 m from the top end sees it in many frames
    assert not (det.mask[0] & (det.object_id[0] == s_idx)).any()  # the bottom is a floor below
    assert (det.label[0][seen] == 2).all()
    np.testing.assert_allclose(det.pos[0][seen][:, :2].mean(0), top[:2], atol=0.3)
    assert float(np.mean(np.cos(det.yaw[0][seen] - down))) > 0.95  # yaw: the direction down the stairs
    assert not bool(final.failed[1]) and int(final.climbs[1, s_idx]) == 1
    assert int(sim.floor_of(w, sensor.true_pose[1, -1])) == int(w.obj_floor[s_idx])
    np.testing.assert_allclose(np.asarray(sensor.true_pose[1, -1, :2]), np.asarray(w.obj_pos[s_idx, :2]), atol=0.05)
