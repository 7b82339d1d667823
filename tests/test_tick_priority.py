"""app/live/priority.py: the tick's thread gets what the system allows, and says what it got,
as the kernel tells it (read from /proc, not from the function's own answer)."""

from __future__ import annotations

import os
import threading
from pathlib import Path

from live_support import ServedProcess

from app.live.priority import FIFO_PRIORITY, NICE, raise_this_thread

SCHED_FIFO = 1  # <sched.h>


def _thread_sched(pid: int, tid: int) -> tuple[int, int]:
    """(scheduling policy, nice) of one thread, as /proc/PID/task/TID/stat gives them."""
    fields = Path(f"/proc/{pid}/task/{tid}/stat").read_text().rsplit(")", 1)[1].split()
    return int(fields[38]), int(fields[16])  # policy (field 41), nice (field 19)


def test_the_calling_thread_alone_gets_the_priority_it_reports() -> None:
    got: dict[str, object] = {}

    def tick() -> None:
        got["said"] = raise_this_thread("realtime")
        got["tid"] = threading.get_native_id()

    t = threading.Thread(target=tick)
    t.start()
    t.join()
    # The thread has ended: read what it had from a second one asking the same.
    said = str(got["said"])
    probe: dict[str, tuple[int, int]] = {}

    def second() -> None:
        raise_this_thread("realtime")
        probe["sched"] = _thread_sched(os.getpid(), threading.get_native_id())
        probe["main"] = _thread_sched(os.getpid(), main_tid)

    main_tid = threading.get_native_id()
    before_main = _thread_sched(os.getpid(), main_tid)
    t2 = threading.Thread(target=second)
    t2.start()
    t2.join()
    policy, nice = probe["sched"]
    if said.startswith("SCHED_FIFO"):
        assert policy == SCHED_FIFO
    elif said.startswith("nice"):
        assert policy != SCHED_FIFO and nice == NICE
    else:
        assert said.startswith("normal (") and policy != SCHED_FIFO and nice == before_main[1]
    assert probe["main"] == before_main  # the other threads keep their own


def test_normal_asks_for_nothing() -> None:
    out: dict[str, tuple[int, int]] = {}

    def tick() -> None:
        before = _thread_sched(os.getpid(), threading.get_native_id())
        assert raise_this_thread("normal").startswith("normal")
        out["same"] = (before, _thread_sched(os.getpid(), threading.get_native_id()))

    t = threading.Thread(target=tick)
    t.start()
    t.join()
    assert out["same"][0] == out["same"][1]


def test_a_served_tick_runs_at_what_the_stats_say(tmp_path: Path) -> None:
    with ServedProcess(tmp_path) as srv, srv.client() as http:
        said = http.get("/api/live/stats").json()["tick_priority"]
        task = Path(f"/proc/{srv.proc.pid}/task")
        [tid] = [int(t.name) for t in task.iterdir()
                 if (t / "comm").read_text().strip() == "expertpid-live"]  # fmt: skip
        policy, nice = _thread_sched(srv.proc.pid, tid)
    if said == f"SCHED_FIFO {FIFO_PRIORITY}":
        assert policy == SCHED_FIFO
    elif said.startswith(f"nice {NICE}"):
        assert policy != SCHED_FIFO and nice == NICE
    else:
        assert said.startswith("normal (") and policy != SCHED_FIFO
