"""A study's results: each batch's reduced to per-episode arrays, the summaries and arrays written
to the study folder (summary.json, episodes.csv, timeseries.npz, details.npz: their keys are in
``sb2g_jax.study``'s docstring), and ``load_results`` to read a folder's latest checkpoint back."""

from __future__ import annotations

import csv
import json
import math
import pathlib

import jax
import numpy as np
import orbax.checkpoint as ocp

from sb2g_jax import measure
from sb2g_jax import episode as ep
from sb2g_jax.config import CLASS_NAMES, OTHER
from sb2g_jax.study_spec import SCALARS, SERIES, TRACED_EPISODES, StudySpec, study_worlds


def _reduce(metrics, trace: dict, interest: np.ndarray, obj_class: np.ndarray) -> dict:
    """Per-episode results of one batch (numpy): scalars, series and per-object inspection records."""
    inspected = np.asarray(metrics.inspected)
    count = np.sum(inspected & interest, -1)
    total = np.sum(interest, -1)
    t_all = np.max(np.where(interest, metrics.inspect_time, -np.inf), -1)
    return {
        "inspected": count.astype(np.float32), "objects": total.astype(np.float32),
        "time_to_all": np.where(count == total, t_all, np.nan).astype(np.float32),
        "path_length": np.asarray(metrics.path_length, np.float32),
        "false_inspections": np.asarray(metrics.false_inspections, np.float32),
        "failures": np.asarray(metrics.failed, np.float32),
        "series_inspected": trace["inspected"].astype(np.float32),
        "series_closest_sum": trace["closest_sum"].astype(np.float32),
        "series_path_length": trace["path_length"].astype(np.float32),
        "series_time": trace["time"].astype(np.float32),
        "inspect_time": np.asarray(metrics.inspect_time, np.float32),
        "inspect_path": np.asarray(metrics.inspect_path, np.float32),
        "obj_class": obj_class.astype(np.int32), "obj_interest": interest.astype(bool),
    }


def _empty_results(spec: StudySpec, num_decisions: int, num_objects: int) -> dict:
    e, d, o, k = spec.episodes, num_decisions, num_objects, min(TRACED_EPISODES, spec.episodes)
    one = {key: np.zeros((e,), np.float32) for key in SCALARS}
    one.update({f"series_{key}": np.zeros((e, d), np.float32) for key in (*SERIES, "time")})
    one.update({"inspect_time": np.full((e, o), np.inf, np.float32), "inspect_path": np.full((e, o), np.inf, np.float32),
                "obj_class": np.zeros((e, o), np.int32), "obj_interest": np.zeros((e, o), bool),
                "trace_pose": np.zeros((k, d, 4), np.float32), "trace_node": np.zeros((k, d), np.int32)})
    return {m: {key: v.copy() for key, v in one.items()} for m in spec.methods}


def _ci(x: np.ndarray) -> float:
    return measure.interval95(x)[1]


def _json_num(v: float):
    return None if v is None or not math.isfinite(v) else float(v)


def summarize(results: dict) -> dict:
    """Per-method summary (summary.json) from the per-episode results."""
    out = {}
    for m, r in results.items():
        tta = r["time_to_all"][np.isfinite(r["time_to_all"])]
        out[m] = {
            "inspected_mean": _json_num(float(r["inspected"].mean())),
            "inspected_ci95": _json_num(_ci(r["inspected"].astype(np.float64))),
            "objects_mean": _json_num(float(r["objects"].mean())),
            "time_to_all_mean": _json_num(float(tta.mean())) if len(tta) else None,
            "all_inspected": int(len(tta)),
            "path_length_mean": _json_num(float(r["path_length"].mean())),
            "false_inspections_mean": _json_num(float(r["false_inspections"].mean())),
            "failures_mean": _json_num(float(r["failures"].mean())),
            "episodes": int(len(r["inspected"])),
        }
    return out


