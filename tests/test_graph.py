"""The SB2G graph: transitions fire exactly when their belief sets are entered, never on time;
a phantom makes search give up; users add behaviours and classes without library changes; an
episode runs under jit(vmap(...)).
"""

import jax
import jax.numpy as jnp
import numpy as np

from sb2g_jax import behaviors as beh
from sb2g_jax import belief as bel
from sb2g_jax import episode as ep
from sb2g_jax import graph as gr
from sb2g_jax import referee
from sb2g_jax import world
from sb2g_jax.config import INSPECTED, OTHER, REJECTED, SensorParams, TransitionThresholds
from sb2g_jax.grid import empty_grid

GRAPH = ep.build_graph()
IDX = {n: i for i, n in enumerate(ep.NODES)}
TH = TransitionThresholds.default()
H, W = 16, 16


def _data(**kw):
    """An ``AgentView`` on an open 16 x 16 grid (flags: sb2g's unless given)."""
    grid = empty_grid(H, W, resolution=0.5, origin=(-4.0, -4.0))
    base = dict(grid=grid, passable=jnp.ones((H, W), bool), known_passable=jnp.ones((H, W), bool),
                path_passable=jnp.ones((H, W), bool), fmap=None, cell0=jnp.zeros(2, jnp.int32),
                cell=jnp.zeros(2, jnp.int32), floor_z=jnp.float32(0.0), climbing=jnp.zeros((), bool),
                goal_reachable=jnp.ones((), bool), flags=ep.method_flags("sb2g"),
                plan=beh.SearchPlan(velocity=jnp.zeros(3), feasible=jnp.ones((), bool), gain=jnp.ones(())))
    base.update(kw)
    return beh.AgentView(**base)


def _objects(p_fe, std=0.2, mean=(1.0, 0.0, 0.5)):
    o = bel.init_objects(4)
    probs = jnp.array([p_fe, 0.0, 0.0, 1.0 - p_fe])
    return o.replace(active=o.active.at[0].set(True), mean=o.mean.at[0].set(jnp.array(mean)),
                     cov=o.cov.at[0].set(std ** 2 * jnp.eye(3)), class_probs=o.class_probs.at[0].set(probs))


def _ctx(objects, flags="sb2g", covered=False, done=False, data=None):
    return gr.Context(objects=objects, robot_pose=jnp.zeros(4), floor=jnp.int32(0),
                      floor_covered=jnp.asarray(covered), behavior_done=jnp.asarray(done), thresholds=TH,
                      extra=(_data() if data is None else data)._replace(flags=ep.method_flags(flags)))


TRANSITION = jax.jit(lambda node, target, ctx: gr.transition(GRAPH, node, target, ctx))


def test_coverage_to_search_fires_exactly_on_entering_the_search_set():
    # p(FE) just below / above 0.7 with the robot 3 m away (not in B^l: E[d] >= 2.5 m).
    far = (3.0, 0.0, 0.5)
    below = TRANSITION(jnp.int32(0), jnp.int32(-1), _ctx(_objects(0.69, mean=far)))
    above = TRANSITION(jnp.int32(0), jnp.int32(-1), _ctx(_objects(0.71, mean=far)))
    assert int(below[0]) == IDX["coverage"]
    assert int(above[0]) == IDX["search_fe"] and int(above[1]) == 0
    # Too uncertain in position (s >= 5 m): not in B^search.
    vague = TRANSITION(jnp.int32(0), jnp.int32(-1), _ctx(_objects(0.8, std=5.1, mean=far)))
    assert int(vague[0]) == IDX["coverage"]


def test_search_to_inspection_and_reject_fire_exactly_on_their_sets():
    node, t = jnp.int32(IDX["search_fe"]), jnp.int32(0)
    near = (1.0, 0.0, 0.5)
    inside = TRANSITION(node, t, _ctx(_objects(0.91, mean=near)))
    assert int(inside[0]) == IDX["inspect_fe"] and int(inside[1]) == 0
    for p in (0.89, 0.5, 0.31):
        stay = TRANSITION(node, t, _ctx(_objects(p, mean=near)))
        assert int(stay[0]) == IDX["search_fe"], p
    reject = TRANSITION(node, t, _ctx(_objects(0.29, mean=near)))
    assert int(reject[0]) == IDX["coverage"] and int(reject[2].status[0]) == REJECTED


