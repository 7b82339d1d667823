"""Live sessions: one robot per browser session, all stepped by one tick per control period.

`SessionManager` wires the parts, each in a module of its own:

- the world and its slots (`app.live.world`): the engine's pool, owned by the tick's thread;
- the registry of sessions and their settings (`app.live.registry`): what REST and the 3D
  views change; every change is prepared in the caller's (worker) thread and reaches the
  tick as one O(1) command through a bounded queue (`app.live.commands`);
- the publisher (`app.live.publisher`): the snapshot each tick publishes, turned into
  telemetry frames and events on its own thread, and the 3D views fed from it
  (`app.live.views`), each on its own thread.

No lock is shared by the tick and the event loop: readers take the newest snapshot.
"""

from __future__ import annotations

import contextlib
import logging
import secrets
import threading
import time
from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import replace
from typing import Any, NamedTuple

from app.live.cases import (
    BadSetting,
    KnowledgeBase,
    LiveSettings,
    build_live_case,
    content_hash,
)
from app.live.commands import CommandQueue, QueueFull
from app.live.frames import build_frame, frame_text, metrics_dicts
from app.live.publisher import Outgoing, Publisher, frame_of
from app.live.registry import Registry, SessionLimit, SessionRecord
from app.live.views import ViewFeeder, Views
from app.live.world import SessionView, Snapshot, UnknownSession, World
from app.options import RunOptions
from sim.target import TargetSpec, parse_trajectory_csv

__all__ = [
    "MAX_RTF",
    "MIN_RTF",
    "BadSetting",
    "KnowledgeBase",
    "LiveSettings",
    "Outgoing",
    "QueueFull",
    "SessionInfo",
    "SessionLimit",
    "SessionManager",
    "UnknownSession",
    "build_frame",
    "build_live_case",
    "content_hash",
    "frame_text",
]

log = logging.getLogger("expertpid.live")

MIN_RTF, MAX_RTF = 0.1, 10.0
PREP_THREADS = 2
"""Worker threads preparing the 3D views' commands (parsing a CSV, building a case)."""
PREP_PENDING = 16
"""The 3D views' commands waiting for those threads at most; more are dropped (logged)."""


class SessionInfo(NamedTuple):
    """A session as a reader sees it: the registry's record and the newest snapshot of it."""

    record: SessionRecord
    view: SessionView


