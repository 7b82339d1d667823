"""Fair limits in a classroom (app/clients.py), against a real `expertpid serve`: each browser
gets an anonymous client id in a signed cookie; the sessions and tuning jobs a client holds
at once are its own quota, the clients of one address share a looser backstop, the
instructor is exempt; X-Forwarded-For is believed only from the proxies named in
EXPERTPID_TRUSTED_PROXIES."""

from __future__ import annotations

import base64
import hashlib
import hmac
from collections.abc import Iterator
from contextlib import closing
from functools import partial
from pathlib import Path
from typing import Any

import httpx
import pytest
from library_support import ServerProcess

from app.clients import COOKIE, Client, ClientIds, Holdings
from app.middleware import TrustedProxies

SECRET = "a-class-secret-of-thirty-two-chars"
TOKEN = "instructor-token-for-quotas"
INSTRUCTOR = {"Authorization": f"Bearer {TOKEN}"}

TIMEOUT_S = 30.0  # a loaded machine answers slowly, not wrongly
get = partial(httpx.get, timeout=TIMEOUT_S)
post = partial(httpx.post, timeout=TIMEOUT_S)


def signature_of(client_id: str) -> str:
    """The cookie's signature computed here, independently of app.clients."""
    mac = hmac.new(SECRET.encode(), b"expertpid-client-id:" + client_id.encode(), hashlib.sha256)
    return base64.urlsafe_b64encode(mac.digest()).decode().rstrip("=")[:22]


def start_server(tmp_path: Path, **env: str) -> ServerProcess:
    base = {
        "EXPERTPID_CLIENT_SECRET": SECRET,
        "EXPERTPID_INSTRUCTOR_TOKEN": TOKEN,
        "EXPERTPID_SCENE_VIEW": "false",
    }
    return ServerProcess(f"sqlite:///{tmp_path / 'clients.db'}", tmp_path, {**base, **env}).start()


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[ServerProcess]:
    """A class of 60 on one address: 2 sessions each, 120 for the address, room for all."""
    s = start_server(
        tmp_path_factory.mktemp("clients"),
        EXPERTPID_MAX_SESSIONS="130",
        EXPERTPID_ADDRESS_MAX_SESSIONS="120",
        EXPERTPID_SESSION_BURST="1000",
        EXPERTPID_TUNE_MAX_JOBS="4",
    )
    yield s
    s.stop()


def browser(server: ServerProcess) -> httpx.Client:
    """A client that keeps cookies, as a browser does; it loads the page first."""
    c = httpx.Client(base_url=server.base_url, timeout=30)
    assert c.get("/").status_code == 200
    return c


def free_all(server: ServerProcess) -> None:
    with httpx.Client(base_url=server.base_url, timeout=30, headers=INSTRUCTOR) as c:
        for item in c.get("/api/sessions").json()["items"]:
            c.delete(f"/api/sessions/{item['id']}")


def test_a_browser_gets_a_signed_anonymous_id_once(server: ServerProcess) -> None:
    with httpx.Client(base_url=server.base_url, timeout=30) as c:
        first = c.get("/api/health")
        cookie = first.headers["set-cookie"]
        assert "HttpOnly" in cookie and "SameSite=Lax" in cookie and "Path=/" in cookie
        client_id, _, signature = c.cookies[COOKIE].partition(".")
        assert len(client_id) >= 16 and signature == signature_of(client_id)
        again = c.get("/api/health")
        assert "set-cookie" not in again.headers  # it kept its id


def test_a_forged_id_is_no_id(server: ServerProcess) -> None:
    """A cookie whose signature is not the server's is replaced, and its holder counted by
    its address: forging ids does not multiply a script's share."""
    free_all(server)
    forged = f"pretend-id.{signature_of('another-id')}"
    with httpx.Client(base_url=server.base_url, timeout=30) as c:
        r = c.get("/api/health", headers={"Cookie": f"{COOKIE}={forged}"})
        assert COOKIE in r.headers["set-cookie"] and forged not in r.headers["set-cookie"]
    codes = []
    for i in range(3):  # each with a new forged id: all are one client, the address
        fake = f"forged{i}.{signature_of(f'forged{i}')[:-1]}x"
        codes.append(
            post(
                f"{server.base_url}/api/sessions", headers={"Cookie": f"{COOKIE}={fake}"}
            ).status_code
        )
    assert codes == [201, 201, 429]
    free_all(server)


