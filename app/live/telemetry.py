"""Telemetry fan-out, on the event loop: each websocket client has a small queue of frames
(the newest few; older ones are dropped: that is the decimation of a slow client) and one of
events; a client that takes nothing for `stall_s` is disconnected. The publisher's thread
only hands over its texts (`publish`), so no client can slow it, the tick or another client.

A socket lives until its client leaves, its session ends, it takes nothing for `stall_s`,
or it stops answering pings (uvicorn's ws_ping_interval / ws_ping_timeout, set by
`expertpid serve`); no other timer ends it."""

from __future__ import annotations

import asyncio
import bisect
import contextlib
import logging
import time
from collections import deque
from collections.abc import Callable, Iterator

from starlette.websockets import WebSocket, WebSocketDisconnect

from app.live.publisher import Outgoing

log = logging.getLogger("expertpid.live")

FRAME_QUEUE = 2
EVENT_QUEUE = 256
CLOSE_TIMEOUT_S = 1.0
HISTORY_S = 3600
"""Seconds of once-a-second samples kept for windowed figures."""


class Client:
    def __init__(self, session_id: str, ws: WebSocket) -> None:
        self.session_id = session_id
        self.ws = ws
        self.frames: deque[str] = deque(maxlen=FRAME_QUEUE)
        self.events: deque[str] = deque(maxlen=EVENT_QUEUE)
        self.wake = asyncio.Event()
        self.done = asyncio.Event()
        self.stalled_since: float | None = None
        self.closed: str | None = None  # why the server closes it
        self.sent = 0
        self.dropped = 0

    def push(self, text: str, now: float) -> None:
        if text.startswith('{"type":"frame"'):
            if len(self.frames) == FRAME_QUEUE:
                self.dropped += 1
                if self.stalled_since is None:
                    self.stalled_since = now
            self.frames.append(text)
        else:
            self.events.append(text)
        self.wake.set()

    def close(self, reason: str) -> None:
        self.closed = reason
        self.wake.set()
        self.done.set()


class TelemetryHub:
    """The websocket clients of every session. `publish` may be called from any thread."""

    def __init__(
        self,
        loop: asyncio.AbstractEventLoop,
        stall_s: float,
        on_watchers: Callable[[str, int], None],
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.loop = loop
        self.stall_s = stall_s
        self.on_watchers = on_watchers
        self.clock = clock
        self.clients: dict[str, set[Client]] = {}
        self._accepting: dict[str, int] = {}  # sockets counted while their upgrade is answered
        self.sent = 0
        self.dropped_frames = 0
        self.dropped_clients = 0
        self._history: deque[tuple[float, dict[str, int]]] = deque(maxlen=HISTORY_S)

    def publish(self, outgoing: Outgoing) -> None:
        self.loop.call_soon_threadsafe(self._dispatch, outgoing)

    def _dispatch(self, outgoing: Outgoing) -> None:
        now = self.clock()
        if not self._history or now - self._history[-1][0] >= 1.0:
            self._history.append((now, self._totals()))  # for windowed figures
        for sid, text in outgoing:
            clients = self.clients.get(sid)
            if not clients:
                continue
            for c in clients:
                if text is None:
                    c.close("the session is gone")
                    continue
                c.push(text, now)
                if c.stalled_since is not None and now - c.stalled_since > self.stall_s:
                    self.dropped_clients += 1
                    c.close(f"took no frame for {self.stall_s:g} s")

    def count(self, session_id: str) -> int:
        """The session's clients, and those whose upgrade is being accepted."""
        return len(self.clients.get(session_id, ())) + self._accepting.get(session_id, 0)

    @contextlib.contextmanager
    def accepting(self, session_id: str) -> Iterator[None]:
        """Count a socket while its upgrade is answered (the accept awaits: without this,
        upgrades arriving meanwhile all passed the per-session cap, 188 of 16 under load)."""
        self._accepting[session_id] = self._accepting.get(session_id, 0) + 1
        try:
            yield
        finally:
            left = self._accepting[session_id] - 1
            if left:
                self._accepting[session_id] = left
            else:
                del self._accepting[session_id]

    def _add(self, c: Client) -> None:
        self.clients.setdefault(c.session_id, set()).add(c)
        self.on_watchers(c.session_id, len(self.clients[c.session_id]))

    def _discard(self, c: Client) -> None:
        clients = self.clients.get(c.session_id)
        if clients is None:
            return
        clients.discard(c)
        if not clients:
            del self.clients[c.session_id]
        self.dropped_frames += c.dropped
        self.sent += c.sent
        self.on_watchers(c.session_id, len(clients))

    async def serve(self, ws: WebSocket, session_id: str, first: list[str]) -> None:
        """Stream one accepted websocket until it disconnects or is closed by the server;
        first: texts sent before anything else (the current frame)."""
        c = Client(session_id, ws)
        for text in first:
            c.push(text, self.clock())
        self._add(c)
        tasks = [
            asyncio.create_task(self._write(c)),
            asyncio.create_task(self._read(c)),
            asyncio.create_task(c.done.wait()),
        ]
        try:
            await asyncio.wait(tasks, return_when=asyncio.FIRST_COMPLETED)
        finally:
            for task in tasks:
                task.cancel()
            with contextlib.suppress(BaseException):
                await asyncio.gather(*tasks, return_exceptions=True)
            self._discard(c)
        if c.closed is not None:
            # A client that reads nothing would keep close() waiting for the socket to drain.
            with contextlib.suppress(Exception, asyncio.TimeoutError):
                await asyncio.wait_for(ws.close(code=1008, reason=c.closed), CLOSE_TIMEOUT_S)

    async def _write(self, c: Client) -> None:
        while c.closed is None:
            await c.wake.wait()
            c.wake.clear()
            while c.closed is None and (c.events or c.frames):
                text = c.events.popleft() if c.events else c.frames.popleft()
                await c.ws.send_text(text)
                c.sent += 1
                c.stalled_since = None

    async def _read(self, c: Client) -> None:
        """Whatever a client sends is read and ignored: nothing it sends changes a session."""
        with contextlib.suppress(WebSocketDisconnect):
            while True:
                msg = await c.ws.receive()
                if msg["type"] == "websocket.disconnect":
                    return

    def _totals(self) -> dict[str, int]:
        live = [c for cs in self.clients.values() for c in cs]
        return {
            "clients": len(live),
            "messages_sent": self.sent + sum(c.sent for c in live),
            "frames_dropped": self.dropped_frames + sum(c.dropped for c in live),
            "clients_dropped": self.dropped_clients,
        }

    def stats(self, window_s: float | None = None) -> dict[str, int]:
        """Totals since the start (clients: open now); with window_s, the counts over about
        the last window_s seconds (from samples taken once a second)."""
        now = self._totals()
        if window_s is None:
            return now
        times = [t for t, _ in self._history]
        i = bisect.bisect_left(times, self.clock() - window_s)
        base = self._history[i][1] if i < len(self._history) else now
        return {k: v if k == "clients" else v - base.get(k, 0) for k, v in now.items()}
