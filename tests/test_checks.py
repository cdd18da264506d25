"""Input checks at the public entry points (sb2g_jax.checks): static structure raises a ValueError naming
the argument, concrete parameters are validated, and traced bad values cannot pass for good results
(a NaN belief is never "optimal" with a finite value; an out-of-range label is NaN, not a clamped class).

The planner runs at a tiny size (horizon 2, 3 primitives, 4 samples): its one compile takes seconds.
"""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from sb2g_jax import PlannerConfig, SensorParams, belief, bnb, entropy, episode, world
from sb2g_jax.grid import empty_grid

PARAMS = SensorParams.default()
CONFIG = PlannerConfig(horizon=2, num_primitives=3, num_samples=4, node_budget=16, expansion_batch=4,
                       frontier_capacity=64, beam_width=2)
GRID = empty_grid(20, 20, resolution=0.5, origin=(-5.0, -5.0))
MEAN, COV = jnp.array([2.0, 1.0, 0.5]), 0.5 * jnp.eye(3)
PROBS, POSE, KEY = jnp.array([0.6, 0.1, 0.1, 0.2]), jnp.zeros(4), jax.random.PRNGKey(0)


def _search(**changes):
    args = dict(mean=MEAN, cov=COV, class_probs=PROBS, robot_pose=POSE, grid=GRID, params=PARAMS, config=CONFIG,
                key=KEY)
    args.update(changes)
    return bnb.search(**args)


@pytest.mark.parametrize("fn", [bnb.search, bnb.exhaustive])
@pytest.mark.parametrize("change,needle", [
    ({"config": dataclasses.replace(CONFIG, horizon=0)}, "PlannerConfig.horizon"),
    ({"config": dataclasses.replace(CONFIG, horizon=-2)}, "PlannerConfig.horizon"),
    ({"config": dataclasses.replace(CONFIG, num_samples=0)}, "PlannerConfig.num_samples"),
    ({"cov": jnp.eye(2)}, "cov must have shape (3, 3)"),
    ({"mean": jnp.zeros((4, 3))}, "mean must have shape (3,)"),
    ({"class_probs": jnp.ones(3) / 3}, "class_probs must have shape (4,)"),
    ({"robot_pose": jnp.zeros(3)}, "robot_pose must have shape (4,)"),
    ({"params": PARAMS.replace(sigma_pd=jnp.float32(-0.1))}, "SensorParams.sigma_pd"),
    ({"params": PARAMS.replace(score_sigma=jnp.float32(-1.0))}, "SensorParams.score_sigma"),
])
def test_planner_refuses_bad_structure(fn, change, needle):
    args = dict(mean=MEAN, cov=COV, class_probs=PROBS, robot_pose=POSE, grid=GRID, params=PARAMS, config=CONFIG,
                key=KEY)
    args.update(change)
    with pytest.raises(ValueError, match=needle.replace("(", r"\(").replace(")", r"\)")) as exc:
        fn(**args)
    assert fn.__name__ in str(exc.value)


def test_structure_is_checked_under_jit_too():
    bad = jax.jit(lambda c: bnb.search(MEAN, c, PROBS, POSE, GRID, PARAMS, CONFIG, KEY))
    with pytest.raises(ValueError, match="cov"):
        bad(jnp.eye(2))


def test_nan_belief_is_never_optimal_with_a_finite_value():
    run = jax.jit(lambda m, c, p: bnb.search(m, c, p, POSE, GRID, PARAMS, CONFIG, KEY))
    good = run(MEAN, COV, PROBS)
    assert bool(good.optimal) and np.isfinite(float(good.value))  # the same call on a sane belief
    for m, c, p in [(MEAN.at[0].set(jnp.nan), COV, PROBS), (MEAN, COV.at[1, 1].set(jnp.nan), PROBS),
                    (MEAN, COV, PROBS.at[2].set(jnp.nan)), (MEAN, COV.at[0, 0].set(jnp.inf), PROBS)]:
        r = run(m, c, p)
        assert not bool(r.optimal), r
        assert np.isnan(float(r.value)) and np.isnan(float(r.lower_bound)), r


