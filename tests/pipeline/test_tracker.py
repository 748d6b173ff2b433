"""Tracker: stable ids, birth/death, heading wrap-around and faults."""

import dataclasses

import numpy as np
import pytest

from pipeline.tracker import Detection, Tracker, TrackerConfig, TrackerState, constant_velocity_forecast


def _det(x, y, vx=10.0, vy=0.0, yaw=0.0, score=0.9, forecasts=None):
    return Detection(x, y, yaw, 5.0, 2.0, vx, vy, score, forecasts, None if forecasts is None else np.ones(len(forecasts)) / len(forecasts))


def _run(frames, config=None):
    tracker = Tracker(config or TrackerConfig())
    state = TrackerState()
    reports = []
    for dets in frames:
        state, rep = tracker.step(state, dets, 0.1)
        reports.append(rep)
    return tracker, state, reports


def test_two_objects_keep_their_ids_and_confirm_after_min_hits():
    frames = [[_det(1.0 * k, 0.0), _det(1.0 * k + 20, 4.0)] for k in range(6)]
    tracker, state, reports = _run(frames)
    assert len(Tracker.reported(state)) == 2
    ids_first = {tid for tid, _ in reports[1].matches}
    ids_last = {tid for tid, _ in reports[-1].matches}
    assert ids_first == ids_last == {1, 2}
    after_one = _run(frames[:1])[1]
    assert Tracker.reported(after_one) == ()  # min_hits = 2


def test_track_dies_after_max_age_and_coasts_before():
    frames = [[_det(1.0 * k, 0.0)] for k in range(3)] + [[] for _ in range(3)]
    _, state, reports = _run(frames, TrackerConfig(max_age=3))
    assert len(state.tracks) == 1 and state.tracks[0].misses == 3
    assert state.tracks[0].forecasts is None  # coasting tracks get constant-velocity forecasts
    np.testing.assert_allclose(state.tracks[0].position[0], 5.0, atol=0.3)  # last seen at 2 m, coasted 0.3 s at 10 m/s
    _, state, reports = _run(frames + [[]], TrackerConfig(max_age=3))
    assert state.tracks == () and reports[-1].died == (1,)
    assert "no_detections" in reports[-1].events


def test_coast_by_hits_lets_a_short_track_die_first():
    long_seen = [[_det(1.0 * k, 0.0), *([_det(1.0 * k, 20.0)] if k >= 4 else [])] for k in range(6)]
    gap = long_seen + [[] for _ in range(3)]  # then nothing for 3 frames
    cfg = TrackerConfig(max_age=8, coast_by_hits=True)
    _, state, reports = _run(gap, cfg)
    # The track matched 6 times coasts on; the one matched twice coasts 2 frames and dies at
    # its third miss.
    assert [(t.hits, t.misses) for t in state.tracks] == [(6, 3)]
    assert reports[-2].died == () and reports[-1].died == (2,)
    _, state, _ = _run(gap, TrackerConfig(max_age=8, coast_by_hits=False))  # without: both coast up to max_age
    assert sorted((t.hits, t.misses) for t in state.tracks) == [(2, 3), (6, 3)]


def test_heading_wraps_around_pi():
    frames = [[_det(0.0, 0.0, vx=-10.0, yaw=np.pi - 0.05 if k % 2 else -np.pi + 0.05)] for k in range(6)]
    _, state, _ = _run(frames)  # the yaw smoothing alone (the velocity heading is off by default)
    assert abs(abs(state.tracks[0].yaw) - np.pi) < 0.1


# The velocity heading (off by default since stop 23), alone: the yaw flip correction would
# turn these detections' 2.3 rad by pi (its own test is below).
ON = TrackerConfig(velocity_heading=True, yaw_flip_correction=False)


