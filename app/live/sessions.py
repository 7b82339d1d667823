"""Live sessions: one robot per browser session in one engine `Pool`, all stepped by one
`tick` per control period (one kernel call for every session).

Everything that changes a session (REST, the 3D view's commands) happens between two ticks:
REST calls take the manager's lock, which a tick holds while it steps; the 3D view's commands
are queued from its threads and drained at the start of the next tick. What a tick produces
for clients (telemetry frames, events) is handed to `publish` after the lock is released.
"""

from __future__ import annotations

import logging
import math
import secrets
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from typing import Any, Literal

import msgspec
import numpy as np

from app.live.runlog import RunLog
from app.options import RunOptions
from kb.compiled import KnowledgeBase
from sim import layout as L
from sim.engine import Case, Pool
from sim.expert import GAIN_NAMES, infer, wrap_angle
from sim.metrics import METRIC_COLUMNS, finalize_array
from sim.params import ParameterError
from sim.scenarios import build_case
from sim.target import (
    BUILTIN,
    TGT_HOLD,
    TGT_TABLE,
    ScenarioError,
    TargetSpec,
    hold,
    is_named,
    parse_trajectory_csv,
    resolve,
)

log = logging.getLogger("expertpid.live")

State = Literal["running", "paused", "error"]
UAV_ALTITUDE_M = 1.5
"""Display altitude of the UAV in built-in scenarios (a recorded one has its z column)."""
MIN_RTF, MAX_RTF = 0.1, 10.0
EXPIRE_CHECK_S = 1.0


class UnknownSession(KeyError):
    """No session has this id (404)."""


class SessionLimit(Exception):
    """The cap on sessions is reached (429); retry_after_s: when one may expire."""

    def __init__(self, retry_after_s: int) -> None:
        self.retry_after_s = retry_after_s
        super().__init__("too many live sessions")


class BadSetting(ValueError):
    """A setting the live side cannot run: 'field: reason' lines (422)."""

    def __init__(self, problems: list[str], status: int = 422) -> None:
        self.problems = problems
        self.status = status
        super().__init__("; ".join(problems))


@dataclass(eq=False)
class Session:
    id: str
    slot: int
    options: RunOptions
    real_time_factor: float
    kb: KnowledgeBase
    case: Case
    log: RunLog
    uploaded: TargetSpec | None = None  # an uploaded CSV scenario
    held: tuple[float, float] | None = None  # the UAV held by hand at (x, y) [m]
    state: State = "paused"
    error: str | None = None
    owed: float = 0.0  # control periods owed to the real-time factor, carried between ticks
    last_row: np.ndarray | None = None  # the newest record since the last reset
    dirty: bool = True  # something changed that the next frame must show
    watchers: int = 0  # telemetry websockets (counted on the event loop's thread)
    view: Any = None  # the 3D view (app.live.view.SceneView), made when first asked for
    last_seen: float = 0.0
    created_at: float = field(default_factory=time.time)

    @property
    def rule_names(self) -> tuple[str, ...]:
        return self.case.controller.table.rule_names


Outgoing = list[tuple[str, str | None]]
"""What a tick hands to the clients: (session id, JSON text) pairs; text None: the session is
gone, close its clients."""


