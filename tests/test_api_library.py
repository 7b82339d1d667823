"""The REST API of the knowledge-base library, through the ASGI app: CRUD, versions, restore,
preconditions (428, 412, delete and re-create), import and export, the default knowledge base.
Run on SQLite and, when EXPERTPID_TEST_POSTGRES_URL is set, on PostgreSQL."""

from __future__ import annotations

import json
from collections.abc import Iterator
from pathlib import Path

import pytest
from fastapi.testclient import TestClient
from library_support import db_url  # noqa: F401  (fixture)

import kb
from app.main import create_app
from app.settings import Settings

MERGE_PATCH = "application/merge-patch+json"


@pytest.fixture
def client(db_url: str, tmp_path: Path) -> Iterator[TestClient]:  # noqa: F811
    app = create_app(Settings(db_url=db_url, data_dir=tmp_path / "unused"))
    with TestClient(app) as c:
        yield c


def table1() -> dict:
    return kb.default_document().model_dump(mode="json")


def test_health(client: TestClient) -> None:
    r = client.get("/api/health")
    assert r.status_code == 200
    assert r.json()["status"] == "ok" and r.json()["schema_revision"] == "0001"


def test_the_default_knowledge_base_exists_on_first_start(client: TestClient) -> None:
    [item] = client.get("/api/kbs").json()["items"]
    assert item["id"] == "default" and item["is_default"] and item["version"] == 1
    r = client.get("/api/kbs/default")
    assert r.status_code == 200 and r.headers["etag"] == item["etag"]
    body = r.json()
    assert {k: body[k] for k in table1()} == table1()
    assert "angular.kd" in body["rules"][0][0]["inferred"]  # SPEC §4: inferred cells marked


def test_create_returns_201_with_location_and_etag(client: TestClient) -> None:
    doc = {**table1(), "name": "class variant"}
    r = client.post("/api/kbs", json=doc)
    assert r.status_code == 201
    created = r.json()
    assert r.headers["location"] == f"/api/kbs/{created['id']}"
    assert created["version"] == 1 and not created["is_default"]
    got = client.get(r.headers["location"])
    assert got.headers["etag"] == r.headers["etag"]
    assert got.json() == created
    names = [i["name"] for i in client.get("/api/kbs").json()["items"]]
    assert names == ["Table 1", "class variant"]


def test_get_output_can_be_put_back_unchanged(client: TestClient) -> None:
    r = client.get("/api/kbs/default")
    body = r.json()
    body["rules"][2][2]["angular"]["kp"] = 0.65  # read, edit one number, write
    w = client.put("/api/kbs/default", json=body, headers={"If-Match": r.headers["etag"]})
    assert w.status_code == 200, w.text
    assert w.json()["version"] == 2 and w.json()["rules"][2][2]["angular"]["kp"] == 0.65
    assert w.headers["etag"] != r.headers["etag"]
    again = client.get("/api/kbs/default")
    assert again.headers["etag"] == w.headers["etag"]
    same = client.put(
        "/api/kbs/default", json=again.json(), headers={"If-Match": w.headers["etag"]}
    )
    assert same.status_code == 200 and same.json()["version"] == 3


def test_put_rejects_an_id_that_is_not_the_paths(client: TestClient) -> None:
    r = client.get("/api/kbs/default")
    w = client.put(
        "/api/kbs/default",
        json={**r.json(), "id": "other"},
        headers={"If-Match": r.headers["etag"]},
    )
    assert w.status_code == 422 and w.json()["problems"][0].startswith("id: ")