def test_no_transition_depends_on_elapsed_time():
    # The context carries no clock: the same belief gives the same transition however often it is asked.
    assert "time" not in gr.Context._fields
    ctx = _ctx(_objects(0.5, mean=(1.0, 0.0, 0.5)))
    out = [TRANSITION(jnp.int32(IDX["search_fe"]), jnp.int32(0), ctx) for _ in range(3)]
    assert all(int(o[0]) == IDX["search_fe"] for o in out)


def test_inspection_done_returns_to_coverage_and_marks_inspected():
    ctx = _ctx(_objects(0.95), done=True)
    node, target, objs = TRANSITION(jnp.int32(IDX["inspect_fe"]), jnp.int32(0), ctx)
    assert int(node) == IDX["coverage"] and int(objs.status[0]) == INSPECTED


def test_phantom_makes_search_give_up():
    """A distractor seen once as an extinguisher, then missed while in view: search ends REJECTED."""
    params = SensorParams.default()
    pose = jnp.array([0.0, 0.0, 0.0, 0.0])
    objs = _objects(0.75, mean=(2.0, 0.0, 0.5))

    @jax.jit
    def run(objs):
        def body(carry, _):
            o, node, target = carry
            probs = bel.miss_update(o.mean[0], o.class_probs[0], pose, params)
            o = o.replace(class_probs=o.class_probs.at[0].set(probs))
            ctx = _ctx(o)._replace(robot_pose=pose)
            node, target, o = gr.transition(GRAPH, node, target, ctx)
            return (o, node, target), node
        return jax.lax.scan(body, (objs, jnp.int32(IDX["search_fe"]), jnp.int32(0)), None, length=20)

    (o, node, _), nodes = run(objs)
    assert int(node) == IDX["coverage"] and int(o.status[0]) == REJECTED
    assert np.asarray(o.class_probs[0, OTHER]) > 0.7
    assert (np.asarray(nodes) == IDX["search_fe"]).any()  # it searched before giving up


def test_user_behavior_and_class_join_without_library_changes():
    """A fifth class ("valve") with its own inspection behaviour, wired from the public records."""
    valve = 4
    params = SensorParams.default()
    conf = np.full((5, 5), 0.02)
    np.fill_diagonal(conf, 0.92)
    five = lambda a, v: jnp.concatenate([jnp.asarray(a), jnp.asarray([v])])  # noqa: E731
    params = params.replace(p0=five(params.p0, 0.9), m0=five(params.m0, 2.0), v0=five(params.v0, 4.0),
                            gamma=five(params.gamma, 1.0), score_p=five(params.score_p, 0.9),
                            score_m=five(params.score_m, 2.0), score_v=five(params.score_v, 4.0),
                            confusion=jnp.asarray(conf, jnp.float32)).validate()

    def idle(ctx, target, key):
        return jnp.zeros(3)

    def read_valve(ctx, target, key):
        return jnp.array([0.0, 0.0, 0.5])  # a distinct control: turn to look at the valve

    g = gr.Graph(
        behaviors=(gr.Behavior("coverage", idle, lambda c, t: jnp.zeros((), bool)),
                   gr.Behavior("inspect_valve", read_valve, lambda c, t: c.behavior_done)),
        edges=(gr.Edge("coverage", "inspect_valve", gr.enters_behavior_set(valve)),
               gr.Edge("inspect_valve", "coverage", gr.behavior_done, effect=gr.mark_inspected)))
    o = bel.init_objects(3, num_classes=5)
    # A valve seen twice at close range with the valve label: its slot enters B^valve.
    pose = jnp.zeros(4)
    mean, cov, probs = o.mean[0] + jnp.array([1.0, 0.0, 0.5]), 0.5 * jnp.eye(3), o.class_probs[0]
    for _ in range(3):
        mean, cov, probs = bel.detection_update(mean, cov, probs, pose, jnp.array([1.0, 0.1, 0.5]), valve, 0.9, params)
    o = o.replace(active=o.active.at[0].set(True), mean=o.mean.at[0].set(mean), cov=o.cov.at[0].set(cov),
                  class_probs=o.class_probs.at[0].set(probs))
    ctx = gr.Context(objects=o, robot_pose=pose, floor=jnp.int32(0), floor_covered=jnp.ones((), bool),
                     behavior_done=jnp.zeros((), bool), thresholds=TH)
    step = jax.jit(lambda n, t, c: gr.transition(g, n, t, c))
    node, target, _ = step(jnp.int32(0), jnp.int32(-1), ctx)
    assert int(node) == 1 and int(target) == 0
    control = jax.jit(lambda n, t, c: gr.policy(g, n, t, c, jax.random.PRNGKey(0)))(node, target, ctx)
    np.testing.assert_allclose(control, [0.0, 0.0, 0.5])
    node, _, objs = step(node, target, ctx._replace(behavior_done=jnp.ones((), bool)))
    assert int(node) == 0 and int(objs.status[0]) == INSPECTED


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


