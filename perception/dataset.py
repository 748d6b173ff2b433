"""Recorded datasets (`egoflow collect`) as a torch Dataset of T-frame clips, and the episode split.

Layout: DIR/manifest.json {"version", "episodes": [{"name", "scenario", "seed", "chunks": [relative
paths], "frames": n}], "camera": {...}}; each chunk DIR/<episode>/chunk_XXXX.npz holds F
consecutive frames (see `CHUNK_KEYS`). A clip ending at frame t holds frames t-T+1 .. t (indices
before the episode start repeat frame 0, as the run-time cache does) and the executed ego poses of
frames t-T-1 .. t (T + 2 poses, so every frame of the clip has its own t-2, t-1, t). Targets are
the last frame's. Poses are expressed relative to the last frame's position (float32 stays exact)
and timestamps relative to the last frame's time.
"""

from __future__ import annotations

import json
from collections import OrderedDict
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch.utils.data import Dataset

# One format, one error type and one checked chunk reader: the recorder's.
from sims.camera import normalised_rig
from sims.recorder import FRAME_ARRAYS, DatasetError, load_chunk_file
from sims.recorder import read_manifest as read_recorded_manifest

CHUNK_KEYS = FRAME_ARRAYS


@dataclass(frozen=True)
class EpisodeInfo:
    """One recorded episode: name, scenario, seed, chunk paths (absolute), frame count."""

    name: str
    scenario: str
    seed: int
    chunks: tuple[Path, ...]
    frames: int


def read_manifest(data_dir: str | Path) -> tuple[dict, list[EpisodeInfo]]:
    """Parse DIR/manifest.json (the recorder's checked reader); raise DatasetError naming the problem."""
    data_dir = Path(data_dir)
    path = data_dir / "manifest.json"
    manifest = read_recorded_manifest(data_dir)
    if not isinstance(manifest["episodes"], list):
        raise DatasetError(f"manifest {path} has no 'episodes' list")
    episodes = []
    for i, ep in enumerate(manifest["episodes"]):
        for key in ("name", "chunks", "frames"):
            if key not in ep:
                raise DatasetError(f"manifest {path}: episode {i} has no '{key}'")
        episodes.append(EpisodeInfo(str(ep["name"]), str(ep.get("scenario", "")), int(ep.get("seed", 0)),
                                    tuple(data_dir / c for c in ep["chunks"]), int(ep["frames"])))
    return manifest, episodes


def split_episodes(episodes: list[EpisodeInfo], val_fraction: float, seed: int
                   ) -> tuple[list[EpisodeInfo], list[EpisodeInfo]]:
    """Hold out whole episodes: a seeded shuffle, the first round(val_fraction * n) (at least one
    when val_fraction > 0 and there are >= 2 episodes) go to validation. Returns (train, val)."""
    n = len(episodes)
    order = np.random.default_rng(seed).permutation(n)
    n_val = int(round(val_fraction * n))
    if val_fraction > 0 and n >= 2:
        n_val = min(max(1, n_val), n - 1)
    val_idx = set(order[:n_val].tolist())
    train = [e for i, e in enumerate(episodes) if i not in val_idx]
    val = [e for i, e in enumerate(episodes) if i in val_idx]
    return train, val


def load_chunk(path: Path) -> dict[str, np.ndarray]:
    """Load one chunk .npz fully (the recorder's checked reader); DatasetError names a missing,
    corrupt or incomplete file."""
    return load_chunk_file(path)


