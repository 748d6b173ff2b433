"""The closed-loop runner: one protocol for anything it drives, one function per episode.

Each frame (10 Hz): read ground truth -> active command -> (sensors) -> agent.act -> safety
clamp (speed never negative) -> env.step -> record. The executed poses (not the plans) form the
ego history every agent sees next frame.
"""

from __future__ import annotations

import time
from collections import deque
from dataclasses import dataclass, replace
from typing import Callable, Protocol, runtime_checkable

import numpy as np

from sims.roads import RoadMap, vehicle_state_from
from sims.scenarios import FREQUENCY_HZ, ScenarioEpisode, ScenarioSpec
from sims.types import AgentOutput, Command, Control, EgoPose, Observation, PlannedPath, VehicleState, WorldState

ACCEL_LIMIT_MPS2 = 5.0  # highway-env ContinuousAction range
STEER_LIMIT_RAD = float(np.pi / 4)
EGO_HISTORY_LEN = 8
OFFROAD_END_S = 3.0  # end an episode after this long continuously off the road


@dataclass(frozen=True)
class EpisodeInfo:
    """Handed to an agent at reset: scenario name, seed, frame period [s], the map."""

    scenario: str
    seed: int
    dt_s: float
    road: RoadMap


@runtime_checkable
class Agent(Protocol):
    """Anything the runner drives. `privileged` agents receive ground-truth other vehicles;
    `needs_sensors` agents receive the camera frame."""

    name: str
    privileged: bool
    needs_sensors: bool

    def reset(self, info: EpisodeInfo) -> None: ...

    def act(self, obs: Observation) -> AgentOutput: ...


@dataclass(frozen=True)
class FrameRecord:
    """One frame: the state the agent saw (ego, others as ground truth for the metrics), what it
    did (control, plan, status), and the outcome of the step (crashed, offroad, progress)."""

    step: int
    time_s: float
    ego: VehicleState
    others: tuple[VehicleState, ...]
    command: Command
    command_issued: bool
    control: Control
    plan: PlannedPath
    status: str
    latency_ms: dict[str, float]
    events: tuple[str, ...]
    crashed: bool
    offroad: bool
    progress_m: float
    route_completion: float
    perceived: tuple[tuple[float, float, float, float, float], ...] = ()


@dataclass(frozen=True)
class EpisodeRecord:
    scenario: str
    seed: int
    stack: str
    dt_s: float
    frames: tuple[FrameRecord, ...]
    end_reason: str  # crash | goal | time_limit | offroad
    route_length_m: float

    @property
    def crashed(self) -> bool:
        return any(f.crashed for f in self.frames)

    @property
    def crash_step(self) -> int | None:
        for f in self.frames:
            if f.crashed:
                return f.step
        return None


FrameHook = Callable[[WorldState, Observation, AgentOutput], None]
SensorFn = Callable[[WorldState, RoadMap], object]


class _VehicleIds:
    """Stable small integer ids for the simulator's vehicle objects, in order of appearance."""

    def __init__(self, ego) -> None:
        self._ids = {id(ego): 0}
        self._objects = [ego]  # keep references so id() values are never reused

    def __call__(self, vehicle) -> int:
        key = id(vehicle)
        if key not in self._ids:
            self._ids[key] = len(self._ids)
            self._objects.append(vehicle)
        return self._ids[key]


def _safe_output(obs: Observation, out: AgentOutput | None, reason: str) -> AgentOutput:
    """Replace an unusable agent answer by braking in place, and say why."""
    ego = obs.ego
    t = obs.dt_s * np.arange(31)
    v = np.maximum(ego.speed - 4.0 * t, 0.0)
    dist = np.concatenate([[0.0], np.cumsum(0.5 * (v[1:] + v[:-1]) * obs.dt_s)])
    plan = PlannedPath(t, ego.x + dist * np.cos(ego.heading), ego.y + dist * np.sin(ego.heading), np.full(t.size, ego.heading), v)
    latency = dict(out.latency_ms) if out is not None else {}
    events = (tuple(out.events) if out is not None else ()) + (reason,)
    return AgentOutput(Control(-4.0 if ego.speed > 0 else 0.0, 0.0), plan, "runner_brake", latency, events)


def run_episode(
    spec: ScenarioSpec,
    agent: Agent,
    seed: int,
    sensor_fn: SensorFn | None = None,
    hooks: tuple[FrameHook, ...] = (),
    max_steps: int | None = None,
    stack_name: str | None = None,
) -> EpisodeRecord:
    """Run one seeded episode of `spec` with `agent` and return its record."""
    episode = ScenarioEpisode(spec, seed)
    try:
        return _run(episode, agent, sensor_fn, hooks, max_steps, stack_name or agent.name)
    finally:
        episode.close()


