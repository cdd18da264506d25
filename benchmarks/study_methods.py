"""The paper's comparison (issue 5): SB2G vs baselines over many default offices, 700 s each.

For each method, ``--worlds`` procedural offices (keys 0..N-1, the same for every method) run one
episode each, all in one ``jit(vmap(run_episode))`` call (the four methods share the compiled
episode: their graphs differ only by traced edge flags). Printed per method: mean and 95%
interval (normal approximation, 1.96 standard errors) of objects inspected at the end, time to
inspect all objects (mean over the episodes that did), path length, false inspections and
failures; plus the wall time of the batch. Then the paper's finding as paired differences over
the same worlds (``sb2g - coverage_inspect``, ``coverage_inspect - coverage``: mean and 95%
interval of the per-world difference in objects inspected) and SB2G's time to inspect all as a
ratio of the oracle's.

Usage:
  python benchmarks/study_methods.py --worlds 20 --duration 700        # the issue's study (GPU)
  python benchmarks/study_methods.py --worlds 2 --duration 60          # a CPU smoke run
  python benchmarks/study_methods.py --worlds 20 --out runs/methods    # also save per-episode arrays
  python benchmarks/study_methods.py --from runs/methods               # the tables of saved runs
  python benchmarks/study_methods.py --planner paper --out runs/t8     # the loop at Table I's planner
  python benchmarks/study_methods.py --planner cpu --out runs/t4       # the CPU setting (T = 4) on a GPU

With ``--out DIR`` each method's episodes are saved to ``DIR/{method}.npz`` for per-object analysis:
the per-decision trace (``trace_<field>``, ``[E, T, ...]``), the final per-slot metrics
(``inspected``, ``inspect_time``: ``[E, N]``), the final object beliefs (``belief_<field>``) and the
worlds' hidden objects (``world_<field>``). ``--from DIR`` prints the tables of such files (methods
run in separate processes, on the same ``--worlds`` and ``--seed``) without running anything.
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime
import os
import time
import types

import jax
import jax.numpy as jnp
import numpy as np

from sb2g_jax import episode as ep
from sb2g_jax import measure
from sb2g_jax import world
from sb2g_jax.config import PlannerConfig


PAPER_ORDER = ("sb2g", "coverage_inspect", "coverage")  # the paper's finding: each beats the next


def ci(x):
    """Mean and 95% half-width (1.96 standard errors) of ``x [E]``."""
    return measure.interval95(x)


def summarize_arrays(inspected, inspect_time, interest, path_length, false_inspections, failed) -> dict:
    """The table row of one method from per-episode arrays (``[E, O]`` and ``[E]``)."""
    inspected = np.asarray(inspected) & np.asarray(interest)
    count = inspected.sum(-1)
    total = np.asarray(interest).sum(-1)
    times = np.where(interest, np.asarray(inspect_time), -np.inf).max(-1)
    all_done = count == total
    return {
        "inspected": ci(count), "objects": float(total.mean()), "counts": count,
        "time_to_all": float(times[all_done].mean()) if all_done.any() else None, "all_done": int(all_done.sum()),
        "path_length": ci(path_length), "false_inspections": ci(false_inspections),
        "failures": ci(np.asarray(failed).astype(float)), "episodes": len(count),
    }


def summarize(final, trace, worlds) -> dict:
    m = final.metrics
    return summarize_arrays(m.inspected, m.inspect_time, ep.interest_mask(worlds), m.path_length,
                            m.false_inspections, m.failed)


def summarize_saved(d) -> dict:
    """The table row of a method saved by ``--out`` (its loaded ``.npz``; the last trace step holds
    the final metrics)."""
    interest = ep.interest_mask(types.SimpleNamespace(obj_mask=d["world_obj_mask"], obj_class=d["world_obj_class"]))
    return summarize_arrays(d["inspected"], d["inspect_time"], np.asarray(interest), d["trace_path_length"][:, -1],
                            d["trace_false_inspections"][:, -1], d["trace_failed"][:, -1])


def paired_difference(a, b):
    """Mean and 95% half-width (1.96 standard errors) of the per-world difference ``a - b`` (``[E]`` each)."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    if a.shape != b.shape:
        raise ValueError(f"paired_difference: the two methods ran different numbers of worlds ({a.shape}, {b.shape})")
    return ci(a - b)


