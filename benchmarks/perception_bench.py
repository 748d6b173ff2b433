"""Perception forward latency per frame: full FlowAD vs the all-off baseline, same run, one thread.

Each timed call is one `FlowADPerception.step` (six cameras, the T-frame history cached, so the
backbone runs once per frame) on random images with the default ring rig, after a warm-up.
`run_perception_bench(n) -> {"flow_median_ms", "baseline_median_ms", "ratio", ...}`.
"""

from __future__ import annotations

import argparse
import json
import math
import statistics
import time

import numpy as np
import torch

from perception.config import PerceptionConfig, baseline_config, load_config
from perception.geometry import make_camera_rig
from perception.inference import FlowADPerception
from perception.model import FlowADModel


def _time_steps(perc: FlowADPerception, n: int, warmup: int, seed: int) -> list[float]:
    m = perc.config.model
    intr, extr = make_camera_rig(m.num_cameras, m.image_height, m.image_width)
    intr, extr = intr.numpy(), extr.numpy()
    rng = np.random.default_rng(seed)
    frames = rng.integers(0, 256, size=(8, m.num_cameras, m.image_height, m.image_width, 3), dtype=np.uint8)
    perc.reset()
    times = []
    hist = []
    for i in range(warmup + n):
        # A gentle right curve so the steering circle and dynamic sizes are exercised.
        hdg = 0.01 * i
        hist.append((2.5 * i, 0.01 * i * i, hdg))
        t0 = time.perf_counter()
        perc.step(frames[i % len(frames)], intr, extr, hist[-3:] if len(hist) >= 3 else [hist[0]] * (3 - len(hist)) + hist, 0.1 * i)
        dt = (time.perf_counter() - t0) * 1000
        if i >= warmup:
            times.append(dt)
    return times


def run_perception_bench(n: int = 50, *, warmup: int = 10, threads: int = 1, seed: int = 0,
                         config: PerceptionConfig | None = None) -> dict[str, float]:
    """Median/p95 forward latency [ms] of the full model and the baseline, interleaved in one run."""
    prev = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        cfg = config or PerceptionConfig()
        torch.manual_seed(seed)
        # Detections only, as the `full` stack runs it (no learned-planner scene features).
        full = FlowADPerception(FlowADModel(cfg), score_threshold=0.0, scene_features=False)
        base = FlowADPerception(FlowADModel(baseline_config(cfg)), score_threshold=0.0, scene_features=False)
        # Interleave rounds so drift in machine load hits both equally.
        tf, tb = [], []
        rounds = 5
        per = max(1, math.ceil(n / rounds))
        for r in range(rounds):
            tf += _time_steps(full, per, warmup if r == 0 else 3, seed)
            tb += _time_steps(base, per, warmup if r == 0 else 3, seed)
        fm, bm = statistics.median(tf), statistics.median(tb)
        return {
            "flow_median_ms": round(fm, 3),
            "flow_p95_ms": round(float(np.percentile(tf, 95)), 3),
            "baseline_median_ms": round(bm, 3),
            "baseline_p95_ms": round(float(np.percentile(tb, 95)), 3),
            "ratio": round(fm / bm, 3),
            "frames": len(tf),
            "threads": threads,
        }
    finally:
        torch.set_num_threads(prev)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--n", type=int, default=50)
    ap.add_argument("--config", default=None)
    args = ap.parse_args()
    cfg = load_config(args.config) if args.config else None
    print(json.dumps(run_perception_bench(args.n, config=cfg), indent=2))


if __name__ == "__main__":
    main()
