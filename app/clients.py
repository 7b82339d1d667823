"""Who the client is, and what it holds: one place for "which browser sent this".

Each browser gets an anonymous client id on first contact: a signed cookie (`expertpid_client`,
HMAC-SHA256 with the server's secret, EXPERTPID_CLIENT_SECRET; HttpOnly, SameSite=Lax). No
login: the id only tells two browsers behind one address (a school's NAT) apart.
`client_key(request_or_scope)` is the key that per-client limits use: the cookie's id when the
request presented a valid one, else the client's address (a client that keeps no cookies,
curl or a script, is one client per address). The address is the peer's, or the one a trusted
proxy names (app.middleware.TrustedProxies runs first).

`Holdings` counts what each client and each address holds at once (live sessions, tuning
jobs) against two quotas: a tight one per client and a looser backstop per address. The
instructor (the token, when one is configured) is exempt.
"""

from __future__ import annotations

import base64
import hashlib
import hmac
import itertools
import logging
import math
import secrets
import threading
from collections.abc import AsyncIterator, Callable, Iterator, Mapping, MutableMapping
from contextlib import contextmanager
from dataclasses import dataclass
from http.cookies import CookieError, SimpleCookie
from typing import Any

from fastapi import Request

from app.access import exempt_from_shares
from app.errors import ApiError
from app.settings import Settings

__all__ = [
    "COOKIE",
    "Claim",
    "Client",
    "ClientIdentity",
    "ClientIds",
    "Holdings",
    "QuotaExceeded",
    "announce_ids",
    "client_address",
    "client_key",
    "client_of",
    "session_quota",
    "tune_quota",
]

log = logging.getLogger("uvicorn.error")

COOKIE = "expertpid_client"
COOKIE_MAX_AGE_S = 30 * 24 * 3600
"""A browser keeps its id for a month (a course's weeks), then gets a new one."""
SCOPE_KEY = "expertpid.client"
_SIGNED = b"expertpid-client-id:"
_ID_BYTES = 12
_SIG_CHARS = 22  # 132 bits of the HMAC, base64url
QUOTA_RETRY_AFTER_S = 10


def _b64(data: bytes) -> str:
    return base64.urlsafe_b64encode(data).decode("ascii").rstrip("=")


class ClientIds:
    """Mints and checks signed client ids: `<id>.<signature>`."""

    def __init__(self, secret: bytes) -> None:
        if len(secret) < 16:
            raise ValueError("the client-id secret needs at least 16 bytes")
        self._secret = secret

    @classmethod
    def from_settings(cls, settings: Settings) -> ClientIds:
        """The configured secret, or a fresh one (`announce_ids` says so in the log: ids then
        end at a restart, and replicas, which must share one, would refuse each other's)."""
        if settings.client_secret is not None:
            return cls(settings.client_secret.get_secret_value().encode("utf-8"))
        return cls(secrets.token_bytes(32))

    def _signature(self, client_id: str) -> str:
        digest = hmac.new(self._secret, _SIGNED + client_id.encode("ascii"), hashlib.sha256)
        return _b64(digest.digest())[:_SIG_CHARS]

    def mint(self) -> str:
        """A new cookie value."""
        client_id = _b64(secrets.token_bytes(_ID_BYTES))
        return f"{client_id}.{self._signature(client_id)}"

    def verify(self, value: str) -> str | None:
        """The id of a cookie value this server (or a replica with the same secret) signed;
        None for anything else."""
        client_id, dot, signature = value.partition(".")
        if not dot or not client_id or len(client_id) > 32 or not client_id.isascii():
            return None
        if not hmac.compare_digest(self._signature(client_id), signature):
            return None
        return client_id


def announce_ids(settings: Settings) -> None:
    """Log lines at start: where the client ids' key comes from, and a share per address
    that lets one address take every session."""
    if settings.client_secret is None:
        log.info(
            "no EXPERTPID_CLIENT_SECRET: generated one for this run; client ids (the "
            "expertpid_client cookie) last until a restart"
        )
    if settings.address_max_sessions >= settings.max_sessions:
        log.warning(
            "EXPERTPID_ADDRESS_MAX_SESSIONS=%d is not below EXPERTPID_MAX_SESSIONS=%d: the "
            "clients of one address can take every session",
            settings.address_max_sessions,
            settings.max_sessions,
        )


