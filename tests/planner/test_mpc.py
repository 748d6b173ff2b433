"""The MPC planner: model, bounds, bad inputs, fallbacks, IPOPT agreement, cost-set swaps."""

from __future__ import annotations

import dataclasses
from pathlib import Path

from types import SimpleNamespace

import numpy as np
import osqp
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from planner.config import MpcConfig
from planner.mpc import MpcPlanner, bicycle_step, boxes_overlap
from planner.smoothing import SmoothingStatus, TrajectorySmoother
from planner.synthetic import constant_velocity_obstacle, lane_input, record_sequence, straight_lanes
from planner.types import CommandKind, EgoState, Planner, PlanStatus
from tests.planner.conftest import make_config

CONFIGS = Path(__file__).resolve().parents[2] / "configs" / "planner"
LANES = straight_lanes(3)
SOLVED = (PlanStatus.OK, PlanStatus.COMMAND_INFEASIBLE)


def _inp(ego=None, obstacles=(), command=CommandKind.KEEP_LANE, t=0.0):
    ego = ego if ego is not None else EgoState(0.0, 4.0, 0.0, 22.0)
    return lane_input(t, ego, tuple(obstacles), LANES, command)


def _check_safe_trajectory(traj, cfg: MpcConfig):
    assert traj.is_finite()
    assert traj.horizon_s >= 3.0 - 1e-9
    assert abs(traj.dt_s - 0.1) < 1e-9
    assert np.all(traj.speed >= -1e-9)


def test_protocol(sqp_planner):
    assert isinstance(sqp_planner, Planner)


def test_model_matches_highway_env():
    from highway_env.vehicle.kinematics import Vehicle

    rng = np.random.default_rng(0)
    for _ in range(20):
        x, y, h, v = rng.uniform(-50, 50), rng.uniform(-8, 8), rng.uniform(-1, 1), rng.uniform(0, 30)
        a, d = rng.uniform(-5, 5), rng.uniform(-0.7, 0.7)
        veh = Vehicle(None, [x, y], h, v)
        veh.act({"acceleration": a, "steering": d})
        veh.step(0.1)
        ours = bicycle_step(np.array([x, y, h, v]), np.array([a, d]), 0.1, 5.0)
        np.testing.assert_allclose(ours, [*veh.position, veh.heading, veh.speed], atol=1e-12)


def test_lane_change_reaches_target_lane(sqp_planner):
    sqp_planner.reset()
    state, u = np.array([0.0, 4.0, 0.0, 22.0]), np.zeros(2)
    for k in range(50):
        ego = EgoState(*state, acceleration=u[0], steering=u[1])
        cmd = CommandKind.CHANGE_LEFT if state[1] > 2.0 else CommandKind.KEEP_LANE
        res = sqp_planner.plan(_inp(ego, command=cmd, t=0.1 * k))
        assert res.status is PlanStatus.OK, res.stats.reason
        u = np.array([res.trajectory.acceleration[0], res.trajectory.steering[0]])
        state = bicycle_step(state, u, 0.1, 5.0)
    assert abs(state[1]) < 0.3  # lane 0 centre is y = 0 (left is -y)


@pytest.mark.parametrize("gap_m, speed_mps", [(25.0, 5.0), (40.0, 15.0), (15.0, 22.0)])
def test_plan_keeps_clear_of_car_ahead(sqp_planner, gap_m, speed_mps):
    """Brake or pass, but never touch: the plan's boxes stay clear of the forecast boxes."""
    sqp_planner.reset()
    car = constant_velocity_obstacle(7, gap_m, 4.0, speed_mps)
    res = sqp_planner.plan(_inp(obstacles=[car]))
    assert res.status is PlanStatus.OK, res.stats.reason
    tr = res.trajectory
    for k in range(1, tr.t_s.size):
        ox, oy = car.forecasts[0].positions[k - 1]
        assert not boxes_overlap((tr.x[k], tr.y[k], tr.heading[k], 5.0, 2.0), (ox, oy, 0.0, 5.0, 2.0)), k


def test_bounds_and_rates_respected(sqp_planner):
    cfg, lim = sqp_planner.config, sqp_planner.config.limits
    sqp_planner.reset()
    res = sqp_planner.plan(_inp(EgoState(0.0, 6.5, 0.05, 30.0, acceleration=-5.0, steering=0.05), command=CommandKind.CHANGE_LEFT))
    assert res.status is PlanStatus.OK, res.stats.reason
    tr = res.trajectory
    tol = 1e-3
    assert np.all(tr.acceleration >= lim.accel_min_mps2 - 1e-9) and np.all(tr.acceleration <= lim.accel_max_mps2 + 1e-9)
    assert np.all(np.abs(tr.steering) <= lim.steer_max_rad + 1e-9)
    assert np.all(np.abs(np.diff(tr.acceleration[:-1])) <= lim.jerk_max_mps3 * cfg.dt_s + tol)
    assert np.all(np.abs(np.diff(tr.steering[:-1])) <= lim.steer_rate_max_radps * cfg.dt_s + tol)
    assert res.stats.max_violation <= 1e-3


# -- bad inputs ----------------------------------------------------------------------------


