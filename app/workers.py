"""Worker processes for work of a client's choosing that would otherwise hold the server's
interpreter lock, which the tick needs: run-log files (app.live.downloads) and the checks of a
knowledge base (app.api.kb_check). Spawned (a fork of a process with threads, the tick's among
them, is unsafe), at the lowest CPU priority, ended when the server's process is gone."""

from __future__ import annotations

import multiprocessing
import os
import threading
import time
from concurrent.futures import ProcessPoolExecutor

from app.live.priority import name_this_thread
from app.memory import return_large_blocks


def worker_started(parent_pid: int) -> None:
    """In each worker process: at the lowest CPU priority (the server's tick comes first on a
    busy machine), and ended when the server's process is gone (however it ended)."""
    os.nice(19)
    name_this_thread("expertpid-work")  # the process's name too (ps, top)
    return_large_blocks()  # what a worker builds is a few large blocks, freed when sent

    def watch() -> None:
        while os.getppid() == parent_pid:
            time.sleep(1.0)
        os._exit(0)

    threading.Thread(target=watch, name="expertpid-parent-watch", daemon=True).start()


def low_priority_pool(processes: int) -> ProcessPoolExecutor:
    """`processes` spawned workers, each started by worker_started."""
    return ProcessPoolExecutor(
        processes,
        mp_context=multiprocessing.get_context("spawn"),
        initializer=worker_started,
        initargs=(os.getpid(),),
    )


def end_pool(pool: ProcessPoolExecutor) -> None:
    """Stop a pool at the server's end: work not started is cancelled and work under way is
    ended with its processes (nobody is left to answer; a check at nice 19 on a busy machine
    could otherwise hold the interpreter's exit for minutes)."""
    processes = list((pool._processes or {}).values())  # the executor names no public handle
    pool.shutdown(wait=False, cancel_futures=True)
    for proc in processes:
        if proc.is_alive():
            proc.terminate()