def _finite(value: Any) -> Any:
    """NaN and infinities as None, recursively (JSON cannot carry them)."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {k: _finite(v) for k, v in value.items()}
    return value


_METRIC_KEYS = [
    (name.rsplit("_", 1)[0], name.rsplit("_", 1)[1]) if "jump" in name else (name, None)
    for name in METRIC_COLUMNS
]


def metrics_dict(values: list[float]) -> dict[str, Any]:
    """A row of sim.metrics.finalize_array as Metrics.to_dict() gives it; NaN as None."""
    out: dict[str, Any] = {}
    for (key, sub), v in zip(_METRIC_KEYS, values, strict=True):
        value: Any = None if v != v else (int(v) if key == "rule_switches" else v)
        if sub is None:
            out[key] = value
        else:
            out.setdefault(key, {})[sub] = value
    return out


def build_frame(
    session_id: str,
    row: np.ndarray,
    uav_z: float,
    offset: tuple[float, float],
    rule_names: tuple[str, ...],
    metrics: dict[str, Any],
    state: State,
) -> dict[str, Any]:
    """The telemetry frame of one record row (sim.layout.REC_FIELDS): what the websocket
    sends and the 3D view draws. Angles in radians, distances in metres."""
    r = row.tolist()
    c = L.R_CUBIC0
    rule = int(r[L.R_RULE])
    return {
        "type": "frame",
        "session": session_id,
        "t": r[L.R_T],
        "wall": time.time(),
        "ugv": {"x": r[L.R_X], "y": r[L.R_Y], "yaw": r[L.R_YAW]},
        "uav": {"x": r[L.R_TX] - offset[0], "y": r[L.R_TY] - offset[1], "z": uav_z},
        "reference": {"x": r[L.R_TX], "y": r[L.R_TY]},
        "e_l": r[L.R_EL],
        "e_a": r[L.R_EA],
        "rule": {"index": rule, "name": rule_names[rule] if 0 <= rule < len(rule_names) else ""},
        "gains": dict(zip(GAIN_NAMES, r[L.R_GAIN0 : L.R_GAIN0 + 6], strict=True)),
        "smooth_weight": r[L.R_SHARE],
        "cubic": {"linear": r[c : c + 4], "angular": r[c + 4 : c + 8]},
        "u": {
            "linear": r[L.R_UL],
            "angular": r[L.R_UA],
            "linear_raw": r[L.R_UL_RAW],
            "angular_raw": r[L.R_UA_RAW],
        },
        "metrics": metrics,
        "state": state,
    }


_ENCODER = msgspec.json.Encoder()


def frame_text(obj: dict[str, Any]) -> str:
    """A frame or an event as the websocket sends it: compact JSON (msgspec: some 10x faster
    than the json module, and NaN would be null)."""
    return _ENCODER.encode(obj).decode()


class SessionManager:
    """The live sessions and the pool their robots run in.

    publish(outgoing) receives each tick's frames and events (from the loop's thread);
    make_view(session_id, on_command) builds a 3D view, or is None (no views)."""

    def __init__(
        self,
        dt_s: float,
        *,
        max_sessions: int = 64,
        idle_s: float = 600.0,
        telemetry_hz: float = 30.0,
        log_minutes: float = 5.0,
        publish: Callable[[Outgoing], None] | None = None,
        make_view: Callable[[str, Callable[[str, dict[str, Any]], None]], Any] | None = None,
        clock: Callable[[], float] = time.monotonic,
        new_id: Callable[[], str] = lambda: secrets.token_urlsafe(12),
    ) -> None:
        self.dt_s = dt_s
        self.new_id = new_id  # app.replicas.make_id: ids that nginx routes to this replica
        self.max_sessions = max_sessions
        self.idle_s = idle_s
        self.telemetry_hz = telemetry_hz
        self.log_rows = max(1, round(log_minutes * 60.0 / dt_s))
        self.log_minutes = log_minutes
        self.publish = publish
        self.make_view = make_view
        self.clock = clock
        self.pool = Pool(capacity=max(1, min(max_sessions, 64)), dt_s=dt_s)
        self.sessions: dict[str, Session] = {}
        self.lock = threading.RLock()
        self._commands: deque[tuple[str, str, dict[str, Any]]] = deque()
        self._outbox: Outgoing = []
        self._views_to_stop: list[Any] = []
        self._frame_owed = 0.0
        self._next_expiry = 0.0
        self._steps = np.zeros(self.pool.capacity, dtype=np.int64)
        self.frames_built = 0
        self.session_errors = 0

    # --- building cases -------------------------------------------------------------------

    def _target(self, opts: RunOptions, uploaded: TargetSpec | None) -> TargetSpec:
        if uploaded is not None and opts.scenario == uploaded.name:
            return uploaded
        if is_named(opts.scenario):
            return resolve(opts.scenario, opts.seed)
        raise BadSetting(
            [
                f"scenario: {opts.scenario!r} is not one of {', '.join(BUILTIN)} or "
                "family:NAME; a CSV "
                "trajectory is uploaded with PUT /api/sessions/{id}/scenario"
            ]
        )

    def _case(
        self,
        opts: RunOptions,
        kb: KnowledgeBase,
        uploaded: TargetSpec | None,
        held: tuple[float, float] | None,
    ) -> Case:
        if opts.dt_s != self.dt_s:
            raise BadSetting(
                [f"dt_s: live sessions run at the server's control period, {self.dt_s:g} s"]
            )
        target = self._target(opts, uploaded)
        if held is not None:
            target = hold(*held, name=target.name)
        try:
            case = build_case(opts.to_run_spec(), kb.table, target)
        except ParameterError as exc:  # names the run option (sim.params)
            raise BadSetting([str(exc)]) from None
        except ScenarioError as exc:
            raise BadSetting([f"scenario: {exc}"]) from None
        if opts.duration_s is None:
            case = replace(case, duration_s=math.inf)
        return case

    # --- the sessions -------------------------------------------------------------------

    def _session(self, session_id: str) -> Session:
        s = self.sessions.get(session_id)
        if s is None:
            raise UnknownSession(session_id)
        return s

    def get(self, session_id: str) -> Session:
        with self.lock:
            s = self._session(session_id)
            s.last_seen = self.clock()
            return s

    def create(self, opts: RunOptions, real_time_factor: float, kb: KnowledgeBase) -> Session:
        with self.lock:
            if len(self.sessions) >= self.max_sessions:
                raise SessionLimit(self._retry_after())
            case = self._case(opts, kb, None, None)
            slot = self.pool.add(case, active=False)
            if self.pool.capacity > len(self._steps):
                self._steps = np.zeros(self.pool.capacity, dtype=np.int64)
            sid = self.new_id()
            s = Session(sid, slot, opts, real_time_factor, kb, case, RunLog(self.log_rows),
                        last_seen=self.clock())  # fmt: skip
            self.sessions[sid] = s
            return s

    def _retry_after(self) -> int:
        now = self.clock()
        waits = [s.last_seen + self.idle_s - now for s in self.sessions.values() if not
                 self._watched(s)]  # fmt: skip
        return max(1, math.ceil(min(waits))) if waits else max(1, math.ceil(self.idle_s))

    def delete(self, session_id: str) -> None:
        with self.lock:
            s = self._session(session_id)
            self._remove(s)
        self._stop_views()

    def _remove(self, s: Session) -> None:
        self.pool.remove(s.slot)
        del self.sessions[s.id]
        self._outbox.append((s.id, None))
        if s.view is not None:
            self._views_to_stop.append(s.view)

    def _stop_views(self) -> None:
        """Stop the views of removed sessions, outside the lock (a viser server takes a
        moment to stop)."""
        if not self._views_to_stop:
            return
        with self.lock:
            views, self._views_to_stop = self._views_to_stop, []
        for view in views:
            try:
                view.stop()
            except Exception:
                log.exception("stopping the 3D view of session %s", view.session_id)

    def _event(self, s: Session, kind: str, **details: Any) -> None:
        t = s.last_row[L.R_T] if s.last_row is not None else self.pool.time_s(s.slot)
        ev = {"type": "event", "session": s.id, "t": float(t), "kind": kind, **details}
        self._outbox.append((s.id, frame_text(_finite(ev))))

    def start(self, session_id: str) -> Session:
        with self.lock:
            s = self._session(session_id)
            if s.state == "error":
                raise BadSetting(["state: the session stopped on an error; reset it first"], 409)
            if self.pool.done(s.slot):
                raise BadSetting(["state: the run reached its duration_s; reset it first"], 409)
            if s.state != "running":
                self.pool.resume(s.slot)
                s.state = "running"
                s.dirty = True
                self._event(s, "started")
            return s

    def pause(self, session_id: str) -> Session:
        with self.lock:
            s = self._session(session_id)
            self._pause(s)
            return s

    def _pause(self, s: Session, reason: str | None = None) -> None:
        if s.state == "running":
            self.pool.pause(s.slot)
            s.state = "paused"
            s.dirty = True
            self._event(s, "paused", **({"reason": reason} if reason else {}))

    def reset(self, session_id: str) -> Session:
        """Back to the start pose at t = 0 with the session's scenario (a UAV held by hand is
        let go), controller and metrics cleared, the run log emptied; running stays running."""
        with self.lock:
            s = self._session(session_id)
            if s.held is not None:
                s.held = None
                s.case = self._case(s.options, s.kb, s.uploaded, None)
                self.pool.replace(s.slot, s.case)
            self.pool.reset(s.slot)
            s.log.clear()
            s.last_row = None
            s.owed = 0.0
            if s.state == "error":
                s.state, s.error = "paused", None
            self.pool.active[s.slot] = s.state == "running"
            s.dirty = True
            self._event(s, "reset")
            return s

    def update(
        self,
        session_id: str,
        opts: RunOptions | None = None,
        real_time_factor: float | None = None,
        kb: KnowledgeBase | None = None,
    ) -> Session:
        """New settings (and knowledge base) from the next step on; the robot's state carries
        on (a new start pose applies at the next reset)."""
        with self.lock:
            s = self._session(session_id)
            new_opts = opts or s.options
            new_kb = kb or s.kb
            if opts is not None or kb is not None:
                case = self._case(new_opts, new_kb, s.uploaded, s.held)
                self.pool.replace(s.slot, case)
                s.case = case
            changed = opts is not None and opts != s.options
            s.options = new_opts
            if real_time_factor is not None and real_time_factor != s.real_time_factor:
                s.real_time_factor = real_time_factor
                changed = True
            if changed:
                self._event(s, "settings", settings=self.settings_of(s))
                self._view_settings(s)
            if kb is not None:
                s.kb = kb
                self._event(s, "kb", kb=kb.provenance())
                self._view_rules(s)
            s.dirty = True
            return s

    def set_scenario_csv(self, session_id: str, target: TargetSpec) -> Session:
        """An uploaded trajectory becomes the session's scenario (named as the file)."""
        with self.lock:
            s = self._session(session_id)
            opts = s.options.model_copy(update={"scenario": target.name})
            case = self._case(opts, s.kb, target, None)
            self.pool.replace(s.slot, case)
            s.case, s.options, s.uploaded, s.held = case, opts, target, None
            s.dirty = True
            self._event(s, "settings", settings=self.settings_of(s))
            self._view_settings(s)
            return s

    def hold_uav(self, session_id: str, x_m: float, y_m: float) -> Session:
        """The UAV held by hand at (x, y) [m] from the next step on (call again to move it)."""
        with self.lock:
            s = self._session(session_id)
            self.pool.set_target_position(s.slot, x_m, y_m)
            s.held = (float(x_m), float(y_m))
            case = self.pool.cases[s.slot]
            assert case is not None
            s.case = case
            s.dirty = True
            return s

    def release_uav(self, session_id: str) -> Session:
        """The UAV back on its scenario's trajectory, at the session's own time."""
        with self.lock:
            s = self._session(session_id)
            if s.held is not None:
                s.held = None
                s.case = self._case(s.options, s.kb, s.uploaded, None)
                self.pool.replace(s.slot, s.case)
                s.dirty = True
            return s

    # --- the 3D view's commands (from its threads) ---------------------------------------

    def command(self, session_id: str, name: str, args: dict[str, Any]) -> None:
        """Queue a GUI action; it is applied at the start of the next tick."""
        self._commands.append((session_id, name, dict(args)))

    def _apply_command(self, sid: str, name: str, args: dict[str, Any]) -> None:
        if name == "start":
            self.start(sid)
        elif name == "pause":
            self.pause(sid)
        elif name == "reset":
            self.reset(sid)
        elif name == "speed":
            factor = float(args["factor"])
            self.update(sid, real_time_factor=min(MAX_RTF, max(MIN_RTF, factor)))
        elif name == "scenario" and "csv_text" in args:
            source = str(args.get("filename") or "upload.csv")
            self.set_scenario_csv(sid, parse_trajectory_csv(str(args["csv_text"]), source))
        elif name in ("scenario", "controller"):
            s = self._session(sid)
            opts = RunOptions.model_validate({**s.options.model_dump(), name: args["name"]})
            self.update(sid, opts=opts)
        elif name == "drag":
            if args.get("phase") == "end":
                return  # the UAV stays where it was put down, until reset
            self.hold_uav(sid, float(args["x"]), float(args["y"]))
        else:
            raise ValueError(f"unknown command {name!r}")

    def _drain_commands(self) -> None:
        while self._commands:
            sid, name, args = self._commands.popleft()
            try:
                self._apply_command(sid, name, args)
            except UnknownSession:
                pass
            except Exception as exc:
                log.warning("session %s: command %s %r refused: %s", sid, name, args, exc)

    def view_of(self, session_id: str) -> Any:
        """The session's 3D view, made and started on first use (None when views are off);
        raises UnknownSession. The view's server starts outside the lock: ticks go on."""
        with self.lock:
            s = self._session(session_id)
            if s.view is not None or self.make_view is None:
                return s.view

        def on_command(name: str, args: dict[str, Any]) -> None:
            self.command(session_id, name, args)

        view = self.make_view(session_id, on_command)
        view.start()
        with self.lock:
            s2 = self.sessions.get(session_id)
            if s2 is None or s2.view is not None:  # gone, or made meanwhile by another call
                view.stop()
                if s2 is None:
                    raise UnknownSession(session_id)
                return s2.view
            s2.view = view
            self._view_rules(s2)
            self._view_settings(s2)
            s2.dirty = True
            return view

    def _view_settings(self, s: Session) -> None:
        show = getattr(s.view, "show_settings", None)
        if show is not None:
            try:
                show(speed=s.real_time_factor, scenario=s.options.scenario,
                     controller=s.options.controller)  # fmt: skip
            except Exception:
                log.exception("the 3D view of session %s failed to show its settings", s.id)

    def _view_rules(self, s: Session) -> None:
        if s.view is not None:
            s.view.set_rules(list(s.kb.distance_thresholds_m), list(s.kb.angle_thresholds_deg))

    # --- what a session reports -----------------------------------------------------------

    def settings_of(self, s: Session) -> dict[str, Any]:
        return {**s.options.model_dump(mode="json"), "real_time_factor": s.real_time_factor,
                "kb_id": s.kb.kb_id, "kb_version": s.kb.version}  # fmt: skip

    def metrics_of(self, s: Session) -> dict[str, Any]:
        """The session's running metrics (Metrics.to_dict(), None for what is not defined
        yet); {} before its first period."""
        return self._metrics([s])[0]

    def _metrics(self, sessions: list[Session]) -> list[dict[str, Any]]:
        """Running metrics of many sessions at once (one array computation)."""
        out: list[dict[str, Any]] = [{} for _ in sessions]
        ran = [i for i, s in enumerate(sessions) if self.pool.state[s.slot, L.S_N] >= 1]
        if ran:
            rows = self.pool.state[[sessions[i].slot for i in ran]]
            for i, values in zip(ran, finalize_array(rows, self.dt_s).tolist(), strict=True):
                out[i] = metrics_dict(values)
        return out

    def _uav_z(self, s: Session, t: float) -> float:
        tgt = s.uploaded if (s.uploaded is not None and s.held is None and
                             s.case.target.kind == TGT_TABLE) else None  # fmt: skip
        if tgt is None or tgt.table is None:
            return UAV_ALTITUDE_M
        return float(np.interp(t, tgt.table[:, 0], tgt.table[:, 3]))

    def _rest_row(self, s: Session) -> np.ndarray:
        """A record of where the session stands before its first step (after a reset): the
        pose, the reference point and the rule that matches them; commands 0."""
        row = np.zeros(L.N_REC)
        st = self.pool.state[s.slot]
        t = self.pool.time_s(s.slot)
        tgt = s.case.target
        tx, ty = (tgt.params[0], tgt.params[1]) if tgt.kind == TGT_HOLD else tgt.position(t)
        tx += s.case.formation_offset_m[0]
        ty += s.case.formation_offset_m[1]
        x, y, yaw = float(st[L.S_X]), float(st[L.S_Y]), float(st[L.S_YAW])
        e_l = math.hypot(tx - x, ty - y)
        e_a = wrap_angle(math.atan2(ty - y, tx - x) - yaw) if e_l > 0 else 0.0
        sm = s.case.controller.smoothing
        bands = (sm.distance_band_m, math.radians(sm.angle_band_deg)) if sm.mode == "error" else (
            0.0, 0.0)  # fmt: skip
        inf = infer(s.case.controller.table, e_l, e_a, *bands)
        row[[L.R_T, L.R_X, L.R_Y, L.R_YAW, L.R_TX, L.R_TY, L.R_EL, L.R_EA, L.R_RULE]] = (
            t, x, y, yaw, tx, ty, e_l, e_a, inf.rule)  # fmt: skip
        if s.case.controller.kind == L.CTRL_PID:
            row[L.R_GAIN0 : L.R_GAIN0 + 6] = s.case.controller.gains
            row[L.R_SHARE] = 1.0
        else:
            row[L.R_GAIN0 : L.R_GAIN0 + 6] = list(inf.gains.values())
            row[L.R_SHARE] = inf.share
            row[L.R_CUBIC0 : L.R_CUBIC0 + 8] = (*inf.distance_cubic, *inf.angle_cubic)
        return row

    def _frame(self, s: Session, metrics: dict[str, Any] | None = None) -> dict[str, Any]:
        row = s.last_row if s.last_row is not None else self._rest_row(s)
        t = float(row[L.R_T])
        self.frames_built += 1
        if metrics is None:
            metrics = self.metrics_of(s)
        return build_frame(s.id, row, self._uav_z(s, t), s.case.formation_offset_m,
                           s.rule_names, metrics, s.state)  # fmt: skip

    def frame(self, session_id: str) -> dict[str, Any]:
        with self.lock:
            return self._frame(self._session(session_id))

    def _watched(self, s: Session) -> bool:
        if s.watchers > 0:
            return True
        return bool(s.view is not None and getattr(s.view, "has_clients", False))

    # --- the tick -----------------------------------------------------------------------

    def tick(self, k: int = 0) -> None:
        """One control period of wall time: every running session advances by its real-time
        factor's share (one kernel call for all), then frames and events go out."""
        with self.lock:
            self._drain_commands()
            now = self.clock()
            if now >= self._next_expiry:
                self._expire(now)
                self._next_expiry = now + EXPIRE_CHECK_S
            steps = self._steps
            steps[:] = 0
            running = [s for s in self.sessions.values() if s.state == "running"]
            for s in running:
                s.owed += s.real_time_factor
                n = math.floor(s.owed + 1e-9)
                s.owed -= n
                steps[s.slot] = n
            rec = None
            if running:
                todo = self.pool.todo(steps)
                rec = self.pool.advance(steps, record=True)
                assert rec is not None
                # One check for all: a pose that is not finite stops its session.
                pose = rec[:, :, L.R_X : L.R_YAW + 1]
                valid = np.arange(rec.shape[1]) < todo[:, None]
                diverged = ~np.all(np.isfinite(pose).all(axis=2) | ~valid, axis=1)
                for s in running:
                    n = int(todo[s.slot])
                    if n > 0:
                        try:
                            if diverged[s.slot]:
                                raise FloatingPointError(
                                    "the simulation diverged (a pose is not finite)"
                                )
                            self._take(s, rec[s.slot, :n])
                        except Exception as exc:
                            self._fail(s, exc)
                    if s.state == "running" and self.pool.done(s.slot):
                        self._pause(s, reason="duration reached")
            to_views: list[tuple[Any, dict[str, Any]]] = []
            self._frame_owed += self.telemetry_hz * self.dt_s
            if self._frame_owed >= 1.0:
                self._frame_owed = min(self._frame_owed - 1.0, 1.0)
                self._frames(to_views)
            out, self._outbox = self._outbox, []
        if out and self.publish is not None:
            self.publish(out)
        self._stop_views()
        # Outside the lock: a 3D view drawing its scene does not hold up REST or the next tick.
        for view, frame in to_views:
            try:
                view.update(frame)
            except Exception:
                log.exception("the 3D view of session %s failed to update", frame["session"])

    def _frames(self, to_views: list[tuple[Any, dict[str, Any]]]) -> None:
        """This tick's frames, for the sessions someone watches that moved or changed."""
        due = []
        for s in self.sessions.values():
            view = s.view
            # A browser that just opened the view gets a frame even from a paused session.
            fresh = view is not None and getattr(view, "wants_frame", False)
            if not (s.dirty or fresh or (s.state == "running" and s.last_row is not None)):
                continue
            to_view = view is not None and getattr(view, "has_clients", False)
            if s.watchers > 0 or to_view:
                due.append((s, view if to_view else None))
        if not due:
            return
        for (s, view), metrics in zip(due, self._metrics([s for s, _ in due]), strict=True):
            s.dirty = False
            frame = self._frame(s, metrics)
            if s.watchers > 0:
                self._outbox.append((s.id, frame_text(frame)))
            if view is not None:
                to_views.append((view, frame))

    def _take(self, s: Session, rows: np.ndarray) -> None:
        """A session's new records (checked finite by the tick): logged, and its rule
        switches announced."""
        tgt = s.case.target
        if tgt.kind == TGT_TABLE and tgt.table is not None:
            z: float | np.ndarray = np.interp(rows[:, L.R_T], tgt.table[:, 0], tgt.table[:, 3])
        else:
            z = UAV_ALTITUDE_M
        names = s.rule_names
        s.log.append(rows, s.log.names_index(names), s.case.formation_offset_m, z)
        prev = s.last_row
        if len(rows) == 1:
            switched = prev is not None and prev[L.R_RULE] != rows[0, L.R_RULE]
        else:
            rule = rows[:, L.R_RULE]
            switched = (prev is not None and prev[L.R_RULE] != rule[0]) or bool(
                np.any(rule[1:] != rule[:-1])
            )
        if switched and s.watchers > 0:
            full = rows if prev is None else np.vstack([prev, rows])
            r = full[:, L.R_RULE]
            for i in np.flatnonzero(r[1:] != r[:-1]) + 1:
                a, b = int(r[i - 1]), int(r[i])
                self._outbox.append((s.id, frame_text({
                        "type": "event", "session": s.id, "t": float(full[i, L.R_T]),
                        "kind": "rule_switch",
                        "from": {"index": a, "name": names[a] if a < len(names) else ""},
                        "to": {"index": b, "name": names[b]},
                        "jump": {"linear": abs(float(full[i, L.R_UL] - full[i - 1, L.R_UL])),
                                 "angular": abs(float(full[i, L.R_UA] - full[i - 1, L.R_UA]))},
                    })))  # fmt: skip
        s.last_row = rows[-1].copy()

    def _fail(self, s: Session, exc: BaseException) -> None:
        """A session whose step failed stops with an error; the others run on."""
        self.session_errors += 1
        log.warning("session %s stopped: %s", s.id, exc)
        self.pool.pause(s.slot)
        s.state = "error"
        s.error = str(exc) or type(exc).__name__
        s.dirty = True
        self._event(s, "error", message=s.error)

    def _expire(self, now: float) -> None:
        for s in list(self.sessions.values()):
            if self._watched(s):
                s.last_seen = now
            elif now - s.last_seen > self.idle_s:
                log.info("session %s expired after %g s idle", s.id, self.idle_s)
                self._remove(s)

    def close_all(self) -> None:
        with self.lock:
            for s in list(self.sessions.values()):
                self._remove(s)
            out, self._outbox = self._outbox, []
        self._stop_views()
        if out and self.publish is not None:
            self.publish(out)
