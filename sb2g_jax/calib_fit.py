"""The maximum-likelihood fit of ``SensorParams`` (``sb2g_jax.calibrate`` describes the method).

Constrained parameterisation (sigmoid, softplus, softmax with a fixed diagonal logit), full-batch
adam in a jitted ``lax.while_loop``, a chord-Newton refinement and delta-method standard errors
from the Hessian, all in float64.
"""

from __future__ import annotations

import functools
import time
from typing import Optional

import chex
import jax
import jax.numpy as jnp
import numpy as np
import optax
from jax.flatten_util import ravel_pytree

from sb2g_jax.calib_likelihood import log_geometry, log_likelihood_given_geometry, normalise_gamma
from sb2g_jax.calib_log import DetectionLog
from sb2g_jax.config import SensorParams

# Fields fitted (all of SensorParams except the camera layout).
FITTED_FIELDS = ("p0", "m0", "v0", "sigma_pd", "sigma_pb", "sigma_pl", "gamma", "sigma_qd", "sigma_qb",
                 "sigma_ql", "confusion", "score_sigma", "score_p", "score_m", "score_v")
_SINGULAR_RTOL = 1e-9  # Hessian eigenvalues below this fraction of the largest are unidentified


def _inv_softplus(x):
    x = jnp.maximum(x, 1e-6)
    return x + jnp.log(-jnp.expm1(-x))


def _logit(p):
    p = jnp.clip(p, 1e-6, 1 - 1e-6)
    return jnp.log(p) - jnp.log1p(-p)


def _off_diagonal(l: int):
    return np.nonzero(~np.eye(l, dtype=bool))


def _unconstrain(params: SensorParams, class_prior: Optional[chex.Array]) -> dict:
    p = normalise_gamma(params)
    l = p.num_classes
    lc = jnp.log(jnp.clip(p.confusion, 1e-6, 1.0))
    lc = lc - jnp.diagonal(lc)[:, None]
    u = {
        "p0": _logit(p.p0), "m0": _inv_softplus(p.m0), "v0": _inv_softplus(p.v0),
        "sigma_p": _inv_softplus(jnp.stack([p.sigma_pd, p.sigma_pb, p.sigma_pl])),
        "sigma_q": _inv_softplus(jnp.stack([p.sigma_qd, p.sigma_qb, p.sigma_ql])),
        "gamma": _inv_softplus(p.gamma[1:]), "confusion": lc[_off_diagonal(l)].reshape(l, l - 1),
        "score_sigma": _inv_softplus(p.score_sigma), "score_p": _logit(p.score_p),
        "score_m": _inv_softplus(p.score_m), "score_v": _inv_softplus(p.score_v),
    }
    if class_prior is not None:
        lp = jnp.log(jnp.clip(class_prior, 1e-6, 1.0))
        u["class_prior"] = lp[1:] - lp[0]
    return u


def _constrain(u: dict, base: SensorParams) -> tuple[SensorParams, Optional[chex.Array]]:
    l = base.num_classes
    sp, sq = jax.nn.softplus(u["sigma_p"]), jax.nn.softplus(u["sigma_q"])
    logits = jnp.zeros((l, l), u["confusion"].dtype).at[_off_diagonal(l)].set(u["confusion"].reshape(-1))
    params = SensorParams(
        cam_yaw=base.cam_yaw, cam_half_fov=base.cam_half_fov, max_range=base.max_range,
        p0=jax.nn.sigmoid(u["p0"]), m0=jax.nn.softplus(u["m0"]), v0=jax.nn.softplus(u["v0"]),
        sigma_pd=sp[0], sigma_pb=sp[1], sigma_pl=sp[2],
        gamma=jnp.concatenate([jnp.ones((1,), sp.dtype), jax.nn.softplus(u["gamma"])]),
        sigma_qd=sq[0], sigma_qb=sq[1], sigma_ql=sq[2], confusion=jax.nn.softmax(logits, axis=-1),
        score_sigma=jax.nn.softplus(u["score_sigma"]), score_p=jax.nn.sigmoid(u["score_p"]),
        score_m=jax.nn.softplus(u["score_m"]), score_v=jax.nn.softplus(u["score_v"]))
    prior = None
    if "class_prior" in u:
        prior = jax.nn.softmax(jnp.concatenate([jnp.zeros((1,), u["class_prior"].dtype), u["class_prior"]]))
    return params, prior


