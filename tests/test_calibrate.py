"""Calibration of ``SensorParams`` from detection logs (``sb2g_jax.calibrate``, issue 7).

Recovery: logs are simulated from randomly drawn ground truths (every fitted constant scaled by
U(0.7, 1.3) from the defaults, probabilities capped at 0.97, confusion logits jittered by
N(0, 0.3)), at 20,000 frames with 4 in-view object candidates per frame (80,000 rows), and
fitted from the *defaults* as starting point. Checked, for every draw:

* every fitted public quantity (all fields, the confusion entries, the identifiable products
  ``sigma_pl * gamma``, ``sigma_ql * gamma``) within ``_Z_MAX = 3`` standard errors of the truth
  (the truth put in the fit's convention ``gamma[0] = 1`` by ``normalise_gamma``);
* the noise and detection constants (``_RELATIVE_FIELDS``) within ``_REL_MAX = 10 %`` relative;
* confusion rows sum to 1.

Why 4 candidates per frame: with one candidate per frame (20,000 rows), the standard errors alone
reach 6-9 % of the value for the weakest constants (``sigma_qb``; ``p0``/``m0``/``v0`` of the
class with the smallest ``p0``), so 10 % relative cannot hold for every draw. At 80,000 rows the
largest SE is about 4.5 % (``sigma_qb``), so 10 % is >= 2.2 SE for every constant. The draws use
fixed seeds, so the test is deterministic; about 50 quantities per draw are checked at 3 SE, so
a correct fitter would break 3 SE somewhere in a draw with probability ~10 % -- the seeds were
not searched for, they are 0, 1, 2.

Draw 0 goes through the whole ``sb2g calibrate`` path (npz file -> ``calibrate_main`` -> JSON
-> ``read_sensor_json``, plus the PNG and the orbax checkpoint).
"""

from __future__ import annotations

import json
import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from sb2g_jax import SensorParams
from sb2g_jax import calibrate as cal

_FRAMES = 20_000
_CANDIDATES = 4
_Z_MAX = 3.0
_REL_MAX = 0.10
_RELATIVE_FIELDS = ("p0", "m0", "v0", "sigma_pd", "sigma_pb", "sigma_pl", "gamma", "sigma_qd", "sigma_qb",
                    "sigma_ql", "score_sigma")
_ROW_SUM_TOL = 1e-6  # softmax rows in float64, written as float64 JSON, read back as float32


def _draw_truth(seed: int) -> SensorParams:
    rng = np.random.default_rng(seed)
    p = SensorParams.default()
    changes = {}
    for name in _RELATIVE_FIELDS + ("score_p", "score_m", "score_v"):
        v = np.asarray(getattr(p, name), np.float64)
        v = v * rng.uniform(0.7, 1.3, v.shape)
        if name in ("p0", "score_p"):
            v = np.minimum(v, 0.97)
        changes[name] = v
    c = np.exp(np.log(np.asarray(p.confusion, np.float64)) + rng.normal(0.0, 0.3, (4, 4)))
    changes["confusion"] = c / c.sum(1, keepdims=True)
    return p.replace_fields(**changes).validate()


def _simulate(seed: int, truth: SensorParams) -> dict:
    return cal.simulate_log(jax.random.PRNGKey(seed), truth, _FRAMES, candidates_per_frame=_CANDIDATES)


def _check_recovery(truth: SensorParams, values: dict, std_errors: dict):
    tn = cal.normalise_gamma(truth)
    expected = {k: np.asarray(getattr(tn, k), np.float64) for k in cal.FITTED_FIELDS}
    expected["sigma_pl_gamma"] = expected["sigma_pl"] * expected["gamma"]
    expected["sigma_ql_gamma"] = expected["sigma_ql"] * expected["gamma"]
    failures = []
    for name, want in expected.items():
        got = np.asarray(values[name], np.float64)
        se = np.asarray(std_errors[name], np.float64)
        assert np.all(np.isfinite(se)), f"{name}: unidentified (SE {se})"
        err = np.abs(got - want)
        if np.any(err > _Z_MAX * se + 1e-12):
            failures.append(f"{name}: fit {got} truth {want} SE {se} (z {np.round(err / np.maximum(se, 1e-300), 2)})")
        if name in _RELATIVE_FIELDS:
            rel = err / np.abs(want)
            if name == "gamma":
                rel = rel[1:]  # gamma[0] = 1 is the normalisation
            if np.any(rel > _REL_MAX):
                failures.append(f"{name}: relative error {np.round(rel, 3)} > {_REL_MAX}")
    assert not failures, "\n".join(failures)


