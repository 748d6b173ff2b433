"""Stacks: named compositions of obstacle source -> planner -> smoother -> controller.

Each stack is an Agent the closed-loop runner drives. Stacks that read ground truth say so in
their name (`mpc-gt`) or are documented baselines (`idm`: a privileged rule-based driver).
"""

from __future__ import annotations

import dataclasses
import math
import os
import re
import time
from dataclasses import dataclass, field
import numpy as np

from planner.control import ControllerConfig, TrajectoryController
from planner.idm import IdmConfig, IdmPlanner
from planner.config import MpcConfig, SmootherConfig
from planner.smoothing import SmoothingStatus, TrajectorySmoother
from planner.types import YIELD_MIN_MODE_PROBABILITY, Planner, PlanStatus, Trajectory
from pipeline.convert import ground_truth_obstacles, planning_input, settle_lane_changes
from pipeline.tracker import TrackerConfig
from sims.camera import CameraRigConfig
from sims.runner import EpisodeInfo
from sims.types import AgentOutput, Control, Observation, PlannedPath


@dataclass(frozen=True)
class RunConfig:
    """obstacle_range_m: obstacles farther than this are ignored [m];
    forecast_horizon_s: length of obstacle forecasts [s]; path_ahead_m / path_behind_m: lane
    geometry sampled around the ego [m]."""

    obstacle_range_m: float = 80.0
    forecast_horizon_s: float = 3.0
    path_ahead_m: float = 120.0
    path_behind_m: float = 10.0
    # The privileged MPC stack (`mpc-gt`) with the `full` stack's worst-case modes for crossing
    # traffic (perception.crossing_worst_case and its perception.crossing_* parameters) added to
    # the ground-truth obstacles, their speeds taken as exact. Off by default: `mpc-gt` is the
    # reference. On, it has the planning aid `full` has at junctions, so that a comparison of
    # the two measures the perception alone (issue 6's "the perception's cost").
    ground_truth_crossing_modes: bool = False
    # Every stack's obstacle forecasts end a sideways motion at the lane centre it moves toward
    # (pipeline.convert.settle_lane_changes): a lane change ends in a lane, where a forecast at
    # constant sideways velocity carried it across the next lane and off the road.
    settle_lane_changes: bool = True

    def __post_init__(self) -> None:
        for name in ("obstacle_range_m", "forecast_horizon_s", "path_ahead_m"):
            if not getattr(self, name) > 0:
                raise ValueError(f"run.{name} must be > 0")
        if self.path_behind_m < 0:
            raise ValueError("run.path_behind_m must be >= 0")


REPO_ROOT = __import__("pathlib").Path(__file__).resolve().parent.parent


def repo_path(path: str):
    """A config's file path: relative paths are from the repository root."""
    from pathlib import Path

    p = Path(path)
    return p if p.is_absolute() else REPO_ROOT / p


FORECAST_SOURCES = ("perception", "tracker", "anchored", "lane")
NEAR_ZONES = ("ahead", "circle")  # PerceptionStackConfig.near_zone