def print_tables(rows) -> None:
    """The method table, then the paper's finding as paired differences and the ratio to the oracle."""
    print("\n| method | inspected (of ~{:.0f}) | 95% CI | all inspected | time to all (s) | path (m) | false inspections | failures | wall (s) |".format(rows[0][1]["objects"]))
    print("|---|---|---|---|---|---|---|---|---|")
    for m, s, wall in rows:
        tta = "-" if s["time_to_all"] is None else f"{s['time_to_all']:.0f}"
        wall_s = "-" if wall is None else f"{wall:.1f}"
        print(f"| {m} | {s['inspected'][0]:.2f} | ±{s['inspected'][1]:.2f} | {s['all_done']}/{s['episodes']} | {tta} "
              f"| {s['path_length'][0]:.0f} | {s['false_inspections'][0]:.2f} | {s['failures'][0]:.2f} | {wall_s} |")
    by = {m: s for m, s, _ in rows}
    order = [m for m in PAPER_ORDER if m in by]
    if len(order) > 1:
        print("\n| paired over the same worlds | objects inspected: mean difference | 95% CI | worlds where the first inspected more / fewer |")
        print("|---|---|---|---|")
        for a, b in zip(order, order[1:]):
            d, hw = paired_difference(by[a]["counts"], by[b]["counts"])
            more = int(np.sum(by[a]["counts"] > by[b]["counts"]))
            fewer = int(np.sum(by[a]["counts"] < by[b]["counts"]))
            print(f"| {a} - {b} | {d:+.2f} | ±{hw:.2f} | {more} / {fewer} |")
    pairs = rule_pairs(list(by))
    if pairs:
        print("\n| traversal rule (method@coverage:frontier_m[:hold_m]) vs the first rule | objects inspected: mean difference | 95% CI | all inspected | time to all (s) |")
        print("|---|---|---|---|---|")
        for m, base in pairs:
            d, hw = paired_difference(by[m]["counts"], by[base]["counts"])
            tta = "-" if by[m]["time_to_all"] is None else f"{by[m]['time_to_all']:.0f}"
            print(f"| {m} - {base} | {d:+.2f} | ±{hw:.2f} | {by[m]['all_done']}/{by[m]['episodes']} | {tta} |")
    if "sb2g" in by and "oracle" in by and by["sb2g"]["time_to_all"] and by["oracle"]["time_to_all"]:
        print(f"\nsb2g's time to inspect all / the oracle's: {by['sb2g']['time_to_all'] / by['oracle']['time_to_all']:.2f} "
              f"(means over the {by['sb2g']['all_done']} and {by['oracle']['all_done']} episodes that did)")


def parse_sweep(text):
    """``--sweep FIELD=V1,V2,...``: ``(field, [values])``, or ``(None, [None])`` for no sweep."""
    if not text:
        return None, [None]
    scalar = [f for f in ep.EPISODE_PARAMS if f != "merge_radius"]
    field, _, vals = text.partition("=")
    try:
        values = [float(v) for v in vals.split(",")] if vals else []
    except ValueError:
        values = []
    if field not in scalar or not values:
        raise SystemExit(f"--sweep: FIELD=V1,V2,... with FIELD one of the scalar EpisodeParams fields {scalar}, "
                         f"got {text!r}")
    return field, values


RULE_FIELDS = ("traverse_coverage", "traverse_frontier", "traverse_hold")


def parse_rules(text):
    """``--rules C:F[:H],...``: a list of stair traversal rules (tuples of ``RULE_FIELDS`` values,
    ``traverse_hold`` 0 where left out), or ``[None]`` for the methods' own rules."""
    if not text:
        return [None]
    rules = []
    for r in text.split(","):
        try:
            vals = tuple(float(v) for v in r.split(":"))
        except ValueError:
            vals = ()
        if len(vals) not in (2, 3):
            raise SystemExit(f"--rules: COVERAGE:FRONTIER_M[:HOLD_M],... (e.g. 0.8:inf,0.8:inf:inf), got {r!r}")
        rules.append(vals + (ep.TRAVERSE_HOLD,) * (3 - len(vals)))
    return rules


