"""Maximum-likelihood calibration of ``SensorParams`` from detection logs (DESIGN.md section 4).

The paper says the noise constants ``sigma``, the per-class function ``gamma``, the confusion
matrix and the detection and score models are "learned from data". This module reads a detection
log, fits every constant of the observation model by maximum likelihood with optax, reports
standard errors from the Hessian, and saves the result as JSON (the format ``--sensor`` accepts)
and as an orbax checkpoint.

Log format
----------
One row per camera frame and object candidate that the camera could see. Columns (``.npz``: one
array per name below; ``.csv``: one header row with the flat names in brackets, one line per row):

==============  =======  =====================================  =====================================
column          shape    CSV names                              meaning
==============  =======  =====================================  =====================================
``robot_pose``  [N, 4]   robot_x, robot_y, robot_z, robot_yaw   robot pose ``(px, py, pz, yaw)``
``obj_pos``     [N, 3]   obj_x, obj_y, obj_z                    ground-truth object position
``obj_yaw``     [N]      obj_yaw                                ground-truth object yaw; NaN = unknown
``obj_class``   [N]      obj_class                              int ground-truth class, -1 = unknown
``in_fov``      [N]      in_fov                                 bool: inside a camera cone, in range
                                                                and in line of sight
``detected``    [N]      detected                               bool: the detector reported it
``det_pos``     [N, 3]   det_x, det_y, det_z                    detected position (detected rows)
``det_yaw``     [N]      det_yaw                                detected yaw; NaN = not measured
``label``       [N]      label                                  int detected class (detected rows)
``score``       [N]      score                                  detection score in [0, 1] (detected)
==============  =======  =====================================  =====================================

Types: float columns must be real numbers (ints are accepted and converted); ``obj_class`` and
``label`` integers (floats holding whole numbers, as CSV gives them, are accepted); ``in_fov`` and
``detected`` bools (0/1 and, in CSV, ``true``/``false`` are accepted). A value of the wrong type
raises ``TypeError`` naming the column (and, for CSV, the line). A missing column raises
``ValueError`` naming the column and the file; so do wrong shapes, classes outside ``[-1, L)``,
labels outside ``[0, L)`` and scores outside ``[0, 1]`` on detected rows. Extra columns are ignored
(listed in the read info). The detection columns (``det_*``, ``label``, ``score``) are read only on
detected rows; they may hold anything (NaN, -1) elsewhere. Clutter detections that match no
object candidate are not part of this format (the model has no clutter term).

NaN rows. A row is a *NaN row* if a value it needs is NaN: ``robot_pose``, ``obj_pos``,
``obj_class``, ``in_fov``, ``detected`` (an empty CSV cell is NaN) and, on detected rows,
``det_pos``, ``label``, ``score``. NaN in ``obj_yaw`` or ``det_yaw`` is *not* a NaN row: it means
the yaw is unknown, and that row's yaw term is left out. ``nan_policy`` says what happens:

* ``"refuse"`` (default): ``ValueError`` with the number of NaN rows and the first indices;
* ``"skip"``: the rows are dropped silently; their count is ``info["nan_rows"]``;
* ``"report"``: the rows are dropped and a ``UserWarning`` lists their count and first indices.

Rows with ``in_fov`` False carry no information about the constants (``p_d = 0`` there) and are
dropped (counted in ``info["out_of_view_rows"]``); a row detected although out of view is counted
in ``info["detected_out_of_view"]`` with a warning.

Likelihood (per row, in view, so ``p_d`` is the ungated formula)
----------------------------------------------------------------
With ``d``, ``beta`` from ``observation.geometry`` (camera layout from the base ``SensorParams``,
which is not fitted: ``cam_yaw``, ``cam_half_fov``, ``max_range`` are copied), true class ``c``:

* detection ``~ Bernoulli(p0[c] exp(-|m0[c] - d| / v0[c]))``;
* if detected: label ``~ Categorical(confusion[c])``; position ``~ N(obj_pos, sigma_p^2 I3)`` with
  ``sigma_p = sigma_pd d + sigma_pb beta + sigma_pl gamma[label]`` (label, as the sampler does);
  yaw: wrapped normal of ``wrap(det_yaw - obj_yaw)`` with ``sigma_q`` (3 windings summed, exact
  for ``sigma_q`` below about 1.5 rad); score ``~ N(mu_s[c](d), score_sigma^2)`` *censored* to
  ``[0, 1]``, as ``observation.sample_detection`` clips: a score ``<= 0`` has likelihood
  ``P(z <= 0)``, a score ``>= 1`` has ``P(z >= 1)``, others the Gaussian density;
* unknown class (``obj_class = -1``): the class-dependent factors (detection, label, score) are
  mixed over a class prior ``pi`` that is fitted as a nuisance parameter (reported, not part of
  ``SensorParams``); position and yaw depend on the label only, so they are unchanged.

Parameterisation and identifiability
------------------------------------
Every constant is constrained by construction: ``p0``, ``score_p`` by a sigmoid; ``m0``, ``v0``,
``score_m``, ``score_v``, ``score_sigma`` and the six ``sigma_*`` by a softplus; confusion rows by a
softmax whose diagonal logit is fixed at 0 (``L - 1`` free logits per row, so rows sum to 1 and no
direction is redundant); the class prior the same way with class 0 as reference.

``sigma_pl`` and ``sigma_ql`` enter only through ``sigma_pl * gamma[l]`` and ``sigma_ql * gamma[l]``:
scaling ``gamma`` by ``k`` and both by ``1/k`` leaves the likelihood unchanged. The fit fixes the
normalisation ``gamma[0] = 1`` (fire extinguisher as reference, as in the defaults) and fits
``gamma[1:]`` (softplus). The identifiable combinations, reported with standard errors, are
``sigma_pl_gamma = sigma_pl * gamma`` ``[L]``, ``sigma_ql_gamma = sigma_ql * gamma`` ``[L]`` and the
ratios ``gamma / gamma[0]``. Use ``normalise_gamma`` to put a ground truth in the same convention.
``p0``, ``m0`` and ``v0`` are identifiable only if a class is seen at distances on both sides of
``m0`` (then ``log p_d`` has slopes ``+-1/v0`` and a kink at ``m0``); the same holds for the score
model. A class that never occurs leaves its constants unidentified; they keep their initial values
and their standard errors are reported as ``inf`` (see below).

Fit and standard errors
-----------------------
Full-batch adam (cosine-decayed learning rate, jitted ``lax.while_loop``) on the mean negative
log-likelihood in the unconstrained space, with early stopping when the loss has not improved by
``rel_tol`` (relative) for ``patience`` steps. Adam only has to reach the basin: then up to
``newton_steps`` Newton steps with backtracking, all with the Hessian at adam's point (a chord
method: one gradient per step), take the estimate to the optimum (``report["optimizer"]`` says how
far they moved it, in standard errors). The whole fit runs in float64 (``jax.enable_x64``); the
returned ``SensorParams`` is float32 like the defaults. Logs are padded (weight 0) to a multiple of
4096 rows so that logs of similar size share the compilations.

Standard errors: the Hessian ``H`` of the total negative log-likelihood in the unconstrained
parameters (``jax.hessian`` of the flattened vector) is inverted through its eigendecomposition;
eigenvalues below ``1e-9 * max`` are treated as unidentified directions (reported in
``report["hessian"]``), and any public quantity with a component along them gets SE ``inf``.
Constrained quantities get ``SE = sqrt(diag(J H^-1 J^T))`` (delta method, ``J`` the Jacobian of the
constraint map). The kinks of ``|m0 - d|`` and ``|score_m - d|`` contribute delta functions that
autodiff drops; their expectation at the true parameters is zero (each multiplies a residual of
zero mean), so the autodiff Hessian is a consistent estimate of the information.

Only :func:`log_likelihood` is a pure library kernel (jit/vmap/grad it at will). :func:`fit` and
:func:`calibrate_main` are entry points: they jit internally.

Modules, by job (this one is the public face and re-exports their public names): ``calib_log``
(the log container, reading, validation, writing), ``calib_sim`` (simulated logs),
``calib_likelihood`` (the likelihood), ``calib_fit`` (the fit and its standard errors),
``calib_plot`` (the reliability table and plot), ``sensor_io`` (``SensorParams`` as JSON and
orbax checkpoints).
"""


