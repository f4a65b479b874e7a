"""``lognn serve``: run the service under uvicorn with the ``LOGNN_`` settings."""

from __future__ import annotations

import argparse

from service.settings import Settings


def register(subparsers) -> None:
    parser = subparsers.add_parser("serve", help="run the allocation service (settings: LOGNN_* variables)")
    parser.add_argument("--host", help="override LOGNN_HOST")
    parser.add_argument("--port", type=int, help="override LOGNN_PORT")
    parser.add_argument("--model-store", help="override LOGNN_MODEL_STORE")
    parser.set_defaults(handler=serve)


def serve(args: argparse.Namespace) -> int:
    import uvicorn

    from service.api.app import create_app
    from service.api.logs import configure_logging

    overrides = {
        name: value
        for name, value in (("host", args.host), ("port", args.port), ("model_store", args.model_store))
        if value is not None
    }
    settings = Settings(**overrides)
    configure_logging(settings.log_level)
    uvicorn.run(
        create_app(settings),
        host=settings.host,
        port=settings.port,
        log_config=None,
        access_log=False,
        log_level=settings.log_level,
        timeout_graceful_shutdown=15,
    )
    return 0
