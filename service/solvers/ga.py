"""``ga``: the paper's genetic algorithm (:mod:`service.solvers.genetic`) as a service solver.

A warm start (the previous slot's association) becomes an allocation of its own: that
association with per-server power control and the KKT CPU split (local-search from it, with no
search rounds). The answer is the better of it and the GA's, so the GA never ends worse than the
warm start it was given.
"""

from __future__ import annotations

from service.core.evaluation import check
from service.core.postprocess import Scorer
from service.solvers.genetic import ga_allocation

from .base import SolverAnswer, SolveRequest, SolverSpec
from .local_search import local_search


def _solve(request: SolveRequest, model: Scorer | None = None) -> SolverAnswer:
    scenario = request.scenario
    answer = ga_allocation(scenario, seed=request.seed, time_budget_s=request.time_budget_s)
    if request.warm_start is None:
        return SolverAnswer(answer)
    warm = local_search(scenario, time_budget_s=None, warm_start=request.warm_start, max_rounds=0)
    return SolverAnswer(min((answer, warm), key=lambda allocation: check(scenario, allocation).mean_delay))


SPEC = SolverSpec(
    "ga",
    _solve,
    needs_model=False,
    iterative=True,
    description="the paper's genetic algorithm (population 200, 500 generations)",
)
