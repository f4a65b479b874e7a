"""Iterative solvers (local-search, lognn-refine, ga) apart from ``lognn``: their own processes,
a concurrency limit and a queue with a deadline per solver.

One slow solver must not stall the others: a GA that runs for its 10 s budget holds one of
its own solver's slots and one process, never a thread or a slot of the ``lognn`` path. The
processes run at a higher niceness than the server (``solver_niceness``), so when the cores
are busy the ``lognn`` path gets them first; each has ``torch_threads`` threads. A request
travels there as its :class:`service.solvers.SolveRequest`, which pickles as plain arrays; a
process loads the model versions that ``lognn-refine`` needs from the store itself (read-only,
by version) and keeps the last few. With ``solver_processes`` false the solvers run on threads
of the server process instead (no isolation; for development). A process starts when its
solver's pool has no idle one left (about 190 MB PSS and a few seconds each: torch, the
compiled moves), so by default a server holds only the processes its traffic has used;
``solver_prestart`` starts them all in the background once the server is ready.

Budgets are enforced inside the solvers' own loops (local search before each round, the GA
before each evaluation chunk), so a request's ``time_budget_ms`` bounds its process time too.
"""

from __future__ import annotations

import asyncio
import logging
import multiprocessing
import os
import time
from collections import OrderedDict
from collections.abc import Callable
from concurrent.futures import Executor, Future, ProcessPoolExecutor, ThreadPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass
from pathlib import Path
from typing import ClassVar

import torch

from service.core.data import paper_scenario
from service.core.model import LOGNN
from service.core.postprocess import Scorer
from service.core.problem import Allocation, NumericalRangeError
from service.infra import lifeline
from service.serving.admission import Admission, Overloaded
from service.solvers import SOLVERS, SolveRequest

log = logging.getLogger(__name__)

# Model versions a solver process keeps loaded.
_PROCESS_MODELS = 2


@dataclass(frozen=True)
class Outcome:
    """A solver's allocation (arrays) and its wall time in the process that ran it."""

    allocation: dict
    pipeline: str | None
    elapsed_s: float


def unpack_allocation(allocation: dict) -> Allocation:
    return Allocation(
        *(torch.from_numpy(allocation[name]) for name in ("offload", "power", "cpu_share", "local_offload"))
    )


class SolverCrashed(RuntimeError):
    """The process solving a request died (killed, out of memory); its pool is replaced."""


class _ProcessState:
    """What a solver process keeps between requests: the store and the last few models."""

    store_root: ClassVar[Path | None] = None
    models: ClassVar[OrderedDict] = OrderedDict()


def _init_process(store_root: str, threads: int, niceness: int, server_pid: int, solver: str) -> None:
    lifeline.install(server_pid)  # a killed server leaves no solver process behind
    if niceness:
        os.nice(niceness)
    _ProcessState.store_root = Path(store_root)
    _init_thread(threads, solver)


def _init_thread(threads: int, solver: str) -> None:
    """A solver thread's (or process's) set-up, before its first request's clock starts."""
    torch.set_num_threads(threads)
    prepare = SOLVERS[solver].prepare
    if prepare is None:
        return
    try:
        prepare()
    except Exception:  # a failed initializer would break the whole pool; the first request loads it instead
        log.exception("could not prepare solver %s ahead of its requests", solver)


def _process_model(version: str | None) -> LOGNN | None:
    if version is None:
        return None
    models = _ProcessState.models
    if version not in models:
        from service.infra.storage import open_store

        assert _ProcessState.store_root is not None
        models[version] = open_store(_ProcessState.store_root).load(version).model.eval()
        while len(models) > _PROCESS_MODELS:
            models.popitem(last=False)
    models.move_to_end(version)
    return models[version]


def solve_request(request: SolveRequest, model: Scorer | None = None) -> Outcome:
    """Solve ``request`` (in a solver process, or on a thread with the server's ``model``)."""
    spec = SOLVERS[request.solver]
    if spec.needs_model and model is None:
        model = _process_model(request.model_version)
    started = time.perf_counter()
    try:
        with torch.no_grad():
            answer = spec.solve(request, model)
    except NumericalRangeError:
        raise  # picklable with its fields: the API names the field at fault
    except Exception as error:
        # Any other exception goes back as a plain one: an exception class that does not
        # pickle would otherwise break the whole pool.
        raise RuntimeError(f"{type(error).__name__} in the {request.solver} solver: {error}") from None
    elapsed = time.perf_counter() - started
    allocation = answer.allocation.to(torch.float64)
    arrays = {
        name: getattr(allocation, name).contiguous().numpy()
        for name in ("offload", "power", "cpu_share", "local_offload")
    }
    return Outcome(arrays, answer.pipeline, elapsed)


