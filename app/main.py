"""The web app: `create_app(settings)` builds it; its lifespan opens the knowledge-base store
(migrating the schema, seeding the default knowledge base once) and closes it."""

from __future__ import annotations

from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from typing import Any

from anyio import CapacityLimiter, to_thread
from fastapi import FastAPI
from pydantic import BaseModel

from app.api import health, kbs, tune
from app.errors import StrictJSONResponse, install_error_handlers
from app.middleware import BodySizeLimit, HeadAsGet
from app.schemas import KnowledgeBaseWrite
from app.settings import Settings
from app.tune.jobs import TuneJobs
from kb.store import KnowledgeBaseStore

DESCRIPTION = """\
The knowledge-base library of the expert-PID tracking lab. A knowledge base is the JSON
document that `expertpid run --kb` reads; every accepted write is a new version, any version
can be read and restored. Writes to an existing knowledge base need `If-Match` with the ETag
of the version they are based on: 428 without it, 412 when someone wrote in between.
Rejections are `{"detail": ..., "problems": ["field: reason", ...]}`.
"""


def create_app(settings: Settings | None = None) -> FastAPI:
    settings = settings or Settings()

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        store = KnowledgeBaseStore(
            settings.database_url(), busy_timeout_s=settings.db_busy_timeout_s
        )
        try:
            await to_thread.run_sync(store.migrate)
            app.state.store = store
            app.state.validation_limiter = CapacityLimiter(settings.validation_threads)
            app.state.tune_jobs = TuneJobs(settings.tune_max_jobs)
            yield
        finally:
            jobs = getattr(app.state, "tune_jobs", None)
            if jobs is not None:
                await to_thread.run_sync(jobs.shutdown)
            store.close()

    app = FastAPI(
        title="expert-PID tracking lab",
        version="0.1.0",
        description=DESCRIPTION,
        lifespan=lifespan,
        separate_input_output_schemas=False,
        default_response_class=StrictJSONResponse,
    )
    app.state.settings = settings
    _document_schemas(app, [KnowledgeBaseWrite])
    install_error_handlers(app)
    app.include_router(health.router)
    app.include_router(kbs.router)
    app.include_router(tune.router)
    app.add_middleware(BodySizeLimit, max_bytes=settings.max_body_bytes)
    app.add_middleware(HeadAsGet)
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
