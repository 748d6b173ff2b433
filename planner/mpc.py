"""Model-predictive planner: kinematic bicycle, registered cost terms, SQP with OSQP (or IPOPT).

The NLP (one per `PlanningInput`; `N = horizon_s / dt_s`, M obstacle-forecast slots):

    min_w   sum_i weight_i * term_i(w; p)                       (planner.costs)
    w = (x_0..x_N, u_0..u_{N-1}, s_obs (N, M), s_edge (N,))
    s.t.    x_0 = ego state                                      (bounds)
            x_{k+1} = f(x_k, u_k)                 k = 0..N-1     highway-env's explicit Euler
            |u_k - u_{k-1}| <= rate * dt          k = 0..N-1     (u_{-1} = last applied input)
            keepout_m(x_k) + s_obs[k, m] >= 1     k = 1..N       soft superellipse keep-out
            -left_k <= lateral_k -+ s_edge[k] <= right_k          soft road edges
            0 <= v_k <= v_max, input boxes, slacks >= 0          (bounds)

where f: beta = atan(tan(delta)/2); x += v cos(psi + beta) dt; y += v sin(psi + beta) dt;
psi += v sin(beta) / (L/2) dt; v += a dt. Every parameter p (reference-lane linearisation,
target speeds, obstacle forecasts and their keep-out shapes, weights) is computed from the
`PlanningInput` alone, by `build_problem`, never from a solver's warm start: SQP+OSQP and
IPOPT therefore solve exactly the same NLP, and a benchmark can compare their objectives.
Two steps after the first solve depend on that solve's plan, so there the two solvers can end
on different plans for reasons beyond the solver: a plan that turns harder than the lateral
limit at its own speed is re-solved with the steering box at those speeds
(`MpcPlanner._hold_turn_limit`), and a plan through an obstacle can give way to a stopping plan
with a higher objective (`MpcPlanner._avoid_planned_collision`).

SQP (real-time-iteration style): CasADi functions generated once at construction give the
objective gradient, the constraints and their Jacobian (and the objective's Hessian, which
for the convex terms of planner.costs is constant in w, so it is evaluated once per plan).
One `osqp.OSQP` object is set up once with the fixed sparsity pattern (bound rows only for
variables with a finite bound that can be active: x_0, speeds, inputs); each iteration calls
`update(q, l, u, Ax[, Px])`, warm-starts with the last duals, solves and checks the status.
Trial points of the line search are projected and evaluated by one compiled CasADi function.
The primal guess is the better (by objective) of the previous solution's inputs shifted by the
elapsed frames and replayed from the current state, and its motion tracked with feedback from
the current state. After the last iteration the inputs are clipped to their bounds and rolled
out through the exact model, so the returned trajectory is dynamically consistent (the
violation reported is that of the returned point).

Fallback chain: solver failure / infeasible / NaN / violation too large / over the time
budget -> the previous plan shifted (if consistent with the ego state and clear of every
obstacle forecast) -> a braking trajectory.
"""

from __future__ import annotations

import math
import time
import dataclasses
from dataclasses import dataclass, field

import casadi as ca
import numpy as np
import osqp
import scipy.sparse as sp

from planner.config import MpcConfig
from planner.control import steering_limit_for_lateral_accel
from planner.costs import ACC, PSI, STEER, V, SymbolicProblem, get_cost_term
from planner.numeric import Evaluator, compile_function
from planner.types import (
    YIELD_MIN_MODE_PROBABILITY,
    EgoState,
    Forecast,
    LanePath,
    Obstacle,
    PlanningInput,
    PlanResult,
    PlanStats,
    PlanStatus,
    Trajectory,
    boxes_overlap,
    braking_trajectory,
)

NX, NU = 4, 2
_FAR_M = 1.0e5  # where empty obstacle slots are parked: their keep-out constraint is inactive
# The exponent-4 superellipse through the corners (A, B) of a box with half-sizes A, B has
# semi-axes 2**0.25 x (A, B): the keep-out then contains the whole box.
_SUPER = 2.0**0.25


def bicycle_step(state: np.ndarray, u: np.ndarray, dt: float, wheelbase: float) -> np.ndarray:
    """One explicit-Euler step of highway-env's kinematic bicycle. state (4,) = (x [m], y [m],
    heading [rad], speed [m/s]); u (2,) = (acceleration [m/s^2], steering [rad])."""
    x, y, psi, v = state
    beta = math.atan(0.5 * math.tan(u[1]))
    return np.array([
        x + v * math.cos(psi + beta) * dt,
        y + v * math.sin(psi + beta) * dt,
        psi + v * math.sin(beta) / (0.5 * wheelbase) * dt,
        v + u[0] * dt,
    ])


def _bicycle_sym(x: ca.SX, u: ca.SX, dt: float, wheelbase: float) -> ca.SX:
    beta = ca.atan(0.5 * ca.tan(u[STEER]))
    return ca.vertcat(
        x[0] + x[V] * ca.cos(x[PSI] + beta) * dt,
        x[1] + x[V] * ca.sin(x[PSI] + beta) * dt,
        x[PSI] + x[V] * ca.sin(beta) / (0.5 * wheelbase) * dt,
        x[V] + u[ACC] * dt,
    )


# --------------------------------------------------------------------------------------------
# Per-problem parameters
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class ProblemData:
    """Numbers that define one NLP, all from the PlanningInput and the config.

    x0 (4,); p (n_p,) the packed parameter vector; slot_keys: (obstacle_id, forecast index) of
    each used slot, in slot order; slot_axes (M, 2) [m] keep-out semi-axes without margins
    (the plain collision check of a fallback plan); slot_xy (N, M, 2), slot_heading (N, M);
    notes: what was dropped or changed while building it.
    """

    x0: np.ndarray
    u_prev: np.ndarray
    p: np.ndarray
    slot_keys: tuple[tuple[int, int], ...]
    slot_axes: np.ndarray
    slot_xy: np.ndarray
    slot_heading: np.ndarray
    notes: tuple[str, ...] = ()
    lane_width_m: float = 4.0
    box_speed: np.ndarray | None = None  # (N,) [m/s] the speeds the steering box was computed for


@dataclass(frozen=True)
class _ParamLayout:
    n: int
    m: int
    n_terms: int

    @property
    def sizes(self) -> dict[str, int]:
        n, m = self.n, self.m
        return {
            "u_prev": 2, "ref_xy": 2 * (n + 1), "ref_heading": n + 1, "v_target": n + 1, "v_nominal": n + 1,
            "steer_limit": n, "edge_right": n, "edge_left": n, "obs_xy": 2 * n * m, "obs_heading": n * m, "obs_axes": 2 * m,
            "obs_headway": m, "slot_weight": m, "weights": self.n_terms,
        }

    def slices(self) -> dict[str, slice]:
        out, off = {}, 0
        for k, s in self.sizes.items():
            out[k] = slice(off, off + s)
            off += s
        return out

    @property
    def size(self) -> int:
        return sum(self.sizes.values())


def oriented_half_extents(ob: Obstacle, ego: EgoState, relative_heading: float) -> tuple[float, float]:
    """Half-sizes [m] of the two cars' summed boxes along and across the obstacle's heading, with
    the ego's box turned by relative_heading [rad] against it: the obstacle's half-length
    (half-width) plus the ego box's half-extent along (across) that axis, each at least the plain
    sums of half-sizes (`ClearanceConfig.oriented_extents`). At 0 or pi these are the plain sums;
    at 90 degrees two 5 x 2 m cars give (5.0, 3.5) where the plain sums give (5.0, 2.0)."""
    c, s = abs(math.cos(relative_heading)), abs(math.sin(relative_heading))
    along = 0.5 * ob.length + 0.5 * (c * ego.length + s * ego.width)
    across = 0.5 * ob.width + 0.5 * (s * ego.length + c * ego.width)
    return max(along, 0.5 * (ob.length + ego.length)), max(across, 0.5 * (ob.width + ego.width))


