"""Training and open-loop evaluation of the learned planner (planner.learned) on recorded logs.

The planner is trained after the perception, by imitation of the expert's executed future
(`ego_future`), on the frozen perception model's scene features. The features of every frame are
computed once (`cache_scene_features`) and training runs on the cache, which takes minutes on
the CPU. The held-out episodes are the perception's own (its train.val_fraction / split_seed), so
the open-loop planning metrics are measured on episodes neither model trained on.

`egoflow train-planner --perception CKPT --data DIR --out DIR` writes planner.pt, manifest.json,
losses.csv/png and metrics.json (the `planning` part of the open-loop contract).
"""

from __future__ import annotations

import csv
import json
import sys
import time
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm import tqdm

from pipeline.collect import ROUTE_KEY
from pipeline.open_loop import replay_frames
from pipeline.planning_metrics import planning_metrics
from pipeline.planning_metrics import EGO_LENGTH_M, EGO_WIDTH_M
from planner.learned import (COMMANDS, SCENE_KEYS, EgoPlanningHead, LearnedConfigFile, collision_rescore, command_group,
                             ego_status_from_poses, file_sha256, load_planner, planning_loss, save_planner)

FEATURE_KEYS = tuple(k for k in SCENE_KEYS if k != "ego_poses")  # the perception's part of the scene features


def require_expert_dataset(data_dir: Path) -> list:
    """The dataset's episodes, if an expert drove it (its motion is the imitation target); a
    perception-driven dataset (collect --expert full) is refused with a ValueError."""
    from perception.dataset import read_manifest
    from pipeline.collect import EXPERTS

    manifest, episodes = read_manifest(data_dir)
    driver = manifest.get("expert")
    if driver is not None and driver not in EXPERTS:
        raise ValueError(f"{data_dir}: driven by '{driver}', not an expert ({', '.join(EXPERTS)}): "
                         "its motion is no imitation target (perception training data only)")
    return episodes


def cache_scene_features(perception_checkpoint: Path, data_dir: Path, split: str, *, threads: int = 2,
                         progress: bool = True, max_frames: int | None = None, feedback: bool = True) -> dict[str, Any]:
    """Run the frozen perception over every frame of the split ('train', 'val' or 'all'), one
    frame at a time with the cached history, exactly as the stack runs it (each frame's backbone
    runs once; before an episode's third frame the history repeats frame 0, as in training).

    Returns tensors over frames F: the FEATURE_KEYS (region_flow None without flow), ego_poses
    (F, 3, 3) executed poses t-2..t relative to t, command (F,), ego_future (F, S, 3), valid (F,)
    (a full expert future and a real pose history), episode/frame (F,), ground-truth boxes
    (F, G, 10) / box_mask and agent_future (F, G, S, 2) / agent_future_mask for the collision
    metric, and the perception's own predictions for rescoring: det_xy (F, M, S, 2) most likely
    motion mode (ego frame), det_score (F, M), det_size (F, M, 2) length, width.
    max_frames: at most this many frames per episode (smoke runs). feedback=False: the perception
    sees a fixed partition (straight-ahead history), the planner's ego status still the executed
    poses, as the stack runs with perception.feedback = false.
    """
    from perception.dataset import split_episodes
    from perception.heads import decode_boxes
    from perception.inference import FlowADPerception, fixed_partition_like
    from perception.evaluate import load_for_dataset

    torch.set_num_threads(threads)
    model, _ = load_for_dataset(perception_checkpoint, data_dir)
    perception = FlowADPerception(model, score_threshold=0.0)
    episodes = require_expert_dataset(data_dir)
    if split != "all":
        train, val = split_episodes(episodes, model.config.train.val_fraction, model.config.train.split_seed)
        episodes = train if split == "train" else val
    if not episodes:
        raise ValueError(f"{data_dir}: no episodes in split '{split}'")
    S = model.config.model.motion_steps
    parts: dict[str, list[torch.Tensor]] = {}
    total = sum(min(e.frames, max_frames or e.frames) for e in episodes)
    bar = tqdm(total=total, desc=f"scene features ({split})", unit="frame", disable=not progress)
    for e_idx, ep in enumerate(episodes):
        perception.reset()
        for k_ep, chunk, k, poses in replay_frames(ep, max_frames):
            seen = poses if feedback else fixed_partition_like(poses)
            out = perception.forward_frame(chunk["images"][k], chunk["intrinsics"][k], chunk["extrinsics"][k], seen,
                                           float(chunk["timestamp"][k]))
            p = out["planning"]
            for name in FEATURE_KEYS:
                if p[name] is not None:
                    parts.setdefault(name, []).append(p[name].float())
            boxes = decode_boxes(out["boxes"][-1])  # (1, M, 9) metric
            best = out["mode_logits"].argmax(-1)  # (1, M)
            motion = torch.gather(out["motion"], 2, best[..., None, None, None].expand(-1, -1, 1, S, 2))[:, :, 0]
            parts.setdefault("det_xy", []).append(motion + boxes[..., None, :2])
            parts.setdefault("det_score", []).append(torch.sigmoid(out["logits"][-1]))
            parts.setdefault("det_size", []).append(boxes[..., 3:5])
            rel = np.stack(poses)
            rel[:, :2] -= rel[-1, :2]
            parts.setdefault("ego_poses", []).append(torch.from_numpy(rel).float()[None])
            parts.setdefault("valid", []).append(torch.tensor([k_ep >= 2 and k_ep + S < ep.frames]))
            parts.setdefault("episode", []).append(torch.tensor([e_idx]))
            parts.setdefault("frame", []).append(torch.tensor([k_ep]))
            parts.setdefault("command", []).append(torch.tensor([int(chunk["command"][k])]))
            for name in ("ego_future", "boxes", "box_mask", "agent_future", "agent_future_mask"):
                parts.setdefault(name, []).append(torch.from_numpy(np.asarray(chunk[name][k]))[None])
            if ROUTE_KEY in chunk:
                parts.setdefault("route", []).append(torch.from_numpy(np.asarray(chunk[ROUTE_KEY][k], dtype=np.float32))[None])
            bar.update(1)
    bar.close()
    cache = {k: torch.cat(v) for k, v in parts.items()}
    for name in ("ego_future", "agent_future"):
        cache[name] = cache[name].float()
    cache.setdefault("region_flow", None)
    cache.setdefault("route", None)
    cache["episode_names"] = [e.name for e in episodes]
    return cache


