"""Rates per client and per address: token buckets, refused with 429 and Retry-After.

A bucket holds up to `burst` tokens and gains `rate_per_s` a second; each request takes one.
Runs (exercise checks, compare, sweep) take one from the client's bucket (app.clients: the
browser's signed id, else its address) and one from its address's, a looser backstop; session
creation takes one from the address's (the sessions a client holds at once are app.clients'
quota). The defaults (app.settings) let a class of 60 behind one NAT work from one address,
without one student's clicks using up the class's share. Behind a reverse proxy the address
is the one a proxy listed in EXPERTPID_TRUSTED_PROXIES names in X-Forwarded-For
(app.middleware.TrustedProxies); from any other peer the header is ignored.
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable
from typing import Any

from fastapi import Depends, Request

from app.access import exempt_from_shares
from app.clients import client_address, client_of
from app.errors import ApiError, Problem
from app.settings import Settings

MAX_CLIENTS = 10_000
"""Addresses remembered at once; beyond it the full buckets (and then the oldest) are dropped,
so that many addresses cannot grow the table without bound."""


class TokenBucket:
    """Token buckets keyed by client address; the clock is an argument (tests move it)."""

    def __init__(
        self,
        rate_per_s: float,
        burst: int,
        clock: Callable[[], float] = time.monotonic,
        max_clients: int = MAX_CLIENTS,
    ) -> None:
        self.rate_per_s = rate_per_s
        self.burst = float(burst)
        self.clock = clock
        self.max_clients = max_clients
        self._buckets: dict[str, tuple[float, float]] = {}  # key -> (tokens, at)
        self._lock = threading.Lock()

    def take(self, key: str) -> float:
        """Take a token for key: 0.0 when granted, else the seconds until one is there."""
        with self._lock:
            now = self.clock()
            tokens, at = self._buckets.pop(key, (self.burst, now))
            tokens = min(self.burst, tokens + (now - at) * self.rate_per_s)
            if tokens >= 1.0:
                self._buckets[key] = (tokens - 1.0, now)
                wait = 0.0
            else:
                self._buckets[key] = (tokens, now)
                wait = (1.0 - tokens) / self.rate_per_s
            if len(self._buckets) > self.max_clients:
                self._forget(now)
            return wait

    def _forget(self, now: float) -> None:
        full = [k for k, (t, at) in self._buckets.items()
                if t + (now - at) * self.rate_per_s >= self.burst]  # fmt: skip
        for k in full:
            del self._buckets[k]
        while len(self._buckets) > self.max_clients:
            del self._buckets[next(iter(self._buckets))]

    def __len__(self) -> int:
        return len(self._buckets)


def _bucket(request: Request, name: str) -> TokenBucket:
    state = request.app.state
    buckets: dict[str, TokenBucket] | None = getattr(state, "rate_buckets", None)
    if buckets is None:
        buckets = state.rate_buckets = {}
    bucket = buckets.get(name)
    if bucket is None:
        settings: Settings = state.settings
        per_min, burst = {
            "session": (settings.session_rate_per_min, settings.session_burst),
            "check": (settings.check_rate_per_min, settings.check_burst),
            "client-check": (settings.client_check_rate_per_min, settings.client_check_burst),
        }[name]
        bucket = buckets[name] = TokenBucket(per_min / 60.0, burst)
    return bucket


def _refused(wait: float, what: str, whose: str, setting: str) -> ApiError:
    return ApiError(
        429,
        [f"(request): too many {what} from {whose}; try again in {math.ceil(wait)} s "
         f"(the limit is {setting})"],
        {"Retry-After": str(max(1, math.ceil(wait)))},
    )  # fmt: skip


def rate_limited(
    name: str, what: str, setting: str, per_client: tuple[str, str] | None = None
) -> Any:
    """A route dependency: one token of the bucket `name` per request from an address, and
    first, with per_client = (bucket, setting), one of the client's own bucket. The
    instructor (when a token is configured) is not limited."""

    def check(request: Request) -> None:
        settings: Settings = request.app.state.settings
        if exempt_from_shares(settings, request.headers.get("authorization")):
            return
        if per_client is not None:
            client = client_of(request)
            if client.id is not None:  # without an id the address's bucket is the client's
                wait = _bucket(request, per_client[0]).take(client.key)
                if wait > 0.0:
                    raise _refused(wait, what, "your browser", per_client[1])
        wait = _bucket(request, name).take(client_address(request))
        if wait > 0.0:
            raise _refused(wait, what, "your address", setting)

    return Depends(check)


SESSION_RATE = rate_limited(
    "session", "new sessions", "EXPERTPID_SESSION_RATE_PER_MIN, EXPERTPID_SESSION_BURST"
)
CHECK_RATE = rate_limited(
    "check",
    "runs (exercise checks, compare, sweep)",
    "EXPERTPID_CHECK_RATE_PER_MIN, EXPERTPID_CHECK_BURST",
    per_client=(
        "client-check",
        "EXPERTPID_CLIENT_CHECK_RATE_PER_MIN, EXPERTPID_CLIENT_CHECK_BURST",
    ),
)
RATE_RESPONSES: dict[int | str, dict[str, Any]] = {
    429: {
        "model": Problem,
        "description": "Too many requests from this client or address (Retry-After)",
    },
}
