"""Nothing stored can break a read: what the library accepts compiles (5e-324 deg is refused
naming the threshold, and nothing stored changes), a document stored broken by hand makes a
session start a 4xx naming the field (never a 500), version numbers are bounded like the
store's column, settings out of range stop the server at start, objective weights whose sum
is not finite are refused, every 500 closes its connection, and an echoed value is cut."""

from __future__ import annotations

import asyncio
import json
import math
import socket
import threading
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from fastapi.testclient import TestClient
from pydantic import ValidationError
from sqlalchemy import create_engine, text

import kb
from app.cli import main as cli_main
from app.main import create_app
from app.settings import ENV_PREFIX, Settings
from kb.problems import MAX_LINE
from kb.store import MAX_VERSION

TINY = 5e-324  # a float in (0, 180) deg that is 0 rad once converted


def table1() -> dict[str, Any]:
    return kb.default_document().model_dump(mode="json")


def tiny_threshold() -> dict[str, Any]:
    doc = table1()
    doc["angle_thresholds_deg"][0] = TINY
    return doc


@pytest.fixture
def db_file(tmp_path: Path) -> Path:
    return tmp_path / "lib.db"


@pytest.fixture
def client(db_file: Path, tmp_path: Path) -> Iterator[TestClient]:
    app = create_app(Settings(db_url=f"sqlite:///{db_file}", data_dir=tmp_path, scene_view=False))
    with TestClient(app) as c:
        yield c


def test_a_threshold_that_compiles_to_zero_is_refused_naming_it_and_nothing_changes(
    client: TestClient,
) -> None:
    before = client.get("/api/kbs/default")
    r = client.post("/api/kbs", json={**tiny_threshold(), "id": "tiny"})
    assert r.status_code == 422
    assert r.json()["problems"][0].startswith("angle_thresholds_deg[0]:"), r.json()
    put = client.put("/api/kbs/default", json=tiny_threshold(),
                     headers={"If-Match": before.headers["etag"]})  # fmt: skip
    assert put.status_code == 422
    assert put.json()["problems"][0].startswith("angle_thresholds_deg[0]:")
    assert client.get("/api/kbs/tiny").status_code == 404
    after = client.get("/api/kbs/default")
    assert after.headers["etag"] == before.headers["etag"] and after.json() == before.json()
    assert len(client.get("/api/kbs/default/versions").json()["items"]) == 1
    sid = client.post("/api/sessions", json={}).json()["id"]
    draft = client.put(f"/api/sessions/{sid}/kb", json=tiny_threshold())
    assert draft.status_code == 422 and "angle_thresholds_deg[0]" in draft.json()["problems"][0]


