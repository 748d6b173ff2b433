"""Ground-truth obstacles: lane-following forecasts (pipeline.convert)."""

from __future__ import annotations

import numpy as np
from highway_env.road.lane import CircularLane
from highway_env.road.road import RoadNetwork

from pipeline.convert import constant_velocity_obstacle, lane_following_obstacle, settle_lane_changes
from sims.roads import RoadMap
from sims.types import VehicleState


def _ring(radius: float = 20.0) -> RoadMap:
    """A one-lane ring of four quarter arcs a -> b -> c -> d -> a around the origin."""
    net = RoadNetwork()
    nodes = ["a", "b", "c", "d"]
    for k in range(4):
        net.add_lane(nodes[k], nodes[(k + 1) % 4], CircularLane([0.0, 0.0], radius, k * np.pi / 2, (k + 1) * np.pi / 2, clockwise=True))
    return RoadMap(net)


def _car(x, y, heading, speed, lane_index):
    return VehicleState(7, x, y, heading, speed, speed * np.cos(heading), speed * np.sin(heading), 5.0, 2.0, lane_index, True, False)


def test_a_ring_cars_forecast_follows_the_ring_into_the_next_segment():
    road = _ring()
    # On the first arc at phase 0.5 rad, tangent heading, 15 m/s: 45 m in 3 s crosses into the next arc.
    phase = 0.5
    car = _car(20.0 * np.cos(phase), 20.0 * np.sin(phase), phase + np.pi / 2, 15.0, ("a", "b", 0))
    fc = lane_following_obstacle(car, road, 3.0, 0.1).forecasts[0]
    np.testing.assert_allclose(np.hypot(*fc.positions.T), 20.0, atol=1e-6)
    phases = np.unwrap(np.arctan2(fc.positions[:, 1], fc.positions[:, 0]))
    np.testing.assert_allclose(phases, phase + 15.0 * 0.1 * np.arange(1, 31) / 20.0, atol=1e-6)
    np.testing.assert_allclose(np.unwrap(fc.headings), phases + np.pi / 2, atol=1e-6)
    assert phases[-1] > np.pi / 2  # it went on into the second arc
    # The straight line leaves the ring: 3 s out it is ~ 15 m off it.
    cv = constant_velocity_obstacle(car, 3.0, 0.1).forecasts[0]
    assert np.hypot(*cv.positions[-1]) - 20.0 > 10.0


def test_on_a_straight_lane_the_forecast_is_constant_velocity():
    road = RoadMap(RoadNetwork.straight_road_network(lanes=3, length=1000.0))
    drifting = _car(100.0, 4.3, 0.05, 20.0, ("0", "1", 1))  # a little off-centre, drifting right
    lf = lane_following_obstacle(drifting, road, 3.0, 0.1).forecasts[0]
    cv = constant_velocity_obstacle(drifting, 3.0, 0.1).forecasts[0]
    np.testing.assert_allclose(lf.positions, cv.positions, atol=1e-9)
    np.testing.assert_allclose(lf.headings, cv.headings, atol=1e-12)
    # Off the map, standing still, or driving against its lane: constant velocity.
    for car in (_car(100.0, 4.0, 0.0, 20.0, None), _car(100.0, 4.0, 0.0, 0.0, ("0", "1", 1)), _car(100.0, 4.0, np.pi, 20.0, ("0", "1", 1))):
        np.testing.assert_allclose(lane_following_obstacle(car, road, 3.0, 0.1).forecasts[0].positions,
                                   constant_velocity_obstacle(car, 3.0, 0.1).forecasts[0].positions, atol=1e-9)


def _two_way_road() -> RoadMap:
    """Two 200 m lanes side by side: a -> b eastbound at y = 0, b -> a westbound at y = -4."""
    from highway_env.road.lane import StraightLane

    net = RoadNetwork()
    net.add_lane("a", "b", StraightLane([0.0, 0.0], [200.0, 0.0]))
    net.add_lane("b", "a", StraightLane([200.0, -4.0], [0.0, -4.0]))
    return RoadMap(net)


