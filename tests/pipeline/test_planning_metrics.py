"""Open-loop planning metrics on cases worked out by hand."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.planning_metrics import command_clips, fcp, first_collision_step, l2_at, planning_metrics

T = 0.1 * np.arange(1, 31)


def _path(v, lateral=0.0):
    return np.stack([v * T, np.full_like(T, lateral)], -1)


def test_l2_at():
    plans = np.stack([_path(20.0), _path(20.0, 1.0)])
    expert = np.stack([_path(19.0), _path(20.0)])
    assert l2_at(plans, expert, 29) == pytest.approx((3.0 + 1.0) / 2)
    assert l2_at(plans, expert, 9) == pytest.approx((1.0 + 1.0) / 2)


def test_first_collision_step_with_a_stopped_car():
    plan = _path(20.0)
    boxes = np.zeros((2, 10))
    boxes[0, :7] = [30.0, 0.0, 0, 5.0, 2.0, 1.5, 0.0]  # stopped in the ego lane, 30 m ahead
    boxes[1, :7] = [30.0, 4.0, 0, 5.0, 2.0, 1.5, 0.0]  # next lane
    fut = np.stack([np.tile([30.0, 0.0], (30, 1)), np.tile([30.0, 4.0], (30, 1))])
    mask = np.ones((2, 30), bool)
    # Boxes touch when the ego centre is 5 m behind the car's: x = 25 m at t = 1.25 s -> step 12 (t = 1.3 s).
    assert first_collision_step(plan, boxes, np.array([True, True]), fut, mask) == 12
    assert first_collision_step(plan, boxes, np.array([False, True]), fut, mask) is None
    assert first_collision_step(_path(5.0), boxes, np.array([True, True]), fut, mask) is None


def test_first_collision_step_is_the_earliest_over_all_agents():
    """The car listed first is hit later (step 12, 30 m ahead) than the one listed second (15 m
    ahead: the ego centre at 10 m, t = 0.5 s -> step 4); the answer is the earlier, whatever the
    order. A truck's half-length (8 m) plus the ego's reaches past 8 m: its overlap counts too.
    An agent counts only up to its first unlogged step."""
    plan = _path(20.0)
    boxes = np.zeros((2, 10))
    boxes[0, :7] = [30.0, 0.0, 0, 5.0, 2.0, 1.5, 0.0]
    boxes[1, :7] = [15.0, 0.0, 0, 5.0, 2.0, 1.5, 0.0]
    fut = np.stack([np.tile([30.0, 0.0], (30, 1)), np.tile([15.0, 0.0], (30, 1))])
    mask = np.ones((2, 30), bool)
    assert first_collision_step(plan, boxes, np.array([True, True]), fut, mask) == 4
    assert first_collision_step(plan, boxes[::-1], np.array([True, True]), fut[::-1], mask) == 4
    mask[1, 3] = False  # the near car unlogged from step 3 on: only the far one counts
    assert first_collision_step(plan, boxes, np.array([True, True]), fut, mask) == 12
    truck = np.zeros((1, 10))
    truck[0, :7] = [30.0, 0.0, 0, 16.0, 2.5, 3.0, 0.0]  # its rear at 22 m: touched with the ego centre at 19.5 m
    tfut = np.tile([30.0, 0.0], (1, 30, 1))
    assert first_collision_step(plan, truck, np.array([True]), tfut, np.ones((1, 30), bool)) == 9


def test_a_diverged_plan_counts_as_a_collision():
    plan = _path(20.0)
    plan[5:] = np.nan
    boxes = np.zeros((1, 10))
    boxes[0, :7] = [60.0, 0.0, 0, 5.0, 2.0, 1.5, 0.0]
    fut = np.tile([60.0, 0.0], (1, 30, 1))
    assert first_collision_step(plan, boxes, np.array([True]), fut, np.ones((1, 30), bool)) == 5


def test_command_clips_and_fcp():
    episode = np.array([0, 0, 0, 0, 1, 1, 1])
    frame = np.array([2, 3, 4, 5, 2, 3, 4])
    command = np.array([0, 0, 1, 1, 0, 0, 0])
    clips = command_clips(episode, frame, command)
    assert [c.tolist() for c in clips] == [[0, 1], [2, 3], [4, 5, 6]]
    # Errors at 3 s: clip 1 wrong then right (1 frame), clip 2 never right (2), clip 3 right at once (0).
    err = np.array([1.0, 0.1, 2.0, 2.0, 0.0, 3.0, 3.0])
    plans = np.stack([err, np.zeros(7)], -1)
    assert fcp(plans, np.zeros((7, 2)), clips, 0.5) == pytest.approx((1 + 2 + 0) / 3)
    assert fcp(plans, np.zeros((7, 2)), clips, 2.5) == pytest.approx((0 + 0 + 0) / 3)


def test_planning_metrics_table_keys_and_values():
    plans = np.stack([_path(20.0), _path(20.0)])
    expert = np.stack([_path(20.0), _path(10.0)])
    boxes = np.zeros((2, 1, 10))
    mask = np.zeros((2, 1), bool)
    out = planning_metrics(plans, expert, boxes, mask, np.zeros((2, 1, 30, 2)), np.zeros((2, 1, 30), bool),
                           episode=np.array([0, 0]), frame=np.array([2, 3]), command=np.array([0, 0]))
    for k in ("L2_1s", "L2_2s", "L2_3s", "L2_avg", "col_1s", "col_2s", "col_3s", "col_avg", "FCP_0.25", "FCP_0.5", "FCP_0.75", "FCP_avg"):
        assert k in out
    assert out["L2_3s"] == pytest.approx(15.0)  # (0 + 30) / 2
    assert out["L2_1s"] == pytest.approx(5.0)
    assert out["col_3s"] == 0.0
    assert out["FCP_0.5"] == 0.0  # the first frame of the only clip is right
