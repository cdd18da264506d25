"""Branch and bound's certificate per planner variant: certified gaps, proofs and decision time (issue 18).

Every variant runs ``bnb.search`` on the same instances (``bench_planner_peers._instances``: a target
belief near the robot, odd instances in a room with walls) at one size ``n:T:K:node_budget``; a
variant is a set of ``PlannerConfig`` fields changed from ``PlannerConfig()`` at that size. The first
variant is the baseline: each row's time ratio is its median decision over the baseline's, measured
in the same run. A decision's time is the median of ``--repeats`` calls after one warm-up call; the
certified gap is ``value - lower_bound`` of the returned ``SearchResult`` (0 when proven optimal).

Usage (the issue's size; each variant compiles once)::

    python benchmarks/bench_certificate.py --config 20:8:32:8192 --instances 20 --repeats 3 \\
        --variants default "fill_scale=0" "tangent_scales=(1.0,0.7)"

To compare two trees, run the same command with ``PYTHONPATH`` at each.
"""

from __future__ import annotations

import argparse
import ast
import datetime
import pathlib
import sys
import time

import jax
import numpy as np

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))
from bench_planner_peers import _instances  # noqa: E402

from sb2g_jax import SensorParams, bnb  # noqa: E402
from sb2g_jax.config import PlannerConfig  # noqa: E402

CERTIFIED = 0.05  # nats: issue 18's certified-gap target


def parse_variant(text: str) -> dict:
    """``"default"`` or ``"field=value,field=value"`` (values as Python literals) -> the changed fields."""
    if text.strip() in ("", "default"):
        return {}
    out = {}
    for part in _split_top(text):
        name, sep, value = part.partition("=")
        if not sep or not name.strip():
            raise ValueError(f"variant {text!r}: expected field=value[,field=value], got {part!r}")
        if name.strip() not in PlannerConfig.__dataclass_fields__:
            raise ValueError(f"variant {text!r}: {name.strip()!r} is not a PlannerConfig field")
        out[name.strip()] = ast.literal_eval(value.strip())
    return out


def _split_top(text: str) -> list[str]:
    """Splits at commas outside brackets (``tangent_scales=(1.0,0.7),fill_scale=0``)."""
    parts, depth, cur = [], 0, ""
    for ch in text:
        depth += ch in "([{"
        depth -= ch in ")]}"
        if ch == "," and depth == 0:
            parts.append(cur)
            cur = ""
        else:
            cur += ch
    return parts + [cur]


def run_variant(base: dict, changes: dict, instances, params, repeats: int) -> dict:
    config = PlannerConfig(**{**base, **changes}).validate()
    fn = jax.jit(lambda m, c, p, r, g, k: bnb.search(m, c, p, r, g, params, config, k))
    t0 = time.perf_counter()
    jax.block_until_ready(fn(*instances[0]))
    compile_s = time.perf_counter() - t0
    ms, gaps, proven, values = [], [], [], []
    for inst in instances:
        res = jax.block_until_ready(fn(*inst))
        ts = []
        for _ in range(repeats):
            t = time.perf_counter()
            jax.block_until_ready(fn(*inst))
            ts.append(time.perf_counter() - t)
        ms.append(1e3 * float(np.median(ts)))
        gaps.append(float(res.value - res.lower_bound))
        proven.append(bool(res.optimal))
        values.append(float(res.value))
    return dict(ms=np.array(ms), gaps=np.array(gaps), proven=np.array(proven), values=np.array(values),
                compile_s=compile_s)


def main(argv=None) -> list[dict]:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--config", default="20:8:32:8192", help="n:T:K:node_budget")
    ap.add_argument("--instances", type=int, default=20)
    ap.add_argument("--repeats", type=int, default=3, help="timed calls per instance (median)")
    ap.add_argument("--variants", nargs="+", default=["default", "fill_scale=0"],
                    help="PlannerConfig changes per variant ('default': none); the first is the baseline")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--set", default="", help="changes applied to every variant (field=value,...), e.g. small frontiers")
    args = ap.parse_args(argv)
    parts = args.config.split(":")
    if len(parts) != 4:
        ap.error("--config is n:T:K:node_budget")
    n, horizon, k, budget = (int(v) for v in parts)
    if args.instances < 1 or args.repeats < 1:
        ap.error("--instances and --repeats must be >= 1")
    try:
        variants = [parse_variant(v) for v in args.variants]
        common = parse_variant(args.set)
    except (ValueError, SyntaxError) as err:
        ap.error(str(err))
    base = dict(num_primitives=n, horizon=horizon, num_samples=k, node_budget=budget, **common)
    params = SensorParams.default()
    instances = _instances(args.instances, args.seed)
    print(f"## bench_certificate — {jax.devices()[0].device_kind} ({jax.default_backend()}), "
          f"{datetime.datetime.now().isoformat(timespec='seconds')}; jax {jax.__version__}")
    print(f"command: {' '.join([sys.argv[0]] + (list(argv) if argv is not None else sys.argv[1:]))}", flush=True)
    rows = []
    for text, changes in zip(args.variants, variants):
        r = run_variant(base, changes, instances, params, args.repeats)
        r["variant"] = text
        rows.append(r)
        print(f"  {text}: median {np.median(r['ms']):.1f} ms, certified {int(np.sum(r['gaps'] <= CERTIFIED))}/"
              f"{len(instances)}, values {' '.join(f'{v:.4f}' for v in r['values'])}", flush=True)
    ref = float(np.median(rows[0]["ms"]))
    print(f"\n### bnb certificate: n={n}, T={horizon}, K={k}, node budget {budget}, {len(instances)} instances, "
          f"{jax.default_backend()}\n")
    print(f"| variant | certified gap <= {CERTIFIED} | proven | median gap (nats) | max gap | median ms | x baseline "
          f"| compile s |")
    print("|---|---:|---:|---:|---:|---:|---:|---:|")
    for r in rows:
        med = float(np.median(r["ms"]))
        print(f"| {r['variant']} | {int(np.sum(r['gaps'] <= CERTIFIED))}/{len(instances)} | "
              f"{int(np.sum(r['proven']))}/{len(instances)} | {np.median(r['gaps']):.4f} | {np.max(r['gaps']):.4f} | "
              f"{med:.1f} | {med / ref:.2f}x | {r['compile_s']:.1f} |")
    return rows


if __name__ == "__main__":
    main()
