"""app/live/gcwatch.py: the garbage collections the live figures count."""

from __future__ import annotations

import gc
import time

from app.live.gcwatch import GcPauses


def test_a_full_collection_is_counted_in_its_generation_within_the_time_it_took() -> None:
    pauses = GcPauses()
    pauses.install()
    try:
        garbage = [[i] for i in range(200_000)]  # something for the collector to walk
        before = pauses.stats()
        t0 = time.perf_counter()
        gc.collect(2)
        elapsed_ms = (time.perf_counter() - t0) * 1e3
        after = pauses.stats()
    finally:
        pauses.remove()
    del garbage
    assert after["collections"][2] == before["collections"][2] + 1
    took = after["total_ms"][2] - before["total_ms"][2]
    assert 0.0 < took <= elapsed_ms + 1e-3  # measured inside the call gc.collect timed outside
    assert after["max_ms"][2] >= took - 1e-3
    assert pauses not in gc.callbacks  # removed: the collector no longer calls it