@dataclass(frozen=True)
class Client:
    """Who sent a request: the id of the valid cookie it presented (None if none), and its
    address."""

    id: str | None
    address: str

    @property
    def key(self) -> str:
        return f"client:{self.id}" if self.id is not None else f"address:{self.address}"


def _scope_of(conn: Any) -> Mapping[str, Any]:
    scope = getattr(conn, "scope", conn)
    if not isinstance(scope, Mapping):
        raise TypeError("client_key takes a Request, a WebSocket or an ASGI scope")
    return scope


def client_address(conn: Any) -> str:
    """The client's address (after the trusted proxies' X-Forwarded-For)."""
    peer = _scope_of(conn).get("client")
    return str(peer[0]) if peer else "unknown"


def client_of(conn: Any) -> Client:
    """Who sent this request or opened this websocket (Request, WebSocket or ASGI scope)."""
    scope = _scope_of(conn)
    found = scope.get(SCOPE_KEY)
    if isinstance(found, Client):
        return found
    return Client(None, client_address(scope))  # ClientIdentity not installed: the address


def client_key(conn: Any) -> str:
    """The key of per-client limits: `client:<id>` for a browser with a valid cookie,
    `address:<ip>` otherwise."""
    return client_of(conn).key


def _cookie_value(scope: Mapping[str, Any]) -> str | None:
    for name, value in scope.get("headers", []):
        if name != b"cookie":
            continue
        jar: SimpleCookie = SimpleCookie()
        try:
            jar.load(bytes(value).decode("latin-1"))
        except CookieError:
            continue
        morsel = jar.get(COOKIE)
        if morsel is not None:
            return morsel.value
    return None


Scope = MutableMapping[str, Any]
Message = MutableMapping[str, Any]
ASGIApp = Callable[..., Any]


class ClientIdentity:
    """ASGI middleware: puts the `Client` of each HTTP request and websocket into its scope,
    and gives a browser without a valid id a new one (Set-Cookie on the answer). A new id
    counts from the next request on: one that presented none is its address."""

    def __init__(self, app: ASGIApp, ids: ClientIds, root_path: str = "") -> None:
        self.app = app
        self.ids = ids
        self.path = root_path.rstrip("/") or "/"

    async def __call__(self, scope: Scope, receive: Any, send: Any) -> None:
        if scope["type"] not in ("http", "websocket"):
            await self.app(scope, receive, send)
            return
        value = _cookie_value(scope)
        client_id = self.ids.verify(value) if value else None
        scope = {**scope, SCOPE_KEY: Client(client_id, client_address(scope))}
        if client_id is not None or scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        cookie = self._set_cookie(self.ids.mint(), scope.get("scheme") == "https")

        async def with_cookie(message: Message) -> None:
            if message["type"] == "http.response.start":
                message = {**message, "headers": [*message.get("headers", []), cookie]}
            await send(message)

        await self.app(scope, receive, with_cookie)

    def _set_cookie(self, value: str, secure: bool) -> tuple[bytes, bytes]:
        parts = [f"{COOKIE}={value}", f"Path={self.path}", f"Max-Age={COOKIE_MAX_AGE_S}",
                 "HttpOnly", "SameSite=Lax"]  # fmt: skip
        if secure:
            parts.append("Secure")
        return b"set-cookie", "; ".join(parts).encode("latin-1")


# --- quotas ---------------------------------------------------------------------------------


class QuotaExceeded(Exception):
    def __init__(self, problem: str, retry_after_s: int) -> None:
        self.problem = problem
        self.retry_after_s = retry_after_s
        super().__init__(problem)


