"""The full stack's plumbing and fault handling on a real (short) closed-loop episode, with a
scripted perception standing in for the network: empty frames, duplicates, a NaN box and a
dropped camera frame must not stop the tracker or the planner, and the record says what happened."""

import dataclasses

import numpy as np
import pytest

from perception.inference import Detections
from pipeline.evaluate import load_stack_config
from pipeline.full_stack import (FeedbackConfig, FullStackAgent, clear_ego_overlap, detections_to_world, near_the_ego,
                                 snap_to_lane_centres, tracks_to_obstacles)
from pipeline.results import episode_summary
from pipeline.tracker import Detection, Tracker, TrackerState
from planner.mpc import MpcPlanner
from planner.types import EgoState, Forecast, Obstacle, boxes_overlap
from sims.runner import run_episode
from sims.scenarios import get_scenario

class ScriptedPerception:
    """Returns a fixed car 30 m ahead in the ego frame, with faults on given frames."""

    def __init__(self):
        self.calls = 0
        self.poses = []

    def reset(self):
        self.calls = 0

    def step(self, images, intrinsics, extrinsics, poses, timestamp):
        k = self.calls
        self.calls += 1
        self.poses.append(poses)
        if images.shape[0] != 6:
            raise ValueError(f"images must have shape (6, H, W, 3), got {images.shape}")
        box = np.array([[30.0, 4.0, 0.75, 5.0, 2.0, 1.5, 0.0, 0.0, 0.0, 0.9]])
        traj = np.tile(np.array([30.0, 4.0]), (1, 6, 30, 1)) + np.linspace(0, 1, 30)[None, None, :, None]
        probs = np.full((1, 6), 1 / 6)
        if 5 <= k < 9:  # perception returns nothing for several frames
            return Detections(np.zeros((0, 10)), np.zeros((0, 6, 30, 2)), np.zeros((0, 6)), timestamp)
        if k == 10:  # a duplicate and a NaN box
            nan = box.copy()
            nan[0, 0] = np.nan
            return Detections(np.vstack([box, box + [0.2, 0, 0, 0, 0, 0, 0, 0, 0, -0.1], nan]), np.concatenate([traj, traj, traj]), np.vstack([probs] * 3), timestamp)
        return Detections(box, traj, probs, timestamp)

def test_full_stack_survives_faults_and_records_them():
    config = load_stack_config(None, ("mpc.solver.compile_functions=false",))
    perception = ScriptedPerception()
    agent = FullStackAgent("full", perception, MpcPlanner(config.mpc), config, config.tracker, FeedbackConfig(True))
    render = agent.sensor_fn

    def dropping_sensor(world, road):
        frame = render(world, road)
        if world.step == 12:  # a dropped camera: one view missing

            return _FrameMissingCamera(frame)
        return frame

    record = run_episode(get_scenario("highway"), agent, seed=0, sensor_fn=dropping_sensor, max_steps=16)
    assert len(record.frames) == 16
    summary = episode_summary(record)
    events = summary["events"]
    assert any(k.startswith("tracker:dropped_non_finite_detections") for k in events)
    assert "tracker:suppressed_duplicate_detection" in events
    assert "tracker:no_detections" in events
    assert any(k.startswith("perception_skipped") for k in events)
    assert all(np.isfinite([f.control.acceleration, f.control.steering]).all() for f in record.frames)
    # The executed poses (not the plan) reach the perception, oldest first, >= 3 of them.
    last = perception.poses[-1]
    assert len(last) >= 3 and np.allclose(last[-1][:2], [record.frames[-1].ego.x, record.frames[-1].ego.y])
    assert set(summary["latency_ms"]) >= {"perception", "tracker", "planner", "smoothing", "total"}

def test_the_first_frames_standing_car_never_reaches_the_planner():
    """Like the real perception, the script says at its first frame that its history held one
    frame, and reports the car ahead (driving at the ego's 25 m/s) standing there, its yaw off.
    The planner sees that first car moving with the ego (its speed and heading), not standing:
    with the first reading trusted it saw it at about 4 m/s, a car to brake hard for; without
    the first frame reported (tracker.report_first_frame=false) it saw an empty road. At the
    next frame it sees the car at the measured 25 m/s."""
    class FirstFrame(ScriptedPerception):
        def step(self, *args):
            k = self.calls
            dets = super().step(*args)
            dets.boxes[:, 7] = 0.0 if k == 0 else 25.0
            dets.boxes[:, 6] = 2.0 if k == 0 else 0.0
            return dataclasses.replace(dets, history_frames=min(k + 1, 3))

    births = []  # (frame, tracker velocities at the frame's plan)

    def planner_inputs(*overrides):
        config = load_stack_config(None, ("mpc.solver.compile_functions=false", *overrides))
        agent = FullStackAgent("full", FirstFrame(), MpcPlanner(config.mpc), config, config.tracker, FeedbackConfig(True))
        seen = []
        births.clear()

        def plan(inp, *a, _plan=agent.planner.plan, **k):
            seen.append(inp)
            births.append([t.state[2:].copy() for t in agent.tracker_state.tracks])
            return _plan(inp, *a, **k)

        agent.planner.plan = plan
        run_episode(get_scenario("highway"), agent, seed=0, sensor_fn=agent.sensor_fn, max_steps=3)
        return seen

    seen = planner_inputs()
    (first,) = seen[0].obstacles
    ego = seen[0].ego
    assert ego.speed > 20.0
    np.testing.assert_allclose([first.vx, first.vy, first.heading],
                               [ego.speed * np.cos(ego.heading), ego.speed * np.sin(ego.heading), ego.heading], atol=1e-9)
    (car,) = seen[1].obstacles
    assert car.speed == pytest.approx(25.0, abs=0.5)
    assert len(births[0]) == 1 and np.hypot(*births[0][0]) == pytest.approx(ego.speed)  # born on the ego-motion prior
    assert planner_inputs("tracker.report_first_frame=false")[0].obstacles == ()
    # The switch off is the code before the prior: the first frame's track is born standing.
    assert len(births[0]) == 1 and np.allclose(births[0][0], 0.0)


