"""The scenario suite: highway-env environments set up for a continuous-control ego at 10 Hz,
each with a seeded command schedule and a route whose completion the metrics measure.

Fixes kept inside the project (never by patching site-packages):
- merge and roundabout compute `action in [0, 2]` in their rewards, which raises for a continuous
  action: the harness subclasses drop rewards altogether (the harness does not use them).
- intersection rewrites IDMVehicle class attributes for the whole process: every reset here
  first restores the pristine values, so no scenario sees another's NPC behaviour.
- the Kinematics observation costs ~20% of a step and TimeToCollision fails with a continuous
  ego: the harness reads ground truth directly and uses a null observation.
"""

from __future__ import annotations

import zlib
from dataclasses import dataclass, field

import numpy as np
from gymnasium import spaces

import highway_env  # noqa: F401  (registers environments, needed by observation/action factories)
from highway_env.envs.exit_env import ExitEnv
from highway_env.envs.highway_env import HighwayEnv
from highway_env.envs.intersection_env import IntersectionEnv
from highway_env.envs.merge_env import MergeEnv
from highway_env.envs.roundabout_env import RoundaboutEnv
from highway_env.vehicle.behavior import IDMVehicle

from sims.roads import RoadMap, SampledLane
from sims.types import Command, CommandKind, LaneIndex, VehicleState

FREQUENCY_HZ = 10

_IDM_CLASS_ATTRS = ("DISTANCE_WANTED", "COMFORT_ACC_MAX", "COMFORT_ACC_MIN", "TIME_WANTED", "DELTA", "ACC_MAX")
_PRISTINE_IDM = {name: getattr(IDMVehicle, name) for name in _IDM_CLASS_ATTRS}


def restore_idm_class_attributes() -> None:
    """Undo any process-wide IDMVehicle class-attribute change (intersection makes some)."""
    for name, value in _PRISTINE_IDM.items():
        setattr(IDMVehicle, name, value)


class UnknownScenarioError(ValueError):
    pass


class _NullObservation:
    """The harness reads ground truth directly; the env's observation is an empty array."""

    def __init__(self, env) -> None:
        self.env = env

    def space(self) -> spaces.Space:
        return spaces.Box(0.0, 0.0, shape=(0,), dtype=np.float32)

    def observe(self) -> np.ndarray:
        return np.zeros(0, dtype=np.float32)


class _HarnessMixin:
    """Null observation and no rewards: the harness computes its own metrics."""

    def define_spaces(self) -> None:
        super().define_spaces()
        self.observation_type = _NullObservation(self)
        self.observation_space = self.observation_type.space()

    def _reward(self, action) -> float:
        return 0.0

    def _rewards(self, action) -> dict[str, float]:
        return {}

    def _info(self, obs, action=None) -> dict:
        return {"crashed": bool(self.vehicle.crashed), "speed": float(self.vehicle.speed)}


class HarnessHighwayEnv(_HarnessMixin, HighwayEnv):
    pass


class HarnessMergeEnv(_HarnessMixin, MergeEnv):
    pass


class HarnessRoundaboutEnv(_HarnessMixin, RoundaboutEnv):
    pass


class HarnessIntersectionEnv(_HarnessMixin, IntersectionEnv):
    def _info(self, obs, action=None) -> dict:
        return _HarnessMixin._info(self, obs, action)

    def step(self, action):
        # IntersectionEnv.step expects multi-agent infos; the harness has one agent.
        return super(IntersectionEnv, self).step(action)


class HarnessExitEnv(_HarnessMixin, ExitEnv):
    pass


def _base_config(duration_s: float) -> dict:
    return {
        "observation": {"type": "Kinematics"},  # replaced by the null observation
        "action": {
            "type": "ContinuousAction",
            "acceleration_range": [-5.0, 5.0],
            "steering_range": [-np.pi / 4, np.pi / 4],
            "speed_range": [0.0, 40.0],
            "longitudinal": True,
            "lateral": True,
            "clip": True,
        },
        "simulation_frequency": FREQUENCY_HZ,
        "policy_frequency": FREQUENCY_HZ,
        "duration": duration_s + 5.0,  # the harness ends episodes itself
        "offroad_terminal": False,
        "render_agent": False,
    }


