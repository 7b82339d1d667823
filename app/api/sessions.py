"""/api/sessions: live sessions, one real-time simulation each (app/live). Create, read,
start, pause, reset, change settings, apply a knowledge base, hold the UAV, upload a
scenario, download the run log (CSV, MCAP), delete; telemetry over a websocket.

Every body is parsed and validated in a worker thread (`off_the_loop`), every case built
there too; the change then reaches the live loop as one command, and the answer waits for
the tick that applied it (`applied`), reading the snapshot that tick published.
"""

from __future__ import annotations

import asyncio
import time
from collections.abc import Callable
from concurrent.futures import Future
from dataclasses import replace
from typing import Annotated, Any, TypeVar

import numpy as np
from fastapi import APIRouter, Depends, Query, Request, Response, WebSocket
from fastapi.responses import StreamingResponse
from pydantic import BaseModel, ConfigDict, Field

from app.access import INSTRUCTOR_RESPONSES, InstructorOnly
from app.api.deps import (
    Id,
    VersionNumber,
    body_schema,
    draft_kb,
    json_object,
    off_the_loop,
    parse_json_body,
    stored_kb,
    validated,
)
from app.clients import Claim, session_quota
from app.errors import BODY_RESPONSES, COMMON_RESPONSES, ApiError, Problem, problem_response
from app.flights import MAX_UPLOAD_INFLATED_BYTES, parse_flight
from app.live import runlog
from app.live.cases import LiveSettings
from app.live.downloads import Busy, Downloads
from app.live.runlog import LogMovedOn, LogView
from app.live.sessions import (
    MAX_RTF,
    MIN_RTF,
    BadSetting,
    QueueFull,
    SessionInfo,
    SessionLimit,
    SessionManager,
    UnknownSession,
    frame_text,
)
from app.live.telemetry import TelemetryHub
from app.options import RunOptions
from app.ratelimit import SESSION_RATE
from app.replicas import peer_items
from app.version import PROJECT_VERSION
from kb.compiled import KnowledgeBase
from sim.params import MAX_COORD_M
from sim.target import ScenarioError

APPLY_TIMEOUT_S = 10.0
"""How long a request waits for the live loop to apply its change (503 beyond)."""
T = TypeVar("T")

router = APIRouter(prefix="/api/sessions", tags=["live sessions"], responses=COMMON_RESPONSES)
stats_router = APIRouter(prefix="/api/live", tags=["live sessions"], responses=COMMON_RESPONSES)

NOT_FOUND: dict[int | str, dict[str, Any]] = {
    404: {"model": Problem, "description": "No such session (it may have expired)"},
}
RealTimeFactor = Annotated[float, Field(strict=True, allow_inf_nan=False, ge=MIN_RTF, le=MAX_RTF)]


class SessionCreate(RunOptions):
    """A new session's settings: the run options of `expertpid run` (same names, same
    defaults), the knowledge base to run (default: the stored default, newest version) and
    the real-time factor."""

    kb_id: Id | None = Field(None, description="a stored knowledge base")
    kb_version: VersionNumber | None = Field(None, description="its version (default: the newest)")
    real_time_factor: RealTimeFactor = Field(1.0, description="simulated s per wall s")


class KnowledgeBaseRef(BaseModel):
    model_config = ConfigDict(extra="forbid")

    kb_id: Id
    version: VersionNumber | None = Field(None, description="default: the newest")


class UavPosition(BaseModel):
    model_config = ConfigDict(extra="forbid")

    x: float = Field(strict=True, allow_inf_nan=False, ge=-MAX_COORD_M, le=MAX_COORD_M,
                     description="[m]")  # fmt: skip
    y: float = Field(strict=True, allow_inf_nan=False, ge=-MAX_COORD_M, le=MAX_COORD_M,
                     description="[m]")  # fmt: skip


class RunLogInfo(BaseModel):
    rows: int = Field(description="control periods in the log")
    from_s: float | None = Field(description="simulation time of the first row kept")
    to_s: float | None
    truncated: bool = Field(description="older rows were dropped (the log keeps keeps_minutes)")
    keeps_minutes: float = Field(description="the log keeps the last this many simulated minutes")


