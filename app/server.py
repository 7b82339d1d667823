"""`expertpid serve`: the web app under uvicorn."""

from __future__ import annotations

import sys

import uvicorn

from app.main import create_app
from app.settings import Settings
from kb.store import KnowledgeBaseStore, StoreError, normalize_db_url


def serve(host: str | None = None, port: int | None = None, db_url: str | None = None) -> int:
    """Serve until interrupted; flags given here override the EXPERTPID_* settings."""
    overrides = {
        k: v for k, v in {"host": host, "port": port, "db_url": db_url}.items() if v is not None
    }
    settings = Settings(**overrides)  # type: ignore[arg-type]
    try:
        normalize_db_url(settings.database_url())
    except StoreError as exc:
        print(f"expertpid: error: {exc}", file=sys.stderr)
        return 2
    # Open and migrate once before serving, so that a database that is down or unreadable is
    # one clear message rather than a traceback from the lifespan (which then finds the
    # schema current).
    try:
        store = KnowledgeBaseStore(
            settings.database_url(), busy_timeout_s=settings.db_busy_timeout_s
        )
        try:
            store.migrate()
        finally:
            store.close()
    except StoreError as exc:
        print(f"expertpid: error: {exc}", file=sys.stderr)
        return 1
    app = create_app(settings)
    config = uvicorn.Config(
        app,
        host=settings.host,
        port=settings.port,
        log_level=settings.log_level.lower(),
        # Telemetry clients send nothing that matters: small messages only. A client that
        # stops answering pings is closed by uvicorn (one that stops reading, by the hub).
        ws="websockets-sansio",
        ws_max_size=65536,
        ws_ping_interval=20.0,
        ws_ping_timeout=20.0,
    )
    server = uvicorn.Server(config)
    server.run()
    # uvicorn leaves started False when the lifespan (opening the database) failed.
    return 0 if server.started else 1