# ---- command schedules -------------------------------------------------------------------------


@dataclass
class CommandState:
    """Explicit schedule state of one episode: the active command and what is still to come."""

    active: Command
    pending_steps: list[int] = field(default_factory=list)
    fired: bool = False


class CommandSchedule:
    """Base: decides when commands change. `start` gives the first command, `update` a new one or None."""

    def start(self, road: RoadMap, ego: VehicleState, rng: np.random.Generator) -> CommandState:
        lane = ego.lane_index
        return CommandState(active=Command(CommandKind.KEEP_LANE, 0, (lane,)))

    def update(self, state: CommandState, step: int, road: RoadMap, ego: VehicleState, rng: np.random.Generator) -> Command | None:
        return None


@dataclass(frozen=True)
class LaneChangeSchedule(CommandSchedule):
    """Keep lane, then lane changes at seeded times toward lanes that exist.
    first_s / every_s: [min, max) of the first issue time and of the gap between changes [s]."""

    first_s: tuple[float, float] = (3.0, 5.0)
    every_s: tuple[float, float] = (7.0, 10.0)
    duration_s: float = 30.0
    only_side: int = 0  # 0: either side; -1 / +1: always left / right

    def start(self, road, ego, rng):
        state = super().start(road, ego, rng)
        t = rng.uniform(*self.first_s)
        while t < self.duration_s - 3.0:
            state.pending_steps.append(int(round(t * FREQUENCY_HZ)))
            t += rng.uniform(*self.every_s)
        return state

    def update(self, state, step, road, ego, rng):
        if not state.pending_steps or step < state.pending_steps[0]:
            return None
        state.pending_steps.pop(0)
        lane = ego.lane_index
        if lane is None:
            return None
        sides = [s for s in (-1, 1) if road.side_lane(lane, s) is not None and self.only_side in (0, s)]
        if not sides:
            return None
        side = sides[int(rng.integers(len(sides)))]
        kind = CommandKind.CHANGE_LEFT if side < 0 else CommandKind.CHANGE_RIGHT
        return Command(kind, step, (road.side_lane(lane, side),))


@dataclass(frozen=True)
class TurnSchedule(CommandSchedule):
    """Keep lane on the approach; the turn command comes when the junction is near enough that
    a correct 3 s plan shows it (distance to the approach lane's end < max(min_m, lead_s * speed)),
    as nuScenes-style commands derived from the near future do. GO_STRAIGHT is issued at once."""

    kind: CommandKind = CommandKind.TURN_LEFT
    destination: str = "o1"
    lead_s: float = 3.0
    min_m: float = 12.0

    def start(self, road, ego, rng):
        lane = ego.lane_index
        route = road.route_between(lane, self.destination)
        if self.kind == CommandKind.GO_STRAIGHT:
            return CommandState(active=Command(CommandKind.GO_STRAIGHT, 0, route))
        return CommandState(active=Command(CommandKind.KEEP_LANE, 0, route[:1]))

    def update(self, state, step, road, ego, rng):
        if state.fired or self.kind == CommandKind.GO_STRAIGHT:
            return None
        approach = state.active.route[0]
        lane = road.lane(approach)
        s, _ = lane.local_coordinates(ego.position)
        remaining = lane.length - s
        if remaining < max(self.min_m, self.lead_s * ego.speed) or ego.lane_index != approach:
            state.fired = True
            return Command(self.kind, step, road.route_between(approach, self.destination))
        return None


@dataclass(frozen=True)
class ExitSchedule(CommandSchedule):
    """Keep lane, then take the exit at a seeded time in [min, max) s."""

    issue_s: tuple[float, float] = (1.0, 3.0)
    exit_route: tuple[LaneIndex, ...] = ()

    def start(self, road, ego, rng):
        state = super().start(road, ego, rng)
        state.pending_steps.append(int(round(rng.uniform(*self.issue_s) * FREQUENCY_HZ)))
        return state

    def update(self, state, step, road, ego, rng):
        if not state.pending_steps or step < state.pending_steps[0]:
            return None
        state.pending_steps.pop(0)
        return Command(CommandKind.TAKE_EXIT, step, self.exit_route)


