"""Pure ASGI middleware: the request-body size limit; trusted proxies; the Host and Origin
checks; the security headers.

The limit is enforced on the bytes actually received, so a chunked body without
Content-Length is cut off as soon as it passes the limit; a declared Content-Length above
it is refused before reading anything. The body is buffered (it is small by construction)
and replayed to the app, which never sees a request over the limit.

Before answering 413 the rest of a moderately oversized body is read and dropped (up to
DRAIN_FACTOR times the limit): closing a connection with unread data makes the kernel reset
it, and the client would lose the answer. Beyond that the connection is simply closed.
"""

from __future__ import annotations

import ipaddress
import json
from collections.abc import Awaitable, Callable, MutableMapping
from typing import Any

Scope = MutableMapping[str, Any]
Message = MutableMapping[str, Any]
Receive = Callable[[], Awaitable[Message]]
Send = Callable[[Message], Awaitable[None]]
ASGIApp = Callable[[Scope, Receive, Send], Awaitable[None]]

DRAIN_FACTOR = 8


class BodySizeLimit:
    def __init__(self, app: ASGIApp, max_bytes: int) -> None:
        self.app = app
        self.max_bytes = max_bytes

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        declared = _header(scope, b"content-length")
        if declared is not None:
            if not declared.isdigit():
                await _problem(send, 400, "Content-Length: not a number of bytes")
                return
            if int(declared) > self.max_bytes:
                if int(declared) <= DRAIN_FACTOR * self.max_bytes:
                    await self._drain(receive, 0)
                await _problem(send, 413, self._too_large(f"declares {int(declared)} bytes"))
                return
        chunks: list[bytes] = []
        total = 0
        while True:
            message = await receive()
            if message["type"] == "http.disconnect":
                return  # the client left before sending its body: nobody to answer
            body = message.get("body", b"")
            total += len(body)
            if total > self.max_bytes:
                if message.get("more_body", False):
                    await self._drain(receive, total)
                await _problem(send, 413, self._too_large(f"sent more than {self.max_bytes}"))
                return
            chunks.append(body)
            if not message.get("more_body", False):
                break
        buffered: Message | None = {
            "type": "http.request",
            "body": b"".join(chunks),
            "more_body": False,
        }

        async def replay() -> Message:
            nonlocal buffered
            if buffered is not None:
                message, buffered = buffered, None
                return message
            return await receive()

        await self.app(scope, replay, send)

    async def _drain(self, receive: Receive, received: int) -> None:
        while received <= DRAIN_FACTOR * self.max_bytes:
            message = await receive()
            if message["type"] != "http.request":
                return
            received += len(message.get("body", b""))
            if not message.get("more_body", False):
                return

    def _too_large(self, what: str) -> str:
        return f"request body: too large ({what}; the limit is {self.max_bytes} bytes)"


def _header(scope: Scope, name: bytes) -> str | None:
    for key, value in scope.get("headers", []):
        if key.lower() == name:
            return bytes(value).decode("latin-1").strip()
    return None


async def _problem(send: Send, status: int, detail: str) -> None:
    body = json.dumps({"detail": detail, "problems": [detail]}).encode()
    await send(
        {
            "type": "http.response.start",
            "status": status,
            "headers": [
                (b"content-type", b"application/json"),
                (b"content-length", str(len(body)).encode()),
                (b"connection", b"close"),
            ],
        }
    )
    await send({"type": "http.response.body", "body": body})


class HeadAsGet:
    """HEAD is GET without the body (RFC 9110, 9.3.2), on every GET route: the status and
    headers (Content-Length, ETag) are GET's."""

    def __init__(self, app: ASGIApp) -> None:
        self.app = app

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http" or scope["method"] != "HEAD":
            await self.app(scope, receive, send)
            return

        async def headers_only(message: Message) -> None:
            if message["type"] == "http.response.body":
                message = {**message, "body": b""}
            await send(message)

        await self.app({**scope, "method": "GET"}, receive, headers_only)


# --- who is behind a proxy -------------------------------------------------------------------


def _headers(scope: Scope, name: bytes) -> list[str]:
    return [bytes(v).decode("latin-1") for k, v in scope.get("headers", []) if k.lower() == name]