class SessionRead(BaseModel):
    id: str
    state: str = Field(description="running, paused or error")
    error: str | None
    t: float = Field(description="the session's simulation time [s]")
    settings: dict[str, Any] = Field(description="every setting in force (SessionCreate)")
    settings_version: int = Field(
        description='counts the changes of settings; a telemetry "settings" event carries '
        "the one it shows, so a client can tell an event older than an answer it has"
    )
    kb: dict[str, Any] = Field(description="kb_id and version, or the sha256 of a draft")
    uav_held: list[float] | None = Field(description="where the UAV is held by hand [m]")
    metrics: dict[str, Any] = Field(description="running metrics since the last reset")
    log: RunLogInfo
    viewer_url: str
    watch_url: str = Field(description="the 3D view, read-only (the instructor's watch)")
    telemetry_url: str
    project_version: str


class Window(BaseModel):
    """Counts over the last window_s seconds, beside the totals since the start."""

    seconds: float
    ticks: int
    late: int
    missed: int
    errors: int
    telemetry: dict[str, int]


class LiveStats(BaseModel):
    """Now, over the window, and since the server started: each name says which."""

    period_s: float = Field(description="the control period [s]")
    sessions: int = Field(description="live sessions now")
    running: int = Field(description="of them running now")
    window_s: float | None = Field(description="the window asked for (null: every kept tick)")
    window_ticks: int = Field(description="ticks in the window")
    window_late: int = Field(description="of them started more than a quarter period late")
    window_missed: int = Field(description="deadlines skipped in the window")
    lateness_ms: dict[str, float] = Field(description="over the window: p50, p99, max")
    duration_ms: dict[str, float] = Field(description="over the window: p50, p99, max")
    ticks: int = Field(description="since the server started")
    late: int = Field(description="late ticks since the server started")
    missed: int = Field(description="deadlines skipped since the server started")
    errors: int = Field(description="ticks that raised, since the server started")
    telemetry: dict[str, int] = Field(
        description="clients: connected now; messages_sent, frames_dropped, clients_dropped: "
        "since the server started"
    )
    window: Window | None = Field(description="the counts over the window (with window_s)")
    session_errors: int = Field(description="sessions stopped by an error, since the start")
    commands: dict[str, int] = Field(description="applied, failed, waiting, refused (totals)")
    publisher: dict[str, int] = Field(
        description="frames built, events dropped; the open 3D views' frames offered, drawn "
        "and dropped (replaced before they were drawn)"
    )
    downloads: dict[str, int] = Field(description="run-log downloads: active, served, refused")
    pacing: dict[str, int] = Field(
        description="HTTP requests that waited for their client's pace and those refused "
        "for it (since the start), and the clients and addresses whose pace is running now "
        "(app/pacing.py)"
    )
    log_writer: dict[str, int] = Field(
        description="the run logs' full chunks handed to the log writer's thread and not yet "
        "on disk (waiting; held in memory meanwhile), and those the disk refused (failed, "
        "since the start; kept in memory)"
    )
    tick_priority: str = Field(
        description="what the tick's thread got of EXPERTPID_TICK_PRIORITY (e.g. SCHED_FIFO "
        "10, nice -10, or normal and why)"
    )
    gc: dict[str, list[float]] = Field(
        description="the interpreter's garbage collections since the start, per generation "
        "(0, 1, 2): collections, total_ms, max_ms (each holds every thread, the tick's too); "
        "frozen: the objects of the server's start that collections do not walk"
    )


def get_manager(request: Request) -> SessionManager:
    manager: SessionManager = request.app.state.live
    return manager


Manager = Annotated[SessionManager, Depends(get_manager)]


# --- between the routes and the live loop -------------------------------------------------


def _missing(session_id: str) -> ApiError:
    return ApiError(404, [f"session_id (path parameter): no session {session_id!r}"])


def _refusal(session_id: str, exc: Exception) -> ApiError:
    """The answer for what the live side refused."""
    if isinstance(exc, UnknownSession):
        return _missing(session_id)
    if isinstance(exc, BadSetting):
        return ApiError(exc.status, exc.problems)
    if isinstance(exc, QueueFull):
        return ApiError(503, [f"(request): {exc}; try again"], {"Retry-After": "1"})
    if isinstance(exc, SessionLimit):
        return ApiError(
            429, [f"(request): {exc}; try again later"], {"Retry-After": str(exc.retry_after_s)}
        )
    raise exc


