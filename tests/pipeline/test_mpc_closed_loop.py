"""Swapping the MPC's cost set changes closed-loop behaviour as it should: the same seeded
highway episode (with a lane-change command) driven by `mpc-gt` with the comfortable cost set
has lower jerk than with the assertive one, and the run is reproducible (same seed, same
motion: the planner's time budget is reported, not enforced, by default)."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.evaluate import load_stack_config
from pipeline.stacks import build_stack
from sims.metrics import comfort_signals
from sims.runner import run_episode
from sims.scenarios import get_scenario

STEPS = 70  # 7 s: the first lane-change command comes at 3-5 s


def _run(costs: str):
    # Interpreted CasADi functions: no 5-20 s C compile on a fresh machine.
    cfg = load_stack_config(None, (f"planner_costs={costs}", "mpc.solver.compile_functions=false"))
    record = run_episode(get_scenario("highway"), build_stack("mpc-gt", cfg), seed=0, max_steps=STEPS)
    speed = np.array([f.ego.speed for f in record.frames])
    heading = np.array([f.ego.heading for f in record.frames])
    sig = comfort_signals(speed, heading, record.dt_s)
    statuses = [f.status for f in record.frames]
    return record, sig, statuses


@pytest.fixture(scope="module")
def runs():
    return {name: _run(name) for name in ("comfortable", "assertive")}


def test_comfortable_cost_set_gives_lower_jerk(runs):
    rms = {name: float(np.sqrt(np.mean(sig["lon_jerk"] ** 2))) for name, (_, sig, _) in runs.items()}
    peak_acc = {name: float(np.max(np.abs(sig["lon_accel"]))) for name, (_, sig, _) in runs.items()}
    assert rms["comfortable"] < rms["assertive"], (rms, peak_acc)
    for name, (record, _, statuses) in runs.items():
        assert not record.crashed, name
        assert statuses.count("ok") >= 0.9 * len(statuses), (name, statuses)  # fallbacks stay rare


def test_same_seed_same_motion(runs):
    record, _, _ = runs["comfortable"]
    again, _, _ = _run("comfortable")
    a = np.array([[f.ego.x, f.ego.y, f.ego.speed] for f in record.frames])
    b = np.array([[f.ego.x, f.ego.y, f.ego.speed] for f in again.frames])
    np.testing.assert_array_equal(a, b)


@pytest.mark.parametrize("start, fraction", [("command", 0.5), ("profile", 1.0)])
def test_smoothed_braking_ramp_follows_smoothing_start(start, fraction):
    """highway-dense seed 55 starts 10 m behind a car 5 m/s slower: the plan brakes at once.
    While the plan is smoothed, each command steps by the smoother's jerk limit (jerk * dt) when
    the profile goes on from its own end ("profile"), by half of it when it restarts from the
    command, the interval's mean ("command", the default)."""
    cfg = load_stack_config(None, ("mpc.solver.compile_functions=false", f"smoothing_start={start}"))
    record = run_episode(get_scenario("highway-dense"), build_stack("mpc-gt", cfg), seed=55, max_steps=5)
    accel = np.array([f.control.acceleration for f in record.frames])
    smoothed = [not any(e.startswith("smoothing:") for e in f.events) for f in record.frames]
    step = cfg.smoother.jerk_max_mps3 * record.dt_s
    assert all(smoothed[:4]), [f.events for f in record.frames]
    np.testing.assert_allclose(np.diff(accel[:4]), -fraction * step, rtol=0.05)
    assert not record.frames[-1].crashed


def test_unknown_smoothing_start_is_an_error_naming_the_key():
    with pytest.raises(ValueError, match="smoothing_start"):
        load_stack_config(None, ("smoothing_start=end",))


def _heading_steering(steering: str, scenario: str, seed: int, steps: int):
    cfg = load_stack_config(None, ("mpc.solver.compile_functions=false", f"steering={steering}"))
    record = run_episode(get_scenario(scenario), build_stack("mpc-gt", cfg), seed=seed, max_steps=steps)
    heading = np.array([(f.ego.heading + np.pi) % (2 * np.pi) - np.pi for f in record.frames])
    steer = np.array([f.control.steering for f in record.frames])
    return record, heading, steer, cfg


@pytest.fixture(scope="module")
def slow_lane_change():
    """highway-dense seed 436: a change left issued at 6 m/s (frame 115), mid-way through a
    change right, nothing near (found at stop 41: with pure pursuit the ego turned 1.31 rad off
    the road and stood across the outermost lane until the time limit)."""
    return {s: _heading_steering(s, "highway-dense", 436, 140) for s in ("plan", "pursuit")}


def test_steering_from_the_plan_keeps_a_slow_lane_change_on_the_road(slow_lane_change):
    record, heading, steer, cfg = slow_lane_change["plan"]
    assert np.max(np.abs(heading)) < 0.5, np.max(np.abs(heading))
    assert not any(f.offroad or f.crashed for f in record.frames)
    # The command moves as the plan's steering does: within the MPC's steering-rate limit
    # (plus rounding), where pure pursuit jumped by up to 0.46 rad a frame here. (A braking
    # fallback would steer straight at once, as pure pursuit does on it; none occurs here.)
    assert np.max(np.abs(np.diff(steer))) <= cfg.mpc.limits.steer_rate_max_radps * 0.1 + 1e-6


def test_pure_pursuit_still_reproduces_the_spin(slow_lane_change):
    """The other setting of the same switch on the same episode: the test above can fail."""
    _, heading, steer, _ = slow_lane_change["pursuit"]
    assert np.max(np.abs(heading)) > 1.0
    assert np.max(np.abs(np.diff(steer))) > 0.2


def test_unknown_steering_source_is_an_error_naming_the_key():
    with pytest.raises(ValueError, match="steering must be one of plan, pursuit"):
        load_stack_config(None, ("steering=wheel",))
