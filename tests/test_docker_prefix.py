"""Behind a reverse proxy under a path prefix (docs/teaching.md's nginx example: the proxy
strips /lab and the app runs with EXPERTPID_ROOT_PATH=/lab): the API answers, and every URL
the app writes (Location, the OpenAPI page's schema URL) carries the prefix."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from fastapi.testclient import TestClient

import kb
from app import server
from app.main import create_app
from app.settings import Settings

PREFIX = "/lab"


@pytest.fixture
def proxied(tmp_path: Path) -> Iterator[TestClient]:
    settings = Settings(db_url=f"sqlite:///{tmp_path / 'p.db'}", scene_view=False, root_path=PREFIX)
    # What uvicorn --root-path does: the prefix in the scope's root_path, the path as the
    # proxy sent it (stripped).
    with TestClient(create_app(settings), root_path=PREFIX) as c:
        yield c


def test_the_api_answers_under_the_prefix_with_prefixed_urls(proxied: TestClient) -> None:
    assert proxied.get("/api/health").status_code == 200
    doc = kb.default_document().model_dump(mode="json")
    r = proxied.post("/api/kbs", json=doc)
    assert r.status_code == 201 and r.headers["location"].startswith(f"{PREFIX}/api/kbs/")
    r = proxied.post("/api/sessions")
    assert r.status_code == 201 and r.headers["location"].startswith(f"{PREFIX}/api/sessions/")


def test_the_openapi_page_finds_its_schema_under_the_prefix(proxied: TestClient) -> None:
    page = proxied.get("/docs").text
    assert f"{PREFIX}/openapi.json" in page


def test_serve_hands_the_root_path_to_uvicorn(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path
) -> None:
    seen: dict[str, Any] = {}

    def fake_run(self: Any, *args: Any, **kwargs: Any) -> None:
        seen["root_path"] = self.config.root_path
        seen["host"] = self.config.host

    monkeypatch.setattr("uvicorn.Server.run", fake_run)
    monkeypatch.setenv("EXPERTPID_ROOT_PATH", PREFIX)
    monkeypatch.setenv("EXPERTPID_DB_URL", f"sqlite:///{tmp_path / 's.db'}")
    server.serve()
    assert seen == {"root_path": PREFIX, "host": "127.0.0.1"}


def test_the_page_loads_its_files_relative_to_itself_so_they_resolve_under_the_prefix(
    proxied: TestClient,
) -> None:
    import re

    page = proxied.get("/").text
    refs = re.findall(r'(?:src|href)="([^"#]+)"', page)
    assert refs, "the page references no file"
    for ref in refs:
        assert not ref.startswith("/"), f"{ref}: an absolute path skips the proxy's prefix"
        if ":" not in ref:  # (uvicorn --root-path puts the prefix back in front of the path)
            assert proxied.get(f"{PREFIX}/{ref}").status_code == 200, ref
    # and the scripts send every app path through api.js's href(), which puts it under the
    # page's folder: no other fetch, WebSocket or URL attribute is written with a bare "/..."
    static = Path(__file__).resolve().parent.parent / "static"
    for js in static.glob("*.js"):
        text = js.read_text()
        if js.name != "api.js":
            assert "fetch(" not in text or js.name == "teach.js", js.name
        for m in re.finditer(r'\.(?:src|href)\s*=\s*[`"\']/', text):
            raise AssertionError(f"{js.name}: {m.group(0)}: an absolute path skips the prefix")