class ClipDataset(Dataset):
    """T-frame clips of recorded episodes (one item per frame of every episode).

    Item (torch tensors): images float (T, N, 3, H, W) in [0, 1]; intrinsics (T, N, 3, 3);
    extrinsics (T, N, 4, 4); ego_poses (T + 2, 3) executed (x, y, heading) relative to the last
    frame's position; timestamp (T,) [s] relative to the last frame; and the last frame's targets:
    boxes (NMAX, 10), box_mask (NMAX,), agent_future (NMAX, S, 2), agent_future_mask (NMAX, S),
    ego_future (S, 3), command () long; plus episode (index) and frame (int).
    """

    def __init__(self, episodes: list[EpisodeInfo], num_frames: int, *, cache_chunks: int | None = None) -> None:
        # cache_chunks: decoded chunks kept in memory (None: all). Training samples frames at
        # random, so a cache smaller than the dataset reloads a 50-frame chunk (~40 ms) for most
        # items; all of it costs about 150 kB per frame (a 17k-frame dataset: ~2.5 GB).
        if num_frames < 1:
            raise ValueError("num_frames must be >= 1")
        self.episodes = list(episodes)
        self.T = num_frames
        self.index: list[tuple[int, int]] = [(e, f) for e, ep in enumerate(self.episodes) for f in range(ep.frames)]
        self._chunk_starts: list[np.ndarray] = []
        self._cache: OrderedDict[Path, dict[str, np.ndarray]] = OrderedDict()
        self._cache_size = cache_chunks
        self._chunk_len: dict[tuple[int, int], int] = {}

    def __len__(self) -> int:
        return len(self.index)

    def _chunk(self, path: Path) -> dict[str, np.ndarray]:
        if path in self._cache:
            self._cache.move_to_end(path)
            return self._cache[path]
        data = load_chunk(path)
        self._cache[path] = data
        if self._cache_size is not None and len(self._cache) > self._cache_size:
            self._cache.popitem(last=False)
        return data

    def _locate(self, e: int, frame: int) -> tuple[dict[str, np.ndarray], int]:
        """Chunk data and row of an episode's frame (chunks are consecutive)."""
        ep = self.episodes[e]
        start = 0
        for ci, path in enumerate(ep.chunks):
            key = (e, ci)
            if key not in self._chunk_len:
                self._chunk_len[key] = self._chunk(path)["images"].shape[0]
            n = self._chunk_len[key]
            if frame < start + n:
                return self._chunk(path), frame - start
            start += n
        raise DatasetError(f"episode {ep.name}: frame {frame} beyond its chunks ({start} frames)")

    def frame_arrays(self, e: int, frame: int) -> dict[str, np.ndarray]:
        data, row = self._locate(e, max(0, frame))
        return {k: v[row] for k, v in data.items()}

    def __getitem__(self, i: int) -> dict[str, torch.Tensor]:
        e, t = self.index[i]
        T = self.T
        frames = [self.frame_arrays(e, f) for f in range(t - T + 1, t + 1)]
        pose_rows = [self.frame_arrays(e, f)["ego_pose"] for f in range(t - T - 1, t + 1)]
        last = frames[-1]
        poses = np.stack(pose_rows).astype(np.float64)[:, :3]
        poses[:, :2] -= poses[-1, :2]
        ts = np.array([f["timestamp"] for f in frames], dtype=np.float64)
        ts = ts - ts[-1]  # frames clamped before the episode start share frame 0's time, as at run time
        images = np.stack([f["images"] for f in frames])  # (T, N, H, W, 3)
        return {
            "images": torch.from_numpy(images).permute(0, 1, 4, 2, 3).float().div_(255.0),
            "intrinsics": torch.from_numpy(np.stack([f["intrinsics"] for f in frames]).astype(np.float32)),
            "extrinsics": torch.from_numpy(np.stack([f["extrinsics"] for f in frames]).astype(np.float32)),
            "ego_poses": torch.from_numpy(poses.astype(np.float32)),
            "timestamp": torch.from_numpy(ts.astype(np.float32)),
            "boxes": torch.from_numpy(last["boxes"].astype(np.float32)),
            "box_mask": torch.from_numpy(last["box_mask"].astype(bool)),
            "agent_future": torch.from_numpy(last["agent_future"].astype(np.float32)),
            "agent_future_mask": torch.from_numpy(last["agent_future_mask"].astype(bool)),
            "ego_future": torch.from_numpy(last["ego_future"].astype(np.float32)),
            "command": torch.tensor(int(last["command"]), dtype=torch.long),
            "episode": torch.tensor(e),
            "frame": torch.tensor(t),
        }