class _FrameMissingCamera:
    """A sensor frame whose image stack lost one camera."""

    def __init__(self, frame):
        self.images = frame.images[:5]
        self.intrinsics = frame.intrinsics
        self.extrinsics = frame.extrinsics
        self.timestamp_s = frame.timestamp_s

def test_no_feedback_gives_a_straight_history():
    config = load_stack_config(None, ("mpc.solver.compile_functions=false",))
    perception = ScriptedPerception()
    agent = FullStackAgent("full", perception, MpcPlanner(config.mpc), config, config.tracker, FeedbackConfig(False))
    run_episode(get_scenario("highway"), agent, seed=0, sensor_fn=agent.sensor_fn, max_steps=4)
    poses = np.array(perception.poses[-1])
    assert np.allclose(poses[:, 2], poses[-1, 2])  # constant heading: collinear, sizes unchanged

def test_detection_conversion_round_trip():
    class Ego:
        x, y, heading, speed = 10.0, 5.0, np.pi / 2, 12.0  # facing +y (the right)

    dets = Detections(np.array([[10.0, 0.0, 0.75, 5, 2, 1.5, 0.0, 3.0, 0.0, 0.8]]), np.zeros((1, 6, 30, 2)), np.full((1, 6), 1 / 6), 0.0)
    (d,) = detections_to_world(dets, Ego())
    assert np.allclose([d.x, d.y], [10.0, 15.0]) and np.allclose([d.vx, d.vy], [0.0, 3.0], atol=1e-9)
    assert d.velocity_known and d.forecasts is not None
    first = detections_to_world(dataclasses.replace(dets, history_frames=1), Ego())[0]  # an episode's first frame
    # Its velocity and yaw are a prior, the ego's motion (the detector read 3 m/s and 0 rad).
    assert not first.velocity_known and first.forecasts is None
    np.testing.assert_allclose([first.vx, first.vy, first.yaw], [0.0, 12.0, np.pi / 2], atol=1e-9)
    # With tracker.report_first_frame off the prior is off too: zeros and the detector's yaw,
    # the code before the prior existed (what old result folders ran).
    turned = dets.boxes.copy()
    turned[0, 6] = 0.4  # the detector's (relative) yaw
    bare = detections_to_world(dataclasses.replace(dets, boxes=turned, history_frames=1), Ego(), ego_prior=False)[0]
    assert not bare.velocity_known
    np.testing.assert_allclose([bare.vx, bare.vy, bare.yaw], [0.0, 0.0, np.pi / 2 + 0.4], atol=1e-9)
    state, _ = Tracker().step(TrackerState(), [d, Detection(50, 50, 0, 5, 2, 0, 0, 0.9)], 0.1)
    state, _ = Tracker().step(state, [d, Detection(50, 50, 0, 5, 2, 0, 0, 0.9)], 0.1)
    obstacles = tracks_to_obstacles(Tracker.reported(state), 30, 0.1, max_modes=2)
    assert len(obstacles) == 2
    seen = next(o for o in obstacles if abs(o.x - 10.0) < 1.0)
    plain = next(o for o in obstacles if abs(o.x - 50.0) < 1.0)
    assert len(seen.forecasts) == 2 and abs(sum(f.probability for f in seen.forecasts) - 1) < 1e-9
    assert len(plain.forecasts) == 1  # no detection forecast: constant velocity
    # forecast_source = "tracker": every track gets the Kalman state's constant-velocity forecast.
    cv = tracks_to_obstacles(Tracker.reported(state), 30, 0.1, max_modes=2, forecast_source="tracker")
    seen_cv = next(o for o in cv if abs(o.x - 10.0) < 1.0)
    assert len(seen_cv.forecasts) == 1 and seen_cv.forecasts[0].probability == 1.0
    wide = tracks_to_obstacles(Tracker.reported(state), 30, 0.1, inflation_m=(2.0, 1.0))
    assert [(o.length - b.length, o.width - b.width) for o, b in zip(wide, obstacles)] == [(2.0, 1.0)] * 2
    step = np.diff(seen_cv.forecasts[0].positions, axis=0)
    assert np.allclose(step, step[0]) and np.allclose(step[0], np.array([seen_cv.vx, seen_cv.vy]) * 0.1)


