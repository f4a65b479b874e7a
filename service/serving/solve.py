"""The :class:`SolveService`: a :class:`SolveRequest` in, a checked :class:`Solution` out.

It runs the requested solver, or the fallback while no model is ready, and checks each answer
once, exactly (:func:`service.core.evaluation.check`); an answer that is infeasible, or whose
delay float64 cannot hold, is replaced by the fallback's. ``lognn`` requests go through the
micro-batcher (:mod:`service.serving.batching`), so concurrent ones share a forward pass; the
iterative solvers run in their own processes (:mod:`service.serving.isolation`); the others
on the caller's solver thread. It knows nothing of HTTP.
"""

from __future__ import annotations

import asyncio
import contextvars
import logging
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, replace
from typing import Any, TypeVar

import torch

from service.core.evaluation import Measurement, check
from service.core.postprocess import decide
from service.core.problem import Allocation, DelayReport, NumericalRangeError, Scenario, collate, normalise
from service.infra.metrics import Metrics
from service.infra.settings import Settings
from service.serving.batching import MicroBatcher, Work
from service.serving.isolation import SolverPool, unpack_allocation
from service.serving.models import ModelHolder, Serving, UnknownModelVersion
from service.solvers import SolveRequest, SolverSpec

log = logging.getLogger(__name__)

FALLBACK_SOLVERS = ("local-search", "equal-split")
T = TypeVar("T")


@dataclass(frozen=True)
class Solution:
    """A feasible allocation of one scenario, its exact delay and who produced it how fast;
    ``pipeline`` names the candidate that won for ``lognn``."""

    solver: str
    model_version: str | None
    allocation: Allocation
    report: DelayReport
    inference_s: float
    pipeline: str | None = None


class UnanswerableCell(ValueError):
    """No solver, the fallback included, produced a feasible answer with a finite delay."""


