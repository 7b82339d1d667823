"""The publisher: what the tick made, turned into what clients get, on a thread of its own.

The tick hands over each snapshot and its events (`publish`: a pointer swap and a deque
append, O(1)). The publisher's thread wakes on it and, for the sessions someone watches,
builds the telemetry frames at the telemetry rate (from the newest snapshot only: when it
falls behind, frames are skipped, never queued), the events' texts (none is skipped), and
hands the frames to the sessions' 3D views, whose own threads draw them
(`app.live.views.ViewFeeder`). Readers that want the newest state take `latest`.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import deque
from collections.abc import Callable
from typing import Any

from app.live.frames import build_frame, frame_text, metrics_dicts, rest_row, uav_z
from app.live.world import Event, SessionView, Snapshot
from sim import layout as L

log = logging.getLogger("expertpid.live")

Outgoing = list[tuple[str, str | None]]
"""What goes to the telemetry clients: (session id, JSON text) pairs; text None: the session
is gone, close its clients."""
EVENTS_KEPT = 65_536
"""Events waiting for the publisher at most (older ones are dropped, and counted)."""


def frame_of(v: SessionView, metrics: dict[str, Any] | None, dt_s: float) -> dict[str, Any]:
    """The telemetry frame of a session as a snapshot shows it."""
    row = v.last_row if v.last_row is not None else rest_row(v.case, v.robot, v.t)
    if metrics is None:
        metrics = metrics_dicts([v.robot], dt_s)[0]
    z = float(uav_z(v.case, float(row[L.R_T])))
    return build_frame(v.id, row, z, v.case.formation_offset_m,
                       v.case.controller.table.rule_names, metrics, v.state)  # fmt: skip


class Publisher:
    """send(outgoing) delivers texts to the telemetry clients (from this thread);
    watchers(id) says how many telemetry clients a session has, view(id) gives its 3D
    view's feeder (or None); every_second() is called about once a second (housekeeping)."""

    def __init__(
        self,
        dt_s: float,
        telemetry_hz: float,
        *,
        send: Callable[[Outgoing], None] | None = None,
        watchers: Callable[[str], int] = lambda _sid: 0,
        view: Callable[[str], Any] = lambda _sid: None,
        every_second: Callable[[], Any] | None = None,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.dt_s = dt_s
        self.telemetry_hz = telemetry_hz
        self.send = send
        self.watchers = watchers
        self.view = view
        self.every_second = every_second
        self.clock = clock
        self.latest = Snapshot(-1, dt_s, {})
        self._events: deque[Event] = deque()
        self._wake = threading.Event()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._frame_owed = 0.0
        self._last_tick = -1
        self._sent: dict[str, int] = {}  # session -> version of the last frame to telemetry
        self._drawn: dict[str, int] = {}  # session -> version of the last frame to its view
        self._last_housekeeping = -float("inf")
        self.frames_built = 0
        self.events_dropped = 0
        self.rounds = 0

    # --- from the tick ----------------------------------------------------------------------

    def publish(self, snapshot: Snapshot, events: list[Event]) -> None:
        """The tick's hand-over: O(1) apart from appending its events."""
        if events:
            self._events.extend(events)
            excess = len(self._events) - EVENTS_KEPT
            for _ in range(max(0, excess)):
                self._events.popleft()
                self.events_dropped += 1
        self.latest = snapshot
        self._wake.set()

    # --- the thread -------------------------------------------------------------------------

    def start(self) -> None:
        if self._thread is not None:
            return
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name="expertpid-publisher", daemon=True)
        self._thread.start()

    def stop(self, timeout_s: float = 5.0) -> None:
        self._stop.set()
        self._wake.set()
        if self._thread is not None:
            self._thread.join(timeout_s)
            self._thread = None

    def _run(self) -> None:
        while not self._stop.is_set():
            self._wake.wait(0.5)
            self._wake.clear()
            if self._stop.is_set():
                break
            try:
                self.pump()
            except Exception:
                log.exception("the live publisher failed a round")
            now = self.clock()
            if self.every_second is not None and now - self._last_housekeeping >= 1.0:
                self._last_housekeeping = now
                try:
                    self.every_second()
                except Exception:
                    log.exception("the live housekeeping failed")

    def pump(self) -> None:
        """One round: the events since the last round, then frames of the newest snapshot
        when one is due (tests call this directly, without the thread)."""
        self.rounds += 1
        out: Outgoing = []
        while self._events:
            sid, ev = self._events.popleft()
            if ev is None:
                self._sent.pop(sid, None)
                self._drawn.pop(sid, None)
                out.append((sid, None))
            elif self.watchers(sid) > 0:
                out.append((sid, frame_text(ev)))
        snap = self.latest
        if snap.tick > self._last_tick:
            ticks = snap.tick - self._last_tick if self._last_tick >= 0 else 1
            self._last_tick = snap.tick
            self._frame_owed += ticks * self.telemetry_hz * self.dt_s
            if self._frame_owed >= 1.0:
                self._frame_owed = min(self._frame_owed - 1.0, 1.0)
                self._frames(snap, out)
        if out and self.send is not None:
            self.send(out)

    def _frames(self, snap: Snapshot, out: Outgoing) -> None:
        """Frames of the sessions someone watches that changed since their last frame."""
        due: list[tuple[SessionView, bool, Any]] = []
        for sid, v in snap.sessions.items():
            to_telemetry = self.watchers(sid) > 0 and self._sent.get(sid) != v.version
            view = self.view(sid)
            if view is not None and not view.has_clients:
                self._drawn.pop(sid, None)  # a browser that comes gets a frame at once
                view = None
            # A browser that just opened the view gets a frame even from a paused session.
            if view is not None and self._drawn.get(sid) == v.version and not view.wants_frame:
                view = None
            if to_telemetry or view is not None:
                due.append((v, to_telemetry, view))
        if not due:
            return
        metrics = metrics_dicts([v.robot for v, _, _ in due], self.dt_s)
        for (v, to_telemetry, view), m in zip(due, metrics, strict=True):
            frame = frame_of(v, m, self.dt_s)
            self.frames_built += 1
            if to_telemetry:
                self._sent[v.id] = v.version
                out.append((v.id, frame_text(frame)))
            if view is not None:
                self._drawn[v.id] = v.version
                view.offer(frame)
