"""Sensor corruptions for robustness runs, after the FlowAD paper's robustness table.

The paper perturbs (1) the images with Gaussian noise, (2) camera intrinsics / extrinsics and
ego-pose parameters by multiplying a random coefficient in [0.95, 1.05], and (3) the timing by
feeding a frame sampled from t-2..t. All three are here, each off by default and seeded: the
random draws of frame k depend only on (seed, k, which corruption), so enabling one corruption
never changes the draws of another, and a rerun gives the same bytes.

State is explicit (`CorruptionState`: frame counter and the short buffer of clean frames that
timestamp drift needs), so a caller threads it through like any other per-episode state:

    state = CorruptionState()
    frame_seen, state = corrupt_frame(frame, state, config)
    poses_seen = corrupt_ego_poses(ego_history, state.frame_index - 1, config)
"""

from __future__ import annotations

import dataclasses
import enum
import math
from dataclasses import dataclass
from typing import Sequence

import numpy as np

from sims.camera import SensorFrame
from sims.types import EgoPose


class _Stream(enum.IntEnum):
    """Independent random streams, one per corruption."""

    NOISE = 1
    CALIBRATION = 2
    DRIFT = 3
    EGO_POSE = 4


@dataclass(frozen=True)
class CorruptionConfig:
    """Which corruptions to apply; every default means off.

    seed: base seed of every draw; noise_std: Gaussian image noise standard deviation in uint8
    intensity units (0..255 scale); blur_sigma_px: Gaussian blur standard deviation [px];
    calibration_error: e, each calibration and ego-pose parameter is multiplied by a factor drawn
    uniformly in [1 - e, 1 + e] (the paper uses 0.05); timestamp_drift_frames: the frame handed
    on is the one from t - k, k uniform in {0, ..., this} (the paper uses 2).
    """

    seed: int = 0
    noise_std: float = 0.0
    blur_sigma_px: float = 0.0
    calibration_error: float = 0.0
    timestamp_drift_frames: int = 0

    def __post_init__(self) -> None:
        # Each key's test and the range it states when it fails.
        checks = {
            "seed": (isinstance(self.seed, int) and self.seed >= 0, "an integer >= 0"),
            "noise_std": (0.0 <= self.noise_std <= 128.0, "0 to 128"),
            "blur_sigma_px": (0.0 <= self.blur_sigma_px <= 10.0, "0 to 10"),
            "calibration_error": (0.0 <= self.calibration_error < 1.0, "0 to below 1"),
            "timestamp_drift_frames": (
                isinstance(self.timestamp_drift_frames, int) and 0 <= self.timestamp_drift_frames <= 10,
                "an integer 0 to 10",
            ),
        }
        for key, (ok, allowed) in checks.items():
            if not ok:
                raise ValueError(f"CorruptionConfig.{key} out of range: {getattr(self, key)!r} (allowed: {allowed})")

    @property
    def enabled(self) -> bool:
        return (
            self.noise_std > 0
            or self.blur_sigma_px > 0
            or self.calibration_error > 0
            or self.timestamp_drift_frames > 0
        )


@dataclass(frozen=True)
class CorruptionState:
    """Per-episode corruption state.

    frame_index: frames passed through so far; buffer: the last clean frames, oldest first, at
    most timestamp_drift_frames + 1; last_lag_frames: k of the last frame handed on (0 = current).
    """

    frame_index: int = 0
    buffer: tuple[SensorFrame, ...] = ()
    last_lag_frames: int = 0


def _rng(config: CorruptionConfig, frame_index: int, stream: _Stream) -> np.random.Generator:
    return np.random.default_rng([config.seed, frame_index, int(stream)])


def _factors(rng: np.random.Generator, error: float, shape: tuple[int, ...]) -> np.ndarray:
    return rng.uniform(1.0 - error, 1.0 + error, size=shape)


def gaussian_blur(images: np.ndarray, sigma_px: float) -> np.ndarray:
    """Separable Gaussian blur of (..., H, W, 3) uint8 images (reflecting borders)."""
    if sigma_px <= 0:
        return images
    radius = max(1, int(math.ceil(3.0 * sigma_px)))
    taps = np.exp(-0.5 * (np.arange(-radius, radius + 1) / sigma_px) ** 2)
    taps /= taps.sum()
    out = images.astype(np.float32)
    for axis in (-3, -2):  # rows, then columns
        size = out.shape[axis]
        r = min(radius, size - 1)
        pad = [(0, 0)] * out.ndim
        pad[axis] = (r, r)
        padded = np.pad(out, pad, mode="reflect")
        acc = np.zeros_like(out)
        for k, weight in enumerate(taps[radius - r : radius + r + 1]):
            acc += weight * np.take(padded, np.arange(k, k + size), axis=axis)
        out = acc / taps[radius - r : radius + r + 1].sum()
    return np.clip(np.rint(out), 0, 255).astype(np.uint8)


