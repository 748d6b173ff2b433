"""Open-loop tracking metrics: replay held-out recorded episodes through the perception wrapper
(exactly as the stack runs it: one frame at a time, executed poses, cached history) and the
tracker, then score the reported tracks (`Tracker.reported`: the confirmed ones, and an episode's
first-frame provisional ones) against the ground-truth track ids (AMOTA, AMOTP, MOTA, IDS;
objects within 50 m) and their velocities against the truth's (`velocity_errors`; not the
provisional tracks', whose velocity is a prior).
Appended to the `tracking` part of `egoflow open-loop`'s metrics.json.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from tqdm import tqdm

from perception.metrics import is_crossing
from pipeline.tracker import Tracker, TrackerConfig, TrackerState
from pipeline.tracking_metrics import FrameObjects, amota

RANGE_M = 50.0
VELOCITY_MATCH_M = 2.0  # a ground-truth car's velocity is scored against the nearest track within this [m]


TRACK_HITS_BINS = ((1, 5), (6, 10), (11, None))  # track matches so far, for velocity_errors' crossing_by_track_hits


def velocity_errors(errors: list[float], crossing: list[bool], hits: list[int] | None = None,
                    along_track_m: list[float] | None = None) -> dict:
    """Summary of |track velocity - true velocity| [m/s] per (ground-truth car, frame) pair:
    median, mean, share above 3 m/s and count, for all pairs and for the crossing cars alone.
    Why: the planner reads a car's future from its track's velocity, and a crossing car's
    is the one the detector's own velocity gets worst.

    hits: the track's matches so far per pair; gives `crossing_by_track_hits`, the crossing
    cars' summary per bin of TRACK_HITS_BINS ("1-5", "6-10", "11+"). Why: a young track's
    velocity is still the detector's, an old one's comes from the positions, and the two fail
    differently. along_track_m: the track's position minus the car's, along the car's true
    direction [m] (negative: behind; NaN for a standing car, which has no direction, and left
    out); gives `along_track_median_m` for all and for crossing pairs -- a track that
    underestimates a car's speed trails it."""
    e = np.asarray(errors, dtype=float)
    c = np.asarray(crossing, dtype=bool)
    a = None if along_track_m is None else np.asarray(along_track_m, dtype=float)

    def part(mask: np.ndarray) -> dict:
        x = e[mask]
        if x.size == 0:
            out = {"median": None, "mean": None, "share_over_3": None, "n": 0}
        else:
            out = {"median": float(np.median(x)), "mean": float(np.mean(x)), "share_over_3": float(np.mean(x > 3.0)), "n": int(x.size)}
        if a is not None:
            along = a[mask][np.isfinite(a[mask])]
            out["along_track_median_m"] = float(np.median(along)) if along.size else None
        return out

    result = {"all": part(np.ones(e.shape, dtype=bool)), "crossing": part(c)}
    if hits is not None:
        h = np.asarray(hits, dtype=int)
        result["crossing_by_track_hits"] = {
            f"{lo}+" if hi is None else f"{lo}-{hi}": part(c & (h >= lo) & (h <= (np.inf if hi is None else hi)))
            for lo, hi in TRACK_HITS_BINS}
    return result


class _Pose:
    def __init__(self, x, y, heading, speed):
        self.x, self.y, self.heading, self.speed = float(x), float(y), float(heading), float(speed)


def replay_frames(episode, max_frames: int | None = None):
    """Yield (frame index in the episode, chunk arrays, row in the chunk, executed poses) for
    each recorded frame in order; poses: the last three (x, y, heading), the current one last,
    padded at the episode start by repeating the first (as the training clips are)."""
    from perception.dataset import load_chunk

    history: list[tuple[float, float, float]] = []
    for chunk_path in episode.chunks:
        chunk = load_chunk(chunk_path)
        for k in range(chunk["images"].shape[0]):
            if max_frames is not None and len(history) >= max_frames:
                return
            x, y, h = (float(v) for v in chunk["ego_pose"][k][:3])
            history.append((x, y, h))
            yield len(history) - 1, chunk, k, ([history[0]] * 3 + history)[-3:]


