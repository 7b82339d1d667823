"""Limits that protect a shared server, each refused with a clear 4xx and each set by an
EXPERTPID_* variable: the session cap, the body size, websocket clients per session, and
per-address rates of session creation and exercise checks (429 with Retry-After); their
defaults let a class of 60 behind one NAT work from one address."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from fastapi.testclient import TestClient
from live_support import FakeClock, LiveServer
from websockets.exceptions import InvalidStatus
from websockets.sync.client import connect

import kb
from app.main import create_app
from app.ratelimit import TokenBucket
from app.settings import Settings

TOKEN = "limits-token"


def make_client(tmp_path: Path, **settings: Any) -> TestClient:
    base = {"db_url": f"sqlite:///{tmp_path / 'lib.db'}", "scene_view": False}
    return TestClient(create_app(Settings(**{**base, **settings})))


@pytest.fixture
def client_factory(tmp_path: Path) -> Iterator[Any]:
    opened: list[TestClient] = []

    def make(**settings: Any) -> TestClient:
        c = make_client(tmp_path, **settings)
        c.__enter__()
        opened.append(c)
        return c

    yield make
    for c in opened:
        c.__exit__(None, None, None)


def test_the_session_cap_is_429_with_retry_after(client_factory: Any) -> None:
    c = client_factory(max_sessions=2)
    assert [c.post("/api/sessions").status_code for _ in range(2)] == [201, 201]
    r = c.post("/api/sessions")
    assert r.status_code == 429 and int(r.headers["retry-after"]) >= 1
    assert "2 live sessions" in r.json()["detail"]


def test_a_body_above_the_limit_is_413(client_factory: Any) -> None:
    c = client_factory(max_body_bytes=4096)
    big = {"document": {"description": "x" * 5000}, "student": "Ada"}
    r = c.post("/api/exercises/hand-over/check", json=big)
    assert r.status_code == 413 and "4096 bytes" in r.json()["detail"]
    sid = c.post("/api/sessions").json()["id"]
    assert c.put(f"/api/sessions/{sid}/kb", json=big["document"]).status_code == 413


def test_session_creation_per_address_is_429_with_retry_after(client_factory: Any) -> None:
    c = client_factory(session_burst=3, session_rate_per_min=6)
    assert [c.post("/api/sessions").status_code for _ in range(3)] == [201] * 3
    r = c.post("/api/sessions")
    assert r.status_code == 429
    assert 1 <= int(r.headers["retry-after"]) <= 10  # one token every 10 s
    assert "EXPERTPID_SESSION_RATE_PER_MIN" in r.json()["detail"]
    assert len(c.app.state.live.sessions) == 3  # type: ignore[attr-defined]


def test_the_instructor_is_not_rate_limited(client_factory: Any) -> None:
    c = client_factory(session_burst=1, session_rate_per_min=1, instructor_token=TOKEN)
    assert c.post("/api/sessions").status_code == 201
    assert c.post("/api/sessions").status_code == 429
    auth = {"Authorization": f"Bearer {TOKEN}"}
    assert c.post("/api/sessions", headers=auth).status_code == 201
    assert c.post("/api/sessions", headers={"Authorization": "Bearer nope"}).status_code == 429


def test_exercise_checks_per_address_are_429_with_retry_after(client_factory: Any) -> None:
    c = client_factory(check_burst=2, check_rate_per_min=2)
    doc = kb.default_document().model_dump(mode="json")
    for _ in range(2):
        assert c.post("/api/exercises/hand-over/check", json={"document": doc}).status_code == 200
    r = c.post("/api/exercises/hand-over/check", json={"document": doc})
    assert r.status_code == 429 and 1 <= int(r.headers["retry-after"]) <= 30
    assert "exercise checks" in r.json()["detail"]
    # The other limits are separate buckets: sessions can still be made.
    assert c.post("/api/sessions").status_code == 201


@pytest.mark.slow
def test_websocket_clients_per_session_are_capped(tmp_path: Path) -> None:
    with LiveServer(tmp_path, max_clients_per_session=2) as srv, srv.client() as http:
        sid = http.post("/api/sessions").json()["id"]
        url = f"{srv.ws_url}/api/sessions/{sid}/telemetry"
        with connect(url, open_timeout=10), connect(url, open_timeout=10):
            with pytest.raises(InvalidStatus) as refused:
                connect(url, open_timeout=10)
            assert refused.value.response.status_code == 429
            assert b"too many clients" in refused.value.response.body


# --- the token bucket ---------------------------------------------------------------------


def test_a_bucket_refills_at_its_rate_and_each_address_has_its_own() -> None:
    clock = FakeClock()
    bucket = TokenBucket(rate_per_s=0.5, burst=2, clock=clock)
    assert [bucket.take("a"), bucket.take("a")] == [0.0, 0.0]
    assert bucket.take("a") == pytest.approx(2.0)  # one token every 2 s
    assert bucket.take("b") == 0.0
    clock.advance(1.0)
    assert bucket.take("a") == pytest.approx(1.0)  # refused: half a token so far
    clock.advance(1.0)
    assert bucket.take("a") == 0.0
    clock.advance(100.0)
    assert [bucket.take("a") for _ in range(3)][:2] == [0.0, 0.0]  # never above the burst


def test_the_bucket_table_is_bounded() -> None:
    clock = FakeClock()
    bucket = TokenBucket(rate_per_s=1.0, burst=5, clock=clock, max_clients=100)
    for i in range(1000):
        bucket.take(f"10.0.{i // 256}.{i % 256}")
        clock.advance(0.001)
    assert len(bucket) <= 100


@pytest.mark.parametrize(
    ("rate", "burst"), [("session_rate_per_min", "session_burst"),
                        ("check_rate_per_min", "check_burst")],
)  # fmt: skip
def test_the_defaults_let_a_class_of_60_work_from_one_address(rate: str, burst: str) -> None:
    """60 students behind one NAT: each starts at the same moment, then keeps on at one
    request every 30 s (a reload, a check), for an hour."""
    settings = Settings()
    clock = FakeClock()
    bucket = TokenBucket(getattr(settings, rate) / 60.0, getattr(settings, burst), clock=clock)
    assert all(bucket.take("nat") == 0.0 for _ in range(60))
    for _ in range(120):  # an hour in steps of 30 s, 60 requests each
        clock.advance(30.0)
        assert all(bucket.take("nat") == 0.0 for _ in range(60))
    assert Settings().max_sessions >= 60
    assert Settings().max_clients_per_session >= 2  # the student and the instructor watch


def test_each_limit_is_an_environment_variable(monkeypatch: pytest.MonkeyPatch) -> None:
    values = {
        "EXPERTPID_MAX_SESSIONS": ("max_sessions", 7),
        "EXPERTPID_MAX_BODY_BYTES": ("max_body_bytes", 4096),
        "EXPERTPID_MAX_CLIENTS_PER_SESSION": ("max_clients_per_session", 3),
        "EXPERTPID_SESSION_RATE_PER_MIN": ("session_rate_per_min", 5.0),
        "EXPERTPID_SESSION_BURST": ("session_burst", 9),
        "EXPERTPID_CHECK_RATE_PER_MIN": ("check_rate_per_min", 11.0),
        "EXPERTPID_CHECK_BURST": ("check_burst", 13),
    }
    for env, (_, value) in values.items():
        monkeypatch.setenv(env, str(value))
    settings = Settings()
    for field, value in values.values():
        assert getattr(settings, field) == value