@dataclass(frozen=True)
class PerceptionStackConfig:
    """checkpoint: the FlowAD model (relative paths are from the repository root);
    score_threshold: detections below are dropped (outside the near field, when near_range_m
    is on: see below); feedback: feed the executed ego poses to the
    partition (False: fixed start point and sizes, the ablation); threads: torch CPU threads for
    the perception, 0 (the default) = auto, every core this process may use shared out among
    the episodes run at once (`perception_threads`). The thread count does not change the
    detections (bit-identical with 1 and 2 threads on this machine, docs/history.md stop 39,
    rechecked at stop 40), so it is not part of a run's identity
    (`pipeline.results.EXECUTION_ONLY_KEYS`)."""

    checkpoint: str = "checkpoints/flowad/model.pt"
    score_threshold: float = 0.3
    feedback: bool = True
    threads: int = 0
    max_forecast_modes: int = 2  # most likely motion modes per track handed to the planner
    min_mode_probability: float = 0.1
    # Where the planner's obstacle forecasts come from: "perception" (the motion head's modes,
    # attached to their tracks), "tracker" (constant velocity from the Kalman state),
    # "anchored" (the motion head's modes on the track's position and Kalman velocity;
    # pipeline.full_stack.tracks_to_obstacles says why) or "lane" (mpc-gt's lane-following
    # forecast on the track's state; tried at stop 23, not better). Anchored took `full` from 9 to 5
    # crashed episodes of 80 on seeds 0-9 (highway-dense 4 -> 1), both with the first frame's
    # velocities untrusted (results/full_f0_s0, results/full_f0_anch_s0); seeds 10-29 were
    # kept out of the choice. On the final code: 6 on seeds 0-9, 14 of 160 on seeds 10-29
    # against 18 before (docs/history.md, stop 19).
    forecast_source: str = "anchored"
    # Added to every perceived obstacle's length / width before planning [m]: room for the
    # perception's position error, which the MPC's margins (tuned on ground truth) do not have
    # (cars within 10 m are reported 2-4 m too far). With the lane prior below, 1 m each took
    # `full` from 0.250 to 0.138 collisions on the 80-episode suite (alone: 0.338 -> 0.312).
    obstacle_inflation_long_m: float = 1.0
    obstacle_inflation_lat_m: float = 1.0
    # Map prior [m]: a detection within this lateral distance of its closest lane's centre line
    # (by position and heading, from the map the planner also uses) is moved onto it, forecasts
    # with it; 0 = off. The detector's anchor columns sit on lane centres in the ego frame, so
    # while the ego is off its lane centre (changing lanes) cars are reported on a column, up to
    # half a lane from where they drive. Cars that are themselves between lanes get snapped too.
    # 2 m (half a 4 m lane: every car on the road) took `full` from 0.338 to 0.250 collisions on
    # the 80-episode suite (1.5 m: 0.250 too, lower route completion; docs/history.md, "Why `full` crashes").
    lane_snap_m: float = 2.0
    # Worst-case modes for crossing traffic (`pipeline.full_stack.crossing_worst_case_modes`):
    # a track on a map lane that crosses the ego's way gets one more forecast mode with
    # crossing_mode_probability, along that lane at crossing_speed_fraction of its speed limit
    # (or its own speed plus two standard deviations, when faster), unless its speed plus two
    # standard deviations is below crossing_standing_mps [m/s].
    # On by default since stop 28: on the 400 fresh junction episodes of seeds 150-249 (four
    # scenarios, run after the switch was made on seeds 130-149) `full` crashed in 23 against 32
    # without it, and crashed or ended off the road in 52 against 91 (sign test p = 6e-5), at a route
    # completion of 0.674 against 0.707; outside the junctions it adds no mode and changed no
    # episode (README, "Measured results"). The learned and hybrid stacks, which share this
    # perception, get it too (not re-measured).
    crossing_worst_case: bool = True
    crossing_speed_fraction: float = 0.8
    crossing_standing_mps: float = 1.0
    crossing_mode_probability: float = 0.3
    # A perceived box overlapping the ego at t = 0 is moved out of it before planning
    # (`pipeline.full_stack.clear_ego_overlap`: inflation given up first, then the box pushed),
    # instead of reaching the MPC, which refuses the input and brakes at its hardest. On seeds
    # 360-374 (120 episodes, pre-registered) such boxes reached the MPC on 161 frames of 23
    # episodes without it, none with it; `full` crashed in 8 episodes without it, 7 with it (README,
    # "Measured results", stop 36).
    # The `learned` and `hybrid` stacks, which share this perception, get it too (not measured).
    clear_ego_overlap: bool = True
    # Near field [m]: detections whose centre is in the near field are kept from
    # near_score_threshold up, by this stack's filter and by the tracker, in place of
    # score_threshold and tracker.score_threshold (which stay for the rest; a near_score_threshold
    # above them makes the near field stricter instead); near_range_m 0 = off. near_zone "ahead":
    # the corridor near_range_m ahead along the ego's heading, near_half_width_m to either side of
    # its centre line; "circle": within near_range_m of the ego's centre.
    # Why: stop 36's two highway-dense crashes of `full` (seeds 369, 372) began with a car 9 m
    # ahead that the detector found every frame at 0.22-0.29 until 5.6 m, and the planner's boxes
    # covered 81-83 % of the cars 6-12 m ahead in the ego's lane against 95-99 % at 12-40 m.
    # The circle (15 m, 0.2) was measured at stop 37 on seeds 375-384 (80 episodes, pre-registered):
    # 5 crashed episodes against 4 without; the frames with a planner box within 15 m of the ego
    # and 4 m from every car went from 12.6 % to 30.3 %, most beside the ego, and the ego braked
    # to a crawl on the highway and was hit from the side. The corridor ahead (15 m, 2 m to either
    # side), designed on those runs and measured on seeds 400-409: 6 against 2, every extra crash
    # at a junction or the roundabout (README, "Measured results"). Hence off by default.
    # The `learned` and `hybrid` stacks, which share this perception, get it too.
    near_range_m: float = 0.0
    near_score_threshold: float = 0.2
    near_zone: str = "ahead"
    near_half_width_m: float = 2.0

    def __post_init__(self) -> None:
        if not 0.0 <= self.score_threshold <= 1.0:
            raise ValueError("perception.score_threshold must be in [0, 1]")
        if not 0.0 <= self.near_score_threshold <= 1.0:
            raise ValueError(f"perception.near_score_threshold must be in [0, 1], got {self.near_score_threshold}")
        if not (math.isfinite(self.near_range_m) and self.near_range_m >= 0):
            raise ValueError(f"perception.near_range_m must be finite and >= 0, got {self.near_range_m}")
        if self.near_zone not in NEAR_ZONES:
            raise ValueError(f"perception.near_zone must be one of {', '.join(NEAR_ZONES)}, got {self.near_zone!r}")
        if not (math.isfinite(self.near_half_width_m) and self.near_half_width_m > 0):
            raise ValueError(f"perception.near_half_width_m must be finite and > 0, got {self.near_half_width_m}")
        if self.threads < 0:
            raise ValueError(f"perception.threads must be >= 0 (0: auto), got {self.threads}")
        if self.max_forecast_modes < 1:
            raise ValueError("perception.max_forecast_modes must be >= 1")
        if not all(math.isfinite(v) and v >= 0 for v in (self.obstacle_inflation_long_m, self.obstacle_inflation_lat_m)):
            raise ValueError("perception.obstacle_inflation_long_m and perception.obstacle_inflation_lat_m must be finite and >= 0")
        if not (math.isfinite(self.lane_snap_m) and self.lane_snap_m >= 0):
            raise ValueError(f"perception.lane_snap_m must be finite and >= 0, got {self.lane_snap_m}")
        if not (math.isfinite(self.crossing_speed_fraction) and 0.0 <= self.crossing_speed_fraction <= 2.0):
            raise ValueError(f"perception.crossing_speed_fraction must be in [0, 2], got {self.crossing_speed_fraction}")
        if not (math.isfinite(self.crossing_standing_mps) and self.crossing_standing_mps >= 0):
            raise ValueError(f"perception.crossing_standing_mps must be finite and >= 0, got {self.crossing_standing_mps}")
        if not YIELD_MIN_MODE_PROBABILITY <= self.crossing_mode_probability < 1.0:
            # Less likely modes are not checked by the MPC's yield check: the mode would do nothing there.
            raise ValueError(f"perception.crossing_mode_probability must be in [{YIELD_MIN_MODE_PROBABILITY}, 1), got {self.crossing_mode_probability}")
        if self.forecast_source not in FORECAST_SOURCES:
            raise ValueError(f"perception.forecast_source must be one of {', '.join(FORECAST_SOURCES)}, got {self.forecast_source!r}")

    def checkpoint_path(self):
        return repo_path(self.checkpoint)

    def detector_score_threshold(self) -> float:
        """The lowest score any detection is kept from (the near field's, when it is on)."""
        return min(self.score_threshold, self.near_score_threshold) if self.near_range_m > 0 else self.score_threshold


