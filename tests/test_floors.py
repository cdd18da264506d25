"""The one floor rule (``floors.floor_index``), shared by the simulator, the belief, the closed loop
and the host-side analyses. Exact comparisons: the results are integers."""

import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np

from sb2g_jax import belief, diagnostics, plots, sim  # noqa: F401  (they all use the rule)
from sb2g_jax.floors import FLOOR_TOLERANCE, floor_index

FH = 5.0
Z = np.array([0.0, 0.3, 4.99, 5.0 - 0.5 * FLOOR_TOLERANCE * FH, 5.0, 5.3, 9.99, 10.3, -0.3])
EXPECTED = [0, 0, 0, 1, 1, 1, 1, 2, -1]  # just below a level (within the tolerance) counts as it


def test_rule_on_numpy_and_jax_alike():
    host = floor_index(Z, FH)
    assert host.dtype == np.int64 and host.tolist() == EXPECTED
    dev = jax.jit(floor_index)(jnp.asarray(Z, jnp.float32), jnp.float32(FH))
    assert dev.dtype == jnp.int32 and np.asarray(dev).tolist() == EXPECTED


def test_every_user_has_the_same_rule():
    assert belief.floor_index is floor_index
    world = type("W", (), {"floor_height": jnp.float32(FH)})()
    got = [int(sim.floor_of(world, jnp.array([0.0, 0.0, z, 0.0], jnp.float32))) for z in Z]
    assert got == EXPECTED


def test_floors_module_does_not_import_jax():
    code = "import sys, sb2g_jax.floors; print('jax' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "False"
