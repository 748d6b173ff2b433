"""The planner protocol, for every planner egoflow ships: `reset()`, then `plan(PlanningInput)`
returns a PlanResult with a typed status and a finite trajectory of at least 3 s at 0.1 s --
on ordinary inputs and on bad ones (NaN ego state, no obstacles, an obstacle on top of the ego,
a command toward a lane that does not exist), never an exception."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from planner.idm import IdmConfig, IdmPlanner
from planner.learned import EgoPlanningHead, LearnedPlanner, LearnedPlannerConfig
from planner.mpc import MpcPlanner
from planner.synthetic import constant_velocity_obstacle, lane_input, straight_lanes
from planner.types import CommandKind, EgoState, Planner, PlanResult, PlanStatus
from tests.planner.conftest import make_config

LANES = straight_lanes(3)


def scene_features(seed: int = 0, speed: float = 20.0) -> dict:
    """Features shaped like the shipped perception's (W = 24 regions, M = 49 queries, C = 64)."""
    g = torch.Generator().manual_seed(seed)
    poses = np.array([[-2 * speed * 0.1, 0.0, 0.0], [-speed * 0.1, 0.0, 0.0], [0.0, 0.0, 0.0]])
    return {"regions": torch.randn(1, 24, 64, generator=g), "region_flow": torch.randn(1, 24, 64, generator=g),
            "agent_queries": torch.randn(1, 49, 64, generator=g), "agent_boxes": torch.randn(1, 49, 10, generator=g),
            "agent_logits": torch.randn(1, 49, generator=g), "ego_poses": poses}


def _learned() -> LearnedPlanner:
    torch.manual_seed(0)
    return LearnedPlanner(EgoPlanningHead(LearnedPlannerConfig(), has_flow=True))


def _hybrid():
    from planner.hybrid import HybridPlanner

    return HybridPlanner(_learned(), MpcPlanner(make_config(time_budget_ms=1e4)))


PLANNERS = {
    "idm": lambda: IdmPlanner(IdmConfig()),
    "mpc": lambda: MpcPlanner(make_config(time_budget_ms=1e4)),
    "learned": _learned,
    "hybrid": _hybrid,
}


@pytest.fixture(scope="module", params=sorted(PLANNERS))
def planner(request) -> Planner:
    return PLANNERS[request.param]()


def _inp(ego=None, obstacles=(), command=CommandKind.KEEP_LANE, t=0.0):
    ego = ego or EgoState(0.0, 4.0, 0.0, 20.0)
    inp = lane_input(t, ego, tuple(obstacles), LANES, command)
    return dataclasses.replace(inp, features=scene_features())


def _with_features(**changes):
    f = scene_features()
    f.update(changes)
    return dataclasses.replace(_inp(), features=f)


CASES = {
    "free road": lambda: _inp(),
    "traffic ahead": lambda: _inp(obstacles=[constant_velocity_obstacle(1, 30.0, 4.0, 15.0), constant_velocity_obstacle(2, 10.0, 8.0, 22.0)]),
    "change left": lambda: _inp(command=CommandKind.CHANGE_LEFT),
    "no obstacles": lambda: _inp(obstacles=()),
    "nan ego": lambda: _inp(EgoState(float("nan"), 4.0, 0.0, 20.0)),
    "overlapping obstacle": lambda: _inp(obstacles=[constant_velocity_obstacle(42, 1.0, 4.5, 20.0)]),
    "lane that does not exist": lambda: _inp(EgoState(0.0, 0.0, 0.0, 20.0), command=CommandKind.CHANGE_LEFT),
    "standing still": lambda: _inp(EgoState(0.0, 4.0, 0.0, 0.0)),
    # Malformed scene features (only the learned planner reads them; the others must not care).
    "features of the wrong type": lambda: _with_features(regions="not a tensor"),
    "ragged ego poses": lambda: _with_features(ego_poses=[[0, 0, 0], [1, 0], [2, 0, 0]]),
    "huge feature values": lambda: _with_features(regions=torch.full((1, 24, 64), 1e30)),
    "wrong feature width": lambda: _with_features(regions=torch.zeros(1, 24, 7)),
    "no features": lambda: dataclasses.replace(_inp(), features=None),
}


def test_planner_implements_the_protocol(planner):
    assert isinstance(planner, Planner)
    assert isinstance(planner.name, str) and planner.name


@pytest.mark.parametrize("case", sorted(CASES))
def test_plan_returns_typed_status_and_safe_trajectory(planner, case):
    planner.reset()
    res = planner.plan(CASES[case]())
    assert isinstance(res, PlanResult)
    assert isinstance(res.status, PlanStatus)
    traj = res.trajectory
    assert traj.horizon_s >= 3.0 - 1e-9
    assert abs(traj.dt_s - 0.1) < 1e-9
    assert traj.is_finite()
    assert np.all(traj.speed >= -1e-6)
    if case == "nan ego":
        assert res.status is PlanStatus.INVALID_INPUT
        assert res.stats.reason
    if res.status is not PlanStatus.OK:
        assert res.stats.reason, "a non-OK status says why"