def test_writes_need_if_match_428_and_a_current_one_412(client: TestClient) -> None:
    r = client.get("/api/kbs/default")
    etag = r.headers["etag"]
    doc = {**table1(), "description": "edited"}
    patch = json.dumps({"description": "patched"})
    assert client.put("/api/kbs/default", json=doc).status_code == 428
    assert (
        client.patch("/api/kbs/default", content=patch, headers={"content-type": MERGE_PATCH})
    ).status_code == 428
    assert client.delete("/api/kbs/default").status_code == 428
    assert client.post("/api/kbs/default/versions/1/restore").status_code == 428
    ok = client.put("/api/kbs/default", json=doc, headers={"If-Match": etag})
    assert ok.status_code == 200
    stale = {"If-Match": etag}
    assert client.put("/api/kbs/default", json=doc, headers=stale).status_code == 412
    assert (
        client.patch(
            "/api/kbs/default", content=patch, headers={**stale, "content-type": MERGE_PATCH}
        )
    ).status_code == 412
    assert client.delete("/api/kbs/default", headers=stale).status_code == 412
    assert client.post("/api/kbs/default/versions/1/restore", headers=stale).status_code == 412
    weak = {"If-Match": "W/" + ok.headers["etag"]}  # a weak tag never matches a write
    assert client.put("/api/kbs/default", json=doc, headers=weak).status_code == 412
    listed = {"If-Match": f'"nope", {ok.headers["etag"]}'}
    assert client.put("/api/kbs/default", json=doc, headers=listed).status_code == 200
    assert client.put("/api/kbs/default", json=doc, headers={"If-Match": "*"}).status_code == 200
    assert [v["action"] for v in client.get("/api/kbs/default/versions").json()["items"]] == [
        "create",
        "replace",
        "replace",
        "replace",
    ]


def test_merge_patch_changes_only_what_it_names(client: TestClient) -> None:
    r = client.get("/api/kbs/default")
    for media in (MERGE_PATCH, "application/json; charset=utf-8"):
        p = client.patch(
            "/api/kbs/default",
            content=json.dumps({"description": f"via {media}", "notes": None, "version": 99}),
            headers={"If-Match": r.headers["etag"], "content-type": media},
        )
        assert p.status_code == 200, p.text
        assert p.json()["description"] == f"via {media}" and p.json()["notes"] == ""
        assert p.json()["rules"] == table1()["rules"]
        r = p
    bad = client.patch(
        "/api/kbs/default",
        content=b'{"description": "x"}',
        headers={"If-Match": "*", "content-type": "text/plain"},
    )
    assert bad.status_code == 415 and "Content-Type" in bad.json()["detail"]


def test_delete_then_404_and_the_default_can_be_recreated(client: TestClient) -> None:
    r = client.get("/api/kbs/default")
    old_etag = r.headers["etag"]
    assert client.delete("/api/kbs/default", headers={"If-Match": old_etag}).status_code == 204
    assert client.get("/api/kbs/default").status_code == 404
    assert client.get("/api/kbs").json()["items"] == []
    assert (
        client.put("/api/kbs/default", json=table1(), headers={"If-Match": "*"}).status_code == 404
    )
    back = client.post("/api/kbs/default/recreate")
    assert back.status_code == 201 and back.headers["location"] == "/api/kbs/default"
    assert back.json()["version"] == 3  # the history goes on: 1 create, 2 delete, 3 recreate
    # the ETag of the content before the deletion does not match the re-created one
    assert back.headers["etag"] != old_etag
    w = client.put("/api/kbs/default", json=table1(), headers={"If-Match": old_etag})
    assert w.status_code == 412
    etags = [v["etag"] for v in client.get("/api/kbs/default/versions").json()["items"]]
    assert len(set(etags)) == len(etags) == 3
    # recreating a present default resets it, and needs its ETag like any write
    assert client.post("/api/kbs/default/recreate").status_code == 428
    reset = client.post("/api/kbs/default/recreate", headers={"If-Match": back.headers["etag"]})
    assert reset.status_code == 200 and reset.json()["version"] == 4


def test_a_created_knowledge_base_can_be_deleted(client: TestClient) -> None:
    c = client.post("/api/kbs", json={**table1(), "name": "temp"})
    url = c.headers["location"]
    assert client.delete(url, headers={"If-Match": c.headers["etag"]}).status_code == 204
    assert client.get(url).status_code == 404
    assert client.delete(url, headers={"If-Match": "*"}).status_code == 404