def test_arrival_marks_the_staircase_end_the_robot_came_by():
    """After a traversal, a stair slot at the arrival pose is inspected; with none, one is opened."""
    from sb2g_jax.config import STAIRS
    pose = jnp.array([3.0, 2.0, 5.4, 0.5])
    o = bel.init_objects(4)
    stair = jnp.array([0.0, 0.0, 1.0, 0.0])
    o_near = o.replace(active=o.active.at[:2].set(True), floor=o.floor.at[:2].set(1),
                       mean=o.mean.at[0].set(jnp.array([3.5, 2.5, 5.0])).at[1].set(jnp.array([9.0, 2.0, 5.0])),
                       class_probs=o.class_probs.at[0].set(stair).at[1].set(stair))
    out = ep.mark_arrival(o_near, pose, 1, 2.0, 5.0)
    assert int(out.status[0]) == INSPECTED and int(out.status[1]) == 0  # the far staircase stays to do
    assert int(out.active.sum()) == 2  # nothing opened
    out = ep.mark_arrival(o, pose, 1, 2.0, 5.0)
    assert bool(out.active[0]) and int(out.status[0]) == INSPECTED and int(out.floor[0]) == 1
    np.testing.assert_allclose(np.asarray(out.mean[0]), [3.0, 2.0, 5.0])
    assert float(out.class_probs[0, STAIRS]) > 0.9 and abs(float(out.class_probs[0].sum()) - 1) < 1e-6
    np.testing.assert_allclose(float(jnp.cos(out.yaw[0] - (0.5 + np.pi))), 1.0, atol=1e-6)
    assert int(out.active.sum()) == 1


def test_a_staircase_read_at_its_top_end_is_that_staircase():
    """``referee.truth_check``: a stair slot on the floor above at a staircase's top is that staircase."""
    from sb2g_jax.config import STAIRS
    w = world.office(jax.random.PRNGKey(0))
    i = int(np.flatnonzero((np.asarray(w.obj_class) == STAIRS) & np.asarray(w.obj_mask))[0])
    o = bel.init_objects(2)
    top = jnp.concatenate([w.stair_top[i, :2], jnp.array([5.0])])
    o = o.replace(active=o.active.at[0].set(True), mean=o.mean.at[0].set(top), floor=o.floor.at[0].set(1))
    m0 = ep.Metrics(inspected=jnp.zeros(w.obj_pos.shape[0], bool), inspect_time=jnp.full(w.obj_pos.shape[0], jnp.inf),
                    inspect_path=jnp.full(w.obj_pos.shape[0], jnp.inf), false_inspections=jnp.int32(0),
                    closest=jnp.full(w.obj_pos.shape[0], 5.0), path_length=jnp.float32(0.0),
                    failed=jnp.zeros((), bool))
    m = referee.truth_check(w, m0, o, jnp.int32(0), STAIRS, jnp.int32(1), jnp.bool_(True), 12.0, 1.0)
    assert bool(m.inspected[i]) and int(m.inspected.sum()) == 1 and int(m.false_inspections) == 0
    m = referee.truth_check(w, m0, o, jnp.int32(0), STAIRS, jnp.int32(0), jnp.bool_(True), 12.0, 1.0)
    assert int(m.inspected.sum()) == 0 and int(m.false_inspections) == 1  # not on the bottom floor


