"""Independent float64 NumPy reference of the observation model and single-object belief updates.

Written from DESIGN.md sections 3, 4 and 6 only (not from the JAX implementation), so that the
tests compare two independent readings of the same equations. Everything here is plain NumPy in
float64, for ONE robot pose and ONE object at a time (clarity over speed); the tests loop over
draws.

Conventions (DESIGN.md):

* robot pose ``(px, py, pz, yaw)``, object position ``(ox, oy, oz)``;
* ``d`` is the 3-D distance; the bearing is planar, ``atan2(oy - py, ox - px) - yaw``, and 0 at
  ``d = 0``; ``beta = min_c |wrap(bearing - cam_yaw[c])|``;
* FoV: ``d <= max_range`` and ``|wrap(bearing - cam_yaw[c])| <= cam_half_fov[c]`` for some ``c``
  (limits inclusive) and, with a grid, line of sight;
* grid cell ``(r, c)`` covers ``x in origin[0] + c*res + [0, res)``,
  ``y in origin[1] + r*res + [0, res)``; ``-1`` unknown, ``0`` free, ``1`` occupied.

Line of sight and motion checks are brute force: every relevant cell's OPEN square is intersected
with the segment analytically (Liang-Barsky style slab clipping with strict inequalities), and the
cell "is passed through" iff the clipped parameter interval has strictly positive length. This is
deliberately a different algorithm from a sorted-crossings traversal.
"""

from __future__ import annotations

import math

import numpy as np

NUM_CLASSES = 4
UNKNOWN, FREE, OCCUPIED = -1, 0, 1

PARAM_FIELDS = (
    "cam_yaw", "cam_half_fov", "max_range", "p0", "m0", "v0", "sigma_pd", "sigma_pb", "sigma_pl",
    "gamma", "sigma_qd", "sigma_qb", "sigma_ql", "confusion", "score_sigma", "score_p", "score_m",
    "score_v",
)


# ----------------------------------------------------------------------------- parameters


def default_params() -> dict:
    """DESIGN.md section 4 table, float64 (the library stores float32; see ``as_f32``)."""
    return dict(
        cam_yaw=np.array([0.0, math.pi / 2, -math.pi / 2]),
        cam_half_fov=np.array([math.pi / 4] * 3),
        max_range=np.float64(10.0),
        p0=np.array([0.90, 0.95, 0.90, 0.40]),
        m0=np.array([2.0, 3.0, 2.5, 2.0]),
        v0=np.array([4.0, 6.0, 4.0, 3.0]),
        sigma_pd=np.float64(0.05),
        sigma_pb=np.float64(0.30),
        sigma_pl=np.float64(0.10),
        gamma=np.array([1.0, 2.0, 1.5, 1.0]),
        sigma_qd=np.float64(0.02),
        sigma_qb=np.float64(0.10),
        sigma_ql=np.float64(0.05),
        confusion=np.array([
            [0.85, 0.03, 0.02, 0.10],
            [0.03, 0.90, 0.02, 0.05],
            [0.02, 0.03, 0.90, 0.05],
            [0.35, 0.10, 0.05, 0.50],
        ]),
        score_sigma=np.float64(0.15),
        score_p=np.array([0.90, 0.90, 0.90, 0.70]),
        score_m=np.array([1.5, 2.5, 2.0, 1.5]),
        score_v=np.array([4.0, 6.0, 4.0, 3.0]),
    )


def as_f32(x):
    """Rounds to float32 and back to float64: the exact value the float32 library sees."""
    return np.asarray(np.asarray(x, dtype=np.float32), dtype=np.float64)


def params_f32(params: dict) -> dict:
    return {k: as_f32(v) for k, v in params.items()}


