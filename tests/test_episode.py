"""The closed loop (``sb2g_jax.episode``): episodes of every method under ``jit(vmap(...))``, and
the episode config fitted to a world's resolution (``config_for``) and checked."""

import dataclasses
import math
import types

import jax
import numpy as np
import pytest

from sb2g_jax import episode as ep
from sb2g_jax import navigation as nav
from sb2g_jax import sim
from sb2g_jax import world


def test_episode_runs_under_jit_vmap_for_every_method():
    """Two short episodes per call; the four methods share one compilation (traced flags)."""
    cfg = ep.EpisodeConfig(duration=3.0)
    worlds = world.stack_worlds([world.office(jax.random.PRNGKey(i)) for i in range(2)])
    keys = jax.random.split(jax.random.PRNGKey(0), 2)
    run = jax.jit(jax.vmap(lambda w, k, f: ep.run_episode(w, k, f, config=cfg), in_axes=(0, 0, None)))
    for method in ep.METHODS:
        final, trace = run(worlds, keys, ep.method_flags(method))
        assert trace.node.shape == (2, cfg.num_decisions)
        assert np.isfinite(np.asarray(trace.pose)).all()
        assert (np.asarray(trace.path_length)[:, -1] >= 0).all()
        if method == "sb2g":
            # Detections fold in the odometry's drift of the current decision (objects live in the
            # odometry frame), not its covariance accumulated since the start.
            rc, oc = np.asarray(final.belief.robot.cov), np.asarray(final.sim.odom_cov)
            diag = np.diagonal(rc, axis1=-2, axis2=-1)
            np.testing.assert_array_equal(rc, np.vectorize(np.diag, signature="(n)->(n,n)")(diag))
            assert (diag >= 0).all() and (diag[:, :2] < np.diagonal(oc, axis1=-2, axis2=-1)[:, :2]).all()
    assert run._cache_size() == 1


def _world(res):
    return types.SimpleNamespace(resolution=np.float32(res))


def test_office_resolution_keeps_the_config():
    cfg = ep.EpisodeConfig()
    assert ep.config_for(cfg, _world(0.25)) is cfg
    assert ep.config_for(cfg, _world(0.5)) is cfg  # coarser: the tuned counts stay


@pytest.mark.parametrize("res", [0.1, 0.05, 0.125])
def test_finer_world_scales_cell_counts_to_the_same_metres(res):
    cfg = ep.EpisodeConfig()
    fit = ep.config_for(cfg, _world(res))
    f = cfg.cell_size / res
    assert fit.cell_size == pytest.approx(res)
    # Exact clearance: the dilation covers every cell within the clearance.
    assert fit.clearance_cells >= nav.clearance_cells(cfg.clearance, res)
    for name in ("escape_cells", "uncovered_window", "lookahead_cells", "frontier_reach_cells"):
        want = math.ceil(getattr(cfg, name) * f - 1e-6)
        assert getattr(fit, name) >= want, name
        assert getattr(fit, name) * res >= getattr(cfg, name) * cfg.cell_size - 1e-6, name  # as many metres
    assert fit.uncovered_min_cells == math.ceil(cfg.uncovered_min_cells * f * f - 1e-6)
    # The stand-off ring (1.5 m) lies inside the searched window, as it does at 0.25 m (12 cells = 3 m).
    assert fit.behavior.standoff_window * res >= cfg.behavior.standoff_fe + res
    assert fit.behavior.near_goal_cells * res >= cfg.behavior.near_goal_cells * cfg.cell_size - 1e-6
    assert fit.frontier_reach_cells > fit.clearance_cells
    fit.validate()
    # A batch of worlds: its finest resolution.
    batch = types.SimpleNamespace(resolution=np.array([0.25, res, 0.25], np.float32))
    assert ep.config_for(cfg, batch) == fit


def test_robot_must_fit_the_planner_clearance():
    # Evidence (benchmarks/RESULTS.md, "Incidents behind the closed loop's rules"): a 0.4 m sphere stood
    # pushing at 0.7-0.8 m doorways on real floor plans: 73-74% of the oracle's time without progress.
    cfg = ep.EpisodeConfig()
    assert cfg.sim.robot_radius <= cfg.clearance
    bad = dataclasses.replace(cfg, sim=dataclasses.replace(cfg.sim, robot_radius=0.4))
    with pytest.raises(ValueError, match="robot_radius"):
        bad.validate()
    with pytest.raises(ValueError, match="resolution"):
        ep.config_for(cfg, _world(0.0))
    assert sim.SimConfig().robot_radius == pytest.approx(0.3)