def _features(cache: dict[str, Any], idx: torch.Tensor) -> dict[str, torch.Tensor]:
    f = {k: cache[k][idx] for k in FEATURE_KEYS if cache.get(k) is not None}
    f["ego_poses"] = cache["ego_poses"][idx]
    if cache.get("route") is not None:
        f["route"] = cache["route"][idx]
    return f


def _groups(commands: torch.Tensor) -> torch.Tensor:
    return torch.tensor([command_group(COMMANDS[int(c)]) for c in commands], dtype=torch.long)


def predict_plans(head: EgoPlanningHead, cache: dict[str, Any], *, rescoring: bool, batch_size: int = 256,
                  min_agent_score: float = 0.3) -> np.ndarray:
    """The planned ego-frame positions (F, S, 2) for every cached frame: the commanded group's
    best-scored mode, after collision rescoring against the perception's own forecasts (no
    ground truth) when asked."""
    cfg = head.config
    F = cache["command"].shape[0]
    plans = []
    with torch.no_grad():
        for lo in range(0, F, batch_size):
            idx = torch.arange(lo, min(F, lo + batch_size))
            traj, scores = head(_features(cache, idx), cache["command"][idx].long())
            groups = _groups(cache["command"][idx])
            for j, i in enumerate(idx.tolist()):
                modes = traj[j, groups[j]].numpy()
                sc = scores[j, groups[j]].numpy()
                if rescoring:
                    keep = (cache["det_score"][i] >= min_agent_score).nonzero().flatten().tolist()
                    agents = [(cache["det_xy"][i, m].numpy(), float(cache["det_size"][i, m, 0]), float(cache["det_size"][i, m, 1]), 1.0) for m in keep]
                    sc = collision_rescore(modes, sc, agents, EGO_LENGTH_M, EGO_WIDTH_M, cfg.collision_margin_m, cfg.collision_penalty)
                plans.append(modes[int(np.argmax(sc))])
    return np.stack(plans)


