"""The world the tick owns: one engine `Pool` with a slot per live session, and what each
slot carries between ticks (state, owed periods, newest record, run log).

Only the tick's thread touches a `World`. A tick (`World.tick`) applies the queued commands
(each O(1), prepared elsewhere), steps every running session in one kernel call, appends
their records to their run logs, and publishes a `Snapshot`: an immutable picture of every
session that readers (REST, telemetry, the 3D views, log downloads) use without a lock.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable
from concurrent.futures import Future, InvalidStateError
from typing import Any, NamedTuple

import numpy as np

from app.live.cases import BadSetting
from app.live.commands import (
    Add,
    Call,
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
from app.live.frames import State, finite, switch_events, uav_z
from app.live.runlog import LogView, RunLog
from sim import layout as L
from sim.engine import Case, Pool

log = logging.getLogger("expertpid.live")


class UnknownSession(KeyError):
    """No session has this id (404)."""


class SessionView(NamedTuple):
    """One session as a tick left it. Immutable: the arrays are never written again."""

    id: str
    state: State
    error: str | None
    t: float  # the session's simulation time: the start of its next period [s]
    last_row: np.ndarray | None  # its newest record since the last reset (REC_FIELDS)
    robot: np.ndarray  # its row of Pool.state (pose, controller, running metrics)
    case: Case
    real_time_factor: float
    log: LogView
    version: int  # grows with every change (a step, a command)


class Snapshot(NamedTuple):
    """Every session after tick `tick`; `sessions` is never changed once published."""

    tick: int
    dt_s: float
    sessions: dict[str, SessionView]


Event = tuple[str, dict[str, Any] | None]
"""(session id, event); None: the session is gone (its clients are closed)."""


class _Slot:
    __slots__ = ("case", "error", "id", "index", "last_row", "log", "owed", "real_time_factor",
                 "state", "version", "view")  # fmt: skip

    def __init__(self, sid: str, index: int, case: Case, rtf: float, log_rows: int) -> None:
        self.id = sid
        self.index = index
        self.case = case
        self.real_time_factor = rtf
        self.state: State = "paused"
        self.error: str | None = None
        self.owed = 0.0  # control periods owed to the real-time factor, carried between ticks
        self.last_row: np.ndarray | None = None
        self.log = RunLog(log_rows)
        self.version = 0
        self.view: SessionView | None = None


class World:
    """The pool and its slots. publish(snapshot, events) receives what each tick made."""

    def __init__(
        self,
        dt_s: float,
        queue: CommandQueue,
        *,
        capacity: int = 64,
        log_rows: int = 15_000,
        publish: Callable[[Snapshot, list[Event]], None] | None = None,
    ) -> None:
        self.dt_s = dt_s
        self.queue = queue
        self.log_rows = log_rows
        self.publish = publish
        self.pool = Pool(capacity=max(1, capacity), dt_s=dt_s)
        self._slots: dict[str, _Slot] = {}
        self._steps = np.zeros(self.pool.capacity, dtype=np.int64)
        self.snapshot = Snapshot(-1, dt_s, {})
        self.session_errors = 0
        self.commands_applied = 0
        self.commands_failed = 0

    # --- the tick -----------------------------------------------------------------------

    def tick(self, k: int = 0) -> Snapshot:
        """Apply the queued commands, step every running session by its real-time factor's
        share of one control period (one kernel call for all), publish the snapshot, then
        tell the commands' senders."""
        events: list[Event] = []
        outcomes: list[tuple[Future[Any], BaseException | None]] = []
        for cmd in self.queue.take():
            error: BaseException | None = None
            try:
                self._apply(cmd, events)
                self.commands_applied += 1
            except Exception as exc:
                self.commands_failed += 1
                error = exc
            if cmd.future is not None:
                outcomes.append((cmd.future, error))
        self._step(events)
        self.snapshot = self._snapshot(k)
        if self.publish is not None:
            self.publish(self.snapshot, events)
        for future, error in outcomes:
            try:
                if error is None:
                    future.set_result(None)
                else:
                    future.set_exception(error)
            except InvalidStateError:  # its sender stopped waiting
                pass
        return self.snapshot

    def _step(self, events: list[Event]) -> None:
        steps = self._steps
        steps[:] = 0
        running = [s for s in self._slots.values() if s.state == "running"]
        for s in running:
            s.owed += s.real_time_factor
            n = math.floor(s.owed + 1e-9)
            s.owed -= n
            steps[s.index] = n
        if not running:
            return
        todo = self.pool.todo(steps)
        rec = self.pool.advance(steps, record=True)
        assert rec is not None
        # One check for all: a pose that is not finite stops its session.
        pose = rec[:, :, L.R_X : L.R_YAW + 1]
        valid = np.arange(rec.shape[1]) < todo[:, None]
        diverged = ~np.all(np.isfinite(pose).all(axis=2) | ~valid, axis=1)
        for s in running:
            n = int(todo[s.index])
            if n > 0:
                try:
                    if diverged[s.index]:
                        raise FloatingPointError("the simulation diverged (a pose is not finite)")
                    self._take(s, rec[s.index, :n], events)
                except Exception as exc:
                    self._fail(s, exc, events)
            if s.state == "running" and self.pool.done(s.index):
                self._pause(s, events, reason="duration reached")

    def _take(self, s: _Slot, rows: np.ndarray, events: list[Event]) -> None:
        """A session's new records (checked finite): logged, its rule switches announced."""
        names = s.case.controller.table.rule_names
        s.log.append(rows, s.log.names_index(names), s.case.formation_offset_m,
                     uav_z(s.case, rows[:, L.R_T]))  # fmt: skip
        events.extend((s.id, ev) for ev in switch_events(s.id, rows, s.last_row, names))
        s.last_row = rows[-1].copy()
        s.version += 1

    def _fail(self, s: _Slot, exc: BaseException, events: list[Event]) -> None:
        """A session whose step failed stops with an error; the others run on."""
        self.session_errors += 1
        log.warning("session %s stopped: %s", s.id, exc)
        self.pool.pause(s.index)
        s.state = "error"
        s.error = str(exc) or type(exc).__name__
        s.version += 1
        self._event(s, events, "error", message=s.error)

    def _snapshot(self, k: int) -> Snapshot:
        state: np.ndarray | None = None
        sessions: dict[str, SessionView] = {}
        for s in self._slots.values():
            view = s.view
            if view is None or view.version != s.version:
                if state is None:
                    state = self.pool.state.copy()  # once per tick, shared by the new views
                view = s.view = SessionView(
                    s.id, s.state, s.error, self.pool.time_s(s.index), s.last_row,
                    state[s.index], s.case, s.real_time_factor, s.log.view(), s.version,
                )  # fmt: skip
            sessions[s.id] = view
        return Snapshot(k, self.dt_s, sessions)

    # --- commands -------------------------------------------------------------------------

    def _slot(self, sid: str) -> _Slot:
        s = self._slots.get(sid)
        if s is None:
            raise UnknownSession(sid)
        return s

    def _event(self, s: _Slot, events: list[Event], kind: str, **details: Any) -> None:
        t = s.last_row[L.R_T] if s.last_row is not None else self.pool.time_s(s.index)
        ev = {"type": "event", "session": s.id, "t": float(t), "kind": kind, **details}
        events.append((s.id, finite(ev)))

    def _apply(self, cmd: Command, events: list[Event]) -> None:
        if isinstance(cmd, Add):
            if cmd.session_id in self._slots:
                raise ValueError(f"session {cmd.session_id!r} exists")
            index = self.pool.add(cmd.case, active=False)
            if self.pool.capacity > len(self._steps):
                self._steps = np.zeros(self.pool.capacity, dtype=np.int64)
            self._slots[cmd.session_id] = _Slot(
                cmd.session_id, index, cmd.case, cmd.real_time_factor, self.log_rows
            )
            return
        s = self._slot(cmd.session_id)
        s.version += 1
        if isinstance(cmd, Remove):
            self.pool.remove(s.index)
            del self._slots[s.id]
            events.append((s.id, None))
        elif isinstance(cmd, Swap):
            self.pool.replace(s.index, cmd.case)
            s.case = cmd.case
            if cmd.real_time_factor is not None:
                s.real_time_factor = cmd.real_time_factor
            for kind, details in cmd.events:
                self._event(s, events, kind, **details)
        elif isinstance(cmd, Speed):
            s.real_time_factor = cmd.real_time_factor
            if cmd.event is not None:
                self._event(s, events, "settings", **cmd.event)
        elif isinstance(cmd, Hold):
            self.pool.set_target_position(s.index, cmd.x_m, cmd.y_m)
            case = self.pool.cases[s.index]
            assert case is not None
            s.case = case
        elif isinstance(cmd, Start):
            self._start(s, events)
        elif isinstance(cmd, Pause):
            self._pause(s, events)
        elif isinstance(cmd, Reset):
            self._reset(s, cmd.case, events)
        elif isinstance(cmd, Call):
            cmd.fn(self, s.index)
        else:
            raise TypeError(f"unknown command {type(cmd).__name__}")

    def _start(self, s: _Slot, events: list[Event]) -> None:
        if s.state == "error":
            raise BadSetting(["state: the session stopped on an error; reset it first"], 409)
        if self.pool.done(s.index):
            raise BadSetting(["state: the run reached its duration_s; reset it first"], 409)
        if s.state != "running":
            self.pool.resume(s.index)
            s.state = "running"
            self._event(s, events, "started")

    def _pause(self, s: _Slot, events: list[Event], reason: str | None = None) -> None:
        if s.state == "running":
            self.pool.pause(s.index)
            s.state = "paused"
            s.version += 1
            self._event(s, events, "paused", **({"reason": reason} if reason else {}))

    def _reset(self, s: _Slot, case: Case | None, events: list[Event]) -> None:
        """Back to the start pose at t = 0; controller, metrics and run log cleared; running
        stays running."""
        if case is not None:
            self.pool.replace(s.index, case)
            s.case = case
        self.pool.reset(s.index)
        s.log.clear()
        s.last_row = None
        s.owed = 0.0
        if s.state == "error":
            s.state, s.error = "paused", None
        self.pool.active[s.index] = s.state == "running"
        self._event(s, events, "reset")
