"""Smoke test of every benchmark at a tiny size, so that none of them rots (issue 21).

The runner's parts that ``test_cli.test_bench_tiny`` does not run (peak, entropy, sim), with
``--json``, ``--record`` (into a copy of RESULTS.md) and ``--curves``; then each benchmarks/ script
that has a tiny mode (bench_belief, bench_planner, bench_sim, bench_planner_peers,
bench_kernel_variants, bench_certificate) in this process. Speeds are not
asserted (benchmarks measure them); the tests check that every part runs, that its rows are
complete and finite where they must be, and that the files appear.

Not covered here (no tiny mode; each runs whole closed-loop episodes): profile_parts, profile_ops, bench_search_fraction,
profile_decide, memory_estimate, bench_search_where, check_batched_loop and the study_* scripts; the episode part
runs in test_cli.

Tolerances: none; the parts check their own results (JAX against NumPy) and raise when they differ.
"""

import importlib.util
import json
import math
import pathlib

import jax
import numpy as np
import pytest

from sb2g_jax import belief as bel
from sb2g_jax import bench, cli

_BENCH_DIR = pathlib.Path(__file__).resolve().parents[1] / "benchmarks"
_TINY = ["--belief-batch", "64", "--reps", "2", "--entropy-sequences", "8", "--entropy-horizon", "2",
         "--entropy-samples", "4", "--numpy-max-entropy", "8", "--sim-batch", "1", "--sim-steps", "1",
         "--peak-mb", "4", "--peak-matmul", "64", "--repeats", "1"]


