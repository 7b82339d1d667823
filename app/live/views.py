"""The sessions' 3D views, started, fed and stopped off the tick and off the event loop.

Each view (`app.live.view.SceneView`, a viser server of its own) is fed by a `ViewFeeder`:
a thread of its own that draws the newest frame the publisher offered (drawings start at
least 0.9 period apart, further when all views together would take more than their share
of the interpreter, `VIEWS_SHARE`). A frame offered while the previous one is not drawn yet replaces
it (a view that falls behind drops frames, it never queues them), so a slow view, or one
whose drawing blocks, delays only its own thread. `Views` starts a session's view when it is
first asked for (in the caller's worker thread, a few at a time: starting a viser server
takes a moment) and stops it when the session ends, on a thread of its own.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from typing import Any

from app.live.cases import KnowledgeBase, LiveSettings
from app.live.registry import SessionRecord
from app.live.world import UnknownSession

log = logging.getLogger("expertpid.live")

STARTS_AT_ONCE = 2
"""Viser servers starting at the same time at most."""
START_WAIT_S = 30.0
"""How long a request waits for its view to start (or for a start slot) before giving up."""
STOP_WAIT_S = 2.0
"""How long stopping a view waits for its feeder's thread."""


VIEWS_SHARE = 0.25
"""The interpreter time all 3D views together may take: a quarter of one core. Drawing a
frame is Python (viser's scene and camera updates, about a millisecond) that holds the
interpreter's lock the tick needs; when the views' drawings would take more, each view is
decimated to its share (20 views at 1 ms a frame: about 12 frames a second each)."""


class DrawBudget:
    """The views' shared budget: each feeder's drawing cost (CPU seconds of its thread per
    frame, smoothed) and how many views draw; a view's interval between drawings is at least
    cost x views / share. O(1), any thread."""

    def __init__(self, share: float = VIEWS_SHARE) -> None:
        self.share = share
        self.views = 0
        self._lock = threading.Lock()

    def count(self, change: int) -> None:
        with self._lock:
            self.views += change

    def interval_s(self, cost_s: float) -> float:
        return cost_s * max(1, self.views) / self.share


class ViewFeeder:
    """Feeds one SceneView from its own thread: the newest frame, the settings and the rule
    regions as they change. offer* may be called from any thread; each is O(1)."""

    def __init__(self, view: Any, period_s: float, budget: DrawBudget | None = None) -> None:
        self.view = view
        self.period_s = period_s
        self.budget = budget or DrawBudget()
        self.cost_s = 0.0  # CPU seconds of a drawing, smoothed
        self._lock = threading.Lock()  # around the three slots below: pointer swaps only
        self._frame: dict[str, Any] | None = None
        self._settings: LiveSettings | None = None
        self._rules: KnowledgeBase | None = None
        self._wake = threading.Event()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.offered = 0
        self.drawn = 0
        self.dropped = 0  # frames replaced by a newer one before they were drawn

    @property
    def session_id(self) -> str:
        return str(self.view.session_id)

    @property
    def has_clients(self) -> bool:
        try:
            return bool(self.view.has_clients)
        except Exception:
            return False

    @property
    def wants_frame(self) -> bool:
        """A browser connected since the last frame drawn (app.live.view.SceneView)."""
        try:
            return bool(getattr(self.view, "wants_frame", False))
        except Exception:
            return False

    @property
    def port(self) -> int:
        return int(self.view.port)

    def offer(self, frame: dict[str, Any]) -> None:
        with self._lock:
            if self._frame is not None:
                self.dropped += 1
            self._frame = frame
            self.offered += 1
        self._wake.set()

    def offer_settings(self, settings: LiveSettings) -> None:
        with self._lock:
            self._settings = settings
        self._wake.set()

    def offer_rules(self, kb: KnowledgeBase) -> None:
        with self._lock:
            self._rules = kb
        self._wake.set()

    def start(self) -> None:
        self.budget.count(+1)
        self._thread = threading.Thread(
            target=self._run, name=f"expertpid-view-{self.session_id}", daemon=True
        )
        self._thread.start()

    def stop(self) -> None:
        """Stop feeding and stop the view's server (waits a moment for a drawing in flight;
        a view stuck in one is left to its daemon thread)."""
        if not self._stop.is_set() and self._thread is not None:
            self.budget.count(-1)
        self._stop.set()
        self._wake.set()
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(STOP_WAIT_S)
            if self._thread.is_alive():
                log.warning("the 3D view of session %s did not stop drawing", self.session_id)
                return
        try:
            self.view.stop()
        except Exception:
            log.exception("stopping the 3D view of session %s", self.session_id)

    def _run(self) -> None:
        # Drawings start at least 0.9 period apart. The publisher offers frames at the view's
        # rate in whole ticks (at 30 Hz and 20 ms: 40, 20, 40, ... ms apart); drawn 30, 40,
        # 30, ... ms apart, each is drawn (a burst of offers is decimated), and viser, which
        # keeps only the newest pose of a node that its sending has not taken yet, loses one
        # only when its thread is some 13 ms late, not 3 ms as at 20 ms apart. Further apart
        # when the views' drawings would take more than their share (DrawBudget).
        next_at = 0.0
        while not self._stop.is_set():
            self._wake.wait(1.0)
            if self._stop.is_set():
                return
            wait = next_at - time.monotonic()
            if wait > 0:
                self._stop.wait(wait)  # frames offered meanwhile replace each other
            self._wake.clear()
            began, cpu = time.monotonic(), time.thread_time()
            with self._lock:
                frame, self._frame = self._frame, None
                settings, self._settings = self._settings, None
                rules, self._rules = self._rules, None
            if frame is None and settings is None and rules is None:
                continue
            try:
                if rules is not None:
                    self.view.set_rules(
                        list(rules.distance_thresholds_m), list(rules.angle_thresholds_deg)
                    )
                if settings is not None:
                    show = getattr(self.view, "show_settings", None)
                    if show is not None:
                        show(speed=settings.real_time_factor, scenario=settings.options.scenario,
                             controller=settings.options.controller)  # fmt: skip
                if frame is not None:
                    self.view.update(frame)
                    self.drawn += 1
            except Exception:
                log.exception("the 3D view of session %s failed to update", self.session_id)
            if frame is not None:
                self.cost_s += 0.2 * (time.thread_time() - cpu - self.cost_s)
            next_at = began + max(0.9 * self.period_s, self.budget.interval_s(self.cost_s))