@dataclass(frozen=True)
class RouteSchedule(CommandSchedule):
    """One command from the start with a fixed destination (roundabout exits)."""

    kind: CommandKind = CommandKind.GO_STRAIGHT
    destination: str = "nxs"

    def start(self, road, ego, rng):
        return CommandState(active=Command(self.kind, 0, road.route_between(ego.lane_index, self.destination)))


# ---- scenario specs ----------------------------------------------------------------------------


@dataclass(frozen=True)
class Goal:
    """Where the route ends. Either a distance along the initial lane (`distance_m`) or a lane
    sequence to a destination node; `goal_lane_prefix` and `goal_s_m` say when it is reached."""

    distance_m: float | None = None
    destination: str | None = None
    route: tuple[LaneIndex, ...] = ()
    goal_lane: tuple[str, str] | None = None
    goal_s_m: float = 10.0


@dataclass(frozen=True)
class ScenarioSpec:
    name: str
    description: str
    env_class: type
    env_config: dict
    duration_s: float
    schedule: CommandSchedule
    goal: Goal


def _highway(name: str, vehicles: int, density: float, description: str) -> ScenarioSpec:
    duration = 30.0
    cfg = _base_config(duration)
    cfg.update({"lanes_count": 4, "vehicles_count": vehicles, "vehicles_density": density, "ego_spacing": 2})
    return ScenarioSpec(name, description, HarnessHighwayEnv, cfg, duration, LaneChangeSchedule(duration_s=duration), Goal(distance_m=duration * 20.0))


def _intersection(name: str, kind: CommandKind, destination: str) -> ScenarioSpec:
    duration = 15.0
    cfg = _base_config(duration)
    cfg.update({"destination": destination, "initial_vehicle_count": 8, "spawn_probability": 0.4})
    return ScenarioSpec(
        name,
        f"4-way intersection, ego enters from the south and must {kind.value.replace('_', ' ')} (to {destination})",
        HarnessIntersectionEnv,
        cfg,
        duration,
        TurnSchedule(kind=kind, destination=destination),
        Goal(destination=destination, goal_lane=(None, destination), goal_s_m=20.0),
    )


def _build_suite() -> dict[str, ScenarioSpec]:
    suite = {
        "highway": _highway("highway", 25, 1.0, "4-lane highway, ~25 vehicles, seeded lane-change commands"),
        "highway-dense": _highway("highway-dense", 40, 2.0, "4-lane highway, 40 vehicles at double density"),
    }
    merge_cfg = _base_config(20.0)
    suite["merge"] = ScenarioSpec(
        "merge",
        "2-lane highway with an on-ramp merging from the right; a change-left command makes room",
        HarnessMergeEnv,
        merge_cfg,
        20.0,
        LaneChangeSchedule(first_s=(2.0, 4.0), every_s=(100.0, 101.0), duration_s=20.0, only_side=-1),
        Goal(distance_m=330.0),
    )
    ra_cfg = _base_config(20.0)
    ra_cfg.update({"incoming_vehicle_destination": None})
    suite["roundabout"] = ScenarioSpec(
        "roundabout",
        "roundabout, ego enters from the south and leaves by the north exit (straight across)",
        HarnessRoundaboutEnv,
        ra_cfg,
        20.0,
        RouteSchedule(kind=CommandKind.GO_STRAIGHT, destination="nxs"),
        Goal(destination="nxs", goal_lane=("nx", "nxs"), goal_s_m=10.0),
    )
    suite["intersection-left"] = _intersection("intersection-left", CommandKind.TURN_LEFT, "o1")
    suite["intersection-straight"] = _intersection("intersection-straight", CommandKind.GO_STRAIGHT, "o2")
    suite["intersection-right"] = _intersection("intersection-right", CommandKind.TURN_RIGHT, "o3")
    exit_lanes = 3
    exit_cfg = _base_config(25.0)
    exit_cfg.update({"lanes_count": exit_lanes, "vehicles_count": 15, "vehicles_density": 1.0, "ego_spacing": 2})
    exit_route = (("1", "2", exit_lanes), ("2", "exit", 0))
    suite["exit"] = ScenarioSpec(
        "exit",
        f"{exit_lanes}-lane highway with an exit on the right at x = 400-500 m; a take-exit command comes early",
        HarnessExitEnv,
        exit_cfg,
        25.0,
        ExitSchedule(exit_route=exit_route),
        Goal(route=exit_route, goal_lane=("2", "exit"), goal_s_m=15.0),
    )
    return suite


