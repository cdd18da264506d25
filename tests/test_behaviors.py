"""The behaviours alone: stair climbing (approach, the precision band, viewpoints the robot does
not fit) and inspection (no stand-off, turning to the object), each policy called on a hand-built
context."""

import jax
import jax.numpy as jnp
import numpy as np

from sb2g_jax import behaviors as beh
from sb2g_jax import belief as bel
from sb2g_jax import episode as ep
from sb2g_jax import graph as gr

from agent_views import TH, H, W, context, one_slot, view  # tests/ is on sys.path (rootdir conftest)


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
                          extra=view()._replace(flags=ep.method_flags("sb2g")))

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


def test_inspection_without_a_stand_off_heads_for_the_nearest_passable_cell():
    """A target believed off the map (no stand-off cell fits) still gives a goal: the passable cell nearest to it."""
    policy = jax.jit(beh.inspection(0).policy)
    o = one_slot(0.95, std=0.3, mean=(0.1, -4.6, 1.0))  # below the grid's lower edge (y >= -4)
    o = o.replace(yaw=o.yaw.at[0].set(-jnp.pi / 2))  # facing off the map
    rows = jnp.arange(H)[:, None] * jnp.ones((1, W), bool)
    passable = rows >= 8  # only the upper half (y >= 0) is passable: no cell within 1.5 m of the target
    ctx = context(o, data=view(passable=passable))._replace(robot_pose=jnp.array([2.0, 3.0, 0.0, 0.0]))  # not next to it
    plan = policy(ctx, jnp.int32(0), jax.random.PRNGKey(0))
    goal = np.argwhere(np.asarray(plan.goal))
    assert int(plan.mode) == beh.NAVIGATE and goal.shape == (1, 2)
    assert tuple(goal[0]) == (8, 8)  # row 8 is y in [0, 0.5); column 8 is x in [0, 0.5), nearest to x = 0.1


def test_stair_climb_starts_within_the_precision_band_and_backs_off_outside_it():
    # Evidence (benchmarks/RESULTS.md, "Incidents behind the closed loop's rules"): without the band robots
    # shuttled between viewpoint and approach (stalls of 300 s) or held the bottom pose for up to 360 s.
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
                         extra=view()._replace(flags=ep.method_flags("sb2g")))
        return int(policy(ctx, jnp.int32(0), jax.random.PRNGKey(0)).mode)

    assert mode(0.5 * params.stair_pos_std) == beh.CLIMB
    assert mode(0.5 * (1.0 + params.stair_std_hysteresis) * params.stair_pos_std) == beh.CLIMB
    assert mode(1.2 * params.stair_std_hysteresis * params.stair_pos_std) == beh.NAVIGATE  # back to the viewpoint (1.5 m)


def test_inspection_turns_to_the_object_from_where_the_robot_stands():
    # Evidence (benchmarks/RESULTS.md, "Incidents behind the closed loop's rules"): facing the stand-off's
    # nominal yaw, robots stood 210 s in 2 of 20 episodes; one held off its goal cell by a wall pushed at it
    # facing away for 250 s.
    """The plan's final yaw is the bearing to the object from the robot's position, which is what
    at_standoff tests: in a cell next to the stand-off cell (accepted by at_standoff), the robot that
    turned to the plan's yaw is at its stand-off; with the stand-off's nominal yaw it faced past the
    object and stood there until the episode ended."""
    params = beh.BehaviorParams()
    policy = jax.jit(beh.inspection(0).policy)
    o = one_slot(0.95, std=0.1, mean=(2.0, 0.0, 1.0))
    o = o.replace(yaw=o.yaw.at[0].set(jnp.pi))  # on a wall facing -x: stand-off cell centre (0.75, -0.25)
    assert np.argwhere(np.asarray(policy(context(o), jnp.int32(0), jax.random.PRNGKey(0)).goal)).tolist() == [[7, 9]]
    robot = jnp.array([1.25, 0.25, 0.0, 0.0])  # the diagonal neighbour cell (row 8, column 10)
    ctx = context(o)._replace(robot_pose=robot)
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
    # Evidence (benchmarks/RESULTS.md, "Incidents behind the closed loop's rules"): with the staircase's own
    # cell as the fallback a robot stood on a top landing for the rest of its episode.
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
                     extra=view(passable=passable)._replace(flags=ep.method_flags("sb2g")))
    plan = policy(ctx, jnp.int32(0), jax.random.PRNGKey(0))
    assert int(plan.mode) == beh.NAVIGATE
    assert np.argwhere(np.asarray(plan.goal)).tolist() == [[8, 7]]
    open_plan = policy(ctx._replace(extra=view()._replace(flags=ep.method_flags("sb2g"))), jnp.int32(0), jax.random.PRNGKey(0))
    assert np.argwhere(np.asarray(open_plan.goal)).tolist() == [[8, 9]]  # the viewpoint itself when it fits


