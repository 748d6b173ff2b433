"""The map an agent may read: lane geometry of a highway-env road network as sampled paths.

Agents (privileged or not) get a `RoadMap`: an HD map is not ground truth about other road users.
All lane following here is deterministic (the simulator's own `next_lane` draws at random).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from highway_env.road.lane import StraightLane

from sims.types import LaneIndex, VehicleState


@dataclass(frozen=True)
class SampledLane:
    """A lane centreline sampled along arc length.

    points (M, 2) [m]; headings (M,) [rad]; s (M,) [m]; left_edge_m / right_edge_m (M,) distance
    from the centreline to the drivable edge on the left (-y of the lane direction) / right;
    width_m (M,); speed_limit_mps (M,); lanes: the lane indices the samples run through.
    """

    points: np.ndarray
    headings: np.ndarray
    s: np.ndarray
    left_edge_m: np.ndarray
    right_edge_m: np.ndarray
    width_m: np.ndarray
    speed_limit_mps: np.ndarray
    lanes: tuple[LaneIndex, ...]


def _wrap(angle: float) -> float:
    return float((angle + np.pi) % (2 * np.pi) - np.pi)


class RoadMap:
    """Read-only view of a road network (the map)."""

    DEFAULT_SPEED_LIMIT_MPS = 20.0

    def __init__(self, network) -> None:
        self.network = network
        self._edge_cache: dict[LaneIndex, tuple[np.ndarray, np.ndarray, np.ndarray]] = {}

    # ---- lanes ------------------------------------------------------------------------------
    def lane(self, index: LaneIndex):
        return self.network.get_lane(index)

    def has_lane(self, index: LaneIndex | None) -> bool:
        if index is None:
            return False
        a, b, i = index
        return a in self.network.graph and b in self.network.graph[a] and 0 <= i < len(self.network.graph[a][b])

    def group_size(self, index: LaneIndex) -> int:
        a, b, _ = index
        return len(self.network.graph[a][b])

    def side_lane(self, index: LaneIndex, side: int) -> LaneIndex | None:
        """The neighbouring lane on `side` (-1 left / +1 right) in the same road segment, or None.
        Lanes a vehicle may not enter (`forbidden`) are not offered."""
        a, b, i = index
        j = i + side
        if not self.has_lane((a, b, j)):
            return None
        return (a, b, j)

    def next_lane(self, index: LaneIndex) -> LaneIndex | None:
        """The lane that continues `index` most straight, keeping the lane id where possible."""
        a, b, i = index
        nexts = self.network.graph.get(b, {})
        if not nexts:
            return None
        end_heading = self.lane(index).heading_at(self.lane(index).length)
        best, best_cost = None, np.inf
        for c in sorted(nexts):
            lanes = nexts[c]
            j = i if i < len(lanes) else len(lanes) - 1
            cand = (b, c, j)
            if c == a:  # never turn back onto the segment we came from
                continue
            cost = abs(_wrap(self.lane(cand).heading_at(0.0) - end_heading)) + 0.01 * abs(j - i)
            if cost < best_cost:
                best, best_cost = cand, cost
        return best

    def closest_lane(self, xy: np.ndarray, heading: float | None = None) -> LaneIndex:
        return self.network.get_closest_lane_index(np.asarray(xy, dtype=float), heading)

    def heading_offset(self, index: LaneIndex, xy: np.ndarray, heading: float) -> float:
        """|heading - the lane's heading| [rad] in [0, pi], the lane's heading taken where xy
        projects onto it (clipped to its ends: a circular lane's heading does not go on
        turning past them)."""
        lane = self.lane(index)
        s, _ = lane.local_coordinates(np.asarray(xy, dtype=float))
        return abs(_wrap(heading - lane.heading_at(min(max(s, 0.0), lane.length))))

    def closest_lane_along(self, xy: np.ndarray, heading: float, max_heading_offset: float = 0.5 * np.pi) -> LaneIndex | None:
        """The closest lane (lateral distance plus the distance beyond its ends) among those
        whose heading at xy is within max_heading_offset [rad] of `heading`, or None.

        Why: highway-env's own closest lane weighs the heading lightly, so an ego that cut a
        left turn short was put on a junction lane running the other way (2.8 rad off), and the
        reference then ran backwards from the ego (measured, `mpc-gt` intersection-left seed 5).
        No distance limit: a lane the ego's way, however far, is a better reference than one
        running backwards, which the MPC cannot follow at all (in the replay that found this,
        the route's lane was about 3-4 m away)."""
        xy = np.asarray(xy, dtype=float)
        best, best_d = None, np.inf
        for a, to_dict in self.network.graph.items():
            for b, lanes in to_dict.items():
                for i, lane in enumerate(lanes):
                    d = lane.distance(xy)  # NaN for a degenerate lane: never taken
                    if d < best_d and self.heading_offset((a, b, i), xy, heading) < max_heading_offset:
                        best, best_d = (a, b, i), d
        return best

    def is_on_road(self, xy: np.ndarray) -> bool:
        """Whether a point lies on any lane (forbidden lanes included: they are drivable)."""
        xy = np.asarray(xy, dtype=float)
        for _from, to_dict in self.network.graph.items():
            for _to, lanes in to_dict.items():
                for lane in lanes:
                    if lane.on_lane(xy):
                        return True
        return False

    # ---- routes -----------------------------------------------------------------------------
    def route_between(self, start_lane: LaneIndex, destination_node: str) -> tuple[LaneIndex, ...]:
        """Lanes from start_lane to destination_node along the network's shortest path (lane id 0
        after the first segment, as highway-env's routes do)."""
        path = self.network.shortest_path(start_lane[1], destination_node)
        lanes = [start_lane]
        for a, b in zip(path[:-1], path[1:]):
            lanes.append((a, b, 0))
        return tuple(lanes)

    def reference_lane(self, current: LaneIndex, route: tuple[LaneIndex, ...]) -> tuple[LaneIndex, tuple[LaneIndex, ...]]:
        """The lane to drive in now to follow `route`, and the lanes after it.

        On the route: the route from there. Beside it on the same segment: one lane toward it
        (lane changes happen one lane at a time). Before it (the route starts on a later
        segment, e.g. an exit lane): one lane toward its lane id on the current segment.
        """
        if current in route:
            k = route.index(current)
            return current, route[k + 1:]
        a, b, i = current
        for k, lane in enumerate(route):
            # At a junction the closest lane can be a sibling branch (e.g. straight on while the
            # route turns right): follow the route's branch from the same node.
            if lane[0] == a and lane[1] != b and self.group_size(lane) > 0 and not any(r[:2] == (a, b) for r in route):
                return lane, route[k + 1:]
        target_id = None
        for lane in route:
            if (lane[0], lane[1]) == (a, b):
                target_id = lane[2]
                break
        if target_id is None and route:
            target_id = min(route[0][2], self.group_size(current) - 1)
        later = self.route_after(b, route)
        if target_id is None or target_id == i:
            return current, later
        step = 1 if target_id > i else -1
        candidate = (a, b, i + step)
        if not self.has_lane(candidate):
            return current, ()
        return candidate, later

    @staticmethod
    def route_after(node: str, route: tuple[LaneIndex, ...]) -> tuple[LaneIndex, ...]:
        """The part of the route that starts at `node` (the end of the lane the ego is on):
        never the lanes behind the ego."""
        for k, lane in enumerate(route):
            if lane[0] == node:
                return route[k:]
        return ()

    def sample_path(
        self,
        start_lane: LaneIndex,
        then: tuple[LaneIndex, ...],
        from_xy: np.ndarray,
        behind_m: float = 10.0,
        ahead_m: float = 120.0,
        step_m: float = 2.0,
        continuous: bool = False,
    ) -> SampledLane:
        """Sample the lane sequence start_lane, then..., continued straight-most, from behind_m
        before the projection of from_xy to ahead_m after it.

        continuous: the path a vehicle can drive without a sideways jump. A lane of `then` that
        does not start at the end node of the one before is skipped, and one that starts more
        than CONTINUITY_TOLERANCE_M from that lane's end gives way to the lane of its own
        segment that starts there, if there is one (a route's lane beside it is reached by a
        lane change once on that segment, `reference_lane`). Why: the exit route begins on the
        exit lane, which starts 4-12 m to the right of the highway lane before it; the
        planners' paths jumped there, and the MPC planned two lane changes as one (exit seed
        258, `full`: from y = 4 m to the exit lane at y = 12 m within 35 m at 10 m/s; one lane
        toward the route, as `reference_lane` means, is y = 8 m). Where no lane of
        the segment starts there (a roundabout's exit leaves the ring 7.7 m from its inner
        lane), the path jumps as before. False (the scenario's route, whose length the metrics
        measure): the lanes as given."""
        sequence = [start_lane]
        lane0 = self.lane(start_lane)
        s0, _ = lane0.local_coordinates(np.asarray(from_xy, dtype=float))
        total = lane0.length - s0
        queue = list(then)
        while total < ahead_m + step_m and len(sequence) < 20:
            if continuous:
                queue = self._continuing(sequence[-1], queue)
            nxt = queue.pop(0) if queue else self.next_lane(sequence[-1])
            if nxt is None or not self.has_lane(nxt):
                break
            sequence.append(nxt)
            total += self.lane(nxt).length
        s_values = np.arange(s0 - behind_m, s0 + ahead_m + 1e-9, step_m)
        offsets = np.concatenate([[0.0], np.cumsum([self.lane(idx).length for idx in sequence[:-1]])])
        seg_of = np.clip(np.searchsorted(offsets, s_values, side="right") - 1, 0, len(sequence) - 1)
        m = s_values.size
        points = np.empty((m, 2))
        heads = np.empty(m)
        widths = np.empty(m)
        limits = np.empty(m)
        left = np.empty(m)
        right = np.empty(m)
        lanes_used = []
        for k in np.unique(seg_of):
            idx = sequence[k]
            lane = self.lane(idx)
            lanes_used.append(idx)
            sel = np.flatnonzero(seg_of == k)
            local = s_values[sel] - offsets[k]
            last = k == len(sequence) - 1
            if type(lane) is StraightLane:
                # The loop below, vectorised (the same arithmetic per sample: start + s direction
                # + 0 lateral, exactly); only samples extrapolated past the last lane's end stay in it.
                inside = ~(last & (local > lane.length))
                points[sel[inside]] = lane.start + local[inside, None] * lane.direction + 0.0 * lane.direction_lateral
                heads[sel[inside]] = lane.heading
                looped = zip(sel[~inside], local[~inside])
            else:
                looped = zip(sel, local)
            for j, ls in looped:
                if last and ls > lane.length:
                    # Straight extrapolation past the end of the known lanes.
                    h = lane.heading_at(lane.length)
                    points[j] = lane.position(lane.length, 0.0) + (ls - lane.length) * np.array([np.cos(h), np.sin(h)])
                else:
                    h = lane.heading_at(max(ls, 0.0))
                    points[j] = lane.position(ls, 0.0)
                heads[j] = h
            widths[sel] = lane.width_at(0.0)
            limits[sel] = lane.speed_limit if lane.speed_limit is not None else self.DEFAULT_SPEED_LIMIT_MPS
            grid, lo, hi = self._edge_profile(idx)
            left[sel] = np.interp(local, grid, lo)
            right[sel] = np.interp(local, grid, hi)
        return SampledLane(
            points=points,
            headings=np.unwrap(heads),
            s=s_values - s0,
            left_edge_m=left,
            right_edge_m=right,
            width_m=widths,
            speed_limit_mps=limits,
            lanes=tuple(lanes_used),
        )

    CONTINUITY_TOLERANCE_M = 1.0  # [m] a lane starting farther than this from the last one's end is a jump

    def _continuing(self, last: LaneIndex, queue: list[LaneIndex]) -> list[LaneIndex]:
        """`queue` (lanes to follow `last`) without its leading lanes that do not start at
        last's end node, its first lane replaced by the lane of that lane's segment that starts
        where `last` ends (within CONTINUITY_TOLERANCE_M), if it does not and one does."""
        queue = list(queue)
        while queue and queue[0][0] != last[1]:
            queue.pop(0)
        if not queue or not self.has_lane(queue[0]):
            return queue
        end = self.lane(last).position(self.lane(last).length, 0.0)
        gap = lambda idx: float(np.hypot(*(self.lane(idx).position(0.0, 0.0) - end)))
        a, b, _ = queue[0]
        if gap(queue[0]) > self.CONTINUITY_TOLERANCE_M:
            best = min(((a, b, j) for j in range(self.group_size(queue[0]))), key=gap)
            if gap(best) <= self.CONTINUITY_TOLERANCE_M:
                queue[0] = best
        return queue

    def _edge_profile(self, index: LaneIndex) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(s grid, left edge, right edge) of one lane, computed once per lane: the distance from
        its centre to the drivable edge on each side, from the lanes whose extent covers that
        cross-section and run the same way (a lane that has not begun yet does not count)."""
        cached = self._edge_cache.get(index)
        if cached is not None:
            return cached
        lane = self.lane(index)
        # Long straight lanes (highway: 10 km) get a coarser grid; junction lanes stay at 2 m.
        step = max(2.0, lane.length / 250.0)
        grid = np.arange(0.0, lane.length + step, step)
        lanes = [ln for to_dict in self.network.graph.values() for ls in to_dict.values() for ln in ls]
        left = np.empty(len(grid))
        right = np.empty(len(grid))
        for n, s_own in enumerate(grid):
            p = lane.position(min(s_own, lane.length), 0.0)
            h = lane.heading_at(min(s_own, lane.length))
            normal = np.array([-np.sin(h), np.cos(h)])  # points to the right (+y for h = 0)
            w_own = lane.width_at(min(s_own, lane.length))
            intervals = []
            for other in lanes:
                s, r = other.local_coordinates(p)
                if not (0.0 <= s <= other.length):
                    continue
                w = other.width_at(s)
                if abs(r) > 4.5 * w or abs(_wrap(other.heading_at(s) - h)) > 0.5:
                    continue
                offset = float(np.dot(other.position(s, 0.0) - p, normal))  # + = lies to the right
                intervals.append((offset - w / 2, offset + w / 2))
            # Drivable only as far as the lanes touch: a parallel lane across grass (the merge
            # on-ramp) is not reachable road.
            lo, hi = -w_own / 2, w_own / 2
            for a_, b_ in sorted(intervals):
                if b_ > hi and a_ <= hi + 0.5:
                    hi = b_
            for a_, b_ in sorted(intervals, key=lambda ab: -ab[1]):
                if a_ < lo and b_ >= lo - 0.5:
                    lo = a_
            left[n], right[n] = -lo, hi
        self._edge_cache[index] = (grid, left, right)
        return self._edge_cache[index]


def vehicle_state_from(vehicle, vehicle_id: int) -> VehicleState:
    """A frozen snapshot of a highway-env vehicle (or static object)."""
    velocity = getattr(vehicle, "velocity", np.zeros(2))
    lane_index = getattr(vehicle, "lane_index", None)
    crashed = bool(getattr(vehicle, "crashed", False))
    on_road = bool(vehicle.on_road) if getattr(vehicle, "lane", None) is not None else False
    return VehicleState(
        vehicle_id=vehicle_id,
        x=float(vehicle.position[0]),
        y=float(vehicle.position[1]),
        heading=float(vehicle.heading),
        speed=float(getattr(vehicle, "speed", 0.0)),
        vx=float(velocity[0]),
        vy=float(velocity[1]),
        length=float(vehicle.LENGTH),
        width=float(vehicle.WIDTH),
        lane_index=tuple(lane_index) if lane_index is not None else None,
        on_road=on_road,
        crashed=crashed,
    )
