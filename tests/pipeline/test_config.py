"""Typed TOML configs: unknown keys, wrong types, out-of-range values and malformed --set."""

from dataclasses import dataclass, field

import pytest

from pipeline.config import ConfigError, apply_overrides, from_dict, load, parse_override
from pipeline.stacks import StackConfig


@dataclass(frozen=True)
class Inner:
    gain: float = 1.0
    name: str = "a"

    def __post_init__(self):
        if self.gain < 0:
            raise ValueError("gain must be >= 0")


@dataclass(frozen=True)
class Outer:
    inner: Inner = field(default_factory=Inner)
    steps: int = 3
    flags: tuple[str, ...] = ()
    weights: dict[str, float] = field(default_factory=dict)


def test_defaults_and_nested_values():
    cfg = from_dict(Outer, {"inner": {"gain": 2}, "steps": 5, "flags": ["x"], "weights": {"a": 1}})
    assert cfg.inner.gain == 2.0 and cfg.steps == 5 and cfg.flags == ("x",) and cfg.weights == {"a": 1.0}


@pytest.mark.parametrize(
    "data, key",
    [
        ({"inner": {"gian": 1.0}}, "inner.gian"),
        ({"stepz": 1}, "stepz"),
        ({"steps": 1.5}, "steps"),
        ({"steps": True}, "steps"),
        ({"inner": {"gain": "fast"}}, "inner.gain"),
        ({"inner": {"gain": -1.0}}, "inner"),
        ({"flags": "x"}, "flags"),
        ({"inner": 3}, "inner"),
    ],
)
def test_errors_name_the_key(data, key):
    with pytest.raises(ConfigError, match=key.replace(".", r"\.")):
        from_dict(Outer, data)


def test_overrides():
    data = apply_overrides({"inner": {"gain": 1.0}}, ["inner.gain=3.5", "inner.name=word", "steps=7"])
    cfg = from_dict(Outer, data)
    assert cfg.inner.gain == 3.5 and cfg.inner.name == "word" and cfg.steps == 7
    for bad in ["nokey", "=3", "a..b=1", "a.b="]:
        with pytest.raises(ConfigError, match="malformed --set"):
            parse_override(bad)


def test_shipped_stack_config_loads(tmp_path):
    cfg = load(StackConfig, "configs/stack/default.toml")
    assert cfg.idm.cruise_speed_mps > 0
    with pytest.raises(ConfigError, match="idm.speedy"):
        load(StackConfig, "configs/stack/default.toml", ["idm.speedy=1"])
    assert load(StackConfig, "configs/stack/default.toml", ["perception.forecast_source=tracker"]).perception.forecast_source == "tracker"
    with pytest.raises((ConfigError, ValueError), match="forecast_source"):
        load(StackConfig, "configs/stack/default.toml", ["perception.forecast_source=oracle"])
    with pytest.raises((ConfigError, ValueError), match="obstacle_inflation"):
        load(StackConfig, "configs/stack/default.toml", ["perception.obstacle_inflation_lat_m=-1"])
    with pytest.raises(ConfigError, match=r"lane_snap_m .*\(from --set perception.lane_snap_m\)$"):
        load(StackConfig, "configs/stack/default.toml", ["perception.lane_snap_m=-1"])
    assert load(StackConfig, "configs/stack/default.toml", ["perception.lane_snap_m=2"]).perception.lane_snap_m == 2.0
    with pytest.raises(ConfigError, match="config file not found"):
        load(StackConfig, tmp_path / "missing.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("[idm\n")
    with pytest.raises(ConfigError, match="not valid TOML"):
        load(StackConfig, bad)


def test_stack_errors_name_where_the_bad_value_came_from(tmp_path):
    from pipeline.evaluate import load_stack_config

    with pytest.raises(ConfigError, match=r"lane_snap_m .*\(from --set perception.lane_snap_m\)$"):
        load_stack_config(None, ("perception.lane_snap_m=-1",))
    bad = tmp_path / "stack.toml"
    bad.write_text("[perception]\nlane_snap_m = -1\n")
    with pytest.raises(ConfigError, match=r"^.*stack.toml: perception.lane_snap_m") as err:
        load_stack_config(bad, ())
    assert "--set" not in str(err.value)
    # A good override beside a bad file value is not blamed; a bad MPC override is.
    with pytest.raises(ConfigError) as err:
        load_stack_config(bad, ("tracker.min_hits=3",))
    assert "--set" not in str(err.value) and "stack.toml" in str(err.value)
    with pytest.raises(ConfigError, match=r"\(from --set mpc.limits.accel_max_mps2\)$"):
        load_stack_config(None, ("mpc.limits.accel_max_mps2=-1",))
