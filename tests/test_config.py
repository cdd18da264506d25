"""Validation of SensorParams and TransitionThresholds: every bad value names its field."""

import dataclasses

import jax.numpy as jnp
import numpy as np
import pytest

from sb2g_jax import SensorParams, TransitionThresholds


def test_default_is_valid_and_matches_design():
    p = SensorParams.default().validate()
    np.testing.assert_allclose(p.p0, [0.90, 0.95, 0.90, 0.40])
    np.testing.assert_allclose(np.asarray(p.confusion).sum(-1), 1.0, atol=1e-6)
    assert p.num_classes == 4 and p.num_cameras == 3
    TransitionThresholds.default().validate()


@pytest.mark.parametrize("field,value,match", [
    ("p0", [0.9, 1.2, 0.9, 0.4], "p0"),
    ("p0", [0.9, -0.1, 0.9, 0.4], "p0"),
    ("score_p", [0.9, 0.9, 0.9, 1.5], "score_p"),
    ("v0", [4.0, 0.0, 4.0, 3.0], "v0"),
    ("score_v", [4.0, 6.0, -1.0, 3.0], "score_v"),
    ("score_sigma", 0.0, "score_sigma"),
    ("max_range", -1.0, "max_range"),
    ("cam_half_fov", [0.5, 0.0, 0.5], "cam_half_fov"),
    ("cam_half_fov", [0.5, 4.0, 0.5], "cam_half_fov"),
    ("sigma_pd", -0.01, "sigma_pd"),
    ("gamma", [1.0, -2.0, 1.5, 1.0], "gamma"),
    ("m0", [2.0, 3.0, -2.5, 2.0], "m0"),
    ("p0", [0.9, 0.9, 0.9], "p0"),
    ("gamma", [1.0, 2.0], "gamma"),
    ("cam_yaw", [0.0, 1.0], "cam_half_fov"),
    ("max_range", [1.0, 2.0], "max_range"),
    ("sigma_pb", float("nan"), "sigma_pb"),
    ("sigma_pl", 0.0, "sigma_pl"),
])
def test_bad_values_name_the_field(field, value, match):
    bad = SensorParams.default().replace(**{field: jnp.asarray(value, dtype=jnp.float32)})
    with pytest.raises(ValueError, match=match):
        bad.validate()


def test_confusion_rows_must_sum_to_one():
    conf = np.asarray(SensorParams.default().confusion).copy()
    conf[2, 0] += 0.1
    with pytest.raises(ValueError, match="confusion rows must sum to 1"):
        SensorParams.default().replace(confusion=jnp.asarray(conf)).validate()
    with pytest.raises(ValueError, match="confusion"):
        SensorParams.default().replace(confusion=jnp.eye(3)).validate()


def test_non_numeric_field_is_a_type_error():
    with pytest.raises(TypeError, match="max_range"):
        SensorParams.default().replace(max_range="far").validate()


def test_thresholds_validation():
    t = TransitionThresholds.default()
    with pytest.raises(ValueError, match="behavior_prob"):
        t.replace(behavior_prob=jnp.asarray(1.5)).validate()
    with pytest.raises(ValueError, match="behavior_dist"):
        t.replace(behavior_dist=jnp.asarray(0.0)).validate()
    with pytest.raises(ValueError, match="reject_prob"):
        t.replace(reject_prob=jnp.asarray(0.8)).validate()


def test_batched_params_validate():
    import jax
    p = SensorParams.default()
    batch = jax.tree.map(lambda x: jnp.stack([x, x]), p)
    batch.validate()


def test_the_loop_planner_is_table_ones_capped_on_an_accelerator_and_the_cpu_setting_on_a_cpu(monkeypatch):
    import jax

    from sb2g_jax import episode as ep
    from sb2g_jax.config import PlannerConfig

    assert ep.loop_planner("gpu") == ep.ACCELERATOR_LOOP_PLANNER and ep.loop_planner("tpu") == ep.ACCELERATOR_LOOP_PLANNER
    # Table I's planner with the iteration cap: only max_iterations differs from PlannerConfig()
    assert ep.ACCELERATOR_LOOP_PLANNER == dataclasses.replace(PlannerConfig(), max_iterations=32)
    assert ep.loop_planner("cpu") == ep.CPU_LOOP_PLANNER
    assert (ep.CPU_LOOP_PLANNER.horizon, ep.CPU_LOOP_PLANNER.num_primitives, ep.CPU_LOOP_PLANNER.num_samples) == (4, 12, 16)
    monkeypatch.setattr(jax, "default_backend", lambda: "gpu")
    assert ep.EpisodeConfig().planner == ep.ACCELERATOR_LOOP_PLANNER
    assert ep.EpisodeConfig(planner=ep.CPU_LOOP_PLANNER).planner == ep.CPU_LOOP_PLANNER  # a given planner stays
    monkeypatch.setattr(jax, "default_backend", lambda: "cpu")
    assert ep.EpisodeConfig().planner == ep.CPU_LOOP_PLANNER
    assert ep.EpisodeConfig().validate() == ep.EpisodeConfig()  # hashable and equal: one compiled program
