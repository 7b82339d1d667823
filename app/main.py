"""The web app: `create_app(settings)` builds it; its lifespan opens the knowledge-base store
(migrating the schema, seeding the default knowledge base once) and closes it."""

from __future__ import annotations

import asyncio
import math
import sys
from collections.abc import AsyncIterator, Callable
from contextlib import asynccontextmanager
from typing import Any

import numpy as np
from anyio import CapacityLimiter, to_thread
from fastapi import APIRouter, FastAPI
from pydantic import BaseModel

from app.access import announce_mode, exempt_from_shares
from app.api import compare, exercises, health, kb_check, kbs, meta, sessions, tune, whoami
from app.api.kb_check import CheckWorkers
from app.clients import ClientIdentity, ClientIds, Holdings, announce_ids
from app.csp import policy_for
from app.errors import StrictJSONResponse, install_error_handlers
from app.exercises import ResultsBook, load_exercises
from app.live.downloads import Downloads
from app.live.gcwatch import GcPauses, freeze_startup_heap, thaw_startup_heap
from app.live.loop import TickLoop
from app.live.sessions import SessionManager, UnknownSession
from app.live.telemetry import TelemetryHub
from app.memory import return_large_blocks
from app.middleware import (
    BodySizeLimit,
    HeadAsGet,
    HostCheck,
    OriginCheck,
    SecurityHeaders,
    TrustedProxies,
    default_allowed_hosts,
)
from app.pacing import RequestPacing
from app.page import install_page
from app.replicas import check_settings, make_id
from app.schemas import KnowledgeBaseWrite
from app.settings import Settings
from app.tune.jobs import ACTIVE, TuneJobs
from app.version import PROJECT_VERSION
from kb.store import KnowledgeBaseStore

DESCRIPTION = """\
The knowledge-base library of the expert-PID tracking lab. A knowledge base is the JSON
document that `expertpid run --kb` reads; every accepted write is a new version, any version
can be read and restored. Writes to an existing knowledge base need `If-Match` with the ETag
of the version they are based on: 428 without it, 412 when someone wrote in between.
Rejections are `{"detail": ..., "problems": ["field: reason", ...]}`.
"""


UPLOADS_IN_FLIGHT = 8
"""Uploads through the 3D views in flight at once at the size cap (their bytes' budget)."""


def warm_up(dt_s: float) -> None:
    """Load (or compile) the kernel before the first tick, so that tick is not late."""
    from dataclasses import replace

    import kb
    from sim.engine import Pool
    from sim.scenarios import RunSpec, build_case

    case = build_case(RunSpec(dt_s=dt_s), kb.default_document().to_table())
    pool = Pool(2, dt_s)
    pool.add(replace(case, duration_s=math.inf))
    pool.advance(np.array([1, 0]), record=True)


def scene_view_factory() -> Callable[[str, Callable[[str, dict[str, Any]], None]], Any] | None:
    """SceneView (app.live.view) when the 3D view is installed, else None."""
    try:
        from app.live.view import SceneView  # type: ignore[import-not-found,unused-ignore]
    except ImportError:
        return None
    return SceneView  # type: ignore[no-any-return,unused-ignore]


def _viewer_router(app: FastAPI, settings: Settings) -> APIRouter | None:
    """The routes of the sessions' 3D views (app.live.viewer), when viser is installed."""
    try:
        from app.live.viewer import (  # type: ignore[import-not-found,unused-ignore]
            UploadBudget,
            viewer_router,
        )
    except ImportError:
        return None

    def manager() -> SessionManager | None:
        return getattr(app.state, "live", None)

    def get_view(session_id: str) -> Any:
        m = manager()
        try:
            return m.view(session_id) if m is not None else None
        except UnknownSession:
            return None

    def start_view(session_id: str) -> Any:  # in a worker thread
        m = manager()
        try:
            return m.view_of(session_id) if m is not None else None
        except (UnknownSession, TimeoutError):
            return None

    # Uploads through the 3D views in flight at once, over all of them: 8 at the cap.
    app.state.upload_budget = UploadBudget(UPLOADS_IN_FLIGHT * settings.max_body_bytes)
    router: APIRouter = viewer_router(
        get_view,
        start_view=start_view,
        max_upload_bytes=settings.max_body_bytes,
        upload_budget=app.state.upload_budget,
        upload_timeout_s=settings.body_timeout_s,
        max_connections_per_view=settings.max_clients_per_session,
    )
    return router


