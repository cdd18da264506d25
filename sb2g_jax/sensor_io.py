"""``SensorParams`` as JSON (the format ``--sensor`` reads and ``sb2g calibrate`` writes) and as orbax checkpoints."""

from __future__ import annotations

import json
import math
import pathlib
from typing import Any, Mapping, Optional

import jax
import jax.numpy as jnp
import numpy as np

from sb2g_jax.calib_log import PathLike
from sb2g_jax.config import SensorParams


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


__all__ = ["sensor_to_dict", "sensor_from_dict", "write_fit_json", "read_sensor_json", "save_params", "load_params"]
