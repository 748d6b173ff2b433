"""Reasons given for commands never complied with, on hand-made traces."""

from __future__ import annotations

import numpy as np

from pipeline.results import _never_reason


def _episode(steps=60, crashed=False, crash_step=None, end="time_limit"):
    return {"steps": steps, "crashed": crashed, "crash_step": crash_step, "end_reason": end, "events": {}}


def _trace(n=60, speed=20.0, plan_lateral=0.5, neighbour_lateral=None):
    ego = np.zeros((n, 4))
    ego[:, 0] = speed * 0.1 * np.arange(n)
    ego[:, 3] = speed
    plans = np.zeros((n, 31, 2))
    plans[:, :, 0] = ego[:, None, 0] + speed * 0.1 * np.arange(31)
    plans[:, -1, 1] = plan_lateral
    others = np.full((n, 1, 6), np.nan)
    if neighbour_lateral is not None:
        others[:, 0] = np.column_stack([np.ones(n), ego[:, 0] + 3.0, np.full(n, neighbour_lateral), np.zeros(n), np.full(n, 5.0), np.full(n, 2.0)])
    return {"ego": ego, "plans": plans, "others": others}


def test_crash_and_goal_cut_the_clip_short():
    cmd = {"command": "change_left", "step": 10, "clip_frames": 50}
    assert "crash" in _never_reason(_episode(crashed=True, crash_step=20), cmd, _trace())
    assert "goal reached" in _never_reason(_episode(steps=30, end="goal"), cmd, _trace())


def test_blocked_target_lane_is_named():
    cmd = {"command": "change_left", "step": 0, "clip_frames": 50}
    reason = _never_reason(_episode(), cmd, _trace(plan_lateral=-1.2, neighbour_lateral=-4.0))  # left is -y
    assert "a car beside the ego on the commanded side" in reason
    assert "at most 1.2 m toward the commanded side" in reason
    # The same car on the other side does not block a change to the left.
    assert "beside" not in _never_reason(_episode(), cmd, _trace(plan_lateral=-1.2, neighbour_lateral=4.0))


def test_standing_still_is_named_and_no_trace_stays_generic():
    cmd = {"command": "turn_right", "step": 0, "clip_frames": 50}
    assert "stood still" in _never_reason(_episode(), cmd, _trace(speed=0.0))
    assert "within the 50-frame clip" in _never_reason(_episode(), cmd, None)
