"""Run-log downloads built off the tick and off the event loop, in processes of their own.

A download takes the run log of the newest snapshot (`LogView`: the tick's chunks, shared,
never written again) and builds its file (CSV or MCAP) in a worker process: writing a file
is Python work of a client's choosing, and a thread doing it in the server's process holds
the interpreter's lock the tick needs (20 MCAP downloads at once built in two threads made
the tick miss two deadlines in three). `processes` files are built at once for all
downloads together (the others wait their turn), at the lowest CPU priority; at most `open`
downloads are under way (a new one beyond is refused with 503 and Retry-After); a built file
is streamed out in pieces. The processes start with the first download and end with the app
(or when the server's process is gone).
"""

from __future__ import annotations

import asyncio
from collections.abc import AsyncIterator, Sequence
from concurrent.futures import ProcessPoolExecutor
from typing import Any

import numpy as np

from app.live.runlog import N_LOG, csv_pieces, mcap_pieces
from app.workers import end_pool, low_priority_pool

PIECE_BYTES = 256 * 1024
"""A built file goes out in pieces of this size."""


class Busy(Exception):
    """As many downloads as allowed are under way (503 with Retry-After)."""


def build_file(
    kind: str,
    blocks: Sequence[np.ndarray],
    names: Sequence[tuple[str, ...]],
    metadata: dict[str, dict[str, str]],
    vehicle: Any = None,
) -> bytes:
    """The whole file of a run log (in a worker process): kind "csv", "mcap" (JSON
    channels) or "ros2" (a ROS 2 bag, app.ros2.bags, with the session's vehicle)."""
    if kind == "csv":
        return b"".join(csv_pieces(blocks, names))
    if kind == "mcap":
        return b"".join(mcap_pieces(blocks, names, metadata))
    if kind == "ros2":
        from app.ros2.bags import write_runlog

        rows = np.concatenate(list(blocks)) if blocks else np.zeros((0, N_LOG))
        return write_runlog(rows, names, metadata, vehicle)
    raise ValueError(f"unknown kind of run-log file {kind!r}")


class Downloads:
    def __init__(self, processes: int = 2, open_at_once: int = 32) -> None:
        self.processes = processes
        self.open_at_once = open_at_once
        self._pool: ProcessPoolExecutor | None = None
        self.active = 0
        self.served = 0
        self.refused = 0

    def admit(self) -> None:
        """Count a new download in, or raise Busy (call before the answer starts)."""
        if self.active >= self.open_at_once:
            self.refused += 1
            raise Busy(f"{self.active} run-log downloads are under way")
        self.active += 1

    def give_back(self) -> None:
        """An admitted download that ends before its stream began."""
        self.active -= 1

    def _executor(self) -> ProcessPoolExecutor:
        if self._pool is None:
            self._pool = low_priority_pool(self.processes)
        return self._pool

    async def stream(
        self,
        kind: str,
        blocks: Sequence[np.ndarray],
        names: Sequence[tuple[str, ...]],
        metadata: dict[str, dict[str, str]] | None = None,
        vehicle: Any = None,
    ) -> AsyncIterator[bytes]:
        """The file, built in a worker process, in pieces (an admitted download: admit()
        first; its count is given back when it ends, served or not)."""
        future = None
        try:
            future = self._executor().submit(
                build_file, kind, list(blocks), names, metadata or {}, vehicle
            )
            data = await asyncio.wrap_future(future)
            view = memoryview(data)
            for i in range(0, len(view), PIECE_BYTES):
                yield bytes(view[i : i + PIECE_BYTES])
            self.served += 1
        finally:
            self.active -= 1
            if future is not None:
                future.cancel()  # a client gone before its turn: the file is not built

    def close(self) -> None:
        """Stop the worker processes (downloads waiting are cancelled, those under way ended)."""
        pool, self._pool = self._pool, None
        if pool is not None:
            end_pool(pool)

    def stats(self) -> dict[str, Any]:
        return {"active": self.active, "served": self.served, "refused": self.refused}