def tracking_metrics(checkpoint: Path, data_dir: Path, split: str = "val", threads: int = 1, progress: bool = True,
                     max_frames_per_episode: int | None = None, tracker_config: TrackerConfig | None = None,
                     score_threshold: float = 0.3, feedback: bool = True) -> dict:
    """AMOTA/AMOTP/MOTA/IDS of the stack's perception (score_threshold as in the full stack) + tracker."""
    import torch

    from perception.dataset import read_manifest, split_episodes
    from perception.inference import FlowADPerception, fixed_partition_like
    from perception.evaluate import load_for_dataset
    from pipeline.full_stack import detections_to_world

    torch.set_num_threads(threads)
    model, _ = load_for_dataset(checkpoint, data_dir)
    perception = FlowADPerception(model, score_threshold=score_threshold, scene_features=False)
    _, episodes = read_manifest(data_dir)
    if split == "val":
        _, episodes = split_episodes(episodes, model.config.train.val_fraction, model.config.train.split_seed)
    tracker = Tracker(tracker_config or TrackerConfig())
    frames_scored: list[FrameObjects] = []
    vel_errors: list[float] = []
    vel_crossing: list[bool] = []
    vel_hits: list[int] = []
    vel_along: list[float] = []
    total = sum(min(e.frames, max_frames_per_episode or e.frames) for e in episodes)
    bar = tqdm(total=total, desc="open-loop tracking", unit="frame", disable=not progress)
    for n_ep, ep in enumerate(episodes):
        offset = 1_000_000 * n_ep  # ids restart every episode: keep them apart
        perception.reset()
        state = TrackerState()
        for _, chunk, k, poses in replay_frames(ep, max_frames_per_episode):
            x, y, h = poses[-1]
            if not feedback:  # the feedback ablation: a fixed partition (see perception.evaluate)
                poses = fixed_partition_like(poses)
            dets = perception.step(chunk["images"][k], chunk["intrinsics"][k], chunk["extrinsics"][k], poses, float(chunk["timestamp"][k]))
            ego = _Pose(x, y, h, chunk["ego_pose"][k][3])
            state, _ = tracker.step(state, detections_to_world(dets, ego, tracker.config.report_first_frame), 0.1)
            tracks = Tracker.reported(state)
            # Ground truth in the ego frame -> world, within range.
            mask = chunk["box_mask"][k]
            boxes = chunk["boxes"][k][mask]
            near = np.hypot(boxes[:, 0], boxes[:, 1]) <= RANGE_M
            boxes = boxes[near]
            c, s = np.cos(h), np.sin(h)
            gt_xy = np.stack([x + c * boxes[:, 0] - s * boxes[:, 1], y + s * boxes[:, 0] + c * boxes[:, 1]], axis=1) if len(boxes) else np.zeros((0, 2))
            hyp = [t for t in tracks if np.hypot(t.position[0] - x, t.position[1] - y) <= RANGE_M]
            if hyp and len(boxes):
                # boxes: (x, y, z, l, w, h, yaw, vx, vy, id) in the ego frame (sims.recorder)
                gt_v = np.stack([c * boxes[:, 7] - s * boxes[:, 8], s * boxes[:, 7] + c * boxes[:, 8]], axis=1)
                hyp_xy = np.array([t.position for t in hyp])  # (H, 2)
                dist = np.linalg.norm(hyp_xy[None, :, :] - gt_xy[:, None, :], axis=-1)  # (G, H)
                nearest = np.argmin(dist, axis=1)
                for g in np.where(dist[np.arange(len(boxes)), nearest] <= VELOCITY_MATCH_M)[0]:
                    track = hyp[nearest[g]]
                    if not track.velocity_known:  # a provisional track: its velocity is a prior
                        continue
                    vel_errors.append(float(np.hypot(*(track.velocity - gt_v[g]))))
                    vel_hits.append(track.hits)
                    speed = float(np.hypot(*gt_v[g]))
                    vel_along.append(float((track.position - gt_xy[g]) @ gt_v[g]) / speed if speed > 0 else np.nan)
                    vel_crossing.append(bool(is_crossing(boxes[g, 6], speed)))  # yaw in the ego frame
            frames_scored.append(
                FrameObjects(
                    gt_ids=boxes[:, 9].astype(int) + offset if len(boxes) else np.zeros(0, dtype=int),
                    gt_xy=gt_xy,
                    hyp_ids=np.array([t.track_id + offset for t in hyp], dtype=int),
                    hyp_xy=np.array([t.position for t in hyp]).reshape(-1, 2),
                    hyp_scores=np.array([t.score for t in hyp], dtype=float),
                )
            )
            bar.update(1)
    bar.close()
    return {**amota(frames_scored), "velocity_errors": velocity_errors(vel_errors, vel_crossing, vel_hits, vel_along)}