@dataclass(frozen=True)
class LearnedStackConfig:
    """The learned planner in the `learned` stack: checkpoint (from egoflow train-planner; it must
    have been trained on perception.checkpoint's features), and the run-time rescoring options
    that replace the checkpoint's: rescoring against the tracks' forecasts, its margin [m] and
    penalty (mode logit per unit of forecast probability)."""

    checkpoint: str = "checkpoints/learned/flowad/planner.pt"
    rescoring: bool = True
    collision_margin_m: float = 0.3
    collision_penalty: float = 20.0

    def __post_init__(self) -> None:
        if self.collision_margin_m < 0 or self.collision_penalty < 0:
            raise ValueError("learned.collision_margin_m and learned.collision_penalty must be >= 0")

    def checkpoint_path(self):
        return repo_path(self.checkpoint)


SMOOTHING_STARTS = ("command", "profile")  # see StackConfig.smoothing_start
STEERING_SOURCES = ("plan", "pursuit")  # see StackConfig.steering
# Stacks whose steering source is their own, whatever StackConfig.steering says: idm's rollout
# is its command, the learned planner's steering is a finite-difference estimate from waypoints.
FIXED_STEERING = {"idm": "plan", "learned": "pursuit"}


@dataclass(frozen=True)
class StackConfig:
    """The whole stack's configuration (configs/stack/default.toml).

    planner_costs names a cost set in configs/planner/ (comfortable, assertive, ...); its
    contents become the `mpc` table, which the stack file's own [mpc] table and --set
    mpc.<key>=... refine.

    smoothing_start: where each frame's jerk-limited profile starts (`smooth_plan`).
    "command": at the last command, the mean of the last profile over its interval, half a jerk
    step short of the profile's end, so the commands ramp at half the smoother's jerk limit.
    "profile": at the last profile's acceleration at dt, so they ramp at the full limit. The
    default stays "command": on the fresh seeds 70-89 "profile" answered sooner (FCP-diamond
    q1, paired by episode: -1.25 frames for `full`, -0.34 for `mpc-gt`) but crashed more
    (`full` 17 of 160 against 12, `mpc-gt` 7 against 5) and was less often comfortable
    (README, "Measured results").

    steering: what the MPC stacks (mpc-gt, full, hybrid) command as the steering angle.
    "plan": the plan's own first steering (the MPC's model is the simulator's kinematics at the
    same dt, and its plans move the steering at most mpc.limits.steer_rate_max_radps), capped by
    the controller's lateral-acceleration limit. "pursuit": pure pursuit on the planned path
    (`planner.control.TrajectoryController`). Why "plan": at low speed pure pursuit asked for
    much more steering than the plan (-0.55 rad against the plan's -0.41 at 6 m/s; jumps of up
    to 0.46 rad a frame, the plan's at most 0.03); the next plan had to start from that
    steering and heading and turned further, and the ego ended across the road, standing
    (mpc-gt highway-dense 436, exit 401, highway-dense 374: all three finish the lane change with
    "plan"). On fresh seeds 450-459 it was kept by a rule set before the runs (README,
    "Measured results", stop 42). `idm` always steers by its plan, `learned` always by pure
    pursuit (its steering is a finite-difference estimate from waypoints, not a planned input)."""

    planner_costs: str = "comfortable"
    smoothing: bool = True
    smoothing_start: str = "command"
    steering: str = "plan"
    run: RunConfig = field(default_factory=RunConfig)
    idm: IdmConfig = field(default_factory=IdmConfig)
    controller: ControllerConfig = field(default_factory=ControllerConfig)
    camera: CameraRigConfig = field(default_factory=CameraRigConfig)
    mpc: MpcConfig = field(default_factory=MpcConfig)
    smoother: SmootherConfig = field(default_factory=SmootherConfig)
    perception: PerceptionStackConfig = field(default_factory=PerceptionStackConfig)
    tracker: TrackerConfig = field(default_factory=TrackerConfig)
    learned: LearnedStackConfig = field(default_factory=LearnedStackConfig)

    def __post_init__(self) -> None:
        if self.smoothing_start not in SMOOTHING_STARTS:
            raise ValueError(f"smoothing_start must be one of {', '.join(SMOOTHING_STARTS)}, got {self.smoothing_start!r}")
        if self.steering not in STEERING_SOURCES:
            raise ValueError(f"steering must be one of {', '.join(STEERING_SOURCES)}, got {self.steering!r}")