async def prepared(request: Request, session_id: str, work: Callable[[], T]) -> T:
    """work() (parsing, building a case, queueing its command) in a worker thread."""
    try:
        return await off_the_loop(request, work)
    except (UnknownSession, BadSetting, QueueFull, SessionLimit) as exc:
        raise _refusal(session_id, exc) from None


async def applied(session_id: str, future: Future[Any]) -> None:
    """Wait for the tick that applies a command (it resolves the future once the snapshot
    showing the change is published)."""
    try:
        await asyncio.wait_for(asyncio.wrap_future(future), APPLY_TIMEOUT_S)
    except TimeoutError:
        raise ApiError(
            503,
            [f"(request): the live loop did not apply it within {APPLY_TIMEOUT_S:g} s"],
            {"Retry-After": "1"},
        ) from None
    except (UnknownSession, BadSetting) as exc:
        raise _refusal(session_id, exc) from None


def _info(m: SessionManager, session_id: str) -> SessionInfo:
    try:
        return m.read(session_id)
    except UnknownSession:
        raise _missing(session_id) from None


def _read(m: SessionManager, session_id: str) -> SessionRead:
    rec, v = _info(m, session_id)
    s, settings_version = m.registry.settings_of(rec)
    return SessionRead(
        id=v.id,
        state=v.state,
        error=v.error,
        t=v.t,
        settings=s.to_dict(),
        settings_version=settings_version,
        kb=s.kb.provenance(),
        uav_held=list(s.held) if s.held is not None else None,
        metrics=m.metrics([v])[0],
        log=RunLogInfo(
            rows=len(v.log),
            from_s=v.log.first_t(),
            to_s=v.log.last_t(),
            truncated=v.log.truncated(),
            keeps_minutes=m.log_minutes,
        ),
        viewer_url=f"/viser/{v.id}/",
        watch_url=f"/viser/{v.id}/watch/",
        telemetry_url=f"/api/sessions/{v.id}/telemetry",
        project_version=PROJECT_VERSION,
    )


async def _answer(m: SessionManager, session_id: str, future: Future[Any]) -> SessionRead:
    await applied(session_id, future)
    return _read(m, session_id)


def _options(data: dict[str, Any]) -> tuple[RunOptions, float, str | None, int | None]:
    body = validated(SessionCreate, data)
    opts = RunOptions.model_validate(body.model_dump(include=set(RunOptions.model_fields)))
    return opts, body.real_time_factor, body.kb_id, body.kb_version


# --- routes -------------------------------------------------------------------------------


def _body_schema(model: type[BaseModel], patch: bool = False) -> dict[str, Any]:
    schema = model.model_json_schema(ref_template="#/components/schemas/{model}")
    if patch:
        schema = {
            "type": "object",
            "additionalProperties": False,
            "properties": {
                k: {"anyOf": [{k2: v2 for k2, v2 in v.items() if k2 != "default"},
                              {"type": "null"}]}
                for k, v in schema["properties"].items()
            },
        }  # fmt: skip
    return {"required": not patch, "content": {"application/json": {"schema": schema}}}


@router.post(
    "",
    status_code=201,
    summary="Start a live session (paused at t = 0)",
    dependencies=[SESSION_RATE],
    responses={
        429: {
            "model": Problem,
            "description": "Too many sessions: on the server, held by this client or its "
            "address, or created from this address (Retry-After)",
        },
        503: {"model": Problem, "description": "The live loop is busy (Retry-After)"},
    },
    openapi_extra={"requestBody": {**_body_schema(SessionCreate), "required": False}},
)
async def create_session(
    m: Manager,
    request: Request,
    response: Response,
    claim: Annotated[Claim, Depends(session_quota)],
) -> SessionRead:
    """Fields are `expertpid run`'s options, all optional with the CLI's defaults, plus
    kb_id / kb_version and real_time_factor (no body: all defaults). The answer names the
    viewer URL."""
    raw = await request.body()
    store = request.app.state.store

    def work() -> tuple[str, Future[Any]]:
        data = json_object(raw, optional=True)
        data.setdefault("dt_s", m.dt_s)  # the server's control period unless one is asked for
        opts, rtf, kb_id, kb_version = _options(data)
        kb = stored_kb(store, kb_id, kb_version)
        rec, future = m.create(opts, rtf, kb)
        return rec.id, future

    sid, future = await prepared(request, "", work)
    claim.hold(sid)
    response.headers["Location"] = f"{request.scope.get('root_path', '')}/api/sessions/{sid}"
    return await _answer(m, sid, future)


