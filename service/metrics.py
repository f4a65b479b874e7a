"""Prometheus metrics of one app instance, in its own registry (so tests can build many apps)."""

from __future__ import annotations

from prometheus_client import CONTENT_TYPE_LATEST, CollectorRegistry, Counter, Gauge, Histogram, Info, generate_latest

# Loopback /allocate sits around a few milliseconds; the tail reaches GA's seconds.
LATENCY_BUCKETS = (0.001, 0.002, 0.004, 0.006, 0.008, 0.01, 0.015, 0.02, 0.03, 0.05, 0.1, 0.25, 0.5, 1, 2.5, 5, 10, 30)


class Metrics:
    content_type = CONTENT_TYPE_LATEST

    def __init__(self) -> None:
        self.registry = CollectorRegistry()
        self.request_latency = Histogram(
            "lognn_http_request_duration_seconds",
            "HTTP request latency by route, solver and status",
            ["route", "method", "solver", "status"],
            buckets=LATENCY_BUCKETS,
            registry=self.registry,
        )
        self.inference_time = Histogram(
            "lognn_inference_seconds",
            "solver wall time inside /allocate",
            ["solver"],
            buckets=LATENCY_BUCKETS,
            registry=self.registry,
        )
        self.in_flight = Gauge("lognn_http_requests_in_flight", "HTTP requests being served", registry=self.registry)
        self.finetune_jobs = Counter(
            "lognn_finetune_jobs_total", "finished fine-tune jobs by outcome", ["outcome"], registry=self.registry
        )
        self.active_model = Info("lognn_active_model", "the model version serving /allocate", registry=self.registry)
        self.ready = Gauge("lognn_ready", "1 once the model is loaded and warmed up", registry=self.registry)
        self.fallbacks = Counter(
            "lognn_solver_fallbacks_total",
            "/allocate calls answered by the fallback solver, by reason",
            ["reason"],
            registry=self.registry,
        )
        self.active_model.info({"version": "none"})

    def set_active(self, version: str | None, manifest: dict | None) -> None:
        manifest = manifest or {}
        self.active_model.info(
            {
                "version": version or "none",
                "parent": str(manifest.get("parent")),
                "created_at": str(manifest.get("created_at")),
            }
        )

    def render(self) -> bytes:
        return generate_latest(self.registry)
