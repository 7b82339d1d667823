"""Run-log downloads built off the tick and off the event loop, a few at a time.

A download reads the run log of the newest snapshot (`LogView`: the tick's chunks, shared,
never written again) and writes its file in pieces, each piece in a worker thread:
`threads` pieces are built at once for all downloads together, and at most `open` downloads
are under way (a new one beyond is refused with 503 and Retry-After). The pieces are
streamed out as they come, so a download holds one piece in memory, not the file.
"""

from __future__ import annotations

from collections.abc import AsyncIterator, Iterator

from anyio import CapacityLimiter, to_thread


class Busy(Exception):
    """As many downloads as allowed are under way (503 with Retry-After)."""


class Downloads:
    def __init__(self, threads: int = 2, open_at_once: int = 32) -> None:
        self.threads = threads
        self.open_at_once = open_at_once
        self._limiter: CapacityLimiter | None = None  # made on the event loop, when first used
        self.active = 0
        self.served = 0
        self.refused = 0

    def admit(self) -> None:
        """Count a new download in, or raise Busy (call before the answer starts)."""
        if self.active >= self.open_at_once:
            self.refused += 1
            raise Busy(f"{self.active} run-log downloads are under way")
        self.active += 1

    async def stream(self, pieces: Iterator[bytes]) -> AsyncIterator[bytes]:
        """The pieces, each made in a worker thread (an admitted download: admit() first)."""
        if self._limiter is None:
            self._limiter = CapacityLimiter(self.threads)
        try:
            while True:
                piece = await to_thread.run_sync(next, pieces, None, limiter=self._limiter)
                if piece is None:
                    break
                if piece:
                    yield piece
            self.served += 1
        finally:
            self.active -= 1
            close = getattr(pieces, "close", None)
            if close is not None:
                close()
