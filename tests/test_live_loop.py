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


def test_a_tick_that_starts_late_is_counted() -> None:
    """The loop is woken late (the scheduler oversleeps, as a loaded machine does): a tick
    that starts more than a quarter period after its deadline is counted late, and the count
    is the number of ticks whose start, read by the tick itself, is that late."""
    clock = FakeClock()
    extra = {2: 0.008, 5: 0.012, 6: 0.002, 8: 0.019}  # oversleep of the sleep before tick k
    started: list[float] = []
    sleeps = 0

    def sleep(seconds: float) -> None:
        nonlocal sleeps
        sleeps += 1  # the n-th sleep comes before tick n (tick 0 starts at once)
        clock.sleep(seconds + extra.get(sleeps, 0.0))

    def tick(k: int) -> None:
        started.append(clock())
        clock.advance(0.001)

    loop = TickLoop(PERIOD, tick, clock=clock, sleep=sleep)
    loop.run(max_ticks=10)
    t0 = started[0]
    lateness = [t - (t0 + k * PERIOD) for k, t in enumerate(started)]
    expected = sum(1 for late in lateness if late > PERIOD / 4)
    assert expected == 3  # 8, 12 and 19 ms; 2 ms is within a quarter period (5 ms)
    stats = loop.stats()
    assert stats.late == expected and loop.late == expected and stats.missed == 0
    assert stats.lateness_ms["max"] == pytest.approx(max(lateness) * 1e3)


def test_a_tick_that_runs_long_but_ends_before_the_next_deadline_makes_no_tick_late() -> None:
    clock = FakeClock()

    def tick(k: int) -> None:
        if k == 1:
            clock.advance(0.015)  # 15 ms < 20 ms: tick 2 still starts on its deadline

    loop = TickLoop(PERIOD, tick, clock=clock, sleep=clock.sleep)
    loop.run(max_ticks=3)
    stats = loop.stats()
    assert stats.late == 0 and stats.missed == 0
    clock2 = FakeClock()

    def slow(k: int) -> None:
        if k == 1:
            clock2.advance(0.025)

    loop2 = TickLoop(PERIOD, slow, clock=clock2, sleep=clock2.sleep)
    loop2.run(max_ticks=3)
    assert loop2.missed == 1  # deadline 2 skipped, tick 3 on time
    assert loop2.stats().lateness_ms["max"] == pytest.approx(0.0, abs=1e-6)


def test_a_failing_tick_is_counted_and_the_loop_goes_on() -> None:
    clock = FakeClock()
    seen: list[int] = []

    def tick(k: int) -> None:
        seen.append(k)
        if k == 2:
            raise RuntimeError("boom")

    loop = TickLoop(PERIOD, tick, clock=clock, sleep=clock.sleep)
    loop.run(max_ticks=5)
    assert seen == [0, 1, 2, 3, 4] and loop.errors == 1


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
