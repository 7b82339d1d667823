"""The browser page: `static/` served by the app itself at `/` (index.html) and `/static/`,
with its favicon, so that a fresh load needs nothing from another host and no request fails.
Plain ES modules, no build step; uPlot is vendored in static/vendor/uplot (scripts/vendor-uplot).
"""

from __future__ import annotations

from pathlib import Path

from fastapi import APIRouter, FastAPI, Request
from fastapi.responses import FileResponse
from fastapi.staticfiles import StaticFiles

from app.errors import ApiError

STATIC_DIR = Path(__file__).resolve().parent.parent / "static"
DOCS_DIR = Path(__file__).resolve().parent.parent / "docs"

router = APIRouter(include_in_schema=False)


@router.get("/")
async def index() -> FileResponse:
    return FileResponse(STATIC_DIR / "index.html", headers={"Cache-Control": "no-cache"})


@router.get("/favicon.ico")
async def favicon() -> FileResponse:
    return FileResponse(STATIC_DIR / "favicon.svg", media_type="image/svg+xml")


@router.get("/api/page")
async def page_features(request: Request) -> dict[str, bool]:
    """What this server offers the page: whether sessions have a 3D view (viser installed
    and enabled), so that the page embeds it only when it is there."""
    live = getattr(request.app.state, "live", None)
    return {"viewer": getattr(live, "make_view", None) is not None}


@router.get("/doc/{name}.md")
async def doc(name: str) -> FileResponse:
    """docs/metrics.md and docs/model.md, which the page links to (the definitions)."""
    if name not in ("metrics", "model"):
        raise ApiError(404, [f"name (path parameter): no document {name!r}"])
    return FileResponse(DOCS_DIR / f"{name}.md", media_type="text/plain; charset=utf-8")


def install_page(app: FastAPI) -> None:
    """Serve the page, if static/ is there (it is in a checkout and in the Docker image)."""
    if not (STATIC_DIR / "index.html").is_file():
        return
    app.include_router(router)
    app.mount("/static", StaticFiles(directory=STATIC_DIR), name="static")
