"""uvicorn's HTTP/1.1 protocol (h11) with the timers and the connection bound it lacks.

uvicorn closes an idle keep-alive connection only after a response; a connection that sends
nothing, half its headers, or announces a body it never sends stays open for ever, and enough
of them exhaust the process's file descriptors. Here every connection has a deadline for the
headers of its next request (`header_timeout_s`, armed when it opens and after each
response) and one for the whole body of a request (`body_timeout_s`, armed when its headers
are in). Missing a deadline ends the connection with 408 (when no answer has begun).

At most `max_connections` are open at once. A new connection above the bound first evicts
the connection that has waited longest for its request headers (an idle one: closing it
loses nothing); when every connection is busy with a request, the new one is refused with
503. Each of these conditions is logged once when it starts (with a count when it recurs
later), never once per connection.

A websocket is an HTTP connection until its upgrade, and then no more: the header and body
deadlines end at the upgrade (a websocket's own idle rule is uvicorn's ping and pong,
`ws_ping_interval` / `ws_ping_timeout`), and it no longer counts toward `max_connections`.
Websockets have their own bound, `max_websockets` (503 above it), and a share per client,
`websockets_per_client` (429 above it), the client being `client_key(scope)`; so one
client's websockets cannot lock out other clients' HTTP or websockets.

This extends uvicorn's H11Protocol through names it does not publish;
tests/test_protocol_names.py says which of them an installed uvicorn lacks, and
pyproject.toml bounds uvicorn to the versions tested.
"""

from __future__ import annotations

import asyncio
import json
import logging
import time
from collections import Counter
from typing import Any

import h11
from uvicorn.protocols.http.h11_impl import H11Protocol

log = logging.getLogger("uvicorn.error")  # uvicorn configures its handler and level

LINGER_S = 1.0
_WAITING = "headers"
_BODY = "body"


def client_key(scope: dict[str, Any]) -> str:
    """Who "the client" of a connection is, for its share of websockets: its peer address
    for now (app.clients' signed client id replaces it)."""
    client = scope.get("client")
    return str(client[0]) if client else "unknown"


def _raw_response(status: int, reason: str, detail: str) -> bytes:
    body = json.dumps({"detail": detail, "problems": [detail]}).encode()
    head = (
        f"HTTP/1.1 {status} {reason}\r\ncontent-type: application/json\r\n"
        f"content-length: {len(body)}\r\nconnection: close\r\n\r\n"
    ).encode()
    return head + body


class _LogOnce:
    """Log a condition when it first happens, then only a count, at most every `every_s`."""

    def __init__(self, message: str, every_s: float = 60.0) -> None:
        self.message = message
        self.every_s = every_s
        self.count = 0
        self.logged_at: float | None = None
        self.logged_count = 0

    def hit(self) -> None:
        self.count += 1
        now = time.monotonic()
        if self.logged_at is None:
            log.warning("%s (logged once; later ones are counted)", self.message)
            self.logged_at, self.logged_count = now, self.count
        elif now - self.logged_at >= self.every_s and self.count > self.logged_count:
            log.warning(
                "%s: %d times in all, %d in the last %.0f s",
                self.message,
                self.count,
                self.count - self.logged_count,
                now - self.logged_at,
            )
            self.logged_at, self.logged_count = now, self.count