def _public(params: SensorParams, prior: Optional[chex.Array]) -> dict:
    """Every reported quantity: the fitted fields and the identifiable combinations."""
    out = {k: getattr(params, k) for k in FITTED_FIELDS}
    out["sigma_pl_gamma"] = params.sigma_pl * params.gamma
    out["sigma_ql_gamma"] = params.sigma_ql * params.gamma
    if prior is not None:
        out["class_prior"] = prior
    return out


@chex.dataclass(frozen=True)
class FitResult:
    """Outcome of :func:`fit`. ``params`` float32; ``values``/``std_errors`` map public names to numpy."""

    params: SensorParams
    class_prior: Optional[np.ndarray]  # [L] fitted prior of unknown-class rows, or None
    values: dict
    std_errors: dict
    log_likelihood: float  # total over rows used
    report: dict


def _to_jnp(log: DetectionLog, dtype) -> DetectionLog:
    f = lambda a: jnp.asarray(a, dtype) if np.asarray(a).dtype.kind == "f" else jnp.asarray(a)  # noqa: E731
    return jax.tree_util.tree_map(f, log)


def _empirical_confusion(log: DetectionLog, l: int, init: SensorParams) -> np.ndarray:
    known = (np.asarray(log.obj_class) >= 0) & np.asarray(log.detected)
    counts = np.zeros((l, l))
    np.add.at(counts, (np.asarray(log.obj_class)[known], np.asarray(log.label)[known]), 1.0)
    conf0 = np.asarray(init.confusion, np.float64)
    # Shrink towards the initial matrix with the weight of one pseudo-observation per cell.
    return (counts + l * conf0) / (counts.sum(1, keepdims=True) + l)


_PAD_ROWS = 4096  # logs are padded to a multiple of this (weight 0), so similar sizes share compilations


def _template(num_classes: int, has_unknown: bool) -> dict:
    l = num_classes
    z = lambda *shape: jnp.zeros(shape, jnp.float64)  # noqa: E731
    t = {"p0": z(l), "m0": z(l), "v0": z(l), "sigma_p": z(3), "sigma_q": z(3), "gamma": z(l - 1),
         "confusion": z(l, l - 1), "score_sigma": z(), "score_p": z(l), "score_m": z(l), "score_v": z(l)}
    if has_unknown:
        t["class_prior"] = z(l - 1)
    return t


def _unravel(theta, base: SensorParams, has_unknown: bool):
    return _constrain(ravel_pytree(_template(base.num_classes, has_unknown))[1](theta), base)


def _total_nll(theta, base, log, distance, beta, weight, has_unknown):
    params, prior = _unravel(theta, base, has_unknown)
    return -jnp.sum(weight * log_likelihood_given_geometry(params, log, distance, beta, prior, mixture=has_unknown))


def _public_flat(theta, base, has_unknown):
    return ravel_pytree(_public(*_unravel(theta, base, has_unknown)))[0]


@functools.partial(jax.jit, static_argnames=("has_unknown", "max_steps", "patience"))
def _run_adam(theta, base, log, distance, beta, weight, learning_rate, rel_tol, *, has_unknown, max_steps, patience):
    opt = optax.adam(optax.cosine_decay_schedule(learning_rate, max_steps, alpha=0.01))
    n = jnp.sum(weight)
    loss_fn = lambda t: _total_nll(t, base, log, distance, beta, weight, has_unknown) / n  # noqa: E731

    def cond(c):
        return (c[0] < max_steps) & (c[5] < patience)

    def body(c):
        i, th, st, best, best_th, since = c
        loss, g = jax.value_and_grad(loss_fn)(th)
        improved = loss < best - rel_tol * jnp.maximum(1.0, jnp.abs(best))
        best_th = jnp.where(loss < best, th, best_th)
        since = jnp.where(improved, 0, since + 1)
        best = jnp.minimum(best, loss)
        upd, st = opt.update(g, st, th)
        return i + 1, optax.apply_updates(th, upd), st, best, best_th, since

    c0 = (jnp.int32(0), theta, opt.init(theta), loss_fn(theta), theta, jnp.int32(0))
    i, _, _, best, best_th, since = jax.lax.while_loop(cond, body, c0)
    return best_th, best, i, since >= patience


_value_grad = jax.jit(jax.value_and_grad(_total_nll), static_argnames=("has_unknown",))
_hessian = jax.jit(jax.jacrev(jax.grad(_total_nll)), static_argnames=("has_unknown",))
_public_jit = jax.jit(_public_flat, static_argnames=("has_unknown",))
_public_jac = jax.jit(jax.jacfwd(_public_flat), static_argnames=("has_unknown",))