def test_anchored_forecasts_keep_the_modes_shape_on_the_tracks_position_and_velocity():
    """A car doing 6 m/s that the detector reads at 20 m/s (the measured bias on slow cars
    ahead): the motion head's modes (its constant-velocity prior at the detection's velocity plus
    a learned offset) are moved onto the track, whose velocity comes from the positions."""
    t = 0.1 * np.arange(1, 31)
    offsets = np.stack([np.zeros((30, 2)), np.stack([np.zeros(30), 0.1 * t], 1)])  # straight, drifting right
    tracker, state = Tracker(), TrackerState()
    for k in range(12):
        x = 6.0 * 0.1 * k
        fc = np.array([x, 0.0]) + t[:, None] * np.array([20.0, 0.0]) + offsets
        det = Detection(x, 0.0, 0.0, 5.0, 2.0, 20.0, 0.0, 0.9, fc, np.array([0.6, 0.4]))
        state, _ = tracker.step(state, [det], 0.1)
    (track,) = Tracker.reported(state)
    np.testing.assert_allclose(track.forecast_origin, [6.0 * 1.1, 0.0, 20.0, 0.0])
    assert track.velocity[0] < 12.0  # positions, not the detector's 20 m/s
    (raw,) = tracks_to_obstacles([track], 30, 0.1, forecast_source="perception")
    (anchored,) = tracks_to_obstacles([track], 30, 0.1, forecast_source="anchored")
    for k, (r, a) in enumerate(zip(raw.forecasts, anchored.forecasts)):
        assert r.probability == a.probability
        np.testing.assert_allclose(r.positions[-1, 0] - track.forecast_origin[0], 60.0, atol=1e-9)
        expected = track.position + t[:, None] * track.velocity + offsets[k]
        np.testing.assert_allclose(a.positions, expected, atol=1e-9)
    # A coasting track has no forecasts, and every source gives it the same constant-velocity one.
    (coasting,) = Tracker.reported(tracker.step(state, [], 0.1)[0])
    assert coasting.forecasts is None and coasting.forecast_origin is None
    (a,), (c,) = tracks_to_obstacles([coasting], 30, 0.1, forecast_source="anchored"), tracks_to_obstacles([coasting], 30, 0.1, forecast_source="tracker")
    np.testing.assert_allclose(a.forecasts[0].positions, c.forecasts[0].positions)
    with pytest.raises(ValueError, match="forecast_source"):
        tracks_to_obstacles([track], 30, 0.1, forecast_source="oracle")


def test_lane_snap_moves_detections_onto_the_closest_lane_centre():
    from highway_env.road.road import RoadNetwork

    from sims.roads import RoadMap

    road = RoadMap(RoadNetwork.straight_road_network(lanes=3, length=1000.0))  # centres y = 0, 4, 8
    fc = np.tile([[100.0, 5.2]], (2, 30, 1))
    near = Detection(100.0, 5.2, 0.0, 5, 2, 20, 0, 0.9, forecasts=fc, forecast_probs=np.array([0.5, 0.5]))
    between = Detection(200.0, 6.5, 0.0, 5, 2, 20, 0, 0.9)
    nan = Detection(300.0, float("nan"), 0.0, 5, 2, 20, 0, 0.9)
    a, b, c = snap_to_lane_centres([near, between, nan], road, 2.0)
    assert np.allclose([a.x, a.y], [100.0, 4.0]) and np.allclose(a.forecasts[..., 1], 4.0)
    assert (a.vx, a.score) == (near.vx, near.score)
    assert np.allclose([b.x, b.y], [200.0, 8.0])  # 1.5 m from the lane at 8 m, 2.5 m from 4 m
    assert c is nan  # left for the tracker to drop and record
    (kept,) = snap_to_lane_centres([between], road, 1.0)  # further than 1 m from every centre
    assert kept is between
    (faint,) = snap_to_lane_centres([near], road, 2.0, min_score=0.95)  # the tracker ignores it
    assert faint is near


