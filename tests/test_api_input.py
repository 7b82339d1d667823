"""Bad input: every rejection is a 4xx whose message names the field and the reason, never a
500, and a rejected request changes nothing. Also the body-size limit, chunked or not."""

from __future__ import annotations

import json
from collections.abc import Iterator
from typing import Any

import anyio
import pytest
from fastapi.testclient import TestClient

import kb
from app.main import create_app
from app.middleware import BodySizeLimit
from app.settings import Settings

LIMIT = 64 * 1024


@pytest.fixture(scope="module")
def client(tmp_path_factory: pytest.TempPathFactory) -> Iterator[TestClient]:
    path = tmp_path_factory.mktemp("input") / "kb.db"
    app = create_app(Settings(db_url=f"sqlite:///{path}", max_body_bytes=LIMIT))
    with TestClient(app) as c:
        yield c


def table1() -> dict[str, Any]:
    return kb.default_document().model_dump(mode="json")


def with_(change: Any) -> bytes:
    doc = table1()
    change(doc)
    return json.dumps(doc, allow_nan=True).encode()


def set_gain(value: Any) -> bytes:
    return with_(lambda d: d["rules"][0][1]["angular"].__setitem__("kp", value))


def raw_gain(literal: str) -> bytes:
    return set_gain(0.123456).replace(b"0.123456", literal.encode())


# (case id, body bytes, content type, expected status, expected start of a problem line)
BAD_BODIES = [
    ("malformed JSON", b'{"name": "x",', "application/json", 400, "(body): not valid JSON"),
    ("not an object", b"[1, 2]", "application/json", 422, "(body): must be a JSON object"),
    ("no body", b"", "application/json", 422, "(body): a JSON document is required"),
    ("not JSON at all", b"name=x", "text/plain", 422, "(body): must be a JSON object"),
    ("wrong type, name", with_(lambda d: d.__setitem__("name", 5)), None, 422, "name: "),
    ("wrong type, gain", set_gain("high"), None, 422, "rules[0][1].angular.kp: "),
    ("NaN", raw_gain("NaN"), None, 422, "rules[0][1].angular.kp: must be a finite number"),
    ("Infinity", raw_gain("Infinity"), None, 422, "rules[0][1].angular.kp: must be a finite"),
    ("-Infinity", raw_gain("-Infinity"), None, 422, "rules[0][1].angular.kp: "),
    ("1e309", raw_gain("1e309"), None, 422, "rules[0][1].angular.kp: must be a finite number"),
    (
        "NaN threshold",
        with_(lambda d: d.__setitem__("distance_thresholds_m", [3.0, "x"])),
        None,
        422,
        "distance_thresholds_m[1]: ",
    ),
    ("negative gain", set_gain(-0.1), None, 422, "rules[0][1].angular.kp: must be >= 0"),
    ("absurd gain", set_gain(1e6), None, 422, "rules[0][1].angular.kp: must be <= 100"),
    (
        "thresholds out of order",
        with_(lambda d: d.__setitem__("distance_thresholds_m", [5.0, 3.0])),
        None,
        422,
        "distance_thresholds_m: thresholds must be strictly increasing",
    ),
    (
        "thresholds repeated",
        with_(lambda d: d.__setitem__("angle_thresholds_deg", [60.0, 60.0])),
        None,
        422,
        "angle_thresholds_deg: thresholds must be strictly increasing",
    ),
    (
        "angle threshold out of range",
        with_(lambda d: d.__setitem__("angle_thresholds_deg", [60.0, 200.0])),
        None,
        422,
        "angle_thresholds_deg: threshold 1 is 200",
    ),
    ("too few rows", with_(lambda d: d["rules"].pop()), None, 422, "rules: has 2 rows"),
    ("short row", with_(lambda d: d["rules"][1].pop()), None, 422, "rules: row 1 has 2 rules"),
    (
        "boundary per threshold",
        with_(lambda d: d["distance_boundaries"].pop()),
        None,
        422,
        "distance_boundaries: needs one entry per threshold",
    ),
    (
        "unknown field",
        with_(lambda d: d.__setitem__("colour", "red")),
        None,
        422,
        "colour: Extra inputs are not permitted",
    ),
    (
        "unknown nested field",
        with_(lambda d: d["rules"][0][0]["linear"].__setitem__("kf", 1)),
        None,
        422,
        "rules[0][0].linear.kf: Extra inputs",
    ),
    (
        "empty name",
        with_(lambda d: d.__setitem__("name", "")),
        None,
        422,
        "name: String should have at least 1",
    ),
    (
        "blank name",
        with_(lambda d: d.__setitem__("name", "   ")),
        None,
        422,
        "name: must not be blank",
    ),
    (
        "overlong name",
        with_(lambda d: d.__setitem__("name", "n" * 101)),
        None,
        422,
        "name: String should have at most 100",
    ),
    (
        "NUL in text",
        with_(lambda d: d.__setitem__("description", "a\x00b")),
        None,
        422,
        "description: must not contain the NUL",
    ),
    ("too deep", b"[" * 3000 + b"]" * 3000, None, 400, "(body): "),
]


