"""/api/live/stats' counts over a window are the window's, not the server's life: late ticks
and skipped deadlines counted from the ticks whose deadline falls in the window, against a
hand count of a loop run on a fake clock; the since-start counts keep every tick."""

from __future__ import annotations

import pytest
from live_support import FakeClock

from app.live.loop import TickLoop

PERIOD = 0.02


@pytest.fixture
def loop() -> TickLoop:
    """60 ticks: early on, ticks 3 and 10 run long (2 and 1 deadlines skipped); late on,
    tick 50 runs long (1 skipped) and the scheduler oversleeps before ticks 55 and 57."""
    clock = FakeClock()
    sleeps = 0
    extra = {55: 0.012, 57: 0.009}  # oversleep before the k-th tick started after a sleep

    def tick(k: int) -> None:
        clock.advance({3: 2.5, 10: 1.5, 50: 1.2}.get(k, 0.05) * PERIOD)

    def sleep(seconds: float) -> None:
        nonlocal sleeps
        sleeps += 1
        clock.sleep(seconds + extra.get(sleeps, 0.0))

    lp = TickLoop(PERIOD, tick, clock=clock, sleep=sleep)
    lp.run(max_ticks=60)
    return lp


def test_window_counts_are_the_windows_and_totals_are_since_the_start(loop: TickLoop) -> None:
    everything = loop.stats()
    assert (everything.ticks, everything.missed) == (60, 4)
    assert everything.window_missed == 4 and everything.window_late == everything.late == 2
    # The last 0.3 s of deadlines: tick 50's skip and the two late starts; not the early ones.
    recent = loop.stats(window_s=0.3)
    assert recent.window_ticks < 20
    assert (recent.window_missed, recent.window_late) == (1, 2)
    assert (recent.ticks, recent.missed, recent.late) == (60, 4, 2)  # since the start