def test_full_stack_with_lane_snap_plans_around_lane_centred_cars():
    # The scripted car 30 m ahead, reported 1.3 m right of the ego at the ego's speed (it keeps
    # its place in the ego frame, so one track follows it): the map prior puts it on the centre
    # line of the lane it is reported in (highway-env's straight lanes: y = 0, 4, 8, 12 m).
    class OffCentre(ScriptedPerception):
        def step(self, *args):
            dets = super().step(*args)
            dets.boxes[:, 1] = 1.3
            dets.boxes[:, 7] = 25.0
            return dets

    def lane_offsets(overrides):
        # The scripted forecast runs at 45 degrees to the lane (x and y grow together), so with
        # the keep-outs sized for the relative heading (mpc.clearance.oriented_extents) the ego
        # swerves from it within these frames, and the offsets measured from the lane centres move
        # with the ego; this test is about the snapping, so the keep-outs stay the plain ones.
        config = load_stack_config(None, ("mpc.solver.compile_functions=false", "mpc.clearance.oriented_extents=false") + overrides)
        agent = FullStackAgent("full", OffCentre(), MpcPlanner(config.mpc), config, config.tracker, FeedbackConfig(True))
        record = run_episode(get_scenario("highway"), agent, seed=0, sensor_fn=agent.sensor_fn, max_steps=4)
        ys = np.array([box[1] for f in record.frames for box in f.perceived])
        assert len(ys)
        return np.abs((ys + 2.0) % 4.0 - 2.0)  # distance from the nearest lane centre [m]

    assert (lane_offsets(()) < 0.05).all()  # the default: 2 m
    assert (lane_offsets(("perception.lane_snap_m=0",)) > 0.5).all()  # off: the planner sees the reported offset


def test_full_stack_perception_skips_scene_features():
    """`full` plans on tracks only: its perception does not compute the learned planner's inputs."""
    from pipeline.stacks import build_stack, full_stack_available

    config = load_stack_config(None, ())
    if not full_stack_available(config):
        import pytest

        pytest.skip("no shipped perception checkpoint")
    assert build_stack("full", config).perception.scene_features is False


def test_a_rig_other_than_the_checkpoints_is_a_clear_error():
    """A model sees only the views it was trained on: a stack whose cameras differ from the
    training data's rig is refused, naming each setting; a checkpoint without a record is not checked."""
    import pytest

    from perception.model import CheckpointError, check_camera
    from pipeline.stacks import full_stack_available
    from sims.camera import CameraRigConfig

    trained = dataclasses.asdict(CameraRigConfig())
    check_camera(trained, dataclasses.asdict(CameraRigConfig()), "model.pt", "here")
    check_camera(None, dataclasses.asdict(CameraRigConfig(pitch_deg=0.0)), "model.pt", "here")
    check_camera(dict(trained, raster_resolution_m=0.5), trained, "model.pt", "here")  # renderer internals
    with pytest.raises(CheckpointError, match=r"hfov_deg = 70.0 in here but 64.0 in training; pitch_deg = 0.0 in here but 12.0"):
        check_camera(trained, dataclasses.asdict(CameraRigConfig(pitch_deg=0.0, hfov_deg=70.0)), "model.pt", "here")
    # Supersampling changes what a pixel holds; data recorded before it existed had one ray per pixel.
    before = {k: v for k, v in trained.items() if k != "supersample"}
    check_camera(before, trained, "model.pt", "here")
    with pytest.raises(CheckpointError, match=r"supersample = 3 in here but 1 in training"):
        check_camera(before, dataclasses.asdict(CameraRigConfig(supersample=3)), "model.pt", "here")
    config = load_stack_config(None, ())
    if not full_stack_available(config):
        pytest.skip("no shipped perception checkpoint")
    from pipeline.stacks import build_stack

    with pytest.raises(ValueError, match=r"pitch_deg = 0.0 in the stack's \[camera\] but 12.0 in training"):
        build_stack("full", load_stack_config(None, ("camera.pitch_deg=0",)))
    # The shipped checkpoint records no supersample: it was trained on one ray per pixel.
    with pytest.raises(ValueError, match=r"supersample = 3 in the stack's \[camera\] but 1 in training"):
        build_stack("full", load_stack_config(None, ("camera.supersample=3",)))


def _crossing_map():
    """A road a -> b along +x (lanes at y = 0 and 4: the ego's; and a third, diagonal one), a
    parallel road e -> f at y = -20, and a lane c -> d crossing them at x = 50, from y = -50 to
    y = 50 (heading +pi/2; +y is right in highway-env's frame), speed limit 10 m/s."""
    from highway_env.road.lane import StraightLane
    from highway_env.road.road import RoadNetwork

    from sims.roads import RoadMap

    net = RoadNetwork()
    for i in range(2):
        net.add_lane("a", "b", StraightLane([0.0, 4.0 * i], [200.0, 4.0 * i], speed_limit=20.0))
    # A third lane of the ego's own segment, 45 degrees off its heading (x = 100..140): its
    # cars are on the ego's road, left out by the segment rule alone, not by the heading rule.
    net.add_lane("a", "b", StraightLane([100.0, 20.0], [140.0, 60.0], speed_limit=20.0))
    net.add_lane("e", "f", StraightLane([0.0, -20.0], [200.0, -20.0], speed_limit=20.0))
    net.add_lane("c", "d", StraightLane([50.0, -50.0], [50.0, 50.0], speed_limit=10.0))
    return RoadMap(net)