def test_a_moving_track_heads_along_its_velocity_a_standing_one_keeps_the_yaw():
    # A car driving along -y at 10 m/s whose detections read a yaw 2.3 rad off (the detector's
    # failure that made the MPC yield to a car in the ego's own lane).
    moving = [[_det(0.0, -1.0 * k, vx=0.0, vy=-10.0, yaw=-np.pi / 2 + 2.3)] for k in range(6)]
    _, state, _ = _run(moving, ON)
    assert abs(state.tracks[0].yaw - (-np.pi / 2)) < 0.05
    # Off (the default): the detections' yaw, which is more than 90 degrees from the velocity,
    # so the flip correction turns it by pi; without that too, the detections' yaw as read.
    _, state, _ = _run(moving)
    assert abs(state.tracks[0].yaw - (-np.pi / 2 + 2.3 - np.pi)) < 0.05
    _, state, _ = _run(moving, TrackerConfig(yaw_flip_correction=False))
    assert abs(state.tracks[0].yaw - (-np.pi / 2 + 2.3)) < 0.05
    # Standing still: the velocity has no direction to give, the detections' yaw stays.
    standing = [[_det(5.0, 5.0, vx=0.0, vy=0.0, yaw=0.7)] for _ in range(6)]
    _, state, _ = _run(standing, ON)
    assert abs(state.tracks[0].yaw - 0.7) < 1e-6
    # Near the threshold, heading across the wrap: a car driving along -x (yaw pi).
    backwards = [[_det(-1.0 * k, 0.0, vx=-10.0, vy=0.0, yaw=0.0)] for k in range(6)]
    _, state, _ = _run(backwards, ON)
    assert abs(abs(state.tracks[0].yaw) - np.pi) < 0.05
    # A slow car's velocity not yet known well (a birth's wide prior, 2.8 m/s std after two
    # frames, against 4 m/s): the yaw stays until it is (1.8 m/s std after four frames).
    slow = [[_det(0.0, -0.4 * k, vx=0.0, vy=-4.0, yaw=-np.pi / 2 + 2.3)] for k in range(6)]
    _, state, _ = _run(slow[:2], ON)
    assert abs(state.tracks[0].yaw - (-np.pi / 2 + 2.3)) < 0.05
    _, state, _ = _run(slow[:4], ON)
    assert abs(state.tracks[0].yaw - (-np.pi / 2)) < 0.05
    # Velocities never measured (every detection from an episode's first frame): the yaw stays,
    # however fast the positions move.
    unmeasured = [[dataclasses.replace(d, velocity_known=False) for d in frame] for frame in moving]
    _, state, _ = _run(unmeasured, ON)
    assert abs(state.tracks[0].yaw - (-np.pi / 2 + 2.3)) < 0.05
    # Coasting keeps the heading; both tests at zero still leave a standing car its yaw.
    _, state, _ = _run(moving + [[], []], ON)
    assert state.tracks[0].misses == 2 and abs(state.tracks[0].yaw - (-np.pi / 2)) < 0.05
    _, state, _ = _run(standing, TrackerConfig(velocity_heading=True, heading_from_velocity_mps=0.0, heading_velocity_sigmas=0.0))
    assert abs(state.tracks[0].yaw - 0.7) < 1e-6
    with pytest.raises(ValueError, match="heading_from_velocity_mps"):
        TrackerConfig(heading_from_velocity_mps=float("nan"))
    with pytest.raises(ValueError, match="velocity_heading=false"):
        TrackerConfig(heading_from_velocity_mps=float("inf"))  # no Infinity in the result files
    with pytest.raises(ValueError, match="heading_velocity_sigmas"):
        TrackerConfig(heading_velocity_sigmas=-1.0)


def test_faults_nan_and_duplicates_do_not_break_the_tracker():
    nan = _det(float("nan"), 0.0)
    frames = [[_det(0.0, 0.0), _det(0.3, 0.1, score=0.5), nan] for _ in range(3)]
    _, state, reports = _run(frames)
    assert len(state.tracks) == 1
    assert any("dropped_non_finite" in e for e in reports[0].events)
    assert "suppressed_duplicate_detection" in reports[0].events
    bad_forecast = _det(0.0, 0.0, forecasts=np.full((6, 30, 2), np.nan))
    _, state, reports = _run([[bad_forecast]])
    assert state.tracks == ()


def test_mahalanobis_gating_and_forecasts_attached():
    fc = np.zeros((6, 30, 2))
    frames = [[_det(1.0 * k, 0.0, forecasts=fc)] for k in range(3)]
    _, state, _ = _run(frames, TrackerConfig(use_mahalanobis=True))
    assert len(state.tracks) == 1 and state.tracks[0].forecasts is not None
    cv = constant_velocity_forecast(state.tracks[0])
    assert cv.shape == (30, 2) and cv[-1, 0] > cv[0, 0]


def test_config_rejects_bad_values():
    with pytest.raises(ValueError, match="tracker.gate_m"):
        TrackerConfig(gate_m=0)


