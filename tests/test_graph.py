"""The SB2G graph: transitions fire exactly when their belief sets are entered, never on time;
a phantom makes search give up; users add behaviours and classes without library changes; the
stair edges (walking to the stairs yields to a search, a staircase believed off the floor is not
climbed, a finished climb marks it inspected)."""

import jax
import jax.numpy as jnp
import numpy as np

from sb2g_jax import belief as bel
from sb2g_jax import episode as ep
from sb2g_jax import graph as gr
from sb2g_jax.config import INSPECTED, OTHER, REJECTED, SensorParams

from agent_views import GRAPH, IDX, TH, TRANSITION, context, one_slot, view  # tests/ is on sys.path (rootdir conftest)


def test_coverage_to_search_fires_exactly_on_entering_the_search_set():
    # p(FE) just below / above 0.7 with the robot 3 m away (not in B^l: E[d] >= 2.5 m).
    far = (3.0, 0.0, 0.5)
    below = TRANSITION(jnp.int32(0), jnp.int32(-1), context(one_slot(0.69, mean=far)))
    above = TRANSITION(jnp.int32(0), jnp.int32(-1), context(one_slot(0.71, mean=far)))
    assert int(below[0]) == IDX["coverage"]
    assert int(above[0]) == IDX["search_fe"] and int(above[1]) == 0
    # Too uncertain in position (s >= 5 m): not in B^search.
    vague = TRANSITION(jnp.int32(0), jnp.int32(-1), context(one_slot(0.8, std=5.1, mean=far)))
    assert int(vague[0]) == IDX["coverage"]


def test_search_to_inspection_and_reject_fire_exactly_on_their_sets():
    node, t = jnp.int32(IDX["search_fe"]), jnp.int32(0)
    near = (1.0, 0.0, 0.5)
    inside = TRANSITION(node, t, context(one_slot(0.91, mean=near)))
    assert int(inside[0]) == IDX["inspect_fe"] and int(inside[1]) == 0
    for p in (0.89, 0.5, 0.31):
        stay = TRANSITION(node, t, context(one_slot(p, mean=near)))
        assert int(stay[0]) == IDX["search_fe"], p
    reject = TRANSITION(node, t, context(one_slot(0.29, mean=near)))
    assert int(reject[0]) == IDX["coverage"] and int(reject[2].status[0]) == REJECTED


def test_no_transition_depends_on_elapsed_time():
    # The context carries no clock: the same belief gives the same transition however often it is asked.
    assert "time" not in gr.Context._fields
    ctx = context(one_slot(0.5, mean=(1.0, 0.0, 0.5)))
    out = [TRANSITION(jnp.int32(IDX["search_fe"]), jnp.int32(0), ctx) for _ in range(3)]
    assert all(int(o[0]) == IDX["search_fe"] for o in out)


def test_inspection_done_returns_to_coverage_and_marks_inspected():
    ctx = context(one_slot(0.95), done=True)
    node, target, objs = TRANSITION(jnp.int32(IDX["inspect_fe"]), jnp.int32(0), ctx)
    assert int(node) == IDX["coverage"] and int(objs.status[0]) == INSPECTED


def test_phantom_makes_search_give_up():
    """A distractor seen once as an extinguisher, then missed while in view: search ends REJECTED."""
    params = SensorParams.default()
    pose = jnp.array([0.0, 0.0, 0.0, 0.0])
    objs = one_slot(0.75, mean=(2.0, 0.0, 0.5))

    @jax.jit
    def run(objs):
        def body(carry, _):
            o, node, target = carry
            probs = bel.miss_update(o.mean[0], o.class_probs[0], pose, params)
            o = o.replace(class_probs=o.class_probs.at[0].set(probs))
            ctx = context(o)._replace(robot_pose=pose)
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


