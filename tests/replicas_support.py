"""Several replicas of the app behind a real nginx, without Docker: N `expertpid serve`
processes on N ports, one database, and /usr/sbin/nginx running the repository's
nginx/expertpid.conf.template (filled in for these ports). Shared by tests/test_replicas.py
and scripts/replicas-smoke (which adds a throwaway PostgreSQL server: `ThrowawayPostgres`)."""

from __future__ import annotations

import os
import queue
import re
import secrets
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import httpx

from app.replicas import render_nginx_conf

ROOT = Path(__file__).resolve().parent.parent
TEMPLATE = ROOT / "nginx" / "expertpid.conf.template"
NGINX = Path(shutil.which("nginx") or "/usr/sbin/nginx")
READY = re.compile(r"Uvicorn running on http://127\.0\.0\.1:(\d+)")
START_TIMEOUT_S = 90.0


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class Replica:
    """One `expertpid serve` on a port chosen beforehand (the replicas' URLs are settings of
    each other), ready once uvicorn logs that it listens."""

    def __init__(self, index: int, port: int, env: dict[str, str], cwd: Path) -> None:
        self.index, self.port, self.env, self.cwd = index, port, env, cwd
        self.base_url = f"http://127.0.0.1:{port}"
        self.log: list[str] = []
        self.proc: subprocess.Popen[str] | None = None
        self._lines: queue.Queue[str | None] = queue.Queue()

    def start(self) -> None:
        env = {k: v for k, v in os.environ.items() if not k.startswith("EXPERTPID_")}
        env.update(self.env)
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "app.cli", "serve", "--port", str(self.port)],
            cwd=self.cwd, env=env, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
            stderr=subprocess.PIPE, text=True,
        )  # fmt: skip
        stderr = self.proc.stderr
        assert stderr is not None

        def drain() -> None:
            for line in stderr:
                self.log.append(line)
                self._lines.put(line)
            self._lines.put(None)

        threading.Thread(target=drain, daemon=True).start()

    def wait_ready(self) -> None:
        deadline = time.monotonic() + START_TIMEOUT_S
        while True:
            try:
                line = self._lines.get(timeout=max(0.1, deadline - time.monotonic()))
            except queue.Empty:
                message = f"replica {self.index} did not start:\n{self.text()}"
                raise AssertionError(message) from None
            if line is None:
                raise AssertionError(f"replica {self.index} exited:\n{self.text()}")
            if READY.search(line):
                return

    def text(self) -> str:
        return "".join(self.log[-40:])

    def stop(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(timeout=30)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()


class Nginx:
    """/usr/sbin/nginx in the foreground with a prefix directory of its own: a minimal main
    file around the repository's site file, filled in for the replicas' ports."""

    def __init__(self, work: Path, listen_port: int, servers: list[str]) -> None:
        self.work, self.port = work, listen_port
        self.base_url = f"http://127.0.0.1:{listen_port}"
        self.site = render_nginx_conf(
            TEMPLATE.read_text(encoding="utf-8"), f"127.0.0.1:{listen_port}", servers
        )
        self.proc: subprocess.Popen[bytes] | None = None

    def start(self) -> None:
        (self.work / "logs").mkdir(parents=True, exist_ok=True)
        (self.work / "expertpid.conf").write_text(self.site, encoding="utf-8")
        temp = ""
        for name in ("client_body", "proxy", "fastcgi", "uwsgi", "scgi"):
            path = self.work / "temp" / name
            path.mkdir(parents=True, exist_ok=True)
            path.chmod(0o777)  # the workers may run as another user (nobody) when root starts it
            temp += f"    {name}_temp_path {path};\n"
        user = "user root;\n" if os.geteuid() == 0 else ""
        (self.work / "nginx.conf").write_text(
            f"{user}worker_processes 1;\ndaemon off;\npid {self.work / 'nginx.pid'};\n"
            f"error_log {self.work / 'logs' / 'error.log'} warn;\n"
            "events { worker_connections 1024; }\n"
            f"http {{\n    access_log {self.work / 'logs' / 'access.log'};\n{temp}"
            f"    include {self.work / 'expertpid.conf'};\n}}\n",
            encoding="utf-8",
        )
        check = subprocess.run(
            [str(NGINX), "-t", "-p", str(self.work), "-c", str(self.work / "nginx.conf")],
            capture_output=True, text=True, check=False,
        )  # fmt: skip
        if check.returncode != 0:
            raise AssertionError(f"nginx -t refused the configuration:\n{check.stderr}")
        self.proc = subprocess.Popen(
            [str(NGINX), "-p", str(self.work), "-c", str(self.work / "nginx.conf")],
            stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
        )  # fmt: skip
        deadline = time.monotonic() + 20
        while True:
            try:
                with socket.create_connection(("127.0.0.1", self.port), timeout=1):
                    return
            except OSError:
                if self.proc.poll() is not None or time.monotonic() > deadline:
                    raise AssertionError("nginx did not start:\n" + self.error_log()) from None
                time.sleep(0.05)

    def error_log(self) -> str:
        path = self.work / "logs" / "error.log"
        return path.read_text(errors="replace")[-4000:] if path.exists() else ""

    def stop(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.send_signal(signal.SIGQUIT)  # graceful: workers finish, then exit
            try:
                self.proc.wait(timeout=15)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()


class Topology:
    """N replicas on one database behind nginx; `replicas[i]` is the one nginx's upstream
    lists i-th (EXPERTPID_REPLICA_INDEX=i)."""

    def __init__(self, replicas: list[Replica], nginx: Nginx, token: str) -> None:
        self.replicas, self.nginx, self.token = replicas, nginx, token
        self.base_url = nginx.base_url

    @property
    def instructor(self) -> dict[str, str]:
        return {"Authorization": f"Bearer {self.token}"}

    def browser(self) -> httpx.Client:
        """A client as a browser is one: it loads the page first (which gives it its client
        cookie) and sends the page's Origin with what it changes."""
        c = httpx.Client(base_url=self.base_url, timeout=30, headers={"Origin": self.base_url})
        assert c.get("/").status_code == 200
        assert "expertpid_client" in c.cookies
        return c

    def holder(self, session_id: str) -> int:
        """Which replica holds the session, asked of each directly (not through nginx)."""
        found = [
            r.index
            for r in self.replicas
            if httpx.get(f"{r.base_url}/api/sessions/{session_id}", timeout=30).status_code == 200
        ]
        assert len(found) == 1, f"session {session_id} held by replicas {found}"
        return found[0]


@contextmanager
def topology(
    n: int, db_url: str, work: Path | None = None, scene_view: bool = True, **env: str
) -> Iterator[Topology]:
    """Start n replicas (at once: their migrations meet on the database's lock) and nginx."""
    own = work is None
    work = Path(tempfile.mkdtemp(prefix="expertpid-replicas-")) if work is None else work
    ports = [free_port() for _ in range(n)]
    urls = ",".join(f"http://127.0.0.1:{p}" for p in ports)
    token = "replicas-" + secrets.token_hex(8)
    common = {
        "EXPERTPID_DB_URL": db_url,
        "EXPERTPID_REPLICA_URLS": urls,
        "EXPERTPID_CLIENT_SECRET": secrets.token_hex(32),
        "EXPERTPID_TRUSTED_PROXIES": "127.0.0.1",
        "EXPERTPID_INSTRUCTOR_TOKEN": token,
        "EXPERTPID_SCENE_VIEW": "true" if scene_view else "false",
        "EXPERTPID_LOG_LEVEL": "info",
        **env,
    }
    replicas = []
    for i, port in enumerate(ports):
        cwd = work / f"replica{i}"
        cwd.mkdir(parents=True, exist_ok=True)
        replicas.append(Replica(i, port, {**common, "EXPERTPID_REPLICA_INDEX": str(i)}, cwd))
    nginx = Nginx(work / "nginx", free_port(), [f"127.0.0.1:{p}" for p in ports])
    try:
        for r in replicas:
            r.start()
        for r in replicas:
            r.wait_ready()
        nginx.start()
        yield Topology(replicas, nginx, token)
    finally:
        nginx.stop()
        for r in replicas:
            r.stop()
        if own:
            shutil.rmtree(work, ignore_errors=True)


class ThrowawayPostgres:
    """A PostgreSQL server of Debian's package in a temporary directory, on a free port of
    loopback, for as long as the `with` lasts (as .ci/postgres.sh starts one for CI). As
    root it runs as the `postgres` user."""

    def __init__(self) -> None:
        bins = sorted(Path("/usr/lib/postgresql").glob("*/bin/initdb"))
        if not bins:
            raise RuntimeError("no PostgreSQL server here (apt-get install postgresql)")
        self.bin = bins[-1].parent
        self.dir = Path(tempfile.mkdtemp(prefix="expertpid-pg-"))
        self.port = free_port()
        self.url = f"postgresql://postgres@127.0.0.1:{self.port}/expertpid"

    def _run(self, *args: str) -> None:
        prefix = ["runuser", "-u", "postgres", "--"] if os.geteuid() == 0 else []
        subprocess.run([*prefix, *args], check=True, capture_output=True)

    def __enter__(self) -> ThrowawayPostgres:
        if os.geteuid() == 0:
            shutil.chown(self.dir, "postgres")
        self._run(str(self.bin / "initdb"), "-D", str(self.dir / "data"), "-A", "trust",
                  "-U", "postgres")  # fmt: skip
        self._run(str(self.bin / "pg_ctl"), "-D", str(self.dir / "data"), "-l",
                  str(self.dir / "server.log"), "-w", "-o",
                  f"-c listen_addresses=127.0.0.1 -c port={self.port} "
                  f"-c unix_socket_directories={self.dir}", "start")  # fmt: skip
        self._run(str(self.bin / "createdb"), "-h", "127.0.0.1", "-p", str(self.port), "-U",
                  "postgres", "expertpid")  # fmt: skip
        return self

    def __exit__(self, *exc: Any) -> None:
        try:
            self._run(str(self.bin / "pg_ctl"), "-D", str(self.dir / "data"), "-m", "fast",
                      "-w", "stop")  # fmt: skip
        finally:
            shutil.rmtree(self.dir, ignore_errors=True)


# --- what the smoke and the test check through nginx -----------------------------------------


def spread_sessions(topo: Topology, max_clients: int = 60) -> list[tuple[httpx.Client, dict]]:
    """One session for each of new browsers, until every replica holds one; each lands
    where nginx's hash of its id points (app.replicas.upstream_index)."""
    from app.replicas import upstream_index

    made: list[tuple[httpx.Client, dict]] = []
    held: set[int] = set()
    n = len(topo.replicas)
    while len(held) < n:
        assert len(made) < max_clients, f"{len(made)} sessions, all on replicas {sorted(held)}"
        c = topo.browser()
        r = c.post("/api/sessions", json={"scenario": "circle"})
        assert r.status_code == 201, r.text
        s = r.json()
        where = topo.holder(s["id"])
        assert where == upstream_index(s["id"], n), (s["id"], where)
        s["replica"] = where
        made.append((c, s))
        held.add(where)
    return made


def telemetry_frames(topo: Topology, client: httpx.Client, session: dict, seconds: float) -> int:
    """Start the session through nginx and count the telemetry frames its websocket (opened
    through nginx, with the page's Origin and cookie) carries for `seconds`."""
    import json

    from websockets.sync.client import connect

    assert client.post(f"/api/sessions/{session['id']}/start").status_code == 200
    url = topo.base_url.replace("http://", "ws://") + session["telemetry_url"]
    cookie = "; ".join(f"{k}={v}" for k, v in client.cookies.items())
    frames = 0
    with connect(url, additional_headers={"Origin": topo.base_url, "Cookie": cookie},
                 open_timeout=10) as ws:  # fmt: skip
        end = time.monotonic() + seconds
        while (left := end - time.monotonic()) > 0:
            try:
                message = ws.recv(timeout=left)
            except TimeoutError:
                break
            if json.loads(message).get("type") == "frame":
                frames += 1
    return frames


def view_messages(topo: Topology, client: httpx.Client, session: dict) -> tuple[int, str]:
    """The session's 3D view through nginx: its page (with its CSP), then its websocket;
    the number of scene messages viser sends a new viewer, and the page's CSP."""
    from test_view import WireClient, wait_until

    page = client.get(session["viewer_url"])
    assert page.status_code == 200 and page.headers["content-type"].startswith("text/html")
    ws_url = topo.base_url.replace("http://", "ws://") + session["viewer_url"].rstrip("/")
    viewer = WireClient(ws_url)
    try:
        wait_until(lambda: len(viewer.snapshot()) > 10, "the scene through nginx")
        return len(viewer.snapshot()), page.headers["content-security-policy"]
    finally:
        viewer.close()