def open_dataset(data_dir: str | Path, num_frames: int, *, val_fraction: float, seed: int,
                 extra_dirs: tuple[str | Path, ...] = ()) -> tuple[ClipDataset, ClipDataset, dict]:
    """(train, val, manifest) datasets split by episode. Every episode of `extra_dirs` (datasets
    recorded with the same camera rig) is training data: the held-out split of `data_dir` stays
    what it is without them, so held-out metrics stay comparable."""
    manifest, episodes = read_manifest(data_dir)
    if not episodes:
        raise DatasetError(f"manifest {Path(data_dir) / 'manifest.json'} lists no episodes")
    train, val = split_episodes(episodes, val_fraction, seed)
    held_out = {(e.scenario, e.seed) for e in val}
    seen = {Path(data_dir).resolve()}
    for extra in extra_dirs:
        if Path(extra).resolve() in seen:
            raise DatasetError(f"{extra}: is the main dataset or listed twice (its episodes would count twice, or held-out ones leak into training)")
        seen.add(Path(extra).resolve())
        extra_manifest, extra_episodes = read_manifest(extra)
        if normalised_rig(extra_manifest.get("camera") or {}) != normalised_rig(manifest.get("camera") or {}):
            raise DatasetError(f"{extra}: recorded with another camera rig than {data_dir} (manifest 'camera' differs)")
        leaks = sorted(e.name for e in extra_episodes if (e.scenario, e.seed) in held_out)
        if leaks:
            raise DatasetError(f"{extra}: replays held-out traffic of {data_dir} (same scenario and seed): {', '.join(leaks[:5])}")
        train = train + extra_episodes
    return ClipDataset(train, num_frames), ClipDataset(val, num_frames), manifest


