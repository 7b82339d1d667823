"""The worker processes of work a client chooses (app/workers.py: run-log files, checks) run
at the lowest CPU priority and carry a name of their own, so that `ps` and `top` tell them
from the server and the 3D views' host."""

from __future__ import annotations

import os
from concurrent.futures.process import BrokenProcessPool
from pathlib import Path

import pytest

from app.workers import end_pool, low_priority_pool


def _what_i_am() -> tuple[str, int]:
    return Path("/proc/self/comm").read_text().strip(), os.getpriority(os.PRIO_PROCESS, 0)


def test_a_worker_is_named_and_runs_at_the_lowest_priority() -> None:
    pool = low_priority_pool(1)
    try:
        name, nice = pool.submit(_what_i_am).result(timeout=120)
    finally:
        pool.shutdown()
    assert (name, nice) == ("expertpid-work", 19)
    assert Path("/proc/self/comm").read_text().strip() != "expertpid-work"  # not this one


def test_ending_a_pool_ends_the_work_under_way_with_its_process() -> None:
    """At the server's end a worker busy with a long job (a check starved at nice 19) does not
    hold the interpreter's exit: its process is ended, and a job not started is cancelled."""
    import time

    pool = low_priority_pool(1)
    busy = pool.submit(time.sleep, 600)
    queued = pool.submit(time.sleep, 600)  # handed to the worker's queue already
    waiting = pool.submit(time.sleep, 600)
    deadline = time.monotonic() + 120
    while not busy.running():  # the worker has spawned and taken the first job
        assert time.monotonic() < deadline
        time.sleep(0.05)
    (proc,) = pool._processes.values()
    end_pool(pool)
    proc.join(30)
    assert proc.exitcode is not None and proc.exitcode < 0  # ended by a signal, not finished
    assert waiting.cancelled()
    with pytest.raises(BrokenProcessPool):  # nobody is left waiting on its answer
        queued.result(timeout=30)