def test_velocity_from_positions_when_detection_velocity_is_not_measured():
    # Detections move at 10 m/s but report 0 m/s: measured, the filter is pulled toward the bad
    # velocity; not measured, it follows the positions.
    frames = [[_det(1.0 * k, 0.0, vx=0.0)] for k in range(15)]
    _, measured, _ = _run(frames, TrackerConfig(measure_velocity=True))
    _, from_positions, _ = _run(frames, TrackerConfig(measure_velocity=False))
    # Measured, the pull can cost a match and leave a coasting second track: take its longest.
    a = max(Tracker.reported(measured), key=lambda t: t.hits)
    (b,) = Tracker.reported(from_positions)
    assert abs(b.velocity[0] - 10.0) < 1.0 and abs(b.velocity[1]) < 0.5
    assert abs(a.velocity[0] - 10.0) > abs(b.velocity[0] - 10.0) + 1.0


def test_recovery_stage_keeps_a_slow_car_whose_birth_velocity_was_wrong():
    """The detector reads a car doing 6 m/s at 20 m/s and misses it for two frames: the coasting
    track runs ahead of the car by 1.4 m per frame, beyond the 3 m gate. Without the second stage
    the car is reborn (a new id, the detector's 20 m/s again); with it the track keeps its id and
    the velocity its positions taught it."""
    frames = [[] if k in (3, 4) else [_det(6.0 * 0.1 * k, 0.0, vx=20.0)] for k in range(8)]
    _, plain, reports = _run(frames)
    assert reports[5].born == (2,)
    (reborn,) = [t for t in Tracker.reported(plain) if t.track_id == 2]
    assert reborn.velocity[0] > 12.0  # two frames after its birth at 20 m/s
    _, kept, reports = _run(frames, TrackerConfig(recover_gate_m=5.0))
    assert all(not rep.born for rep in reports[1:])
    (track,) = Tracker.reported(kept)
    assert track.track_id == 1 and abs(track.velocity[0] - 6.0) < 4.0
    # Only confirmed tracks are recovered: a track seen once is not, and the far detection is born.
    once = [[_det(0.0, 0.0)], [_det(4.5, 0.0)]]
    _, state, reports = _run(once, TrackerConfig(recover_gate_m=5.0))
    assert reports[1].born == (2,)
    with pytest.raises(ValueError, match="recover_gate_m"):
        TrackerConfig(recover_gate_m=float("nan"))


def test_a_first_frame_velocity_is_not_trusted():
    """Perception's first frame of an episode reads cars doing 20 m/s as nearly standing
    (measured: 2.8 against 21 m/s, median). A track born from such a detection is not reported
    until a detection with a measured velocity matches it, and its velocity starts from that
    one; trusted, the frame-0 reading left the reported car at a third of its speed. (At its
    birth frame it is reported as provisional, its velocity its detection's prior: see the next test.)"""
    first = Detection(0.0, 0.0, 0.0, 5.0, 2.0, 0.0, 0.0, 0.9, velocity_known=False)
    second = _det(2.0, 0.0, vx=20.0)
    tracker = Tracker(TrackerConfig(report_first_frame=False))
    state, _ = tracker.step(TrackerState(), [first], 0.1)
    assert Tracker.reported(state) == () and not state.tracks[0].velocity_known
    state, _ = tracker.step(state, [second], 0.1)
    (track,) = Tracker.reported(state)
    assert track.velocity_known and track.velocity[0] == pytest.approx(20.0)
    np.testing.assert_allclose(track.position, [2.0, 0.0])  # restarted there, not lagging behind
    # A car at a steady 20 m/s stays at 20 m/s, as if it had been born from the second detection.
    for k in range(2, 12):
        state, _ = tracker.step(state, [_det(2.0 * k, 0.0, vx=20.0)], 0.1)
    assert Tracker.reported(state)[0].velocity[0] == pytest.approx(20.0, abs=0.05)
    # Mahalanobis gating: the first step of a fast car is within the unknown velocity's gate.
    gated = Tracker(TrackerConfig(use_mahalanobis=True))
    fast = [Detection(0.0, 0.0, 0.0, 5.0, 2.0, 0.0, 0.0, 0.9, velocity_known=False), _det(3.5, 0.0, vx=35.0)]
    state, _ = gated.step(TrackerState(), fast[:1], 0.1)
    state, report = gated.step(state, fast[1:], 0.1)
    assert report.born == () and Tracker.reported(state)[0].velocity[0] == pytest.approx(35.0)
    # With velocity measurements on, an unmeasured detection still updates the position only.
    measuring = Tracker(TrackerConfig(measure_velocity=True))
    state, _ = measuring.step(TrackerState(), [second], 0.1)
    state, _ = measuring.step(state, [dataclasses.replace(first, x=4.0)], 0.1)
    assert Tracker.reported(state)[0].velocity[0] > 15.0  # its 0 m/s prior was not measured
    trusted = dataclasses.replace(first, vx=2.8, velocity_known=True)
    state, _ = tracker.step(tracker.step(TrackerState(), [trusted], 0.1)[0], [second], 0.1)
    assert Tracker.reported(state)[0].velocity[0] < 10.0