def test_inspection_reads_what_stands_in_front_of_the_robot_despite_odometry_drift():
    """``referee.truth_check(frame=...)``: the slot is placed relative to the robot's true pose."""
    w = world.office(jax.random.PRNGKey(0))
    i = int(np.flatnonzero((np.asarray(w.obj_class) == 0) & np.asarray(w.obj_mask))[0])
    obj = np.asarray(w.obj_pos[i])
    true = jnp.array([obj[0] - 1.5, obj[1], 0.4, 0.0])  # 1.5 m in front of the extinguisher
    odom = jnp.array([obj[0] + 3.0, obj[1] - 2.0, 0.4, 0.6])  # drifted by 3.6 m and 0.6 rad
    rel = np.array([1.5, 0.0])  # the object as the robot sees it, in its own frame
    c, s = np.cos(0.6), np.sin(0.6)
    slot_xy = np.asarray(odom[:2]) + np.array([c * rel[0] - s * rel[1], s * rel[0] + c * rel[1]])
    o = bel.init_objects(2)
    o = o.replace(active=o.active.at[0].set(True), mean=o.mean.at[0].set(jnp.array([*slot_xy, obj[2]])),
                  floor=o.floor.at[0].set(int(w.obj_floor[i])))
    n = w.obj_pos.shape[0]
    m0 = ep.Metrics(inspected=jnp.zeros(n, bool), inspect_time=jnp.full(n, jnp.inf), inspect_path=jnp.full(n, jnp.inf),
                    false_inspections=jnp.int32(0), closest=jnp.full(n, 5.0), path_length=jnp.float32(0.0),
                    failed=jnp.zeros((), bool))
    args = (w, m0, o, jnp.int32(0), 0, jnp.int32(int(w.obj_floor[i])), jnp.bool_(True), 30.0, 1.0)
    m = referee.truth_check(*args, frame=(odom, true))
    assert bool(m.inspected[i]) and int(m.false_inspections) == 0
    m = referee.truth_check(*args)  # the drifted odometry-frame mean is 3.6 m off the truth
    assert not bool(m.inspected[i]) and int(m.false_inspections) == 1


def test_drift_growth_is_larger_far_from_the_robot_and_keeps_covariances_spd():
    """Odometry drift grows object covariances by ``q_xy + d^2 q_yaw`` (planar, isotropic)."""
    o = bel.init_objects(4)
    means = jnp.array([[1.0, 0.0, 0.5], [0.0, 8.0, 0.5], [3.0, 4.0, 0.5], [9.0, 9.0, 0.5]])
    o = o.replace(active=jnp.array([True, True, True, False]), mean=means, cov=jnp.broadcast_to(0.01 * jnp.eye(3), (4, 3, 3)))
    d_cov = jnp.diag(jnp.array([2e-3, 4e-3, 0.0, 1e-4]))
    out = ep.drift_growth(o, jnp.zeros(4), d_cov)
    d2 = np.array([1.0, 64.0, 25.0])
    expect = 3e-3 + d2 * 1e-4
    np.testing.assert_allclose(np.asarray(out.cov[:3, 0, 0]) - 0.01, expect, rtol=1e-5)
    np.testing.assert_allclose(np.asarray(out.cov[:3, 1, 1]) - 0.01, expect, rtol=1e-5)
    np.testing.assert_allclose(np.asarray(out.cov[:, 2, 2]), 0.01)  # the height does not drift
    np.testing.assert_allclose(np.asarray(out.cov[3]), 0.01 * np.eye(3))  # free slots untouched
    np.testing.assert_allclose(np.asarray(out.yaw_var - o.yaw_var), [1e-4, 1e-4, 1e-4, 0.0], rtol=1e-3, atol=1e-9)
    assert np.all(np.linalg.eigvalsh(np.asarray(out.cov)) > 0)


