"""Episode diagnostics from saved traces: time without progress, and why objects were missed.

Post-hoc NumPy analysis of finished episodes (``episode.Trace`` arrays with a leading episode
axis, the final per-object metrics and beliefs, the world's hidden objects), as saved by
``benchmarks/study_methods.py --out``. Nothing here runs inside ``jit``: it reads results.

**Progress** (:func:`stall_mask`). A decision makes progress when an object is inspected, when
the sum of capped closest distances to the objects of interest drops below its best so far by
``closer_m`` (the robot got nearer to some object than ever before), or when the robot stands on
new ground: farther than ``new_ground_m`` from every earlier pose on the same floor. A decision is
*without progress* when none of these happened in the trailing ``window_s`` seconds, the robot
stayed within ``box_m`` of where it stood at the window's start (a robot on a long detour over
ground it already knows is travelling, not stuck), objects of interest remain uninspected and the
episode has not failed. Stall time is the number of such decisions times the decision period; the
first ``window_s`` of each stall are not counted (a stand of a few seconds to read a gauge is no
stall), so it is a lower bound of the time lost.

**Miss causes** (:func:`miss_causes`). Each object of interest not inspected at the end gets the
first cause that applies, judged from the final belief and the trace:

* ``floor_not_reached``: the robot never stood on the object's floor;
* ``never_seen``: no active belief slot on its floor within ``match_m`` of it, and its cameras
  never detected it (the ``detections`` metric, where saved; in saves without it: the robot never
  came within ``seen_m`` of it, its cameras' useful range);
* ``lost``: no slot near it although it was detected (its slot merged away or recycled; without
  ``detections``: although the robot came within ``seen_m``, which also counts an object behind
  the wall of a corridor the robot walked);

A slot is near when within ``match_m`` of the object in the world frame or in the odometry frame
of the decision at which the robot came closest to it (slots are believed in the drifting
odometry frame: an object seen there is placed by that decision's drift, which may exceed
``match_m`` on a long episode; with ``trace_odom_pose`` saved).
* ``rejected``: the nearest slot was given up (``REJECTED``);
* ``unconfirmed``: the nearest slot is of another class or below ``search_prob`` of its class;
* ``uncertain``: the class is likely (above ``search_prob``) but not confirmed (``behavior_prob``,
  ``behavior_std``);
* ``not_reached``: confirmed, but not inspected (time ran out, or the stand-off / climb was never
  reached or failed).
"""

from __future__ import annotations

from typing import Mapping

import numpy as np

from sb2g_jax.config import FIRE_EXTINGUISHER, DOOR, STAIRS, TransitionThresholds
from sb2g_jax.floors import floor_index

REJECTED = 2
CLOSEST_CAP = 5.0  # m: referee.CLOSEST_CAP, the cap of the episode's closest-distance metric (not imported: no simulator here)
CAUSES = ("floor_not_reached", "never_seen", "lost", "rejected", "unconfirmed", "uncertain", "not_reached")
INTEREST = (FIRE_EXTINGUISHER, DOOR, STAIRS)


def progress_events(time, pose, inspected, closest_sum, *, floor_height: float, closer_m: float = 0.25,
                    new_ground_m: float = 1.0) -> np.ndarray:
    """``[E, D] bool``: the decisions that made progress (module docstring).

    Args:
      time: ``[E, D]`` s; pose: ``[E, D, 4]`` true pose; inspected: ``[E, D]`` objects inspected so
        far; closest_sum: ``[E, D]`` m, the sum of capped closest distances so far.
    """
    pose = np.asarray(pose, np.float64)
    e, d = pose.shape[:2]
    if np.shape(time) != (e, d) or np.shape(inspected) != (e, d) or np.shape(closest_sum) != (e, d):
        raise ValueError(f"progress_events: time, inspected and closest_sum must be [E, D] = {(e, d)}")
    inspected = np.asarray(inspected)
    closest_sum = np.asarray(closest_sum, np.float64)
    prev_count = np.concatenate([np.zeros((e, 1), inspected.dtype), inspected[:, :-1]], axis=1)
    best = np.minimum.accumulate(closest_sum, axis=1)
    prev_best = np.concatenate([np.full((e, 1), np.inf), best[:, :-1]], axis=1)
    events = (inspected > prev_count) | (closest_sum < prev_best - closer_m)
    floor = floor_index(pose[..., 2], floor_height)
    xy = pose[..., :2]
    for i in range(e):
        # Pairwise distances to every earlier pose (D <= a few thousand decisions per episode).
        dist = np.linalg.norm(xy[i, :, None] - xy[i, None, :], axis=-1)
        earlier = np.tril(np.ones((d, d), bool), -1) & (floor[i, :, None] == floor[i, None, :])
        nearest = np.where(earlier, dist, np.inf).min(axis=1)
        events[i] |= nearest > new_ground_m
    return events


