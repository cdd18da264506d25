"""Device time of a decision by HLO op and by named scope: a ``jax.profiler`` trace of ``episode.decide``.

A batch of default offices runs ``--warmup`` decisions of one method, then ``--decisions`` decisions of
the compiled ``decide`` are timed untraced and then traced; the device's kernels are summed by the
HLO instruction that launched them (the compiled HLO text names its ``op_name`` scope; a CUDA graph
shows as ``command_buffer_N`` with no scope: a while loop's body). Complements ``profile_parts.py``
(each part timed alone) and ``profile_decide.py`` (a stage replaced by a no-op): this one sees the
decision as it is compiled.

Usage:
  python benchmarks/profile_ops.py --batch 1000 --method sb2g             # GPU
  python benchmarks/profile_ops.py --batch 1000 --method sb2g --planner-iterations 32
  python benchmarks/profile_ops.py --batch 4 --method coverage_inspect   # CPU: op names only, no device rows
"""

import argparse
import collections
import dataclasses
import glob
import gzip
import json
import os
import re
import time

import jax

from sb2g_jax import world
from sb2g_jax import episode as ep

def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--batch", type=int, default=1000, help="episodes at once (default 1000)")
    ap.add_argument("--method", default="sb2g", choices=ep.METHODS, help="method of the batch (default sb2g)")
    ap.add_argument("--warmup", type=int, default=20, help="decisions run before timing (default 20)")
    ap.add_argument("--decisions", type=int, default=5, help="decisions timed and traced (default 5)")
    ap.add_argument("--planner-iterations", type=int, default=None,
                    help="the loop planner's PlannerConfig.max_iterations (default: the loop planner's own)")
    ap.add_argument("--out", default="/tmp/profile_ops", help="folder for the trace and the HLO text")
    ap.add_argument("--top", type=int, default=40, help="ops listed (default 40)")
    args = ap.parse_args()
    B, M, W, D, OUTD = args.batch, args.method, args.warmup, args.decisions, args.out
    os.makedirs(OUTD, exist_ok=True)

    cfg = ep.EpisodeConfig(duration=float(W))
    if args.planner_iterations is not None:
        cfg = dataclasses.replace(cfg, planner=dataclasses.replace(cfg.planner, max_iterations=args.planner_iterations))
    print(f"{jax.devices()[0].device_kind}: batch {B} of {M}, planner T = {cfg.planner.horizon}, budget "
          f"{cfg.planner.node_budget} nodes, iteration cap {cfg.planner.max_iterations or 'none'}", flush=True)
    worlds = world.stack_worlds([world.office(k) for k in jax.random.split(jax.random.PRNGKey(0), B)])
    keys = jax.random.split(jax.random.PRNGKey(1), B)
    flags = ep.method_flags(M)


    def warm(w, k):
        s = ep.init_episode(w, k, flags, cfg)
        return jax.lax.scan(lambda s, _: (ep.decide(w, s, flags=flags, config=cfg)[0], None), s, None,
                            length=cfg.num_decisions)[0]


    t0 = time.perf_counter()
    states = jax.block_until_ready(jax.jit(jax.vmap(warm))(worlds, keys))
    print(f"warm {time.perf_counter() - t0:.1f} s", flush=True)

    dec = jax.jit(jax.vmap(lambda w, s: ep.decide(w, s, flags=flags, config=cfg)[0]))
    compiled = dec.lower(worlds, states).compile()
    hlo = compiled.as_text()
    open(f"{OUTD}/hlo.txt", "w").write(hlo)
    s = states
    for _ in range(3):
        s = jax.block_until_ready(compiled(worlds, s))
    t0 = time.perf_counter()
    for _ in range(D):
        s = jax.block_until_ready(compiled(worlds, s))
    wall = (time.perf_counter() - t0) / D
    print(f"decide batch {B} {M}: {wall * 1e3:.2f} ms per decision (untraced)", flush=True)
    tdir = f"{OUTD}/trace"
    with jax.profiler.trace(tdir, create_perfetto_trace=True):
        for _ in range(D):
            s = jax.block_until_ready(compiled(worlds, s))

    # instruction name -> scope (op_name metadata)
    scope_of = {}
    for line in hlo.splitlines():
        m = re.match(r"\s*(?:ROOT )?%?([\w.\-]+) = .*?metadata=\{op_name=\"([^\"]*)\"", line)
        if m:
            scope_of[m.group(1)] = m.group(2)

    path = glob.glob(f"{tdir}/**/*.trace.json.gz", recursive=True) + glob.glob(f"{tdir}/**/perfetto_trace.json.gz", recursive=True)
    path = sorted((p for p in path if p.endswith("perfetto_trace.json.gz")), key=os.path.getmtime) or path
    ev = json.load(gzip.open(path[-1]))
    events = ev["traceEvents"] if isinstance(ev, dict) else ev
    pname = {}
    for e in events:
        if e.get("ph") == "M" and e.get("name") == "process_name":
            pname[e["pid"]] = e["args"]["name"]
    print("processes", sorted(set(pname.values()))[:20])
    dev_pids = {p for p, n in pname.items() if "GPU" in n or "device" in n.lower() and "host" not in n.lower()}
    by_op = collections.Counter()
    cnt = collections.Counter()
    for e in events:
        if e.get("ph") == "X" and e.get("pid") in dev_pids:
            name = e.get("args", {}).get("hlo_op", e["name"])
            by_op[name] += e.get("dur", 0)
            cnt[name] += 1
    total = sum(by_op.values())
    if not total:
        print("no device kernels in the trace (a CPU backend): the timing above is all there is")
        return
    print(f"device busy {total / D / 1e3:.2f} ms per decision over {len(by_op)} ops")


    def short(sc):
        sc = re.sub(r"jit\([^)]*\)/", "", sc)
        sc = re.sub(r"(vmap|while|body|cond|jvp|transpose|checkpoint|pjit|closed_call|remat)\(?[^/]*\)?/", "", sc)
        return sc


    rows = []
    for name, t in by_op.most_common(args.top):
        rows.append((t / D / 1e3, cnt[name] // D, name, short(scope_of.get(name, "?"))[:150]))
    for r in rows:
        print(f"{r[0]:8.3f} ms x{r[1]:4d} {r[2]:40s} {r[3]}")
    agg = [collections.Counter() for _ in range(4)]
    for name, t in by_op.items():
        parts = [p for p in short(scope_of.get(name, "?")).split("/") if p]
        for lvl in range(4):
            agg[lvl]["/".join(parts[:lvl + 1])] += t
    for lvl in range(4):
        print(f"--- scope level {lvl + 1}")
        for k, t in agg[lvl].most_common(25):
            print(f"{t / D / 1e3:8.3f} ms {100 * t / total:5.1f}%  {k[:160]}")


if __name__ == "__main__":
    main()
