"""The web app's settings: environment variables under one prefix, read once, passed in.

Every field can be set as ``EXPERTPID_<FIELD>`` (e.g. ``EXPERTPID_DB_URL``) or in a ``.env``
file in the working directory; ``expertpid serve`` flags override them.
"""

from __future__ import annotations

import ipaddress
import re
from pathlib import Path
from typing import Annotated, Literal

from pydantic import Field, SecretStr, field_validator
from pydantic_settings import BaseSettings, NoDecode, SettingsConfigDict

ENV_PREFIX = "EXPERTPID_"
CommaList = Annotated[list[str], NoDecode]
"""A list set as one comma-separated variable (EXPERTPID_TRUSTED_PROXIES=10.0.0.0/8,::1)."""
DB_FILE_NAME = "expertpid.db"
EXERCISES_DIR = Path(__file__).resolve().parent.parent / "exercises"


class Settings(BaseSettings):
    # Every number is finite and bounded on both sides: a setting out of range (inf, nan,
    # 1e300) is refused when the server starts, naming the variable, never met later.
    model_config = SettingsConfigDict(
        env_prefix=ENV_PREFIX, env_file=".env", extra="ignore", allow_inf_nan=False
    )

    host: str = Field("127.0.0.1", description="interface `expertpid serve` binds")
    port: int = Field(8000, ge=0, le=65535, description="port (0: any free port)")
    data_dir: Path = Field(
        Path("data"), description="where the embedded SQLite database lives; created on start"
    )
    db_url: str | None = Field(
        None,
        description="database URL in SQLAlchemy form (sqlite:////abs.db, sqlite:///rel.db, "
        "postgresql://user@host/db); default: SQLite file data_dir/expertpid.db",
    )
    max_body_bytes: int = Field(
        1_048_576, ge=1024, le=1 << 30, description="largest request body accepted (413 above it)"
    )
    header_timeout_s: float = Field(
        10.0,
        gt=0,
        le=3600,
        description="a connection whose next request's headers do not arrive within this "
        "is closed (408 when part of them came)",
    )
    body_timeout_s: float = Field(
        30.0,
        gt=0,
        le=3600,
        description="a request whose body does not arrive within this (counted from its "
        "headers) is closed with 408",
    )
    max_connections: int = Field(
        1000,
        ge=1,
        le=1_000_000,
        description="HTTP connections open at once (websockets not counted); above it the one "
        "idle longest is closed, or the new one refused with 503 (capped below the process's "
        "open-file limit)",
    )
    max_websockets: int = Field(
        1000,
        ge=1,
        le=1_000_000,
        description="websockets open at once (telemetry, 3D views, tuning events); a new one "
        "above it is refused with 503",
    )
    websockets_per_client: int = Field(
        200,
        ge=1,
        le=1_000_000,
        description="websockets one client may have open at once; a new one above it is "
        "refused with 429",
    )
    ws_ping_interval_s: float = Field(
        20.0, gt=0, le=3600, description="a websocket is pinged this often [s]"
    )
    ws_ping_timeout_s: float = Field(
        20.0,
        gt=0,
        le=3600,
        description="a websocket whose client does not answer a ping within this is closed [s]",
    )
    validation_threads: int = Field(
        2,
        ge=1,
        le=64,
        description="how many request bodies are parsed and validated at once (worker "
        "threads; the event loop never does it)",
    )
    db_busy_timeout_s: float = Field(
        10.0, gt=0, le=3600, description="how long a write waits for another writer's lock (SQLite)"
    )
    tune_max_jobs: int = Field(
        1, ge=1, le=64, description="tuning jobs running at once (POST /api/tune; one per client)"
    )
    tune_max_budget: int = Field(
        5_000, ge=2, le=1_000_000, description="largest budget of a tuning job, in evaluations"
    )
    tune_max_robot_steps: float = Field(
        1e8,
        gt=0,
        le=1e13,
        description="largest work of a tuning job: budget x cases x control periods",
    )
    log_level: Literal["critical", "error", "warning", "info", "debug", "trace"] = Field(
        "info", description="uvicorn's log level"
    )

    @field_validator("log_level", mode="before")
    @classmethod
    def _lower_case(cls, v: object) -> object:
        return v.lower() if isinstance(v, str) else v

    # --- live sessions (app/live) ----------------------------------------------------------
    live_dt_s: float = Field(
        0.02, ge=0.001, le=0.1, description="control period of the live loop [s] (50 Hz)"
    )
    max_sessions: int = Field(
        64, ge=1, le=10_000, description="live sessions at once; beyond: 429 with Retry-After"
    )
    session_idle_s: float = Field(
        600.0,
        gt=0,
        le=7 * 86400,
        description="a session without requests and without watchers for this long is removed",
    )
    telemetry_hz: float = Field(
        30.0, gt=0, le=200, description="telemetry frames per second to each client"
    )
    telemetry_stall_s: float = Field(
        5.0, gt=0, le=3600, description="a client that takes no frame for this long is disconnected"
    )
    max_clients_per_session: int = Field(
        16, ge=1, le=1000, description="telemetry websockets per session"
    )
    log_minutes: float = Field(
        5.0, gt=0, le=600, description="a session's run log keeps this many simulated minutes"
    )
    log_download_processes: int = Field(
        2, ge=1, le=64, description="worker processes building run-log files (CSV, MCAP) at once"
    )
    log_downloads_open: int = Field(
        32,
        ge=1,
        le=10_000,
        description="run-log downloads under way at once; beyond: 503 with Retry-After",
    )
    scene_view: bool = Field(
        True, description="serve each session's viser 3D view (off in tests unless asked)"
    )
    tick_priority: Literal["realtime", "nice", "normal"] = Field(
        "realtime",
        description="the live tick's thread: realtime (SCHED_FIFO, else nice -10, where the "
        "system allows it), nice (-10), or normal (app/live/priority.py)",
    )
    view_process: bool = Field(
        True,
        description="draw the 3D views in a process of their own (off: in the server's "
        "process, where their drawing shares the interpreter lock with the tick)",
    )

    # --- teaching: access, limits per client, exercises (app/access.py, app/exercises.py) ---
    instructor_token: SecretStr | None = Field(
        None,
        description="when set, writes to the shared library and the list of every session "
        "need `Authorization: Bearer <token>`; unset or empty: the app runs open",
    )
    root_path: str = Field(
        "", description="path prefix under which a reverse proxy serves the app (e.g. /lab)"
    )
    session_rate_per_min: float = Field(
        120.0, gt=0, le=1e6, description="sessions one client address may create per minute"
    )
    session_burst: int = Field(
        120, ge=1, le=1_000_000, description="sessions one client address may create at once"
    )
    check_rate_per_min: float = Field(
        240.0, gt=0, le=1e6, description="exercise checks one client address may ask for per minute"
    )
    check_burst: int = Field(
        120,
        ge=1,
        le=1_000_000,
        description="exercise checks one client address may ask for at once",
    )
    check_threads: int = Field(
        2, ge=1, le=64, description="exercise checks run at once (worker threads)"
    )
    exercises_dir: Path = Field(EXERCISES_DIR, description="where the exercise files are")

    # --- who the client is, and its share (app/clients.py, app/ratelimit.py) ---------------
    client_secret: SecretStr | None = Field(
        None,
        description="key of the signed cookie that names each browser (HMAC); unset: one is "
        "generated at start (ids then last until a restart). Replicas must share one",
    )
    client_max_sessions: int = Field(
        2, ge=1, le=10_000, description="live sessions one client (browser) holds at once"
    )
    address_max_sessions: int = Field(
        60,
        ge=1,
        le=10_000,
        description="live sessions all clients of one address hold at once (a class behind "
        "one NAT); below EXPERTPID_MAX_SESSIONS, so one address cannot take every session",
    )
    client_max_tune_jobs: int = Field(
        1, ge=1, le=64, description="tuning jobs one client runs (or queues) at once"
    )
    address_max_tune_jobs: int = Field(
        4, ge=1, le=64, description="tuning jobs all clients of one address run at once"
    )
    # Each client's share of the event loop (app/pacing.py): requests beyond it wait.
    client_requests_per_s: float = Field(
        50.0,
        gt=0,
        le=1e6,
        description="HTTP requests one client is answered per second; more wait their turn "
        "(the instructor's token is not paced)",
    )
    client_requests_burst: int = Field(
        100, ge=1, le=1_000_000, description="HTTP requests one client may send at once unpaced"
    )
    address_requests_per_s: float = Field(
        300.0,
        gt=0,
        le=1e6,
        description="HTTP requests all clients of one address are answered per second (a "
        "class behind one NAT)",
    )
    address_requests_burst: int = Field(
        1000, ge=1, le=1_000_000,
        description="HTTP requests all clients of one address may send at once unpaced",
    )  # fmt: skip
    requests_max_wait_s: float = Field(
        10.0,
        gt=0,
        le=3600,
        description="a request that would wait longer than this for its pace is refused with "
        "429 and Retry-After",
    )
    client_check_rate_per_min: float = Field(
        30.0,
        gt=0,
        le=1e6,
        description="exercise checks, compares and sweeps one client may ask for per minute",
    )
    client_check_burst: int = Field(
        10,
        ge=1,
        le=1_000_000,
        description="exercise checks, compares and sweeps one client may ask for at once",
    )

    # --- cross-site protection (app/middleware.py) ------------------------------------------
    trusted_proxies: CommaList = Field(
        default_factory=list,
        description="addresses or networks (CIDR) of reverse proxies whose X-Forwarded-For and "
        "X-Forwarded-Proto are believed; empty: none, the peer is the client",
    )
    allowed_origins: CommaList = Field(
        default_factory=list,
        description="origins (scheme://host[:port]) besides the page's own whose browsers may "
        "send state-changing requests and open websockets",
    )
    allowed_hosts: CommaList | None = Field(
        None,
        description="Host names served (a name matches any port; *.example.org a domain; * "
        "any); unset: the loopback names when bound to loopback, any host otherwise",
    )

    # --- several replicas behind nginx (app/replicas.py) -------------------------------------
    replica_urls: CommaList = Field(
        default_factory=list,
        description="every replica's own base URL, in the order of nginx's upstream block; "
        "empty: this server is alone",
    )
    replica_index: int = Field(
        0, ge=0, le=255, description="this replica's place in EXPERTPID_REPLICA_URLS (from 0)"
    )

    @field_validator("trusted_proxies", "allowed_origins", "replica_urls", mode="before")
    @classmethod
    def _comma_list(cls, v: object) -> object:
        if isinstance(v, str):
            return [part.strip() for part in v.split(",") if part.strip()]
        return v

    @field_validator("allowed_hosts", mode="before")
    @classmethod
    def _host_list(cls, v: object) -> object:
        if isinstance(v, str):
            parts = [part.strip().lower() for part in v.split(",") if part.strip()]
            return parts or None
        return v

    @field_validator("trusted_proxies", mode="after")
    @classmethod
    def _networks(cls, v: list[str]) -> list[str]:
        for entry in v:
            try:
                ipaddress.ip_network(entry, strict=False)
            except ValueError:
                raise ValueError(f"{entry!r} is not an address or a network (CIDR)") from None
        return v

    @field_validator("allowed_origins", mode="after")
    @classmethod
    def _origins(cls, v: list[str]) -> list[str]:
        out = []
        for entry in v:
            origin = entry.lower().rstrip("/")
            if not re.fullmatch(r"https?://[^/\s?#@]+", origin):
                raise ValueError(f"{entry!r} is not an origin (scheme://host[:port])")
            out.append(origin)
        return out

    @field_validator("replica_urls", mode="after")
    @classmethod
    def _urls(cls, v: list[str]) -> list[str]:
        for entry in v:
            if not re.fullmatch(r"https?://[^/\s?#@]+(/\S*)?", entry):
                raise ValueError(f"{entry!r} is not a base URL (http://host:port)")
        return [entry.rstrip("/") for entry in v]

    @field_validator("instructor_token", "client_secret", mode="before")
    @classmethod
    def _blank_is_none(cls, v: object) -> object:
        if isinstance(v, str):
            return v.strip() or None  # a token read from a file often ends with a newline
        return v

    def database_url(self) -> str:
        if self.db_url:
            return self.db_url
        return f"sqlite:///{(self.data_dir / DB_FILE_NAME).expanduser().resolve()}"
