"""Shared by the knowledge-base library's tests: database backends, a real server process."""

from __future__ import annotations

import os
import queue
import re
import signal
import subprocess
import sys
import threading
from collections.abc import Iterator
from pathlib import Path

import pytest
from sqlalchemy import create_engine, make_url, text

from kb.store import normalize_db_url


def worker_database(url: str | None) -> str | None:
    """The scratch database of this pytest-xdist worker: the named one with the worker's id
    appended (created on first use), so that workers never empty each other's tables. Without
    xdist, the named database itself."""
    worker = os.environ.get("PYTEST_XDIST_WORKER")
    if not url or not worker:
        return url
    given = make_url(url)
    name = f"{given.database}_{worker}"
    engine = create_engine(normalize_db_url(url), isolation_level="AUTOCOMMIT")
    try:
        with engine.connect() as conn:
            exists = conn.execute(text("SELECT 1 FROM pg_database WHERE datname = :n"), {"n": name})
            if exists.scalar() is None:
                conn.execute(text(f'CREATE DATABASE "{name}"'))
    finally:
        engine.dispose()
    return given.set(database=name).render_as_string(hide_password=False)


POSTGRES_URL = worker_database(os.environ.get("EXPERTPID_TEST_POSTGRES_URL"))

BACKENDS = [
    pytest.param("sqlite", id="sqlite"),
    pytest.param(
        "postgresql",
        id="postgresql",
        marks=[
            pytest.mark.postgres,
            pytest.mark.skipif(
                not POSTGRES_URL, reason="set EXPERTPID_TEST_POSTGRES_URL to a scratch database"
            ),
        ],
    ),
]


def reset_postgres(url: str) -> None:
    """Empty the scratch database: the tests own it."""
    engine = create_engine(normalize_db_url(url))
    with engine.begin() as conn:
        conn.execute(text("DROP SCHEMA public CASCADE"))
        conn.execute(text("CREATE SCHEMA public"))
    engine.dispose()


def make_db_url(backend: str, tmp_path: Path) -> str:
    if backend == "postgresql":
        assert POSTGRES_URL is not None
        reset_postgres(POSTGRES_URL)
        return POSTGRES_URL
    return f"sqlite:///{tmp_path / 'library.db'}"


@pytest.fixture(params=BACKENDS)
def db_url(request: pytest.FixtureRequest, tmp_path: Path) -> str:
    return make_db_url(request.param, tmp_path)


READY = re.compile(r"Uvicorn running on http://127\.0\.0\.1:(\d+)")
START_TIMEOUT_S = 60.0


class ServerProcess:
    """`expertpid serve --port 0` in a child process. Ready once uvicorn logs the port it
    bound (after the lifespan has migrated the database): read from its stderr, no polling."""

    def __init__(self, db_url: str | None, cwd: Path, env: dict[str, str] | None = None) -> None:
        self.db_url = db_url
        self.cwd = cwd
        self.extra_env = env or {}
        self.log: list[str] = []
        self.proc: subprocess.Popen[str] | None = None
        self.base_url = ""

    def start(self) -> ServerProcess:
        env = {k: v for k, v in os.environ.items() if not k.startswith("EXPERTPID_")}
        env.update(self.extra_env)
        args = [sys.executable, "-m", "app.cli", "serve", "--port", "0"]
        if self.db_url is not None:
            args += ["--db", self.db_url]
        self.proc = subprocess.Popen(
            args,
            cwd=self.cwd,
            env=env,
            stdin=subprocess.DEVNULL,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.PIPE,
            text=True,
        )
        lines: queue.Queue[str | None] = queue.Queue()
        stderr = self.proc.stderr
        assert stderr is not None

        def drain() -> None:
            for line in stderr:
                self.log.append(line)
                lines.put(line)
            lines.put(None)

        threading.Thread(target=drain, daemon=True).start()
        while True:
            try:
                line = lines.get(timeout=START_TIMEOUT_S)
            except queue.Empty:
                self.kill()
                raise AssertionError("server did not start:\n" + "".join(self.log)) from None
            if line is None:
                self.proc.wait()
                raise AssertionError(
                    f"server exited with {self.proc.returncode}:\n" + "".join(self.log)
                )
            match = READY.search(line)
            if match:
                self.base_url = f"http://127.0.0.1:{match.group(1)}"
                return self

    def kill(self) -> None:
        """SIGKILL: no shutdown handler runs, as in a power cut of the process."""
        if self.proc is not None and self.proc.poll() is None:
            os.kill(self.proc.pid, signal.SIGKILL)
            self.proc.wait()

    def stop(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.terminate()
            self.proc.wait(timeout=30)


@pytest.fixture
def server_factory(tmp_path: Path) -> Iterator[list[ServerProcess]]:
    servers: list[ServerProcess] = []
    yield servers
    for s in servers:
        s.kill()
