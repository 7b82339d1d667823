"""The registry of live sessions: ids, the settings each runs with, who watches it, when it
was last asked about; the caps and the idle expiry. This is what REST and the 3D views change.

A change is prepared outside any lock (the new settings, the case they build, in the
caller's worker thread), then committed and queued as one command under a tiny lock, so that
the commands reach the tick in the order their settings were committed. A change prepared
from settings that another change replaced meanwhile is prepared again from the new ones
(optimistic concurrency): no lock is held while work is done, none is shared with the tick.
"""

from __future__ import annotations

import math
import secrets
import threading
import time
from collections.abc import Callable
from concurrent.futures import Future
from dataclasses import dataclass, field, replace
from typing import Any

from app.live.cases import BadSetting, LiveSettings, build_live_case
from app.live.commands import (
    Add,
    Command,
    CommandQueue,
    Hold,
    Pause,
    Remove,
    Reset,
    Speed,
    Start,
    Swap,
)
from app.live.world import UnknownSession

RETRIES = 3
"""Times a change is prepared again when the settings changed meanwhile (then 409)."""


class SessionLimit(Exception):
    """The cap on sessions is reached (429); retry_after_s: when one may expire."""

    def __init__(self, retry_after_s: int, limit: int = 0) -> None:
        self.retry_after_s = retry_after_s
        self.limit = limit
        super().__init__(f"{limit} live sessions are running")


@dataclass(eq=False)
class SessionRecord:
    """One session as the registry knows it. `settings` is replaced whole, under the
    registry's lock; `watchers` is set by the telemetry hub; `view` by the views."""

    id: str
    settings: LiveSettings
    last_seen: float  # the registry's clock
    created_at: float = field(default_factory=time.time)  # wall clock
    version: int = 0
    watchers: int = 0  # telemetry websockets
    view: Any = None  # its 3D view's feeder (app.live.views.ViewFeeder), once asked for
    view_lock: threading.Lock = field(default_factory=threading.Lock)
    gone: bool = False


def _done() -> Future[Any]:
    f: Future[Any] = Future()
    f.set_result(None)
    return f


