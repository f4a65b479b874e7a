"""The operator's page at ``/`` (docs/API.md, "The page") and the recent traffic it draws from.

The page is a static HTML file with one script and one style sheet, served from this package
(``static/``) under a Content-Security-Policy that allows nothing from other hosts. It calls the
same JSON routes as any client, with the tokens its reader types in.
"""

from __future__ import annotations

from importlib.resources import files
from typing import Annotated

from fastapi import APIRouter, Depends, FastAPI, Query
from fastapi.responses import FileResponse
from fastapi.staticfiles import StaticFiles

from service.core.problem import Scenario

from .bodies import READ_ERRORS
from .deps import ServiceDep, read_guard
from .schemas import RecentTraffic

STATIC = files("service.api") / "static"
ASSETS = "/page-assets"
# Everything from this origin only: no CDN, no inline script, no remote fonts.
PAGE_POLICY = "default-src 'self'; img-src 'self' data:; style-src 'self'; script-src 'self'; frame-ancestors 'none'"

router = APIRouter()


@router.get("/", include_in_schema=False)
async def page() -> FileResponse:
    return FileResponse(
        str(STATIC / "index.html"),
        media_type="text/html",
        headers={"Content-Security-Policy": PAGE_POLICY, "Cache-Control": "no-cache"},
    )


@router.get(
    "/traffic/recent",
    response_model=RecentTraffic,
    response_model_exclude_none=True,
    tags=["operations"],
    responses=READ_ERRORS,
    dependencies=[Depends(read_guard("traffic"))],
)
async def recent_traffic(
    service: ServiceDep,
    limit: Annotated[int, Query(ge=1, le=50, description="how many of the newest cells to look at")] = 10,
    max_links: Annotated[
        int, Query(ge=1, le=100_000, description="leave out the cells with more links than this")
    ] = 5000,
) -> dict:
    """The newest cells /allocate answered, as sparse allocate bodies (the page's cell explorer)."""
    newest = await service.run(service.recent_cells, limit)
    kept = [cell for cell in newest if cell.num_links <= max_links]
    return {"cells": [allocate_body(cell) for cell in kept], "left_out": len(newest) - len(kept)}


def allocate_body(scenario: Scenario) -> dict:
    """``scenario`` as a sparse /allocate body with made-up ids."""
    local = scenario.local_cpu.tolist()
    users = [
        {"id": f"u{i}", "task_size": size, **({"local_cpu": local[i]} if local[i] > 0 else {})}
        for i, size in enumerate(scenario.task_size.tolist())
    ]
    links = zip(scenario.link_user.tolist(), scenario.link_server.tolist(), scenario.gain.tolist())
    params = scenario.params
    return {
        "users": users,
        "servers": [{"id": f"s{j}", "cpu": cpu} for j, cpu in enumerate(scenario.cpu.tolist())],
        "links": [{"user": f"u{i}", "server": f"s{j}", "gain": gain} for i, j, gain in links],
        "params": {
            "bandwidth": params.bandwidth,
            "noise_power": params.noise_power,
            "cycles_per_bit": params.cycles_per_bit,
            "p_max": params.p_max,
        },
    }


def install_page(app: FastAPI) -> None:
    """The page's route, the recent-traffic route and the page's files."""
    app.include_router(router)
    app.mount(ASSETS, StaticFiles(directory=str(STATIC)), name="page-assets")