def test_a_deleted_knowledge_base_keeps_its_history_listable_and_restorable(
    client: TestClient,
) -> None:
    c = client.post("/api/kbs", json={**table1(), "name": "kept"})
    url = c.headers["location"]
    v2 = client.put(url, json={**table1(), "name": "kept, v2"}, headers={"If-Match": "*"})
    assert client.delete(url, headers={"If-Match": v2.headers["etag"]}).status_code == 204
    history = client.get(url + "/versions").json()["items"]
    assert [v["action"] for v in history] == ["create", "replace", "delete"]
    assert client.get(url + "/versions/2").json()["document"]["name"] == "kept, v2"
    assert client.get(url + "/versions/3").json()["document"] is None
    assert client.head(url + "/versions").status_code == 200
    # nothing is current, so * does not match; a stale ETag neither
    star = client.post(url + "/versions/1/restore", headers={"If-Match": "*"})
    assert star.status_code == 412
    stale = client.post(url + "/versions/1/restore", headers={"If-Match": v2.headers["etag"]})
    assert stale.status_code == 412
    assert client.post(url + "/versions/3/restore").status_code == 409  # the deletion itself
    assert client.get(url).status_code == 404  # nothing of that changed anything
    back = client.post(url + "/versions/2/restore", headers={"If-Match": history[2]["etag"]})
    assert back.status_code == 200, back.text
    assert back.json()["name"] == "kept, v2" and back.json()["version"] == 4
    assert client.get(url).json()["name"] == "kept, v2"
    assert url.rsplit("/", 1)[1] in [i["id"] for i in client.get("/api/kbs").json()["items"]]
    # live again: a restore needs If-Match as any write
    assert client.post(url + "/versions/1/restore").status_code == 428
    gone = client.delete(url, headers={"If-Match": back.headers["etag"]})
    assert gone.status_code == 204
    again = client.post(url + "/versions/1/restore")  # no If-Match: also allowed when deleted
    assert again.status_code == 200 and again.json()["name"] == "kept"


def test_versions_list_get_and_restore(client: TestClient) -> None:
    r = client.get("/api/kbs/default")
    etag = r.headers["etag"]
    for i in range(3):
        w = client.patch(
            "/api/kbs/default",
            content=json.dumps({"description": f"edit {i}"}),
            headers={"If-Match": etag, "content-type": MERGE_PATCH},
        )
        etag = w.headers["etag"]
    history = client.get("/api/kbs/default/versions").json()["items"]
    assert [v["version"] for v in history] == [1, 2, 3, 4]
    assert history[-1]["etag"] == etag
    v2 = client.get("/api/kbs/default/versions/2").json()
    assert v2["document"]["description"] == "edit 0" and v2["action"] == "patch"
    assert client.get("/api/kbs/default/versions/9").status_code == 404
    restored = client.post("/api/kbs/default/versions/2/restore", headers={"If-Match": etag})
    assert restored.status_code == 200
    assert restored.json()["version"] == 5 and restored.json()["description"] == "edit 0"
    last = client.get("/api/kbs/default/versions").json()["items"][-1]
    assert (last["action"], last["restored_from"]) == ("restore", 2)
    assert client.get("/api/kbs/default").headers["etag"] == restored.headers["etag"]


def test_export_import_round_trip(client: TestClient, tmp_path: Path) -> None:
    r = client.get("/api/kbs/default")
    body = {**r.json(), "name": "exported", "description": "for the CLI"}
    client.put("/api/kbs/default", json=body, headers={"If-Match": r.headers["etag"]})
    exported = client.get("/api/kbs/default/export")
    assert exported.status_code == 200
    assert "attachment" in exported.headers["content-disposition"]
    path = tmp_path / "kb.json"
    path.write_bytes(exported.content)
    doc = kb.load_document(path)  # what the CLI's --kb reads
    assert doc.name == "exported" and "id" not in json.loads(exported.content)
    imported = client.post(
        "/api/kbs/import", content=path.read_bytes(), headers={"content-type": "application/json"}
    )
    assert imported.status_code == 201, imported.text
    again = client.get(imported.headers["location"] + "/export")
    assert again.content == exported.content
    assert (
        client.get(imported.headers["location"] + "/versions").json()["items"][0]["action"]
        == "import"
    )


