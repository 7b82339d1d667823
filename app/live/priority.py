"""The tick's thread ahead of the rest of the machine, where the system lets it.

On a machine the server shares (a laptop, a classroom's server running the students'
browsers, the soak's clients), the tick wakes on time but can wait for a core behind other
processes: on the lab's 2-core machine that was most of its lateness at the 99th percentile.
A control loop's thread gets a real-time scheduling class, as ros2_control's controller
manager gives its own: `realtime` asks for SCHED_FIFO at a low real-time priority (the tick
sleeps most of each period, and Linux keeps 5 % of every second for other work whatever a
real-time thread does), else a nice of -10, else leaves it; `nice` asks only for the nice;
`normal` asks for nothing. Either needs the right to raise a priority (root, or
CAP_SYS_NICE; in Docker only the container's root gets it: `--user 0 --cap-add SYS_NICE`
gave nice -10, SCHED_FIFO also needs a real-time budget for the container's cgroup, and the
image's own user got neither: docs/teaching.md); without it the tick runs as before and the
server says so once at its start. Only the tick's thread changes: the event loop, the
publisher and the workers keep their own priority."""

from __future__ import annotations

import logging
import os
from typing import Literal

Policy = Literal["realtime", "nice", "normal"]
FIFO_PRIORITY = 10
"""SCHED_FIFO priority of the tick (1..99; low: the kernel's own threads stay above it)."""
NICE = -10

log = logging.getLogger("expertpid.live")


def raise_this_thread(policy: Policy) -> str:
    """Raise the calling thread's priority as `policy` says; what it got, in words."""
    if policy == "normal":
        return "normal (EXPERTPID_TICK_PRIORITY=normal)"
    refused = []
    if policy == "realtime" and hasattr(os, "sched_setscheduler"):
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(FIFO_PRIORITY))
            return f"SCHED_FIFO {FIFO_PRIORITY}"
        except OSError as exc:
            refused.append(f"SCHED_FIFO: {exc.strerror}")
    if hasattr(os, "setpriority"):
        try:
            # On Linux a thread's id names the thread alone (setpriority(2), NOTES).
            os.setpriority(os.PRIO_PROCESS, _thread_id(), NICE)
            return f"nice {NICE}" + (f" ({'; '.join(refused)})" if refused else "")
        except OSError as exc:
            refused.append(f"nice {NICE}: {exc.strerror}")
    return "normal (" + ("; ".join(refused) or "not supported here") + ")"


def _thread_id() -> int:
    import threading

    return threading.get_native_id()


def name_this_thread(name: str) -> None:
    """The calling thread's name as the system shows it (top -H, /proc/PID/task/TID/comm; at
    most 15 bytes); Python 3.11 names only its own thread objects."""
    try:
        import ctypes

        ctypes.CDLL(None).prctl(15, name.encode()[:15], 0, 0, 0)  # PR_SET_NAME
    except (OSError, AttributeError):
        pass
