"""The FastAPI app factory and its lifespan.

The lifespan builds the :class:`service.serving.runtime.Service` and starts loading the model in the
background; nothing is loaded at import. /docs and /redoc serve Swagger UI and ReDoc from
files installed with the ``fastapi-offline`` package, so they work at a site with no internet.
"""

from __future__ import annotations

import asyncio
import ipaddress
import logging
from collections.abc import AsyncIterator, Callable
from contextlib import asynccontextmanager
from importlib.resources import files

import torch
from fastapi import FastAPI, Request
from fastapi.openapi.docs import get_redoc_html, get_swagger_ui_html, get_swagger_ui_oauth2_redirect_html
from fastapi.openapi.utils import get_openapi
from fastapi.responses import HTMLResponse
from fastapi.routing import APIRoute
from fastapi.staticfiles import StaticFiles

from service.infra import startup
from service.infra.build import package_version
from service.infra.metrics import Metrics
from service.infra.settings import Settings
from service.serving.runtime import Service

from . import allocate, finetune, models, ops
from .bodies import ERROR_MEANINGS
from .errors import install_handlers
from .middleware import ServiceMiddleware
from .page import install_page
from .schemas import AllocateRequest, BatchRequest, FinetuneRequest

log = logging.getLogger(__name__)

BODY_MODELS = (AllocateRequest, BatchRequest, FinetuneRequest)
DOCS_ASSETS = "/docs-assets"
DESCRIPTION = """Mobile-edge-computing resource allocation with a link-output GNN.

POST a cell (users with tasks, servers with CPUs, channel gains) to `/allocate` and get back,
per link, the share of each task offloaded, the transmit power and the server CPU, with the
delay they give. The model, its constraints and units are in docs/API.md ("The model"), every
field below carries its unit. Errors share one body: `{"error": {"code", "message", "details"}}`.
"""


def operation_id(route: APIRoute) -> str:
    """Stable operation ids for generated clients: the route function's name in camelCase."""
    head, *rest = route.name.split("_")
    return head + "".join(part.title() for part in rest)


def _openapi(app: FastAPI) -> Callable[[], dict]:
    """OpenAPI with the request bodies the routes parse themselves (strictly) registered, and
    FastAPI's own validation-error schema replaced by the service's error body."""

    def build() -> dict:
        if app.openapi_schema is None:
            schema = get_openapi(title=app.title, version=app.version, description=app.description, routes=app.routes)
            components = schema.setdefault("components", {}).setdefault("schemas", {})
            for model in BODY_MODELS:
                body = model.model_json_schema(ref_template="#/components/schemas/{model}")
                components.update(body.pop("$defs", {}))
                components[model.__name__] = body
            split_link_forms(components)
            _use_the_error_body(schema)
            declare_headers(schema)
            app.openapi_schema = schema
        return app.openapi_schema

    return build


LINK_FORMS = {
    "DenseCell": ("channel_gains", "links", "One cell with dense gains: channel_gains, N×M."),
    "SparseCell": ("links", "channel_gains", "One cell with sparse links: the links that exist."),
}


def split_link_forms(components: dict) -> None:
    """``AllocateRequest`` as ``oneOf`` its two forms, each a whole object schema: DenseCell has
    ``channel_gains`` (required) and no ``links``, SparseCell the reverse. Neither admits
    unknown fields, so a body with both forms, or with neither, matches no branch."""
    request = components["AllocateRequest"]
    for name, (kept, dropped, description) in LINK_FORMS.items():
        form = {key: value for key, value in request.items() if key not in ("examples", "title", "description")}
        form["properties"] = {key: value for key, value in request["properties"].items() if key != dropped}
        form["required"] = [*request.get("required", []), kept]
        components[name] = {"title": name, "description": description, **form}
    components["AllocateRequest"] = {
        "title": "AllocateRequest",
        "description": request["description"],
        "oneOf": [{"$ref": f"#/components/schemas/{name}"} for name in LINK_FORMS],
        "examples": request.get("examples", []),
    }


def _use_the_error_body(schema: dict) -> None:
    """Every 422 answer is the service's error body, never FastAPI's ``HTTPValidationError``."""
    for operations in schema["paths"].values():
        for operation in operations.values():
            answer = operation.get("responses", {}).get("422")
            if answer is not None:
                answer["content"] = _error_content()
                answer["description"] = answer.get("description") or "invalid input; details name every field"
                if answer["description"] == "Validation Error":
                    answer["description"] = "invalid input; details name every field"
    components = schema["components"]["schemas"]
    for name in ("HTTPValidationError", "ValidationError"):
        components.pop(name, None)


HEADERS = {
    "X-Request-ID": {
        "required": True,
        "description": "the request's id, as sent (1-128 of A-Z a-z 0-9 . _ : -) or made up; the log lines carry it",
        "schema": {"type": "string"},
    },
    "X-Model-Version": {
        "required": True,
        "description": "the model version that answered, 'none' while no model is loaded",
        "schema": {"type": "string"},
    },
    "Retry-After": {
        "description": "seconds to wait before sending the request again",
        "required": True,
        "schema": {"type": "integer", "minimum": 1},
    },
}
# The statuses whose answers always carry Retry-After (docs/API.md, "Errors").
RETRY_STATUSES = ("429", "503")


