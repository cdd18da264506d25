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
"""

from __future__ import annotations

import csv
import functools
import json
import math
import os
import pathlib
import time
import warnings
import zipfile
import zlib
from typing import Any, Mapping, Optional, Union

import chex
import jax
import jax.numpy as jnp
import numpy as np
import optax
from jax.flatten_util import ravel_pytree
from jax.scipy.special import logsumexp
from jax.scipy.stats import norm

from sb2g_jax import observation as obs
from sb2g_jax.config import SensorParams

PathLike = Union[str, os.PathLike]

NAN_POLICIES = ("refuse", "skip", "report")
UNKNOWN_CLASS = -1

# column -> (trailing shape, kind, CSV names)
LOG_COLUMNS: dict[str, tuple[tuple[int, ...], str, tuple[str, ...]]] = {
    "robot_pose": ((4,), "float", ("robot_x", "robot_y", "robot_z", "robot_yaw")),
    "obj_pos": ((3,), "float", ("obj_x", "obj_y", "obj_z")),
    "obj_yaw": ((), "float", ("obj_yaw",)),
    "obj_class": ((), "int", ("obj_class",)),
    "in_fov": ((), "bool", ("in_fov",)),
    "detected": ((), "bool", ("detected",)),
    "det_pos": ((3,), "float", ("det_x", "det_y", "det_z")),
    "det_yaw": ((), "float", ("det_yaw",)),
    "label": ((), "int", ("label",)),
    "score": ((), "float", ("score",)),
}
CSV_HEADER = tuple(n for _, _, names in LOG_COLUMNS.values() for n in names)

# Fields fitted (all of SensorParams except the camera layout).
FITTED_FIELDS = ("p0", "m0", "v0", "sigma_pd", "sigma_pb", "sigma_pl", "gamma", "sigma_qd", "sigma_qb",
                 "sigma_ql", "confusion", "score_sigma", "score_p", "score_m", "score_v")
_FIRST_INDICES = 10  # how many offending row indices an error or warning lists
_SINGULAR_RTOL = 1e-9  # Hessian eigenvalues below this fraction of the largest are unidentified
_LOG_2PI = math.log(2.0 * math.pi)


# ----------------------------------------------------------------------------------------------
# Log container, reading, validation, writing
# ----------------------------------------------------------------------------------------------

@chex.dataclass(frozen=True)
class DetectionLog:
    """A validated log: in-view rows only, NaN-free (unused detection fields are zeroed)."""

    robot_pose: chex.Array  # [N, 4]
    obj_pos: chex.Array  # [N, 3]
    obj_yaw: chex.Array  # [N] (0 where unknown)
    obj_class: chex.Array  # [N] int32, -1 unknown
    detected: chex.Array  # [N] bool
    det_pos: chex.Array  # [N, 3] (0 where not detected)
    det_yaw: chex.Array  # [N] (0 where not detected or unknown)
    label: chex.Array  # [N] int32 (0 where not detected)
    score: chex.Array  # [N] (0 where not detected)
    yaw_known: chex.Array  # [N] bool: both yaws known on a detected row

    @property
    def num_rows(self) -> int:
        return int(self.detected.shape[0])


class NanRowsError(ValueError):
    """A log has NaN rows under ``nan_policy="refuse"``; ``base`` says how many and where (no advice)."""

    def __init__(self, base: str):
        self.base = base
        super().__init__(base + "; pass nan_policy='skip' or 'report' to drop them")


def _read_npz(path: pathlib.Path) -> dict[str, np.ndarray]:
    """The arrays of an ``.npz`` log; a truncated, empty or foreign file is a ``ValueError`` naming it."""
    if path.stat().st_size == 0:
        raise ValueError(f"{path}: empty file (not an .npz detection log)")
    try:
        with np.load(path, allow_pickle=False) as data:
            if not hasattr(data, "files"):
                raise ValueError(f"{path}: a single .npy array, not an .npz detection log of named columns")
            return {k: np.asarray(data[k]) for k in data.files}
    except (zipfile.BadZipFile, EOFError, zlib.error) as err:
        raise ValueError(f"{path}: truncated or not an .npz file ({err})") from None
    except ValueError as err:
        if "allow_pickle" in str(err):  # object arrays: no log sb2g writes holds Python objects
            raise ValueError(f"{path}: holds Python object arrays, which a detection log never does "
                             "(write logs with sb2g collect or calibrate.write_log)") from None
        raise ValueError(f"{path}: not a readable .npz file ({err})") from None


def _read_csv(path: pathlib.Path) -> dict[str, np.ndarray]:
    with open(path, newline="") as f:
        reader = csv.reader(f)
        try:
            header = [h.strip() for h in next(reader)]
        except StopIteration:
            raise ValueError(f"{path}: empty CSV file (expected a header row {', '.join(CSV_HEADER)})") from None
        rows = [r for r in reader if any(cell.strip() for cell in r)]
    index = {h: i for i, h in enumerate(header)}
    out: dict[str, np.ndarray] = {}
    for column, (_, kind, names) in LOG_COLUMNS.items():
        missing = [n for n in names if n not in index]
        if missing:
            raise ValueError(f"{path}: missing column {column!r} (CSV header needs {', '.join(missing)})")
        values = np.empty((len(rows), len(names)), dtype=np.float64)
        for r, row in enumerate(rows):
            for j, n in enumerate(names):
                cell = row[index[n]].strip() if index[n] < len(row) else ""
                values[r, j] = _parse_cell(cell, kind, column, n, path, line=r + 2)
        out[column] = values if len(names) > 1 else values[:, 0]
    return out


def _parse_cell(cell: str, kind: str, column: str, name: str, path, line: int) -> float:
    low = cell.lower()
    if low in ("", "nan"):
        return math.nan
    if kind == "bool" and low in ("true", "false"):
        return 1.0 if low == "true" else 0.0
    try:
        return float(cell)
    except ValueError:
        raise TypeError(f"{path}: column {column!r} ({name}) line {line}: expected a {kind}, got {cell!r}") from None


def load_log_columns(path: PathLike) -> dict[str, np.ndarray]:
    """Reads the raw columns of a ``.npz`` or ``.csv`` log (no validation beyond parsing)."""
    path = pathlib.Path(path)
    if not path.exists():
        raise FileNotFoundError(f"detection log {path} does not exist")
    suffix = path.suffix.lower()
    if suffix == ".npz":
        return _read_npz(path)
    if suffix == ".csv":
        return _read_csv(path)
    raise ValueError(f"{path}: unknown log format {suffix!r} (use .npz or .csv)")


def _as_kind(arr: np.ndarray, kind: str, column: str, source: str) -> np.ndarray:
    """Float64 array of the column (NaN kept), checking the dtype against the column kind."""
    where = f"{source}: column {column!r}"
    if arr.dtype.kind in "OSUVMm" or np.iscomplexobj(arr):
        raise TypeError(f"{where} must be {kind}, got dtype {arr.dtype}")
    if kind == "float":
        if arr.dtype.kind == "b":
            raise TypeError(f"{where} must be float, got dtype bool")
        return arr.astype(np.float64)
    vals = arr.astype(np.float64)
    finite = vals[np.isfinite(vals)]
    if kind == "int":
        if arr.dtype.kind == "b":
            raise TypeError(f"{where} must be int, got dtype bool")
        if arr.dtype.kind == "f" and np.any(finite != np.round(finite)):
            example = finite[finite != np.round(finite)][0]
            raise TypeError(f"{where} must be int, got non-integer values such as {example}")
        return vals
    # bool
    if arr.dtype.kind != "b" and np.any((finite != 0) & (finite != 1)):
        raise TypeError(f"{where} must be bool (or 0/1), got values such as {finite[(finite != 0) & (finite != 1)][0]}")
    return vals


def validate_log(columns: Mapping[str, Any], *, source: str = "<log>", nan_policy: str = "refuse",
                 num_classes: int = 4) -> tuple[DetectionLog, dict]:
    """Validates raw log columns and returns the in-view, NaN-free rows and what was done.

    Args:
      columns: mapping column name -> array (see the module docstring for names and shapes).
      source: file name used in error messages.
      nan_policy: ``"refuse"``, ``"skip"`` or ``"report"`` (module docstring).
      num_classes: ``L``; classes must lie in ``[-1, L)``, labels in ``[0, L)``.

    Returns:
      ``(log, info)``: a ``DetectionLog`` of numpy arrays and a dict with ``rows_read``,
      ``rows_used``, ``nan_rows``, ``nan_row_indices`` (first ones), ``out_of_view_rows``,
      ``detected_out_of_view``, ``unknown_class_rows``, ``detections``, ``ignored_columns``.

    Raises:
      ValueError: missing column, wrong shape, value out of range, NaN rows under ``"refuse"``.
      TypeError: a column of the wrong type.
    """
    if nan_policy not in NAN_POLICIES:
        raise ValueError(f"nan_policy must be one of {NAN_POLICIES}, got {nan_policy!r}")
    cols: dict[str, np.ndarray] = {}
    num_rows = None
    for column, (shape, kind, _) in LOG_COLUMNS.items():
        if column not in columns:
            raise ValueError(f"{source}: missing column {column!r} (a log needs {', '.join(LOG_COLUMNS)})")
        arr = np.asarray(columns[column])
        vals = _as_kind(arr, kind, column, source)
        if vals.ndim != 1 + len(shape) or vals.shape[1:] != shape:
            raise ValueError(f"{source}: column {column!r} must have shape [N{''.join(', ' + str(s) for s in shape)}], "
                             f"got {vals.shape}")
        if num_rows is None:
            num_rows = vals.shape[0]
        elif vals.shape[0] != num_rows:
            raise ValueError(f"{source}: column {column!r} has {vals.shape[0]} rows, expected {num_rows} "
                             "(like robot_pose)")
        cols[column] = vals
    ignored = sorted(set(columns) - set(LOG_COLUMNS))

    def bad(a):
        return ~np.isfinite(a) if a.ndim == 1 else ~np.all(np.isfinite(a), axis=1)

    needed = bad(cols["robot_pose"]) | bad(cols["obj_pos"]) | bad(cols["obj_class"]) | bad(cols["in_fov"]) | bad(
        cols["detected"])
    det = np.nan_to_num(cols["detected"], nan=0.0) == 1
    needed |= det & (bad(cols["det_pos"]) | bad(cols["label"]) | bad(cols["score"]))
    nan_idx = np.flatnonzero(needed)
    info: dict[str, Any] = {"source": source, "rows_read": int(num_rows), "nan_rows": int(nan_idx.size),
                            "nan_row_indices": nan_idx[:_FIRST_INDICES].tolist(), "nan_policy": nan_policy,
                            "ignored_columns": ignored}
    if nan_idx.size:
        msg = (f"{source}: {nan_idx.size} NaN row(s) (NaN in a needed column), first at rows "
               f"{nan_idx[:_FIRST_INDICES].tolist()}")
        if nan_policy == "refuse":
            raise NanRowsError(msg)
        if nan_policy == "report":
            warnings.warn(msg + "; these rows are dropped", UserWarning, stacklevel=2)
    keep = ~needed
    cls = np.where(keep, cols["obj_class"], 0)
    if np.any((cls < UNKNOWN_CLASS) | (cls >= num_classes)):
        i = int(np.flatnonzero((cls < UNKNOWN_CLASS) | (cls >= num_classes))[0])
        raise ValueError(f"{source}: column 'obj_class' must be in [-1, {num_classes}), got {cls[i]:g} at row {i}")
    in_view = keep & (cols["in_fov"] == 1)
    det_keep = in_view & det
    lab = np.where(det_keep, cols["label"], 0)
    if np.any((lab < 0) | (lab >= num_classes)):
        i = int(np.flatnonzero((lab < 0) | (lab >= num_classes))[0])
        raise ValueError(f"{source}: column 'label' must be in [0, {num_classes}) on detected rows, "
                         f"got {lab[i]:g} at row {i}")
    sc = np.where(det_keep, cols["score"], 0.5)
    if np.any((sc < 0) | (sc > 1)):
        i = int(np.flatnonzero((sc < 0) | (sc > 1))[0])
        raise ValueError(f"{source}: column 'score' must be in [0, 1] on detected rows, got {sc[i]:g} at row {i}")
    det_out = keep & (cols["in_fov"] == 0) & det
    if det_out.any():
        warnings.warn(f"{source}: {int(det_out.sum())} row(s) detected although in_fov is false (first at rows "
                      f"{np.flatnonzero(det_out)[:_FIRST_INDICES].tolist()}); dropped with the other out-of-view rows",
                      UserWarning, stacklevel=2)
    rows = np.flatnonzero(in_view)
    d = det[rows]
    yaw_known = d & np.isfinite(cols["obj_yaw"][rows]) & np.isfinite(cols["det_yaw"][rows])
    z = lambda a, m: np.where(m.reshape(m.shape + (1,) * (a.ndim - 1)), np.nan_to_num(a), 0.0)  # noqa: E731
    log = DetectionLog(
        robot_pose=cols["robot_pose"][rows], obj_pos=cols["obj_pos"][rows],
        obj_yaw=np.nan_to_num(cols["obj_yaw"][rows]) * yaw_known,
        obj_class=cols["obj_class"][rows].astype(np.int32), detected=d,
        det_pos=z(cols["det_pos"][rows], d), det_yaw=z(cols["det_yaw"][rows], yaw_known),
        label=z(cols["label"][rows], d).astype(np.int32), score=z(cols["score"][rows], d), yaw_known=yaw_known)
    info.update(rows_used=int(rows.size), out_of_view_rows=int((keep & (cols["in_fov"] == 0)).sum()),
                detected_out_of_view=int(det_out.sum()), unknown_class_rows=int((log.obj_class < 0).sum()),
                detections=int(d.sum()), yaw_rows=int(yaw_known.sum()))
    if rows.size == 0:
        raise ValueError(f"{source}: no usable rows (every row is NaN or out of view)")
    return log, info


def read_log(path: PathLike, *, nan_policy: str = "refuse", num_classes: int = 4) -> tuple[DetectionLog, dict]:
    """Reads and validates a ``.npz`` or ``.csv`` detection log. See :func:`validate_log`."""
    return validate_log(load_log_columns(path), source=str(path), nan_policy=nan_policy, num_classes=num_classes)


def write_log(path: PathLike, columns: Mapping[str, Any]) -> None:
    """Writes log columns as ``.npz`` (one array per column) or ``.csv`` (flat header), by suffix."""
    path = pathlib.Path(path)
    cols = {k: np.asarray(columns[k]) for k in LOG_COLUMNS}
    n = cols["robot_pose"].shape[0]
    # Extra columns (e.g. ``frame``, object ids) travel along; readers ignore them.
    extra = {k: np.asarray(v) for k, v in columns.items() if k not in LOG_COLUMNS}
    if path.suffix.lower() == ".npz":
        np.savez(path, **cols, **extra)
        return
    extra = {k: v for k, v in extra.items() if v.shape == (n,) and v.dtype.kind in "biuf"}
    if path.suffix.lower() != ".csv":
        raise ValueError(f"{path}: unknown log format {path.suffix!r} (use .npz or .csv)")
    flat = []
    for column, (_, kind, names) in LOG_COLUMNS.items():
        a = cols[column].astype(np.float64).reshape(cols[column].shape[0], len(names))
        flat.append(a)
    flat += [v.astype(np.float64)[:, None] for v in extra.values()]
    table = np.concatenate(flat, axis=1)
    kinds = [kind for _, kind, names in LOG_COLUMNS.values() for _ in names]
    kinds += ["float" if v.dtype.kind == "f" else "int" for v in extra.values()]
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(CSV_HEADER + tuple(extra))
        for row in table:
            w.writerow(["" if not np.isfinite(v) else (str(int(v)) if k != "float" else repr(float(v)))
                        for v, k in zip(row, kinds)])


# ----------------------------------------------------------------------------------------------
# Simulated logs
# ----------------------------------------------------------------------------------------------

def sample_log(key: chex.PRNGKey, params: SensorParams, robot_pose: chex.Array, obj_pos: chex.Array,
               obj_yaw: chex.Array, obj_class: chex.Array, in_fov: Optional[chex.Array] = None) -> dict:
    """Samples the detection columns of a log for given geometry with ``observation.sample_detection``.

    Pure and jit-able; consumes ``key``. Use it with geometry from the simulator (``sb2g collect``).

    Args:
      key: PRNG key.
      params: the true sensor model.
      robot_pose: ``[N, 4]``; obj_pos: ``[N, 3]``; obj_yaw: ``[N]``; obj_class: ``[N]`` int (true).
      in_fov: ``[N]`` bool, e.g. cone and line of sight from the simulator; default: the cone test of
        ``observation.geometry``. Detections happen only where it is true.

    Returns:
      dict of the log columns (jnp arrays); ``obj_class`` is the true class (set entries to -1 to
      make them unknown).
    """
    n = robot_pose.shape[0]
    keys = jax.random.split(key, n)
    det = jax.vmap(lambda k, x, y, q, c: obs.sample_detection(k, params, x, y, q, c))(
        keys, robot_pose, obj_pos, obj_yaw, obj_class)
    cone = jax.vmap(lambda x, y: obs.geometry(params, x, y).in_cone)(robot_pose, obj_pos)
    view = cone if in_fov is None else jnp.asarray(in_fov, bool)
    return {"robot_pose": robot_pose, "obj_pos": obj_pos, "obj_yaw": obj_yaw,
            "obj_class": jnp.asarray(obj_class, jnp.int32), "in_fov": view, "detected": det.detected & view,
            "det_pos": det.pos, "det_yaw": det.yaw, "label": det.label, "score": det.score}


def simulate_log(key: chex.PRNGKey, params: SensorParams, num_frames: int, *, candidates_per_frame: int = 1,
                 min_range: float = 0.3, distance_power: float = 1.0, class_probs: Optional[chex.Array] = None,
                 unknown_class_fraction: float = 0.0, world_size: float = 40.0) -> dict[str, np.ndarray]:
    """A synthetic log: ``num_frames`` frames with ``candidates_per_frame`` in-view candidates each.

    Geometry: per frame the robot anywhere in a ``world_size`` square with a uniform heading; per
    candidate a 3-D distance ``min_range + (max_range - min_range) * u ** distance_power``
    (``u`` uniform; power 1 is uniform in distance, larger powers favour short range), a height
    offset uniform in ``[-0.5, 1.5]`` m (bounded by the distance), a camera drawn uniformly and a
    bearing uniform across its cone (so ``beta`` spans ``[0, half_fov]``), a uniform yaw and a
    true class from ``class_probs`` (default uniform). A fraction ``unknown_class_fraction`` of rows
    has ``obj_class = -1`` in the log. Consumes ``key``.

    An entry point for tests and ``sb2g collect``-like scripts: it jits :func:`sample_log`.

    Returns:
      numpy columns (the format ``write_log`` and ``validate_log`` take) of
      ``num_frames * candidates_per_frame`` rows, plus an extra ``frame`` column (frame index).
    """
    l = params.num_classes
    k_xy, k_yaw, k_d, k_z, k_cam, k_off, k_oyaw, k_cls, k_unk, k_obs = jax.random.split(key, 10)
    n = num_frames * candidates_per_frame
    frame = jnp.repeat(jnp.arange(num_frames), candidates_per_frame)
    xy = jax.random.uniform(k_xy, (num_frames, 2), minval=-world_size / 2, maxval=world_size / 2)[frame]
    yaw = jax.random.uniform(k_yaw, (num_frames,), minval=-jnp.pi, maxval=jnp.pi)[frame]
    d = min_range + (params.max_range - min_range) * jax.random.uniform(k_d, (n,)) ** distance_power
    dz = jnp.clip(jax.random.uniform(k_z, (n,), minval=-0.5, maxval=1.5), -0.5 * d, 0.5 * d)
    cam = jax.random.randint(k_cam, (n,), 0, params.num_cameras)
    # Slightly inside the cone so float rounding cannot put a row on the wrong side of the limit.
    off = jax.random.uniform(k_off, (n,), minval=-1.0, maxval=1.0) * params.cam_half_fov[cam] * (1 - 1e-5)
    ang = yaw + params.cam_yaw[cam] + off
    r = jnp.sqrt(d * d - dz * dz)
    robot = jnp.concatenate([xy, jnp.zeros((n, 1)), yaw[:, None]], axis=1)
    obj = jnp.stack([xy[:, 0] + r * jnp.cos(ang), xy[:, 1] + r * jnp.sin(ang), dz], axis=1)
    oyaw = jax.random.uniform(k_oyaw, (n,), minval=-jnp.pi, maxval=jnp.pi)
    probs = jnp.full((l,), 1.0 / l) if class_probs is None else jnp.asarray(class_probs)
    cls = jax.random.categorical(k_cls, jnp.log(probs), shape=(n,)).astype(jnp.int32)
    cols = jax.jit(sample_log)(k_obs, params, robot, obj, oyaw, cls)
    unknown = jax.random.uniform(k_unk, (n,)) < unknown_class_fraction
    cols["obj_class"] = jnp.where(unknown, UNKNOWN_CLASS, cols["obj_class"])
    cols["frame"] = frame
    return {k: np.array(v) for k, v in cols.items()}  # writable copies


# ----------------------------------------------------------------------------------------------
# Likelihood
# ----------------------------------------------------------------------------------------------

def log_likelihood(params: SensorParams, log: DetectionLog, class_prior: Optional[chex.Array] = None) -> chex.Array:
    """Per-row log-likelihood of a validated log under ``params`` (module docstring). ``[N]``.

    Pure, differentiable, jit/vmap-able. ``class_prior`` ``[L]`` mixes the class-dependent factors of
    rows with unknown class (default uniform).
    """
    distance, beta = log_geometry(params, log)
    return log_likelihood_given_geometry(params, log, distance, beta, class_prior)


def log_geometry(params: SensorParams, log: DetectionLog) -> tuple[chex.Array, chex.Array]:
    """Distance ``d`` and off-axis angle ``beta`` of every row (camera layout of ``params``). ``[N]`` each."""
    geo = jax.vmap(lambda x, y: obs.geometry(params, x, y))(log.robot_pose, log.obj_pos)
    return geo.distance, geo.beta


def _class_terms(params: SensorParams, cls, d, det, label, zs):
    """Class-dependent log factors (detection, label, censored score) for classes ``cls``.

    Broadcasts: ``cls`` is ``[N]`` (one class per row) or ``[1, L]`` (every class); ``d``, ``det``,
    ``label``, ``zs`` are ``[N]`` or ``[N, 1]`` to match.
    """
    log_pd = jnp.log(params.p0[cls]) - jnp.abs(params.m0[cls] - d) / params.v0[cls]
    log_miss = jnp.log1p(-jnp.exp(log_pd))
    mu = params.score_p[cls] * jnp.exp(-jnp.abs(params.score_m[cls] - d) / params.score_v[cls])
    s = params.score_sigma
    # Censored at 0 and 1 like the sampler's clip: one logcdf with the argument of the right tail.
    tail = norm.logcdf(jnp.where(zs <= 0.0, -mu, mu - 1.0) / s)
    dens = -0.5 * ((zs - mu) / s) ** 2 - jnp.log(s) - 0.5 * _LOG_2PI
    score_ll = jnp.where((zs <= 0.0) | (zs >= 1.0), tail, dens)
    log_conf = jnp.log(params.confusion[cls, label])
    return jnp.where(det, log_pd + log_conf + score_ll, log_miss)


def log_likelihood_given_geometry(params: SensorParams, log: DetectionLog, distance: chex.Array, beta: chex.Array,
                                  class_prior: Optional[chex.Array] = None, *, mixture: bool = True) -> chex.Array:
    """:func:`log_likelihood` with precomputed ``distance``, ``beta`` ``[N]`` (they do not depend on
    the fitted constants, so the fit computes them once). ``[N]``.

    ``mixture=False`` (static) skips the mixture over classes: only correct when no row has an
    unknown class (the fit uses it then, as it is several times cheaper).
    """
    l = params.num_classes
    det = log.detected
    known = log.obj_class >= 0
    ll_class = _class_terms(params, jnp.maximum(log.obj_class, 0), distance, det, log.label, log.score)
    if mixture:
        prior = jnp.full((l,), 1.0 / l) if class_prior is None else class_prior
        every = _class_terms(params, jnp.arange(l)[None, :], distance[:, None], det[:, None], log.label[:, None],
                             log.score[:, None])  # [N, L]
        ll_class = jnp.where(known, ll_class, logsumexp(jnp.log(prior) + every, axis=1))
    g = params.gamma[log.label]
    sp = params.sigma_pd * distance + params.sigma_pb * beta + params.sigma_pl * g
    sq = params.sigma_qd * distance + params.sigma_qb * beta + params.sigma_ql * g
    r2 = jnp.sum((log.det_pos - log.obj_pos) ** 2, axis=1)
    pos_ll = -3.0 * jnp.log(sp) - 0.5 * r2 / sp ** 2 - 1.5 * _LOG_2PI
    e = obs.wrap_angle(log.det_yaw - log.obj_yaw)[:, None] + 2.0 * jnp.pi * jnp.arange(-1.0, 2.0)  # [N, 3]
    yaw_ll = logsumexp(-0.5 * (e / sq[:, None]) ** 2, axis=1) - jnp.log(sq) - 0.5 * _LOG_2PI
    return ll_class + jnp.where(det, pos_ll + jnp.where(log.yaw_known, yaw_ll, 0.0), 0.0)


def normalise_gamma(params: SensorParams) -> SensorParams:
    """The same model with ``gamma[0] = 1`` (``gamma /= gamma[0]``, ``sigma_pl, sigma_ql *= gamma[0]``)."""
    g0 = params.gamma[..., :1]
    return params.replace(gamma=params.gamma / g0, sigma_pl=params.sigma_pl * g0[..., 0],
                          sigma_ql=params.sigma_ql * g0[..., 0])


# ----------------------------------------------------------------------------------------------
# Parameterisation
# ----------------------------------------------------------------------------------------------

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


# ----------------------------------------------------------------------------------------------
# Fit
# ----------------------------------------------------------------------------------------------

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
    l = init.num_classes
    n_rows = log.num_rows
    has_unknown = bool(np.any(np.asarray(log.obj_class) < 0))
    padded, weight_np = _pad(log, _PAD_ROWS)
    with jax.enable_x64(True):
        f64 = lambda x: jnp.asarray(x, jnp.float64)  # noqa: E731
        base = jax.tree_util.tree_map(f64, init)
        base = base.replace(confusion=f64(_empirical_confusion(log, l, init)))
        jlog = _to_jnp(padded, jnp.float64)
        weight = f64(weight_np)
        prior0 = None
        if has_unknown:
            cls = np.asarray(log.obj_class)
            prior0 = f64((np.bincount(cls[cls >= 0], minlength=l) + 1.0) / ((cls >= 0).sum() + l))
        flat0, unravel_u = ravel_pytree(_unconstrain(base, prior0))
        distance, beta = jax.jit(log_geometry)(base, jlog)
        data = (base, jlog, distance, beta, weight)

        theta, adam_loss, steps, stopped = jax.block_until_ready(_run_adam(
            flat0, *data, f64(learning_rate), f64(rel_tol), has_unknown=has_unknown, max_steps=max_steps,
            patience=patience))
        t_adam = time.perf_counter() - t0

        # Newton refinement with the Hessian at adam's point reused for every step (a chord method:
        # linear convergence, but each step costs one gradient instead of one Hessian), then one
        # Hessian at the result for the standard errors.
        theta_adam = theta
        newton_trace = []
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
            newton_trace.append({"step_size": t, "nll_decrease": decrease})
            if decrease < 1e-6:
                break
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
        values = {k: np.asarray(x) for k, x in public64.items()}
        std_errors = {k: np.asarray(x) for k, x in unravel_pub(jnp.asarray(se)).items()}
        # How far the Newton refinement moved the estimate from where adam stopped, in SEs.
        moved = np.abs(np.asarray(_public_jit(theta, base, has_unknown)) - np.asarray(
            _public_jit(theta_adam, base, has_unknown)))
        ok = np.isfinite(se) & (se > 0)
        shift_max = float(np.max(np.where(ok, moved / np.where(ok, se, 1.0), 0.0)))
        total_ll = -float(loss)
        grad_norm = float(np.max(np.abs(np.asarray(g))))
        unidentified = sorted(k for k, s in std_errors.items() if not np.all(np.isfinite(s)))
        eig = w
        prior = None if prior is None else np.asarray(prior)
        params64 = jax.tree_util.tree_map(np.asarray, params64)
        adam_loss = float(adam_loss)

    params32 = jax.tree_util.tree_map(lambda x: jnp.asarray(x, jnp.float32), params64)
    report = {
        "rows": n_rows, "detections": int(np.asarray(log.detected).sum()),
        "log_likelihood": total_ll, "mean_log_likelihood": total_ll / n_rows,
        "optimizer": {"name": "adam", "schedule": "cosine_decay", "learning_rate": learning_rate,
                      "max_steps": max_steps, "steps": int(steps), "early_stopped": bool(stopped),
                      "adam_mean_nll": adam_loss, "newton_steps": newton_trace,
                      "newton_shift_max_se": shift_max, "final_max_abs_grad": grad_norm,
                      "seconds_adam": t_adam, "seconds_total": time.perf_counter() - t0},
        "hessian": {"num_parameters": int(eig.size), "min_eigenvalue": float(eig.min()),
                    "max_eigenvalue": float(eig.max()), "singular_directions": int((~good).sum()),
                    "singular_rtol": _SINGULAR_RTOL, "unidentified": unidentified},
        "normalisation": "gamma[0] = 1: sigma_pl and sigma_ql are the class-0 terms; identifiable are "
                         "sigma_pl_gamma = sigma_pl * gamma, sigma_ql_gamma = sigma_ql * gamma and gamma / gamma[0]",
    }
    return FitResult(params=params32, class_prior=prior, values=values,
                     std_errors=std_errors, log_likelihood=total_ll, report=report)


# ----------------------------------------------------------------------------------------------
# Reliability
# ----------------------------------------------------------------------------------------------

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


# ----------------------------------------------------------------------------------------------
# Saving and loading
# ----------------------------------------------------------------------------------------------

def sensor_to_dict(params: SensorParams) -> dict:
    """The ``SensorParams`` fields by public name as JSON-ready floats / nested lists."""
    return {k: np.asarray(getattr(params, k), np.float64).tolist() for k in params.__dataclass_fields__}


def sensor_from_dict(fields: Mapping[str, Any], *, source: str = "<dict>") -> SensorParams:
    """Builds and validates ``SensorParams`` from public field names (every field required)."""
    names = list(SensorParams.__dataclass_fields__)
    missing = [k for k in names if k not in fields]
    if missing:
        raise ValueError(f"{source}: sensor is missing field(s) {', '.join(missing)}")
    unknown = sorted(set(fields) - set(names))
    if unknown:
        raise ValueError(f"{source}: unknown sensor field(s) {', '.join(unknown)}")
    try:
        params = SensorParams(**{k: jnp.asarray(np.asarray(fields[k], np.float64), jnp.float32) for k in names})
    except (TypeError, ValueError) as err:
        raise TypeError(f"{source}: sensor fields must be numbers or lists of numbers ({err})") from err
    return params.validate()


def _jsonable(x):
    if isinstance(x, dict):
        return {k: _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, (np.ndarray, jax.Array, np.generic)):
        a = np.asarray(x)
        return _jsonable(a.tolist()) if a.ndim else _jsonable(a.item())
    if isinstance(x, float) and not math.isfinite(x):
        return None if math.isnan(x) else ("inf" if x > 0 else "-inf")
    return x


def write_fit_json(path: PathLike, params: SensorParams, report: Optional[dict] = None) -> None:
    """Writes ``{"sensor": {field: value}, "report": {...}}`` (``inf`` standard errors as "inf")."""
    doc = {"sensor": sensor_to_dict(params)}
    if report is not None:
        doc["report"] = _jsonable(report)
    pathlib.Path(path).write_text(json.dumps(doc, indent=1, allow_nan=False))


def read_sensor_json(path: PathLike) -> SensorParams:
    """Reads ``SensorParams`` from JSON: ``{"sensor": {...}, ...}`` or a flat ``{field: value}``."""
    doc = json.loads(pathlib.Path(path).read_text())
    if not isinstance(doc, dict):
        raise ValueError(f"{path}: expected a JSON object with the SensorParams fields")
    return sensor_from_dict(doc.get("sensor", doc), source=str(path))


def save_params(path: PathLike, params: SensorParams) -> None:
    """Saves ``SensorParams`` as an orbax checkpoint directory (overwrites)."""
    import orbax.checkpoint as ocp

    tree = {k: np.asarray(getattr(params, k)) for k in params.__dataclass_fields__}
    ocp.PyTreeCheckpointer().save(pathlib.Path(path).absolute(), tree, force=True)


def load_params(path: PathLike) -> SensorParams:
    """Restores ``SensorParams`` saved by :func:`save_params` (validated)."""
    import orbax.checkpoint as ocp

    tree = ocp.PyTreeCheckpointer().restore(pathlib.Path(path).absolute())
    return sensor_from_dict(tree, source=str(path))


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