def planned_path(traj: Trajectory) -> PlannedPath:
    return PlannedPath(traj.t_s, traj.x, traj.y, traj.heading, traj.speed)


class PlannerAgent:
    """Drives a Planner on the obstacles `obstacles()` provides (ground truth here)."""

    def __init__(
        self,
        name: str,
        planner: Planner,
        config: StackConfig,
        privileged: bool,
        smoother: TrajectorySmoother | None = None,
    ) -> None:
        self.name = name
        self.planner = planner
        self.config = config
        self.privileged = privileged
        self.needs_sensors = False
        self.smoother = smoother
        # config.steering decides for the MPC stacks; idm and learned steer their own way (FIXED_STEERING).
        self.steer_from_plan = FIXED_STEERING.get(name, config.steering) == "plan"
        self.controller = TrajectoryController(config.controller)
        self._last_control = (0.0, 0.0)
        # [m/s^2] where the next frame's jerk-limited profile starts (StackConfig.smoothing_start).
        self._profile_accel = 0.0

    def reset(self, info: EpisodeInfo) -> None:
        self.planner.reset()
        self._last_control = (0.0, 0.0)
        self._profile_accel = 0.0

    def obstacles(self, obs: Observation, latency: dict[str, float], events: list[str]):
        """The obstacles the planner sees: ground truth here; the full stack overrides this
        with perception + tracking (and records their latency and faults)."""
        run = self.config.run
        obstacles = ground_truth_obstacles(obs, run.obstacle_range_m, run.forecast_horizon_s)
        if run.settle_lane_changes and obs.road is not None:
            obstacles = settle_lane_changes(obstacles, obs.road)
        if run.ground_truth_crossing_modes and not isinstance(self.planner, IdmPlanner) and obs.road is not None:
            obstacles = ground_truth_crossing_modes(obstacles, obs, self.config)
        return obstacles

    def scene_features(self, obs: Observation):
        """PlanningInput.features for learned planners; None here (no perception)."""
        return None

    def act(self, obs: Observation) -> AgentOutput:
        run = self.config.run
        latency: dict[str, float] = {}
        upstream_events: list[str] = []
        obstacles = self.obstacles(obs, latency, upstream_events)
        pin = planning_input(obs, obstacles, self._last_control, run.path_ahead_m, run.path_behind_m)
        features = self.scene_features(obs)
        if features is not None:
            pin = dataclasses.replace(pin, features=features)
        t1 = time.perf_counter()
        result = self.planner.plan(pin)
        t2 = time.perf_counter()
        latency["planner"] = 1e3 * (t2 - t1)
        traj, smooth_events, smoothed = smooth_plan(self.smoother, result, self._profile_accel)
        if self.smoother is not None:
            latency["smoothing"] = 1e3 * (time.perf_counter() - t2)
        # Smoothed plans start at the current acceleration: track them by interval (see control()).
        accel = self.controller.acceleration(pin.ego, traj, interval_feedforward=self.smoother is not None)
        if self.steer_from_plan and np.isfinite(traj.steering[0]):
            # The plan's rollout already follows its path with the simulator's own kinematics:
            # its first steering is the command. Pure pursuit on the plan would cut corners, and
            # at low speed it steered far harder than the plan (StackConfig.steering).
            steer = self.controller.limit_steering(float(traj.steering[0]), pin.ego.speed, pin.ego.steering, traj.dt_s)
        else:
            steer = self.controller.pursuit_steering(pin.ego, traj)
        self._last_control = (accel, steer)
        # With smoothing_start "profile", a smoothed profile goes on from its own acceleration at
        # dt; otherwise, and after an unsmoothed plan (held piecewise constant), from the command.
        self._profile_accel = float(traj.acceleration[1]) if smoothed and self.config.smoothing_start == "profile" else accel
        events = tuple(upstream_events) + smooth_events + (() if pin.command_feasible else ("command_infeasible",))
        if result.status != PlanStatus.OK:
            events = events + (f"planner:{result.status.value}:{result.stats.reason}",)
        elif result.stats.reason:
            # Stable event names (numbers out) so the episode record counts kinds of notes.
            events = events + tuple("planner:" + re.sub(r"\d+(\.\d+)?", "N", part.strip()) for part in result.stats.reason.split(";"))
        perceived = tuple((o.x, o.y, o.heading, o.length, o.width) for o in obstacles)
        return AgentOutput(Control(accel, steer), planned_path(traj), result.status.value, latency, events, perceived)


