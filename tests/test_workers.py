"""The worker processes of work a client chooses (app/workers.py: run-log files, checks) run
at the lowest CPU priority and carry a name of their own, so that `ps` and `top` tell them
from the server and the 3D views' host."""

from __future__ import annotations

import os
from concurrent.futures.process import BrokenProcessPool
from pathlib import Path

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
    hold the interpreter's exit: its process is ended, and no job is left pending (those not
    yet handed to the worker are cancelled, those handed to it end with the broken pool)."""
    import time

    pool = low_priority_pool(1)
    jobs = [pool.submit(time.sleep, 600) for _ in range(3)]
    deadline = time.monotonic() + 120
    while not jobs[0].running():  # handed to the worker, which is started
        assert time.monotonic() < deadline
        time.sleep(0.05)
    (proc,) = pool._processes.values()
    end_pool(pool)
    proc.join(30)
    assert proc.exitcode is not None and proc.exitcode < 0  # ended by a signal, not finished
    deadline = time.monotonic() + 30
    while not all(job.done() for job in jobs):
        assert time.monotonic() < deadline, jobs
        time.sleep(0.05)
    for job in jobs:
        assert job.cancelled() or isinstance(job.exception(), BrokenProcessPool)