def test_walk_to_the_stairs_yields_to_a_slot_entering_the_search_set_until_the_climb_starts():
    """climb_stairs -> search_fe when an extinguisher slot enters B^search-l before the climb; not while climbing."""
    far = (3.0, 0.0, 0.5)
    o = one_slot(0.71, mean=far)
    o = o.replace(active=o.active.at[1].set(True), mean=o.mean.at[1].set(jnp.array([-3.0, 0.0, 0.0])),
                  cov=o.cov.at[1].set(0.01 * jnp.eye(3)), class_probs=o.class_probs.at[1].set(jnp.array([0.0, 0.0, 1.0, 0.0])))
    node, stair = jnp.int32(IDX["climb_stairs"]), jnp.int32(1)
    walking = TRANSITION(node, stair, context(o, covered=True))
    assert int(walking[0]) == IDX["search_fe"] and int(walking[1]) == 0
    below = TRANSITION(node, stair, context(one_slot(0.69, mean=far).replace(
        active=o.active, mean=o.mean, cov=o.cov, class_probs=o.class_probs.at[0].set(jnp.array([0.69, 0.0, 0.0, 0.31]))),
        covered=True))
    assert int(below[0]) == IDX["climb_stairs"] and int(below[1]) == 1
    climbing = TRANSITION(node, stair, context(o, covered=True, data=view(climbing=jnp.ones((), bool))))
    assert int(climbing[0]) == IDX["climb_stairs"] and int(climbing[1]) == 1
    # coverage_inspect has no search edges: it stays on its way to the stairs.
    baseline = TRANSITION(node, stair, context(o, flags="coverage_inspect", covered=True))
    assert int(baseline[0]) == IDX["climb_stairs"]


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
    assert int(TRANSITION(cov_node, jnp.int32(-1), context(stair(0.05), covered=True))[0]) == IDX["climb_stairs"]
    assert int(TRANSITION(cov_node, jnp.int32(-1), context(stair(1.0), covered=True))[0]) == IDX["coverage"]
    # Uncertain height: 1.0 m up with a 0.5 m height deviation may still be at the floor: searched.
    assert int(TRANSITION(cov_node, jnp.int32(-1), context(stair(1.0, std=2.0), covered=True))[0]) == IDX["search_stairs"]
    for node in (climb, search):
        out = TRANSITION(node, jnp.int32(0), context(stair(1.0), covered=True))
        assert int(out[0]) == IDX["coverage"] and int(out[2].status[0]) == REJECTED
        kept = TRANSITION(node, jnp.int32(0), context(stair(0.05), covered=True))
        assert int(kept[0]) == IDX["climb_stairs"] and int(kept[2].status[0]) != REJECTED  # (search: B^STAIRS)
    climbing = TRANSITION(climb, jnp.int32(0), context(stair(1.0), covered=True, data=view(climbing=jnp.ones((), bool))))
    assert int(climbing[0]) == IDX["climb_stairs"]
    # On the floor above, the floor's height is what counts.
    up = TRANSITION(cov_node, jnp.int32(-1), context(stair(5.05), covered=True, data=view(floor_z=jnp.float32(5.0))))
    assert int(up[0]) == IDX["climb_stairs"]


def test_a_finished_climb_marks_the_staircase_inspected_on_the_floor_it_arrived_at():
    # Evidence (benchmarks/RESULTS.md, "Incidents behind the closed loop's rules"): 6 of 20 episodes
    # traversed the same staircase twice, one leaving an extinguisher.
    """After a traversal the staircase slot climbed (its bottom, at the old floor's height) lies a
    floor away from the robot: the climb is done and the slot INSPECTED, not given up as off the
    floor level (REJECTED, which reopen_rejected would later undo and the robot climb it again)."""
    o = bel.init_objects(4)
    o = o.replace(active=o.active.at[0].set(True), mean=o.mean.at[0].set(jnp.array([2.0, 0.0, 0.05])),
                  cov=o.cov.at[0].set(0.01 * jnp.eye(3)), class_probs=o.class_probs.at[0].set(jnp.array([0.0, 0.0, 0.99, 0.01])))
    climb = jnp.int32(IDX["climb_stairs"])
    above = view(floor_z=jnp.float32(5.0))
    ctx = context(o, covered=True, done=True, data=above)._replace(floor=jnp.int32(1))
    node, target, objects = TRANSITION(climb, jnp.int32(0), ctx)
    assert int(node) == IDX["coverage"] and int(target) == -1
    assert int(objects.status[0]) == INSPECTED
    # Not yet done (still on the way, or climbing): the off-level rule holds as before.
    node, _, objects = TRANSITION(climb, jnp.int32(0), ctx._replace(behavior_done=jnp.asarray(False)))
    assert int(node) == IDX["coverage"] and int(objects.status[0]) == REJECTED


def _stair_slot(status, z=0.05):
    o = bel.init_objects(4)
    return o.replace(active=o.active.at[0].set(True), mean=o.mean.at[0].set(jnp.array([2.0, 0.0, z])),
                     cov=o.cov.at[0].set(0.01 * jnp.eye(3)), status=o.status.at[0].set(status),
                     class_probs=o.class_probs.at[0].set(jnp.array([0.0, 0.0, 0.99, 0.01])))