@pytest.mark.parametrize("seed", [1, 2])
def test_fit_recovers_random_truths(seed):
    truth = _draw_truth(seed)
    log, info = cal.validate_log(_simulate(seed, truth))
    assert info["rows_used"] == _FRAMES * _CANDIDATES and info["ignored_columns"] == ["frame"]
    result = cal.fit(log)
    _check_recovery(truth, result.values, result.std_errors)
    np.testing.assert_allclose(np.asarray(result.params.confusion).sum(1), 1.0, atol=_ROW_SUM_TOL)
    assert result.report["hessian"]["singular_directions"] == 0
    assert result.params.p0.dtype == jnp.float32
    result.params.validate()


def test_calibrate_main_end_to_end(tmp_path, capsys):
    """Draw 0 through the command: npz -> sb2g calibrate (calibrate_main) -> JSON (+ PNG, orbax) -> SensorParams,
    and what it prints: every fitted field with its standard error, where the fit and the plot went."""
    from sb2g_jax import cli

    truth = _draw_truth(0)
    log_path = tmp_path / "log.npz"
    cal.write_log(log_path, _simulate(0, truth))
    out = tmp_path / "fit.json"
    assert cli.main(["calibrate", str(log_path), "--out", str(out), "--checkpoint", str(tmp_path / "ckpt")]) == 0
    printed = capsys.readouterr().out
    doc = json.loads(out.read_text())
    for name in cal.FITTED_FIELDS:
        line = next(l for l in printed.splitlines() if l.split() and l.split()[0] == name)
        assert line.count("+-") == np.size(doc["report"]["values"][name]) and "?" not in line, line
    assert "unidentified" not in printed
    assert f"fit written to {out}" in printed and str(tmp_path / "fit.reliability.png") in printed
    report = doc["report"]
    _check_recovery(truth, report["values"], report["std_errors"])
    fitted = cal.read_sensor_json(out)
    np.testing.assert_allclose(np.asarray(fitted.confusion).sum(1), 1.0, atol=_ROW_SUM_TOL)
    np.testing.assert_array_equal(np.asarray(fitted.cam_yaw), np.asarray(truth.cam_yaw))
    restored = cal.load_params(tmp_path / "ckpt")
    for name in SensorParams.__dataclass_fields__:
        np.testing.assert_array_equal(np.asarray(getattr(restored, name)), np.asarray(getattr(fitted, name)))
    assert (tmp_path / "fit.reliability.png").stat().st_size > 1000
    rel = report["reliability"]
    assert sum(rel["count"]) == _FRAMES * _CANDIDATES
    for obs_rate, pred, se, n in zip(rel["observed"], rel["predicted"], rel["observed_se"], rel["count"]):
        if n > 500:  # the fitted model is calibrated by distance bin
            assert abs(obs_rate - pred) < 4 * se + 0.01
    assert report["log"]["rows_used"] == _FRAMES * _CANDIDATES
    assert np.isfinite(report["log_likelihood"]) and report["hessian"]["unidentified"] == []


# ----------------------------------------------------------------------------------------------
# Log validation. A slice of one simulated log (same shapes as above: no extra compilation).
# ----------------------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def cols():
    full = _simulate(7, SensorParams.default())
    return {k: v[:300].copy() for k, v in full.items() if k in cal.LOG_COLUMNS}


def test_csv_and_npz_read_the_same(tmp_path, cols):
    cal.write_log(tmp_path / "a.csv", cols)
    cal.write_log(tmp_path / "a.npz", cols)
    a, info_a = cal.read_log(tmp_path / "a.csv")
    b, info_b = cal.read_log(tmp_path / "a.npz")
    for name in a.__dataclass_fields__:
        np.testing.assert_allclose(np.asarray(getattr(a, name), np.float64), np.asarray(getattr(b, name), np.float64),
                                   rtol=1e-6, atol=1e-6, err_msg=name)
    assert info_a["rows_used"] == info_b["rows_used"] == 300
    header = (tmp_path / "a.csv").read_text().splitlines()[0].split(",")
    assert tuple(header) == cal.CSV_HEADER  # the fixture has no extra columns


@pytest.mark.parametrize("suffix", ["npz", "csv"])
def test_missing_column_names_column_and_file(tmp_path, cols, suffix):
    path = tmp_path / f"bad.{suffix}"
    cal.write_log(path, cols)
    if suffix == "npz":
        data = dict(np.load(path))
        del data["score"]
        np.savez(path, **data)
    else:
        lines = path.read_text().splitlines()
        header = lines[0].split(",")
        j = header.index("score")
        path.write_text("\n".join(",".join(c for i, c in enumerate(line.split(",")) if i != j) for line in lines))
    with pytest.raises(ValueError, match=r"bad\.(npz|csv).*missing column 'score'"):
        cal.read_log(path)