def constant_velocity_plans(cache: dict[str, Any], num_steps: int, dt_s: float) -> np.ndarray:
    """The reference every learned planner should beat: keep the current speed and heading
    (from the executed poses), (F, S, 2) in the ego frame."""
    speed = 10.0 * ego_status_from_poses(cache["ego_poses"], dt_s)[:, 0].clamp_min(0.0).numpy()
    t = dt_s * np.arange(1, num_steps + 1)
    return np.stack([speed[:, None] * t, np.zeros((speed.size, num_steps))], axis=-1)


def evaluate_planner(head: EgoPlanningHead | None, cache: dict[str, Any], *, rescoring: bool | None = None,
                     plans: np.ndarray | None = None) -> dict[str, Any]:
    """Open-loop planning metrics on the cache's valid frames (see pipeline.planning_metrics),
    of the head's plans or of given `plans` (F, S, 2)."""
    valid = cache["valid"].numpy()
    if plans is None:
        rescoring = head.config.rescoring if rescoring is None else rescoring
        plans = predict_plans(head, cache, rescoring=rescoring)
    dt_s = head.config.dt_s if head is not None else 0.1
    return planning_metrics(
        plans[valid], cache["ego_future"].numpy()[valid, :, :2], cache["boxes"].numpy()[valid], cache["box_mask"].numpy()[valid],
        cache["agent_future"].numpy()[valid], cache["agent_future_mask"].numpy()[valid],
        episode=cache["episode"].numpy()[valid], frame=cache["frame"].numpy()[valid], command=cache["command"].numpy()[valid],
        dt_s=dt_s,
    )


def cached_scene_features(perception_checkpoint: Path, data_dir: Path, split: str, cache_dir: Path | None, **kwargs) -> dict[str, Any]:
    """cache_scene_features, kept in cache_dir (keyed by the perception file's hash, the dataset's
    manifest and the split) so that training several planner configs computes them once."""
    if cache_dir is None:
        return cache_scene_features(perception_checkpoint, data_dir, split, **kwargs)
    import hashlib

    # Only the options that change the features enter the key (threads and progress do not).
    shaping = {k: v for k, v in kwargs.items() if k not in ("threads", "progress")}
    key = hashlib.sha256((file_sha256(perception_checkpoint) + (Path(data_dir) / "manifest.json").read_text() + split
                          + repr(sorted(shaping.items()))).encode()).hexdigest()[:16]
    path = Path(cache_dir) / f"features_{split}_{key}.pt"
    if path.is_file():
        from perception.evaluate import load_for_dataset

        load_for_dataset(perception_checkpoint, data_dir)  # a cache hit must not skip the rig check
        return torch.load(path, weights_only=False)
    cache = cache_scene_features(perception_checkpoint, data_dir, split, **kwargs)
    path.parent.mkdir(parents=True, exist_ok=True)
    torch.save(cache, path.with_suffix(".tmp"))
    path.with_suffix(".tmp").replace(path)
    return cache


