"""IDM/MOBIL baseline planner: rule-based longitudinal control with commanded lane changes.

Recipe per frame:
1. lateral target: the reference lane (the command's), unless MOBIL's safety criterion says
   the change is unsafe now; then the current lane (wait for a gap);
2. leaders: obstacles whose forecast lies in the target (and current) lane ahead, plus a
   virtual stop before any predicted crossing conflict;
3. roll the kinematic bicycle forward 3 s: IDM acceleration against the forecast leaders,
   pure-pursuit steering on the target lane, speed capped by curvature and the speed limit.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from planner.path_tracking import path_tracking_steering
from planner.types import (
    EgoState,
    LanePath,
    PlanningInput,
    PlanResult,
    PlanStats,
    PlanStatus,
    Trajectory,
    braking_trajectory,
)


@dataclass(frozen=True)
class IdmConfig:
    """IDM (Treiber) and MOBIL parameters. Units: m, s, m/s, m/s^2."""

    cruise_speed_mps: float = 25.0
    time_headway_s: float = 1.5
    min_gap_m: float = 4.0
    accel_max_mps2: float = 2.0
    comfort_decel_mps2: float = 3.0
    brake_max_mps2: float = 5.0
    delta: float = 4.0
    safe_decel_mps2: float = 3.0  # MOBIL safety: the new follower may brake at most this much
    lateral_accel_max_mps2: float = 2.5  # caps speed in curves
    horizon_s: float = 3.0
    dt_s: float = 0.1
    lateral_gain: float = 0.6  # Stanley-style lateral feedback of the path tracking [1/s]
    steer_max_rad: float = 0.6  # keeps lane changes and corrections gentle [rad]
    conflict_radius_m: float = 3.2

    def __post_init__(self) -> None:
        for name, value in self.__dict__.items():
            if not (isinstance(value, (int, float)) and value > 0):
                raise ValueError(f"idm.{name} must be a positive number; got {value!r}")


class IdmPlanner:
    """Implements planner.types.Planner."""

    name = "idm"

    def __init__(self, config: IdmConfig | None = None) -> None:
        self.config = config or IdmConfig()

    def reset(self) -> None:
        pass

    # ---- IDM ------------------------------------------------------------------------------
    def _idm_accel(self, v: float, v0: float, gap: float | None, v_lead: float) -> float:
        c = self.config
        free = 1.0 - (max(v, 0.0) / max(v0, 0.1)) ** c.delta
        if gap is None:
            return c.accel_max_mps2 * free
        s_star = c.min_gap_m + max(v * c.time_headway_s + v * (v - v_lead) / (2 * np.sqrt(c.accel_max_mps2 * c.comfort_decel_mps2)), 0.0)
        return c.accel_max_mps2 * (free - (s_star / max(gap, 0.1)) ** 2)

    @staticmethod
    def _lane_occupants(path: LanePath, xy: np.ndarray, margin: float = 0.4) -> tuple[np.ndarray, np.ndarray]:
        """For obstacle positions xy (P, 2): whether each lies in the lane (P,) and its arc length (P,)."""
        if xy.size == 0:
            return np.zeros(0, dtype=bool), np.zeros(0)
        s, lat, width = path.project_many(xy)
        inside = (np.abs(lat) < 0.5 * width + margin) & (s >= path.s[0]) & (s <= path.s[-1])
        return inside, s

    @staticmethod
    def _positions_at(obstacles, t_s: float) -> np.ndarray:
        if not obstacles:
            return np.zeros((0, 2))
        return np.array([
            ob.forecasts[0].position_at(t_s, np.array([ob.x, ob.y])) if ob.forecasts else np.array([ob.x + ob.vx * t_s, ob.y + ob.vy * t_s])
            for ob in obstacles
        ])

    def _leader(self, path: LanePath, ego_s: float, obstacles, t_s: float, ego_xy: np.ndarray) -> tuple[float | None, float]:
        """(bumper gap [m], leader speed [m/s]) of the nearest obstacle ahead on `path` at time t_s."""
        inside, s = self._lane_occupants(path, self._positions_at(obstacles, t_s))
        ahead = np.flatnonzero(inside & (s > ego_s))
        if ahead.size == 0:
            return None, 0.0
        lengths = np.array([obstacles[k].length for k in ahead])
        gaps = s[ahead] - ego_s - 0.5 * (lengths + 5.0)
        j = int(np.argmin(gaps))
        return float(gaps[j]), obstacles[ahead[j]].speed

    def _follower(self, path: LanePath, ego_s: float, obstacles) -> tuple[float | None, float]:
        inside, s = self._lane_occupants(path, self._positions_at(obstacles, 0.0))
        behind = np.flatnonzero(inside & (s < ego_s))
        if behind.size == 0:
            return None, 0.0
        lengths = np.array([obstacles[k].length for k in behind])
        gaps = ego_s - s[behind] - 0.5 * (lengths + 5.0)
        j = int(np.argmin(gaps))
        return float(gaps[j]), obstacles[behind[j]].speed

    def _change_is_safe(self, pin: PlanningInput) -> bool:
        c = self.config
        ego = pin.ego
        ego_s, _, _ = pin.reference.project(np.array([ego.x, ego.y]))
        gap_f, v_f = self._follower(pin.reference, ego_s, pin.obstacles)
        if gap_f is not None:
            if gap_f < 2.0:
                return False
            # MOBIL: the new follower's IDM deceleration with the ego as its leader.
            a_new = self._idm_accel(v_f, c.cruise_speed_mps, gap_f, ego.speed)
            if a_new < -c.safe_decel_mps2:
                return False
        gap_l, v_l = self._leader(pin.reference, ego_s, pin.obstacles, 0.0, np.array([ego.x, ego.y]))
        if gap_l is not None and gap_l < max(3.0, 0.4 * ego.speed) and v_l < ego.speed + 1.0:
            return False
        return True

    # ---- planning -------------------------------------------------------------------------
    def plan(self, pin: PlanningInput) -> PlanResult:
        c = self.config
        ego = pin.ego
        if not ego.is_finite():
            return PlanResult(PlanStatus.INVALID_INPUT, braking_trajectory(ego, c.horizon_s, c.dt_s), PlanStats(reason="non-finite ego state", solver="idm"))
        obstacles = tuple(ob for ob in pin.obstacles if ob.is_finite())
        changing = pin.reference is not pin.current_lane and not np.allclose(pin.reference.points[0], pin.current_lane.points[0])
        target = pin.reference
        reason = ""
        if changing and not self._change_is_safe(pin):
            target = pin.current_lane
            reason = "lane change deferred: unsafe gap"
        traj = self._rollout(ego, target, pin.current_lane if changing else None, obstacles)
        stop_s = self._conflict_time(traj, obstacles)
        if stop_s is not None:
            traj = self._rollout(ego, target, pin.current_lane if changing else None, obstacles, stop_at_time=stop_s, reference_traj=traj)
            reason = (reason + "; " if reason else "") + "yielding to a predicted crossing conflict"
        return PlanResult(PlanStatus.OK, traj, PlanStats(iterations=1, reason=reason, solver="idm"))

    def _speed_cap(self, path: LanePath, s: float, v: float) -> float:
        c = self.config
        # Curvature over the next ~2 s of travel limits speed (a_lat = v^2 kappa).
        look = np.linspace(s, s + max(10.0, 2.0 * v), 8)
        heads = np.interp(look, path.s, np.unwrap(path.headings))
        kappa = np.max(np.abs(np.diff(heads)) / np.maximum(np.diff(look), 1e-3)) if look.size > 1 else 0.0
        v_curve = np.sqrt(c.lateral_accel_max_mps2 / max(kappa, 1e-4))
        limit = float(np.interp(s + v, path.s, path.speed_limit_mps))
        return float(min(c.cruise_speed_mps, limit, v_curve))

    def _rollout(self, ego: EgoState, target: LanePath, current: LanePath | None, obstacles, stop_at_time: float | None = None, reference_traj: Trajectory | None = None) -> Trajectory:
        c = self.config
        n = int(round(c.horizon_s / c.dt_s))
        x, y, h, v = ego.x, ego.y, ego.heading, max(ego.speed, 0.0)
        xs, ys, hs, vs, accs, steers = [x], [y], [h], [v], [], []
        stop_s_along = None
        if stop_at_time is not None and reference_traj is not None:
            # Stop a car length before where the ego would be at the conflict time.
            k = int(min(round(stop_at_time / c.dt_s), n))
            seg = np.hypot(np.diff(reference_traj.x[: k + 1]), np.diff(reference_traj.y[: k + 1]))
            stop_s_along = max(float(np.sum(seg)) - 6.0, 0.0)
        travelled = 0.0
        for k in range(n):
            t = k * c.dt_s
            xy = np.array([x, y])
            s, _, _ = target.project(xy)
            v0 = self._speed_cap(target, s, v)
            gap, v_lead = self._leader(target, s, obstacles, t, xy)
            a = self._idm_accel(v, v0, gap, v_lead)
            if current is not None:
                s_c, _, _ = current.project(xy)
                gap_c, v_c = self._leader(current, s_c, obstacles, t, xy)
                if gap_c is not None:
                    a = min(a, self._idm_accel(v, v0, gap_c, v_c))
            if stop_s_along is not None:
                a = min(a, self._idm_accel(v, v0, max(stop_s_along - travelled, 0.1), 0.0))
            a = float(np.clip(a, -c.brake_max_mps2, c.accel_max_mps2))
            a = max(a, -v / c.dt_s)
            delta = path_tracking_steering(target.points, target.headings, target.s, x, y, h, v, lateral_gain=c.lateral_gain)
            delta = float(np.clip(delta, -c.steer_max_rad, c.steer_max_rad))
            beta = np.arctan(0.5 * np.tan(delta))
            x += v * np.cos(h + beta) * c.dt_s
            y += v * np.sin(h + beta) * c.dt_s
            h += v * np.sin(beta) / 2.5 * c.dt_s
            travelled += v * c.dt_s
            v = max(v + a * c.dt_s, 0.0)
            xs.append(x)
            ys.append(y)
            hs.append(h)
            vs.append(v)
            accs.append(a)
            steers.append(delta)
        accs.append(accs[-1])
        steers.append(steers[-1])
        t = c.dt_s * np.arange(n + 1)
        return Trajectory(t, np.array(xs), np.array(ys), np.array(hs), np.array(vs), np.array(accs), np.array(steers))

    def _conflict_time(self, traj: Trajectory, obstacles) -> float | None:
        """Earliest time the rolled-out ego comes within conflict_radius of an obstacle's forecast
        that is not simply a leader in our lane (those IDM already handles)."""
        c = self.config
        first = None
        for ob in obstacles:
            start = np.array([ob.x, ob.y])
            rel_heading = abs(((ob.heading - traj.heading[0]) + np.pi) % (2 * np.pi) - np.pi)
            if rel_heading < 0.3:
                continue  # same direction: car following, not a crossing
            for k in range(1, traj.t_s.size):
                t = traj.t_s[k]
                p = ob.forecasts[0].position_at(t, start) if ob.forecasts else start + t * np.array([ob.vx, ob.vy])
                if np.hypot(traj.x[k] - p[0], traj.y[k] - p[1]) < c.conflict_radius_m + 0.5 * (ob.length - 5.0):
                    if first is None or t < first:
                        first = t
                    break
        return first