def random_params(rng: np.random.RandomState) -> dict:
    """A random valid sensor model (ranges chosen to stay inside DESIGN's validation rules)."""
    num_cam = 3
    conf = rng.dirichlet(np.ones(NUM_CLASSES) * 0.7, size=NUM_CLASSES)
    return dict(
        cam_yaw=rng.uniform(-math.pi, math.pi, num_cam),
        cam_half_fov=rng.uniform(0.1, math.pi, num_cam),
        max_range=np.float64(rng.uniform(3.0, 12.0)),
        p0=rng.uniform(0.0, 1.0, NUM_CLASSES),
        m0=rng.uniform(0.0, 5.0, NUM_CLASSES),
        v0=rng.uniform(0.5, 8.0, NUM_CLASSES),
        sigma_pd=np.float64(rng.uniform(0.0, 0.2)),
        sigma_pb=np.float64(rng.uniform(0.0, 0.6)),
        sigma_pl=np.float64(rng.uniform(0.02, 0.3)),
        gamma=rng.uniform(0.5, 3.0, NUM_CLASSES),
        sigma_qd=np.float64(rng.uniform(0.0, 0.1)),
        sigma_qb=np.float64(rng.uniform(0.0, 0.3)),
        sigma_ql=np.float64(rng.uniform(0.02, 0.2)),
        confusion=conf,
        score_sigma=np.float64(rng.uniform(0.05, 0.5)),
        score_p=rng.uniform(0.0, 1.0, NUM_CLASSES),
        score_m=rng.uniform(0.0, 5.0, NUM_CLASSES),
        score_v=rng.uniform(0.5, 8.0, NUM_CLASSES),
    )


# ----------------------------------------------------------------------------- geometry


def wrap(angle):
    """Wraps to [-pi, pi)."""
    return (np.asarray(angle, dtype=np.float64) + math.pi) % (2.0 * math.pi) - math.pi


def distance(pose, obj):
    pose = np.asarray(pose, np.float64)
    obj = np.asarray(obj, np.float64)
    return float(np.sqrt(np.sum((obj[:3] - pose[:3]) ** 2)))


def bearing(pose, obj):
    pose = np.asarray(pose, np.float64)
    obj = np.asarray(obj, np.float64)
    if distance(pose, obj) == 0.0:
        return 0.0
    return float(math.atan2(obj[1] - pose[1], obj[0] - pose[0]) - pose[3])


def camera_offsets(params, pose, obj):
    """``|wrap(bearing - cam_yaw[c])|`` for every camera ``c``."""
    return np.abs(wrap(bearing(pose, obj) - np.asarray(params["cam_yaw"], np.float64)))


def beta(params, pose, obj):
    return float(np.min(camera_offsets(params, pose, obj)))


def in_cone(params, pose, obj):
    """Range and camera cones, no occlusion."""
    if distance(pose, obj) > float(params["max_range"]):
        return False
    return bool(np.any(camera_offsets(params, pose, obj) <= np.asarray(params["cam_half_fov"])))


# ----------------------------------------------------------------------------- grids


class Grid:
    """Plain NumPy occupancy grid: ``data[r, c]`` int, ``res`` float, ``origin`` (2,)."""

    def __init__(self, data, res, origin):
        self.data = np.asarray(data, dtype=np.int64)
        self.res = float(res)
        self.origin = np.asarray(origin, dtype=np.float64)

    @property
    def shape(self):
        return self.data.shape

    def cell_of(self, xy):
        """(row, col) integer cell containing world point ``xy`` (may be off the grid)."""
        xy = np.asarray(xy, np.float64)
        c = int(math.floor((xy[0] - self.origin[0]) / self.res))
        r = int(math.floor((xy[1] - self.origin[1]) / self.res))
        return r, c

    def on_grid(self, rc):
        r, c = rc
        h, w = self.shape
        return 0 <= r < h and 0 <= c < w


def _open_interval_1d(p, dp, lo, hi):
    """Parameters t with lo < p + t*dp < hi, as an open interval (a, b); empty -> (inf, -inf)."""
    if dp == 0.0:
        if lo < p < hi:
            return -math.inf, math.inf
        return math.inf, -math.inf
    t1 = (lo - p) / dp
    t2 = (hi - p) / dp
    return min(t1, t2), max(t1, t2)


def segment_enters_open_box(start, end, xmin, xmax, ymin, ymax):
    """True iff the segment start->end meets the OPEN box in a piece of strictly positive length.

    Slab clipping: the set of t in [0, 1] with the point strictly inside both slabs is the
    interval (max lows, min highs) intersected with [0, 1]; it has positive length iff lo < hi.
    Touching an edge or a corner, or running along an edge, gives lo >= hi (no entry).
    """
    sx, sy = float(start[0]), float(start[1])
    dx, dy = float(end[0]) - sx, float(end[1]) - sy
    ax, bx = _open_interval_1d(sx, dx, xmin, xmax)
    ay, by = _open_interval_1d(sy, dy, ymin, ymax)
    lo = max(0.0, ax, ay)
    hi = min(1.0, bx, by)
    return lo < hi


