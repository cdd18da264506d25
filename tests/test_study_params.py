"""The settings a study varies are traced: sensor models, thresholds and behaviour settings, shared
or one value per episode; a sweep over a behaviour setting compiles once; ``sb2g study --sensor``."""

import dataclasses
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from sb2g_jax import behaviors as beh
from sb2g_jax import calibrate as cal
from sb2g_jax import cli
from sb2g_jax import episode as ep
from sb2g_jax import study as st
from sb2g_jax.config import SensorParams, TransitionThresholds

SPEC = st.StudySpec(methods=("coverage",), worlds=("office", "office"), episodes=2, duration=2.0, seed=0, batch_size=2)
CONFIG = ep.EpisodeConfig(duration=2.0)


def test_study_params_are_shared_or_per_episode_and_checked():
    b = beh.BehaviorParams()
    sweep = jax.tree.map(lambda x: np.array([x, 1.5 * x], np.float32), b)
    params, axes = st.study_params(SPEC, behavior=sweep, thresholds=TransitionThresholds.default())
    assert axes == (None, None, None, 0, None) and params.sensor is None
    assert st.study_params(SPEC)[1] == st.NO_AXES == (None,) * 5
    episode = jax.tree.map(lambda x: np.stack([x, x]), CONFIG.params())
    assert st.study_params(SPEC, episode=episode)[1] == (None, None, None, None, 0)
    with pytest.raises(st.SpecError, match="episode.*episode 0.*EpisodeParams.merge_prob"):
        st.study_params(SPEC, episode=dataclasses.replace(episode, merge_prob=np.array([1.5, 0.7], np.float32)))
    with pytest.raises(st.SpecError, match="episode.*EpisodeParams"):
        st.study_params(SPEC, episode=b)
    with pytest.raises(st.SpecError, match="behavior.*episodes"):
        st.study_params(SPEC, behavior=jax.tree.map(lambda x: np.full(3, x, np.float32), b))  # 3 != 2 episodes
    bad = dataclasses.replace(sweep, standoff_fe=np.array([1.5, -1.0], np.float32))
    with pytest.raises(st.SpecError, match="episode 1.*standoff_fe"):
        st.study_params(SPEC, behavior=bad)
    with pytest.raises(st.SpecError, match="episode 1.*standoff_band must be < 1 m"):
        st.study_params(SPEC, behavior=dataclasses.replace(sweep, standoff_band=np.array([0.6, 1.0], np.float32)))
    with pytest.raises(st.SpecError, match="sensor.*SensorParams"):
        st.study_params(SPEC, sensor=b)
    with pytest.raises(st.SpecError, match="structure"):
        st.study_params(SPEC, behavior=dataclasses.replace(b, standoff_window=5))


