"""MPC benchmark: SQP+OSQP against IPOPT on the same NLPs, side by side in one run.

`run_mpc_bench(problems, config)` replays a recorded sequence of PlanningInputs (in order, so
each solver warm-starts from its own previous solution, as in closed loop) through two
planners built from the same config, one per solver, alternating problem by problem so
machine load affects both alike. Both evaluate the objective and the constraint violation
with the same CasADi functions on the same parameters (planner.mpc.build_problem depends on
the input only), so the objectives are comparable. (After the first solve, the steering box
re-evaluated at the plan's own speeds and a stopping plan in place of a plan through an
obstacle depend on each solver's own plan: see planner.mpc's docstring. Both are rare.)

Problems recorded from closed-loop runs (the real suite, mpc-gt driving):
`record_closed_loop_problems(scenarios, seeds, steps)`; `save_problems` / `load_problems`
pickle them so a bench can replay the same problems later.

Run directly: `python -m benchmarks.mpc_bench` (synthetic problems, `--steps N --seed S`), or
`python -m benchmarks.mpc_bench --record highway,merge --seeds 0,1 --steps 100
[--save-problems P.pkl]`, or `--problems P.pkl` to replay a saved recording.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import pickle
import sys
import time
from pathlib import Path
from typing import Iterable

import numpy as np

from planner.config import MpcConfig
from planner.mpc import MpcPlanner
from planner.synthetic import record_sequence
from planner.types import PlanningInput, PlanStatus


def synthetic_problems(n_steps: int = 150, seed: int = 0, n_vehicles: int = 8, config: MpcConfig | None = None) -> list[PlanningInput]:
    """A recorded closed-loop sequence on a straight 3-lane road with constant-velocity traffic
    and lane-change commands (planner.synthetic.record_sequence), driven by SQP+OSQP."""
    cfg = config if config is not None else MpcConfig()
    cfg = dataclasses.replace(cfg, solver=dataclasses.replace(cfg.solver, name="sqp_osqp"))
    return record_sequence(n_steps, seed=seed, n_vehicles=n_vehicles, planner=MpcPlanner(cfg))


class RecordingPlanner:
    """Wraps a Planner and keeps every PlanningInput it is asked to plan (in order)."""

    def __init__(self, inner) -> None:
        self.inner = inner
        self.name = inner.name
        self.problems: list[PlanningInput] = []

    def reset(self) -> None:
        self.inner.reset()

    def plan(self, planning_input: PlanningInput):
        self.problems.append(planning_input)
        return self.inner.plan(planning_input)


def record_closed_loop_problems(scenarios: Iterable[str], seeds: Iterable[int], steps: int,
                                stack_config=None, sets: tuple[str, ...] = ()) -> list[PlanningInput]:
    """PlanningInputs of closed-loop `mpc-gt` episodes (ground-truth obstacles, constant-velocity
    forecasts), the first `steps` frames of each (scenario, seed), in episode order. Each
    episode starts at time 0, so a replaying planner cold-starts at every episode boundary.
    stack_config: a pipeline StackConfig (default: configs/stack/default.toml with `sets`)."""
    from pipeline.evaluate import load_stack_config
    from pipeline.stacks import build_stack
    from sims.runner import run_episode
    from sims.scenarios import get_scenario

    cfg = stack_config if stack_config is not None else load_stack_config(None, tuple(sets))
    out: list[PlanningInput] = []
    for name in scenarios:
        for seed in seeds:
            agent = build_stack("mpc-gt", cfg)
            rec = RecordingPlanner(agent.planner)
            agent.planner = rec
            run_episode(get_scenario(name), agent, int(seed), max_steps=steps)
            out.extend(rec.problems)
    return out


def save_problems(path: str | Path, problems: list[PlanningInput]) -> None:
    """Pickle a list of PlanningInputs (planner types only: numpy arrays and dataclasses)."""
    with open(path, "wb") as fh:
        pickle.dump(list(problems), fh, protocol=pickle.HIGHEST_PROTOCOL)


def load_problems(path: str | Path) -> list[PlanningInput]:
    with open(path, "rb") as fh:
        problems = pickle.load(fh)
    if not isinstance(problems, list) or not all(isinstance(p, PlanningInput) for p in problems):
        raise ValueError(f"{path}: not a pickled list of PlanningInput")
    return problems


def _pct(values: list[float], q: float) -> float:
    return float(np.percentile(values, q)) if values else float("nan")


def run_mpc_bench(problems: list[PlanningInput], config: MpcConfig | None = None, shared_warm_start: bool = True) -> dict:
    """Solves every problem with SQP+OSQP and with IPOPT. Returns (times in ms, solver part of
    `plan`, i.e. without building the parameters, which both share):

    sqp_osqp_median_ms, sqp_osqp_p95_ms, ipopt_median_ms, ipopt_p95_ms;
    speedup_median = ipopt_median / sqp_median, speedup_p95 = ipopt_p95 / sqp_p95;
    objective_gap_rel: median over problems both solved of |J_sqp - J_ipopt| / |J_ipopt|, per
    problem (objective_gap_rel_p95 and _max beside it; objective_gap_signed_p95 of
    (J_sqp - J_ipopt) / |J_ipopt|, < 0 where SQP found the lower objective;
    objective_within_1pct: share of problems with J_sqp <= 1.01 J_ipopt... in |J_ipopt| terms);
    shared_warm_start (default): IPOPT is warm-started from SQP's own starting point each
    problem (else each solver from its own previous solution); max_violation: the largest constraint
    violation of an accepted SQP solution; problems: how many; first_solve: the same times and
    speedups for the first solve of each plan alone (from the warm start; the solve times
    above include the escape multi-start's extra solves, which each planner runs where its
    own plan runs into a keep-out, see MpcPlanner._escape); plus sqp_osqp_plan_median_ms
    (the whole plan() call), fallback counts per solver, and the problems compared.
    The time budget is lifted for both (a benchmark measures, it does not fall back)."""
    cfg = config if config is not None else MpcConfig()
    big_budget = dataclasses.replace(cfg.solver, time_budget_ms=1e6)
    sqp = MpcPlanner(dataclasses.replace(cfg, solver=dataclasses.replace(big_budget, name="sqp_osqp")), name="mpc-sqp")
    ipo = MpcPlanner(dataclasses.replace(cfg, solver=dataclasses.replace(big_budget, name="ipopt")), name="mpc-ipopt")
    sqp.reset()
    ipo.reset()
    t_sqp, t_ipo, t_plan, gaps, viol = [], [], [], [], []
    first_sqp, first_ipo = [], []
    fallbacks = {"sqp_osqp": 0, "ipopt": 0}
    iters = {"sqp_osqp": [], "ipopt": []}
    signed = []
    for inp in problems:
        if shared_warm_start:
            # IPOPT starts from exactly the point SQP starts from (SQP's previous solution,
            # shifted): the NLP is non-convex (pass left / right / brake), so from their own
            # warm starts the two drift into different local optima for whole stretches and
            # the gap would measure that drift, not the solver.
            ipo.state = None if sqp.state is None else dataclasses.replace(sqp.state, y=None)
        t0 = time.perf_counter()
        r_s = sqp.plan(inp)
        t_plan.append(1e3 * (time.perf_counter() - t0))
        r_i = ipo.plan(inp)
        ok_s = r_s.status in (PlanStatus.OK, PlanStatus.COMMAND_INFEASIBLE)
        ok_i = r_i.status in (PlanStatus.OK, PlanStatus.COMMAND_INFEASIBLE)
        fallbacks["sqp_osqp"] += not ok_s
        fallbacks["ipopt"] += not ok_i
        if r_s.status is not PlanStatus.INVALID_INPUT:
            t_sqp.append(r_s.stats.solve_time_ms)
            iters["sqp_osqp"].append(r_s.stats.iterations)
        if r_i.status is not PlanStatus.INVALID_INPUT:
            t_ipo.append(r_i.stats.solve_time_ms)
            iters["ipopt"].append(r_i.stats.iterations)
        if np.isfinite(sqp.last_first_solve_ms) and np.isfinite(ipo.last_first_solve_ms):
            first_sqp.append(sqp.last_first_solve_ms)
            first_ipo.append(ipo.last_first_solve_ms)
        if ok_s:
            viol.append(r_s.stats.max_violation)
        if ok_s and ok_i:
            j_s = sum(r_s.stats.cost_terms.values())
            j_i = sum(r_i.stats.cost_terms.values())
            signed.append((j_s - j_i) / max(abs(j_i), 1e-9))
            gaps.append(abs(signed[-1]))
    sm, s95, im, i95 = _pct(t_sqp, 50), _pct(t_sqp, 95), _pct(t_ipo, 50), _pct(t_ipo, 95)
    return {
        "sqp_osqp_median_ms": sm,
        "sqp_osqp_p95_ms": s95,
        "ipopt_median_ms": im,
        "ipopt_p95_ms": i95,
        "speedup_median": im / sm,
        "speedup_p95": i95 / s95,
        "objective_gap_rel": _pct(gaps, 50),
        "objective_gap_rel_p95": _pct(gaps, 95),
        "objective_gap_rel_max": float(max(gaps)) if gaps else float("nan"),
        "objective_gap_signed_p95": _pct(signed, 95),
        "objective_within_1pct": float(np.mean(np.asarray(signed) <= 0.01)) if signed else float("nan"),
        "max_violation": float(max(viol)) if viol else float("nan"),
        "problems": len(problems),
        "problems_compared": len(gaps),
        "first_solve": {  # the solve from the warm start only, without either planner's escape solves
            "sqp_osqp_median_ms": _pct(first_sqp, 50), "sqp_osqp_p95_ms": _pct(first_sqp, 95),
            "ipopt_median_ms": _pct(first_ipo, 50), "ipopt_p95_ms": _pct(first_ipo, 95),
            "speedup_median": _pct(first_ipo, 50) / _pct(first_sqp, 50), "speedup_p95": _pct(first_ipo, 95) / _pct(first_sqp, 95),
        },
        "sqp_osqp_plan_median_ms": _pct(t_plan, 50),
        "sqp_osqp_iterations_median": _pct(iters["sqp_osqp"], 50),
        "ipopt_iterations_median": _pct(iters["ipopt"], 50),
        "fallbacks": fallbacks,
        "horizon_steps": cfg.n_steps,
        "obstacle_slots": cfg.clearance.max_slots,
        "warm_start": "shared (IPOPT from SQP's starting point)" if shared_warm_start else "own",
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=150, help="synthetic problems to record")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--config", default=None, help="planner TOML (default: built-in defaults)")
    ap.add_argument("--out", default=None, help="write the result JSON here")
    ap.add_argument("--record", default=None, help="comma-separated scenarios: record closed-loop mpc-gt problems")
    ap.add_argument("--seeds", default="0", help="comma-separated seeds for --record")
    ap.add_argument("--save-problems", default=None, help="pickle the problems here")
    ap.add_argument("--problems", default=None, help="replay problems pickled by --save-problems")
    ap.add_argument("--own-warm-start", action="store_true", help="IPOPT warm-starts from its own previous solution (default: from SQP's starting point)")
    args = ap.parse_args(argv)
    if args.record or args.problems:
        from pipeline.evaluate import load_stack_config

        stack_cfg = load_stack_config(None, ())
        cfg = MpcConfig.from_toml(args.config) if args.config else stack_cfg.mpc
        if args.problems:
            problems = load_problems(args.problems)
        else:
            problems = record_closed_loop_problems(args.record.split(","), [int(s) for s in args.seeds.split(",")],
                                                   args.steps, stack_cfg)
        source = args.problems or f"closed loop: {args.record} seeds {args.seeds}, {args.steps} steps each"
    else:
        cfg = MpcConfig.from_toml(args.config) if args.config else MpcConfig()
        problems = synthetic_problems(args.steps, args.seed, config=cfg)
        source = f"synthetic: {args.steps} steps, seed {args.seed}"
    if args.save_problems:
        save_problems(args.save_problems, problems)
    result = run_mpc_bench(problems, cfg, shared_warm_start=not args.own_warm_start)
    result["source"] = source
    text = json.dumps(result, indent=2)
    if args.out:
        with open(args.out, "w") as fh:
            fh.write(text + "\n")
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