def stall_mask(time, pose, inspected, closest_sum, total, failed, *, floor_height: float, window_s: float = 30.0,
               closer_m: float = 0.25, new_ground_m: float = 1.0, box_m: float = 2.0) -> np.ndarray:
    """``[E, D] bool``: decisions without progress in the trailing ``window_s`` while objects remain.

    ``total``: ``[E]`` objects of interest per episode; ``failed``: ``[E, D]`` bool.
    """
    time = np.asarray(time, np.float64)
    events = progress_events(time, pose, inspected, closest_sum, floor_height=floor_height, closer_m=closer_m,
                             new_ground_m=new_ground_m)
    e, d = events.shape
    last = np.where(events, time, -np.inf)
    last = np.maximum.accumulate(last, axis=1)
    # Before the first event, the episode start counts as the last progress.
    start = time[:, :1] - (time[:, 1:2] - time[:, :1] if d > 1 else 0.0)
    last = np.maximum(last, start)
    remaining = np.asarray(inspected) < np.asarray(total)[:, None]
    # Stayed within box_m of the pose at the window's start (the last decision at or before t - window).
    xy = np.asarray(pose, np.float64)[..., :2]
    stayed = np.zeros((e, d), bool)
    for i in range(e):
        first = np.searchsorted(time[i], time[i] - window_s, side="right") - 1
        for j in range(d):
            if first[j] >= 0:
                stayed[i, j] = np.max(np.linalg.norm(xy[i, first[j]:j + 1] - xy[i, first[j]], axis=-1)) <= box_m
    return (time - last > window_s) & stayed & remaining & ~np.asarray(failed, bool)


def stall_time(saved: Mapping[str, np.ndarray], *, floor_height: float = 5.0, window_s: float = 30.0) -> np.ndarray:
    """``[E]`` seconds without progress (beyond ``window_s`` per stall) of the episodes in ``saved``
    (a ``study_methods --out`` file: ``trace_*``, ``world_obj_mask``, ``world_obj_class``)."""
    total = interest(saved).sum(-1)
    t = np.asarray(saved["trace_time"], np.float64)
    mask = stall_mask(t, saved["trace_pose"], saved["trace_inspected"], saved["trace_closest_sum"], total,
                      saved["trace_failed"], floor_height=floor_height, window_s=window_s)
    dt = np.diff(t, axis=1, prepend=0.0)
    return (mask * dt).sum(-1)


def interest(saved: Mapping[str, np.ndarray]) -> np.ndarray:
    """``[E, O] bool``: the world's objects of interest (extinguishers, doors, staircases)."""
    return np.asarray(saved["world_obj_mask"], bool) & np.isin(np.asarray(saved["world_obj_class"]), INTEREST)


def _to_odom(xy, true_pose, odom_pose):
    """``[2]``: the world point ``xy`` where the odometry of that moment places it (``sim_sensing.to_odom_frame``)."""
    c, s_ = np.cos(odom_pose[3] - true_pose[3]), np.sin(odom_pose[3] - true_pose[3])
    rel = xy - true_pose[:2]
    return odom_pose[:2] + np.array([c * rel[0] - s_ * rel[1], s_ * rel[0] + c * rel[1]])


