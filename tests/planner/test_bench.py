"""The MPC benchmark runs and reports every key (no timing assertions: bench, not tests)."""

from __future__ import annotations

import math

from benchmarks.mpc_bench import run_mpc_bench
from planner.config import MpcConfig
from planner.synthetic import record_sequence
from tests.planner.conftest import make_config

KEYS = ("sqp_osqp_median_ms", "sqp_osqp_p95_ms", "ipopt_median_ms", "ipopt_p95_ms", "speedup_median", "speedup_p95",
        "objective_gap_rel", "max_violation", "problems")


def test_bench_reports_all_keys():
    cfg = make_config(MpcConfig())
    from planner.mpc import MpcPlanner

    problems = record_sequence(8, seed=5, planner=MpcPlanner(cfg))
    out = run_mpc_bench(problems, cfg)
    for k in KEYS:
        assert k in out and math.isfinite(out[k]), k
    assert out["problems"] == 8
    assert out["max_violation"] <= 1e-3
