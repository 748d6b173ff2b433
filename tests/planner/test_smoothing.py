"""ruckig smoothing: limits always hold, a comfortable plan is left (almost) alone."""

from __future__ import annotations

import numpy as np
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from planner.smoothing import SmoothingStatus, TrajectorySmoother
from planner.types import EgoState, Trajectory, braking_trajectory

SMOOTHER = TrajectorySmoother()


def _profile(v0: float, accels: list[float], curvature: float = 0.0, dt: float = 0.1) -> Trajectory:
    """A plan on a circle of the given curvature [1/m] with the given accelerations (cycled)."""
    n = 31
    a = np.resize(np.asarray(accels, dtype=float), n)
    v = np.maximum(v0 + np.concatenate([[0.0], np.cumsum(a[:-1] * dt)]), 0.0)
    h = np.concatenate([[0.0], np.cumsum(curvature * v[:-1] * dt)])
    x = np.concatenate([[0.0], np.cumsum(v[:-1] * np.cos(h[:-1]) * dt)])
    y = np.concatenate([[0.0], np.cumsum(v[:-1] * np.sin(h[:-1]) * dt)])
    return Trajectory(dt * np.arange(n), x, y, h, v, a, np.zeros(n))


def _assert_within_limits(tr: Trajectory):
    a = tr.acceleration
    assert tr.is_finite()
    assert np.all(a >= -4.05) and np.all(a <= 2.40)
    assert np.all(np.abs(np.diff(a)) / tr.dt_s <= 4.13)
    assert np.all(tr.speed >= 0.0)


@settings(max_examples=150, deadline=None, derandomize=True)
@given(v0=st.floats(0.0, 40.0), accels=st.lists(st.floats(-5.0, 5.0), min_size=1, max_size=31),
       a_now=st.floats(-5.0, 5.0), curvature=st.floats(-0.2, 0.2))
def test_limits_hold_for_any_plan(v0, accels, a_now, curvature):
    # The car must be able to stay within the lateral limits: not over them now, nor bound to
    # be by the speed it still gains while its acceleration ramps down (jerk-limited).
    c = SMOOTHER.config
    a_up = min(max(a_now, 0.0), c.accel_max_mps2)
    v_reach = v0 + a_up**2 / (2.0 * c.jerk_max_mps3)
    assume(v_reach**2 * abs(curvature) <= c.lat_accel_max_mps2 and v_reach * abs(curvature) <= c.yaw_rate_max_radps)
    res = SMOOTHER.smooth(_profile(v0, accels, curvature), a_now)
    assert res.status in (SmoothingStatus.OK, SmoothingStatus.LIMITED)
    _assert_within_limits(res.trajectory)
    # Lateral limits hold through speed capping: yaw rate and lateral acceleration of the
    # re-timed path (the smoother aims at 0.95 x the limits, discretisation takes some of it).
    tr = res.trajectory
    yaw = np.abs(np.diff(tr.heading)) / tr.dt_s
    assert np.all(yaw <= 0.95 + 1e-6)
    assert np.all(yaw * 0.5 * (tr.speed[1:] + tr.speed[:-1]) <= 4.89 + 1e-6)
    assert abs(tr.horizon_s - 3.0) < 1e-9


def test_comfortable_plan_left_alone():
    res = SMOOTHER.smooth(_profile(20.0, [0.5]), 0.5)
    assert res.status is SmoothingStatus.OK
    assert res.stats.max_deviation_m < 0.05


def test_hard_braking_is_limited_and_reported():
    res = SMOOTHER.smooth(braking_trajectory(EgoState(0, 0, 0, 25.0), decel_mps2=5.0), 0.0)
    assert res.status is SmoothingStatus.LIMITED
    assert "departs" in res.stats.reason
    _assert_within_limits(res.trajectory)


def test_non_finite_input_is_typed():
    tr = _profile(10.0, [0.0])
    bad = Trajectory(tr.t_s, tr.x, tr.y * np.nan, tr.heading, tr.speed, tr.acceleration, tr.steering)
    res = SMOOTHER.smooth(bad)
    assert res.status is SmoothingStatus.INVALID_INPUT


def test_curve_speed_capped_to_lateral_limit():
    tr = _profile(5.0, [3.0], curvature=0.05)  # accelerating to 13.7 m/s on a 20 m radius: 9.4 m/s^2 planned
    res = SMOOTHER.smooth(tr, 0.0)
    assert res.stats.speed_capped
    assert res.trajectory.speed[-1] < tr.speed[-1]
