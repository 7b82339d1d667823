"""The token rule (app/access.py): with EXPERTPID_INSTRUCTOR_TOKEN set, every write to the
shared library needs `Authorization: Bearer <token>` (401 without, 403 with another one) and
changes nothing when refused; reading, exporting and the students' own sessions stay open;
the list of every session is the instructor's. Without a token the app is open and says so."""

from __future__ import annotations

import logging
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest
from fastapi.testclient import TestClient

import kb
from app.access import token_matches
from app.main import create_app
from app.settings import Settings

TOKEN = "s3cret-instructor-token"
INSTRUCTOR = {"Authorization": f"Bearer {TOKEN}"}
WRONG = {"Authorization": "Bearer not-the-token"}


def table1() -> dict[str, Any]:
    return kb.default_document().model_dump(mode="json")


def make_client(tmp_path: Path, **settings: Any) -> TestClient:
    app = create_app(
        Settings(db_url=f"sqlite:///{tmp_path / 'lib.db'}", scene_view=False, **settings)
    )
    return TestClient(app)


@pytest.fixture
def guarded(tmp_path: Path) -> Iterator[TestClient]:
    with make_client(tmp_path, instructor_token=TOKEN) as c:
        yield c


@pytest.fixture
def open_app(tmp_path: Path) -> Iterator[TestClient]:
    with make_client(tmp_path) as c:
        yield c


def etag(c: TestClient, kb_id: str = "default") -> str:
    return c.get(f"/api/kbs/{kb_id}").headers["etag"]


# Every write to the library, as (name, request maker). Each needs what it needs otherwise
# (If-Match, a body), so that with the token it succeeds.
Write = Callable[[TestClient, dict[str, str]], httpx.Response]
WRITES: dict[str, Write] = {
    "create": lambda c, h: c.post("/api/kbs", json=table1(), headers=h),
    "import": lambda c, h: c.post("/api/kbs/import", json=table1(), headers=h),
    "replace": lambda c, h: c.put(
        "/api/kbs/default", json=table1(), headers={**h, "If-Match": etag(c)}
    ),
    "patch": lambda c, h: c.patch(
        "/api/kbs/default",
        json={"description": "class 2"},
        headers={**h, "If-Match": etag(c), "Content-Type": "application/merge-patch+json"},
    ),
    "restore": lambda c, h: c.post(
        "/api/kbs/default/versions/1/restore", headers={**h, "If-Match": etag(c)}
    ),
    "recreate default": lambda c, h: c.post(
        "/api/kbs/default/recreate", headers={**h, "If-Match": etag(c)}
    ),
    "delete": lambda c, h: c.delete("/api/kbs/default", headers={**h, "If-Match": etag(c)}),
}


def library(c: TestClient) -> list[tuple[str, int]]:
    return [(i["id"], i["version"]) for i in c.get("/api/kbs").json()["items"]]


@pytest.mark.parametrize("write", WRITES, ids=list(WRITES))
def test_a_write_without_the_token_is_401_with_www_authenticate(
    guarded: TestClient, write: str
) -> None:
    before = library(guarded)
    r = WRITES[write](guarded, {})
    assert r.status_code == 401, r.text
    assert r.headers["www-authenticate"].startswith("Bearer")
    assert "instructor token" in r.json()["detail"]
    assert library(guarded) == before


@pytest.mark.parametrize("write", WRITES, ids=list(WRITES))
def test_a_write_with_another_token_is_403(guarded: TestClient, write: str) -> None:
    before = library(guarded)
    r = WRITES[write](guarded, WRONG)
    assert r.status_code == 403, r.text
    assert library(guarded) == before


@pytest.mark.parametrize("write", WRITES, ids=list(WRITES))
def test_a_write_with_the_token_is_done(guarded: TestClient, write: str) -> None:
    r = WRITES[write](guarded, INSTRUCTOR)
    assert r.status_code in (200, 201, 204), r.text


@pytest.mark.parametrize(
    "header",
    [f"Basic {TOKEN}", TOKEN, "Bearer", "Bearer ", f"Bearer {TOKEN}x", f"Bearer {TOKEN[:-1]}"],
)
def test_only_the_exact_bearer_token_counts(guarded: TestClient, header: str) -> None:
    r = guarded.post("/api/kbs", json=table1(), headers={"Authorization": header})
    assert r.status_code in (401, 403)


def test_the_token_is_checked_before_the_body(guarded: TestClient) -> None:
    """A refused client learns nothing about what the server would have said of its body."""
    r = guarded.post("/api/kbs", content=b"{not json", headers={"Content-Type": "application/json"})
    assert r.status_code == 401


def test_students_read_export_and_infer_without_the_token(guarded: TestClient) -> None:
    assert guarded.get("/api/kbs").status_code == 200
    assert guarded.get("/api/kbs/default").status_code == 200
    assert guarded.get("/api/kbs/default/versions").status_code == 200
    assert guarded.get("/api/kbs/default/versions/1").status_code == 200
    r = guarded.get("/api/kbs/default/export")
    assert r.status_code == 200 and r.json()["name"] == "Table 1"
    assert guarded.get("/api/kbs/default/infer?e_l=6&e_a_deg=160").status_code == 200
    assert guarded.get("/api/health").status_code == 200


