"""The stacks' switches (pipeline.stacks)."""

import pytest

from pipeline.evaluate import load_stack_config
from pipeline.stacks import build_stack
from sims.runner import run_episode
from sims.scenarios import get_scenario


def test_mpc_gt_takes_the_crossing_worst_case_modes_only_when_asked():
    """run.ground_truth_crossing_modes gives `mpc-gt` the full stack's worst-case modes for
    crossing traffic on its ground-truth obstacles (a mode more for a car on a lane crossing the
    ego's way); off, the default, its obstacles keep their one lane-following forecast."""
    added = {}
    for on in (False, True):
        agent = build_stack("mpc-gt", load_stack_config(None, (f"run.ground_truth_crossing_modes={str(on).lower()}",)))
        counts = []
        plain = agent.obstacles

        def counted(obs, latency, events, plain=plain, counts=counts):
            obstacles = plain(obs, latency, events)
            counts.append(sum(len(o.forecasts) - 1 for o in obstacles))
            return obstacles

        agent.obstacles = counted
        run_episode(get_scenario("intersection-left"), agent, 0, stack_name="mpc-gt", max_steps=40)
        added[on] = sum(counts)
    assert added[False] == 0 and added[True] > 0


def test_perception_threads_auto_shares_the_cores_among_the_episodes_run_at_once(monkeypatch):
    import os

    import pytest

    from pipeline.config import ConfigError
    from pipeline.stacks import perception_threads

    monkeypatch.setattr(os, "sched_getaffinity", lambda pid: {0, 1, 2, 3}, raising=False)
    assert perception_threads(0) == 4
    assert perception_threads(0, concurrent_episodes=2) == 2
    assert perception_threads(0, concurrent_episodes=8) == 1
    assert perception_threads(3, concurrent_episodes=8) == 3  # an explicit count is kept
    with pytest.raises(ValueError, match="concurrent episodes >= 1"):
        perception_threads(0, concurrent_episodes=0)
    with pytest.raises((ConfigError, ValueError), match="perception.threads must be >= 0"):
        load_stack_config(None, ("perception.threads=-1",))


@pytest.mark.parametrize("stack, steering, expected", [
    ("idm", "pursuit", True), ("mpc-gt", "plan", True), ("mpc-gt", "pursuit", False),
    ("full", "plan", True), ("full", "pursuit", False), ("hybrid", "plan", True), ("learned", "plan", False)])
def test_which_stacks_steer_by_their_plan(stack, steering, expected):
    """StackConfig.steering decides for the MPC stacks (mpc-gt, full, hybrid); idm always steers
    by its plan, learned always by pure pursuit."""
    agent = build_stack(stack, load_stack_config(None, (f"steering={steering}",)))
    assert agent.steer_from_plan is expected
