"""Every rejection as one JSON shape, ``{"detail": str, "problems": ["where: why", ...]}``.

FastAPI's own 422 handler echoes the rejected input, and fails on NaN or infinity (which JSON
cannot carry): the handler here names each field and the reason and never echoes input.
"""

from __future__ import annotations

import json
import logging
from collections.abc import Sequence
from typing import Any

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from pydantic import BaseModel, Field
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.routing import Match, Mount
from starlette.staticfiles import StaticFiles

from kb.document import KnowledgeBaseError
from kb.problems import Loc, cut, location, problems
from kb.store import (
    NotFound,
    PreconditionFailed,
    PreconditionRequired,
    StoreError,
    StoreUnavailable,
    VersionConflict,
)
from sim.params import ParameterError

log = logging.getLogger("expertpid.api")


class StrictJSONResponse(JSONResponse):
    """JSON as RFC 8259 defines it: a NaN or an infinity is a bug to hear about (a 500 in
    the log), never `NaN` in an answer that no JSON parser accepts."""

    def render(self, content: Any) -> bytes:
        return json.dumps(
            content, ensure_ascii=False, allow_nan=False, indent=None, separators=(",", ":")
        ).encode("utf-8")


class Problem(BaseModel):
    """Why a request was rejected."""

    detail: str = Field(description="one line for a person")
    problems: list[str] = Field(description="one 'field: reason' entry per problem")


class ApiError(Exception):
    """A rejection raised by an endpoint: status, and the problems as 'field: reason'."""

    def __init__(
        self, status: int, problems: Sequence[str], headers: dict[str, str] | None = None
    ) -> None:
        self.status = status
        self.problems = list(problems)
        self.headers = headers
        super().__init__("; ".join(self.problems))


def problem_response(
    status: int, problems: Sequence[str], headers: dict[str, str] | None = None
) -> JSONResponse:
    # Every line is cut to a few hundred characters: an answer never echoes a large input.
    problems = [cut(p) for p in problems] or ["(request): rejected"]
    if status >= 500:
        # The server is in a state it did not plan for: the client reconnects rather than
        # sending its next request on this connection (keep-alive ends here).
        headers = {**(headers or {}), "Connection": "close"}
    return StrictJSONResponse(
        {"detail": "; ".join(problems), "problems": problems}, status_code=status, headers=headers
    )


_SOURCES = {"query": "query parameter", "header": "header", "path": "path parameter"}


def _request_where(loc: Loc) -> str:
    """Where a FastAPI request error is: `rules[0].name` in the body, `e_l (query
    parameter)`; `(body)` for the body as a whole."""
    source, rest = (loc[0], loc[1:]) if loc else ("body", ())
    if source == "body":
        return location(rest) if rest else "(body)"
    return f"{location(rest)} ({_SOURCES.get(str(source), str(source))})"


_WHOLE_BODY = {
    "missing": "a JSON document is required",
    "model_attributes_type": "must be a JSON object (Content-Type: application/json)",
    "dict_type": "must be a JSON object (Content-Type: application/json)",
    "model_type": "must be a JSON object (Content-Type: application/json)",
}


def describe_request_errors(errors: Sequence[Any]) -> tuple[int, list[str]]:
    """FastAPI's validation errors as 'field: reason' lines (kb.problems.problems), and the
    status they deserve (400 for a body that is not JSON at all, 422 otherwise). Never
    includes the input."""
    for err in errors:
        if err.get("type") == "json_invalid":
            loc = tuple(err.get("loc", ()))
            reason = cut(str(err.get("ctx", {}).get("error", "JSON decode error")))
            at = f" at character {loc[1]}" if len(loc) > 1 and isinstance(loc[1], int) else ""
            return 400, [f"(body): not valid JSON{at} ({reason})"]
    plain = []
    for err in errors:
        loc = tuple(err.get("loc", ()))
        kind = err.get("type", "")
        if loc[:1] in ((), ("body",)) and len(loc) <= 1 and kind in _WHOLE_BODY:
            err = {"loc": ("body",), "msg": _WHOLE_BODY[kind], "type": "whole_body"}
        plain.append(err)
    return 422, problems(plain, where=_request_where)


_STORE_STATUS: list[tuple[type[StoreError], int]] = [
    (NotFound, 404),
    (PreconditionRequired, 428),
    (PreconditionFailed, 412),
    (VersionConflict, 409),
    (StoreUnavailable, 503),
]


