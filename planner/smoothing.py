"""ruckig smoothing: make a planned trajectory jerk- and acceleration-limited.

Recipe (one call per frame, ~0.3 ms for a 3 s plan at 0.1 s):
1. arc length and curvature of the planned path;
2. a speed target per sample: the planned speed, capped where the curvature would exceed the
   lateral-acceleration or yaw-rate limit (that is how the lateral limits are enforced);
3. longitudinal motion: from the current (speed, acceleration), one offline ruckig
   `calculate` per sample (velocity interface, no waypoints: the community build would send
   those to a remote service) toward the next sample's target, read at dt. Every ruckig
   trajectory respects the acceleration and jerk limits throughout, so the chained profile
   does too;
4. re-time the planned path with the smoothed arc length: positions, headings and steering
   come from the plan's geometry at the new arc lengths.

The result is typed: a status (OK, LIMITED when the plan broke a limit and the smoothed motion
departs from it by more than the tolerance, INVALID_INPUT, RUCKIG_ERROR), the trajectory and
stats. On INVALID_INPUT / RUCKIG_ERROR the input trajectory is returned unchanged.
"""

from __future__ import annotations

import enum
import math
import time
from dataclasses import dataclass

import numpy as np
from ruckig import ControlInterface, InputParameter, Result, Ruckig
from ruckig import Trajectory as RuckigTrajectory

from planner.config import SmootherConfig
from planner.types import Trajectory


class SmoothingStatus(str, enum.Enum):
    OK = "ok"
    LIMITED = "limited"  # the plan broke a comfort limit; the smoothed motion departs from it
    INVALID_INPUT = "invalid_input"  # non-finite trajectory: returned unchanged
    RUCKIG_ERROR = "ruckig_error"  # ruckig refused an input: trajectory returned unchanged


@dataclass(frozen=True)
class SmoothingStats:
    """time_ms [ms]; max_deviation_m [m]: largest distance between the smoothed and the planned
    position at the same time; max_speed_change_mps [m/s]; speed_capped: whether curvature
    capped the speed anywhere; reason: why not OK."""

    time_ms: float
    max_deviation_m: float = 0.0
    max_speed_change_mps: float = 0.0
    speed_capped: bool = False
    reason: str = ""


@dataclass(frozen=True)
class SmoothingResult:
    status: SmoothingStatus
    trajectory: Trajectory
    stats: SmoothingStats