def test_students_run_and_edit_their_own_sessions_without_the_token(guarded: TestClient) -> None:
    r = guarded.post("/api/sessions", json={"scenario": "rear"})
    assert r.status_code == 201, r.text
    sid = r.json()["id"]
    assert guarded.post(f"/api/sessions/{sid}/start").status_code == 200
    assert guarded.patch(f"/api/sessions/{sid}", json={"seed": 3}).status_code == 200
    draft = table1()
    draft["rules"][0][2]["angular"]["kp"] = 0.7
    assert guarded.put(f"/api/sessions/{sid}/kb", json=draft).status_code == 200
    assert guarded.get(f"/api/sessions/{sid}").json()["kb"]["sha256"]
    assert guarded.get(f"/api/sessions/{sid}/log.csv").status_code == 200
    assert guarded.delete(f"/api/sessions/{sid}").status_code == 204


def test_the_list_of_every_session_needs_the_token(guarded: TestClient) -> None:
    sid = guarded.post("/api/sessions", json={"scenario": "rear", "seed": 2}).json()["id"]
    assert guarded.get("/api/sessions").status_code == 401
    assert guarded.get("/api/sessions", headers=WRONG).status_code == 403
    r = guarded.get("/api/sessions", headers=INSTRUCTOR)
    assert r.status_code == 200
    [item] = r.json()["items"]
    assert item["id"] == sid and item["scenario"] == "rear"
    assert item["controller"] == "expert-smooth"
    assert item["kb"]["kb_id"] == "default" and item["state"] == "paused"
    assert item["idle_s"] >= 0 and item["last_activity"] >= item["created_at"] - 1
    assert item["exercises"] == {}


def test_the_list_shows_a_draft_by_its_hash_and_the_running_metrics(guarded: TestClient) -> None:
    sid = guarded.post("/api/sessions", json={"scenario": "rear"}).json()["id"]
    draft = table1()
    draft["rules"][0][2]["angular"]["kp"] = 0.7
    sha = guarded.put(f"/api/sessions/{sid}/kb", json=draft).json()["kb"]["sha256"]
    assert guarded.post(f"/api/sessions/{sid}/start").status_code == 200
    deadline = time.monotonic() + 30
    while guarded.get(f"/api/sessions/{sid}").json()["t"] < 0.1:  # a few control periods
        assert time.monotonic() < deadline
        time.sleep(0.02)
    assert guarded.post(f"/api/sessions/{sid}/pause").status_code == 200
    [item] = guarded.get("/api/sessions", headers=INSTRUCTOR).json()["items"]
    assert item["kb"]["sha256"] == sha and item["kb"]["kb_id"] is None
    assert item["metrics"]["duration_s"] > 0


def test_open_mode_lets_everyone_write_and_list(open_app: TestClient) -> None:
    assert open_app.post("/api/kbs", json=table1()).status_code == 201
    assert open_app.get("/api/sessions").status_code == 200
    # A token sent to an open server is not needed, and not refused either.
    assert open_app.post("/api/kbs", json=table1(), headers=WRONG).status_code == 201


def test_open_mode_says_so_once_at_start(tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    caplog.set_level(logging.INFO, logger="uvicorn.error")
    with make_client(tmp_path):
        pass
    lines = [r.getMessage() for r in caplog.records if "open mode" in r.getMessage()]
    assert len(lines) == 1 and "EXPERTPID_INSTRUCTOR_TOKEN" in lines[0]
    caplog.clear()
    with make_client(tmp_path, instructor_token=TOKEN):
        pass
    assert not [r for r in caplog.records if "open mode" in r.getMessage()]
    assert not [r for r in caplog.records if TOKEN in r.getMessage()]


def test_a_blank_token_means_open_mode() -> None:
    assert Settings(instructor_token="  \n").instructor_token is None
    token = Settings(instructor_token=f"{TOKEN}\n").instructor_token
    assert token is not None and token.get_secret_value() == TOKEN


def test_the_token_is_set_by_environment_and_never_shown(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("EXPERTPID_INSTRUCTOR_TOKEN", TOKEN)
    settings = Settings()
    assert settings.instructor_token is not None
    assert TOKEN not in repr(settings) and TOKEN not in str(settings.model_dump())


def test_the_comparison_is_hmac_compare_digest(monkeypatch: pytest.MonkeyPatch) -> None:
    calls: list[tuple[bytes, bytes]] = []
    import hmac

    real = hmac.compare_digest

    def spy(a: bytes, b: bytes) -> bool:
        calls.append((a, b))
        return real(a, b)

    monkeypatch.setattr("app.access.hmac.compare_digest", spy)
    assert token_matches(TOKEN, TOKEN) and not token_matches(TOKEN, "x")
    assert len(calls) == 2


def test_the_openapi_schema_documents_401_and_403_on_writes(guarded: TestClient) -> None:
    paths = guarded.get("/openapi.json").json()["paths"]
    assert {"401", "403"} <= set(paths["/api/kbs"]["post"]["responses"])
    assert {"401", "403"} <= set(paths["/api/kbs/{kb_id}"]["delete"]["responses"])
    assert "401" not in paths["/api/kbs"]["get"]["responses"]
