"""Detection logs: the container, reading (``.npz``, ``.csv``), validation and writing.

The format (columns, types, NaN rows and ``nan_policy``) is documented in ``sb2g_jax.calibrate``,
the public face of calibration; this module implements it.
"""

from __future__ import annotations

import csv
import math
import os
import pathlib
import warnings
import zipfile
import zlib
from typing import Any, Mapping, Union

import chex
import numpy as np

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
_FIRST_INDICES = 10  # how many offending row indices an error or warning lists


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


def _typed_columns(columns: Mapping[str, Any], source: str) -> tuple[dict[str, np.ndarray], int]:
    """Every ``LOG_COLUMNS`` column as float64 (NaN kept) of its shape, all with the same row count."""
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
    return cols, num_rows


def _nan_rows(cols: dict[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """``(needed [N], det [N])``: rows with NaN in a needed column, and rows marked detected."""
    def bad(a):
        return ~np.isfinite(a) if a.ndim == 1 else ~np.all(np.isfinite(a), axis=1)

    needed = bad(cols["robot_pose"]) | bad(cols["obj_pos"]) | bad(cols["obj_class"]) | bad(cols["in_fov"]) | bad(
        cols["detected"])
    det = np.nan_to_num(cols["detected"], nan=0.0) == 1
    needed |= det & (bad(cols["det_pos"]) | bad(cols["label"]) | bad(cols["score"]))
    return needed, det


def _check_ranges(cols: dict[str, np.ndarray], keep, det, num_classes: int, source: str) -> None:
    """Classes in ``[-1, L)`` on kept rows; labels in ``[0, L)`` and scores in ``[0, 1]`` on detected in-view rows."""
    cls = np.where(keep, cols["obj_class"], 0)
    if np.any((cls < UNKNOWN_CLASS) | (cls >= num_classes)):
        i = int(np.flatnonzero((cls < UNKNOWN_CLASS) | (cls >= num_classes))[0])
        raise ValueError(f"{source}: column 'obj_class' must be in [-1, {num_classes}), got {cls[i]:g} at row {i}")
    det_keep = keep & (cols["in_fov"] == 1) & det
    lab = np.where(det_keep, cols["label"], 0)
    if np.any((lab < 0) | (lab >= num_classes)):
        i = int(np.flatnonzero((lab < 0) | (lab >= num_classes))[0])
        raise ValueError(f"{source}: column 'label' must be in [0, {num_classes}) on detected rows, "
                         f"got {lab[i]:g} at row {i}")
    sc = np.where(det_keep, cols["score"], 0.5)
    if np.any((sc < 0) | (sc > 1)):
        i = int(np.flatnonzero((sc < 0) | (sc > 1))[0])
        raise ValueError(f"{source}: column 'score' must be in [0, 1] on detected rows, got {sc[i]:g} at row {i}")


def _rows_log(cols: dict[str, np.ndarray], rows, det) -> DetectionLog:
    """The ``DetectionLog`` of ``rows``, NaN-free: unused detection fields and unknown yaws zeroed."""
    d = det[rows]
    yaw_known = d & np.isfinite(cols["obj_yaw"][rows]) & np.isfinite(cols["det_yaw"][rows])
    z = lambda a, m: np.where(m.reshape(m.shape + (1,) * (a.ndim - 1)), np.nan_to_num(a), 0.0)  # noqa: E731
    return DetectionLog(
        robot_pose=cols["robot_pose"][rows], obj_pos=cols["obj_pos"][rows],
        obj_yaw=np.nan_to_num(cols["obj_yaw"][rows]) * yaw_known,
        obj_class=cols["obj_class"][rows].astype(np.int32), detected=d,
        det_pos=z(cols["det_pos"][rows], d), det_yaw=z(cols["det_yaw"][rows], yaw_known),
        label=z(cols["label"][rows], d).astype(np.int32), score=z(cols["score"][rows], d), yaw_known=yaw_known)


def validate_log(columns: Mapping[str, Any], *, source: str = "<log>", nan_policy: str = "refuse",
                 num_classes: int = 4) -> tuple[DetectionLog, dict]:
    """Validates raw log columns and returns the in-view, NaN-free rows and what was done.

    Args:
      columns: mapping column name -> array (see ``sb2g_jax.calibrate`` for names and shapes).
      source: file name used in error messages.
      nan_policy: ``"refuse"``, ``"skip"`` or ``"report"`` (``sb2g_jax.calibrate``).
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
    cols, num_rows = _typed_columns(columns, source)
    needed, det = _nan_rows(cols)
    nan_idx = np.flatnonzero(needed)
    info: dict[str, Any] = {"source": source, "rows_read": int(num_rows), "nan_rows": int(nan_idx.size),
                            "nan_row_indices": nan_idx[:_FIRST_INDICES].tolist(), "nan_policy": nan_policy,
                            "ignored_columns": sorted(set(columns) - set(LOG_COLUMNS))}
    if nan_idx.size:
        msg = (f"{source}: {nan_idx.size} NaN row(s) (NaN in a needed column), first at rows "
               f"{nan_idx[:_FIRST_INDICES].tolist()}")
        if nan_policy == "refuse":
            raise NanRowsError(msg)
        if nan_policy == "report":
            warnings.warn(msg + "; these rows are dropped", UserWarning, stacklevel=2)
    keep = ~needed
    _check_ranges(cols, keep, det, num_classes, source)
    in_view = keep & (cols["in_fov"] == 1)
    det_out = keep & (cols["in_fov"] == 0) & det
    if det_out.any():
        warnings.warn(f"{source}: {int(det_out.sum())} row(s) detected although in_fov is false (first at rows "
                      f"{np.flatnonzero(det_out)[:_FIRST_INDICES].tolist()}); dropped with the other out-of-view rows",
                      UserWarning, stacklevel=2)
    rows = np.flatnonzero(in_view)
    log = _rows_log(cols, rows, det)
    info.update(rows_used=int(rows.size), out_of_view_rows=int((keep & (cols["in_fov"] == 0)).sum()),
                detected_out_of_view=int(det_out.sum()), unknown_class_rows=int((log.obj_class < 0).sum()),
                detections=int(log.detected.sum()), yaw_rows=int(log.yaw_known.sum()))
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


__all__ = ["PathLike", "NAN_POLICIES", "UNKNOWN_CLASS", "LOG_COLUMNS", "CSV_HEADER", "DetectionLog", "NanRowsError",
           "load_log_columns", "validate_log", "read_log", "write_log"]