def test_a_behaviour_sweep_compiles_once(tmp_path):
    """Two batches of a stand-off and visit-radius sweep (different values per episode) run in one
    compiled chunk program, and the values reach the behaviours: the inspection's stand-off goal
    moves with them."""
    from sb2g_jax import world
    worlds = world.stack_worlds([world.office(jax.random.PRNGKey(i)) for i in range(2)])
    keys = jax.random.split(jax.random.PRNGKey(0), 2)
    flags = ep.method_flags("coverage")
    axes = (None, None, None, 0, 0)
    b = beh.BehaviorParams()
    per_episode = jax.tree.map(lambda x: jnp.stack([jnp.asarray(x, jnp.float32)] * 2), CONFIG.params())
    for values in ([1.0, 1.5], [2.0, 2.5]):
        sweep = dataclasses.replace(jax.tree.map(lambda x: jnp.full(2, x, jnp.float32), b),
                                    standoff_fe=jnp.asarray(values, jnp.float32))
        visits = dataclasses.replace(per_episode, visit_radius=jnp.asarray(values, jnp.float32))
        st.run_batch(CONFIG, worlds, keys, flags, chunk=2, params=st.StudyParams(behavior=sweep, episode=visits),
                     axes=axes)
    _, chunk = st._programs(dataclasses.replace(CONFIG, duration=1.0), 2, ep.build_graph, axes)
    assert chunk._cache_size() == 1
    # Traced stand-offs give each episode its own goal in one vmapped call.
    from sb2g_jax import graph as gr
    from sb2g_jax.config import FIRE_EXTINGUISHER
    from sb2g_jax.grid import empty_grid
    grid = empty_grid(40, 40, resolution=0.25, origin=(-5.0, -5.0))
    view = beh.AgentView(grid=grid, passable=jnp.ones((40, 40), bool), known_passable=jnp.ones((40, 40), bool),
                         path_passable=jnp.ones((40, 40), bool), fmap=None, cell0=jnp.zeros(2, jnp.int32),
                         cell=jnp.zeros(2, jnp.int32), floor_z=jnp.float32(0.0), climbing=jnp.zeros((), bool),
                         goal_reachable=jnp.ones((), bool), flags=flags,
                         plan=beh.SearchPlan(jnp.zeros(3), jnp.zeros((), bool), jnp.zeros(())))
    from sb2g_jax import belief as bel
    o = bel.init_objects(2)
    o = o.replace(active=o.active.at[0].set(True), mean=o.mean.at[0].set(jnp.array([3.0, 0.0, 1.0])),
                  yaw=o.yaw.at[0].set(jnp.pi), class_probs=o.class_probs.at[0].set(jnp.array([0.99, 0.0, 0.0, 0.01])))
    ctx = gr.Context(objects=o, robot_pose=jnp.zeros(4), floor=jnp.int32(0), floor_covered=jnp.ones((), bool),
                     behavior_done=jnp.zeros((), bool), thresholds=TransitionThresholds.default(), extra=view,
                     memory={"inspect_fe": beh.Hold(time=jnp.zeros(()))})

    def goal_x(standoff):
        p = dataclasses.replace(b, standoff_fe=standoff)
        plan = beh.inspection(FIRE_EXTINGUISHER, p).policy(ctx, jnp.int32(0), jax.random.PRNGKey(0))
        return beh.mask_centre(grid, plan.goal)[0]

    xs = np.asarray(jax.jit(jax.vmap(goal_x))(jnp.array([1.0, 2.0])))
    np.testing.assert_allclose(xs, [2.0, 1.0], atol=0.2)  # the object at x = 3 m faces -x


def test_sb2g_study_sensor_runs_a_study_with_a_fitted_model(tmp_path, capsys):
    fit = dataclasses.replace(SensorParams.default(), max_range=jnp.float32(7.0))
    path = tmp_path / "fit.json"
    cal.write_fit_json(path, fit)
    out = tmp_path / "study"
    rc = cli.main(["study", "--methods", "coverage", "--episodes", "2", "--duration", "2", "--batch-size", "2",
                   "--sensor", str(path), "--out", str(out)])
    assert rc == 0
    record = json.loads((out / "spec.json").read_text())
    assert len(record["parameters"]) == 64  # the fitted model's fingerprint (resume checks it)
    assert json.loads((out / "summary.json").read_text())["coverage"]["episodes"] == 2
    # Resuming with another model is refused (the settings are part of the study).
    cal.write_fit_json(path, dataclasses.replace(fit, max_range=jnp.float32(6.0)))
    assert cli.main(["study", "--methods", "coverage", "--episodes", "2", "--duration", "2", "--batch-size", "2",
                     "--sensor", str(path), "--out", str(out)]) == 2
    assert "parameters" in capsys.readouterr().err
    (tmp_path / "bad.json").write_text("{\"sensor\": {\"max_range\": -1}}")
    assert cli.main(["study", "--sensor", str(tmp_path / "bad.json"), "--out", str(tmp_path / "b")]) == 2
