"""A decision's time against the planner's sub-batch size (``EpisodeConfig.search_fraction``).

Under ``vmap`` the episodes that need a plan are gathered into sub-batches of
``ceil(search_fraction * B)`` searches, run one after another (``batching.where_needed``); a
sub-batch runs as many branch-and-bound iterations as its longest search. Fewer, wider sub-batches
trade sequential iterations for width. A batch of default offices runs ``--warmup`` decisions of
sb2g at the default fraction (``profile_parts.warm_states``); then, from that same state, each
fraction's compiled ``episode.decide`` runs ``--decisions`` successive decisions, timed one by one
(median; ``measure.timed``). The first fraction listed is the baseline of the ratio column. Every
fraction's plans are the same searches (up to float reassociation across batch shapes), so only the
time differs.

Usage:
  python benchmarks/bench_search_fraction.py --batch 1000                       # GPU
  python benchmarks/bench_search_fraction.py --batch 8 --warmup 3 --decisions 2   # CPU smoke
"""

import argparse
import dataclasses
import datetime
import time

import jax

from profile_parts import warm_states
from sb2g_jax import episode as ep
from sb2g_jax.measure import timed
from sb2g_jax.study_memory import searching


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--batch", type=int, default=1000, help="episodes at once (default 1000)")
    ap.add_argument("--warmup", type=int, default=20, help="decisions run before timing (default 20)")
    ap.add_argument("--decisions", type=int, default=5, help="successive decisions timed per fraction (default 5)")
    ap.add_argument("--fractions", default="0.25,0.5,1.0",
                    help="comma-separated search fractions in (0, 1]; the first is the baseline")
    ap.add_argument("--planner-iterations", type=int, default=None,
                    help="the loop planner's PlannerConfig.max_iterations (default: the loop planner's own)")
    args = ap.parse_args()
    fractions = [float(f) for f in args.fractions.split(",")]
    for f in fractions:
        if not 0 < f <= 1:
            raise SystemExit(f"--fractions: each must be in (0, 1], got {f}")
    cfg = ep.EpisodeConfig(duration=float(args.warmup))
    if args.planner_iterations is not None:
        cfg = dataclasses.replace(cfg, planner=dataclasses.replace(cfg.planner, max_iterations=args.planner_iterations))
    cfg = cfg.validate()
    device = jax.devices()[0].device_kind
    print(f"bench_search_fraction on {device}, {datetime.date.today()}: batch {args.batch} of sb2g, planner T = "
          f"{cfg.planner.horizon}, n = {cfg.planner.num_primitives}, K = {cfg.planner.num_samples}, iteration cap "
          f"{cfg.planner.max_iterations or 'none'}", flush=True)
    worlds, flags, states = warm_states(args.batch, "sb2g", cfg)

    rows = []
    for f in fractions:
        fcfg = dataclasses.replace(cfg, search_fraction=f).validate()
        t0 = time.perf_counter()
        compiled = jax.jit(jax.vmap(lambda w, s, c=fcfg: ep.decide(w, s, flags=flags, config=c)[0])).lower(
            worlds, states).compile()
        compile_s = time.perf_counter() - t0
        carry = [states]

        def decision(compiled=compiled):  # successive decisions from the same warm state for every fraction
            carry[0] = compiled(worlds, carry[0])
            return carry[0]

        t = timed(decision, repeats=args.decisions)
        sub = searching(fcfg, args.batch)
        rows.append((f, sub, compile_s, t.run_s))
        print(f"  fraction {f}: sub-batch {sub}, compile {compile_s:.1f} s, {t.run_s * 1e3:.1f} ms a decision", flush=True)

    base = rows[0][3]
    print(f"\n| search_fraction | sub-batch | compile (s) | decide (ms, median of {args.decisions}) | x fraction {rows[0][0]} |")
    print("|---|---|---|---|---|")
    for f, sub, c, r in rows:
        print(f"| {f} | {sub} | {c:.1f} | {r * 1e3:.1f} | {base / r:.2f}x |")


if __name__ == "__main__":
    main()