class SolveService:
    """The solvers behind /allocate, their threads, the ``lognn`` batcher and the solver processes."""

    def __init__(
        self,
        settings: Settings,
        metrics: Metrics,
        models: ModelHolder,
        solvers: dict[str, SolverSpec],
        expected: Callable[[], int],
    ) -> None:
        """``expected``: how many requests are at work in all (the batcher's window waits for them)."""
        self.settings, self.metrics, self.models, self.solvers = settings, metrics, models, solvers
        self.executor = ThreadPoolExecutor(
            settings.solver_workers,
            thread_name_prefix="solver",
            initializer=torch.set_num_threads,
            initargs=(settings.torch_threads,),
        )
        self.batcher = MicroBatcher(
            self._solve_batch,
            window_s=settings.batch_window_ms / 1000,
            max_batch=settings.max_batch,
            max_links=settings.max_links,
            expected=expected,
            initializer=lambda: torch.set_num_threads(settings.torch_threads),
        )
        self.pool = SolverPool(
            store_root=settings.model_store,
            processes=settings.solver_processes,
            threads=settings.torch_threads,
            niceness=settings.solver_niceness,
            concurrency={name: limit for name, limit in settings.solver_concurrency.items() if name in solvers},
            queue_length=settings.solver_queue_length,
            queue_wait_s=settings.solver_queue_wait_ms / 1000,
        )

    async def run(self, fn: Callable[..., T], *args: Any) -> T:
        """Run ``fn`` on a solver thread, keeping the request id for its log lines."""
        context = contextvars.copy_context()
        return await asyncio.get_running_loop().run_in_executor(self.executor, context.run, fn, *args)

    def fallback_solver(self) -> SolverSpec:
        return next(self.solvers[name] for name in FALLBACK_SOLVERS if name in self.solvers)

    def solve(self, request: SolveRequest) -> Solution:
        """Run the requested solver here (or the fallback while no model is ready), check its
        answer and fall back when it is not servable; raises :class:`NumericalRangeError` when
        even the fallback's delay is out of float64's range (the cell's scale is at fault),
        else :class:`UnanswerableCell` when the fallback's answer is not feasible with a
        finite delay, and :class:`UnknownModelVersion` for a pinned version the store lacks."""
        spec = self.solvers[request.solver]
        serving = self.models.serving_for(request.model_version)
        spec = self._ready_solver(spec, serving)
        solution, measurement = self._timed(spec, request, serving)
        if solution is not None:
            return solution
        return self._fall_back(spec, request, serving, measurement)

    async def solve_iterative(self, request: SolveRequest) -> Solution:
        """An iterative solver's checked answer, solved in its solver's processes within that
        solver's concurrency limit; the fallback and the errors as in :meth:`solve`. Raises
        :class:`service.serving.admission.Overloaded` when the solver's queue is full or too slow."""
        spec = self.solvers[request.solver]
        serving = self.models.serving_for(request.model_version) if spec.needs_model else None
        spec = self._ready_solver(spec, serving)
        if not spec.normalises:
            normalise(request.scenario.as_batch())  # raises NumericalRangeError as the other solvers do
        sent = self._for_solver(spec, request, serving)
        outcome = await self.pool.solve(sent, lambda: serving.engine if serving else None)
        allocation = unpack_allocation(outcome.allocation)
        solution, measurement = self._checked(
            spec, request.scenario, serving, allocation, outcome.elapsed_s, outcome.pipeline
        )
        if solution is not None:
            return solution
        return await self.run(self._fall_back, spec, request, serving, measurement)

    async def solve_lognn_batched(self, requests: list[SolveRequest]) -> list[Solution | Exception]:
        """``lognn`` answers of one HTTP request's cells through the micro-batcher: each item is
        the cell's :class:`Solution` or its exception."""
        links = sum(request.scenario.num_links for request in requests)
        return await asyncio.wrap_future(self.batcher.submit(requests, links))

    def solve_lognn_together(self, requests: list[SolveRequest]) -> list[Solution | Exception]:
        """``lognn`` answers of several requests from one batched forward pass and batched
        post-processing (with the model of the first's version, which all must share), each
        checked like :meth:`solve`. A request whose answer fails the check, or a batch that
        cannot be normalised as a whole, is solved alone; its error is its item."""
        serving = self.models.serving_for(requests[0].model_version)
        started = time.perf_counter()
        batch = collate([request.scenario for request in requests])
        try:
            decision = decide(serving.engine, batch) if serving is not None else None
        except NumericalRangeError:
            decision = None
        if decision is None or serving is None:
            return [self._solve_or_error(request) for request in requests]
        elapsed = (time.perf_counter() - started) / len(requests)
        solutions: list[Solution | Exception] = []
        for index, request in enumerate(requests):
            exact = decision.allocation.scenario(batch, index).to(torch.float64)
            measurement = check(request.scenario, exact)
            if not measurement.servable or measurement.report is None:
                solutions.append(self._solve_or_error(request))
                continue
            pipeline = decision.source[index]
            self._observe("lognn", pipeline, elapsed)
            solutions.append(Solution("lognn", serving.version, exact, measurement.report, elapsed, pipeline))
        return solutions

    def _solve_batch(self, batch: list[Work]) -> None:
        """The batcher's solve: every work's requests, grouped by pinned model version, each
        group in one :meth:`solve_lognn_together`; each work's future gets its items."""
        items = [(work, index, request) for work in batch for index, request in enumerate(work.payload)]
        results: dict[int, list] = {id(work): [None] * len(work.payload) for work in batch}
        groups: dict[str | None, list] = {}
        for item in items:
            groups.setdefault(item[2].model_version, []).append(item)
        for group in groups.values():
            try:
                solutions = self.solve_lognn_together([request for _, _, request in group])
            except Exception as error:  # an unknown pinned version fails its group
                solutions = [error] * len(group)
            for (work, index, _), solution in zip(group, solutions, strict=True):
                results[id(work)][index] = solution
        for work in batch:
            work.future.set_result(results[id(work)])

    def _ready_solver(self, spec: SolverSpec, serving: Serving | None) -> SolverSpec:
        """``spec``, or the fallback for a model solver while no model is ready."""
        if spec.needs_model and serving is None:
            self.metrics.fallbacks.labels("model_not_ready").inc()
            return self.fallback_solver()
        return spec

    def _for_solver(self, spec: SolverSpec, request: SolveRequest, serving: Serving | None) -> SolveRequest:
        """``request`` as ``spec`` gets it: its name, the answering model's version, its time
        budget (the request's for an iterative solver, else the configured one) and, for an
        iterative solver, the warm start."""
        budget = request.time_budget_s if spec.iterative else None
        return replace(
            request,
            solver=spec.name,
            model_version=serving.version if serving is not None and spec.needs_model else None,
            time_budget_s=budget or self.settings.solver_time_budgets.get(spec.name),
            warm_start=request.warm_start if spec.iterative else None,
        )

    def _timed(
        self, spec: SolverSpec, request: SolveRequest, serving: Serving | None
    ) -> tuple[Solution | None, Measurement]:
        """``spec``'s answer to ``request``, solved on this thread: its :class:`Solution` when
        it is servable, else None; and its measurement."""
        started = time.perf_counter()
        if not spec.normalises:
            normalise(request.scenario.as_batch())  # raises NumericalRangeError as the other solvers do
        answer = spec.solve(self._for_solver(spec, request, serving), serving.engine if serving else None)
        elapsed = time.perf_counter() - started
        return self._checked(spec, request.scenario, serving, answer.allocation, elapsed, answer.pipeline)

    def _checked(
        self,
        spec: SolverSpec,
        scenario: Scenario,
        serving: Serving | None,
        allocation: Allocation,
        elapsed: float,
        pipeline: str | None,
    ) -> tuple[Solution | None, Measurement]:
        """``spec``'s allocation checked, once: its :class:`Solution` when servable, else
        None; and its measurement."""
        self._observe(spec.name, pipeline, elapsed)
        exact = allocation.to(torch.float64)
        measurement = check(scenario, exact)
        if not measurement.servable or measurement.report is None:
            return None, measurement
        version = serving.version if serving and spec.needs_model else self.models.model_version
        return Solution(spec.name, version, exact, measurement.report, elapsed, pipeline), measurement

    def _fall_back(
        self, spec: SolverSpec, request: SolveRequest, serving: Serving | None, failed: Measurement
    ) -> Solution:
        """The fallback solver's checked answer after ``spec``'s ``failed`` its check (see :meth:`solve`)."""
        fallback = self.fallback_solver()
        if fallback.name != spec.name:
            log.error(
                "solver %s returned an infeasible allocation (%s); answering with %s",
                spec.name,
                "; ".join(_reasons(failed)[:3]),
                fallback.name,
            )
            self.metrics.fallbacks.labels("infeasible").inc()
            solution, failed = self._timed(fallback, request, serving)
            if solution is not None:
                return solution
        # The fallback solves in canonical units and repairs its answer, so its delay out of
        # float64's range in the cell's own units is the cell's scale, not the allocation's.
        if failed.out_of_range is not None:
            raise failed.out_of_range
        raise UnanswerableCell(f"no feasible allocation with a finite delay: {'; '.join(_reasons(failed)[:3])}")

    def _solve_or_error(self, request: SolveRequest) -> Solution | Exception:
        try:
            return self.solve(request)
        except (NumericalRangeError, UnanswerableCell, UnknownModelVersion) as error:
            return error

    def _observe(self, solver: str, pipeline: str | None, elapsed: float) -> None:
        self.metrics.inference_time.labels(solver, pipeline or "").observe(elapsed)
        if pipeline:
            self.metrics.pipeline_wins.labels(pipeline).inc()

    def shutdown(self) -> None:
        self.batcher.close()
        self.pool.shutdown()
        self.executor.shutdown(wait=True, cancel_futures=True)


def _reasons(measurement: Measurement) -> list[str]:
    """Why an answer is not servable: the constraints it breaks, else its range error."""
    return measurement.problems or [str(measurement.out_of_range)]
