"""Websockets that stay open, against a real server configured as `expertpid serve` runs it:
a telemetry socket and a 3D-view socket held past every timer of the server, each 10 s
carrying its frames; 1,000 websockets from one client leave other clients' HTTP and
websockets working."""

from __future__ import annotations

import base64
import json
import os
import socket
import threading
import time
from pathlib import Path

import httpx
import pytest
from live_support import LiveServer, ServedProcess
from test_view import SUBPROTOCOL, decode_window, send_message
from websockets.exceptions import ConnectionClosed
from websockets.sync.client import connect

HOLD_S = 120.0
WINDOW_S = 10.0
SETTLE_S = 2.0  # frames are counted from this long after the sockets open


class Arrivals:
    """When each frame of one socket arrived, and how the socket ended (None: open)."""

    def __init__(self) -> None:
        self.times: list[float] = []
        self.closed: str | None = None

    def windows(self, start: float, end: float) -> list[int]:
        """Frames in each whole WINDOW_S from start to end."""
        n = int((end - start) // WINDOW_S)
        counts = [0] * n
        for t in self.times:
            i = int((t - start) // WINDOW_S)
            if 0 <= i < n:
                counts[i] += 1
        return counts


def hold_telemetry(url: str, until: float, out: Arrivals) -> None:
    try:
        with connect(url, open_timeout=10) as ws:
            while time.monotonic() < until:
                msg = json.loads(ws.recv(timeout=10))
                if msg["type"] == "frame":
                    out.times.append(time.monotonic())
    except (ConnectionClosed, TimeoutError, OSError) as exc:
        out.closed = f"{type(exc).__name__}: {exc}"


def hold_view(url: str, until: float, out: Arrivals) -> None:
    """A 3D-view client (viser's wire format): a frame drawn is a new pose of the UGV."""
    from viser import _messages as msgs

    try:
        with connect(url, subprotocols=[SUBPROTOCOL], max_size=None, open_timeout=10) as ws:
            camera = msgs.ViewerCameraMessage(
                wxyz=(1.0, 0.0, 0.0, 0.0), position=(0.0, 0.0, 5.0), fov=1.0, near=0.01,
                far=100.0, image_height=480, image_width=640, look_at=(0.0, 0.0, 0.0),
                up_direction=(0.0, 0.0, 1.0),
            )  # fmt: skip
            send_message(ws, camera)
            while time.monotonic() < until:
                raw = ws.recv(timeout=10)
                assert isinstance(raw, bytes)
                for m in decode_window(raw):
                    if m["type"] == "SetPositionMessage" and m["name"] == "/ugv":
                        out.times.append(time.monotonic())
    except (ConnectionClosed, TimeoutError, OSError) as exc:
        out.closed = f"{type(exc).__name__}: {exc}"


@pytest.mark.slow
def test_a_telemetry_and_a_3d_view_socket_stay_open_past_every_timer(tmp_path: Path) -> None:
    """Both held HOLD_S at once while the header and body deadlines (5 s), the pings (5 s)
    and the stall timer (5 s) each fire many times over: neither is cut, and every 10 s
    window carries at least 95 % of its frames (30 a second)."""
    timers = {"header_timeout_s": 5, "body_timeout_s": 5, "ws_ping_interval_s": 5,
              "ws_ping_timeout_s": 5, "telemetry_stall_s": 5}  # fmt: skip
    with ServedProcess(tmp_path, scene_view="true", **timers) as srv, srv.client() as http:
        s = http.post("/api/sessions", json={"scenario": "circle"}).json()
        sid = s["id"]
        assert http.get(s["viewer_url"]).status_code == 200  # starts the view
        assert http.post(f"/api/sessions/{sid}/start").json()["state"] == "running"
        start = time.monotonic()
        until = start + SETTLE_S + HOLD_S
        telemetry, view = Arrivals(), Arrivals()
        threads = [
            threading.Thread(target=hold_telemetry,
                             args=(f"{srv.ws_url}/api/sessions/{sid}/telemetry", until,
                                   telemetry)),
            threading.Thread(target=hold_view, args=(f"{srv.ws_url}/viser/{sid}", until, view)),
        ]  # fmt: skip
        for t in threads:
            t.start()
        for t in threads:
            t.join(HOLD_S + 60)
        stats = http.get("/api/live/stats", params={"window_s": HOLD_S}).json()
        pub = stats["publisher"]
        drawing = (f"view offered {pub['view_frames_offered']}, drawn {pub['view_frames_drawn']}, "
                   f"dropped {pub['view_frames_dropped']}")  # fmt: skip
        expected = 30 * WINDOW_S  # the default telemetry rate
        for name, got in (("telemetry", telemetry), ("3D view", view)):
            assert got.closed is None, f"the {name} socket was cut: {got.closed}"
            counts = got.windows(start + SETTLE_S, until)
            assert len(counts) == int(HOLD_S // WINDOW_S)
            assert min(counts) >= 0.95 * expected, (name, counts, expected, drawing)
        assert http.get(f"/api/sessions/{sid}").json()["state"] == "running"
        print(f"\nheld {HOLD_S:g} s: telemetry {len(telemetry.times)} frames, 3D view "
              f"{len(view.times)}; tick lateness p99 {stats['lateness_ms']['p99']:.2f} ms, "
              f"missed {stats['window']['missed']}; {drawing}; "
              f"load {os.getloadavg()[0]:.1f}")  # fmt: skip


def _upgrade(port: int, path: str, source: str) -> socket.socket:
    """A websocket opened by hand from the address `source`; its status line read."""
    sock = socket.create_connection(("127.0.0.1", port), timeout=30, source_address=(source, 0))
    key = base64.b64encode(os.urandom(16)).decode()
    sock.sendall(
        f"GET {path} HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\nUpgrade: websocket\r\n"
        f"Connection: Upgrade\r\nSec-WebSocket-Key: {key}\r\nSec-WebSocket-Version: 13\r\n\r\n"
        .encode()
    )  # fmt: skip
    return sock


def _status(sock: socket.socket) -> int:
    head = b""
    while b"\r\n" not in head:
        chunk = sock.recv(4096)
        if not chunk:
            return 0
        head += chunk
    return int(head.split(b" ", 2)[1])


@pytest.mark.slow
def test_a_thousand_websockets_from_one_client_leave_other_clients_working(
    tmp_path: Path,
) -> None:
    share = 200
    # HTTP connections bounded at the share: were websockets counted as HTTP connections, the
    # attacker's open ones would leave no room for anyone's HTTP (503, health included).
    settings = {"websockets_per_client": share, "max_connections": share,
                "max_clients_per_session": 1000}  # fmt: skip
    with LiveServer(tmp_path, **settings) as srv:
        port = int(srv.base_url.rsplit(":", 1)[1])
        with srv.client() as http:
            sid = http.post("/api/sessions").json()["id"]
            other = http.post("/api/sessions", json={"scenario": "circle"}).json()["id"]
        path = f"/api/sessions/{sid}/telemetry"
        attack: list[socket.socket] = []
        statuses: list[int] = []
        try:
            for _ in range(10):  # in bursts of 100; a refused socket is closed at once
                burst = [_upgrade(port, path, "127.0.0.1") for _ in range(100)]
                for sock in burst:
                    statuses.append(_status(sock))
                    if statuses[-1] == 101:
                        attack.append(sock)
                    else:
                        sock.close()
            assert statuses.count(101) == share, statuses.count(101)
            assert statuses.count(429) == 1000 - share
            # Another client (another address) is served, over HTTP and websockets.
            transport = httpx.HTTPTransport(local_address="127.0.0.2")
            with httpx.Client(base_url=srv.base_url, transport=transport, timeout=10) as victim:
                t = time.perf_counter()
                assert victim.get("/api/health").status_code == 200
                health_s = time.perf_counter() - t
                assert victim.post(f"/api/sessions/{other}/start").status_code == 200
            sock = socket.create_connection(("127.0.0.1", port), source_address=("127.0.0.2", 0))
            url = f"{srv.ws_url}/api/sessions/{other}/telemetry"
            with connect(url, sock=sock, open_timeout=10) as ws:
                frames = [json.loads(ws.recv(timeout=10)) for _ in range(30)]
                assert frames[-1]["type"] in ("frame", "event") and frames[-1]["t"] > 0
            # The attacker's own HTTP still works too: websockets are not HTTP connections.
            assert httpx.get(f"{srv.base_url}/api/health", timeout=10).status_code == 200
            print(f"\n1,000 websockets from one address: {share} open, {1000 - share} refused "
                  f"with 429; another client's health in {health_s * 1e3:.0f} ms")  # fmt: skip
        finally:
            for s in attack:
                s.close()
        # Closed websockets give their share back.
        deadline = time.monotonic() + 20
        while True:
            again = _upgrade(port, path, "127.0.0.1")
            code = _status(again)
            again.close()
            if code == 101:
                break
            assert time.monotonic() < deadline, "the closed websockets kept their share"
            time.sleep(0.2)