def test_one_client_cannot_take_more_than_its_share_of_sessions(server: ServerProcess) -> None:
    free_all(server)
    with closing(browser(server)) as c:
        made = [c.post("/api/sessions") for _ in range(2)]
        assert [r.status_code for r in made] == [201, 201]
        refused = c.post("/api/sessions")
        assert refused.status_code == 429
        assert refused.headers["retry-after"].isdigit()
        assert "EXPERTPID_CLIENT_MAX_SESSIONS" in refused.json()["detail"]
        with closing(browser(server)) as neighbour:  # same address, another browser: its own share
            assert neighbour.post("/api/sessions").status_code == 201
        # Ending one gives the place back.
        assert c.delete(f"/api/sessions/{made[0].json()['id']}").status_code == 204
        assert c.post("/api/sessions").status_code == 201
    free_all(server)


def test_sixty_clients_behind_one_address_each_get_their_share(server: ServerProcess) -> None:
    """A school's NAT: 60 browsers on one address each make their 2 sessions; the 61st
    browser meets the address's backstop (120), which names its setting."""
    free_all(server)
    clients = [browser(server) for _ in range(61)]
    try:
        codes = [c.post("/api/sessions").status_code for c in clients[:60] for _ in range(2)]
        assert codes == [201] * 120
        last = clients[60].post("/api/sessions")
        assert last.status_code == 429
        assert "EXPERTPID_ADDRESS_MAX_SESSIONS" in last.json()["detail"]
        listed = get(f"{server.base_url}/api/sessions", headers=INSTRUCTOR).json()
        assert len(listed["items"]) == 120
    finally:
        for c in clients:
            c.close()
        free_all(server)


def test_the_instructor_is_exempt_from_the_quotas(server: ServerProcess) -> None:
    free_all(server)
    with closing(browser(server)) as c:
        codes = [c.post("/api/sessions", headers=INSTRUCTOR).status_code for _ in range(4)]
        assert codes == [201] * 4
        assert c.post("/api/sessions").status_code == 201  # not counted against the browser
    free_all(server)


TUNE = {"scenarios": ["rear"], "budget": 2000, "duration_s": 20.0}


def test_one_client_runs_one_tuning_job_at_a_time(server: ServerProcess) -> None:
    with closing(browser(server)) as c, closing(browser(server)) as other:
        first = c.post("/api/tune", json=TUNE)
        assert first.status_code == 202, first.text
        try:
            second = c.post("/api/tune", json=TUNE)
            assert second.status_code == 429
            assert "EXPERTPID_CLIENT_MAX_TUNE_JOBS" in second.json()["detail"]
            theirs = other.post("/api/tune", json=TUNE)
            assert theirs.status_code == 202, theirs.text
            assert other.delete(f"/api/tune/{theirs.json()['id']}").status_code == 202
        finally:
            c.delete(f"/api/tune/{first.json()['id']}")


def holdings(per_client: int, per_address: int) -> Holdings:
    return Holdings("things", per_client, per_address, ("C", "A"), alive=lambda _id: True)


def test_holdings_count_each_client_and_each_address() -> None:
    h = holdings(per_client=2, per_address=3)
    a1, a2, b1 = Client("a1", "10.0.0.1"), Client("a2", "10.0.0.1"), Client("b1", "10.0.0.2")
    for who, n in ((a1, 2), (a2, 1), (b1, 2)):
        for i in range(n):
            with h.claim(who) as claim:
                claim.hold(f"{who.id}-{i}")
    assert (h.count(a1), h.count(a2), h.count(b1), h.count()) == (2, 1, 2, 5)
    with pytest.raises(Exception, match="at most 2, C"), h.claim(a1):
        pass
    with pytest.raises(Exception, match="at most 3, A"), h.claim(Client("a3", "10.0.0.1")):
        pass
    with h.claim(Client("b2", "10.0.0.2")):
        pass  # a claim never held (the creation failed) gives its place back
    assert h.count() == 5


