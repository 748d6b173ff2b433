"""Trajectory tracking: turn a planned trajectory into (acceleration, steering) for one frame.

Pure pursuit on the planned path for steering (with the simulator's slip-angle model inverted),
feed-forward acceleration plus proportional speed feedback for throttle. Stateless.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from planner.types import EgoState, Trajectory

WHEELBASE_M = 5.0  # highway-env: LENGTH, centre of gravity at mid-length


@dataclass(frozen=True)
class ControllerConfig:
    """lookahead = max(min_lookahead_m, lookahead_time_s * speed); speed_gain [1/s];
    limits as the simulator's ranges [m/s^2], [rad]; lateral_accel_max_mps2 [m/s^2]: the
    steering command is capped so that its steady turn at the current speed stays within it
    (the MPC plans within the same limit; see `steering_limit_for_lateral_accel`)."""

    min_lookahead_m: float = 6.0
    lookahead_time_s: float = 0.9
    speed_gain: float = 1.5
    accel_max_mps2: float = 5.0
    steer_max_rad: float = float(np.pi / 4)
    lateral_accel_max_mps2: float = 8.0
    # [rad/s] how fast the command may move from the steering applied last frame (inf: no
    # limit, the default). Off by default: measured on `full`, highway-dense seeds 0-9 and
    # then all scenarios of seeds 0-9 (docs/history.md, stop 20).
    steer_rate_max_radps: float = float("inf")

    def __post_init__(self) -> None:
        for name in ("min_lookahead_m", "lookahead_time_s", "speed_gain", "accel_max_mps2", "steer_max_rad", "lateral_accel_max_mps2",
                     "steer_rate_max_radps"):
            if not getattr(self, name) > 0:
                raise ValueError(f"controller.{name} must be a number > 0; got {getattr(self, name)!r}")


def steering_for_curvature(curvature, wheelbase: float = WHEELBASE_M):
    """Front-wheel angle [rad] whose steady-state path curvature [1/m] is `curvature` under
    highway-env's model: yaw rate = v sin(beta) / (L/2), path heading psi + beta, beta = atan(tan(delta)/2).
    For the CoG path, curvature = 2 sin(beta) / L, so beta = asin(kappa L / 2), delta = atan(2 tan beta).
    A float for a float, an array for an array."""
    s = np.clip(np.asarray(curvature, dtype=float) * wheelbase / 2.0, -0.99, 0.99)
    steer = np.arctan(2.0 * np.tan(np.arcsin(s)))
    return float(steer) if steer.ndim == 0 else steer


def steering_limit_for_lateral_accel(speed, lateral_accel_max: float, wheelbase: float = WHEELBASE_M,
                                     steer_max: float = float(np.pi / 4)):
    """Largest |front-wheel angle| [rad] whose steady turn at `speed` [m/s] has lateral
    acceleration v^2 * curvature <= lateral_accel_max [m/s^2], capped at steer_max: the
    steering of curvature lateral_accel_max / v^2 (`steering_for_curvature`, highway-env's
    model). At standstill: steer_max. A float for a float, an array for an array."""
    v2 = np.maximum(np.asarray(speed, dtype=float), 0.0) ** 2
    steer = np.minimum(steering_for_curvature(lateral_accel_max / np.maximum(v2, 1e-9), wheelbase), steer_max)
    return float(steer) if steer.ndim == 0 else steer


def pure_pursuit_steering(x: float, y: float, heading: float, target_xy: np.ndarray) -> float:
    """Steering that drives the CoG on a circular arc through target_xy."""
    dx, dy = target_xy[0] - x, target_xy[1] - y
    c, s = np.cos(heading), np.sin(heading)
    local_x = c * dx + s * dy
    local_y = -s * dx + c * dy
    dist2 = max(local_x * local_x + local_y * local_y, 1e-6)
    curvature = 2.0 * local_y / dist2
    return steering_for_curvature(curvature)


MAX_CUT_M = 0.3  # largest corner cut pure pursuit may make on a curve [m]
MIN_CAPPED_LOOKAHEAD_M = 2.5


def curvature_capped_lookahead(lookahead_m: float, headings: np.ndarray, arc_m: np.ndarray) -> float:
    """Shorten the lookahead on curves: pure pursuit cuts a curve of radius R by about
    L^2 / (8 R), so L <= sqrt(8 R MAX_CUT_M) keeps the ego within MAX_CUT_M of the path."""
    if arc_m[-1] < 1e-3 or headings.size < 3:
        return lookahead_m
    window = arc_m <= lookahead_m + 1e-9
    if window.sum() < 2:
        return lookahead_m
    h = np.unwrap(headings[window])
    span = max(arc_m[window][-1] - arc_m[window][0], 1e-3)
    kappa = float(np.max(np.abs(np.diff(h)) / np.maximum(np.diff(arc_m[window]), 1e-3))) if h.size > 1 else abs(h[-1] - h[0]) / span
    if kappa < 1e-4:
        return lookahead_m
    return float(np.clip(np.sqrt(8.0 * MAX_CUT_M / kappa), MIN_CAPPED_LOOKAHEAD_M, lookahead_m))


class TrajectoryController:
    """Tracks a Trajectory: `control(ego, trajectory) -> (acceleration [m/s^2], steering [rad])`."""

    def __init__(self, config: ControllerConfig | None = None) -> None:
        self.config = config or ControllerConfig()

    def control(self, ego: EgoState, trajectory: Trajectory, interval_feedforward: bool = False) -> tuple[float, float]:
        """(acceleration [m/s^2], steering [rad]): `acceleration` and `pursuit_steering`."""
        return self.acceleration(ego, trajectory, interval_feedforward), self.pursuit_steering(ego, trajectory)

    def pursuit_steering(self, ego: EgoState, trajectory: Trajectory) -> float:
        """Pure pursuit on the trajectory's path, within `limit_steering` [rad]."""
        cfg = self.config
        pts = np.stack([trajectory.x, trajectory.y], axis=1)
        # Target: the first trajectory point beyond the lookahead distance along the path.
        seg = np.linalg.norm(np.diff(pts, axis=0), axis=1)
        arc = np.concatenate([[0.0], np.cumsum(seg)])
        lookahead = curvature_capped_lookahead(max(cfg.min_lookahead_m, cfg.lookahead_time_s * max(ego.speed, 0.0)), trajectory.heading, arc)
        if arc[-1] < 1e-3:
            steer = 0.0
        else:
            if arc[-1] < lookahead:
                # A short (slow) plan: aim past its end along its final heading.
                extra = lookahead - arc[-1]
                target = pts[-1] + extra * np.array([np.cos(trajectory.heading[-1]), np.sin(trajectory.heading[-1])])
            else:
                target = np.array([np.interp(lookahead, arc, pts[:, 0]), np.interp(lookahead, arc, pts[:, 1])])
            steer = pure_pursuit_steering(ego.x, ego.y, ego.heading, target)
        return self.limit_steering(steer, ego.speed, ego.steering, trajectory.dt_s)

    def acceleration(self, ego: EgoState, trajectory: Trajectory, interval_feedforward: bool = False) -> float:
        """interval_feedforward: feed forward the plan's mean acceleration over its first
        interval, (v(dt) - v(0)) / dt, and correct the speed error at t = 0. Use it for plans
        that start at the vehicle's current acceleration (ruckig-smoothed plans do): there the
        default form (first-sample acceleration + speed error one step ahead) feeds the last
        command back with gain 1 + speed_gain * dt > 1, and the acceleration runs away
        exponentially (measured: 0.4 -> 2.6 m/s^2 in 2 s with a plan asking for less)."""
        cfg = self.config
        dt = trajectory.dt_s
        # Feed-forward the planned acceleration of the next interval, correct the speed error one step ahead.
        v_ref = float(np.interp(dt, trajectory.t_s, trajectory.speed))
        if interval_feedforward:
            a_ff = (v_ref - float(trajectory.speed[0])) / dt
            accel = a_ff + cfg.speed_gain * (float(trajectory.speed[0]) - ego.speed)
        else:
            a_ff = float(trajectory.acceleration[0])
            accel = a_ff + cfg.speed_gain * (v_ref - ego.speed)
        return float(np.clip(accel, -cfg.accel_max_mps2, cfg.accel_max_mps2))

    def limit_steering(self, steer: float, speed: float, previous: float | None = None, dt_s: float = 0.1) -> float:
        """steer [rad] clipped to the simulator's range, to the lateral-acceleration limit at
        speed [m/s] and, given the steering applied last frame (previous [rad], dt_s [s] ago),
        to steer_rate_max_radps. Why the lateral cap: pure pursuit toward a path point off to
        the side commands the simulator's full 0.79 rad at 20 m/s (~40 m/s^2) and the ego
        spins (measured). Why the rate limit: at 7 m/s pure pursuit went 0.01 -> 0.69 rad in
        0.3 s on a plan whose own steering moved 0.03 rad per frame (highway-dense seed 9)."""
        cfg = self.config
        cap = steering_limit_for_lateral_accel(speed, cfg.lateral_accel_max_mps2, WHEELBASE_M, cfg.steer_max_rad)
        if previous is not None and np.isfinite(cfg.steer_rate_max_radps) and np.isfinite(previous):
            step = cfg.steer_rate_max_radps * dt_s
            steer = float(np.clip(steer, previous - step, previous + step))
        return float(np.clip(steer, -cap, cap))
