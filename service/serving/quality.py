"""The live quality signal: a sampled fraction of answers re-solved by local-search, off the request path.

With ``LOGNN_QUALITY_SAMPLE`` = q > 0, each /allocate answer of a solver other than
local-search is picked with probability q; one background thread at the lowest scheduling
priority solves the same cell with local-search and records the relative gap
(answer mean delay / local-search mean delay - 1) in ``lognn_quality_gap_mean_ratio`` (mean of the last
``WINDOW`` samples per solver) and ``lognn_quality_gap_ratio``. At most one sample is queued
or running; a pick while it is busy is counted as skipped, so the request path never waits.
"""

from __future__ import annotations

import contextlib
import logging
import os
import random
import statistics
import threading
from collections import deque
from concurrent.futures import ThreadPoolExecutor
from typing import Protocol

import torch

from service.core.evaluation import measure
from service.core.problem import Allocation, DelayReport, Scenario
from service.infra.metrics import Metrics
from service.solvers import SolveRequest, get_solver

log = logging.getLogger(__name__)

REFERENCE_SOLVER = "local-search"
# The reference's wall-time cap. Not the solver's default (0.3 s): this thread runs at the
# lowest priority, so on a busy node that budget ran out early and gave a poor reference, and
# lognn looked up to 75 % better than local-search (measured on the 2-core VM, 2026-12-24).
REFERENCE_BUDGET_S = 10.0
WINDOW = 32


class Answer(Protocol):
    # Read-only members, so a frozen dataclass such as ``Solution`` satisfies the protocol.
    @property
    def solver(self) -> str: ...
    @property
    def allocation(self) -> Allocation: ...
    @property
    def report(self) -> DelayReport: ...


def _lowest_priority() -> None:
    """Niceness 19 for this thread alone (Linux schedules threads separately); elsewhere a no-op."""
    with contextlib.suppress(AttributeError, OSError):
        os.setpriority(os.PRIO_PROCESS, threading.get_native_id(), 19)


def _reference_answer(scenario: Scenario) -> Allocation:
    request = SolveRequest(scenario, REFERENCE_SOLVER, time_budget_s=REFERENCE_BUDGET_S)
    return get_solver(REFERENCE_SOLVER).solve(request).allocation


class QualitySampler:
    def __init__(self, fraction: float, metrics: Metrics, seed: int | None = None) -> None:
        self.fraction = fraction
        self.metrics = metrics
        self._random = random.Random(seed)
        self._free = threading.Semaphore(1)
        self._gaps: dict[str, deque[float]] = {}
        self._executor = (
            ThreadPoolExecutor(1, thread_name_prefix="quality", initializer=_lowest_priority) if fraction > 0 else None
        )

    def offer(self, scenario: Scenario, answer: Answer) -> None:
        """Maybe measure ``answer`` against local-search later; returns at once."""
        if self._executor is None or answer.solver == REFERENCE_SOLVER:
            return
        if self._random.random() >= self.fraction:
            return
        if not self._free.acquire(blocking=False):
            self.metrics.quality_samples.labels(answer.solver, "skipped").inc()
            return
        try:
            self._executor.submit(self._measure, scenario, answer.solver, answer.report.mean)
        except RuntimeError:  # shut down meanwhile
            self._free.release()

    def _measure(self, scenario: Scenario, solver: str, mean_delay: float) -> None:
        try:
            with torch.no_grad():
                reference = measure(_reference_answer, scenario)
            gap = mean_delay / reference.mean_delay - 1
            window = self._gaps.setdefault(solver, deque(maxlen=WINDOW))
            window.append(gap)
            self.metrics.quality_gaps.labels(solver).observe(gap)
            self.metrics.quality_gap.labels(solver).set(statistics.fmean(window))
            self.metrics.quality_samples.labels(solver, "measured").inc()
        except Exception:  # a failed sample must not take the sampler down
            log.exception("quality sample of a %s answer failed", solver)
        finally:
            self._free.release()

    def drain(self) -> None:
        """Wait for the sample in progress, if any (tests)."""
        if self._free.acquire(timeout=60):
            self._free.release()

    def shutdown(self) -> None:
        if self._executor is not None:
            self._executor.shutdown(wait=False, cancel_futures=True)
