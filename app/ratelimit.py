"""Rates per client address: a token bucket for each, refused with 429 and Retry-After.

A bucket holds up to `burst` tokens and gains `rate_per_s` a second; each request takes one.
The defaults (app.settings) let a class of 60 behind one NAT work from one address. Behind a
reverse proxy the address is the one uvicorn takes from X-Forwarded-For, for proxies listed in
FORWARDED_ALLOW_IPS (uvicorn's setting; 127.0.0.1 by default).
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable
from typing import Any

from fastapi import Depends, Request

from app.access import is_instructor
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


def client_address(request: Request) -> str:
    return request.client.host if request.client is not None else "unknown"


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
        }[name]
        bucket = buckets[name] = TokenBucket(per_min / 60.0, burst)
    return bucket


def rate_limited(name: str, what: str, setting: str) -> Any:
    """A route dependency: one token of the bucket `name` per request from an address. The
    instructor (when a token is configured) is not limited."""

    def check(request: Request) -> None:
        settings: Settings = request.app.state.settings
        if settings.instructor_token is not None and is_instructor(
            settings, request.headers.get("authorization")
        ):
            return
        wait = _bucket(request, name).take(client_address(request))
        if wait > 0.0:
            raise ApiError(
                429,
                [f"(request): too many {what} from your address; try again in "
                 f"{math.ceil(wait)} s (the limit is {setting})"],
                {"Retry-After": str(max(1, math.ceil(wait)))},
            )  # fmt: skip

    return Depends(check)


SESSION_RATE = rate_limited(
    "session", "new sessions", "EXPERTPID_SESSION_RATE_PER_MIN, EXPERTPID_SESSION_BURST"
)
CHECK_RATE = rate_limited(
    "check",
    "runs (exercise checks, compare, sweep)",
    "EXPERTPID_CHECK_RATE_PER_MIN, EXPERTPID_CHECK_BURST",
)
RATE_RESPONSES: dict[int | str, dict[str, Any]] = {
    429: {"model": Problem, "description": "Too many requests from this address (Retry-After)"},
}
