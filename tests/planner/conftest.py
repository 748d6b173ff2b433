"""Shared fixtures: planners are built once per module (CasADi construction ~0.3 s each) and
interpreted (compile_functions=False), so a fresh machine runs the tests without a 20 s compile."""

from __future__ import annotations

import dataclasses

import pytest

from planner.config import MpcConfig
from planner.mpc import MpcPlanner


def make_config(cfg: MpcConfig | None = None, **solver) -> MpcConfig:
    cfg = cfg if cfg is not None else MpcConfig()
    return dataclasses.replace(cfg, solver=dataclasses.replace(cfg.solver, compile_functions=False, **solver))


@pytest.fixture(scope="module")
def sqp_planner() -> MpcPlanner:
    return MpcPlanner(make_config(time_budget_ms=1e4))


@pytest.fixture(scope="module")
def ipopt_planner() -> MpcPlanner:
    return MpcPlanner(make_config(name="ipopt", time_budget_ms=1e4))