class SessionSummary(BaseModel):
    id: str
    state: str
    t: float = Field(description="simulation time [s]")
    scenario: str
    controller: str
    kb: dict[str, Any] = Field(description="kb_id and version, or the sha256 of a draft")
    metrics: dict[str, Any] = Field(description="running metrics since the last reset")
    watchers: int = Field(description="telemetry websockets open on it")
    created_at: float = Field(description="wall clock, Unix seconds")
    last_activity: float = Field(description="wall clock of its last request, Unix seconds")
    idle_s: float = Field(description="seconds since then (watched sessions are never idle)")
    exercises: dict[str, Any] = Field(description="exercise id -> the goals met at its last check")
    watch_url: str = Field(description="its 3D view, read-only")


class SessionList(BaseModel):
    items: list[SessionSummary]


@router.get(
    "",
    summary="Every live session (the instructor's list)",
    dependencies=[InstructorOnly],
    responses=INSTRUCTOR_RESPONSES,
)
async def list_sessions(m: Manager, request: Request, response: Response) -> SessionList:
    """With an instructor token configured, it is needed here (students see their own
    sessions only, by id); without one the app is open and so is this list. With several
    replicas, those of every replica (app.replicas)."""
    book = getattr(request.app.state, "exercise_results", None)
    wall, now = time.time(), m.registry.clock()
    snap = m.snapshot()
    pairs = [(rec, snap.sessions[sid]) for sid, rec in list(m.sessions.items())
             if sid in snap.sessions]  # fmt: skip
    metrics = m.metrics([v for _, v in pairs])
    items = [
        SessionSummary(
            id=v.id, state=v.state, t=v.t, scenario=rec.settings.options.scenario,
            controller=rec.settings.options.controller, kb=rec.settings.kb.provenance(),
            metrics=mx, watchers=rec.watchers, created_at=rec.created_at,
            last_activity=wall - (now - rec.last_seen), idle_s=max(0.0, now - rec.last_seen),
            exercises=book.of(v.id) if book is not None else {},
            watch_url=f"/viser/{v.id}/watch/",
        )
        for (rec, v), mx in zip(pairs, metrics, strict=True)
    ]  # fmt: skip
    peers = await peer_items(request, response, "/api/sessions")
    items += [SessionSummary.model_validate(item) for item in peers]
    return SessionList(items=items)


@router.get("/{session_id}", summary="Settings, state and running metrics", responses=NOT_FOUND)
async def get_session(session_id: str, m: Manager) -> SessionRead:
    return _read(m, session_id)


@router.patch(
    "/{session_id}",
    summary="Change settings between two steps",
    responses=NOT_FOUND,
    openapi_extra={"requestBody": _body_schema(SessionCreate, patch=True)},
)
async def patch_session(session_id: str, m: Manager, request: Request) -> SessionRead:
    """Any fields of POST's body; the others stay. null sets an optional field back to its
    default. The robot's state carries on; a new start pose applies at the next reset."""
    _info(m, session_id)
    raw = await request.body()
    store = request.app.state.store

    def work() -> Future[Any]:
        sent = json_object(raw)
        kbs: dict[tuple[str | None, int | None], KnowledgeBase] = {}

        def make(s: LiveSettings) -> LiveSettings:
            merged = {k: v for k, v in {**s.to_dict(), **sent}.items() if v is not None}
            opts, rtf, kb_id, kb_version = _options(merged)
            kb = s.kb
            if "kb_id" in sent or "kb_version" in sent:
                if (kb_id, kb_version) not in kbs:  # looked up once, if prepared again
                    kbs[kb_id, kb_version] = stored_kb(store, kb_id, kb_version)
                kb = kbs[kb_id, kb_version]
            return replace(s, options=opts, real_time_factor=rtf, kb=kb)

        return m.change(session_id, make)

    return await _answer(m, session_id, await prepared(request, session_id, work))


@router.delete("/{session_id}", status_code=204, summary="End a session", responses=NOT_FOUND)
async def delete_session(session_id: str, m: Manager) -> Response:
    try:
        future = m.delete(session_id)
    except (UnknownSession, QueueFull) as exc:
        raise _refusal(session_id, exc) from None
    await applied(session_id, future)
    return Response(status_code=204)


