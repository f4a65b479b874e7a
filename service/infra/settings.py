"""The service's one settings object, read from ``LOGNN_`` environment variables.

The app factory takes a :class:`Settings` (tests build one directly); routes receive it
through a typed dependency (:mod:`service.api.deps`), so nothing reads the environment at
import time.
"""

from __future__ import annotations

import os
import re
import socket
from pathlib import Path
from typing import Any, Literal

from pydantic import Field, SecretStr, field_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

from model_store import default_live_store


def default_replica_id() -> str:
    """hostname-pid, reduced to the characters a file name may safely carry."""
    name = re.sub(r"[^A-Za-z0-9.-]", "-", socket.gethostname())[:40] or "host"
    return f"{name}-{os.getpid()}"


class Settings(BaseSettings):
    """Every knob of the service; docs/OPERATIONS.md lists them with their variables."""

    model_config = SettingsConfigDict(env_prefix="LOGNN_", extra="ignore")

    host: str = "127.0.0.1"
    port: int = Field(8000, ge=0, le=65535)
    model_store: Path = Field(
        default_factory=default_live_store,
        description="the live store: versions, active pointer, job records, queue and traffic "
        "(default: $XDG_STATE_HOME/lognn/store, seeded from the shipped versions at first use)",
    )
    device: Literal["cpu", "cuda", "auto"] = "cpu"
    inference: Literal["compiled", "torch"] = Field(
        "compiled",
        description="what runs the lognn forward pass: the compiled (numba) engine, built once per loaded "
        "model version where it covers the model on the CPU, or the torch model (training always uses torch)",
    )

    torch_threads: int = Field(1, ge=1, description="torch intra-op threads per /allocate solver thread")
    solver_workers: int = Field(2, ge=1, description="threads that run solvers off the event loop")
    finetune_threads: int = Field(1, ge=1, description="torch threads of the fine-tune process")
    finetune_processes: int = Field(
        1, ge=1, description="data-parallel processes of a fine-tune job (gloo over loopback), each with its threads"
    )
    finetune_niceness: int = Field(
        19, ge=0, le=19, description="scheduling niceness of the fine-tune process; 19 yields the CPU to /allocate"
    )

    # Limits by work: links bound the solver's time and memory (linear in links), so users and
    # servers only guard against absurd shapes (docs/OPERATIONS.md, "Limits").
    max_users: int = Field(20_000, ge=1)
    max_servers: int = Field(5_000, ge=1)
    max_links: int = Field(100_000, ge=1, description="dense N*M entries or sparse list length")
    max_body_bytes: int = Field(16 * 1024 * 1024, ge=1024)
    max_concurrent_requests: int = Field(8, ge=1, description="/allocate calls at work before they queue")
    queue_length: int = Field(64, ge=0, description="/allocate calls that may wait for a slot before a 429")
    queue_wait_ms: float = Field(2000.0, ge=0, description="longest wait in that queue before a 429")
    retry_after_s: int = Field(1, ge=1)

    batch_window_ms: float = Field(
        1.0, ge=0, description="how long the lognn batcher waits for more cells while other requests are at work"
    )
    max_batch: int = Field(32, ge=1, description="most requests solved in one batched lognn forward pass")
    workers: int = Field(1, ge=1, description="server processes on this host, each with its own model copy")

    solvers_enabled: list[str] | None = Field(
        None, description="solver names /allocate accepts (default: all); e.g. switch ga off"
    )
    solver_processes: bool = Field(
        True, description="run the iterative solvers in their own processes, apart from lognn (false: threads)"
    )
    solver_prestart: bool = Field(
        False, description="start those processes once the server is ready, not at their solver's first request"
    )
    solver_niceness: int = Field(10, ge=0, le=19, description="niceness of those processes")
    solver_concurrency: dict[str, int] = Field(
        {"local-search": 2, "lognn-refine": 1, "ga": 1},
        description="iterative solves of each solver at once, each solver in its own processes; "
        "more wait in that solver's queue",
    )
    solver_queue_length: int = Field(8, ge=0, description="requests that may wait for each iterative solver")
    solver_queue_wait_ms: float = Field(10_000.0, ge=0, description="longest wait in a solver's queue before a 429")

    api_token: SecretStr | None = None
    admin_token: SecretStr | None = None
    public_routes: set[Literal["models", "metrics", "traffic"]] = Field(
        set(),
        description="read routes left open when tokens are set (otherwise they need the API or the admin token)",
    )
    quality_sample: float = Field(
        0.0,
        ge=0,
        le=1,
        description="fraction of model-solver /allocate answers compared with local-search off the request "
        "path, for the lognn_quality_gap_mean_ratio metric (0: off)",
    )

    recent_traffic: int = Field(256, ge=0, description="scenarios kept from /allocate for fine-tuning")
    pinned_models: int = Field(
        4,
        ge=1,
        description="model versions other than the serving one kept loaded for "
        "requests that pin a model_version (least recently used evicted first)",
    )
    finetune_max_steps: int = Field(5000, ge=1)
    finetune_max_scenarios: int = Field(2048, ge=1)
    finetune_holdout_fraction: float = Field(0.25, gt=0, lt=1)
    finetune_min_held_out: int = Field(8, ge=1, description="held-out scenarios a fine-tune needs to be judged")
    finetune_margin: float = Field(
        0.01,
        ge=0,
        lt=1,
        description="how much better on the held-out scenarios a "
        "candidate must be to be published (0.01: its delays x0.99 or less)",
    )
    finetune_reference_tolerance: float = Field(
        0.02,
        ge=0,
        description="how much worse a candidate may be on any family of the store's reference set (0.02: x1.02)",
    )

    solver_time_budgets: dict[str, float] = Field(
        {"ga": 10.0},
        description="wall-time budget in seconds per solver name; a solver not listed uses its own "
        "default (local-search 0.3 s, lognn-refine 0.05 s; the GA would otherwise run all 500 generations)",
    )

    # Replicas and the writer (docs/OPERATIONS.md, "Replicas and the writer").
    role: Literal["standalone", "replica"] = Field(
        "standalone",
        description="standalone: this process runs fine-tunes and activates itself; replica: it only reads "
        "the store and sends fine-tunes and activations to the writer (lognn trainer) through the store",
    )
    watch_interval_s: float = Field(
        1.0, gt=0, description="how often the active pointer is polled; a change is loaded, warmed up, then swapped in"
    )
    replica_id: str = Field(
        default_factory=default_replica_id,
        pattern=r"^[A-Za-z0-9._-]{1,64}$",
        description="names this replica's traffic files (default: hostname-pid)",
    )
    traffic_sample: float = Field(
        0.1, ge=0, le=1, description="fraction of answered cells a replica writes into the store's traffic files"
    )
    traffic_file_cells: int = Field(64, ge=1, description="cells per traffic file")
    traffic_max_files: int = Field(16, ge=1, description="traffic files kept per replica (the oldest removed)")
    writer_wait_s: float = Field(
        10.0, ge=0, description="how long an activation through a replica waits for the writer to carry it out"
    )

    warmup_sizes: list[tuple[int, int]] = [(6, 2), (30, 10), (90, 30)]
    numba_cache_seed: Path | None = Field(
        None,
        description="a numba kernel cache that `lognn serve` copies into an empty NUMBA_CACHE_DIR before it "
        "imports numba, so a fresh container loads its kernels rather than compiling them (the image sets it)",
    )
    log_level: str = "info"
    header_timeout_s: float = Field(
        10.0,
        gt=0,
        description="seconds a client has to send a request's headers, from connecting or from its first byte "
        "on a kept-alive connection, before the connection is closed",
    )
    keep_alive_timeout_s: int = Field(5, ge=1, description="seconds an idle kept-alive connection stays open")
    shutdown_timeout_s: int = Field(
        15,
        gt=0,
        description="on SIGTERM, how long open requests may take to finish before the server closes them; "
        "a running fine-tune is then stopped and recorded failed (interrupted)",
    )

    @field_validator("solvers_enabled")
    @classmethod
    def _known_solvers(cls, value: list[str] | None) -> list[str] | None:
        if value is None:
            return None  # before the import: the solvers import torch, which the supervisor never needs
        from service.solvers import SOLVERS

        unknown = sorted(set(value) - set(SOLVERS))
        if unknown:
            raise ValueError(f"unknown solvers {unknown}; known: {sorted(SOLVERS)}")
        if "lognn" not in value:
            raise ValueError("lognn cannot be switched off: it is the default solver")
        return value

    @field_validator("api_token", "admin_token", mode="before")
    @classmethod
    def _empty_token_means_none(cls, value: Any) -> Any:
        return None if value == "" else value

    @property
    def jobs_dir(self) -> Path:
        return self.model_store / "jobs"

    @property
    def is_replica(self) -> bool:
        return self.role == "replica"
