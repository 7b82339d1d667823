"""Shared by the live side's tests: a fake clock for the loop, a real server in a thread."""

from __future__ import annotations

import socket
import threading
import time
from pathlib import Path
from typing import Any

import httpx
import uvicorn

from app.live.sessions import SessionManager
from app.main import create_app
from app.server import uvicorn_config
from app.settings import Settings


class FakeClock:
    """A monotonic clock that only moves when slept on (or advanced by a test)."""

    def __init__(self, start_s: float = 1000.0) -> None:
        self.now_s = start_s
        self.sleeps: list[float] = []

    def __call__(self) -> float:
        return self.now_s

    def sleep(self, seconds: float) -> None:
        self.sleeps.append(seconds)
        self.now_s += seconds

    def advance(self, seconds: float) -> None:
        self.now_s += seconds


def on_tick(manager: SessionManager, session_id: str, fn: Any, timeout_s: float = 10.0) -> None:
    """Run fn(world, slot) on the live loop's thread between two steps, for the session's
    slot (as a diverging model, a tool, would act), and wait for it."""
    from concurrent.futures import Future

    from app.live.commands import Call

    done: Future[None] = Future()
    manager.queue.put(Call(session_id, fn, future=done))
    done.result(timeout_s)


class LiveServer:
    """The app under a real uvicorn server on a free port, in a thread of the test process
    (so a test can reach the session manager too), configured as `expertpid serve` runs it
    (the guarded protocol, the websockets' bounds and pings)."""

    def __init__(self, tmp_path: Path, send_buffer: int | None = None, **settings: Any) -> None:
        """send_buffer: the server sockets' SO_SNDBUF [bytes] (small: a client that does not
        read blocks the server's writes soon, instead of after megabytes of kernel buffer)."""
        base = {"db_url": f"sqlite:///{tmp_path / 'live.db'}", "scene_view": False}
        self.settings = Settings(**{**base, **settings})
        self.app = create_app(self.settings)
        config = uvicorn_config(self.app, self.settings, host="127.0.0.1", port=0,
                                log_level="warning")  # fmt: skip
        self.server = uvicorn.Server(config)
        sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        if send_buffer is not None:  # accepted connections inherit it from the listener
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, send_buffer)
        sock.bind(("127.0.0.1", 0))
        self.thread = threading.Thread(target=lambda: self.server.run(sockets=[sock]), daemon=True)

    def __enter__(self) -> LiveServer:
        self.thread.start()
        deadline = time.monotonic() + 60
        while not self.server.started:
            if not self.thread.is_alive() or time.monotonic() > deadline:
                raise RuntimeError("the server did not start")
            time.sleep(0.01)
        port = self.server.servers[0].sockets[0].getsockname()[1]
        self.base_url = f"http://127.0.0.1:{port}"
        self.ws_url = f"ws://127.0.0.1:{port}"
        return self

    def __exit__(self, *exc: object) -> None:
        self.server.should_exit = True
        self.thread.join(30)

    @property
    def manager(self) -> SessionManager:
        manager: SessionManager = self.app.state.live
        return manager

    def client(self) -> httpx.Client:
        return httpx.Client(base_url=self.base_url, timeout=30)


class ServedProcess:
    """`expertpid serve` in a process of its own (settings as EXPERTPID_ variables), so that
    a test's clients do not share the server's interpreter: figures such as frames delivered
    per window are then the server's, not the test process's GIL."""

    def __init__(self, tmp_path: Path, **settings: Any) -> None:
        import os
        import subprocess
        import sys

        with socket.socket() as s:
            s.bind(("127.0.0.1", 0))
            self.port = int(s.getsockname()[1])
        env = {k: v for k, v in os.environ.items() if not k.startswith("EXPERTPID_")}
        env["EXPERTPID_DB_URL"] = f"sqlite:///{tmp_path / 'live.db'}"
        env["EXPERTPID_LOG_LEVEL"] = "warning"
        env.update({f"EXPERTPID_{k.upper()}": str(v) for k, v in settings.items()})
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "app.cli", "serve", "--port", str(self.port)], env=env
        )
        self.base_url = f"http://127.0.0.1:{self.port}"
        self.ws_url = f"ws://127.0.0.1:{self.port}"

    def __enter__(self) -> ServedProcess:
        deadline = time.monotonic() + 120
        while True:
            try:
                if httpx.get(f"{self.base_url}/api/health", timeout=5).status_code == 200:
                    return self
            except httpx.TransportError:
                pass
            if time.monotonic() > deadline or self.proc.poll() is not None:
                self.__exit__()
                raise RuntimeError("the server did not start")
            time.sleep(0.2)

    def __exit__(self, *exc: object) -> None:
        import subprocess

        self.proc.terminate()
        try:
            self.proc.wait(30)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait(10)

    def client(self) -> httpx.Client:
        return httpx.Client(base_url=self.base_url, timeout=30)