def state(client: TestClient) -> tuple[Any, ...]:
    listed = client.get("/api/kbs").json()
    versions = client.get("/api/kbs/default/versions").json()
    return (listed, versions)


def check_rejection(response: Any, status: int, prefix: str) -> None:
    assert response.status_code == status, (response.status_code, response.text)
    body = response.json()
    assert set(body) == {"detail", "problems"}
    assert any(p.startswith(prefix) for p in body["problems"]), body["problems"]


@pytest.mark.parametrize(
    ("body", "content_type", "status", "prefix"),
    [pytest.param(*case[1:], id=case[0]) for case in BAD_BODIES],
)
@pytest.mark.parametrize("method", ["POST", "PUT"])
def test_a_bad_document_is_rejected_naming_field_and_reason(
    client: TestClient,
    method: str,
    body: bytes,
    content_type: str | None,
    status: int,
    prefix: str,
) -> None:
    before = state(client)
    etag = client.get("/api/kbs/default").headers["etag"]
    headers = {"content-type": content_type or "application/json", "If-Match": etag}
    url = "/api/kbs" if method == "POST" else "/api/kbs/default"
    check_rejection(client.request(method, url, content=body, headers=headers), status, prefix)
    assert state(client) == before


@pytest.mark.parametrize(
    ("patch", "status", "prefix"),
    [
        pytest.param(b'{"name": ', 400, "(body): not valid JSON", id="malformed"),
        pytest.param(b'"name"', 422, "(body): a merge patch", id="not an object"),
        pytest.param(b'{"name": NaN}', 422, "name: ", id="NaN"),
        pytest.param(
            b'{"distance_thresholds_m": [3, 1e309]}', 422, "distance_thresholds_m[1]: ", id="1e309"
        ),
        pytest.param(
            b'{"distance_thresholds_m": [5, 3]}',
            422,
            "distance_thresholds_m: thresholds must be strictly",
            id="order",
        ),
        pytest.param(
            b'{"distance_thresholds_m": [3]}',
            422,
            "distance_boundaries: needs one entry",
            id="shape",
        ),
        pytest.param(b'{"name": null}', 422, "name: Field required", id="remove required"),
        pytest.param(b'{"id": "other"}', 422, "id: is read-only", id="other id"),
        pytest.param(b'{"colour": 1}', 422, "colour: Extra inputs", id="unknown field"),
        pytest.param(
            b"{" + b'"a":{' * 100 + b"}" * 101, 400, "(body): nested too deeply", id="deep"
        ),
    ],
)
def test_a_bad_merge_patch_is_rejected_and_changes_nothing(
    client: TestClient, patch: bytes, status: int, prefix: str
) -> None:
    before = state(client)
    etag = client.get("/api/kbs/default").headers["etag"]
    headers = {"content-type": "application/merge-patch+json", "If-Match": etag}
    check_rejection(
        client.patch("/api/kbs/default", content=patch, headers=headers), status, prefix
    )
    assert state(client) == before


