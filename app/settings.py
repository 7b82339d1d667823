"""The web app's settings: environment variables under one prefix, read once, passed in.

Every field can be set as ``EXPERTPID_<FIELD>`` (e.g. ``EXPERTPID_DB_URL``) or in a ``.env``
file in the working directory; ``expertpid serve`` flags override them.
"""

from __future__ import annotations

from pathlib import Path
from typing import Literal

from pydantic import Field, SecretStr, field_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

ENV_PREFIX = "EXPERTPID_"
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
        description="connections open at once; above it the one idle longest is closed, or "
        "the new one refused with 503 (capped below the process's open-file limit)",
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
    scene_view: bool = Field(
        True, description="serve each session's viser 3D view (off in tests unless asked)"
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

    @field_validator("instructor_token", mode="before")
    @classmethod
    def _blank_is_none(cls, v: object) -> object:
        if isinstance(v, str):
            return v.strip() or None  # a token read from a file often ends with a newline
        return v

    def database_url(self) -> str:
        if self.db_url:
            return self.db_url
        return f"sqlite:///{(self.data_dir / DB_FILE_NAME).expanduser().resolve()}"
