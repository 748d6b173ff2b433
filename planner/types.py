"""The planner's own types: what every planner takes and returns.

The planner package depends on no other egoflow package; the pipeline converts simulator or
tracker data into these types. Frame: highway-env's world frame (x forward along the road,
+y to the right of a car heading along +x, positive heading turns right). Units in names or
docstrings.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass, field
from typing import Any, Protocol, runtime_checkable

import numpy as np


def _as_array(value, shape_tail: tuple[int, ...], name: str) -> np.ndarray:
    arr = np.asarray(value, dtype=float)
    if arr.ndim != 1 + len(shape_tail) or arr.shape[1:] != shape_tail:
        raise ValueError(f"{name} must have shape (M, {', '.join(map(str, shape_tail))}); got {arr.shape}")
    return arr


@dataclass(frozen=True)
class EgoState:
    """The ego vehicle now: x, y [m] centre; heading [rad]; speed [m/s];
    acceleration [m/s^2] and steering [rad] last applied; length, width [m]."""

    x: float
    y: float
    heading: float
    speed: float
    acceleration: float = 0.0
    steering: float = 0.0
    length: float = 5.0
    width: float = 2.0

    def as_array(self) -> np.ndarray:
        """(x, y, heading, speed), shape (4,)."""
        return np.array([self.x, self.y, self.heading, self.speed], dtype=float)

    def is_finite(self) -> bool:
        return bool(np.all(np.isfinite([self.x, self.y, self.heading, self.speed, self.acceleration, self.steering])))


# Forecast modes at least this likely (and every obstacle's first) are the ones the MPC checks
# for crossing conflicts and planned collisions (planner.mpc); a stack that adds a mode for
# those checks to see must give it at least this.
YIELD_MIN_MODE_PROBABILITY = 0.25


@dataclass(frozen=True)
class Forecast:
    """One predicted future of an obstacle: positions (M, 2) [m] at t = dt_s * (1..M), headings (M,)
    [rad], probability in [0, 1] (the modes of one obstacle sum to about 1)."""

    positions: np.ndarray
    headings: np.ndarray
    probability: float
    dt_s: float = 0.1

    def __post_init__(self) -> None:
        object.__setattr__(self, "positions", _as_array(self.positions, (2,), "Forecast.positions"))
        headings = np.asarray(self.headings, dtype=float)
        if headings.shape != (self.positions.shape[0],):
            raise ValueError(f"Forecast.headings must have shape ({self.positions.shape[0]},); got {headings.shape}")
        object.__setattr__(self, "headings", headings)

    def position_at(self, t_s: float, start_xy: np.ndarray) -> np.ndarray:
        """Position [m] at time t_s >= 0, starting from start_xy at t = 0 (linear in between)."""
        times = self.dt_s * np.arange(0, self.positions.shape[0] + 1)
        pts = np.vstack([start_xy[None, :], self.positions])
        return np.array([np.interp(t_s, times, pts[:, 0]), np.interp(t_s, times, pts[:, 1])])


@dataclass(frozen=True)
class Obstacle:
    """Another road user: box centre x, y [m], heading [rad], length, width [m], velocity
    vx, vy [m/s] in the world frame, and one or more forecasts (most likely first)."""

    obstacle_id: int
    x: float
    y: float
    heading: float
    length: float
    width: float
    vx: float
    vy: float
    forecasts: tuple[Forecast, ...]

    @property
    def speed(self) -> float:
        return float(np.hypot(self.vx, self.vy))

    def is_finite(self) -> bool:
        return bool(np.all(np.isfinite([self.x, self.y, self.heading, self.length, self.width, self.vx, self.vy])))


@dataclass(frozen=True)
class LanePath:
    """A lane centreline sampled along arc length.

    points (M, 2) [m]; headings (M,) [rad]; s (M,) [m] arc length, increasing;
    left_edge_m / right_edge_m (M,): distance from the centreline to the drivable road edge on
    the left (-y side of the lane direction) and on the right; width_m (M,) lane width;
    speed_limit_mps (M,).
    """

    points: np.ndarray
    headings: np.ndarray
    s: np.ndarray
    left_edge_m: np.ndarray
    right_edge_m: np.ndarray
    width_m: np.ndarray
    speed_limit_mps: np.ndarray

    def __post_init__(self) -> None:
        object.__setattr__(self, "points", _as_array(self.points, (2,), "LanePath.points"))
        m = self.points.shape[0]
        if m < 2:
            raise ValueError("LanePath needs at least 2 points")
        for name in ("headings", "s", "left_edge_m", "right_edge_m", "width_m", "speed_limit_mps"):
            arr = np.asarray(getattr(self, name), dtype=float)
            if arr.shape != (m,):
                raise ValueError(f"LanePath.{name} must have shape ({m},); got {arr.shape}")
            object.__setattr__(self, name, arr)

    def project(self, xy: np.ndarray) -> tuple[float, float, int]:
        """Arc length s [m], signed lateral offset [m] (+ = right of the lane direction) and
        the index of the segment start, for a point xy (2,)."""
        p0, p1 = self.points[:-1], self.points[1:]
        seg = p1 - p0
        seg_len2 = np.maximum(np.einsum("ij,ij->i", seg, seg), 1e-12)
        u = np.clip(np.einsum("ij,ij->i", np.asarray(xy)[None, :] - p0, seg) / seg_len2, 0.0, 1.0)
        foot = p0 + u[:, None] * seg
        d2 = np.einsum("ij,ij->i", foot - xy, foot - xy)
        i = int(np.argmin(d2))
        tangent = seg[i] / np.sqrt(seg_len2[i])
        normal_right = np.array([-tangent[1], tangent[0]])  # +y side for a lane heading along +x
        lateral = float(np.dot(np.asarray(xy) - foot[i], normal_right))
        s = float(self.s[i] + u[i] * (self.s[i + 1] - self.s[i]))
        return s, lateral, i

    def project_many(self, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Vectorised `project` for points xy (P, 2): arc lengths (P,), lateral offsets (P,),
        and lane widths (P,) at the projections."""
        xy = np.asarray(xy, dtype=float).reshape(-1, 2)
        p0, seg = self.points[:-1], np.diff(self.points, axis=0)  # (S, 2)
        seg_len2 = np.maximum(np.einsum("ij,ij->i", seg, seg), 1e-12)
        rel = xy[:, None, :] - p0[None, :, :]  # (P, S, 2)
        u = np.clip(np.einsum("psk,sk->ps", rel, seg) / seg_len2, 0.0, 1.0)
        foot = p0[None] + u[..., None] * seg[None]
        d2 = np.sum((foot - xy[:, None, :]) ** 2, axis=-1)
        i = np.argmin(d2, axis=1)
        rows = np.arange(xy.shape[0])
        tangent = seg[i] / np.sqrt(seg_len2[i])[:, None]
        normal_right = np.stack([-tangent[:, 1], tangent[:, 0]], axis=1)
        lateral = np.einsum("pk,pk->p", xy - foot[rows, i], normal_right)
        s = self.s[i] + u[rows, i] * (self.s[i + 1] - self.s[i])
        return s, lateral, self.width_m[i]

    def sample(self, s_query: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Points (Q, 2) and headings (Q,) at arc lengths s_query (Q,), clamped to the path."""
        s_query = np.asarray(s_query, dtype=float)
        x = np.interp(s_query, self.s, self.points[:, 0])
        y = np.interp(s_query, self.s, self.points[:, 1])
        heading = np.interp(s_query, self.s, np.unwrap(self.headings))
        return np.stack([x, y], axis=-1), heading

    def value_at(self, name: str, s_query: np.ndarray) -> np.ndarray:
        return np.interp(np.asarray(s_query, dtype=float), self.s, getattr(self, name))


class CommandKind(str, enum.Enum):
    """Same values as sims.types.CommandKind (kept separate: the planner depends on nothing)."""

    KEEP_LANE = "keep_lane"
    CHANGE_LEFT = "change_left"
    CHANGE_RIGHT = "change_right"
    TURN_LEFT = "turn_left"
    TURN_RIGHT = "turn_right"
    GO_STRAIGHT = "go_straight"
    TAKE_EXIT = "take_exit"


@dataclass(frozen=True)
class PlanningInput:
    """Everything a planner sees for one decision.

    reference: the lane the active command leads into now (for a lane change: the target lane);
    current_lane: the lane the ego is in; left_lane / right_lane: its neighbours or None;
    command_feasible: False when the command asks for a lane that does not exist (the
    reference then stays the current lane).
    """

    time_s: float
    ego: EgoState
    obstacles: tuple[Obstacle, ...]
    reference: LanePath
    current_lane: LanePath
    command: CommandKind
    left_lane: LanePath | None = None
    right_lane: LanePath | None = None
    command_feasible: bool = True
    dt_s: float = 0.1
    # Scene features for learned planners (planner.learned.SCENE_KEYS: the perception model's
    # region/flow/agent tokens and the executed ego poses), opaque to every other planner.
    # The planner package never imports the perception: the stack hands them over.
    features: Any = None


@dataclass(frozen=True)
class Trajectory:
    """Planned ego motion from now: t_s, x, y, heading, speed, acceleration, steering, all (M,),
    at dt_s spacing with t_s[0] = 0 (the current state)."""

    t_s: np.ndarray
    x: np.ndarray
    y: np.ndarray
    heading: np.ndarray
    speed: np.ndarray
    acceleration: np.ndarray
    steering: np.ndarray

    def __post_init__(self) -> None:
        names = ("t_s", "x", "y", "heading", "speed", "acceleration", "steering")
        arrays = [np.asarray(getattr(self, n), dtype=float) for n in names]
        shapes = {a.shape for a in arrays}
        if len(shapes) != 1 or arrays[0].ndim != 1 or arrays[0].size < 2:
            raise ValueError(f"Trajectory arrays must share one shape (M,), M >= 2; got {sorted(shapes)}")
        for n, a in zip(names, arrays):
            object.__setattr__(self, n, a)

    @property
    def horizon_s(self) -> float:
        return float(self.t_s[-1])

    @property
    def dt_s(self) -> float:
        return float(self.t_s[1] - self.t_s[0])

    def is_finite(self) -> bool:
        return bool(all(np.all(np.isfinite(getattr(self, n))) for n in ("x", "y", "heading", "speed", "acceleration", "steering")))

    def shifted(self, steps: int = 1) -> "Trajectory":
        """The same plan advanced by `steps` samples, padded at the end by holding speed and
        heading (zero acceleration and steering), with time restarting at 0."""
        m = self.t_s.size
        steps = min(max(steps, 0), m - 1)
        idx = np.arange(steps, m)
        pad = m - idx.size
        x, y, h, v = self.x[idx], self.y[idx], self.heading[idx], self.speed[idx]
        if pad:
            dt = self.dt_s
            k = np.arange(1, pad + 1)
            x = np.concatenate([x, x[-1] + v[-1] * np.cos(h[-1]) * dt * k])
            y = np.concatenate([y, y[-1] + v[-1] * np.sin(h[-1]) * dt * k])
            h = np.concatenate([h, np.full(pad, h[-1])])
            v = np.concatenate([v, np.full(pad, v[-1])])
        a = np.concatenate([self.acceleration[idx], np.zeros(pad)])
        d = np.concatenate([self.steering[idx], np.zeros(pad)])
        return Trajectory(self.t_s.copy(), x, y, h, v, a, d)


class PlanStatus(str, enum.Enum):
    """How a plan came about. Anything but OK means a fallback or a rejected input."""

    OK = "ok"
    FALLBACK_SHIFTED = "fallback_shifted"  # solver failed / over budget: previous plan, shifted
    FALLBACK_BRAKE = "fallback_brake"  # no usable previous plan: a braking trajectory
    INVALID_INPUT = "invalid_input"  # e.g. NaN ego state: braking trajectory, input named in stats
    COMMAND_INFEASIBLE = "command_infeasible"  # command asks for a lane that does not exist: lane kept, plan solved


@dataclass(frozen=True)
class PlanStats:
    """Solver statistics: solve_time_ms, iterations, cost per named term, the largest constraint
    violation, the fallback used (None when the solver's own answer was used) and why."""

    solve_time_ms: float = 0.0
    iterations: int = 0
    cost_terms: dict[str, float] = field(default_factory=dict)
    max_violation: float = 0.0
    fallback: str | None = None
    reason: str = ""
    solver: str = ""


@dataclass(frozen=True)
class PlanResult:
    status: PlanStatus
    trajectory: Trajectory
    stats: PlanStats


@runtime_checkable
class Planner(Protocol):
    """Every planner: `reset()` before an episode, then `plan(PlanningInput) -> PlanResult` each
    frame. A planner never raises on bad input: it returns a typed status and a safe trajectory."""

    name: str

    def reset(self) -> None: ...

    def plan(self, planning_input: PlanningInput) -> PlanResult: ...


def braking_trajectory(ego: EgoState, horizon_s: float = 3.0, dt_s: float = 0.1, decel_mps2: float = 4.0) -> Trajectory:
    """A straight braking trajectory from the ego state (the last-resort fallback).

    Uses only finite parts of the state: a NaN position/heading becomes 0 so the result is
    always finite; deceleration stays within the comfort limit (4.05 m/s^2)."""
    n = int(round(horizon_s / dt_s)) + 1
    t = dt_s * np.arange(n)
    x0 = ego.x if np.isfinite(ego.x) else 0.0
    y0 = ego.y if np.isfinite(ego.y) else 0.0
    h0 = ego.heading if np.isfinite(ego.heading) else 0.0
    v0 = max(ego.speed, 0.0) if np.isfinite(ego.speed) else 0.0
    v = np.maximum(v0 - decel_mps2 * t, 0.0)
    dist = np.concatenate([[0.0], np.cumsum(0.5 * (v[1:] + v[:-1]) * dt_s)])
    acc = np.where(v > 0, -decel_mps2, 0.0)
    return Trajectory(t, x0 + dist * np.cos(h0), y0 + dist * np.sin(h0), np.full(n, h0), v, acc, np.zeros(n))


def box_corners(x: float, y: float, heading: float, length: float, width: float) -> np.ndarray:
    """The four corners (4, 2) [m] of a box (centre x, y [m], heading [rad], length, width [m])."""
    c, s = math.cos(heading), math.sin(heading)
    loc = np.array([[length / 2, width / 2], [length / 2, -width / 2], [-length / 2, -width / 2], [-length / 2, width / 2]])
    return loc @ np.array([[c, s], [-s, c]]) + np.array([x, y])


def boxes_overlap(a: tuple[float, float, float, float, float], b: tuple[float, float, float, float, float]) -> bool:
    """Separating-axis test for two boxes (x, y, heading, length, width) [m, rad]; touching counts
    as overlapping. One stage of `oriented_boxes_overlap`."""
    d = np.array([[a[0] - b[0], a[1] - b[1]]])
    return bool(oriented_boxes_overlap(d, np.array([a[2]]), (0.5 * a[3], 0.5 * a[4]), np.array([b[2]]), (0.5 * b[3], 0.5 * b[4]))[0])


def oriented_boxes_overlap(d: np.ndarray, heading_a: np.ndarray, half_a, heading_b: np.ndarray, half_b) -> np.ndarray:
    """Per row, whether box A and box B overlap (separating-axis test on the four edge normals;
    touching counts as overlapping). d (K, 2) [m]: A's centre minus B's; heading_a, heading_b
    (K,) [rad]; half_a, half_b (2,) [m]: each box's half-length and half-width, the same for every
    row. Rows whose centres are farther apart than the two boxes' circumradii are answered without
    the axes (in a planner's horizon, most are). A row with a non-finite number (or any box size
    not finite) counts as overlapping: a collision check must not pass a diverged plan (the
    corner-projection test this replaced answered so; `pipeline.planning_metrics` counts a NaN
    plan as a collision by it)."""
    (la, wa), (lb, wb) = half_a, half_b
    if not all(math.isfinite(v) for v in (la, wa, lb, wb)):
        return np.ones(d.shape[0], dtype=bool)
    finite = np.isfinite(d).all(axis=1) & np.isfinite(heading_a) & np.isfinite(heading_b)
    out = ~finite
    near = np.flatnonzero(finite & (d[:, 0] ** 2 + d[:, 1] ** 2 <= (math.hypot(la, wa) + math.hypot(lb, wb)) ** 2))
    if near.size == 0:
        return out
    dx, dy, ha, hb = d[near, 0], d[near, 1], heading_a[near], heading_b[near]
    ca, sa, cb, sb = np.cos(ha), np.sin(ha), np.cos(hb), np.sin(hb)
    # |cos| and |sin| of the angle between the two headings: how far each box reaches along the
    # other's axes.
    c, s = np.abs(ca * cb + sa * sb), np.abs(sa * cb - ca * sb)
    out[near] = ((np.abs(ca * dx + sa * dy) <= la + lb * c + wb * s)
                 & (np.abs(-sa * dx + ca * dy) <= wa + lb * s + wb * c)
                 & (np.abs(cb * dx + sb * dy) <= lb + la * c + wa * s)
                 & (np.abs(-sb * dx + cb * dy) <= wb + la * s + wa * c))
    return out


def path_headings(path: np.ndarray, start: np.ndarray, initial: float, min_step_m: float = 0.05) -> np.ndarray:
    """Heading [rad] of each point of a path (S, 2) from its displacement since the previous point
    (the first from `start`); steps shorter than min_step_m keep the previous heading (`initial`
    before the first real step): the direction of a near-zero step is noise."""
    steps = np.diff(np.vstack([np.asarray(start, dtype=float)[None], path]), axis=0)
    out = np.empty(path.shape[0])
    last = initial
    for k, (dx, dy) in enumerate(steps):
        if math.hypot(dx, dy) > min_step_m:
            last = math.atan2(dy, dx)
        out[k] = last
    return out
