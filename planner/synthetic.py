"""Planning problems without the simulator: a straight multi-lane road with traffic.

For tests and `benchmarks/mpc_bench.py`. Frame as in highway-env: x along the road, lane i's
centreline at y = i * lane_width_m, lane 0 leftmost (-y is left), +y right.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from planner.types import CommandKind, EgoState, Forecast, LanePath, Obstacle, PlanningInput


def straight_lanes(n_lanes: int = 3, lane_width_m: float = 4.0, length_m: float = 2000.0,
                   speed_limit_mps: float = 30.0, x_start_m: float = -100.0, spacing_m: float = 10.0) -> list[LanePath]:
    """Lanes 0..n_lanes-1 of a straight road, each sampled every spacing_m [m]; the road edges
    are the outer borders of the outer lanes."""
    xs = np.arange(x_start_m, x_start_m + length_m + spacing_m, spacing_m)
    m = xs.size
    lanes = []
    for i in range(n_lanes):
        y = i * lane_width_m
        lanes.append(LanePath(
            points=np.stack([xs, np.full(m, y)], axis=-1), headings=np.zeros(m), s=xs - xs[0],
            left_edge_m=np.full(m, (i + 0.5) * lane_width_m), right_edge_m=np.full(m, (n_lanes - i - 0.5) * lane_width_m),
            width_m=np.full(m, lane_width_m), speed_limit_mps=np.full(m, speed_limit_mps),
        ))
    return lanes


def constant_velocity_obstacle(obstacle_id: int, x: float, y: float, vx: float, vy: float = 0.0,
                               length: float = 5.0, width: float = 2.0, horizon_s: float = 3.0, dt_s: float = 0.1,
                               extra_modes: tuple[tuple[float, float, float], ...] = ()) -> Obstacle:
    """An obstacle with a constant-velocity forecast (probability 1 minus the extra modes'),
    plus optional extra modes given as (vx, vy, probability)."""
    n = int(round(horizon_s / dt_s))
    t = dt_s * np.arange(1, n + 1)
    heading = math.atan2(vy, vx) if abs(vx) + abs(vy) > 1e-6 else 0.0
    p_main = 1.0 - sum(m[2] for m in extra_modes)
    forecasts = [Forecast(np.stack([x + vx * t, y + vy * t], axis=-1), np.full(n, heading), p_main, dt_s)]
    for mvx, mvy, prob in extra_modes:
        h = math.atan2(mvy, mvx) if abs(mvx) + abs(mvy) > 1e-6 else 0.0
        forecasts.append(Forecast(np.stack([x + mvx * t, y + mvy * t], axis=-1), np.full(n, h), prob, dt_s))
    return Obstacle(obstacle_id, x, y, heading, length, width, vx, vy, tuple(forecasts))


def lane_input(time_s: float, ego: EgoState, obstacles: tuple[Obstacle, ...], lanes: list[LanePath],
               command: CommandKind, lane_width_m: float = 4.0) -> PlanningInput:
    """A PlanningInput on `lanes`: current lane = the closest to the ego; reference = the
    command's target lane (or the current lane with command_feasible=False)."""
    cur = int(np.clip(round(ego.y / lane_width_m), 0, len(lanes) - 1))
    side = {CommandKind.CHANGE_LEFT: -1, CommandKind.CHANGE_RIGHT: 1}.get(command, 0)
    target = cur + side
    feasible = 0 <= target < len(lanes)
    ref = lanes[target] if feasible else lanes[cur]
    return PlanningInput(
        time_s=time_s, ego=ego, obstacles=obstacles, reference=ref, current_lane=lanes[cur], command=command,
        left_lane=lanes[cur - 1] if cur > 0 else None, right_lane=lanes[cur + 1] if cur + 1 < len(lanes) else None,
        command_feasible=feasible,
    )


@dataclass(frozen=True)
class Traffic:
    """Constant-velocity traffic: per vehicle x0 [m], lane index, speed [m/s]."""

    x0: np.ndarray
    lane: np.ndarray
    speed: np.ndarray

    def obstacles(self, t_s: float, lane_width_m: float, horizon_s: float, dt_s: float) -> tuple[Obstacle, ...]:
        return tuple(constant_velocity_obstacle(i, float(self.x0[i] + self.speed[i] * t_s), float(self.lane[i] * lane_width_m),
                                                float(self.speed[i]), 0.0, horizon_s=horizon_s, dt_s=dt_s)
                     for i in range(self.x0.size))


def random_traffic(rng: np.random.Generator, n_vehicles: int, n_lanes: int, ego_x: float = 0.0) -> Traffic:
    """Vehicles 15..150 m ahead of / 40 m behind ego_x, 18..28 m/s, kept >= 12 m apart per lane."""
    xs, lanes, speeds = [], [], []
    while len(xs) < n_vehicles:
        x = float(rng.uniform(-40.0, 150.0))
        lane = int(rng.integers(0, n_lanes))
        if abs(x - ego_x) < 15.0 and lane == 1:
            continue
        if any(l == lane and abs(x - xx) < 12.0 for xx, l in zip(xs, lanes)):
            continue
        xs.append(x)
        lanes.append(lane)
        speeds.append(float(rng.uniform(18.0, 28.0)))
    return Traffic(np.array(xs), np.array(lanes), np.array(speeds))


def record_sequence(n_steps: int = 100, seed: int = 0, n_lanes: int = 3, n_vehicles: int = 6, planner=None,
                    command_schedule: tuple[tuple[int, CommandKind], ...] | None = None,
                    dt_s: float = 0.1, lane_width_m: float = 4.0) -> list[PlanningInput]:
    """A closed-loop sequence of PlanningInputs, as the runner would record them: the ego starts
    in the middle lane at 22 m/s among constant-velocity traffic; each step the planner's first
    input is applied through highway-env's bicycle model (a perfect controller). The commands
    follow `command_schedule` ((step, command) pairs; default: keep, left at 20, right at 60).
    `planner` defaults to an SQP MpcPlanner with the default config."""
    from planner.mpc import MpcPlanner, bicycle_step

    rng = np.random.default_rng(seed)
    lanes = straight_lanes(n_lanes, lane_width_m)
    traffic = random_traffic(rng, n_vehicles, n_lanes)
    planner = planner if planner is not None else MpcPlanner()
    planner.reset()
    schedule = dict(command_schedule if command_schedule is not None
                    else ((0, CommandKind.KEEP_LANE), (20, CommandKind.CHANGE_LEFT), (45, CommandKind.KEEP_LANE),
                          (60, CommandKind.CHANGE_RIGHT), (85, CommandKind.KEEP_LANE)))
    state = np.array([0.0, 1 * lane_width_m, 0.0, 22.0])
    u_prev = np.zeros(2)
    command = CommandKind.KEEP_LANE
    lane_at_command = 1
    out = []
    for k in range(n_steps):
        t = k * dt_s
        if k in schedule:
            command = schedule[k]
            lane_at_command = int(np.clip(round(state[1] / lane_width_m), 0, n_lanes - 1))
        ego = EgoState(*state, acceleration=float(u_prev[0]), steering=float(u_prev[1]))
        obstacles = traffic.obstacles(t, lane_width_m, planner.config.horizon_s, dt_s)
        # A lane change is done once the ego reaches the target lane: then keep that lane.
        cur = int(np.clip(round(state[1] / lane_width_m), 0, n_lanes - 1))
        if command in (CommandKind.CHANGE_LEFT, CommandKind.CHANGE_RIGHT) and cur != lane_at_command:
            command = CommandKind.KEEP_LANE
        inp = lane_input(t, ego, obstacles, lanes, command, lane_width_m)
        out.append(inp)
        res = planner.plan(inp)
        u = np.array([res.trajectory.acceleration[0], res.trajectory.steering[0]])
        state = bicycle_step(state, u, dt_s, 5.0)
        state[3] = max(state[3], 0.0)
        u_prev = u
    return out
