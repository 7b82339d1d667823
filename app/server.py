"""`expertpid serve`: the web app under uvicorn."""

from __future__ import annotations

import logging
import os
import sys
from typing import Any

import uvicorn
from pydantic import ValidationError
from sqlalchemy.exc import SQLAlchemyError

from app.main import create_app
from app.protocol import guarded_protocol
from app.replicas import check_settings
from app.settings import ENV_PREFIX, Settings
from kb.problems import problems
from kb.store import KnowledgeBaseStore, StoreError, normalize_db_url

FILES_IN_RESERVE = 64
"""Open files kept for the database, the log and the listening socket."""
WS_MAX_MESSAGE_BYTES = 1 << 20
"""Largest websocket message a client may send: a 3D view's upload comes in parts of 512 KiB
(telemetry clients send nothing that matters)."""


def connection_bounds(settings: Settings) -> tuple[int, int]:
    """(HTTP connections, websockets): EXPERTPID_MAX_CONNECTIONS and EXPERTPID_MAX_WEBSOCKETS,
    scaled down together below the soft limit of open files (RLIMIT_NOFILE) so that accept()
    never fails with "Too many open files"."""
    http, ws = settings.max_connections, settings.max_websockets
    try:
        import resource

        soft, _hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    except (ImportError, OSError):
        return http, ws
    if soft == resource.RLIM_INFINITY:
        return http, ws
    cap = max(2, soft - FILES_IN_RESERVE)
    if http + ws > cap:
        http_cap = max(1, http * cap // (http + ws))
        ws_cap = max(1, cap - http_cap)
        logging.getLogger("uvicorn.error").warning(
            "EXPERTPID_MAX_CONNECTIONS=%d and EXPERTPID_MAX_WEBSOCKETS=%d are above what %d "
            "open files allow: %d connections and %d websockets",
            http, ws, soft, http_cap, ws_cap,
        )  # fmt: skip
        return http_cap, ws_cap
    return http, ws


def connection_bound(settings: Settings) -> int:
    """The HTTP connections of connection_bounds."""
    return connection_bounds(settings)[0]


def uvicorn_config(app: Any, settings: Settings, **overrides: Any) -> uvicorn.Config:
    """uvicorn's configuration for the app: the guarded HTTP protocol (app.protocol), the
    websockets' own bounds and pings. `expertpid serve` and the tests' servers use it."""
    http, ws = connection_bounds(settings)
    options: dict[str, Any] = {
        "host": settings.host,
        "port": settings.port,
        "log_level": settings.log_level.lower(),
        "root_path": settings.root_path,
        # One rule for X-Forwarded-For: the app's (EXPERTPID_TRUSTED_PROXIES, applied by
        # app.middleware.TrustedProxies); uvicorn's own would trust 127.0.0.1 by default.
        "proxy_headers": False,
        "http": guarded_protocol(
            settings.header_timeout_s, settings.body_timeout_s, http, ws,
            settings.websockets_per_client,
        ),
        "ws": "websockets-sansio",
        "ws_max_size": WS_MAX_MESSAGE_BYTES,
        # A websocket's idle rule: a client that stops answering pings is closed by uvicorn
        # (one that stops reading, by the telemetry hub); no other timer ends it.
        "ws_ping_interval": settings.ws_ping_interval_s,
        "ws_ping_timeout": settings.ws_ping_timeout_s,
        **overrides,
    }  # fmt: skip
    return uvicorn.Config(app, **options)


def serve(host: str | None = None, port: int | None = None, db_url: str | None = None) -> int:
    """Serve until interrupted; flags given here override the EXPERTPID_* settings."""
    overrides = {
        k: v for k, v in {"host": host, "port": port, "db_url": db_url}.items() if v is not None
    }
    try:
        settings = Settings(**overrides)  # type: ignore[arg-type]
    except ValidationError as exc:  # one message naming each setting, nothing started
        lines = problems(exc, where=lambda loc: ENV_PREFIX + "_".join(map(str, loc)).upper())
        print(f"expertpid: error: {'; '.join(lines)}", file=sys.stderr)
        return 2
    replica_problems = check_settings(settings)
    for problem in replica_problems:
        print(f"expertpid: error: {problem}", file=sys.stderr)
    if replica_problems:
        return 2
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
    except SQLAlchemyError as exc:  # e.g. --db names a file that is not a SQLite database
        first = str(getattr(exc, "orig", None) or exc).strip().splitlines()[0]
        print(
            f"expertpid: error: {settings.database_url()}: cannot use it: {first}", file=sys.stderr
        )
        return 2
    if os.environ.get("FORWARDED_ALLOW_IPS"):
        print(
            "expertpid: FORWARDED_ALLOW_IPS is ignored: name the proxies whose "
            "X-Forwarded-For is believed in EXPERTPID_TRUSTED_PROXIES",
            file=sys.stderr,
        )
    app = create_app(settings, own_process=True)
    server = uvicorn.Server(uvicorn_config(app, settings))
    try:
        server.run()
    except SystemExit as exc:  # uvicorn exits when it cannot bind (its log says why)
        if exc.code in (0, None):
            raise
        print(
            f"expertpid: error: cannot listen on {settings.host}:{settings.port} (in use? "
            "choose another port: EXPERTPID_PORT=8080 make run, or expertpid serve --port 8080)",
            file=sys.stderr,
        )
        return 2
    # uvicorn leaves started False when the lifespan (opening the database) failed.
    return 0 if server.started else 1
