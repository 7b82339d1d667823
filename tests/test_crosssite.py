"""Cross-site protection and headers (app/middleware.py, app/csp.py), against a real
`expertpid serve` bound to loopback with the default settings: a state-changing request or a
websocket upgrade that a browser sends for another site's page is refused with 403 and
changes nothing; a Host that is not one of the server's names is refused with 400 (DNS
rebinding); every answer carries a CSP without inline script, nosniff and frame-ancestors
'self'."""

from __future__ import annotations

import json
import re
from collections.abc import Iterator
from functools import partial
from pathlib import Path

import httpx
import pytest
from library_support import ServerProcess
from websockets.exceptions import InvalidStatus
from websockets.sync.client import connect

import kb
from app.middleware import OriginCheck, normalize_origin, same_authority

EVIL = "http://evil.example"

TIMEOUT_S = 30.0  # a loaded machine answers slowly, not wrongly
delete = partial(httpx.delete, timeout=TIMEOUT_S)
get = partial(httpx.get, timeout=TIMEOUT_S)
patch = partial(httpx.patch, timeout=TIMEOUT_S)
post = partial(httpx.post, timeout=TIMEOUT_S)
put = partial(httpx.put, timeout=TIMEOUT_S)


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[ServerProcess]:
    work = tmp_path_factory.mktemp("crosssite")
    s = ServerProcess(
        f"sqlite:///{work / 'x.db'}",
        work,
        {
            "EXPERTPID_SCENE_VIEW": "false",
            "EXPERTPID_ALLOWED_ORIGINS": "https://lab.school.example",
        },
    ).start()
    yield s
    s.stop()


def sessions(server: ServerProcess) -> list[str]:
    return [i["id"] for i in get(f"{server.base_url}/api/sessions").json()["items"]]


def library(server: ServerProcess) -> list[tuple[str, int]]:
    items = get(f"{server.base_url}/api/kbs").json()["items"]
    return sorted((i["id"], i["version"]) for i in items)


def text_plain(origin: str | None = None, **more: str) -> dict[str, str]:
    """What a form or `fetch(..., {mode: "no-cors"})` of another site can send without a
    preflight: text/plain, with the browser's Origin."""
    headers = {"Content-Type": "text/plain", **more}
    if origin is not None:
        headers["Origin"] = origin
    return headers


def test_cross_site_text_plain_posts_are_refused_and_change_nothing(
    server: ServerProcess,
) -> None:
    before_sessions, before_library = sessions(server), library(server)
    doc = json.dumps(kb.default_document().model_dump(mode="json") | {"id": "forged"})
    attempts = [
        ("/api/sessions", "{}"),
        ("/api/kbs/import", doc),
        ("/api/kbs", doc),
        ("/api/compare", "{}"),
        ("/api/exercises/hand-over/check", '{"session_id": "x", "student": "Eve"}'),
    ]
    for path, body in attempts:
        r = post(f"{server.base_url}{path}", content=body, headers=text_plain(EVIL))
        assert r.status_code == 403, (path, r.status_code, r.text)
        assert "Origin (header)" in r.json()["detail"] and "evil.example" in r.json()["detail"]
    # Without Origin, a browser's Sec-Fetch-Site says the same.
    r = post(
        f"{server.base_url}/api/sessions",
        content="{}",
        headers=text_plain(**{"Sec-Fetch-Site": "cross-site"}),
    )
    assert r.status_code == 403 and "Sec-Fetch-Site" in r.json()["detail"]
    assert sessions(server) == before_sessions and library(server) == before_library


def test_every_unsafe_method_is_checked_and_reads_are_not(server: ServerProcess) -> None:
    made = post(f"{server.base_url}/api/sessions")  # no Origin: curl, the CLI
    assert made.status_code == 201
    sid = made.json()["id"]
    url = f"{server.base_url}/api/sessions/{sid}"
    evil = {"Origin": EVIL}
    assert patch(url, json={"scenario": "line"}, headers=evil).status_code == 403
    assert put(f"{url}/uav", json={"x": 1, "y": 1}, headers=evil).status_code == 403
    assert delete(url, headers=evil).status_code == 403
    assert get(url, headers=evil).json()["settings"]["scenario"] != "line"
    assert delete(url).status_code == 204


def test_the_pages_own_origin_and_configured_origins_may_write(server: ServerProcess) -> None:
    port = server.base_url.rsplit(":", 1)[1]
    for origin in (server.base_url, f"http://localhost:{port}", "https://lab.school.example"):
        host = origin.split("://")[1] if "localhost" in origin else None
        headers = {"Origin": origin, **({"Host": host} if host else {})}
        r = post(f"{server.base_url}/api/sessions", headers=headers)
        assert r.status_code == 201, (origin, r.text)
        delete(f"{server.base_url}/api/sessions/{r.json()['id']}")
    # Another port of the same host is another origin.
    r = post(f"{server.base_url}/api/sessions", headers={"Origin": "http://127.0.0.1:1"})
    assert r.status_code == 403


