"""Per-frame inference wrapper the pipeline calls: `FlowADPerception`.

It keeps an explicit cache of the last T encoded frames (`PerceptionState`) so each frame runs
the backbone once; `reset()` clears it at an episode start. Inputs are validated (shape, dtype,
NaN, missing calibration) and rejected with a ValueError naming what is wrong. No ground truth
is used: images, calibration, executed ego poses and the timestamp only.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import torch

from perception.config import PerceptionConfig
from perception.heads import decode_boxes
from perception.model import FlowADModel, FrameState


@dataclass(frozen=True)
class Detections:
    """Detections of one frame, all in the ego frame of that frame (x forward, y right, z up).

    boxes: (D, 10) [x, y, z [m], l, w, h [m], yaw [rad], vx, vy [m/s], score [0-1]];
    trajectories: (D, K, S, 2) future positions [m] at +0.1 .. +S/10 s; mode_probs: (D, K), rows
    sum to 1; timestamp [s]; history_frames: distinct frames in the history they were decoded
    from (1 at an episode's first frame, whose history is that frame repeated; None: not known,
    taken as complete).

    With a one-frame history nothing has moved between the frames, so the velocities (and the
    motion modes built on them) are not measurements: on the held-out episodes the first frame's
    cars within 40 m came out at 2.8 m/s against a true 21 m/s (median), from the second frame on
    within 4 m/s. `velocities_measured` says whether they are.
    """

    boxes: np.ndarray
    trajectories: np.ndarray
    mode_probs: np.ndarray
    timestamp: float
    history_frames: int | None = None

    def __post_init__(self) -> None:
        D = self.boxes.shape[0]
        if self.boxes.ndim != 2 or self.boxes.shape[1] != 10:
            raise ValueError(f"Detections.boxes must be (D, 10), got {self.boxes.shape}")
        if self.trajectories.ndim != 4 or self.trajectories.shape[0] != D or self.trajectories.shape[-1] != 2:
            raise ValueError(f"Detections.trajectories must be (D, K, S, 2), got {self.trajectories.shape}")
        if self.mode_probs.shape != self.trajectories.shape[:2]:
            raise ValueError(f"Detections.mode_probs must be (D, K), got {self.mode_probs.shape}")

    def __len__(self) -> int:
        return int(self.boxes.shape[0])

    @property
    def velocities_measured(self) -> bool:
        return self.history_frames is None or self.history_frames >= 2


@dataclass
class PerceptionState:
    """The inference cache: encoded frames, oldest first (at most T)."""

    frames: list[FrameState] = field(default_factory=list)
    last_timestamp: float | None = None


def _check_array(name: str, value: object, shape: tuple[int, ...]) -> np.ndarray:
    if value is None:
        raise ValueError(f"{name} is missing")
    arr = np.asarray(value)
    if arr.shape != shape:
        raise ValueError(f"{name} must have shape {shape}, got {arr.shape}")
    if arr.dtype.kind == "f" and not np.isfinite(arr).all():
        raise ValueError(f"{name} contains NaN or inf")
    return arr


class FlowADPerception:
    """Stateful-but-explicit per-frame perception.

    `step(images, intrinsics, extrinsics, ego_poses_history, timestamp) -> Detections`:
    images uint8 (N, H, W, 3); intrinsics (N, 3, 3); extrinsics (N, 4, 4) ego -> camera;
    ego_poses_history: executed world poses (x, y, heading), oldest first, >= 3 entries, the
    current one last; timestamp [s], strictly increasing within an episode.
    """

    def __init__(self, model: FlowADModel, config: PerceptionConfig | None = None, *,
                 score_threshold: float = 0.3, max_detections: int | None = None, scene_features: bool = True) -> None:
        self.model = model.eval()
        self.config = config or model.config
        if self.config.model != model.config.model or self.config.flow != model.config.flow:
            raise ValueError("config does not match the model's config (model/flow sections differ)")
        self.score_threshold = float(score_threshold)
        self.max_detections = max_detections
        self.state = PerceptionState()
        # The last frame's scene features for a learned planner (planner.learned.SCENE_KEYS but
        # ego_poses), batch 1; None before the first frame, after a rejected one, and always with
        # scene_features=False (detections only: the `full` stack, the benchmarks).
        self.scene_features = bool(scene_features)
        self.last_scene_features: dict[str, torch.Tensor | None] | None = None

    def reset(self) -> None:
        """Forget the cached history (call at every episode start)."""
        self.state = PerceptionState()
        self.last_scene_features = None

    def validate(self, images, intrinsics, extrinsics, ego_poses_history, timestamp) -> tuple:
        m = self.config.model
        N, H, W = m.num_cameras, m.image_height, m.image_width
        img = _check_array("images", images, (N, H, W, 3))
        if img.dtype != np.uint8:
            raise ValueError(f"images must be uint8, got {img.dtype}")
        intr = _check_array("intrinsics", intrinsics, (N, 3, 3)).astype(np.float32)
        extr = _check_array("extrinsics", extrinsics, (N, 4, 4)).astype(np.float32)
        if (np.abs(intr[:, 0, 0]) < 1e-6).any() or (np.abs(intr[:, 1, 1]) < 1e-6).any():
            raise ValueError("intrinsics have a zero focal length (missing calibration?)")
        if (np.abs(np.linalg.det(extr[:, :3, :3])) < 1e-6).any():
            raise ValueError("extrinsics have a singular rotation (missing calibration?)")
        if ego_poses_history is None:
            raise ValueError("ego_poses_history is missing")
        hist = np.asarray(ego_poses_history, dtype=np.float64)
        if hist.ndim != 2 or hist.shape[1] != 3 or hist.shape[0] < 3:
            raise ValueError(f"ego_poses_history must be (>=3, 3) [x, y, heading], got {hist.shape}")
        if not np.isfinite(hist).all():
            raise ValueError("ego_poses_history contains NaN or inf")
        if timestamp is None or not np.isfinite(float(timestamp)):
            raise ValueError(f"timestamp must be a finite number, got {timestamp!r}")
        ts = float(timestamp)
        if self.state.last_timestamp is not None and ts <= self.state.last_timestamp:
            raise ValueError(f"timestamp {ts} is not after the previous one {self.state.last_timestamp}; call reset()")
        return img, intr, extr, hist[-3:], ts

    @torch.inference_mode()
    def encode(self, img: np.ndarray, intr: np.ndarray, extr: np.ndarray, poses3: np.ndarray, ts: float) -> FrameState:
        import dataclasses

        images = torch.from_numpy(img).permute(0, 3, 1, 2).float().div_(255.0)[None]  # (1, N, 3, H, W)
        # The partition sees poses relative to the current position (float32 stays exact far from
        # the world origin); the cache keeps the absolute pose in float64 for later frames.
        rel = poses3.copy()
        rel[:, :2] -= poses3[-1, :2]
        frame = self.model.encode_frame(images, torch.from_numpy(intr)[None], torch.from_numpy(extr)[None],
                                        torch.from_numpy(rel).float()[None], torch.tensor([ts], dtype=torch.float64))
        return dataclasses.replace(frame, pose=torch.from_numpy(poses3[-1:].copy()))

    @torch.inference_mode()
    def step(self, images, intrinsics, extrinsics, ego_poses_history, timestamp) -> Detections:
        """One frame: validate, encode it once, decode over the cached history -> Detections."""
        out = self.forward_frame(images, intrinsics, extrinsics, ego_poses_history, timestamp)
        return self._to_detections(out, self.state.last_timestamp)

    @torch.inference_mode()
    def forward_frame(self, images, intrinsics, extrinsics, ego_poses_history, timestamp) -> dict:
        """As `step`, but returns the model's raw decode output (batch 1), e.g. for caching
        training features of a learned planner exactly as the stack computes them."""
        self.last_scene_features = None
        img, intr, extr, poses3, ts = self.validate(images, intrinsics, extrinsics, ego_poses_history, timestamp)
        origin = poses3[-1, :2].copy()
        frame = self.encode(img, intr, extr, poses3, ts)
        self.state.frames.append(frame)
        T = self.config.model.num_frames
        self.state.frames = self.state.frames[-T:]
        self.state.last_timestamp = ts
        frames = [self.state.frames[0]] * (T - len(self.state.frames)) + self.state.frames
        frames = [_shift(f, origin, ts) for f in frames]
        out = self.model.decode(frames, scene_features=self.scene_features)
        self.last_scene_features = dict(out["planning"]) if out["planning"] is not None else None
        return out

    def _to_detections(self, out: dict, ts: float) -> Detections:
        scores = torch.sigmoid(out["logits"][-1, 0])
        boxes = decode_boxes(out["boxes"][-1, 0])
        traj = out["motion"][0] + boxes[:, None, None, :2]
        probs = torch.softmax(out["mode_logits"][0], dim=-1)
        keep = torch.nonzero(scores >= self.score_threshold).squeeze(1)
        keep = keep[torch.argsort(scores[keep], descending=True)]
        if self.max_detections is not None:
            keep = keep[: self.max_detections]
        b = torch.cat([boxes[keep], scores[keep, None]], dim=-1)
        return Detections(b.numpy().astype(np.float32), traj[keep].numpy().astype(np.float32),
                          probs[keep].numpy().astype(np.float32), ts, history_frames=len(self.state.frames))


def fixed_partition_history(pose: tuple[float, float, float], step_m: float, n: int) -> list[tuple[float, float, float]]:
    """The pose history the perception sees with ego-motion feedback off: n poses on a straight
    line behind the current pose (x, y, heading), step_m apart, oldest first. Collinear poses leave
    the unit sizes unchanged and the forward vector hits the front camera: a fixed partition."""
    x, y, h = pose
    return [(x - k * step_m * np.cos(h), y - k * step_m * np.sin(h), h) for k in range(n - 1, -1, -1)]


def fixed_partition_like(poses) -> list[tuple[float, float, float]]:
    """`fixed_partition_history` for a replayed pose history (>= 2 poses, current last), spaced by
    the last executed step (at least 0.1 m): the feedback ablation on recorded episodes."""
    (x0, y0, _), (x1, y1, h1) = poses[-2][:3], poses[-1][:3]
    step = max(float(np.hypot(x1 - x0, y1 - y0)), 0.1)
    return fixed_partition_history((float(x1), float(y1), float(h1)), step, len(poses))


def _shift(frame: FrameState, origin: np.ndarray, ts: float) -> FrameState:
    """Express a cached frame's pose relative to the current position and its time relative to now
    (the model only uses differences; this keeps float32 exact far from the world origin)."""
    import dataclasses

    pose = frame.pose.clone().to(torch.float64)
    pose[:, 0] -= float(origin[0])
    pose[:, 1] -= float(origin[1])
    return dataclasses.replace(frame, pose=pose.float(), timestamp=(frame.timestamp - ts).float())