@pytest.mark.parametrize(
    ("params", "prefix"),
    [
        pytest.param({"e_a_deg": 0}, "e_l (query parameter): Field required", id="missing"),
        pytest.param({"e_l": "far", "e_a_deg": 0}, "e_l (query parameter): ", id="type"),
        pytest.param(
            {"e_l": "nan", "e_a_deg": 0},
            "e_l (query parameter): must be a finite number",
            id="nan",
        ),
        pytest.param({"e_l": 1, "e_a_deg": "inf"}, "e_a_deg (query parameter): ", id="inf"),
        pytest.param({"e_l": 1, "e_a_deg": "1e309"}, "e_a_deg (query parameter): ", id="1e309"),
        pytest.param(
            {"e_l": -1, "e_a_deg": 0},
            "e_l (query parameter): must be >= 0",
            id="negative",
        ),
        pytest.param(
            {"e_l": 1, "e_a_deg": 0, "distance_band_m": 3},
            "distance_band_m (query parameter): width 3 m is too wide",
            id="band too wide",
        ),
        pytest.param(
            {"e_l": 1, "e_a_deg": 0, "angle_band_deg": 100},
            "angle_band_deg (query parameter): width 100 deg is too wide",
            id="angle band",
        ),
        pytest.param(
            {"e_l": 1, "e_a_deg": 0, "angle_band_deg": -1},
            "angle_band_deg (query parameter): ",
            id="negative band",
        ),
    ],
)
def test_bad_inference_queries_name_the_parameter(
    client: TestClient, params: dict[str, Any], prefix: str
) -> None:
    check_rejection(client.get("/api/kbs/default/infer", params=params), 422, prefix)


def test_bad_paths_and_headers(client: TestClient) -> None:
    check_rejection(client.get("/api/kbs/no%20such"), 422, "kb_id (path parameter): ")
    check_rejection(client.get("/api/kbs/nosuch"), 404, "no knowledge base with id 'nosuch'")
    check_rejection(client.get("/api/kbs/default/versions/0"), 422, "n (path parameter): ")
    check_rejection(client.get("/api/kbs/default/versions/x"), 422, "n (path parameter): ")
    check_rejection(client.get("/api/kbs/default/versions/99999999999"), 422, "n (path ")
    check_rejection(client.put("/api/kbs/default", json=table1()), 428, "this write needs If-Match")
    check_rejection(client.post("/api/kbs/default"), 405, "(request): Method Not Allowed")


def test_a_body_over_the_limit_is_413_and_changes_nothing(client: TestClient) -> None:
    before = state(client)
    big = with_(lambda d: d.__setitem__("notes", "x" * LIMIT))
    r = client.post("/api/kbs", content=big, headers={"content-type": "application/json"})
    check_rejection(r, 413, "request body: too large")
    assert state(client) == before


def run_middleware(chunks: list[bytes], headers: list[tuple[bytes, bytes]]) -> dict[str, Any]:
    """Drive BodySizeLimit directly with a body sent in chunks, without Content-Length."""
    seen: dict[str, Any] = {"app_called": False, "sent": []}

    async def app(scope: Any, receive: Any, send: Any) -> None:
        seen["app_called"] = True
        message = await receive()
        seen["app_body"] = message["body"]
        await send({"type": "http.response.start", "status": 200, "headers": []})
        await send({"type": "http.response.body", "body": b"ok"})

    messages = [
        {"type": "http.request", "body": c, "more_body": i < len(chunks) - 1}
        for i, c in enumerate(chunks)
    ]

    async def receive() -> dict[str, Any]:
        return messages.pop(0)

    async def send(message: dict[str, Any]) -> None:
        seen["sent"].append(message)

    scope: dict[str, Any] = {"type": "http", "method": "POST", "path": "/", "headers": headers}
    anyio.run(BodySizeLimit(app, max_bytes=100), scope, receive, send)
    return seen


def test_the_limit_counts_received_bytes_of_a_chunked_body() -> None:
    over = run_middleware([b"x" * 40] * 3, [(b"transfer-encoding", b"chunked")])
    assert not over["app_called"]
    assert over["sent"][0]["status"] == 413
    assert b"too large" in over["sent"][1]["body"]
    under = run_middleware([b"x" * 40, b"y" * 40, b"z" * 20], [])
    assert under["app_called"] and under["app_body"] == b"x" * 40 + b"y" * 40 + b"z" * 20
    declared = run_middleware([b""], [(b"content-length", b"101")])
    assert not declared["app_called"] and declared["sent"][0]["status"] == 413