def test_a_lane_running_against_the_ego_is_never_its_current_lane():
    from pipeline.convert import lane_context
    from sims.types import Command, CommandKind, Observation

    road = _two_way_road()
    # Eastbound, 3.8 m left of the eastbound lane's centre (beyond the route-lane search of
    # `_on_route_lane`): on the westbound lane, which is what the simulator names (as
    # highway-env did for an ego that cut a left turn short, `mpc-gt` intersection-left seed 5).
    ego = _car(100.0, -3.8, 0.0, 10.0, ("b", "a", 0))
    assert road.heading_offset(("b", "a", 0), ego.position, ego.heading) > 3.1
    assert road.closest_lane_along(ego.position, ego.heading) == ("a", "b", 0)
    assert road.closest_lane_along(ego.position, np.pi) == ("b", "a", 0)
    obs = Observation(0, 0.0, 0.1, ego, (), Command(CommandKind.KEEP_LANE, 0, (("a", "b", 0),)), road)
    reference, current, *_ = lane_context(obs, 50.0, 10.0)
    for path in (reference, current):
        ahead = path.points[-1] - ego.position
        assert ahead[0] > 40.0  # runs eastbound, ahead of the ego (westbound: -50)
    # A map with no lane the ego's way: the simulator's lane stays (nothing better to follow).
    one_way = RoadMap(RoadNetwork.straight_road_network(lanes=1, length=200.0))
    assert one_way.closest_lane_along(np.array([100.0, 0.0]), np.pi) is None
    facing_back = _car(100.0, 0.0, np.pi, 10.0, one_way.closest_lane(np.array([100.0, 0.0])))
    obs = Observation(0, 0.0, 0.1, facing_back, (), Command(CommandKind.KEEP_LANE, 0, (facing_back.lane_index,)), one_way)
    _, current, *_ = lane_context(obs, 50.0, 10.0)
    assert current is not None


def test_the_lane_forecast_source_gives_a_track_the_ground_truth_forecast_model():
    """`perception.forecast_source = "lane"`: a tracked car on the ring gets the forecast
    `mpc-gt` gives the true car in that state (its lane found from the map, not the simulator);
    a standing track keeps the anchored/constant-velocity forecast; without a map too."""
    from pipeline.full_stack import tracks_to_obstacles
    from pipeline.tracker import Track

    road = _ring()
    phase, speed = 0.5, 15.0
    x, y, heading = 20.0 * np.cos(phase), 20.0 * np.sin(phase), phase + np.pi / 2
    state = np.array([x, y, speed * np.cos(heading), speed * np.sin(heading)])
    track = Track(3, state, np.eye(4), heading, 5.0, 2.0, 0.9, 5, 0, 5, True)
    (ob,) = tracks_to_obstacles([track], 30, 0.1, forecast_source="lane", road=road)
    truth = lane_following_obstacle(_car(x, y, heading, speed, ("a", "b", 0)), road, 3.0, 0.1).forecasts[0]
    assert len(ob.forecasts) == 1 and ob.forecasts[0].probability == 1.0
    np.testing.assert_allclose(ob.forecasts[0].positions, truth.positions, atol=1e-9)
    np.testing.assert_allclose(ob.forecasts[0].headings, truth.headings, atol=1e-9)
    standing = Track(4, np.array([x, y, 0.0, 0.0]), np.eye(4), heading, 5.0, 2.0, 0.9, 5, 0, 5, True)
    for tr, rd in ((standing, road), (track, None)):
        (lane_ob,) = tracks_to_obstacles([tr], 30, 0.1, forecast_source="lane", road=rd)
        (cv_ob,) = tracks_to_obstacles([tr], 30, 0.1, forecast_source="anchored")
        np.testing.assert_allclose(lane_ob.forecasts[0].positions, cv_ob.forecasts[0].positions, atol=1e-12)


def test_the_lane_source_falls_back_to_the_anchored_modes():
    """Where no lane forecast is made (no map; standing), a track with the motion head's modes
    gets exactly the "anchored" obstacle, modes and probabilities included."""
    from pipeline.full_stack import tracks_to_obstacles
    from pipeline.tracker import Track

    t = 0.1 * np.arange(1, 31)
    origin = np.array([0.0, 0.0, 20.0, 0.0])
    modes = np.stack([origin[:2] + t[:, None] * origin[2:], origin[:2] + t[:, None] * origin[2:] + np.stack([0 * t, 0.2 * t], 1)])
    for velocity in ((15.0, 0.0), (0.0, 0.0)):
        track = Track(5, np.array([1.0, 0.5, *velocity]), np.eye(4), 0.0, 5.0, 2.0, 0.9, 5, 0, 5, True,
                      forecasts=modes, forecast_probs=np.array([0.7, 0.3]), forecast_origin=origin)
        road = None if velocity[0] else _ring()
        (lane_ob,) = tracks_to_obstacles([track], 30, 0.1, forecast_source="lane", road=road)
        (anchored,) = tracks_to_obstacles([track], 30, 0.1, forecast_source="anchored")
        assert len(lane_ob.forecasts) == 2
        for a, b in zip(lane_ob.forecasts, anchored.forecasts):
            assert a.probability == b.probability
            np.testing.assert_allclose(a.positions, b.positions, atol=1e-12)
        # and they are the anchored modes, not the raw ones: moved onto the track's position
        np.testing.assert_allclose(lane_ob.forecasts[0].positions[0], track.position + 0.1 * track.velocity, atol=1e-12)