def test_stair_approach_continues_once_started_and_ignores_the_height():
    """The climb behaviour approaches from the viewpoint only with a precise planar belief; once past
    the viewpoint it keeps approaching within the hysteresis factor (no shuttling around a threshold)."""
    params = beh.BehaviorParams()
    policy = jax.jit(beh.stair_climbing(params).policy)
    o = bel.init_objects(4)

    def ctx(robot_x, std_xy, std_z=0.05):
        cov = jnp.diag(jnp.array([std_xy ** 2, std_xy ** 2, std_z ** 2]))
        obj = o.replace(active=o.active.at[0].set(True), mean=o.mean.at[0].set(jnp.array([2.0, 0.0, 0.0])),
                        cov=o.cov.at[0].set(cov), yaw=o.yaw.at[0].set(0.0), yaw_var=o.yaw_var.at[0].set(1e-4),
                        class_probs=o.class_probs.at[0].set(jnp.array([0.0, 0.0, 1.0, 0.0])))
        return gr.Context(objects=obj, robot_pose=jnp.array([robot_x, 0.0, 0.0, 0.0]), floor=jnp.int32(0),
                          floor_covered=jnp.asarray(True), behavior_done=jnp.asarray(False), thresholds=TH,
                          extra=_data()._replace(flags=ep.method_flags("sb2g")))

    view_x = 2.0 - params.stair_view

    def mode(*a):
        plan = policy(ctx(*a), jnp.int32(0), jax.random.PRNGKey(0))
        if int(plan.mode) == beh.APPROACH:  # to the bottom, or holding at the viewpoint facing the stairs
            assert abs(float(plan.goal_yaw)) < 1e-6
            return "bottom" if np.allclose(np.asarray(plan.point), [2.0, 0.0]) else "viewpoint"
        return int(plan.mode)

    loose = 0.5 * (1.0 + params.stair_std_hysteresis) * params.stair_pos_std  # between the two thresholds
    assert mode(view_x, 0.5 * params.stair_pos_std) == "bottom"
    assert mode(view_x, 0.5 * params.stair_pos_std, 1.0) == "bottom"  # height uncertainty is irrelevant
    assert mode(view_x, loose) == "viewpoint"  # at the viewpoint: wait for the strict precision
    assert mode(2.0 - 0.5 * params.stair_view, loose) == "bottom"  # started: the approach goes on
    assert mode(2.0 - 0.5 * params.stair_view, 1.2 * params.stair_std_hysteresis * params.stair_pos_std) == "viewpoint"
    assert mode(-3.0, loose) == beh.NAVIGATE  # far from the viewpoint: path following


def test_walk_to_the_stairs_yields_to_a_slot_entering_the_search_set_until_the_climb_starts():
    """climb_stairs -> search_fe when an extinguisher slot enters B^search-l before the climb; not while climbing."""
    far = (3.0, 0.0, 0.5)
    o = _objects(0.71, mean=far)
    o = o.replace(active=o.active.at[1].set(True), mean=o.mean.at[1].set(jnp.array([-3.0, 0.0, 0.0])),
                  cov=o.cov.at[1].set(0.01 * jnp.eye(3)), class_probs=o.class_probs.at[1].set(jnp.array([0.0, 0.0, 1.0, 0.0])))
    node, stair = jnp.int32(IDX["climb_stairs"]), jnp.int32(1)
    walking = TRANSITION(node, stair, _ctx(o, covered=True))
    assert int(walking[0]) == IDX["search_fe"] and int(walking[1]) == 0
    below = TRANSITION(node, stair, _ctx(_objects(0.69, mean=far).replace(
        active=o.active, mean=o.mean, cov=o.cov, class_probs=o.class_probs.at[0].set(jnp.array([0.69, 0.0, 0.0, 0.31]))),
        covered=True))
    assert int(below[0]) == IDX["climb_stairs"] and int(below[1]) == 1
    climbing = TRANSITION(node, stair, _ctx(o, covered=True, data=_data(climbing=jnp.ones((), bool))))
    assert int(climbing[0]) == IDX["climb_stairs"] and int(climbing[1]) == 1
    # coverage_inspect has no search edges: it stays on its way to the stairs.
    baseline = TRANSITION(node, stair, _ctx(o, flags="coverage_inspect", covered=True))
    assert int(baseline[0]) == IDX["climb_stairs"]


