"""A tuning job asked to store its document, whose knowledge base another writer changes
while it runs, keeps what it tuned: the job ends "done, not stored: conflict", the library
keeps the other writer's version (nothing overwritten, nothing half-written), and the tuned
document is downloadable, ready to import. The interleaving is forced (the other writer
writes just before the job's store, through the same real store); the conflict itself is the
store's own precondition check."""

from __future__ import annotations

import threading
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from fastapi.testclient import TestClient

from app.main import create_app
from app.settings import Settings
from kb.store import AnyEtag, KnowledgeBaseStore

SMALL = {"scenarios": ["rear"], "budget": 4, "duration_s": 2.0, "store": True}


@pytest.fixture
def client(tmp_path: Path) -> Iterator[TestClient]:
    app = create_app(Settings(db_url=f"sqlite:///{tmp_path / 'lib.db'}", data_dir=tmp_path))
    with TestClient(app) as c:
        yield c


def another_writer_first(store: KnowledgeBaseStore, monkeypatch: pytest.MonkeyPatch) -> None:
    """Before a tuning job's store (in its thread), another writer replaces the document."""
    real = store.update

    def update(kb_id: str, change: Any, if_match: Any, action: Any, *args: Any) -> Any:
        if threading.current_thread().name.startswith("tune-"):
            real(kb_id, lambda c: c.model_copy(update={"description": "edited meanwhile"}),
                 AnyEtag, "patch")  # fmt: skip
        return real(kb_id, change, if_match, action, *args)

    monkeypatch.setattr(store, "update", update)


def finish(client: TestClient, job_id: str) -> dict[str, Any]:
    job = client.app.state.tune_jobs.get(job_id)  # type: ignore[attr-defined]
    job.thread.join(300)
    return client.get(f"/api/tune/{job_id}").json()


def test_a_job_whose_store_meets_a_conflict_keeps_its_document(
    client: TestClient, monkeypatch: pytest.MonkeyPatch
) -> None:
    another_writer_first(client.app.state.store, monkeypatch)  # type: ignore[attr-defined]
    r = client.post("/api/tune", json=SMALL)
    assert r.status_code == 202, r.text
    job_id = r.json()["id"]
    assert client.get(f"/api/tune/{job_id}/document").status_code in (200, 409)
    done = finish(client, job_id)
    assert done["state"] == "done"
    result = done["result"]
    assert result["stored"] is None
    assert result["outcome"].startswith("done, not stored: conflict")
    # The library holds the other writer's version, and only it.
    versions = client.get("/api/kbs/default/versions").json()["items"]
    assert [v["action"] for v in versions] == ["create", "patch"]
    assert client.get("/api/kbs/default").json()["description"] == "edited meanwhile"
    # The tuned document is a file to download and import.
    file = client.get(result["document_url"])
    assert file.status_code == 200
    assert "attachment" in file.headers["content-disposition"]
    assert file.json() == result["document"]
    assert file.json()["notes"].startswith('{"kind":"expertpid-tune/1"')
    imported = client.post("/api/kbs/import", content=file.content,
                           headers={"Content-Type": "application/json"})  # fmt: skip
    assert imported.status_code == 201, imported.text


def test_without_a_conflict_the_job_says_where_it_stored(client: TestClient) -> None:
    r = client.post("/api/tune", json=SMALL)
    done = finish(client, r.json()["id"])
    assert done["result"]["outcome"] == "done, stored as version 2 of 'default'"
    assert done["result"]["not_stored"] is None
    assert client.get(done["result"]["document_url"]).json() == done["result"]["document"]


def test_the_document_of_an_unknown_job_is_404(client: TestClient) -> None:
    assert client.get("/api/tune/nope/document").status_code == 404
