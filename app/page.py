"""The browser page: `static/` served by the app itself at `/` (index.html) and `/static/`,
with its favicon, so that a fresh load needs nothing from another host and no request fails.
Plain ES modules, no build step; uPlot is vendored in static/vendor/uplot (scripts/vendor-uplot).

The reference pages docs/*.md are served as HTML at /doc/<name> (markdown-it-py, CommonMark with
tables; every heading has its GitHub-style anchor, so /doc/metrics#average_deviation_m lands on
that metric's definition), raw at /doc/<name>.md, their pictures at /doc/img/<file>.png. Only
the files in docs/ (and docs/img/) by their plain names are served: no path reaches elsewhere.
"""

from __future__ import annotations

import html
import re
from functools import lru_cache
from pathlib import Path
from typing import Any

from fastapi import APIRouter, FastAPI, Request
from fastapi.responses import FileResponse, HTMLResponse
from fastapi.staticfiles import StaticFiles

from app.errors import ApiError

STATIC_DIR = Path(__file__).resolve().parent.parent / "static"
DOCS_DIR = Path(__file__).resolve().parent.parent / "docs"

router = APIRouter(include_in_schema=False)

_NAME = re.compile(r"[a-z][a-z0-9_-]{0,40}")
_IMAGE = re.compile(r"[a-z0-9][a-z0-9_-]{0,60}\.png")
_MD_LINK = re.compile(r'href="([a-z][a-z0-9_-]*)\.md(#[^"]*)?"')

# markdown-it writes a table column's alignment as a style attribute, which a
# Content-Security-Policy without 'unsafe-inline' refuses: a class instead (static/docs.css).
_ALIGN = re.compile(r' style="text-align:(left|center|right)"')


def doc_names() -> list[str]:
    """The pages served: the names of docs/*.md."""
    return sorted(p.stem for p in DOCS_DIR.glob("*.md") if _NAME.fullmatch(p.stem))


def _doc_path(name: str) -> Path:
    if not _NAME.fullmatch(name) or name not in doc_names():
        raise ApiError(404, [f"name (path parameter): no document {name!r}"])
    return DOCS_DIR / f"{name}.md"


@lru_cache(maxsize=1)
def _markdown() -> Any:
    from markdown_it import MarkdownIt
    from mdit_py_plugins.anchors import anchors_plugin

    md = MarkdownIt("commonmark", {"html": False}).enable("table")
    md.use(anchors_plugin, min_level=1, max_level=6, permalink=True, permalinkSymbol="¶")
    return md


def render_doc(name: str, text: str) -> str:
    """One docs page as a whole HTML document: links to a sibling page's .md go to its HTML
    page (anchor kept), the navigation names every page."""
    rendered = _ALIGN.sub(r' class="align-\1"', _markdown().render(text))
    body = _MD_LINK.sub(lambda m: f'href="{m.group(1)}{m.group(2) or ""}"', rendered)
    title = next((line[2:].strip() for line in text.splitlines() if line.startswith("# ")), name)
    nav = " ".join(f'<a href="{n}">{n}</a>' for n in doc_names())
    return (
        '<!doctype html>\n<html lang="en">\n<head>\n<meta charset="utf-8">\n'
        '<meta name="viewport" content="width=device-width, initial-scale=1">\n'
        f"<title>{html.escape(title)} - expertpid-lab</title>\n"
        '<link rel="stylesheet" href="../static/docs.css">\n'
        f'</head>\n<body>\n<nav><a href="../">the lab</a> · docs: {nav} · '
        f'<a href="{name}.md">this page as Markdown</a></nav>\n<main>\n{body}</main>\n'
        "</body>\n</html>\n"
    )


@lru_cache(maxsize=64)
def _rendered(name: str, mtime_ns: int) -> str:
    return render_doc(name, (DOCS_DIR / f"{name}.md").read_text(encoding="utf-8"))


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
    return {"viewer": getattr(live, "views", None) is not None}  # SessionManager.views


@router.get("/doc/img/{file}")
async def doc_image(file: str) -> FileResponse:
    """A picture of the docs (docs/img/*.png)."""
    path = DOCS_DIR / "img" / file
    if not _IMAGE.fullmatch(file) or not path.is_file():
        raise ApiError(404, [f"file (path parameter): no picture {file!r}"])
    return FileResponse(path, media_type="image/png", headers={"Cache-Control": "max-age=300"})


@router.get("/doc/{name}.md")
async def doc_markdown(name: str) -> FileResponse:
    """A docs page as its Markdown text."""
    return FileResponse(_doc_path(name), media_type="text/plain; charset=utf-8")


@router.get("/doc/{name}")
async def doc(name: str) -> HTMLResponse:
    """A docs page as HTML, with an anchor on every heading."""
    path = _doc_path(name)
    return HTMLResponse(
        _rendered(name, path.stat().st_mtime_ns), headers={"Cache-Control": "no-cache"}
    )


_REPORT_IMG = re.compile(r'<img src="([a-z]+\.png)"')


@router.get("/api/tune/{job_id}/report.html")
async def tune_report_html(job_id: str, request: Request) -> HTMLResponse:
    """A tuning job's report (GET /api/tune/{id}/report, Markdown) as an HTML fragment for
    the page's Tune panel: its tables as tables, its plots linked to .../report/<name>.png
    (relative to the page)."""
    jobs = request.app.state.tune_jobs
    job = jobs.get(job_id)
    if job is None:
        raise ApiError(404, [f"id: no tuning job {job_id!r}"])
    if job.report_dir is None:
        raise ApiError(404, ["report: this job was started without report: true"])
    if job.state != "done":
        raise ApiError(409, [f"report: the job is {job.state}; its report comes when it is done"])
    text = (job.report_dir / "README.md").read_text(encoding="utf-8")
    fragment = _REPORT_IMG.sub(
        lambda m: f'<img src="api/tune/{html.escape(job_id)}/report/{m.group(1)}"',
        _ALIGN.sub(r' class="align-\1"', _markdown().render(text)),
    )
    return HTMLResponse(fragment, headers={"Cache-Control": "no-cache"})


@router.get("/doc")
async def doc_index() -> HTMLResponse:
    """Every docs page, linked."""
    items = "".join(f'<li><a href="doc/{n}">{n}</a></li>' for n in doc_names())
    return HTMLResponse(
        '<!doctype html>\n<html lang="en"><head><meta charset="utf-8">'
        f"<title>docs - expertpid-lab</title></head><body><h1>Docs</h1><ul>{items}</ul>"
        "</body></html>\n"
    )


def install_page(app: FastAPI) -> None:
    """Serve the page, if static/ is there (it is in a checkout and in the Docker image)."""
    if not (STATIC_DIR / "index.html").is_file():
        return
    app.include_router(router)
    app.mount("/static", StaticFiles(directory=STATIC_DIR), name="static")