class Views:
    """make_view(session_id, on_command) builds a SceneView; on_command(session_id, name,
    args) is where its panel's commands go."""

    def __init__(
        self,
        make_view: Callable[[str, Callable[[str, dict[str, Any]], None]], Any],
        on_command: Callable[[str, str, dict[str, Any]], None],
        *,
        period_s: float,
    ) -> None:
        self.make_view = make_view
        self.on_command = on_command
        self.period_s = period_s
        self._starts = threading.BoundedSemaphore(STARTS_AT_ONCE)
        self.budget = DrawBudget()
        self.started = 0

    def ensure(self, rec: SessionRecord) -> ViewFeeder:
        """The session's view, started now if it has none (blocks: call from a worker
        thread). Raises UnknownSession, TimeoutError."""
        if rec.view is not None:
            return rec.view
        if not rec.view_lock.acquire(timeout=START_WAIT_S):
            raise TimeoutError("the session's 3D view is still starting")
        try:
            if rec.view is not None:
                return rec.view
            if rec.gone:
                raise UnknownSession(rec.id)
            if not self._starts.acquire(timeout=START_WAIT_S):
                raise TimeoutError("other 3D views are starting; try again")
            try:
                sid = rec.id
                view = self.make_view(sid, lambda name, args: self.on_command(sid, name, args))
                view.start()
                self.started += 1
            finally:
                self._starts.release()
            if hasattr(view, "offer"):  # fed by itself (app.live.viewhost.RemoteView)
                feeder = view
            else:
                feeder = ViewFeeder(view, self.period_s, self.budget)
                feeder.start()
            feeder.offer_rules(rec.settings.kb)
            feeder.offer_settings(rec.settings)
            rec.view = feeder
            if rec.gone:  # removed while it started
                self.stop(rec)
                raise UnknownSession(rec.id)
            return feeder
        finally:
            rec.view_lock.release()

    def stop(self, rec: SessionRecord) -> None:
        """Stop the session's view, on a thread of its own (O(1) for the caller)."""
        feeder, rec.view = rec.view, None
        if feeder is not None:
            threading.Thread(
                target=feeder.stop, name=f"expertpid-view-stop-{rec.id}", daemon=True
            ).start()

    @staticmethod
    def settings_changed(rec: SessionRecord, old: LiveSettings, new: LiveSettings) -> None:
        feeder = rec.view
        if feeder is None:
            return
        if new.kb is not old.kb:
            feeder.offer_rules(new.kb)
        if (new.options != old.options or new.real_time_factor != old.real_time_factor or
                new.held != old.held):  # fmt: skip
            feeder.offer_settings(new)