def test_first_frame_births_are_reported_for_that_frame_only():
    """With report_first_frame (the default) a birth without a measured velocity is reported
    at its birth frame, provisional, with its detection's prior velocity and yaw (the full
    stack's: the ego's); the next frame it is matched from where that prior puts it, and
    confirmed from the measured detection, or, unmatched, no longer reported. A birth with a
    measured velocity waits for min_hits as before."""
    tracker = Tracker()
    first = Detection(0.0, 0.0, 0.3, 5.0, 2.0, 20.0, 0.0, 0.9, velocity_known=False)  # prior: 20 m/s, 0.3 rad
    state, _ = tracker.step(TrackerState(), [first], 0.1)
    (track,) = Tracker.reported(state)
    assert track.provisional and not track.confirmed and not track.velocity_known
    np.testing.assert_allclose([*track.velocity, track.yaw], [20.0, 0.0, 0.3])
    # The car drove 3.5 m: beyond the 3 m gate from where it was born, 1.5 m from the prior's 2 m.
    confirmed, report = tracker.step(state, [_det(3.5, 0.0, vx=22.0)], 0.1)
    (track,) = Tracker.reported(confirmed)
    assert report.born == () and track.confirmed and not track.provisional
    assert track.velocity[0] == pytest.approx(22.0) and track.yaw == pytest.approx(0.0)
    missed, _ = tracker.step(state, [], 0.1)
    assert Tracker.reported(missed) == () and len(missed.tracks) == 1  # coasting, not reported
    measured, _ = tracker.step(TrackerState(), [_det(0.0, 0.0, vx=20.0)], 0.1)
    assert Tracker.reported(measured) == () and not measured.tracks[0].provisional
    off = Tracker(TrackerConfig(report_first_frame=False))
    assert Tracker.reported(off.step(TrackerState(), [first], 0.1)[0]) == ()


def test_a_first_frame_yaw_is_not_smoothed_into_the_track():
    """The first frame's yaw is no more measured than its velocity (highway-dense: every car of
    frame 0 came out 1.5-2.5 rad off). At the first measured detection the track takes that
    detection's yaw; afterwards the yaw is smoothed as usual."""
    tracker = Tracker()
    first = Detection(0.0, 0.0, 2.5, 5.0, 2.0, 0.0, 0.0, 0.9, velocity_known=False)
    state, _ = tracker.step(TrackerState(), [first], 0.1)
    state, _ = tracker.step(state, [_det(2.0, 0.0, vx=20.0, yaw=0.02)], 0.1)
    (track,) = Tracker.reported(state)
    assert track.yaw == pytest.approx(0.02)
    state, _ = tracker.step(state, [_det(4.0, 0.0, vx=20.0, yaw=0.22)], 0.1)
    assert Tracker.reported(state)[0].yaw == pytest.approx(0.02 + tracker.config.yaw_smoothing * 0.2)
    # A track born from a measured detection smooths from its first frame on.
    state, _ = tracker.step(TrackerState(), [_det(0.0, 0.0, vx=20.0, yaw=0.0)], 0.1)
    state, _ = tracker.step(state, [_det(2.0, 0.0, vx=20.0, yaw=0.4)], 0.1)
    assert state.tracks[0].yaw == pytest.approx(tracker.config.yaw_smoothing * 0.4)


NO_FLIP = TrackerConfig(yaw_flip_correction=False)


