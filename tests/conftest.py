"""Shared test setup. Tests run against the installed package, not the source tree."""

import os
import pathlib
import warnings

import pytest

import sb2g_jax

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