def ground_truth_crossing_modes(obstacles, obs: Observation, config: StackConfig):
    """`pipeline.full_stack.crossing_worst_case_modes` on ground truth: every vehicle is a track
    whose state is exact (covariance 0, velocity known), so only a car slower than
    perception.crossing_standing_mps is trusted to stand."""
    from pipeline.full_stack import crossing_worst_case_modes  # full_stack imports this module
    from pipeline.tracker import Track

    in_range = {o.obstacle_id for o in obstacles}
    tracks = [Track(track_id=v.vehicle_id, state=np.array([v.x, v.y, v.vx, v.vy], dtype=float), covariance=np.zeros((4, 4)),
                    yaw=v.heading, length=v.length, width=v.width, score=1.0, hits=1, misses=0, age=0, confirmed=True)
              for v in obs.others if v.vehicle_id in in_range]
    pc, run = config.perception, config.run
    steps = int(round(run.forecast_horizon_s / obs.dt_s))
    return crossing_worst_case_modes(obstacles, tracks, obs.road, obs.ego, steps, obs.dt_s, pc.crossing_speed_fraction,
                                     pc.crossing_standing_mps, pc.crossing_mode_probability)


def smooth_plan(smoother: TrajectorySmoother | None, result, current_accel: float) -> tuple[Trajectory, tuple[str, ...], bool]:
    """Jerk-limit the plan. Braking fallbacks and rejected inputs pass through unsmoothed: the
    smoother would soften an emergency stop to the comfort limits. Returns the trajectory, its
    events, and whether it is the smoothed one.

    current_accel [m/s^2] is where the new profile starts (StackConfig.smoothing_start). The
    command is the profile's mean over its first interval (`TrajectoryController`, interval
    feed-forward), half a jerk step short of the profile's end: restarting from the command
    loses that half step every frame (measured, `mpc-gt` braking for a car ahead: 0, -0.20,
    -0.39, -0.59, -0.78 m/s^2 at 10 Hz; from the profile: 0, -0.20, -0.59, -0.98, -1.37,
    steps of the 3.9 m/s^3 limit's 0.39)."""
    if smoother is None or result.status in (PlanStatus.FALLBACK_BRAKE, PlanStatus.INVALID_INPUT):
        return result.trajectory, (), False
    if float(np.min(result.trajectory.acceleration[:11])) < smoother.config.accel_min_mps2 - 0.5:
        # The plan brakes harder than comfort allows within 1 s: an emergency, not to be softened.
        return result.trajectory, ("smoothing:bypassed (emergency braking)",), False
    sm = smoother.smooth(result.trajectory, current_accel)
    if sm.status in (SmoothingStatus.OK, SmoothingStatus.LIMITED):
        return sm.trajectory, (), True
    return result.trajectory, (f"smoothing:{sm.status.value}",), False