def test_the_cli_refuses_a_threshold_that_compiles_to_zero_with_exit_2(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    path = tmp_path / "tiny.json"
    path.write_text(json.dumps(tiny_threshold()))
    assert cli_main(["run", "--kb", str(path), "--duration", "1"]) == 2
    err = capsys.readouterr().err
    assert "angle_thresholds_deg[0]" in err and "Traceback" not in err


def test_a_default_stored_broken_makes_a_session_start_a_4xx_naming_the_field(
    db_file: Path, tmp_path: Path
) -> None:
    url = f"sqlite:///{db_file}"
    with TestClient(create_app(Settings(db_url=url, data_dir=tmp_path, scene_view=False))) as c:
        assert c.get("/api/kbs/default").status_code == 200  # seeded
    engine = create_engine(url)  # written by hand, as an older release or an editor might
    with engine.begin() as conn:
        conn.execute(text("UPDATE kb_versions SET document = :d WHERE kb_id = 'default'"),
                     {"d": json.dumps(tiny_threshold())})  # fmt: skip
    engine.dispose()
    app = create_app(Settings(db_url=url, data_dir=tmp_path, scene_view=False))
    with TestClient(app, raise_server_exceptions=False) as c:
        r = c.post("/api/sessions", json={})
        assert 400 <= r.status_code < 500, r.text
        assert any("angle_thresholds_deg[0]" in p for p in r.json()["problems"]), r.json()
        read = c.get("/api/kbs/default")
        assert 400 <= read.status_code < 500
        assert "angle_thresholds_deg[0]" in read.json()["problems"][0]


@pytest.mark.parametrize("version", [MAX_VERSION + 1, 2**63, 2**64, 10**30])
def test_a_version_beyond_the_stores_column_is_a_422(client: TestClient, version: int) -> None:
    r = client.get(f"/api/kbs/default/versions/{version}")
    assert r.status_code == 422 and r.json()["problems"][0].startswith("n (path parameter):")
    sid = client.post("/api/sessions", json={}).json()["id"]
    put = client.put(f"/api/sessions/{sid}/kb", json={"kb_id": "default", "version": version})
    assert put.status_code == 422 and put.json()["problems"][0].startswith("version:")
    restore = client.post(f"/api/kbs/default/versions/{version}/restore",
                          headers={"If-Match": "*"})  # fmt: skip
    assert restore.status_code == 422
    assert len(client.get("/api/kbs/default/versions").json()["items"]) == 1


NUMERIC_SETTINGS = [n for n, f in Settings.model_fields.items() if f.annotation in (int, float)]


@pytest.mark.parametrize("name", NUMERIC_SETTINGS)
@pytest.mark.parametrize("value", ["inf", "-inf", "nan", "1e300"])
def test_a_setting_not_finite_or_out_of_range_is_refused_naming_it(
    name: str, value: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv(ENV_PREFIX + name.upper(), value)
    with pytest.raises(ValidationError) as caught:
        Settings()
    assert [e["loc"] for e in caught.value.errors()] == [(name,)]


def test_serve_with_an_infinite_idle_time_stops_at_start_with_a_clear_message(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str], tmp_path: Path
) -> None:
    monkeypatch.setenv("EXPERTPID_SESSION_IDLE_S", "inf")
    monkeypatch.setenv("EXPERTPID_DATA_DIR", str(tmp_path))
    assert cli_main(["serve", "--port", "0"]) == 2
    err = capsys.readouterr().err
    assert "EXPERTPID_SESSION_IDLE_S: must be a finite number" in err
    assert not (tmp_path / "expertpid.db").exists()  # nothing started


HUGE_WEIGHTS = {"average": 1e308, "time": 1e308}  # each finite, their sum not


def test_weights_whose_sum_is_not_finite_are_refused_over_rest(client: TestClient) -> None:
    assert math.isinf(sum(HUGE_WEIGHTS.values()))
    r = client.post("/api/tune", json={"scenarios": ["rear"], "budget": 4, "store": True,
                                       "objective": HUGE_WEIGHTS})  # fmt: skip
    assert r.status_code == 422
    assert r.json()["problems"] == ["objective: the weights' sum must be finite (got inf)"]
    assert len(client.get("/api/kbs/default/versions").json()["items"]) == 1


def test_weights_whose_sum_is_not_finite_are_refused_by_the_cli(
    capsys: pytest.CaptureFixture[str],
) -> None:
    text_ = ",".join(f"{k}={v!r}" for k, v in HUGE_WEIGHTS.items())
    assert cli_main(["tune", "--objective", text_, "--budget", "4"]) == 2
    assert "--objective: the weights' sum must be finite" in capsys.readouterr().err


@pytest.mark.parametrize("where", ["/api/compare", "/api/kbs"])
def test_an_echoed_value_is_cut_to_a_few_hundred_characters(client: TestClient,
                                                            where: str) -> None:  # fmt: skip
    body = {"x" * 100_000: 1} if where == "/api/compare" else {**table1(), "y" * 100_000: 1}
    r = client.post(where, json=body)
    assert r.status_code == 422
    problems = r.json()["problems"]
    assert problems and all(len(p) <= MAX_LINE for p in problems)
    assert "more characters" in problems[0]
    assert len(r.content) < 4 * MAX_LINE


def _serve(app: Any) -> tuple[Any, int, threading.Thread]:
    import uvicorn

    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]
    server = uvicorn.Server(uvicorn.Config(app, host="127.0.0.1", port=port, log_level="critical"))
    thread = threading.Thread(target=lambda: asyncio.run(server.serve()), daemon=True)
    thread.start()
    for _ in range(2000):
        if server.started:
            break
        threading.Event().wait(0.01)
    assert server.started
    return server, port, thread


def test_a_500_closes_its_connection(tmp_path: Path) -> None:
    app = create_app(Settings(db_url=f"sqlite:///{tmp_path / 'lib.db'}", data_dir=tmp_path,
                              scene_view=False))  # fmt: skip

    def broken() -> None:
        raise RuntimeError("a bug")

    app.add_api_route("/api/broken", broken)
    server, port, thread = _serve(app)
    try:
        with socket.create_connection(("127.0.0.1", port), timeout=10) as s:
            # Two requests on one keep-alive connection: the 500 ends it, the health check
            # after it is never answered on this connection.
            s.sendall(b"GET /api/broken HTTP/1.1\r\nHost: 127.0.0.1\r\n\r\n"
                      b"GET /api/health HTTP/1.1\r\nHost: 127.0.0.1\r\n\r\n")  # fmt: skip
            answer = b""
            while chunk := s.recv(65536):
                answer += chunk
        head, _, body = answer.partition(b"\r\n\r\n")
        assert head.startswith(b"HTTP/1.1 500")
        assert b"connection: close" in head.lower()
        assert json.loads(body)["problems"] == [
            "(server): an unexpected error, logged on the server"
        ]
        assert answer.count(b"HTTP/1.1 ") == 1
    finally:
        server.should_exit = True
        thread.join(10)
