"""The perception benchmark runs and reports its keys (no timing assertions: see `egoflow bench`)."""

from __future__ import annotations

import dataclasses

from benchmarks.perception_bench import run_perception_bench
from perception.config import PerceptionConfig


def test_perception_bench_smoke():
    cfg = PerceptionConfig()
    cfg = cfg.replace(model=dataclasses.replace(cfg.model, num_queries=8, anchor_grid=(4, 2)))
    res = run_perception_bench(n=5, warmup=1, config=cfg)
    assert set(res) >= {"flow_median_ms", "baseline_median_ms", "ratio", "paired_ratio_median"}
    assert res["flow_median_ms"] > 0 and res["baseline_median_ms"] > 0 and res["frames"] == 5
