"""The paper's comparison on real floor plans (issue 20): every method on every ROS map, N floors.

For each map in ``--maps`` (default: every map folder of ``../shared/maps``), ``--episodes``
worlds are built with ``world.from_ros_map(..., num_floors=--floors)`` (object placement keys
``0..E-1`` per map, the same for every method); all worlds of all maps are padded to one shape and
run in one ``jit(vmap(run_episode))`` call per method. The duration is ``--duration`` seconds, or
with ``--duration auto`` the size rule ``world.study_duration`` per map (the longest of the maps is
simulated; each episode's metrics are read at its own map's duration from the trace).

Printed: per map and pooled, each method's objects inspected (share of the placed objects of
interest), episodes that inspected all, time to all; the paper's finding as paired differences
over the same worlds with 95% intervals; the time without progress while objects remain
(``diagnostics.stall_time``, share of the episode); and the causes of the misses
(``diagnostics.cause_table``).

Usage:
  python benchmarks/study_maps.py --episodes 5 --floors 2 --methods oracle,sb2g,coverage_inspect,coverage --out DIR
  python benchmarks/study_maps.py --maps nav2_warehouse --episodes 2 --duration 100     # a CPU smoke run
  python benchmarks/study_maps.py --from DIR                                             # the tables of saved runs
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime
import json
import os
import pathlib
import sys
import warnings

import jax
import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import study_methods as sm  # noqa: E402

from sb2g_jax import diagnostics as dg  # noqa: E402
from sb2g_jax import episode as ep  # noqa: E402
from sb2g_jax import world  # noqa: E402

MAPS = pathlib.Path(__file__).resolve().parents[2] / "shared" / "maps"


def map_yaml(folder: pathlib.Path) -> pathlib.Path:
    ys = sorted(folder.glob("*.yaml"))
    if len(ys) != 1:
        raise SystemExit(f"{folder}: expected one map yaml, found {len(ys)}")
    return ys[0]


def build(maps, episodes: int, floors: int, resolution):
    """Worlds ``[len(maps) * episodes]`` (map-major), their map index, and one line per map of what
    was placed (warnings of shortfalls included)."""
    worlds, index, notes = [], [], []
    for m, path in enumerate(maps):
        for k in range(episodes):
            with warnings.catch_warnings(record=True) as caught:
                warnings.simplefilter("always")
                w = world.from_ros_map(path, k, num_floors=floors, resolution=resolution)
            worlds.append(w)
            index.append(m)
            if k == 0:
                cls = np.asarray(w.obj_class)[np.asarray(w.obj_mask)]
                note = f"{path.parent.name}: {w.shape[0]} x {w.shape[1]} cells, objects FE {int((cls == 0).sum())} " \
                       f"door {int((cls == 1).sum())} stairs {int((cls == 2).sum())} other {int((cls == 3).sum())}"
                notes.append(note + "".join(f"; {c.message}" for c in caught))
    return worlds, np.array(index), notes


def at_duration(saved: dict, durations: np.ndarray) -> dict:
    """The saved arrays with each episode cut at its own duration (``durations [E]`` s): traces past
    it repeat the last kept decision; inspections after it are undone."""
    out = dict(saved)
    t = np.asarray(saved["trace_time"])
    keep = t <= durations[:, None] + 1e-6
    last = keep.sum(1) - 1
    for k, v in saved.items():
        if k.startswith("trace_") and v.ndim >= 2:
            idx = np.minimum(np.arange(v.shape[1])[None, :], last[:, None])
            out[k] = np.take_along_axis(v, idx.reshape(idx.shape + (1,) * (v.ndim - 2)), axis=1)
    late = np.asarray(saved["inspect_time"]) > durations[:, None] + 1e-6
    out["inspected"] = np.asarray(saved["inspected"]) & ~late
    out["inspect_time"] = np.where(late, np.inf, saved["inspect_time"])
    return out


def row(saved: dict, sel) -> dict:
    e = len(saved["trace_time"])
    d = {k: v[sel] for k, v in saved.items() if hasattr(v, "shape") and v.shape and v.shape[0] == e}
    s = sm.summarize_saved(d)
    total = dg.interest(d).sum(-1)
    s["share"] = float(np.mean(s["counts"] / np.maximum(total, 1)))
    dur = np.asarray(d["trace_time"])[:, -1]
    s["stall"] = float(np.mean(dg.stall_time(d) / dur))
    s["stall_max"] = float(np.max(dg.stall_time(d) / dur))
    s["causes"] = dg.cause_table(d)
    return s


def print_report(saved: dict, names: list[str], index: np.ndarray) -> None:
    methods = list(saved)
    groups = [(n, np.nonzero(index == m)[0]) for m, n in enumerate(names)] + [("pooled", np.arange(len(index)))]
    print("\n| map | method | inspected | 95% CI | share | all inspected | time to all (s) | no progress (mean / max share) |")
    print("|---|---|---|---|---|---|---|---|")
    rows = {}
    for name, sel in groups:
        for m in methods:
            s = rows[name, m] = row(saved[m], sel)
            tta = "-" if s["time_to_all"] is None else f"{s['time_to_all']:.0f}"
            print(f"| {name} | {m} | {s['inspected'][0]:.2f} of {s['objects']:.1f} | ±{s['inspected'][1]:.2f} | "
                  f"{s['share']:.2f} | {s['all_done']}/{s['episodes']} | {tta} | {s['stall']:.3f} / {s['stall_max']:.3f} |")
    order = [m for m in sm.PAPER_ORDER if m in methods]
    if len(order) > 1:
        print("\n| map | paired difference | mean | 95% CI | excludes 0 |")
        print("|---|---|---|---|---|")
        for name, _ in groups:
            for a, b in zip(order, order[1:]):
                d, hw = sm.paired_difference(rows[name, a]["counts"], rows[name, b]["counts"])
                print(f"| {name} | {a} - {b} | {d:+.2f} | ±{hw:.2f} | {'yes' if d - hw > 0 else 'no'} |")
    pairs = sm.rule_pairs(methods)  # rules of one method (--rules): each against its first, paired
    if pairs:
        print("\n| map | traversal rule against the first | mean | 95% CI | excludes 0 | all inspected |")
        print("|---|---|---|---|---|---|")
        for name, _ in groups:
            for m, first in pairs:
                d, hw = sm.paired_difference(rows[name, m]["counts"], rows[name, first]["counts"])
                print(f"| {name} | {m} - {first} | {d:+.2f} | ±{hw:.2f} | {'yes' if abs(d) - hw > 0 else 'no'} | "
                      f"{rows[name, m]['all_done']}/{rows[name, m]['episodes']} against {rows[name, first]['all_done']} |")
    print("\nmisses by cause (pooled):")
    for m in methods:
        c = rows["pooled", m]["causes"]
        parts = [f"{cls} " + ", ".join(f"{k} {v}" for k, v in t.items() if v) for cls, t in c.items() if any(t.values())]
        print(f"  {m}: " + ("; ".join(parts) if parts else "none"))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--maps", default=None, help="comma-separated map folder names under --maps-dir (default: all)")
    ap.add_argument("--maps-dir", default=str(MAPS))
    ap.add_argument("--episodes", type=int, default=5, help="worlds (object placements) per map")
    ap.add_argument("--floors", type=int, default=2)
    ap.add_argument("--resolution", type=float, default=None, help="world cell size (m); default world.from_ros_map's")
    ap.add_argument("--duration", default="700", help="seconds, or 'auto' for world.study_duration per map")
    ap.add_argument("--methods", default=",".join(ep.METHODS))
    ap.add_argument("--rules", default=None,
                    help="stair traversal rules to compare, comma separated COVERAGE:FRONTIER_M[:HOLD_M] (e.g. "
                         "0.8:inf,0.8:inf:inf); each method runs once per rule on the same worlds, named method@rule")
    ap.add_argument("--together", action="store_true",
                    help="every method and rule in one compiled call (the batch repeated per run: that many times "
                         "the memory; on an accelerator faster than one call per run)")
    ap.add_argument("--raw-config", action="store_true",
                    help="the default EpisodeConfig as it is, without episode.config_for (the world's resolution)")
    ap.add_argument("--sweep", default=None,
                    help="FIELD=V1,V2,...: an EpisodeParams field (e.g. coverage_passes=1,2); every value runs on the "
                         "same worlds and keys in one compiled call per method, reported as METHOD[FIELD=V]")
    ap.add_argument("--coverage-passes", type=float, default=None,
                    help="EpisodeConfig.coverage_passes: passes of the building coverage makes (default the config's)")
    ap.add_argument("--seed", type=int, default=1, help="episode keys: split(PRNGKey(seed), E)")
    ap.add_argument("--out", default=None, help="folder for {method}.npz and meta.json")
    ap.add_argument("--from", dest="saved", default=None, help="print the tables of a folder written by --out")
    args = ap.parse_args(argv)
    if args.saved:
        meta = json.loads(pathlib.Path(args.saved, "meta.json").read_text())
        saved = {m: dict(np.load(os.path.join(args.saved, f"{m}.npz"))) for m in meta["methods"]
                 if os.path.exists(os.path.join(args.saved, f"{m}.npz"))}  # a run cut short keeps what finished
        saved = {m: at_duration(s, np.asarray(meta["durations"])) for m, s in saved.items()}
        print_report(saved, meta["names"], np.asarray(meta["index"]))
        return
    rules = sm.parse_rules(args.rules)
    base = args.methods.split(",")
    for m in base:
        ep.method_flags(m)
    runs = [(sm.rule_name(m, r), m, r) for m in base for r in rules]
    field, values = sm.parse_sweep(args.sweep)
    swept = lambda name, v: sm.swept_name(name, field, v)  # noqa: E731
    methods = [swept(name, v) for name, _, _ in runs for v in values]
    root = pathlib.Path(args.maps_dir)
    folders = [root / n for n in args.maps.split(",")] if args.maps else sorted(p for p in root.iterdir() if p.is_dir())
    maps = [map_yaml(f) for f in folders]
    worlds, index, notes = build(maps, args.episodes, args.floors, args.resolution)
    for n in notes:
        print(n)
    if args.duration == "auto":
        per_map = [world.study_duration(worlds[int(np.nonzero(index == m)[0][0])]) for m in range(len(maps))]
    else:
        per_map = [float(args.duration)] * len(maps)
    durations = np.asarray([per_map[m] for m in index])
    batch = world.stack_worlds(worlds)
    cfg = ep.EpisodeConfig(duration=float(max(per_map))).validate()
    if args.coverage_passes is not None:
        cfg = dataclasses.replace(cfg, coverage_passes=args.coverage_passes).validate()
    if not args.raw_config:
        cfg = ep.config_for(cfg, batch)
    keys = jax.random.split(jax.random.PRNGKey(args.seed), len(worlds))
    print(f"study_maps on {jax.devices()[0].device_kind}, {datetime.date.today()}: {len(maps)} maps x {args.episodes} "
          f"worlds, {args.floors} floor(s), durations {sorted(set(per_map))} s, batch shape {batch.occupancy.shape}, "
          f"clearance_cells {cfg.clearance_cells}, cell_size {cfg.cell_size:g}",
          flush=True)
    if args.out:  # first, so that the tables of a run cut short can be printed from what finished
        os.makedirs(args.out, exist_ok=True)
        pathlib.Path(args.out, "meta.json").write_text(json.dumps(
            {"methods": methods, "names": [p.parent.name for p in maps], "index": index.tolist(),
             "durations": durations.tolist(), "floors": args.floors, "episodes": args.episodes, "notes": notes}))
    saved = {}
    for i, m, outs, wall in sm.run_all(cfg, batch, worlds, keys, runs, field, values, together=args.together):
        print(f"  {m}: {wall:.1f} s{' (includes compile)' if i == 0 else ''}", flush=True)
        for name, (final, trace) in [(swept(m, v), out) for v, out in outs]:
            path = os.path.join(args.out or "/tmp", f"{name}.npz")
            sm.save_episodes(path, final, trace, batch)
            saved[name] = at_duration(dict(np.load(path)), durations)
    print_report(saved, [p.parent.name for p in maps], index)
    if field is not None:
        print(f"\n| map | method | {field} | inspected: difference to {values[0]:g} | 95% CI | all inspected |")
        print("|---|---|---|---|---|---|")
        names = [p.parent.name for p in maps]
        for mi, name in [(k, n) for k, n in enumerate(names)] + [(None, "pooled")]:
            sel = np.ones(len(index), bool) if mi is None else index == mi
            for m, _, _ in runs:
                first = dg.interest(saved[swept(m, values[0])])
                c0 = (saved[swept(m, values[0])]["inspected"] & first).sum(-1)
                for v in values[1:]:
                    c = (saved[swept(m, v)]["inspected"] & first).sum(-1)
                    d, hw = sm.paired_difference(c[sel], c0[sel])
                    print(f"| {name} | {m} | {v:g} | {d:+.2f} | ±{hw:.2f} | {int((c[sel] == first.sum(-1)[sel]).sum())}/{int(sel.sum())} |")


if __name__ == "__main__":
    main()
