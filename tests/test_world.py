"""Worlds: the procedural office, ROS map_server loading, object placement, wall boxes, padding.

References: hand-computed map_server pixel classification on tiny images; the exact cell cover of
the wall boxes (rasterised back, compared cell by cell, no tolerance: both are integer grids);
reachability by an independent deque BFS over the clearance-eroded free cells.
"""

import collections
import math
import pathlib
import time
import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from sb2g_jax import raster
from sb2g_jax import world as W
from sb2g_jax.config import DOOR, FIRE_EXTINGUISHER, OTHER, STAIRS

MAPS_DIR = pathlib.Path(__file__).resolve().parents[1].parent / "shared" / "maps"
MAP_NAMES = sorted(p.name for p in MAPS_DIR.iterdir() if p.is_dir()) if MAPS_DIR.is_dir() else []
needs_maps = pytest.mark.skipif(not MAPS_DIR.is_dir(), reason=f"shared maps folder {MAPS_DIR} not found")
# Loading budget per map (s); the brief asks < 5 s for the largest.
_LOAD_BUDGET_S = 5.0


@pytest.fixture(scope="module")
def office_world():
    return W.office(jax.random.key(0))


@pytest.fixture(scope="module")
def map_worlds():
    if not MAPS_DIR.is_dir():
        pytest.skip(f"shared maps folder {MAPS_DIR} not found")
    out, times = {}, {}
    with warnings.catch_warnings(record=True) as caught:  # the paper's two floors and full object set
        warnings.simplefilter("always")
        for name in MAP_NAMES:
            t = time.perf_counter()
            out[name] = W.builtin_world(name, jax.random.key(1), directory=MAPS_DIR, num_floors=2)
            times[name] = time.perf_counter() - t
    assert not [str(c.message) for c in caught if issubclass(c.category, UserWarning)]
    return out, times


def _np(world):
    """The world with NumPy leaves (indexing a NumPy array is cheaper than dispatching a JAX op)."""
    return jax.tree.map(np.asarray, world)


def _counts(world):
    mask, cls = np.asarray(world.obj_mask), np.asarray(world.obj_class)
    return {c: int((mask & (cls == c)).sum()) for c in (FIRE_EXTINGUISHER, DOOR, STAIRS, OTHER)}


def _cell(world, xy):
    res, org = float(world.resolution), np.asarray(world.origin, np.float64)
    return int(math.floor((xy[1] - org[1]) / res)), int(math.floor((xy[0] - org[0]) / res))


def _bfs_reach(world, clearance=W.ROBOT_CLEARANCE):
    """Independent reference: deque BFS over traversable cells, crossing floors at stair ends."""
    world = _np(world)
    occ = np.asarray(world.occupancy)
    f_count, h, w = occ.shape
    res = float(world.resolution)
    k = int(math.ceil(clearance / res + 0.5))
    trav = np.zeros(occ.shape, bool)
    for f in range(f_count):
        for r in range(h):
            for c in range(w):
                if occ[f, r, c] != 0:
                    continue
                ok = True
                for dr in range(-k, k + 1):
                    for dc in range(-k, k + 1):
                        d = res * math.hypot(max(0, abs(dr) - 0.5), max(0, abs(dc) - 0.5))
                        rr, cc = r + dr, c + dc
                        if d < clearance and not (0 <= rr < h and 0 <= cc < w and occ[f, rr, cc] == 0):
                            ok = False
                            break
                    if not ok:
                        break
                trav[f, r, c] = ok
    stairs = [(int(world.obj_floor[i]), _cell(world, np.asarray(world.obj_pos[i])),
               _cell(world, np.asarray(world.stair_top[i])))
              for i in np.nonzero(np.asarray(world.obj_mask) & (np.asarray(world.obj_class) == STAIRS))[0]]
    seen = np.zeros(occ.shape, bool)
    start = (0,) + _cell(world, np.asarray(world.start_pose))
    queue = collections.deque([start] if trav[start] else [])
    seen[start] = trav[start]
    while queue:
        f, r, c = queue.popleft()
        nxt = [(f, r + 1, c), (f, r - 1, c), (f, r, c + 1), (f, r, c - 1)]
        for sf, bottom, top in stairs:
            if (f, r, c) == (sf,) + bottom:
                nxt.append((sf + 1,) + top)
            if (f, r, c) == (sf + 1,) + top:
                nxt.append((sf,) + bottom)
        for q in nxt:
            if 0 <= q[1] < h and 0 <= q[2] < w and trav[q] and not seen[q]:
                seen[q] = True
                queue.append(q)
    return seen


# ---------------------------------------------------------------------------------------------- office


