"""Each client's share of the event loop: its HTTP requests paced, not refused.

Every request costs the event loop about 1.5 ms of Python (HTTP parsing, the middleware, the
route) however small its answer, and the loop is also what sends the telemetry of every
session. One client sending cheap requests as fast as it is answered (0.2 MB bodies refused
with 400, 20 at a time: 160 a second) took most of it, and everyone's requests waited
behind: `/api/health` p50 7 -> 40 ms. So each client's requests are paced to
`rate_per_s` a second, with a burst of `burst` at once (a page's first load), and each
address's to a looser rate (a class of 60 behind one NAT, and a client minting new ids);
a request beyond its pace waits (asyncio.sleep, before its body is read: the body stays in
the socket, it costs the loop nothing), and one that would wait more than `max_wait_s` is
refused with 429 and Retry-After. The instructor's token is not paced.

The pace is the generic cell rate algorithm (GCRA): per key, the theoretical arrival time
of its next request; a request may start `tolerance` = (burst - 1) / rate before it. The
tables are bounded (`MAX_KEYS`: a key whose time has passed is the same as none)."""

from __future__ import annotations

import asyncio
import json
import math
import time
from collections.abc import Callable, MutableMapping
from typing import Any

from app.clients import Client, client_address, client_of

MAX_KEYS = 10_000

Scope = MutableMapping[str, Any]


class Pace:
    """GCRA over keys: `wait(key, now)` gives the seconds a request would wait (0: go now),
    `commit(key, now)` lets it through (after that wait)."""

    def __init__(self, rate_per_s: float, burst: int, max_keys: int = MAX_KEYS) -> None:
        self.interval = 1.0 / rate_per_s
        self.tolerance = (burst - 1) * self.interval
        self.max_keys = max_keys
        self._tat: dict[str, float] = {}

    def wait(self, key: str, now: float) -> float:
        """The seconds a request of key arriving now would wait."""
        tat = max(self._tat.get(key, now), now)
        return max(0.0, tat - self.tolerance - now)

    def commit(self, key: str, now: float) -> None:
        """The request of key arriving now is let through (now or after its wait)."""
        self._tat[key] = max(self._tat.get(key, now), now) + self.interval
        if len(self._tat) > self.max_keys:
            self._forget(now)

    def _forget(self, now: float) -> None:
        for key in [k for k, t in self._tat.items() if t <= now]:
            del self._tat[key]
        while len(self._tat) > self.max_keys:
            del self._tat[next(iter(self._tat))]

    def running(self, now: float) -> int:
        """Keys whose pace is under way (a key whose time has passed is the same as none)."""
        return sum(1 for t in self._tat.values() if t > now)


class RequestPacing:
    """ASGI middleware (inside app.clients.ClientIdentity, which names the client): each
    HTTP request waits for its client's and its address's pace; websockets are not paced
    here (they have their own share, app.protocol)."""

    def __init__(
        self,
        app: Any,
        *,
        client_rate_per_s: float,
        client_burst: int,
        address_rate_per_s: float,
        address_burst: int,
        max_wait_s: float,
        exempt: Callable[[Scope], bool],
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.app = app
        self.clients = Pace(client_rate_per_s, client_burst)
        self.addresses = Pace(address_rate_per_s, address_burst)
        self.max_wait_s = max_wait_s
        self.exempt = exempt
        self.clock = clock
        self.paced = 0  # requests that waited
        self.refused = 0  # requests refused (429)

    async def __call__(self, scope: Scope, receive: Any, send: Any) -> None:
        if scope["type"] != "http" or self.exempt(scope):
            await self.app(scope, receive, send)
            return
        client: Client = client_of(scope)
        address = f"address:{client_address(scope)}"
        now = self.clock()
        own, shared = self.clients.wait(client.key, now), self.addresses.wait(address, now)
        wait = max(own, shared)
        if wait > self.max_wait_s:
            self.refused += 1
            setting = "CLIENT" if own >= shared else "ADDRESS"
            await _too_many(send, wait - self.max_wait_s, f"EXPERTPID_{setting}_REQUESTS_PER_S")
            return
        self.clients.commit(client.key, now)
        self.addresses.commit(address, now)
        if wait > 0.0:
            self.paced += 1
            await asyncio.sleep(wait)
        await self.app(scope, receive, send)

    def stats(self) -> dict[str, int]:
        now = self.clock()
        return {"paced": self.paced, "refused": self.refused,
                "clients": self.clients.running(now),
                "addresses": self.addresses.running(now)}  # fmt: skip


async def _too_many(send: Any, retry_after_s: float, setting: str) -> None:
    whose = "this client" if "CLIENT" in setting else "this address's clients"
    problem = (f"(request): {whose} send requests faster than the share of the server "
               f"{setting} gives; slow down")  # fmt: skip
    body = json.dumps({"detail": problem, "problems": [problem]}).encode()
    await send({
        "type": "http.response.start", "status": 429,
        "headers": [(b"content-type", b"application/json"),
                    (b"content-length", str(len(body)).encode()),
                    (b"retry-after", str(max(1, math.ceil(retry_after_s))).encode())],
    })  # fmt: skip
    await send({"type": "http.response.body", "body": body})