class TrustedProxies:
    """X-Forwarded-For and X-Forwarded-Proto, believed only from the proxies named
    (EXPERTPID_TRUSTED_PROXIES: addresses or networks). From a trusted peer the client is the
    first address, counting from the right of X-Forwarded-For, that is not itself a trusted
    proxy; from any other peer the headers are ignored and the peer is the client. The
    result replaces the scope's `client` (and `scheme`), so that everything after it, the
    rate buckets and the quotas included, sees one answer."""

    def __init__(self, app: ASGIApp, trusted: list[str]) -> None:
        self.app = app
        self.networks = [ipaddress.ip_network(t, strict=False) for t in trusted]

    def trusts(self, address: str) -> bool:
        try:
            ip = ipaddress.ip_address(address.strip("[]"))
        except ValueError:
            return False
        if isinstance(ip, ipaddress.IPv6Address) and ip.ipv4_mapped is not None:
            ip = ip.ipv4_mapped
        return any(ip in net for net in self.networks)

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        peer = scope.get("client")
        if scope["type"] not in ("http", "websocket") or not self.networks or not peer:
            await self.app(scope, receive, send)
            return
        host, port = peer[0], peer[1]
        if self.trusts(host):
            hops = [h.strip() for v in _headers(scope, b"x-forwarded-for") for h in v.split(",")]
            for hop in reversed([h for h in hops if h]):
                if not self.trusts(host):
                    break
                try:
                    ipaddress.ip_address(hop.strip("[]"))
                except ValueError:
                    break  # not an address: the last trusted proxy is the best we know
                host, port = hop.strip("[]"), 0
            scope = {**scope, "client": (host, port)}
            proto = [p.strip().lower() for v in _headers(scope, b"x-forwarded-proto")
                     for p in v.split(",") if p.strip()]  # fmt: skip
            if proto and proto[-1] in ("http", "https"):
                secure = proto[-1] == "https"
                if scope["type"] == "websocket":
                    scope["scheme"] = "wss" if secure else "ws"
                else:
                    scope["scheme"] = proto[-1]
        await self.app(scope, receive, send)


# --- cross-site protection -------------------------------------------------------------------

LOOPBACK_NAMES = ("localhost", "127.0.0.1", "[::1]")
UNSAFE_METHODS = frozenset({"POST", "PUT", "PATCH", "DELETE"})
_DEFAULT_PORTS = {"http": "80", "https": "443", "ws": "80", "wss": "443"}


def split_host(value: str) -> tuple[str, str]:
    """'Host' or origin authority -> (name in lower case, port or '')."""
    value = value.strip().lower()
    if value.startswith("["):
        end = value.find("]")
        if end < 0:
            return value, ""
        name, rest = value[: end + 1], value[end + 1 :]
        return name, rest[1:] if rest.startswith(":") else ""
    name, _, port = value.partition(":")
    return name, port


def is_loopback_bind(host: str) -> bool:
    """Whether `expertpid serve` binds only to loopback (then the Host list defaults to the
    loopback names)."""
    h = host.strip().strip("[]").lower()
    if h == "localhost":
        return True
    try:
        return ipaddress.ip_address(h).is_loopback
    except ValueError:
        return False


def default_allowed_hosts(bind_host: str, configured: list[str] | None) -> list[str] | None:
    """The Host names served: the configured list; else the loopback names when bound to
    loopback; else None (any)."""
    if configured is not None:
        return None if "*" in configured else configured
    return list(LOOPBACK_NAMES) if is_loopback_bind(bind_host) else None


def _short(value: str, limit: int = 100) -> str:
    return value if len(value) <= limit else value[:limit] + "..."


async def refuse(scope: Scope, send: Send, status: int, detail: str) -> None:
    """A problem answer to an HTTP request, or the refusal of a websocket upgrade (with the
    same body, where the server supports denial responses; else a close before accept)."""
    if scope["type"] == "http":
        await _problem(send, status, detail)
        return
    if "websocket.http.response" in scope.get("extensions", {}):
        body = json.dumps({"detail": detail, "problems": [detail]}).encode()
        await send(
            {
                "type": "websocket.http.response.start",
                "status": status,
                "headers": [
                    (b"content-type", b"application/json"),
                    (b"content-length", str(len(body)).encode()),
                ],
            }
        )
        await send({"type": "websocket.http.response.body", "body": body})
    else:
        await send({"type": "websocket.close", "code": 1008, "reason": detail[:120]})