from __future__ import annotations

import json
import pathlib
from typing import Optional, Union

from sb2g_jax.calib_fit import FITTED_FIELDS, FitResult, fit  # noqa: F401
from sb2g_jax.calib_likelihood import (log_geometry, log_likelihood, log_likelihood_given_geometry,  # noqa: F401
                                       normalise_gamma)
from sb2g_jax.calib_log import (CSV_HEADER, LOG_COLUMNS, NAN_POLICIES, UNKNOWN_CLASS, DetectionLog,  # noqa: F401
                                NanRowsError, PathLike, load_log_columns, read_log, validate_log, write_log)
from sb2g_jax.calib_plot import reliability_plot, reliability_table  # noqa: F401
from sb2g_jax.calib_sim import sample_log, simulate_log  # noqa: F401
from sb2g_jax.config import SensorParams
from sb2g_jax.sensor_io import (load_params, read_sensor_json, save_params, sensor_from_dict,  # noqa: F401
                                sensor_to_dict, write_fit_json)


# ----------------------------------------------------------------------------------------------
# Entry point for ``sb2g calibrate``
# ----------------------------------------------------------------------------------------------

def calibrate_main(log_path: PathLike, out_path: PathLike, *, nan_policy: str = "refuse",
                   init: Optional[Union[SensorParams, PathLike]] = None, max_steps: int = 2000,
                   learning_rate: float = 0.05, plot: bool = True, checkpoint_dir: Optional[PathLike] = None,
                   num_bins: int = 10) -> dict:
    """``sb2g calibrate LOG --out FIT.json``: read, fit, write JSON (+ PNG, + orbax checkpoint).

    Args:
      log_path: ``.npz`` or ``.csv`` log. out_path: JSON to write (``--sensor`` accepts it).
      nan_policy: see the module docstring. init: ``SensorParams`` or a JSON path (start point and
        camera layout; default ``SensorParams.default()``).
      plot: write the reliability plot next to the JSON as ``<out stem>.reliability.png``.
      checkpoint_dir: if given, also save the parameters there with orbax.

    Returns:
      the JSON document as a dict (``sensor`` and ``report``).
    """
    out_path = pathlib.Path(out_path)
    if init is not None and not isinstance(init, SensorParams):
        init = read_sensor_json(init)
    num_classes = 4 if init is None else init.num_classes
    log, info = read_log(log_path, nan_policy=nan_policy, num_classes=num_classes)
    result = fit(log, init=init, max_steps=max_steps, learning_rate=learning_rate)
    report = dict(result.report)
    report.update(log=info, values=result.values, std_errors=result.std_errors)
    if result.class_prior is not None:
        report["class_prior"] = result.class_prior
    if plot:
        png = out_path.with_name(out_path.stem + ".reliability.png")
        report["reliability"] = reliability_plot(log, result.params, png, num_bins=num_bins,
                                                 class_prior=result.class_prior)
        report["reliability_plot"] = str(png)
    else:
        report["reliability"] = reliability_table(log, result.params, num_bins=num_bins,
                                                  class_prior=result.class_prior)
    if checkpoint_dir is not None:
        save_params(checkpoint_dir, result.params)
        report["checkpoint"] = str(checkpoint_dir)
    write_fit_json(out_path, result.params, report)
    return json.loads(out_path.read_text())


__all__ = [
    "LOG_COLUMNS", "CSV_HEADER", "NAN_POLICIES", "UNKNOWN_CLASS", "FITTED_FIELDS", "DetectionLog", "FitResult",
    "NanRowsError",
    "load_log_columns", "validate_log", "read_log", "write_log", "sample_log", "simulate_log", "log_likelihood",
    "log_geometry", "log_likelihood_given_geometry",
    "normalise_gamma", "fit", "reliability_table", "reliability_plot", "sensor_to_dict", "sensor_from_dict",
    "write_fit_json", "read_sensor_json", "save_params", "load_params", "calibrate_main",
]
