"""Shared by the live side's tests: a fake clock for the loop."""

from __future__ import annotations


class FakeClock:
    """A monotonic clock that only moves when slept on (or advanced by a test)."""

    def __init__(self, start_s: float = 1000.0) -> None:
        self.now_s = start_s
        self.sleeps: list[float] = []

    def __call__(self) -> float:
        return self.now_s

    def sleep(self, seconds: float) -> None:
        self.sleeps.append(seconds)
        self.now_s += seconds

    def advance(self, seconds: float) -> None:
        self.now_s += seconds
