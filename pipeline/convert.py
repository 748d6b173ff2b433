"""Conversions from the simulator's (or tracker's) world into the planner's input types.

The planner never sees simulator or perception types: everything goes through here.
"""

from __future__ import annotations

import numpy as np

from planner.types import CommandKind as PlannerCommand
from planner.types import EgoState, Forecast, LanePath, Obstacle, PlanningInput
from sims.roads import RoadMap, SampledLane
from sims.types import Observation, VehicleState


def lane_path(sampled: SampledLane) -> LanePath:
    return LanePath(
        points=sampled.points,
        headings=sampled.headings,
        s=sampled.s,
        left_edge_m=sampled.left_edge_m,
        right_edge_m=sampled.right_edge_m,
        width_m=sampled.width_m,
        speed_limit_mps=sampled.speed_limit_mps,
    )


def ego_state(obs: Observation, last_accel: float = 0.0, last_steer: float = 0.0) -> EgoState:
    e = obs.ego
    return EgoState(e.x, e.y, e.heading, e.speed, last_accel, last_steer, e.length, e.width)


def constant_velocity_obstacle(v: VehicleState, horizon_s: float, dt_s: float) -> Obstacle:
    """Ground-truth box with one constant-velocity forecast (probability 1)."""
    n = int(round(horizon_s / dt_s))
    t = dt_s * np.arange(1, n + 1)
    positions = np.stack([v.x + v.vx * t, v.y + v.vy * t], axis=1)
    forecast = Forecast(positions, np.full(n, v.heading), 1.0, dt_s)
    return Obstacle(v.vehicle_id, v.x, v.y, v.heading, v.length, v.width, v.vx, v.vy, (forecast,))


def ground_truth_obstacles(obs: Observation, range_m: float, horizon_s: float) -> tuple[Obstacle, ...]:
    """Privileged: every vehicle and static object within range_m, constant-velocity forecasts."""
    if obs.others is None:
        raise ValueError("ground-truth obstacles requested by a non-privileged agent")
    everything = tuple(obs.others) + tuple(obs.static_objects or ())
    ego_xy = obs.ego.position
    near = [v for v in everything if np.hypot(v.x - ego_xy[0], v.y - ego_xy[1]) <= range_m]
    return tuple(constant_velocity_obstacle(v, horizon_s, obs.dt_s) for v in near)


def _on_route_lane(road: RoadMap, route, current, ego: VehicleState):
    """The route lane the ego is on, when the simulator's closest lane is on another road
    segment (e.g. a roundabout ring segment beside the entry lane); else `current`.

    Why: RoadMap.reference_lane, given a current lane off the route and not beside it, returns
    a path that continues with the route from its start (behind the ego): the MPC then turned
    the ego around in the roundabout (measured)."""
    if current in route or any((r[0], r[1]) == (current[0], current[1]) for r in route):
        return current
    best, best_r = current, np.inf
    for lane_idx in route:
        if not road.has_lane(lane_idx):
            continue
        lane = road.lane(lane_idx)
        s, r = lane.local_coordinates(ego.position)
        dh = abs((lane.heading_at(min(max(s, 0.0), lane.length)) - ego.heading + np.pi) % (2 * np.pi) - np.pi)
        # A little past either end counts: between a junction's lanes the ego is on neither.
        if -5.0 <= s <= lane.length + 5.0 and abs(r) <= 0.5 * lane.width_at(0.0) + 1.5 and dh < 0.8 and abs(r) < best_r:
            best, best_r = lane_idx, abs(r)
    return best


def lane_context(obs: Observation, ahead_m: float, behind_m: float):
    """(reference, current, left, right, feasible) lane paths for the active command."""
    road: RoadMap = obs.road
    ego = obs.ego
    current = ego.lane_index if ego.lane_index is not None else road.closest_lane(ego.position, ego.heading)
    route = obs.command.route
    current = _on_route_lane(road, route, current, ego)
    feasible = all(road.has_lane(lane) for lane in route[:1])
    if feasible:
        ref_lane, then = road.reference_lane(current, route)
    else:
        ref_lane, then = current, ()
    # The current lane continues along the route when it is on it, else straight-most.
    current_then = then if ref_lane == current else tuple(r for r in route if r != current and (r[0], r[1]) != (current[0], current[1]))
    sample = lambda lane, nxt: lane_path(road.sample_path(lane, nxt, ego.position, behind_m, ahead_m))
    current_path = sample(current, current_then)
    reference_path = current_path if ref_lane == current else sample(ref_lane, then)
    left = road.side_lane(current, -1)
    right = road.side_lane(current, +1)
    left_path = sample(left, ()) if left is not None else None
    right_path = sample(right, ()) if right is not None else None
    return reference_path, current_path, left_path, right_path, feasible


def planning_input(obs: Observation, obstacles: tuple[Obstacle, ...], last_control: tuple[float, float], ahead_m: float = 120.0, behind_m: float = 10.0) -> PlanningInput:
    reference, current, left, right, feasible = lane_context(obs, ahead_m, behind_m)
    return PlanningInput(
        time_s=obs.time_s,
        ego=ego_state(obs, *last_control),
        obstacles=obstacles,
        reference=reference,
        current_lane=current,
        command=PlannerCommand(obs.command.kind.value),
        left_lane=left,
        right_lane=right,
        command_feasible=feasible,
        dt_s=obs.dt_s,
    )
