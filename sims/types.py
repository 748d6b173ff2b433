"""Plain data types the harness passes around: vehicle and world states, commands, controls.

All positions are in highway-env's world frame: x forward along the road, y grows to the
*right* of a car driving along +x (screen-style frame, see notes/highway-env.md). Headings are
in radians, counter-clockwise in that frame's math sense, which means positive heading turns
toward +y, i.e. to the right.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass, field

import numpy as np

LaneIndex = tuple[str, str, int]


@dataclass(frozen=True)
class VehicleState:
    """One vehicle at one instant.

    x, y [m] centre (highway-env's position, which is the centre of gravity at mid-length);
    heading [rad]; speed [m/s] along the heading; vx, vy [m/s] world-frame velocity;
    length, width [m]; lane_index the closest lane or None when off every lane.
    """

    vehicle_id: int
    x: float
    y: float
    heading: float
    speed: float
    vx: float
    vy: float
    length: float
    width: float
    lane_index: LaneIndex | None
    on_road: bool
    crashed: bool

    @property
    def position(self) -> np.ndarray:
        return np.array([self.x, self.y])

    def corners(self) -> np.ndarray:
        """Box corners, shape (4, 2) [m], counter-clockwise from front-left in the world frame."""
        c, s = np.cos(self.heading), np.sin(self.heading)
        half_l, half_w = self.length / 2, self.width / 2
        local = np.array([[half_l, -half_w], [half_l, half_w], [-half_l, half_w], [-half_l, -half_w]])
        rot = np.array([[c, -s], [s, c]])
        return local @ rot.T + np.array([self.x, self.y])


class CommandKind(str, enum.Enum):
    """The high-level driving command an agent is asked to follow."""

    KEEP_LANE = "keep_lane"
    CHANGE_LEFT = "change_left"
    CHANGE_RIGHT = "change_right"
    TURN_LEFT = "turn_left"
    TURN_RIGHT = "turn_right"
    GO_STRAIGHT = "go_straight"
    TAKE_EXIT = "take_exit"

    @property
    def side(self) -> int:
        """Lateral side the command asks for: -1 left (-y), +1 right (+y), 0 none.

        A take-exit command leads right in every scenario here (exits are on the +y side).
        """
        return _COMMAND_SIDE[self]


_COMMAND_SIDE = {
    CommandKind.KEEP_LANE: 0,
    CommandKind.GO_STRAIGHT: 0,
    CommandKind.CHANGE_LEFT: -1,
    CommandKind.TURN_LEFT: -1,
    CommandKind.CHANGE_RIGHT: 1,
    CommandKind.TURN_RIGHT: 1,
    CommandKind.TAKE_EXIT: 1,
}


@dataclass(frozen=True)
class Command:
    """An issued command.

    kind: what is asked; issued_step: the frame it became active;
    route: the lane sequence that realises it, resolved when it was issued (the first entry is
    the lane to drive in or change into, later entries the lanes that follow it). An agent follows
    the route; the metrics only look at `kind` and `issued_step`.
    """

    kind: CommandKind
    issued_step: int
    route: tuple[LaneIndex, ...]


@dataclass(frozen=True)
class Control:
    """What the simulator applies for one frame: acceleration [m/s^2], front-wheel steering [rad]."""

    acceleration: float
    steering: float


@dataclass(frozen=True)
class PlannedPath:
    """An agent's planned ego motion in the world frame, sampled every dt_s from now.

    t_s, x, y, heading, speed: shape (M,), t_s[0] == 0 is the current state. At least 3 s long.
    """

    t_s: np.ndarray
    x: np.ndarray
    y: np.ndarray
    heading: np.ndarray
    speed: np.ndarray

    def __post_init__(self) -> None:
        arrays = [np.asarray(a, dtype=float) for a in (self.t_s, self.x, self.y, self.heading, self.speed)]
        shapes = {a.shape for a in arrays}
        if len(shapes) != 1 or arrays[0].ndim != 1 or arrays[0].size < 2:
            raise ValueError(f"PlannedPath arrays must share one shape (M,), M >= 2; got {sorted(shapes)}")
        for name, a in zip(("t_s", "x", "y", "heading", "speed"), arrays):
            object.__setattr__(self, name, a)

    @property
    def horizon_s(self) -> float:
        return float(self.t_s[-1])

    def position_at(self, t_s: float) -> np.ndarray:
        """Linearly interpolated position [m] at time t_s, shape (2,); clamps at the ends."""
        return np.array([np.interp(t_s, self.t_s, self.x), np.interp(t_s, self.t_s, self.y)])


@dataclass(frozen=True)
class WorldState:
    """Ground truth at one frame (never handed to a non-privileged agent).

    others: every vehicle but the ego; static_objects: fixed obstacles as boxes (speed 0).
    """

    step: int
    time_s: float
    ego: VehicleState
    others: tuple[VehicleState, ...]
    static_objects: tuple[VehicleState, ...]
    command: Command


@dataclass(frozen=True)
class EgoPose:
    """An executed ego pose: time [s], x, y [m], heading [rad], speed [m/s]."""

    time_s: float
    x: float
    y: float
    heading: float
    speed: float


@dataclass(frozen=True)
class Observation:
    """What the runner hands an agent each frame.

    ego: the ego's own state (odometry, always available); ego_history: executed poses, oldest
    first, the current one last; command: the active command; road: the map (lane geometry);
    others: ground-truth vehicles, only for agents that declare themselves privileged, else None;
    sensors: the camera frame for agents that ask for one, else None.
    """

    step: int
    time_s: float
    dt_s: float
    ego: VehicleState
    ego_history: tuple[EgoPose, ...]
    command: Command
    road: object  # sims.roads.RoadMap; typed loosely to keep this module import-light
    others: tuple[VehicleState, ...] | None = None
    static_objects: tuple[VehicleState, ...] | None = None
    sensors: object | None = None


@dataclass(frozen=True)
class AgentOutput:
    """An agent's answer for one frame.

    status: a short typed word of what happened ("ok", or the fallback used, e.g.
    "fallback_shifted", "fallback_brake"); latency_ms: per stage (keys among perception,
    tracker, planner, smoothing); events: faults worth recording (e.g. "nan_detection_dropped").
    """

    control: Control
    plan: PlannedPath
    status: str = "ok"
    latency_ms: dict[str, float] = field(default_factory=dict)
    events: tuple[str, ...] = ()
    perceived: tuple[tuple[float, float, float, float, float], ...] = ()  # boxes the planner saw: (x, y, heading, length, width), world