def _install_guards(app: FastAPI, settings: Settings) -> None:
    """Around everything else, Starlette's error middleware included (so that every answer,
    a 500 too, carries the headers): the security headers, the trusted proxies, the Host
    and Origin checks, the client's id, the client's pace (outermost first)."""
    ids = ClientIds.from_settings(settings)
    policy = policy_for(viewer=settings.scene_view)
    hosts = default_allowed_hosts(settings.host, settings.allowed_hosts)
    build = app.build_middleware_stack

    def exempt(scope: Any) -> bool:
        sent = next((v for k, v in scope.get("headers", []) if k == b"authorization"), b"")
        return exempt_from_shares(settings, bytes(sent).decode("latin-1"))

    pacing = app.state.pacing = RequestPacing(
        None, client_rate_per_s=settings.client_requests_per_s,
        client_burst=settings.client_requests_burst,
        address_rate_per_s=settings.address_requests_per_s,
        address_burst=settings.address_requests_burst,
        # A paced request waits before its body is read, and the body's deadline runs from
        # its headers: a wait near it would end in 408, so it is refused (429) before that.
        max_wait_s=min(settings.requests_max_wait_s, settings.body_timeout_s / 2),
        exempt=exempt,
    )  # fmt: skip

    def build_guarded() -> Any:
        pacing.app = build()
        inner: Any = ClientIdentity(pacing, ids, settings.root_path)
        inner = OriginCheck(inner, settings.allowed_origins)
        inner = HostCheck(inner, hosts)
        inner = TrustedProxies(inner, settings.trusted_proxies)
        return SecurityHeaders(inner, policy)

    app.build_middleware_stack = build_guarded  # type: ignore[method-assign]


