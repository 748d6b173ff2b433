"""Config validation and the cost-term registry."""

from __future__ import annotations

from pathlib import Path

import pytest

from planner.config import MpcConfig, MpcLimits, SmootherConfig
from planner.costs import COST_TERMS, get_cost_term

CONFIGS = Path(__file__).resolve().parents[2] / "configs" / "planner"


def test_registry_rejects_unknown_term():
    with pytest.raises(KeyError, match="no_such_term"):
        get_cost_term("no_such_term")
    with pytest.raises(ValueError, match="weights.no_such_term"):
        MpcConfig(weights={"lane_tracking": 1.0, "no_such_term": 1.0})


def test_every_registered_term_is_a_function():
    assert all(callable(f) for f in COST_TERMS.values())


@pytest.mark.parametrize("bad, field", [
    (dict(weights={"lane_tracking": -1.0}), "weights.lane_tracking"),
    (dict(horizon_s=3.05), "horizon_s"),
    (dict(dt_s=0.0), "dt_s"),
    (dict(limits=MpcLimits(accel_min_mps2=-3.0), brake_decel_mps2=4.0), "brake_decel_mps2"),
])
def test_bad_values_name_the_field(bad, field):
    with pytest.raises(ValueError, match=field.replace(".", r"\.")):
        MpcConfig(**bad)


def test_limits_bounded_to_simulator():
    with pytest.raises(ValueError, match="accel_max_mps2"):
        MpcLimits(accel_max_mps2=6.0)
    with pytest.raises(ValueError, match="steer_max_rad"):
        MpcLimits(steer_max_rad=1.0)


def test_from_dict_rejects_unknown_keys_by_dotted_name():
    with pytest.raises(ValueError, match=r"limits\.jerk_max"):
        MpcConfig.from_dict({"limits": {"jerk_max": 3.0}})
    with pytest.raises(ValueError, match="cruise_speed"):
        MpcConfig.from_dict({"cruise_speed": 3.0})
    with pytest.raises(ValueError, match=r"solver\.name"):
        MpcConfig.from_dict({"solver": {"name": "qpoases"}})
    with pytest.raises(ValueError, match="horizon_s"):
        MpcConfig.from_dict({"horizon_s": "long"})
    with pytest.raises(ValueError, match="accel_min_mps2"):
        SmootherConfig.from_dict({"accel_min_mps2": 1.0})


@pytest.mark.parametrize("name", ["default", "comfortable", "assertive"])
def test_shipped_configs_load(name):
    cfg = MpcConfig.from_toml(CONFIGS / f"{name}.toml")
    assert cfg.n_steps == 30
    assert set(cfg.weights) <= set(COST_TERMS)


def test_missing_file_named():
    with pytest.raises(ValueError, match="nope.toml"):
        MpcConfig.from_toml(CONFIGS / "nope.toml")


def test_heading_excess_is_zero_within_its_band_and_quadratic_beyond():
    import casadi as ca
    import numpy as np

    from planner.costs import HEADING_EXCESS_RAD, SymbolicProblem, heading_excess

    def cost(headings, ref=0.0):
        n = len(headings) - 1
        x = np.zeros((n + 1, 4))
        x[:, 2] = headings
        z = lambda a: ca.SX(np.atleast_2d(a))
        p = SymbolicProblem(x=z(x), u=z(np.zeros((n, 2))), s_obs=z(np.zeros((n, 1))), s_edge=z(np.zeros((n, 1))),
                            u_prev=z(np.zeros((2, 1))), ref_xy=z(np.zeros((n + 1, 2))), ref_heading=z(np.full((n + 1, 1), ref)),
                            v_target=z(np.zeros((n + 1, 1))), v_nominal=z(np.zeros((n + 1, 1))), slot_weight=z(np.zeros((1, 1))),
                            dt=0.1, wheelbase=5.0)
        return float(ca.evalf(heading_excess(p)))

    assert cost([0.0, 0.5, -0.5, HEADING_EXCESS_RAD]) == 0.0
    # k = 0 is the current state, not the plan's: it costs nothing.
    assert cost([1.5, 0.0, 0.0, 0.0]) == 0.0
    assert cost([0.0, 1.0, -1.0, 1.6]) == pytest.approx(0.1 * ((1.0 - HEADING_EXCESS_RAD) ** 2 * 2 + (1.6 - HEADING_EXCESS_RAD) ** 2))
    assert cost([3.0, 3.0, 3.0], ref=3.0) == 0.0  # relative to the reference


def test_controller_steering_rate_limit():
    import numpy as np

    from planner.control import ControllerConfig, TrajectoryController
    from planner.types import EgoState, Trajectory

    t = 0.1 * np.arange(31)
    plan = Trajectory(t, 7.0 * t, np.minimum(4.0, 7.0 * t * 0.6), np.full(31, 0.5), np.full(31, 7.0), np.zeros(31), np.zeros(31))
    ego = EgoState(0.0, 0.0, 0.0, 7.0, steering=0.1)
    _, free = TrajectoryController().control(ego, plan)
    _, limited = TrajectoryController(ControllerConfig(steer_rate_max_radps=0.5)).control(ego, plan)
    assert free > 0.3  # pure pursuit alone jumps
    assert limited == pytest.approx(0.1 + 0.5 * 0.1)
    with pytest.raises(ValueError, match="steer_rate_max_radps"):
        ControllerConfig(steer_rate_max_radps=0.0)
