"""A user's own behaviour, edge and method, without library changes (examples/return_home.py):
the edge fires exactly when nothing is left to do, the behaviour walks to the start, the method is
registered by name and runs in a study next to SB2G."""

import csv
import importlib.util
import json
import pathlib

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from sb2g_jax import behaviors as beh
from sb2g_jax import belief as bel
from sb2g_jax import coverage as cov
from sb2g_jax import episode as ep
from sb2g_jax import graph as gr
from sb2g_jax import methods
from sb2g_jax import study as st
from sb2g_jax.config import TransitionThresholds
from sb2g_jax.grid import empty_grid

_EXAMPLE = pathlib.Path(__file__).resolve().parents[1] / "examples" / "return_home.py"
H, W = 16, 16


@pytest.fixture(scope="module")
def home():
    spec = importlib.util.spec_from_file_location("return_home", _EXAMPLE)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)  # registers sb2g_home
    return mod


def _ctx(home, *, has_target, waiting=False, robot=(2.0, 2.0), start=(-3.0, -3.0)):
    grid = empty_grid(H, W, resolution=0.5, origin=(-4.0, -4.0))
    view = beh.AgentView(grid=grid, passable=jnp.ones((H, W), bool), known_passable=jnp.ones((H, W), bool),
                         path_passable=jnp.ones((H, W), bool), fmap=None, cell0=jnp.zeros(2, jnp.int32),
                         cell=jnp.zeros(2, jnp.int32), floor_z=jnp.float32(0.0), climbing=jnp.zeros((), bool),
                         goal_reachable=jnp.ones((), bool), flags=ep.method_flags("sb2g"),
                         plan=beh.SearchPlan(velocity=jnp.zeros(3), feasible=jnp.zeros((), bool), gain=jnp.zeros(())))
    o = bel.init_objects(4)
    if waiting:  # an extinguisher hypothesis 2 m away, in B^search, not yet inspected
        o = o.replace(active=o.active.at[0].set(True), mean=o.mean.at[0].set(jnp.array([robot[0] + 2.0, robot[1], 0.5])),
                      cov=o.cov.at[0].set(0.04 * jnp.eye(3)),
                      class_probs=o.class_probs.at[0].set(jnp.array([0.8, 0.0, 0.0, 0.2])))
    inputs = {cov.NAME: cov.CoverageInputs(goal=jnp.zeros((H, W), bool), has_target=jnp.asarray(has_target),
                                           covered_fraction=jnp.float32(1.0), target_dist=jnp.float32(jnp.inf),
                                           passes=jnp.zeros((), jnp.int32), next_pass=jnp.zeros((), bool))}
    memory = {**gr.init_memory(home.home_graph(ep.EpisodeConfig()), beh.MemoryShape(1, H, W)),
              home.NAME: home.Home(xy=jnp.array(start), known=jnp.ones((), bool))}
    return gr.Context(objects=o, robot_pose=jnp.array([robot[0], robot[1], 0.0, 0.0]), floor=jnp.int32(0),
                      floor_covered=jnp.ones((), bool), behavior_done=jnp.zeros((), bool),
                      thresholds=TransitionThresholds.default(), extra=view, memory=memory, inputs=inputs)


def test_the_edge_fires_exactly_when_nothing_is_left_and_the_behaviour_walks_home(home):
    g = home.home_graph(ep.EpisodeConfig())
    node_home = g.index(home.NAME)
    step = jax.jit(lambda ctx: gr.transition(g, jnp.int32(0), jnp.int32(-1), ctx)[0])
    assert int(step(_ctx(home, has_target=False))) == node_home
    assert int(step(_ctx(home, has_target=True))) == 0  # coverage still has somewhere to go
    assert int(step(_ctx(home, has_target=False, waiting=True))) != node_home  # an object first (search)
    assert int(step(_ctx(home, has_target=False, robot=(-3.2, -2.9)))) == 0  # already home
    plan = jax.jit(lambda ctx: gr.policy(g, jnp.int32(node_home), jnp.int32(-1), ctx, jax.random.PRNGKey(0)))(
        _ctx(home, has_target=False))
    assert int(plan.mode) == beh.NAVIGATE
    assert np.argwhere(np.asarray(plan.goal)).tolist() == [[2, 2]]  # the start cell (-3, -3) at 0.5 m from -4
    done = jax.jit(lambda ctx: gr.done(g, jnp.int32(node_home), jnp.int32(-1), ctx))
    assert not bool(done(_ctx(home, has_target=False)))
    assert bool(done(_ctx(home, has_target=False, robot=(-3.2, -2.9))))
    # The memory records the start at the first decision and keeps it.
    m0 = gr.init_memory(g, beh.MemoryShape(2, H, W))[home.NAME]
    m1, _ = home.RETURN_HOME.memory.prepare(m0, _ctx(home, has_target=True, robot=(1.0, 0.5)))
    m2, _ = home.RETURN_HOME.memory.prepare(m1, _ctx(home, has_target=True, robot=(3.0, 3.0)))
    np.testing.assert_allclose(np.asarray(m2.xy), [1.0, 0.5])