def timeseries(results: dict) -> dict:
    """Arrays of timeseries.npz: the time axis and, per method and series, mean and 95% interval."""
    first = next(iter(results.values()))
    out = {"time": np.asarray(first["series_time"][0], np.float64)}
    for m, r in results.items():
        for s in SERIES:
            x = np.asarray(r[f"series_{s}"], np.float64)
            mean, half = measure.interval95(x, axis=0)
            out[f"{m}/{s}_mean"], out[f"{m}/{s}_lo"], out[f"{m}/{s}_hi"] = mean, mean - half, mean + half
    return out


def details(spec: StudySpec, results: dict, node_names: dict | None = None) -> dict:
    """Arrays of details.npz: per-object inspection records of every episode, and the paths and floor
    plans of the first ``TRACED_EPISODES`` episodes (``sb2g_jax.study``'s docstring lists the keys)."""
    first = next(iter(results.values()))
    k = min(TRACED_EPISODES, spec.episodes)
    num_objects = first["obj_class"].shape[1]
    out = {"methods": np.array(spec.methods), "nodes": np.array(ep.NODES), "classes": np.array(CLASS_NAMES),
           "time": np.asarray(first["series_time"][0], np.float64), "obj_class": first["obj_class"],
           "obj_interest": first["obj_interest"]}
    for m, r in results.items():
        # Each method's own graph: a user's method may have other behaviours than the SB2G graph's.
        out[f"{m}/nodes"] = np.array((node_names or {}).get(m, ep.NODES))
        out[f"{m}/inspect_time"], out[f"{m}/inspect_path"] = r["inspect_time"], r["inspect_path"]
        out[f"{m}/pose"], out[f"{m}/node"] = r["trace_pose"], r["trace_node"]
    w = jax.tree.map(np.asarray, study_worlds(spec, range(k)))
    pad = num_objects - w.obj_mask.shape[1]  # the study's worlds may have more slots than these k

    def slots(a, fill=0):
        return np.pad(a, [(0, 0), (0, pad)] + [(0, 0)] * (a.ndim - 2), constant_values=fill)

    out.update({"world/name": np.array([spec.worlds[i % len(spec.worlds)] for i in range(k)]),
                "world/occupancy": w.occupancy, "world/floor_mask": w.floor_mask, "world/resolution": w.resolution,
                "world/origin": w.origin, "world/floor_height": w.floor_height, "world/start_pose": w.start_pose,
                "world/obj_pos": slots(w.obj_pos), "world/obj_class": slots(w.obj_class, OTHER),
                "world/obj_floor": slots(w.obj_floor), "world/obj_mask": slots(w.obj_mask, False),
                "world/stair_top": slots(w.stair_top)})
    return out


def _write_outputs(out: pathlib.Path, spec: StudySpec, results: dict, node_names: dict | None = None) -> dict:
    summary = summarize(results)
    (out / "summary.json").write_text(json.dumps(summary, indent=2, sort_keys=True))
    with open(out / "episodes.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["method", "episode", "world", *SCALARS])
        for m, r in results.items():
            for i in range(spec.episodes):
                vals = [("" if not math.isfinite(float(r[k][i])) else repr(float(r[k][i]))) for k in SCALARS]
                w.writerow([m, i, spec.worlds[i % len(spec.worlds)], *vals])
    np.savez(out / "timeseries.npz", **timeseries(results))
    np.savez(out / "details.npz", **details(spec, results, node_names))
    return summary


def load_results(out_dir) -> dict:
    """The per-episode results of a study folder (its latest checkpoint): ``{method: {name: array}}``
    with the names of ``sb2g_jax.study``'s docstring; raises ``ValueError`` when there is none."""
    out = pathlib.Path(out_dir)
    spec_path = out / "spec.json"
    if not spec_path.is_file():
        raise ValueError(f"{out} is not a study folder (no spec.json)")
    spec = StudySpec(**json.loads(spec_path.read_text())["spec"])
    options = ocp.CheckpointManagerOptions(step_prefix="step", enable_async_checkpointing=False, create=False)
    mngr = ocp.CheckpointManager((out / "checkpoints").resolve(), options=options)
    latest = mngr.latest_step()
    if latest is None:
        raise ValueError(f"{out} has no checkpoint yet")
    restored = mngr.restore(latest, args=ocp.args.StandardRestore())
    mngr.close()
    return {m: jax.tree.map(np.asarray, restored["results"][m]) for m in spec.methods}