class Registry:
    """Sessions by id. on_settings(record, old, new) is called after a change is committed;
    on_removed(record) after a session is removed (its view is to be stopped)."""

    def __init__(
        self,
        dt_s: float,
        queue: CommandQueue,
        *,
        max_sessions: int = 64,
        idle_s: float = 600.0,
        clock: Callable[[], float] = time.monotonic,
        on_settings: Callable[[SessionRecord, LiveSettings, LiveSettings], None] | None = None,
        on_removed: Callable[[SessionRecord], None] | None = None,
        new_id: Callable[[], str] = lambda: secrets.token_urlsafe(12),
    ) -> None:
        self.dt_s = dt_s
        self.queue = queue
        self.max_sessions = max_sessions
        self.idle_s = idle_s
        self.clock = clock
        self.on_settings = on_settings
        self.on_removed = on_removed
        self.new_id = new_id
        self.records: dict[str, SessionRecord] = {}
        self._lock = threading.Lock()  # around the dict, a record's settings, and the queue

    # --- reading --------------------------------------------------------------------------

    def get(self, sid: str) -> SessionRecord:
        rec = self.records.get(sid)
        if rec is None:
            raise UnknownSession(sid)
        return rec

    def touch(self, sid: str) -> SessionRecord:
        """The session, marked as asked about now (a request keeps it alive)."""
        rec = self.get(sid)
        rec.last_seen = self.clock()
        return rec

    def __len__(self) -> int:
        return len(self.records)

    def watched(self, rec: SessionRecord) -> bool:
        if rec.watchers > 0:
            return True
        return bool(rec.view is not None and rec.view.has_clients)

    # --- creating and removing ------------------------------------------------------------

    def create(self, settings: LiveSettings) -> tuple[SessionRecord, Future[Any]]:
        """A new session (paused at t = 0): its case is built here (call from a worker
        thread); raises SessionLimit, BadSetting, QueueFull."""
        if len(self.records) >= self.max_sessions:
            raise SessionLimit(self.retry_after(), self.max_sessions)
        case = build_live_case(settings, self.dt_s)
        future: Future[Any] = Future()
        with self._lock:
            if len(self.records) >= self.max_sessions:
                raise SessionLimit(self._retry_after(), self.max_sessions)
            sid = self.new_id()
            rec = SessionRecord(sid, settings, last_seen=self.clock())
            self.queue.put(Add(sid, case, settings.real_time_factor, future=future))
            self.records[sid] = rec
        return rec, future

    def delete(self, sid: str) -> Future[Any]:
        future: Future[Any] = Future()
        with self._lock:
            rec = self.get(sid)
            self.queue.put(Remove(sid, future=future))
            del self.records[sid]
            rec.gone = True
        if self.on_removed is not None:
            self.on_removed(rec)
        return future

    def retry_after(self) -> int:
        with self._lock:
            return self._retry_after()

    def _retry_after(self) -> int:
        now = self.clock()
        waits = [r.last_seen + self.idle_s - now for r in self.records.values()
                 if not self.watched(r)]  # fmt: skip
        return max(1, math.ceil(min(waits))) if waits else max(1, math.ceil(self.idle_s))

    def expire(self) -> list[str]:
        """Remove the sessions nobody asked about or watched for idle_s; their ids."""
        now = self.clock()
        gone = []
        for rec in list(self.records.values()):
            if self.watched(rec):
                rec.last_seen = now
            elif now - rec.last_seen > self.idle_s:
                try:
                    self.delete(rec.id)
                except (UnknownSession, Exception):  # removed meanwhile, or the queue is full
                    continue
                gone.append(rec.id)
        return gone

    # --- changing settings ----------------------------------------------------------------

    def change(self, sid: str, make: Callable[[LiveSettings], LiveSettings]) -> Future[Any]:
        """New settings made from the current ones by make(current) (which may raise
        BadSetting; it runs in the caller's thread, as does building the case), committed
        and sent to the tick as one command. The future resolves when the tick applied it."""
        for _ in range(RETRIES):
            with self._lock:
                rec = self.get(sid)
                base, version = rec.settings, rec.version
            new = make(base)
            command = self._command_for(sid, base, new, version + 1)
            with self._lock:
                if rec.gone:
                    raise UnknownSession(sid)
                if rec.version != version:
                    continue  # changed meanwhile: prepare again from the new settings
                if command is not None:
                    self.queue.put(command)
                rec.settings, rec.version = new, version + 1
            if self.on_settings is not None:
                self.on_settings(rec, base, new)
            return command.future if command is not None and command.future else _done()
        raise BadSetting(["(request): the session's settings changed meanwhile; try again"], 409)

    def _command_for(
        self, sid: str, base: LiveSettings, new: LiveSettings, version: int
    ) -> Command | None:
        """version: the settings' version once committed; the "settings" event carries it, as
        GET does, so that a client can tell an event older than an answer it has."""
        future: Future[Any] = Future()
        settings_changed = (new.options != base.options or
                            new.real_time_factor != base.real_time_factor)  # fmt: skip
        events: list[tuple[str, dict[str, Any]]] = []
        details = {"settings": new.to_dict(), "settings_version": version}
        if settings_changed:
            events.append(("settings", details))
        if new.kb is not base.kb:
            events.append(("kb", {"kb": new.kb.provenance()}))
        rebuild = (new.options != base.options or new.kb is not base.kb or
                   new.uploaded is not base.uploaded or new.held != base.held)  # fmt: skip
        if rebuild:
            case = build_live_case(new, self.dt_s)
            return Swap(sid, case, tuple(events), new.real_time_factor, future=future)
        if new.real_time_factor != base.real_time_factor or events:
            event = details if settings_changed else None
            return Speed(sid, new.real_time_factor, event, future=future)
        return None

    def settings_of(self, rec: SessionRecord) -> tuple[LiveSettings, int]:
        """A session's settings and their version, read together."""
        with self._lock:
            return rec.settings, rec.version

    def hold(self, sid: str, x_m: float, y_m: float) -> Future[Any]:
        """The UAV held by hand at (x, y) [m] from the next step on (again to move it)."""
        future: Future[Any] = Future()
        with self._lock:
            rec = self.get(sid)
            self.queue.put(Hold(sid, float(x_m), float(y_m), future=future))
            base = rec.settings
            rec.settings = replace(base, held=(float(x_m), float(y_m)))
            rec.version += 1
        return future

    def release(self, sid: str) -> Future[Any]:
        """The UAV back on its scenario's trajectory, at the session's own time."""
        return self.change(sid, lambda s: replace(s, held=None))

    def reset(self, sid: str) -> Future[Any]:
        """Back to t = 0 at the start pose (a UAV held by hand let go)."""
        for _ in range(RETRIES):
            with self._lock:
                rec = self.get(sid)
                base, version = rec.settings, rec.version
            new = replace(base, held=None)
            case = build_live_case(new, self.dt_s) if base.held is not None else None
            future: Future[Any] = Future()
            with self._lock:
                if rec.gone:
                    raise UnknownSession(sid)
                if rec.version != version:
                    continue
                self.queue.put(Reset(sid, case, future=future))
                rec.settings, rec.version = new, version + 1
            return future
        raise BadSetting(["(request): the session's settings changed meanwhile; try again"], 409)

    def start(self, sid: str) -> Future[Any]:
        return self._simple(sid, Start)

    def pause(self, sid: str) -> Future[Any]:
        return self._simple(sid, Pause)

    def _simple(self, sid: str, kind: type[Start] | type[Pause]) -> Future[Any]:
        future: Future[Any] = Future()
        with self._lock:
            self.get(sid)
            self.queue.put(kind(sid, future=future))
        return future
