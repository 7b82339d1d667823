"""HTTP as RFC 9110 reads it: 405 names the allowed methods, HEAD wherever GET, several
If-Match fields are one list, a version in a URL is decimal digits, numbers are numbers."""

from __future__ import annotations

import json
from collections.abc import Iterator
from typing import Any

import pytest
from fastapi.testclient import TestClient

import kb
from app.main import create_app
from app.settings import Settings


@pytest.fixture
def client(tmp_path: Any) -> Iterator[TestClient]:
    with TestClient(create_app(Settings(db_url=f"sqlite:///{tmp_path / 'kb.db'}"))) as c:
        yield c


def table1() -> dict[str, Any]:
    return kb.default_document().model_dump(mode="json")


ROUTES = [
    ("/api/health", {"GET", "HEAD"}),
    ("/api/kbs", {"GET", "HEAD", "POST"}),
    ("/api/kbs/default", {"GET", "HEAD", "PUT", "PATCH", "DELETE"}),
    ("/api/kbs/default/versions", {"GET", "HEAD"}),
    ("/api/kbs/default/versions/1/restore", {"POST"}),
    ("/api/kbs/default/infer", {"GET", "HEAD"}),
    ("/api/kbs/import", {"POST"}),
    ("/static/app.js", {"GET", "HEAD"}),  # the page's files: StaticFiles answers 405 itself
    ("/static/no-such-file.js", {"GET", "HEAD"}),
]


@pytest.mark.parametrize(("path", "allowed"), ROUTES)
def test_every_405_names_the_methods_the_path_allows(
    client: TestClient, path: str, allowed: set[str]
) -> None:
    for method in {"GET", "POST", "PUT", "PATCH", "DELETE"} - allowed:
        r = client.request(method, path)
        assert r.status_code == 405, (method, path)
        assert {m.strip() for m in r.headers["allow"].split(",")} == allowed


@pytest.mark.parametrize("path", ["/api/health", "/api/kbs", "/api/kbs/default",
                                  "/api/kbs/default/export"])  # fmt: skip
def test_head_answers_as_get_without_a_body(client: TestClient, path: str) -> None:
    got = client.get(path)
    head = client.head(path)
    assert head.status_code == got.status_code == 200
    assert head.content == b""
    assert head.headers["content-length"] == str(len(got.content))
    assert head.headers.get("etag") == got.headers.get("etag")


def test_several_if_match_fields_are_one_list_in_any_order(client: TestClient) -> None:
    for order in ("stale first", "current first"):
        current = client.get("/api/kbs/default").headers["etag"]
        stale = '"1-0000000000000000"'
        fields = [stale, current] if order == "stale first" else [current, stale]
        r = client.put(
            "/api/kbs/default",
            content=json.dumps({**table1(), "notes": order}),
            headers=[("content-type", "application/json")] + [("if-match", f) for f in fields],
        )
        assert r.status_code == 200, (order, r.text)
    r = client.put(
        "/api/kbs/default",
        json=table1(),
        headers=[("if-match", '"1-0000000000000000"'), ("if-match", '"2-0000000000000000"')],
    )
    assert r.status_code == 412


@pytest.mark.parametrize("n", ["1_0", "+1", " 1", "1 ", "0x1", "١", "1e1", "01" + "0" * 10])
def test_a_version_in_the_url_is_decimal_digits(client: TestClient, n: str) -> None:
    client.put("/api/kbs/default", json=table1(), headers={"If-Match": "*"})  # now 2 versions
    r = client.get(f"/api/kbs/default/versions/{n}")
    assert r.status_code == 422, (n, r.text)
    assert r.json()["problems"][0].startswith("n (path parameter): ")


def test_schema_version_true_is_not_the_number_1(client: TestClient) -> None:
    body = json.dumps({**table1(), "schema_version": True})
    for method, path, headers in (
        ("POST", "/api/kbs", {}),
        ("PUT", "/api/kbs/default", {"If-Match": "*"}),
        ("POST", "/api/kbs/import", {}),
    ):
        r = client.request(
            method, path, content=body, headers={"content-type": "application/json", **headers}
        )
        assert r.status_code == 422, (path, r.text)
        assert any(p.startswith("schema_version: ") for p in r.json()["problems"])
    with pytest.raises(kb.KnowledgeBaseError, match="schema_version"):
        kb.validate_document({**table1(), "schema_version": True})