def test_office_counts_floors_and_shapes(office_world):
    w = office_world
    assert _counts(w) == {FIRE_EXTINGUISHER: 5, DOOR: 3, STAIRS: 2, OTHER: 4}
    assert w.occupancy.shape == (2, 80, 152) and w.occupancy.dtype == jnp.int8
    assert set(np.unique(np.asarray(w.occupancy))) <= {0, 1}
    assert w.obj_pos.shape == (W.MAX_OBJECTS, 3) and w.wall_boxes.shape == (2, W.OFFICE_MAX_WALL_BOXES, 4)
    mask, cls, floor = np.asarray(w.obj_mask), np.asarray(w.obj_class), np.asarray(w.obj_floor)
    assert set(floor[mask & (cls != STAIRS)]) == {0, 1}  # spread over both floors
    assert np.all(floor[mask & (cls == STAIRS)] == 0)
    np.testing.assert_allclose(np.asarray(w.stair_top)[mask & (cls == STAIRS), 2], 5.0)
    z = np.asarray(w.obj_pos)[:, 2] - floor * 5.0
    np.testing.assert_allclose(z[mask & (cls == FIRE_EXTINGUISHER)], 1.0, atol=1e-6)
    np.testing.assert_allclose(z[mask & (cls == DOOR)], 1.0, atol=1e-6)
    np.testing.assert_allclose(z[mask & (cls == STAIRS)], 0.0, atol=1e-6)
    gauge = np.asarray(w.gauge_pressure)
    assert np.all(gauge[mask & (cls == FIRE_EXTINGUISHER)] > 0) and np.all(gauge[cls != FIRE_EXTINGUISHER] == 0)
    assert not np.any(np.asarray(w.door_open))  # the paper's doors are closed
    assert np.all(np.asarray(w.door_width)[mask & (cls == DOOR)] >= 1.0)
    assert float(w.start_pose[2]) == 0.0


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_office_connected(seed):
    w = W.office(jax.random.key(seed))
    _, ok = W.reachability(w)
    assert ok[np.asarray(w.obj_mask)].all()
    assert not ok[~np.asarray(w.obj_mask)].any()


def test_office_reachability_matches_reference_bfs(office_world):
    reach, _ = W.reachability(office_world)
    np.testing.assert_array_equal(reach, _bfs_reach(office_world))
    assert reach[1].any()  # floor 1 is reached through the stairs


def _check_wall_objects(w):
    w = _np(w)
    occ = np.asarray(w.occupancy)
    mask, cls = np.asarray(w.obj_mask), np.asarray(w.obj_class)
    for i in np.nonzero(mask & ((cls == FIRE_EXTINGUISHER) | (cls == OTHER)))[0]:
        f = int(w.obj_floor[i])
        r, c = _cell(w, np.asarray(w.obj_pos[i]))
        yaw = float(w.obj_yaw[i])
        dr, dc = int(round(math.sin(yaw))), int(round(math.cos(yaw)))
        assert abs(dr) + abs(dc) == 1, "facing is axis-aligned"
        assert occ[f, r, c] == 0, "object cell is free"
        assert occ[f, r - dr, c - dc] == 1, "wall behind the object"
        assert occ[f, r + dr, c + dc] == 0 and occ[f, r + 2 * dr, c + 2 * dc] == 0, "faces into free space"


def _check_doors(w):
    w = _np(w)
    occ = np.asarray(w.occupancy)
    res = float(w.resolution)
    mask, cls = np.asarray(w.obj_mask), np.asarray(w.obj_class)
    for i in np.nonzero(mask & (cls == DOOR))[0]:
        f = int(w.obj_floor[i])
        xy = np.asarray(w.obj_pos[i, :2], np.float64)
        yaw, width = float(w.obj_yaw[i]), float(w.door_width[i])
        assert occ[f][_cell(w, xy)] == 0, "door stands in a free doorway cell"
        along = np.array([-math.sin(yaw), math.cos(yaw)])  # in the door plane
        for s in (-1, 1):
            inside = xy + s * along * (width / 2 - 0.5 * res)
            jamb = xy + s * along * (width / 2 + 0.5 * res)
            assert occ[f][_cell(w, inside)] == 0, "doorway free across its width"
            assert occ[f][_cell(w, jamb)] == 1, "a wall on each side of the doorway"


def test_office_objects_on_walls_and_in_doorways(office_world):
    for seed in range(3):
        w = office_world if seed == 0 else W.office(jax.random.key(seed))
        _check_wall_objects(w)
        _check_doors(w)