def train_planner(perception_checkpoint: Path, data_dir: Path, out_dir: Path, config: LearnedConfigFile, *, seed: int = 0,
                  threads: int = 2, progress: bool = True, command: str | None = None, max_frames: int | None = None,
                  cache_dir: Path | None = None) -> dict[str, Any]:
    """Cache features, train the head, evaluate on the held-out split, write the checkpoint."""
    torch.manual_seed(seed)
    np.random.seed(seed)
    # Here, not only where features are computed: with them cached, the head trained on torch's
    # default thread count, and two trainings side by side on two cores oversubscribed them
    # (over 4x slower than one thread each).
    torch.set_num_threads(threads)
    if not Path(perception_checkpoint).is_file():
        raise ValueError(f"--perception {perception_checkpoint}: no such file")
    require_expert_dataset(data_dir)  # before anything is written
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    opts = {"max_frames": max_frames} if max_frames is not None else {}
    train_cache = cached_scene_features(perception_checkpoint, data_dir, "train", cache_dir, threads=threads, progress=progress, **opts)
    val_cache = cached_scene_features(perception_checkpoint, data_dir, "val", cache_dir, threads=threads, progress=progress, **opts)
    cache_s = time.perf_counter() - t0
    has_flow = train_cache.get("region_flow") is not None
    if config.planner.use_route and train_cache.get("route") is None:
        raise ValueError(f"{data_dir}: the dataset has no '{ROUTE_KEY}' arrays (recorded before routes were; re-run egoflow collect), "
                         "or train with planner.use_route = false")
    C = train_cache["regions"].shape[-1]
    pc = config.planner
    if pc.embed_dim != C:
        raise ValueError(f"planner.embed_dim = {pc.embed_dim} but the perception's features have {C} channels")
    head = EgoPlanningHead(pc, has_flow)
    tc = config.train
    opt = torch.optim.AdamW(head.parameters(), lr=tc.lr, weight_decay=tc.weight_decay)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, tc.steps)
    train_idx = torch.nonzero(train_cache["valid"]).flatten()
    if train_idx.numel() == 0:
        raise ValueError(f"{data_dir}: no training frame has a full 3 s expert future")
    gen = torch.Generator().manual_seed(seed)
    groups_all = _groups(train_cache["command"])
    csv_path = out / "losses.csv"
    t1 = time.perf_counter()
    with open(csv_path, "w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=["step", "lr", "planning_l1", "planning_cls", "total"])
        writer.writeheader()
        bar = tqdm(range(1, tc.steps + 1), desc="train planner", disable=not progress, dynamic_ncols=True)
        head.train()
        for step in bar:
            idx = train_idx[torch.randint(train_idx.numel(), (tc.batch_size,), generator=gen)]
            traj, scores = head(_features(train_cache, idx), train_cache["command"][idx].long())
            losses = planning_loss(traj, scores, train_cache["ego_future"][idx, :, :2], groups_all[idx], tc.cls_weight)
            total = sum(losses.values())
            opt.zero_grad(set_to_none=True)
            total.backward()
            torch.nn.utils.clip_grad_norm_(head.parameters(), tc.grad_clip)
            opt.step()
            sched.step()
            if step % 25 == 0 or step == tc.steps:
                row = {"step": step, "lr": sched.get_last_lr()[0], "total": total.item(), **{k: v.item() for k, v in losses.items()}}
                writer.writerow(row)
                bar.set_postfix(l1=f"{row['planning_l1']:.3f}")
    head.eval()
    train_s = time.perf_counter() - t1
    from perception.train import plot_losses

    plot_losses(csv_path, out / "losses.png")
    metrics = {"planning": evaluate_planner(head, val_cache), "planning_no_rescoring": evaluate_planner(head, val_cache, rescoring=False),
               "planning_constant_velocity": evaluate_planner(None, val_cache, plans=constant_velocity_plans(val_cache, pc.num_steps, pc.dt_s))}
    sha = file_sha256(perception_checkpoint)
    summary = {
        "perception_checkpoint": str(perception_checkpoint), "perception_sha256": sha, "has_flow": has_flow,
        "seed": seed, "threads": threads, "steps": tc.steps, "cache_s": round(cache_s, 1), "train_s": round(train_s, 1),
        "train_frames": int(train_idx.numel()), "val_frames": int(val_cache["valid"].sum()),
        "train_episodes": train_cache["episode_names"], "val_episodes": val_cache["episode_names"],
        "parameters": sum(p.numel() for p in head.parameters()), "data_dir": str(data_dir),
        "command": command or " ".join(sys.argv), "config": {"planner": asdict(pc), "train": asdict(tc)},
    }
    save_planner(out / "planner.pt", head, perception_sha256=sha, extra=summary)
    (out / "metrics.json").write_text(json.dumps(metrics, indent=2))
    manifest = {**summary, "model_file": "planner.pt", "size_bytes": (out / "planner.pt").stat().st_size, "metrics": metrics}
    (out / "manifest.json").write_text(json.dumps(manifest, indent=2))
    return manifest


def open_loop_planning(perception_checkpoint: Path, planner_checkpoint: Path, data_dir: Path, *, split: str = "val",
                       threads: int = 2, progress: bool = True, feedback: bool = True) -> dict[str, Any]:
    """The `planning` part of egoflow open-loop's metrics.json for a (perception, planner) pair."""
    head, _ = load_planner(planner_checkpoint, perception_checkpoint=perception_checkpoint)
    cache = cache_scene_features(perception_checkpoint, data_dir, split, threads=threads, progress=progress, feedback=feedback)
    return {**evaluate_planner(head, cache), "feedback": feedback}
