"""``lognn-refine``: the LOGNN answer, improved by a time-bounded local search.

The network's association (each user's largest-offload link under the default
post-processing pipeline) is the start of :func:`service.solvers.local_search.local_search`,
which runs for whatever is left of the time budget. Both answers are scored with the exact
objective (problem.evaluate) and the better one is returned, so the result is never
worse than the network alone.
"""

from __future__ import annotations

import time
from typing import TYPE_CHECKING

import torch

from service.core.problem import Allocation, Scenario, evaluate

from .base import SolverContext, SolverSpec, require_model
from .local_search import choice_of, local_search

if TYPE_CHECKING:  # the model stack is imported only when this solver runs
    from service.core.model import LOGNN

DEFAULT_TIME_BUDGET_S = 0.02


def refine(
    model: LOGNN, scenario: Scenario, *, time_budget_s: float | None = DEFAULT_TIME_BUDGET_S, seed: int = 0
) -> Allocation:
    """Exactly feasible allocation of ``scenario`` (its own units), never worse than
    ``allocate(model, ...)`` alone.

    ``time_budget_s`` covers the network pass and the search (None: search until a local
    optimum). ``seed`` is handed to the search, which draws nothing from it when it starts
    from the network's association: the answer depends only on the input (and, when the
    budget runs out, on the machine's speed).
    """
    from service.core.postprocess import allocate

    started = time.perf_counter()
    batch = scenario.as_batch()
    with torch.no_grad():
        network = allocate(model, batch).scenario(batch, 0)
    remaining = None if time_budget_s is None else max(0.0, time_budget_s - (time.perf_counter() - started))
    refined = local_search(scenario, time_budget_s=remaining, seed=seed, initial_choice=choice_of(scenario, network))
    if evaluate(scenario, refined).mean < evaluate(scenario, network).mean:
        return refined
    return network


def _solve(scenario: Scenario, context: SolverContext) -> Allocation:
    budget = DEFAULT_TIME_BUDGET_S if context.time_budget_s is None else context.time_budget_s
    return refine(require_model(context, "lognn-refine"), scenario, time_budget_s=budget, seed=context.seed)


SPEC = SolverSpec(
    "lognn-refine",
    _solve,
    needs_model=True,
    description="LOGNN output as the start of a time-bounded association local search; never worse than lognn",
)
