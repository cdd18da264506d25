"""Where a decision's time goes: ``episode.decide`` with one part replaced by a no-op at a time.

A batch of default offices (episodes cycling through sb2g, coverage_inspect, coverage, flags per
episode as in a ``--mix-methods`` study) is warmed up for ``--warmup`` decisions, then each variant
is compiled and timed on ``--decisions`` decisions from that same state (best of ``--repeats``).
Variants (a variant's trajectories are of course not the real ones; only its cost matters):

* ``base``: the real decision;
* ``nosearch``: ``bnb.search`` returns at once (the active-search planner);
* ``df1``: ``navigation.distance_field`` stops after one sweep (the grid planner);
* ``noupdate``: ``belief.update`` returns its input (the belief update tau);
* ``nomap``: ``mapping.update_occupancy`` and ``update_coverage`` return their input;
* ``nosense``: ``sim.step`` never casts rays (``sense=False``).

The table gives ms per decision of the whole batch and the ratio to ``base`` of the same run.

Usage:
  python benchmarks/profile_decide.py --batch 16                      # CPU: about 10 minutes
  python benchmarks/profile_decide.py --batch 1000 --variants base,nosearch
"""

from __future__ import annotations

import argparse
import datetime
import time

import jax
import jax.numpy as jnp

from sb2g_jax import belief as bel
from sb2g_jax import bnb, mapping, sim, study, world
from sb2g_jax import episode as ep
from sb2g_jax import navigation as nav
from sb2g_jax.measure import timed

VARIANTS = ("base", "nosearch", "df1", "noupdate", "nomap", "nosense")


def _patch(variant: str, orig: dict) -> None:
    """Installs ``variant``'s replacement (after restoring every original)."""
    bnb.search, nav.distance_field, bel.update = orig["search"], orig["df"], orig["update"]
    mapping.update_occupancy, mapping.update_coverage, sim.step = orig["occ"], orig["cov"], orig["step"]
    if variant == "nosearch":
        def no_search(mean, cov, class_probs, pose, grid, params, config, key):
            h = config.horizon
            return bnb.SearchResult(indices=jnp.zeros(h, jnp.int32), poses=jnp.zeros((h, 4)),
                                    value=jnp.float32(0.0), lower_bound=jnp.float32(0.0),
                                    nodes_expanded=jnp.int32(0), optimal=jnp.ones((), bool),
                                    feasible=jnp.ones((), bool))
        bnb.search = no_search
    elif variant == "df1":
        nav.distance_field = lambda passable, goals, *, max_iters: orig["df"](passable, goals, max_iters=1)
    elif variant == "noupdate":
        bel.update = lambda belief, *args, **kwargs: belief
    elif variant == "nomap":
        mapping.update_occupancy = lambda m, *args, **kwargs: m
        mapping.update_coverage = lambda m, *args, **kwargs: m
    elif variant == "nosense":
        sim.step = lambda *args, **kwargs: orig["step"](*args, **{**kwargs, "sense": False})


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--batch", type=int, default=16, help="episodes decided at once (default 16)")
    ap.add_argument("--decisions", type=int, default=10, help="timed decisions per call (default 10)")
    ap.add_argument("--warmup", type=int, default=30, help="decisions run before timing (default 30)")
    ap.add_argument("--repeats", type=int, default=2, help="timed calls per variant, best kept (default 2)")
    ap.add_argument("--variants", default=",".join(VARIANTS), help=f"comma list of {','.join(VARIANTS)}")
    args = ap.parse_args()
    variants = [v for v in args.variants.split(",") if v]
    bad = [v for v in variants if v not in VARIANTS]
    if bad or "base" not in variants:
        ap.error(f"--variants must include base and be among {VARIANTS}, got {args.variants!r}")

    cfg = ep.EpisodeConfig(duration=float(args.warmup + args.decisions))
    b = args.batch
    worlds = world.stack_worlds([world.office(k) for k in jax.random.split(jax.random.PRNGKey(0), b)])
    keys = jax.random.split(jax.random.PRNGKey(1), b)
    methods = ("sb2g", "coverage_inspect", "coverage")
    flags = study.stack_flags([methods[i % len(methods)] for i in range(b)])

    def decisions(n):
        def run(w, s, f):
            return jax.lax.scan(lambda s, _: (ep.decide(w, s, flags=f, config=cfg)[0], None), s, None, length=n)[0]
        return jax.jit(jax.vmap(run))

    states = jax.jit(jax.vmap(lambda w, k, f: ep.init_episode(w, k, f, cfg)))(worlds, keys, flags)
    states = jax.block_until_ready(decisions(args.warmup)(worlds, states, flags))
    orig = dict(search=bnb.search, df=nav.distance_field, update=bel.update, occ=mapping.update_occupancy,
                cov=mapping.update_coverage, step=sim.step)
    rows = []
    try:
        for v in variants:
            _patch(v, orig)
            fn = decisions(args.decisions)
            t = timed(lambda: fn(worlds, states, flags), repeats=args.repeats)
            rows.append((v, t.first_s, t.run_s / args.decisions * 1e3))
            print(f"  {v:9s} compile+run {compile_s:6.1f} s, {rows[-1][2]:8.1f} ms per decision", flush=True)
    finally:
        _patch("base", orig)
    base = dict((r[0], r[2]) for r in rows)["base"]
    dev = jax.devices()[0]
    print(f"\n## profile_decide — {dev.device_kind} ({dev.platform}), {datetime.date.today()}, jax {jax.__version__}")
    print(f"batch {b}, {args.decisions} decisions after {args.warmup}, median of {args.repeats}\n")
    print("| variant | compile + first call (s) | ms per decision of the batch | share of base |")
    print("|---|---|---|---|")
    for v, c, ms in rows:
        print(f"| {v} | {c:.1f} | {ms:.1f} | {ms / base:.0%} |")


if __name__ == "__main__":
    main()