def _action(name: str) -> Any:
    async def act(session_id: str, m: Manager, request: Request) -> SessionRead:
        _info(m, session_id)
        if name == "reset":  # may build the case of a UAV let go: in a worker thread
            future = await prepared(request, session_id, lambda: m.reset(session_id))
        else:
            try:
                future = getattr(m, name)(session_id)
            except (UnknownSession, QueueFull) as exc:
                raise _refusal(session_id, exc) from None
        return await _answer(m, session_id, future)

    act.__name__ = f"{name}_session"
    return act


for _name, _summary in (
    ("start", "Run (in real time, times the real-time factor)"),
    ("pause", "Pause"),
    ("reset", "Back to t = 0 at the start pose; the run log restarts"),
):
    router.add_api_route(
        f"/{{session_id}}/{_name}", _action(_name), methods=["POST"], summary=_summary,
        responses={**NOT_FOUND, 409: {"model": Problem, "description": "Not in this state"}},
        response_model=SessionRead,
    )  # fmt: skip


KB_BODY: dict[str, Any] = {
    "required": True,
    "content": {
        "application/json": {
            "schema": {
                "oneOf": [
                    body_schema(KnowledgeBaseRef),
                    {"$ref": "#/components/schemas/KnowledgeBaseDocument"},
                ]
            }
        }
    },
}


@router.put(
    "/{session_id}/kb",
    summary="Apply a knowledge base between two steps",
    responses={**NOT_FOUND, **BODY_RESPONSES},
    openapi_extra={"requestBody": KB_BODY},
)
async def put_session_kb(session_id: str, m: Manager, request: Request) -> SessionRead:
    """The body is a knowledge-base document (a draft, validated as the library validates
    it) or `{"kb_id": ..., "version": ...}` for a stored one (version: default newest)."""
    _info(m, session_id)
    raw = await request.body()
    store = request.app.state.store

    def work() -> Future[Any]:
        data = parse_json_body(raw, empty=(422, "(body): a JSON document is required"))
        if not isinstance(data, dict):
            raise ApiError(422, ["(body): must be a JSON object"])
        if "kb_id" in data:
            ref = validated(KnowledgeBaseRef, data)
            kb = stored_kb(store, ref.kb_id, ref.version)
        else:
            kb = draft_kb(data)  # parsed once, validated (and compiled) once
        try:
            return m.change(session_id, lambda s: replace(s, kb=kb))
        except BadSetting as exc:
            raise ApiError(
                422, [f"(body): with the session's settings, {p}" for p in exc.problems]
            ) from None

    return await _answer(m, session_id, await prepared(request, session_id, work))


@router.put(
    "/{session_id}/scenario",
    summary="Upload a recorded UAV trajectory (CSV, or a ROS 2 bag in MCAP) as the scenario",
    responses={**NOT_FOUND, **BODY_RESPONSES},
    openapi_extra={
        "requestBody": {
            "required": True,
            "content": {
                "text/csv": {"schema": {"type": "string"}, "example": "t,x,y\n0,1,0\n"},
                "application/octet-stream": {"schema": {"type": "string", "format": "binary"}},
            },
        }
    },
)
async def put_session_scenario(
    session_id: str,
    m: Manager,
    request: Request,
    name: Annotated[
        str,
        Query(pattern=r"^[A-Za-z0-9_.-]{1,64}\.(csv|mcap)$", description="the file's name"),
    ] = "upload.csv",
    topic: Annotated[
        str | None,
        Query(pattern=r"^/?[A-Za-z0-9_/~]{1,256}$", description="a bag's flight topic"),
    ] = None,
) -> SessionRead:
    """The body is the CSV as `expertpid run --scenario FILE.csv` reads it (t,x,y[,z]), or a
    ROS 2 bag (name ending .mcap) whose `topic` (default /uav/pose, or its only pose topic:
    PoseStamped or Odometry) is the flight, as `--scenario FILE.mcap --topic T` reads it.
    Capped by EXPERTPID_MAX_BODY_BYTES, parsed in a worker thread."""
    _info(m, session_id)
    raw = await request.body()

    def work() -> Future[Any]:
        try:
            target = parse_flight(raw, name, topic, MAX_UPLOAD_INFLATED_BYTES)
        except ScenarioError as exc:
            raise ApiError(422, [str(exc)]) from None
        return m.set_scenario_csv(session_id, target)

    return await _answer(m, session_id, await prepared(request, session_id, work))