WARMUP_CELL = (6, 2)


def warm_up_process(solver: str, model_version: str | None) -> None:
    """Solve one small paper cell with ``solver`` in this process (see :meth:`SolverPool.start`)."""
    if SOLVERS[solver].needs_model and model_version is None:
        return
    solve_request(warm_up_request(solver, model_version))
    time.sleep(0.2)  # holds this process while the pool's other processes take theirs


def warm_up_request(solver: str, model_version: str | None) -> SolveRequest:
    """A small paper cell for ``solver`` (and ``model_version``, where it needs a model)."""
    scenario = paper_scenario(*WARMUP_CELL, torch.Generator().manual_seed(0))
    # The solver's default budget: a shorter one would skip the stages (the network's forward
    # pass, the compiled move rounds) whose first run is the slow one.
    return SolveRequest(scenario, solver, model_version if SOLVERS[solver].needs_model else None)


def _log_failed_warm_up(future: Future) -> None:
    if not future.cancelled() and future.exception() is not None:
        log.error("a solver process failed its warm-up: %s", future.exception())


class SolverPool:
    """The iterative solvers' processes and per-solver admission (see the module docstring):
    each solver has its own pool of ``concurrency[solver]`` processes, so one solver's long
    solves never wait for, or delay the start of, another's."""

    def __init__(
        self,
        *,
        store_root: Path,
        processes: bool,
        threads: int,
        niceness: int,
        concurrency: dict[str, int],
        queue_length: int,
        queue_wait_s: float,
    ) -> None:
        self._store_root, self._processes, self._threads, self._niceness = store_root, processes, threads, niceness
        self.admissions = {
            name: Admission(f"solver={name}", limit, queue_length, queue_wait_s) for name, limit in concurrency.items()
        }
        self._executors: dict[str, Executor] = {}

    @property
    def isolated(self) -> bool:
        return self._processes

    def _pool(self, solver: str) -> Executor:
        executor = self._executors.get(solver)
        if executor is None:
            size = self.admissions[solver].limit
            if self._processes:
                executor = ProcessPoolExecutor(
                    size,
                    mp_context=multiprocessing.get_context("spawn"),
                    initializer=_init_process,
                    initargs=(str(self._store_root), self._threads, self._niceness, os.getpid(), solver),
                )
            else:
                executor = ThreadPoolExecutor(
                    size, thread_name_prefix=solver, initializer=_init_thread, initargs=(self._threads, solver)
                )
            self._executors[solver] = executor
        return executor

    def prestart(self, solvers: list[str], model_version: str | None) -> None:
        """Start every process of ``solvers`` without waiting: each imports everything, loads
        ``model_version`` and runs its solver once (importing torch, loading the compiled move
        rounds and the model take a second or more), so the first requests, whose time
        budgets would be spent on it, do not pay for it."""
        if not self._processes:
            return  # threads of this process: nothing to import or load
        for solver in solvers:
            if solver in self.admissions:
                pool = self._pool(solver)
                # One task per process, all at once, so each process takes one.
                for _ in range(self.admissions[solver].limit):
                    pool.submit(warm_up_process, solver, model_version).add_done_callback(_log_failed_warm_up)

    async def solve(self, request: SolveRequest, model_for_threads: Callable[[], Scorer | None]) -> Outcome:
        """Run ``request`` within its solver's limit; raises :class:`Overloaded` when its queue
        is full or its wait runs out, :class:`SolverCrashed` when the solver process died."""
        solver = request.solver
        admission = self.admissions.get(solver)
        if admission is None:
            raise Overloaded(f"solver {solver!r} has no slots configured (LOGNN_SOLVER_CONCURRENCY)", 1)
        async with admission.slot():
            pool = self._pool(solver)
            if self.isolated:
                future = pool.submit(solve_request, request)
            else:
                future = pool.submit(solve_request, request, model_for_threads())
            try:
                return await asyncio.wrap_future(future)
            except BrokenProcessPool:
                log.error("a %s solver process died; starting new ones", solver)
                self._restart(solver, pool)
                raise SolverCrashed(f"the {solver} solver process died while solving") from None

    def _restart(self, solver: str, broken: Executor) -> None:
        if self._executors.get(solver) is broken:
            del self._executors[solver]
            broken.shutdown(wait=False, cancel_futures=True)

    def shutdown(self) -> None:
        for executor in self._executors.values():
            executor.shutdown(wait=True, cancel_futures=True)
        self._executors.clear()
