"""Reading ROS map_server maps: the YAML file, PGM/PNG images, map_server's pixel rule, origin yaw.

``load_ros_map`` returns the map as a trinary grid (-1 unknown, 0 free, 1 occupied) in the world
frame; ``world_from_map.from_ros_map`` turns maps into a ``World``. The YAML parser reads
map_server's flat ``key: value`` files (comments, quoted strings, inline lists), so PyYAML is not
needed. Errors name the file and the problem.
"""

from __future__ import annotations

import math
import pathlib
from typing import Any

import numpy as np

from sb2g_jax.world_pytree import _FREE, _OCC, _UNKNOWN


def _parse_scalar(text: str, where: str):
    """A YAML scalar: quoted string, bool, null, int, float, else the bare string."""
    t = text.strip()
    if not t:
        return None
    if t[0] in "\"'":
        if len(t) < 2 or t[-1] != t[0]:
            raise ValueError(f"{where}: unterminated quoted string {text.strip()!r}")
        return t[1:-1]
    low = t.lower()
    if low in ("true", "yes", "on"):
        return True
    if low in ("false", "no", "off"):
        return False
    if low in ("null", "~"):
        return None
    try:
        return int(t)
    except ValueError:
        pass
    try:
        return float(t)
    except ValueError:
        return t


def _strip_comment(line: str) -> str:
    """The line without its ``#`` comment (a ``#`` inside quotes or inside a word is kept)."""
    quote = None
    for i, ch in enumerate(line):
        if quote:
            if ch == quote:
                quote = None
        elif ch in "\"'":
            quote = ch
        elif ch == "#" and (i == 0 or line[i - 1] in " \t"):
            return line[:i]
    return line


def parse_map_yaml(path) -> dict[str, Any]:
    """Parses a ROS map_server YAML file (flat ``key: value`` lines, comments, quoted strings, inline lists).

    Raises:
      FileNotFoundError: the file does not exist. ValueError: a line is not ``key: value``, a key repeats,
      or the file uses YAML this parser does not read (nesting, block lists); the message names the file.
    """
    path = pathlib.Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: map YAML file not found")
    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as e:
        raise ValueError(f"{path}: cannot read map YAML ({e})") from e
    out: dict[str, Any] = {}
    for n, raw in enumerate(text.splitlines(), 1):
        line = _strip_comment(raw).rstrip()
        if not line.strip() or line.strip() in ("---", "..."):
            continue
        where = f"{path}:{n}"
        if line[0] in " \t" or line.lstrip().startswith("- "):
            raise ValueError(f"{where}: nested YAML is not supported in a map file: {raw.strip()!r}")
        if ":" not in line:
            raise ValueError(f"{where}: expected 'key: value', got {raw.strip()!r}")
        k, v = line.split(":", 1)
        k = k.strip().strip("\"'")
        if not k:
            raise ValueError(f"{where}: empty key")
        if k in out:
            raise ValueError(f"{where}: duplicate key {k!r}")
        v = v.strip()
        if v.startswith("["):
            if not v.endswith("]"):
                raise ValueError(f"{where}: unterminated list for key {k!r}")
            inner = v[1:-1].strip()
            out[k] = [_parse_scalar(p, where) for p in inner.split(",")] if inner else []
        else:
            out[k] = _parse_scalar(v, where)
    return out


def _read_pgm(path: pathlib.Path) -> np.ndarray:
    """Reads a binary (P5, 8 or 16 bit) or ASCII (P2) PGM as uint8 ``[h, w]`` (16-bit scaled to 0..255)."""
    data = path.read_bytes()
    magic = data[:2]
    if magic not in (b"P5", b"P2"):
        raise ValueError(f"{path}: not a PGM image (header {data[:2]!r}, expected P5 or P2)")
    fields, i = [], 2
    while len(fields) < 3:
        while i < len(data) and data[i:i + 1].isspace():
            i += 1
        if i < len(data) and data[i:i + 1] == b"#":
            while i < len(data) and data[i:i + 1] not in (b"\n", b"\r"):
                i += 1
            continue
        j = i
        while j < len(data) and not data[j:j + 1].isspace() and data[j:j + 1] != b"#":
            j += 1
        if j == i:
            raise ValueError(f"{path}: truncated PGM header")
        try:
            fields.append(int(data[i:j]))
        except ValueError:
            raise ValueError(f"{path}: bad PGM header field {data[i:j]!r}") from None
        i = j
    w, h, maxval = fields
    if w < 1 or h < 1 or not 1 <= maxval <= 65535:
        raise ValueError(f"{path}: bad PGM header (width {w}, height {h}, maxval {maxval})")
    if magic == b"P5":
        i += 1  # exactly one whitespace byte after maxval
        dtype = np.dtype(">u2") if maxval > 255 else np.dtype(np.uint8)
        n = w * h * dtype.itemsize
        if len(data) - i < n:
            raise ValueError(f"{path}: truncated PGM data ({len(data) - i} bytes, expected {n})")
        pix = np.frombuffer(data, dtype=dtype, count=w * h, offset=i).reshape(h, w).astype(np.float64)
    else:
        tokens = data[i:].split()
        if len(tokens) < w * h:
            raise ValueError(f"{path}: truncated PGM data ({len(tokens)} values, expected {w * h})")
        try:
            pix = np.array([int(t) for t in tokens[:w * h]], dtype=np.float64).reshape(h, w)
        except ValueError:
            raise ValueError(f"{path}: non-integer value in ASCII PGM data") from None
    if pix.max(initial=0) > maxval:
        raise ValueError(f"{path}: pixel value above maxval {maxval}")
    if maxval != 255:
        pix = np.round(pix * 255.0 / maxval)
    return pix.astype(np.uint8)