@router.put(
    "/{session_id}/uav",
    summary="Hold the UAV by hand at a point",
    responses={**NOT_FOUND, **BODY_RESPONSES},
    openapi_extra={"requestBody": _body_schema(UavPosition)},
)
async def hold_uav(session_id: str, m: Manager, request: Request) -> SessionRead:
    """From the next step the UAV is at (x, y) [m] and stays there; send again to move it
    (a drag). DELETE lets it go back to its scenario."""
    _info(m, session_id)
    raw = await request.body()

    def work() -> Future[Any]:
        at = validated(UavPosition, json_object(raw))
        return m.hold_uav(session_id, at.x, at.y)

    return await _answer(m, session_id, await prepared(request, session_id, work))


@router.delete("/{session_id}/uav", summary="Let go of the UAV", responses=NOT_FOUND)
async def release_uav(session_id: str, m: Manager, request: Request) -> SessionRead:
    _info(m, session_id)
    future = await prepared(request, session_id, lambda: m.release_uav(session_id))
    return await _answer(m, session_id, future)


def _provenance(m: SessionManager, info: SessionInfo) -> dict[str, dict[str, str]]:
    rec, v = info
    settings = rec.settings.to_dict()
    kb = rec.settings.kb.provenance()
    return {
        "provenance": {
            "project_version": PROJECT_VERSION,
            "session": v.id,
            "kb_id": str(kb["kb_id"]),
            "kb_version": str(kb["version"]),
            "kb_sha256": str(kb["sha256"]),
            "kb_name": str(kb["name"]),
            "seed": str(rec.settings.options.seed),
            "scenario": rec.settings.options.scenario,
            "control_period_s": repr(m.dt_s),
        },
        "settings": {k: repr(v) if not isinstance(v, str) else v for k, v in settings.items()},
        "log": {
            "keeps_minutes": repr(m.log_minutes),
            "truncated": str(v.log.truncated()).lower(),
            "rows": str(len(v.log)),
        },
    }


def _log_headers(m: SessionManager, info: SessionInfo, ext: str) -> dict[str, str]:
    log = info.view.log
    first = log.first_t()
    return {
        "Content-Disposition": f'attachment; filename="session-{info.view.id}.{ext}"',
        "X-Log-Keeps-Minutes": f"{m.log_minutes:g}",
        "X-Log-Truncated": str(log.truncated()).lower(),
        "X-Log-From-S": f"{first:.10g}" if first is not None else "",
        "X-Log-Rows": str(len(log)),
    }


def _downloads(request: Request) -> Downloads:
    downloads: Downloads = request.app.state.downloads
    try:
        downloads.admit()
    except Busy as exc:
        raise ApiError(503, [f"(request): {exc}; try again"], {"Retry-After": "2"}) from None
    return downloads


def _log_blocks(log: LogView, downloads: Downloads) -> list[np.ndarray]:
    """The rows of a session's newest run-log view, copied now for an admitted download (503
    in the rare case that its log file moved past them while they were read: a newer view
    has them)."""
    try:
        return list(log.blocks())
    except LogMovedOn:
        downloads.give_back()
        raise ApiError(
            503, ["(request): the run log moved on while it was read; try again"],
            {"Retry-After": "1"},
        ) from None  # fmt: skip


LOG_RESPONSES: dict[int | str, dict[str, Any]] = {
    **NOT_FOUND,
    503: {
        "model": Problem,
        "description": "Many downloads are under way, or the log moved on while it was read "
        "(Retry-After)",
    },
}


@router.get(
    "/{session_id}/log.csv",
    summary="The run log since the last reset, in the CLI's trace columns",
    responses={**LOG_RESPONSES, 200: {"content": {"text/csv": {}}}},
    response_class=Response,
)
async def log_csv(session_id: str, m: Manager, request: Request) -> Response:
    info = _info(m, session_id)
    downloads = _downloads(request)
    log = info.view.log
    return StreamingResponse(
        downloads.stream("csv", _log_blocks(log, downloads), log.names),
        media_type="text/csv",
        headers=_log_headers(m, info, "csv"),
    )


