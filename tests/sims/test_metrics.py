"""Metrics on hand-worked cases."""

import math

import numpy as np
import pytest

from sims.metrics import (
    COLLISION_PENALTY,
    OFFROAD_PENALTY,
    aggregate,
    command_responses,
    comfort_violations,
    complies,
    episode_metric,
    fcp_summary,
    frames_before_compliance,
    lateral_displacement_at,
    lead_ttc_s,
    metric_driving_score,
)
from sims.runner import EpisodeRecord, FrameRecord
from sims.types import Command, CommandKind, Control, PlannedPath, VehicleState


def test_frames_before_compliance_counts_until_first_run_of_q():
    flags = [False, False, True, False, True, True, True]
    assert frames_before_compliance(flags, 1) == (2, True)
    assert frames_before_compliance(flags, 2) == (4, True)
    assert frames_before_compliance(flags, 3) == (4, True)
    assert frames_before_compliance(flags, 4) == (7, False)  # never: whole clip length
    assert frames_before_compliance([True, True], 1) == (0, True)


def test_sign_convention_right_is_plus_y():
    # Heading along +x: a point at +y is to the ego's right.
    assert lateral_displacement_at(np.array([30.0, 4.0]), np.array([0.0, 0.0]), 0.0) == pytest.approx(4.0)
    assert complies(CommandKind.CHANGE_RIGHT, 4.0) and not complies(CommandKind.CHANGE_LEFT, 4.0)
    assert complies(CommandKind.CHANGE_LEFT, -2.5)
    assert complies(CommandKind.KEEP_LANE, 1.9) and not complies(CommandKind.KEEP_LANE, 2.1)
    # Heading along -y (north on screen): the ego's right is +x.
    assert lateral_displacement_at(np.array([3.0, -30.0]), np.array([0.0, 0.0]), -math.pi / 2) == pytest.approx(3.0)


def _vehicle(x, y, heading=0.0, speed=20.0, vid=0, vx=None, vy=0.0):
    return VehicleState(vid, x, y, heading, speed, speed if vx is None else vx, vy, 5.0, 2.0, ("0", "1", 1), True, False)


def _plan_to(ego, lateral):
    """A plan whose 3 s point is 60 m ahead and `lateral` metres to the ego's right."""
    t = np.linspace(0, 3, 31)
    return PlannedPath(t, ego.x + 20 * t, ego.y + lateral * t / 3, np.zeros(31), np.full(31, 20.0))


def _frame(step, ego, command, issued, plan, others=(), crashed=False, offroad=False, progress=0.0):
    return FrameRecord(step, step * 0.1, ego, tuple(others), command, issued, Control(0.0, 0.0), plan, "ok", {"total": 1.0}, (), crashed, offroad, progress, progress / 100)


def test_fcp_diamond_on_hand_built_plans():
    keep = Command(CommandKind.KEEP_LANE, 0, (("0", "1", 1),))
    right = Command(CommandKind.CHANGE_RIGHT, 3, (("0", "1", 2),))
    laterals = [0.0, 0.5, 0.0,  # keep lane: complies from frame 0
                0.5, 1.0, 3.0, 1.0, 3.5, 4.0, 4.0]  # change right at frame 3: comply at +2, run of 3 at +4
    frames = []
    for i, lat in enumerate(laterals):
        ego = _vehicle(20.0 * i * 0.1, 4.0)
        cmd = keep if i < 3 else right
        frames.append(_frame(i, ego, cmd, i in (0, 3), _plan_to(ego, lat)))
    record = EpisodeRecord("highway", 0, "test", 0.1, tuple(frames), "time_limit", 100.0)
    keep_r, right_r = command_responses(record)
    assert keep_r.response_frames == {"q1": 0, "q2": 0, "q3": 0}
    assert right_r.response_frames == {"q1": 2, "q2": 4, "q3": 4}
    assert right_r.clip_frames == 7
    # A left lateral displacement does not count for a right command (sign convention).
    frames_left = [_frame(i, f.ego, f.command, f.command_issued, _plan_to(f.ego, -abs(l))) for i, (f, l) in enumerate(zip(frames, laterals))]
    never = command_responses(EpisodeRecord("highway", 0, "t", 0.1, tuple(frames_left), "time_limit", 100.0))[1]
    assert never.response_frames["q1"] == 7 and not never.complied["q1"]
    summary = fcp_summary([{"response_frames": r.response_frames, "complied": r.complied} for r in (keep_r, right_r)], 0.1)
    assert summary["frames"]["q1"] == pytest.approx(1.0)
    assert summary["frames"]["avg"] == pytest.approx((1.0 + 2.0 + 2.0) / 3)
    assert summary["seconds"]["q2"] == pytest.approx(0.2)


def test_comfort_limits():
    dt = 0.1
    t = np.arange(60) * dt
    assert comfort_violations(20 + 1.0 * t, np.zeros_like(t), dt) == []
    braking = 20 - 6.0 * t  # -6 m/s^2 beats the -4.05 limit
    assert "lon_accel" in comfort_violations(np.maximum(braking, 0), np.zeros_like(t), dt)
    swerve = 0.6 * np.sin(2 * np.pi * t / 3.0)  # heading oscillation: yaw rate up to 1.26 rad/s
    v = comfort_violations(np.full_like(t, 20.0), swerve, dt)
    assert "yaw_rate" in v and "lat_accel" in v


def test_lead_ttc():
    others = np.array([[30.0, 0.5], [10.0, 4.0]])  # one ahead in lane, one in the next lane
    v = np.array([[10.0, 0.0], [0.0, 0.0]])
    ttc = lead_ttc_s(np.array([0.0, 0.0]), 0.0, 20.0, 5.0, others, v, np.array([5.0, 5.0]))
    assert ttc == pytest.approx((30.0 - 5.0) / 10.0)
    assert lead_ttc_s(np.array([0.0, 0.0]), 0.0, 5.0, 5.0, others, v, np.array([5.0, 5.0])) == math.inf


def test_driving_score_penalties_and_registry():
    ego = _vehicle(0.0, 0.0)
    cmd = Command(CommandKind.KEEP_LANE, 0, ())
    plan = _plan_to(ego, 0.0)
    frames = (_frame(0, ego, cmd, True, plan, progress=10.0), _frame(1, ego, cmd, False, plan, crashed=True, offroad=True, progress=50.0))
    record = EpisodeRecord("highway", 0, "t", 0.1, frames, "crash", 100.0)
    assert metric_driving_score(record) == pytest.approx(0.5 * COLLISION_PENALTY * OFFROAD_PENALTY)
    assert episode_metric("crashed", record) is True
    with pytest.raises(KeyError, match="unknown metric 'speedy'"):
        episode_metric("speedy", record)


def test_aggregate_rates():
    base = {"distance_km": 0.5, "commands": [], "route_completion": 1.0, "progress_m": 500.0, "mean_speed": 20.0, "comfortable": True, "min_ttc_s": None, "offroad": False, "driving_score": 1.0}
    eps = [dict(base, crashed=True, driving_score=0.6), dict(base, crashed=False)]
    m = aggregate(eps, 0.1)
    assert m["collision_rate"] == 0.5
    assert m["collisions_per_km"] == pytest.approx(1.0)
    assert m["driving_score"] == pytest.approx(0.8)
    assert m["min_ttc_s"] is None
