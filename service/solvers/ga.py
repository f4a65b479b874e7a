"""``ga``: the paper's genetic algorithm (:mod:`service.paper.ga`) as a service solver."""

from __future__ import annotations

from service.core.problem import Allocation, Scenario
from service.paper.ga import ga_allocation

from .base import SolverContext, SolverSpec


def _solve(scenario: Scenario, context: SolverContext) -> Allocation:
    return ga_allocation(scenario, seed=context.seed, time_budget_s=context.time_budget_s)


SPEC = SolverSpec(
    "ga", _solve, needs_model=False, description="the paper's genetic algorithm (population 200, 500 generations)"
)
