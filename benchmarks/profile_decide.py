"""Where a decision's time goes: ``episode.decide`` with one stage replaced by a no-op at a time.

A batch of default offices (episodes cycling through sb2g, coverage_inspect, coverage, flags per
episode as in a ``--mix-methods`` study) is warmed up for ``--warmup`` decisions, then each variant
is compiled and timed on ``--decisions`` decisions from that same state (median of ``--repeats``).
Variants replace a stage of the decision (``episode.Stages``, passed to ``decide``; no library
code is patched). A variant's trajectories are of course not the real ones; only its cost matters:

* ``base``: the real decision (``episode.STAGES``);
* ``nosearch``: the ``plan`` stage returns the empty plan (no branch and bound);
* ``noupdate``: ``perceive`` without ``agent.update_belief`` (the belief update tau);
* ``nomap``: ``perceive`` without ``agent.update_maps`` (occupancy and camera coverage);
* ``nosense``: the ``step`` stage never casts rays (``sim.step(sense=False)``).

The table gives ms per decision of the whole batch and the ratio to ``base`` of the same run.

Usage:
  python benchmarks/profile_decide.py --batch 16                      # CPU: about 10 minutes
  python benchmarks/profile_decide.py --batch 1000 --variants base,nosearch
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime

import jax

from sb2g_jax import agent, sim, study, world
from sb2g_jax import episode as ep
from sb2g_jax.measure import timed

VARIANTS = ("base", "nosearch", "noupdate", "nomap", "nosense")


def _perceive_without(part: str):
    """``agent.perceive`` without its belief (``part="belief"``) or map (``"maps"``) update."""
    def perceive(b, maps, sensor, odom_cov, *, sense_step, **kw):
        b, maps_ = agent.perceive(b, maps, sensor, odom_cov, sense_step=False, **kw)  # the pose part
        if not sense_step:
            return b, maps_
        if part == "belief":
            return b, agent.update_maps(maps, sensor, **kw)
        return agent.update_belief(b, sensor, maps, **kw), maps
    return perceive


def stages(variant: str) -> ep.Stages:
    """The ``episode.Stages`` of ``variant``."""
    if variant == "nosearch":
        return dataclasses.replace(ep.STAGES, plan=lambda graph, node, target, ctx, *args: ctx.extra.plan)
    if variant == "noupdate":
        return dataclasses.replace(ep.STAGES, perceive=_perceive_without("belief"))
    if variant == "nomap":
        return dataclasses.replace(ep.STAGES, perceive=_perceive_without("maps"))
    if variant == "nosense":
        return dataclasses.replace(ep.STAGES, step=lambda *a, **k: sim.step(*a, **{**k, "sense": False}))
    return ep.STAGES


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--batch", type=int, default=16, help="episodes decided at once (default 16)")
    ap.add_argument("--decisions", type=int, default=10, help="timed decisions per call (default 10)")
    ap.add_argument("--warmup", type=int, default=30, help="decisions run before timing (default 30)")
    ap.add_argument("--repeats", type=int, default=2, help="timed calls per variant, median kept (default 2)")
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

    def decisions(n, st=ep.STAGES):
        def run(w, s, f):
            return jax.lax.scan(lambda s, _: (ep.decide(w, s, flags=f, config=cfg, stages=st)[0], None), s, None,
                                length=n)[0]
        return jax.jit(jax.vmap(run))

    states = jax.jit(jax.vmap(lambda w, k, f: ep.init_episode(w, k, f, cfg)))(worlds, keys, flags)
    states = jax.block_until_ready(decisions(args.warmup)(worlds, states, flags))
    rows = []
    for v in variants:
        fn = decisions(args.decisions, stages(v))
        t = timed(lambda: fn(worlds, states, flags), repeats=args.repeats)
        rows.append((v, t.first_s, t.run_s / args.decisions * 1e3))
        print(f"  {v:9s} compile+run {t.first_s:6.1f} s, {rows[-1][2]:8.1f} ms per decision", flush=True)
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
