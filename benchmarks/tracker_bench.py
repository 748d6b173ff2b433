"""Tracker step time on a synthetic highway scene: 20 cars, noisy detections, 10 Hz."""

from __future__ import annotations

import time

import numpy as np

from pipeline.tracker import Detection, Tracker, TrackerState


def run_tracker_bench(frames: int = 200, cars: int = 20, seed: int = 0) -> dict:
    rng = np.random.default_rng(seed)
    start = np.stack([rng.uniform(0, 150, cars), rng.integers(0, 4, cars) * 4.0], axis=1)
    speed = rng.uniform(18, 28, cars)
    tracker, state = Tracker(), TrackerState()
    times = []
    for k in range(frames):
        t = 0.1 * k
        dets = []
        for i in range(cars):
            if rng.random() < 0.1:
                continue  # missed detection
            x, y = start[i, 0] + speed[i] * t + rng.normal(0, 0.3), start[i, 1] + rng.normal(0, 0.2)
            fc = np.stack([x + speed[i] * 0.1 * np.arange(1, 31), np.full(30, y)], axis=1)[None].repeat(6, 0)
            dets.append(Detection(x, y, 0.0, 5.0, 2.0, speed[i] + rng.normal(0, 0.5), 0.0, 0.8, fc, np.full(6, 1 / 6)))
        t0 = time.perf_counter()
        state, _ = tracker.step(state, dets, 0.1)
        times.append(1e3 * (time.perf_counter() - t0))
    arr = np.asarray(times[10:])
    return {"median_ms": float(np.median(arr)), "p95_ms": float(np.percentile(arr, 95)), "objects": cars, "frames": frames}


def run_smoothing_bench(n: int = 200) -> dict:
    """ruckig smoothing of MPC-shaped plans (lane change with a speed change)."""
    from planner.smoothing import TrajectorySmoother
    from planner.types import Trajectory

    smoother = TrajectorySmoother()
    t = 0.1 * np.arange(31)
    times = []
    rng = np.random.default_rng(0)
    for _ in range(n):
        v0, dv = rng.uniform(10, 28), rng.uniform(-5, 3)
        v = np.clip(v0 + dv * t / 3, 0, None)
        x = np.concatenate([[0.0], np.cumsum(0.5 * (v[1:] + v[:-1]) * 0.1)])
        y = 4.0 * (1 - np.cos(np.pi * np.clip(t / 3, 0, 1))) / 2
        h = np.arctan2(np.gradient(y), np.gradient(x))
        traj = Trajectory(t, x, y, h, v, np.gradient(v, 0.1), np.zeros(31))
        t0 = time.perf_counter()
        smoother.smooth(traj, 0.0)
        times.append(1e3 * (time.perf_counter() - t0))
    arr = np.asarray(times)
    return {"median_ms": float(np.median(arr)), "p95_ms": float(np.percentile(arr, 95)), "plans": n}
