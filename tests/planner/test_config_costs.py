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
