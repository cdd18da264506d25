"""The public API: every exported name imports, and the package is the installed one."""

import importlib

import sb2g_jax


def test_all_names_import():
    for name in sb2g_jax.__all__:
        assert hasattr(sb2g_jax, name), name


def test_module_all_names_exist():
    for mod_name in ("config", "grid", "observation", "belief", "world", "sim", "mapping", "entropy", "bnb",
                     "active_search", "navigation", "calibrate", "collect", "graph", "behaviors",
                     "episode", "study", "checks", "compile_cache", "outputs", "distributed"):
        mod = importlib.import_module(f"sb2g_jax.{mod_name}")
        for name in mod.__all__:
            assert hasattr(mod, name), f"{mod_name}.{name}"


def test_cli_demo_runs(capsys):
    from sb2g_jax import cli

    assert cli.main(["demo", "--belief", "--seed", "1"]) == 0
    out = capsys.readouterr().out
    assert "final slot" in out


def test_import_is_lazy():
    """``import sb2g_jax`` loads no JAX (the sb2g command answers --help and bad flags without it)."""
    import subprocess
    import sys

    code = "import sys, sb2g_jax, sb2g_jax.cli; print('jax' in sys.modules)"
    assert subprocess.run([sys.executable, "-c", code], capture_output=True, text=True).stdout.strip() == "False"