def test_traversal_rule():
    import jax.numpy as jnp

    default = ep.method_flags("sb2g")
    assert float(default.traverse_coverage) == pytest.approx(ep.TRAVERSE_COVERAGE) == pytest.approx(0.8)
    allowed = lambda cov, has, dist, flags: bool(ep.traversal_allowed(jnp.float32(cov), jnp.bool_(has),  # noqa: E731
                                                                     jnp.float32(dist), flags))
    # DESIGN section 7's default: covered to 0.8, or nothing left to cover.
    assert not allowed(0.79, True, 1.0, default) and allowed(0.8, True, 1.0, default)
    assert allowed(0.1, False, np.inf, default)
    assert not allowed(0.5, True, 1e6, default)  # distance plays no part by default
    asap = ep.method_flags("sb2g", traverse_coverage=0.0)
    assert allowed(0.0, True, 1.0, asap)
    far = ep.method_flags("sb2g", traverse_frontier=10.0)
    assert not allowed(0.5, True, 9.9, far) and allowed(0.5, True, 10.1, far)
    assert allowed(0.0, True, 0.0, ep.method_flags("oracle"))
    # After a coverage pass of the building every floor counts as covered.
    assert bool(ep.traversal_allowed(jnp.float32(0.1), jnp.bool_(True), jnp.float32(1.0), default, passes=jnp.int32(1)))
    assert not bool(ep.traversal_allowed(jnp.float32(0.1), jnp.bool_(True), jnp.float32(1.0), default, passes=jnp.int32(0)))
    # A hold: the coverage share counts only with no exploration frontier within traverse_hold.
    held = lambda cov, explore, flags: bool(ep.traversal_allowed(  # noqa: E731
        jnp.float32(cov), jnp.bool_(True), jnp.float32(explore), flags, explore_dist=jnp.float32(explore)))
    assert float(default.traverse_hold) == ep.TRAVERSE_HOLD == 0.0 and held(0.9, 0.5, default)
    hold8 = ep.method_flags("sb2g", traverse_hold=8.0)
    assert not held(0.9, 7.9, hold8) and held(0.9, 8.0, hold8) and not held(0.7, 8.1, hold8)
    assert held(0.9, 0.0, default)  # a robot on the frontier goal itself: off means off
    explored = ep.method_flags("sb2g", traverse_hold=float("inf"))
    assert not held(0.99, 1e6, explored) and held(0.81, np.inf, explored)
    assert bool(ep.traversal_allowed(jnp.float32(0.9), jnp.bool_(False), jnp.float32(np.inf), explored,
                                     explore_dist=jnp.float32(3.0)))  # nothing left to cover: the hold is moot
    for bad in (dict(traverse_coverage=1.5), dict(traverse_coverage=-0.1), dict(traverse_frontier=-1.0),
                dict(traverse_frontier=float("nan")), dict(traverse_hold=-0.5), dict(traverse_hold=float("nan"))):
        with pytest.raises(ValueError, match="traverse_"):
            ep.method_flags("sb2g", **bad)


def test_episode_params_are_the_config_floats_as_leaves_and_checked():
    cfg = ep.EpisodeConfig()
    p = cfg.params().validate()
    assert set(dataclasses.asdict(p)) == set(ep.EPISODE_PARAMS)
    assert len(jax.tree.leaves(p)) == len(ep.EPISODE_PARAMS)  # every field a traced leaf
    np.testing.assert_allclose(np.asarray(p.merge_radius), cfg.merge_radius)
    swept = jax.tree.map(lambda x: np.stack([x, x]), p)  # one value per episode: a leading axis
    assert np.shape(swept.visit_radius) == (2,) and np.shape(swept.merge_radius) == (2, 4)
    applied = dataclasses.replace(p, visit_radius=np.float32(3.5)).apply(cfg)
    assert float(applied.visit_radius) == 3.5 and applied.num_slots == cfg.num_slots
    for field, value in (("merge_prob", 1.5), ("visit_radius", -1.0), ("turn_in_place", 4.0), ("stuck_progress", 0.0),
                         ("trail_radius", 0.3), ("trail_radius", -0.1), ("coverage_passes", 0.5)):
        with pytest.raises(ValueError, match=f"EpisodeParams.*{field}"):
            dataclasses.replace(p, **{field: np.float32(value)}).validate()
    with pytest.raises(TypeError, match="episode_params must be EpisodeParams"):
        ep._check_episode_inputs(world.office(jax.random.PRNGKey(0)), ep.method_flags("sb2g"), None, None, None, cfg,
                                 episode_params=dataclasses.asdict(p))