def _exit_road() -> RoadMap:
    """The exit scenario's layout, small: a -> b with lanes at y = 0, 4; b -> c with those and
    an exit lane at y = 8 (lane 2, starting beside them at x = 100); c -> x, the exit ramp from
    the exit lane's end, and c -> d, the highway going on."""
    from highway_env.road.lane import StraightLane

    net = RoadNetwork()
    for i in range(2):
        net.add_lane("a", "b", StraightLane([0.0, 4.0 * i], [100.0, 4.0 * i]))
    for i in range(3):
        net.add_lane("b", "c", StraightLane([100.0, 4.0 * i], [200.0, 4.0 * i]))
    for i in range(2):
        net.add_lane("c", "d", StraightLane([200.0, 4.0 * i], [400.0, 4.0 * i]))
    net.add_lane("c", "x", StraightLane([200.0, 8.0], [300.0, 60.0]))
    return RoadMap(net)


def _largest_step(path) -> float:
    return float(np.max(np.hypot(*np.diff(np.asarray(path.points), axis=0).T)))


def test_the_planners_paths_reach_an_exit_lane_by_a_lane_change_not_a_jump():
    """The exit route begins on the exit lane, 4-8 m beside the highway lane before it: the
    paths the planners follow stay in their lane to the segment's start (the lane change comes
    on it, from `reference_lane`), where the scenario's route, whose length the metrics
    measure, keeps the lanes as given."""
    from pipeline.convert import lane_context
    from sims.types import Command, CommandKind, Observation

    road = _exit_road()
    route = (("b", "c", 2), ("c", "x", 0))
    jumped = road.sample_path(("a", "b", 1), route, np.array([80.0, 4.0]), 10.0, 60.0)
    assert jumped.lanes[:2] == (("a", "b", 1), ("b", "c", 2)) and _largest_step(jumped) > 4.0
    kept = road.sample_path(("a", "b", 1), route, np.array([80.0, 4.0]), 10.0, 60.0, continuous=True)
    assert kept.lanes[:2] == (("a", "b", 1), ("b", "c", 1)) and _largest_step(kept) <= 2.0 + 1e-9
    np.testing.assert_allclose(np.asarray(kept.points)[:, 1], 4.0)
    ego = _car(80.0, 0.0, 0.0, 20.0, ("a", "b", 0))  # two lanes left of the exit lane
    obs = Observation(0, 0.0, 0.1, ego, (), Command(CommandKind.TAKE_EXIT, 0, route), road)
    reference, current, *_ = lane_context(obs, 60.0, 10.0)
    for path, y in ((reference, 4.0), (current, 0.0)):  # one lane toward the route, and the ego's own
        assert _largest_step(path) <= 2.0 + 1e-9
        np.testing.assert_allclose(np.asarray(path.points)[:, 1], y)
    # On the exit lane's segment, one lane left of it: the reference is the exit lane, and
    # from there the ramp (a lane of the route that starts where it ends).
    beside = _car(150.0, 4.0, 0.0, 20.0, ("b", "c", 1))
    obs = Observation(0, 0.0, 0.1, beside, (), Command(CommandKind.TAKE_EXIT, 0, route), road)
    reference, *_ = lane_context(obs, 120.0, 10.0)
    assert np.asarray(reference.points)[0, 1] == 8.0 and np.asarray(reference.points)[-1, 1] > 30.0
    # Where no lane of the next segment starts at the lane's end (the ramp leaves from the
    # exit lane only), the path jumps as before: nothing better to follow.
    ramp = road.sample_path(("b", "c", 1), (("c", "x", 0),), np.array([150.0, 4.0]), 10.0, 120.0, continuous=True)
    assert ramp.lanes == (("b", "c", 1), ("c", "x", 0))