def _forecast_track(ob: Obstacle, f_idx: int, n: int, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """Positions (N, 2) [m] and headings (N,) [rad] of forecast f_idx at k dt, k = 1..N.
    Beyond the forecast's end, continues at its last velocity (np.interp would freeze it)."""
    fc = ob.forecasts[f_idx]
    if abs(fc.dt_s - dt) < 1e-9 and fc.positions.shape[0] >= n:
        return fc.positions[:n], fc.headings[:n]  # the common case: same sampling, long enough
    times = fc.dt_s * np.arange(fc.positions.shape[0] + 1)
    pts = np.vstack([[ob.x, ob.y], fc.positions])
    hds = np.concatenate([[ob.heading], np.unwrap(np.concatenate([[ob.heading], fc.headings]))[1:]])
    t = dt * np.arange(1, n + 1)
    xy = np.stack([np.interp(t, times, pts[:, 0]), np.interp(t, times, pts[:, 1])], axis=-1)
    head = np.interp(t, times, hds)
    beyond = t > times[-1]
    if np.any(beyond) and len(times) >= 2:
        vel = (pts[-1] - pts[-2]) / max(times[-1] - times[-2], 1e-9)
        xy[beyond] = pts[-1] + (t[beyond] - times[-1])[:, None] * vel
    return xy, head


def _constant_velocity_track(ob: Obstacle, n: int, dt: float) -> tuple[np.ndarray, np.ndarray]:
    t = dt * np.arange(1, n + 1)
    return np.stack([ob.x + ob.vx * t, ob.y + ob.vy * t], axis=-1), np.full(n, ob.heading)


# --------------------------------------------------------------------------------------------
# The NLP, built once per planner
# --------------------------------------------------------------------------------------------


class MpcNlp:
    """The symbolic NLP and the CasADi functions the solvers call. Built once per config.

    Decision vector layout (w): X as (x_0, .., x_N) each (x, y, psi, v); U as (u_0, ..,
    u_{N-1}) each (a, delta); S_obs as (N, M) row-major (k = 1..N); S_edge (N,).
    Constraint layout (g): dynamics (N, 4); input rates (N, 2); obstacles (N, M); edges (N, 2)
    (right, left)."""

    def __init__(self, config: MpcConfig) -> None:
        self.config = config
        n, m = config.n_steps, config.clearance.max_slots
        self.n, self.m = n, m
        self.term_names = tuple(config.weights)
        self.weights = np.array([config.weights[t] for t in self.term_names], dtype=float)
        self.param_layout = _ParamLayout(n, m, len(self.term_names))
        self.param_slices = self.param_layout.slices()
        dt, wb, lim = config.dt_s, config.wheelbase_m, config.limits

        Xs = ca.SX.sym("X", NX, n + 1)
        Us = ca.SX.sym("U", NU, n)
        So = ca.SX.sym("S_obs", m, n)
        Se = ca.SX.sym("S_edge", n, 1)
        w = ca.vertcat(ca.vec(Xs), ca.vec(Us), ca.vec(So), Se)
        self.nw = w.shape[0]
        self.ix = 0
        self.iu = NX * (n + 1)
        self.iso = self.iu + NU * n
        self.ise = self.iso + m * n

        P = ca.SX.sym("p", self.param_layout.size)
        sl = self.param_slices
        u_prev = P[sl["u_prev"]]
        ref_xy = ca.reshape(P[sl["ref_xy"]], 2, n + 1).T
        ref_heading = P[sl["ref_heading"]]
        v_target = P[sl["v_target"]]
        v_nominal = P[sl["v_nominal"]]
        obs_xy = P[sl["obs_xy"]]  # (k, m, 2) row-major
        obs_head = P[sl["obs_heading"]]  # (k, m)
        obs_axes = P[sl["obs_axes"]]  # (m, 2)
        obs_headway = P[sl["obs_headway"]]  # (m,) [s] headway on the plan's own speed
        slot_w = P[sl["slot_weight"]]
        weights = P[sl["weights"]]

        prob = SymbolicProblem(
            x=Xs.T, u=Us.T, s_obs=So.T, s_edge=Se, u_prev=u_prev, ref_xy=ref_xy, ref_heading=ref_heading,
            v_target=v_target, v_nominal=v_nominal, slot_weight=slot_w, dt=dt, wheelbase=wb,
        )

        # Constraints, in the documented order.
        dyn = [Xs[:, k + 1] - _bicycle_sym(Xs[:, k], Us[:, k], dt, wb) for k in range(n)]
        rates = [Us[:, 0] - u_prev] + [Us[:, k] - Us[:, k - 1] for k in range(1, n)]
        lateral = prob.lateral
        obs, edge = [], []
        for k in range(1, n + 1):
            for j in range(m):
                idx = (k - 1) * m + j
                ox, oy = obs_xy[2 * idx], obs_xy[2 * idx + 1]
                th = obs_head[idx]
                dx, dy = Xs[0, k] - ox, Xs[1, k] - oy
                # The headway behind a car ahead grows with the plan's speed at this stage:
                # its back end moves back by headway x v, i.e. the centre by half that and
                # the long semi-axis grows by half that (obs_headway 0: a fixed keep-out).
                stretch = 0.5 * obs_headway[j] * Xs[3, k]
                lon = ca.cos(th) * dx + ca.sin(th) * dy + stretch
                lat = -ca.sin(th) * dx + ca.cos(th) * dy
                # A superellipse (exponent 4): nearly a rectangle, so in a long, headway-
                # stretched keep-out a small lateral shift buys almost nothing and the ego
                # slows down behind a car instead of squeezing past it (a plain ellipse made
                # the ego drift to the road edge, measured). The 4th root keeps the measure
                # distance-like; the 1e-12 keeps it differentiable at the centre.
                h = ((lon / (obs_axes[2 * j] + stretch)) ** 4 + (lat / obs_axes[2 * j + 1]) ** 4 + 1e-12) ** 0.25
                obs.append(h + So[j, k - 1])
            edge.append(lateral[k] - Se[k - 1])
            edge.append(lateral[k] + Se[k - 1])
        g = ca.vertcat(*dyn, *rates, *obs, *edge)
        self.ng = g.shape[0]
        self.ig_dyn, self.ig_rate = 0, NX * n
        self.ig_obs = self.ig_rate + NU * n
        self.ig_edge = self.ig_obs + m * n

        # Constraint bounds: parameters enter only through g's own expressions, except the
        # road edges, whose bounds are parameters: the bound vectors are filled per problem.
        self._lbg_const = np.concatenate([np.zeros(NX * n), np.tile([-lim.jerk_max_mps3 * dt, -lim.steer_rate_max_radps * dt], n),
                                          np.ones(m * n), np.full(2 * n, -np.inf)])
        self._ubg_const = np.concatenate([np.zeros(NX * n), np.tile([lim.jerk_max_mps3 * dt, lim.steer_rate_max_radps * dt], n),
                                          np.full(m * n, np.inf), np.full(2 * n, np.inf)])
        # Edge rows: right row  lateral - s <= right  ;  left row  lateral + s >= -left.
        self._edge_right_rows = self.ig_edge + 2 * np.arange(n)
        self._edge_left_rows = self.ig_edge + 2 * np.arange(n) + 1

        lbx = np.full(self.nw, -np.inf)
        ubx = np.full(self.nw, np.inf)
        v_idx = self.ix + NX * np.arange(n + 1) + V
        lbx[v_idx], ubx[v_idx] = 0.0, lim.speed_max_mps
        a_idx = self.iu + NU * np.arange(n) + ACC
        d_idx = self.iu + NU * np.arange(n) + STEER
        lbx[a_idx], ubx[a_idx] = lim.accel_min_mps2, lim.accel_max_mps2
        lbx[d_idx], ubx[d_idx] = -lim.steer_max_rad, lim.steer_max_rad  # per problem: `bounds`
        self._steer_idx = d_idx
        lbx[self.iso:] = 0.0
        self._lbx_const, self._ubx_const = lbx, ubx

        term_exprs = [get_cost_term(t)(prob) for t in self.term_names]
        terms = ca.vertcat(*term_exprs)
        f = ca.dot(weights, terms)
        self.f_sym, self.g_sym, self.w_sym, self.p_sym = f, g, w, P

        jac_g = ca.jacobian(g, w)
        H = ca.triu(ca.hessian(f, w)[0])
        self.hessian_constant = not ca.depends_on(H, w)
        # The QP's bound rows: only variables with a finite bound (x_0, which is fixed, the
        # speeds, the inputs) and the slacks unless their `>= 0` is redundant in the QP (see
        # `_slack_bounds_redundant`). Free rows only cost ADMM time (measured: the QP shrinks
        # from 814 to 514 rows, ~15% less time per QP).
        v_idx = self.ix + NX * np.arange(1, n + 1) + V
        bidx = np.concatenate([np.arange(NX), v_idx, np.arange(self.iu, self.iso)])
        if not self._slack_bounds_redundant(f, w, P, H):
            bidx = np.concatenate([bidx, np.arange(self.iso, self.nw)])
        self.qp_bound_idx = np.sort(bidx)
        self.n_qp_rows = self.ng + self.qp_bound_idx.size
        A = ca.vertcat(jac_g, ca.SX.eye(self.nw)[self.qp_bound_idx.tolist(), :])  # constraints, then the bound rows
        self.A_sparsity = A.sparsity()
        self.P_sparsity = H.sparsity()
        f_fun = ca.Function("mpc_objective", [w, P], [f])
        g_fun = ca.Function("mpc_constraints", [w, P], [g])
        terms_fun = ca.Function("mpc_terms", [w, P], [terms])
        qp_fun = ca.Function("mpc_qp_data", [w, P], [ca.gradient(f, w), g, ca.vertcat(*A.nonzeros())])
        hess_fun = ca.Function("mpc_hessian", [w, P], [ca.vertcat(*H.nonzeros())])
        self.notes: list[str] = []
        if config.solver.compile_functions:
            qp_fun, note = compile_function(qp_fun)
            if note:
                self.notes.append(note)
            else:
                g_fun, _ = compile_function(g_fun)
                # The objective (start and end of every solve) and the Hessian (once per solve):
                # ~30 us each interpreted, a few compiled.
                f_fun, _ = compile_function(f_fun)
                hess_fun, _ = compile_function(hess_fun)
        proj_fun = self._projection_function(ca.Function("g_sym", [w, P], [g]), ca.Function("f_sym", [w, P], [f]))
        if config.solver.compile_functions and not self.notes:
            proj_fun, note = compile_function(proj_fun)
            if note:
                self.notes.append(note)
        self.f_fun, self.g_fun, self.terms_fun = Evaluator(f_fun), Evaluator(g_fun), Evaluator(terms_fun)
        self.qp_fun, self.hess_fun = Evaluator(qp_fun), Evaluator(hess_fun)
        self.proj_fun = Evaluator(proj_fun)
        track_fun = self._tracking_function()
        if config.solver.compile_functions and not self.notes:
            track_fun, _ = compile_function(track_fun)
        self.track_fun = Evaluator(track_fun)
        self._ipopt = None

        # Shift maps (index of the source entry for each entry of a shifted vector), built per
        # shift size on demand; cached because the layout never changes.
        self._shift_cache: dict[int, tuple[np.ndarray, np.ndarray]] = {}

    def _slack_bounds_redundant(self, f: ca.SX, w: ca.SX, P: ca.SX, H: ca.SX) -> bool:
        """True when the slacks' `s >= 0` can be left out of the QP: each slack enters the
        objective only as c s^2 (c > 0; no linear part, no cross term) and one constraint family
        it relaxes (the keep-out `h + s >= 1`, the edge rows `lat -+ s`, by construction of g).
        Then the QP's best slack, given the rest of the step, is max(0, the violation) >= 0:
        the bound is never active. Checked on the symbolic Hessian's sparsity and, for the
        linear part, at random points (the cost terms are user-swappable)."""
        if not self.hessian_constant:
            return False
        iso = self.iso
        Hf = ca.hessian(f, w)[0]
        sp_ = Hf.sparsity()
        rows, cols = np.array(sp_.get_triplet()[0]), np.array(sp_.get_triplet()[1])
        slack_entry = (rows >= iso) | (cols >= iso)
        if np.any(slack_entry & (rows != cols)):
            return False
        grad_s = ca.gradient(f, w)[iso:]
        fn = ca.Function("slack_check", [w, P], [grad_s, ca.diag(Hf)[iso:]])
        rng = np.random.default_rng(0)
        for _ in range(3):
            wv = rng.normal(size=self.nw) * 3.0
            wv[iso:] = 0.0
            pv = rng.uniform(0.0, 2.0, size=P.shape[0])
            gs, hs = (np.asarray(a).ravel() for a in fn(wv, pv))
            if np.any(np.abs(gs) > 1e-12) or np.any(hs <= 0.0):
                return False
        return True

    def _clipped_rollout(self, command, x0: ca.SX, u_prev: ca.SX, steer_limit: ca.SX) -> tuple[list, list]:
        """Symbolic rollout of `project`'s clipping (rate limits, boxes, the braking envelope,
        speed in [0, v_max]) and exact model from x0. command(k, x, y, psi, v) -> the wanted
        (acceleration, steering) at stage k; steer_limit (N,) [rad]: the steering box per stage.
        Returns the state and input lists (flat)."""
        cfg, lim = self.config, self.config.limits
        dt, half_l = cfg.dt_s, 0.5 * cfg.wheelbase_m
        vmax = lim.speed_max_mps
        da, dd = lim.jerk_max_mps3 * dt, lim.steer_rate_max_radps * dt
        x, y, psi, v = x0[0], x0[1], x0[2], x0[3]
        a_prev, d_prev = u_prev[0], u_prev[1]
        X, U = [x, y, psi, v], []
        for k in range(self.n):
            a_cmd, d_cmd = command(k, x, y, psi, v)
            a_env = -0.9 * ca.sqrt(2.0 * lim.jerk_max_mps3 * ca.fmax(v, 0.0))
            a = ca.fmin(ca.fmin(ca.fmax(ca.fmax(ca.fmax(a_cmd, a_prev - da), lim.accel_min_mps2), a_env), a_prev + da),
                        lim.accel_max_mps2)
            d = ca.fmin(ca.fmin(ca.fmax(ca.fmax(d_cmd, d_prev - dd), -steer_limit[k]), d_prev + dd), steer_limit[k])
            a = ca.fmin(ca.fmax(a, -v / dt), (vmax - v) / dt)
            U += [a, d]
            a_prev, d_prev = a, d
            b = ca.atan(0.5 * ca.tan(d))
            x = x + v * ca.cos(psi + b) * dt
            y = y + v * ca.sin(psi + b) * dt
            psi = psi + v * ca.sin(b) / half_l * dt
            v = ca.fmin(ca.fmax(v + a * dt, 0.0), vmax)
            X += [x, y, psi, v]
        return X, U

    def _projection_function(self, g_fun: ca.Function, f_fun: ca.Function) -> ca.Function:
        """`mpc_project(U, x0, p) -> (w, f(w))`: `project` as one CasADi function (the same
        clipping order, rollout and minimal slacks), so the SQP's line search costs one
        compiled call per trial point instead of a Python rollout plus two evaluations
        (measured: 0.2 ms per point in Python, 0.03 ms compiled)."""
        Us = ca.SX.sym("U", NU * self.n)
        x0 = ca.SX.sym("x0", NX)
        P = ca.SX.sym("p", self.param_layout.size)
        sl = self.param_slices
        X, U = self._clipped_rollout(lambda k, *_: (Us[NU * k + ACC], Us[NU * k + STEER]), x0, P[sl["u_prev"]], P[sl["steer_limit"]])
        w0 = ca.vertcat(*X, *U, ca.SX.zeros(self.nw - self.iso))
        g = g_fun(w0, P)
        s_obs = ca.fmax(0.0, 1.0 - g[self.ig_obs: self.ig_edge])
        lat = g[self._edge_right_rows.tolist()]  # with zero slack both edge rows equal the lateral offset
        s_edge = ca.fmax(0.0, ca.fmax(lat - P[sl["edge_right"]], -P[sl["edge_left"]] - lat))
        w = ca.vertcat(*X, *U, s_obs, s_edge)
        return ca.Function("mpc_project", [Us, x0, P], [w, f_fun(w, P)])

    def _tracking_function(self) -> ca.Function:
        """`mpc_track(U_ref, X_ref, x0, p) -> U`: inputs that follow a reference motion
        (X_ref (N+1, 4) flat, U_ref (N, 2) flat: the previous solution shifted) from x0 with
        feedforward plus feedback, through `project`'s clipping: the warm start.

        Why: the ego never starts exactly on the last plan (the smoother and the tracking
        controller lag it by ~0.01-0.02 rad of heading, measured), and the shifted inputs
        replayed open loop from the real state drift ~1 m sideways over 3 s, into neighbours'
        keep-outs: that warm start was 19% above the solution's objective (median over the
        recorded bench problems) and cost the SQP an extra iteration."""
        Ur = ca.SX.sym("U_ref", NU * self.n)
        Xr = ca.SX.sym("X_ref", NX * (self.n + 1))
        x0 = ca.SX.sym("x0", NX)
        P = ca.SX.sym("p", self.param_layout.size)

        def command(k, x, y, psi, v):
            xr, yr, pr, vr = (Xr[NX * k + i] for i in range(NX))
            e = -ca.sin(pr) * (x - xr) + ca.cos(pr) * (y - yr)
            a = Ur[NU * k + ACC] + 0.5 * (vr - v)
            d = Ur[NU * k + STEER] - (psi - pr) - ca.atan(0.5 * e / (ca.fmax(v, 0.0) + 1.0))
            return a, d

        _, U = self._clipped_rollout(command, x0, P[self.param_slices["u_prev"]], P[self.param_slices["steer_limit"]])
        return ca.Function("mpc_track", [Ur, Xr, x0, P], [ca.vertcat(*U)])

    # -- parameters ---------------------------------------------------------------------------

    def bounds(self, data: ProblemData) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """lbg, ubg, lbx, ubx for one problem."""
        lbg, ubg = self._lbg_const.copy(), self._ubg_const.copy()
        sl = self.param_slices
        ubg[self._edge_right_rows] = data.p[sl["edge_right"]]
        lbg[self._edge_left_rows] = -data.p[sl["edge_left"]]
        # Empty obstacle slots (parked far away): no constraint at all. Their rows have tiny
        # gradients and right-hand sides ~ -1e5 that OSQP's equilibration blows up; leaving
        # them finite cost ADMM iterations (measured: 'maximum iterations reached').
        used = len(data.slot_keys)
        if used < self.m:
            rows = self.ig_obs + self.m * np.arange(self.n)[:, None] + np.arange(used, self.m)[None, :]
            lbg[rows.ravel()] = -np.inf
        lbx, ubx = self._lbx_const.copy(), self._ubx_const.copy()
        lbx[:NX] = ubx[:NX] = data.x0
        steer_limit = data.p[sl["steer_limit"]]
        lbx[self._steer_idx], ubx[self._steer_idx] = -steer_limit, steer_limit
        return lbg, ubg, lbx, ubx

    def violation(self, w: np.ndarray, data: ProblemData, bounds=None) -> float:
        """Largest constraint or bound violation at w (same units as each constraint)."""
        lbg, ubg, lbx, ubx = bounds if bounds is not None else self.bounds(data)
        g = self.g_fun(w, data.p)[0]
        viol = max(float(np.max(lbg - g, initial=0.0)), float(np.max(g - ubg, initial=0.0)),
                   float(np.max(lbx - w, initial=0.0)), float(np.max(w - ubx, initial=0.0)))
        return viol if np.isfinite(viol) else float("inf")

    def objective(self, w: np.ndarray, data: ProblemData) -> float:
        return float(self.f_fun(w, data.p)[0][0])

    def term_costs(self, w: np.ndarray, data: ProblemData) -> dict[str, float]:
        """Weighted cost of each configured term at w."""
        vals = self.terms_fun(w, data.p)[0] * self.weights
        return {t: float(v) for t, v in zip(self.term_names, vals)}

    # -- primal guesses -----------------------------------------------------------------------

    def unpack(self, w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """States (N+1, 4) and inputs (N, 2) of w."""
        X = w[: self.iu].reshape(self.n + 1, NX)
        U = w[self.iu: self.iso].reshape(self.n, NU)
        return X, U

    def project(self, U: np.ndarray, data: ProblemData) -> np.ndarray:
        """`project_reference` (which documents it), evaluated by one compiled CasADi function."""
        return self.project_eval(U, data)[0]

    def project_eval(self, U: np.ndarray, data: ProblemData) -> tuple[np.ndarray, float]:
        """(`project(U, data)`, its objective): one call of the CasADi projection function.
        The point is a fresh array. Unlike `project_reference`, a NaN input is clipped to a
        bound (fmin / fmax skip NaN): callers check their inputs (the SQP rejects non-finite
        QP steps before projecting)."""
        w, f = self.proj_fun(np.asarray(U, dtype=float).ravel(), data.x0, data.p)
        return w.copy(), float(f[0])

    def project_reference(self, U: np.ndarray, data: ProblemData) -> np.ndarray:
        """A primal point from inputs U (N, 2): clipped, in order, to the rate limits (from
        u_prev), their bounds and so that speed stays in [0, v_max], rolled out exactly from x0,
        slacks set to the smallest feasible values. The result satisfies dynamics, bounds, rate
        limits and soft constraints exactly (a rate limit can only give way to `v >= 0` when a
        car is braking hard near standstill)."""
        cfg, lim = self.config, self.config.limits
        dt, half_l = cfg.dt_s, 0.5 * cfg.wheelbase_m
        U = np.array(U, dtype=float)
        # Plain floats: a numpy-per-step rollout costs ~10x more at this size.
        acc = U[:, ACC].tolist()
        steer = U[:, STEER].tolist()
        x, y, psi, v = (float(c) for c in data.x0)
        X = [x, y, psi, v]
        vmax = lim.speed_max_mps
        da, dd = lim.jerk_max_mps3 * dt, lim.steer_rate_max_radps * dt
        a_prev, d_prev = float(data.u_prev[0]), float(data.u_prev[1])
        steer_limit = data.p[self.param_slices["steer_limit"]].tolist()
        for k in range(self.n):
            # Rate limits first, then the boxes (the boxes win where they conflict, as the
            # box always holds u_prev, both can hold together), then speed in [0, v_max].
            # ... and no harder braking than the jerk limit can ease off before standstill
            # (a >= -sqrt(2 j v)), else `v >= 0` below would force a jump in a.
            a_env = -0.9 * math.sqrt(2.0 * lim.jerk_max_mps3 * max(v, 0.0))
            a = min(max(acc[k], a_prev - da, lim.accel_min_mps2, a_env), a_prev + da, lim.accel_max_mps2)
            d = min(max(steer[k], d_prev - dd, -steer_limit[k]), d_prev + dd, steer_limit[k])
            a = min(max(a, -v / dt), (vmax - v) / dt)
            acc[k], steer[k] = a, d
            a_prev, d_prev = a, d
            b = math.atan(0.5 * math.tan(d))
            x += v * math.cos(psi + b) * dt
            y += v * math.sin(psi + b) * dt
            psi += v * math.sin(b) / half_l * dt
            v = min(max(v + a * dt, 0.0), vmax)  # the clamp only absorbs rounding
            X += (x, y, psi, v)
        U[:, ACC] = acc
        U[:, STEER] = steer
        w = np.concatenate([X, U.ravel(), np.zeros(self.nw - self.iso)])
        g = self.g_fun(w, data.p)[0]
        h = g[self.ig_obs: self.ig_edge]
        w[self.iso: self.ise] = np.maximum(0.0, 1.0 - h)
        lat = g[self._edge_right_rows]  # with zero slack both edge rows equal the lateral offset
        sl = self.param_slices
        w[self.ise:] = np.maximum(0.0, np.maximum(lat - data.p[sl["edge_right"]], -data.p[sl["edge_left"]] - lat))
        return w

    def tracking_guess(self, data: ProblemData, lateral_offset_m: float = 0.0, stop: bool = False) -> np.ndarray:
        """Inputs (N, 2) of a simple rate-limited tracker of the reference (Stanley-style
        steering, proportional speed control), ignoring obstacles: the cold-start guess.
        lateral_offset_m [m, + = right]: track a line parallel to the reference instead (the
        escape guesses of `MpcPlanner`); stop: brake to a standstill (as hard as the limits
        and the jerk limit allow) instead of tracking the speed target.
        Zero inputs would leave a car that starts off-centre or askew far from the optimum,
        and OSQP then needs thousands of ADMM iterations for the first QP (measured)."""
        cfg, lim = self.config, self.config.limits
        dt, half_l = cfg.dt_s, 0.5 * cfg.wheelbase_m
        sl = self.param_slices
        ref = data.p[sl["ref_xy"]].reshape(self.n + 1, 2)
        th = data.p[sl["ref_heading"]]
        if lateral_offset_m:
            ref = ref + lateral_offset_m * np.stack([-np.sin(th), np.cos(th)], axis=-1)
        v_tgt = data.p[sl["v_target"]]
        x, y, psi, v = (float(c) for c in data.x0)
        a_prev, d_prev = float(data.u_prev[0]), float(data.u_prev[1])
        da, dd = lim.jerk_max_mps3 * dt, lim.steer_rate_max_radps * dt
        steer_limit = data.p[sl["steer_limit"]]
        U = np.empty((self.n, NU))
        for k in range(self.n):
            c, s_ = math.cos(th[k]), math.sin(th[k])
            e = -s_ * (x - ref[k, 0]) + c * (y - ref[k, 1])  # + = right of the lane
            d_des = -(psi - th[k]) - math.atan(0.5 * e / (v + 1.0))  # steer back toward the lane
            d = min(max(d_des, d_prev - dd, -steer_limit[k]), d_prev + dd, steer_limit[k])
            a_des = lim.accel_min_mps2 if stop else 0.5 * (v_tgt[k] - v)
            a = min(max(a_des, a_prev - da, lim.accel_min_mps2, -v / dt), a_prev + da, lim.accel_max_mps2)
            U[k] = (a, d)
            b = math.atan(0.5 * math.tan(d))
            x += v * math.cos(psi + b) * dt
            y += v * math.sin(psi + b) * dt
            psi += v * math.sin(b) / half_l * dt
            v = max(v + a * dt, 0.0)
            a_prev, d_prev = a, d
        return U

    def shift_maps(self, steps: int) -> tuple[np.ndarray, np.ndarray]:
        """Index maps (for w and for the OSQP duals [g rows, bound rows of qp_bound_idx]) that
        advance a solution by `steps` stages, holding the last stage. y_map indexes the duals
        with one 0 appended (`np.append(y, 0.0)[y_map]`): a bound row whose source variable
        has no bound row (x_0's position from a free x_k) starts at 0."""
        if steps in self._shift_cache:
            return self._shift_cache[steps]
        n, m = self.n, self.m

        def stage_block(offset: int, n_stages: int, width: int) -> np.ndarray:
            k = np.minimum(np.arange(n_stages) + steps, n_stages - 1)
            return (offset + width * k[:, None] + np.arange(width)[None, :]).ravel()

        w_map = np.concatenate([stage_block(self.ix, n + 1, NX), stage_block(self.iu, n, NU),
                                stage_block(self.iso, n, m), stage_block(self.ise, n, 1)])
        g_map = np.concatenate([stage_block(self.ig_dyn, n, NX), stage_block(self.ig_rate, n, NU),
                                stage_block(self.ig_obs, n, m), stage_block(self.ig_edge, n, 2)])
        row_of = np.full(self.nw, -1)
        row_of[self.qp_bound_idx] = self.ng + np.arange(self.qp_bound_idx.size)
        b_map = row_of[w_map[self.qp_bound_idx]]
        y_map = np.concatenate([g_map, np.where(b_map >= 0, b_map, self.n_qp_rows)])
        self._shift_cache[steps] = (w_map, y_map)
        return w_map, y_map

    # -- IPOPT --------------------------------------------------------------------------------

    def ipopt(self):
        if self._ipopt is None:
            s = self.config.solver
            opts = {
                "ipopt.print_level": 0, "print_time": False, "ipopt.sb": "yes",
                "ipopt.tol": s.ipopt_tol, "ipopt.max_iter": s.ipopt_max_iter,
                "ipopt.constr_viol_tol": 1e-6,
                "error_on_fail": False,
            }
            self._ipopt = ca.nlpsol("mpc_ipopt", "ipopt", {"x": self.w_sym, "p": self.p_sym, "f": self.f_sym, "g": self.g_sym}, opts)
        return self._ipopt


# --------------------------------------------------------------------------------------------
# Problem construction from a PlanningInput
# --------------------------------------------------------------------------------------------


def _sanitize_lane(lane: LanePath) -> bool:
    return bool(np.all(np.isfinite(lane.points)) and np.all(np.isfinite(lane.headings)) and np.all(np.isfinite(lane.s)))


def _follow_speed(inp: PlanningInput, reference: LanePath, s0: float, v0: float, cl, horizon_s: float) -> tuple[float, int | None]:
    """Speed target [m/s] that settles behind the nearest car ahead in the reference lane at the
    headway gap the keep-out asks for, and that car's id (inf, None when there is none).

    v = v_lead + (gap - gap_wanted) / horizon_s, with the leader's position at the end of its
    first forecast: without it the only longitudinal cue is the keep-out, whose linearisation
    beside a car points sideways, so during a lane change the ego hovered beside the gap's
    leader instead of dropping back behind it (measured: command never complied with)."""
    best, best_gap, v_best = None, float("inf"), float("inf")
    for ob in inp.obstacles:
        if not ob.forecasts or ob.speed < 0.0:
            continue
        fc = ob.forecasts[0]
        pts = np.vstack([[ob.x, ob.y], fc.positions[-1:]])
        if not np.all(np.isfinite(pts)):
            continue
        s_ob, lat_ob, width = reference.project_many(pts)
        if s_ob[0] <= s0 or abs(lat_ob[0]) > 0.5 * width[0] + 0.5 or abs(lat_ob[1]) > 0.5 * width[1] + 0.5:
            continue
        _, ref_h = reference.sample(np.array([s_ob[0]]))
        if abs((ob.heading - ref_h[0] + np.pi) % (2 * np.pi) - np.pi) > 0.5:
            continue  # crossing or oncoming: the keep-out handles it
        gap = s_ob[0] - s0
        if gap < best_gap:
            t_fc = fc.dt_s * fc.positions.shape[0]
            v_lead = max((s_ob[1] - s_ob[0]) / max(t_fc, 1e-6), 0.0)
            wanted = _SUPER * 0.5 * (ob.length + inp.ego.length) + 2.0 * cl.margin_long_m + cl.headway_s * v0
            best, best_gap, v_best = ob.obstacle_id, gap, max(v_lead + (gap - wanted) / horizon_s, 0.0)
    return v_best, best


CURVE_LAT_ACCEL_MPS2 = 2.5  # [m/s^2] lateral acceleration the speed target allows on curves
CURVE_DECEL_MPS2 = 2.0  # [m/s^2] the speed target slows down for a curve ahead at this
CURVE_LOOKAHEAD_M = 80.0  # [m]


def _curve_speed_profile(reference: LanePath, s0: float) -> tuple[np.ndarray, np.ndarray]:
    """(arc lengths [m], speed caps [m/s]) from s0 to CURVE_LOOKAHEAD_M ahead: v^2 kappa <=
    CURVE_LAT_ACCEL_MPS2, reached from farther ahead by decelerating at CURVE_DECEL_MPS2.

    Why: a speed target blind to the curve sent the ego into a 90-degree junction turn at
    10 m/s; the plan then swung wide (0.6 m the wrong way before the turn, measured) and the
    turn failed."""
    s_q = s0 + np.arange(0.0, CURVE_LOOKAHEAD_M + 1e-9, 1.0)
    _, h = reference.sample(s_q)
    h = np.unwrap(h)
    # Curvature over a 5 m window (the samples are 2 m apart; a finer window is noise).
    kappa = np.abs(np.gradient(h, s_q))
    kappa = np.convolve(kappa, np.ones(5) / 5.0, mode="same")
    with np.errstate(divide="ignore"):
        v = np.sqrt(CURVE_LAT_ACCEL_MPS2 / np.maximum(kappa, 1e-9))
    v = np.minimum(v, 100.0)
    for i in range(v.size - 2, -1, -1):  # backward pass: slow down in time for what comes
        v[i] = min(v[i], math.sqrt(v[i + 1] ** 2 + 2.0 * CURVE_DECEL_MPS2 * (s_q[i + 1] - s_q[i])))
    return s_q, v


VIRTUAL_STOP_ID = -1  # obstacle id of the virtual standing car at a yield point
YIELD_LOOKAHEAD_S = 5.0  # [s] look-ahead for crossing conflicts (forecasts, continued at their final velocity)
YIELD_BUFFER_S = 2.0  # [s] the ego passes a conflict point this long before or after a car
YIELD_DECEL_MPS2 = 1.5  # [m/s^2] the speed target lets the ego stop before the conflict at this
YIELD_COMMIT_DECEL_MPS2 = 4.0  # [m/s^2] yield while a stop at this is still possible, else go on


def _yield_paths(obstacles, t: np.ndarray):
    """(obstacle, positions (T, 2), headings (T,)) at times t [s] for every moving obstacle and
    each of its forecast modes that is likely enough: the forecast, linear between its samples
    and continued at its final velocity past its end; constant velocity without a usable one.

    Why the forecasts: a roundabout car's constant-velocity line leaves the ring within a
    second, so the conflict with a car coming round was found only once it was beside the
    entry (measured: `mpc-gt` left the road in 7 of 10 roundabout episodes)."""
    for ob in obstacles:
        if ob.speed < 0.5:
            continue
        start = np.array([ob.x, ob.y])
        # An empty forecast (no samples) or a non-positive step is unusable: such an obstacle
        # falls back to constant velocity (an empty one raised IndexError below, found in review).
        modes = [fc for j, fc in enumerate(ob.forecasts)
                 if (j == 0 or fc.probability >= YIELD_MIN_MODE_PROBABILITY) and fc.positions.shape[0] >= 1 and fc.dt_s > 0
                 and np.all(np.isfinite(fc.positions)) and np.all(np.isfinite(fc.headings))]
        if not modes:
            pos = start + t[:, None] * np.array([ob.vx, ob.vy])
            yield ob, pos, np.full(t.shape, ob.heading)
            continue
        for fc in modes:
            times = fc.dt_s * np.arange(fc.positions.shape[0] + 1)
            pts = np.vstack([start[None, :], fc.positions])
            heads = np.concatenate([[ob.heading], fc.headings])
            pos = np.stack([np.interp(t, times, pts[:, 0]), np.interp(t, times, pts[:, 1])], axis=-1)
            past = t > times[-1]
            if past.any():
                v_end = (pts[-1] - pts[-2]) / fc.dt_s  # pts has >= 2 rows: the start and >= 1 sample
                pos[past] = pts[-1] + (t[past] - times[-1])[:, None] * v_end
            yield ob, pos, np.interp(t, times, np.unwrap(heads))


def _yield_speed(inp: PlanningInput, reference: LanePath, s0: float, v0: float) -> tuple[float, float | None]:
    """(speed target [m/s], arc length [m] of the conflict point or None): the target stops
    the ego before the point where a crossing car's path
    (its forecasts, continued to YIELD_LOOKAHEAD_S: `_yield_paths`) meets the reference path, when both would be there
    within YIELD_BUFFER_S of each other; inf when there is no such conflict, or when the ego
    can no longer stop before it at YIELD_COMMIT_DECEL_MPS2 (it then goes on: braking in the
    junction is worse, measured). Cars driving along the reference are `_follow_speed`'s.

    Why: the 3 s keep-outs alone see a crossing car only once the ego is in the junction, and
    the ego then braked in the crossing car's path (measured: crashes at every intersection)."""
    ego = inp.ego
    s_pts = s0 + np.arange(-2.0, 60.0, 1.0)
    ref_xy, ref_h = reference.sample(s_pts)
    t = np.arange(0.0, YIELD_LOOKAHEAD_S + 1e-9, 0.25)
    best, best_s = float("inf"), None
    for ob, pos, head in _yield_paths(inp.obstacles, t):
        d = np.hypot(pos[:, None, 0] - ref_xy[None, :, 0], pos[:, None, 1] - ref_xy[None, :, 1])  # (T, S)
        reach = 0.5 * (ob.width + ego.width) + 0.5
        hit = np.argwhere(d < reach)
        if hit.size == 0:
            continue
        ti, si = hit[0]
        dh = abs((head[ti] - ref_h[si] + np.pi) % (2 * np.pi) - np.pi)
        if dh < 0.5:
            continue  # along the lane: a leader (or a follower), not crossing traffic
        s_c = s_pts[si] - s0  # [m] ahead of the ego
        t_c = t[ti]
        t_clear = t_c + (ob.length + ego.width + 1.0) / ob.speed  # the car has crossed
        v_ref = max(v0, 2.0)
        t_in = max(s_c - 0.5 * ego.length, 0.0) / v_ref
        t_out = (s_c + 0.5 * ego.length + ob.width) / v_ref
        if t_c > t_out + YIELD_BUFFER_S or t_clear < t_in - YIELD_BUFFER_S:
            continue  # no overlap in time
        stop_at = s_c - (0.5 * ego.length + 0.5 * ob.width + 2.0)
        if v0 * v0 > 2.0 * YIELD_COMMIT_DECEL_MPS2 * max(stop_at, 0.0) + 1.0:
            continue  # too late to stop before it: committed
        v_stop = math.sqrt(2.0 * YIELD_DECEL_MPS2 * max(stop_at, 0.0))
        if v_stop < best:
            best, best_s = v_stop, s0 + s_c
    return best, best_s


def _steer_limits(v_box: np.ndarray, steer_prev: float, cfg: MpcConfig) -> np.ndarray:
    """Steering box per stage (N,) [rad]: the steering whose steady turn at speed v_box (N,)
    [m/s] has |lateral acceleration| = limits.lateral_accel_max_mps2 (capped at steer_max_rad).

    Why: highway-env's kinematic model turns at any speed, so without it an evasive plan at
    13 m/s steered 0.5 rad (~18 m/s^2) and the ego ended up circling across the highway
    (measured, `full` on highway-dense seed 10); no tyre gives more than ~1 g. A speed fixed
    before the solve (not the plan's own) keeps the box a parameter of the QP; a plan slower
    than v_box only turns with less lateral acceleration. The box is relaxed where the last steering and the rate
    limit could not get inside it in time (so the QP stays feasible from u_prev) and where it
    shrinks faster than the rate limit between stages (so `project`'s clipping, which lets
    the box win over the rate limit, never breaks a rate constraint)."""
    lim = cfg.limits
    box = steering_limit_for_lateral_accel(v_box, lim.lateral_accel_max_mps2, cfg.wheelbase_m, lim.steer_max_rad)
    dd = lim.steer_rate_max_radps * cfg.dt_s
    out = np.empty_like(box)
    reach = abs(steer_prev)
    for k, b in enumerate(box.tolist()):
        reach = max(reach - dd, 0.0)
        out[k] = min(max(b, reach), lim.steer_max_rad)
        reach = out[k]
    return out


def build_problem(nlp: MpcNlp, inp: PlanningInput, reference: LanePath) -> ProblemData:
    """The parameters of the NLP for one input (pure function of the input and the config).

    The reference lane is linearised about a nominal motion: from the ego's arc length on the
    lane, the speed moves toward the target at 1.5 m/s^2 (2 m/s^2 when slowing). Obstacle
    forecasts are sampled at k dt; the M closest to the nominal motion (over the horizon) get
    the slots, ordered by (obstacle id, forecast index) so a slot keeps its meaning across
    frames and the warm start's slacks and duals can follow it.
    """
    cfg, cl, lim = nlp.config, nlp.config.clearance, nlp.config.limits
    n, m, dt = nlp.n, nlp.m, cfg.dt_s
    ego = inp.ego
    notes: list[str] = []
    v0 = min(max(ego.speed, 0.0), lim.speed_max_mps)
    if ego.speed < 0.0:
        notes.append(f"ego speed {ego.speed:.3g} m/s < 0 clamped to 0")
    x0 = np.array([ego.x, ego.y, ego.heading, v0])
    # The last applied inputs, clipped into the configured box: otherwise a tighter config
    # than the simulator's range would make the first rate constraint infeasible.
    a_prev = float(np.clip(ego.acceleration, lim.accel_min_mps2, lim.accel_max_mps2))
    # A car decelerating at a_prev < 0 can only ease off at the jerk limit, losing a^2 / (2 j)
    # of speed meanwhile: more than v0 makes `v >= 0` infeasible (measured after a braking
    # fallback near standstill: OSQP 'primal infeasible' every frame). The simulator holds a
    # car at 0 anyway, so the deceleration it can still have is capped at sqrt(2 j v0).
    a_floor = -0.9 * math.sqrt(2.0 * lim.jerk_max_mps3 * v0)
    if a_prev < a_floor:
        notes.append("last deceleration capped (near standstill)")
        a_prev = a_floor
    u_prev = np.array([a_prev, np.clip(ego.steering, -lim.steer_max_rad, lim.steer_max_rad)])

    s0, lat0, _ = reference.project(x0[:2])
    cruise = min(cfg.cruise_speed_mps, lim.speed_max_mps)
    k_dt = dt * np.arange(n + 1)
    # Target speeds first along a constant-speed guess, then along the nominal motion itself.
    curve_s, curve_v = _curve_speed_profile(reference, s0)
    v_tgt = np.minimum(cruise, reference.value_at("speed_limit_mps", s0 + v0 * k_dt))
    v_tgt = np.minimum(v_tgt, np.interp(s0 + v0 * k_dt, curve_s, curve_v))
    v_follow, leader = _follow_speed(inp, reference, s0, v0, cl, n * dt)
    v_yield, s_conflict = _yield_speed(inp, reference, s0, v0)
    obstacles = tuple(inp.obstacles)
    if v_yield < v_follow:
        v_follow = v_yield
        notes.append("yielding to crossing traffic")
    if s_conflict is not None:
        # A speed target alone is tracked too lazily (measured: -0.8 m/s^2 while the plan asked
        # to stop, then too late to stop): a standing virtual car at the conflict point makes
        # the keep-out stop the ego before it, at the headway gap.
        (cx, cy), = reference.sample(np.array([s_conflict]))[0]
        ch = float(reference.sample(np.array([s_conflict]))[1][0])
        fc = Forecast(np.tile([cx, cy], (n, 1)), np.full(n, ch), 1.0, dt)
        obstacles = obstacles + (Obstacle(VIRTUAL_STOP_ID, float(cx), float(cy), ch, 2.0, 3.0, 0.0, 0.0, (fc,)),)
    if v_follow < float(np.max(v_tgt)):
        v_tgt = np.minimum(v_tgt, v_follow)
        notes.append("speed target lowered behind a car ahead")
    v_nom_l = [v0]
    for k in range(n):  # plain floats: 30 steps
        vk = v_nom_l[-1]
        v_nom_l.append(vk + min(max(float(v_tgt[k]) - vk, -2.0 * dt), 1.5 * dt))
    v_nom = np.array(v_nom_l)
    s_nom = s0 + np.concatenate([[0.0], np.cumsum(v_nom[:-1] * dt)])
    v_tgt = np.minimum(np.minimum(cruise, reference.value_at("speed_limit_mps", s_nom)), v_follow)
    v_tgt = np.minimum(v_tgt, np.interp(s_nom, curve_s, curve_v))
    ref_xy, ref_heading = reference.sample(s_nom)
    # Headings near the ego's, so heading errors are small angles, not 2 pi jumps.
    ref_heading = ref_heading + 2 * np.pi * np.round((ego.heading - ref_heading) / (2 * np.pi))
    half_w = 0.5 * ego.width + cl.edge_margin_m
    edge_right = np.maximum(reference.value_at("right_edge_m", s_nom[1:]) - half_w, 0.0)
    edge_left = np.maximum(reference.value_at("left_edge_m", s_nom[1:]) - half_w, 0.0)

    # Nominal ego positions for slot ranking: the reference points plus today's lateral offset
    # fading out over the horizon (how a lane change would go).
    normal = np.stack([-np.sin(ref_heading), np.cos(ref_heading)], axis=-1)
    fade = 1.0 - np.arange(n + 1) / n
    nominal_xy = ref_xy + (lat0 * fade)[:, None] * normal

    candidates = []
    for ob in obstacles:
        half_long = 0.5 * (ob.length + ego.length)
        half_lat = 0.5 * (ob.width + ego.width)
        tracks = [(j, *_forecast_track(ob, j, n, dt), fc.probability) for j, fc in enumerate(ob.forecasts)
                  if np.all(np.isfinite(fc.positions)) and np.all(np.isfinite(fc.headings)) and np.isfinite(fc.probability)]
        if not tracks:
            # No usable forecast: constant velocity, so the obstacle is never ignored.
            tracks = [(-1, *_constant_velocity_track(ob, n, dt), 1.0)]
            if ob.forecasts:
                notes.append(f"obstacle {ob.obstacle_id}: non-finite forecasts replaced by constant velocity")
        for j, xy, head, prob in tracks:
            dist = np.hypot(*(xy - nominal_xy[1:]).T)
            k = int(np.argmin(dist))
            if dist[k] <= cl.range_m:
                hl, hw = half_long, half_lat
                if cl.oriented_extents:
                    hl, hw = oriented_half_extents(ob, ego, float(ref_heading[k + 1] - head[k]))
                candidates.append((float(dist[k]), ob.obstacle_id, j, xy, head, float(np.clip(prob, 0.0, 1.0)), hl, hw))
    candidates.sort(key=lambda c: (c[0], -c[5]))
    if len(candidates) > m:
        notes.append(f"{len(candidates) - m} obstacle forecasts beyond the {m} slots ignored (farthest first)")
    chosen = sorted(candidates[:m], key=lambda c: (c[1], c[2]))

    slot_xy = np.tile(x0[:2] + _FAR_M, (n, m, 1))
    slot_head = np.zeros((n, m))
    axes = np.ones((m, 2))
    plain_axes = np.ones((m, 2))
    slot_weight = np.zeros(m)
    headway_on_plan = np.zeros(m)
    keys = []
    obs_by_id = {ob.obstacle_id: ob for ob in obstacles}
    centre_xy = slot_xy.copy()
    for j, (_, oid, fidx, xy, head, prob, hl, hw) in enumerate(chosen):
        slot_xy[:, j] = xy
        slot_head[:, j] = head
        # Headway only on the side that faces the ego: behind a car ahead of the ego (the
        # ego's own time gap, headway_s x ego speed), in front of a car behind it (half its
        # time gap, headway_s / 2 x its speed). A keep-out stretched both ways made a car
        # 25 m ahead in the target lane block every lane change (measured: never complied).
        ob = obs_by_id[oid]
        c0, s0_ = math.cos(ob.heading), math.sin(ob.heading)
        ego_ahead = c0 * (ego.x - ob.x) + s0_ * (ego.y - ob.y) > 0.0
        # ... and only for a car in the ego's path (beside the ego, or on the reference lane):
        # a car in the next lane is passed, not followed (a headway on it pushed the ego off
        # the road while overtaking, measured on merge).
        lat_ego = abs(-s0_ * (ego.x - ob.x) + c0 * (ego.y - ob.y))
        _, lat_ref, _ = reference.project(np.array([ob.x, ob.y]))
        w_ref = float(reference.value_at("width_m", np.array([s0]))[0])
        in_path = lat_ego < 0.5 * (ob.width + ego.width) + 0.5 or abs(lat_ref) < 0.5 * w_ref + 0.5
        headway = cl.headway_s if in_path else 0.0
        # The headway behind a car ahead: on the plan's speed per stage (in the NLP, through
        # obs_headway), or on today's speed for the whole horizon. With today's speed a plan
        # that stops behind a standing car sits inside that room for the rest of the horizon,
        # and driving through the car paid less (measured: one lane, 15 m/s, a car standing
        # 20-35 m ahead, every plan went through it with status ok).
        on_plan = cl.headway_speed == "plan" and not ego_ahead
        headway_on_plan[j] = headway if on_plan else 0.0
        ext_back = cl.margin_long_m + (0.0 if ego_ahead or on_plan else headway * v0)
        ext_front = cl.margin_long_m + (0.5 * headway * ob.speed if ego_ahead else 0.0)
        shift = 0.5 * (ext_front - ext_back)
        centre_xy[:, j] = xy + shift * np.stack([np.cos(head), np.sin(head)], axis=-1)
        axes[j] = (_SUPER * hl + 0.5 * (ext_front + ext_back), _SUPER * hw + cl.margin_lat_m)
        plain_axes[j] = (_SUPER * hl, _SUPER * hw)
        slot_weight[j] = prob
        keys.append((oid, fidx))

    sl = nlp.param_slices
    p = np.empty(nlp.param_layout.size)
    p[sl["u_prev"]] = u_prev
    p[sl["ref_xy"]] = ref_xy.ravel()  # (N+1, 2) row-major == (2, N+1) column-major
    p[sl["ref_heading"]] = ref_heading
    p[sl["v_target"]] = v_tgt
    p[sl["v_nominal"]] = v_nom
    # The box's speed: the nominal speed, raised toward the target as fast as the plan could
    # accelerate (an evasive plan accelerates past the nominal speed, measured: 14 -> 22 m/s in
    # 3 s, so boxes at v_nom gave 11 m/s^2). Not an upper bound on the plan's speed: a plan that
    # keeps a speed above v_box (starting faster than its target, or above a lowered follow
    # target) could turn harder than the limit (up to ~10 m/s^2 in review probes), so
    # `MpcPlanner` re-solves such a plan once with the box at the plan's own speeds.
    v_box = np.minimum(v0 + lim.accel_max_mps2 * dt * np.arange(n), np.maximum(v_nom[:-1], float(np.max(v_tgt))))
    p[sl["steer_limit"]] = _steer_limits(v_box, float(u_prev[1]), cfg)
    p[sl["edge_right"]] = edge_right
    p[sl["edge_left"]] = edge_left
    p[sl["obs_xy"]] = centre_xy.ravel()  # keep-out centres (headway-shifted); slot_xy: the boxes
    p[sl["obs_heading"]] = slot_head.ravel()
    p[sl["obs_axes"]] = axes.ravel()
    p[sl["obs_headway"]] = headway_on_plan
    p[sl["slot_weight"]] = slot_weight
    p[sl["weights"]] = nlp.weights
    return ProblemData(x0=x0, u_prev=u_prev, p=p, slot_keys=tuple(keys), slot_axes=plain_axes,
                       slot_xy=slot_xy, slot_heading=slot_head, notes=tuple(notes),
                       lane_width_m=float(reference.value_at("width_m", np.array([s0]))[0]), box_speed=v_box)


# --------------------------------------------------------------------------------------------
# The planner
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class MpcState:
    """What the planner carries from one frame to the next (explicit, so a test can build it):
    time_s [s] of the last solved problem, w its solution, y the OSQP duals (None for IPOPT),
    slot_keys of that problem, trajectory the last plan returned, shifted_count the frames in a
    row that used the shifted-plan fallback."""

    time_s: float
    w: np.ndarray | None
    y: np.ndarray | None
    slot_keys: tuple[tuple[int, int], ...]
    trajectory: Trajectory
    shifted_count: int = 0


@dataclass(frozen=True)
class SolveOutcome:
    """One solver run: ok, w (the projected solution), objective, violation, iterations,
    solve_time_ms [ms], reason (why not ok), duals y (OSQP only)."""

    ok: bool
    w: np.ndarray | None
    objective: float = float("nan")
    violation: float = float("inf")
    iterations: int = 0
    solve_time_ms: float = 0.0
    reason: str = ""
    y: np.ndarray | None = field(default=None, repr=False)

    def noted(self, note: str, solve_time_ms: float) -> SolveOutcome:
        """This outcome with `note` appended to its reason and the given total solve time."""
        return dataclasses.replace(self, reason="; ".join(r for r in (self.reason, note) if r), solve_time_ms=solve_time_ms)


class MpcPlanner:
    """The MPC planner (implements planner.types.Planner). `MpcPlanner(config)`; `reset()`
    before an episode; `plan(inp) -> PlanResult` each frame, never raising on bad input."""

    def __init__(self, config: MpcConfig | None = None, *, name: str = "mpc") -> None:
        self.config = config if config is not None else MpcConfig()
        self.name = name
        self.nlp = MpcNlp(self.config)
        self.state: MpcState | None = None
        self._osqp: osqp.OSQP | None = None
        if self.config.solver.name == "sqp_osqp":
            self._setup_osqp()
        else:
            self.nlp.ipopt()
        self.last_problem: ProblemData | None = None
        # [ms] solve time of the first solve of the last plan (from the warm start), without
        # the escape solves that `solve_time_ms` of the plan's stats adds: benchmarks compare
        # single solves with it (NaN when the last plan did not reach the solver).
        self.last_first_solve_ms: float = float("nan")

    def reset(self) -> None:
        self.state = None

    # -- OSQP setup, once ----------------------------------------------------------------------

    def _setup_osqp(self) -> None:
        nlp, s = self.nlp, self.config.solver
        A_sp, P_sp = nlp.A_sparsity, nlp.P_sparsity
        # Placeholder values: nonzero everywhere in the pattern, so no entry is dropped at setup
        # (updates must keep the same number of nonzeros); P's placeholder is diagonally
        # dominant so setup sees a convex problem.
        a_data = np.ones(A_sp.nnz())
        A = sp.csc_matrix((a_data, np.array(A_sp.row()), np.array(A_sp.colind())), shape=(A_sp.size1(), A_sp.size2()))
        p_rows, p_col = np.array(P_sp.row()), np.array(P_sp.colind())
        cols = np.repeat(np.arange(P_sp.size2()), np.diff(p_col))
        p_data = np.where(p_rows == cols, float(P_sp.size2()), 1e-3)
        P = sp.csc_matrix((p_data, p_rows, p_col), shape=(P_sp.size1(), P_sp.size2()))
        self._osqp = osqp.OSQP()
        self._osqp.setup(P, np.zeros(nlp.nw), A, -np.ones(A.shape[0]), np.ones(A.shape[0]),
                         verbose=False, eps_abs=s.osqp_eps_abs, eps_rel=s.osqp_eps_rel, max_iter=s.osqp_max_iter,
                         polishing=False, warm_starting=True, adaptive_rho=True, check_termination=s.osqp_check_termination,
                         alpha=s.osqp_alpha)

    # -- the step -----------------------------------------------------------------------------

    def plan(self, inp: PlanningInput, proposal: Trajectory | None = None) -> PlanResult:
        """1. validate the input; 2. build the NLP's parameters; 3. warm start from the shifted
        previous solution (or from `proposal`, another planner's trajectory from now at the same
        dt, where that starts lower: the `hybrid` stack); 4. solve; 5. accept, or fall back
        (shifted plan, then braking)."""
        cfg = self.config
        try:
            bad = self._invalid_reason(inp)
        except Exception as exc:  # a malformed input must not escape as an exception
            bad = f"malformed input: {exc!r}"
        if bad is not None:
            self.state = None
            traj = braking_trajectory(inp.ego if isinstance(getattr(inp, "ego", None), EgoState) else EgoState(0, 0, 0, 0),
                                      cfg.horizon_s, cfg.dt_s, cfg.brake_decel_mps2)
            return PlanResult(PlanStatus.INVALID_INPUT, traj, PlanStats(fallback="brake", reason=bad, solver=cfg.solver.name))

        notes: list[str] = []
        obstacles = tuple(ob for ob in inp.obstacles if ob.is_finite())
        if len(obstacles) != len(inp.obstacles):
            notes.append(f"{len(inp.obstacles) - len(obstacles)} non-finite obstacles dropped")
        reference = inp.reference
        if not inp.command_feasible:
            reference = inp.current_lane  # the contract: keep the current lane
            notes.append(f"command {inp.command.value} infeasible: keeping the current lane")
        inp_clean = PlanningInput(inp.time_s, inp.ego, obstacles, reference, inp.current_lane, inp.command,
                                  inp.left_lane, inp.right_lane, inp.command_feasible, inp.dt_s)

        try:
            data = build_problem(self.nlp, inp_clean, reference)
            self.last_problem = data
            notes.extend(data.notes)
            w0, y0 = self._warm_start(inp.time_s, data)
            if proposal is not None:
                w0, used = self._proposal_guess(w0, proposal, data)
                notes.append("started from the proposal" if used else "proposal started higher: not used")
            self.last_first_solve_ms = float("nan")
            outcome = self._solve(data, w0, y0)
            self.last_first_solve_ms = outcome.solve_time_ms
            outcome = self._escape(data, outcome)
            data, outcome = self._hold_turn_limit(data, outcome)
            data, outcome = self._hold_lane_change(inp_clean, data, outcome)
            outcome = self._avoid_planned_collision(data, outcome)
            self.last_problem = data
        except Exception as exc:  # numerical trouble in CasADi/OSQP must become a fallback
            data, outcome = None, SolveOutcome(False, None, reason=f"solver exception: {exc!r}")

        if outcome.ok:
            traj = self._trajectory(outcome.w)
            self.state = MpcState(inp.time_s, outcome.w, outcome.y, data.slot_keys, traj, 0)
            status = PlanStatus.OK if inp.command_feasible else PlanStatus.COMMAND_INFEASIBLE
            stats = PlanStats(outcome.solve_time_ms, outcome.iterations, self.nlp.term_costs(outcome.w, data),
                              outcome.violation, None, "; ".join([r for r in (outcome.reason, *notes) if r]), cfg.solver.name)
            return PlanResult(status, traj, stats)
        return self._fallback(inp, data, outcome, notes)

    # A plan this deep (normalised) into a keep-out tries the escape guesses. 0.3 left the SQP
    # stuck braking behind a car on its own line (a saddle: no lateral gradient) with a
    # shallower intrusion, at 2-9x IPOPT's objective from the same warm start (measured on
    # recorded merge / highway-dense frames); 0.1 finds IPOPT's swerve.
    ESCAPE_SLACK = 0.1

    def _escape(self, data: ProblemData, outcome: SolveOutcome) -> SolveOutcome:
        """Multi-start for emergencies: when the solve failed, or its plan runs deep into an
        obstacle's keep-out (or sits on a keep-out's saddle, see SADDLE_SLACK), solve again
        from guesses that track the reference shifted one lane width to the left and to the
        right, and keep the best solved plan (lowest objective). The solve time reported is
        that of all three solves.

        Why: a car dead ahead on the ego's line is a saddle of the keep-out (no lateral
        gradient on its centreline), and braking alone could not avoid it: from the straight
        guess the SQP converged to braking a little and driving through the car (measured).
        Deterministic; costs two more solves, only in those frames. (Shorter solves from the
        escape guesses, only the best one iterating on, were tried: from a guess deep in a
        keep-out the objective falls by 30x over 6 iterations, so the ranking after 2-4 is
        not the final one, measured: 1 of 160 bench problems 22% above IPOPT.)"""
        nlp = self.nlp
        if outcome.ok and not self._needs_escape(outcome.w, data):
            return outcome
        best, spent = outcome, outcome.solve_time_ms
        # An escape may not leave the road further than the plan it replaces does (edge slack
        # beyond ESCAPE_EDGE_TOLERANCE_M): in a roundabout replay (`mpc-gt`, seed 1) the escape
        # plans ran 6-8 m right of the entry lane, past its edge, away from a car coming round
        # the ring, where braking was the answer. (On its own this changed no roundabout
        # outcome of seeds 0-9; yielding on the forecasts did, see `_yield_paths`.)
        edge_allowed = max(self._edge_excess(outcome.w), self.ESCAPE_EDGE_TOLERANCE_M) if outcome.ok else float("inf")
        # Nor may it trade a plan clear of every likely forecast box for one through a box:
        # `_avoid_planned_collision` would then replace it by a stop, solved from a guess
        # whose basin (clear or through) differed between SQP and IPOPT and with the OSQP
        # object's history. On the bench's recorded problems 88 and 90 both solvers' first
        # plans were clear (within 1e-4 of each other), both escapes ran through a box, and
        # SQP ended on the unsolved stopping guess at 62-73x IPOPT's objective (found in review).
        # "Clear" with a margin: the plain test's superellipse (through the corners of the two
        # cars' summed half-sizes) assumes both point the same way, and an ego yawed in a lane
        # change reaches past it: in tests/planner/test_mpc.py::
        # test_plan_holds_the_lane_change_where_the_current_lane_clears the first plan, yawed
        # 0.23 rad, overlaps the car beside at stage 16 while the plain test calls it clear, and
        # kept, it was not mended by the lane-change hold as the escape's plan had been. So the
        # kept plan must clear the superellipse grown by 2**0.25 again (half-axes sqrt(2) x the
        # summed half-sizes). On the bench's problems 88 and 90 the rule still acts.
        must_clear = (outcome.ok and self.config.stop_before_collision
                      and self._planned_hit(nlp.unpack(outcome.w)[0], data, axes_scale=_SUPER) is None)
        refused: int | None = None  # the obstacle the first refused candidate runs through
        for off in (-data.lane_width_m, data.lane_width_m):
            w0 = nlp.project(nlp.tracking_guess(data, off), data)
            cand = self._solve(data, w0, None)
            spent += cand.solve_time_ms
            if cand.ok and (not best.ok or cand.objective < best.objective) and self._edge_excess(cand.w) <= edge_allowed:
                hit = self._planned_hit(nlp.unpack(cand.w)[0], data) if must_clear else None
                if hit is None:
                    best = cand
                elif refused is None:
                    refused = hit[0]
        if best is outcome:
            if refused is not None:
                return outcome.noted(f"escape plan through obstacle {refused} not taken (the plan it would replace is clear)", spent)
            return dataclasses.replace(outcome, solve_time_ms=spent)
        return best.noted("escape guess used", spent)

    def _hold_turn_limit(self, data: ProblemData, outcome: SolveOutcome) -> tuple[ProblemData, SolveOutcome]:
        """Re-solve once where the plan turns harder than limits.lateral_accel_max_mps2 at its
        own speed: the steering box was computed before the solve for `data.box_speed`, and a
        plan that keeps a higher speed (it starts faster than its target, or stays above a
        lowered follow speed) gets a box that is too wide for it (review probes: 9.7-10.0 m/s^2
        against 8). The second solve takes the box at max(box speed, plan speed) per stage and
        starts from the first plan; its own plan is kept if it solves and runs no deeper into a
        keep-out than the first (by ESCAPE_SLACK; a still faster plan is left to the
        controller's cap at the current speed), else the first one is, with a note.
        Returns the problem the kept plan solves and its outcome (solve time: both solves)."""
        nlp, cfg = self.nlp, self.config
        if not outcome.ok or data.box_speed is None or not np.isfinite(cfg.limits.lateral_accel_max_mps2):
            return data, outcome
        X, U = nlp.unpack(outcome.w)
        v_plan = np.maximum(X[:-1, 3], X[1:, 3])  # the faster end of each stage
        v_box = np.maximum(data.box_speed, v_plan)
        limit = _steer_limits(v_box, float(data.u_prev[1]), cfg)
        if np.all(np.abs(U[:, 1]) <= limit + self.TURN_LIMIT_TOLERANCE_RAD):
            return data, outcome
        p = data.p.copy()
        p[nlp.param_slices["steer_limit"]] = limit
        tight = dataclasses.replace(data, p=p, box_speed=v_box)
        cand = self._solve(tight, nlp.project(U, tight), outcome.y)
        spent = outcome.solve_time_ms + cand.solve_time_ms
        if cand.ok and self._obstacle_slack(cand.w) <= self._obstacle_slack(outcome.w) + self.ESCAPE_SLACK:
            return tight, cand.noted("re-solved with the steering box at the plan's speeds", spent)
        why = cand.reason if not cand.ok else "deeper into a keep-out"
        return data, outcome.noted(f"re-solve at the plan's speeds failed ({why}): first plan kept", spent)

    def _obstacle_slack(self, w: np.ndarray) -> float:
        """The plan's deepest normalised keep-out intrusion (0: clear of every keep-out)."""
        return float(np.max(w[self.nlp.iso: self.nlp.ise], initial=0.0))

    def _hold_lane_change(self, inp: PlanningInput, data: ProblemData, outcome: SolveOutcome) -> tuple[ProblemData, SolveOutcome]:
        """A lane-change plan (the reference is not the current lane) whose own boxes overlap an
        obstacle's likely forecast box (`_planned_hit`) is solved again with the current lane as
        the reference, from a guess that tracks it, and that plan goes through
        `_avoid_planned_collision` on its own problem (replaced by a stop in the current lane
        where it hits something and such a stop clears). The current lane's plan is kept instead
        where it clears every likely box (the lane change waits: the next frame plans it again);
        else the lane change's plan goes on to `_avoid_planned_collision`. Returns the problem
        the kept plan solves and its outcome (solve time: all solves).

        Why: the only other way out, `_avoid_planned_collision` on the lane change's problem,
        brakes along the lane change's own path, which runs through the car beside the ego. In
        an `exit` crash of `full` (seed 289, stop 33) the car was tracked within 0.5 m, the
        route's lane change drove into it, and no stopping plan cleared it; in a `highway-dense`
        crash (`full`, seed 317, this code's predecessor) a right-change command came with a car
        2.8 m ahead in the target lane, and the ego steered into it. Only frames whose
        lane-change plan hits something pay the extra solves (and the problem build)."""
        changing = inp.reference is not inp.current_lane and not np.array_equal(inp.reference.points, inp.current_lane.points)
        if not (outcome.ok and self.config.hold_lane_change and changing):
            return data, outcome
        hit = self._planned_hit(self.nlp.unpack(outcome.w)[0], data)
        if hit is None:
            return data, outcome
        nlp = self.nlp
        keep = build_problem(nlp, dataclasses.replace(inp, reference=inp.current_lane), inp.current_lane)
        cand = self._solve(keep, nlp.project(nlp.tracking_guess(keep), keep), None)
        cand = self._avoid_planned_collision(keep, cand)
        spent = outcome.solve_time_ms + cand.solve_time_ms
        if cand.ok and self._planned_hit(nlp.unpack(cand.w)[0], keep) is None:
            note = f"lane change held: its plan hits obstacle {hit[0]} at {hit[1] * self.config.dt_s:.1f} s, the current lane's clears"
            return keep, cand.noted(note, spent)
        # Not "whichever hits later": a current-lane plan that hits a standing car ahead later
        # than the lane change hits the car beside would drive through the standing car (review
        # probe); the lane change's own stop is tried next (`_avoid_planned_collision`).
        note = f"lane change plan hits obstacle {hit[0]}; the current lane's plan does not clear either"
        return data, outcome.noted(note, spent)

    def _avoid_planned_collision(self, data: ProblemData, outcome: SolveOutcome) -> SolveOutcome:
        """A plan whose own boxes overlap an obstacle's likely forecast box (plain boxes, no
        margins or headway; `_planned_hit`) is solved again from a stopping guess (full
        braking along the reference), and a stopping plan that clears every likely box is kept
        instead, whatever its objective: the solved one, else the guess itself (the dynamics
        rolled out within every bound and rate limit, so a plan in its own right).

        Why: the keep-outs are soft, and a plan that stops behind a standing car inside its
        headway room (headway x today's speed, behind the car, for the whole horizon) pays
        more slack than one that drives through the car in a few stages: on one lane at
        15 m/s, a car standing 20-35 m ahead, every plan drove through it with status ok,
        also at 35 m where a stop fits (measured). Only frames whose plan hits something pay
        the extra solve. Where no stopping plan clears (too close to stop), the first plan is
        kept and the reason says so: preferring a stop that merely hits later was tried, and
        at the junctions it stopped `full` in the crossing traffic's path (off-road endings
        5 -> 8 of 80, seeds 0-9)."""
        if not outcome.ok or not self.config.stop_before_collision:
            return outcome
        hit = self._planned_hit(self.nlp.unpack(outcome.w)[0], data)
        if hit is None:
            return outcome
        nlp = self.nlp
        w_stop, f_stop = nlp.project_eval(nlp.tracking_guess(data, stop=True), data)
        cand = self._solve(data, w_stop, None)
        spent = outcome.solve_time_ms + cand.solve_time_ms
        if not (cand.ok and self._planned_hit(nlp.unpack(cand.w)[0], data) is None):
            # From the stopping guess the solver can slide back to driving through.
            if self._planned_hit(nlp.unpack(w_stop)[0], data) is not None:
                note = f"plan hits obstacle {hit[0]} at {hit[1] * self.config.dt_s:.1f} s: no stopping plan clears it"
                return outcome.noted(note, spent)
            cand = SolveOutcome(True, w_stop, f_stop, nlp.violation(w_stop, data), cand.iterations, cand.solve_time_ms,
                                "the stopping guess, not solved")
        note = f"plan through obstacle {hit[0]} replaced by a stopping plan"
        return cand.noted(note, spent)

    def _planned_hit(self, X: np.ndarray, data: ProblemData, *, likely_only: bool = True,
                     axes_scale: float = 1.0) -> tuple[int, int] | None:
        """(obstacle id, stage k >= 1) of the earliest planned position X[k] (X: (N+1, >= 2)
        states from now) inside an obstacle's forecast box (plain semi-axes, the NLP's
        superellipse), or None. likely_only: only forecasts with probability >=
        YIELD_MIN_MODE_PROBABILITY, and every obstacle's first. axes_scale: the superellipse's
        semi-axes (already through the summed box's corners) times this, a margin (`_escape`).

        The box is the keep-out's shape without margins: with `clearance.oriented_extents` off,
        both cars' half-lengths along the obstacle's heading and their half-widths across it,
        the Minkowski sum only for cars pointing the same way (for a car crossing at 90 degrees
        too short across, 2.4 m where the cars reach 3.5 m, and too long along: a stopping plan
        "clear" of a crossing car could still touch it); with it on (the default), those sums
        grown to the ego box's extents at the relative heading (`oriented_half_extents`), so
        across a crossing car it reaches 2**0.25 x 3.5 m (still too long along). Tried at stop 39 and reverted: this
        test OR the two cars' oriented boxes overlapping at each stage (their planned and
        forecast headings, `planner.types.oriented_boxes_overlap`), with `_escape`'s margin
        dropped for it. `mpc-gt` crashed 6 of 160 against 6, `full` 6 of 80 against 2 (the four
        new ones at the junctions, the roundabout and highway-dense; docs/history.md, stop 39)."""
        n = min(self.nlp.n, X.shape[0] - 1)
        weights = data.p[self.nlp.param_slices["slot_weight"]]
        pos = X[1:n + 1, :2]
        first: tuple[int, int] | None = None
        for j, (oid, fidx) in enumerate(data.slot_keys):
            if likely_only and fidx > 0 and weights[j] < YIELD_MIN_MODE_PROBABILITY:
                continue
            xy, head = data.slot_xy[:n, j], data.slot_heading[:n, j]
            d = pos - xy
            lon = np.cos(head) * d[:, 0] + np.sin(head) * d[:, 1]
            lat = -np.sin(head) * d[:, 0] + np.cos(head) * d[:, 1]
            a_lon, a_lat = axes_scale * data.slot_axes[j, 0], axes_scale * data.slot_axes[j, 1]
            inside = np.flatnonzero((lon / a_lon) ** 4 + (lat / a_lat) ** 4 < 1.0)
            if inside.size and (first is None or inside[0] + 1 < first[1]):
                first = (oid, int(inside[0]) + 1)
        return first

    # Steering [rad] a plan may exceed its box at its own speed by before it is re-solved (the
    # QP's bounds hold to OSQP's tolerance, not exactly).
    TURN_LIMIT_TOLERANCE_RAD = 1e-4

    # ... and so does a shallower intrusion (normalised slack above this) whose deepest point
    # lies on the keep-out's centreline (|lateral| / lateral semi-axis below SADDLE_LATERAL):
    # there the keep-out has no lateral gradient, and the SQP (whose QP Hessian has no
    # constraint curvature) stays on that saddle, braking, where IPOPT swerves: measured on
    # the recorded bench problems, 40-160% above IPOPT's objective in 9 of 160 frames, all
    # with |lateral| / axis < 0.003, while intrusions off the centreline (following at a
    # headway, passing) matched IPOPT; 0.02 / 0.05 add an escape in ~10% of frames. SQP only.
    SADDLE_SLACK = 0.02
    SADDLE_LATERAL = 0.05

    ESCAPE_EDGE_TOLERANCE_M = 0.3  # [m] beyond the road edge (with its margin) an escape plan may go

    def _edge_excess(self, w: np.ndarray) -> float:
        """The plan's largest road-edge slack [m]: how far it goes beyond an edge (with margin)."""
        return float(np.max(w[self.nlp.ise:], initial=0.0))

    def _needs_escape(self, w: np.ndarray, data: ProblemData) -> bool:
        nlp = self.nlp
        s = w[nlp.iso: nlp.ise]
        if s.size == 0:
            return False
        j_max = int(np.argmax(s))
        s_max = float(s[j_max])
        if s_max > self.ESCAPE_SLACK:
            return True
        if s_max <= self.SADDLE_SLACK or self.config.solver.name == "ipopt":
            return False  # IPOPT's exact Hessian has the keep-out's negative curvature: no saddle trap
        k, j = divmod(j_max, nlp.m)  # slack (k = 1..N, slot j) at k - 1, j
        sl = nlp.param_slices
        ox, oy = data.p[sl["obs_xy"]][2 * j_max: 2 * j_max + 2]
        th = data.p[sl["obs_heading"]][j_max]
        b = data.p[sl["obs_axes"]][2 * j + 1]
        x, y = w[nlp.ix + NX * (k + 1)], w[nlp.ix + NX * (k + 1) + 1]
        lat = -math.sin(th) * (x - ox) + math.cos(th) * (y - oy)
        return abs(lat) < self.SADDLE_LATERAL * b

    def _invalid_reason(self, inp: PlanningInput) -> str | None:
        ego = inp.ego
        if not ego.is_finite() or not (np.isfinite(ego.length) and np.isfinite(ego.width)):
            return "ego state is not finite"
        for name, lane in (("reference", inp.reference), ("current_lane", inp.current_lane)):
            if not _sanitize_lane(lane):
                return f"{name} lane geometry is not finite"
        for ob in inp.obstacles:
            if ob.is_finite() and boxes_overlap((ego.x, ego.y, ego.heading, ego.length, ego.width),
                                                (ob.x, ob.y, ob.heading, ob.length, ob.width)):
                return f"obstacle {ob.obstacle_id} overlaps the ego at t=0"
        return None

    def _warm_start(self, time_s: float, data: ProblemData) -> tuple[np.ndarray, np.ndarray | None]:
        nlp = self.nlp
        st = self.state
        steps = None
        if st is not None and st.w is not None:
            steps = int(round((time_s - st.time_s) / self.config.dt_s))
            if not 1 <= steps <= nlp.n:
                steps = None
        if steps is None:
            return nlp.project(nlp.tracking_guess(data), data), None
        w_map, y_map = nlp.shift_maps(steps)
        X, U = nlp.unpack(st.w[w_map])
        w0, _ = self._best_start(U, X, data, *nlp.project_eval(U, data))
        y0 = None
        if st.y is not None:
            y0 = np.append(st.y, 0.0)[y_map]
            # Obstacle slots follow their (id, forecast) key; a new key starts with zero duals.
            old = {k: j for j, k in enumerate(st.slot_keys)}
            obs_rows = nlp.ig_obs + nlp.m * np.arange(nlp.n)[:, None] + np.arange(nlp.m)[None, :]  # (N, M)
            src_rows = y0[obs_rows].copy()  # shifted, in old slot order
            new_obs = np.zeros_like(src_rows)
            for j, key in enumerate(data.slot_keys):
                if key in old:
                    new_obs[:, j] = src_rows[:, old[key]]
            y0[obs_rows] = new_obs
        return w0, y0

    def _proposal_guess(self, w0: np.ndarray, proposal: Trajectory, data: ProblemData) -> tuple[np.ndarray, bool]:
        """The lower-objective start of w0 and the proposal (its inputs replayed, and its motion
        tracked with feedback from the real state, as for the shifted plan)."""
        nlp = self.nlp
        n = nlp.n
        if proposal.t_s.size < n + 1 or abs(proposal.dt_s - self.config.dt_s) > 1e-9 or not proposal.is_finite():
            return w0, False
        U = np.column_stack([proposal.acceleration[:n], proposal.steering[:n]])
        X = np.column_stack([proposal.x[: n + 1], proposal.y[: n + 1], proposal.heading[: n + 1], proposal.speed[: n + 1]])
        best, _ = self._best_start(U, X, data, w0, nlp.objective(w0, data), replay=True)
        return best, best is not w0

    def _best_start(self, U: np.ndarray, X: np.ndarray, data: ProblemData, w_best: np.ndarray, f_best: float, *,
                    replay: bool = False) -> tuple[np.ndarray, float]:
        """The lower-objective primal start of (w_best, f_best) and the guesses from a motion
        (inputs U (N, 2), states X (N+1, 4)): its inputs replayed from the current state (with
        `replay`) and its motion tracked with feedback from the current state (see
        MpcNlp._tracking_function). A non-finite objective never wins."""
        nlp = self.nlp
        f_best = f_best if np.isfinite(f_best) else np.inf
        guesses = ([U] if replay else []) + [nlp.track_fun(U.ravel(), X.ravel(), data.x0, data.p)[0]]
        for guess in guesses:
            w, f = nlp.project_eval(guess, data)
            if np.isfinite(f) and f < f_best:
                w_best, f_best = w, f
        return w_best, f_best

    def _solve(self, data: ProblemData, w0: np.ndarray, y0: np.ndarray | None) -> SolveOutcome:
        if self.config.solver.name == "ipopt":
            return self._solve_ipopt(data, w0)
        return self._solve_sqp(data, w0, y0)

    def _solve_sqp(self, data: ProblemData, w0: np.ndarray, y0: np.ndarray | None) -> SolveOutcome:
        """Projected SQP with a merit check. Each iterate is a projected point (inputs clipped,
        rolled out exactly, slacks minimal: `MpcNlp.project`), so it satisfies dynamics, bounds
        and the soft constraints, and its objective is an exact merit. A QP step is taken only
        if the projected point it leads to lowers that objective (else half of it, else the SQP
        stops). That makes an inexact QP answer usable without trusting it: OSQP's iterate at
        'solved inaccurate' / 'maximum iterations reached' is a step to test, not a solution
        (those steps are counted in the reason). Any other status, or a non-finite step, ends
        the SQP; with no accepted step at all the solve fails (fallback)."""
        nlp, s = self.nlp, self.config.solver
        t0 = time.perf_counter()
        budget_s = s.time_budget_ms * 1e-3
        bounds = nlp.bounds(data)
        lbg, ubg, lbx, ubx = bounds
        bidx = nlp.qp_bound_idx
        lbx_b, ubx_b = lbx[bidx], ubx[bidx]
        w = w0.copy()
        f_cur = nlp.objective(w, data)
        _, U = nlp.unpack(w)
        U = U.copy()
        qp = self._osqp
        Px = nlp.hess_fun(w, data.p)[0].copy()
        y = y0
        accepted, inexact, it = 0, 0, 0
        stop = ""
        usable = (osqp.SolverStatus.OSQP_SOLVED, osqp.SolverStatus.OSQP_SOLVED_INACCURATE, osqp.SolverStatus.OSQP_MAX_ITER_REACHED)
        for it in range(1, s.sqp_iterations + 1):
            if not nlp.hessian_constant and it > 1:
                Px = nlp.hess_fun(w, data.p)[0].copy()
            grad, g, Ax = nlp.qp_fun(w, data.p)
            wb = w[bidx]
            l = np.concatenate([lbg - g, lbx_b - wb])
            u = np.concatenate([ubg - g, ubx_b - wb])
            if it == 1 or not nlp.hessian_constant:
                qp.update(q=grad, l=l, u=u, Px=Px, Ax=Ax)
            else:
                qp.update(q=grad, l=l, u=u, Ax=Ax)
            qp.warm_start(x=np.zeros(nlp.nw), y=y if y is not None else np.zeros(nlp.n_qp_rows))
            res = qp.solve(raise_error=False)
            status = res.info.status_val
            # OSQP 1.x returns a finite but meaningless x when infeasible: the status decides.
            if status not in usable:
                stop = f"OSQP status '{res.info.status}' at SQP iteration {it}"
                break
            d = res.x
            if not np.all(np.isfinite(d)):
                stop = f"non-finite QP step at SQP iteration {it}"
                break
            _, U_step = nlp.unpack(w + d)
            step_ok = False
            for frac in (1.0, 0.5, 0.25):
                U_try = U + frac * (U_step - U)
                w_try, f_try = nlp.project_eval(U_try, data)
                if np.isfinite(f_try) and f_try <= f_cur + 1e-9 * max(1.0, abs(f_cur)):
                    step_ok = True
                    break
            if not step_ok:
                stop = f"no descent at SQP iteration {it}" if status == osqp.SolverStatus.OSQP_SOLVED else \
                    f"OSQP status '{res.info.status}' at SQP iteration {it}: step rejected (no descent)"
                break
            accepted += 1
            inexact += status != osqp.SolverStatus.OSQP_SOLVED
            step_max = float(np.max(np.abs(w_try - w)))
            decrease = f_cur - f_try
            w, f_cur, U = w_try, f_try, U_try
            y = res.y
            if step_max < s.sqp_tol or decrease <= s.sqp_ftol * max(abs(f_cur), 1.0):
                break
            if s.enforce_time_budget and time.perf_counter() - t0 > budget_s:
                break
        elapsed_ms = 1e3 * (time.perf_counter() - t0)
        if accepted == 0:
            if stop.startswith("no descent"):
                # The QP was solved and no step along it improves the (feasible, projected) warm
                # start: that point is the SQP's answer, judged like any other.
                return self._judge(w, data, 0, elapsed_ms, y0, bounds, "no descent from the warm start: kept it")
            return SolveOutcome(False, None, iterations=it, solve_time_ms=elapsed_ms, reason=stop or "no SQP step accepted")
        notes = []
        if inexact:
            notes.append("inexact QP steps accepted (merit decreased)")
        if stop and "no descent" not in stop:
            notes.append(stop.split(" at SQP")[0] + ": SQP stopped early")
        return self._judge(w, data, accepted, elapsed_ms, y, bounds, "; ".join(notes))

    def _solve_ipopt(self, data: ProblemData, w0: np.ndarray) -> SolveOutcome:
        nlp = self.nlp
        lbg, ubg, lbx, ubx = bounds = nlp.bounds(data)
        solver = nlp.ipopt()
        t0 = time.perf_counter()
        sol = solver(x0=w0, p=data.p, lbg=lbg, ubg=ubg, lbx=lbx, ubx=ubx)
        st = solver.stats()
        w = np.asarray(sol["x"]).ravel()
        iters = int(st.get("iter_count", 0))
        if not st.get("success", False) or not np.all(np.isfinite(w)):
            return SolveOutcome(False, None, iterations=iters, solve_time_ms=1e3 * (time.perf_counter() - t0),
                                reason=f"IPOPT status '{st.get('return_status', '?')}'")
        _, U = nlp.unpack(w)
        w = nlp.project(U, data)
        return self._judge(w, data, iters, 1e3 * (time.perf_counter() - t0), None, bounds)

    def _judge(self, w, data, iterations, elapsed_ms, y, bounds, note: str = "") -> SolveOutcome:
        s = self.config.solver
        if not np.all(np.isfinite(w)):
            return SolveOutcome(False, None, iterations=iterations, solve_time_ms=elapsed_ms, reason="non-finite solution")
        viol = self.nlp.violation(w, data, bounds)
        obj = self.nlp.objective(w, data)
        if viol > s.max_violation:
            return SolveOutcome(False, w, obj, viol, iterations, elapsed_ms, f"constraint violation {viol:.3g} > {s.max_violation:g}")
        if elapsed_ms > s.time_budget_ms:
            if s.enforce_time_budget:
                return SolveOutcome(False, w, obj, viol, iterations, elapsed_ms,
                                    f"over the time budget ({elapsed_ms:.1f} ms > {s.time_budget_ms:g} ms)")
            # Not enforced (the default, so a seeded closed-loop run is reproducible on a loaded
            # machine): the plan is used and the overrun reported, a fixed string to count.
            note = "; ".join(r for r in (note, "over the time budget (not enforced)") if r)
        return SolveOutcome(True, w, obj, viol, iterations, elapsed_ms, note, y)

    def _trajectory(self, w: np.ndarray) -> Trajectory:
        X, U = self.nlp.unpack(w)
        t = self.config.dt_s * np.arange(self.nlp.n + 1)
        a = np.append(U[:, ACC], U[-1, ACC])
        d = np.append(U[:, STEER], U[-1, STEER])
        return Trajectory(t, X[:, 0].copy(), X[:, 1].copy(), X[:, PSI].copy(), X[:, V].copy(), a, d)

    # -- fallbacks ----------------------------------------------------------------------------

    def _fallback(self, inp: PlanningInput, data: ProblemData | None, outcome: SolveOutcome, notes: list[str]) -> PlanResult:
        cfg = self.config
        reason = "; ".join([outcome.reason, *notes])
        st = self.state
        stats_common = dict(solve_time_ms=outcome.solve_time_ms, iterations=outcome.iterations,
                            max_violation=outcome.violation if np.isfinite(outcome.violation) else 0.0, solver=cfg.solver.name)
        if st is not None and data is not None and st.shifted_count < cfg.max_shifted_fallbacks:
            steps = int(round((inp.time_s - st.time_s) / cfg.dt_s))
            if 1 <= steps <= self.nlp.n // 2:
                shifted = st.trajectory.shifted(steps)
                ok, why = self._shifted_plan_usable(shifted, inp.ego, data)
                if ok:
                    # Keep the unshifted w/time so the next warm start shifts from the real solution.
                    self.state = MpcState(st.time_s, st.w, st.y, st.slot_keys, st.trajectory, st.shifted_count + 1)
                    # The shifted plan itself is returned relative to now.
                    return PlanResult(PlanStatus.FALLBACK_SHIFTED, shifted,
                                      PlanStats(fallback="shifted", reason=reason, **stats_common))
                reason += f"; shifted plan unusable: {why}"
        self.state = None
        traj = braking_trajectory(inp.ego, cfg.horizon_s, cfg.dt_s, cfg.brake_decel_mps2)
        return PlanResult(PlanStatus.FALLBACK_BRAKE, traj, PlanStats(fallback="brake", reason=reason, **stats_common))

    def _shifted_plan_usable(self, traj: Trajectory, ego: EgoState, data: ProblemData) -> tuple[bool, str]:
        if not traj.is_finite():
            return False, "not finite"
        if traj.horizon_s < self.config.horizon_s - 1e-9:
            return False, "too short"
        if math.hypot(traj.x[0] - ego.x, traj.y[0] - ego.y) > 2.0 or abs(traj.speed[0] - ego.speed) > 2.0:
            return False, "too far from the ego state"
        hit = self._planned_hit(np.column_stack([traj.x, traj.y]), data, likely_only=False)
        if hit is not None:
            return False, f"hits obstacle {hit[0]}"
        return True, ""
