"""What an adversarial client tries against a real `expertpid serve` process: bodies built to
make the answer or the validation huge, while the event loop must keep answering."""

from __future__ import annotations

import json
import socket
import threading
import time
from pathlib import Path

import httpx
import pytest
from library_support import ServerProcess, server_factory  # noqa: F401  (fixture)

import kb
from kb.document import MAX_PROBLEMS

pytestmark = pytest.mark.slow


def table1() -> dict:
    return kb.default_document().model_dump(mode="json")


def peak_rss_mb(server: ServerProcess) -> float:
    assert server.proc is not None
    for line in Path(f"/proc/{server.proc.pid}/status").read_text().splitlines():
        if line.startswith("VmHWM:"):
            return int(line.split()[1]) / 1024
    raise AssertionError("no VmHWM")


HUGE_BODIES = {
    "349,000 empty cells": {**table1(), "rules": [[{}] * 349_000]},
    "1000 x 1000 table": {**table1(), "rules": [[{}] * 1000] * 1000},
    "100,000 unknown fields": {**table1(), **{f"k{i}": 0 for i in range(100_000)}},
    "a problem in every cell of 17 x 17": {
        **table1(),
        "distance_thresholds_m": [float(i + 1) for i in range(16)],
        "distance_boundaries": ["below"] * 16,
        "angle_thresholds_deg": [float(10 * i + 5) for i in range(16)],
        "angle_boundaries": ["below"] * 16,
        "rules": [[{"angular": {"kp": "x" * 40}, "linear": {}, "z": 1}] * 17] * 17,
    },
}


def test_huge_bodies_get_a_short_answer_in_bounded_memory_and_health_keeps_answering(
    server_factory: list[ServerProcess],  # noqa: F811
    tmp_path: Path,
) -> None:
    server = ServerProcess(
        f"sqlite:///{tmp_path / 'kb.db'}", tmp_path, {"EXPERTPID_MAX_BODY_BYTES": str(8 << 20)}
    ).start()
    server_factory.append(server)
    bodies = [json.dumps(b).encode() for b in HUGE_BODIES.values()]
    with httpx.Client(base_url=server.base_url, timeout=60) as c:
        assert c.get("/api/health").status_code == 200
        before_mb = peak_rss_mb(server)
        answers: list[httpx.Response] = []
        latencies: list[float] = []
        done = threading.Event()

        def post(body: bytes) -> None:
            with httpx.Client(base_url=server.base_url, timeout=60) as own:
                for _ in range(3):
                    answers.append(
                        own.post(
                            "/api/kbs", content=body, headers={"content-type": "application/json"}
                        )
                    )

        def probe() -> None:
            with httpx.Client(base_url=server.base_url, timeout=60) as own:
                while not done.is_set():
                    t = time.perf_counter()
                    assert own.get("/api/health").status_code == 200
                    latencies.append(time.perf_counter() - t)
                    time.sleep(0.02)

        prober = threading.Thread(target=probe)
        prober.start()
        posters = [threading.Thread(target=post, args=(b,)) for b in bodies]
        for t in posters:
            t.start()
        for t in posters:
            t.join()
        done.set()
        prober.join()
        for r in answers:
            assert r.status_code == 422, r.text[:300]
            assert len(r.content) < 20_000
            problems = r.json()["problems"]
            assert len(problems) <= MAX_PROBLEMS + 1
        assert any("more problems not listed" in r.text for r in answers)
        assert max(latencies) < 2.0, sorted(latencies)[-5:]  # 16-25 s when validated on the loop
        grown_mb = peak_rss_mb(server) - before_mb
        assert grown_mb < 150, grown_mb  # 700 MB and more when every cell was validated
        assert [i["id"] for i in c.get("/api/kbs").json()["items"]] == ["default"]
        print(
            f"\n{len(answers)} huge bodies refused; health: median "
            f"{sorted(latencies)[len(latencies) // 2] * 1000:.0f} ms, max "
            f"{max(latencies) * 1000:.0f} ms over {len(latencies)} probes; "
            f"server peak memory grew {grown_mb:.0f} MB"
        )
    server.stop()


def connect(server: ServerProcess) -> socket.socket:
    host, port = server.base_url.removeprefix("http://").split(":")
    s = socket.create_connection((host, int(port)), timeout=30)
    return s


def read_until_closed(s: socket.socket, timeout_s: float) -> tuple[bytes, float]:
    """What the server sends until it closes the connection, and when it closed it."""
    t0 = time.monotonic()
    s.settimeout(timeout_s)
    data = b""
    while True:
        chunk = s.recv(65536)
        if not chunk:
            return data, time.monotonic() - t0
        data += chunk


def guarded_server(factory: list[ServerProcess], tmp_path: Path, **env: str) -> ServerProcess:
    settings = {
        "EXPERTPID_HEADER_TIMEOUT_S": "1",
        "EXPERTPID_BODY_TIMEOUT_S": "1.5",
        "EXPERTPID_MAX_CONNECTIONS": "40",
        **env,
    }
    server = ServerProcess(f"sqlite:///{tmp_path / 'kb.db'}", tmp_path, settings).start()
    factory.append(server)
    return server


