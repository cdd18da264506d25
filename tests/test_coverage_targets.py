"""Coverage target bookkeeping (``episode.coverage_exclusion``): targets near the robot and where it
has been, on a small synthetic floor."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from sb2g_jax import behaviors as beh
from sb2g_jax import episode as ep
from sb2g_jax import navigation as nav
from sb2g_jax.grid import FREE, OCCUPIED, OccupancyGrid, world_to_cell

RES = 0.25
H, W = 14, 60
REACH = 4  # EpisodeConfig.frontier_reach_cells


def corridor_floor():
    """A 1.5 m corridor (rows 0-5) under a wall (row 6); behind it two pockets of free space the
    cameras have not covered (rows 7-10, columns 4-13 and 44-53): free on the map, out of the
    robot's reach and sight, as where a drifted map lacks a wall."""
    data = np.full((H, W), FREE, np.int8)
    data[6, :] = OCCUPIED
    data[11:, :] = OCCUPIED
    targets = np.zeros((H, W), bool)
    targets[7:11, 4:14] = True
    targets[7:11, 44:54] = True
    return OccupancyGrid.create(data, RES), jnp.asarray(targets)


def pocket(goal):
    """Which pocket a goal mask serves (0 left, 1 right)."""
    cols = np.nonzero(np.asarray(goal).any(0))[0]
    return int(cols.mean() > W / 2)


def run_coverage(visit_radius, decisions=80, min_dist=2.0):
    """Toy coverage loop: each decision drops targets as ``_decide`` does, picks the nearest
    target's approach cells (``nav.frontier_goal``) and walks up to 1 m straight to their centre.
    Returns the pocket served at each decision that had a goal."""
    grid, targets = corridor_floor()
    passable = nav.traversable(grid, clearance=0.3, radius_cells=1)

    @jax.jit
    def decide(visited, pose):
        visited, excluded = ep.coverage_exclusion(visited, world_to_cell(grid, pose[:2]), grid.resolution,
                                                  min_dist=min_dist, visit_radius=visit_radius)
        goal, has = nav.frontier_goal(grid, pose, passable, targets & ~excluded, max_iters=120, reach_cells=REACH)
        step = beh.mask_centre(grid, goal) - pose[:2]
        step = step * jnp.minimum(1.0, 1.0 / jnp.maximum(jnp.linalg.norm(step), 1e-9))
        return visited, pose.at[:2].add(jnp.where(has, step, 0.0)), goal, has

    visited = jnp.zeros((H, W), bool)
    pose = jnp.array([7.5, 0.75, 0.0, 0.0])  # corridor centre, between the pockets
    served = []
    for _ in range(decisions):
        visited, pose, goal, has = decide(visited, pose)
        if not bool(has):
            break
        served.append(pocket(goal))
    return served


def switches(served):
    return sum(a != b for a, b in zip(served, served[1:]))


def test_the_default_visits_each_pocket_once_and_then_has_no_target():
    cfg = ep.EpisodeConfig()
    served = run_coverage(cfg.visit_radius, min_dist=cfg.frontier_min_dist)
    assert len(served) < 80, "coverage still had a goal after 80 decisions"
    assert set(served) == {0, 1}
    assert switches(served) == 1


def test_a_visit_radius_below_the_near_radius_walks_back_and_forth():
    # The rule the default replaced: the far rows of each pocket (1-2 m from the corridor) are
    # ignored only while the robot stands near them.
    served = run_coverage(1.0)
    assert len(served) == 80
    assert switches(served) >= 6


@settings(max_examples=40, deadline=None)
@given(r=st.integers(0, 13), c=st.integers(-3, 62), radius=st.floats(0.0, 3.0), near=st.floats(0.0, 3.0),
       seed=st.integers(0, 2 ** 16))
def test_exclusion_matches_brute_force(r, c, radius, near, seed):
    before = np.random.default_rng(seed).random((H, W)) < 0.2
    visited, excluded = ep.coverage_exclusion(jnp.asarray(before), jnp.array([r, c]), RES, min_dist=near,
                                              visit_radius=radius)
    ref_v = before.copy()
    ref_e = before.copy()
    for i in range(H):
        for j in range(W):
            d = RES * np.hypot(i - r, j - c)
            ref_v[i, j] |= d <= radius + 1e-9
            ref_e[i, j] |= d <= radius + 1e-9 or d <= near + 1e-9
    # Cells exactly on a radius may round either way in float32: compare away from the boundary.
    d = RES * np.hypot(*np.meshgrid(np.arange(H) - r, np.arange(W) - c, indexing="ij"))
    safe = (np.abs(d - radius) > 1e-4) & (np.abs(d - near) > 1e-4)
    np.testing.assert_array_equal(np.asarray(visited)[safe], ref_v[safe])
    np.testing.assert_array_equal(np.asarray(excluded)[safe], ref_e[safe])
    assert np.all(np.asarray(visited) >= before) and np.all(np.asarray(excluded) >= np.asarray(visited))


@pytest.mark.parametrize("field,value", [("visit_radius", -0.5), ("frontier_min_dist", -1.0)])
def test_negative_radii_are_refused(field, value):
    with pytest.raises(ValueError, match=field):
        ep.EpisodeConfig(**{field: value}).validate()