def write_synthetic_dataset(out_dir: str | Path, *, episodes: int = 2, frames: int = 12, chunk_frames: int = 5,
                            height: int = 64, width: int = 128, nmax: int = 32, seed: int = 0) -> Path:
    """Write a tiny fake dataset in the recorder's format (tests and smoke runs only).

    Vehicles drive along +x in three lanes and are painted as coloured blobs where they project,
    so a model can learn something; the ego drives a gentle curve.
    """
    from perception.geometry import make_camera_rig, project_points

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    intr, extr = make_camera_rig(6, height, width)
    eps = []
    for e in range(episodes):
        n_obj = int(rng.integers(3, 7))
        obj_x = rng.uniform(-40, 40, n_obj)
        obj_y = rng.choice([-4.0, 4.0, 8.0], n_obj)
        obj_v = rng.uniform(15, 25, n_obj)
        ego_v = 20.0
        yaw_rate = rng.uniform(-0.05, 0.05)
        name = f"ep{e:03d}"
        (out / name).mkdir(exist_ok=True)
        chunks = []
        total = frames
        # world trajectories
        tgrid = np.arange(total + 31) * 0.1
        ego_h = yaw_rate * tgrid
        ego_xy = np.cumsum(np.stack([np.cos(ego_h), np.sin(ego_h)], -1) * ego_v * 0.1, axis=0)
        obj_xy = np.stack([obj_x[None] + obj_v[None] * tgrid[:, None], np.broadcast_to(obj_y, (len(tgrid), n_obj))], -1)
        rows = {k: [] for k in CHUNK_KEYS}
        for f in range(total):
            c, s = np.cos(ego_h[f]), np.sin(ego_h[f])
            rel = obj_xy[f] - ego_xy[f]
            ex = c * rel[:, 0] + s * rel[:, 1]
            ey = -s * rel[:, 0] + c * rel[:, 1]
            boxes = np.zeros((nmax, 10), np.float32)
            mask = np.zeros(nmax, bool)
            fut = np.zeros((nmax, 30, 2), np.float32)
            fmask = np.zeros((nmax, 30), bool)
            for j in range(n_obj):
                if np.hypot(ex[j], ey[j]) > 55:
                    continue
                vx = obj_v[j] * c
                vy = -obj_v[j] * s
                boxes[j] = [ex[j], ey[j], 0.75, 5.0, 2.0, 1.5, -ego_h[f], vx, vy, j]
                mask[j] = True
                r = obj_xy[f + 1:f + 31, j] - ego_xy[f]
                fut[j] = np.stack([c * r[:, 0] + s * r[:, 1], -s * r[:, 0] + c * r[:, 1]], -1)
                fmask[j] = True
            img = np.full((6, height, width, 3), 90, np.uint8)
            img[:, height // 2:] = 60  # road
            if mask.any():
                centres = torch.from_numpy(boxes[mask, :3].copy())[None]
                uv, valid = project_points(centres, intr[None], extr[None])
                for ci in range(6):
                    for k in range(uv.shape[2]):
                        if not valid[0, ci, k]:
                            continue
                        u, v = float(uv[0, ci, k, 0]), float(uv[0, ci, k, 1])
                        if 0 <= u < width and 0 <= v < height:
                            depth = max(1.0, float(np.hypot(*boxes[mask][k, :2])))
                            rad = int(max(1, 60 / depth))
                            u0, v0 = int(u), int(v)
                            img[ci, max(0, v0 - rad):v0 + rad, max(0, u0 - 2 * rad):u0 + 2 * rad] = (200, 40, 40)
            ef = np.zeros((30, 3), np.float32)
            r = ego_xy[f + 1:f + 31] - ego_xy[f]
            ef[:, 0] = c * r[:, 0] + s * r[:, 1]
            ef[:, 1] = -s * r[:, 0] + c * r[:, 1]
            ef[:, 2] = ego_h[f + 1:f + 31] - ego_h[f]
            # The lane ahead (what `collect` records as route_ahead): the ego's own arc, every 5 m.
            arc = np.arange(16) * 5.0
            route = np.stack([np.sin(yaw_rate / ego_v * arc) / (yaw_rate / ego_v), (1 - np.cos(yaw_rate / ego_v * arc)) / (yaw_rate / ego_v)], -1) \
                if abs(yaw_rate) > 1e-9 else np.stack([arc, 0 * arc], -1)
            vals = {
                "images": img, "intrinsics": intr.numpy(), "extrinsics": extr.numpy(),
                "timestamp": np.float64(f * 0.1),
                "ego_pose": np.array([ego_xy[f, 0] + 1000.0, ego_xy[f, 1], ego_h[f], ego_v]),
                "ego_control": np.array([0.0, yaw_rate], np.float32), "boxes": boxes, "box_mask": mask,
                "agent_future": fut, "agent_future_mask": fmask, "ego_future": ef, "command": np.int8(0),
                "route_ahead": route.astype(np.float32),
            }
            for k in vals:
                rows.setdefault(k, []).append(vals[k])
        for ci, start in enumerate(range(0, total, chunk_frames)):
            rel_path = f"{name}/chunk_{ci:04d}.npz"
            np.savez(out / rel_path, **{k: np.stack(v[start:start + chunk_frames]) for k, v in rows.items()})
            chunks.append(rel_path)
        eps.append({"name": name, "scenario": "synthetic", "seed": seed + e, "chunks": chunks, "frames": total})
    manifest = {"version": 1, "episodes": eps,
                "camera": {"num_cameras": 6, "height": height, "width": width,
                           # No recorder view keys (width_px, pitch_deg, ...): the rig check skips synthetic
                           # data, which tests feed to the shipped checkpoints for plumbing only.
                           "order": ["F", "FR", "BR", "B", "BL", "FL"]}}
    (out / "manifest.json").write_text(json.dumps(manifest, indent=2))
    return out