def test_office_stairwells_free_on_both_floors(office_world):
    w = _np(office_world)
    occ = np.asarray(w.occupancy)
    for i in np.nonzero(np.asarray(w.obj_mask) & (np.asarray(w.obj_class) == STAIRS))[0]:
        p, t = np.asarray(w.obj_pos[i, :2]), np.asarray(w.stair_top[i, :2])
        np.testing.assert_allclose(np.linalg.norm(t - p), float(w.stair_length[i]), rtol=1e-6)
        for s in np.linspace(0, 1, 9):
            for f in (0, 1):
                assert occ[f][_cell(w, p + s * (t - p))] == 0


def test_office_same_key_same_world_different_key_different():
    a, b = W.office(jax.random.key(7)), W.office(jax.random.key(7))
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    c = W.office(jax.random.key(8))
    assert not np.array_equal(np.asarray(a.occupancy), np.asarray(c.occupancy))
    assert not np.array_equal(np.asarray(a.obj_pos), np.asarray(c.obj_pos))
    # Raw uint32 keys work too.
    d = W.office(jax.random.PRNGKey(7))
    assert d.occupancy.shape == a.occupancy.shape


def _check_boxes(w):
    w = _np(w)
    occ = np.asarray(w.occupancy)
    boxes, mask = np.asarray(w.wall_boxes), np.asarray(w.wall_mask)
    for f in range(occ.shape[0]):
        box_cells = W.rasterize_boxes(boxes[f], mask[f], occ.shape[1:], w.resolution, w.origin)
        np.testing.assert_array_equal(box_cells, occ[f] == 1)
        b = boxes[f].astype(np.float64)[mask[f]]
        area = ((b[:, 2] - b[:, 0]) * (b[:, 3] - b[:, 1])).sum() / float(w.resolution) ** 2
        np.testing.assert_allclose(area, (occ[f] == 1).sum(), rtol=1e-4)  # disjoint: areas add up
        assert not boxes[f][~mask[f]].any()


def test_office_wall_boxes_cover_exactly(office_world):
    _check_boxes(office_world)
    assert int(np.asarray(office_world.wall_mask).sum(-1).max()) < 100  # merged: few boxes


def test_wall_boxes_random_masks():
    rng = np.random.default_rng(0)
    for _ in range(20):
        m = rng.random((int(rng.integers(1, 30)), int(rng.integers(1, 30)))) < rng.random()
        boxes = W.wall_boxes_cells(m)
        out = np.zeros(m.shape, int)
        for r0, c0, r1, c1 in boxes:
            out[r0:r1, c0:c1] += 1
        np.testing.assert_array_equal(out, m.astype(int))


def test_office_errors():
    with pytest.raises(ValueError, match="max_wall_boxes"):
        W.office(jax.random.key(0), max_wall_boxes=10)
    with pytest.raises(ValueError, match="max_objects"):
        W.office(jax.random.key(0), max_objects=8)
    with pytest.raises(ValueError, match="num_floors"):
        W.office(jax.random.key(0), num_floors=1, num_stairs=2)
    w = W.office(jax.random.key(0), num_floors=1, num_stairs=0)
    assert w.occupancy.shape[0] == 1 and _counts(w)[STAIRS] == 0


def test_grid_under_jit_with_traced_floor(office_world):
    w = office_world

    @jax.jit
    def occupied(world, floor):
        return jnp.sum(world.grid(floor).data)

    for f in range(2):
        assert int(occupied(w, jnp.int32(f))) == int(np.asarray(w.occupancy[f]).sum())
    g = w.grid(1)
    assert g.data.shape == (80, 152) and float(g.resolution) == 0.25


def test_summary_and_builtin_list(office_world):
    s = W.world_summary(office_world)
    assert "5 fire_extinguisher" in s and "3 door" in s and "2 stairs" in s and "gauge" in s
    names = W.builtin_worlds(MAPS_DIR)
    assert names[0] == "office"
    assert set(MAP_NAMES) <= set(names)
    with pytest.raises(ValueError, match="unknown world"):
        W.builtin_world("nope", jax.random.key(0), directory=MAPS_DIR)


# ---------------------------------------------------------------------------------------------- ROS maps


@needs_maps
def test_every_shared_map_loads(map_worlds):
    worlds, times = map_worlds
    assert len(worlds) == 8
    for name, w in worlds.items():
        assert times[name] < _LOAD_BUDGET_S, (name, times[name])
        counts = _counts(w)
        assert counts == {FIRE_EXTINGUISHER: 5, DOOR: 3, STAIRS: 2, OTHER: 4}, name
        assert w.num_floors == 2 and set(np.asarray(w.obj_floor)[np.asarray(w.obj_mask)]) == {0, 1}, name
        _, ok = W.reachability(w)
        assert ok[np.asarray(w.obj_mask)].all(), name
        _check_wall_objects(w)
        _check_doors(w)
        _check_boxes(w)
        assert float(w.resolution) == pytest.approx(W.ROS_DEFAULT_RESOLUTION)
        occ = np.asarray(w.occupancy[0])
        assert occ[0].all() and occ[-1].all() and occ[:, 0].all() and occ[:, -1].all(), "closed world"


