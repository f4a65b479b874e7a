"""Prometheus metrics of one app instance, in its own registry (so tests can build many apps).

docs/OPERATIONS.md lists every series; deploy/monitoring's dashboard and alert rules query them.
"""

from __future__ import annotations

import platform
from collections.abc import Callable, Iterable, Iterator
from typing import NamedTuple

import torch
from prometheus_client import (
    CONTENT_TYPE_LATEST,
    CollectorRegistry,
    Counter,
    Gauge,
    GCCollector,
    Histogram,
    Info,
    PlatformCollector,
    ProcessCollector,
    disable_created_metrics,
    generate_latest,
)
from prometheus_client.core import GaugeMetricFamily
from prometheus_client.registry import Collector

from .build import package_version

# A ``*_created`` timestamp per series doubles the exposition and no dashboard reads it.
disable_created_metrics()

# Loopback /allocate sits around a few milliseconds; the tail reaches GA's seconds.
LATENCY_BUCKETS = (0.001, 0.002, 0.004, 0.006, 0.008, 0.01, 0.015, 0.02, 0.03, 0.05, 0.1, 0.25, 0.5, 1, 2.5, 5, 10, 30)
# Relative gaps to local-search: 0 is a tie, 0.05 is 5 % worse.
GAP_BUCKETS = (-0.05, -0.01, 0.0, 0.005, 0.01, 0.02, 0.05, 0.1, 0.2, 0.5, 1.0, 2.0, 5.0)


class QueueState(NamedTuple):
    """One admission queue as the scrape reads it (service.serving.admission.Admission)."""

    name: str
    in_flight: int
    waiting: int
    limit: int
    queue_length: int


class AdmissionCollector(Collector):
    """``lognn_admission_*``, one series per admission queue, read from ``queues()`` at each scrape."""

    def __init__(self, queues: Callable[[], Iterable[QueueState]]) -> None:
        self.queues = queues

    def collect(self) -> Iterator[GaugeMetricFamily]:
        families = {
            "in_flight": GaugeMetricFamily(
                "lognn_admission_in_flight", "requests holding a slot of this queue", labels=["queue"]
            ),
            "waiting": GaugeMetricFamily(
                "lognn_admission_waiting", "requests waiting in this queue for a slot", labels=["queue"]
            ),
            "limit": GaugeMetricFamily(
                "lognn_admission_slots", "slots of this queue (requests at work at once)", labels=["queue"]
            ),
            "queue_length": GaugeMetricFamily(
                "lognn_admission_queue_length", "requests this queue holds before it refuses (429)", labels=["queue"]
            ),
        }
        for queue in self.queues():
            for field, family in families.items():
                family.add_metric([queue.name], getattr(queue, field))
        yield from families.values()


class Metrics:
    content_type = CONTENT_TYPE_LATEST

    def __init__(self) -> None:
        self.registry = registry = CollectorRegistry()
        ProcessCollector(registry=registry)
        PlatformCollector(registry=registry)
        GCCollector(registry=registry)
        self.request_latency = Histogram(
            "lognn_http_request_duration_seconds",
            "HTTP request latency by route, solver, winning lognn pipeline and status",
            ["route", "method", "solver", "pipeline", "status"],
            buckets=LATENCY_BUCKETS,
            registry=registry,
        )
        self.inference_time = Histogram(
            "lognn_inference_seconds",
            "solver wall time inside /allocate, by solver and winning lognn pipeline",
            ["solver", "pipeline"],
            buckets=LATENCY_BUCKETS,
            registry=registry,
        )
        self.pipeline_wins = Counter(
            "lognn_pipeline_wins_total",
            "lognn answers by the candidate that won on the exact objective ('network' or 'best-snr floor')",
            ["pipeline"],
            registry=registry,
        )
        self.in_flight = Gauge("lognn_http_requests_in_flight", "HTTP requests being served", registry=registry)
        self.errors = Counter(
            "lognn_http_errors_total",
            "error answers by route, status and error code",
            ["route", "status", "code"],
            registry=registry,
        )
        self.finetune_jobs = Counter(
            "lognn_finetune_jobs_total", "finished fine-tune jobs by outcome", ["outcome"], registry=registry
        )
        self.finetune_running = Gauge(
            "lognn_finetune_running", "1 while a fine-tune job is queued or running", registry=registry
        )
        self.active_model = Info("lognn_active_model", "the model version serving /allocate", registry=registry)
        self.ready = Gauge("lognn_ready", "1 once the model is loaded and warmed up", registry=registry)
        self.fallbacks = Counter(
            "lognn_solver_fallbacks_total",
            "/allocate calls answered by the fallback solver, by reason",
            ["reason"],
            registry=registry,
        )
        self.quality_gap = Gauge(
            "lognn_quality_gap_mean_ratio",
            "mean relative delay gap to local-search over the last sampled answers (LOGNN_QUALITY_SAMPLE)",
            ["solver"],
            registry=registry,
        )
        self.quality_gaps = Histogram(
            "lognn_quality_gap_ratio",
            "relative delay gap to local-search of each sampled answer",
            ["solver"],
            buckets=GAP_BUCKETS,
            registry=registry,
        )
        self.quality_samples = Counter(
            "lognn_quality_samples_total",
            "sampled answers by outcome: measured, or skipped because the sampler was busy",
            ["solver", "outcome"],
            registry=registry,
        )
        self.active_model.info({"version": "none", "parent": "none", "created_at": "none"})
        Info("lognn_build", "the service's package version and the runtime it runs on", registry=registry).info(
            {"version": package_version(), "python": platform.python_version(), "torch": torch.__version__}
        )

    def watch_admission(self, queues: Callable[[], Iterable[QueueState]]) -> None:
        """Read the ``lognn_admission_*`` gauges from ``queues()`` at every scrape."""
        self.registry.register(AdmissionCollector(queues))

    def watch_jobs(self, busy: Callable[[], bool]) -> None:
        """Read ``lognn_finetune_running`` from ``busy()`` at every scrape."""
        self.finetune_running.set_function(lambda: float(busy()))

    def set_active(self, version: str | None, manifest: dict | None) -> None:
        manifest = manifest or {}
        self.active_model.info(
            {
                "version": version or "none",
                "parent": str(manifest.get("parent") or "none"),
                "created_at": str(manifest.get("created_at") or "none"),
            }
        )

    def render(self) -> bytes:
        return generate_latest(self.registry)
