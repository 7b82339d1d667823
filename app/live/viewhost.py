"""The sessions' 3D views in a process of their own, so that drawing them cannot take the
interpreter lock that the tick, the publisher and the event loop need.

Drawing a view is Python (viser's scene and camera updates, its message windows); in the
server's process, 20 views took 65-78 % of its interpreter under py-spy, and the tick waited
for it. `ViewHost` starts one child process (spawned, at a lower CPU priority: the tick comes
first on a busy machine) that holds every session's `SceneView`, each a viser server on a
loopback port that the app's proxy (`app.live.viewer`) connects to as before.

The server's side of a view is a `RemoteView`, which is its own feeder (the interface of
`app.live.views.ViewFeeder`): `offer(frame)` puts the frame in the session's slot (a newer
one replaces it: a view that falls behind skips frames); twice a period (the telemetry
rate's), one sender thread sends every slot's frame, cut to what a view draws, in one
message for all views; the settings and the rule regions travel the same way. In the host,
each view is fed by a `ViewFeeder` of its own (newest frame wins, the views' drawings held
to `HOST_SHARE` of the host's interpreter).
The host tells the server what it needs to know: a browser connected (`has_clients`,
`wants_frame`), a panel command (a drag of the UAV), the answer to a query (the browsers'
cameras, the regions drawn: for tests and tools). The host ends with the server (its pipe
closed, or its parent gone).
"""

from __future__ import annotations

import contextlib
import itertools
import logging
import multiprocessing
import os
import threading
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from types import SimpleNamespace
from typing import Any, cast

from app.live.gcwatch import freeze_startup_heap
from app.live.priority import name_this_thread
from app.memory import return_large_blocks

log = logging.getLogger("expertpid.live")

__all__ = ["HOST_NICE", "HOST_SHARE", "RemoteView", "ViewHost", "view_frame"]

HOST_NICE = 5
"""How much lower the host's CPU priority is than the server's."""
HOST_SHARE = 1.0
"""The share of the host's interpreter that all views' drawings together may take (the
host is a process of its own: a whole interpreter, at a lower priority)."""
START_WAIT_S = 30.0
"""How long a view's start waits for the host's answer."""
QUERY_WAIT_S = 10.0
STATE_PERIOD_S = 0.05
"""How often the host looks for browsers that came or left."""
FRAME_KEYS = ("t", "ugv", "uav", "reference", "rule", "e_l", "e_a", "state")
"""What a view draws of a telemetry frame (app.live.view.SceneView)."""


def view_frame(frame: dict[str, Any]) -> dict[str, Any]:
    """The part of a telemetry frame that a 3D view draws (what crosses the pipe)."""
    return {k: frame[k] for k in FRAME_KEYS if k in frame}


# --- the server's side -----------------------------------------------------------------------


