"""The bench's switch cases run a switch off and on and report both (no timing assertions:
bench, not tests)."""

import numpy as np

from pipeline.bench import (bench_crossing_switch, bench_ego_overlap_switch, bench_lane_change_switches, bench_near_field_switch,
                            bench_steering_switch, bench_threads_switch, machine_description)


def test_crossing_switch_case_reports_both_settings():
    out = bench_crossing_switch(steps=3, repeats=1)
    assert out["scenario"] == "intersection-left" and out["frames_each"] == 3
    for key in ("off", "on"):
        for stage in ("total", "tracker"):
            assert 0 < out[f"{key}_{stage}_median_ms"] <= out[f"{key}_{stage}_p95_ms"]
    assert np.isclose(out["step_ratio_median"], out["on_total_median_ms"] / out["off_total_median_ms"])


def test_lane_change_switches_case_reports_both_settings_and_the_planner_stage():
    out = bench_lane_change_switches(steps=3, repeats=1)
    assert out["scenario"] == "exit" and out["frames_each"] == out["frames_off"] == 3
    for key in ("off", "on"):
        for stage in ("total", "tracker", "planner"):
            assert 0 < out[f"{key}_{stage}_median_ms"] <= out[f"{key}_{stage}_p95_ms"]
    assert np.isclose(out["step_ratio_median"], out["on_total_median_ms"] / out["off_total_median_ms"])


def test_ego_overlap_switch_case_counts_the_frames_the_switch_acted_on():
    out = bench_ego_overlap_switch(steps=3, repeats=1)
    assert out["scenario"] == "highway" and out["frames_each"] == 3
    assert 0 < out["on_tracker_median_ms"] <= out["on_tracker_p95_ms"]
    # With the switch on no input reaches the MPC overlapping the ego; the counts are whole frames.
    assert out["on_frames_with:overlaps the ego"] == 0
    assert all(0 <= out[f"{k}_frames_with:{t}"] <= 3 for k in ("off", "on") for t in ("overlaps the ego", "obstacle_moved_off_ego"))


def test_near_field_switch_case_counts_the_frames_the_near_field_kept_a_detection():
    out = bench_near_field_switch(steps=4, repeats=1)
    assert out["scenario"] == "highway-dense" and out["seed"] == 369 and out["frames_each"] == 4
    assert 0 < out["on_tracker_median_ms"] <= out["on_tracker_p95_ms"]
    # On, a detection scored in [0.2, 0.35) within 15 m reaches the tracker in the first frames.
    assert out["frames_off"] == 4 and 1 <= out["on_frames_with:near_field_detection"] <= 4


def test_steering_switch_case_times_both_steering_sources_and_the_planner_stage():
    out = bench_steering_switch(steps=3, repeats=1)
    assert out["scenario"] == "highway" and out["frames_each"] == out["frames_off"] == 3
    for key in ("off", "on"):
        for stage in ("total", "planner"):
            assert 0 < out[f"{key}_{stage}_median_ms"] <= out[f"{key}_{stage}_p95_ms"]
    assert np.isclose(out["step_ratio_median"], out["on_total_median_ms"] / out["off_total_median_ms"])


def test_threads_switch_case_drives_the_same_with_one_and_auto_threads():
    """The case's claim is that the thread count changes speed only: the same controls frame by
    frame with one thread and with auto, and the perception stage timed for both. (On a
    one-core machine auto is one thread and the case compares a setting with itself.)"""
    out = bench_threads_switch(steps=4, repeats=1)
    assert out["scenario"] == "highway" and out["frames_each"] == out["frames_off"] == 4
    assert out["auto_threads"] >= 1
    assert out["same_driving"] is True
    for key in ("off", "on"):
        assert 0 < out[f"{key}_perception_median_ms"] <= out[f"{key}_perception_p95_ms"]


def test_a_switch_that_changes_the_controls_is_not_reported_as_the_same_driving():
    from pipeline.bench import bench_switch

    out = bench_switch(("smoothing=true",), ("smoothing=false",), "highway", steps=3, repeats=1)
    assert out["same_driving"] is False


def test_the_bench_names_the_machine_it_timed():
    import torch

    machine = machine_description()
    assert machine["cpu_count"] >= 1 and machine["processor"] is not None
    assert machine["torch_cpu_capability"] == torch.backends.cpu.get_cpu_capability()
