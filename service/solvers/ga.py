"""``ga``: the paper's genetic algorithm (:mod:`service.paper.ga`) as a service solver."""

from __future__ import annotations

from service.core.problem import Scenario
from service.paper.ga import ga_allocation

from .base import SolverAnswer, SolverContext, SolverSpec


def _solve(scenario: Scenario, context: SolverContext) -> SolverAnswer:
    return SolverAnswer(ga_allocation(scenario, seed=context.seed, time_budget_s=context.time_budget_s))


SPEC = SolverSpec(
    "ga",
    _solve,
    needs_model=False,
    iterative=True,
    description="the paper's genetic algorithm (population 200, 500 generations)",
)