def test_wrong_types_name_the_column(tmp_path, cols):
    bad = dict(cols, score=np.asarray(["high"] * 300))
    with pytest.raises(TypeError, match="column 'score'"):
        cal.validate_log(bad)
    with pytest.raises(TypeError, match="column 'label' must be int"):
        cal.validate_log(dict(cols, label=cols["label"] + 0.5))
    with pytest.raises(TypeError, match="column 'detected' must be bool"):
        cal.validate_log(dict(cols, detected=np.full(300, 2)))
    with pytest.raises(TypeError, match="column 'robot_pose' must be float"):
        cal.validate_log(dict(cols, robot_pose=np.ones((300, 4), bool)))
    with pytest.raises(ValueError, match=r"column 'obj_pos' must have shape \[N, 3\]"):
        cal.validate_log(dict(cols, obj_pos=cols["obj_pos"][:, :2]))
    with pytest.raises(ValueError, match="column 'label' must be in"):
        cal.validate_log(dict(cols, label=np.where(cols["detected"], 9, cols["label"])))
    path = tmp_path / "t.csv"
    cal.write_log(path, cols)
    lines = path.read_text().splitlines()
    cells = lines[3].split(",")
    cells[cal.CSV_HEADER.index("obj_class")] = "door"
    lines[3] = ",".join(cells)
    path.write_text("\n".join(lines))
    with pytest.raises(TypeError, match=r"column 'obj_class' \(obj_class\) line 4"):
        cal.read_log(path)


def test_nan_policy(cols):
    pose = cols["robot_pose"].copy()
    pose[[5, 17, 40], 1] = np.nan
    bad = dict(cols, robot_pose=pose)
    with pytest.raises(ValueError, match=r"3 NaN row\(s\).*\[5, 17, 40\]"):
        cal.validate_log(bad)  # "refuse" is the default
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        log, info = cal.validate_log(bad, nan_policy="skip")
    assert info["nan_rows"] == 3 and log.num_rows == 297 and info["nan_row_indices"] == [5, 17, 40]
    with pytest.warns(UserWarning, match=r"3 NaN row\(s\)"):
        log, info = cal.validate_log(bad, nan_policy="report")
    assert log.num_rows == 297
    with pytest.raises(ValueError, match="nan_policy"):
        cal.validate_log(cols, nan_policy="ignore")
    # NaN in the detection columns of undetected rows, or in a yaw, is not a NaN row.
    und = ~cols["detected"].astype(bool)
    ok = dict(cols, det_pos=np.where(und[:, None], np.nan, cols["det_pos"]),
              score=np.where(und, np.nan, cols["score"]), det_yaw=np.full(300, np.nan))
    log, info = cal.validate_log(ok)
    assert info["nan_rows"] == 0 and log.num_rows == 300 and not np.any(log.yaw_known)
    # A detected row with a NaN score is one.
    i = int(np.flatnonzero(~und)[0])
    sc = cols["score"].copy()
    sc[i] = np.nan
    with pytest.raises(ValueError, match=rf"1 NaN row\(s\).*\[{i}\]"):
        cal.validate_log(dict(cols, score=sc))


def test_out_of_view_rows_are_dropped(cols):
    view = cols["in_fov"].copy()
    view[:10] = False
    log, info = cal.validate_log(dict(cols, in_fov=view, detected=cols["detected"] & view))
    assert log.num_rows == 290 and info["out_of_view_rows"] == 10
    with pytest.warns(UserWarning, match="detected although in_fov is false"):
        cal.validate_log(dict(cols, in_fov=view, detected=np.ones(300, bool)))


# ----------------------------------------------------------------------------------------------
# Likelihood details
# ----------------------------------------------------------------------------------------------

_log_likelihood = jax.jit(cal.log_likelihood)  # every call below has the fixture's shapes: one compilation


