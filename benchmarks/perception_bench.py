"""Perception forward latency per frame: full FlowAD vs the all-off baseline, same run, one thread.

Each timed call is one `FlowADPerception.step` (six cameras, the T-frame history cached, so the
backbone runs once per frame) on random images with the default ring rig, after a warm-up; the
two models take turns frame by frame.
`run_perception_bench(n) -> {"flow_median_ms", "baseline_median_ms", "ratio", ...}`.
"""

from __future__ import annotations

import argparse
import json
import statistics
import time

import numpy as np
import torch

from perception.config import PerceptionConfig, baseline_config, load_config
from perception.geometry import make_camera_rig
from perception.inference import FlowADPerception
from perception.model import FlowADModel


def _inputs(perc: FlowADPerception, n: int, seed: int):
    """n frames of random images with the default ring rig and a gentle right curve (so the
    steering circle and the dynamic sizes are exercised), as `step` arguments."""
    m = perc.config.model
    intr, extr = make_camera_rig(m.num_cameras, m.image_height, m.image_width)
    intr, extr = intr.numpy(), extr.numpy()
    rng = np.random.default_rng(seed)
    frames = rng.integers(0, 256, size=(8, m.num_cameras, m.image_height, m.image_width, 3), dtype=np.uint8)
    hist = [(2.5 * i, 0.01 * i * i, 0.01 * i) for i in range(n)]
    for i in range(n):
        h = hist[max(0, i - 2): i + 1]
        yield frames[i % len(frames)], intr, extr, [h[0]] * (3 - len(h)) + h, 0.1 * i


def _timed_step(perc: FlowADPerception, args) -> float:
    t0 = time.perf_counter()
    perc.step(*args)
    return (time.perf_counter() - t0) * 1000


def run_perception_bench(n: int = 50, *, warmup: int = 10, threads: int = 1, seed: int = 0,
                         config: PerceptionConfig | None = None) -> dict[str, float]:
    """Median/p95 forward latency [ms] of the full model and the baseline, interleaved frame by frame.

    The two models step in turns on the same frames (each with its own history cache; which
    goes first alternates), so a burst of load on a shared machine hits both alike: timing one
    model's frames in a block and then the other's let bursts swing the ratio by 0.1 and more
    (measured). ratio = median(flow) / median(baseline); paired_ratio_median is the median over
    frames of each frame's own flow / baseline ratio."""
    prev = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        cfg = config or PerceptionConfig()
        torch.manual_seed(seed)
        # Detections only, as the `full` stack runs it (no learned-planner scene features).
        full = FlowADPerception(FlowADModel(cfg), score_threshold=0.0, scene_features=False)
        base = FlowADPerception(FlowADModel(baseline_config(cfg)), score_threshold=0.0, scene_features=False)
        full.reset()
        base.reset()
        tf, tb = [], []
        for i, args in enumerate(_inputs(full, warmup + n, seed)):
            pair = (full, base) if i % 2 == 0 else (base, full)
            times = {id(p): _timed_step(p, args) for p in pair}
            if i >= warmup:
                tf.append(times[id(full)])
                tb.append(times[id(base)])
        fm, bm = statistics.median(tf), statistics.median(tb)
        return {
            "flow_median_ms": round(fm, 3),
            "flow_p95_ms": round(float(np.percentile(tf, 95)), 3),
            "baseline_median_ms": round(bm, 3),
            "baseline_p95_ms": round(float(np.percentile(tb, 95)), 3),
            "ratio": round(fm / bm, 3),
            "paired_ratio_median": round(statistics.median(f / b for f, b in zip(tf, tb)), 3),
            "frames": len(tf),
            "threads": threads,
        }
    finally:
        torch.set_num_threads(prev)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--n", type=int, default=200)
    ap.add_argument("--config", default=None)
    args = ap.parse_args()
    cfg = load_config(args.config) if args.config else None
    print(json.dumps(run_perception_bench(args.n, config=cfg), indent=2))


if __name__ == "__main__":
    main()