def add_gaussian_noise(images: np.ndarray, std: float, rng: np.random.Generator) -> np.ndarray:
    """uint8 images plus N(0, std^2) noise per channel, rounded and clipped to [0, 255]."""
    if std <= 0:
        return images
    noisy = images.astype(np.float32) + rng.normal(0.0, std, size=images.shape).astype(np.float32)
    return np.clip(np.rint(noisy), 0, 255).astype(np.uint8)


def perturb_calibration(
    intrinsics: np.ndarray, extrinsics: np.ndarray, error: float, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray]:
    """Multiply fx, fy, cx, cy of each K (N, 3, 3) and every entry of each [R | t] block of the
    extrinsics (N, 4, 4) by its own factor in [1 - error, 1 + error]."""
    n = intrinsics.shape[0]
    k = intrinsics.copy()
    f = _factors(rng, error, (n, 4))
    k[:, 0, 0] *= f[:, 0]
    k[:, 1, 1] *= f[:, 1]
    k[:, 0, 2] *= f[:, 2]
    k[:, 1, 2] *= f[:, 3]
    e = extrinsics.copy()
    e[:, :3, :] *= _factors(rng, error, (n, 3, 4))
    return k, e


def corrupt_frame(
    frame: SensorFrame, state: CorruptionState, config: CorruptionConfig
) -> tuple[SensorFrame, CorruptionState]:
    """The frame a robustness run hands to perception, and the next state.

    Order: timestamp drift picks the source images (from the clean buffer; the timestamp and
    calibration stay those of now, which is what makes it a drift), then blur, noise and
    calibration error. With the default config the frame is returned unchanged.
    """
    index = state.frame_index
    keep = config.timestamp_drift_frames + 1
    buffer = (state.buffer + (frame,))[-keep:] if config.timestamp_drift_frames > 0 else ()
    lag = 0
    if config.timestamp_drift_frames > 0:
        lag = int(_rng(config, index, _Stream.DRIFT).integers(0, config.timestamp_drift_frames + 1))
        lag = min(lag, len(buffer) - 1)
    next_state = CorruptionState(frame_index=index + 1, buffer=buffer, last_lag_frames=lag)
    if not config.enabled:
        return frame, next_state

    source = buffer[-1 - lag] if buffer else frame
    images = gaussian_blur(source.images, config.blur_sigma_px)
    images = add_gaussian_noise(images, config.noise_std, _rng(config, index, _Stream.NOISE))
    intrinsics, extrinsics = frame.intrinsics, frame.extrinsics
    if config.calibration_error > 0:
        intrinsics, extrinsics = perturb_calibration(
            intrinsics, extrinsics, config.calibration_error, _rng(config, index, _Stream.CALIBRATION)
        )
    out = dataclasses.replace(
        frame,
        images=images,
        intrinsics=intrinsics,
        extrinsics=extrinsics,
        instance_ids=source.instance_ids,
    )
    return out, next_state


def corrupt_ego_poses(
    poses: Sequence[EgoPose], frame_index: int, config: CorruptionConfig
) -> tuple[EgoPose, ...]:
    """Ego-pose history (oldest first, current last) with calibration error applied.

    The factors scale each earlier pose's offset from the current pose (x, y and heading
    separately) and every speed. Scaling the offsets rather than the raw world coordinates
    keeps the error an ego-motion error of a few percent: highway-env's absolute x runs to
    hundreds of metres, where a 5 % factor would move the ego by lanes. The current pose keeps
    its position. Off (calibration_error == 0): returned unchanged.
    """
    poses = tuple(poses)
    if config.calibration_error <= 0 or not poses:
        return poses
    rng = _rng(config, frame_index, _Stream.EGO_POSE)
    f = _factors(rng, config.calibration_error, (len(poses), 4))
    ref = poses[-1]
    out = []
    for p, (fx, fy, fh, fv) in zip(poses, f):
        out.append(
            EgoPose(
                time_s=p.time_s,
                x=ref.x + (p.x - ref.x) * fx,
                y=ref.y + (p.y - ref.y) * fy,
                heading=ref.heading + (p.heading - ref.heading) * fh,
                speed=p.speed * fv,
            )
        )
    return tuple(out)
