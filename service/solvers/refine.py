"""``lognn-refine``: the LOGNN answer, improved by a time-bounded local search.

The network's association (each user's largest-offload link under the default
post-processing pipeline) is the start of :func:`service.solvers.local_search.local_search`,
which runs for whatever is left of the time budget. Both answers are scored with the exact
objective (problem.evaluate) and the better one is returned, so the result is never
worse than the network alone.
"""

from __future__ import annotations

import time

import torch

from service.core.model import LOGNN
from service.core.postprocess import allocate
from service.core.problem import Allocation, Scenario, allocation_from_choice, evaluate

from .base import SolverAnswer, SolverContext, SolverSpec, require_model
from .local_search import choice_from_servers, choice_of, local_search

DEFAULT_TIME_BUDGET_S = 0.02


def refine(
    model: LOGNN,
    scenario: Scenario,
    *,
    time_budget_s: float | None = DEFAULT_TIME_BUDGET_S,
    seed: int = 0,
    warm_start: torch.Tensor | None = None,
) -> Allocation:
    """Exactly feasible allocation of ``scenario`` (its own units), never worse than
    ``allocate(model, ...)`` alone, nor than a given ``warm_start``.

    The search starts from the warm start when one is given (server per user, see
    :func:`choice_from_servers`), else from the network's association; the network's answer
    is always a candidate of the final exact comparison. ``time_budget_s`` covers the
    network pass and the search (None: search until a local optimum). ``seed`` is handed to
    the search, which draws nothing from it from a given start: the answer depends only on
    the input (and, when the budget runs out, on the machine's speed).
    """
    started = time.perf_counter()
    batch = scenario.as_batch()
    with torch.no_grad():
        network = allocate(model, batch).scenario(batch, 0)
    candidates = [network]
    start = choice_of(scenario, network)
    if warm_start is not None:
        # The search starts from the warm start itself: its answer then includes the warm
        # association with the whole power polish, so it is never worse than the polished
        # answer of the slot the warm start came from; the network stays a candidate.
        start = choice_from_servers(scenario, warm_start)
        candidates.append(allocation_from_choice(batch, start))
    remaining = None if time_budget_s is None else max(0.0, time_budget_s - (time.perf_counter() - started))
    refined = local_search(scenario, time_budget_s=remaining, seed=seed, initial_choice=start)
    return min([*candidates, refined], key=lambda allocation: evaluate(scenario, allocation).mean)


def _solve(scenario: Scenario, context: SolverContext) -> SolverAnswer:
    budget = DEFAULT_TIME_BUDGET_S if context.time_budget_s is None else context.time_budget_s
    model = require_model(context, "lognn-refine")
    return SolverAnswer(refine(model, scenario, time_budget_s=budget, seed=context.seed, warm_start=context.warm_start))


SPEC = SolverSpec(
    "lognn-refine",
    _solve,
    needs_model=True,
    iterative=True,
    description="LOGNN output as the start of a time-bounded association local search; never worse than lognn",
)