def _with_coverage(ctx, *, has_target, open_floors):
    from sb2g_jax import coverage as cov
    mem = cov.CoverageMemory(goal=jnp.full(2, jnp.nan), best=jnp.full((), jnp.inf), stall=jnp.zeros((), jnp.int32),
                             visited=jnp.zeros((2, 16, 16), bool), open_floors=jnp.asarray(open_floors),
                             squeeze=jnp.zeros((), jnp.int32), passes=jnp.zeros((), jnp.int32),
                             wedge=jnp.zeros((), jnp.int32))
    inputs = cov.CoverageInputs(goal=jnp.zeros((16, 16), bool), has_target=jnp.asarray(has_target),
                                covered_fraction=jnp.float32(1.0), target_dist=jnp.float32(jnp.inf),
                                passes=jnp.zeros((), jnp.int32), next_pass=jnp.zeros((), bool))
    return ctx._replace(memory={"coverage": mem}, inputs={"coverage": inputs})


def test_a_covered_floor_takes_a_traversed_staircase_back_to_a_floor_left_early():
    # Evidence (benchmarks/RESULTS.md, "Issue 20 ... session 13"): on aws_small_house as a two-floor
    # world sb2g stood on a covered floor for most of the episode after taking both staircases.
    """The transfer edge: no coverage target left here, another floor still had one when the robot
    left it, and a staircase end of this floor was traversed (INSPECTED): climb it again (the end is
TO_INSPECT again, so the climb's own rules apply to it), for every method (the coverage baseline
    too: ``MethodFlags.traverse``). Not when this floor has targets, every other floor was closed,
    the end was given up, or the method's traverse switch is off."""
    cov_node = jnp.int32(IDX["coverage"])

    def node_after(status=INSPECTED, has_target=False, open_floors=(False, True), flags="sb2g", climbing=False,
                   traverse=True):
        ctx = context(_stair_slot(status), flags=flags, data=view(climbing=jnp.asarray(climbing)))
        ctx = ctx._replace(extra=ctx.extra._replace(flags=ctx.extra.flags.replace(traverse=jnp.asarray(traverse))))
        node, target, _ = TRANSITION(cov_node, jnp.int32(-1), _with_coverage(ctx, has_target=has_target,
                                                                             open_floors=open_floors))
        return int(node), int(target)

    assert node_after() == (IDX["climb_stairs"], 0)
    ctx = _with_coverage(context(_stair_slot(INSPECTED)), has_target=False, open_floors=(False, True))
    assert int(TRANSITION(cov_node, jnp.int32(-1), ctx)[2].status[0]) == 0  # a traversal to do again: TO_INSPECT
    assert node_after(flags="coverage_inspect") == (IDX["climb_stairs"], 0)
    assert node_after(has_target=True)[0] == IDX["coverage"]
    assert node_after(open_floors=(False, False))[0] == IDX["coverage"]
    assert node_after(open_floors=(True, False))[0] == IDX["coverage"]  # only this floor is open
    assert node_after(status=REJECTED)[0] == IDX["coverage"]
    assert node_after(flags="coverage") == (IDX["climb_stairs"], 0)
    assert node_after(traverse=False)[0] == IDX["coverage"]
    assert node_after(flags="coverage", traverse=False)[0] == IDX["coverage"]
    assert node_after(climbing=True)[0] == IDX["coverage"]


def test_every_method_takes_a_certain_staircase_once_its_floor_is_covered():
    """The coverage baseline too (its other floor is space to cover): coverage -> climb_stairs when the
    floor is covered and a staircase at floor level is certain; not before the floor is covered, and
    not with ``MethodFlags.traverse`` off."""
    # Evidence (benchmarks/RESULTS.md, "Session 21"): without it the coverage baseline spent half of
    # its map episodes' time on a covered first floor, its second floor never reached.
    cov_node = jnp.int32(IDX["coverage"])

    def node_after(flags, covered=True, traverse=True):
        ctx = context(_stair_slot(0), flags=flags, covered=covered)
        ctx = ctx._replace(extra=ctx.extra._replace(flags=ctx.extra.flags.replace(traverse=jnp.asarray(traverse))))
        node, target, _ = TRANSITION(cov_node, jnp.int32(-1), ctx)
        return int(node), int(target)

    for method in ("sb2g", "coverage", "coverage_inspect", "oracle"):
        assert bool(ep.method_flags(method).traverse), method
        assert node_after(method) == (IDX["climb_stairs"], 0), method
        assert node_after(method, covered=False)[0] == IDX["coverage"], method
        assert node_after(method, traverse=False)[0] == IDX["coverage"], method


def test_a_climb_that_waits_at_its_viewpoint_too_long_gives_the_staircase_up():
    # Evidence (benchmarks/RESULTS.md, "Issue 20 ... session 12 diagnosis"): one episode held a top
    # landing's viewpoint from 150 s to 600 s at a precision of 0.132 m against the 0.125 m needed.
    """The climb's memory counts decisions at the viewpoint without better precision; at
    ``stair_wait`` of them the staircase is given up (REJECTED), below it the climb goes on."""
    from sb2g_jax import behaviors as beh
    climb = jnp.int32(IDX["climb_stairs"])
    limit = beh.BehaviorParams().stair_wait

    def after(wait):
        mem = beh.StartFloor(floor=jnp.int32(0), best=jnp.float32(1.3), wait=jnp.int32(wait))
        ctx = context(_stair_slot(0), covered=True)._replace(memory={"climb_stairs": mem})
        node, _, objects = TRANSITION(climb, jnp.int32(0), ctx)
        return int(node), int(objects.status[0])

    assert after(int(limit) - 1) == (IDX["climb_stairs"], 0)
    assert after(int(limit)) == (IDX["coverage"], REJECTED)


