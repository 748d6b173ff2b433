"""The perception benchmark runs and reports its keys (no timing assertions: see `egoflow bench`)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from benchmarks.perception_bench import bench_inputs, interleaved_latencies, paired_ratio_interval, run_perception_bench
from perception.config import PerceptionConfig
from perception.model import FlowADModel

KEYS = {"flow_median_ms", "baseline_median_ms", "ratio", "paired_ratio_median", "paired_ratio_ci95", "frames", "weights",
        "images"}


def _small_config() -> PerceptionConfig:
    cfg = PerceptionConfig()
    return cfg.replace(model=dataclasses.replace(cfg.model, num_queries=8, anchor_grid=(4, 2)))


def test_perception_bench_random_weights_on_noise():
    res = run_perception_bench(n=5, warmup=1, config=_small_config(), weights="random", images="noise")
    assert set(res) >= KEYS
    assert res["flow_median_ms"] > 0 and res["baseline_median_ms"] > 0 and res["frames"] == 5
    assert (res["weights"], res["images"]) == ("random", "noise")


def test_perception_bench_default_is_shipped_checkpoints_on_rendered_frames():
    res = run_perception_bench(n=3, warmup=1)
    assert (res["weights"], res["images"], res["frames"]) == ("shipped", "rendered", 3)
    assert res["ratio"] > 0


def test_rendered_frames_are_real_scenes_with_a_moving_ego():
    frames = bench_inputs(PerceptionConfig(), 4, seed=0)
    images, intr, extr, history, t = frames[3]
    assert images.shape == (6, 64, 128, 3) and intr.shape == (6, 3, 3) and len(history) == 3
    assert images.std() > 5  # a rendered road and cars, not a blank frame
    assert history[-1][0] > history[0][0] and t == pytest.approx(0.3)


def test_interleaved_latencies_reports_every_model_after_warmup():
    cfg = _small_config()
    models = {"a": FlowADModel(cfg), "b": FlowADModel(cfg), "c": FlowADModel(cfg)}
    times = interleaved_latencies(models, bench_inputs(cfg, 5, seed=0, images="noise"), warmup=2)
    assert {k: len(v) for k, v in times.items()} == {"a": 3, "b": 3, "c": 3}
    assert all(ms > 0 for v in times.values() for ms in v)


def test_bench_rejects_bad_arguments():
    with pytest.raises(ValueError, match="random weights only"):
        run_perception_bench(n=1, config=_small_config())
    with pytest.raises(ValueError, match="weights"):
        run_perception_bench(n=1, weights="trained")
    with pytest.raises(ValueError, match="n >= 1"):
        run_perception_bench(n=0)
    with pytest.raises(ValueError, match="images"):
        bench_inputs(PerceptionConfig(), 1, seed=0, images="video")
    tiny = PerceptionConfig()
    tiny = tiny.replace(model=dataclasses.replace(tiny.model, image_height=32))
    with pytest.raises(ValueError, match="default rig"):
        bench_inputs(tiny, 1, seed=0)


def test_paired_ratio_interval_brackets_the_median_and_widens_with_noise():
    base = [20.0] * 60
    assert paired_ratio_interval([24.0] * 60, base) == pytest.approx((1.2, 1.2))  # no noise: a point
    rng = np.random.default_rng(1)
    noisy = list(24.0 * (1 + 0.05 * rng.standard_normal(60)))
    lo, hi = paired_ratio_interval(noisy, base, seed=0)
    med = float(np.median(np.asarray(noisy) / 20.0))
    assert lo < med < hi and hi - lo > 0.005
    assert paired_ratio_interval(noisy, base, seed=0) == (lo, hi)  # seeded: the same numbers
    # Load that lasts several frames (AR(1) noise, 0.9 from frame to frame): blocks keep its
    # runs together, so the interval is wider than resampling single frames makes it
    # (on this series: 0.029 against 0.010).
    e = np.zeros(200)
    for i in range(1, 200):
        e[i] = 0.9 * e[i - 1] + 0.02 * rng.standard_normal()
    slow = list(24.0 * (1 + e))
    width = {b: np.ptp(paired_ratio_interval(slow, [20.0] * 200, block=b)) for b in (1, 10)}
    assert width[10] > 1.5 * width[1]
    with pytest.raises(ValueError, match="equally many"):
        paired_ratio_interval([1.0, 2.0], [1.0])
