"""Named MPC cost terms: one plain registry, one function per term.

Each term is a function `term(p: SymbolicProblem) -> casadi.SX` returning a scalar, the
*unweighted* cost of the symbolic trajectory; the MPC multiplies it by the weight the config
gives it (`[weights] name = value` in configs/planner/*.toml). Adding a term is one function
here, one entry in `COST_TERMS` and one weight line in a TOML file; the solver is not touched.

Convexity contract: every term must be convex in the decision variables (states, inputs,
slacks) for fixed parameters. Quantities that are not (lateral acceleration, the lane's
curvature, obstacle positions) are linearised *per problem* about a nominal motion that
depends only on the `PlanningInput`, and reach the term as parameters. That is what lets the
SQP use the objective's Hessian as a positive semi-definite QP matrix (OSQP rejects
non-convex P with status "non convex", which the planner turns into a fallback), and what
makes SQP+OSQP and IPOPT solve exactly the same NLP.

Units: the stage terms are sums over the horizon multiplied by dt [s], so a weight does not
change meaning with the horizon length.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import casadi as ca

# Column indices of the symbolic state and input matrices (see SymbolicProblem).
X, Y, PSI, V = 0, 1, 2, 3
ACC, STEER = 0, 1


@dataclass(frozen=True)
class SymbolicProblem:
    """The symbolic MPC problem a cost term sees (CasADi SX throughout).

    Decision variables:
      x (N+1, 4): states (x [m], y [m], heading [rad], speed [m/s]) at t = k dt, k = 0..N.
      u (N, 2): inputs (acceleration [m/s^2], steering [rad]) held over [k dt, (k+1) dt).
      s_obs (N, M): obstacle-clearance slacks >= 0 [normalised keep-out distance] at k = 1..N
        for M obstacle-forecast slots.
      s_edge (N,): road-edge slacks >= 0 [m] at k = 1..N.
    Parameters (fixed per problem):
      u_prev (2,): the inputs applied last frame (jerk and steering rate at k = 0).
      ref_xy (N+1, 2) [m], ref_heading (N+1,) [rad]: reference-lane points and headings the
        nominal motion reaches at each k (the linearisation of the lane).
      v_target (N+1,) [m/s]: min(speed limit, cruise speed) at those points.
      v_nominal (N+1,) [m/s]: nominal speeds, used to linearise lateral acceleration.
      slot_weight (M,): forecast probability of each obstacle slot (0 for an empty slot).
      dt [s], wheelbase [m]: numbers, not symbols.
    Derived:
      lateral (N+1,) [m]: signed offset from the reference (+ = right), linear in x, y.
      heading_error (N+1,) [rad].
      progress (N,) [m]: distance travelled along the reference tangent in each step.
    """

    x: ca.SX
    u: ca.SX
    s_obs: ca.SX
    s_edge: ca.SX
    u_prev: ca.SX
    ref_xy: ca.SX
    ref_heading: ca.SX
    v_target: ca.SX
    v_nominal: ca.SX
    slot_weight: ca.SX
    dt: float
    wheelbase: float

    @property
    def n(self) -> int:
        return self.u.shape[0]

    @property
    def lateral(self) -> ca.SX:
        dx = self.x[:, X] - self.ref_xy[:, 0]
        dy = self.x[:, Y] - self.ref_xy[:, 1]
        return -ca.sin(self.ref_heading) * dx + ca.cos(self.ref_heading) * dy

    @property
    def heading_error(self) -> ca.SX:
        return self.x[:, PSI] - self.ref_heading

    @property
    def progress(self) -> ca.SX:
        step = self.x[1:, :2] - self.x[:-1, :2]  # (N, 2)
        th = self.ref_heading[:-1]
        return ca.cos(th) * step[:, 0] + ca.sin(th) * step[:, 1]

    def input_rates(self) -> ca.SX:
        """(N, 2) input change per second [m/s^3, rad/s], the first against u_prev."""
        prev = ca.vertcat(ca.reshape(self.u_prev, 1, 2), self.u[:-1, :])
        return (self.u - prev) / self.dt


def _sumsq(e: ca.SX) -> ca.SX:
    return ca.sumsqr(e)


def lane_tracking(p: SymbolicProblem) -> ca.SX:
    """Squared lateral offset from the reference lane [m^2 s], k = 1..N."""
    return p.dt * _sumsq(p.lateral[1:])


def heading_alignment(p: SymbolicProblem) -> ca.SX:
    """Squared heading error to the reference lane [rad^2 s], k = 1..N."""
    return p.dt * _sumsq(p.heading_error[1:])


HEADING_EXCESS_RAD = 0.6  # [rad] heading error to the reference that heading_excess leaves free


def heading_excess(p: SymbolicProblem) -> ca.SX:
    """Squared heading error beyond HEADING_EXCESS_RAD [rad^2 s], k = 1..N (convex: a squared
    hinge). Why: an evasive plan in dense traffic turned the ego up to 1.7 rad off the road at
    9 m/s (measured, `full` on highway-dense seed 4), and the ego then spun across the lanes;
    heading_alignment's plain square is too weak there to outweigh a keep-out, and a stronger
    one would stiffen every lane change."""
    e = ca.fmax(ca.fabs(p.heading_error[1:]) - HEADING_EXCESS_RAD, 0.0)
    return p.dt * _sumsq(e)


def speed_tracking(p: SymbolicProblem) -> ca.SX:
    """Squared error to min(speed limit, cruise speed) [(m/s)^2 s], k = 1..N."""
    return p.dt * _sumsq(p.x[1:, V] - p.v_target[1:])


def progress(p: SymbolicProblem) -> ca.SX:
    """Progress shortfall [m]: distance the target speed would cover minus the distance made
    along the reference. Linear; written as a shortfall so the objective stays positive-ish
    (a relative objective gap is then meaningful)."""
    return ca.sum1(p.v_target[:-1] * p.dt - p.progress)


def comfort_accel(p: SymbolicProblem) -> ca.SX:
    """Squared longitudinal acceleration [(m/s^2)^2 s]."""
    return p.dt * _sumsq(p.u[:, ACC])


def comfort_jerk(p: SymbolicProblem) -> ca.SX:
    """Squared longitudinal jerk [(m/s^3)^2 s], including the step from the last input."""
    return p.dt * _sumsq(p.input_rates()[:, ACC])


def comfort_steer_rate(p: SymbolicProblem) -> ca.SX:
    """Squared steering rate [(rad/s)^2 s], including the step from the last input."""
    return p.dt * _sumsq(p.input_rates()[:, STEER])


def comfort_lateral_accel(p: SymbolicProblem) -> ca.SX:
    """Squared lateral acceleration [(m/s^2)^2 s], linearised: a_lat = v psi_dot =
    v^2 sin(beta) / (L/2) ~ v_nominal^2 delta / L for small steering (highway-env's beta =
    atan(tan(delta) / 2)). The nominal speed keeps the term convex in delta."""
    a_lat = p.v_nominal[:-1] ** 2 * p.u[:, STEER] / p.wheelbase
    return p.dt * _sumsq(a_lat)


def steering(p: SymbolicProblem) -> ca.SX:
    """Squared steering angle [rad^2 s] (a small regulariser)."""
    return p.dt * _sumsq(p.u[:, STEER])


def obstacle_clearance(p: SymbolicProblem) -> ca.SX:
    """Squared obstacle keep-out slacks, each slot weighted by its forecast probability.
    Quadratic only: a linear (exact-penalty) part would give every slack's bound a large
    multiplier even where the slack is 0, which OSQP's ADMM learns slowly (hundreds of
    iterations per QP, measured); with a large weight the quadratic penalty keeps violations
    small. A 1e-3 floor on the weight keeps empty or improbable slots' slacks bounded (IPOPT
    dislikes free variables)."""
    w = ca.reshape(p.slot_weight, 1, -1) + 1e-3  # (1, M)
    per_slot = ca.sum1(p.s_obs**2)  # (1, M)
    return ca.sum2(w * per_slot)


def road_edge(p: SymbolicProblem) -> ca.SX:
    """Squared road-edge slacks [m^2]: distance beyond the drivable edge (quadratic only, as
    for obstacle_clearance)."""
    return ca.sumsqr(p.s_edge)


def terminal(p: SymbolicProblem) -> ca.SX:
    """Terminal cost at k = N: squared lateral offset [m^2], heading error [rad^2] x 10 and
    speed error [(m/s)^2] x 0.1 (fixed ratios so one weight sets the terminal emphasis)."""
    n = p.n
    return p.lateral[n] ** 2 + 10.0 * p.heading_error[n] ** 2 + 0.1 * (p.x[n, V] - p.v_target[n]) ** 2


CostTerm = Callable[[SymbolicProblem], ca.SX]

COST_TERMS: dict[str, CostTerm] = {
    "lane_tracking": lane_tracking,
    "heading_alignment": heading_alignment,
    "heading_excess": heading_excess,
    "speed_tracking": speed_tracking,
    "progress": progress,
    "comfort_accel": comfort_accel,
    "comfort_jerk": comfort_jerk,
    "comfort_steer_rate": comfort_steer_rate,
    "comfort_lateral_accel": comfort_lateral_accel,
    "steering": steering,
    "obstacle_clearance": obstacle_clearance,
    "road_edge": road_edge,
    "terminal": terminal,
}


def get_cost_term(name: str) -> CostTerm:
    """The registered term `name`; raises KeyError naming it and the known terms."""
    try:
        return COST_TERMS[name]
    except KeyError:
        raise KeyError(f"unknown cost term {name!r}; known terms: {', '.join(sorted(COST_TERMS))}") from None


def validate_weights(weights: dict[str, float]) -> None:
    """Raises ValueError naming the first unknown term or bad weight (finite, >= 0)."""
    for name, w in weights.items():
        if name not in COST_TERMS:
            raise ValueError(f"weights.{name}: unknown cost term; known terms: {', '.join(sorted(COST_TERMS))}")
        if isinstance(w, bool) or not isinstance(w, (int, float)) or not (w >= 0.0 and w < float("inf")):
            raise ValueError(f"weights.{name}: weight must be a finite number >= 0; got {w!r}")