def test_nan_ego_gives_invalid_input_and_braking(sqp_planner):
    res = sqp_planner.plan(_inp(EgoState(float("nan"), 4.0, 0.0, 20.0)))
    assert res.status is PlanStatus.INVALID_INPUT
    assert "ego" in res.stats.reason
    _check_safe_trajectory(res.trajectory, sqp_planner.config)


def test_empty_obstacles_is_fine(sqp_planner):
    sqp_planner.reset()
    res = sqp_planner.plan(_inp(obstacles=()))
    assert res.status is PlanStatus.OK


def test_overlapping_obstacle_is_invalid_input(sqp_planner):
    res = sqp_planner.plan(_inp(obstacles=[constant_velocity_obstacle(42, 1.0, 4.5, 20.0)]))
    assert res.status is PlanStatus.INVALID_INPUT
    assert "obstacle 42 overlaps" in res.stats.reason
    _check_safe_trajectory(res.trajectory, sqp_planner.config)


def test_infeasible_command_keeps_lane(sqp_planner):
    sqp_planner.reset()
    inp = _inp(EgoState(0.0, 0.0, 0.0, 20.0), command=CommandKind.CHANGE_LEFT)  # lane 0: no lane on the left
    assert not inp.command_feasible
    res = sqp_planner.plan(inp)
    assert res.status is PlanStatus.COMMAND_INFEASIBLE
    assert "infeasible" in res.stats.reason
    assert np.all(np.abs(res.trajectory.y) < 0.5)


def test_nan_obstacle_dropped(sqp_planner):
    sqp_planner.reset()
    bad = dataclasses.replace(constant_velocity_obstacle(3, 30.0, 4.0, 20.0), vx=float("nan"))
    res = sqp_planner.plan(_inp(obstacles=[bad]))
    assert res.status is PlanStatus.OK
    assert "non-finite obstacles dropped" in res.stats.reason


# -- fallbacks -----------------------------------------------------------------------------


def test_solver_failure_falls_back_shifted_then_brake():
    planner = MpcPlanner(make_config(time_budget_ms=1e4))
    ok = planner.plan(_inp(t=0.0))
    assert ok.status is PlanStatus.OK
    # Make every QP fail: OSQP reports the QP primal infeasible. (An inexact answer, e.g.
    # "maximum iterations reached", is a step the SQP tests on its merit, not a failure.)
    broken = make_config(time_budget_ms=1e4)
    planner_broken = MpcPlanner(broken)
    real_solve = planner_broken._osqp.solve

    def infeasible(*args, **kwargs):
        res = real_solve(*args, **kwargs)
        info = SimpleNamespace(status_val=osqp.SolverStatus.OSQP_PRIMAL_INFEASIBLE, status="primal infeasible")
        return SimpleNamespace(x=res.x, y=res.y, info=info)

    planner_broken._osqp.solve = infeasible
    planner_broken.state = planner.state
    ego1 = EgoState(ok.trajectory.x[1], ok.trajectory.y[1], ok.trajectory.heading[1], ok.trajectory.speed[1])
    res = planner_broken.plan(_inp(ego1, t=0.1))
    assert res.status is PlanStatus.FALLBACK_SHIFTED
    assert res.stats.fallback == "shifted" and "OSQP status" in res.stats.reason
    planner_broken.reset()
    res = planner_broken.plan(_inp(ego1, t=0.2))
    assert res.status is PlanStatus.FALLBACK_BRAKE
    _check_safe_trajectory(res.trajectory, broken)


def test_time_budget_overrun_falls_back_when_enforced():
    planner = MpcPlanner(make_config(time_budget_ms=1e-3, enforce_time_budget=True))
    res = planner.plan(_inp())
    assert res.status is PlanStatus.FALLBACK_BRAKE
    assert "time budget" in res.stats.reason


def test_time_budget_overrun_reported_when_not_enforced():
    """The default: the plan is used (deterministic closed loop) and the overrun is reported."""
    planner = MpcPlanner(make_config(time_budget_ms=1e-3))
    res = planner.plan(_inp())
    assert res.status is PlanStatus.OK
    assert "over the time budget (not enforced)" in res.stats.reason


# -- SQP vs IPOPT --------------------------------------------------------------------------


def test_ipopt_and_sqp_agree(sqp_planner, ipopt_planner):
    problems = record_sequence(12, seed=3, planner=sqp_planner)
    sqp_planner.reset()
    ipopt_planner.reset()
    for inp in problems[::3]:
        rs, ri = sqp_planner.plan(inp), ipopt_planner.plan(inp)
        assert rs.status in SOLVED and ri.status in SOLVED
        js, ji = sum(rs.stats.cost_terms.values()), sum(ri.stats.cost_terms.values())
        assert abs(js - ji) <= 1e-2 * max(abs(ji), 1.0), (js, ji)
        assert rs.stats.max_violation <= 1e-3


# -- cost-set swap -------------------------------------------------------------------------


def test_comfortable_set_gives_lower_jerk_than_assertive():
    jerks = {}
    for name in ("comfortable", "assertive"):
        planner = MpcPlanner(make_config(MpcConfig.from_toml(CONFIGS / f"{name}.toml")))
        seq = record_sequence(50, seed=1, planner=planner)
        acc = np.array([p.ego.acceleration for p in seq])
        jerks[name] = float(np.sqrt(np.mean((np.diff(acc) / 0.1) ** 2)))
    assert jerks["comfortable"] < 0.5 * jerks["assertive"], jerks


