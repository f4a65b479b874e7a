"""The FastAPI app factory and its lifespan.

The lifespan builds the :class:`service.runtime.Service` and starts loading the model in the
background; nothing is loaded at import.
"""

from __future__ import annotations

import asyncio
from collections.abc import AsyncIterator, Callable
from contextlib import asynccontextmanager

import torch
from fastapi import FastAPI
from fastapi.openapi.utils import get_openapi

from service.metrics import Metrics
from service.runtime import Service
from service.settings import Settings

from .errors import install_handlers
from .middleware import ServiceMiddleware
from .routes import router
from .schemas import AllocateRequest, BatchRequest, FinetuneRequest

BODY_MODELS = (AllocateRequest, BatchRequest, FinetuneRequest)


def _openapi(app: FastAPI) -> Callable[[], dict]:
    """OpenAPI with the request bodies the routes parse themselves (strictly) registered."""

    def build() -> dict:
        if app.openapi_schema is None:
            schema = get_openapi(title=app.title, version=app.version, description=app.description, routes=app.routes)
            components = schema.setdefault("components", {}).setdefault("schemas", {})
            for model in BODY_MODELS:
                body = model.model_json_schema(ref_template="#/components/schemas/{model}")
                components.update(body.pop("$defs", {}))
                components[model.__name__] = body
            app.openapi_schema = schema
        return app.openapi_schema

    return build


def create_app(settings: Settings | None = None) -> FastAPI:
    """Build the app; the model is loaded by the lifespan, never at import."""
    settings = settings or Settings()
    metrics = Metrics()

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        torch.set_num_threads(settings.torch_threads)
        service = Service(settings, metrics)
        app.state.service = service
        loading = asyncio.ensure_future(service.run(service.load_and_warm_up))
        try:
            yield
        finally:
            await asyncio.gather(loading, return_exceptions=True)
            await asyncio.get_running_loop().run_in_executor(None, service.shutdown)

    app = FastAPI(
        title="LOGNN allocation service",
        version="1.0.0",
        lifespan=lifespan,
        description="Mobile-edge-computing resource allocation with a link-output GNN. See docs/API.md.",
    )
    app.state.settings = settings
    install_handlers(app)
    app.include_router(router)
    app.openapi = _openapi(app)  # type: ignore[method-assign]
    app.add_middleware(ServiceMiddleware, metrics=metrics, model_version=lambda: _serving_version(app))
    return app


def _serving_version(app: FastAPI) -> str | None:
    service = getattr(app.state, "service", None)
    return service.model_version if service else None