def rule_name(method: str, rule) -> str:
    """``method@C:F`` (``method@C:F:H`` with a hold), or ``method`` for its own rule."""
    if rule is None:
        return method
    shown = rule if rule[2] != ep.TRAVERSE_HOLD else rule[:2]
    return f"{method}@" + ":".join(f"{v:g}" for v in shown)


def rule_flags(method: str, rule):
    """The method's ``MethodFlags`` with the rule (``None``: its own)."""
    return ep.method_flags(method) if rule is None else ep.method_flags(method, **dict(zip(RULE_FIELDS, rule)))


def run_together(cfg, batch, keys, flags_list: list) -> list:
    """Every ``MethodFlags`` of ``flags_list`` on the same stacked worlds ``batch`` and ``keys [E]``
    in one ``jit(vmap(run_episode))`` call (the batch repeated per flags, the flags one leaf per
    episode; ``len(flags_list)`` times the memory of one run): ``[(final, trace)]``, one ``E``-episode
    slice per flags."""
    e, r = int(keys.shape[0]), len(flags_list)
    tiled = jax.tree.map(lambda x: jnp.concatenate([jnp.asarray(x)] * r), batch)
    per = jax.tree.map(lambda *xs: jnp.concatenate([jnp.broadcast_to(jnp.asarray(x), (e,) + jnp.shape(x)) for x in xs]),
                       *flags_list)
    run = jax.jit(jax.vmap(lambda w, k, f: ep.run_episode(w, k, f, config=cfg)))
    out = jax.block_until_ready(run(tiled, jnp.concatenate([keys] * r), per))
    return [jax.tree.map(lambda x, i=i: x[i * e:(i + 1) * e], out) for i in range(r)]


def run_all(cfg, batch, world_list: list, keys, runs: list, field, values: list, *, together: bool):
    """Yields ``(i, name, outs, wall)`` for every run ``(name, method, rule)`` of ``runs`` on the
    stacked worlds ``batch`` (``world_list`` their list, for a sweep) and ``keys``: ``outs`` is
    ``[(value, (final, trace))]`` over the sweep's ``values`` (``[(None, ...)]`` without a sweep).
    With ``together`` and no sweep every run goes in one compiled call (``run_together``; ``wall`` is
    that call's); otherwise one call per run, compiled once (``jit`` of one program for every flags)."""
    if together and field is None and len(runs) > 1:
        t0 = time.perf_counter()
        outs = run_together(cfg, batch, keys, [rule_flags(m, r) for _, m, r in runs])
        wall = time.perf_counter() - t0
        print(f"  {len(runs)} runs in one call: {wall:.1f} s (includes compile)", flush=True)
        for i, (name, _, _) in enumerate(runs):
            yield i, name, [(None, outs[i])], wall
        return
    run = jax.jit(jax.vmap(lambda w, k, f: ep.run_episode(w, k, f, config=cfg), in_axes=(0, 0, None)))
    for i, (name, m, r) in enumerate(runs):
        flags = rule_flags(m, r)
        t0 = time.perf_counter()
        outs = ([(None, jax.block_until_ready(run(batch, keys, flags)))] if field is None
                else run_swept(cfg, world_list, keys, flags, field, values))
        yield i, name, outs, time.perf_counter() - t0


def rule_pairs(names) -> list:
    """``[(run, first)]``: every ``method@rule`` name of ``names`` but the first of its method,
    with that first one (the rule it is compared against)."""
    firsts = {}
    for m in names:
        if "@" in m:
            firsts.setdefault(m.split("@")[0], m)
    return [(m, firsts[m.split("@")[0]]) for m in names if "@" in m and m != firsts[m.split("@")[0]]]


def swept_name(name: str, field, value) -> str:
    return name if field is None else f"{name}[{field}={value:g}]"


