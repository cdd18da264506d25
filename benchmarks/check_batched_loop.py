"""Whether the batched closed loop takes the transitions its own state says it should (a backend check).

The maps batch of ``study_maps.py`` (``--maps``, ``--episodes`` placements each, two floors) for one
method, stepped one ``jit(vmap(episode.decide))`` call per decision. Before every decision, for every
robot, every edge's condition is evaluated from that state in a second vmapped function; the first
firing out-edge of the robot's node (``graph.transition``'s rule) must give the node and target the
next state holds (a slot merge may renumber the target: it shows as a disagreement too, rarely). At
every ``--policy-every``-th decision the batched ``graph.policy`` (plan mode and goal cells) is compared
with the same function jitted for one robot at a time.

Session 21 found with this check (then a throwaway script) that an H100 (jax 0.11.2) miscompiled the
vmapped ``lax.switch`` the transition then used: 96 of 599 transitions disagreed, all out of
``climb_stairs``; the CPU agreed everywhere. Prints the agreeing and disagreeing transitions by edge,
the policy mismatches, and exits 1 on any disagreement other than a renumbered target.

Usage:
  python benchmarks/check_batched_loop.py --maps-dir ../shared/maps --decisions 90                 # every map
  python benchmarks/check_batched_loop.py --maps aws_small_house --episodes 2 --decisions 10 --cpu-planner
"""

from __future__ import annotations

import argparse
import collections
import dataclasses
import os
import pathlib
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import study_maps as smp  # noqa: E402

from sb2g_jax import world  # noqa: E402
from sb2g_jax import episode as ep  # noqa: E402
from sb2g_jax import graph as gr  # noqa: E402
from sb2g_jax.config import TransitionThresholds  # noqa: E402


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--maps-dir", default=str(smp.MAPS))
    ap.add_argument("--maps", default=None, help="comma-separated map folder names (default: every map)")
    ap.add_argument("--episodes", type=int, default=5, help="placements per map")
    ap.add_argument("--method", default="sb2g")
    ap.add_argument("--decisions", type=int, default=90)
    ap.add_argument("--policy-every", type=int, default=10, help="compare graph.policy every N decisions (0: never)")
    ap.add_argument("--cpu-planner", action="store_true", help="the CPU loop planner (T = 4) on any backend")
    ap.add_argument("--seed", type=int, default=1)
    args = ap.parse_args(argv)
    if args.decisions < 2 or args.episodes < 1:
        raise SystemExit("--decisions must be >= 2 and --episodes >= 1")
    root = pathlib.Path(args.maps_dir)
    names = args.maps.split(",") if args.maps else sorted(p.name for p in root.iterdir() if p.is_dir())
    worlds, index, notes = smp.build([smp.map_yaml(root / n) for n in names], args.episodes, 2, None)
    batch = world.stack_worlds(worlds)
    cfg = ep.config_for(ep.EpisodeConfig().validate(), batch)
    if args.cpu_planner:
        cfg = dataclasses.replace(cfg, planner=ep.CPU_LOOP_PLANNER)
    flags = ep.method_flags(args.method)
    graph = ep.build_graph(cfg)
    th = TransitionThresholds.default()
    edges = graph.edges
    src = np.array([graph.index(e.source) for e in edges])
    dst = np.array([graph.index(e.dest) for e in edges])

    def report(w, state):
        with jax.default_matmul_precision("highest"):
            ctx = ep.decision_context(w, state, flags, th, cfg, ep.STAGES, graph)
            res = [e.condition(ctx, state.target) for e in edges]
            return jnp.stack([r.fire for r in res]), jnp.stack([r.target for r in res])

    def policy(w, state):
        with jax.default_matmul_precision("highest"):
            ctx = ep.decision_context(w, state, flags, th, cfg, ep.STAGES, graph)
            plan = gr.policy(graph, state.node, state.target, ctx, jax.random.PRNGKey(0))
            return plan.mode, plan.goal

    init = jax.jit(jax.vmap(lambda w, k: ep.init_episode(w, k, flags, cfg)))
    step = jax.jit(jax.vmap(lambda w, s: ep.decide(w, s, flags=flags, config=cfg)[0]))
    batched_report = jax.jit(jax.vmap(report))
    batched_policy, one_policy = jax.jit(jax.vmap(policy)), jax.jit(policy)
    keys = jax.random.split(jax.random.PRNGKey(args.seed), len(worlds))
    print(f"check_batched_loop on {jax.devices()[0].device_kind} (jax {jax.__version__}): {len(names)} map(s) x "
          f"{args.episodes}, method {args.method}, {args.decisions} decisions", flush=True)
    state = init(batch, keys)
    agree, differ, policy_bad, policy_n = collections.Counter(), collections.Counter(), 0, 0
    t0 = time.perf_counter()
    for i in range(args.decisions):
        fire, target = jax.tree.map(np.asarray, batched_report(batch, state))
        node, cur = np.asarray(state.node), np.asarray(state.target)
        if args.policy_every and i % args.policy_every == 0:
            mode, goal = jax.tree.map(np.asarray, batched_policy(batch, state))
            for r in range(len(worlds)):
                m1, g1 = jax.tree.map(np.asarray, one_policy(jax.tree.map(lambda x: x[r], batch),
                                                            jax.tree.map(lambda x: x[r], state)))
                policy_n += 1
                if m1 != mode[r] or not np.array_equal(g1, goal[r]):
                    policy_bad += 1
                    print(f"  policy differs: decision {i}, robot {r} ({names[index[r]]}), node "
                          f"{graph.names[node[r]]}: mode {mode[r]} batched, {m1} alone", flush=True)
        state = step(batch, state)
        new_node, new_target = np.asarray(state.node), np.asarray(state.target)
        for r in range(len(worlds)):
            first = np.nonzero(fire[r] & (src == node[r]))[0]
            if len(first) == 0:
                want = (node[r], cur[r])
                key = (graph.names[node[r]], "(stays)")
            else:
                j = first[0]
                want, key = (dst[j], target[r, j]), (edges[j].source, edges[j].dest)
            got = (new_node[r], new_target[r])
            if got == want:
                agree[key] += 1
            else:
                differ[key + (("target" if got[0] == want[0] else "node"),)] += 1
        if i == 0:
            print(f"  first decision (compile included): {time.perf_counter() - t0:.1f} s", flush=True)
    print(f"stepped {args.decisions} decisions in {time.perf_counter() - t0:.1f} s\n")
    print("| from | to | as evaluated | otherwise (node / target) |")
    print("|---|---|---|---|")
    for key in sorted(set(agree) | {k[:2] for k in differ}):
        print(f"| {key[0]} | {key[1]} | {agree[key]} | {differ[key + ('node',)]} / {differ[key + ('target',)]} |")
    moved = sum(n for k, n in differ.items() if k[1] != "(stays)")
    print(f"\ntransitions as evaluated: {sum(agree.values())}, otherwise: {sum(differ.values())}; "
          f"policy: {policy_bad} of {policy_n} robot-decisions differ batched vs alone")
    # A renumbered target (a slot merge during the decision) is the one legitimate difference: allow
    # one in a hundred.
    bad = sum(n for k, n in differ.items() if k[2] == "node") + policy_bad
    return 1 if bad or moved > max(1, sum(agree.values()) // 100) else 0


if __name__ == "__main__":
    raise SystemExit(main())