STALLS = {
    "sends nothing": (b"", b""),
    "half its headers": (b"GET /api/health HTTP/1.1\r\nHost: 127.0.0.1\r\n", b"408"),
    "a body it never sends": (
        b"POST /api/kbs HTTP/1.1\r\nHost: 127.0.0.1\r\nContent-Type: application/json\r\n"
        b'Content-Length: 1000\r\n\r\n{"name":',
        b"408",
    ),
    "idles after a response": (b"GET /api/health HTTP/1.1\r\nHost: 127.0.0.1\r\n\r\n", b"200"),
}


def test_a_connection_whose_request_does_not_arrive_is_closed_in_bounded_time(
    server_factory: list[ServerProcess],  # noqa: F811
    tmp_path: Path,
) -> None:
    server = guarded_server(server_factory, tmp_path)
    sockets = {}
    for name, (sent, _) in STALLS.items():
        sockets[name] = connect(server)
        sockets[name].sendall(sent)
    for name, (_, answer) in STALLS.items():
        data, after_s = read_until_closed(sockets[name], timeout_s=20)
        assert after_s < 10, (name, after_s)
        if answer:
            assert data.startswith(b"HTTP/1.1 " + answer), (name, data[:80])
        else:
            assert data == b"", (name, data[:80])
        sockets[name].close()
    assert httpx.get(server.base_url + "/api/health").status_code == 200
    server.stop()
    log = "".join(server.log)
    assert log.count("request headers did not arrive within 1 s") == 1, log
    assert log.count("request body did not arrive within 1.5 s") == 1, log


def test_idle_connections_cannot_lock_the_server_out(
    server_factory: list[ServerProcess],  # noqa: F811
    tmp_path: Path,
) -> None:
    """Five times the connection bound of idle connections: the server keeps answering (the
    idle ones are closed first), holds no more files than the bound allows, logs once."""
    server = guarded_server(server_factory, tmp_path, EXPERTPID_HEADER_TIMEOUT_S="60")
    assert server.proc is not None
    idle = [connect(server) for _ in range(200)]
    for s in idle[:100]:
        s.sendall(b"GET /api/health HTTP/1.1\r\n")  # half a request
    time.sleep(0.5)  # let the server accept them all
    t = time.perf_counter()
    r = httpx.get(server.base_url + "/api/health", timeout=10)
    assert r.status_code == 200 and time.perf_counter() - t < 2
    open_files = len(list(Path(f"/proc/{server.proc.pid}/fd").iterdir()))
    assert open_files < 40 + 64, open_files
    closed = 0
    for s in idle:
        s.settimeout(0.01)
        try:
            closed += s.recv(1) == b""
        except ConnectionResetError:  # closed with the half request unread
            closed += 1
        except TimeoutError:  # still open
            pass
        s.close()
    assert closed >= 200 - 40
    server.stop()
    log = "".join(server.log)
    assert log.count("closed the one idle longest") == 1, log
    assert "Too many open files" not in log


def test_when_every_connection_is_busy_a_new_one_gets_503(
    server_factory: list[ServerProcess],  # noqa: F811
    tmp_path: Path,
) -> None:
    server = guarded_server(server_factory, tmp_path, EXPERTPID_BODY_TIMEOUT_S="3")
    busy = []
    for _ in range(40):  # each announces a body and sends it slowly: busy, not idle
        s = connect(server)
        s.sendall(b"POST /api/kbs HTTP/1.1\r\nHost: 127.0.0.1\r\nContent-Length: 100\r\n\r\n{")
        busy.append(s)
    time.sleep(0.5)
    refused = connect(server)
    refused.sendall(b"GET /api/health HTTP/1.1\r\nHost: 127.0.0.1\r\n\r\n")
    data, _ = read_until_closed(refused, timeout_s=10)
    assert data.startswith(b"HTTP/1.1 503"), data[:80]
    for s in busy:  # the body deadline frees them
        data, after_s = read_until_closed(s, timeout_s=20)
        assert data.startswith(b"HTTP/1.1 408") and after_s < 10
        s.close()
    assert httpx.get(server.base_url + "/api/health").status_code == 200
    server.stop()
    assert "".join(server.log).count("all busy: refused a new one with 503") == 1


def test_the_connection_bound_stays_below_the_open_file_limit(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    import resource

    from app.server import FILES_IN_RESERVE, connection_bounds
    from app.settings import Settings

    monkeypatch.setattr(resource, "getrlimit", lambda _which: (1024, 4096))
    # Above the limit, HTTP connections and websockets share what the files allow, in the
    # proportion of their settings (5000:1000 of 1024 - 64 files: 800 and 160).
    http, ws = connection_bounds(Settings(max_connections=5000, max_websockets=1000))
    assert http + ws == 1024 - FILES_IN_RESERVE
    assert (http, ws) == (5000 * 960 // 6000, 960 - 5000 * 960 // 6000)
    assert connection_bounds(Settings(max_connections=100, max_websockets=50)) == (100, 50)