STACK_NAMES = ("idm", "mpc-gt", "full", "learned", "hybrid")


class UnknownStackError(ValueError):
    pass


def perception_threads(threads: int, concurrent_episodes: int = 1) -> int:
    """The torch thread count for `perception.threads`: itself when set (>= 1); for 0 (auto),
    the cores this process may use (its CPU affinity) divided among concurrent_episodes, the
    episodes that run at once on them (evaluate's --workers), at least 1. Why auto: on this
    2-core machine the perception is the step's largest stage, and runs one episode at a
    time on both cores faster (`egoflow bench`, case threads_switch; docs/history.md, stop 39)."""
    if threads < 0 or concurrent_episodes < 1:
        raise ValueError(f"perception threads must be >= 0 and concurrent episodes >= 1, got {threads}, {concurrent_episodes}")
    if threads:
        return threads
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    return max(1, cores // concurrent_episodes)


def _perception(config: StackConfig, *, scene_features: bool):
    """The shipped (or configured) FlowAD checkpoint behind FlowADPerception; scene_features: the
    learned planner's inputs are computed too (only the learned stacks read them)."""
    import torch

    from perception.inference import FlowADPerception
    from perception.model import load_checkpoint

    path = config.perception.checkpoint_path()
    if not path.is_file():
        raise ValueError(f"perception.checkpoint: no such file {path} (train one with egoflow train, or use a shipped one)")
    torch.set_num_threads(perception_threads(config.perception.threads))
    model, _ = load_checkpoint(path, camera=dataclasses.asdict(config.camera), camera_source="the stack's [camera]")
    return FlowADPerception(model, score_threshold=config.perception.detector_score_threshold(), scene_features=scene_features)


def build_full_stack(config: StackConfig, name: str = "full"):
    """Learned perception (shipped checkpoint) + tracker + MPC + smoothing: no ground truth."""
    from pipeline.full_stack import FeedbackConfig, FullStackAgent
    from planner.mpc import MpcPlanner

    perception = _perception(config, scene_features=False)
    smoother = TrajectorySmoother(config.smoother) if config.smoothing else None
    return FullStackAgent(name, perception, MpcPlanner(config.mpc, name=name), config, config.tracker, FeedbackConfig(config.perception.feedback), smoother)


def build_learned_stack(config: StackConfig, name: str = "learned"):
    """Learned perception + tracker (for rescoring) + learned planner + smoothing + controller;
    `hybrid`: the learned planner's trajectory seeds the MPC, which plans on the tracks."""
    from pipeline.full_stack import FeedbackConfig, LearnedStackAgent
    from planner.learned import LearnedPlanner, load_planner

    lc = config.learned
    runtime = {"rescoring": lc.rescoring, "collision_margin_m": lc.collision_margin_m, "collision_penalty": lc.collision_penalty}
    head, _ = load_planner(lc.checkpoint_path(), runtime, perception_checkpoint=config.perception.checkpoint_path())
    perception = _perception(config, scene_features=True)
    smoother = TrajectorySmoother(config.smoother) if config.smoothing else None
    planner = LearnedPlanner(head, name=name)
    if name == "hybrid":
        from planner.hybrid import HybridPlanner
        from planner.mpc import MpcPlanner

        planner = HybridPlanner(planner, MpcPlanner(config.mpc, name=name), name=name)
    # The hybrid's plans are the MPC's (config.steering decides); learned's steering is fixed
    # (FIXED_STEERING, by the agent's name).
    return LearnedStackAgent(name, perception, planner, config, config.tracker, FeedbackConfig(config.perception.feedback), smoother)


def full_stack_available(config: StackConfig) -> bool:
    return config.perception.checkpoint_path().is_file()


def validate_stack_name(name: str) -> None:
    if name not in STACK_NAMES:
        raise UnknownStackError(f"unknown stack '{name}' (known: {', '.join(STACK_NAMES)})")


def build_stack(name: str, config: StackConfig):
    """The Agent for a stack name."""
    if name == "idm":
        return PlannerAgent("idm", IdmPlanner(config.idm), config, privileged=True)
    if name == "mpc-gt":
        from planner.mpc import MpcPlanner

        smoother = TrajectorySmoother(config.smoother) if config.smoothing else None
        return PlannerAgent("mpc-gt", MpcPlanner(config.mpc, name="mpc-gt"), config, privileged=True, smoother=smoother)
    if name == "full":
        return build_full_stack(config)
    if name in ("learned", "hybrid"):
        return build_learned_stack(config, name)
    raise UnknownStackError(f"unknown stack '{name}' (known: {', '.join(STACK_NAMES)})")