WRITES = [("POST", "/api/kbs"), ("PUT", "/api/kbs/default"), ("POST", "/api/kbs/import")]


@pytest.mark.parametrize(("method", "path"), WRITES)
def test_one_encoding_rule_for_every_body_utf8_with_an_optional_bom(
    client: TestClient, method: str, path: str, tmp_path: Any
) -> None:
    text = json.dumps({**table1(), "name": "Täbelle"}, ensure_ascii=False)
    headers = {"content-type": "application/json", "If-Match": "*"}
    ok = client.request(method, path, content=b"\xef\xbb\xbf" + text.encode(), headers=headers)
    assert ok.status_code in (200, 201), ok.text
    assert ok.json()["name"] == "Täbelle"
    for encoding in ("utf-16", "utf-16-le", "utf-16-be", "utf-32", "latin-1"):
        r = client.request(method, path, content=text.encode(encoding), headers=headers)
        assert r.status_code == 400, (encoding, r.text)
        assert r.json()["problems"][0].startswith("(body): not UTF-8 text"), encoding
    # the CLI's --kb file, by the same rule
    f = tmp_path / "kb.json"
    f.write_bytes(b"\xef\xbb\xbf" + text.encode())
    assert kb.load_document(f).name == "Täbelle"
    f.write_bytes(text.encode("utf-16"))
    with pytest.raises(kb.KnowledgeBaseError, match="UTF-16 or UTF-32"):
        kb.load_document(f)


def test_a_document_is_validated_once_per_write_and_not_on_reads(
    client: TestClient, monkeypatch: pytest.MonkeyPatch
) -> None:
    calls: list[str] = []
    real = kb.KnowledgeBaseDocument.model_validate.__func__  # type: ignore[attr-defined]

    def counting(cls: Any, *args: Any, **kwargs: Any) -> Any:
        calls.append(cls.__name__)
        return real(cls, *args, **kwargs)

    body = json.dumps(client.get("/api/kbs/default").json())
    monkeypatch.setattr(kb.KnowledgeBaseDocument, "model_validate", classmethod(counting))
    json_headers = {"content-type": "application/json", "If-Match": "*"}
    requests = [
        ("POST", "/api/kbs", body, 1),
        ("PUT", "/api/kbs/default", body, 1),
        ("POST", "/api/kbs/import", json.dumps(table1()), 1),
        ("PATCH", "/api/kbs/default", '{"notes": "once"}', 1),
        ("GET", "/api/kbs/default", None, 0),
        ("GET", "/api/kbs/default/versions/1", None, 0),
        ("GET", "/api/kbs/default/infer?e_l=1&e_a_deg=0", None, 0),
    ]
    for method, path, content, expected in requests:
        calls.clear()
        r = client.request(method, path, content=content, headers=json_headers)
        assert r.status_code in (200, 201), (method, path, r.text)
        assert len(calls) == expected, (method, path, calls)


def _refs(node: Any) -> Iterator[str]:
    if isinstance(node, dict):
        for key, value in node.items():
            if key == "$ref" and isinstance(value, str):
                yield value
            else:
                yield from _refs(value)
    elif isinstance(node, list):
        for value in node:
            yield from _refs(value)


def test_every_reference_of_the_openapi_schema_resolves(client: TestClient) -> None:
    """Each `$ref` followed as a JSON pointer into the document (a missing component, such
    as the session's KnowledgeBaseRef once was, breaks every client generator)."""
    spec = client.get("/openapi.json").json()
    refs = set(_refs(spec))
    assert len(refs) > 20
    for ref in sorted(refs):
        assert ref.startswith("#/"), ref
        node: Any = spec
        for part in ref[2:].split("/"):
            part = part.replace("~1", "/").replace("~0", "~")
            assert isinstance(node, dict) and part in node, f"{ref}: no {part!r}"
            node = node[part]
    body = spec["paths"]["/api/sessions/{session_id}/kb"]["put"]["requestBody"]
    ref_schema = body["content"]["application/json"]["schema"]["oneOf"][0]
    assert set(ref_schema["properties"]) == {"kb_id", "version"}