def test_inspection_without_a_stand_off_heads_for_the_nearest_passable_cell():
    """A target believed off the map (no stand-off cell fits) still gives a goal: the passable cell nearest to it."""
    policy = jax.jit(beh.inspection(0).policy)
    o = _objects(0.95, std=0.3, mean=(0.1, -4.6, 1.0))  # below the grid's lower edge (y >= -4)
    o = o.replace(yaw=o.yaw.at[0].set(-jnp.pi / 2))  # facing off the map
    rows = jnp.arange(H)[:, None] * jnp.ones((1, W), bool)
    passable = rows >= 8  # only the upper half (y >= 0) is passable: no cell within 1.5 m of the target
    ctx = _ctx(o, data=_data(passable=passable))._replace(robot_pose=jnp.array([2.0, 3.0, 0.0, 0.0]))  # not next to it
    plan = policy(ctx, jnp.int32(0), jax.random.PRNGKey(0))
    goal = np.argwhere(np.asarray(plan.goal))
    assert int(plan.mode) == beh.NAVIGATE and goal.shape == (1, 2)
    assert tuple(goal[0]) == (8, 8)  # row 8 is y in [0, 0.5); column 8 is x in [0, 0.5), nearest to x = 0.1


def test_stair_climb_starts_within_the_precision_band_and_backs_off_outside_it():
    """Aligned with the believed bottom pose: climb with a belief within the hysteresis band of the
    precision (the cameras no longer see the staircase from its bottom, so waiting there for the
    strict precision would wait forever); with a looser one go back to the viewpoint."""
    params = beh.BehaviorParams()
    policy = jax.jit(beh.stair_climbing(params).policy)
    o = bel.init_objects(4)

    def mode(std_xy):
        obj = o.replace(active=o.active.at[0].set(True), mean=o.mean.at[0].set(jnp.array([2.0, 0.0, 0.0])),
                        cov=o.cov.at[0].set(std_xy ** 2 * jnp.eye(3)), yaw=o.yaw.at[0].set(0.0),
                        yaw_var=o.yaw_var.at[0].set(1e-4),
                        class_probs=o.class_probs.at[0].set(jnp.array([0.0, 0.0, 1.0, 0.0])))
        ctx = gr.Context(objects=obj, robot_pose=jnp.array([2.0, 0.0, 0.0, 0.0]), floor=jnp.int32(0),
                         floor_covered=jnp.asarray(True), behavior_done=jnp.asarray(False), thresholds=TH,
                         extra=_data()._replace(flags=ep.method_flags("sb2g")))
        return int(policy(ctx, jnp.int32(0), jax.random.PRNGKey(0)).mode)

    assert mode(0.5 * params.stair_pos_std) == beh.CLIMB
    assert mode(0.5 * (1.0 + params.stair_std_hysteresis) * params.stair_pos_std) == beh.CLIMB
    assert mode(1.2 * params.stair_std_hysteresis * params.stair_pos_std) == beh.NAVIGATE  # back to the viewpoint (1.5 m)


