"""Device time of a decision by HLO op and by named scope: a ``jax.profiler`` trace of ``episode.decide``.

A batch of default offices runs ``--warmup`` decisions of one method (``profile_parts.warm_states``),
then ``--decisions`` successive decisions of the compiled ``decide`` are timed untraced (median, after
one more; ``measure.timed``) and as many more traced; the device's kernels are summed by the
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
import sys

import jax

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from profile_parts import warm_states  # noqa: E402

from sb2g_jax import episode as ep  # noqa: E402
from sb2g_jax.measure import timed  # noqa: E402

# Scope components that name JAX's transformations, not the code (dropped from the printed scopes).
_TRANSFORMS = r"(vmap|while|body|cond|jvp|transpose|checkpoint|pjit|closed_call|remat)\(?[^/]*\)?/"


def _scope(op_name: str) -> str:
    return re.sub(_TRANSFORMS, "", re.sub(r"jit\([^)]*\)/", "", op_name))


def _scopes(hlo: str) -> dict[str, str]:
    """HLO instruction name -> its ``op_name`` metadata (the JAX named scope it came from)."""
    out = {}
    for line in hlo.splitlines():
        m = re.match(r"\s*(?:ROOT )?%?([\w.\-]+) = .*?metadata=\{op_name=\"([^\"]*)\"", line)
        if m:
            out[m.group(1)] = m.group(2)
    return out


def _device_time(trace_dir: str) -> tuple[collections.Counter, collections.Counter]:
    """``(microseconds, launches)`` per HLO op over the device's rows of the newest trace in ``trace_dir``."""
    paths = sorted(glob.glob(f"{trace_dir}/**/perfetto_trace.json.gz", recursive=True), key=os.path.getmtime)
    with gzip.open(paths[-1]) as f:
        trace = json.load(f)
    events = trace["traceEvents"] if isinstance(trace, dict) else trace
    names = {e["pid"]: e["args"]["name"] for e in events if e.get("ph") == "M" and e.get("name") == "process_name"}
    device = {p for p, n in names.items() if "GPU" in n or ("device" in n.lower() and "host" not in n.lower())}
    micros, launches = collections.Counter(), collections.Counter()
    for e in events:
        if e.get("ph") == "X" and e.get("pid") in device:
            name = e.get("args", {}).get("hlo_op", e["name"])
            micros[name] += e.get("dur", 0)
            launches[name] += 1
    return micros, launches


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--batch", type=int, default=1000, help="episodes at once (default 1000)")
    ap.add_argument("--method", default="sb2g", choices=ep.METHODS, help="method of the batch (default sb2g)")
    ap.add_argument("--warmup", type=int, default=20, help="decisions run before timing (default 20)")
    ap.add_argument("--decisions", type=int, default=5, help="decisions timed, and as many traced (default 5)")
    ap.add_argument("--planner-iterations", type=int, default=None,
                    help="the loop planner's PlannerConfig.max_iterations (default: the loop planner's own)")
    ap.add_argument("--search-fraction", type=float, default=None,
                    help="EpisodeConfig.search_fraction: the planner's sub-batch as a share of the batch "
                         "(default: EpisodeConfig's own)")
    ap.add_argument("--out", default="/tmp/profile_ops", help="folder for the trace and the HLO text")
    ap.add_argument("--top", type=int, default=40, help="ops listed (default 40)")
    args = ap.parse_args()
    os.makedirs(args.out, exist_ok=True)
    cfg = ep.EpisodeConfig(duration=float(args.warmup))
    if args.planner_iterations is not None:
        cfg = dataclasses.replace(cfg, planner=dataclasses.replace(cfg.planner, max_iterations=args.planner_iterations))
    if args.search_fraction is not None:
        cfg = dataclasses.replace(cfg, search_fraction=args.search_fraction)
    cfg = cfg.validate()
    print(f"{jax.devices()[0].device_kind}: batch {args.batch} of {args.method}, planner T = {cfg.planner.horizon}, "
          f"budget {cfg.planner.node_budget} nodes, iteration cap {cfg.planner.max_iterations or 'none'}, "
          f"search fraction {cfg.search_fraction}", flush=True)
    worlds, flags, states = warm_states(args.batch, args.method, cfg)

    compiled = jax.jit(jax.vmap(lambda w, s: ep.decide(w, s, flags=flags, config=cfg)[0])).lower(worlds, states).compile()
    hlo = compiled.as_text()
    with open(os.path.join(args.out, "hlo.txt"), "w") as f:
        f.write(hlo)
    carry = [states]

    def decision():  # successive decisions: each from the state the last one left
        carry[0] = compiled(worlds, carry[0])
        return carry[0]

    t = timed(decision, repeats=args.decisions)
    print(f"decide, batch {args.batch} of {args.method}: {t.run_s * 1e3:.2f} ms a decision (untraced, median of "
          f"{args.decisions})", flush=True)
    trace_dir = os.path.join(args.out, "trace")
    with jax.profiler.trace(trace_dir, create_perfetto_trace=True):
        for _ in range(args.decisions):
            jax.block_until_ready(decision())

    micros, launches = _device_time(trace_dir)
    total = sum(micros.values())
    if not total:
        print("no device kernels in the trace (a CPU backend): the timing above is all there is")
        return
    d = args.decisions
    scope_of = _scopes(hlo)
    print(f"device busy {total / d / 1e3:.2f} ms a decision over {len(micros)} ops")
    for name, us in micros.most_common(args.top):
        print(f"{us / d / 1e3:8.3f} ms x{launches[name] // d:4d} {name:40s} {_scope(scope_of.get(name, '?'))[:150]}")
    levels = [collections.Counter() for _ in range(4)]
    for name, us in micros.items():
        parts = [p for p in _scope(scope_of.get(name, "?")).split("/") if p]
        for lvl, agg in enumerate(levels):
            agg["/".join(parts[:lvl + 1])] += us
    for lvl, agg in enumerate(levels):
        print(f"--- scope level {lvl + 1}")
        for k, us in agg.most_common(25):
            print(f"{us / d / 1e3:8.3f} ms {100 * us / total:5.1f}%  {k[:160]}")


if __name__ == "__main__":
    main()