class HostCheck:
    """400 for a request whose Host is not a name of this server (DNS rebinding: a page of
    another site whose name resolves to 127.0.0.1 would otherwise be served by a laptop's
    lab). `allowed`: names (any port), name:port, *.domain, or None for any."""

    def __init__(self, app: ASGIApp, allowed: list[str] | None) -> None:
        self.app = app
        self.names: set[str] = set()
        self.exact: set[tuple[str, str]] = set()
        self.domains: list[str] = []
        for entry in allowed or []:
            if entry.startswith("*."):
                self.domains.append(entry[1:].lower())
                continue
            name, port = split_host(entry)
            if port:
                self.exact.add((name, port))
            else:
                self.names.add(name)
        self.open = allowed is None

    def allows(self, host: str) -> bool:
        name, port = split_host(host)
        if not name:
            return False
        return (
            name in self.names
            or (name, port) in self.exact
            or any(name.endswith(d) for d in self.domains)
        )

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if self.open or scope["type"] not in ("http", "websocket"):
            await self.app(scope, receive, send)
            return
        host = _header(scope, b"host") or ""
        if not self.allows(host):
            await refuse(
                scope,
                send,
                400,
                f"Host (header): {_short(host)!r} is not a name of this server (set "
                "EXPERTPID_ALLOWED_HOSTS to serve it)",
            )
            return
        await self.app(scope, receive, send)


def normalize_origin(origin: str) -> str:
    """scheme://host[:port] in lower case, without a default port."""
    scheme, sep, rest = origin.strip().lower().partition("://")
    if not sep:
        return origin.strip().lower()
    name, port = split_host(rest.rstrip("/"))
    if port == _DEFAULT_PORTS.get(scheme):
        port = ""
    return f"{scheme}://{name}{':' + port if port else ''}"


def same_authority(origin: str, host: str) -> bool:
    """Whether a browser's Origin names this server as the request's Host does: the same name
    and port. The scheme is not compared (behind a TLS proxy the app sees http where the
    browser sees https); a Host without a port matches the origin's default port."""
    scheme, sep, rest = origin.strip().lower().partition("://")
    if not sep or not host:
        return False
    oname, oport = split_host(rest.rstrip("/"))
    oport = oport or _DEFAULT_PORTS.get(scheme, "")
    hname, hport = split_host(host)
    if oname != hname:
        return False
    return oport in ("80", "443") if not hport else hport == oport


class OriginCheck:
    """403 for a state-changing request (POST, PUT, PATCH, DELETE) or a websocket upgrade
    sent by a browser on behalf of another site: its Origin is neither this server's own nor
    in `allowed` (EXPERTPID_ALLOWED_ORIGINS), or, without Origin, it says
    `Sec-Fetch-Site: cross-site`. A request without either header (curl, the CLI, scripts)
    is not a browser's and passes; reads (GET, HEAD) pass, their answers are not shared with
    another site (no CORS)."""

    def __init__(self, app: ASGIApp, allowed: list[str]) -> None:
        self.app = app
        self.allowed = {normalize_origin(o) for o in allowed}

    def problem(self, scope: Scope) -> str | None:
        origin = _header(scope, b"origin")
        if origin is not None:
            if normalize_origin(origin) in self.allowed:
                return None
            if same_authority(origin, _header(scope, b"host") or ""):
                return None
            return (
                f"Origin (header): a page of {_short(origin)!r} may not change anything here "
                "(not this server's origin, nor in EXPERTPID_ALLOWED_ORIGINS)"
            )
        if (_header(scope, b"sec-fetch-site") or "").lower() == "cross-site":
            return "Sec-Fetch-Site (header): a cross-site request may not change anything here"
        return None

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        checked = scope["type"] == "websocket" or (
            scope["type"] == "http" and scope["method"] in UNSAFE_METHODS
        )
        if checked:
            problem = self.problem(scope)
            if problem is not None:
                await refuse(scope, send, 403, problem)
                return
        await self.app(scope, receive, send)


# --- headers on every answer -----------------------------------------------------------------


class SecurityHeaders:
    """nosniff, frame options, referrer policy and a Content-Security-Policy on every HTTP
    answer (and websocket refusal) that does not set its own. `policy(scope)` gives the CSP
    for a request (app.csp: the page's, the 3D view's, the API docs')."""

    def __init__(self, app: ASGIApp, policy: Callable[[Scope], str]) -> None:
        self.app = app
        self.policy = policy

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] not in ("http", "websocket"):
            await self.app(scope, receive, send)
            return

        async def with_headers(message: Message) -> None:
            if message["type"] in ("http.response.start", "websocket.http.response.start"):
                headers = list(message.get("headers", []))
                present = {bytes(k).lower() for k, _ in headers}
                for name, value in (
                    (b"x-content-type-options", b"nosniff"),
                    (b"x-frame-options", b"SAMEORIGIN"),
                    (b"referrer-policy", b"same-origin"),
                    (b"content-security-policy", self.policy(scope).encode("latin-1")),
                ):
                    if name not in present:
                        headers.append((name, value))
                message = {**message, "headers": headers}
            await send(message)

        await self.app(scope, receive, with_headers)