@needs_maps
def test_map_reachability_matches_reference_bfs(map_worlds):
    w = map_worlds[0]["aws_small_house"]
    reach, _ = W.reachability(w)
    np.testing.assert_array_equal(reach, _bfs_reach(w))


@needs_maps
def test_two_floor_map_with_stairs():
    w = W.from_ros_map(MAPS_DIR / "ipa_apartment" / "map.yaml", jax.random.key(3), num_floors=2)
    assert w.occupancy.shape[0] == 2 and _counts(w)[STAIRS] == 2
    np.testing.assert_array_equal(np.asarray(w.occupancy[0]), np.asarray(w.occupancy[1]))
    reach, ok = W.reachability(w)
    assert ok[np.asarray(w.obj_mask)].all() and reach[1].any()
    assert set(np.asarray(w.obj_floor)[np.asarray(w.obj_mask)]) == {0, 1}


@needs_maps
def test_map_same_key_same_world():
    path = MAPS_DIR / "aws_small_house" / "map.yaml"
    a, b = W.from_ros_map(path, jax.random.key(5)), W.from_ros_map(path, jax.random.key(5))
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    c = W.from_ros_map(path, jax.random.key(6))
    assert not np.array_equal(np.asarray(a.obj_pos), np.asarray(c.obj_pos))


# Tiny image, top row first: occupancy (255 - p) / 255 against occupied 0.65 / free 0.196.
_PIX = np.array([[0, 128, 254], [255, 205, 100]], np.uint8)
# Row 0 of the grid is the image's bottom row. 205 -> 50/255 = 0.19608 > 0.196: unknown; 100 -> 0.608: unknown.
_EXPECTED = np.array([[0, -1, -1], [1, -1, 0]], np.int8)
# Negated: occupancy p / 255: 255 -> 1, 205 -> 0.804 occupied, 100 -> 0.392 unknown, 0 -> free, 128 -> 0.502, 254.
_EXPECTED_NEG = np.array([[1, 1, -1], [0, -1, 1]], np.int8)


def _yaml(tmp_path, image, extra="", name="m.yaml"):
    p = tmp_path / name
    p.write_text(f"# a comment\nimage: \"{image}\"   # quoted, with a comment\nresolution: 0.5\n"
                 f"origin: [ -1.0, 2.0, 0.0 ]\nnegate: 0\noccupied_thresh: 0.65\nfree_thresh: 0.196\n{extra}")
    return p


def _write_p5(path, pix, maxval=255):
    h, w = pix.shape
    body = pix.astype(">u2").tobytes() if maxval > 255 else pix.astype(np.uint8).tobytes()
    path.write_bytes(f"P5\n# comment line\n{w} {h}\n{maxval}\n".encode() + body)


@pytest.mark.parametrize("fmt", ["p5", "p2", "p5_16bit", "png", "png_rgb"])
def test_tiny_image_formats_flip_and_thresholds(tmp_path, fmt):
    from PIL import Image

    if fmt == "p5":
        _write_p5(tmp_path / "m.pgm", _PIX)
        name = "m.pgm"
    elif fmt == "p5_16bit":
        _write_p5(tmp_path / "m.pgm", _PIX.astype(np.uint32) * 257, maxval=65535)
        name = "m.pgm"
    elif fmt == "p2":
        rows = "\n".join(" ".join(str(v) for v in row) for row in _PIX)
        (tmp_path / "m.pgm").write_text(f"P2\n3 2 # w h\n255\n{rows}\n")
        name = "m.pgm"
    elif fmt == "png":
        Image.fromarray(_PIX, mode="L").save(tmp_path / "m.png")
        name = "m.png"
    else:
        Image.fromarray(np.repeat(_PIX[..., None], 3, axis=2), mode="RGB").save(tmp_path / "m.png")
        name = "m.png"
    tri, res, origin, meta = W.load_ros_map(_yaml(tmp_path, name))
    np.testing.assert_array_equal(tri, _EXPECTED)
    assert res == 0.5 and tuple(origin) == (-1.0, 2.0) and meta["image"] == name
    tri, *_ = W.load_ros_map(_write_negate(tmp_path, name))
    np.testing.assert_array_equal(tri, _EXPECTED_NEG)


def _write_negate(tmp_path, image):
    p = tmp_path / "neg.yaml"
    p.write_text(f"image: {image}\nresolution: 0.5\norigin: [-1, 2, 0]\nnegate: 1\n"
                 "occupied_thresh: 0.65\nfree_thresh: 0.196\n")
    return p


