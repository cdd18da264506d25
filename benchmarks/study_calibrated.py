"""Calibrated vs true sensor model in the SB2G study (issue 7): does the fit change the result?

Claim checked: running the robot's belief with the parameters fitted by ``sb2g calibrate``
instead of the true ones changes the sb2g study's objects-inspected at 700 s by less than its
95% interval.

Steps:

1. true ``SensorParams``: ``SensorParams.default()`` or ``--sensor TRUE.json``;
2. a detection log of ``--frames`` sensing frames from the MJX simulator on the default office
   (``collect.collect``; world ``office(PRNGKey(seed))``, key ``PRNGKey(seed + 1)``, i.e. the log of
   ``sb2g collect --frames F --seed S``), sampled from the true model;
3. the maximum-likelihood fit (``calibrate.fit``), started from ``--init`` (default ``perturbed``:
   the true constants moved by a fixed amount, so the optimiser must find them; ``default`` starts
   at ``SensorParams.default()`` as ``sb2g calibrate`` does); printed: fit time, log-likelihood of
   the fit and of the truth, fitted vs true main constants with standard errors;
4. the sb2g method on ``--episodes`` default offices of ``--duration`` s, twice, as the library's
   study (``study.run_study``, the worlds and episode keys of ``sb2g study --seed S``; folders
   ``study_true`` and ``study_fitted`` under ``--out``): once with the robot's belief using the true
   parameters, once the fitted ones. The simulated detector always uses the TRUE parameters
   (``run_study(..., sensor=true, belief_sensor=...)``). The models are traced arguments of the
   study's compiled programs, so the second condition reuses the first one's compilation;
5. a markdown table per condition (inspected mean and 95% half-width, false inspections, path
   length, failures, wall time), the difference of means with the verdict
   ``|diff| < CI half-width of the true-params run``, and the paired 95% interval of the per-episode
   differences (the worlds and keys are shared, so the paired interval is the sharper test).

Intervals: normal approximation, mean +- 1.96 sd / sqrt(n) (sd with ddof=1), as ``sb2g study``.

Needs ``episode.run_episode(..., belief_params=...)``: the robot's sensor model (belief update,
planner, camera coverage) separate from the simulator's. Without it the script stops with a clear
error before doing any work (``--fit-only`` still runs steps 1-3).

Usage:
  PYTHONPATH=. python benchmarks/study_calibrated.py --frames 2000 --episodes 2 --duration 20   # CPU smoke run
  python benchmarks/study_calibrated.py --frames 20000 --episodes 20 --duration 700 --out runs/calibrated  # GPU
  python benchmarks/study_calibrated.py --fit-only --frames 20000                                 # steps 1-3 only
"""

from __future__ import annotations

import argparse
import csv
import datetime
import inspect
import json
import math
import pathlib
import shlex
import sys
import tempfile
import time

import jax
import jax.numpy as jnp
import numpy as np

from sb2g_jax import calibrate as cal
from sb2g_jax import collect as col
from sb2g_jax import episode as ep
from sb2g_jax import measure
from sb2g_jax import study
from sb2g_jax import world as wd
from sb2g_jax.config import SensorParams

METHOD = "sb2g"
_CLASS_NAMES = ("extinguisher", "door", "stairs", "other")
_PER_CLASS = ("p0", "m0", "v0", "sigma_pl_gamma", "sigma_ql_gamma", "score_p", "score_m", "score_v")
_SCALARS = ("sigma_pd", "sigma_pb", "sigma_qd", "sigma_qb", "score_sigma")