def test_a_precise_robot_beyond_a_fallback_viewpoint_walks_to_the_stair_bottom():
    # Evidence (benchmarks/RESULTS.md, session 16): on mit_building31 the oracle stood 560 s at a fallback
    # viewpoint 2.2 m from a staircase's bottom, its belief precise, holding there for good; sent on a
    # straight approach from there it pushed at the wall instead.
    """A viewpoint the body does not fit, its fallback cell beyond ``stair_view + 0.5`` of the bottom: with
    a precise belief the robot navigates (the map's path) to the bottom cell, and drives the final
    approach once near; an imprecise belief still sends it to the fallback viewpoint."""
    params = beh.BehaviorParams()
    policy = jax.jit(beh.stair_climbing(params).policy)
    o = bel.init_objects(4)
    bottom = jnp.array([2.0, 0.1, 0.0])
    obj = o.replace(active=o.active.at[0].set(True), mean=o.mean.at[0].set(bottom),
                    cov=o.cov.at[0].set(1e-4 * jnp.eye(3)), yaw=o.yaw.at[0].set(0.0), yaw_var=o.yaw_var.at[0].set(1e-6),
                    class_probs=o.class_probs.at[0].set(jnp.array([0.0, 0.0, 1.0, 0.0])))
    # The viewpoint (0.5, 0.1) is cell (8, 9); a wide block around it pushes the nearest passable cell away.
    passable = jnp.ones((H, W), bool).at[4:13, 6:12].set(False)
    extra = view(passable=passable)._replace(flags=ep.method_flags("sb2g"))
    vague_obj = obj.replace(cov=obj.cov.at[0].set(0.5 * jnp.eye(3)))

    def ctx(pose, objects=obj):
        return gr.Context(objects=objects, robot_pose=jnp.asarray(pose, jnp.float32), floor=jnp.int32(0),
                          floor_covered=jnp.asarray(True), behavior_done=jnp.asarray(False), thresholds=TH, extra=extra)

    key = jax.random.PRNGKey(0)
    fallback = policy(ctx([-3.0, 3.0, 0.0, 0.0], vague_obj), jnp.int32(0), key)
    assert int(fallback.mode) == beh.NAVIGATE
    centre = np.asarray(beh.mask_centre(extra.grid, fallback.goal))
    assert np.linalg.norm(centre - np.asarray(bottom[:2])) > params.stair_view + 0.5  # the case of the incident
    at_view = policy(ctx([centre[0], centre[1], 0.0, 0.0]), jnp.int32(0), key)
    assert int(at_view.mode) == beh.NAVIGATE
    # The goal is the bottom's own cell, not the viewpoint.
    np.testing.assert_array_equal(np.asarray(at_view.goal), np.asarray(beh._stair_goal(extra.grid, bottom)))
    near = policy(ctx([2.0 - params.stair_view, 0.1, 0.0, 0.0]), jnp.int32(0), key)
    assert int(near.mode) == beh.APPROACH
    np.testing.assert_allclose(np.asarray(near.point), np.asarray(bottom[:2]))
    hold = policy(ctx([centre[0], centre[1], 0.0, 0.0], vague_obj), jnp.int32(0), key)
    np.testing.assert_allclose(np.asarray(hold.point), centre, atol=1e-5)  # imprecise: hold at the viewpoint


