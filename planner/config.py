"""Typed, validated configuration of the MPC planner and the ruckig smoother.

Frozen dataclasses whose fields are floats, ints, strs, bools, a dict[str, float] of cost
weights and nested dataclasses, so a generic TOML loader can build them; `from_dict` here
does the same for this package alone and rejects unknown keys by their dotted name.
Every value is checked in `__post_init__`; a bad one raises ValueError naming the field.
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping, TypeVar, get_type_hints

from planner.costs import validate_weights

# highway-env's ContinuousAction ranges: the planner can never ask for more than these.
SIM_ACCEL_LIMIT_MPS2 = 5.0
SIM_STEER_LIMIT_RAD = math.pi / 4

SOLVERS = ("sqp_osqp", "ipopt")


def _check(cond: bool, name: str, msg: str) -> None:
    if not cond:
        raise ValueError(f"{name}: {msg}")


def _finite(value: Any) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)


def _positive(obj: Any, *names: str, prefix: str) -> None:
    for n in names:
        v = getattr(obj, n)
        _check(_finite(v) and v > 0, f"{prefix}{n}", f"must be a finite number > 0; got {v!r}")


def _non_negative(obj: Any, *names: str, prefix: str) -> None:
    for n in names:
        v = getattr(obj, n)
        _check(_finite(v) and v >= 0, f"{prefix}{n}", f"must be a finite number >= 0; got {v!r}")


@dataclass(frozen=True)
class MpcLimits:
    """Input bounds and rate limits; defaults are the simulator's ranges.

    accel_min_mps2 / accel_max_mps2 [m/s^2] within +-5 (highway-env); steer_max_rad [rad]
    <= pi/4; jerk_max_mps3 [m/s^3] bounds |da/dt|; steer_rate_max_radps [rad/s] bounds
    |d delta/dt|; speed_max_mps [m/s] (speed >= 0 always); lateral_accel_max_mps2 [m/s^2]
    caps the steering per stage at a speed fixed before the solve (planner.mpc._steer_limits
    and build_problem say which; a plan faster than it can exceed the limit somewhat): ~0.8 g,
    what a dry road gives a tyre.
    """

    accel_min_mps2: float = -SIM_ACCEL_LIMIT_MPS2
    accel_max_mps2: float = SIM_ACCEL_LIMIT_MPS2
    steer_max_rad: float = SIM_STEER_LIMIT_RAD
    jerk_max_mps3: float = 10.0
    steer_rate_max_radps: float = 0.5
    speed_max_mps: float = 40.0
    lateral_accel_max_mps2: float = 8.0

    def __post_init__(self) -> None:
        p = ""  # from_dict prefixes the section path
        _check(_finite(self.accel_min_mps2) and -SIM_ACCEL_LIMIT_MPS2 <= self.accel_min_mps2 < 0, p + "accel_min_mps2",
               f"must be in [-{SIM_ACCEL_LIMIT_MPS2}, 0); got {self.accel_min_mps2!r}")
        _check(_finite(self.accel_max_mps2) and 0 < self.accel_max_mps2 <= SIM_ACCEL_LIMIT_MPS2, p + "accel_max_mps2",
               f"must be in (0, {SIM_ACCEL_LIMIT_MPS2}]; got {self.accel_max_mps2!r}")
        _check(_finite(self.steer_max_rad) and 0 < self.steer_max_rad <= SIM_STEER_LIMIT_RAD + 1e-12, p + "steer_max_rad",
               f"must be in (0, pi/4]; got {self.steer_max_rad!r}")
        _positive(self, "jerk_max_mps3", "steer_rate_max_radps", "speed_max_mps", "lateral_accel_max_mps2", prefix=p)


@dataclass(frozen=True)
class ClearanceConfig:
    """Obstacle keep-out ellipses and road-edge margins.

    Each obstacle-forecast pair gets a keep-out superellipse (exponent 4) around its predicted
    centre, aligned with its heading, that contains the Minkowski sum of both boxes
    (semi-axes 2**0.25 x the sums of half-sizes, grown for the cars' relative heading with
    oriented_extents, see below) plus margins: margin_long_m [m] at both ends, and a
    headway on the end facing the ego: headway_s x ego speed [m] behind a car ahead of the ego,
    headway_s / 2 x its speed in front of a car behind it; margin_lat_m [m] across.
    headway_speed: which ego speed the headway behind a car ahead scales with: "current" (the
    speed now, for the whole horizon; the default) or "plan" (the plan's own speed at each
    stage, so a plan that slows down behind a car needs less room). With "current" a plan
    that stops behind a standing car inside that room pays more than one driving through it
    (see planner.mpc); "plan" fixes that in isolation, but `mpc-gt` crashed in 7 of 80
    episodes against 3 with it (seeds 0-9, more at the junctions), so it stays off. max_slots: how many obstacle-forecast pairs the QP has room for (a fixed
    sparsity pattern needs a fixed number); range_m [m]: pairs farther than this from the
    nominal ego motion at every step are ignored. edge_margin_m [m]: distance kept from the road
    edge by the ego's side.
    """

    max_slots: int = 6
    range_m: float = 60.0
    margin_long_m: float = 1.0
    margin_lat_m: float = 0.3
    headway_s: float = 0.8
    edge_margin_m: float = 0.2
    headway_speed: str = "current"
    # oriented_extents: size each keep-out for the two cars' relative heading as well. The sums
    # of half-sizes fit two cars pointing the same way only: across a car crossing at 90 degrees
    # the keep-out is 2.4 m where the cars touch at 3.5 m (stop 38), and `mpc-gt` crept into
    # standing crossing cars at junctions, touching at 3.7-3.8 m centre distance
    # (intersection-straight 472 and 479, stop 43). On: the extents of the ego's box turned by the
    # relative heading (the reference's heading at the stage of closest nominal approach against
    # the forecast's heading there) along and across the obstacle, each never below the sum of
    # half-sizes (grow only: no keep-out gets smaller than before). On since stop 43, by a rule
    # written before its runs (README "Measured results"): summed over `mpc-gt` (160 paired
    # episodes, seeds 470-489) and `full` (80, seeds 470-479) 6 crashes against 12, route
    # completion -0.001 and -0.006; `mpc-gt`'s intersection-straight crashes 4 -> 0.
    oriented_extents: bool = True

    def __post_init__(self) -> None:
        p = ""  # from_dict prefixes the section path
        _check(self.headway_speed in ("plan", "current"), p + "headway_speed",
               f"must be 'plan' or 'current'; got {self.headway_speed!r}")
        _check(isinstance(self.oriented_extents, bool), p + "oriented_extents",
               f"must be true or false; got {self.oriented_extents!r}")
        _check(isinstance(self.max_slots, int) and not isinstance(self.max_slots, bool) and 1 <= self.max_slots <= 32,
               p + "max_slots", f"must be an int in [1, 32]; got {self.max_slots!r}")
        _positive(self, "range_m", prefix=p)
        _non_negative(self, "margin_long_m", "margin_lat_m", "headway_s", "edge_margin_m", prefix=p)


@dataclass(frozen=True)
class SolverConfig:
    """Which solver and how hard it tries.

    name: "sqp_osqp" (default) or "ipopt" (the reference). sqp_iterations: most SQP
    iterations per plan; sqp_tol: stop when the step's largest entry is below this;
    sqp_ftol: ... or when an accepted step lowers the objective by less than this fraction of
    |objective|. Measured on the 160 recorded bench problems (with the feedback warm start of
    planner.mpc): 4 iterations / ftol 1e-6 ran every plan to the cap, and a long tail needs
    more; 6 / 3e-4 stops most plans after 2-3 iterations, lets the tail go on, and kept every
    problem within 1% of IPOPT (1e-3: one above 1%).
    time_budget_ms [ms]: with enforce_time_budget, a solve that takes longer is discarded
    (fallback) and the SQP stops iterating once over it; without (the default), the work per
    plan is bounded deterministically by sqp_iterations x osqp_max_iter, an overrun is reported
    in the stats ("over the time budget (not enforced)") and the plan is used, so the same seed
    gives the same closed-loop run however loaded the machine is.
    osqp_*: OSQP's tolerances and iteration cap. ipopt_tol / ipopt_max_iter: IPOPT's.
    max_violation: a solution whose largest constraint violation exceeds this is rejected.
    compile_functions: compile the SQP's CasADi functions to C (cached on disk by source hash,
    ~5 s the first time; falls back to the interpreter without a C compiler).
    """

    name: str = "sqp_osqp"
    sqp_iterations: int = 6
    sqp_tol: float = 1e-3
    sqp_ftol: float = 3e-4
    time_budget_ms: float = 100.0
    enforce_time_budget: bool = False
    # OSQP's default 1e-3: every QP answer is only a step the merit check tests, so a tighter
    # QP buys nothing (measured on 320 recorded problems: 2.4x fewer ADMM iterations than 1e-4,
    # same objectives); the cap bounds a frame's work (an unfinished QP step is still tested): 100 vs
    # 300 measured 3.8x vs 2.8x p95 speedup over IPOPT with a lower objective gap (p95 0.65%).
    osqp_eps_abs: float = 1e-3
    osqp_eps_rel: float = 1e-3
    osqp_max_iter: int = 100
    # ADMM relaxation and how often OSQP checks termination: 1.8 / every 10 iterations (OSQP's
    # defaults 1.6 / 25; this planner had 1.6 / 5) measured on the 160 recorded bench problems:
    # median solve 3.8 -> 3.6 ms, p95 objective gap to IPOPT 7e-4 -> 2.5e-4 (no problem > 1%).
    osqp_alpha: float = 1.8
    osqp_check_termination: int = 10
    ipopt_tol: float = 1e-7
    ipopt_max_iter: int = 200
    max_violation: float = 1e-3  # 1e-2 let a 5e-3 rate-limit violation (braking near standstill) through (bench, measured)
    compile_functions: bool = True

    def __post_init__(self) -> None:
        p = ""  # from_dict prefixes the section path
        _check(self.name in SOLVERS, p + "name", f"must be one of {SOLVERS}; got {self.name!r}")
        for n in ("sqp_iterations", "osqp_max_iter", "ipopt_max_iter", "osqp_check_termination"):
            v = getattr(self, n)
            _check(isinstance(v, int) and not isinstance(v, bool) and v >= 1, p + n, f"must be an int >= 1; got {v!r}")
        _check(isinstance(self.enforce_time_budget, bool), p + "enforce_time_budget",
               f"must be true or false; got {self.enforce_time_budget!r}")
        _check(isinstance(self.compile_functions, bool), p + "compile_functions", f"must be true or false; got {self.compile_functions!r}")
        _positive(self, "sqp_tol", "sqp_ftol", "time_budget_ms", "osqp_eps_abs", "osqp_eps_rel", "ipopt_tol", "max_violation", prefix=p)
        _check(_finite(self.osqp_alpha) and 0.0 < self.osqp_alpha < 2.0, p + "osqp_alpha",
               f"must be a number in (0, 2); got {self.osqp_alpha!r}")


DEFAULT_WEIGHTS: dict[str, float] = {
    "lane_tracking": 1.0,
    "heading_alignment": 5.0,
    "speed_tracking": 0.5,
    "progress": 0.1,
    "comfort_accel": 0.5,
    "comfort_jerk": 0.5,
    "comfort_steer_rate": 20.0,
    "comfort_lateral_accel": 0.2,
    "steering": 1.0,
    "obstacle_clearance": 2000.0,
    "road_edge": 1000.0,
    "terminal": 2.0,
}


@dataclass(frozen=True)
class MpcConfig:
    """The MPC planner: horizon_s [s] at dt_s [s] (N = horizon_s / dt_s steps),
    cruise_speed_mps [m/s] (speed target = min(speed limit, cruise)), wheelbase_m [m]
    (highway-env's vehicle length; its model puts the centre of gravity at mid-length),
    brake_decel_mps2 [m/s^2] of the braking fallback, max_shifted_fallbacks: how many frames
    in a row the shifted previous plan may stand in before braking, limits, clearance,
    solver, and weights: cost term -> weight (every name must be registered in
    planner.costs.COST_TERMS; a term left out has weight 0). stop_before_collision: a plan
    whose own boxes overlap an obstacle's likely forecast box is replaced by a stopping plan
    where one clears every such box (planner.mpc.MpcPlanner._avoid_planned_collision).
    hold_lane_change: before that, such a lane-change plan gives way to the current lane's plan
    where that one clears every such box (planner.mpc.MpcPlanner._hold_lane_change)."""

    horizon_s: float = 3.0
    dt_s: float = 0.1
    cruise_speed_mps: float = 25.0
    wheelbase_m: float = 5.0
    brake_decel_mps2: float = 4.0
    max_shifted_fallbacks: int = 5
    stop_before_collision: bool = True
    hold_lane_change: bool = True
    limits: MpcLimits = field(default_factory=MpcLimits)
    clearance: ClearanceConfig = field(default_factory=ClearanceConfig)
    solver: SolverConfig = field(default_factory=SolverConfig)
    weights: dict[str, float] = field(default_factory=lambda: dict(DEFAULT_WEIGHTS))

    def __post_init__(self) -> None:
        _positive(self, "horizon_s", "dt_s", "cruise_speed_mps", "wheelbase_m", "brake_decel_mps2", prefix="")
        n = self.horizon_s / self.dt_s
        _check(abs(n - round(n)) < 1e-6 and 2 <= round(n) <= 200, "horizon_s",
               f"must be an integer multiple (2..200) of dt_s={self.dt_s}; got {self.horizon_s}")
        _check(isinstance(self.max_shifted_fallbacks, int) and self.max_shifted_fallbacks >= 0,
               "max_shifted_fallbacks", f"must be an int >= 0; got {self.max_shifted_fallbacks!r}")
        _check(isinstance(self.stop_before_collision, bool), "stop_before_collision",
               f"must be true or false; got {self.stop_before_collision!r}")
        _check(isinstance(self.hold_lane_change, bool), "hold_lane_change",
               f"must be true or false; got {self.hold_lane_change!r}")
        _check(isinstance(self.weights, Mapping), "weights", "must be a table of term = weight")
        validate_weights(dict(self.weights))
        # Freeze a private copy: a caller mutating its dict must not change this config.
        object.__setattr__(self, "weights", dict(self.weights))
        _check(self.brake_decel_mps2 <= -self.limits.accel_min_mps2, "brake_decel_mps2",
               f"must not exceed -limits.accel_min_mps2={-self.limits.accel_min_mps2}")

    @property
    def n_steps(self) -> int:
        """N, the number of control intervals."""
        return int(round(self.horizon_s / self.dt_s))

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> "MpcConfig":
        return from_dict(cls, d)

    @classmethod
    def from_toml(cls, path: str | Path) -> "MpcConfig":
        """Reads a TOML file (see configs/planner/*.toml)."""
        return from_dict(cls, read_toml(path))


@dataclass(frozen=True)
class SmootherConfig:
    """ruckig smoothing limits, defaulting to 0.95 x nuPlan's comfort limits
    (notes/planning.md): longitudinal acceleration accel_min_mps2..accel_max_mps2 [m/s^2],
    |jerk| <= jerk_max_mps3 [m/s^3], |lateral acceleration| <= lat_accel_max_mps2 [m/s^2] and
    |yaw rate| <= yaw_rate_max_radps [rad/s] (both enforced by capping speed on curves),
    speed_max_mps [m/s]. deviation_tol_m [m]: a smoothed path more than this from the plan
    (same time) is reported as LIMITED."""

    accel_min_mps2: float = -4.05 * 0.95
    accel_max_mps2: float = 2.40 * 0.95
    jerk_max_mps3: float = 4.13 * 0.95
    lat_accel_max_mps2: float = 4.89 * 0.95
    yaw_rate_max_radps: float = 0.95 * 0.95
    speed_max_mps: float = 40.0
    deviation_tol_m: float = 0.5

    def __post_init__(self) -> None:
        p = ""  # from_dict prefixes the section path
        _check(_finite(self.accel_min_mps2) and self.accel_min_mps2 < 0, p + "accel_min_mps2",
               f"must be a finite number < 0; got {self.accel_min_mps2!r}")
        _positive(self, "accel_max_mps2", "jerk_max_mps3", "lat_accel_max_mps2", "yaw_rate_max_radps",
                  "speed_max_mps", "deviation_tol_m", prefix=p)

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> "SmootherConfig":
        return from_dict(cls, d)


T = TypeVar("T")


def read_toml(path: str | Path) -> dict[str, Any]:
    """A TOML file's table; ValueError names a missing or malformed file."""
    path = Path(path)
    try:
        with path.open("rb") as fh:
            return tomllib.load(fh)
    except FileNotFoundError:
        raise ValueError(f"{path}: no such config file") from None
    except tomllib.TOMLDecodeError as exc:
        raise ValueError(f"{path}: {exc}") from None


def from_dict(cls: type[T], d: Mapping[str, Any], prefix: str = "") -> T:
    """Builds dataclass `cls` from a mapping, recursing into nested dataclass fields.
    Unknown keys raise ValueError naming the dotted key; wrong types and out-of-range values
    raise ValueError from the dataclass's own checks (ints are accepted for floats)."""
    if not isinstance(d, Mapping):
        raise ValueError(f"{prefix.rstrip('.') or cls.__name__}: expected a table, got {type(d).__name__}")
    hints = get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)}
    kwargs: dict[str, Any] = {}
    for key, value in d.items():
        if key not in fields:
            raise ValueError(f"{prefix}{key}: unknown key; known keys: {', '.join(sorted(fields))}")
        hint = hints[key]
        if dataclasses.is_dataclass(hint):
            kwargs[key] = from_dict(hint, value, prefix=f"{prefix}{key}.")
        elif hint is float:
            if isinstance(value, bool) or not isinstance(value, (int, float)):
                raise ValueError(f"{prefix}{key}: expected a number, got {value!r}")
            kwargs[key] = float(value)
        elif hint is int:
            if isinstance(value, bool) or not isinstance(value, int):
                raise ValueError(f"{prefix}{key}: expected an integer, got {value!r}")
            kwargs[key] = value
        elif hint is str:
            if not isinstance(value, str):
                raise ValueError(f"{prefix}{key}: expected a string, got {value!r}")
            kwargs[key] = value
        elif hint is bool:
            if not isinstance(value, bool):
                raise ValueError(f"{prefix}{key}: expected true or false, got {value!r}")
            kwargs[key] = value
        else:  # dict[str, float]: the weights table
            if not isinstance(value, Mapping):
                raise ValueError(f"{prefix}{key}: expected a table, got {value!r}")
            kwargs[key] = {str(k): (float(v) if isinstance(v, int) and not isinstance(v, bool) else v) for k, v in value.items()}
    try:
        return cls(**kwargs)
    except ValueError as exc:
        raise ValueError(f"{prefix}{exc}") from None