def _pad(log: DetectionLog, multiple: int) -> tuple[DetectionLog, np.ndarray]:
    n = log.num_rows
    total = -(-n // multiple) * multiple
    idx = np.concatenate([np.arange(n), np.zeros(total - n, np.int64)])
    weight = (np.arange(total) < n).astype(np.float64)
    return jax.tree_util.tree_map(lambda a: np.asarray(a)[idx], log), weight


def _eig_parts(h):
    w, v = np.linalg.eigh(0.5 * (h + h.T))
    good = w > _SINGULAR_RTOL * np.max(np.abs(w))
    return w, v, good


def _fit_data(log: DetectionLog, init: SensorParams, has_unknown: bool):
    """The fit's float64 inputs (call under ``jax.enable_x64``): ``(flat0, data, prior0)`` with
    ``data = (base, log, distance, beta, weight)`` of the padded log and ``flat0`` the start."""
    l = init.num_classes
    padded, weight_np = _pad(log, _PAD_ROWS)
    f64 = lambda x: jnp.asarray(x, jnp.float64)  # noqa: E731
    base = jax.tree_util.tree_map(f64, init)
    base = base.replace(confusion=f64(_empirical_confusion(log, l, init)))
    jlog = _to_jnp(padded, jnp.float64)
    weight = f64(weight_np)
    prior0 = None
    if has_unknown:
        cls = np.asarray(log.obj_class)
        prior0 = f64((np.bincount(cls[cls >= 0], minlength=l) + 1.0) / ((cls >= 0).sum() + l))
    flat0, _ = ravel_pytree(_unconstrain(base, prior0))
    distance, beta = jax.jit(log_geometry)(base, jlog)
    return flat0, (base, jlog, distance, beta, weight)


def _newton(theta, data, has_unknown: bool, newton_steps: int):
    """Newton refinement with the Hessian at adam's point reused for every step (a chord method: linear
    convergence, but each step costs one gradient instead of one Hessian), backtracking up to 12
    halvings. Returns ``(theta, loss, grad, trace)``."""
    trace = []
    loss, g = _value_grad(theta, *data, has_unknown)
    if newton_steps:
        w, v, good = _eig_parts(np.asarray(_hessian(theta, *data, has_unknown)))
        inv_w = np.where(good, 1.0 / np.where(good, w, 1.0), 0.0)
    for _ in range(newton_steps):
        step = -(v @ (inv_w * (v.T @ np.asarray(g))))
        t, accepted = 1.0, False
        for _ in range(12):
            new_loss, new_g = _value_grad(theta + t * step, *data, has_unknown)
            if np.isfinite(float(new_loss)) and float(new_loss) <= float(loss):
                accepted = True
                break
            t *= 0.5
        if not accepted:
            break
        decrease = float(loss - new_loss)
        theta, loss, g = theta + t * step, new_loss, new_g
        trace.append({"step_size": t, "nll_decrease": decrease})
        if decrease < 1e-6:
            break
    return theta, loss, g, trace


def _standard_errors(theta, theta_adam, data, has_unknown: bool) -> dict:
    """Values and delta-method standard errors of every public quantity at ``theta`` (``inf`` along
    unidentified directions), the Hessian spectrum, and how far Newton moved adam's estimate in SEs."""
    base = data[0]
    h = np.asarray(_hessian(theta, *data, has_unknown))
    w, v, good = _eig_parts(h)
    cov_u = (v * np.where(good, 1.0 / np.where(good, w, 1.0), 0.0)) @ v.T
    jac = np.asarray(_public_jac(theta, base, has_unknown))  # [P, K]
    var = np.einsum("pk,kj,pj->p", jac, cov_u, jac)
    null = v[:, ~good]
    leak = np.max(np.abs(jac @ null), axis=1) if null.shape[1] else np.zeros(jac.shape[0])
    se = np.where(leak > 1e-6, np.inf, np.sqrt(np.maximum(var, 0.0)))
    params64, prior = _unravel(theta, base, has_unknown)
    public64 = _public(params64, prior)
    _, unravel_pub = ravel_pytree(public64)
    std_errors = {k: np.asarray(x) for k, x in unravel_pub(jnp.asarray(se)).items()}
    moved = np.abs(np.asarray(_public_jit(theta, base, has_unknown)) - np.asarray(
        _public_jit(theta_adam, base, has_unknown)))
    ok = np.isfinite(se) & (se > 0)
    return dict(values={k: np.asarray(x) for k, x in public64.items()}, std_errors=std_errors,
                shift_max=float(np.max(np.where(ok, moved / np.where(ok, se, 1.0), 0.0))), eig=w, good=good,
                params64=jax.tree_util.tree_map(np.asarray, params64),
                prior=None if prior is None else np.asarray(prior),
                unidentified=sorted(k for k, s in std_errors.items() if not np.all(np.isfinite(s))))


def _report(log: DetectionLog, total_ll, optimizer: dict, se: dict) -> dict:
    """``FitResult.report``: rows, likelihood, the optimiser's trace, Hessian diagnostics."""
    n_rows = log.num_rows
    eig, good = se["eig"], se["good"]
    return {
        "rows": n_rows, "detections": int(np.asarray(log.detected).sum()),
        "log_likelihood": total_ll, "mean_log_likelihood": total_ll / n_rows,
        "optimizer": optimizer,
        "hessian": {"num_parameters": int(eig.size), "min_eigenvalue": float(eig.min()),
                    "max_eigenvalue": float(eig.max()), "singular_directions": int((~good).sum()),
                    "singular_rtol": _SINGULAR_RTOL, "unidentified": se["unidentified"]},
        "normalisation": "gamma[0] = 1: sigma_pl and sigma_ql are the class-0 terms; identifiable are "
                         "sigma_pl_gamma = sigma_pl * gamma, sigma_ql_gamma = sigma_ql * gamma and gamma / gamma[0]",
    }


def fit(log: DetectionLog, *, init: Optional[SensorParams] = None, max_steps: int = 2000,
        learning_rate: float = 0.05, patience: int = 20, rel_tol: float = 1e-6,
        newton_steps: int = 6) -> FitResult:
    """Maximum-likelihood fit of every ``SensorParams`` constant to a validated log.

    An entry point (it jits its stages; the compilations are shared between calls with logs of
    similar size). Runs in float64.

    Args:
      log: from :func:`read_log` / :func:`validate_log`.
      init: starting point and camera layout (``cam_yaw``, ``cam_half_fov``, ``max_range`` are kept);
        default ``SensorParams.default()``. The confusion start is the empirical label frequencies.
      max_steps: adam steps at most; learning_rate: peak of the cosine schedule.
      patience, rel_tol: early stopping when the mean NLL has not improved by ``rel_tol * max(1, |loss|)``
        for ``patience`` steps.
      newton_steps: at most this many Newton refinement steps after adam (0 to skip). Adam only
        has to reach the basin: the Newton steps (with backtracking) finish the job, so a short
        ``patience`` is enough.

    Returns:
      a :class:`FitResult`; ``report`` holds the optimiser trace, Hessian diagnostics and SEs.
    """
    t0 = time.perf_counter()
    init = (SensorParams.default() if init is None else init).validate()
    has_unknown = bool(np.any(np.asarray(log.obj_class) < 0))
    with jax.enable_x64(True):
        flat0, data = _fit_data(log, init, has_unknown)
        f64 = lambda x: jnp.asarray(x, jnp.float64)  # noqa: E731
        theta_adam, adam_loss, steps, stopped = jax.block_until_ready(_run_adam(
            flat0, *data, f64(learning_rate), f64(rel_tol), has_unknown=has_unknown, max_steps=max_steps,
            patience=patience))
        t_adam = time.perf_counter() - t0
        theta, loss, g, newton_trace = _newton(theta_adam, data, has_unknown, newton_steps)
        se = _standard_errors(theta, theta_adam, data, has_unknown)
        total_ll = -float(loss)
        grad_norm = float(np.max(np.abs(np.asarray(g))))
        adam_loss = float(adam_loss)

    params32 = jax.tree_util.tree_map(lambda x: jnp.asarray(x, jnp.float32), se["params64"])
    optimizer = {"name": "adam", "schedule": "cosine_decay", "learning_rate": learning_rate,
                 "max_steps": max_steps, "steps": int(steps), "early_stopped": bool(stopped),
                 "adam_mean_nll": adam_loss, "newton_steps": newton_trace,
                 "newton_shift_max_se": se["shift_max"], "final_max_abs_grad": grad_norm,
                 "seconds_adam": t_adam, "seconds_total": time.perf_counter() - t0}
    return FitResult(params=params32, class_prior=se["prior"], values=se["values"],
                     std_errors=se["std_errors"], log_likelihood=total_ll,
                     report=_report(log, total_ll, optimizer, se))


__all__ = ["FITTED_FIELDS", "FitResult", "fit"]
