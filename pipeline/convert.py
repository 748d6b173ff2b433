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


LANE_FORECAST_MIN_SPEED_MPS = 0.5  # slower (and static) objects keep the constant-velocity forecast


def lane_following_obstacle(v: VehicleState, road: RoadMap, horizon_s: float, dt_s: float) -> Obstacle:
    """Ground-truth box with one forecast at constant velocity in its lane's Frenet frame
    (probability 1): arc length and lateral offset each change at today's rate (speed x cos /
    sin of the heading relative to the lane), along the lane and on into the straightest next
    lane (`RoadMap.next_lane`). On a straight lane this is the constant-velocity forecast; on a
    curve it follows the curve. Uses the car's current state and the map only.

    Why: a roundabout car's straight-line forecast leaves the ring within a second, so the MPC
    saw the car coming round the ring only once it was beside the entry, and swerved off the
    road instead of yielding (`mpc-gt`: 7 of 10 roundabout episodes of seeds 0-9 ended off the
    road, measured)."""
    if v.lane_index is None or v.speed < LANE_FORECAST_MIN_SPEED_MPS or not road.has_lane(v.lane_index):
        return constant_velocity_obstacle(v, horizon_s, dt_s)
    forecast = lane_following_forecast(road, v.lane_index, np.array([v.x, v.y]), v.heading, v.speed, horizon_s, dt_s)
    if forecast is None:
        return constant_velocity_obstacle(v, horizon_s, dt_s)  # against its lane: no lane to follow
    return Obstacle(v.vehicle_id, v.x, v.y, v.heading, v.length, v.width, v.vx, v.vy, (forecast,))


def lane_following_forecast(road: RoadMap, lane_index, xy: np.ndarray, heading: float, speed: float,
                            horizon_s: float, dt_s: float, probability: float = 1.0) -> Forecast | None:
    """A car at xy (2,) [m] moving at `speed` [m/s] along `heading` [rad], forecast at constant
    velocity in lane_index's Frenet frame (see `lane_following_obstacle`), or None when it moves
    against the lane (no lane to follow). Used for ground truth and, with a track's perceived
    state, by the `full` stack's "lane" forecast source."""
    n = int(round(horizon_s / dt_s))
    lane = road.lane(lane_index)
    s0, d0 = lane.local_coordinates(np.asarray(xy, dtype=float))
    rel = float((heading - lane.heading_at(s0) + np.pi) % (2 * np.pi) - np.pi)
    s_dot, d_dot = speed * np.cos(rel), speed * np.sin(rel)
    if s_dot <= 0.0:
        return None
    t = dt_s * np.arange(1, n + 1)
    positions, lane_headings = along_lanes(road, lane_index, s0 + s_dot * t, d0 + d_dot * t)
    return Forecast(positions, lane_headings + rel, probability, dt_s)


def lane_chain(road: RoadMap, lane_index, s_max: float) -> list:
    """The lane `lane_index` and the straightest lanes after it (`RoadMap.next_lane`) until
    s_max [m] from its start is covered, or the map ends: the lanes a lane-following forecast
    runs on (`along_lanes`) and that `settle_lane_changes` measures its points on."""
    chain = [road.lane(lane_index)]
    total = chain[0].length
    while total < s_max:
        lane_index = road.next_lane(lane_index)
        if lane_index is None or not road.has_lane(lane_index):
            break
        chain.append(road.lane(lane_index))
        total += chain[-1].length
    return chain