def test_raw_mode(tmp_path):
    _write_p5(tmp_path / "m.pgm", np.array([[0, 100, 255, 50]], np.uint8))
    tri, *_ = W.load_ros_map(_yaml(tmp_path, "m.pgm", extra="mode: raw\n"))
    np.testing.assert_array_equal(tri, [[0, 1, -1, -1]])


def _rotation_reference(tri, res, origin, yaw, out, out_res, out_origin):
    """Every output cell centre mapped back into the map frame reads the pixel under it (float64 loops)."""
    c, s = math.cos(yaw), math.sin(yaw)
    h, w = tri.shape
    for r in range(out.shape[0]):
        for q in range(out.shape[1]):
            x = out_origin[0] + (q + 0.5) * out_res - origin[0]
            y = out_origin[1] + (r + 0.5) * out_res - origin[1]
            lx, ly = c * x + s * y, -s * x + c * y
            col, row = math.floor(lx / res), math.floor(ly / res)
            want = tri[row, col] if 0 <= row < h and 0 <= col < w else -1
            assert out[r, q] == want, (r, q)


@pytest.mark.parametrize("yaw", [math.pi / 2, math.pi, 3.14, -math.pi / 2, 3 * math.pi / 2, 0.4, -2.0])
def test_origin_yaw_rotates_the_map_into_the_world_frame(yaw):
    rng = np.random.default_rng(3)
    tri = rng.choice(np.array([-1, 0, 1], np.int8), size=(5, 7))
    res, origin = 0.5, np.array([1.25, -2.0])
    out, out_res, out_origin = W.rotate_to_world(tri, res, origin, yaw)
    quarter = abs(yaw / (math.pi / 2) - round(yaw / (math.pi / 2))) < 1e-6  # 3.14 is not: resampled
    if quarter:
        # A lossless quarter turn: same resolution, each pixel once, shape transposed on odd turns.
        assert out_res == res and sorted(out.ravel().tolist()) == sorted(tri.ravel().tolist())
        assert out.shape == (tri.shape if round(yaw / (math.pi / 2)) % 2 == 0 else tri.shape[::-1])
        # The world position of pixel (r, c)'s centre lands in the output cell holding its value.
        for r in range(tri.shape[0]):
            for col in range(tri.shape[1]):
                p = origin + np.array([[math.cos(yaw), -math.sin(yaw)], [math.sin(yaw), math.cos(yaw)]]) @ (
                    (np.array([col, r]) + 0.5) * res)
                q, rr = np.floor((p - out_origin) / out_res).astype(int)
                assert out[rr, q] == tri[r, col]
    else:
        assert out_res == res / 2
    _rotation_reference(tri, res, origin, yaw, out, out_res, out_origin)


def test_origin_yaw_map_loads_as_a_world(tmp_path):
    p = _two_room_map(tmp_path)
    body = p.read_text().replace("origin: [0.0, 0.0, 0.0]", "origin: [0.0, 0.0, 1.5707963267948966]")
    q = tmp_path / "two_rot.yaml"
    q.write_text(body)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)
        flat = W.from_ros_map(p, jax.random.key(0), num_extinguishers=2, num_distractors=2)
        rot = W.from_ros_map(q, jax.random.key(0), num_extinguishers=2, num_distractors=2)
    # A quarter turn: the world is the same plan, transposed (14 m x 7 m becomes 7 m x 14 m).
    assert np.asarray(flat.occupancy).shape[1:] == np.asarray(rot.occupancy).shape[2:0:-1]
    assert int(np.asarray(rot.occupancy).sum()) == int(np.asarray(flat.occupancy).sum())
    _, ok = W.reachability(rot)
    assert ok[np.asarray(rot.obj_mask)].all()
    _check_wall_objects(rot)


def test_yaml_parser(tmp_path):
    p = tmp_path / "a.yaml"
    p.write_text("image: 'my map.pgm'  # c\nresolution: 0.050000\norigin: [-12.5, -12.5, 0.]\n"
                 "negate: 0\nfree_thresh: 0.1\n# whole-line comment\n\nmode: trinary\nname: \"a#b\"\n")
    meta = W.parse_map_yaml(p)
    assert meta == {"image": "my map.pgm", "resolution": 0.05, "origin": [-12.5, -12.5, 0.0], "negate": 0,
                    "free_thresh": 0.1, "mode": "trinary", "name": "a#b"}