class TrajectorySmoother:
    """`smooth(trajectory, current_accel=None) -> SmoothingResult`. Holds only reusable ruckig
    objects (no state between calls). current_accel [m/s^2]: the acceleration the vehicle has
    now (defaults to the plan's first); it is clipped into the limits first."""

    def __init__(self, config: SmootherConfig | None = None) -> None:
        self.config = config if config is not None else SmootherConfig()
        self._otg = Ruckig(1)
        self._inp = InputParameter(1)
        self._traj = RuckigTrajectory(1)
        c = self.config
        self._inp.control_interface = ControlInterface.Velocity
        self._inp.max_acceleration = [c.accel_max_mps2]
        self._inp.min_acceleration = [c.accel_min_mps2]
        self._inp.max_jerk = [c.jerk_max_mps3]
        self._inp.max_velocity = [c.speed_max_mps]  # unused by the velocity interface, but validated
        self._inp.target_acceleration = [0.0]

    def smooth(self, trajectory: Trajectory, current_accel: float | None = None) -> SmoothingResult:
        t0 = time.perf_counter()
        c = self.config
        if not trajectory.is_finite() or not np.all(np.isfinite(trajectory.t_s)):
            return SmoothingResult(SmoothingStatus.INVALID_INPUT, trajectory,
                                   SmoothingStats(1e3 * (time.perf_counter() - t0), reason="trajectory is not finite"))
        traj = trajectory
        m = traj.t_s.size
        dt_arr = np.diff(traj.t_s)
        if np.any(dt_arr <= 0):
            return SmoothingResult(SmoothingStatus.INVALID_INPUT, traj,
                                   SmoothingStats(1e3 * (time.perf_counter() - t0), reason="t_s not increasing"))

        # 1. path geometry
        xy = np.stack([traj.x, traj.y], axis=-1)
        seg = np.hypot(*np.diff(xy, axis=0).T)
        s_path = np.concatenate([[0.0], np.cumsum(seg)])
        head = np.unwrap(traj.heading)
        kappa = np.zeros(m)
        kappa[:-1] = np.abs(np.diff(head)) / np.maximum(seg, 1e-6)
        kappa[:-1][seg < 1e-3] = 0.0  # standing still: no curvature to speak of
        kappa[-1] = kappa[-2]
        # 2. speed targets
        with np.errstate(divide="ignore", over="ignore"):
            cap = np.minimum(np.sqrt(c.lat_accel_max_mps2 / kappa), c.yaw_rate_max_radps / kappa)
        cap = np.minimum(cap, c.speed_max_mps)
        v_target = np.clip(np.minimum(traj.speed, cap), 0.0, None)
        speed_capped = bool(np.any(traj.speed > cap + 1e-6))

        # 3. longitudinal motion, one ruckig calculate per sample
        v = max(float(traj.speed[0]), 0.0)
        a0 = float(traj.acceleration[0]) if current_accel is None or not math.isfinite(current_accel) else float(current_accel)
        a = min(max(a0, c.accel_min_mps2), c.accel_max_mps2)
        if a < 0.0:
            # A jerk-limited stop from (v, a < 0) needs v >= a^2 / (2 j_max); a slower car cannot
            # be decelerating that hard (the simulator holds it at 0), so the initial deceleration
            # is reduced to the largest one that can still come to rest without reversing.
            a = max(a, -math.sqrt(2.0 * c.jerk_max_mps3 * v))
        inp, otg, rtraj = self._inp, self._otg, self._traj
        s_new = np.zeros(m)
        v_new = np.zeros(m)
        a_new = np.zeros(m)
        v_new[0], a_new[0] = v, a
        for k in range(m - 1):
            dt = float(dt_arr[k])
            inp.current_position = [0.0]
            inp.current_velocity = [v]
            inp.current_acceleration = [a]
            inp.target_velocity = [float(v_target[k + 1])]
            res = otg.calculate(inp, rtraj)
            if res not in (Result.Working, Result.Finished):
                return SmoothingResult(SmoothingStatus.RUCKIG_ERROR, traj,
                                       SmoothingStats(1e3 * (time.perf_counter() - t0), reason=f"ruckig {res} at sample {k}"))
            p_k, v_k, a_k = rtraj.at_time(min(dt, rtraj.duration))
            ds = p_k[0]
            if rtraj.duration < dt:
                ds += v_k[0] * (dt - rtraj.duration)  # target reached: cruise for the rest
            v, a = v_k[0], a_k[0]
            if v < 0.0:
                # Stopping: the jerk limit can carry the speed slightly below 0; a car stays put.
                ds, v, a = max(ds, 0.0), 0.0, 0.0
            s_new[k + 1] = s_new[k] + ds
            v_new[k + 1], a_new[k + 1] = v, a

        # 4. re-time the path
        x_new, y_new, h_new, d_new = _along(s_new, s_path, xy, head, traj.steering)
        out = Trajectory(traj.t_s.copy(), x_new, y_new, h_new, v_new, a_new, d_new)
        dev = float(np.max(np.hypot(x_new - traj.x, y_new - traj.y)))
        dv = float(np.max(np.abs(v_new - traj.speed)))
        status = SmoothingStatus.LIMITED if dev > c.deviation_tol_m else SmoothingStatus.OK
        reason = f"smoothed path departs {dev:.2f} m from the plan" if status is SmoothingStatus.LIMITED else ""
        return SmoothingResult(status, out, SmoothingStats(1e3 * (time.perf_counter() - t0), dev, dv, speed_capped, reason))


def _along(s_query: np.ndarray, s_path: np.ndarray, xy: np.ndarray, head: np.ndarray, steer: np.ndarray):
    """Positions, headings, steering at arc lengths s_query on the polyline (s_path, xy);
    straight extrapolation along the final heading beyond its end."""
    # np.interp needs increasing abscissae: drop repeated arc lengths (standing still).
    keep = np.concatenate([[True], np.diff(s_path) > 1e-9])
    sp, pts, hd, st = s_path[keep], xy[keep], head[keep], steer[keep]
    if sp.size < 2:
        n = s_query.size
        x = pts[0, 0] + s_query * math.cos(hd[0])
        y = pts[0, 1] + s_query * math.sin(hd[0])
        return x, y, np.full(n, hd[0]), np.full(n, st[0])
    x = np.interp(s_query, sp, pts[:, 0])
    y = np.interp(s_query, sp, pts[:, 1])
    h = np.interp(s_query, sp, hd)
    d = np.interp(s_query, sp, st)
    beyond = s_query > sp[-1]
    if np.any(beyond):
        extra = s_query[beyond] - sp[-1]
        x[beyond] = pts[-1, 0] + extra * math.cos(hd[-1])
        y[beyond] = pts[-1, 1] + extra * math.sin(hd[-1])
    return x, y, h, d