class SessionManager:
    """The live sessions. make_view(session_id, on_command) builds a 3D view (None: no
    views); max_upload_bytes caps a CSV that comes through a 3D view."""

    def __init__(
        self,
        dt_s: float,
        *,
        max_sessions: int = 64,
        idle_s: float = 600.0,
        telemetry_hz: float = 30.0,
        log_minutes: float = 5.0,
        make_view: Callable[[str, Callable[[str, dict[str, Any]], None]], Any] | None = None,
        max_upload_bytes: int = 1_048_576,
        clock: Callable[[], float] = time.monotonic,
        new_id: Callable[[], str] = lambda: secrets.token_urlsafe(12),
    ) -> None:
        self.dt_s = dt_s
        self.max_sessions = max_sessions
        self.log_minutes = log_minutes
        self.max_upload_bytes = max_upload_bytes
        self.queue = CommandQueue()
        self.registry = Registry(
            dt_s, self.queue, max_sessions=max_sessions, idle_s=idle_s, clock=clock,
            on_settings=Views.settings_changed, on_removed=self._removed,
            new_id=new_id,  # app.replicas.make_id: ids that nginx routes to this replica
        )  # fmt: skip
        self.publisher = Publisher(
            dt_s, telemetry_hz, watchers=self._watchers, view=self._view,
            every_second=self.housekeeping,
        )  # fmt: skip
        self.world = World(
            dt_s, self.queue, capacity=min(max_sessions, 64),
            log_rows=max(1, round(log_minutes * 60.0 / dt_s)), publish=self.publisher.publish,
        )  # fmt: skip
        self.views = (
            Views(make_view, self.command, period_s=1.0 / telemetry_hz) if make_view else None
        )
        self._prep = ThreadPoolExecutor(PREP_THREADS, thread_name_prefix="expertpid-prep")
        self._prep_slots = threading.BoundedSemaphore(PREP_PENDING)
        self.view_commands_dropped = 0

    # --- the threads ------------------------------------------------------------------------

    def tick(self, k: int = 0) -> Snapshot:
        """One control period (the live loop's callback): see World.tick."""
        return self.world.tick(k)

    def start_threads(self) -> None:
        """Start the publisher's thread (the tick's is the live loop's)."""
        self.publisher.start()

    def housekeeping(self) -> None:
        """Expire idle sessions (about once a second, from the publisher's thread)."""
        for sid in self.registry.expire():
            log.info("session %s expired after %g s idle", sid, self.registry.idle_s)

    def close_all(self) -> None:
        """Remove every session and stop the threads (the live loop is stopped first)."""
        for sid in list(self.registry.records):
            with contextlib.suppress(UnknownSession, QueueFull):
                self.registry.delete(sid)
        self.tick()  # applies the removals, announces them (when the loop has stopped)
        self.publisher.pump()
        self.publisher.stop()
        self._prep.shutdown(wait=False, cancel_futures=True)

    # --- reading ----------------------------------------------------------------------------

    @property
    def sessions(self) -> dict[str, SessionRecord]:
        return self.registry.records

    def snapshot(self) -> Snapshot:
        return self.publisher.latest

    def read(self, sid: str, touch: bool = True) -> SessionInfo:
        """The session's record and newest snapshot; raises UnknownSession."""
        rec = self.registry.touch(sid) if touch else self.registry.get(sid)
        view = self.publisher.latest.sessions.get(sid)
        if view is None:  # created, not yet in a tick
            raise UnknownSession(sid)
        return SessionInfo(rec, view)

    def frame(self, sid: str) -> dict[str, Any]:
        """The session's current telemetry frame (its rest pose before its first step)."""
        return frame_of(self.read(sid).view, None, self.dt_s)

    def metrics(self, views: list[SessionView]) -> list[dict[str, Any]]:
        return metrics_dicts([v.robot for v in views], self.dt_s)

    def view_counts(self) -> dict[str, int]:
        """Frames offered to, drawn by and dropped by the open 3D views (totals)."""
        feeders = [r.view for r in list(self.registry.records.values()) if r.view is not None]
        return {"views": len(feeders),
                "view_frames_offered": sum(f.offered for f in feeders),
                "view_frames_drawn": sum(f.drawn for f in feeders),
                "view_frames_dropped": sum(f.dropped for f in feeders)}  # fmt: skip

    def _watchers(self, sid: str) -> int:
        rec = self.registry.records.get(sid)
        return rec.watchers if rec is not None else 0

    def _view(self, sid: str) -> ViewFeeder | None:
        rec = self.registry.records.get(sid)
        return rec.view if rec is not None else None

    # --- changes (each returns the future the tick resolves) --------------------------------
    # Those that build a case (create, update, set_scenario_csv, release_uav, reset of a held
    # UAV) do the work in the caller's thread: call them from a worker thread.

    def create(
        self, opts: RunOptions, real_time_factor: float, kb: KnowledgeBase
    ) -> tuple[SessionRecord, Future[Any]]:
        return self.registry.create(LiveSettings(opts, real_time_factor, kb))

    def update(
        self,
        sid: str,
        opts: RunOptions | None = None,
        real_time_factor: float | None = None,
        kb: KnowledgeBase | None = None,
    ) -> Future[Any]:
        """New settings (and knowledge base) from the next step on; the robot's state
        carries on (a new start pose applies at the next reset)."""

        def make(s: LiveSettings) -> LiveSettings:
            return replace(
                s,
                options=opts if opts is not None else s.options,
                real_time_factor=(real_time_factor if real_time_factor is not None
                                  else s.real_time_factor),
                kb=kb if kb is not None else s.kb,
            )  # fmt: skip

        return self.registry.change(sid, make)

    def change(self, sid: str, make: Callable[[LiveSettings], LiveSettings]) -> Future[Any]:
        return self.registry.change(sid, make)

    def set_scenario_csv(self, sid: str, target: TargetSpec) -> Future[Any]:
        """An uploaded trajectory becomes the session's scenario (named as the file)."""

        def make(s: LiveSettings) -> LiveSettings:
            opts = s.options.model_copy(update={"scenario": target.name})
            return replace(s, options=opts, uploaded=target, held=None)

        return self.registry.change(sid, make)

    def hold_uav(self, sid: str, x_m: float, y_m: float) -> Future[Any]:
        return self.registry.hold(sid, x_m, y_m)

    def release_uav(self, sid: str) -> Future[Any]:
        return self.registry.release(sid)

    def start(self, sid: str) -> Future[Any]:
        return self.registry.start(sid)

    def pause(self, sid: str) -> Future[Any]:
        return self.registry.pause(sid)

    def reset(self, sid: str) -> Future[Any]:
        return self.registry.reset(sid)

    def delete(self, sid: str) -> Future[Any]:
        return self.registry.delete(sid)

    def _removed(self, rec: SessionRecord) -> None:
        if self.views is not None:
            self.views.stop(rec)

    # --- the 3D views -----------------------------------------------------------------------

    def view(self, sid: str) -> ViewFeeder | None:
        """The session's started 3D view, or None; raises UnknownSession."""
        return self.registry.get(sid).view

    def view_of(self, sid: str) -> ViewFeeder | None:
        """The session's 3D view, started now if needed (blocks: call from a worker thread);
        None when views are off. Raises UnknownSession, TimeoutError."""
        rec = self.registry.get(sid)
        if self.views is None:
            return None
        return self.views.ensure(rec)

    def command(self, sid: str, name: str, args: dict[str, Any]) -> None:
        """A 3D view's panel command (from viser's threads): cheap ones are queued at once,
        the others prepared by the worker threads, a few at a time."""
        try:
            if name == "drag":
                if args.get("phase") != "end":  # the UAV stays where it was put down
                    self.registry.hold(sid, float(args["x"]), float(args["y"]))
                return
            if name in ("start", "pause"):
                getattr(self.registry, name)(sid)
                return
            if name == "speed":
                factor = min(MAX_RTF, max(MIN_RTF, float(args["factor"])))
                self.update(sid, real_time_factor=factor)
                return
            if name == "scenario" and "csv_text" in args:
                text = str(args["csv_text"])
                if len(text) > self.max_upload_bytes:
                    log.warning("session %s: a CSV of %d characters through the 3D view refused "
                                "(the limit is %d bytes)", sid, len(text),
                                self.max_upload_bytes)  # fmt: skip
                    return
        except (UnknownSession, QueueFull, BadSetting, KeyError, TypeError, ValueError) as exc:
            log.warning("session %s: the 3D view's %s refused: %s", sid, name, _short(exc))
            return
        if not self._prep_slots.acquire(blocking=False):
            self.view_commands_dropped += 1
            log.warning("session %s: the 3D view's %s dropped (%d waiting)", sid, name,
                        PREP_PENDING)  # fmt: skip
            return
        try:
            future = self._prep.submit(self._prepared_command, sid, name, dict(args))
        except RuntimeError:  # shut down
            self._prep_slots.release()
            return
        future.add_done_callback(lambda _f: self._prep_slots.release())

    def _prepared_command(self, sid: str, name: str, args: dict[str, Any]) -> None:
        """A 3D view's command that costs work, in a worker thread."""
        try:
            if name == "reset":
                self.registry.reset(sid)
            elif name == "scenario" and "csv_text" in args:
                source = str(args.get("filename") or "upload.csv")
                self.set_scenario_csv(sid, parse_trajectory_csv(str(args["csv_text"]), source))
            elif name in ("scenario", "controller"):

                def make(s: LiveSettings) -> LiveSettings:
                    data = {**s.options.model_dump(), name: args["name"]}
                    return replace(s, options=RunOptions.model_validate(data))

                self.registry.change(sid, make)
            else:
                raise ValueError(f"unknown command {name!r}")
        except UnknownSession:
            pass
        except Exception as exc:
            log.warning("session %s: the 3D view's %s refused: %s", sid, name, _short(exc))


def _short(exc: BaseException, most: int = 200) -> str:
    """An error in one short line (a refused file is never written into the log)."""
    text = " ".join(str(exc).split()) or type(exc).__name__
    return text if len(text) <= most else text[: most - 3] + "..."
