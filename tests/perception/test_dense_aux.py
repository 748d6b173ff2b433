"""The training-only dense head (loss.dense_weight): CenterNet targets from projected box
centres, its loss, and that it changes nothing at inference or for configs without it."""

from __future__ import annotations

import dataclasses
import math

import pytest
import torch

from perception.config import ConfigError, PerceptionConfig, apply_overrides
from perception.geometry import make_camera_rig
from perception.heads import dense_loss, dense_targets
from perception.model import FlowADModel


def _targets(boxes, mask, hw=(16, 32)):
    intr, extr = make_camera_rig()  # 60 deg cameras, f = 110.85 px, camera 0 looks along +x
    return dense_targets(boxes[None], mask[None], intr[None], extr[None], feat_hw=hw, image_size=(64, 128))


def test_dense_targets_put_a_peak_at_the_projected_centre_with_its_depth():
    # A car 20 m ahead, 1.5 m up (the camera's height): image centre of camera 0, pixel (64, 32),
    # so cell (8, 16) at stride 4. A second car 30 m ahead and 5 m right: u = 64 + f 5 / 30.
    boxes = torch.tensor([[20.0, 0.0, 1.5, 5.0, 2.0, 1.5, 0, 0, 0, 0],
                          [30.0, 5.0, 1.5, 5.0, 2.0, 1.5, 0, 0, 0, 0],
                          [10.0, 0.0, 1.5, 5.0, 2.0, 1.5, 0, 0, 0, 0]])
    mask = torch.tensor([True, True, False])  # the third is padding
    heat, peak, depth = _targets(boxes, mask)
    assert heat.shape == peak.shape == depth.shape == (1, 6, 16, 32)
    assert int(peak.sum()) == 2
    assert peak[0, 0, 8, 16] and depth[0, 0, 8, 16] == pytest.approx(20.0)
    f = 64 / math.tan(math.radians(30))
    u2 = 64 + f * 5 / 30
    assert peak[0, 0, 8, int(u2 // 4)] and depth[0, 0, 8, int(u2 // 4)] == pytest.approx(30.0)
    assert heat[peak].eq(1).all() and ((heat > 0) & (heat < 1)).any()  # Gaussians around the peaks
    # The masked car at 10 m leaves nothing, not even its Gaussian: heat one cell left of the
    # first peak comes from the first car only (sigma from its 20 m distance).
    sigma = max(0.5, f * 3.5 / 20 / 4 / 6)
    assert heat[0, 0, 8, 15] == pytest.approx(math.exp(-1 / (2 * sigma**2)), rel=1e-5)
    assert heat[0, 1:].eq(0).all()  # no centre projects into the other cameras


def test_dense_targets_ignore_cars_behind_a_camera_and_outside_every_image():
    boxes = torch.tensor([[0.0, 0.0, 1.5, 5.0, 2.0, 1.5, 0, 0, 0, 0],     # at the camera centre
                          [5.0, 0.0, 40.0, 5.0, 2.0, 1.5, 0, 0, 0, 0]])   # far above every image
    heat, peak, _ = _targets(boxes, torch.tensor([True, True]))
    assert not peak.any() and heat.eq(0).all()
    heat, peak, _ = _targets(boxes[:0], torch.zeros(0, dtype=torch.bool))
    assert not peak.any() and heat.shape == (1, 6, 16, 32)


def test_dense_loss_rewards_the_right_heatmap_and_depth():
    boxes = torch.tensor([[20.0, 0.0, 1.5, 5.0, 2.0, 1.5, 0, 0, 0, 0]])
    heat, peak, depth = _targets(boxes, torch.tensor([True]))
    prior = torch.zeros(1, 6, 2, 16, 32)
    prior[:, :, 0] = -2.0
    good = prior.clone()
    good[:, :, 0] = torch.where(peak, 6.0, -6.0)
    good[:, :, 1] = torch.where(peak, depth.clamp_min(1e-3).log(), 0.0)
    h_prior, d_prior = dense_loss(prior, heat, peak, depth)
    h_good, d_good = dense_loss(good, heat, peak, depth)
    assert h_good < 0.05 * h_prior
    assert d_good == pytest.approx(0.0, abs=1e-6) and d_prior == pytest.approx(math.log(20.0), rel=1e-5)


def test_dense_head_trains_only_and_is_absent_when_off(small_config, batch):
    off = FlowADModel(small_config)
    assert off.dense_head is None and not any(k.startswith("dense_head") for k in off.state_dict())
    cfg = apply_overrides(small_config, ["loss.dense_weight=1.0"])
    model = FlowADModel(cfg)
    model.train()
    out = model(batch)
    assert set(out["dense"]) == set(cfg.loss.dense_levels)
    losses = model.loss(out, batch)
    assert losses["dense_heat"] > 0 and torch.isfinite(losses["dense_depth"])
    losses["total"].backward()
    assert model.backbone.stem[0].weight.grad.abs().sum() > 0
    # The same weights without the head give the same detections: it only adds a loss.
    off.load_state_dict({k: v for k, v in model.state_dict().items() if not k.startswith("dense_head")})
    model.eval()
    off.eval()
    with torch.no_grad():
        a, b = model(batch), off(batch)
    assert "dense" not in a
    torch.testing.assert_close(a["boxes"], b["boxes"])
    torch.testing.assert_close(a["logits"], b["logits"])


@pytest.mark.parametrize("override", ["loss.dense_weight=-1.0", "loss.dense_levels=[4]", "loss.dense_levels=[1, 1]",
                                      "loss.dense_weight=nan", "loss.dense_depth_weight=-0.5"])
def test_dense_settings_reject_bad_values(override):
    with pytest.raises(ConfigError, match="loss.dense"):
        apply_overrides(PerceptionConfig(), [override])