def _track(track_id, x, y, vx, vy, speed_std):
    from pipeline.tracker import Track

    t = 0.1 * np.arange(1, 31)
    modes = np.stack([np.stack([x + vx * t, y + vy * t], 1)] * 2)
    cov = np.diag([0.25, 0.25, speed_std**2, speed_std**2])
    return Track(track_id, np.array([x, y, vx, vy]), cov, 0.0, 5.0, 2.0, 0.9, 12, 0, 12, True,
                 forecasts=modes, forecast_probs=np.array([0.6, 0.4]), forecast_origin=np.array([x, y, vx, vy]))


def test_crossing_tracks_get_a_worst_case_mode_along_their_lane():
    """`perception.crossing_worst_case`: a track on a lane crossing the ego's way gets one more
    mode along that lane, at 0.8 of its speed limit or its speed plus two standard deviations
    (the faster), with the mode's probability taken from the others in proportion; a track
    trusted to stand, one on the ego's own road, and one on a lane along the ego's heading get
    nothing."""
    from pipeline.full_stack import crossing_worst_case_modes
    from sims.types import VehicleState

    road = _crossing_map()
    ego = VehicleState(0, 30.0, 0.0, 0.0, 10.0, 10.0, 0.0, 5.0, 2.0, ("a", "b", 0), True, False)
    tracks = [
        _track(1, 50.0, -20.0, 0.0, 1.0, 0.1),   # crossing, read slow (1 m/s): the lane's 8 m/s
        _track(2, 50.0, -25.0, 0.0, 0.0, 0.1),   # crossing, standing: 0 + 2 x 0.1 < 1 m/s
        _track(3, 60.0, 4.0, 5.0, 0.0, 0.1),     # the ego's road, the next lane
        _track(4, 80.0, -20.0, 0.0, 0.0, 3.0),   # a parallel road: along the ego's heading
        _track(5, 50.0, -30.0, 0.0, 0.2, 3.0),   # crossing, young (velocity unknown to 3 m/s): by position
        _track(6, 50.0, -35.0, 0.0, 9.5, 1.0),   # crossing, faster than the lane's 8: 9.5 + 2
        # crossing, provisional (an episode's first frame): the ego's 10 m/s as a prior with a
        # 30 m/s spread, no measurement -- the lane's 8 m/s, not 10 + 2 x 30
        dataclasses.replace(_track(7, 50.0, -40.0, 10.0, 0.0, 30.0), velocity_known=False, confirmed=False, provisional=True,
                            forecasts=None, forecast_probs=None, forecast_origin=None),
        # the same standing still by its prior (the ego standing): not trusted to stand
        dataclasses.replace(_track(8, 50.0, -45.0, 0.0, 0.0, 30.0), velocity_known=False, confirmed=False, provisional=True,
                            forecasts=None, forecast_probs=None, forecast_origin=None),
    ]
    obstacles = tracks_to_obstacles(tracks, 30, 0.1, forecast_source="anchored")
    out = crossing_worst_case_modes(obstacles, tracks, road, ego, 30, 0.1, 0.8, 1.0, 0.3)
    by_id = {o.obstacle_id: o for o in out}
    for untouched in (2, 3, 4):
        assert by_id[untouched] is obstacles[untouched - 1]
    t = 0.1 * np.arange(1, 31)
    for track_id, speed in ((1, 8.0), (5, 8.0), (6, 11.5), (7, 8.0), (8, 8.0)):
        ob, before = by_id[track_id], obstacles[track_id - 1]
        assert len(ob.forecasts) == len(before.forecasts) + 1
        mode = ob.forecasts[-1]
        assert mode.probability == pytest.approx(0.3)
        assert sum(f.probability for f in ob.forecasts) == pytest.approx(1.0)
        for new, old in zip(ob.forecasts[:-1], before.forecasts):
            assert new.probability == pytest.approx(0.7 * old.probability)
            np.testing.assert_allclose(new.positions, old.positions)
        y0 = tracks[track_id - 1].state[1]
        np.testing.assert_allclose(mode.positions, np.stack([np.full(30, 50.0), y0 + speed * t], 1), atol=1e-9)
        np.testing.assert_allclose(mode.headings, np.pi / 2, atol=1e-9)
    assert crossing_worst_case_modes((), [], road, ego, 30, 0.1, 0.8, 1.0, 0.3) == ()


@pytest.mark.parametrize("key, value", [("crossing_mode_probability", 1.0), ("crossing_mode_probability", 0.2),
                                        ("crossing_speed_fraction", -0.1), ("crossing_speed_fraction", float("nan")),
                                        ("crossing_standing_mps", -1.0)])
def test_crossing_worst_case_settings_are_checked(key, value):
    from pipeline.stacks import PerceptionStackConfig

    with pytest.raises(ValueError, match=f"perception.{key}"):
        PerceptionStackConfig(**{key: value})


