"""Open-loop evaluation (`egoflow open-loop`): run the per-frame perception over held-out episodes
of a recorded dataset exactly as at run time (FlowADPerception, cached history, executed poses
only) and compute the detection and motion parts of metrics.json (DESIGN.md).
"""

from __future__ import annotations

import argparse
import json
import warnings
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm import tqdm

from perception.dataset import ClipDataset, read_manifest, split_episodes
from perception.inference import FlowADPerception, fixed_partition_like
from perception.metrics import (FrameDetections, detection_metrics, lateral_column_bias, motion_metrics, range_bias_by_range,
                                recall_by_lateral_offset, recall_by_range)
from perception.model import FlowADModel, load_checkpoint


def collect_predictions(model: FlowADModel, episodes, *, score_threshold: float = 0.0,
                        max_frames_per_episode: int | None = None, progress: bool = True,
                        feedback: bool = True) -> list[FrameDetections]:
    """Predictions and ground truth for every frame of the episodes (in order, history cached).
    feedback=False feeds a straight-ahead history instead of the executed poses (a fixed
    partition start and sizes: the feedback ablation, as `perception.feedback = false` runs it)."""
    perc = FlowADPerception(model, score_threshold=score_threshold, scene_features=False)
    ds = ClipDataset(episodes, 1)
    frames: list[FrameDetections] = []
    total = sum(min(e.frames, max_frames_per_episode or e.frames) for e in episodes)
    bar = tqdm(total=total, desc="open-loop", disable=not progress, dynamic_ncols=True)
    for ei, ep in enumerate(episodes):
        perc.reset()
        poses: list[np.ndarray] = []
        n = min(ep.frames, max_frames_per_episode or ep.frames)
        for f in range(n):
            a = ds.frame_arrays(ei, f)
            poses.append(np.asarray(a["ego_pose"], dtype=np.float64)[:3])
            hist = [poses[0]] * max(0, 3 - len(poses)) + poses[-3:]
            if not feedback:
                hist = fixed_partition_like(hist)
            det = perc.step(a["images"], a["intrinsics"], a["extrinsics"], hist, float(a["timestamp"]))
            mask = a["box_mask"].astype(bool)
            frames.append(FrameDetections(
                pred_boxes=det.boxes[:, :9].astype(np.float64), pred_scores=det.boxes[:, 9].astype(np.float64),
                gt_boxes=a["boxes"][mask, :9].astype(np.float64), pred_traj=det.trajectories.astype(np.float64),
                gt_future=a["agent_future"][mask].astype(np.float64),
                gt_future_mask=a["agent_future_mask"][mask].astype(bool)))
            bar.update(1)
    bar.close()
    return frames


def evaluate(model: FlowADModel, data_dir: str | Path, *, split: str = "val", seed: int = 0,
             max_range_m: float = 50.0, score_threshold: float = 0.0, max_frames_per_episode: int | None = None,
             progress: bool = True, split_seed: int | None = None, feedback: bool = True) -> dict[str, Any]:
    """{"detection": {mAP, NDS, mATE, mASE, mAOE, mAVE, ...}, "motion": {minADE, minFDE, MR, ...}, "eval": {...}}.

    split: "val" (the episodes `train` held out: the model's train.split_seed, unless split_seed is
    given, and its val_fraction) or "all". seed: torch's seed.
    """
    _, episodes = read_manifest(data_dir)
    if split == "val":
        ss = model.config.train.split_seed if split_seed is None else split_seed
        _, episodes = split_episodes(episodes, model.config.train.val_fraction, ss)
    elif split != "all":
        raise ValueError(f"split must be 'val' or 'all', got {split!r}")
    if not episodes:
        raise ValueError(f"{data_dir}: no episodes in split {split!r}")
    torch.manual_seed(seed)
    frames = collect_predictions(model, episodes, score_threshold=score_threshold,
                                 max_frames_per_episode=max_frames_per_episode, progress=progress, feedback=feedback)
    det = detection_metrics(frames, max_range_m)
    mot = motion_metrics(frames, max_range_m)
    columns = model.anchor_columns()
    return {"detection": det, "motion": mot, "diagnostics": _diagnostics(frames, columns),
            "per_scenario": per_scenario_metrics(frames, episodes, max_range_m, max_frames_per_episode,
                                                 anchor_columns=columns),
            "eval": {"split": split, "episodes": [e.name for e in episodes], "frames": len(frames),
                     "max_range_m": max_range_m, "score_threshold": score_threshold, "seed": seed, "feedback": feedback}}