def jsonable(x):
    """JSON-ready copy: numpy to lists, non-finite floats to null."""
    if isinstance(x, dict):
        return {k: jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [jsonable(v) for v in x]
    if isinstance(x, (np.ndarray, np.generic)):
        return jsonable(np.asarray(x).tolist())
    if isinstance(x, float) and not math.isfinite(x):
        return None
    return x


def say(*a):
    print(*a, flush=True)


# ----------------------------------------------------------------------------------------------
# Parameters
# ----------------------------------------------------------------------------------------------

def as_f32(params: SensorParams) -> SensorParams:
    """Every leaf a strongly typed float32 array, so true and fitted share one compilation."""
    return jax.tree_util.tree_map(lambda x: jnp.asarray(np.asarray(x, np.float32)), params)


def perturbed(params: SensorParams) -> SensorParams:
    """A fixed, valid start point away from ``params``: positive constants x1.3, probabilities
    0.5 lower in logit, confusion mixed 30% towards uniform (the fit starts the confusion at the
    log's label frequencies anyway). The camera layout is kept."""
    def logit_down(p):
        p = np.clip(np.asarray(p, np.float64), 1e-6, 1 - 1e-6)
        return 1.0 / (1.0 + np.exp(-(np.log(p) - np.log1p(-p) - 0.5)))

    f = lambda x: jnp.asarray(np.asarray(x, np.float32))  # noqa: E731
    s = lambda name: f(1.3 * np.asarray(getattr(params, name), np.float64))  # noqa: E731
    l = params.num_classes
    conf = 0.7 * np.asarray(params.confusion, np.float64) + 0.3 / l
    return params.replace(
        p0=f(logit_down(params.p0)), m0=s("m0"), v0=s("v0"), sigma_pd=s("sigma_pd"), sigma_pb=s("sigma_pb"),
        sigma_pl=s("sigma_pl"), gamma=s("gamma"), sigma_qd=s("sigma_qd"), sigma_qb=s("sigma_qb"),
        sigma_ql=s("sigma_ql"), confusion=f(conf), score_sigma=s("score_sigma"), score_p=f(logit_down(params.score_p)),
        score_m=s("score_m"), score_v=s("score_v")).validate()


def public_values(params: SensorParams) -> dict:
    """The fit's reported quantities for ``params`` (``gamma[0] = 1`` convention), as numpy."""
    p = cal.normalise_gamma(params)
    out = {k: np.asarray(getattr(p, k), np.float64) for k in cal.FITTED_FIELDS}
    out["sigma_pl_gamma"] = np.asarray(p.sigma_pl * p.gamma, np.float64)
    out["sigma_ql_gamma"] = np.asarray(p.sigma_ql * p.gamma, np.float64)
    return out


def total_log_likelihood(params: SensorParams, log: cal.DetectionLog, class_prior=None) -> float:
    with jax.enable_x64(True):
        f64 = lambda x: jnp.asarray(x, jnp.float64) if np.asarray(x).dtype.kind == "f" else jnp.asarray(x)  # noqa: E731
        p = jax.tree_util.tree_map(f64, params)
        lg = jax.tree_util.tree_map(f64, log)
        prior = None if class_prior is None else f64(class_prior)
        return float(jnp.sum(jax.jit(cal.log_likelihood)(p, lg, prior)))


def fit_table(true_v: dict, fit_v: dict, se: dict) -> tuple[list[str], tuple[float, str]]:
    """Markdown lines ``true / fitted +- SE`` and the largest ``|fitted - true| / SE``."""
    worst = (0.0, "-")

    def cell(name, i=None):
        nonlocal worst
        t, v, e = (np.asarray(d[name], np.float64) for d in (true_v, fit_v, se))
        if i is not None:
            t, v, e = t[i], v[i], e[i]
        z = abs(float(v) - float(t)) / float(e) if np.isfinite(e) and e > 0 else math.nan
        if np.isfinite(z) and z > worst[0]:
            worst = (z, name if i is None else f"{name}[{_CLASS_NAMES[i]}]")
        err = f"{float(e):.3f}" if np.isfinite(e) else "inf"
        return f"{float(t):.3f} / {float(v):.3f} ± {err}"

    lines = ["| constant (true / fitted ± SE) | " + " | ".join(_CLASS_NAMES) + " |",
             "|---|" + "---|" * len(_CLASS_NAMES)]
    for name in _PER_CLASS:
        lines.append(f"| {name} | " + " | ".join(cell(name, i) for i in range(len(_CLASS_NAMES))) + " |")
    conf = "confusion[other, ·]"
    t, v, e = (np.asarray(d["confusion"], np.float64)[-1] for d in (true_v, fit_v, se))
    lines.append(f"| {conf} | " + " | ".join(
        f"{t[i]:.3f} / {v[i]:.3f} ± {e[i]:.3f}" if np.isfinite(e[i]) else f"{t[i]:.3f} / {v[i]:.3f} ± inf"
        for i in range(len(_CLASS_NAMES))) + " |")
    for name in _SCALARS:
        lines.append(f"| {name} | {cell(name)} |" + " |" * (len(_CLASS_NAMES) - 1))
    # The worst z over every fitted quantity (not only the rows shown).
    for name in fit_v:
        if name not in true_v:
            continue
        t, v, e = (np.asarray(d[name], np.float64).ravel() for d in (true_v, fit_v, se))
        ok = np.isfinite(e) & (e > 0)
        if ok.any():
            z = np.where(ok, np.abs(v - t) / np.where(ok, e, 1.0), 0.0)
            j = int(np.argmax(z))
            if z[j] > worst[0]:
                worst = (float(z[j]), f"{name}.flat[{j}]")
    return lines, worst


# ----------------------------------------------------------------------------------------------
# Episodes
# ----------------------------------------------------------------------------------------------

def supports_belief_params() -> bool:
    return "belief_params" in inspect.signature(ep.run_episode).parameters


def ci95(x) -> tuple[float, float]:
    return measure.interval95(x)


# ----------------------------------------------------------------------------------------------
# Main
# ----------------------------------------------------------------------------------------------

def parse_args(argv):
    doc = __doc__
    ap = argparse.ArgumentParser(description=doc.splitlines()[0], epilog=doc[doc.index("Usage:"):],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sensor", default=None, metavar="TRUE.json",
                    help="true SensorParams JSON (default: SensorParams.default())")
    ap.add_argument("--frames", type=int, default=20000, help="sensing frames in the detection log (default 20000)")
    ap.add_argument("--episodes", type=int, default=20, help="episodes (default offices) per condition (default 20)")
    ap.add_argument("--duration", type=float, default=700.0, help="seconds per episode (default 700)")
    ap.add_argument("--seed", type=int, default=0,
                    help="seed of the log (as sb2g collect --seed) and of the study (as sb2g study --seed); default 0")
    ap.add_argument("--init", default="perturbed",
                    help="fit start: 'perturbed' (default), 'default' (SensorParams.default(), as sb2g calibrate) "
                         "or a SensorParams JSON")
    ap.add_argument("--max-steps", dest="max_steps", type=int, default=2000, help="adam steps at most (default 2000)")
    ap.add_argument("--fit-only", dest="fit_only", action="store_true", help="stop after the fit (steps 1-3)")
    ap.add_argument("--out", default=None, metavar="DIR",
                    help="also write DIR/fit.json (sb2g --sensor format + report) and DIR/results.json")
    args = ap.parse_args(argv)

    if args.frames < 1:
        ap.error(f"--frames must be >= 1, got {args.frames}")
    if args.episodes < 2:
        ap.error(f"--episodes must be >= 2 (a 95% interval needs two episodes), got {args.episodes}")
    if not (math.isfinite(args.duration) and args.duration > 0):
        ap.error(f"--duration must be > 0 seconds, got {args.duration}")
    if args.seed < 0:
        ap.error(f"--seed must be >= 0, got {args.seed}")
    if args.max_steps < 1:
        ap.error(f"--max-steps must be >= 1, got {args.max_steps}")
    for flag, path in (("--sensor", args.sensor),
                       ("--init", None if args.init in ("perturbed", "default") else args.init)):
        if path is not None and not pathlib.Path(path).is_file():
            ap.error(f"{flag}: no such file: {path}")
    if args.out is not None and pathlib.Path(args.out).exists() and not pathlib.Path(args.out).is_dir():
        ap.error(f"--out {args.out} exists and is not a directory")
    try:
        args.config = ep.EpisodeConfig(duration=float(args.duration)).validate()
    except ValueError as err:
        ap.error(f"--duration: {err}")
    if args.config.num_decisions < 1:
        ap.error(f"--duration {args.duration} s is shorter than one decision period "
                 f"({args.config.planner.dt} s)")
    def read(flag, path):
        try:
            return cal.read_sensor_json(path).validate()
        except (ValueError, TypeError, KeyError) as err:  # json.JSONDecodeError is a ValueError
            ap.error(f"{flag} {path}: not a SensorParams JSON ({err})")

    args.true = SensorParams.default() if args.sensor is None else read("--sensor", args.sensor)
    if args.true.num_classes != len(_CLASS_NAMES):
        ap.error(f"--sensor {args.sensor}: {args.true.num_classes} classes, the episode needs {len(_CLASS_NAMES)}")
    if args.init == "perturbed":
        args.init_params = perturbed(args.true)
    elif args.init == "default":
        args.init_params = SensorParams.default()
    else:
        args.init_params = read("--init", args.init)
    if not args.fit_only and not supports_belief_params():
        ap.error("sb2g_jax.episode.run_episode has no 'belief_params' keyword, so the robot's belief cannot use "
                 "the fitted parameters while the simulator keeps the true ones; add it to run_episode/decide "
                 "(belief update, planner and camera coverage use it, sim.step keeps 'params') or pass --fit-only")
    return args


def main(argv=None) -> int:
    args = parse_args(argv)
    command = "python " + " ".join(shlex.quote(a) for a in [sys.argv[0], *(sys.argv[1:] if argv is None else argv)])
    dev = jax.devices()[0]
    say(f"study_calibrated on {dev.device_kind} ({jax.default_backend()}, {jax.device_count()} device(s), "
        f"jax {jax.__version__}), {datetime.datetime.now().isoformat(timespec='seconds')}")
    say(f"command: {command}")
    say(f"sb2g_jax: {pathlib.Path(ep.__file__).parent}")
    true = as_f32(args.true)
    say(f"true sensor: {'SensorParams.default()' if args.sensor is None else args.sensor}; fit start: {args.init}")

    # (2) Detection log from the simulator, default office.
    log_world = wd.office(jax.random.PRNGKey(args.seed))
    say(f"\n## 1. Detection log: {args.frames} frames on office(PRNGKey({args.seed}))")
    t0 = time.perf_counter()
    columns = col.collect(log_world, jax.random.PRNGKey(args.seed + 1), true, args.frames, out=say)
    t_collect = time.perf_counter() - t0
    log, info = cal.validate_log(columns, source="collect", nan_policy="refuse", num_classes=true.num_classes)
    per_class = np.bincount(np.asarray(log.obj_class), minlength=true.num_classes)
    say(f"log: {log.num_rows} in-view rows, {int(np.asarray(log.detected).sum())} detections, rows per class "
        f"{dict(zip(_CLASS_NAMES, per_class.tolist()))}; collected in {t_collect:.1f} s")

    # (3) Fit.
    say(f"\n## 2. Fit (calibrate.fit, max {args.max_steps} adam steps + Newton)")
    t0 = time.perf_counter()
    result = cal.fit(log, init=args.init_params, max_steps=args.max_steps)
    t_fit = time.perf_counter() - t0
    fitted = as_f32(result.params)
    ll_true = total_log_likelihood(true, log, result.class_prior)
    opt = result.report["optimizer"]
    say(f"fit time {t_fit:.1f} s (adam {opt['steps']} steps in {opt['seconds_adam']:.1f} s, "
        f"{len(opt['newton_steps'])} Newton steps; compile included)")
    say(f"log-likelihood: fitted {result.log_likelihood:.1f}, true {ll_true:.1f} "
        f"(fitted - true = {result.log_likelihood - ll_true:+.1f}; >= 0 expected for a maximum)")
    unidentified = result.report["hessian"]["unidentified"]
    if unidentified:
        say(f"not identified by this log (some SE inf; more frames help): {', '.join(unidentified)}")
    lines, worst = fit_table(public_values(args.true), result.values, result.std_errors)
    say("")
    for line in lines:
        say(line)
    say(f"\nlargest |fitted - true| / SE over all fitted quantities: {worst[0]:.2f} ({worst[1]})")
    out_dir = None if args.out is None else pathlib.Path(args.out)
    if out_dir is not None:
        out_dir.mkdir(parents=True, exist_ok=True)
        report = dict(result.report)
        report.update(log=info, values=result.values, std_errors=result.std_errors)
        cal.write_fit_json(out_dir / "fit.json", result.params, report)
        say(f"wrote {out_dir / 'fit.json'}")
    if args.fit_only:
        return 0

    # (4) The study, twice, same worlds and keys, one compilation: sb2g's own study (run_study) with
    # the true detector and the robot believing in the true or the fitted model.
    spec = study.StudySpec(methods=(METHOD,), episodes=args.episodes, duration=float(args.duration), seed=args.seed,
                           batch_size=args.episodes)
    say(f"\n## 3. Study: {METHOD} on {args.episodes} offices x {args.duration:.0f} s "
        f"(study.run_study, worlds and keys of sb2g study --seed {args.seed}); detector always uses the true parameters")
    if jax.tree_util.tree_structure(true) != jax.tree_util.tree_structure(fitted) or any(
            a.shape != b.shape or a.dtype != b.dtype
            for a, b in zip(jax.tree_util.tree_leaves(true), jax.tree_util.tree_leaves(fitted))):
        raise SystemExit("study_calibrated: error: fitted and true SensorParams differ in structure, shape or dtype")
    root = out_dir if out_dir is not None else pathlib.Path(tempfile.mkdtemp(prefix="study_calibrated_"))
    rows, t_compile = [], float("nan")
    for name, belief in (("true params", true), ("fitted params", fitted)):
        folder = root / ("study_true" if belief is true else "study_fitted")
        t0 = time.perf_counter()
        study.run_study(spec, folder, progress=None, config=args.config, sensor=true, belief_sensor=belief)
        wall = time.perf_counter() - t0
        with open(folder / "episodes.csv") as f:
            recs = list(csv.DictReader(f))
        r = {k: np.array([float(x[k]) if x[k] != "" else np.nan for x in recs], np.float64)
             for k in ("inspected", "objects", "time_to_all", "path_length", "false_inspections", "failures")}
        rows.append((name, r, wall))
        t_compile = wall if np.isnan(t_compile) else t_compile - wall  # the first run compiled, the second reused
        say(f"  {name}: {wall:.1f} s ({folder})")

    # (5) Tables and verdict.
    objects = rows[0][1]["objects"].mean()
    dur = f"{args.duration:g} s"
    say(f"\n| condition (belief uses) | inspected at {dur} (of ~{objects:.1f}) | 95% CI ± | false inspections "
        f"| path (m) | failures | all inspected | wall (s) |")
    say("|---|---|---|---|---|---|---|---|")
    summary = {}
    for name, r, wall in rows:
        ins, fi, pl, fa = (ci95(r[k]) for k in ("inspected", "false_inspections", "path_length", "failures"))
        alld = int(np.isfinite(r["time_to_all"]).sum())
        say(f"| {name} | {ins[0]:.2f} | ±{ins[1]:.2f} | {fi[0]:.2f} | {pl[0]:.0f} | {fa[0]:.2f} "
            f"| {alld}/{args.episodes} | {wall:.1f} |")
        summary[name] = {"inspected_mean": ins[0], "inspected_ci95": ins[1], "false_inspections_mean": fi[0],
                         "path_length_mean": pl[0], "failures_mean": fa[0], "all_inspected": alld, "wall_s": wall}
    a, b = rows[0][1]["inspected"], rows[1][1]["inspected"]
    diff = float(b.mean() - a.mean())
    half_true = summary["true params"]["inspected_ci95"]
    paired_mean, paired_half = ci95(b - a)
    verdict = abs(diff) < half_true
    say(f"\ndifference of means (fitted - true): {diff:+.2f} objects inspected at {dur}")
    say(f"|diff| < CI half-width of the true-params run ({abs(diff):.2f} < {half_true:.2f}): "
        f"{'yes' if verdict else 'no'}")
    say(f"paired difference (same worlds and keys): {paired_mean:+.2f} ± {paired_half:.2f} (95%), "
        f"contains 0: {'yes' if abs(paired_mean) <= paired_half else 'no'}; "
        f"episodes with a different count: {int((a != b).sum())}/{args.episodes}")
    moved = int(sum(np.any(r0 != r1) for r0, r1 in zip(
        np.stack([rows[0][1][k] for k in ("inspected", "path_length")], -1),
        np.stack([rows[1][1][k] for k in ("inspected", "path_length")], -1))))
    say(f"results (inspected, path) differ between the conditions in {moved}/{args.episodes} episodes"
        + ("" if moved else " (none: the belief's model may not reach the belief update)"))
    if out_dir is not None:
        doc = {"command": command, "device": dev.device_kind, "date": datetime.date.today().isoformat(),
               "frames": args.frames, "episodes": args.episodes, "duration": args.duration, "seed": args.seed,
               "init": args.init, "fit_seconds": t_fit, "log_likelihood_fit": result.log_likelihood,
               "log_likelihood_true": ll_true, "first_minus_second_run_seconds": t_compile, "summary": summary,
               "difference_of_means": diff, "verdict_diff_below_true_ci": bool(verdict),
               "paired_difference": {"mean": paired_mean, "ci95": paired_half},
               "episodes_detail": {name: {k: v.tolist() for k, v in r.items()} for name, r, _ in rows}}
        (out_dir / "results.json").write_text(json.dumps(jsonable(doc), indent=1, allow_nan=False))
        say(f"wrote {out_dir / 'results.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