class Claim:
    """A place taken in the holdings while the thing is made; `hold(id)` keeps it for that
    id, leaving without it gives the place back."""

    def __init__(self, holdings: Holdings | None, token: str) -> None:
        self._holdings = holdings
        self._token = token
        self.held: str | None = None

    def hold(self, thing_id: str) -> None:
        if self._holdings is not None:
            self._holdings._bind(self._token, thing_id)
        self.held = thing_id


_pending = itertools.count()


class Holdings:
    """What each client and each address holds at once, for one kind of thing.

    `alive(id)` says whether a thing still exists (a session not yet deleted or expired, a
    job not yet ended): the holdings forget the others, so nothing has to tell them."""

    def __init__(
        self,
        what: str,
        per_client: int,
        per_address: int,
        settings: tuple[str, str],
        alive: Callable[[str], bool],
        retry_after_s: int = QUOTA_RETRY_AFTER_S,
    ) -> None:
        self.what = what
        self.per_client = per_client
        self.per_address = per_address
        self.client_setting, self.address_setting = settings
        self.alive = alive
        self.retry_after_s = retry_after_s
        self._held: dict[str, tuple[str, str, bool]] = {}  # token -> (key, address, bound)
        self._ids: dict[str, str] = {}  # token -> thing id
        self._lock = threading.Lock()

    @contextmanager
    def claim(self, client: Client) -> Iterator[Claim]:
        """Take a place for `client`, or raise QuotaExceeded."""
        token = f"pending-{next(_pending)}"
        with self._lock:
            self._forget_ended()
            mine = sum(1 for key, _, _ in self._held.values() if key == client.key)
            theirs = sum(1 for _, addr, _ in self._held.values() if addr == client.address)
            if mine >= self.per_client:
                raise QuotaExceeded(
                    f"(request): this client already holds {mine} {self.what} (at most "
                    f"{self.per_client}, {self.client_setting}); end one or wait for one to end",
                    self.retry_after_s,
                )
            if theirs >= self.per_address:
                raise QuotaExceeded(
                    f"(request): your address already holds {theirs} {self.what} (at most "
                    f"{self.per_address}, {self.address_setting}); try again when one has ended",
                    self.retry_after_s,
                )
            self._held[token] = (client.key, client.address, False)
        claim = Claim(self, token)
        try:
            yield claim
        finally:
            if claim.held is None:
                with self._lock:
                    self._held.pop(token, None)

    def _bind(self, token: str, thing_id: str) -> None:
        with self._lock:
            entry = self._held.get(token)
            if entry is not None:
                self._held[token] = (entry[0], entry[1], True)
                self._ids[token] = thing_id

    def _forget_ended(self) -> None:
        for token, thing_id in list(self._ids.items()):
            if not self.alive(thing_id):
                del self._ids[token]
                self._held.pop(token, None)

    def count(self, client: Client | None = None) -> int:
        """Things held (by this client, or by everyone), ended ones forgotten first."""
        with self._lock:
            self._forget_ended()
            if client is None:
                return len(self._held)
            return sum(1 for key, _, _ in self._held.values() if key == client.key)


def _exempt(request: Request) -> bool:
    settings: Settings = request.app.state.settings
    return exempt_from_shares(settings, request.headers.get("authorization"))


def _quota(name: str) -> Callable[[Request], AsyncIterator[Claim]]:
    async def dependency(request: Request) -> AsyncIterator[Claim]:
        holdings: Holdings | None = getattr(request.app.state, name, None)
        if holdings is None or _exempt(request):
            yield Claim(None, "")
            return
        try:
            with holdings.claim(client_of(request)) as claim:
                yield claim
        except QuotaExceeded as exc:
            raise ApiError(
                429, [exc.problem], {"Retry-After": str(max(1, math.ceil(exc.retry_after_s)))}
            ) from None

    return dependency


session_quota = _quota("session_holdings")
"""A route dependency: a place among the client's live sessions (429 when it has its share);
the route calls `claim.hold(session_id)` once the session exists."""
tune_quota = _quota("tune_holdings")
"""The same for tuning jobs."""
