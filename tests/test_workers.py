"""The worker processes of work a client chooses (app/workers.py: run-log files, checks) run
at the lowest CPU priority and carry a name of their own, so that `ps` and `top` tell them
from the server and the 3D views' host."""

from __future__ import annotations

import os
from pathlib import Path

from app.workers import low_priority_pool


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