def _read_image(path: pathlib.Path) -> np.ndarray:
    """Reads a map image as uint8 greyscale ``[h, w]``, row 0 the top. Colour channels are averaged
    (as map_server does); an alpha channel is ignored."""
    if not path.is_file():
        raise FileNotFoundError(f"{path}: map image not found")
    if path.suffix.lower() in (".pgm", ".pnm"):
        return _read_pgm(path)
    try:
        from PIL import Image
        with Image.open(path) as im:
            im.load()
            mode = im.mode
            if mode == "P":
                im = im.convert("RGBA")
                mode = "RGBA"
            a = np.asarray(im)
    except Exception as e:  # Pillow raises several types for unreadable files
        raise ValueError(f"{path}: cannot read map image ({e})") from e
    if mode in ("I;16", "I;16B", "I;16L", "I"):
        return np.round(np.clip(a.astype(np.float64), 0, 65535) * 255.0 / 65535).astype(np.uint8)
    if a.ndim == 3:
        channels = a.shape[2] - 1 if mode in ("LA", "RGBA") else a.shape[2]
        a = np.round(a[..., :channels].astype(np.float64).mean(axis=2))
    if mode == "1":
        a = a.astype(np.uint8) * 255
    return np.asarray(a, dtype=np.uint8)


def _classify(pix: np.ndarray, negate: bool, occ_th: float, free_th: float, mode: str) -> np.ndarray:
    """map_server's pixel rule: int8 -1/0/1, same orientation as ``pix``."""
    p = pix.astype(np.float64)
    if negate:
        p = 255.0 - p
    if mode == "raw":
        # The pixel value is the occupancy in percent (0 free, 100 occupied); anything above 100 is unknown.
        occ = p / 100.0
        known = p <= 100
    else:
        occ = (255.0 - p) / 255.0
        known = np.ones(p.shape, bool)
    out = np.full(p.shape, _UNKNOWN, np.int8)
    out[known & (occ > occ_th)] = _OCC
    out[known & (occ < free_th)] = _FREE
    return out


def load_ros_map(yaml_path):
    """Reads a ROS map_server map: returns ``(tri [H, W] int8 -1/0/1 with row 0 at the smallest y, resolution,
    origin (x, y), meta)`` in the world frame. A nonzero origin yaw is rotated into the world frame
    (:func:`rotate_to_world`: exact for multiples of pi/2, else resampled at half the resolution,
    which is the ``resolution`` returned; ``meta["resolution"]`` keeps the file's). No cropping.
    Errors name the file and the problem."""
    yaml_path = pathlib.Path(yaml_path)
    meta = parse_map_yaml(yaml_path)
    for k in ("image", "resolution", "origin"):
        if k not in meta or meta[k] is None:
            raise ValueError(f"{yaml_path}: missing required key {k!r}")
    image = meta["image"]
    if not isinstance(image, str) or not image:
        raise ValueError(f"{yaml_path}: 'image' must be a file name, got {image!r}")
    res = meta["resolution"]
    if isinstance(res, bool) or not isinstance(res, (int, float)) or not math.isfinite(res) or res <= 0:
        raise ValueError(f"{yaml_path}: 'resolution' must be a positive number, got {res!r}")
    origin = meta["origin"]
    if not isinstance(origin, list) or len(origin) not in (2, 3) or \
            not all(isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) for v in origin):
        raise ValueError(f"{yaml_path}: 'origin' must be a list [x, y, yaw] of numbers, got {origin!r}")
    negate = meta.get("negate", 0)
    if negate not in (0, 1, True, False):
        raise ValueError(f"{yaml_path}: 'negate' must be 0 or 1, got {negate!r}")
    occ_th = meta.get("occupied_thresh", 0.65)
    free_th = meta.get("free_thresh", 0.196)
    for name, v in (("occupied_thresh", occ_th), ("free_thresh", free_th)):
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not 0.0 <= v <= 1.0:
            raise ValueError(f"{yaml_path}: {name!r} must be a number in [0, 1], got {v!r}")
    if free_th > occ_th:
        raise ValueError(f"{yaml_path}: free_thresh {free_th} is above occupied_thresh {occ_th}")
    mode = meta.get("mode", "trinary")
    if mode is None:
        mode = "trinary"
    if not isinstance(mode, str) or mode.lower() not in ("trinary", "scale", "raw"):
        raise ValueError(f"{yaml_path}: 'mode' must be trinary, scale or raw, got {mode!r}")
    img_path = pathlib.Path(image)
    if not img_path.is_absolute():
        img_path = yaml_path.parent / img_path
    pix = _read_image(img_path)
    tri = _classify(pix, bool(negate), float(occ_th), float(free_th), mode.lower())
    yaw = float(origin[2]) if len(origin) == 3 else 0.0
    tri, res_out, xy = rotate_to_world(np.flipud(tri), float(res), np.array(origin[:2], dtype=np.float64), yaw)
    return tri, res_out, xy, meta