def test_a_telemetry_websocket_from_another_sites_page_is_refused(
    server: ServerProcess,
) -> None:
    sid = post(f"{server.base_url}/api/sessions").json()["id"]
    url = server.base_url.replace("http://", "ws://") + f"/api/sessions/{sid}/telemetry"
    try:
        with pytest.raises(InvalidStatus) as refused:
            connect(url, additional_headers={"Origin": EVIL}, open_timeout=10)
        assert refused.value.response.status_code == 403
        assert b"Origin (header)" in refused.value.response.body
        with connect(url, additional_headers={"Origin": server.base_url}, open_timeout=10) as ws:
            assert post(f"{server.base_url}/api/sessions/{sid}/start").status_code == 200
            assert json.loads(ws.recv(timeout=10))["type"] in ("frame", "event")
    finally:
        delete(f"{server.base_url}/api/sessions/{sid}")


def test_a_foreign_host_is_refused_on_a_loopback_server(server: ServerProcess) -> None:
    """DNS rebinding: a page of evil.example whose name now resolves to 127.0.0.1."""
    for path in ("/", "/api/health", "/api/kbs"):
        r = get(f"{server.base_url}{path}", headers={"Host": "evil.example"})
        assert r.status_code == 400, path
        assert "Host (header)" in r.json()["detail"]
        assert "location" not in r.headers
    port = server.base_url.rsplit(":", 1)[1]
    for host in (f"localhost:{port}", f"127.0.0.1:{port}", f"[::1]:{port}"):
        assert get(f"{server.base_url}/api/health", headers={"Host": host}).status_code == 200
    url = server.base_url.replace("http://", "ws://") + "/api/sessions/x/telemetry"
    with pytest.raises(InvalidStatus) as refused:
        connect(url, additional_headers={"Host": "evil.example"}, open_timeout=10)
    assert refused.value.response.status_code == 400


def test_a_configured_host_list_is_served_and_nothing_else(tmp_path: Path) -> None:
    s = ServerProcess(
        f"sqlite:///{tmp_path / 'h.db'}",
        tmp_path,
        {"EXPERTPID_SCENE_VIEW": "false", "EXPERTPID_ALLOWED_HOSTS": "lab.example,*.school.org"},
    ).start()
    try:
        for host, status in (
            ("lab.example", 200),
            ("lab.example:8443", 200),
            ("room1.school.org", 200),
            ("school.org.evil.example", 400),
            ("localhost", 400),  # the list replaces the loopback default
        ):
            r = get(f"{s.base_url}/api/health", headers={"Host": host})
            assert r.status_code == status, host
    finally:
        s.stop()


def test_every_answer_carries_the_security_headers(server: ServerProcess) -> None:
    answers = {
        "page": get(f"{server.base_url}/"),
        "script": get(f"{server.base_url}/static/app.js"),
        "api": get(f"{server.base_url}/api/health"),
        "404": get(f"{server.base_url}/api/sessions/nope"),
        "422": post(f"{server.base_url}/api/sessions", json={"dt": "x"}),
        "403": post(f"{server.base_url}/api/sessions", headers={"Origin": EVIL}),
        "400": get(f"{server.base_url}/", headers={"Host": "evil.example"}),
    }
    for name, r in answers.items():
        assert r.headers["x-content-type-options"] == "nosniff", name
        assert r.headers["x-frame-options"] == "SAMEORIGIN", name
        csp = r.headers["content-security-policy"]
        assert "frame-ancestors 'self'" in csp, name
    page_csp = dict(
        part.strip().split(" ", 1)
        for part in answers["page"].headers["content-security-policy"].split(";")
    )
    assert page_csp["script-src"] == "'self'"  # no inline script, no eval
    assert page_csp["object-src"] == "'none'"
    page = answers["page"].text
    assert "<script>" not in page and not re.search(r"<[^>]*\son[a-z]+\s*=", page, re.I)


@pytest.mark.parametrize(
    ("origin", "host", "same"),
    [
        ("http://127.0.0.1:8000", "127.0.0.1:8000", True),
        ("https://lab.example", "lab.example", True),  # TLS proxy: the app sees http
        ("http://lab.example:80", "lab.example", True),
        ("http://lab.example:8080", "lab.example", False),
        ("http://lab.example", "lab.example.evil.org", False),
        ("http://[::1]:8000", "[::1]:8000", True),
        ("null", "127.0.0.1:8000", False),  # a sandboxed frame or a file:// page
    ],
)
def test_the_own_origin_is_the_hosts_name_and_port(origin: str, host: str, same: bool) -> None:
    assert same_authority(origin, host) is same


def test_configured_origins_are_compared_without_default_ports() -> None:
    check = OriginCheck(lambda *a: None, ["HTTPS://Lab.School.Example:443"])
    assert normalize_origin("https://lab.school.example") in check.allowed
    headers = [(b"origin", b"https://lab.school.example"), (b"host", b"other")]
    assert check.problem({"type": "http", "method": "POST", "headers": headers}) is None