def miss_causes(saved: Mapping[str, np.ndarray], *, thresholds: TransitionThresholds | None = None,
                floor_height: float = 5.0, match_m: float = 1.0, seen_m: float = 6.0) -> list[list[tuple[int, str]]]:
    """Per episode, ``(object index, cause)`` of every object of interest not inspected (module docstring).

    Needs ``inspected [E, O]``, ``trace_pose``, ``belief_mean [E, N, 3]``, ``belief_cov``,
    ``belief_class_probs [E, N, L]``, ``belief_status``, ``belief_active``, ``belief_floor``,
    ``world_obj_pos [E, O, 3]``, ``world_obj_class``, ``world_obj_floor``, ``world_obj_mask``;
    ``closest [E, O]`` (the closest planar distance reached, per control step) refines the distance
    computed from the trace poses where it is below its cap ``referee.CLOSEST_CAP``;
    ``detections [E, O]`` (camera detections per object) and ``trace_odom_pose`` are used where saved.
    """
    th = TransitionThresholds.default() if thresholds is None else thresholds
    search_p, behavior_p = float(th.search_prob), float(th.behavior_prob)
    behavior_std = float(th.behavior_std)
    want = interest(saved) & ~np.asarray(saved["inspected"], bool)
    pose = np.asarray(saved["trace_pose"], np.float64)
    out = []
    for e in range(want.shape[0]):
        floors_visited = set(floor_index(pose[e, :, 2], floor_height).tolist())
        rows = []
        for o in np.nonzero(want[e])[0]:
            pos = np.asarray(saved["world_obj_pos"][e, o], np.float64)
            cls = int(saved["world_obj_class"][e, o])
            fl = int(saved["world_obj_floor"][e, o])
            on_floor = floor_index(pose[e, :, 2], floor_height) == fl
            # From the trace poses: the episode's ``closest`` metric starts at its cap (5 m, below
            # ``seen_m``), so on its own it would call every object far from the robot's path seen.
            d_path = np.linalg.norm(pose[e, :, :2] - pos[:2], axis=-1)
            closest = float(np.min(d_path[on_floor], initial=np.inf))
            if "closest" in saved and float(saved["closest"][e, o]) < CLOSEST_CAP:
                closest = min(closest, float(saved["closest"][e, o]))  # per control step, finer than the trace
            active = np.asarray(saved["belief_active"][e], bool) & (np.asarray(saved["belief_floor"][e]) == fl)
            means = np.asarray(saved["belief_mean"][e, :, :2], np.float64)
            dist = np.linalg.norm(means - pos[:2], axis=-1)
            if "trace_odom_pose" in saved and np.any(on_floor):
                j = int(np.argmin(np.where(on_floor, d_path, np.inf)))
                dist = np.minimum(dist, np.linalg.norm(means - _to_odom(pos[:2], pose[e, j],
                                                                        np.asarray(saved["trace_odom_pose"][e, j], np.float64)),
                                                       axis=-1))
            dist = np.where(active, dist, np.inf)
            near = np.nonzero(dist <= match_m)[0]
            if fl not in floors_visited:
                cause = "floor_not_reached"
            elif near.size == 0:
                seen = int(saved["detections"][e, o]) > 0 if "detections" in saved else closest <= seen_m
                cause = "lost" if seen else "never_seen"
            else:
                # The slot most likely to be this object: most probable of its class, then nearest.
                p = np.asarray(saved["belief_class_probs"][e, near, cls], np.float64)
                s = near[np.lexsort((dist[near], -p))[0]]
                p_s = float(saved["belief_class_probs"][e, s, cls])
                std = float(np.sqrt(np.max(np.linalg.eigvalsh(np.asarray(saved["belief_cov"][e, s], np.float64)))))
                if int(saved["belief_status"][e, s]) == REJECTED:
                    cause = "rejected"
                elif p_s <= search_p:
                    cause = "unconfirmed"
                elif p_s <= behavior_p or std >= behavior_std:
                    cause = "uncertain"
                else:
                    cause = "not_reached"
            rows.append((int(o), cause))
        out.append(rows)
    return out


def cause_table(saved: Mapping[str, np.ndarray], **kwargs) -> dict[str, dict[str, int]]:
    """Counts of :func:`miss_causes` by class name and cause: ``{class: {cause: count}}``."""
    names = {FIRE_EXTINGUISHER: "fire_extinguisher", DOOR: "door", STAIRS: "stairs"}
    table = {n: {c: 0 for c in CAUSES} for n in names.values()}
    for e, rows in enumerate(miss_causes(saved, **kwargs)):
        for o, cause in rows:
            table[names[int(saved["world_obj_class"][e, o])]][cause] += 1
    return table


__all__ = ["CAUSES", "progress_events", "stall_mask", "stall_time", "interest", "miss_causes", "cause_table"]