def run_swept(cfg, worlds: list, keys, flags, field: str, values: list) -> list:
    """Every value of EpisodeParams ``field`` on the same ``worlds`` (a list) and ``keys [E]`` in one
    compiled call (the batch repeated per value, one traced leaf per episode): ``[(value, (final,
    trace))]`` with the per-value slices of ``E`` episodes."""
    e = len(worlds)
    per = jax.tree.map(lambda x: jnp.broadcast_to(jnp.asarray(x, jnp.float32), (e * len(values),) + jnp.shape(x)),
                       cfg.params())
    per = dataclasses.replace(per, **{field: jnp.repeat(jnp.asarray(values, jnp.float32), e)})
    run = jax.jit(jax.vmap(lambda w, k, f, p: ep.run_episode(w, k, f, config=cfg, episode_params=p),
                           in_axes=(0, 0, None, 0)))
    both = jax.block_until_ready(run(world.stack_worlds(worlds * len(values)), jnp.concatenate([keys] * len(values)),
                                     flags, per))
    return [(v, jax.tree.map(lambda x, j=j: x[j * e:(j + 1) * e], both)) for j, v in enumerate(values)]


def save_episodes(path: str, final, trace, worlds) -> None:
    """Write one method's episodes (trace, final metrics and beliefs, hidden objects) to ``path``."""
    os.makedirs(os.path.dirname(path) or ".", exist_ok=True)
    arrays = {f"trace_{k}": np.asarray(v) for k, v in trace._asdict().items()}
    arrays.update(inspected=np.asarray(final.metrics.inspected), inspect_time=np.asarray(final.metrics.inspect_time),
                  closest=np.asarray(final.metrics.closest), detections=np.asarray(final.metrics.detections))
    for k in ("mean", "cov", "class_probs", "status", "active", "floor"):
        arrays[f"belief_{k}"] = np.asarray(getattr(final.belief.objects, k))
    for k in ("obj_pos", "obj_class", "obj_floor", "obj_mask", "stair_top"):
        arrays[f"world_{k}"] = np.asarray(getattr(worlds, k))
    np.savez_compressed(path, **arrays)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--worlds", type=int, default=20)
    ap.add_argument("--duration", type=float, default=700.0)
    ap.add_argument("--methods", default=",".join(ep.METHODS))
    ap.add_argument("--rules", default=None,
                    help="stair traversal rules to compare, comma separated COVERAGE:FRONTIER_M[:HOLD_M] (e.g. "
                         "'0.8:inf,0:inf,0.8:10,0.8:inf:inf'; MethodFlags.traverse_coverage / traverse_frontier / "
                         "traverse_hold); each method "
                         "runs once per rule on the same worlds, in the same compiled program, named method@rule")
    ap.add_argument("--together", action="store_true",
                    help="every method and rule in one compiled call (the batch repeated per run: that many times "
                         "the memory; on an accelerator faster than one call per run)")
    ap.add_argument("--planner", choices=("loop", "paper", "cpu"), default="loop",
                    help="loop: EpisodeConfig's default, the backend's (episode_config.loop_planner: Table I's on a "
                         "GPU, the CPU setting on a CPU); paper: PlannerConfig() (Table I's T = 8, n = 20, K = 32); "
                         "cpu: episode_config.CPU_LOOP_PLANNER (T = 4, n = 12, K = 16)")
    ap.add_argument("--planner-iterations", type=int, default=None,
                    help="the planner's PlannerConfig.max_iterations (cap on branch-and-bound loop iterations; 0: "
                         "none); default: the chosen planner's own")
    ap.add_argument("--search-fraction", type=float, default=None,
                    help="EpisodeConfig.search_fraction: the planner's sub-batch as a share of the batch; "
                         "default: EpisodeConfig's own")
    ap.add_argument("--sweep", default=None,
                    help="FIELD=V1,V2,...: an EpisodeParams field (e.g. coverage_passes=1,2); every value runs on the "
                         "same worlds and keys in one compiled call per method, reported as METHOD[FIELD=V]")
    ap.add_argument("--coverage-passes", type=float, default=None,
                    help="EpisodeConfig.coverage_passes: passes of the building coverage makes (default the config's)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default=None, help="folder for per-episode arrays ({method}.npz); none by default")
    ap.add_argument("--from", dest="saved", default=None,
                    help="print the tables of a folder written by --out (its {method}.npz files) instead of running")
    args = ap.parse_args(argv)
    methods = args.methods.split(",")
    for m in methods:
        ep.method_flags(m.split("@")[0])  # validates the name (method@rule: a saved run of --rules)
    if args.saved:
        found = [m for m in methods if os.path.exists(os.path.join(args.saved, f"{m}.npz"))]
        if not found:
            raise SystemExit(f"--from {args.saved}: no {{method}}.npz file there for methods {methods}")
        saved = {m: np.load(os.path.join(args.saved, f"{m}.npz")) for m in found}
        first = saved[found[0]]["world_obj_pos"]
        for m in found[1:]:
            w = saved[m]["world_obj_pos"]
            if w.shape != first.shape or not np.array_equal(w, first):
                raise SystemExit(f"--from {args.saved}: {m}.npz ran on other worlds than {found[0]}.npz; "
                                 "the paired comparison needs the same --worlds and --seed")
        print(f"study_methods: saved runs in {args.saved}, methods {found}")
        print_tables([(m, summarize_saved(saved[m]), None) for m in found])
        return
    cfg = ep.EpisodeConfig(duration=args.duration)
    if args.planner == "paper":
        cfg = dataclasses.replace(cfg, planner=PlannerConfig())
    elif args.planner == "cpu":
        cfg = dataclasses.replace(cfg, planner=ep.CPU_LOOP_PLANNER)
    if args.planner_iterations is not None:
        cfg = dataclasses.replace(cfg, planner=dataclasses.replace(cfg.planner, max_iterations=args.planner_iterations))
    if args.search_fraction is not None:
        cfg = dataclasses.replace(cfg, search_fraction=args.search_fraction)
    if args.coverage_passes is not None:
        cfg = dataclasses.replace(cfg, coverage_passes=args.coverage_passes)
    cfg = cfg.validate()
    field, values = parse_sweep(args.sweep)
    world_list = [world.office(k) for k in jax.random.split(jax.random.PRNGKey(args.seed), args.worlds)]
    worlds = world.stack_worlds(world_list)
    keys = jax.random.split(jax.random.PRNGKey(args.seed + 1), args.worlds)
    device = jax.devices()[0].device_kind
    print(f"study_methods on {device}, {datetime.date.today()}: {args.worlds} offices x {args.duration:.0f} s, "
          f"methods {methods}, planner T = {cfg.planner.horizon}, n = {cfg.planner.num_primitives}, "
          f"K = {cfg.planner.num_samples}, budget {cfg.planner.node_budget} nodes / {cfg.planner.max_iterations or 'no'} "
          "iteration cap", flush=True)
    rules = parse_rules(args.rules)
    runs = [(rule_name(m, r), m, r) for m in methods for r in rules]
    rows = []
    for i, name, outs, wall in run_all(cfg, worlds, world_list, keys, runs, field, values, together=args.together):
        for v, (final, trace) in outs:
            label = swept_name(name, field, v)
            s = summarize(final, trace, worlds)
            if args.out:
                save_episodes(os.path.join(args.out, f"{label}.npz"), final, trace, worlds)
            rows.append((label, s, wall))
            print(f"  {label}: {wall:.1f} s{' (includes compile)' if i == 0 else ''}: inspected {s['inspected'][0]:.2f} "
                  f"± {s['inspected'][1]:.2f}, all inspected {s['all_done']}/{s['episodes']}, "
                  f"false {s['false_inspections'][0]:.2f}, failures {s['failures'][0]:.2f}", flush=True)
    print_tables(rows)
    if field is not None:
        by = {m: s for m, s, _ in rows}
        print(f"\n| method | {field} | inspected: difference to {values[0]:g} | 95% CI | all inspected |")
        print("|---|---|---|---|---|")
        for name, _, _ in runs:
            base = by[swept_name(name, field, values[0])]["counts"]
            for v in values[1:]:
                s = by[swept_name(name, field, v)]
                d, hw = paired_difference(s["counts"], base)
                print(f"| {name} | {v:g} | {d:+.2f} | ±{hw:.2f} | {s['all_done']}/{s['episodes']} |")


if __name__ == "__main__":
    main()
