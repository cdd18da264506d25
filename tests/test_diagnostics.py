"""Trace diagnostics: time without progress (against a brute-force reference) and miss causes."""

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from sb2g_jax import diagnostics as dg
from sb2g_jax.config import DOOR, FIRE_EXTINGUISHER, OTHER, STAIRS


def _reference_stalls(time, pose, inspected, closest_sum, total, failed, fh, window, closer, ground):
    """Loops over decisions, straight from the module docstring (float64)."""
    e, d = time.shape
    out = np.zeros((e, d), bool)
    for i in range(e):
        last = time[i, 0] - (time[i, 1] - time[i, 0])
        best = np.inf
        for j in range(d):
            floor = np.floor(pose[i, j, 2] / fh + 1e-6)
            earlier = [np.hypot(*(pose[i, j, :2] - pose[i, q, :2])) for q in range(j)
                       if np.floor(pose[i, q, 2] / fh + 1e-6) == floor]
            event = (j > 0 and inspected[i, j] > inspected[i, j - 1]) or (j == 0 and inspected[i, j] > 0)
            event |= closest_sum[i, j] < best - closer
            event |= (min(earlier) if earlier else np.inf) > ground
            best = min(best, closest_sum[i, j])
            if event:
                last = time[i, j]
            start = [q for q in range(j + 1) if time[i, q] <= time[i, j] - window]
            stayed = bool(start) and all(np.hypot(*(pose[i, q, :2] - pose[i, start[-1], :2])) <= 2.0
                                         for q in range(start[-1], j + 1))
            out[i, j] = (time[i, j] - last > window) and stayed and inspected[i, j] < total[i] and not failed[i, j]
    return out


