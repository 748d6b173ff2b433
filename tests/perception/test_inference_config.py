"""Per-frame inference wrapper: outputs, caching, input validation; config loading errors."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest
import torch

from perception.config import (ConfigError, PerceptionConfig, apply_overrides, baseline_config, config_from_dict,
                               load_config)
from perception.geometry import make_camera_rig
from perception.inference import Detections, FlowADPerception
from perception.model import FlowADModel

CONFIGS = Path(__file__).resolve().parents[2] / "configs" / "perception"


@pytest.fixture(scope="module")
def perception():
    cfg = PerceptionConfig()
    cfg = cfg.replace(model=dataclasses.replace(cfg.model, num_queries=12, anchor_grid=(4, 3)))
    torch.manual_seed(0)
    return FlowADPerception(FlowADModel(cfg), score_threshold=0.0)


def _inputs(i: int = 0):
    intr, extr = make_camera_rig()
    rng = np.random.default_rng(i)
    img = rng.integers(0, 256, (6, 64, 128, 3), dtype=np.uint8)
    hist = [(1000.0 + 2.0 * k, 5.0, 0.0) for k in range(i, i + 3)]
    return img, intr.numpy(), extr.numpy(), hist, 0.1 * i


def test_step_outputs_and_history_cache(perception):
    perception.reset()
    for i in range(4):
        det = perception.step(*_inputs(i))
        assert isinstance(det, Detections)
        D = len(det)
        assert det.boxes.shape == (D, 10) and det.trajectories.shape == (D, 6, 30, 2)
        assert det.mode_probs.shape == (D, 6) and np.allclose(det.mode_probs.sum(-1), 1, atol=1e-5)
        assert np.isfinite(det.boxes).all() and (np.diff(det.boxes[:, 9]) <= 0).all()
        # The first frame's history is that frame repeated: no motion, so no measured velocity.
        assert det.history_frames == min(i + 1, perception.config.model.num_frames)
        assert det.velocities_measured == (i > 0)
    assert len(perception.state.frames) == perception.config.model.num_frames
    perception.reset()
    assert perception.state.frames == []


def test_step_is_deterministic_after_reset(perception):
    perception.reset()
    a = [perception.step(*_inputs(i)).boxes for i in range(3)]
    perception.reset()
    b = [perception.step(*_inputs(i)).boxes for i in range(3)]
    for x, y in zip(a, b):
        np.testing.assert_allclose(x, y, rtol=1e-5, atol=1e-5)


def test_scene_features_are_optional_and_change_no_detection():
    """Detection-only callers (the `full` stack, the benchmarks) skip the learned planner's scene
    features; the detections are the same either way."""
    cfg = PerceptionConfig()
    cfg = cfg.replace(model=dataclasses.replace(cfg.model, num_queries=12, anchor_grid=(4, 3)))
    torch.manual_seed(0)
    model = FlowADModel(cfg)
    with_feats = FlowADPerception(model, score_threshold=0.0)
    without = FlowADPerception(model, score_threshold=0.0, scene_features=False)
    for i in range(3):
        a, b = with_feats.step(*_inputs(i)), without.step(*_inputs(i))
        np.testing.assert_array_equal(a.boxes, b.boxes)
        np.testing.assert_array_equal(a.trajectories, b.trajectories)
        assert {"regions", "region_flow", "agent_queries"} <= set(with_feats.last_scene_features)
        assert without.last_scene_features is None


@pytest.mark.parametrize("mutate, match", [
    (lambda a: (a[0][:, :32], *a[1:]), "images must have shape"),
    (lambda a: (a[0].astype(np.float32), *a[1:]), "images must be uint8"),
    (lambda a: (a[0], a[1] * np.nan, *a[2:]), "intrinsics contains NaN"),
    (lambda a: (a[0], None, *a[2:]), "intrinsics is missing"),
    (lambda a: (a[0], np.zeros((6, 3, 3)), *a[2:]), "zero focal length"),
    (lambda a: (a[0], a[1], None, *a[3:]), "extrinsics is missing"),
    (lambda a: (a[0], a[1], np.zeros((6, 4, 4)), *a[3:]), "singular rotation"),
    (lambda a: (*a[:3], a[3][:2], a[4]), "ego_poses_history must be"),
    (lambda a: (*a[:3], [(0.0, np.nan, 0.0)] * 3, a[4]), "ego_poses_history contains NaN"),
    (lambda a: (*a[:4], float("nan")), "timestamp must be a finite"),
])
def test_bad_inputs_raise_value_error_naming_the_problem(perception, mutate, match):
    perception.reset()
    with pytest.raises(ValueError, match=match):
        perception.step(*mutate(_inputs(0)))


def test_nan_image_free_float_images_and_time_going_backwards(perception):
    perception.reset()
    perception.step(*_inputs(1))
    with pytest.raises(ValueError, match="not after the previous"):
        perception.step(*_inputs(0))


def test_wrapper_rejects_mismatched_config():
    model = FlowADModel(baseline_config())
    with pytest.raises(ValueError, match="does not match"):
        FlowADPerception(model, PerceptionConfig())


def test_shipped_tomls_match_defaults():
    # Except the dense head's weight: its dataclass default stays 0 (off), the value a config
    # written before it existed was trained with, so old runs are neither rebuilt with a head
    # they lack nor reused as runs of today's recipe (perception.ablation compares configs).
    dense = lambda cfg: cfg.replace(loss=dataclasses.replace(cfg.loss, dense_weight=1.0))
    assert load_config(CONFIGS / "flowad.toml") == dense(PerceptionConfig())
    assert load_config(CONFIGS / "baseline.toml") == dense(baseline_config())
    assert load_config(CONFIGS / "flowad_lite.toml").flow.multi_level is False


def test_unknown_keys_and_bad_values_are_named(tmp_path):
    with pytest.raises(ConfigError, match=r"flow\.spatal: unknown key"):
        config_from_dict({"flow": {"spatal": True}})
    with pytest.raises(ConfigError, match=r"modle: unknown section"):
        config_from_dict({"modle": {}})
    with pytest.raises(ConfigError, match=r"flow\.size_power"):
        config_from_dict({"flow": {"size_power": 4}})
    with pytest.raises(ConfigError, match=r"model\.embed_dim: expected an integer"):
        config_from_dict({"model": {"embed_dim": "big"}})
    with pytest.raises(ConfigError, match=r"flow\.spatial: expected true/false"):
        config_from_dict({"flow": {"spatial": 1}})
    with pytest.raises(ConfigError, match=r"flow\.unit_sizes"):
        config_from_dict({"flow": {"unit_sizes": [8, 4, 2, 2]}})
    with pytest.raises(ConfigError, match=r"model\.frame_fusion: must be one of sum, concat"):
        config_from_dict({"model": {"frame_fusion": "mean"}})
    p = tmp_path / "x.toml"
    p.write_text("[train]\nbatchsize = 3\n")
    with pytest.raises(ConfigError, match=r"train\.batchsize"):
        load_config(p)
    with pytest.raises(ConfigError, match="not found"):
        load_config(tmp_path / "missing.toml")
    cfg = apply_overrides(PerceptionConfig(), ["flow.spatial=false", "train.lr=0.01"])
    assert cfg.flow.spatial is False and cfg.train.lr == 0.01
    with pytest.raises(ConfigError, match=r"flow\.nope"):
        apply_overrides(PerceptionConfig(), ["flow.nope=1"])