def test_the_current_lanes_path_never_runs_into_the_routes_lanes_behind_the_ego():
    """The route keeps the lanes the ego has driven; the current lane's path used to go on into
    them (on the merge it jumped 310 m back)."""
    from pipeline.convert import lane_context
    from sims.types import Command, CommandKind, Observation

    road = _exit_road()
    route = (("a", "b", 0), ("b", "c", 0), ("c", "d", 0))
    ego = _car(150.0, 4.0, 0.0, 20.0, ("b", "c", 1))  # beside the route, past its first lane
    obs = Observation(0, 0.0, 0.1, ego, (), Command(CommandKind.KEEP_LANE, 0, route), road)
    _, current, *_ = lane_context(obs, 100.0, 10.0)
    points = np.asarray(current.points)
    assert _largest_step(current) <= 2.0 + 1e-9 and np.all(np.diff(points[:, 0]) > 0)
    # Both guards: the route from the lane's end node on, and a continuous path that skips a
    # lane not starting there (either alone keeps this path from running back).
    assert road.route_after("c", route) == (("c", "d", 0),)
    assert road.sample_path(("b", "c", 1), road.route_after("c", route), ego.position, 10.0, 100.0).lanes[:2] == (("b", "c", 1), ("c", "d", 0))
    behind = road.sample_path(("b", "c", 1), (("a", "b", 0), ("c", "d", 1)), ego.position, 10.0, 100.0, continuous=True)
    assert behind.lanes == (("b", "c", 1), ("c", "d", 1))


def test_a_lane_change_forecast_ends_at_the_next_lane_centre():
    """Three lanes (centres y = 0, 4, 8). A car at y = 7 moving left at 4 m/s (from lane 2 into
    lane 1) is forecast, at constant velocity, through lane 1 and lane 0 and off the road; settled,
    its forecast stops at y = 4 and heads along the lane, and the points before are unchanged.
    A car drifting slower than the threshold, one moving toward the road's edge with no lane
    there, and a standing car keep their forecasts."""
    road = RoadMap(RoadNetwork.straight_road_network(lanes=3, length=1000.0))
    heading = np.arctan2(-4.0, 20.0)
    changing = _car(100.0, 7.0, heading, float(np.hypot(20.0, 4.0)), ("0", "1", 2))
    raw = lane_following_obstacle(changing, road, 3.0, 0.1)
    assert raw.forecasts[0].positions[-1, 1] < -4.0  # the defect: off the road on the left
    (settled,) = settle_lane_changes((raw,), road)
    y = settled.forecasts[0].positions[:, 1]
    np.testing.assert_allclose(y, np.maximum(raw.forecasts[0].positions[:, 1], 4.0), atol=1e-9)
    np.testing.assert_allclose(settled.forecasts[0].positions[:, 0], raw.forecasts[0].positions[:, 0], atol=1e-9)
    past = raw.forecasts[0].positions[:, 1] < 4.0
    assert past.sum() > 10 and np.allclose(settled.forecasts[0].headings[past], 0.0)
    assert (settled.x, settled.y, settled.vx, settled.vy) == (raw.x, raw.y, raw.vx, raw.vy)
    # Mid-change, already nearer lane 1's centre (y = 5, lane 1 from the map's view): still y = 4.
    (mid,) = settle_lane_changes((lane_following_obstacle(_car(100.0, 5.0, heading, 20.4, ("0", "1", 1)), road, 3.0, 0.1),), road)
    assert np.min(mid.forecasts[0].positions[:, 1]) == 4.0
    for car in (_car(100.0, 4.0, np.arctan2(0.2, 20.0), 20.0, ("0", "1", 1)),  # a 0.2 m/s drift
                _car(100.0, -0.3, np.arctan2(-2.0, 20.0), 20.1, ("0", "1", 0)),  # left of lane 0's centre, moving left: no lane there
                _car(100.0, 4.0, 0.0, 0.0, ("0", "1", 1))):  # standing
        ob = lane_following_obstacle(car, road, 3.0, 0.1)
        assert settle_lane_changes((ob,), road)[0] is ob
    # On a one-lane road a car moving sideways is turning, not changing lanes: left alone.
    one_lane = RoadMap(RoadNetwork.straight_road_network(lanes=1, length=1000.0))
    turning = lane_following_obstacle(_car(100.0, -0.5, np.arctan2(2.0, 10.0), 10.2, ("0", "1", 0)), one_lane, 3.0, 0.1)
    assert turning.forecasts[0].positions[-1, 1] > 0.5
    assert settle_lane_changes((turning,), one_lane)[0] is turning