def test_the_stair_wait_counts_decisions_at_the_viewpoint_without_better_precision():
    """``stair_climbing``'s memory: a decision holding at the viewpoint (APPROACH, belief not
    precise) adds one to ``wait`` unless the precision improved by 2 %, which restarts it; the final
    approach, a navigation, another node's decision or a climb leave it as it is."""
    params = beh.BehaviorParams()
    b = beh.stair_climbing(params)
    o = bel.init_objects(4)

    def ctx(std_xy, climbing=False):
        obj = o.replace(active=o.active.at[0].set(True), mean=o.mean.at[0].set(jnp.array([2.0, 0.0, 0.0])),
                        cov=o.cov.at[0].set(std_xy ** 2 * jnp.eye(3)), yaw=o.yaw.at[0].set(0.0),
                        yaw_var=o.yaw_var.at[0].set(1e-4),
                        class_probs=o.class_probs.at[0].set(jnp.array([0.0, 0.0, 1.0, 0.0])))
        return gr.Context(objects=obj, robot_pose=jnp.array([2.0 - params.stair_view, 0.0, 0.0, 0.0]),
                          floor=jnp.int32(0), floor_covered=jnp.asarray(True), behavior_done=jnp.asarray(False),
                          thresholds=TH, extra=view(climbing=jnp.asarray(climbing)))

    def outcome(mode):
        plan = beh.plan_of((H, W), mode, point=jnp.zeros(2))
        z2 = jnp.zeros(2, jnp.int32)
        return beh.Outcome(plan=plan, field=jnp.zeros((H, W)), goal_xy=jnp.zeros(2), cell=z2, end_cell=z2,
                           start_pose=jnp.zeros(4), end_pose=jnp.zeros(4), on_floor=jnp.asarray(True), dt=1.0)

    update = jax.jit(b.memory.update)
    state = b.memory.enter(b.memory.init(None), ctx(0.2))
    loose = 1.3 * params.stair_pos_std
    state = update(state, ctx(loose), jnp.int32(0), outcome(beh.APPROACH), jnp.asarray(True))
    assert int(state.wait) == 0 and np.isclose(float(state.best), 1.3, rtol=1e-4)  # first: an improvement on inf
    for k in range(1, 4):
        state = update(state, ctx(0.99 * loose), jnp.int32(0), outcome(beh.APPROACH), jnp.asarray(True))
        assert int(state.wait) == k  # 1 % better is no improvement
    for unchanged in ((ctx(loose), beh.NAVIGATE, True), (ctx(loose), beh.APPROACH, False),
                      (ctx(loose, climbing=True), beh.APPROACH, True), (ctx(0.5 * params.stair_pos_std), beh.APPROACH, True)):
        c, mode, active = unchanged
        assert int(update(state, c, jnp.int32(0), outcome(mode), jnp.asarray(active)).wait) == 3
    state = update(state, ctx(0.9 * loose), jnp.int32(0), outcome(beh.APPROACH), jnp.asarray(True))
    assert int(state.wait) == 0


def test_a_stand_off_the_robot_can_walk_to_comes_first():
    # Evidence (benchmarks/RESULTS.md, "Issue 20 ... session 13"): the oracle gave real extinguishers
    # up in one decision when their nominal stand-off lay in a pocket no path reached.
    """With the view's distance field from the robot, the stand-off is chosen among the cells it
    reaches (the nominal cell in front of the object otherwise); without a reachable one, the
    unrestricted choice stays (a target whose ring lies in unexplored space)."""
    policy = jax.jit(beh.inspection(0).policy)
    o = one_slot(0.95, std=0.1, mean=(2.0, 0.0, 1.0))
    o = o.replace(yaw=o.yaw.at[0].set(jnp.pi))  # facing -x: the nominal stand-off cell is (7, 9)
    robot = jnp.array([-3.0, -3.0, 0.0, 0.0])

    def goal(from_robot):
        ctx = context(o, data=view(from_robot=from_robot))._replace(robot_pose=robot)
        return np.argwhere(np.asarray(policy(ctx, jnp.int32(0), jax.random.PRNGKey(0)).goal)).tolist()

    assert goal(None) == [[7, 9]]
    everywhere = jnp.ones((H, W))
    assert goal(everywhere) == [[7, 9]]
    pocket = everywhere.at[5:10, 7:11].set(jnp.inf)  # the cells in front of the object: no path
    cells = goal(pocket)
    assert cells and all(np.isfinite(np.asarray(pocket)[r, c]) for r, c in cells)
    assert goal(jnp.full((H, W), jnp.inf)) == [[7, 9]]  # nothing reachable: as without the field