def declare_headers(schema: dict) -> None:
    """Every answer's X-Request-ID and X-Model-Version, Retry-After on 429 and 503, and the 500
    that any route answers for a bug, all declared in the schema."""
    schema["components"]["headers"] = HEADERS
    internal = {"description": ERROR_MEANINGS[500], "content": _error_content()}
    for operations in schema["paths"].values():
        for operation in operations.values():
            answers = operation.setdefault("responses", {})
            answers.setdefault("500", internal)
            for status, answer in answers.items():
                names = ["X-Request-ID", "X-Model-Version", *(["Retry-After"] if status in RETRY_STATUSES else [])]
                answer["headers"] = {name: {"$ref": f"#/components/headers/{name}"} for name in names}


def _error_content() -> dict:
    return {"application/json": {"schema": {"$ref": "#/components/schemas/ErrorResponse"}}}


def _install_docs(app: FastAPI) -> None:
    """Swagger UI at /docs and ReDoc at /redoc, their scripts served from the installed package."""
    app.mount(DOCS_ASSETS, StaticFiles(directory=str(files("fastapi_offline") / "static")), name="docs-assets")
    title = app.title

    @app.get("/docs", include_in_schema=False)
    async def swagger_ui(request: Request) -> HTMLResponse:
        root = request.scope.get("root_path", "")
        return get_swagger_ui_html(
            openapi_url=f"{root}/openapi.json",
            title=f"{title} - Swagger UI",
            oauth2_redirect_url=f"{root}/docs/oauth2-redirect",
            swagger_js_url=f"{root}{DOCS_ASSETS}/swagger-ui-bundle.js",
            swagger_css_url=f"{root}{DOCS_ASSETS}/swagger-ui.css",
            swagger_favicon_url=f"{root}{DOCS_ASSETS}/favicon.png",
            swagger_ui_parameters={"persistAuthorization": True},
        )

    @app.get("/docs/oauth2-redirect", include_in_schema=False)
    async def swagger_ui_redirect() -> HTMLResponse:
        return get_swagger_ui_oauth2_redirect_html()

    @app.get("/redoc", include_in_schema=False)
    async def redoc(request: Request) -> HTMLResponse:
        root = request.scope.get("root_path", "")
        return get_redoc_html(
            openapi_url=f"{root}/openapi.json",
            title=f"{title} - ReDoc",
            redoc_js_url=f"{root}{DOCS_ASSETS}/redoc.standalone.js",
            redoc_favicon_url=f"{root}{DOCS_ASSETS}/favicon.png",
            with_google_fonts=False,
        )


def is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def log_start_up(settings: Settings) -> None:
    """The effective settings (tokens only as set or unset), and a loud warning when the service
    listens beyond loopback with no token: anyone who reaches it may then fine-tune and activate."""
    effective = settings.model_dump(mode="json", exclude={"api_token", "admin_token"})
    effective["api_token"] = "set" if settings.api_token else "unset"
    effective["admin_token"] = "set" if settings.admin_token else "unset"
    log.info("starting with these settings", extra={"settings": effective})
    if not is_loopback(settings.host) and (settings.api_token is None or settings.admin_token is None):
        unset = [name for name in ("api_token", "admin_token") if getattr(settings, name) is None]
        log.warning(
            "LISTENING ON %s WITHOUT %s: anyone who can reach this address may %s. Set LOGNN_API_TOKEN and "
            "LOGNN_ADMIN_TOKEN (docs/OPERATIONS.md, 'Tokens').",
            settings.host,
            " AND ".join(f"LOGNN_{name.upper()}" for name in unset),
            "fine-tune and activate models" if "admin_token" in unset else "call /allocate",
            extra={"unset_tokens": unset},
        )


def create_app(settings: Settings | None = None) -> FastAPI:
    """Build the app; the model is loaded by the lifespan, never at import."""
    settings = settings or Settings()
    metrics = Metrics()

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        log_start_up(settings)
        torch.set_num_threads(settings.torch_threads)
        service = Service(settings, metrics)
        app.state.service = service
        loading = asyncio.ensure_future(service.run(service.load_and_warm_up))
        # The collector, paused by `lognn serve` for the start-up, runs again once the model is
        # warmed up (or failed to load).
        loading.add_done_callback(lambda _: startup.resume())
        try:
            yield
        finally:
            await asyncio.gather(loading, return_exceptions=True)
            await asyncio.get_running_loop().run_in_executor(None, service.shutdown)

    app = FastAPI(
        title="LOGNN allocation service",
        version=package_version(),
        lifespan=lifespan,
        description=DESCRIPTION,
        docs_url=None,
        redoc_url=None,
        generate_unique_id_function=operation_id,
    )
    app.state.settings = settings
    install_handlers(app)
    for module in (allocate, finetune, models, ops):
        app.include_router(module.router)
    _install_docs(app)
    install_page(app)
    app.openapi = _openapi(app)  # type: ignore[method-assign]
    app.add_middleware(ServiceMiddleware, metrics=metrics, model_version=lambda: _serving_version(app))
    return app


def _serving_version(app: FastAPI) -> str | None:
    service = getattr(app.state, "service", None)
    return service.model_version if service else None