def test_expected_entropy_checks():
    poses = jnp.zeros((5, 2, 4))
    with pytest.raises(ValueError, match="num_samples"):
        entropy.expected_entropy(MEAN, COV, PROBS, poses, PARAMS, KEY, 0)
    with pytest.raises(ValueError, match=r"poses must have shape \(n, n, 4\)"):
        entropy.expected_entropy(MEAN, COV, PROBS, jnp.zeros((5, 4)), PARAMS, KEY, 4)
    with pytest.raises(ValueError, match="w_pose"):
        entropy.expected_entropy(MEAN, COV, PROBS, poses, PARAMS, KEY, 4, w_pose=-1.0)
    with pytest.raises(ValueError, match="SensorParams.sigma_pb"):
        entropy.expected_entropy(MEAN, COV, PROBS, poses, PARAMS.replace(sigma_pb=jnp.float32(-1)), KEY, 4)
    assert entropy.expected_entropy(MEAN, COV, PROBS, poses, PARAMS, KEY, 4).shape == (5,)


def test_detection_update_label_range():
    z = jnp.array([2.1, 1.0, 0.5])
    with pytest.raises(ValueError, match=r"z_label must be a class in \[0, 4\), got 7"):
        belief.detection_update(MEAN, COV, PROBS, POSE, z, 7, 0.8, PARAMS)
    with pytest.raises(ValueError, match="SensorParams.score_sigma"):
        belief.detection_update(MEAN, COV, PROBS, POSE, z, 0, 0.8, PARAMS.replace(score_sigma=jnp.float32(-1)))
    traced = jax.jit(lambda label: belief.detection_update(MEAN, COV, PROBS, POSE, z, label, 0.8, PARAMS))
    for out in traced(jnp.int32(7)):  # traced: NaN, not the clamped class 3
        assert np.all(np.isnan(np.asarray(out)))
    for out in traced(jnp.int32(3)):
        assert np.all(np.isfinite(np.asarray(out)))


def test_belief_update_label_range():
    b = belief.init_belief(4, POSE)
    det = belief.empty_detections(2)
    det = det.replace(pos=det.pos.at[0].set(jnp.array([2.0, 0.0, 0.5])), label=det.label.at[0].set(9),
                      mask=det.mask.at[0].set(True), score=det.score.at[0].set(0.8))
    with pytest.raises(ValueError, match="Detections.label"):
        belief.update(b, det, PARAMS)
    belief.update(b, det.replace(label=det.label.at[1].set(9).at[0].set(0)), PARAMS)  # padding may hold anything
    post = jax.jit(lambda d: belief.update(b, d, PARAMS))(det)
    assert bool(post.objects.active[0]) and np.all(np.isnan(np.asarray(post.objects.class_probs[0])))
    ok = jax.jit(lambda d: belief.update(b, d, PARAMS))(det.replace(label=det.label.at[0].set(0)))
    assert np.allclose(np.asarray(ok.objects.class_probs[0]).sum(), 1.0)


def test_miss_update_shapes():
    with pytest.raises(ValueError, match="class_probs"):
        belief.miss_update(MEAN, jnp.ones(3) / 3, POSE, PARAMS)


def test_run_episode_checks():
    w = world.office(jax.random.PRNGKey(0))
    flags = episode.method_flags("sb2g")
    with pytest.raises(ValueError, match="EpisodeConfig.num_slots"):
        episode.run_episode(w, KEY, flags, config=episode.EpisodeConfig(num_slots=0))
    stacked = world.stack_worlds([w, w])
    with pytest.raises(ValueError, match=r"one World with occupancy \[F, H, W\]"):
        episode.run_episode(stacked, KEY, flags)
    with pytest.raises(TypeError, match="MethodFlags"):
        episode.run_episode(w, KEY, "sb2g")
    with pytest.raises(ValueError, match="SensorParams.p0"):
        episode.run_episode(w, KEY, flags, params=PARAMS.replace(p0=jnp.array([0.9, 1.5, 0.9, 0.4])))
