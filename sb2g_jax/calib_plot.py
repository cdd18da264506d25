"""Reliability of a fitted detection model: predicted vs observed detection rate by distance."""

from __future__ import annotations

from typing import Optional

import jax
import jax.numpy as jnp
import numpy as np

from sb2g_jax import observation as obs
from sb2g_jax.calib_log import DetectionLog, PathLike
from sb2g_jax.config import SensorParams


def reliability_table(log: DetectionLog, params: SensorParams, *, num_bins: int = 10,
                      class_prior: Optional[np.ndarray] = None) -> dict:
    """Predicted vs observed detection rate by distance bin (rows of the log, all classes).

    Predicted is the mean ungated ``p_d`` of the row's class (mixed over ``class_prior``, default
    uniform, for unknown classes); observed is the fraction detected with its binomial SE.
    """
    l = params.num_classes
    dist = np.asarray(jax.vmap(lambda x, y: obs.geometry(params, x, y).distance)(
        jnp.asarray(log.robot_pose, jnp.float32), jnp.asarray(log.obj_pos, jnp.float32)))
    pd = np.asarray(jax.vmap(lambda d: obs.detection_probability_ungated(params, d))(jnp.asarray(dist)))
    prior = np.full(l, 1.0 / l) if class_prior is None else np.asarray(class_prior)
    cls = np.asarray(log.obj_class)
    pred_row = np.where(cls >= 0, pd[np.arange(len(cls)), np.maximum(cls, 0)], pd @ prior)
    edges = np.linspace(0.0, float(params.max_range), num_bins + 1)
    which = np.clip(np.digitize(dist, edges) - 1, 0, num_bins - 1)
    det = np.asarray(log.detected, np.float64)
    count = np.bincount(which, minlength=num_bins)
    safe = np.maximum(count, 1)
    observed = np.bincount(which, det, num_bins) / safe
    predicted = np.bincount(which, pred_row, num_bins) / safe
    se = np.sqrt(observed * (1 - observed) / safe)
    nan = lambda a: [None if c == 0 else float(x) for x, c in zip(a, count)]  # noqa: E731
    return {"bin_edges": edges.tolist(), "count": count.tolist(), "observed": nan(observed),
            "predicted": nan(predicted), "observed_se": nan(se)}


def reliability_plot(log: DetectionLog, params: SensorParams, path: PathLike, *, num_bins: int = 10,
                     class_prior: Optional[np.ndarray] = None) -> dict:
    """Saves a PNG of predicted vs observed detection rate by distance bin; returns the table."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    table = reliability_table(log, params, num_bins=num_bins, class_prior=class_prior)
    edges = np.asarray(table["bin_edges"])
    mid = 0.5 * (edges[1:] + edges[:-1])
    ok = np.asarray([c > 0 for c in table["count"]])
    f = lambda k: np.asarray([np.nan if x is None else x for x in table[k]])  # noqa: E731
    fig, ax = plt.subplots(figsize=(5, 3.5))
    ax.errorbar(mid[ok], f("observed")[ok], yerr=2 * f("observed_se")[ok], fmt="o", label="observed (+-2 SE)")
    ax.plot(mid[ok], f("predicted")[ok], "-", label="predicted p_d")
    ax.set_xlabel("distance (m)")
    ax.set_ylabel("detection rate")
    ax.set_ylim(0, 1)
    ax.legend()
    ax.set_title("detection reliability by distance")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return table


__all__ = ["reliability_table", "reliability_plot"]