def test_crossing_worst_case_modes_leave_out_what_is_not_a_crossing_car():
    """The lane from the position alone while the velocity is unknown (a young track read
    moving the wrong way still gets its lane's direction); the ego's own road segment even
    where its lane points elsewhere; a track far from every lane; a non-finite state. A track
    without modes gets the worst-case one with probability 1, and the mode reaches the MPC's
    yield check."""
    from pipeline.full_stack import crossing_worst_case_modes
    from planner.mpc import _yield_paths
    from sims.types import VehicleState

    road = _crossing_map()
    ego = VehicleState(0, 30.0, 0.0, 0.0, 10.0, 10.0, 0.0, 5.0, 2.0, ("a", "b", 0), True, False)
    wrong_way = _track(1, 50.0, -30.0, 0.0, -0.5, 3.0)      # young: 0.5 < 2 x 3 m/s
    own_road = _track(2, 120.0, 40.0, 3.0, 3.0, 0.5)        # on the diagonal lane of a -> b
    far_off = _track(3, 120.0, -45.0, 0.0, 5.0, 0.5)        # 70 m from the crossing lane
    broken = _track(4, 50.0, -40.0, float("nan"), 1.0, 0.5)
    bare = dataclasses.replace(_track(5, 50.0, -35.0, 0.0, 2.0, 0.5), forecasts=None, forecast_probs=None, forecast_origin=None)
    tracks = [wrong_way, own_road, far_off, broken, bare]
    obstacles = tracks_to_obstacles(tracks, 30, 0.1, forecast_source="anchored")
    out = {o.obstacle_id: o for o in crossing_worst_case_modes(obstacles, tracks, road, ego, 30, 0.1, 0.8, 1.0, 0.3)}
    for untouched in (2, 3, 4):
        assert out[untouched] is obstacles[untouched - 1]
    t = 0.1 * np.arange(1, 31)
    mode = out[1].forecasts[-1]
    np.testing.assert_allclose(mode.positions, np.stack([np.full(30, 50.0), -30.0 + 8.0 * t], 1), atol=1e-9)
    # The constant-velocity forecast of a track without modes keeps probability 1 - 0.3; the
    # worst-case mode, alone beside it, gets 0.3.
    assert [f.probability for f in out[5].forecasts] == pytest.approx([0.7, 0.3])
    # The yield check looks at the new mode: three paths for the anchored track (0.42, 0.28 and
    # 0.3 are all >= 0.25), where it had two.
    assert len(list(_yield_paths([out[1]], t))) == len(list(_yield_paths([obstacles[0]], t))) + 1 == 3


def test_full_stack_passes_the_crossing_settings_to_the_worst_case_modes(monkeypatch):
    """The switch: on, every frame's obstacles go through crossing_worst_case_modes with the
    configured numbers (on is the default); off, never."""
    import pipeline.full_stack as fs

    calls = []

    def spy(obstacles, tracks, road, ego, steps, dt, fraction, standing, probability):
        calls.append((steps, dt, fraction, standing, probability))
        return obstacles

    monkeypatch.setattr(fs, "crossing_worst_case_modes", spy)
    for overrides, expect in ((("perception.crossing_worst_case=false",), 0), ((), 3),
                              (("perception.crossing_speed_fraction=0.5", "perception.crossing_mode_probability=0.4"), 3)):
        calls.clear()
        config = load_stack_config(None, ("mpc.solver.compile_functions=false",) + overrides)
        agent = FullStackAgent("full", ScriptedPerception(), MpcPlanner(config.mpc), config, config.tracker, FeedbackConfig(True))
        run_episode(get_scenario("highway"), agent, seed=0, sensor_fn=agent.sensor_fn, max_steps=3)
        assert len(calls) == expect
        if expect and overrides:
            assert calls[0] == (30, pytest.approx(0.1), 0.5, 1.0, 0.4)
        elif expect:
            assert calls[0] == (30, pytest.approx(0.1), 0.8, 1.0, 0.3)  # the defaults


def _obstacle(x, y, heading=0.0, length=6.0, width=3.0):
    fc = Forecast(np.array([[x + 1.0, y], [x + 2.0, y]]), np.zeros(2), 1.0)
    return Obstacle(7, x, y, heading, length, width, 10.0, 0.0, (fc,))


def _overlaps(ego, ob):
    return boxes_overlap((ego.x, ego.y, ego.heading, ego.length, ego.width), (ob.x, ob.y, ob.heading, ob.length, ob.width))


