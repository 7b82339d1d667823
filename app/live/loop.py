"""The live loop: one thread calls `tick(k)` once per control period, on absolute deadlines.

Tick k is due at start + k * period [s] (no drift). A tick that starts after its deadline is
measured (its lateness); when a tick ends after the next deadline has passed, the deadlines
missed are counted and skipped, never made up by a burst of ticks. The clock and the sleep are
injectable, so tests run the loop on a fake clock. The tick itself runs in this thread: the
kernel releases the GIL, so the event loop's thread stays free for HTTP and websockets.
`stats(window_s)` gives the counts since the start and over the last window_s seconds.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from app.live.priority import Policy, name_this_thread, raise_this_thread

log = logging.getLogger("expertpid.live")

HISTORY_TICKS = 1 << 15
"""Ticks whose lateness and duration are kept for the statistics (~11 min at 50 Hz)."""


@dataclass(frozen=True)
class TickStats:
    """The loop's figures over a window: lateness (tick start minus its deadline) and
    duration of the ticks, in milliseconds; counts since the loop started."""

    period_s: float
    ticks: int
    late: int  # ticks that started more than a quarter period after their deadline
    missed: int  # deadlines skipped because a tick ended after the next one
    errors: int  # ticks whose callback raised
    window_ticks: int
    lateness_ms: dict[str, float]
    duration_ms: dict[str, float]
    window_late: int = 0  # the same three counts over the window
    window_missed: int = 0
    window_errors: int = 0


def _percentiles(values: np.ndarray) -> dict[str, float]:
    if len(values) == 0:
        return {"p50": 0.0, "p99": 0.0, "max": 0.0}
    p50, p99 = np.percentile(values, [50, 99])
    return {"p50": float(p50) * 1e3, "p99": float(p99) * 1e3, "max": float(values.max()) * 1e3}


class TickLoop:
    """Calls tick(k) at start + k * period_s until stopped.

    clock() -> seconds (monotonic), sleep(seconds): injectable for tests. Exceptions raised by
    tick are logged and counted; the loop goes on."""

    def __init__(
        self,
        period_s: float,
        tick: Callable[[int], object],
        clock: Callable[[], float] = time.monotonic,
        sleep: Callable[[float], None] = time.sleep,
        priority: Policy = "normal",
    ) -> None:
        if not (math.isfinite(period_s) and period_s > 0):
            raise ValueError("the loop's period must be > 0")
        self.period_s = period_s
        self._tick = tick
        self._clock = clock
        self._sleep = sleep
        self.priority = priority
        self.priority_got = "normal (not started)"  # what the thread got (raise_this_thread)
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.ticks = 0
        self.late = 0
        self.missed = 0
        self.errors = 0
        self._at = np.zeros(HISTORY_TICKS)  # clock time of each tick's deadline [s]
        self._lateness = np.zeros(HISTORY_TICKS)
        self._duration = np.zeros(HISTORY_TICKS)
        self._skipped = np.zeros(HISTORY_TICKS, dtype=np.int64)  # deadlines skipped after it
        self._failed = np.zeros(HISTORY_TICKS, dtype=np.bool_)

    # --- running ----------------------------------------------------------------------

    def start(self) -> None:
        if self._thread is not None:
            raise RuntimeError("the loop is already running")
        self._stop.clear()
        self._thread = threading.Thread(target=self._run_raised, name="expertpid-live", daemon=True)
        self._thread.start()

    def _run_raised(self) -> None:
        name_this_thread("expertpid-live")
        self.priority_got = raise_this_thread(self.priority)
        log.info("the live tick's thread runs at %s", self.priority_got)
        self.run()

    def stop(self, timeout_s: float = 5.0) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout_s)
            self._thread = None

    @property
    def running(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    def run(self, max_ticks: int | None = None) -> None:
        """The loop's body (the thread's target; tests call it directly with max_ticks)."""
        period = self.period_s
        start = self._clock()
        k = 0
        done = 0
        while not self._stop.is_set() and (max_ticks is None or done < max_ticks):
            deadline = start + k * period
            now = self._clock()
            if now < deadline:
                self._sleep(deadline - now)
                now = self._clock()
            failed = False
            try:
                self._tick(k)
            except Exception:
                failed = True
                self.errors += 1
                log.exception("live tick %d failed", k)
            end = self._clock()
            i = self.ticks % HISTORY_TICKS
            self._at[i] = deadline
            self._lateness[i] = lateness = max(0.0, now - deadline)
            self._duration[i] = end - now
            self._failed[i] = failed
            self._skipped[i] = 0
            if lateness > 0.25 * period:
                self.late += 1
            self.ticks += 1
            done += 1
            k += 1
            due = start + k * period
            if end > due:  # deadline k passed during this tick: skip to the next future one
                skip = math.floor((end - start) / period) + 1 - k
                self.missed += skip
                self._skipped[i] = skip
                k += skip

    # --- figures ------------------------------------------------------------------------

    def stats(self, window_s: float | None = None) -> TickStats:
        """Figures of the ticks of the last window_s seconds (all kept ticks if None)."""
        n = min(self.ticks, HISTORY_TICKS)
        at, late, dur = self._at[:n].copy(), self._lateness[:n].copy(), self._duration[:n].copy()
        skipped, failed = self._skipped[:n].copy(), self._failed[:n].copy()
        if window_s is not None and n:
            keep = at >= at.max() - window_s
            late, dur, skipped, failed = late[keep], dur[keep], skipped[keep], failed[keep]
        return TickStats(
            period_s=self.period_s,
            ticks=self.ticks,
            late=self.late,
            missed=self.missed,
            errors=self.errors,
            window_ticks=len(late),
            lateness_ms=_percentiles(late),
            duration_ms=_percentiles(dur),
            window_late=int(np.count_nonzero(late > 0.25 * self.period_s)),
            window_missed=int(skipped.sum()),
            window_errors=int(failed.sum()),
        )