def test_ended_things_free_their_places() -> None:
    alive = {"x"}
    h = Holdings("things", 1, 5, ("C", "A"), alive=lambda thing: thing in alive)
    me = Client("me", "10.0.0.1")
    with h.claim(me) as claim:
        claim.hold("x")
    with pytest.raises(Exception, match="already holds 1"), h.claim(me):
        pass
    alive.clear()  # deleted or expired: nobody tells the holdings, they ask
    alive.add("y")
    with h.claim(me) as claim:
        claim.hold("y")
    assert h.count(me) == 1


def test_a_signed_id_verifies_only_with_the_same_secret() -> None:
    ours, theirs = ClientIds(SECRET.encode()), ClientIds(b"another-secret-of-enough-bytes")
    value = ours.mint()
    client_id = value.partition(".")[0]
    assert ours.verify(value) == client_id
    assert value.partition(".")[2] == signature_of(client_id)
    assert theirs.verify(value) is None
    assert ours.verify(client_id + ".") is None and ours.verify("x" * 40 + ".y") is None


# --- who the client is behind a proxy ----------------------------------------------------


def seen_client(trusted: list[str], peer: str, forwarded: str | None) -> Any:
    """The scope's client after TrustedProxies, for a request from `peer`."""
    seen: dict[str, Any] = {}

    async def app(scope: Any, receive: Any, send: Any) -> None:
        seen["client"] = scope["client"][0]

    headers = [(b"x-forwarded-for", forwarded.encode())] if forwarded is not None else []
    scope = {"type": "http", "client": (peer, 5000), "headers": headers}
    import asyncio

    asyncio.run(TrustedProxies(app, trusted)(scope, None, None))  # type: ignore[arg-type]
    return seen["client"]


@pytest.mark.parametrize(
    ("trusted", "peer", "forwarded", "client"),
    [
        ([], "127.0.0.1", "1.2.3.4", "127.0.0.1"),  # nothing trusted by default
        (["10.0.0.5"], "127.0.0.1", "1.2.3.4", "127.0.0.1"),  # not a named proxy
        (["10.0.0.5"], "10.0.0.5", "1.2.3.4", "1.2.3.4"),
        (["10.0.0.0/8"], "10.0.0.5", "6.6.6.6, 1.2.3.4, 10.1.1.1", "1.2.3.4"),  # chain
        (["10.0.0.5"], "10.0.0.5", "garbage", "10.0.0.5"),
        (["10.0.0.5"], "10.0.0.5", None, "10.0.0.5"),
        (["::1"], "::1", "2001:db8::7", "2001:db8::7"),
    ],
)
def test_x_forwarded_for_is_believed_only_from_named_proxies(
    trusted: list[str], peer: str, forwarded: str | None, client: str
) -> None:
    """The client is the first address from the right that is not a trusted proxy; what a
    client wrote to the left of it is not believed."""
    assert seen_client(trusted, peer, forwarded) == client


def sessions_from_forwarded(server: ServerProcess) -> list[int]:
    """Three cookie-less creations claiming three different addresses."""
    return [
        post(
            f"{server.base_url}/api/sessions", headers={"X-Forwarded-For": f"203.0.113.{i}"}
        ).status_code
        for i in range(3)
    ]


def test_a_local_client_cannot_claim_other_addresses_by_default(server: ServerProcess) -> None:
    """No proxy is trusted by default, 127.0.0.1 neither: the header changes nothing."""
    free_all(server)
    assert sessions_from_forwarded(server) == [201, 201, 429]
    free_all(server)


def test_behind_a_trusted_proxy_each_forwarded_address_is_a_client(tmp_path: Path) -> None:
    s = start_server(tmp_path, EXPERTPID_TRUSTED_PROXIES="127.0.0.1")
    try:
        assert sessions_from_forwarded(s) == [201, 201, 201]
    finally:
        s.stop()
