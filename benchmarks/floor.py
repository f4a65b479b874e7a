"""The floor the HTTP and start-up benchmarks compare the service with: a minimal FastAPI app
that reads an /allocate body, parses it with the service's own request model (strict pydantic
JSON mode) and answers a few bytes. It is what any FastAPI service with this contract pays
for HTTP and parsing, and it imports neither torch nor the service's runtime."""

from __future__ import annotations

from fastapi import FastAPI, Request, Response

from service.api.schemas import AllocateRequest


def floor_app() -> FastAPI:
    """The minimal endpoint: /allocate parses the body and answers its users' count; /healthz
    and /readyz answer at once (there is nothing to load)."""
    app = FastAPI()

    @app.post("/allocate")
    async def allocate(request: Request) -> Response:
        body = AllocateRequest.model_validate_json(await request.body())
        return Response(f'{{"users": {len(body.users)}}}', media_type="application/json")

    @app.get("/healthz")
    @app.get("/readyz")
    async def healthz() -> dict:
        return {"status": "ok"}

    return app
