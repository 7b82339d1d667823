"""The interpreter's garbage collections as the live side sees them: each holds the lock
every thread needs (the tick's among them), so their count and length per generation are
part of the live figures (`GET /api/live/stats`, `gc`).

A full collection walks every object the process holds, and a server holds about 300,000
of its own before its first session (numpy, numba, FastAPI, viser, the knowledge base): one
took 186 ms, four ticks' worth at 50 Hz, each time the long-lived objects had grown by a
quarter. `freeze_startup_heap()` moves what the start made into the collector's permanent
generation, which it no longer walks (after it: 0.0 ms). Garbage made later is collected as
before."""

from __future__ import annotations

import gc
import threading
import time
from typing import Any


def freeze_startup_heap() -> int:
    """Collect once, then leave every object alive now out of later collections (gc.freeze);
    the number of objects frozen."""
    gc.collect()
    gc.freeze()
    return gc.get_freeze_count()


def thaw_startup_heap() -> None:
    """Give the frozen objects back to the collector (gc.unfreeze): at the app's end, for a
    process that goes on after it (serve() called from a test or another program)."""
    gc.unfreeze()


class GcPauses:
    """Counts collections and their durations per generation while installed."""

    def __init__(self) -> None:
        self.count = [0, 0, 0]
        self.total_ms = [0.0, 0.0, 0.0]
        self.max_ms = [0.0, 0.0, 0.0]
        self._started = 0.0
        self._lock = threading.Lock()

    def __call__(self, phase: str, info: dict[str, Any]) -> None:
        if phase == "start":
            self._started = time.perf_counter()
            return
        took = (time.perf_counter() - self._started) * 1e3
        g = int(info.get("generation", 2))
        with self._lock:
            self.count[g] += 1
            self.total_ms[g] += took
            self.max_ms[g] = max(self.max_ms[g], took)

    def install(self) -> None:
        if self not in gc.callbacks:
            gc.callbacks.append(self)

    def remove(self) -> None:
        if self in gc.callbacks:
            gc.callbacks.remove(self)

    def stats(self) -> dict[str, list[float]]:
        with self._lock:
            return {"collections": [float(c) for c in self.count],
                    "total_ms": [round(t, 3) for t in self.total_ms],
                    "max_ms": [round(t, 3) for t in self.max_ms],
                    "frozen": [float(gc.get_freeze_count())]}  # fmt: skip
