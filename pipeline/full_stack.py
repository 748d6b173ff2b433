"""The full modular stack: cameras -> FlowAD -> tracker -> planner -> smoother -> controller.

No ground truth reaches it at run time: the runner renders the cameras from the simulator (that
is the sensor), and the agent sees only the images, their calibration, its own executed poses
(odometry), the map and the command. The executed poses — not the plan — feed the perception's
partition start and sizes next frame; `feedback = false` replaces them with a straight-ahead
history (fixed start point, sizes unchanged), the ablation of issue 6.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from pipeline.convert import LANE_FORECAST_MIN_SPEED_MPS, lane_following_forecast, settle_lane_changes
from planner.types import Forecast, Obstacle, box_corners
from pipeline.stacks import FORECAST_SOURCES, PlannerAgent, StackConfig
from pipeline.tracker import Detection, Tracker, TrackerConfig, TrackerState, constant_velocity_forecast
from sims.runner import EpisodeInfo
from sims.types import Observation


@dataclass(frozen=True)
class FeedbackConfig:
    """feedback: feed the executed ego poses to the perception (the method); False = fixed."""

    feedback: bool = True
    min_history: int = 3


def ego_to_world_xy(pose, xy: np.ndarray) -> np.ndarray:
    """Ego-frame points (..., 2) (x forward, y right) to the world frame of highway-env."""
    c, s = np.cos(pose.heading), np.sin(pose.heading)
    x, y = xy[..., 0], xy[..., 1]
    return np.stack([pose.x + c * x - s * y, pose.y + s * x + c * y], axis=-1)


def detections_to_world(dets, ego, ego_prior: bool = True) -> list[Detection]:
    """Perception output (ego frame) as tracker detections in the world frame; ego: the pose
    (x, y [m], heading [rad]) and speed [m/s] the boxes are relative to. Detections whose
    velocities were not measured (`Detections.velocities_measured`: an episode's first frame)
    carry velocity_known=False, no motion modes (those are built on the velocity), and as vx, vy
    and yaw a prior, not the detector's reading: the ego's velocity and heading, zero relative
    motion, the neutral guess for the traffic around the ego. (The first frame's velocities are
    near 0 where the cars drive 20 m/s, its yaws 1.5-2.5 rad off on highway-dense; the tracker
    predicts the next frame's match from the prior, and the planner sees a provisional track
    with it, `TrackerConfig.report_first_frame`.) ego_prior False (that switch off): such
    detections carry vx = vy = 0 and the detector's yaw instead, as before the prior existed, so
    a run with the switch off is the code before it (the result folders written then count it
    off, `pipeline.results.RUN_DEFAULTS_OF_OLD_RECORDS`)."""
    out = []
    if len(dets) == 0:
        return out
    measured = dets.velocities_measured
    c, s = np.cos(ego.heading), np.sin(ego.heading)
    centres = ego_to_world_xy(ego, dets.boxes[:, :2])
    trajs = ego_to_world_xy(ego, dets.trajectories) if dets.trajectories.size and measured else None
    for k, b in enumerate(dets.boxes):
        if measured:
            vx, vy, yaw = c * b[7] - s * b[8], s * b[7] + c * b[8], b[6] + ego.heading
        elif not ego_prior:
            vx, vy, yaw = 0.0, 0.0, b[6] + ego.heading
        else:
            vx, vy, yaw = ego.speed * c, ego.speed * s, ego.heading
        out.append(
            Detection(
                x=float(centres[k, 0]),
                y=float(centres[k, 1]),
                yaw=float(yaw),
                length=float(b[3]),
                width=float(b[4]),
                vx=float(vx),
                vy=float(vy),
                score=float(b[9]),
                forecasts=None if trajs is None else trajs[k],
                forecast_probs=None if trajs is None else dets.mode_probs[k],
                velocity_known=measured,
            )
        )
    return out


def snap_to_lane_centres(detections: list[Detection], road, max_offset_m: float, min_score: float | Sequence[float] = 0.0) -> list[Detection]:
    """Detections within max_offset_m [m] of their closest lane's centre line (closest by
    position and heading; `road` is the sims.roads.RoadMap) moved sideways onto it, their
    forecasts shifted by the same vector; the others unchanged. Detections scored below
    min_score (one for all, or one per detection) are left as they are (the tracker ignores
    them: no lane search for them)."""
    out = []
    min_scores = [float(min_score)] * len(detections) if np.isscalar(min_score) else list(min_score)
    if len(min_scores) != len(detections):
        raise ValueError(f"min_score: {len(min_scores)} thresholds for {len(detections)} detections")
    for det, floor in zip(detections, min_scores):
        if not det.is_finite() or det.score < floor:  # the tracker drops it
            out.append(det)
            continue
        xy = np.array([det.x, det.y])
        lane = road.lane(road.closest_lane(xy, det.yaw))
        s, lateral = lane.local_coordinates(xy)
        if abs(lateral) > max_offset_m:
            out.append(det)
            continue
        centre = np.asarray(lane.position(s, 0.0), dtype=float)
        shift = centre - xy
        out.append(dataclasses.replace(det, x=float(centre[0]), y=float(centre[1]),
                                       forecasts=None if det.forecasts is None else det.forecasts + shift))
    return out


def near_the_ego(detections: list[Detection], ego, range_m: float, zone: str = "ahead", half_width_m: float = 2.0) -> list[bool]:
    """Whether each detection's centre is in the near field of `PerceptionStackConfig.near_zone`:
    "ahead", the corridor 0..range_m [m] ahead along the ego's heading and half_width_m [m] to
    either side of its centre line; "circle", within range_m of the ego's centre (beside and
    behind it too). ego: the pose (x, y [m], heading [rad]) the detections' world frame is
    about. A non-finite centre is not near."""
    c, s = math.cos(ego.heading), math.sin(ego.heading)
    out = []
    for d in detections:
        dx, dy = d.x - ego.x, d.y - ego.y
        if zone == "circle":
            out.append(bool(math.hypot(dx, dy) <= range_m))
        else:
            ahead, side = c * dx + s * dy, -s * dx + c * dy
            out.append(bool(0.0 <= ahead <= range_m and abs(side) <= half_width_m))
    return out


def tracks_to_obstacles(tracks, horizon_steps: int, dt_s: float, max_modes: int = 2, min_probability: float = 0.1,
                        forecast_source: str = "anchored", inflation_m: tuple[float, float] = (0.0, 0.0),
                        road=None) -> tuple[Obstacle, ...]:
    """Tracks as planner obstacles with their most likely motion modes (renormalised), or a
    constant-velocity forecast for tracks without one. The MPC has a fixed number of forecast
    slots: six modes per car would leave room for a single car. inflation_m (long, lat) [m] is
    added to every box's length and width.

    forecast_source: "perception" (the motion head's modes as detected), "tracker" (the Kalman
    state's constant velocity for every track) or "anchored" (the motion head's modes moved to
    the track's position, their constant-velocity part -- the detection's velocity times t --
    replaced by the track's Kalman velocity: the head adds learned offsets to exactly that prior,
    `perception.heads.MotionHead`). Why "anchored": the detector reads a slow car ahead at about
    the traffic's usual speed, so its modes showed a car braking to 6 m/s driving away at
    20 m/s while the track's velocity, estimated from positions, had fallen to 13 m/s
    (measured, highway-dense seed 4); the MPC's follow speed comes from the forecast.
    "lane": `mpc-gt`'s forecast model on the track's perceived state -- constant velocity in the
    Frenet frame of the closest lane along the track's heading (`road`, the map), one forecast
    with probability 1 -- and "anchored" for a track slower than 0.5 m/s, with no lane within 90
    degrees of its heading or with no map. The lane has no distance limit (as for the ego's own
    lane, `RoadMap.closest_lane_along`): a track far off every lane keeps its offset from the
    closest. Not the default: on seeds 30-49 it was no better than "anchored" (README, "Measured
    results", stop 23), and without the tracker's velocity heading the detector's yaw picks
    wrong lanes off the highway (15 of 80 crashed on seeds 30-39, against 5)."""
    if forecast_source not in FORECAST_SOURCES:
        raise ValueError(f"forecast_source must be one of {', '.join(FORECAST_SOURCES)}, got {forecast_source!r}")
    t = dt_s * np.arange(1, horizon_steps + 1)
    horizon_s = horizon_steps * dt_s
    obstacles = []
    for tr in tracks:
        forecasts = []
        if forecast_source == "lane":
            speed = float(np.hypot(*tr.velocity))
            moving = road is not None and speed >= LANE_FORECAST_MIN_SPEED_MPS
            lane = road.closest_lane_along(tr.position, tr.yaw) if moving else None
            forecast = None if lane is None else lane_following_forecast(road, lane, tr.position, tr.yaw, speed, horizon_s, dt_s)
            if forecast is not None:
                forecasts.append(forecast)
        if not forecasts and forecast_source != "tracker" and tr.forecasts is not None and tr.forecasts.shape[1] >= horizon_steps:
            probs = tr.forecast_probs if tr.forecast_probs is not None else np.full(len(tr.forecasts), 1.0 / len(tr.forecasts))
            order = [k for k in np.argsort(-probs)[:max_modes] if probs[k] >= min_probability] or [int(np.argmax(probs))]
            total = float(sum(probs[k] for k in order))
            for k in order:
                pts = tr.forecasts[k, :horizon_steps]
                if forecast_source in ("anchored", "lane") and tr.forecast_origin is not None:
                    o = tr.forecast_origin
                    pts = pts - (o[:2] + t[:, None] * o[2:]) + (tr.position + t[:, None] * tr.velocity)
                d = np.diff(np.vstack([tr.position[None], pts]), axis=0)
                headings = np.arctan2(d[:, 1], d[:, 0])
                forecasts.append(Forecast(pts, headings, float(probs[k]) / total, dt_s))
        if not forecasts:
            pts = constant_velocity_forecast(tr, horizon_steps, dt_s)
            forecasts.append(Forecast(pts, np.full(horizon_steps, tr.yaw), 1.0, dt_s))
        obstacles.append(
            Obstacle(tr.track_id, float(tr.position[0]), float(tr.position[1]), tr.yaw, tr.length + inflation_m[0],
                     tr.width + inflation_m[1], float(tr.velocity[0]), float(tr.velocity[1]), tuple(forecasts))
        )
    return tuple(obstacles)


def crossing_worst_case_modes(obstacles: tuple[Obstacle, ...], tracks, road, ego, horizon_steps: int, dt_s: float,
                               speed_fraction: float, standing_mps: float, probability: float) -> tuple[Obstacle, ...]:
    """Each obstacle whose track lies on a map lane crossing the ego's way (within one lane
    width of it) gets one more forecast mode: along that lane at the speed the lane's traffic
    may have (speed_fraction x its speed limit, or the track's speed plus two standard
    deviations when that is faster), with `probability`; its other modes keep their ratios in
    the rest, and their indices (the new mode comes last, so the MPC's slots keep their keys).
    A track whose speed plus two standard deviations is below standing_mps [m/s] is trusted to
    stand and gets none; so does a track with a non-finite state. A track without a known
    velocity (provisional: an episode's first frame) gets the mode at speed_fraction x the limit.

    Why: a crossing car's track is poor exactly where the yield check needs it. Replaying
    `full`'s junction crashes (intersection-right seeds 136 and 139), the car that hit the ego
    was seen, but as four to six short tracks in turn, each born nearly standing (0.8-1.8 m/s,
    some pointing the wrong way, where it drove 6.6-7.8 m/s), the longest-lived reading mostly
    4-7 m/s; the motion head's modes put it mostly 10-40 m off where it was 3 s later. So the
    forecasts reached the ego's path too late for the yield check. The map says which way that
    lane's traffic goes and how fast it may; the ego yields to that until the track shows the
    car standing.

    Which lane: the closest along the track's velocity when the velocity is known (faster than
    two standard deviations and LANE_FORECAST_MIN_SPEED_MPS), else the closest by position.
    Lanes of the ego's own road segment, and lanes within 0.5 rad of the ego's heading, are
    along its way, not crossing it (their cars are followed, not yielded to). Lanes running
    against the ego's heading count: a left turn crosses them.

    Limits: the MPC's yield check skips an obstacle slower than 0.5 m/s whatever its modes
    (`planner.mpc._yield_paths`), so for such a track the mode reaches only the keep-outs; and
    a mode of the others that drops below the yield check's 0.25 in the rescaling is no longer
    checked there."""
    if not obstacles:
        return obstacles
    by_id = {t.track_id: t for t in tracks}
    ego_lane = road.closest_lane_along(ego.position, ego.heading)
    out = []
    for ob in obstacles:
        tr = by_id.get(ob.obstacle_id)
        if tr is None or not (np.all(np.isfinite(tr.state)) and np.all(np.isfinite(tr.covariance))):
            out.append(ob)
            continue
        speed = float(np.hypot(*tr.velocity))
        speed_std = float(np.sqrt(max(tr.covariance[2, 2], tr.covariance[3, 3])))
        # A provisional track's velocity is a prior with a 30 m/s spread, no measurement:
        # nothing says it stands, and its spread would make the mode sweep the lane at 60 m/s
        # and more (found in review); it gets the lane's speed.
        upper = speed + 2.0 * speed_std if tr.velocity_known else 0.0
        if tr.velocity_known and upper < standing_mps:
            out.append(ob)
            continue
        if tr.velocity_known and speed > 2.0 * speed_std and speed >= LANE_FORECAST_MIN_SPEED_MPS:
            lane_index = road.closest_lane_along(tr.position, float(np.arctan2(tr.velocity[1], tr.velocity[0])))
        else:
            lane_index = road.closest_lane(tr.position)
        if lane_index is None or (ego_lane is not None and lane_index[:2] == ego_lane[:2]):
            out.append(ob)
            continue
        lane = road.lane(lane_index)
        s0, _ = lane.local_coordinates(tr.position)
        on_lane = lane.distance(tr.position) <= float(lane.width_at(s0))
        if not on_lane or road.heading_offset(lane_index, tr.position, ego.heading) < 0.5:
            out.append(ob)
            continue
        limit = lane.speed_limit if lane.speed_limit is not None else road.DEFAULT_SPEED_LIMIT_MPS
        v = max(speed_fraction * float(limit), upper)
        # The lane's own heading where the track projects: lane_following_forecast measures the
        # car's heading against it, so the mode runs along the lane with no sideways drift.
        mode = lane_following_forecast(road, lane_index, tr.position, float(lane.heading_at(s0)), v,
                                       horizon_steps * dt_s, dt_s, probability if ob.forecasts else 1.0)
        if mode is None:
            out.append(ob)
            continue
        kept = tuple(dataclasses.replace(fc, probability=fc.probability * (1.0 - probability)) for fc in ob.forecasts)
        out.append(dataclasses.replace(ob, forecasts=kept + (mode,)))
    return tuple(out)


def clear_ego_overlap(ob: Obstacle, ego, inflation_m: tuple[float, float] = (0.0, 0.0), gap_m: float = 0.1) -> Obstacle | None:
    """`ob` moved out of the ego's box, or None where it does not overlap it.

    A perceived box that overlaps the ego at t = 0 cannot be where a car is: the ego would be in
    a collision. The MPC refuses such an input (INVALID_INPUT) and brakes at its hardest, frame
    after frame while the box stays -- on a highway with a car behind, or standing in a
    junction. The box is wrong by its position error, so it is moved by the least distance that
    separates it (separating-axis test over both boxes' axes) plus gap_m [m], its forecasts
    with it. Along the obstacle's own length or width its inflation (`inflation_m`, long / lat
    [m]: room for the position error) is given up first: the near face moves out, the far face
    stays, down to the car's own size; only then does the box move as a whole. An axis of the
    obstacle's own is preferred over one of the ego's within 5 cm, so a box aligned with the ego
    keeps its size bookkeeping. A box whose centre sits near the ego's goes out on whichever side
    its centre is, so a track jittering across the ego's centre line would be put on one side,
    then the other; such a box is a phantom or badly placed either way.

    Stays without ground truth: it uses only the ego's own box and the perceived one."""
    reach = 0.5 * (np.hypot(ego.length, ego.width) + np.hypot(ob.length, ob.width))
    if (ob.x - ego.x) ** 2 + (ob.y - ego.y) ** 2 > reach * reach:
        return None  # farther apart than the two half-diagonals: the common case, kept cheap
    ego_c = box_corners(ego.x, ego.y, ego.heading, ego.length, ego.width)
    ob_c = box_corners(ob.x, ob.y, ob.heading, ob.length, ob.width)
    centre = np.array([ob.x, ob.y])
    offset = centre - np.array([ego.x, ego.y])
    candidates = []  # (push [m], unit normal away from the ego, index of the obstacle's own dimension or None)
    for h, own in ((ob.heading, 0), (ob.heading + np.pi / 2, 1), (ego.heading, None), (ego.heading + np.pi / 2, None)):
        u = np.array([np.cos(h), np.sin(h)])
        pe, po = ego_c @ u, ob_c @ u
        if pe.max() < po.min() or po.max() < pe.min():
            return None  # separated along this axis (touching counts as overlap, as in boxes_overlap)
        # Away from the ego along u; a centre on the ego's own (to 1 mm) goes ahead, else left,
        # of the ego, whichever way the box's heading happens to be written (h or h + pi).
        side = float(offset @ u)
        if abs(side) < 1e-3:
            ahead = math.cos(h - ego.heading)  # u against the ego's forward axis
            side = ahead if abs(ahead) > 1e-3 else math.sin(h - ego.heading)  # ... else its left one
        if side >= 0.0:
            candidates.append((float(pe.max() + gap_m - po.min()), u, own))
        else:
            candidates.append((float(po.max() - pe.min() + gap_m), -u, own))
    push, n, own = min(candidates, key=lambda c: c[0] - (0.05 if c[2] is not None else 0.0))
    length, width = ob.length, ob.width
    shift = push
    if own is not None:
        size = (length, width)[own]
        own_size = max(size - inflation_m[own], 0.1)  # a box keeps a size, however large the inflation
        new_size = max(size - push, own_size)
        shift = push - 0.5 * (size - new_size)  # the far face stays where it was
        length, width = (new_size, width) if own == 0 else (length, new_size)
    d = shift * n
    forecasts = tuple(dataclasses.replace(fc, positions=fc.positions + d) for fc in ob.forecasts)
    return dataclasses.replace(ob, x=float(ob.x + d[0]), y=float(ob.y + d[1]), length=float(length), width=float(width),
                               forecasts=forecasts)


def pose_history(obs: Observation, feedback: bool, min_history: int = 3) -> list[tuple[float, float, float]]:
    """The ego pose history (x, y, heading), oldest first, the current pose last: the executed
    poses (feedback) or a straight-ahead history at the current pose (feedback off: fixed
    partition -- collinear poses leave the sizes unchanged, the forward vector hits the front
    camera). Padded to min_history at an episode start by extrapolating along the heading."""
    hist = [(p.x, p.y, p.heading) for p in obs.ego_history]
    step = max(obs.ego.speed, 1.0) * obs.dt_s
    if not feedback:
        from perception.inference import fixed_partition_history

        hist = fixed_partition_history(hist[-1], step, len(hist))
    while len(hist) < min_history:
        # At an episode start there is no past yet: extrapolate backwards along the heading.
        x, y, h = hist[0]
        hist.insert(0, (x - step * np.cos(h), y - step * np.sin(h), h))
    return hist


class FullStackAgent(PlannerAgent):
    """Implements sims.runner.Agent: non-privileged, needs the camera frames; obstacles come
    from perception + tracking instead of ground truth."""

    def __init__(self, name: str, perception, planner, config: StackConfig, tracker_config: TrackerConfig, feedback: FeedbackConfig, smoother=None) -> None:
        from sims.camera import CameraRig
        from sims.recorder import camera_sensor_fn

        super().__init__(name, planner, config, privileged=False, smoother=smoother)
        self.needs_sensors = True
        self.perception = perception
        self.tracker = Tracker(tracker_config)
        self.feedback = feedback
        self.sensor_fn = camera_sensor_fn(CameraRig(config.camera))
        self.tracker_state = TrackerState()

    def reset(self, info: EpisodeInfo) -> None:
        super().reset(info)
        self.perception.reset()
        self.tracker_state = TrackerState()

    def _pose_history(self, obs: Observation) -> list[tuple[float, float, float]]:
        return pose_history(obs, self.feedback.feedback, self.feedback.min_history)

    def obstacles(self, obs: Observation, latency: dict[str, float], events: list[str]):
        t0 = time.perf_counter()
        dets = None
        frame = obs.sensors
        # A frame the perception does not run on must not leave the last frame's scene features
        # behind for a learned planner (step() sets them anew).
        self.perception.last_scene_features = None
        try:
            if frame is None:
                raise ValueError("no camera frame this step")
            dets = self.perception.step(frame.images, frame.intrinsics, frame.extrinsics, self._pose_history(obs), frame.timestamp_s)
        except ValueError as exc:
            # A dropped or malformed camera frame: the tracker coasts on its predictions.
            events.append(f"perception_skipped:{str(exc).splitlines()[0][:80]}")
        t1 = time.perf_counter()
        latency["perception"] = 1e3 * (t1 - t0)
        detections = detections_to_world(dets, obs.ego, self.tracker.config.report_first_frame) if dets is not None else []
        pc = self.config.perception
        tracker_thresholds = None
        if pc.near_range_m > 0 and detections:
            # The perception kept everything from the near field's threshold
            # (PerceptionStackConfig.detector_score_threshold); a far detection must still pass
            # both its own threshold and the tracker's, so the tracker gets the higher of the two.
            far_floor = max(pc.score_threshold, self.tracker.config.score_threshold)
            near = near_the_ego(detections, obs.ego, pc.near_range_m, pc.near_zone, pc.near_half_width_m)
            tracker_thresholds = [pc.near_score_threshold if n else far_floor for n in near]
            # Each detection offered to the tracker only for being near (it may still be a
            # duplicate there): the near field's share of what the tracker sees.
            events.extend("near_field_detection" for d, n in zip(detections, near) if n and pc.near_score_threshold <= d.score < far_floor)
        if pc.lane_snap_m > 0 and detections:
            min_score = self.tracker.config.score_threshold if tracker_thresholds is None else tracker_thresholds
            detections = snap_to_lane_centres(detections, obs.road, pc.lane_snap_m, min_score)
        self.tracker_state, report = self.tracker.step(self.tracker_state, detections, obs.dt_s, tracker_thresholds)
        events.extend(f"tracker:{e}" for e in report.events if e != "no_detections" or dets is not None)
        run = self.config.run
        steps = int(round(run.forecast_horizon_s / obs.dt_s))
        tracks = [t for t in Tracker.reported(self.tracker_state) if np.hypot(*(t.position - obs.ego.position)) <= run.obstacle_range_m]
        obstacles = tracks_to_obstacles(tracks, steps, obs.dt_s, pc.max_forecast_modes, pc.min_mode_probability,
                                        forecast_source=pc.forecast_source,
                                        inflation_m=(pc.obstacle_inflation_long_m, pc.obstacle_inflation_lat_m),
                                        road=obs.road)
        if run.settle_lane_changes and obs.road is not None:
            obstacles = settle_lane_changes(obstacles, obs.road)
        if pc.crossing_worst_case:
            obstacles = crossing_worst_case_modes(obstacles, tracks, obs.road, obs.ego, steps, obs.dt_s,
                                                  pc.crossing_speed_fraction, pc.crossing_standing_mps, pc.crossing_mode_probability)
        if pc.clear_ego_overlap:
            inflation = (pc.obstacle_inflation_long_m, pc.obstacle_inflation_lat_m)
            cleared = [clear_ego_overlap(ob, obs.ego, inflation) if ob.is_finite() else None for ob in obstacles]
            if any(c is not None for c in cleared):
                events.extend("obstacle_moved_off_ego" for c in cleared if c is not None)
                obstacles = tuple(ob if c is None else c for ob, c in zip(obstacles, cleared))
        latency["tracker"] = 1e3 * (time.perf_counter() - t1)
        return obstacles


class LearnedStackAgent(FullStackAgent):
    """The `learned` stack: the same perception and tracker as `full`, but the learned planner
    plans from the perception's scene features (PlanningInput.features); the tracks serve its
    collision-aware rescoring. No ground truth at run time."""

    def scene_features(self, obs: Observation):
        feats = self.perception.last_scene_features
        if feats is None:
            return None  # perception skipped this frame: the planner falls back
        # The executed poses t-2, t-1, t (odometry), relative to the current position; the
        # feedback switch changes what the perception sees, never the planner's ego status.
        poses = np.array(pose_history(obs, True, 3)[-3:], dtype=float)
        poses[:, :2] -= poses[-1, :2]
        return {**feats, "ego_poses": poses}