@router.get(
    "/{session_id}/log.mcap",
    summary="The run log as an MCAP file (JSON channels, provenance in its metadata)",
    responses={**LOG_RESPONSES, 200: {"content": {"application/octet-stream": {}}}},
    response_class=Response,
)
async def log_mcap(
    session_id: str,
    m: Manager,
    request: Request,
    profile: Annotated[
        str,
        Query(
            pattern="^(json|ros2)$",
            description="json: JSON channels with JSON schemas; ros2: a ROS 2 bag "
            "(PoseStamped, Twist, DiagnosticArray, CDR with their .msg schemas)",
        ),
    ] = "json",
) -> Response:
    info = _info(m, session_id)
    downloads = _downloads(request)
    log = info.view.log
    # ros2: a ROS 2 bag of the commanded Twist with the session's vehicle (app.ros2.bags)
    vehicle = info.record.settings.options.to_run_spec().vehicle if profile == "ros2" else None
    kind = "ros2" if profile == "ros2" else "mcap"
    return StreamingResponse(
        downloads.stream(
            kind, _log_blocks(log, downloads), log.names, _provenance(m, info), vehicle
        ),
        media_type="application/octet-stream",
        headers=_log_headers(m, info, "mcap"),
    )


@router.websocket("/{session_id}/telemetry")
async def telemetry(ws: WebSocket, session_id: str) -> None:
    """JSON text frames at the telemetry rate, and events, until the client leaves or the
    server ends it (see docs/live.md, "Telemetry": pings keep it alive)."""
    m: SessionManager = ws.app.state.live
    hub: TelemetryHub = ws.app.state.hub
    settings = ws.app.state.settings
    try:
        first = m.frame(session_id)
    except UnknownSession:
        await ws.send_denial_response(
            problem_response(404, [f"session_id (path parameter): no session {session_id!r}"])
        )
        return
    if hub.count(session_id) >= settings.max_clients_per_session:
        await ws.send_denial_response(
            problem_response(429, ["(request): too many clients watch this session"])
        )
        return
    with hub.accepting(session_id):
        await ws.accept()
    await hub.serve(ws, session_id, [frame_text(first)])  # counted from before its first await


@stats_router.get("/stats", summary="The live loop's timing and the telemetry's figures")
async def live_stats(
    request: Request,
    window_s: Annotated[float | None, Query(gt=0, le=3600, description="last seconds")] = None,
) -> LiveStats:
    """Counts are totals since the server started; with window_s, `window` has the same
    counts over the last window_s seconds (and the percentiles are over it)."""
    m: SessionManager = request.app.state.live
    hub: TelemetryHub = request.app.state.hub
    downloads: Downloads = request.app.state.downloads
    st = request.app.state.loop.stats(window_s)
    snap = m.snapshot()
    window = None
    if window_s is not None:
        window = Window(seconds=window_s, ticks=st.window_ticks, late=st.window_late,
                        missed=st.window_missed, errors=st.window_errors,
                        telemetry=hub.stats(window_s))  # fmt: skip
    return LiveStats(
        period_s=st.period_s, sessions=len(snap.sessions),
        running=sum(1 for v in snap.sessions.values() if v.state == "running"), ticks=st.ticks,
        late=st.late, missed=st.missed, errors=st.errors, window_ticks=st.window_ticks,
        window_s=window_s, window_late=st.window_late, window_missed=st.window_missed,
        lateness_ms=st.lateness_ms, duration_ms=st.duration_ms, telemetry=hub.stats(),
        window=window, session_errors=m.world.session_errors,
        commands={"applied": m.world.commands_applied, "failed": m.world.commands_failed,
                  "waiting": len(m.queue), "refused": m.queue.refused},
        publisher={"frames_built": m.publisher.frames_built,
                   "events_dropped": m.publisher.events_dropped,
                   "view_commands_dropped": m.view_commands_dropped, **m.view_counts()},
        downloads={"active": downloads.active, "served": downloads.served,
                   "refused": downloads.refused},
        log_writer={"waiting": runlog.WRITER.waiting(), "failed": runlog.WRITER.failed},
        pacing=request.app.state.pacing.stats(),
        tick_priority=request.app.state.loop.priority_got,
        gc=request.app.state.gc_pauses.stats(),
    )  # fmt: skip
