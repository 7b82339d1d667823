"""Telemetry to many clients: several watch one session; a client that never reads is
dropped without slowing the loop or the others; one that leaves leaves nothing behind; idle
sessions expire, watched ones do not."""

from __future__ import annotations

import base64
import json
import os
import socket
import time
from pathlib import Path

import pytest
from live_support import FakeClock, LiveServer
from websockets.exceptions import InvalidStatus
from websockets.sync.client import connect

import kb
from app.live.sessions import KnowledgeBase, SessionLimit, SessionManager
from app.options import RunOptions

pytestmark = pytest.mark.slow


def raw_websocket(host: str, port: int, path: str) -> socket.socket:
    """A websocket opened by hand with a tiny receive buffer, that will never be read."""
    sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
    sock.connect((host, port))
    key = base64.b64encode(os.urandom(16)).decode()
    sock.sendall(
        f"GET {path} HTTP/1.1\r\nHost: {host}:{port}\r\nUpgrade: websocket\r\n"
        f"Connection: Upgrade\r\nSec-WebSocket-Key: {key}\r\nSec-WebSocket-Version: 13\r\n\r\n"
        .encode()
    )  # fmt: skip
    assert sock.recv(4096).startswith(b"HTTP/1.1 101")
    return sock


def test_a_client_that_never_reads_is_dropped_and_the_others_run_on(tmp_path: Path) -> None:
    with LiveServer(tmp_path, send_buffer=8192, telemetry_stall_s=1.0) as srv:
        with srv.client() as http:
            sid = http.post("/api/sessions", json={"scenario": "circle"}).json()["id"]
            http.post(f"/api/sessions/{sid}/start")
        port = int(srv.base_url.rsplit(":", 1)[1])
        stuck = raw_websocket("127.0.0.1", port, f"/api/sessions/{sid}/telemetry")
        hub = srv.app.state.hub
        with (
            connect(f"{srv.ws_url}/api/sessions/{sid}/telemetry") as a,
            connect(f"{srv.ws_url}/api/sessions/{sid}/telemetry") as b,
        ):
            deadline = time.monotonic() + 60
            first = json.loads(a.recv(timeout=10))
            wall0 = time.monotonic()
            frames_a = frames_b = 0
            while hub.stats()["clients_dropped"] == 0 or hub.count(sid) > 2:
                assert time.monotonic() < deadline, "the stuck client was never dropped"
                frames_a += json.loads(a.recv(timeout=10))["type"] == "frame"
                frames_b += json.loads(b.recv(timeout=10))["type"] == "frame"
            assert hub.count(sid) == 2  # the two that read are still served
            t = json.loads(a.recv(timeout=10))["t"]
            while (msg := json.loads(b.recv(timeout=10)))["t"] < t + 0.5:
                pass
            assert msg["state"] == "running" and frames_a > 50 and frames_b > 50
            # The loop kept real time meanwhile (loosely: this machine is shared).
            assert msg["t"] - first["t"] > 0.5 * (time.monotonic() - wall0)
        stuck.close()
        deadline = time.monotonic() + 10
        while hub.count(sid) or srv.manager.sessions[sid].watchers:
            assert time.monotonic() < deadline, "a client that left left something behind"
            time.sleep(0.01)
        assert hub.clients == {}


def table1() -> KnowledgeBase:
    return KnowledgeBase(kb.default_document().to_table(), "Table 1", "default", 1)


def test_idle_sessions_expire_and_watched_ones_do_not() -> None:
    clock = FakeClock()
    m = SessionManager(0.02, idle_s=60.0, max_sessions=2, clock=clock)
    idle, _ = m.create(RunOptions(), 1.0, table1())
    watched, _ = m.create(RunOptions(), 1.0, table1())
    watched.watchers = 1
    with pytest.raises(SessionLimit) as full:
        m.create(RunOptions(), 1.0, table1())
    assert full.value.retry_after_s == 60
    m.tick()
    clock.advance(30.0)
    m.housekeeping()
    m.read(idle.id)  # a request keeps a session alive
    clock.advance(59.0)
    m.housekeeping()
    m.tick()
    assert set(m.sessions) == {idle.id, watched.id}
    clock.advance(2.0)
    m.housekeeping()
    m.tick()
    assert set(m.sessions) == {watched.id} and set(m.snapshot().sessions) == {watched.id}
    assert len(m.world.pool.slots) == 1  # its slot is free again
    m.create(RunOptions(), 1.0, table1())


def test_clients_beyond_the_limit_of_a_session_are_refused(tmp_path: Path) -> None:
    with LiveServer(tmp_path, max_clients_per_session=1) as srv, srv.client() as http:
        sid = http.post("/api/sessions").json()["id"]
        url = f"{srv.ws_url}/api/sessions/{sid}/telemetry"
        with connect(url) as first:
            assert json.loads(first.recv(timeout=10))["type"] == "frame"
            with pytest.raises(InvalidStatus) as refused:
                connect(url)
            assert refused.value.response.status_code == 429