def _cell_box(grid, r, c):
    x0 = grid.origin[0] + c * grid.res
    y0 = grid.origin[1] + r * grid.res
    return x0, x0 + grid.res, y0, y0 + grid.res


def line_of_sight(grid: Grid, start_xy, end_xy) -> bool:
    """DESIGN 4: blocked iff the planar segment passes through the open interior of an occupied
    cell other than the start's and the end's own cells. Unknown / off-grid cells never block."""
    own = {grid.cell_of(start_xy), grid.cell_of(end_xy)}
    rows, cols = np.nonzero(grid.data == OCCUPIED)
    for r, c in zip(rows.tolist(), cols.tolist()):
        if (r, c) in own:
            continue
        if segment_enters_open_box(start_xy, end_xy, *_cell_box(grid, r, c)):
            return False
    return True


def segment_free(grid: Grid, start_xy, end_xy) -> bool:
    """Motion check (DESIGN 5): invalid iff the segment passes through the open interior of an
    occupied or unknown cell (other than the start's own cell), or leaves the grid (passes through
    any point outside the closed grid rectangle)."""
    h, w = grid.shape
    xmin, ymin = grid.origin
    xmax, ymax = xmin + w * grid.res, ymin + h * grid.res
    # The grid rectangle is convex: the segment stays in it iff both endpoints do.
    for p in (start_xy, end_xy):
        if not (xmin <= p[0] <= xmax and ymin <= p[1] <= ymax):
            return False
    start_cell = grid.cell_of(start_xy)
    rows, cols = np.nonzero(grid.data != FREE)
    for r, c in zip(rows.tolist(), cols.tolist()):
        if (r, c) == start_cell:
            continue
        if segment_enters_open_box(start_xy, end_xy, *_cell_box(grid, r, c)):
            return False
    return True


def min_distance_to_vertices(grid: Grid, start_xy, end_xy, margin_cells=2) -> float:
    """Smallest distance from the segment to any grid vertex (including a margin around the grid);
    used by tests to skip knife-edge draws."""
    h, w = grid.shape
    xs = grid.origin[0] + grid.res * np.arange(-margin_cells, w + margin_cells + 1)
    ys = grid.origin[1] + grid.res * np.arange(-margin_cells, h + margin_cells + 1)
    vx, vy = np.meshgrid(xs, ys)
    v = np.stack([vx.ravel(), vy.ravel()], -1)
    a = np.asarray(start_xy, np.float64)[:2]
    b = np.asarray(end_xy, np.float64)[:2]
    ab = b - a
    denom = float(ab @ ab)
    t = np.zeros(len(v)) if denom == 0 else np.clip((v - a) @ ab / denom, 0.0, 1.0)
    closest = a + t[:, None] * ab
    return float(np.min(np.linalg.norm(v - closest, axis=-1)))


def min_distance_to_grid_lines(grid: Grid, xy) -> float:
    """Distance from a point to the nearest grid line (infinite lattice)."""
    fx = (xy[0] - grid.origin[0]) / grid.res
    fy = (xy[1] - grid.origin[1]) / grid.res
    return float(min(abs(fx - round(fx)), abs(fy - round(fy))) * grid.res)


# ----------------------------------------------------------------------------- observation model


def in_fov(params, pose, obj, grid: Grid | None = None) -> bool:
    if not in_cone(params, pose, obj):
        return False
    if grid is None:
        return True
    return line_of_sight(grid, np.asarray(pose)[:2], np.asarray(obj)[:2])


def detection_probabilities_ungated(params, d):
    p0 = np.asarray(params["p0"], np.float64)
    m0 = np.asarray(params["m0"], np.float64)
    v0 = np.asarray(params["v0"], np.float64)
    return p0 * np.exp(-np.abs(m0 - d) / v0)


def log_detection_probabilities_ungated(params, d):
    with np.errstate(divide="ignore"):
        return (np.log(np.asarray(params["p0"], np.float64))
                - np.abs(np.asarray(params["m0"], np.float64) - d) / np.asarray(params["v0"], np.float64))


def detection_probabilities(params, pose, obj, grid=None):
    """Gated p_d for every class, shape (L,)."""
    if not in_fov(params, pose, obj, grid):
        return np.zeros(len(params["p0"]))
    return detection_probabilities_ungated(params, distance(pose, obj))