def _two_lane_ring() -> RoadMap:
    """A two-lane ring (radii 20 and 24 m) of four quarter arcs a -> b -> c -> d -> a, each 31-38 m long."""
    net = RoadNetwork()
    nodes = ["a", "b", "c", "d"]
    for k in range(4):
        for radius in (20.0, 24.0):
            net.add_lane(nodes[k], nodes[(k + 1) % 4], CircularLane([0.0, 0.0], radius, k * np.pi / 2, (k + 1) * np.pi / 2, clockwise=True))
    return RoadMap(net)


def test_a_lane_change_on_a_ring_ends_on_the_outer_lane_past_the_segment_end():
    """On a ring a 3 s forecast runs on into the next arc. A car on the inner lane moving outward
    at 1.5 m/s (12 m/s along) is forecast past the outer lane; settled, every point past r = 24
    is moved back onto it, the ones on the next arc too (measured on the first arc alone they were
    moved the wrong way and turned up to 90 degrees, found in review), heading along the ring."""
    road = _two_lane_ring()
    phase = 1.2  # near the first arc's end (pi/2): most of the forecast lies on the next arc
    tangent = phase + np.pi / 2
    out_angle = np.arctan2(1.5, 12.0)
    xy = 21.0 * np.array([np.cos(phase), np.sin(phase)])
    car = _car(xy[0], xy[1], tangent - out_angle, float(np.hypot(12.0, 1.5)), ("a", "b", 0))
    raw = constant_velocity_obstacle(car, 3.0, 0.1)  # straight on: it leaves the ring outward
    r_raw = np.hypot(*raw.forecasts[0].positions.T)
    assert r_raw[-1] > 26.0
    (settled,) = settle_lane_changes((raw,), road)
    pts = settled.forecasts[0].positions
    r = np.hypot(*pts.T)
    past = r_raw > 24.0
    assert past.sum() > 10 and np.all(r <= 24.0 + 1e-6)
    np.testing.assert_allclose(r[past], 24.0, atol=1e-6)
    np.testing.assert_allclose(pts[~past], raw.forecasts[0].positions[~past], atol=1e-12)
    ring_heading = np.arctan2(pts[past, 1], pts[past, 0]) + np.pi / 2
    np.testing.assert_allclose(np.cos(settled.forecasts[0].headings[past] - ring_heading), 1.0, atol=1e-9)
    phases = np.arctan2(pts[past, 1], pts[past, 0]) % (2 * np.pi)
    assert np.any(phases > np.pi / 2)  # some of them on the next arc


def test_sampled_paths_on_straight_lanes_equal_the_per_sample_lane_positions():
    # sample_path computes straight lanes' samples in one array expression: exactly the
    # positions and headings highway-env's lanes give sample by sample, before a lane's start,
    # across segments (the slanted ramp included) and extrapolated past the last lane's end.
    road = _exit_road()
    cases = [(("a", "b", 1), (("b", "c", 1), ("c", "d", 1)), np.array([-5.0, 4.0]), 10.0, 120.0),
             (("b", "c", 1), (("c", "x", 0),), np.array([150.0, 4.0]), 10.0, 220.0),  # past the ramp's end
             (("c", "d", 0), (), np.array([390.0, 0.0]), 10.0, 60.0)]
    for start, then, xy, behind, ahead in cases:
        path = road.sample_path(start, then, xy, behind, ahead)
        s0, _ = road.lane(start).local_coordinates(xy)
        offsets = np.concatenate([[0.0], np.cumsum([road.lane(idx).length for idx in path.lanes])])
        for j, s in enumerate(np.asarray(path.s) + s0):
            k = min(max(int(np.searchsorted(offsets, s, side="right")) - 1, 0), len(path.lanes) - 1)
            lane, ls = road.lane(path.lanes[k]), s - offsets[k]
            if k == len(path.lanes) - 1 and ls > lane.length:
                h = lane.heading_at(lane.length)
                expected = lane.position(lane.length, 0.0) + (ls - lane.length) * np.array([np.cos(h), np.sin(h)])
            else:
                h = lane.heading_at(max(ls, 0.0))
                expected = lane.position(ls, 0.0)
            assert np.array_equal(path.points[j], expected), (start, j)
            assert path.headings[j] == h