class RemoteView:
    """A session's view held by the host; also its own feeder (offer*, counts). Every method
    is O(1) for its caller apart from start() and the queries, which wait for the host."""

    def __init__(
        self, host: ViewHost, session_id: str, on_command: Callable[[str, dict], None]
    ) -> None:
        self.host = host
        self.session_id = session_id
        self._on_command = on_command  # called from the host's receiving thread
        self._port: int | None = None
        self._started = threading.Event()
        self._error: str | None = None
        self.running = False
        self.has_clients = False
        self.wants_frame = False
        self.offered = 0
        self.drawn = 0  # sent to the host
        self.dropped = 0  # replaced by a newer frame before they were sent
        self.cost_s = 0.0

    @property
    def view(self) -> RemoteView:
        return self

    @property
    def port(self) -> int:
        if self._port is None or not self.running:
            raise RuntimeError(f"the view of session {self.session_id!r} is not running")
        return self._port

    def start(self) -> int:
        """Start the view in the host (blocks: call from a worker thread)."""
        if self.running and self._port is not None:
            return self._port
        self.host.register(self)
        self.host.control(("start", self.session_id))
        if not self._started.wait(START_WAIT_S):
            self.host.control(("stop", self.session_id))
            self.host.unregister(self)
            raise TimeoutError("the session's 3D view did not start in time")
        if self._error is not None or self._port is None:
            self.host.unregister(self)
            raise RuntimeError(f"the 3D view did not start: {self._error}")
        return self._port

    def stop(self) -> None:
        self.running = False
        self.host.control(("stop", self.session_id))
        self.host.unregister(self)

    def offer(self, frame: dict[str, Any]) -> None:
        self.offered += 1
        self.wants_frame = False
        self.host.slot(self, "frame", frame)

    def offer_settings(self, settings: Any) -> None:
        o = settings.options
        self.host.slot(
            self, "settings", (settings.real_time_factor, str(o.scenario), str(o.controller))
        )

    def offer_rules(self, kb: Any) -> None:
        self.host.slot(
            self,
            "rules",
            ([float(v) for v in kb.distance_thresholds_m],
             [float(v) for v in kb.angle_thresholds_deg]),
        )  # fmt: skip

    # --- what the host says ---------------------------------------------------------------

    def _answer_start(self, port: int | None, error: str | None) -> None:
        self._port, self._error = port, error
        self.running = port is not None
        self._started.set()

    # --- queries (for tests and tools) ----------------------------------------------------

    def camera_states(self) -> list[dict[str, Any]]:
        return list(self.host.query(self.session_id, "camera_states") or [])

    @property
    def regions(self) -> list[Any]:
        return list(self.host.query(self.session_id, "regions") or [])

    @property
    def lit_rule(self) -> int | None:
        value = self.host.query(self.session_id, "lit_rule")
        return None if value is None else int(value)

    @property
    def uploads_buffered(self) -> int:
        return int(self.host.query(self.session_id, "uploads_buffered") or 0)

    @property
    def follow(self) -> bool:
        return bool(self.host.query(self.session_id, "follow"))