def detection_probability(params, pose, obj, obj_class, grid=None):
    return float(detection_probabilities(params, pose, obj, grid)[obj_class])


def position_sigma(params, pose, obj, label):
    return float(params["sigma_pd"] * distance(pose, obj) + params["sigma_pb"] * beta(params, pose, obj)
                 + params["sigma_pl"] * params["gamma"][label])


def yaw_sigma(params, pose, obj, label):
    return float(params["sigma_qd"] * distance(pose, obj) + params["sigma_qb"] * beta(params, pose, obj)
                 + params["sigma_ql"] * params["gamma"][label])


def position_covariance(params, pose, obj, label):
    return position_sigma(params, pose, obj, label) ** 2 * np.eye(3)


def yaw_variance(params, pose, obj, label):
    return yaw_sigma(params, pose, obj, label) ** 2


def class_likelihood(params, z_label):
    return np.asarray(params["confusion"], np.float64)[:, z_label].copy()


def score_mean(params, d):
    return (np.asarray(params["score_p"], np.float64)
            * np.exp(-np.abs(np.asarray(params["score_m"], np.float64) - d) / np.asarray(params["score_v"], np.float64)))


def score_log_likelihood(params, d, z_score):
    s = float(params["score_sigma"])
    mu = score_mean(params, d)
    return -0.5 * ((z_score - mu) / s) ** 2 - math.log(s) - 0.5 * math.log(2.0 * math.pi)


def score_likelihood(params, pose, obj, z_score):
    return np.exp(score_log_likelihood(params, distance(pose, obj), z_score))


def clipped_normal_mean(mu, s):
    """E[clip(X, 0, 1)] for X ~ N(mu, s^2) (for the sampling test)."""
    phi = lambda x: math.exp(-0.5 * x * x) / math.sqrt(2 * math.pi)  # noqa: E731
    cdf = lambda x: 0.5 * (1.0 + math.erf(x / math.sqrt(2.0)))  # noqa: E731
    a, b = (0.0 - mu) / s, (1.0 - mu) / s
    # E[X; 0<X<1] + 1 * P(X >= 1)
    inner = mu * (cdf(b) - cdf(a)) + s * (phi(a) - phi(b))
    return inner + (1.0 - cdf(b))


# ----------------------------------------------------------------------------- belief updates


def _renormalise_log(prior, log_lik):
    """prior * exp(log_lik), renormalised in log space; prior returned if every term is zero."""
    prior = np.asarray(prior, np.float64)
    with np.errstate(divide="ignore"):
        log_post = np.log(prior) + log_lik
    if not np.any(np.isfinite(log_post)):
        return prior.copy()
    m = np.max(log_post[np.isfinite(log_post)])
    w = np.where(np.isfinite(log_post), np.exp(log_post - m), 0.0)
    return w / np.sum(w)


def detection_class_update(params, class_probs, d, z_label, z_score):
    with np.errstate(divide="ignore"):
        log_lik = (log_detection_probabilities_ungated(params, d)
                   + np.log(class_likelihood(params, z_label))
                   + score_log_likelihood(params, d, z_score))
    return _renormalise_log(class_probs, log_lik)


def detection_update(mean, cov, class_probs, robot_pose, z_pos, z_label, z_score, params):
    """DESIGN 4 detection_update, float64."""
    mean = np.asarray(mean, np.float64)
    cov = np.asarray(cov, np.float64)
    d = distance(robot_pose, mean)
    new_probs = detection_class_update(params, class_probs, d, int(z_label), float(z_score))
    r = position_covariance(params, robot_pose, mean, int(z_label))
    s = cov + r
    k = np.linalg.solve(s.T, cov.T).T  # K = cov S^-1
    new_mean = mean + k @ (np.asarray(z_pos, np.float64) - mean)
    i_k = np.eye(3) - k
    new_cov = i_k @ cov @ i_k.T + k @ r @ k.T
    return new_mean, new_cov, new_probs


def miss_update(mean, class_probs, robot_pose, params, grid: Grid | None = None):
    """DESIGN 4 miss_update, float64: prior * (1 - gated p_d), renormalised."""
    p_d = detection_probabilities(params, robot_pose, mean, grid)
    with np.errstate(divide="ignore"):
        log_lik = np.log1p(-p_d)
    return _renormalise_log(class_probs, log_lik)
