"""Perception forward latency per frame: full FlowAD vs the all-off baseline, same run, one thread.

Each timed call is one `FlowADPerception.step` (six cameras, the T-frame history cached, so the
backbone runs once per frame), after a warm-up; the two models take turns frame by frame.
By default the models are the shipped checkpoints and the frames are the camera rig's renders of
a real highway-env scene, which is what the `full` stack runs (the decoder gathers features where
the queries' boxes project, and those depend on the weights and the images; measured, the ratio
came out the same, 1.215 vs 1.211, with random weights on noise images). `weights="random"` /
`images="noise"` time an untrained config without the simulator (the smoke test does).
`run_perception_bench(n) -> {"flow_median_ms", "baseline_median_ms", "ratio", ...}`.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import statistics
import time
from pathlib import Path

import numpy as np
import torch

from perception.config import PerceptionConfig, baseline_config, load_config
from perception.geometry import make_camera_rig
from perception.inference import FlowADPerception
from perception.model import FlowADModel, load_checkpoint

REPO_ROOT = Path(__file__).resolve().parent.parent
SHIPPED = (REPO_ROOT / "checkpoints/flowad/model.pt", REPO_ROOT / "checkpoints/baseline/model.pt")


def _noise_inputs(config: PerceptionConfig, n: int, seed: int):
    """n frames of random images with the default ring rig along a gentle right curve (so the
    steering circle and the dynamic sizes are exercised), as `step` arguments."""
    m = config.model
    intr, extr = make_camera_rig(m.num_cameras, m.image_height, m.image_width)
    intr, extr = intr.numpy(), extr.numpy()
    rng = np.random.default_rng(seed)
    frames = rng.integers(0, 256, size=(8, m.num_cameras, m.image_height, m.image_width, 3), dtype=np.uint8)
    hist = [(2.5 * i, 0.01 * i * i, 0.01 * i) for i in range(n)]
    return [(frames[i % len(frames)], intr, extr, _history(hist, i), 0.1 * i) for i in range(n)]


def _history(poses: list[tuple[float, float, float]], i: int) -> list[tuple[float, float, float]]:
    h = poses[max(0, i - 2): i + 1]
    return [h[0]] * (3 - len(h)) + h


def _rendered_inputs(n: int, seed: int):
    """n frames of a highway-env scene (highway-v0, reset(seed)) rendered by the default camera
    rig, the traffic moved at constant velocity and the ego weaving gently across its lane (a
    heading swing of +-0.03 rad every 4 s, as in a lane change), so the partition's start point
    and sizes change from frame to frame as they do in closed loop."""
    from benchmarks.camera_bench import highway_scene
    from sims.camera import CameraRig, CameraRigConfig

    network, ego, others = highway_scene(seed=seed)
    rig = CameraRig(CameraRigConfig())
    rig.prepare(network)
    x, y, h0, v = ego.x, ego.y, ego.heading, max(ego.speed, 1.0)
    poses, out = [], []
    for k in range(n):
        t = 0.1 * k
        heading = h0 + 0.03 * np.sin(2 * np.pi * t / 4.0)
        if k:
            x, y = x + v * 0.1 * np.cos(heading), y + v * 0.1 * np.sin(heading)
        poses.append((float(x), float(y), float(heading)))
        ego_k = dataclasses.replace(ego, x=float(x), y=float(y), heading=float(heading))
        others_k = tuple(dataclasses.replace(o, x=o.x + o.vx * t, y=o.y + o.vy * t) for o in others)
        frame = rig.render(ego_k, others_k, time_s=t)
        out.append((frame.images, frame.intrinsics, frame.extrinsics, _history(poses, k), t))
    return out


def _timed_step(perc: FlowADPerception, args) -> float:
    t0 = time.perf_counter()
    perc.step(*args)
    return (time.perf_counter() - t0) * 1000


def uses_default_rig(config: PerceptionConfig) -> bool:
    """Whether the model sees the default camera rig's frames (six 64 x 128 cameras), which the
    rendered bench frames are."""
    m = config.model
    return (m.image_height, m.image_width, m.num_cameras) == (64, 128, 6)


def bench_inputs(config: PerceptionConfig, n: int, seed: int, images: str = "rendered") -> list[tuple]:
    """n frames as `FlowADPerception.step` arguments: "rendered" (a highway-env scene through the
    default rig; the config must be the default rig's) or "noise" (random images, any rig)."""
    if images not in ("rendered", "noise"):
        raise ValueError(f"images must be 'rendered' or 'noise', got {images!r}")
    if images == "rendered" and not uses_default_rig(config):
        raise ValueError("rendered images are the default rig's (six 64 x 128 cameras); use images='noise' for this config")
    return _rendered_inputs(n, seed) if images == "rendered" else _noise_inputs(config, n, seed)


def interleaved_latencies(models: dict[str, FlowADModel], frames: list[tuple], warmup: int) -> dict[str, list[float]]:
    """Per-frame latency [ms] of each model's `FlowADPerception.step` (detections only, as the
    `full` stack runs it), the models taking turns frame by frame (each with its own history
    cache; the order rotates every frame), so a burst of load on a shared machine hits all of
    them alike. The first `warmup` frames are stepped but not reported."""
    percs = {k: FlowADPerception(m, score_threshold=0.0, scene_features=False) for k, m in models.items()}
    names = list(percs)
    times: dict[str, list[float]] = {k: [] for k in names}
    for p in percs.values():
        p.reset()
    for i, args in enumerate(frames):
        order = names[i % len(names):] + names[: i % len(names)]
        step_ms = {k: _timed_step(percs[k], args) for k in order}
        if i >= warmup:
            for k in names:
                times[k].append(step_ms[k])
    return times


def paired_ratio_interval(flow_ms: list[float], baseline_ms: list[float], *, seed: int = 0, block: int = 10,
                          resamples: int = 2000, level: float = 0.95) -> tuple[float, float]:
    """Percentile interval (level) of the median per-frame ratio flow / baseline, by a moving-block
    bootstrap over frames (blocks of `block` consecutive frames, seeded). Why blocks: load on a
    shared machine comes in bursts that span several frames, so single frames are not independent
    draws and resampling them one by one would make the interval too narrow."""
    if len(flow_ms) != len(baseline_ms) or not flow_ms:
        raise ValueError(f"need equally many flow and baseline times (>= 1), got {len(flow_ms)} and {len(baseline_ms)}")
    r = np.asarray(flow_ms, float) / np.asarray(baseline_ms, float)
    n = r.size
    b = max(1, min(block, n))
    rng = np.random.default_rng(seed)
    starts = rng.integers(0, n - b + 1, size=(resamples, -(-n // b)))
    idx = (starts[..., None] + np.arange(b)).reshape(resamples, -1)[:, :n]
    medians = np.median(r[idx], axis=1)
    tail = 100 * (1 - level) / 2
    return float(np.percentile(medians, tail)), float(np.percentile(medians, 100 - tail))


def run_perception_bench(n: int = 50, *, warmup: int = 10, threads: int = 1, seed: int = 0,
                         config: PerceptionConfig | None = None, weights: str = "shipped",
                         images: str = "rendered") -> dict[str, float | str]:
    """Median/p95 forward latency [ms] of the full model and the baseline, interleaved frame by frame.

    weights: "shipped" (checkpoints/flowad and checkpoints/baseline; `config` must then be None)
    or "random" (FlowADModel(config) and its all-off baseline, seeded); images: "rendered" (a
    highway-env scene through the camera rig) or "noise". The two models step in turns on the
    same frames (each with its own history cache; which goes first alternates), so a burst of
    load on a shared machine hits both alike: timing one model's frames in a block and then the
    other's let bursts swing the ratio by 0.1 and more (measured). ratio = median(flow) /
    median(baseline); paired_ratio_median is the median over frames of each frame's own
    flow / baseline ratio, paired_ratio_ci95 its 95 % moving-block bootstrap interval
    (`paired_ratio_interval`): how far the run's own frame-to-frame noise moves it."""
    if weights not in ("shipped", "random"):
        raise ValueError(f"weights must be 'shipped' or 'random', got {weights!r}")
    if n < 1 or warmup < 0:
        raise ValueError(f"need n >= 1 timed frames and warmup >= 0, got n={n}, warmup={warmup}")
    if weights == "shipped" and config is not None:
        raise ValueError("a config applies to random weights only (the shipped checkpoints carry their own)")
    prev = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        torch.manual_seed(seed)
        if weights == "shipped":
            flow_model, base_model = (load_checkpoint(p)[0] for p in SHIPPED)
        else:
            cfg = config or PerceptionConfig()
            flow_model, base_model = FlowADModel(cfg), FlowADModel(baseline_config(cfg))
        frames = bench_inputs(flow_model.config, warmup + n, seed, images)
        times = interleaved_latencies({"flow": flow_model, "baseline": base_model}, frames, warmup)
        tf, tb = times["flow"], times["baseline"]
        fm, bm = statistics.median(tf), statistics.median(tb)
        return {
            "flow_median_ms": round(fm, 3),
            "flow_p95_ms": round(float(np.percentile(tf, 95)), 3),
            "baseline_median_ms": round(bm, 3),
            "baseline_p95_ms": round(float(np.percentile(tb, 95)), 3),
            "ratio": round(fm / bm, 3),
            "paired_ratio_median": round(statistics.median(f / b for f, b in zip(tf, tb)), 3),
            "paired_ratio_ci95": [round(x, 3) for x in paired_ratio_interval(tf, tb, seed=seed)],
            "frames": len(tf),
            "threads": threads,
            "weights": weights,
            "images": images,
        }
    finally:
        torch.set_num_threads(prev)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=200)
    ap.add_argument("--config", default=None, help="a perception TOML (random weights)")
    ap.add_argument("--weights", choices=("shipped", "random"), default=None, help="default: shipped, random with --config")
    ap.add_argument("--images", choices=("rendered", "noise"), default="rendered")
    args = ap.parse_args()
    try:
        cfg = load_config(args.config) if args.config else None
        weights = args.weights or ("random" if cfg is not None else "shipped")
        res = run_perception_bench(args.n, config=cfg, weights=weights, images=args.images)
    except (ValueError, FileNotFoundError) as e:
        ap.error(str(e))  # one line, exit 2
    print(json.dumps(res, indent=2))


if __name__ == "__main__":
    main()