def test_inspection_turns_to_the_object_from_where_the_robot_stands():
    """The plan's final yaw is the bearing to the object from the robot's position, which is what
    at_standoff tests: in a cell next to the stand-off cell (accepted by at_standoff), the robot that
    turned to the plan's yaw is at its stand-off; with the stand-off's nominal yaw it faced past the
    object and stood there until the episode ended."""
    params = beh.BehaviorParams()
    policy = jax.jit(beh.inspection(0).policy)
    o = _objects(0.95, std=0.1, mean=(2.0, 0.0, 1.0))
    o = o.replace(yaw=o.yaw.at[0].set(jnp.pi))  # on a wall facing -x: stand-off cell centre (0.75, -0.25)
    assert np.argwhere(np.asarray(policy(_ctx(o), jnp.int32(0), jax.random.PRNGKey(0)).goal)).tolist() == [[7, 9]]
    robot = jnp.array([1.25, 0.25, 0.0, 0.0])  # the diagonal neighbour cell (row 8, column 10)
    ctx = _ctx(o)._replace(robot_pose=robot)
    plan = policy(ctx, jnp.int32(0), jax.random.PRNGKey(0))
    bearing = float(np.arctan2(0.0 - 0.25, 2.0 - 1.25))
    assert abs(float(plan.goal_yaw) - bearing) < 1e-5
    assert abs(bearing) > params.yaw_tol  # the nominal yaw (0) does not face the object from here
    at = lambda yaw: bool(beh.at_standoff(ctx._replace(robot_pose=robot.at[3].set(yaw)), jnp.int32(0),  # noqa: E731
                                          params.standoff_fe, params))
    assert at(float(plan.goal_yaw)) and not at(0.0)
    # Next to the goal cells the robot holds its position and turns (path following would push on
    # towards the goal cell facing its direction of travel, and turn only inside it).
    assert int(plan.mode) == beh.APPROACH
    np.testing.assert_allclose(np.asarray(plan.point), np.asarray(robot[:2]))
    v = beh.approach_velocity(robot, plan.point, plan.goal_yaw, ep.EpisodeConfig().sim, params)
    assert abs(float(v[0])) < 1e-6 and abs(float(v[1])) < 1e-6 and float(v[2]) < 0  # turns right, to the bearing
    far = policy(ctx._replace(robot_pose=jnp.array([-1.0, 2.0, 0.0, 0.0])), jnp.int32(0), jax.random.PRNGKey(0))
    assert int(far.mode) == beh.NAVIGATE and abs(float(far.goal_yaw) - float(np.arctan2(-2.0, 3.0))) < 1e-5


def test_stair_viewpoint_the_robot_does_not_fit_falls_back_to_the_nearest_passable_cell():
    """A viewpoint off the passable map (a top landing by a wall): the passable cell nearest to the
    viewpoint, from where the staircase is in view, not the staircase's own cell."""
    params = beh.BehaviorParams()
    policy = jax.jit(beh.stair_climbing(params).policy)
    o = bel.init_objects(4)
    obj = o.replace(active=o.active.at[0].set(True), mean=o.mean.at[0].set(jnp.array([2.0, 0.1, 0.0])),
                    cov=o.cov.at[0].set(0.5 * jnp.eye(3)), yaw=o.yaw.at[0].set(0.0), yaw_var=o.yaw_var.at[0].set(0.1),
                    class_probs=o.class_probs.at[0].set(jnp.array([0.0, 0.0, 1.0, 0.0])))
    # Viewpoint (0.5, 0.1): cell (8, 9). Cells (6..10, 8..10) are blocked; the nearest passable
    # cell centre is (-0.25, 0.25), cell (8, 7).
    passable = jnp.ones((H, W), bool).at[6:11, 8:11].set(False)
    ctx = gr.Context(objects=obj, robot_pose=jnp.array([-3.0, 3.0, 0.0, 0.0]), floor=jnp.int32(0),
                     floor_covered=jnp.asarray(True), behavior_done=jnp.asarray(False), thresholds=TH,
                     extra=_data(passable=passable)._replace(flags=ep.method_flags("sb2g")))
    plan = policy(ctx, jnp.int32(0), jax.random.PRNGKey(0))
    assert int(plan.mode) == beh.NAVIGATE
    assert np.argwhere(np.asarray(plan.goal)).tolist() == [[8, 7]]
    open_plan = policy(ctx._replace(extra=_data()._replace(flags=ep.method_flags("sb2g"))), jnp.int32(0), jax.random.PRNGKey(0))
    assert np.argwhere(np.asarray(open_plan.goal)).tolist() == [[8, 9]]  # the viewpoint itself when it fits