def along_lanes(road: RoadMap, lane_index, s: np.ndarray, d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """World positions (M, 2) [m] and lane headings (M,) [rad] of lane-frame points (arc length
    s (M,) [m] from the start of lane_index, lateral offset d (M,) [m]), with s running on past
    the lane's end into the straightest next lanes (`RoadMap.next_lane`); where the map ends
    (or before the lane's start) the lane's own extrapolation carries on."""
    lanes = lane_chain(road, lane_index, float(np.max(s, initial=0.0)))
    starts = np.concatenate([[0.0], np.cumsum([ln.length for ln in lanes[:-1]])])
    chain = list(zip(starts.tolist(), lanes))  # (arc length of the lane's start, lane)
    positions, headings = np.empty((len(s), 2)), np.empty(len(s))
    for k, (sk, dk) in enumerate(zip(np.asarray(s, dtype=float).tolist(), np.asarray(d, dtype=float).tolist())):
        start, ln = next(((a, ln) for a, ln in reversed(chain) if sk >= a), chain[0])
        positions[k] = ln.position(sk - start, dk)
        headings[k] = ln.heading_at(sk - start)
    return positions, headings


LANE_CHANGE_MIN_LATERAL_MPS = 0.3  # [m/s] slower sideways motion (a drift, tracking noise) is left as forecast


def settle_lane_changes(obstacles: tuple[Obstacle, ...], road: RoadMap) -> tuple[Obstacle, ...]:
    """The obstacles with every forecast's sideways motion ended at the lane centre it moves
    toward: the next centre (of its own lane, or of the neighbouring lane on that side where the
    map has one) beyond where the car is now, in the direction of its sideways velocity
    (relative to the closest lane along its heading, `RoadMap.closest_lane_along`). Forecast
    points past that centre are moved back onto it, heading along the lane; nothing else
    changes. Obstacles moving sideways slower than LANE_CHANGE_MIN_LATERAL_MPS, slower than
    LANE_FORECAST_MIN_SPEED_MPS, off the map, or on a one-lane road (no lane to change into: at
    the junctions a car moving sideways off its lane is turning, and the closest lane may be the
    straight one) are returned as they are. Uses the obstacle's
    own state and the map only (no ground truth beyond what the obstacle carries).

    Why: a lane change ends in a lane, but a forecast at constant velocity (in the lane's
    Frenet frame, `mpc-gt`'s; or the perception's modes on the track's velocity, `full`'s)
    carries the sideways motion on for the whole horizon. In a `highway-dense` crash of
    `mpc-gt` (seed 318) a car changing from the lane two over into the one beside the ego was
    forecast to cross the ego's lane and leave the road (4.4 m/s sideways for 3 s); the MPC
    swerved away from that forecast, toward the lane the car really stopped in, and hit it."""
    return tuple(_settled(ob, road) for ob in obstacles)


def _settled(ob: Obstacle, road: RoadMap) -> Obstacle:
    if ob.speed < LANE_FORECAST_MIN_SPEED_MPS or not ob.forecasts:
        return ob
    xy = np.array([ob.x, ob.y])
    index = road.closest_lane_along(xy, ob.heading)
    if index is None:
        return ob
    lane = road.lane(index)
    s0, d0 = (float(v) for v in lane.local_coordinates(xy))
    h0 = float(lane.heading_at(s0))
    normal = np.array([-np.sin(h0), np.cos(h0)])  # + lateral, in highway-env's lane frame
    d_dot = float(normal @ np.array([ob.vx, ob.vy]))
    if abs(d_dot) < LANE_CHANGE_MIN_LATERAL_MPS:
        return ob
    neighbours = [(side, road.side_lane(index, side)) for side in (-1, 1)]
    if all(nb is None for _, nb in neighbours):
        return ob  # a one-lane road (a junction's, a roundabout's entry): no lane change, maybe a turn
    centres = [0.0]
    for side, nb in neighbours:
        if nb is not None:
            nb_lane = road.lane(nb)
            s_nb, _ = nb_lane.local_coordinates(xy)
            centres.append(float(lane.local_coordinates(np.asarray(nb_lane.position(s_nb, 0.0), dtype=float))[1]))
    sign = 1.0 if d_dot > 0 else -1.0
    ahead = [c for c in centres if sign * (c - d0) > 0.0]
    if not ahead:
        return ob  # moving toward the road's edge: no lane there to end in (left to the forecast)
    target = min(ahead, key=lambda c: sign * (c - d0))
    reach = max((float(np.hypot(*(fc.positions[-1] - xy))) for fc in ob.forecasts if len(fc.positions)), default=0.0)
    chain = lane_chain(road, index, s0 + reach)
    forecasts = []
    for fc in ob.forecasts:
        pts = np.array(fc.positions, dtype=float)
        heads = np.array(fc.headings, dtype=float)
        for k in range(pts.shape[0]):
            # Each point in the frame of the lane of the chain it lies on (a ring segment is
            # 15-20 m long, a 3 s forecast 25-50 m: measured on the first lane alone, points
            # past its end were moved off the ring, their headings up to 90 degrees off, found
            # in review); the target offset carries over (the next segment's lanes run parallel).
            for ln in chain:
                s_k, d_k = (float(v) for v in ln.local_coordinates(pts[k]))
                if -0.5 <= s_k <= ln.length + 0.5:
                    break
            else:
                continue  # off the chain (the map ends): left as forecast
            past = sign * (d_k - target)
            if past > 0.0:
                h_k = float(ln.heading_at(min(max(s_k, 0.0), ln.length)))
                pts[k] -= past * sign * np.array([-np.sin(h_k), np.cos(h_k)])
                heads[k] = h_k
        forecasts.append(Forecast(pts, heads, fc.probability, fc.dt_s))
    return Obstacle(ob.obstacle_id, ob.x, ob.y, ob.heading, ob.length, ob.width, ob.vx, ob.vy, tuple(forecasts))


def ground_truth_obstacles(obs: Observation, range_m: float, horizon_s: float) -> tuple[Obstacle, ...]:
    """Privileged: every vehicle and static object within range_m, with lane-following
    forecasts (`lane_following_obstacle`; constant velocity off the map and for static objects)."""
    if obs.others is None:
        raise ValueError("ground-truth obstacles requested by a non-privileged agent")
    ego_xy = obs.ego.position
    near = lambda group: [v for v in group if np.hypot(v.x - ego_xy[0], v.y - ego_xy[1]) <= range_m]
    moving = tuple(lane_following_obstacle(v, obs.road, horizon_s, obs.dt_s) if obs.road is not None
                   else constant_velocity_obstacle(v, horizon_s, obs.dt_s) for v in near(obs.others))
    return moving + tuple(constant_velocity_obstacle(v, horizon_s, obs.dt_s) for v in near(obs.static_objects or ()))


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
        dh = road.heading_offset(lane_idx, ego.position, ego.heading)
        # A little past either end counts: between a junction's lanes the ego is on neither.
        if -5.0 <= s <= lane.length + 5.0 and abs(r) <= 0.5 * lane.width_at(0.0) + 1.5 and dh < 0.8 and abs(r) < best_r:
            best, best_r = lane_idx, abs(r)
    return best


def lane_context(obs: Observation, ahead_m: float, behind_m: float):
    """(reference, current, left, right, feasible) lane paths for the active command."""
    road: RoadMap = obs.road
    ego = obs.ego
    current = ego.lane_index if ego.lane_index is not None else road.closest_lane(ego.position, ego.heading)
    if road.heading_offset(current, ego.position, ego.heading) >= 0.5 * np.pi:
        # A lane running against the ego is never the one it drives in (its path would run
        # backwards from the ego): the closest lane that runs its way instead, if the map has
        # one (a lane index is a non-empty tuple, so `or` falls back only on None).
        current = road.closest_lane_along(ego.position, ego.heading) or current
    route = obs.command.route
    current = _on_route_lane(road, route, current, ego)
    feasible = all(road.has_lane(lane) for lane in route[:1])
    if feasible:
        ref_lane, then = road.reference_lane(current, route)
    else:
        ref_lane, then = current, ()
    # The current lane continues along the route from its end node on (never into the route's
    # lanes behind the ego: on the merge and in the roundabout it jumped 160-310 m back), else
    # straight-most; both paths without a sideways jump where the map allows (sample_path).
    current_then = then if ref_lane == current else road.route_after(current[1], route)
    sample = lambda lane, nxt: lane_path(road.sample_path(lane, nxt, ego.position, behind_m, ahead_m, continuous=True))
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
