"""The hybrid planner's seam: the MPC starts from another planner's trajectory only when that
starts lower than its own warm start."""

from __future__ import annotations

import numpy as np

from planner.mpc import MpcPlanner
from planner.synthetic import constant_velocity_obstacle, lane_input, straight_lanes
from planner.types import CommandKind, EgoState, PlanStatus, braking_trajectory
from tests.planner.conftest import make_config


def test_mpc_takes_a_good_proposal_and_refuses_a_bad_one():
    lanes = straight_lanes(3)
    inp = lane_input(0.0, EgoState(0.0, 4.0, 0.0, 20.0), (constant_velocity_obstacle(1, 40.0, 4.0, 12.0),), lanes, CommandKind.CHANGE_LEFT)
    mpc = MpcPlanner(make_config(time_budget_ms=1e4))
    alone = mpc.plan(inp)
    assert alone.status is PlanStatus.OK
    mpc.reset()
    seeded = mpc.plan(inp, proposal=alone.trajectory)  # the optimum itself: starts lower than a cold guess
    assert seeded.status is PlanStatus.OK
    assert "started from the proposal" in seeded.stats.reason
    assert np.abs(seeded.trajectory.y - alone.trajectory.y).max() < 0.3
    mpc.reset()
    bad = mpc.plan(inp, proposal=braking_trajectory(inp.ego, 3.0, 0.1, 8.0))
    assert bad.status is PlanStatus.OK
    assert "proposal started higher: not used" in bad.stats.reason