def test_a_staircase_believed_a_metre_above_the_floor_is_not_climbed():
    """Stair edges only take slots at floor level (widened by two standard deviations of the
    height): a certain 'staircase' at door height is not searched for or climbed, and a search or
    climb target found off the floor level is given up (REJECTED), except during the climb."""
    def stair(z, std=0.1):
        o = bel.init_objects(4)
        return o.replace(active=o.active.at[0].set(True), mean=o.mean.at[0].set(jnp.array([2.0, 0.0, z])),
                         cov=o.cov.at[0].set(std ** 2 * jnp.eye(3)),
                         class_probs=o.class_probs.at[0].set(jnp.array([0.0, 0.0, 0.99, 0.01])))
    cov_node, climb, search = jnp.int32(IDX["coverage"]), jnp.int32(IDX["climb_stairs"]), jnp.int32(IDX["search_stairs"])
    assert int(TRANSITION(cov_node, jnp.int32(-1), _ctx(stair(0.05), covered=True))[0]) == IDX["climb_stairs"]
    assert int(TRANSITION(cov_node, jnp.int32(-1), _ctx(stair(1.0), covered=True))[0]) == IDX["coverage"]
    # Uncertain height: 1.0 m up with a 0.5 m height deviation may still be at the floor: searched.
    assert int(TRANSITION(cov_node, jnp.int32(-1), _ctx(stair(1.0, std=2.0), covered=True))[0]) == IDX["search_stairs"]
    for node in (climb, search):
        out = TRANSITION(node, jnp.int32(0), _ctx(stair(1.0), covered=True))
        assert int(out[0]) == IDX["coverage"] and int(out[2].status[0]) == REJECTED
        kept = TRANSITION(node, jnp.int32(0), _ctx(stair(0.05), covered=True))
        assert int(kept[0]) == IDX["climb_stairs"] and int(kept[2].status[0]) != REJECTED  # (search: B^STAIRS)
    climbing = TRANSITION(climb, jnp.int32(0), _ctx(stair(1.0), covered=True, data=_data(climbing=jnp.ones((), bool))))
    assert int(climbing[0]) == IDX["climb_stairs"]
    # On the floor above, the floor's height is what counts.
    up = TRANSITION(cov_node, jnp.int32(-1), _ctx(stair(5.05), covered=True, data=_data(floor_z=jnp.float32(5.0))))
    assert int(up[0]) == IDX["climb_stairs"]


def test_a_finished_climb_marks_the_staircase_inspected_on_the_floor_it_arrived_at():
    """After a traversal the staircase slot climbed (its bottom, at the old floor's height) lies a
    floor away from the robot: the climb is done and the slot INSPECTED, not given up as off the
    floor level (REJECTED, which reopen_rejected would later undo and the robot climb it again)."""
    o = bel.init_objects(4)
    o = o.replace(active=o.active.at[0].set(True), mean=o.mean.at[0].set(jnp.array([2.0, 0.0, 0.05])),
                  cov=o.cov.at[0].set(0.01 * jnp.eye(3)), class_probs=o.class_probs.at[0].set(jnp.array([0.0, 0.0, 0.99, 0.01])))
    climb = jnp.int32(IDX["climb_stairs"])
    above = _data(floor_z=jnp.float32(5.0))
    ctx = _ctx(o, covered=True, done=True, data=above)._replace(floor=jnp.int32(1))
    node, target, objects = TRANSITION(climb, jnp.int32(0), ctx)
    assert int(node) == IDX["coverage"] and int(target) == -1
    assert int(objects.status[0]) == INSPECTED
    # Not yet done (still on the way, or climbing): the off-level rule holds as before.
    node, _, objects = TRANSITION(climb, jnp.int32(0), ctx._replace(behavior_done=jnp.asarray(False)))
    assert int(node) == IDX["coverage"] and int(objects.status[0]) == REJECTED
