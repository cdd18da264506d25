"""The persistent compilation cache of the sb2g command (compile_cache): where it goes, that JAX uses it,
what it records for the "compiling (first run: about N s; cached afterwards)" note, and --no-cache.
One subprocess (the cache is process-wide JAX state) that compiles one tiny program."""

import json
import os
import subprocess
import sys

_SCRIPT = r"""
import json, sys
import jax, jax.numpy as jnp
from sb2g_jax import compile_cache as cc
path = cc.enable()
assert path == cc.default_dir() == cc.active_dir(), (path, cc.default_dir(), cc.active_dir())
clock = cc.CompileClock()
jax.jit(lambda x: jnp.sin(x) * 2)(jnp.ones(3)).block_until_ready()
assert clock.seconds > 0 and clock.cache_hits == 0, (clock.seconds, clock.cache_hits)
first = cc.compiling_note()
cc.record(12.0, cached=False)
cc.record(3.0, cached=True)
print(json.dumps({"first": first, "note": cc.compiling_note(), "expected": cc.expected_seconds()}))
"""


def test_cache_folder_note_and_record(tmp_path):
    env = {k: v for k, v in os.environ.items() if k != "JAX_COMPILATION_CACHE_DIR"}
    env["SB2G_CACHE_DIR"] = str(tmp_path / "xla")
    r = subprocess.run([sys.executable, "-c", _SCRIPT], capture_output=True, text=True, env=env, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    out = json.loads(r.stdout.strip().splitlines()[-1])
    assert out["first"] == "compiling (first run: about 70 s; cached afterwards)"  # nothing measured yet
    assert out["note"] == "compiling (first run: about 12 s; cached afterwards: about 3 s)" and out["expected"] == 12
    times = json.loads((tmp_path / "xla" / "sb2g_compile_seconds.json").read_text())
    assert list(times.values()) == [{"compile": 12.0, "cached": 3.0}]


def test_no_cache_turns_it_off(tmp_path):
    code = ("import argparse, jax\nfrom sb2g_jax import cli, compile_cache as cc\n"
            "cli._enable_cache(argparse.Namespace(no_cache=True))\n"
            "assert cc.active_dir() is None and not jax.config.jax_enable_compilation_cache\n"
            "print(cc.compiling_note())\n")
    env = {k: v for k, v in os.environ.items() if k != "JAX_COMPILATION_CACHE_DIR"}
    env["SB2G_CACHE_DIR"] = str(tmp_path / "xla")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    assert "no persistent cache" in r.stdout and not (tmp_path / "xla").exists()
