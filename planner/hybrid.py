"""The hybrid planner: the learned planner proposes, the MPC refines.

The learned planner's chosen trajectory becomes a starting point of the MPC's SQP (kept when it
starts at a lower objective than the MPC's own warm start), so the learned model picks the local
solution -- which side to pass, when to slow -- and the MPC enforces the dynamics, bounds,
clearances and costs. When the learned planner cannot propose (no features, fallback) the MPC
plans alone. Implements planner.types.Planner.
"""

from __future__ import annotations

from planner.learned import LearnedPlanner
from planner.mpc import MpcPlanner
from planner.types import PlanningInput, PlanResult, PlanStats, PlanStatus


class HybridPlanner:
    def __init__(self, learned: LearnedPlanner, mpc: MpcPlanner, *, name: str = "hybrid") -> None:
        self.learned = learned
        self.mpc = mpc
        self.name = name

    def reset(self) -> None:
        self.learned.reset()
        self.mpc.reset()

    def plan(self, planning_input: PlanningInput) -> PlanResult:
        proposal = self.learned.plan(planning_input)
        usable = proposal.status in (PlanStatus.OK, PlanStatus.COMMAND_INFEASIBLE)
        result = self.mpc.plan(planning_input, proposal=proposal.trajectory if usable else None)
        note = "" if usable else f"no learned proposal ({proposal.status.value}: {proposal.stats.reason})"
        if not note:
            return result
        s = result.stats
        stats = PlanStats(s.solve_time_ms + proposal.stats.solve_time_ms, s.iterations, s.cost_terms, s.max_violation,
                          s.fallback, "; ".join(r for r in (s.reason, note) if r), s.solver)
        return PlanResult(result.status, result.trajectory, stats)
