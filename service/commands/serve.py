"""``lognn serve``: run the service under uvicorn with the ``LOGNN_`` settings.

With ``LOGNN_WORKERS`` > 1, uvicorn runs that many server processes on the port, each with
its own model copy, solver processes and recent-traffic buffer, all over the same store
(the store's writes are atomic, so any worker may publish; every worker follows the active
pointer, so an activation through one reaches the others). With ``LOGNN_ROLE=replica`` the
process only reads the store and the one writer is ``lognn trainer``
(docs/OPERATIONS.md, "Replicas and the writer"). Each worker reads the settings
from the environment, so the command-line overrides are passed on through it; torch threads
are capped so that workers x threads does not exceed the cores.
"""

from __future__ import annotations

import argparse
import logging
import os
from typing import TYPE_CHECKING, Any

from service.infra import memory, startup
from service.infra.settings import Settings

if TYPE_CHECKING:
    from fastapi import FastAPI

log = logging.getLogger(__name__)


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser("serve", help="run the allocation service (settings: LOGNN_* variables)")
    # Unset flags leave the setting to LOGNN_*, so the help names the setting's own default.
    fields = Settings.model_fields
    parser.add_argument("--host", help=f"address to listen on (default: $LOGNN_HOST, else {fields['host'].default})")
    parser.add_argument(
        "--port", type=int, help=f"port to listen on (default: $LOGNN_PORT, else {fields['port'].default})"
    )
    parser.add_argument(
        "--model-store", help="the live store (default: $LOGNN_MODEL_STORE, else $XDG_STATE_HOME/lognn/store)"
    )
    parser.set_defaults(handler=serve)


def worker_app() -> FastAPI:
    """The app of one worker process (uvicorn's factory when LOGNN_WORKERS > 1)."""
    startup.pause()
    memory.map_large_buffers()
    from service.api.app import create_app
    from service.infra.logs import configure_logging

    settings = Settings()
    configure_logging(settings.log_level)
    return create_app(settings)


def serve(args: argparse.Namespace) -> int:
    # No collections until the model is warmed up (the lifespan resumes them): start-up only
    # builds objects that live as long as the process.
    startup.pause()
    memory.map_large_buffers()
    from service.infra.logs import configure_logging
    from service.serving.kernel_cache import seed_numba_cache

    overrides = {
        name: value
        for name, value in (("host", args.host), ("port", args.port), ("model_store", args.model_store))
        if value is not None
    }
    settings = Settings(**overrides)
    configure_logging(settings.log_level)
    # Before numba is imported, and once for all the workers.
    seed_numba_cache(settings.numba_cache_seed, os.environ.get("NUMBA_CACHE_DIR"))
    import uvicorn

    from service.api.app import create_app
    from service.infra.connections import connection_options

    options: dict[str, Any] = {
        "host": settings.host,
        "port": settings.port,
        "log_config": None,
        "access_log": False,
        "log_level": settings.log_level,
        "timeout_graceful_shutdown": settings.shutdown_timeout_s,
        **connection_options(settings),
    }
    if settings.workers == 1:
        uvicorn.run(create_app(settings), **options)
        return 0
    startup.resume()  # this process only supervises: each worker pauses and resumes its own
    cores = os.cpu_count() or 1
    threads = settings.torch_threads
    if settings.workers * threads > cores:
        threads = max(1, cores // settings.workers)
        log.warning(
            "%d workers x %d torch threads exceed %d cores: %d thread(s) each",
            settings.workers,
            settings.torch_threads,
            cores,
            threads,
        )
    os.environ.update({f"LOGNN_{name.upper()}": str(value) for name, value in overrides.items()})
    os.environ["LOGNN_TORCH_THREADS"] = str(threads)
    uvicorn.run("service.commands.serve:worker_app", factory=True, workers=settings.workers, **options)
    return 0