def _random_contexts(rng, batch):
    """``batch`` contexts of four slots with classes, positions and precisions drawn from the cases the
    edges separate (confident of each class, ambiguous, vague, far), random flags of the view."""
    choices = np.array([[0.95, 0.0, 0.0, 0.05], [0.75, 0.0, 0.0, 0.25], [0.1, 0.0, 0.0, 0.9], [0.0, 0.95, 0.0, 0.05],
                        [0.0, 0.75, 0.0, 0.25], [0.0, 0.0, 0.97, 0.03], [0.0, 0.0, 0.75, 0.25], [0.25, 0.25, 0.25, 0.25]])
    o = bel.init_objects(4)
    n = 4
    probs = choices[rng.integers(0, len(choices), (batch, n))]
    mean = np.concatenate([rng.uniform(-4, 4, (batch, n, 2)), rng.choice([0.0, 0.5, 1.5], (batch, n, 1))], -1)
    std = rng.choice([0.1, 0.5, 2.0, 6.0], (batch, n))
    batched = jax.tree.map(lambda x: jnp.broadcast_to(x, (batch,) + x.shape), o)
    objs = batched.replace(active=jnp.asarray(rng.random((batch, n)) < 0.8), mean=jnp.asarray(mean, jnp.float32),
                           cov=jnp.asarray(std[..., None, None] ** 2 * np.eye(3), jnp.float32),
                           class_probs=jnp.asarray(probs, jnp.float32),
                           status=jnp.asarray(rng.choice([0, 0, 0, INSPECTED, REJECTED], (batch, n)), jnp.int32))
    base = context(one_slot(0.5))
    v = jax.tree.map(lambda x: jnp.broadcast_to(x, (batch,) + jnp.shape(x)), base.extra)
    v = v._replace(climbing=jnp.asarray(rng.random(batch) < 0.2), goal_reachable=jnp.asarray(rng.random(batch) < 0.8))
    ctx = jax.tree.map(lambda x: jnp.broadcast_to(x, (batch,) + jnp.shape(x)), base._replace(objects=None, extra=None))
    return ctx._replace(objects=objs, extra=v, floor_covered=jnp.asarray(rng.random(batch) < 0.5),
                        behavior_done=jnp.asarray(rng.random(batch) < 0.2))


def test_batched_transition_is_the_first_firing_out_edge_of_each_robots_node():
    """Under ``vmap`` every robot takes the first firing out-edge of its own node, with that edge's target
    and effect (a reference that evaluates one node's out-edges in order for one robot). The rule a
    vmapped ``lax.switch`` broke on an H100 inside the whole decision program (jax 0.11.2: edges out
    of the last node after its first kept the old target; benchmarks/RESULTS.md, session 21)."""
    rng = np.random.default_rng(5)
    batch = 96
    ctx = _random_contexts(rng, batch)
    node = jnp.asarray(rng.integers(0, len(GRAPH.behaviors), batch), jnp.int32)
    target = jnp.asarray(rng.integers(-1, 4, batch), jnp.int32)
    got = jax.jit(jax.vmap(lambda n, t, c: gr.transition(GRAPH, n, t, c)))(node, target, ctx)

    def reference(name, target, c):
        for e in GRAPH.out_edges(name):
            res = e.condition(c, target)
            if bool(res.fire):
                objs = c.objects if e.effect is None else e.effect(c.objects, target, res.target)
                return GRAPH.index(e.dest), int(res.target), np.asarray(objs.status)
        return GRAPH.index(name), int(target), np.asarray(c.objects.status)

    fired = 0
    for i in range(batch):
        c = jax.tree.map(lambda x: x[i], ctx)
        want = reference(GRAPH.names[int(node[i])], target[i], c)
        assert (int(got[0][i]), int(got[1][i])) == want[:2], (i, GRAPH.names[int(node[i])])
        np.testing.assert_array_equal(np.asarray(got[2].status[i]), want[2])
        fired += want[:2] != (int(node[i]), int(target[i]))
    # Not vacuous: most robots change node or target, from every node.
    assert fired > batch // 2
    assert set(np.asarray(node).tolist()) == set(range(len(GRAPH.behaviors)))