def _script(name):
    spec = importlib.util.spec_from_file_location(f"bench_script_{name}", _BENCH_DIR / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_runner_parts_json_record_curves(tmp_path, capsys, monkeypatch):
    results = tmp_path / "RESULTS.md"
    results.write_text("# Benchmark results\n")
    monkeypatch.setattr(bench, "RESULTS_MD", results)
    out = tmp_path / "rows.json"
    argv = ["bench", "--parts", "peak,belief,entropy", *_TINY, "--json", str(out), "--record",
            "--curves", str(tmp_path / "curves")]
    assert cli.main(argv) == 0
    rows = json.loads(out.read_text())["rows"]
    # The simulator at batch 1 (one compile; its curve would compile more batch sizes).
    assert cli.main(["bench", "--parts", "peak,sim", *_TINY, "--json", str(out)]) == 0
    rows += [r for r in json.loads(out.read_text())["rows"] if r["benchmark"] == "sim"]
    assert {r["benchmark"] for r in rows} == {"peak", "belief", "entropy", "sim"}
    for r in rows:
        assert set(r) >= {"benchmark", "metric", "device", "value", "unit", "baseline", "baseline_value", "ratio"}
        assert r["device"] == bench.device_name() and r["value"] is not None and r["value"] > 0, r
    # Every roofline has a binding resource and fractions of the peaks measured in this run.
    for b in ("belief", "entropy", "sim"):
        roof = [r for r in rows if r["benchmark"] == b and r["metric"].startswith("roofline")]
        assert len(roof) == 2 and sum("(binding)" in r["metric"] for r in roof) == 1, roof
        assert all(r["ratio"] is not None and 0 < r["ratio"] for r in roof), roof
    assert "sb2g bench" in results.read_text() and "jaxlib" in results.read_text()
    assert "sb2g bench --parts peak,belief,entropy " in results.read_text()
    pngs = sorted(p.name for p in (tmp_path / "curves").iterdir())
    assert pngs == ["belief_batch.png", "entropy_K.png", "entropy_S.png", "entropy_T.png"]
    assert all((tmp_path / "curves" / p).read_bytes()[:4] == b"\x89PNG" for p in pngs)


@pytest.mark.parametrize("argv,needle", [
    (["bench", "--parts", "peak,gpu"], "parts"),
    (["bench", "--entropy-samples", "0"], "entropy-samples"),
    (["bench", "--peak-mb", "0"], "peak-mb"),
    (["bench", "--json", "rows.txt"], ".json"),
])
def test_bad_bench_flags(argv, needle, capsys):
    assert cli.main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and needle in err[0], err


def test_belief_bytes_match_the_arrays_and_flops_are_xla_counted():
    """The compulsory byte count is the inputs and outputs of one update (shapes from the code), and
    XLA's cost analysis of the batched update moves at least that many bytes per update."""
    n = 32
    host = bench.belief_batch(n, 0, np.float32)
    per_in = sum(x[0].nbytes for x in host)
    per_out = sum(x[0].nbytes for x in host[:3])
    assert bench.roofline_belief(4) == per_in + per_out == 164
    from sb2g_jax import SensorParams
    params = SensorParams.default()
    fn = jax.jit(jax.vmap(lambda *a: bel.detection_update(*a, params)))
    cost = bench._cost(fn.lower(*host).compile())
    assert cost["bytes accessed"] / n >= bench.roofline_belief(4)
    assert cost["flops"] / n > 100  # a Kalman update and a four-class Bayes update: hundreds of FLOP


def test_entropy_bytes_count():
    # S = 1, T = 1, K = 1: belief 3 + 9 + 4, one pose 4, uniforms 2, output 1: 23 words.
    assert bench.roofline_entropy(1, 1, 1) == 4 * 23
    assert math.isclose(bench.roofline_entropy(10, 8, 32), 4 * (16 + 320 + 32 * 9 + 10) / (10 * 8 * 32))


def test_scripts_tiny(capsys):
    _script("bench_belief").main(["--sizes", "64", "--reps", "2", "--repeats", "1"])
    _script("bench_planner").main(["--quick", "--entropy-batches", "8", "--horizon", "2", "--samples", "4",
                                   "--trees", "2x2", "--search-instances", "1", "--repeats", "1",
                                   "--node-budget", "8", "--expansion-batch", "4", "--frontier", "64",
                                   "--beam-width", "2"])
    _script("bench_sim").main(["--sizes", "1", "--steps", "1"])
    text = capsys.readouterr().out
    assert "| 6e+01 |" in text  # bench_belief's row
    assert "expected_entropy throughput" in text and "search latency" in text
    assert "bench_sim on" in text and "| 1 |" in text


def test_planner_peers_tiny(capsys):
    """Every planner of bench_planner_peers at n=3, T=2 (mctx / POUCT rows only where installed)."""
    have = {m: importlib.util.find_spec(m) is not None for m in ("mctx", "pomdp_py")}
    _script("bench_planner_peers").main(["--configs", "3:2:4:8", "--instances", "2", "--pouct-budgets", "0.01",
                                         "--expansion-batch", "4", "--frontier", "64", "--beam-width", "2",
                                         "--no-beam", "--fixed-sizes", "16,8,8", "--chunk", "8"])
    text = capsys.readouterr().out
    assert "### Planner peers: n=3, T=2" in text and "| bnb (budget 8) | 100% |" in text, text
    rows = [line for line in text.splitlines() if line.startswith("| ") and not line.startswith("| planner")]
    names = ["bnb", "random shooting", "CEM", "mctx Gumbel MuZero", "POUCT"]
    assert len(rows) == len(names), rows
    for name in names:
        (r,) = [r for r in rows if r[2:].startswith(name)]
        installed = {"mctx Gumbel MuZero": have["mctx"], "POUCT": have["pomdp_py"]}.get(name, True)
        assert ("not installed: pip install '.[bench]'" in r) != installed, r
        if installed:  # every planner's plan is feasible, so its gap is finite
            assert "inf" not in r.split("|")[3], r
    assert "Exhaustive optimum (n^T = 9)" in text


def test_kernel_variants_tiny(capsys):
    """Every belief and entropy variant of bench_kernel_variants at a tiny size; the script itself
    fails (returns 1) when a variant disagrees with its baseline beyond --tol."""
    assert _script("bench_kernel_variants").main(["--cpu", "--belief-batch", "64", "--reps", "2", "--entropy-sequences",
                                                  "8", "--entropy-horizon", "2", "--entropy-samples", "4",
                                                  "--repeats", "1", "--rounds", "1", "--peak-mb", "4"]) == 0
    text = capsys.readouterr().out
    for name in ("main: vmap, Cholesky Kalman", "library: vmap detection_update", "SoA detection_update_soa", "SoA, Cholesky",
                 "gathers, shift per step", "library: accumulated, no gathers", "no gathers, shift per step"):
        (row,) = [r for r in text.splitlines() if r.startswith(f"| {name} |")]
        rate = float(row.split("|")[2])
        assert rate > 0 and math.isfinite(rate), row


def test_certificate_tiny(capsys):
    """bench_certificate at n=3, T=2, one variant (the baseline, ratio 1.00x) with its certified count; the
    variant parser splits at commas outside brackets and refuses a field PlannerConfig lacks."""
    mod = _script("bench_certificate")
    assert mod.parse_variant("fill_scale=0,tangent_scales=(1.0, 0.7)") == {"fill_scale": 0, "tangent_scales": (1.0, 0.7)}
    assert mod.parse_variant("default") == {}
    tiny = ["--config", "3:2:4:8", "--instances", "2", "--repeats", "1",
            "--set", "expansion_batch=4,frontier_capacity=64,beam_width=2,dive_batch=2,shooting_samples=8"]
    with pytest.raises(SystemExit):
        mod.main(tiny + ["--variants", "no_such_field=1"])
    capsys.readouterr()
    rows = mod.main(tiny + ["--variants", "fill_scale=0,tangent_scales=(1.0,)"])
    text = capsys.readouterr().out
    assert "### bnb certificate: n=3, T=2, K=4, node budget 8, 2 instances" in text, text
    assert "| fill_scale=0,tangent_scales=(1.0,) |" in text and "| 1.00x |" in text, text
    assert len(rows) == 1 and np.all(np.isfinite(rows[0]["gaps"])) and np.all(rows[0]["gaps"] >= -1e-4)
