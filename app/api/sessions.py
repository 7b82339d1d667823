"""/api/sessions: live sessions, one real-time simulation each (app/live). Create, read,
start, pause, reset, change settings, apply a knowledge base, hold the UAV, upload a
scenario, download the run log (CSV, MCAP), delete; telemetry over a websocket."""

from __future__ import annotations

import time
from typing import Annotated, Any

from anyio import to_thread
from fastapi import APIRouter, Body, Depends, Query, Request, Response, WebSocket
from pydantic import BaseModel, ConfigDict, Field

from app.access import INSTRUCTOR_RESPONSES, InstructorOnly
from app.api.deps import (
    Id,
    VersionNumber,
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
from app.live.runlog import write_csv, write_mcap
from app.live.sessions import (
    MAX_RTF,
    MIN_RTF,
    BadSetting,
    Session,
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
from sim import layout as L
from sim.params import MAX_COORD_M
from sim.target import ScenarioError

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
    kb: dict[str, Any] = Field(description="kb_id and version, or the sha256 of a draft")
    uav_held: list[float] | None = Field(description="where the UAV is held by hand [m]")
    metrics: dict[str, Any] = Field(description="running metrics since the last reset")
    log: RunLogInfo
    viewer_url: str
    telemetry_url: str
    project_version: str


class LiveStats(BaseModel):
    period_s: float
    sessions: int
    running: int
    ticks: int
    late: int
    missed: int
    errors: int
    window_ticks: int
    lateness_ms: dict[str, float]
    duration_ms: dict[str, float]
    telemetry: dict[str, int]
    session_errors: int


def get_manager(request: Request) -> SessionManager:
    manager: SessionManager = request.app.state.live
    return manager


Manager = Annotated[SessionManager, Depends(get_manager)]


def _read(m: SessionManager, s: Session) -> SessionRead:
    with m.lock:
        rows = len(s.log)
        first = s.log.rows()[:1] if rows else None
        return SessionRead(
            id=s.id,
            state=s.state,
            error=s.error,
            t=m.pool.time_s(s.slot),
            settings=m.settings_of(s),
            kb=s.kb.provenance(),
            uav_held=list(s.held) if s.held is not None else None,
            metrics=m.metrics_of(s),
            log=RunLogInfo(
                rows=rows,
                from_s=float(first[0, L.R_T]) if first is not None else None,
                to_s=float(s.last_row[L.R_T]) if s.last_row is not None else None,
                truncated=s.log.truncated(),
                keeps_minutes=m.log_minutes,
            ),
            viewer_url=f"/viser/{s.id}/",
            telemetry_url=f"/api/sessions/{s.id}/telemetry",
            project_version=PROJECT_VERSION,
        )


def _missing(session_id: str) -> ApiError:
    return ApiError(404, [f"session_id (path parameter): no session {session_id!r}"])


def _session(m: SessionManager, session_id: str) -> Session:
    try:
        return m.get(session_id)
    except UnknownSession:
        raise _missing(session_id) from None


def _options(data: dict[str, Any]) -> tuple[RunOptions, float, str | None, int | None]:
    body = validated(SessionCreate, data)
    opts = RunOptions.model_validate(body.model_dump(include=set(RunOptions.model_fields)))
    return opts, body.real_time_factor, body.kb_id, body.kb_version


def _bad(exc: BadSetting) -> ApiError:
    return ApiError(exc.status, exc.problems)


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
        }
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
    data = json_object(await request.body(), optional=True)
    data.setdefault("dt_s", m.dt_s)  # the server's control period unless one is asked for
    opts, rtf, kb_id, kb_version = _options(data)
    store = request.app.state.store
    kb = await to_thread.run_sync(lambda: stored_kb(store, kb_id, kb_version))
    try:
        s = m.create(opts, rtf, kb)
    except BadSetting as exc:
        raise _bad(exc) from None
    except SessionLimit as exc:
        raise ApiError(
            429,
            [f"(request): {m.max_sessions} live sessions are running; try again later"],
            {"Retry-After": str(exc.retry_after_s)},
        ) from None
    claim.hold(s.id)
    response.headers["Location"] = f"{request.scope.get('root_path', '')}/api/sessions/{s.id}"
    return _read(m, s)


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
    wall, now = time.time(), m.clock()
    with m.lock:
        items = [
            SessionSummary(
                id=s.id, state=s.state, t=m.pool.time_s(s.slot), scenario=s.options.scenario,
                controller=s.options.controller, kb=s.kb.provenance(), metrics=m.metrics_of(s),
                watchers=s.watchers, created_at=s.created_at,
                last_activity=wall - (now - s.last_seen), idle_s=max(0.0, now - s.last_seen),
                exercises=book.of(s.id) if book is not None else {},
            )
            for s in m.sessions.values()
        ]  # fmt: skip
    peers = await peer_items(request, response, "/api/sessions")
    items += [SessionSummary.model_validate(item) for item in peers]
    return SessionList(items=items)


@router.get("/{session_id}", summary="Settings, state and running metrics", responses=NOT_FOUND)
async def get_session(session_id: str, m: Manager) -> SessionRead:
    return _read(m, _session(m, session_id))


@router.patch(
    "/{session_id}",
    summary="Change settings between two steps",
    responses=NOT_FOUND,
    openapi_extra={"requestBody": _body_schema(SessionCreate, patch=True)},
)
async def patch_session(
    session_id: str,
    m: Manager,
    request: Request,
) -> SessionRead:
    """Any fields of POST's body; the others stay. null sets an optional field back to its
    default. The robot's state carries on; a new start pose applies at the next reset."""
    s = _session(m, session_id)
    sent = json_object(await request.body())
    with m.lock:
        current = m.settings_of(s)
    merged = {k: v for k, v in {**current, **sent}.items() if v is not None}
    opts, rtf, kb_id, kb_version = _options(merged)
    kb = None
    if "kb_id" in sent or "kb_version" in sent:
        store = request.app.state.store
        kb = await to_thread.run_sync(lambda: stored_kb(store, kb_id, kb_version))
    try:
        s = m.update(session_id, opts=opts, real_time_factor=rtf, kb=kb)
    except UnknownSession:
        raise _missing(session_id) from None
    except BadSetting as exc:
        raise _bad(exc) from None
    return _read(m, s)


@router.delete("/{session_id}", status_code=204, summary="End a session", responses=NOT_FOUND)
async def delete_session(session_id: str, m: Manager) -> Response:
    try:
        m.delete(session_id)
    except UnknownSession:
        raise _missing(session_id) from None
    return Response(status_code=204)


def _action(name: str) -> Any:
    async def act(session_id: str, m: Manager) -> SessionRead:
        _session(m, session_id)
        try:
            s = getattr(m, name)(session_id)
        except UnknownSession:
            raise ApiError(
                404, [f"session_id (path parameter): no session {session_id!r}"]
            ) from None
        except BadSetting as exc:
            raise _bad(exc) from None
        return _read(m, s)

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
                    # inline: no route declares it as a model, so FastAPI lists no component
                    KnowledgeBaseRef.model_json_schema(),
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
    _session(m, session_id)
    raw = await request.body()
    # Parsed once; a draft is validated (and compiled) once, off the event loop.
    data = parse_json_body(raw, empty=(422, "(body): a JSON document is required"))
    if not isinstance(data, dict):
        raise ApiError(422, ["(body): must be a JSON object"])
    if "kb_id" in data:
        ref = validated(KnowledgeBaseRef, data)
        store = request.app.state.store
        kb = await to_thread.run_sync(lambda: stored_kb(store, ref.kb_id, ref.version))
    else:
        kb = await off_the_loop(request, lambda: draft_kb(data))
    try:
        s = m.update(session_id, kb=kb)
    except UnknownSession:
        raise _missing(session_id) from None
    except BadSetting as exc:
        raise ApiError(
            422, [f"(body): with the session's settings, {p}" for p in exc.problems]
        ) from None
    return _read(m, s)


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
    PoseStamped or Odometry) is the flight, as `--scenario FILE.mcap --topic T` reads it."""
    _session(m, session_id)
    raw = await request.body()
    try:
        target = await to_thread.run_sync(
            lambda: parse_flight(raw, name, topic, MAX_UPLOAD_INFLATED_BYTES)
        )
    except ScenarioError as exc:
        raise ApiError(422, [str(exc)]) from None
    try:
        s = m.set_scenario_csv(session_id, target)
    except UnknownSession:
        raise _missing(session_id) from None
    except BadSetting as exc:
        raise _bad(exc) from None
    return _read(m, s)


@router.put("/{session_id}/uav", summary="Hold the UAV by hand at a point", responses=NOT_FOUND)
async def hold_uav(session_id: str, m: Manager, at: Annotated[UavPosition, Body()]) -> SessionRead:
    """From the next step the UAV is at (x, y) [m] and stays there; send again to move it
    (a drag). DELETE lets it go back to its scenario."""
    _session(m, session_id)
    try:
        s = m.hold_uav(session_id, at.x, at.y)
    except UnknownSession:
        raise _missing(session_id) from None
    return _read(m, s)


@router.delete("/{session_id}/uav", summary="Let go of the UAV", responses=NOT_FOUND)
async def release_uav(session_id: str, m: Manager) -> SessionRead:
    _session(m, session_id)
    try:
        s = m.release_uav(session_id)
    except UnknownSession:
        raise _missing(session_id) from None
    return _read(m, s)


def _provenance(m: SessionManager, s: Session) -> dict[str, dict[str, str]]:
    settings = m.settings_of(s)
    kb = s.kb.provenance()
    return {
        "provenance": {
            "project_version": PROJECT_VERSION,
            "session": s.id,
            "kb_id": str(kb["kb_id"]),
            "kb_version": str(kb["version"]),
            "kb_sha256": str(kb["sha256"]),
            "kb_name": str(kb["name"]),
            "seed": str(s.options.seed),
            "scenario": s.options.scenario,
            "control_period_s": repr(m.dt_s),
        },
        "settings": {k: repr(v) if not isinstance(v, str) else v for k, v in settings.items()},
        "log": {
            "keeps_minutes": repr(m.log_minutes),
            "truncated": str(s.log.truncated()).lower(),
            "rows": str(len(s.log)),
        },
    }


def _log_headers(m: SessionManager, s: Session, rows: Any, ext: str) -> dict[str, str]:
    return {
        "Content-Disposition": f'attachment; filename="session-{s.id}.{ext}"',
        "X-Log-Keeps-Minutes": f"{m.log_minutes:g}",
        "X-Log-Truncated": str(s.log.truncated()).lower(),
        "X-Log-From-S": f"{rows[0, L.R_T]:.10g}" if len(rows) else "",
    }


@router.get(
    "/{session_id}/log.csv",
    summary="The run log since the last reset, in the CLI's trace columns",
    responses={**NOT_FOUND, 200: {"content": {"text/csv": {}}}},
    response_class=Response,
)
async def log_csv(session_id: str, m: Manager) -> Response:
    s = _session(m, session_id)
    with m.lock:
        rows, names = s.log.rows(), list(s.log.names)
    text = await to_thread.run_sync(lambda: write_csv(rows, names))
    return Response(text, media_type="text/csv", headers=_log_headers(m, s, rows, "csv"))


@router.get(
    "/{session_id}/log.mcap",
    summary="The run log as an MCAP file (JSON channels, provenance in its metadata)",
    responses={**NOT_FOUND, 200: {"content": {"application/octet-stream": {}}}},
    response_class=Response,
)
async def log_mcap(
    session_id: str,
    m: Manager,
    profile: Annotated[
        str,
        Query(
            pattern="^(json|ros2)$",
            description="json: JSON channels with JSON schemas; ros2: a ROS 2 bag "
            "(PoseStamped, Twist, DiagnosticArray, CDR with their .msg schemas)",
        ),
    ] = "json",
) -> Response:
    s = _session(m, session_id)
    with m.lock:
        rows, names = s.log.rows(), list(s.log.names)
        meta = _provenance(m, s)
    if profile == "ros2":
        from app.ros2.bags import write_runlog

        vehicle = s.options.to_run_spec().vehicle
        data = await to_thread.run_sync(lambda: write_runlog(rows, names, meta, vehicle))
        headers = _log_headers(m, s, rows, "mcap")
        return Response(data, media_type="application/octet-stream", headers=headers)
    data = await to_thread.run_sync(lambda: write_mcap(rows, names, meta))
    return Response(
        data, media_type="application/octet-stream", headers=_log_headers(m, s, rows, "mcap")
    )


@router.websocket("/{session_id}/telemetry")
async def telemetry(ws: WebSocket, session_id: str) -> None:
    """JSON text frames at the telemetry rate, and events, until the client leaves."""
    m: SessionManager = ws.app.state.live
    hub: TelemetryHub = ws.app.state.hub
    settings = ws.app.state.settings
    try:
        m.get(session_id)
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
    await ws.accept()
    await hub.serve(ws, session_id, [frame_text(first)])


@stats_router.get("/stats", summary="The live loop's timing and the telemetry's figures")
async def live_stats(
    request: Request,
    window_s: Annotated[float | None, Query(gt=0, le=3600, description="last seconds")] = None,
) -> LiveStats:
    m: SessionManager = request.app.state.live
    st = request.app.state.loop.stats(window_s)
    with m.lock:
        sessions = len(m.sessions)
        running = sum(1 for s in m.sessions.values() if s.state == "running")
    return LiveStats(
        period_s=st.period_s, sessions=sessions, running=running, ticks=st.ticks,
        late=st.late, missed=st.missed, errors=st.errors, window_ticks=st.window_ticks,
        lateness_ms=st.lateness_ms, duration_ms=st.duration_ms,
        telemetry=request.app.state.hub.stats(), session_errors=m.session_errors,
    )  # fmt: skip