def test_a_yaw_flipped_by_pi_is_turned_back_against_the_velocity():
    """The detector reads a car from behind as one facing it now and then (yaw about pi off:
    4 % of highway-dense detections). A track driving along +x at 17 m/s keeps its heading
    through such frames; without the correction two flipped frames turn it 2.4 rad."""
    yaws = [0.0, 0.02, -0.01, 3.05, -2.67, 0.03]  # frames 3 and 4 flipped (exit seed 258)
    frames = [[_det(1.7 * k, 8.0, vx=17.0, yaw=y)] for k, y in enumerate(yaws)]
    _, state, _ = _run(frames)
    assert abs(state.tracks[0].yaw) < 0.3
    _, state, _ = _run(frames[:5], NO_FLIP)
    assert abs(state.tracks[0].yaw) > 2.0
    # A car turning 0.3 rad a frame (a junction turn) is not flipped: each detection is within 90 degrees.
    turning = [[_det(0.0, 0.0, vx=10.0, yaw=0.3 * k)] for k in range(6)]
    _, on, _ = _run(turning)
    _, off, _ = _run(turning, NO_FLIP)
    assert on.tracks[0].yaw == pytest.approx(off.tracks[0].yaw)


def test_a_birth_is_checked_against_its_own_velocity_a_standing_track_against_its_yaw():
    # Born facing backwards against its measured velocity (+x at 20 m/s): turned to about 0.
    tracker = Tracker()
    state, _ = tracker.step(TrackerState(), [_det(0.0, 0.0, vx=20.0, yaw=3.1)], 0.1)
    assert abs(state.tracks[0].yaw - (3.1 - np.pi)) < 1e-9
    # Too slow for the velocity to give a heading (under 2 sigma of 1.5 m/s): the yaw as read.
    state, _ = tracker.step(TrackerState(), [_det(0.0, 0.0, vx=2.0, yaw=3.1)], 0.1)
    assert state.tracks[0].yaw == pytest.approx(3.1)
    # A standing car's flipped detection is judged against the track's own yaw.
    standing = [[_det(5.0, 5.0, vx=0.0, vy=0.0, yaw=y)] for y in (0.7, 0.7, 0.7 + np.pi, 0.7)]
    _, state, _ = _run(standing)
    assert state.tracks[0].yaw == pytest.approx(0.7)
    _, state, _ = _run(standing[:3], NO_FLIP)
    assert abs(state.tracks[0].yaw - 0.7) > 1.0
    # An episode's first frame (velocity not measured) has no reference: the yaw as read.
    first = Detection(0.0, 0.0, 3.1, 5.0, 2.0, 0.0, 0.0, 0.9, velocity_known=False)
    state, _ = tracker.step(TrackerState(), [first], 0.1)
    assert state.tracks[0].yaw == pytest.approx(3.1)


def test_a_track_born_flipped_gives_way_to_the_detections_or_to_its_velocity():
    """Found in review: against its own yaw alone, a standing car born flipped kept that yaw for
    good, and a slow one born flipped swung through 90 degrees once its velocity was known."""
    # Standing, born at 0.7 + pi, then read at 0.7: after YAW_FLIP_PERSISTENCE frames in a row
    # the track's yaw turns, and it settles on 0.7 as without the correction.
    standing = [[_det(5.0, 5.0, vx=0.0, vy=0.0, yaw=0.7 + np.pi)]] + [[_det(5.0, 5.0, vx=0.0, vy=0.0, yaw=0.7)] for _ in range(15)]
    tracker, state, _ = _run(standing)
    assert abs(state.tracks[0].yaw - 0.7) < 0.01
    _, early, _ = _run(standing[: Tracker.YAW_FLIP_PERSISTENCE])  # fewer disagreements: the yaw holds
    assert abs(abs(early.tracks[0].yaw - 0.7) - np.pi) < 0.01
    # Born slow (no heading from its velocity) at pi - 0.05, then speeding up along +x and read
    # at 0: the yaw goes over to the velocity's side without passing through 90 degrees.
    frames, x = [], 0.0
    for k in range(12):
        v = 1.0 + 2.0 * k
        x += 0.1 * v
        frames.append([_det(x, 0.0, vx=v, yaw=np.pi - 0.05 if k == 0 else 0.0)])
    tracker = Tracker()
    state = TrackerState()
    yaws = []
    for dets in frames:
        state, _ = tracker.step(state, dets, 0.1)
        yaws.append(state.tracks[0].yaw)
    assert all(min(abs(y), abs(abs(y) - np.pi)) < 0.3 for y in yaws), yaws  # never sideways
    assert abs(yaws[-1]) < 0.05
