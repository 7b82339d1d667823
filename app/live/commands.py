"""The commands the tick applies between two steps, and the bounded queue they wait in.

A command is small and already prepared: whatever it needs that costs work (a case built
from settings, a compiled table, a parsed trajectory) was made before it was queued, in a
worker thread. Applying one is O(1) for the tick: swap a case into a slot, set a held
position, start, pause, reset, change the speed. Each command may carry a
`concurrent.futures.Future` that the tick resolves once the snapshot showing its effect is
published (an exception when it could not be applied, e.g. start in the error state).
"""

from __future__ import annotations

import threading
from collections import deque
from concurrent.futures import Future
from dataclasses import dataclass, field
from typing import Any

from sim.engine import Case

QUEUE_CAPACITY = 1024
"""Commands waiting at once; a command beyond is refused (QueueFull, 503)."""
PER_TICK = 256
"""Commands applied in one tick at most; the rest wait for the next one."""


class QueueFull(Exception):
    """The command queue is full (503 with Retry-After)."""


@dataclass(frozen=True, eq=False)
class Command:
    session_id: str
    future: Future[Any] | None = field(default=None, kw_only=True)


@dataclass(frozen=True, eq=False)
class Add(Command):
    """A new session in a free slot, paused at t = 0."""

    case: Case
    real_time_factor: float


@dataclass(frozen=True, eq=False)
class Remove(Command):
    pass


@dataclass(frozen=True, eq=False)
class Swap(Command):
    """Another case in the session's slot from the next step on; the robot's state carries
    on. `events` are announced when it is in (the settings or knowledge base it brings)."""

    case: Case
    events: tuple[tuple[str, dict[str, Any]], ...] = ()
    real_time_factor: float | None = None  # a new one with it, or None


@dataclass(frozen=True, eq=False)
class Speed(Command):
    real_time_factor: float
    event: dict[str, Any] | None = None  # the "settings" event's details


@dataclass(frozen=True, eq=False)
class Hold(Command):
    """The UAV held at (x, y) [m] from the next step on."""

    x_m: float
    y_m: float


@dataclass(frozen=True, eq=False)
class Start(Command):
    pass


@dataclass(frozen=True, eq=False)
class Pause(Command):
    pass


@dataclass(frozen=True, eq=False)
class Reset(Command):
    """Back to t = 0 at the start pose; `case` replaces the slot's case first (a UAV held
    by hand let go), None keeps it."""

    case: Case | None = None


class CommandQueue:
    """A bounded FIFO between the threads that prepare commands and the tick that applies
    them. The lock is held only to append or pop (O(1)); never while work is done."""

    def __init__(self, capacity: int = QUEUE_CAPACITY) -> None:
        self.capacity = capacity
        self._items: deque[Command] = deque()
        self._lock = threading.Lock()
        self.refused = 0

    def put(self, command: Command) -> None:
        with self._lock:
            if len(self._items) >= self.capacity:
                self.refused += 1
                raise QueueFull(f"{self.capacity} commands are waiting for the live loop")
            self._items.append(command)

    def take(self, most: int = PER_TICK) -> list[Command]:
        with self._lock:
            n = min(most, len(self._items))
            return [self._items.popleft() for _ in range(n)]

    def __len__(self) -> int:
        return len(self._items)


@dataclass(frozen=True, eq=False)
class Call(Command):
    """A function of the world run by the tick between two steps (for tests and tools; it
    must be O(1): the tick waits for it)."""

    fn: Any
