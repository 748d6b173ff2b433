"""Log-replay dataset collection: drive the scenarios with a privileged expert and store what
the cameras saw with the ground truth a perception model learns from.

Layout of a dataset folder:
  manifest.json                       versions, seeds, camera config, one entry per finished episode
  <episode>/chunk_XXXX.npz            CHUNK_FRAMES consecutive frames (arrays listed in FRAME_ARRAYS)

An episode's folder is written under a temporary name and renamed when complete; the manifest is
rewritten atomically after each episode, so an interrupted `collect` resumes without losing or
duplicating finished episodes.
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
from dataclasses import asdict
from pathlib import Path

import numpy as np

from sims.camera import CameraRig, CameraRigConfig, SensorFrame, boxes_in_ego_frame, normalised_rig, world_to_ego
from sims.types import AgentOutput, CommandKind, Observation, WorldState

FORMAT_VERSION = 1
CHUNK_FRAMES = 50
MAX_BOXES = 32
FUTURE_STEPS = 30  # 3 s at 10 Hz
SENSOR_RANGE_M = 60.0
COMMAND_ORDER = tuple(CommandKind)
FRAME_ARRAYS = (
    "images", "intrinsics", "extrinsics", "timestamp", "ego_pose", "ego_control", "boxes", "box_mask",
    "agent_future", "agent_future_mask", "ego_future", "command",
)


class DatasetError(ValueError):
    """A missing or corrupt dataset file, named in the message."""


def camera_sensor_fn(rig: CameraRig):
    """A runner sensor function rendering the rig from the ground-truth world."""

    def render(world: WorldState, road) -> SensorFrame:
        rig.prepare(road.network)
        return rig.render(world.ego, world.others, world.static_objects, world.time_s)

    return render


class EpisodeBuffer:
    """A runner hook collecting what the recorder stores, frame by frame.

    extras: name -> function(observation) -> array, extra per-frame arrays of fixed shape (e.g.
    the route ahead in the ego frame, which the pipeline computes from the map and the command)."""

    def __init__(self, extras: dict | None = None) -> None:
        self.worlds: list[WorldState] = []
        self.frames: list[SensorFrame] = []
        self.controls: list[tuple[float, float]] = []
        self.extra_fns = dict(extras or {})
        self.extras: dict[str, list[np.ndarray]] = {k: [] for k in self.extra_fns}

    def __call__(self, world: WorldState, obs: Observation, out: AgentOutput) -> None:
        if obs.sensors is None:
            raise DatasetError("the recorder needs camera frames: run the episode with a sensor function")
        self.worlds.append(world)
        self.frames.append(obs.sensors)
        self.controls.append((out.control.acceleration, out.control.steering))
        for name, fn in self.extra_fns.items():
            self.extras[name].append(np.asarray(fn(obs), dtype=np.float32))


def episode_arrays(buffer: EpisodeBuffer) -> dict[str, np.ndarray]:
    """All frames of one episode as arrays (shapes in the module docstring of perception.dataset)."""
    worlds, frames = buffer.worlds, buffer.frames
    n = len(worlds)
    if n == 0:
        raise DatasetError("empty episode: nothing to record")
    h, w = frames[0].images.shape[1:3]
    out = {
        "images": np.stack([f.images for f in frames]).astype(np.uint8),
        "intrinsics": np.stack([f.intrinsics for f in frames]).astype(np.float32),
        "extrinsics": np.stack([f.extrinsics for f in frames]).astype(np.float32),
        "timestamp": np.array([f.timestamp_s for f in frames], dtype=np.float64),
        "ego_pose": np.array([[wd.ego.x, wd.ego.y, wd.ego.heading, wd.ego.speed] for wd in worlds], dtype=np.float64),
        "ego_control": np.array(buffer.controls, dtype=np.float32),
        "boxes": np.zeros((n, MAX_BOXES, 10), dtype=np.float32),
        "box_mask": np.zeros((n, MAX_BOXES), dtype=bool),
        "agent_future": np.zeros((n, MAX_BOXES, FUTURE_STEPS, 2), dtype=np.float32),
        "agent_future_mask": np.zeros((n, MAX_BOXES, FUTURE_STEPS), dtype=bool),
        "ego_future": np.zeros((n, FUTURE_STEPS, 3), dtype=np.float32),
        "command": np.array([COMMAND_ORDER.index(wd.command.kind) for wd in worlds], dtype=np.int8),
        **{name: np.stack(values) for name, values in buffer.extras.items()},
    }
    # Positions of every vehicle id per frame, for futures.
    positions = [{v.vehicle_id: (v.x, v.y) for v in wd.others} for wd in worlds]
    for k, wd in enumerate(worlds):
        ego = wd.ego
        near = [v for v in wd.others if np.hypot(v.x - ego.x, v.y - ego.y) <= SENSOR_RANGE_M]
        near.sort(key=lambda v: np.hypot(v.x - ego.x, v.y - ego.y))
        near = near[:MAX_BOXES]
        if near:
            boxes7 = boxes_in_ego_frame(ego, near, 1.5)
            c, s = np.cos(ego.heading), np.sin(ego.heading)
            vel = np.array([[c * v.vx + s * v.vy, -s * v.vx + c * v.vy] for v in near])
            ids = np.array([v.vehicle_id for v in near], dtype=float)
            out["boxes"][k, : len(near)] = np.column_stack([boxes7, vel, ids])
            out["box_mask"][k, : len(near)] = True
            for j, v in enumerate(near):
                for t in range(FUTURE_STEPS):
                    kk = k + 1 + t
                    if kk >= n or v.vehicle_id not in positions[kk]:
                        break
                    out["agent_future"][k, j, t] = world_to_ego(ego, np.array(positions[kk][v.vehicle_id]))
                    out["agent_future_mask"][k, j, t] = True
        fut = []
        for t in range(FUTURE_STEPS):
            kk = min(k + 1 + t, n - 1)  # past the episode's end the ego is held at its last pose
            e2 = worlds[kk].ego
            xy = world_to_ego(ego, np.array([e2.x, e2.y]))
            fut.append((xy[0], xy[1], (e2.heading - ego.heading + np.pi) % (2 * np.pi) - np.pi))
        out["ego_future"][k] = np.array(fut, dtype=np.float32)
    return out


def _atomic_json(path: Path, obj) -> None:
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=".manifest.", suffix=".tmp")
    with os.fdopen(fd, "w") as fh:
        json.dump(obj, fh, indent=2)
        fh.flush()
        os.fsync(fh.fileno())
    os.chmod(tmp, 0o644)
    os.replace(tmp, path)


def episode_name(scenario: str, seed: int) -> str:
    return f"{scenario}_seed{seed:05d}"


class DatasetWriter:
    """Writes episodes into a dataset folder; knows which are already there."""

    def __init__(self, root: Path, camera: CameraRigConfig, meta: dict) -> None:
        self.root = Path(root)
        self.root.mkdir(parents=True, exist_ok=True)
        self.manifest_path = self.root / "manifest.json"
        if self.manifest_path.exists():
            self.manifest = read_manifest(self.root)
            # Resuming with another rig would mix two kinds of images in one dataset.
            recorded, wanted = normalised_rig(self.manifest.get("camera") or {}), asdict(camera)
            diffs = [f"{k} = {v!r} now but {recorded.get(k, '<missing>')!r} in the dataset"
                     for k, v in wanted.items() if recorded.get(k) != v]
            if diffs:
                raise DatasetError(f"{self.manifest_path}: recorded with another camera rig ({'; '.join(diffs)}); "
                                   "resume with the rig it was recorded with, or write to another --out")
            # Another driver would mix two experts' behaviour under one manifest "expert" (which
            # train-planner reads to decide whether the actions are imitation targets).
            recorded_expert = self.manifest.get("expert")
            if recorded_expert is not None and meta.get("expert") not in (None, recorded_expert):
                raise DatasetError(f"{self.manifest_path}: recorded with expert {recorded_expert!r}, not {meta['expert']!r}; "
                                   f"resume with --expert {recorded_expert}, or write to another --out")
        else:
            self.manifest = {"version": FORMAT_VERSION, "camera": asdict(camera), "episodes": [], **meta}
        # Leftovers of an interrupted episode are not in the manifest: remove them.
        for tmp in self.root.glob(".tmp_*"):
            shutil.rmtree(tmp, ignore_errors=True)

    def done(self) -> set[str]:
        return {e["name"] for e in self.manifest["episodes"]}

    def write(self, scenario: str, seed: int, arrays: dict[str, np.ndarray], extra: dict) -> dict:
        name = episode_name(scenario, seed)
        if name in self.done():
            raise DatasetError(f"episode {name} is already in {self.manifest_path}")
        tmp = self.root / f".tmp_{name}"
        shutil.rmtree(tmp, ignore_errors=True)
        tmp.mkdir()
        n = arrays["images"].shape[0]
        chunks = []
        for c, start in enumerate(range(0, n, CHUNK_FRAMES)):
            part = {k: v[start : start + CHUNK_FRAMES] for k, v in arrays.items()}
            fname = f"chunk_{c:04d}.npz"
            np.savez_compressed(tmp / fname, **part)
            chunks.append(f"{name}/{fname}")
        final = self.root / name
        shutil.rmtree(final, ignore_errors=True)
        os.replace(tmp, final)
        entry = {"name": name, "scenario": scenario, "seed": seed, "frames": int(n), "chunks": chunks, **extra}
        self.manifest["episodes"].append(entry)
        self.manifest["episodes"].sort(key=lambda e: e["name"])
        _atomic_json(self.manifest_path, self.manifest)
        return entry


def read_manifest(root: Path) -> dict:
    path = Path(root) / "manifest.json"
    if not path.is_file():
        raise DatasetError(f"dataset manifest not found: {path}")
    try:
        manifest = json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise DatasetError(f"{path}: corrupt manifest ({exc})") from None
    for key in ("version", "episodes"):
        if key not in manifest:
            raise DatasetError(f"{path}: manifest lacks '{key}'")
    return manifest


def load_chunk_file(path: Path) -> dict[str, np.ndarray]:
    """One chunk's arrays, checked: DatasetError names a missing, corrupt or incomplete file."""
    path = Path(path)
    if not path.is_file():
        raise DatasetError(f"dataset chunk missing: {path}")
    try:
        with np.load(path, allow_pickle=False) as data:
            arrays = {k: data[k] for k in data.files}
    except Exception as exc:
        raise DatasetError(f"dataset chunk corrupt: {path} ({type(exc).__name__}: {exc})") from None
    missing = [k for k in FRAME_ARRAYS if k not in arrays]
    if missing:
        raise DatasetError(f"dataset chunk corrupt: {path} lacks {', '.join(missing)}")
    frames = arrays["images"].shape[0]
    for k in FRAME_ARRAYS:
        if arrays[k].shape[0] != frames:
            raise DatasetError(f"dataset chunk corrupt: {path}: '{k}' has {arrays[k].shape[0]} frames, images have {frames}")
    if arrays["images"].dtype != np.uint8 or arrays["images"].ndim != 5:
        raise DatasetError(f"dataset chunk corrupt: {path}: images must be uint8 (F, N, H, W, 3), got {arrays['images'].dtype} {arrays['images'].shape}")
    return arrays


def load_chunk(root: Path, relative: str) -> dict[str, np.ndarray]:
    """A chunk named relative to the dataset folder (as the manifest lists it)."""
    return load_chunk_file(Path(root) / relative)