def _diagnostics(frames: list[FrameDetections], columns: tuple[float, float] | None) -> dict[str, Any]:
    out: dict[str, Any] = {"recall_by_range": recall_by_range(frames), "range_bias_by_range": range_bias_by_range(frames),
                           "recall_by_lateral_offset": recall_by_lateral_offset(frames)}
    if columns is not None:
        out["lateral_column_bias"] = lateral_column_bias(frames, columns[0], column_origin_m=columns[1])
    return out


def per_scenario_metrics(frames: list[FrameDetections], episodes, max_range_m: float,
                         max_frames_per_episode: int | None = None, *,
                         anchor_columns: tuple[float, float] | None = None) -> dict[str, Any]:
    """Detection and motion metrics over each scenario's episodes alone (frames in episode order,
    as collect_predictions returns them): {scenario: {detection, motion, diagnostics, frames, episodes}}.
    The held-out split mixes scenarios; targets such as "on held-out highway episodes" read here."""
    groups: dict[str, list[FrameDetections]] = {}
    names: dict[str, list[str]] = {}
    i = 0
    for ep in episodes:
        n = min(ep.frames, max_frames_per_episode or ep.frames)
        groups.setdefault(ep.scenario, []).extend(frames[i:i + n])
        names.setdefault(ep.scenario, []).append(ep.name)
        i += n
    if i != len(frames):
        raise ValueError(f"per-scenario split: {len(frames)} frames for episodes totalling {i}")
    return {sc: {"detection": detection_metrics(fr, max_range_m), "motion": motion_metrics(fr, max_range_m),
                 "diagnostics": _diagnostics(fr, anchor_columns), "frames": len(fr), "episodes": names[sc]}
            for sc, fr in sorted(groups.items())}


def load_for_dataset(checkpoint: str | Path, data_dir: str | Path) -> tuple[FlowADModel, dict[str, Any]]:
    """load_checkpoint, refusing a dataset recorded with another camera rig than its training data's."""
    manifest, _ = read_manifest(data_dir)
    source = f"{Path(data_dir) / 'manifest.json'}"
    if manifest.get("camera") is None:
        warnings.warn(f"{source} records no camera rig: its images are not checked against {checkpoint}'s training rig", stacklevel=2)
    return load_checkpoint(checkpoint, camera=manifest.get("camera") or {}, camera_source=source)


def evaluate_checkpoint(checkpoint: str | Path, data_dir: str | Path, out_dir: str | Path | None = None, *,
                        threads: int = 2, **kwargs: Any) -> dict[str, Any]:
    """Load a checkpoint, evaluate, and (with out_dir) write OUT/metrics.json."""
    torch.set_num_threads(threads)
    model, _ = load_for_dataset(checkpoint, data_dir)
    result = evaluate(model, data_dir, **kwargs)
    if out_dir is not None:
        out = Path(out_dir)
        out.mkdir(parents=True, exist_ok=True)
        path = out / "metrics.json"
        existing = json.loads(path.read_text()) if path.is_file() else {}
        existing.update(result)
        path.write_text(json.dumps(existing, indent=2))
    return result


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description="Open-loop detection and motion metrics")
    ap.add_argument("--checkpoint", required=True)
    ap.add_argument("--data", required=True)
    ap.add_argument("--out", required=True)
    ap.add_argument("--split", default="val", choices=["val", "all"])
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args(argv)
    res = evaluate_checkpoint(args.checkpoint, args.data, args.out, split=args.split, seed=args.seed,
                              threads=args.threads)
    print(json.dumps({"detection": {k: res["detection"][k] for k in ("mAP", "NDS", "mATE", "mAVE")},
                      "motion": res["motion"]}, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