@pytest.mark.parametrize("body, exc, match", [
    ("resolution: 0.05\norigin: [0, 0, 0]\n", ValueError, "missing required key 'image'"),
    ("image: m.pgm\nresolution: -0.05\norigin: [0, 0, 0]\n", ValueError, "resolution"),
    ("image: m.pgm\nresolution: 0.05\norigin: [0, 0]x\n", ValueError, "origin"),
    ("image: m.pgm\nresolution: 0.05\norigin: [0, 0, .nan]\n", ValueError, "origin"),
    ("image: m.pgm\nresolution: 0.05\norigin: [0, 0, 0]\nmode: fancy\n", ValueError, "mode"),
    ("image: m.pgm\nresolution: 0.05\norigin: [0, 0, 0]\nnegate: 2\n", ValueError, "negate"),
    ("image: m.pgm\nresolution: 0.05\norigin: [0, 0, 0]\nfree_thresh: 0.9\n", ValueError, "free_thresh"),
    ("image: m.pgm\nthis line is not yaml\n", ValueError, "key: value"),
    ("image: m.pgm\nimage: n.pgm\n", ValueError, "duplicate"),
    ("image: m.pgm\nresolution: 0.05\norigin: [0, 0, 0]\n", FileNotFoundError, "image not found"),
])
def test_malformed_yaml_errors_name_the_file(tmp_path, body, exc, match):
    p = tmp_path / "bad.yaml"
    p.write_text(body)
    with pytest.raises(exc, match=match) as info:
        W.load_ros_map(p)
    assert "bad.yaml" in str(info.value) or "m.pgm" in str(info.value)


def test_missing_yaml_and_bad_images(tmp_path):
    with pytest.raises(FileNotFoundError, match="nope.yaml"):
        W.from_ros_map(tmp_path / "nope.yaml", jax.random.key(0))
    (tmp_path / "m.pgm").write_bytes(b"P6\n3 2\n255\n" + bytes(18))
    with pytest.raises(ValueError, match=r"m\.pgm.*not a PGM"):
        W.load_ros_map(_yaml(tmp_path, "m.pgm"))
    (tmp_path / "m.pgm").write_bytes(b"P5\n3 2\n255\n" + bytes(4))
    with pytest.raises(ValueError, match=r"m\.pgm.*truncated"):
        W.load_ros_map(_yaml(tmp_path, "m.pgm"))
    (tmp_path / "m.pgm").write_bytes(b"P5\n3 x\n255\n" + bytes(6))
    with pytest.raises(ValueError, match=r"m\.pgm.*header"):
        W.load_ros_map(_yaml(tmp_path, "m.pgm"))
    (tmp_path / "m.png").write_bytes(b"not a png at all")
    with pytest.raises(ValueError, match=r"m\.png.*cannot read"):
        W.load_ros_map(_yaml(tmp_path, "m.png"))


def _two_room_map(tmp_path):
    """Two 6 m x 5 m rooms at 0.05 m/px joined by one 1 m doorway in a 0.1 m wall; unknown outside."""
    px = 0.05
    h, w = int(7 / px), int(14 / px)
    img = np.full((h, w), 205, np.uint8)
    img[int(1 / px):int(6 / px), int(1 / px):int(13 / px)] = 0  # walls block
    img[int(1.1 / px):int(5.9 / px), int(1.1 / px):int(6.95 / px)] = 254  # room A
    img[int(1.1 / px):int(5.9 / px), int(7.05 / px):int(12.9 / px)] = 254  # room B
    img[int(3.0 / px):int(4.0 / px), int(6.9 / px):int(7.1 / px)] = 254  # doorway (1 m)
    _write_p5(tmp_path / "two.pgm", img)
    p = tmp_path / "two.yaml"
    p.write_text("image: two.pgm\nresolution: 0.05\norigin: [0.0, 0.0, 0.0]\nnegate: 0\n"
                 "occupied_thresh: 0.65\nfree_thresh: 0.196\n")
    return p


def test_synthetic_map_doorway_found_and_shortfall_warned(tmp_path):
    p = _two_room_map(tmp_path)
    with pytest.warns(UserWarning, match="room for only 1 of 3 doors"):
        w = W.from_ros_map(p, jax.random.key(0), num_extinguishers=2, num_distractors=2)
    assert _counts(w) == {FIRE_EXTINGUISHER: 2, DOOR: 1, STAIRS: 0, OTHER: 2}
    i = int(np.nonzero(np.asarray(w.obj_class) == DOOR)[0][0])
    x, y = np.asarray(w.obj_pos[i, :2])
    assert abs(x - 7.0) < 0.15 and abs(y - 3.5) < 0.15  # the doorway's centre (y flipped: rows 3..4 m from top)
    assert abs(abs(float(w.obj_yaw[i])) - 0.0) < 1e-6 or abs(abs(float(w.obj_yaw[i])) - math.pi) < 1e-6
    assert 0.8 <= float(w.door_width[i]) <= 1.1
    _, ok = W.reachability(w)
    assert ok[np.asarray(w.obj_mask)].all()
    _check_wall_objects(w)
    _check_doors(w)
    _check_boxes(w)