class ViewHost:
    """The host process and the server's two threads that talk to it (a sender of the
    views' slots and controls, a receiver of the host's answers). make_view(session_id,
    on_command) is the SessionManager's factory of views; the process starts with the
    first view."""

    def __init__(self, factory: Any, period_s: float) -> None:
        """factory(session_id, on_command) makes a view in the host (picklable: a class
        or a module-level function, e.g. app.live.view.SceneView)."""
        self.factory = factory
        self.period_s = period_s
        self._lock = threading.Lock()
        self._views: dict[str, RemoteView] = {}
        self._slots: dict[tuple[str, str], Any] = {}  # (session, kind) -> newest
        self._controls: list[tuple[Any, ...]] = []
        self._wake = threading.Event()
        self._answers: dict[int, tuple[threading.Event, list[Any]]] = {}
        self._ids = itertools.count()
        self._proc: Any = None
        self._conn: Any = None
        self._closed = False
        self.messages_sent = 0
        self.frames_sent = 0

    @property
    def pid(self) -> int | None:
        return self._proc.pid if self._proc is not None else None

    def make_view(self, session_id: str, on_command: Callable[[str, dict], None]) -> RemoteView:
        return RemoteView(self, session_id, on_command)

    # --- the process ------------------------------------------------------------------------

    def _ensure(self) -> None:
        with self._lock:
            if self._closed:
                raise RuntimeError("the 3D views' host is closed")
            if self._proc is not None and self._proc.is_alive():
                return
            ctx = multiprocessing.get_context("spawn")
            ours, theirs = ctx.Pipe(duplex=True)
            proc = ctx.Process(
                target=host_main,
                args=(theirs, os.getpid(), self.factory, self.period_s),
                name="expertpid-views",
                daemon=True,
            )
            proc.start()
            theirs.close()
            self._proc, self._conn = proc, ours
            threading.Thread(
                target=self._send_loop, args=(ours,), name="expertpid-views-send", daemon=True
            ).start()
            threading.Thread(
                target=self._receive_loop, args=(ours,), name="expertpid-views-recv", daemon=True
            ).start()

    def close(self) -> None:
        with self._lock:
            self._closed = True
            proc, conn = self._proc, self._conn
            self._proc = self._conn = None
        self._wake.set()
        if conn is not None:
            with contextlib.suppress(OSError):
                conn.close()
        if proc is not None:
            proc.join(5)
            if proc.is_alive():
                proc.kill()
                proc.join(5)

    # --- from the server's threads (O(1)) ---------------------------------------------------

    def register(self, view: RemoteView) -> None:
        self._ensure()
        with self._lock:
            self._views[view.session_id] = view

    def unregister(self, view: RemoteView) -> None:
        with self._lock:
            if self._views.get(view.session_id) is view:
                del self._views[view.session_id]
            for kind in ("frame", "settings", "rules"):
                self._slots.pop((view.session_id, kind), None)

    def control(self, message: tuple[Any, ...]) -> None:
        with self._lock:
            self._controls.append(message)
        self._wake.set()

    def slot(self, view: RemoteView, kind: str, value: Any) -> None:
        with self._lock:
            if self._views.get(view.session_id) is not view:
                return
            key = (view.session_id, kind)
            if kind == "frame" and key in self._slots:
                view.dropped += 1
            self._slots[key] = value
        # No wake-up: the sender takes the slots once a period, all views' frames in one
        # message (a thread woken per frame costs the server a context switch each).

    def query(self, session_id: str, name: str) -> Any:
        """getattr(view, name) in the host (called when callable); None when no such view."""
        qid = next(self._ids)
        done, box = threading.Event(), [None]
        self._answers[qid] = (done, box)
        try:
            self.control(("query", qid, session_id, name))
            if not done.wait(QUERY_WAIT_S):
                raise TimeoutError(f"the 3D views' host did not answer {name!r}")
            return box[0]
        finally:
            self._answers.pop(qid, None)

    # --- the threads --------------------------------------------------------------------------

    def _send_loop(self, conn: Any) -> None:
        while not self._closed:
            # Twice a period: the publisher offers frames in whole ticks (at 30 Hz and 20 ms:
            # 40, 20, 40, ... ms apart), so no two offers to one view fall in one round and
            # none is replaced before it is sent. A control (start, stop, query) wakes it.
            self._wake.wait(self.period_s / 2)
            self._wake.clear()
            with self._lock:
                controls, self._controls = self._controls, []
                slots, self._slots = self._slots, {}
                views = dict(self._views)
            batch: list[tuple[Any, ...]] = []
            for (sid, kind), value in slots.items():
                if kind != "frame":
                    batch.append((kind, sid, value))
            batch.extend(controls)  # after the settings: a start's view gets them first
            for (sid, kind), value in slots.items():
                if kind == "frame":
                    batch.append(("frame", sid, view_frame(value)))
                    if (v := views.get(sid)) is not None:
                        v.drawn += 1
                    self.frames_sent += 1
            if not batch:
                continue
            try:
                conn.send(batch)  # blocks while the host is behind: the slots fill meanwhile
            except (OSError, ValueError):
                return
            self.messages_sent += 1

    def _receive_loop(self, conn: Any) -> None:
        while True:
            try:
                batch = conn.recv()
            except (EOFError, OSError, TypeError):  # TypeError: closed while it waited
                break
            for message in batch:
                try:
                    self._received(message)
                except Exception:
                    log.exception("the 3D views' host sent %r", message[:2])
        with self._lock:
            views = list(self._views.values())
        for v in views:
            v.running = False
            v.has_clients = False
            v._answer_start(None, "the 3D views' host ended")
        if not self._closed:
            log.error("the 3D views' host process ended; views start anew in a new one")

    def _received(self, message: tuple[Any, ...]) -> None:
        kind = message[0]
        if kind == "answer":
            _, qid, value = message
            entry = self._answers.get(qid)
            if entry is not None:
                entry[1][0] = value
                entry[0].set()
            return
        view = self._views.get(message[1])
        if view is None:
            return
        if kind == "started":
            view._answer_start(message[2], message[3])
        elif kind == "state":
            view.has_clients = bool(message[2])
            if message[3]:
                view.wants_frame = True
        elif kind == "command":
            view._on_command(message[2], message[3])


# --- the host process ------------------------------------------------------------------------