def test_a_box_overlapping_the_ego_gives_up_its_inflation_then_moves_out():
    ego = EgoState(0.0, 0.0, 0.0, 20.0)  # 5 m x 2 m: its front at x = 2.5, its left side at y = 1
    assert clear_ego_overlap(_obstacle(20.0, 0.0), ego, (1.0, 1.0)) is None
    # 0.3 m into the ego's front (rear face at 2.2): the near face moves to 2.5 + 0.1, the far one stays.
    ahead = clear_ego_overlap(_obstacle(5.2, 0.0), ego, (1.0, 1.0))
    assert (ahead.x, ahead.y, ahead.length, ahead.width) == pytest.approx((5.4, 0.0, 5.6, 3.0))
    # 1.5 m in: the 1 m of inflation is not enough; at the car's own 5 m the box moves as a whole.
    deep = clear_ego_overlap(_obstacle(4.0, 0.0), ego, (1.0, 1.0))
    assert (deep.x, deep.length) == pytest.approx((5.1, 5.0))
    np.testing.assert_allclose(deep.forecasts[0].positions, [[6.1, 0.0], [7.1, 0.0]])  # forecasts move with it
    # Beside: pushed sideways, the width's inflation given up first.
    beside = clear_ego_overlap(_obstacle(0.0, 1.5), ego, (1.0, 1.0))
    assert (beside.x, beside.y, beside.length, beside.width) == pytest.approx((0.0, 2.1, 6.0, 2.0))
    behind = clear_ego_overlap(_obstacle(-4.0, 0.3), ego, (1.0, 1.0))
    assert behind.x == pytest.approx(-5.1) and behind.length == pytest.approx(5.0)
    for ob in (_obstacle(3.0, 2.0, heading=0.5), _obstacle(0.5, -1.0, heading=1.2, length=4.5, width=1.8),
               _obstacle(0.3, 0.2, heading=np.pi / 2 + 1e-3), _obstacle(0.0, 0.0, length=12.0, width=6.0)):
        moved = clear_ego_overlap(ob, ego)  # no inflation: a pure translation d
        d = np.array([moved.x - ob.x, moved.y - ob.y])
        assert not _overlaps(ego, moved)
        np.testing.assert_allclose(moved.forecasts[0].positions - ob.forecasts[0].positions, np.tile(d, (2, 1)), atol=1e-12)
        # The least move (to within the 0.1 m gap and the 5 cm preference): 0.16 m less along d overlaps.
        back = dataclasses.replace(moved, x=moved.x - 0.16 * d[0] / np.hypot(*d), y=moved.y - 0.16 * d[1] / np.hypot(*d))
        assert _overlaps(ego, back)
    # Touching is overlapping, as for the MPC's check: pushed out by the gap.
    assert clear_ego_overlap(_obstacle(5.5, 0.0), ego).x == pytest.approx(5.6)
    # A centre on the ego's goes ahead of it, whichever way its heading is written.
    for heading in (0.0, np.pi):
        on_centre = clear_ego_overlap(_obstacle(0.0, 0.0, heading=heading, length=3.0, width=6.0), ego)
        assert (on_centre.x, on_centre.y) == pytest.approx((4.1, 0.0))
        # ... and where the least push is sideways, to the ego's left (+y at heading 0).
        sideways = clear_ego_overlap(_obstacle(0.0, 0.0, heading=heading, length=12.0, width=2.2), ego)
        assert (sideways.x, sideways.y) == pytest.approx((0.0, 2.2))
    # Without inflation to give up, the size stays.
    assert clear_ego_overlap(_obstacle(5.2, 0.0), ego).length == pytest.approx(6.0)


def _run_scripted(perception, *overrides, steps: int = 4):
    """`highway` seed 0 for `steps` frames with `full` on a scripted perception and the config
    overrides; returns the record and every PlanningInput the MPC got."""
    config = load_stack_config(None, ("mpc.solver.compile_functions=false", *overrides))
    agent = FullStackAgent("full", perception, MpcPlanner(config.mpc), config, config.tracker, FeedbackConfig(True))
    seen = []

    def plan(inp, *a, _plan=agent.planner.plan, **k):
        seen.append(inp)
        return _plan(inp, *a, **k)

    agent.planner.plan = plan
    record = run_episode(get_scenario("highway"), agent, seed=0, sensor_fn=agent.sensor_fn, max_steps=steps)
    return record, seen


def test_a_perceived_car_inside_the_ego_is_moved_out_not_braked_for():
    """The scripted car sits 4 m ahead of the ego's centre, 5 m long: 1 m inside its front.
    With perception.clear_ego_overlap (the default) the planner gets it moved out and plans;
    switched off, the MPC refuses every frame's input and brakes."""
    class Inside(ScriptedPerception):
        def step(self, *args):
            dets = super().step(*args)
            dets.boxes[:, :2] = [4.0, 0.0]
            dets.boxes[:, 7] = 25.0
            return dets

    def run(*overrides):
        return _run_scripted(Inside(), *overrides)

    record, seen = run()
    assert all(not _overlaps(inp.ego, ob) for inp in seen for ob in inp.obstacles)
    assert sum(len(inp.obstacles) for inp in seen) >= 3
    assert all(f.status != "invalid_input" for f in record.frames)
    assert episode_summary(record)["events"].get("obstacle_moved_off_ego", 0) >= 3
    record, _ = run("perception.clear_ego_overlap=false")
    assert sum(f.status == "invalid_input" for f in record.frames) >= 3