# ---------------------------------------------------------------------------------------------- batching


def test_stack_sizes_merge_like_one_stack(office_world, tmp_path):
    """A multi-process study pads each process's worlds to the element-wise maximum of the processes'
    ``stack_sizes``: each world then equals its row of the stack of all worlds."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)
        small = W.from_ros_map(_two_room_map(tmp_path), jax.random.key(0), num_extinguishers=2)
    a, b = W.stack_sizes([small]), W.stack_sizes([office_world])
    assert a != b
    merged = {k: max(a[k], b[k]) for k in a}
    assert merged == W.stack_sizes([small, office_world])
    whole = W.stack_worlds([small, office_world])
    for i, part in enumerate((W.stack_worlds([small], sizes=merged), W.stack_worlds([office_world], sizes=merged))):
        for x, y in zip(jax.tree.leaves(part), jax.tree.leaves(whole)):
            np.testing.assert_array_equal(np.asarray(x)[0], np.asarray(y)[i])


def test_pad_stack_and_vmap(office_world, tmp_path):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)
        small = W.from_ros_map(_two_room_map(tmp_path), jax.random.key(0), num_extinguishers=2)
    worlds = [office_world, W.office(jax.random.key(1)), small]
    batch = W.stack_worlds(worlds)
    f, h, w = batch.occupancy.shape[1:]
    assert batch.occupancy.shape[0] == 3 and f == 2 and h >= 80 and w >= 152
    for x in jax.tree.leaves(batch):
        assert x.shape[0] == 3
    np.testing.assert_array_equal(np.asarray(batch.floor_mask), [[True, True], [True, True], [True, False]])

    def occupied(world):
        return jnp.sum(world.occupancy.astype(jnp.int32), axis=(-2, -1))

    counts = jax.jit(jax.vmap(occupied))(batch)
    for b, wd in enumerate(worlds):
        occ = np.asarray(wd.occupancy, np.int64)
        expected = [occ[k].sum() + (h * w - occ.shape[1] * occ.shape[2]) if k < occ.shape[0] else h * w
                    for k in range(f)]
        np.testing.assert_array_equal(np.asarray(counts[b]), expected)
        one = jax.tree.map(lambda x: np.asarray(x)[b], batch)
        _check_boxes(one)
        _, ok = W.reachability(one)
        assert ok[np.asarray(one.obj_mask)].all()
        assert _counts(one) == _counts(wd)
    # The floor grid under vmap with a traced floor index.
    first = jax.vmap(lambda wd, k: jnp.sum(wd.grid(k).data == 0))(batch, jnp.zeros(3, jnp.int32))
    np.testing.assert_array_equal(np.asarray(first), [int((np.asarray(x.occupancy[0]) == 0).sum()) for x in worlds])
    with pytest.raises(ValueError, match="shrink"):
        W.pad_world(office_world, height=10, width=10, max_objects=16, max_wall_boxes=200)


# ---------------------------------------------------------------------------------------------- floors, doors, size


def _one_room_map(tmp_path, name, x0=0.0):
    """A 10 m x 6 m room (0.1 m walls) at 0.05 m/px with its lower-left corner at x0; unknown outside."""
    px = 0.05
    img = np.full((int(8 / px), int(12 / px)), 205, np.uint8)
    img[int(1 / px):int(7 / px), int(1 / px):int(11 / px)] = 0
    img[int(1.1 / px):int(6.9 / px), int(1.1 / px):int(10.9 / px)] = 254
    _write_p5(tmp_path / f"{name}.pgm", img)
    p = tmp_path / f"{name}.yaml"
    p.write_text(f"image: {name}.pgm\nresolution: 0.05\norigin: [{x0}, 0.0, 0.0]\nnegate: 0\n"
                 "occupied_thresh: 0.65\nfree_thresh: 0.196\n")
    return p


def test_one_plan_per_floor(tmp_path):
    """Two plans: the two-room floor below, a single big room above (shifted by 0.5 m in its file)."""
    lower, upper = _two_room_map(tmp_path), _one_room_map(tmp_path, "up", x0=0.5)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)
        w = W.from_ros_map([lower, upper], jax.random.key(3), num_extinguishers=2, num_distractors=2)
    assert w.num_floors == 2 and _counts(w)[STAIRS] == 2
    occ = np.asarray(w.occupancy)
    assert not np.array_equal(occ[0], occ[1])  # the floors are their own plans
    # The upper room has no dividing wall: the lower floor's wall at (7.0, 5.0) m is free upstairs.
    r, c = raster.cell_of((7.0, 5.0), float(w.resolution), np.asarray(w.origin))
    assert occ[0, r, c] == 1 or occ[0, r, c - 1] == 1 or occ[0, r, c + 1] == 1
    assert occ[1, r, c] == 0
    _, ok = W.reachability(w)
    assert ok[np.asarray(w.obj_mask)].all()
    # Each staircase's rectangle is free on both floors.
    for i in np.nonzero(np.asarray(w.obj_class) == STAIRS)[0]:
        for xy in (np.asarray(w.obj_pos[i, :2]), np.asarray(w.stair_top[i, :2])):
            rr, cc = raster.cell_of(xy, float(w.resolution), np.asarray(w.origin))
            assert occ[0, rr, cc] == 0 and occ[1, rr, cc] == 0
    with pytest.raises(ValueError, match="2 floor plans given but num_floors=3"):
        W.from_ros_map([lower, upper], jax.random.key(0), num_floors=3)


def test_fallback_doors_where_no_clean_doorway(tmp_path):
    """A corridor 1.5 m wide joining two rooms has no doorway with wider space on both sides of a
    thin wall, but a door can stand across it: the fallback places the doors asked for."""
    px = 0.05
    img = np.full((int(8 / px), int(26 / px)), 205, np.uint8)
    img[int(1 / px):int(7 / px), int(1 / px):int(25 / px)] = 0
    img[int(1.1 / px):int(6.9 / px), int(1.1 / px):int(8.9 / px)] = 254  # room A
    img[int(1.1 / px):int(6.9 / px), int(17.1 / px):int(24.9 / px)] = 254  # room B
    img[int(3.25 / px):int(4.75 / px), int(8.9 / px):int(17.1 / px)] = 254  # 8 m corridor, 1.5 m wide
    _write_p5(tmp_path / "c.pgm", img)
    p = tmp_path / "c.yaml"
    p.write_text("image: c.pgm\nresolution: 0.05\norigin: [0.0, 0.0, 0.0]\nnegate: 0\n")
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        w = W.from_ros_map(p, jax.random.key(0), num_extinguishers=2, num_doors=2, num_distractors=1)
    assert not [c for c in caught if "doors" in str(c.message)]
    doors = np.nonzero(np.asarray(w.obj_class) == DOOR)[0]
    assert len(doors) == 2
    for i in doors:  # across the corridor (or in its mouths), 2 m apart at least
        x, y = np.asarray(w.obj_pos[i, :2])
        assert 8.5 <= x <= 17.5 and 3.0 <= y <= 5.0
    a, b = (np.asarray(w.obj_pos[i, :2]) for i in doors)
    assert np.hypot(*(a - b)) >= W.WALL_OBJECT_SPACING - 1e-6
    _check_doors(w)


def test_study_duration_scales_with_reachable_area(office_world, tmp_path):
    assert W.study_duration(office_world) == 700.0  # the office itself: the paper's 700 s
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)
        small = W.from_ros_map(_two_room_map(tmp_path), jax.random.key(0), num_extinguishers=2)
    assert W.study_duration(small) == 700.0  # never shorter than the paper's
    reach, _ = W.reachability(office_world)
    area = float(np.asarray(reach).sum(axis=(1, 2)).mean()) * float(office_world.resolution) ** 2
    assert W.study_duration(office_world, base=100.0) == math.ceil(100.0 * max(1.0, area / W.OFFICE_REACHABLE_M2))
    # The warehouse (about twice the office's reachable area) gets about twice the time.
    wh = W.from_ros_map(MAPS_DIR / "nav2_warehouse" / "warehouse.yaml", jax.random.key(0))
    reach, _ = W.reachability(wh)
    ratio = float(np.asarray(reach).sum()) * float(wh.resolution) ** 2 / W.OFFICE_REACHABLE_M2
    assert 1.5 < ratio < 2.5 and W.study_duration(wh) == math.ceil(700.0 * ratio)


def test_facade_re_exports_every_generator_constant():
    """``world`` is the public face of the world modules; study fingerprints record its upper-case
    constants as the generators' parameters, so each public constant of a world module must be there
    with the same value (a constant left out would change worlds without changing the fingerprint)."""
    import importlib

    for name in ("world_pytree", "world_reach", "world_objects", "world_office", "world_from_map"):
        mod = importlib.import_module(f"sb2g_jax.{name}")
        for k, v in vars(mod).items():
            if k.isupper() and not k.startswith("_") and isinstance(v, (int, float, tuple)):
                assert getattr(W, k, None) == v, f"world.{k} (from {name})"
    for k in W.__all__:
        assert hasattr(W, k), k