def _run(episode: ScenarioEpisode, agent: Agent, sensor_fn, hooks, max_steps, stack_name) -> EpisodeRecord:
    spec = episode.spec
    dt = 1.0 / FREQUENCY_HZ
    steps = int(round(spec.duration_s * FREQUENCY_HZ))
    if max_steps is not None:
        steps = min(steps, max_steps)
    env = episode.env
    road_model = env.unwrapped.road
    ego_vehicle = episode.ego_vehicle
    ids = _VehicleIds(ego_vehicle)
    agent.reset(EpisodeInfo(spec.name, episode.seed, dt, episode.road))
    history: deque[EgoPose] = deque(maxlen=EGO_HISTORY_LEN)
    frames: list[FrameRecord] = []
    end_reason = "time_limit"
    offroad_frames = 0
    for step in range(steps):
        time_s = step * dt
        ego = vehicle_state_from(ego_vehicle, 0)
        others = tuple(vehicle_state_from(v, ids(v)) for v in road_model.vehicles if v is not ego_vehicle)
        statics = tuple(vehicle_state_from(o, ids(o)) for o in road_model.objects)
        command, issued = episode.command_for(step, ego)
        history.append(EgoPose(time_s, ego.x, ego.y, ego.heading, ego.speed))
        world = WorldState(step, time_s, ego, others, statics, command)
        sensors = None
        sensor_ms = 0.0
        if agent.needs_sensors and sensor_fn is None:
            raise ValueError(f"agent '{agent.name}' needs camera frames but the runner has no sensor function")
        if sensor_fn is not None:  # rendered for the agent, or for a recording hook
            t0 = time.perf_counter()
            sensors = sensor_fn(world, episode.road)
            sensor_ms = 1e3 * (time.perf_counter() - t0)
        obs = Observation(
            step=step,
            time_s=time_s,
            dt_s=dt,
            ego=ego,
            ego_history=tuple(history),
            command=command,
            road=episode.road,
            others=others if agent.privileged else None,
            static_objects=statics if agent.privileged else None,
            sensors=sensors if agent.needs_sensors else None,
        )
        t0 = time.perf_counter()
        try:
            out = agent.act(obs)
        except Exception as exc:  # an agent bug must not lose the episode record
            out = _safe_output(obs, None, f"agent_exception:{type(exc).__name__}:{exc}")
        total_ms = 1e3 * (time.perf_counter() - t0)
        control = out.control
        if not (np.isfinite(control.acceleration) and np.isfinite(control.steering)):
            out = _safe_output(obs, out, "non_finite_control")
            control = out.control
        if hooks:
            # Recording hooks see the camera frame even when the agent does not use it.
            hook_obs = replace(obs, sensors=sensors) if obs.sensors is None and sensors is not None else obs
            for hook in hooks:
                hook(world, hook_obs, out)
        # Safety clamp: the simulator would reverse the car under full braking (MIN_SPEED -40).
        accel = float(np.clip(control.acceleration, -ACCEL_LIMIT_MPS2, ACCEL_LIMIT_MPS2))
        accel = max(accel, -ego.speed / dt)
        steer = float(np.clip(control.steering, -STEER_LIMIT_RAD, STEER_LIMIT_RAD))
        t_sim = time.perf_counter()
        env.step(np.array([accel / ACCEL_LIMIT_MPS2, steer / STEER_LIMIT_RAD], dtype=np.float32))
        sim_ms = 1e3 * (time.perf_counter() - t_sim)
        if ego_vehicle.speed < 0.0:  # Euler overshoot guard
            ego_vehicle.speed = 0.0
        after = vehicle_state_from(ego_vehicle, 0)
        crashed = bool(ego_vehicle.crashed)
        offroad = not episode.road.is_on_road(after.position)
        progress, completion = episode.route_progress(after)
        latency = dict(out.latency_ms)
        latency["total"] = total_ms
        latency["sim"] = sim_ms  # the simulator's own cost, not the stack's
        if sensor_ms:
            latency["sensor"] = sensor_ms
        frames.append(
            FrameRecord(
                step=step,
                time_s=time_s,
                ego=ego,
                others=others + statics,
                command=command,
                command_issued=issued,
                control=Control(accel, steer),
                plan=out.plan,
                status=out.status,
                latency_ms=latency,
                events=tuple(out.events),
                crashed=crashed,
                offroad=offroad,
                progress_m=progress,
                route_completion=completion,
                perceived=tuple(out.perceived),
            )
        )
        offroad_frames = offroad_frames + 1 if offroad else 0
        if crashed:
            end_reason = "crash"
            break
        if episode.goal_reached(after):
            end_reason = "goal"
            break
        if offroad_frames * dt >= OFFROAD_END_S:
            end_reason = "offroad"
            break
    return EpisodeRecord(spec.name, episode.seed, stack_name, dt, tuple(frames), end_reason, episode.route_length_m)