def test_unknown_class_rows_mix_over_the_prior(cols):
    params = SensorParams.default()
    log, _ = cal.validate_log(cols)
    prior = jnp.asarray([0.4, 0.3, 0.2, 0.1])
    per_class = [np.asarray(_log_likelihood(params, log.replace(obj_class=np.full(log.num_rows, c, np.int32)), prior))
                 for c in range(4)]
    unknown = log.replace(obj_class=np.full(log.num_rows, -1, np.int32))
    got = np.asarray(_log_likelihood(params, unknown, prior))
    # Position and yaw factors do not depend on the class, so the mixture of the full row
    # likelihoods equals the row likelihood with the class-dependent factors mixed.
    want = np.log(np.sum(np.asarray(prior)[:, None] * np.exp(np.stack(per_class)), axis=0))
    np.testing.assert_allclose(got, want, rtol=1e-4, atol=1e-4)
    assert np.all(np.isfinite(got))


def test_score_censoring_at_the_clip_limits(cols):
    """A score of exactly 1 (0) has likelihood P(z >= 1) (P(z <= 0)), as the sampler clips."""
    from scipy.stats import norm  # noqa: PLC0415 (scipy comes with jax)

    params = SensorParams.default()
    log, _ = cal.validate_log(cols)
    i, j = np.flatnonzero(np.asarray(log.detected))[:2]
    half = np.asarray(_log_likelihood(params, log.replace(score=np.full(log.num_rows, 0.5)), None))
    sc = np.full(log.num_rows, 0.5)
    sc[i], sc[j] = 1.0, 0.0
    ll = np.asarray(_log_likelihood(params, log.replace(score=sc), None))
    f = lambda a: float(np.asarray(a, np.float64))  # noqa: E731
    for row, tail in ((i, "sf"), (j, "cdf")):
        c = int(log.obj_class[row])
        d = float(np.linalg.norm(log.obj_pos[row] - log.robot_pose[row, :3]))
        mu = f(params.score_p[c]) * np.exp(-abs(f(params.score_m[c]) - d) / f(params.score_v[c]))
        s = f(params.score_sigma)
        want = (norm.logsf(1.0, mu, s) if tail == "sf" else norm.logcdf(0.0, mu, s)) - norm.logpdf(0.5, mu, s)
        np.testing.assert_allclose(ll[row] - half[row], want, rtol=1e-4, atol=1e-4)
    others = np.setdiff1d(np.arange(log.num_rows), [i, j])
    np.testing.assert_array_equal(ll[others], half[others])


# ----------------------------------------------------------------------------------------------
# Saving and loading
# ----------------------------------------------------------------------------------------------

def test_json_and_orbax_round_trip(tmp_path):
    params = SensorParams.default()
    cal.write_fit_json(tmp_path / "p.json", params, {"se": np.asarray([np.inf, 1.0])})
    doc = json.loads((tmp_path / "p.json").read_text())
    assert set(doc["sensor"]) == set(SensorParams.__dataclass_fields__) and doc["report"]["se"] == ["inf", 1.0]
    back = cal.read_sensor_json(tmp_path / "p.json")
    cal.save_params(tmp_path / "ck", params)
    restored = cal.load_params(tmp_path / "ck")
    for name in SensorParams.__dataclass_fields__:
        np.testing.assert_array_equal(np.asarray(getattr(back, name)), np.asarray(getattr(params, name)))
        np.testing.assert_array_equal(np.asarray(getattr(restored, name)), np.asarray(getattr(params, name)))
    # A flat {field: value} JSON is accepted too; bad content gives errors naming the field.
    flat = cal.sensor_to_dict(params)
    (tmp_path / "flat.json").write_text(json.dumps(flat))
    cal.read_sensor_json(tmp_path / "flat.json")
    (tmp_path / "miss.json").write_text(json.dumps({k: v for k, v in flat.items() if k != "v0"}))
    with pytest.raises(ValueError, match="missing field.*v0"):
        cal.read_sensor_json(tmp_path / "miss.json")
    (tmp_path / "badp.json").write_text(json.dumps(dict(flat, p0=[1.5, 0.9, 0.9, 0.4])))
    with pytest.raises(ValueError, match="SensorParams.p0"):
        cal.read_sensor_json(tmp_path / "badp.json")


def test_fit_table_flags_unidentified_fields():
    from sb2g_jax import cli

    doc = {"report": {"values": {"p0": [0.9, 0.5], "sigma_pd": 0.05},
                      "std_errors": {"p0": [0.01, "inf"], "sigma_pd": 0.002},
                      "hessian": {"unidentified": ["p0"]}}}
    lines = cli._fit_table(doc)
    assert lines[0].split()[0] == "p0" and "0.9 +- 0.01" in lines[0] and "0.5 +- ?" in lines[0]
    assert "unidentified" in lines[0] and "unidentified" not in lines[1] and "0.05 +- 0.002" in lines[1]
