"""The interpreter's garbage collections as the live side sees them: each holds the lock
every thread needs (the tick's among them), so their count and length per generation are
part of the live figures (`GET /api/live/stats`, `gc`)."""

from __future__ import annotations

import gc
import threading
import time
from typing import Any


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
                    "max_ms": [round(t, 3) for t in self.max_ms]}  # fmt: skip