def create_app(settings: Settings | None = None, *, own_process: bool = False) -> FastAPI:
    """own_process: the app is its process's only tenant (`expertpid serve`), so the heap its
    start made may be frozen out of the garbage collector's walks (app/live/gcwatch.py); an
    app among others (tests, embedding) leaves the collector as it is."""
    settings = settings or Settings()
    problems = check_settings(settings)
    if problems:
        raise ValueError("; ".join(problems))

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        store = KnowledgeBaseStore(
            settings.database_url(), busy_timeout_s=settings.db_busy_timeout_s
        )
        try:
            await to_thread.run_sync(store.migrate)
            announce_mode(settings)
            announce_ids(settings)
            app.state.exercises = await to_thread.run_sync(load_exercises, settings.exercises_dir)
            app.state.store = store
            app.state.validation_limiter = CapacityLimiter(settings.validation_threads)
            tune_jobs = TuneJobs(
                settings.tune_max_jobs, per_client=None, new_id=make_id(settings, 8)
            )
            app.state.tune_jobs = tune_jobs
            await to_thread.run_sync(warm_up, settings.live_dt_s)
            make_view = scene_view_factory() if settings.scene_view else None
            view_host = None
            if make_view is not None and settings.view_process:
                from app.live.viewhost import ViewHost

                view_host = ViewHost(make_view, 1.0 / settings.telemetry_hz)
                make_view = view_host.make_view
            app.state.view_host = view_host
            manager = SessionManager(
                settings.live_dt_s,
                max_sessions=settings.max_sessions,
                idle_s=settings.session_idle_s,
                telemetry_hz=settings.telemetry_hz,
                log_minutes=settings.log_minutes,
                make_view=make_view,
                max_upload_bytes=settings.max_body_bytes,
                new_id=make_id(settings),
            )
            app.state.session_holdings = Holdings(
                "live sessions",
                settings.client_max_sessions,
                settings.address_max_sessions,
                ("EXPERTPID_CLIENT_MAX_SESSIONS", "EXPERTPID_ADDRESS_MAX_SESSIONS"),
                alive=lambda sid: sid in manager.sessions,
            )

            def job_alive(job_id: str) -> bool:
                job = tune_jobs.get(job_id)
                return job is not None and job.state in ACTIVE

            app.state.tune_holdings = Holdings(
                "tuning jobs",
                settings.client_max_tune_jobs,
                settings.address_max_tune_jobs,
                ("EXPERTPID_CLIENT_MAX_TUNE_JOBS", "EXPERTPID_ADDRESS_MAX_TUNE_JOBS"),
                alive=job_alive,
            )

            def on_watchers(session_id: str, n: int) -> None:
                s = manager.sessions.get(session_id)
                if s is not None:
                    s.watchers = n

            hub = TelemetryHub(asyncio.get_running_loop(), settings.telemetry_stall_s, on_watchers)
            manager.publisher.send = hub.publish
            loop = TickLoop(settings.live_dt_s, manager.tick, priority=settings.tick_priority)
            # A thread waking for its tick waits for the GIL up to the switch interval (5 ms
            # by default) while another thread runs Python: keep it a small share of a period.
            sys.setswitchinterval(min(sys.getswitchinterval(), settings.live_dt_s / 20))
            return_large_blocks()  # a lesson's busiest minute is not kept (app/memory.py)
            app.state.gc_pauses = gc_pauses = GcPauses()
            gc_pauses.install()
            app.state.live, app.state.hub, app.state.loop = manager, hub, loop
            app.state.downloads = Downloads(settings.log_download_processes,
                                            settings.log_downloads_open)  # fmt: skip
            app.state.check_workers = CheckWorkers()
            manager.start_threads()
            if own_process:
                freeze_startup_heap()  # full collections walk only what sessions make
            loop.start()
            try:
                yield
            finally:
                loop.stop()
                gc_pauses.remove()
                if own_process:  # a process that goes on after serve() has its collector back
                    thaw_startup_heap()
                manager.close_all()
                app.state.downloads.close()
                app.state.check_workers.close()
                if view_host is not None:
                    view_host.close()
        finally:
            jobs = getattr(app.state, "tune_jobs", None)
            if jobs is not None:
                await to_thread.run_sync(jobs.shutdown)
            store.close()

    app = FastAPI(
        title="expert-PID tracking lab",
        version=PROJECT_VERSION,
        description=DESCRIPTION,
        lifespan=lifespan,
        separate_input_output_schemas=False,
        default_response_class=StrictJSONResponse,
    )
    app.state.settings = settings
    app.state.exercise_results = ResultsBook()
    _document_schemas(app, [KnowledgeBaseWrite])
    install_error_handlers(app)
    app.include_router(health.router)
    app.include_router(meta.router)
    app.include_router(whoami.router)
    app.include_router(kbs.router)
    app.include_router(kb_check.router)
    app.include_router(sessions.router)
    app.include_router(sessions.stats_router)
    app.include_router(exercises.router)
    if settings.scene_view and (viewer := _viewer_router(app, settings)) is not None:
        app.include_router(viewer)
    app.include_router(compare.router)
    install_page(app)
    app.include_router(tune.router)
    app.add_middleware(BodySizeLimit, max_bytes=settings.max_body_bytes)
    app.add_middleware(HeadAsGet)
    _install_guards(app, settings)
    return app


def _document_schemas(app: FastAPI, models: list[type[BaseModel]]) -> None:
    """Add to the OpenAPI components the models of bodies that the routes read themselves
    (to parse and validate them once, off the event loop), so that the schema still says
    what the body is."""
    generate = app.openapi

    def openapi() -> dict[str, Any]:
        if app.openapi_schema is not None:
            return app.openapi_schema
        spec = generate()
        schemas = spec.setdefault("components", {}).setdefault("schemas", {})
        for model in models:
            schema = model.model_json_schema(ref_template="#/components/schemas/{model}")
            for name, sub in schema.pop("$defs", {}).items():
                schemas.setdefault(name, sub)
            schemas.setdefault(model.__name__, schema)
        return spec

    app.openapi = openapi  # type: ignore[method-assign]