def test_the_near_field_is_a_corridor_ahead_or_a_circle():
    dets = [Detection(x=x, y=y, yaw=0.0, vx=0.0, vy=0.0, length=4.5, width=2.0, score=0.25)
            for x, y in [(100.0, 9.0), (100.0, 20.0), (110.0, 1.9), (115.1, 0.0), (85.5, 0.0), (np.nan, 0.0), (108.0, -2.1)]]
    ego = EgoState(x=100.0, y=0.0, heading=0.0, speed=20.0)
    assert near_the_ego(dets, ego, 15.0, "circle") == [True, False, True, False, True, False, True]
    assert near_the_ego(dets, ego, 15.0, "ahead", 2.0) == [False, False, True, False, False, False, False]
    # The corridor turns with the ego: heading north, 10 m north of it is ahead, 10 m east is not.
    north = EgoState(x=0.0, y=0.0, heading=np.pi / 2, speed=20.0)
    pair = [dataclasses.replace(dets[0], x=0.5, y=10.0), dataclasses.replace(dets[0], x=10.0, y=0.5)]
    assert near_the_ego(pair, north, 15.0, "ahead", 2.0) == [True, False]


def test_the_tracker_and_the_lane_snap_take_one_threshold_per_detection():
    from highway_env.road.road import RoadNetwork

    from sims.roads import RoadMap

    faint = Detection(x=10.0, y=0.3, yaw=0.0, vx=20.0, vy=0.0, length=4.5, width=2.0, score=0.25)
    far = dataclasses.replace(faint, x=60.0)
    tracker = Tracker(load_stack_config(None, ()).tracker)  # score_threshold 0.35
    road = RoadMap(RoadNetwork.straight_road_network(lanes=3, length=1000.0))  # centres y = 0, 4, 8
    kept, _ = tracker.clean([faint, far], [0.2, 0.35])
    assert kept == [faint]
    assert tracker.clean([faint, far])[0] == []  # the config's threshold for all
    for wrong in (tracker.clean, lambda d, t: snap_to_lane_centres(d, road, 2.0, t)):
        with pytest.raises(ValueError, match="2 thresholds for 1 detections"):
            wrong([faint], [0.2, 0.35])
    snapped, left = snap_to_lane_centres([faint, far], road, 2.0, [0.2, 0.35])
    assert snapped.y != faint.y and left == far


@pytest.mark.parametrize("key, value", [("near_range_m", -1.0), ("near_range_m", float("nan")), ("near_score_threshold", 1.5),
                                        ("near_zone", "cone"), ("near_half_width_m", 0.0)])
def test_near_field_settings_are_checked(key, value):
    with pytest.raises(ValueError, match=f"perception.{key}"):
        dataclasses.replace(load_stack_config(None, ()).perception, **{key: value})


def test_the_detector_keeps_from_the_lower_threshold_only_with_the_near_field_on():
    pc = load_stack_config(None, ()).perception
    assert pc.near_range_m == 0 and pc.detector_score_threshold() == pc.score_threshold
    assert dataclasses.replace(pc, near_range_m=15.0, near_score_threshold=0.2).detector_score_threshold() == 0.2
    assert dataclasses.replace(pc, near_range_m=15.0, near_score_threshold=0.5).detector_score_threshold() == pc.score_threshold


def test_a_faint_car_near_the_ego_reaches_the_planner_only_with_the_near_field_on():
    """The script reports a car 10 m ahead and one 30 m ahead at score 0.25 (under the
    perception's 0.3 and the tracker's 0.35), and one 50 m ahead at 0.32 (which the perception
    keeps and the tracker drops). With perception.near_range_m = 15 the near one is tracked and
    planned around, the far ones stay out, and each frame counts one near-field detection; off,
    none reaches the planner."""
    class Faint(ScriptedPerception):
        def step(self, *args):
            dets = super().step(*args)
            dets = dataclasses.replace(dets, boxes=np.vstack([dets.boxes] * 3), trajectories=np.concatenate([dets.trajectories] * 3),
                                       mode_probs=np.vstack([dets.mode_probs] * 3))
            dets.boxes[:, :2] = [[10.0, 0.0], [30.0, 0.0], [50.0, 0.0]]
            dets.boxes[:, 7] = 25.0
            dets.boxes[:, 9] = [0.25, 0.25, 0.32]
            return dets

    def run(*overrides):
        return _run_scripted(Faint(), *overrides)

    record, seen = run("perception.near_range_m=15")
    ahead = [ob.x - inp.ego.x for inp in seen for ob in inp.obstacles]
    assert ahead and all(5.0 < d < 15.0 for d in ahead)  # the near car, never the far ones
    assert episode_summary(record)["events"].get("near_field_detection", 0) == 4
    _, seen = run()
    assert len(seen) == 4 and all(not inp.obstacles for inp in seen)