def test_the_registry_refuses_bad_records(home):
    assert "sb2g_home" in methods.names() and methods.names()[:4] == methods.BUILTIN
    with pytest.raises(ValueError, match="already registered"):
        methods.register(methods.Method("sb2g_home", flags=ep.method_flags("sb2g"), graph=home.home_graph))
    with pytest.raises(ValueError, match="already registered"):
        methods.register(methods.Method("sb2g", flags=ep.method_flags("sb2g")), overwrite=True)
    with pytest.raises(ValueError, match="name"):
        methods.register(methods.Method("a,b", flags=ep.method_flags("sb2g")))
    with pytest.raises(TypeError, match="flags"):
        methods.register(methods.Method("mine", flags={"search": True}))
    with pytest.raises(st.SpecError, match="mix_methods"):
        st.StudySpec(methods=("sb2g_home", "sb2g"), mix_methods=True).validate()


def test_a_registered_method_runs_in_a_two_episode_study(home, tmp_path):
    """Next to SB2G on the same worlds: in 3 s nothing is left to do nowhere, so the added edge never
    fires and the user's method inspects, travels and moves exactly as SB2G does."""
    spec = st.StudySpec(methods=("sb2g_home", "sb2g"), worlds=("office", "office"), episodes=2, duration=3.0,
                        seed=0, batch_size=2)
    summary = st.run_study(spec, tmp_path, progress=None, config=ep.EpisodeConfig(duration=3.0), chunk=2)
    assert summary["sb2g_home"]["episodes"] == 2
    assert json.loads((tmp_path / "spec.json").read_text())["spec"]["methods"] == ["sb2g_home", "sb2g"]
    with np.load(tmp_path / "timeseries.npz") as z:
        mine, sb2g = z["sb2g_home/path_length_mean"], z["sb2g/path_length_mean"]
    assert mine.shape == sb2g.shape and sb2g[-1] > 0
    np.testing.assert_allclose(mine, sb2g, rtol=1e-5, atol=1e-5)
    rows = list(csv.DictReader(open(tmp_path / "episodes.csv")))
    by = {m: [r for r in rows if r["method"] == m] for m in ("sb2g_home", "sb2g")}
    assert len(by["sb2g_home"]) == 2
    for a, b in zip(by["sb2g_home"], by["sb2g"]):
        assert (a["inspected"], a["path_length"]) == (b["inspected"], b["path_length"])
    # details.npz names each method's own behaviours (the figures colour its path by them).
    with np.load(tmp_path / "details.npz") as d:
        assert list(d["sb2g_home/nodes"]) == [*ep.NODES, "return_home"]
        assert list(d["sb2g/nodes"]) == list(ep.NODES)


def test_a_registered_world_is_a_study_world():
    """One registry of world generators: world.build_world, the study's spec and fingerprint, and the
    command line's --world all take a user's registered name."""
    from sb2g_jax import cli
    from sb2g_jax import world

    def one_floor_office(key, num_floors=None):
        floors = 1 if num_floors is None else num_floors
        return world.office(key, num_floors=floors, num_stairs=0 if floors == 1 else 2)

    world.register_world("one_floor_office", one_floor_office, overwrite=True)
    assert list(world.world_generators())[0] == "office" and "one_floor_office" in world.builtin_worlds()
    w = world.build_world("one_floor_office", jax.random.PRNGKey(0))
    assert w.occupancy.shape[0] == 1
    assert world.build_world("one_floor_office", jax.random.PRNGKey(0), floors=2).occupancy.shape[0] == 2
    st.StudySpec(methods=("sb2g",), worlds=("one_floor_office",), episodes=1, batch_size=1).validate()
    print_ = st.world_fingerprint("one_floor_office")
    assert print_["kind"] == "registered" and print_["function"].endswith("one_floor_office")
    assert cli._resolve_world("one_floor_office") == "one_floor_office"
    with pytest.raises(st.SpecError, match="registered world"):
        st.StudySpec(worlds=("no_such_world",)).validate()
    for bad in ("office", "a+b", "x.yaml", ""):
        with pytest.raises(ValueError, match="name"):
            world.register_world(bad, one_floor_office)
    with pytest.raises(ValueError, match="already registered"):
        world.register_world("one_floor_office", one_floor_office)
    with pytest.raises(TypeError, match="callable"):
        world.register_world("other", 3)
