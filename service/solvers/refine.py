"""``lognn-refine``: the LOGNN answer, improved by the moves that make ``local-search`` win.

The network's association (each user's largest-offload link under the default
post-processing pipeline) is the start of the compiled association search of
:mod:`.compiled_search`: single moves, pair swaps, displacements to the device and whole-group
exchanges (emptying a server onto an empty one among them), priced with per-server power
control, until a local optimum or the end of the time budget. The answers (the network's, the
search's, and a warm start's when one is given) are checked exactly
(:func:`service.core.evaluation.check`) and the best feasible one is returned, so the result is
never worse than the network alone, nor than the warm start.

**Budgets shorter than the network pass.** The pass costs the same whatever the budget (about
8 ms at 30 x 8 and 250-330 ms at 400 x 100 on one CPU thread). :data:`PACE` remembers how long
it took for each size class of cell; when a given budget (a request's ``time_budget_ms``, or
``LOGNN_SOLVER_TIME_BUDGETS``; not the default) is shorter than that, the pass is skipped and the answer is the local search alone, from the warm start (or its
greedy start) within the budget: the best answer the budget allows, no longer bounded by the
network's. The first request of a size class always runs the pass (there is nothing to go on).
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable

import torch

from service.core.evaluation import check
from service.core.postprocess import Scorer, allocate
from service.core.problem import (
    LOCAL,
    Allocation,
    Batch,
    Scale,
    Scenario,
    allocation_from_choice,
    best_snr_choice,
    normalise,
)

from .base import SolverAnswer, SolveRequest, SolverSpec, require_model
from .local_search import choice_from_servers, choice_of, local_search

DEFAULT_TIME_BUDGET_S = 0.05
# The search stops this long before the deadline, in units of the time its set-up took: the
# polish, the KKT split and the exact checks that follow are O(links) work of the same kind.
FINISH_RESERVE = 3.0
# Weight of the newest pass in each size class's moving average.
PACE_SMOOTHING = 0.3


class NetworkPace:
    """Seconds the network pass took, per size class of cell (its link count's bit length, so
    each class spans a factor of two), as a moving average of the passes this process ran."""

    def __init__(self) -> None:
        self._seconds: dict[int, float] = {}
        self._lock = threading.Lock()

    @staticmethod
    def size_class(links: int) -> int:
        return max(links, 1).bit_length()

    def expected(self, links: int) -> float | None:
        with self._lock:
            return self._seconds.get(self.size_class(links))

    def record(self, links: int, seconds: float) -> None:
        key = self.size_class(links)
        with self._lock:
            previous = self._seconds.get(key)
            self._seconds[key] = seconds if previous is None else previous + PACE_SMOOTHING * (seconds - previous)


PACE = NetworkPace()


def refine(
    model: Scorer,
    scenario: Scenario,
    *,
    time_budget_s: float | None = DEFAULT_TIME_BUDGET_S,
    seed: int = 0,
    warm_start: torch.Tensor | None = None,
    clock: Callable[[], float] = time.perf_counter,
) -> Allocation:
    """Exactly feasible allocation of ``scenario`` (its own units), never worse than
    ``allocate(model, ...)`` alone, nor than a given ``warm_start``.

    The search starts from the warm start when one is given (server per user, see
    :func:`choice_from_servers`), else from the network's association; the network's answer
    is always a candidate of the final exact comparison. ``time_budget_s`` covers the
    network pass and the search (None: search until a local optimum), read on ``clock``.
    ``seed`` is accepted for the solver interface; the search draws nothing: the answer
    depends only on the input (and, when the budget runs out, on the machine's speed).
    """
    del seed
    started = clock()
    batch = scenario.as_batch()
    with torch.no_grad():
        network = allocate(model, batch).scenario(batch, 0)
    PACE.record(scenario.num_links, clock() - started)
    candidates = [network]
    start = choice_of(scenario, network)
    if warm_start is not None:
        start = choice_from_servers(scenario, warm_start)
        candidates.append(allocation_from_choice(batch, start))
    set_up = clock()
    canonical, scale = normalise(batch)
    # Imported here: its 30 numba kernels cost the server's start-up ~0.1-0.2 s to define, and
    # lognn-refine runs in the solver processes (service.serving.isolation), not in the server.
    from .compiled_search import AssociationSearch

    search = AssociationSearch(canonical, canonical_choice(canonical, scale, start))
    deadline = None if time_budget_s is None else started + time_budget_s
    search.run(deadline, reserve_s=FINISH_RESERVE * (clock() - set_up), clock=clock)
    candidates.append(search.allocation(scale))
    return best_checked(scenario, candidates)


def canonical_choice(canonical: Batch, scale: Scale, choice: torch.Tensor) -> torch.Tensor:
    """[N] ``choice`` (links of the scenario, or LOCAL) in the canonical cell's links; a user
    whose link the canonical cell dropped (too weak for float64) takes its best-SNR option."""
    # One -1 past the last link, where LOCAL choices read, so a cell without links works too.
    to_canonical = torch.full((scale.num_links + 1,), -1, dtype=torch.int64)
    to_canonical[scale.link_index] = torch.arange(canonical.num_links)
    on_link = choice != LOCAL
    mapped = torch.where(on_link, to_canonical[torch.where(on_link, choice, scale.num_links)], LOCAL)
    dropped = on_link & (mapped < 0)
    return torch.where(dropped, best_snr_choice(canonical), mapped)


def best_checked(scenario: Scenario, candidates: list[Allocation]) -> Allocation:
    """The feasible candidate with the least exact mean delay (the first among equals; the
    first candidate when none is feasible)."""
    best, best_delay = candidates[0], math.inf
    for candidate in candidates:
        measurement = check(scenario, candidate)
        if measurement.servable and measurement.mean_delay < best_delay:
            best, best_delay = candidate, measurement.mean_delay
    return best


# A three-user, two-server cell that every search kernel's first call runs on.
PREPARE_CELL = (3, 2)


def load_search_kernels() -> None:
    """Run the compiled search once on a tiny cell, so its kernels are loaded from numba's
    cache (or compiled) before a request's budget starts: the first call otherwise spends
    most of a 50-200 ms budget on it and returns its start unchanged."""
    from service.core.data import paper_scenario

    from .compiled_search import AssociationSearch

    scenario = paper_scenario(*PREPARE_CELL, torch.Generator().manual_seed(0))
    canonical, scale = normalise(scenario.as_batch())
    search = AssociationSearch(canonical, best_snr_choice(canonical))
    search.run()
    search.allocation(scale)


def _solve(request: SolveRequest, model: Scorer | None = None) -> SolverAnswer:
    network = require_model(model, "lognn-refine")
    scenario, budget, seed, warm = request.scenario, request.time_budget_s, request.seed, request.warm_start
    expected = PACE.expected(scenario.num_links)
    if budget is not None and expected is not None and expected > budget:
        # The request's budget is shorter than the network pass: the search alone (see the module doc).
        return SolverAnswer(local_search(scenario, time_budget_s=budget, seed=seed, warm_start=warm))
    budget = DEFAULT_TIME_BUDGET_S if budget is None else budget
    return SolverAnswer(refine(network, scenario, time_budget_s=budget, seed=seed, warm_start=warm))


SPEC = SolverSpec(
    "lognn-refine",
    _solve,
    needs_model=True,
    iterative=True,
    normalises=True,
    prepare=load_search_kernels,
    description="LOGNN output as the start of a compiled association search (moves, swaps, displacements, group "
    "exchanges) with per-server power control; never worse than lognn",
)
