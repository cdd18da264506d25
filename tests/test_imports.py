"""What importing the library loads and prints, in fresh interpreters (subprocesses).

Planner-only use (belief, entropy, bnb, ...) must not load MuJoCo, and MJX's notices about the
optional Warp backend ("Failed to import warp", printed to stdout when mujoco.mjx is imported)
must not reach a command's output or a library user's stdout.
"""

import subprocess
import sys

import pytest

PLANNER_MODULES = ("bnb", "belief", "entropy", "observation", "grid", "graph", "navigation", "mapping", "robot",
                   "floors", "config")


def _run(args, **kw):
    return subprocess.run(args, capture_output=True, text=True, timeout=300, **kw)


@pytest.mark.parametrize("module", PLANNER_MODULES)
def test_planner_only_imports_do_not_load_mujoco(module):
    code = (f"import sys, sb2g_jax.{module}; "
            "print(sorted(m for m in sys.modules if m == 'mujoco' or m.startswith('mujoco.')))")
    out = _run([sys.executable, "-c", code], check=True)
    assert out.stdout.strip() == "[]", f"sb2g_jax.{module} loaded {out.stdout.strip()}"


def test_importing_the_simulator_prints_nothing():
    out = _run([sys.executable, "-c", "import sb2g_jax.sim, sb2g_jax.episode"], check=True)
    assert "Failed to import" not in out.stdout + out.stderr
    assert out.stdout == ""


@pytest.mark.parametrize("args", [["--version"], ["maps"]])
def test_command_line_prints_no_warp_notices(args):
    out = _run([sys.executable, "-m", "sb2g_jax.cli", *args])
    assert out.returncode == 0, out.stderr
    assert "Failed to import" not in out.stdout + out.stderr
