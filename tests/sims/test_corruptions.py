"""Tests for the seeded sensor corruptions (sims.corruptions)."""

from __future__ import annotations

import numpy as np
import pytest

from sims.camera import CameraRigConfig, SensorFrame, rig_calibration
from sims.corruptions import (
    CorruptionConfig,
    CorruptionState,
    corrupt_ego_poses,
    corrupt_frame,
    gaussian_blur,
)
from sims.types import EgoPose


def make_frame(t: float, value: int | None = None) -> SensorFrame:
    cfg = CameraRigConfig()
    k, e = rig_calibration(cfg)
    rng = np.random.default_rng(int(t * 10))
    images = rng.integers(0, 256, size=(6, cfg.height_px, cfg.width_px, 3), dtype=np.uint8)
    if value is not None:
        images[:] = value
    return SensorFrame(images=images, intrinsics=k, extrinsics=e, timestamp_s=t)


def run(config: CorruptionConfig, n: int = 6) -> list[SensorFrame]:
    state, out = CorruptionState(), []
    for i in range(n):
        f, state = corrupt_frame(make_frame(0.1 * i, value=10 * i), state, config)
        out.append(f)
    return out


def test_off_by_default_is_identity() -> None:
    config = CorruptionConfig()
    assert not config.enabled
    frame = make_frame(0.0)
    out, state = corrupt_frame(frame, CorruptionState(), config)
    assert out is frame
    assert state.frame_index == 1 and state.buffer == ()
    poses = (EgoPose(0.0, 1.0, 2.0, 0.1, 5.0), EgoPose(0.1, 1.5, 2.0, 0.1, 5.0))
    assert corrupt_ego_poses(poses, 0, config) == poses


@pytest.mark.parametrize(
    "config",
    [
        CorruptionConfig(noise_std=8.0),
        CorruptionConfig(calibration_error=0.05),
        CorruptionConfig(timestamp_drift_frames=2),
        CorruptionConfig(noise_std=4.0, blur_sigma_px=1.0, calibration_error=0.05, timestamp_drift_frames=2),
    ],
)
def test_seeded_and_reproducible(config: CorruptionConfig) -> None:
    a, b = run(config), run(config)
    for fa, fb in zip(a, b):
        np.testing.assert_array_equal(fa.images, fb.images)
        np.testing.assert_array_equal(fa.intrinsics, fb.intrinsics)
        np.testing.assert_array_equal(fa.extrinsics, fb.extrinsics)
    other = run(CorruptionConfig(**{**config.__dict__, "seed": 1}))
    differs = any(
        not (np.array_equal(fa.images, fo.images) and np.array_equal(fa.extrinsics, fo.extrinsics))
        for fa, fo in zip(a, other)
    )
    assert differs


def test_noise_changes_pixels_with_the_requested_spread() -> None:
    frame = make_frame(0.0, value=128)
    out, _ = corrupt_frame(frame, CorruptionState(), CorruptionConfig(noise_std=10.0))
    diff = out.images.astype(float) - 128
    assert out.images.dtype == np.uint8
    assert 9.0 < diff.std() < 11.0 and abs(diff.mean()) < 0.5
    np.testing.assert_array_equal(out.intrinsics, frame.intrinsics)


def test_blur_smooths_and_keeps_constants() -> None:
    frame = make_frame(0.0)
    out, _ = corrupt_frame(frame, CorruptionState(), CorruptionConfig(blur_sigma_px=1.5))
    assert out.images.astype(float).std() < 0.6 * frame.images.astype(float).std()
    flat = np.full((2, 8, 8, 3), 77, dtype=np.uint8)
    np.testing.assert_array_equal(gaussian_blur(flat, 2.0), flat)


def test_calibration_factors_stay_in_range() -> None:
    frame = make_frame(0.0)
    for i in range(5):
        out, _ = corrupt_frame(frame, CorruptionState(frame_index=i), CorruptionConfig(calibration_error=0.05))
        k_ratio = out.intrinsics[:, [0, 1, 0, 1], [0, 1, 2, 2]] / frame.intrinsics[:, [0, 1, 0, 1], [0, 1, 2, 2]]
        assert ((k_ratio >= 0.95) & (k_ratio <= 1.05)).all() and not np.allclose(k_ratio, 1.0)
        nz = np.abs(frame.extrinsics[:, :3, :]) > 1e-9
        e_ratio = out.extrinsics[:, :3, :][nz] / frame.extrinsics[:, :3, :][nz]
        assert ((e_ratio >= 0.95) & (e_ratio <= 1.05)).all()
        np.testing.assert_array_equal(out.extrinsics[:, 3], frame.extrinsics[:, 3])
        np.testing.assert_array_equal(out.images, frame.images)


def test_ego_pose_error_scales_offsets_from_the_current_pose() -> None:
    poses = tuple(EgoPose(0.1 * i, 100.0 + 2.0 * i, 4.0 + 0.1 * i, 0.01 * i, 20.0) for i in range(3))
    config = CorruptionConfig(calibration_error=0.05)
    out = corrupt_ego_poses(poses, 7, config)
    assert out == corrupt_ego_poses(poses, 7, config)
    assert out != corrupt_ego_poses(poses, 8, config)
    assert (out[-1].x, out[-1].y, out[-1].heading) == (poses[-1].x, poses[-1].y, poses[-1].heading)
    for p, q in zip(poses[:-1], out[:-1]):
        ratio = (q.x - poses[-1].x) / (p.x - poses[-1].x)
        assert 0.95 <= ratio <= 1.05
        assert 0.95 * p.speed <= q.speed <= 1.05 * p.speed


def test_timestamp_drift_takes_frames_from_t_minus_2_to_t() -> None:
    config = CorruptionConfig(timestamp_drift_frames=2)
    state, lags = CorruptionState(), []
    for i in range(40):
        frame = make_frame(0.1 * i, value=i)
        out, state = corrupt_frame(frame, state, config)
        lag = state.last_lag_frames
        lags.append(lag)
        assert 0 <= lag <= min(2, i)
        assert int(out.images[0, 0, 0, 0]) == i - lag  # images from frame t - lag
        assert out.timestamp_s == frame.timestamp_s  # ... presented as now
        assert len(state.buffer) == min(i + 1, 3)
    assert set(lags) == {0, 1, 2}


def test_config_is_validated() -> None:
    # The message states the allowed range, not only the key.
    with pytest.raises(ValueError, match=r"calibration_error out of range: 1.5 \(allowed: 0 to below 1\)"):
        CorruptionConfig(calibration_error=1.5)
    with pytest.raises(ValueError, match="timestamp_drift_frames"):
        CorruptionConfig(timestamp_drift_frames=-1)
    with pytest.raises(ValueError, match="noise_std"):
        CorruptionConfig(noise_std=-1.0)