METHODS = ("GET", "HEAD", "POST", "PUT", "PATCH", "DELETE", "OPTIONS")


def allowed_methods(request: Request) -> list[str]:
    """Every method some route serves at this path, probed through the routes' public
    `matches` (routers included into the app are matched as a whole); GET and HEAD under a
    mounted folder of static files (which answers 405 itself); HEAD wherever GET is
    (app.middleware.HeadAsGet answers it)."""
    # Inside a mount root_path names the mount too; app_root_path is the proxy's prefix.
    prefix = request.scope.get("app_root_path", request.scope.get("root_path", ""))
    path = request.scope["path"]
    if prefix and path.startswith(prefix):
        path = path[len(prefix) :]
    for route in request.app.router.routes:
        static = isinstance(route, Mount) and isinstance(route.app, StaticFiles)
        if static and path.startswith(route.path + "/"):
            return ["GET", "HEAD"]
    scope = {
        "type": "http",
        "path": request.scope["path"],
        "root_path": request.scope.get("root_path", ""),
        "headers": [],
    }
    methods = set()
    for method in METHODS:
        probe = {**scope, "method": method}
        if any(route.matches(probe)[0] is Match.FULL for route in request.app.router.routes):
            methods.add(method)
    if "GET" in methods:
        methods.add("HEAD")
    return [m for m in METHODS if m in methods]


def install_error_handlers(app: FastAPI) -> None:
    @app.exception_handler(RequestValidationError)
    async def _validation(_request: Request, exc: RequestValidationError) -> JSONResponse:
        status, lines = describe_request_errors(exc.errors())
        return problem_response(status, lines)

    @app.exception_handler(StarletteHTTPException)
    async def _http(request: Request, exc: StarletteHTTPException) -> JSONResponse:
        detail = exc.detail if isinstance(exc.detail, str) else "rejected"
        if exc.status_code == 400 and detail == "There was an error parsing the body":
            detail = "(body): cannot be parsed as JSON (too deeply nested, or not UTF-8)"
        elif ":" not in detail:
            detail = f"(request): {detail}"
        headers = dict(exc.headers or {})
        if exc.status_code == 405:
            headers["Allow"] = ", ".join(allowed_methods(request))
        return problem_response(exc.status_code, [detail], headers)

    @app.exception_handler(ApiError)
    async def _api(_request: Request, exc: ApiError) -> JSONResponse:
        return problem_response(exc.status, exc.problems, exc.headers)

    @app.exception_handler(KnowledgeBaseError)
    async def _kb(_request: Request, exc: KnowledgeBaseError) -> JSONResponse:
        return problem_response(422, exc.problems)

    @app.exception_handler(ParameterError)
    async def _parameter(_request: Request, exc: ParameterError) -> JSONResponse:
        # The engine refused a run option: its field is the option's name (sim.params).
        return problem_response(422, [cut(str(exc))])

    @app.exception_handler(Exception)
    async def _unexpected(_request: Request, exc: Exception) -> JSONResponse:
        # A bug (uvicorn logs the traceback): a 500 that says so, closing the connection.
        return problem_response(500, ["(server): an unexpected error, logged on the server"])

    @app.exception_handler(StoreError)
    async def _store(_request: Request, exc: StoreError) -> JSONResponse:
        status = next((s for cls, s in _STORE_STATUS if isinstance(exc, cls)), 400)
        headers = {"Retry-After": "1"} if status == 503 else None
        return problem_response(status, [str(exc)], headers)


# Declared on every route, so the OpenAPI schema lists each status a client can meet.
COMMON_RESPONSES: dict[int | str, dict[str, Any]] = {
    400: {"model": Problem, "description": "Malformed request (e.g. a body that is not JSON)"},
    422: {"model": Problem, "description": "A field is invalid: the problems name it and why"},
    429: {
        "model": Problem,
        "description": "Beyond this client's pace of requests, or one of "
        "its quotas or rates (Retry-After)",
    },
    503: {"model": Problem, "description": "The database did not answer"},
}
NOT_FOUND: dict[int | str, dict[str, Any]] = {
    404: {"model": Problem, "description": "No such knowledge base or version"},
}
BODY_RESPONSES: dict[int | str, dict[str, Any]] = {
    413: {"model": Problem, "description": "The body is larger than the limit"},
}
PRECONDITION_RESPONSES: dict[int | str, dict[str, Any]] = {
    412: {"model": Problem, "description": "If-Match is stale: the resource changed since"},
    428: {"model": Problem, "description": "If-Match is required for this write"},
}