def rotate_to_world(tri: np.ndarray, res: float, origin_xy, yaw: float):
    """A map whose lower-left pixel has the pose ``(origin_xy, yaw)`` (ROS map_server's ``origin``)
    as an axis-aligned grid of the world frame: ``(tri' [H', W'], resolution', origin')``.

    ``tri [H, W]`` has row 0 at the smallest map-frame y. Pixel ``(r, c)`` covers the map-frame square
    ``[c, c + 1) x [r, r + 1)`` times ``res``, placed in the world by ``origin + R(yaw) p``. The output
    covers the rotated image's bounding box; each of its cells takes the pixel under its centre
    (nearest neighbour), outside the image unknown. For yaws within 1e-6 rad of a multiple of pi/2
    the resolution is kept and every output cell is exactly one pixel (a lossless rotation). Other
    yaws are resampled at half the resolution, so that a wall one pixel thick stays connected
    (every point of a rotated pixel lies within half a pixel of an output centre it covers); the
    world's coarser cells then take any occupied pixel, as for any map.
    """
    origin_xy = np.asarray(origin_xy, np.float64)
    if not math.isfinite(yaw):
        raise ValueError(f"origin yaw must be finite, got {yaw}")
    quarter = yaw / (math.pi / 2)
    k = int(round(quarter))
    if abs(quarter - k) * (math.pi / 2) <= 1e-6:
        k %= 4
        if k == 0:
            return tri.copy(), res, origin_xy
        # Counter-clockwise quarter turns of the (y, x)-indexed array: np.rot90 on the flipped
        # (row 0 at the top) image is counter-clockwise in the plane.
        out = np.flipud(np.rot90(np.flipud(tri), k)).copy()
        h, w = tri.shape
        corner = {1: (-h, 0), 2: (-w, -h), 3: (0, -w)}[k]  # the rotated image's lower-left corner, in pixels
        return out, res, origin_xy + res * np.array(corner, np.float64)
    out_res = res / 2.0
    h, w = tri.shape
    c, s = math.cos(yaw), math.sin(yaw)
    corners = np.array([[0, 0], [w, 0], [0, h], [w, h]], np.float64) * res
    world = corners @ np.array([[c, s], [-s, c]])  # rows: R(yaw) p
    lo, hi = world.min(0), world.max(0)
    n_c, n_r = (int(math.ceil((hi[i] - lo[i]) / out_res - 1e-9)) for i in (0, 1))
    xs = lo[0] + (np.arange(n_c) + 0.5) * out_res
    ys = lo[1] + (np.arange(n_r) + 0.5) * out_res
    gx, gy = np.meshgrid(xs, ys)  # [n_r, n_c], offsets from the origin
    lx, ly = c * gx + s * gy, -s * gx + c * gy  # R(yaw)^T (X - origin)
    col, row = np.floor(lx / res).astype(np.int64), np.floor(ly / res).astype(np.int64)
    inside = (col >= 0) & (col < w) & (row >= 0) & (row < h)
    out = np.full((n_r, n_c), _UNKNOWN, np.int8)
    out[inside] = tri[row[inside], col[inside]]
    return out, out_res, origin_xy + lo


__all__ = ["parse_map_yaml", "load_ros_map", "rotate_to_world"]
