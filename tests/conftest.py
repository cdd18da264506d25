"""Shared test setup. Tests run against the installed package, not the source tree."""

import os
import pathlib
import shutil
import tempfile
import warnings

# One persistent XLA compilation cache for the session, subprocesses included (they inherit the
# variable): several tests compile the same episode program, in-process through other jit
# wrappers or in a subprocess that resumes a study, and on a 2-core CPU each compile takes a minute
# or more. Set before JAX is imported, which reads it then; a cache the user set is kept.
if "JAX_COMPILATION_CACHE_DIR" not in os.environ:
    _CACHE = os.environ["JAX_COMPILATION_CACHE_DIR"] = tempfile.mkdtemp(prefix="sb2g_test_xla_cache_")
else:
    _CACHE = None

# Under pytest-xdist (pyproject's addopts: two workers, one test file per worker at a time) each
# worker is its own JAX process: on a GPU neither may take most of the card's memory up front.
if "PYTEST_XDIST_WORKER" in os.environ:
    os.environ.setdefault("XLA_PYTHON_CLIENT_PREALLOCATE", "false")

import gc  # noqa: E402

import jax  # noqa: E402
import pytest  # noqa: E402

import sb2g_jax  # noqa: E402

_REPO = pathlib.Path(__file__).resolve().parents[1]
MAPS_DIR = _REPO.parent / "shared" / "maps"


def pytest_configure(config):
    where = pathlib.Path(sb2g_jax.__file__).resolve()
    if _REPO in where.parents:
        message = (f"sb2g_jax was imported from the source tree ({where}), not from an installed package; "
                   "install it with pip install '.[dev]' so that a packaging mistake cannot hide")
        if os.environ.get("CI"):
            raise pytest.UsageError(message)
        warnings.warn(message)


def pytest_unconfigure(config):
    if _CACHE is not None:
        shutil.rmtree(_CACHE, ignore_errors=True)


@pytest.fixture(autouse=True, scope="module")
def _release_compiled_programs():
    """Drops every in-memory compiled program after each test file. A process runs many files, each
    compiling its own episode programs; kept all session they only accumulate (in one whole-suite run
    the XLA serializer aborted writing a cache entry late in the run, in a test that passes alone).
    The persistent cache still serves a later file that needs the same program."""
    yield
    jax.clear_caches()
    gc.collect()
