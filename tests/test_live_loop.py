"""The live loop's timing on a fake clock: absolute deadlines, late ticks counted and skipped,
never made up by a burst; a failing tick does not stop the loop."""

from __future__ import annotations

import threading

import pytest
from live_support import FakeClock

from app.live.loop import TickLoop

PERIOD = 0.02


def test_ticks_run_on_absolute_deadlines_without_drift() -> None:
    clock = FakeClock()
    started: list[float] = []

    def tick(k: int) -> None:
        started.append(clock())
        clock.advance(0.003)  # the work of a tick: it does not push later deadlines

    loop = TickLoop(PERIOD, tick, clock=clock, sleep=clock.sleep)
    loop.run(max_ticks=500)
    t0 = started[0]
    assert started == [pytest.approx(t0 + k * PERIOD, abs=1e-9) for k in range(500)]
    stats = loop.stats()
    assert stats.ticks == 500 and stats.late == 0 and stats.missed == 0
    assert stats.lateness_ms["max"] == pytest.approx(0.0, abs=1e-6)
    assert stats.duration_ms["p50"] == pytest.approx(3.0)


def test_a_long_tick_skips_the_deadlines_it_missed_instead_of_bursting() -> None:
    clock = FakeClock()
    indices: list[int] = []
    started: list[float] = []

    def tick(k: int) -> None:
        indices.append(k)
        started.append(clock())
        if k == 3:
            clock.advance(2.5 * PERIOD)  # ends after deadlines 4 and 5

    loop = TickLoop(PERIOD, tick, clock=clock, sleep=clock.sleep)
    loop.run(max_ticks=6)
    assert indices == [0, 1, 2, 3, 6, 7]
    t0 = started[0]
    assert started[4] == pytest.approx(t0 + 6 * PERIOD)  # waits for deadline 6: no burst
    assert loop.missed == 2


class OversleepingClock(FakeClock):
    """A fake clock whose sleep overshoots by extra[n] on its n-th call (the OS waking the
    loop late)."""

    def __init__(self, extra: dict[int, float]) -> None:
        super().__init__()
        self.extra = extra

    def sleep(self, seconds: float) -> None:
        super().sleep(seconds + self.extra.get(len(self.sleeps), 0.0))


def test_a_tick_that_starts_late_is_counted() -> None:
    # Tick 3 is woken 10 ms late (over a quarter period), tick 6 only 3 ms late.
    clock = OversleepingClock({2: 0.010, 5: 0.003})
    started: list[float] = []
    loop = TickLoop(PERIOD, lambda k: started.append(clock()), clock=clock, sleep=clock.sleep)
    loop.run(max_ticks=10)
    t0 = started[0]
    lateness = [s - (t0 + k * PERIOD) for k, s in enumerate(started)]
    assert lateness[3] == pytest.approx(0.010) and lateness[6] == pytest.approx(0.003)
    stats = loop.stats()
    assert stats.late == 1 and stats.missed == 0  # 3 ms is within a quarter period (5 ms)
    assert stats.lateness_ms["max"] == pytest.approx(10.0)
    assert stats.window_late == 1  # the window (all kept ticks) holds it
    # The late tick was tick 3, 0.14 s before the last deadline: a shorter window has it not.
    assert loop.stats(window_s=0.1).window_late == 0
    assert loop.stats(window_s=0.15).window_late == 1


def test_a_tick_that_ends_after_the_next_deadline_is_missed_not_late() -> None:
    clock = FakeClock()

    def tick(k: int) -> None:
        if k == 1:
            clock.advance(0.015)  # ends 5 ms before deadline 2: tick 2 starts on time
        if k == 4:
            clock.advance(0.025)  # ends after deadline 5: it is skipped, tick 6 on time

    loop = TickLoop(PERIOD, tick, clock=clock, sleep=clock.sleep)
    loop.run(max_ticks=8)
    stats = loop.stats()
    assert stats.late == 0 and stats.missed == 1 and stats.window_missed == 1
    assert stats.lateness_ms["max"] == pytest.approx(0.0, abs=1e-6)
    assert stats.duration_ms["max"] == pytest.approx(25.0)


def test_a_failing_tick_is_counted_and_the_loop_goes_on() -> None:
    clock = FakeClock()
    seen: list[int] = []

    def tick(k: int) -> None:
        seen.append(k)
        if k == 2:
            raise RuntimeError("boom")

    loop = TickLoop(PERIOD, tick, clock=clock, sleep=clock.sleep)
    loop.run(max_ticks=5)
    assert seen == [0, 1, 2, 3, 4] and loop.errors == 1 and loop.stats().window_errors == 1


def test_the_thread_starts_and_stops() -> None:
    ticks: list[int] = []
    five = threading.Event()

    def tick(k: int) -> None:
        ticks.append(k)
        if len(ticks) == 5:
            five.set()

    loop = TickLoop(0.001, tick)
    loop.start()
    try:
        assert five.wait(10)
    finally:
        loop.stop()
    assert not loop.running and ticks[0] == 0 and ticks == sorted(set(ticks))