def host_main(conn: Any, parent_pid: int, factory: Any, period_s: float) -> None:
    """The host process: views started, fed and stopped as the server says."""
    from app.live.views import DrawBudget, ViewFeeder

    with contextlib.suppress(OSError):
        os.nice(HOST_NICE)
    name_this_thread("expertpid-views")  # the process's name too (ps, top)
    return_large_blocks()
    freeze_startup_heap()  # viser and numpy's objects are not walked by every full collection
    logging.basicConfig(level=logging.WARNING)
    send_lock = threading.Lock()
    feeders: dict[str, ViewFeeder] = {}
    cancelled: set[str] = set()
    budget = DrawBudget(HOST_SHARE)
    starter = ThreadPoolExecutor(2, thread_name_prefix="expertpid-view-start")
    stopper = ThreadPoolExecutor(2, thread_name_prefix="expertpid-view-stop")
    pending: dict[str, list[tuple[str, Any]]] = {}  # settings and rules before the start
    lock = threading.Lock()

    def send(batch: list[tuple[Any, ...]]) -> None:
        with send_lock:
            try:
                conn.send(batch)
            except (OSError, ValueError):
                os._exit(0)

    def start(sid: str) -> None:
        try:
            view = factory(sid, lambda name, args: send([("command", sid, name, dict(args))]))
            port = view.start()
            feeder = ViewFeeder(view, period_s, budget)
            feeder.start()
        except Exception as exc:
            send([("started", sid, None, f"{type(exc).__name__}: {exc}"[:200])])
            return
        with lock:
            if sid in cancelled:
                cancelled.discard(sid)
                stopper.submit(feeder.stop)
                return
            feeders[sid] = feeder
            early = pending.pop(sid, [])
        for kind, value in early:
            offer(feeder, kind, value)
        send([("started", sid, port, None)])

    def offer(feeder: ViewFeeder, kind: str, value: Any) -> None:
        if kind == "frame":
            feeder.offer(value)
        elif kind == "rules":
            d, a = value
            feeder.offer_rules(
                cast(Any, SimpleNamespace(distance_thresholds_m=d, angle_thresholds_deg=a))
            )
        elif kind == "settings":
            speed, scenario, controller = value
            feeder.offer_settings(cast(Any, SimpleNamespace(
                real_time_factor=speed,
                options=SimpleNamespace(scenario=scenario, controller=controller),
            )))  # fmt: skip

    def answer(qid: int, sid: str, name: str) -> None:
        feeder = feeders.get(sid)
        value = None
        if feeder is not None:
            try:
                value = getattr(feeder.view, name)
                value = value() if callable(value) else value
            except Exception:
                value = None
        send([("answer", qid, value)])

    def watch() -> None:
        # Browsers that came or left; the server gone.
        known: dict[str, tuple[bool, bool]] = {}
        while True:
            if os.getppid() != parent_pid:
                os._exit(0)
            out: list[tuple[Any, ...]] = []
            with lock:
                items = list(feeders.items())
            for sid, feeder in items:
                state = (feeder.has_clients, feeder.wants_frame)
                if known.get(sid) != state:
                    known[sid] = state
                    out.append(("state", sid, *state))
            for sid in set(known) - {s for s, _ in items}:
                del known[sid]
            if out:
                send(out)
            time.sleep(STATE_PERIOD_S)

    threading.Thread(target=watch, name="expertpid-views-watch", daemon=True).start()
    while True:
        try:
            batch = conn.recv()
        except (EOFError, OSError):
            break
        for message in batch:
            kind, sid = message[0], message[1]
            if kind == "start":
                with lock:
                    cancelled.discard(sid)
                starter.submit(start, sid)
            elif kind == "stop":
                with lock:
                    feeder = feeders.pop(sid, None)
                    pending.pop(sid, None)
                    if feeder is None:
                        cancelled.add(sid)
                if feeder is not None:
                    stopper.submit(feeder.stop)
            elif kind == "query":
                _, qid, qsid, name = message
                starter.submit(answer, qid, qsid, name)
            else:
                value = message[2]
                with lock:
                    feeder = feeders.get(sid)
                    if feeder is None:
                        if kind != "frame":
                            pending.setdefault(sid, []).append((kind, value))
                        continue
                offer(feeder, kind, value)
    with lock:
        every = list(feeders.values())
    for feeder in every:
        with contextlib.suppress(Exception):
            feeder.stop()
    os._exit(0)
