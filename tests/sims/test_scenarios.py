"""Every scenario: resets with a continuous ego at 10 Hz, keeps speed >= 0, is deterministic,
and does not leak intersection's IDM class attributes into other scenarios."""

import numpy as np
import pytest
from highway_env.vehicle.behavior import IDMVehicle

from sims.roads import vehicle_state_from
from sims.runner import run_episode
from sims.scenarios import SCENARIOS, ScenarioEpisode, UnknownScenarioError, get_scenario, scenario_names
from sims.types import AgentOutput, CommandKind, Control, PlannedPath

REQUIRED = {"highway", "highway-dense", "merge", "roundabout", "intersection-left", "intersection-straight", "intersection-right", "exit"}


class ConstantAgent:
    """Applies one fixed control; its plan is a straight line (enough for the runner)."""

    name = "constant"
    privileged = False
    needs_sensors = False

    def __init__(self, accel, steer=0.0):
        self.accel, self.steer = accel, steer

    def reset(self, info):
        self.info = info

    def act(self, obs):
        t = np.arange(31) * obs.dt_s
        e = obs.ego
        assert obs.others is None, "a non-privileged agent must not see ground truth"
        plan = PlannedPath(t, e.x + e.speed * t * np.cos(e.heading), e.y + e.speed * t * np.sin(e.heading), np.full(31, e.heading), np.full(31, e.speed))
        return AgentOutput(Control(self.accel, self.steer), plan)


def test_suite_has_required_scenarios():
    assert REQUIRED <= set(scenario_names())


def test_unknown_scenario_is_named():
    with pytest.raises(UnknownScenarioError, match="nope"):
        get_scenario("nope")


@pytest.mark.parametrize("name", sorted(REQUIRED))
def test_scenario_runs_continuous_at_10hz_and_never_reverses(name):
    spec = get_scenario(name)
    episode = ScenarioEpisode(spec, seed=3)
    try:
        env = episode.env
        assert env.config["simulation_frequency"] == env.config["policy_frequency"] == 10
        assert type(env.action_type).__name__ == "ContinuousAction"
        assert episode.command_state.active.kind in CommandKind
        assert episode.route_length_m > 10
    finally:
        episode.close()
    record = run_episode(spec, ConstantAgent(accel=-5.0), seed=3, max_steps=40)
    speeds = [f.ego.speed for f in record.frames]
    assert min(speeds) >= 0.0
    assert speeds[-1] <= speeds[0]


@pytest.mark.parametrize("name", ["highway", "intersection-left", "roundabout"])
def test_same_seed_same_episode(name):
    a = run_episode(get_scenario(name), ConstantAgent(accel=0.5, steer=0.0), seed=7, max_steps=30)
    b = run_episode(get_scenario(name), ConstantAgent(accel=0.5, steer=0.0), seed=7, max_steps=30)
    xa = np.array([[o.x, o.y] for f in a.frames for o in f.others])
    xb = np.array([[o.x, o.y] for f in b.frames for o in f.others])
    assert np.array_equal(xa, xb)
    assert [f.command for f in a.frames] == [f.command for f in b.frames]


def test_intersection_does_not_leak_idm_class_attributes():
    before = (IDMVehicle.DISTANCE_WANTED, IDMVehicle.COMFORT_ACC_MAX, IDMVehicle.COMFORT_ACC_MIN)
    run_episode(get_scenario("intersection-left"), ConstantAgent(0.0), seed=0, max_steps=2)
    episode = ScenarioEpisode(get_scenario("highway"), seed=0)
    try:
        assert (IDMVehicle.DISTANCE_WANTED, IDMVehicle.COMFORT_ACC_MAX, IDMVehicle.COMFORT_ACC_MIN) == before
    finally:
        episode.close()


def test_highway_commands_target_existing_lanes():
    """Over many seeds, every lane-change command points at a lane that exists, on its side."""
    spec = get_scenario("highway")
    for seed in range(6):
        record = run_episode(spec, ConstantAgent(0.0), seed=seed, max_steps=120)
        issued = [f for f in record.frames if f.command_issued]
        assert issued[0].command.kind == CommandKind.KEEP_LANE
        for f in issued[1:]:
            assert f.command.kind in (CommandKind.CHANGE_LEFT, CommandKind.CHANGE_RIGHT)
            target = f.command.route[0]
            lane = f.ego.lane_index
            assert target[:2] == lane[:2]
            assert target[2] - lane[2] == f.command.kind.side
            assert 0 <= target[2] < 4


def test_turn_commands_match_variant():
    for name, kind in [("intersection-left", CommandKind.TURN_LEFT), ("intersection-right", CommandKind.TURN_RIGHT), ("intersection-straight", CommandKind.GO_STRAIGHT)]:
        record = run_episode(get_scenario(name), ConstantAgent(1.0), seed=1, max_steps=60)
        kinds = {f.command.kind for f in record.frames}
        assert kind in kinds, (name, kinds)


def test_exit_scenario_asks_to_take_exit():
    record = run_episode(get_scenario("exit"), ConstantAgent(0.0), seed=0, max_steps=40)
    assert any(f.command.kind == CommandKind.TAKE_EXIT and f.command_issued for f in record.frames)