def test_import_rejects_what_the_cli_rejects(client: TestClient) -> None:
    for raw, where in (
        (b"{", "(body): not valid JSON"),
        (b"", "(body): empty"),
        (b"\xff\xfe", "(body): not UTF-8"),
        (json.dumps({**table1(), "extra": 1}).encode(), "extra: Extra inputs"),
        (b"[" * 5000 + b"]" * 5000, "(body): nested too deeply"),
    ):
        r = client.post(
            "/api/kbs/import", content=raw, headers={"content-type": "application/json"}
        )
        assert 400 <= r.status_code < 500, (raw[:20], r.status_code)
        assert where in r.json()["detail"], r.json()
    assert len(client.get("/api/kbs").json()["items"]) == 1


def test_the_openapi_schema_lists_the_whole_api_with_examples(client: TestClient) -> None:
    spec = client.get("/openapi.json").json()
    operations = {(method.upper(), path) for path, item in spec["paths"].items() for method in item}
    assert operations == {
        ("GET", "/api/health"),
        ("GET", "/api/meta"),
        ("GET", "/api/kbs"),
        ("POST", "/api/kbs"),
        ("POST", "/api/kbs/import"),
        ("POST", "/api/kbs/default/recreate"),
        ("GET", "/api/kbs/{kb_id}"),
        ("PUT", "/api/kbs/{kb_id}"),
        ("PATCH", "/api/kbs/{kb_id}"),
        ("DELETE", "/api/kbs/{kb_id}"),
        ("GET", "/api/kbs/{kb_id}/versions"),
        ("GET", "/api/kbs/{kb_id}/versions/{n}"),
        ("POST", "/api/kbs/{kb_id}/versions/{n}/restore"),
        ("GET", "/api/kbs/{kb_id}/export"),
        ("GET", "/api/kbs/{kb_id}/infer"),
        ("GET", "/api/kbs/{kb_id}/check"),
        ("POST", "/api/kbs/check"),
        ("POST", "/api/sessions"),
        ("GET", "/api/sessions"),
        ("GET", "/api/exercises"),
        ("GET", "/api/exercises/results"),
        ("GET", "/api/exercises/{exercise_id}"),
        ("POST", "/api/exercises/{exercise_id}/check"),
        ("GET", "/api/sessions/{session_id}"),
        ("PATCH", "/api/sessions/{session_id}"),
        ("DELETE", "/api/sessions/{session_id}"),
        ("POST", "/api/sessions/{session_id}/start"),
        ("POST", "/api/sessions/{session_id}/pause"),
        ("POST", "/api/sessions/{session_id}/reset"),
        ("PUT", "/api/sessions/{session_id}/kb"),
        ("PUT", "/api/sessions/{session_id}/scenario"),
        ("PUT", "/api/sessions/{session_id}/uav"),
        ("DELETE", "/api/sessions/{session_id}/uav"),
        ("GET", "/api/sessions/{session_id}/log.csv"),
        ("GET", "/api/sessions/{session_id}/log.mcap"),
        ("GET", "/api/live/stats"),
        ("GET", "/viser/{session_id}/"),
        ("GET", "/viser/{session_id}/watch/"),
        ("GET", "/api/whoami"),
        ("POST", "/api/compare"),
        ("POST", "/api/sweep"),
        ("POST", "/api/smoothing"),
        ("POST", "/api/tune"),
        ("GET", "/api/tune/{job_id}"),
        ("DELETE", "/api/tune/{job_id}"),
        ("POST", "/api/tune/{job_id}/cancel"),
        ("GET", "/api/tune/{job_id}/report"),
        ("GET", "/api/tune/{job_id}/document"),
        ("GET", "/api/tune/{job_id}/report/{name}"),
    }
    put = spec["paths"]["/api/kbs/{kb_id}"]["put"]
    assert {"412", "428", "422", "404"} <= set(put["responses"])
    write = spec["components"]["schemas"]["KnowledgeBaseWrite"]
    assert write["examples"][0]["name"] == "Table 1"