SCENARIOS: dict[str, ScenarioSpec] = _build_suite()


def scenario_names() -> list[str]:
    return list(SCENARIOS)


def get_scenario(name: str) -> ScenarioSpec:
    if name not in SCENARIOS:
        raise UnknownScenarioError(f"unknown scenario '{name}' (known: {', '.join(SCENARIOS)})")
    return SCENARIOS[name]


def scenario_rng(name: str, seed: int) -> np.random.Generator:
    """The command schedule's RNG: a stable function of (scenario, seed), independent of the env's."""
    return np.random.default_rng([zlib.crc32(name.encode()), int(seed)])


class ScenarioEpisode:
    """One episode of a scenario: owns the env, the map, the command schedule and the route.

    `reset()` then, each frame, `command_for(step, ego)`; `route_progress(ego)` in metres and
    as a fraction; `goal_reached(ego)`.
    """

    def __init__(self, spec: ScenarioSpec, seed: int) -> None:
        self.spec = spec
        self.seed = int(seed)
        restore_idm_class_attributes()
        self.env = spec.env_class(config=dict(spec.env_config))
        self.env.reset(seed=self.seed)
        self.road = RoadMap(self.env.road.network)
        self.rng = scenario_rng(spec.name, self.seed)
        ego = self.ego_vehicle
        from sims.roads import vehicle_state_from

        ego_state = vehicle_state_from(ego, 0)
        self.command_state = spec.schedule.start(self.road, ego_state, self.rng)
        self.route = self._route(ego_state)
        self.route_length_m = float(self.route.s[-1])

    @property
    def ego_vehicle(self):
        return self.env.unwrapped.vehicle

    def _route(self, ego: VehicleState) -> SampledLane:
        goal = self.spec.goal
        if goal.distance_m is not None:
            return self.road.sample_path(ego.lane_index, (), ego.position, behind_m=0.0, ahead_m=goal.distance_m, step_m=2.0)
        if goal.destination is not None:
            lanes = self.road.route_between(ego.lane_index, goal.destination)
        else:
            lanes = (ego.lane_index,) + tuple(goal.route)
        total = sum(self.road.lane(lane).length for lane in lanes[1:])
        first = self.road.lane(lanes[0])
        s0, _ = first.local_coordinates(ego.position)
        total += first.length - s0
        # The route ends goal_s_m into the goal lane.
        last = self.road.lane(lanes[-1])
        total -= max(last.length - goal.goal_s_m, 0.0)
        return self.road.sample_path(lanes[0], lanes[1:], ego.position, behind_m=0.0, ahead_m=max(total, 2.0), step_m=1.0)

    def command_for(self, step: int, ego: VehicleState) -> tuple[Command, bool]:
        """The active command at `step` and whether it was issued at this step."""
        new = self.spec.schedule.update(self.command_state, step, self.road, ego, self.rng)
        if new is not None:
            self.command_state.active = new
            return new, True
        return self.command_state.active, step == 0

    def route_progress(self, ego: VehicleState) -> tuple[float, float]:
        """(progress along the route [m], route completion in [0, 1])."""
        pts = self.route.points
        d = np.linalg.norm(pts - ego.position[None, :], axis=1)
        i = int(np.argmin(d))
        progress = float(self.route.s[i])
        return progress, float(np.clip(progress / max(self.route_length_m, 1e-6), 0.0, 1.0))

    def goal_reached(self, ego: VehicleState) -> bool:
        goal = self.spec.goal
        if goal.goal_lane is None:
            return self.route_progress(ego)[1] >= 0.999
        lane = ego.lane_index
        if lane is None:
            return False
        a, b = goal.goal_lane
        if (a is not None and lane[0] != a) or lane[1] != b:
            return False
        s, _ = self.road.lane(lane).local_coordinates(ego.position)
        return s >= goal.goal_s_m

    def close(self) -> None:
        self.env.close()
        restore_idm_class_attributes()
