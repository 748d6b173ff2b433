"""The full modular stack: cameras -> FlowAD -> tracker -> planner -> smoother -> controller.

No ground truth reaches it at run time: the runner renders the cameras from the simulator (that
is the sensor), and the agent sees only the images, their calibration, its own executed poses
(odometry), the map and the command. The executed poses — not the plan — feed the perception's
partition start and sizes next frame; `feedback = false` replaces them with a straight-ahead
history (fixed start point, sizes unchanged), the ablation of issue 6.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from planner.types import Forecast, Obstacle, PlanStatus, Trajectory
from pipeline.convert import planning_input
from pipeline.stacks import StackConfig, planned_path
from pipeline.tracker import Detection, Tracker, TrackerConfig, TrackerState, constant_velocity_forecast
from sims.runner import EpisodeInfo
from sims.types import AgentOutput, Control, Observation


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


def detections_to_world(dets, ego) -> list[Detection]:
    """Perception output (ego frame) as tracker detections in the world frame."""
    out = []
    if len(dets) == 0:
        return out
    c, s = np.cos(ego.heading), np.sin(ego.heading)
    centres = ego_to_world_xy(ego, dets.boxes[:, :2])
    trajs = ego_to_world_xy(ego, dets.trajectories) if dets.trajectories.size else None
    for k, b in enumerate(dets.boxes):
        vx, vy = c * b[7] - s * b[8], s * b[7] + c * b[8]
        out.append(
            Detection(
                x=float(centres[k, 0]),
                y=float(centres[k, 1]),
                yaw=float(b[6] + ego.heading),
                length=float(b[3]),
                width=float(b[4]),
                vx=float(vx),
                vy=float(vy),
                score=float(b[9]),
                forecasts=None if trajs is None else trajs[k],
                forecast_probs=None if trajs is None else dets.mode_probs[k],
            )
        )
    return out


def tracks_to_obstacles(tracks, horizon_steps: int, dt_s: float) -> tuple[Obstacle, ...]:
    obstacles = []
    for tr in tracks:
        forecasts = []
        if tr.forecasts is not None and tr.forecasts.shape[1] >= horizon_steps:
            probs = tr.forecast_probs if tr.forecast_probs is not None else np.full(len(tr.forecasts), 1.0 / len(tr.forecasts))
            order = np.argsort(-probs)
            for k in order:
                pts = tr.forecasts[k, :horizon_steps]
                d = np.diff(np.vstack([tr.position[None], pts]), axis=0)
                headings = np.arctan2(d[:, 1], d[:, 0])
                forecasts.append(Forecast(pts, headings, float(probs[k]), dt_s))
        if not forecasts:
            pts = constant_velocity_forecast(tr, horizon_steps, dt_s)
            forecasts.append(Forecast(pts, np.full(horizon_steps, tr.yaw), 1.0, dt_s))
        obstacles.append(
            Obstacle(tr.track_id, float(tr.position[0]), float(tr.position[1]), tr.yaw, tr.length, tr.width, float(tr.velocity[0]), float(tr.velocity[1]), tuple(forecasts))
        )
    return tuple(obstacles)


class FullStackAgent:
    """Implements sims.runner.Agent (non-privileged, needs the camera frames)."""

    privileged = False
    needs_sensors = True

    def __init__(self, name: str, perception, planner, config: StackConfig, tracker_config: TrackerConfig, feedback: FeedbackConfig, smoother=None) -> None:
        from planner.control import TrajectoryController
        from sims.camera import CameraRig
        from sims.recorder import camera_sensor_fn

        self.name = name
        self.perception = perception
        self.planner = planner
        self.config = config
        self.tracker = Tracker(tracker_config)
        self.feedback = feedback
        self.smoother = smoother
        self.controller = TrajectoryController(config.controller)
        self.sensor_fn = camera_sensor_fn(CameraRig(config.camera))
        self.tracker_state = TrackerState()
        self._last_control = (0.0, 0.0)

    def reset(self, info: EpisodeInfo) -> None:
        self.perception.reset()
        self.planner.reset()
        self.tracker_state = TrackerState()
        self._last_control = (0.0, 0.0)

    def _pose_history(self, obs: Observation) -> list[tuple[float, float, float]]:
        hist = [(p.x, p.y, p.heading) for p in obs.ego_history]
        if not self.feedback.feedback:
            # Fixed partition: a straight-ahead history at the current pose (collinear poses
            # leave the sizes unchanged; the forward vector hits the front camera).
            x, y, h = hist[-1]
            step = max(obs.ego.speed, 1.0) * obs.dt_s
            hist = [(x - k * step * np.cos(h), y - k * step * np.sin(h), h) for k in range(len(hist) - 1, -1, -1)]
        while len(hist) < self.feedback.min_history:
            # At an episode start there is no past yet: extrapolate backwards along the heading.
            x, y, h = hist[0]
            step = max(obs.ego.speed, 1.0) * obs.dt_s
            hist.insert(0, (x - step * np.cos(h), y - step * np.sin(h), h))
        return hist

    def act(self, obs: Observation) -> AgentOutput:
        events: list[str] = []
        latency: dict[str, float] = {}
        t0 = time.perf_counter()
        dets = None
        frame = obs.sensors
        try:
            if frame is None:
                raise ValueError("no camera frame this step")
            dets = self.perception.step(frame.images, frame.intrinsics, frame.extrinsics, self._pose_history(obs), frame.timestamp_s)
        except ValueError as exc:
            # A dropped or malformed camera frame: the tracker coasts on its predictions.
            events.append(f"perception_skipped:{str(exc).splitlines()[0][:80]}")
        t1 = time.perf_counter()
        latency["perception"] = 1e3 * (t1 - t0)
        detections = detections_to_world(dets, obs.ego) if dets is not None else []
        self.tracker_state, report = self.tracker.step(self.tracker_state, detections, obs.dt_s)
        events.extend(f"tracker:{e}" for e in report.events if e != "no_detections" or dets is not None)
        run = self.config.run
        steps = int(round(run.forecast_horizon_s / obs.dt_s))
        tracks = [t for t in Tracker.reported(self.tracker_state) if np.hypot(*(t.position - obs.ego.position)) <= run.obstacle_range_m]
        obstacles = tracks_to_obstacles(tracks, steps, obs.dt_s)
        t2 = time.perf_counter()
        latency["tracker"] = 1e3 * (t2 - t1)
        pin = planning_input(obs, obstacles, self._last_control, run.path_ahead_m, run.path_behind_m)
        t3 = time.perf_counter()
        result = self.planner.plan(pin)
        t4 = time.perf_counter()
        latency["planner"] = 1e3 * (t4 - t3)
        traj: Trajectory = result.trajectory
        if self.smoother is not None:
            traj = self.smoother(traj, obs.ego.speed)
            latency["smoothing"] = 1e3 * (time.perf_counter() - t4)
        accel, steer = self.controller.control(pin.ego, traj)
        self._last_control = (accel, steer)
        if result.status != PlanStatus.OK:
            events.append(f"planner:{result.status.value}:{result.stats.reason}")
        return AgentOutput(Control(accel, steer), planned_path(traj), result.status.value, latency, tuple(events))