# -- properties ----------------------------------------------------------------------------

obstacle_st = st.tuples(st.floats(-30.0, 80.0), st.integers(0, 2), st.floats(0.0, 30.0), st.floats(-1.0, 1.0))


@settings(max_examples=30, deadline=None, derandomize=True, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(
    y=st.floats(-1.5, 9.5), heading=st.floats(-0.3, 0.3), speed=st.floats(0.0, 35.0),
    accel=st.floats(-5.0, 5.0), steer=st.floats(-0.7, 0.7),
    command=st.sampled_from([CommandKind.KEEP_LANE, CommandKind.CHANGE_LEFT, CommandKind.CHANGE_RIGHT]),
    obstacles=st.lists(obstacle_st, max_size=5),
)
def test_random_inputs_give_status_finite_bounded_comfortable(sqp_planner, y, heading, speed, accel, steer, command, obstacles):
    cfg, lim = sqp_planner.config, sqp_planner.config.limits
    sqp_planner.reset()
    ego = EgoState(0.0, y, heading, speed, acceleration=accel, steering=steer)
    obs = [constant_velocity_obstacle(i, x, 4.0 * lane + dy, v) for i, (x, lane, v, dy) in enumerate(obstacles)]
    res = sqp_planner.plan(_inp(ego, obs, command))
    assert isinstance(res.status, PlanStatus)
    tr = res.trajectory
    _check_safe_trajectory(tr, cfg)
    if res.status in SOLVED:
        assert np.all(tr.acceleration >= lim.accel_min_mps2 - 1e-9) and np.all(tr.acceleration <= lim.accel_max_mps2 + 1e-9)
        assert np.all(np.abs(tr.steering) <= lim.steer_max_rad + 1e-9)
        assert res.stats.max_violation <= cfg.solver.max_violation
    sm = TrajectorySmoother().smooth(tr, accel)
    assert sm.status in (SmoothingStatus.OK, SmoothingStatus.LIMITED)
    _assert_comfortable(sm.trajectory)


def _assert_comfortable(tr):
    a = tr.acceleration
    assert np.all(a >= -4.05) and np.all(a <= 2.40)
    assert np.all(np.abs(np.diff(a)) / tr.dt_s <= 4.13)
    assert np.all(tr.speed >= 0.0)
    assert tr.is_finite()


# -- solver internals ------------------------------------------------------------------------


def test_compiled_projection_matches_python_rollout(sqp_planner):
    """`project` (one CasADi function) is `project_reference` (the Python rollout) exactly,
    also for inputs far outside the bounds and rate limits, and returns its objective."""
    nlp = sqp_planner.nlp
    car = constant_velocity_obstacle(7, 30.0, 4.0, 15.0)
    sqp_planner.reset()
    sqp_planner.plan(_inp(obstacles=[car]))
    data = sqp_planner.last_problem
    rng = np.random.default_rng(0)
    for scale in (0.0, 0.3, 3.0):
        U = nlp.tracking_guess(data) + scale * rng.normal(size=(nlp.n, 2)) * [3.0, 0.3]
        w_ref = nlp.project_reference(U, data)
        w, f = nlp.project_eval(U, data)
        np.testing.assert_allclose(w, w_ref, rtol=1e-12, atol=1e-12)
        assert f == pytest.approx(nlp.objective(w_ref, data), rel=1e-12)


def test_qp_leaves_out_free_and_redundant_bound_rows(sqp_planner):
    """The QP's bound rows: x_0, the speeds and the inputs only (positions and headings are
    free; the slacks' >= 0 is redundant for the quadratic slack costs), and the dual shift map
    stays inside them (one appended zero for rows without a source)."""
    nlp = sqp_planner.nlp
    assert nlp.qp_bound_idx.size == 4 + nlp.n + 2 * nlp.n
    assert nlp.n_qp_rows == nlp.ng + nlp.qp_bound_idx.size
    assert nlp.A_sparsity.size1() == nlp.n_qp_rows
    for steps in (1, 3, nlp.n):
        w_map, y_map = nlp.shift_maps(steps)
        assert w_map.size == nlp.nw and y_map.size == nlp.n_qp_rows
        assert y_map.min() >= 0 and y_map.max() <= nlp.n_qp_rows


def test_car_dead_ahead_on_the_centreline_is_not_a_saddle_trap(sqp_planner, ipopt_planner):
    """A car 30 m ahead on the ego's own line, 5 m/s slower: the keep-out has no lateral
    gradient on its centreline, so without the saddle escape the SQP braked along it at 73%
    above IPOPT's objective (measured); with it, both find the same plan."""
    car = constant_velocity_obstacle(7, 30.0, 4.0, 20.0)
    inp = _inp(ego=EgoState(0.0, 4.0, 0.0, 25.0), obstacles=[car])
    sqp_planner.reset()
    ipopt_planner.reset()
    rs, ri = sqp_planner.plan(inp), ipopt_planner.plan(inp)
    assert rs.status in SOLVED and ri.status in SOLVED
    assert "escape guess used" in rs.stats.reason
    js, ji = sum(rs.stats.cost_terms.values()), sum(ri.stats.cost_terms.values())
    assert js <= 1.01 * ji, (js, ji)


def test_an_escape_plan_through_a_box_does_not_replace_a_clear_plan():
    """The car dead ahead above, with `_planned_hit` made to report every plan that leaves the
    ego's line by more than 1 m as hitting a car (a car in the next lane, say) and the plan
    on the line as clear: the escape's swerve would be the lower objective, but it may not
    replace a clear plan (the stop guard after it would throw it away). The reason says so;
    without the fake hit the same escape is taken."""
    car = constant_velocity_obstacle(7, 30.0, 4.0, 20.0)
    inp = _inp(ego=EgoState(0.0, 4.0, 0.0, 25.0), obstacles=[car])
    free = MpcPlanner(make_config(time_budget_ms=1e4))
    res_free = free.plan(inp)
    assert "escape guess used" in res_free.stats.reason
    assert np.max(np.abs(res_free.trajectory.y - 4.0)) > 1.0
    ruled = MpcPlanner(make_config(time_budget_ms=1e4))
    ruled._planned_hit = lambda X, data, **kw: (9, 5) if np.max(np.abs(X[:, 1] - 4.0)) > 1.0 else None
    res = ruled.plan(inp)
    assert res.status in SOLVED
    assert "escape guess used" not in res.stats.reason and "stopping plan" not in res.stats.reason
    assert "escape plan through obstacle 9 not taken" in res.stats.reason
    assert np.max(np.abs(res.trajectory.y - 4.0)) <= 1.0


def test_planned_hit_axes_scale_grows_the_box_tested():
    """A planned position 2.6 m beside a car's forecast (the plain superellipse's lateral
    semi-axis is 2**0.25 x 2 m = 2.38 m for two 2 m wide cars) is clear by the plain test and
    inside the grown one that the escape rule asks its kept plan to clear."""
    from planner.mpc import _SUPER

    car = constant_velocity_obstacle(7, 30.0, 4.0, 20.0)
    planner = MpcPlanner(make_config(time_budget_ms=1e4))
    planner.plan(_inp(ego=EgoState(0.0, 4.0, 0.0, 25.0), obstacles=[car]))
    data = planner.last_problem
    j = data.slot_keys.index((7, 0))
    X = np.zeros((planner.nlp.n + 1, 4))
    X[:, :2] = 1e4  # far from everything
    X[11, :2] = data.slot_xy[10, j] + np.array([0.0, 2.6])  # the car heads along +x
    assert planner._planned_hit(X, data) is None
    assert planner._planned_hit(X, data, axes_scale=_SUPER) == (7, 11)


# -- lateral-acceleration limit ----------------------------------------------------------------


def _steady_lateral_accel(speed, steer, wheelbase=5.0):
    """highway-env's steady turn: v * yaw rate = v^2 sin(beta) / (L/2)."""
    beta = np.arctan(0.5 * np.tan(np.asarray(steer)))
    return np.asarray(speed) ** 2 * np.sin(beta) / (0.5 * wheelbase)


def test_steering_limit_for_lateral_accel_by_hand():
    from planner.control import steering_limit_for_lateral_accel

    # 25 m/s, 8 m/s^2, L = 5: sin(beta) = 8 * 2.5 / 625 = 0.032; delta = atan(2 tan(asin 0.032)) = atan(0.0640328) = 0.0639455.
    assert steering_limit_for_lateral_accel(25.0, 8.0) == pytest.approx(0.0639455, abs=1e-6)
    assert _steady_lateral_accel(25.0, steering_limit_for_lateral_accel(25.0, 8.0)) == pytest.approx(8.0, rel=1e-9)
    # Slow enough that the simulator's range binds first (sin(beta) would be 0.8 at 5 m/s), and standstill.
    assert steering_limit_for_lateral_accel(5.0, 8.0) == pytest.approx(np.pi / 4)
    assert steering_limit_for_lateral_accel(0.0, 8.0) == pytest.approx(np.pi / 4)
    np.testing.assert_allclose(steering_limit_for_lateral_accel(np.array([25.0, 0.0]), 8.0), [0.0639455, np.pi / 4], atol=1e-6)


def _evasive_input():
    # 14 m/s toward a car standing 16 m ahead in the ego's lane, asked to change left: braking
    # alone leaves no room, so the plan swerves.
    ego = EgoState(0.0, 4.0, 0.0, 14.0)
    return _inp(ego, [constant_velocity_obstacle(3, 16.0, 4.0, 0.0)], CommandKind.CHANGE_LEFT)


def test_plans_keep_the_lateral_acceleration_limit():
    from planner.control import steering_limit_for_lateral_accel

    limited = MpcPlanner(make_config(time_budget_ms=1e4))
    cfg = limited.config
    res = limited.plan(_evasive_input())
    assert res.status is PlanStatus.OK, res.stats.reason
    tr = res.trajectory
    # The boxes hold the plan's steering, and the plan (which accelerates past the car) turns
    # within the limit at its own speeds.
    box = limited.last_problem.p[limited.nlp.param_slices["steer_limit"]]
    assert np.all(box <= steering_limit_for_lateral_accel(tr.speed[:-1], cfg.limits.lateral_accel_max_mps2, cfg.wheelbase_m) + 1e-9)
    assert np.all(np.abs(tr.steering[:-1]) <= box + 1e-6)
    assert np.max(np.abs(_steady_lateral_accel(tr.speed[:-1], tr.steering[:-1]))) <= cfg.limits.lateral_accel_max_mps2 + 1e-3

    # The same input without the limit (1 km/s^2): the swerve asks for far more, so the check above can fail.
    loose = MpcPlanner(make_config(dataclasses.replace(cfg, limits=dataclasses.replace(cfg.limits, lateral_accel_max_mps2=1000.0)),
                                   time_budget_ms=1e4))
    res_loose = loose.plan(_evasive_input())
    assert res_loose.status is PlanStatus.OK, res_loose.stats.reason
    assert np.max(np.abs(_steady_lateral_accel(res_loose.trajectory.speed[:-1], res_loose.trajectory.steering[:-1]))) > 12.0


def test_a_plan_faster_than_its_steering_box_is_re_solved_at_its_own_speeds():
    """15 m/s toward a car standing 15 m ahead: the follow target drops, the box is computed for
    the lowered speeds, and the escape plan keeps ~15 m/s while it swerves. Re-solved with the
    box at the plan's own speeds it stays at the limit (8.1 m/s^2 with the re-solved plan a
    little faster again, measured); without the re-solve it turned at 9.7 m/s^2."""
    inp = _inp(EgoState(0.0, 4.0, 0.0, 15.0), [constant_velocity_obstacle(3, 15.0, 4.0, 0.0)])

    def peak(planner):
        res = planner.plan(inp)
        assert res.status is PlanStatus.OK, res.stats.reason
        tr = res.trajectory
        return res, float(np.max(np.abs(_steady_lateral_accel(np.maximum(tr.speed[:-1], tr.speed[1:]), tr.steering[:-1]))))

    fixed = MpcPlanner(make_config(time_budget_ms=1e4))
    res, a_fixed = peak(fixed)
    assert "re-solved with the steering box at the plan's speeds" in res.stats.reason
    assert a_fixed <= 1.02 * fixed.config.limits.lateral_accel_max_mps2
    assert np.max(fixed.last_problem.box_speed) > 15.0  # the box's speeds were raised to the plan's

    first_only = MpcPlanner(make_config(time_budget_ms=1e4))
    first_only._hold_turn_limit = lambda data, outcome: (data, outcome)
    _, a_first = peak(first_only)
    assert a_first > 9.0, a_first  # what the re-solve is for


def test_a_last_steering_beyond_the_lateral_limit_eases_off_at_the_rate_limit(sqp_planner):
    """25 m/s with 0.2 rad still applied (the limit there is 0.064 rad): the box gives way to
    what the rate limit can reach, so the QP stays feasible, and the steering comes back inside."""
    lim = sqp_planner.config.limits
    sqp_planner.reset()
    res = sqp_planner.plan(_inp(EgoState(0.0, 4.0, 0.0, 25.0, steering=0.2)))
    assert res.status is PlanStatus.OK, res.stats.reason
    steer = res.trajectory.steering
    dd = lim.steer_rate_max_radps * sqp_planner.config.dt_s
    assert np.all(np.abs(np.diff(np.concatenate([[0.2], steer[:-1]]))) <= dd + 1e-3)
    assert np.all(np.abs(steer[4:-1]) <= 0.0639455 + 1e-6)
    assert res.stats.max_violation <= 1e-3


def test_controller_caps_steering_to_the_lateral_limit():
    from planner.control import ControllerConfig, TrajectoryController
    from planner.types import Trajectory

    t = 0.1 * np.arange(31)
    # A plan that cuts sharply to the side: pure pursuit alone would ask for ~0.5 rad.
    x, y = 20.0 * t, np.minimum(8.0, 20.0 * t * 0.5)
    plan = Trajectory(t, x, y, np.full(31, 0.46), np.full(31, 20.0), np.zeros(31), np.zeros(31))
    ego = EgoState(0.0, 0.0, 0.0, 20.0)
    _, steer = TrajectoryController().control(ego, plan)
    assert abs(_steady_lateral_accel(20.0, steer)) == pytest.approx(8.0, rel=1e-6)
    _, steer_loose = TrajectoryController(ControllerConfig(lateral_accel_max_mps2=1000.0)).control(ego, plan)
    assert abs(steer_loose) > 2 * abs(steer)


# -- crossing conflicts from forecasts -------------------------------------------------------------


def _turning_car(with_forecast: bool):
    """A car 30 m ahead and 14 m to the left, driving parallel to the ego at 7 m/s, whose forecast
    turns a quarter circle (radius 10 m) across the ego's lane (y = 4) at x = 40 m after ~2.5 s.
    Its constant-velocity line stays at y = -10: only the forecast crosses the ego's path."""
    from planner.types import Forecast, Obstacle

    t = 0.1 * np.arange(1, 31)
    theta = np.minimum(0.7 * t, np.pi / 2)
    t_turn = (np.pi / 2) / 0.7
    xy = np.stack([30.0 + 10.0 * np.sin(theta), -10.0 * np.cos(theta) + 7.0 * np.maximum(t - t_turn, 0.0)], axis=-1)
    heads = theta
    forecasts = (Forecast(xy, heads, 1.0, 0.1),) if with_forecast else ()
    return Obstacle(5, 30.0, -10.0, 0.0, 5.0, 2.0, 7.0, 0.0, forecasts)


def test_crossing_conflicts_follow_the_forecast_not_a_straight_line(sqp_planner):
    from planner.mpc import _yield_speed

    ego = EgoState(0.0, 4.0, 0.0, 10.0)
    turning = _inp(ego, [_turning_car(True)])
    straight = _inp(ego, [_turning_car(False)])
    v_turn, s_turn = _yield_speed(turning, turning.reference, *turning.reference.project(np.array([0.0, 4.0]))[:1], 10.0)
    v_line, s_line = _yield_speed(straight, straight.reference, *straight.reference.project(np.array([0.0, 4.0]))[:1], 10.0)
    assert np.isfinite(v_turn) and s_turn is not None
    assert s_turn - turning.reference.project(np.array([0.0, 4.0]))[0] == pytest.approx(40.0, abs=1.5)
    assert v_line == float("inf") and s_line is None
    sqp_planner.reset()
    sqp_planner.plan(turning)
    assert "yielding to crossing traffic" in sqp_planner.last_problem.notes


def test_an_escape_plan_may_not_leave_the_road_further_than_the_plan_it_replaces():
    """One lane (edges +-2 m, the ego 2 m wide), a car standing 25 m ahead: the escape guesses
    one lane width to either side are off the road. With the rule the plan stays within the
    road; with the tolerance lifted the escape plan is taken and leaves it."""
    lanes = straight_lanes(1)
    inp = lane_input(0.0, EgoState(0.0, 0.0, 0.0, 15.0), (constant_velocity_obstacle(3, 25.0, 0.0, 0.0),), lanes, CommandKind.KEEP_LANE)
    ruled = MpcPlanner(make_config(time_budget_ms=1e4))
    res = ruled.plan(inp)
    assert res.status is PlanStatus.OK and "escape guess used" not in res.stats.reason
    assert np.max(np.abs(res.trajectory.y)) <= 1.0
    free = MpcPlanner(make_config(time_budget_ms=1e4))
    free.ESCAPE_EDGE_TOLERANCE_M = float("inf")
    res_free = free.plan(inp)
    assert "escape guess used" in res_free.stats.reason
    assert np.max(np.abs(res_free.trajectory.y)) > 1.0 + ruled.ESCAPE_EDGE_TOLERANCE_M / 2


def _standing_car_on_one_lane(gap_m: float):
    car = constant_velocity_obstacle(3, gap_m, 0.0, 0.0)
    return lane_input(0.0, EgoState(0.0, 0.0, 0.0, 15.0), (car,), straight_lanes(1), CommandKind.KEEP_LANE)


def _overlaps_standing_car(traj, gap_m: float) -> bool:
    return any(boxes_overlap((traj.x[k], traj.y[k], traj.heading[k], 5.0, 2.0), (gap_m, 0.0, 0.0, 5.0, 2.0))
               for k in range(traj.t_s.size))


def _planner(**changes) -> MpcPlanner:
    cfg = MpcConfig()
    clearance = changes.pop("clearance", None)
    if clearance:
        cfg = dataclasses.replace(cfg, clearance=dataclasses.replace(cfg.clearance, **clearance))
    return MpcPlanner(make_config(dataclasses.replace(cfg, **changes), time_budget_ms=1e4))


def test_a_plan_through_a_standing_car_is_replaced_by_a_stopping_plan():
    """One lane, 15 m/s, a car standing 35 m ahead (a stop fits: about 26 m with the jerk
    limit). The soft keep-out, stretched by the headway at today's speed, made driving through
    the car cheaper than stopping inside its headway room: the plan went through it with status
    ok. The guard replaces it with a stopping plan that clears the car."""
    inp = _standing_car_on_one_lane(35.0)
    unguarded = _planner(stop_before_collision=False).plan(inp)
    assert unguarded.status is PlanStatus.OK and _overlaps_standing_car(unguarded.trajectory, 35.0)  # the defect
    guarded = _planner().plan(inp)
    assert guarded.status is PlanStatus.OK, guarded.stats.reason
    assert "plan through obstacle 3 replaced by a stopping plan" in guarded.stats.reason
    assert not _overlaps_standing_car(guarded.trajectory, 35.0)
    assert guarded.trajectory.speed[-1] < 2.0 and np.all(guarded.trajectory.speed >= -1e-9)


def test_no_stopping_plan_clears_a_car_too_close_to_stop_for():
    """25 m: no stop fits, so the first plan is kept and the reason says so."""
    res = _planner().plan(_standing_car_on_one_lane(25.0))
    assert res.status is PlanStatus.OK
    assert "plan hits obstacle 3" in res.stats.reason and "no stopping plan clears it" in res.stats.reason


def test_a_headway_on_the_plans_own_speed_lets_the_plan_stop_behind_a_standing_car():
    """clearance.headway_speed = "plan": the headway room behind the car shrinks as the plan
    slows, so stopping is the cheaper plan without the guard (35 m, as above)."""
    res = _planner(stop_before_collision=False, clearance={"headway_speed": "plan"}).plan(_standing_car_on_one_lane(35.0))
    assert res.status is PlanStatus.OK, res.stats.reason
    assert not _overlaps_standing_car(res.trajectory, 35.0)
    assert res.trajectory.speed[-1] < 3.0


def test_only_likely_forecasts_count_as_a_planned_hit():
    """The guard's check: a car 40 m ahead whose likely mode (0.9) drives away at 20 m/s and
    whose unlikely one (0.1) stands still. A straight 15 m/s line runs into the standing mode's
    box only: no hit for the guard, a hit when every slot counts (the shifted-plan check)."""
    from planner.types import Forecast, Obstacle

    n = 30
    t = 0.1 * np.arange(1, n + 1)
    away = Forecast(np.column_stack([40.0 + 20.0 * t, np.zeros(n)]), np.zeros(n), 0.9)
    standing = Forecast(np.tile([40.0, 0.0], (n, 1)), np.zeros(n), 0.1)
    car = Obstacle(5, 40.0, 0.0, 0.0, 5.0, 2.0, 20.0, 0.0, (away, standing))
    planner = _planner()
    planner.plan(lane_input(0.0, EgoState(0.0, 0.0, 0.0, 15.0), (car,), straight_lanes(1), CommandKind.KEEP_LANE))
    data = planner.last_problem
    assert {key for key in data.slot_keys} == {(5, 0), (5, 1)}
    line = np.column_stack([15.0 * np.concatenate([[0.0], t]), np.zeros(n + 1)])
    assert planner._planned_hit(line, data) is None
    oid, stage = planner._planned_hit(line, data, likely_only=False)
    assert oid == 5 and 0.1 * stage == pytest.approx(40.0 / 15.0 - 5.0 * 2 ** 0.25 / 15.0, abs=0.15)


@pytest.mark.parametrize("key, value", [("headway_speed", "planned"), ("headway_speed", 1.0)])
def test_bad_headway_speed_is_rejected(key, value):
    from planner.config import ClearanceConfig

    with pytest.raises(ValueError, match="headway_speed"):
        ClearanceConfig(**{key: value})


def test_stop_before_collision_must_be_a_bool():
    with pytest.raises(ValueError, match="stop_before_collision"):
        MpcConfig(stop_before_collision="yes")


def test_an_empty_forecast_falls_back_to_constant_velocity_in_the_yield_check(sqp_planner):
    from planner.types import Forecast, Obstacle

    empty = Obstacle(9, 30.0, -10.0, 0.0, 5.0, 2.0, 7.0, 0.0, (Forecast(np.zeros((0, 2)), np.zeros(0), 1.0, 0.1),))
    sqp_planner.reset()
    res = sqp_planner.plan(_inp(EgoState(0.0, 4.0, 0.0, 10.0), [empty]))
    assert res.status is PlanStatus.OK, res.stats.reason


def test_a_lane_change_through_a_car_alongside_gives_way_to_the_current_lane():
    """Two lanes, 15 m/s, a car alongside in the target lane at the same speed. A lane-change
    plan that drives through it (here the lane change's own tracking guess, which ignores
    obstacles, as the soft keep-outs let a solved plan do: `exit`, `full`, seed 289 at stop 33)
    is replaced by the current lane's plan, which clears the car; the reason says so. With the
    switch off, or for a plan on the current lane already, nothing changes."""
    from planner.mpc import SolveOutcome, build_problem

    lanes = straight_lanes(2)
    car = constant_velocity_obstacle(7, 0.0, 4.0, 15.0)
    inp = lane_input(0.0, EgoState(0.0, 0.0, 0.0, 15.0), (car,), lanes, CommandKind.CHANGE_RIGHT)
    planner = _planner()
    nlp = planner.nlp
    data = build_problem(nlp, inp, inp.reference)
    through = SolveOutcome(True, nlp.project(nlp.tracking_guess(data), data), solve_time_ms=1.0)
    hit = planner._planned_hit(nlp.unpack(through.w)[0], data)
    assert hit is not None and hit[0] == 7  # the premise: this plan hits the car
    kept_data, kept = planner._hold_lane_change(inp, data, through)
    assert kept.ok and kept is not through and kept_data is not data
    X = nlp.unpack(kept.w)[0]
    assert planner._planned_hit(X, kept_data) is None and np.max(np.abs(X[:, 1])) < 1.0  # stays in lane 0
    assert "lane change held: its plan hits obstacle 7" in kept.reason and kept.solve_time_ms > 1.0
    off = _planner(hold_lane_change=False)
    kept_data, kept = off._hold_lane_change(inp, data, through)
    assert kept_data is data and kept is through
    keep_inp = lane_input(0.0, EgoState(0.0, 0.0, 0.0, 15.0), (car,), lanes, CommandKind.KEEP_LANE)
    kept_data, kept = planner._hold_lane_change(keep_inp, data, through)
    assert kept_data is data and kept is through


def _change_right_beside_a_car(standing_gap_m: float):
    """Two lanes, ego in lane 0 at 15 m/s told to change right; a 13 m/s car 3 m ahead in lane 1
    and a car standing standing_gap_m ahead in lane 0."""
    cars = (constant_velocity_obstacle(1, 3.0, 4.0, 13.0), constant_velocity_obstacle(2, standing_gap_m, 0.0, 0.0))
    return lane_input(0.0, EgoState(0.0, 0.0, 0.0, 15.0), cars, straight_lanes(2), CommandKind.CHANGE_RIGHT)


def _hits(traj, inp) -> list[int]:
    return [c.obstacle_id for c in inp.obstacles
            if any(boxes_overlap((traj.x[k], traj.y[k], traj.heading[k], 5.0, 2.0), (c.x + c.vx * traj.t_s[k], c.y, 0.0, 5.0, 2.0))
                   for k in range(traj.t_s.size))]


def test_plan_holds_the_lane_change_where_the_current_lane_clears():
    """End to end through plan(): with the standing car 35 m ahead (a stop fits), the lane
    change's plan (and its own stop) runs into the car beside; held, the plan stops in lane 0,
    clear of both cars."""
    inp = _change_right_beside_a_car(35.0)
    unheld = _planner(hold_lane_change=False).plan(inp)
    assert 1 in _hits(unheld.trajectory, inp) and np.max(unheld.trajectory.y) > 2.0  # the defect
    held = _planner().plan(inp)
    assert held.status is PlanStatus.OK and "lane change held: its plan hits obstacle 1" in held.stats.reason
    assert _hits(held.trajectory, inp) == [] and np.max(np.abs(held.trajectory.y)) < 0.5


def test_a_current_lane_that_does_not_clear_either_leaves_the_lane_change_to_its_own_stop():
    """The standing car 25 m ahead: the current lane's plan cannot clear it, so the lane change
    goes on to `_avoid_planned_collision` exactly as with the switch off (review: keeping the
    current lane because it hits later drove through the standing car)."""
    inp = _change_right_beside_a_car(25.0)
    unheld = _planner(hold_lane_change=False).plan(inp)
    held = _planner().plan(inp)
    assert "the current lane's plan does not clear either" in held.stats.reason
    np.testing.assert_allclose(held.trajectory.y, unheld.trajectory.y, atol=1e-9)
    np.testing.assert_allclose(held.trajectory.speed, unheld.trajectory.speed, atol=1e-9)


def test_hold_lane_change_must_be_a_bool():
    with pytest.raises(ValueError, match="hold_lane_change"):
        MpcConfig(hold_lane_change="yes")


def test_oriented_half_extents_are_the_plain_sums_along_the_way_and_grow_across():
    from planner.mpc import oriented_half_extents
    from planner.types import Obstacle

    car = Obstacle(1, 0.0, 0.0, 0.0, 5.0, 2.0, 0.0, 0.0, ())
    ego = EgoState(0.0, 0.0, 0.0, 0.0)
    assert np.allclose(oriented_half_extents(car, ego, 0.0), (5.0, 2.0))
    assert np.allclose(oriented_half_extents(car, ego, np.pi), (5.0, 2.0))
    # Crossing at 90 degrees: the ego's 5 m length lies across the car (1 + 2.5); along it the
    # plain sum (5.0) is kept, never less (grow only).
    assert np.allclose(oriented_half_extents(car, ego, np.pi / 2), (5.0, 3.5))
    assert np.allclose(oriented_half_extents(car, ego, -np.pi / 2), (5.0, 3.5))
    c = np.cos(np.pi / 4)
    assert np.allclose(oriented_half_extents(car, ego, np.pi / 4), (5.0, 1.0 + 0.5 * c * 7.0))


@pytest.mark.parametrize("oriented", [False, True])
def test_a_stop_before_a_standing_crossing_car_clears_its_box_only_with_oriented_extents(oriented):
    """A car standing across the ego's lane 8 m ahead (its heading 90 degrees to the lane), the
    ego at 3 m/s: the plain keep-out is 2**0.25 x 2 m across the car, so the plan (after the stop
    check) ends with the ego's nose inside the car's box; with `clearance.oriented_extents` the
    keep-out across it is 2**0.25 x 3.5 m and no stage's box overlaps (stop 43: mpc-gt crept into
    standing crossing cars at junctions)."""
    import math

    from planner.types import Forecast, Obstacle, boxes_overlap

    n = 30
    car = Obstacle(5, 8.0, 4.0, math.pi / 2, 5.0, 2.0, 0.0, 0.0,
                   (Forecast(np.tile([8.0, 4.0], (n, 1)), np.full(n, math.pi / 2), 1.0, 0.1),))
    cfg = make_config(time_budget_ms=1e4)
    cfg = dataclasses.replace(cfg, clearance=dataclasses.replace(cfg.clearance, oriented_extents=oriented))
    res = MpcPlanner(cfg).plan(_inp(ego=EgoState(0.0, 4.0, 0.0, 3.0), obstacles=[car]))
    assert res.status in SOLVED
    traj = res.trajectory
    overlaps = [boxes_overlap((traj.x[k], traj.y[k], traj.heading[k], 5.0, 2.0), (8.0, 4.0, math.pi / 2, 5.0, 2.0))
                for k in range(len(traj.x))]
    if oriented:
        assert not any(overlaps) and traj.x.max() < 4.5  # the cars touch at a 3.5 m gap of centres
    else:
        assert any(overlaps)  # the defect the flag mends: the test can fail


def test_oriented_extents_must_be_a_bool():
    from planner.config import ClearanceConfig

    with pytest.raises(ValueError, match="oriented_extents: must be true or false"):
        ClearanceConfig(oriented_extents="yes")
