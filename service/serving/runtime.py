"""The :class:`Service`: what the routes use, from the model holder to the fine-tune jobs.

It owns the :class:`~service.serving.models.ModelHolder` (which model answers), the
:class:`~service.serving.solve.SolveService` (solving and checking), the admission of
/allocate, recent traffic, fine-tune jobs and the quality sampler. Its inputs and outputs are
domain objects, so it knows nothing of HTTP; the API layer (:mod:`service.api`) turns requests
into solve requests and solutions into answers. In the ``replica`` role
(:mod:`service.cluster`) the process never writes the store: activations and fine-tunes
become requests in the store's queue for the one writer, ``lognn trainer``, and sampled traffic
goes to the store's traffic files.
"""

from __future__ import annotations

import asyncio
import itertools
import time
from collections import deque
from collections.abc import Callable
from typing import Any, TypeVar

from model_store import ModelStore
from service.cluster.lease import writer_alive
from service.cluster.queue import StoreJobs, enqueue_activation
from service.cluster.traffic import TrafficRecorder, read_traffic
from service.core.problem import Scenario
from service.infra.metrics import Metrics, QueueState
from service.infra.settings import Settings
from service.infra.storage import open_store
from service.jobs import JobRunner
from service.jobs.reconcile import published_by_job
from service.serving.admission import Admission
from service.serving.models import ModelHolder, Serving
from service.serving.quality import QualitySampler
from service.serving.solve import SolveService
from service.solvers import SOLVERS, SolverSpec

T = TypeVar("T")


class WriterUnavailable(RuntimeError):
    """A replica's activation that the writer did not carry out in time (or no writer runs)."""


class Service:
    """State shared by the routes: settings, store, models, solving, admission, traffic, jobs."""

    def __init__(self, settings: Settings, metrics: Metrics) -> None:
        self.settings = settings
        self.store: ModelStore = open_store(settings.model_store)
        if not settings.is_replica:  # only a writer may: a replica cannot tell a live writer's files
            self.store.clean_temporaries()
        self.metrics = metrics
        enabled = settings.solvers_enabled
        self.solvers: dict[str, SolverSpec] = {
            name: spec for name, spec in SOLVERS.items() if enabled is None or name in enabled
        }
        self.models = ModelHolder(settings, self.store, metrics)
        self.admission = Admission(
            "/allocate", settings.max_concurrent_requests, settings.queue_length, settings.queue_wait_ms / 1000
        )
        self.solving = SolveService(settings, metrics, self.models, self.solvers, lambda: self.admission.in_flight)
        self.recent_traffic: deque[Scenario] = deque(maxlen=settings.recent_traffic)
        self.traffic = (
            TrafficRecorder(
                settings.model_store,
                settings.replica_id,
                settings.traffic_sample,
                settings.traffic_file_cells,
                settings.traffic_max_files,
            )
            if settings.is_replica
            else None
        )
        self.jobs: JobRunner | StoreJobs = (
            StoreJobs(settings.model_store)
            if settings.is_replica
            else JobRunner(
                settings.jobs_dir,
                on_candidate=self.models.activate_candidate,
                on_finished=lambda status: self.metrics.finetune_jobs.labels(status).inc(),
                published=published_by_job(self.store),
            )
        )
        metrics.watch_jobs(self.jobs.busy)
        metrics.watch_admission(self.queue_states)
        self.quality = QualitySampler(settings.quality_sample, metrics)

    def queue_states(self) -> list[QueueState]:
        """Every admission queue now: /allocate's, then each iterative solver's."""
        return [
            QueueState(admission.name, admission.in_flight, admission.waiting, admission.limit, admission.queue_length)
            for admission in (self.admission, *self.solving.pool.admissions.values())
        ]

    # The model holder's state, as the finetune, models and ops routes read it.

    @property
    def serving(self) -> Serving | None:
        return self.models.serving

    @property
    def ready(self) -> bool:
        return self.models.ready

    @property
    def not_ready_reason(self) -> str:
        return self.models.not_ready_reason

    @property
    def model_version(self) -> str | None:
        return self.models.model_version

    def activate(self, version: str) -> Serving:
        """Load ``version``, point the store at it and serve it (raises StoreError)."""
        return self.models.activate(version)

    async def run(self, fn: Callable[..., T], *args: Any) -> T:
        """Run ``fn`` on a solver thread, keeping the request id for its log lines."""
        return await self.solving.run(fn, *args)

    def load_and_warm_up(self) -> None:
        """Load and warm up the model before the service says it is ready; then, with
        ``solver_prestart``, start the solver processes in the background (no ``lognn``
        request needs them, so readiness does not wait) and follow the active pointer."""
        self.models.load_and_warm_up(self._prestart, self.solving.fallback_solver().name)

    def _prestart(self, version: str) -> None:
        if self.settings.solver_prestart:
            self.solving.pool.prestart(list(self.solvers), version)

    async def activate_through_writer(self, version: str) -> None:
        """A replica's activation: check that ``version`` loads (raises StoreError), ask the
        writer through the store's queue, and wait until this replica serves it. Raises
        :class:`WriterUnavailable` after ``writer_wait_s``; the request is withdrawn then when
        no writer's heartbeat is fresh (nobody would carry it out), else it stays queued."""
        await self.run(self.store.load, version)
        root = self.settings.model_store
        if self.model_version == version and self.store.active_version() == version:
            return
        request = await self.run(enqueue_activation, root, version)
        deadline = time.monotonic() + self.settings.writer_wait_s
        while time.monotonic() < deadline:
            if self.model_version == version:
                return
            if self.store.active_version() == version:
                self.models.follow_soon()
            await asyncio.sleep(0.02)
        if self.store.active_version() == version:
            raise WriterUnavailable(
                f"the store points at version {version}, but this replica is still loading it; retry shortly"
            )
        if not writer_alive(root):
            request.remove()
            raise WriterUnavailable(
                f"no trainer holds the writer lease; start `lognn trainer` (the activation of version {version} "
                "was withdrawn)"
            )
        raise WriterUnavailable(
            f"the writer did not activate version {version} within {self.settings.writer_wait_s:g} s; "
            "the request stays queued"
        )

    def traffic_for_finetune(self, limit: int) -> tuple[list[Scenario], dict]:
        """Recent traffic for a fine-tune and what the job's record says of its sources: this
        process's buffer when standalone; every replica's traffic files in the replica role."""
        if self.traffic is None:
            return list(self.recent_traffic), {}
        self.traffic.flush()
        cells, sources = read_traffic(self.settings.model_store, limit)
        return cells, {"traffic_replicas": sources}

    def recent_cells(self, limit: int) -> list[Scenario]:
        """The newest ``limit`` answered cells, newest first: this process's buffer when
        standalone; every replica's traffic files in the replica role (what a fine-tune reads)."""
        if self.traffic is None:
            return list(itertools.islice(reversed(self.recent_traffic), limit))
        return read_traffic(self.settings.model_store, limit)[0]

    def remember(self, scenario: Scenario) -> None:
        if self.traffic is not None:
            self.traffic.offer(scenario)
        elif self.recent_traffic.maxlen:
            self.recent_traffic.append(scenario)

    def shutdown(self) -> None:
        self.models.shutdown()
        if self.traffic is not None:
            self.traffic.close()
        self.quality.shutdown()
        self.jobs.shutdown()
        self.solving.shutdown()
