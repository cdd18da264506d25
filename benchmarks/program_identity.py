"""Whether a change leaves the closed loop's programs as they were: the jaxpr of ``run_episode`` for
every built-in method (and of ``sim.step`` and ``belief.update``), hashed, at two trees.

A pure restructuring (moved code, split functions, renamed helpers) traces to the same jaxpr, and
the same jaxpr compiles to the same program: the results are then identical for every world and
key, not only those a study ran. A reordering of independent operations also changes the hash
(without changing a result); ``trace_identity.py`` then compares what the episodes did.

  PYTHONPATH=TREE_A python benchmarks/program_identity.py save a.json [--world NAME]
  PYTHONPATH=TREE_B python benchmarks/program_identity.py save b.json [--world NAME]
  python benchmarks/program_identity.py compare a.json b.json

Tracing only (no compilation): about a minute per tree on the 2-core CPU.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import sys
import time


def _programs(world_name: str) -> dict:
    import jax
    import jax.numpy as jnp

    from sb2g_jax import belief, episode as ep, observation as obs, sim, world
    from sb2g_jax.config import SensorParams

    w = world.build_world(world_name, jax.random.PRNGKey(0))
    cfg = ep.config_for(ep.EpisodeConfig(duration=2.0), w)
    programs = {}
    for method in ep.METHODS:
        programs[f"run_episode/{method}"] = lambda method=method: jax.make_jaxpr(
            lambda w, k, f: ep.run_episode(w, k, f, config=cfg))(w, jax.random.PRNGKey(1), ep.method_flags(method))

    def step():
        s = sim.reset(w, jax.random.PRNGKey(1), config=cfg.sim)
        control = sim.Control(velocity=jnp.array([0.5, 0.0, 0.1]), climb=jnp.array(True),
                              stair=jnp.array(-1, jnp.int32))
        return jax.make_jaxpr(lambda w, s, c: sim.step(w, s, c, config=cfg.sim))(w, s, control)

    def update():
        b = belief.init_belief(8, jnp.zeros(4))
        return jax.make_jaxpr(lambda b, d, p: belief.update(b, d, p, recycle_prob=0.95))(
            b, obs.empty_detections(5), SensorParams.default())

    programs.update({"sim.step": step, "belief.update": update})
    out = {}
    for name, trace in programs.items():
        try:
            out[name] = hashlib.sha256(str(trace()).encode()).hexdigest()
        except Exception as err:  # an older tree without this API: reported, not compared
            out[name] = f"unavailable ({type(err).__name__}: {err})"[:120]
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="cmd", required=True)
    sv = sub.add_parser("save", help="hash the programs of the tree on PYTHONPATH")
    sv.add_argument("out")
    sv.add_argument("--world", default="office", help="a built-in or registered world, or a map.yaml (default office)")
    cp = sub.add_parser("compare", help="compare two saved files")
    cp.add_argument("a")
    cp.add_argument("b")
    args = ap.parse_args(argv)
    if args.cmd == "save":
        import sb2g_jax
        t0 = time.perf_counter()
        record = {"tree": sb2g_jax.__file__, "world": args.world, "programs": _programs(args.world)}
        with open(args.out, "w") as f:
            json.dump(record, f, indent=1)
        print(f"{len(record['programs'])} programs of {record['tree']} hashed in {time.perf_counter() - t0:.0f} s")
        return 0
    a, b = (json.load(open(p)) for p in (args.a, args.b))
    if a["world"] != b["world"]:
        print(f"different worlds: {a['world']} and {b['world']}")
        return 2
    print(f"| program | {a['tree']} | {b['tree']} | same |\n|---|---|---|---|")
    same = True
    for k in sorted(set(a["programs"]) | set(b["programs"])):
        x, y = a["programs"].get(k, "-"), b["programs"].get(k, "-")
        same &= x == y
        print(f"| {k} | {x[:12]} | {y[:12]} | {'yes' if x == y else 'NO'} |")
    print("identical" if same else "DIFFERENT")
    return 0 if same else 1


if __name__ == "__main__":
    sys.exit(main())
