"""``lognn-refine``: the LOGNN answer, improved by a time-bounded local search.

The network's association (each user's largest-offload link under the default
post-processing pipeline) is the start of :func:`service.baselines.local_search.local_search`,
which runs for whatever is left of the time budget. Both answers are scored with the exact
objective (problem.evaluate) and the better one is returned, so the result is never
worse than the network alone.
"""

from __future__ import annotations

import statistics
import time
from typing import Sequence

import torch

from service.allocator import allocate
from service.baselines.local_search import DEFAULT_TIME_BUDGET_S as SEARCH_BUDGET_S
from service.baselines.local_search import benchmark_instances, local_search
from service.model import LOGNN
from service.problem import Allocation, Scenario, evaluate
from service.solvers import SolverContext, solver

DEFAULT_TIME_BUDGET_S = 0.02


def refine(model: LOGNN, scenario: Scenario, *, time_budget_s: float | None = DEFAULT_TIME_BUDGET_S,
           seed: int = 0) -> Allocation:
    """Exactly feasible allocation of ``scenario`` (its own units), never worse than
    ``allocate(model, ...)`` alone.

    ``time_budget_s`` covers the network pass and the search (None: search until a local
    optimum). ``seed`` is handed to the search, which draws nothing from it when it starts
    from the network's association: the answer depends only on the input (and, when the
    budget runs out, on the machine's speed).
    """
    started = time.perf_counter()
    batch = scenario.as_batch()
    with torch.no_grad():
        network = allocate(model, batch).scenario(batch, 0)
    remaining = None if time_budget_s is None else max(0.0, time_budget_s - (time.perf_counter() - started))
    refined = local_search(scenario, time_budget_s=remaining, seed=seed,
                           initial_association=network.offload.argmax(-1))
    if evaluate(scenario, refined).mean < evaluate(scenario, network).mean:
        return refined
    return network


@solver("lognn-refine", needs_model=True,
        description="LOGNN output as the start of a time-bounded association local search; never worse than lognn")
def _lognn_refine(scenario: Scenario, context: SolverContext) -> Allocation:
    if context.model is None:
        raise RuntimeError("the lognn-refine solver needs a loaded model")
    budget = DEFAULT_TIME_BUDGET_S if context.time_budget_s is None else context.time_budget_s
    return refine(context.model, scenario, time_budget_s=budget, seed=context.seed)


def benchmark_refine(model: LOGNN, ms: Sequence[int] = (5, 15, 30), ratios: Sequence[int] = (3, 2),
                     instances: int = 4, seed: int = 0, time_budget_s: float = DEFAULT_TIME_BUDGET_S) -> list[dict]:
    """Per (N, M), on the cells of :func:`benchmark_instances`: mean delay and median time
    of ``lognn``, ``lognn-refine`` and ``local-search`` (default budgets), and the ratios of
    lognn and lognn-refine to local-search."""
    rows = []
    for servers, users, cells in benchmark_instances(ms, ratios, instances, seed):
        delays: dict[str, list[float]] = {"lognn": [], "lognn_refine": [], "local_search": []}
        times: dict[str, list[float]] = {name: [] for name in delays}
        solvers = {
            "lognn": lambda cell: allocate(model, cell.as_batch()).scenario(cell.as_batch(), 0),
            "lognn_refine": lambda cell: refine(model, cell, time_budget_s=time_budget_s, seed=seed),
            "local_search": lambda cell: local_search(cell, time_budget_s=SEARCH_BUDGET_S, seed=seed),
        }
        for cell in cells:
            for name, solve in solvers.items():
                started = time.perf_counter()
                with torch.no_grad():
                    allocation = solve(cell)
                times[name].append(time.perf_counter() - started)
                delays[name].append(evaluate(cell, allocation).mean)
        row = {"servers": servers, "users": users, "instances": len(cells)}
        for name in delays:
            row[f"{name}_mean_delay"] = statistics.mean(delays[name])
            row[f"{name}_median_s"] = statistics.median(times[name])
        for name in ("lognn", "lognn_refine"):
            row[f"{name}_ratio"] = row[f"{name}_mean_delay"] / row["local_search_mean_delay"]
        rows.append(row)
    return rows