@settings(max_examples=40, deadline=None)
@given(st.integers(0, 10_000), st.integers(2, 40))
def test_stall_mask_matches_brute_force(seed, d):
    rng = np.random.default_rng(seed)
    e = 2
    time = np.cumsum(np.full((e, d), 1.0), axis=1)
    # A random walk with long stands: steps of 0 or up to 1.5 m, floors 0 or 1.
    steps = rng.normal(0, 0.8, (e, d, 2)) * (rng.random((e, d, 1)) < 0.3)
    pose = np.zeros((e, d, 4))
    pose[..., :2] = np.cumsum(steps, axis=1)
    pose[..., 2] = 5.0 * (rng.random((e, 1)) < 0.5) + 0.4
    inspected = np.cumsum(rng.random((e, d)) < 0.05, axis=1)
    closest_sum = 30.0 - np.cumsum(rng.random((e, d)) * (rng.random((e, d)) < 0.2), axis=1)
    total = np.array([3, 10])
    failed = np.zeros((e, d), bool)
    failed[0, d // 2:] = rng.random() < 0.3
    window = float(rng.integers(1, 8))
    got = dg.stall_mask(time, pose, inspected, closest_sum, total, failed, floor_height=5.0, window_s=window)
    want = _reference_stalls(time, pose, inspected, closest_sum, total, failed, 5.0, window, 0.25, 1.0)
    np.testing.assert_array_equal(got, want)


def test_a_robot_standing_still_stalls_after_the_window_and_not_once_done():
    d = 100
    time = np.arange(1, d + 1, dtype=float)[None]
    pose = np.zeros((1, d, 4))
    pose[0, :20, 0] = np.arange(20) * 1.2  # walks 20 decisions onto new ground, then stands
    inspected = np.zeros((1, d), int)
    inspected[0, 70:] = 2  # both objects inspected at decision 70: no stall after that
    closest = np.full((1, d), 10.0)
    mask = dg.stall_mask(time, pose, inspected, closest, np.array([2]), np.zeros((1, d), bool),
                         floor_height=5.0, window_s=30.0)
    # Last progress at t = 20 (the last new ground); stalled from t = 51 until the inspection at t = 71.
    assert np.nonzero(mask[0])[0].tolist() == list(range(50, 70))
    # Walking back over known ground (a detour) is travel, not a stall.
    back = pose.copy()
    back[0, 20:40, 0] = 22.8 - np.arange(20) * 1.2
    back[0, 40:, 0] = back[0, 39, 0]
    moving = dg.stall_mask(time, back, inspected, closest, np.array([2]), np.zeros((1, d), bool),
                           floor_height=5.0, window_s=30.0)
    # Stalled only once a whole window lies within 2 m (from decision 38, 1.2 m from where it stops).
    assert np.nonzero(moving[0])[0].tolist() == [68, 69]
    saved = {"trace_time": time, "trace_pose": pose, "trace_inspected": inspected, "trace_closest_sum": closest,
             "trace_failed": np.zeros((1, d), bool), "world_obj_mask": np.array([[True, True, False]]),
             "world_obj_class": np.array([[FIRE_EXTINGUISHER, DOOR, OTHER]])}
    np.testing.assert_allclose(dg.stall_time(saved), [20.0])


def _saved_for_causes():
    """One episode, five objects of interest with one slot situation each, robot on floor 0 only."""
    o = 6
    pos = np.array([[0, 0, 1], [10, 0, 1], [20, 0, 1], [30, 0, 1], [40, 0, 1], [0, 0, 5]], float)
    cls = np.array([FIRE_EXTINGUISHER, FIRE_EXTINGUISHER, DOOR, DOOR, STAIRS, FIRE_EXTINGUISHER])
    floor = np.array([0, 0, 0, 0, 0, 1])
    n = 4
    mean = np.array([[10.3, 0, 1], [20.2, 0, 1], [30.1, 0, 1], [40.0, 0.2, 1]], float)
    probs = np.full((n, 4), 0.25)
    probs[0] = [0.2, 0.1, 0.1, 0.6]  # object 1: not believed an extinguisher
    probs[1] = [0.0, 0.8, 0.0, 0.2]  # object 2: likely a door, not confirmed
    probs[2] = [0.0, 0.95, 0.0, 0.05]  # object 3: rejected below
    probs[3] = [0.0, 0.0, 0.97, 0.03]  # object 4: confirmed staircase
    cov = np.stack([np.eye(3) * 0.01] * n)
    status = np.array([0, 0, 2, 0])
    pose = np.zeros((1, 5, 4))
    pose[0, :, 0] = [0, 10, 20, 30, 40]
    pose[0, :, 1] = 20.0  # 20 m from every object: nothing was near enough to count as seen
    return {"inspected": np.zeros((1, o), bool), "trace_pose": pose, "belief_mean": mean[None],
            "belief_cov": cov[None], "belief_class_probs": probs[None], "belief_status": status[None],
            "belief_active": np.ones((1, n), bool), "belief_floor": np.zeros((1, n), int),
            "world_obj_pos": pos[None], "world_obj_class": cls[None], "world_obj_floor": floor[None],
            "world_obj_mask": np.ones((1, o), bool)}


def test_miss_causes_each_stage():
    saved = _saved_for_causes()
    got = dict(dg.miss_causes(saved)[0])
    assert got == {0: "never_seen", 1: "unconfirmed", 2: "uncertain", 3: "rejected", 4: "not_reached",
                   5: "floor_not_reached"}
    saved["trace_pose"][0, 0, 1] = 3.0  # the robot passed 3 m from object 0: seen range, no slot
    saved["inspected"][0, 4] = True  # inspected objects are no miss
    got = dict(dg.miss_causes(saved)[0])
    assert got[0] == "lost" and 4 not in got
    table = dg.cause_table(saved)
    assert table["fire_extinguisher"]["lost"] == 1 and table["door"]["rejected"] == 1
    assert sum(sum(t.values()) for t in table.values()) == 5


def test_detections_tell_lost_from_never_in_view_and_drifted_slots_still_match():
    saved = _saved_for_causes()
    saved["trace_pose"][0, 0, 1] = 3.0  # passed 3 m from object 0 (behind a wall, say)
    saved["detections"] = np.zeros((1, 6), np.int32)
    assert dict(dg.miss_causes(saved)[0])[0] == "never_seen"  # near, but the cameras never reported it
    saved["detections"][0, 0] = 3
    assert dict(dg.miss_causes(saved)[0])[0] == "lost"  # reported, and no slot left near it
    # A slot placed through drifted odometry: 1.5 m off in the world frame, where the odometry of the
    # closest decision puts the object (shifted 1.5 m, turned 0.1 rad about the robot).
    true, odom = saved["trace_pose"][0, 0].copy(), saved["trace_pose"][0, 0].copy()
    odom[0] += 1.5
    odom[3] += 0.1
    saved["trace_odom_pose"] = np.repeat(odom[None, None], 5, axis=1)
    rel = saved["world_obj_pos"][0, 0, :2] - true[:2]
    c, s = np.cos(0.1), np.sin(0.1)
    slot = odom[:2] + np.array([c * rel[0] - s * rel[1], s * rel[0] + c * rel[1]])
    assert np.linalg.norm(slot - saved["world_obj_pos"][0, 0, :2]) > 1.0
    saved["belief_mean"][0, 3, :2] = slot  # slot 3 (object 4's confirmed staircase) moves to it, as an FE
    saved["belief_class_probs"][0, 3] = [0.97, 0.0, 0.0, 0.03]
    got = dict(dg.miss_causes(saved)[0])
    assert got[0] == "not_reached" and got[4] in ("never_seen", "lost")
    del saved["trace_odom_pose"]
    assert dict(dg.miss_causes(saved)[0])[0] == "lost"  # matched in the world frame only: missed


def test_the_capped_closest_metric_does_not_make_a_far_object_seen():
    """``closest`` starts at its cap (5 m, below ``seen_m``): an object the robot never came near is
    ``never_seen`` from the trace poses, and an uncapped ``closest`` refines them (``lost``)."""
    from sb2g_jax import referee
    assert dg.CLOSEST_CAP == referee.CLOSEST_CAP
    saved = _saved_for_causes()
    saved["closest"] = np.full((1, 6), referee.CLOSEST_CAP)
    assert dict(dg.miss_causes(saved)[0])[0] == "never_seen"
    saved["closest"][0, 0] = 2.0  # a control step between two decisions passed 2 m from it
    assert dict(dg.miss_causes(saved)[0])[0] == "lost"
