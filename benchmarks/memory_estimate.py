"""Checks study.episode_bytes (the memory estimate behind ``sb2g study``'s refusal) against XLA's memory
analysis of the compiled chunk program, on this machine's device.

For each world it compiles ``study._programs``' chunk program for a batch of 1 (and, with
``--batch 2``, also 2), and prints arguments + outputs + temporaries of the compiled program next to
the estimate ``_BATCH_BYTES_FIXED + batch * episode_bytes``. The constants in study_memory.py were fitted
to this on a 2-core CPU (two offices, aws_small_house, intel_lab_seattle); run it on a GPU to see
whether its temporaries differ:

    python benchmarks/memory_estimate.py --maps ../shared/maps           # about 2 minutes a world on a GPU
    python benchmarks/memory_estimate.py --quick                          # one small office only

Each world is one compile (minutes on a CPU).
"""

from __future__ import annotations

import argparse
import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from sb2g_jax import episode as ep
from sb2g_jax import study as st
from sb2g_jax import world as wd


def compiled_bytes(world, batch: int, config: ep.EpisodeConfig, length: int = 2) -> int:
    """Arguments + outputs + temporaries of the compiled chunk program for ``batch`` copies of ``world``."""
    init, step = st._programs(dataclasses.replace(config, duration=1.0), length)
    worlds = jax.tree.map(lambda a: jnp.stack([a] * batch), world)
    keys = jax.random.split(jax.random.PRNGKey(0), batch)
    flags = ep.method_flags("sb2g")
    states = init(worlds, keys, flags)
    m = step.lower(worlds, states, flags, jnp.int32(length)).compile().memory_analysis()
    return int(m.argument_size_in_bytes + m.output_size_in_bytes + m.temp_size_in_bytes)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--maps", default=None, help="maps folder: also measure aws_small_house, intel_lab_seattle")
    parser.add_argument("--batch", type=int, default=1, help="largest batch to measure (default 1)")
    parser.add_argument("--quick", action="store_true", help="one small office only")
    args = parser.parse_args()
    config = ep.EpisodeConfig(duration=2.0)
    key = jax.random.PRNGKey(0)
    worlds = {"office 19 x 14 m": wd.office(key, size=(19.0, 14.0))}
    if not args.quick:
        worlds["office 38 x 28 m"] = wd.office(key, size=(38.0, 28.0))
        if args.maps:
            for name in ("aws_small_house", "intel_lab_seattle"):
                worlds[name] = wd.builtin_world(name, key, directory=args.maps)
    print(f"device: {jax.devices()[0].device_kind}")
    print("| world | cells | wall boxes | batch | compiled (MB) | estimate (MB) | estimate / compiled |")
    print("|---|---:|---:|---:|---:|---:|---:|")
    for name, w in worlds.items():
        cells = int(np.prod(w.occupancy.shape))
        for b in range(1, args.batch + 1):
            got = compiled_bytes(w, b, config)
            est = st._BATCH_BYTES_FIXED + b * st.episode_bytes(config, w, chunk=2)
            print(f"| {name} | {cells} | {w.wall_boxes.shape[-2]} | {b} | {got / 1e6:.2f} | {est / 1e6:.2f} | "
                  f"{est / got:.2f} |", flush=True)


if __name__ == "__main__":
    main()