def guarded_protocol(
    header_timeout_s: float,
    body_timeout_s: float,
    max_connections: int,
    max_websockets: int = 1000,
    websockets_per_client: int = 200,
) -> type[H11Protocol]:
    """A protocol class for `uvicorn.Config(http=...)`; one per server (it holds the
    registry of connections waiting for headers, the websockets open, and the log state)."""

    waiting: dict[GuardedH11Protocol, float] = {}  # insertion order: oldest first
    websockets: dict[Any, str] = {}  # websocket protocol -> its client's key
    per_client: Counter[str] = Counter()
    ws_classes: dict[type, type] = {}
    websocket_refusals = _LogOnce(
        f"{max_websockets} websockets open (EXPERTPID_MAX_WEBSOCKETS): refused a new one with 503"
    )
    share_refusals = _LogOnce(
        f"a client has {websockets_per_client} websockets open "
        "(EXPERTPID_WEBSOCKETS_PER_CLIENT): refused its next one with 429"
    )

    def tracked(ws_class: type) -> type:
        """The websocket protocol class, untracking its connections when they end."""
        if ws_class not in ws_classes:

            class TrackedWebSocket(ws_class):
                def connection_lost(self, exc: Exception | None) -> None:
                    key = websockets.pop(self, None)
                    if key is not None:
                        per_client[key] -= 1
                        if per_client[key] <= 0:
                            del per_client[key]
                    super().connection_lost(exc)

            ws_classes[ws_class] = TrackedWebSocket
        return ws_classes[ws_class]

    header_timeouts = _LogOnce(
        f"closed a connection whose request headers did not arrive within {header_timeout_s:g} s"
    )
    body_timeouts = _LogOnce(
        f"closed a connection whose request body did not arrive within {body_timeout_s:g} s"
    )
    evictions = _LogOnce(
        f"{max_connections} connections open (EXPERTPID_MAX_CONNECTIONS): closed the one idle "
        "longest to admit a new one"
    )
    refusals = _LogOnce(
        f"{max_connections} connections open (EXPERTPID_MAX_CONNECTIONS), all busy: refused a "
        "new one with 503"
    )

    class GuardedH11Protocol(H11Protocol):
        def __init__(self, *args: Any, **kwargs: Any) -> None:
            super().__init__(*args, **kwargs)
            self._timer: asyncio.TimerHandle | None = None
            self._phase: str | None = None
            self._answered = False  # an answer of ours is out; what arrives is dropped
            self._upgraded = False  # a websocket now: no more of this protocol's timers
            if self.ws_protocol_class is not None:
                self.ws_protocol_class = tracked(self.ws_protocol_class)

        # -- the connection bound -------------------------------------------------------

        def connection_made(self, transport: asyncio.Transport) -> None:  # type: ignore[override]
            super().connection_made(transport)
            if len(self.connections) - len(websockets) > max_connections:
                idle = next((p for p in waiting if p is not self), None)
                if idle is not None:
                    evictions.hit()
                    idle._close(None)
                else:
                    refusals.hit()
                    self._close(
                        _raw_response(
                            503,
                            "Service Unavailable",
                            "(connection): the server has as many connections as it takes; "
                            "retry later",
                        )
                    )
                    return
            self._arm(_WAITING, header_timeout_s)

        def connection_lost(self, exc: Exception | None) -> None:
            self._disarm()
            super().connection_lost(exc)

        # -- the timers -----------------------------------------------------------------

        def data_received(self, data: bytes) -> None:
            if self._answered or self._upgraded:
                return
            super().data_received(data)
            self._follow()

        # -- websockets -----------------------------------------------------------------

        def handle_websocket_upgrade(self, event: h11.Request) -> None:
            """The request's deadlines end here; the websocket counts toward its own bounds
            (refused with 503 or 429 instead of upgrading when they are reached)."""
            self._disarm()
            key = client_key(dict(self.scope))
            if len(websockets) >= max_websockets:
                websocket_refusals.hit()
                self._close(_raw_response(503, "Service Unavailable",
                                          "(connection): the server has as many websockets "
                                          "open as it takes; retry later"))  # fmt: skip
                return
            if per_client[key] >= websockets_per_client:
                share_refusals.hit()
                self._close(_raw_response(429, "Too Many Requests",
                                          f"(connection): this client has {per_client[key]} "
                                          "websockets open; close some first"))  # fmt: skip
                return
            self._upgraded = True
            super().handle_websocket_upgrade(event)
            ws = self.transport.get_protocol()
            if ws is not self:  # its connection_lost untracks it
                websockets[ws] = key
                per_client[key] += 1

        def on_response_complete(self) -> None:
            super().on_response_complete()
            self._follow()

        def _follow(self) -> None:
            """Arm or clear the timers after h11 has taken what arrived."""
            if self._upgraded or self.transport.is_closing():
                return
            theirs = self.conn.their_state
            if theirs is h11.IDLE:
                # Waiting for a request's headers (partial ones do not extend the deadline);
                # unless the previous response is still being made.
                busy = self.cycle is not None and not self.cycle.response_complete
                if busy:
                    self._disarm()
                elif self._phase != _WAITING:
                    self._arm(_WAITING, header_timeout_s)
            elif theirs is h11.SEND_BODY:
                if self._phase != _BODY:
                    self._arm(_BODY, body_timeout_s)
            else:  # DONE, MUST_CLOSE, ...: the request is in, the app answers it
                self._disarm()

        def _arm(self, phase: str, delay_s: float) -> None:
            self._disarm()
            self._phase = phase
            self._timer = self.loop.call_later(delay_s, self._expired, phase)
            if phase == _WAITING:
                waiting[self] = time.monotonic()

        def _disarm(self) -> None:
            if self._timer is not None:
                self._timer.cancel()
                self._timer = None
            self._phase = None
            waiting.pop(self, None)

        def _expired(self, phase: str) -> None:
            self._timer = None
            if self._upgraded or self.transport.is_closing():
                return
            answer = None
            if self.cycle is None or not self.cycle.response_started:
                what = "headers" if phase == _WAITING else "body"
                limit = header_timeout_s if phase == _WAITING else body_timeout_s
                answer = _raw_response(
                    408, "Request Timeout", f"(request): its {what} did not arrive within "
                    f"{limit:g} s",
                )  # fmt: skip
            if phase == _WAITING:
                header_timeouts.hit()
                # Nothing of a request arrived: close without an answer (a keep-alive client
                # could take a 408 for the answer to the request it sends next).
                self._close(answer if self.conn.trailing_data[0] else None)
            else:
                body_timeouts.hit()
                self._close(answer)

        def _close(self, answer: bytes | None) -> None:
            self._disarm()
            if self.cycle is not None and not self.cycle.response_complete:
                self.cycle.disconnected = True
                self.cycle.message_event.set()  # the app's receive() sees http.disconnect
            if answer is None:
                self.transport.close()
                return
            # Answer, half-close, and drop what still arrives for a moment before closing:
            # closing with unread data would reset the connection, and the client would
            # lose the answer.
            self._answered = True
            self.transport.write(answer)
            if self.transport.can_write_eof():
                self.transport.write_eof()
            self.loop.call_later(LINGER_S, self.transport.close)

    GuardedH11Protocol.websockets = websockets  # type: ignore[attr-defined]  # for tests
    return GuardedH11Protocol
