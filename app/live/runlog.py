"""A session's run log: the records since the last reset, bounded to the last N rows, and its
two file forms: CSV in the CLI's trace columns (`expertpid run --trace`) and MCAP (JSON
channels with JSON schemas, the provenance in the file's metadata) for Foxglove.

The tick appends to a `RunLog`; readers get a `LogView` of it (`RunLog.view()`, O(chunks)):
rows already written are never written again (a chunk is filled once, and a reset starts new
chunks), so a view shares the chunks without a copy and stays valid while the tick runs on.
The files are written in pieces (`csv_pieces`, `mcap_pieces`), to be streamed out.

Only the chunk being filled is in memory. A full chunk goes to the session's log file (`Ring`:
an anonymous temporary file, one per session that has run, its space given back when the
session is gone) in slot `id % slots`. The tick does not write it: it hands the chunk to the
log writer's thread (`WRITER`), and the chunk is read from memory until its bytes are in the
file, so a disk that stalls (writeback throttling, a full disk) costs memory for a while,
never a tick. The slots are the chunks kept plus `SPARE_CHUNKS`, so
a view's chunks stay readable until that many more were written after them (at 50 Hz, 80 s of
simulated time: a download copies its rows within milliseconds of taking its view). A read
of a chunk whose slot was written again meanwhile is refused (`LogMovedOn`), never answered
with other rows. So 60 sessions keep their 5 minutes in 18 MB of memory instead of 290 MB,
and a longer EXPERTPID_LOG_MINUTES costs disk, not memory."""

from __future__ import annotations

import csv
import io
import json
import logging
import math
import os
import queue
import tempfile
import threading
import weakref
from collections.abc import Iterable, Iterator, Sequence
from typing import Any, NamedTuple

import msgspec
import numpy as np
from mcap.writer import Writer

from sim import layout as L
from sim.engine import write_rows

CHUNK_ROWS = 1024
# Columns kept beside each record: which rule names were in force, the formation offset in
# force (UAV = reference - offset) and the UAV's altitude.
X_NAMES = L.N_REC
X_OFF_X = L.N_REC + 1
X_OFF_Y = L.N_REC + 2
X_UAV_Z = L.N_REC + 3
N_LOG = L.N_REC + 4
ROW_BYTES = N_LOG * 8
CHUNK_BYTES = CHUNK_ROWS * ROW_BYTES
SPARE_CHUNKS = 4
"""Slots of a session's log file beyond the chunks it keeps (see the module's text)."""

log = logging.getLogger("expertpid.live")


class LogMovedOn(Exception):
    """The chunk asked for was written over since the view was taken (read a newer view)."""


class Ring:
    """A session's full chunks on disk: chunk `id` in slot `id % slots` of an anonymous file.

    The tick numbers a chunk (`begin`: `writing`, the chunks begun, is raised before its slot
    is written), the log writer writes it (`write`), readers read (`read`) from any thread; a
    read checks `writing` after its bytes are in."""

    def __init__(self, slots: int) -> None:
        self.slots = slots
        self._fd, path = tempfile.mkstemp(prefix="expertpid-log-")
        os.unlink(path)  # anonymous: its space is given back when the descriptor is closed
        weakref.finalize(self, os.close, self._fd)  # when the last view of it is gone
        self.writing = 0  # chunks begun: ids 0 .. writing-1

    def begin(self) -> int:
        """The next chunk's id; from now on a read of its slot's old chunk fails."""
        k = self.writing
        self.writing = k + 1
        return k

    def write(self, k: int, chunk: np.ndarray) -> None:
        """Chunk k's rows into its slot."""
        data, at = np.ascontiguousarray(chunk).data.cast("B"), (k % self.slots) * CHUNK_BYTES
        while data:
            n = os.pwrite(self._fd, data, at)
            data, at = data[n:], at + n

    def read(self, k: int, r0: int, r1: int) -> np.ndarray:
        """Rows r0:r1 of chunk k (a new array), or LogMovedOn."""
        if self.writing - 1 - k >= self.slots:
            raise LogMovedOn(f"chunk {k} of the run log was written over")
        raw = os.pread(
            self._fd, (r1 - r0) * ROW_BYTES, (k % self.slots) * CHUNK_BYTES + r0 * ROW_BYTES
        )
        if self.writing - 1 - k >= self.slots:  # written over while it was read
            raise LogMovedOn(f"chunk {k} of the run log was written over")
        return np.frombuffer(raw, np.float64).reshape(r1 - r0, N_LOG)

    def disk_bytes(self) -> int:
        return os.fstat(self._fd).st_size


class Spilled:
    """A full chunk of its session's log file; `pending` holds its rows until the log writer
    has written them (then None: they are read from the file)."""

    __slots__ = ("id", "pending", "ring")

    def __init__(self, ring: Ring, k: int, rows: np.ndarray) -> None:
        self.ring = ring
        self.id = k
        self.pending: np.ndarray | None = rows


class LogWriter:
    """One thread that writes the full chunks of every session's log to its file, in the
    order they were handed over. A chunk that cannot be written (a full disk) stays in
    memory, readable, and the failure is logged once."""

    def __init__(self) -> None:
        self._queue: queue.Queue[Spilled] = queue.Queue()
        self._start = threading.Lock()
        self._thread: threading.Thread | None = None
        self.failed = 0

    def submit(self, chunk: Spilled) -> None:
        if self._thread is None:
            with self._start:
                if self._thread is None:
                    self._thread = threading.Thread(
                        target=self._run, name="expertpid-log-writer", daemon=True
                    )
                    self._thread.start()
        self._queue.put(chunk)

    def waiting(self) -> int:
        """Chunks handed over and not yet written."""
        return self._queue.unfinished_tasks

    def drain(self) -> None:
        """Wait until every chunk handed over so far is written (or has failed)."""
        self._queue.join()

    def _run(self) -> None:
        while True:
            chunk = self._queue.get()
            try:
                rows = chunk.pending
                if rows is not None:
                    chunk.ring.write(chunk.id, rows)
                    chunk.pending = None
            except OSError as exc:
                self.failed += 1
                if self.failed == 1:
                    log.error("run log: a chunk could not be written to disk (%s); "
                              "kept in memory", exc)  # fmt: skip
            finally:
                self._queue.task_done()


WRITER = LogWriter()

Chunk = np.ndarray | Spilled


def _rows(chunk: Chunk, r0: int, r1: int) -> np.ndarray:
    """Rows r0:r1 of a chunk, in memory or on disk (a copy either way)."""
    if isinstance(chunk, Spilled):
        rows = chunk.pending  # read once: the writer may clear it meanwhile
        if rows is not None:
            return rows[r0:r1].copy()
        return chunk.ring.read(chunk.id, r0, r1)
    return chunk[r0:r1].copy()


class RunLog:
    """Rows of records (sim.layout.REC_FIELDS) plus the UAV's pose and the rule names in force,
    in chunks; only the last max_rows are kept (memory: the chunk being filled; the full ones
    are in the session's log file, `Ring`)."""

    def __init__(self, max_rows: int) -> None:
        if max_rows < 1:
            raise ValueError("a run log keeps at least one row")
        self.max_rows = max_rows
        self.names: list[tuple[str, ...]] = []
        self._ring: Ring | None = None  # opened when the first chunk is full
        self.clear()

    def clear(self) -> None:
        self._chunks: list[Chunk] = []
        self._current = np.empty((0, N_LOG))  # the chunk being filled (the last of _chunks)
        self._fill = CHUNK_ROWS  # rows used in the last chunk (full: start a new one)
        self._total = 0  # rows held in the chunks
        self.dropped = 0  # rows dropped from the front since the last clear
        self.names = self.names[-1:]

    def names_index(self, names: tuple[str, ...]) -> int:
        if not self.names or self.names[-1] != names:
            self.names.append(names)
        return len(self.names) - 1

    def append(
        self, rec: np.ndarray, names: int, offset: tuple[float, float], uav_z: float | np.ndarray
    ) -> None:
        """rec [n, N_REC] records; the formation offset [m] and the UAV's altitude [m] (one
        value, or one per row) they were recorded with."""
        n = len(rec)
        i = 0
        while i < n:
            if self._fill == CHUNK_ROWS:
                self._current = np.empty((CHUNK_ROWS, N_LOG))
                self._chunks.append(self._current)
                self._fill = 0
            take = min(n - i, CHUNK_ROWS - self._fill)
            rows = self._current[self._fill : self._fill + take]
            rows[:, : L.N_REC] = rec[i : i + take]
            rows[:, X_NAMES : X_OFF_Y + 1] = (names, *offset)
            rows[:, X_UAV_Z] = uav_z[i : i + take] if isinstance(uav_z, np.ndarray) else uav_z
            self._fill += take
            self._total += take
            i += take
            if self._fill == CHUNK_ROWS:
                self._spill()
        while self._total - CHUNK_ROWS >= self.max_rows:
            self._chunks.pop(0)
            self._total -= CHUNK_ROWS
            self.dropped += CHUNK_ROWS

    def _spill(self) -> None:
        """The last chunk is full: handed to the log writer for the session's log file (views
        keep the array they hold; the tick starts a new one)."""
        if self._ring is None:
            self._ring = Ring(math.ceil(self.max_rows / CHUNK_ROWS) + 1 + SPARE_CHUNKS)
        chunk = Spilled(self._ring, self._ring.begin(), self._current)
        self._chunks[-1] = chunk
        WRITER.submit(chunk)

    def in_memory_rows(self) -> int:
        """Rows of chunks held in memory: the one being filled, and any the log writer has
        not written yet (none once it has caught up: at most CHUNK_ROWS then)."""
        held = [c for c in self._chunks if not isinstance(c, Spilled) or c.pending is not None]
        return len(held) * CHUNK_ROWS

    def disk_bytes(self) -> int:
        return self._ring.disk_bytes() if self._ring is not None else 0

    def __len__(self) -> int:
        return min(self._total, self.max_rows)

    def rows(self) -> np.ndarray:
        """A copy of the rows kept, oldest first: [n, N_LOG]."""
        return self.view().rows()

    def truncated(self) -> bool:
        return self.dropped > 0 or self._total > self.max_rows

    def view(self) -> LogView:
        """What the log holds now, as an immutable view (no rows copied)."""
        return LogView(tuple(self._chunks), self._total, self.max_rows, tuple(self.names),
                       self.dropped)  # fmt: skip


class LogView(NamedTuple):
    """A run log as it stood at one tick: its chunks (shared, never written again below
    `total`), the rows they hold and the rule names in force."""

    chunks: tuple[Chunk, ...]
    total: int  # rows held in the chunks
    max_rows: int
    names: tuple[tuple[str, ...], ...]
    dropped: int

    def __len__(self) -> int:
        return min(self.total, self.max_rows)

    def truncated(self) -> bool:
        return self.dropped > 0 or self.total > self.max_rows

    def _skip(self) -> int:
        return max(0, self.total - self.max_rows)  # rows of the first chunk not kept

    def first_t(self) -> float | None:
        """Simulation time of the first row kept."""
        if not len(self):
            return None
        c, r = divmod(self._skip(), CHUNK_ROWS)
        return float(_rows(self.chunks[c], r, r + 1)[0, L.R_T])

    def last_t(self) -> float | None:
        if not len(self):
            return None
        c, r = divmod(self.total - 1, CHUNK_ROWS)
        return float(_rows(self.chunks[c], r, r + 1)[0, L.R_T])

    def blocks(self, rows: int = CHUNK_ROWS) -> Iterator[np.ndarray]:
        """The rows kept, oldest first, in blocks of at most `rows` (copies; LogMovedOn when
        the session's log file has moved past a chunk of this view)."""
        skip, end = self._skip(), self.total
        i = skip
        while i < end:
            c, r = divmod(i, CHUNK_ROWS)
            take = min(rows, CHUNK_ROWS - r, end - i)
            yield _rows(self.chunks[c], r, r + take)
            i += take

    def rows(self) -> np.ndarray:
        """A copy of the rows kept, oldest first: [n, N_LOG]."""
        blocks = list(self.blocks())
        return np.concatenate(blocks) if blocks else np.empty((0, N_LOG))


def _name(names: Sequence[tuple[str, ...]], row: np.ndarray) -> str:
    return names[int(row[X_NAMES])][int(row[L.R_RULE])]


def csv_pieces(blocks: Iterable[np.ndarray], names: Sequence[tuple[str, ...]]) -> Iterator[bytes]:
    """The CLI's trace CSV of the rows in `blocks` (oldest first), one piece per block:
    header REC_FIELDS + rule_name, numbers as `expertpid run` writes them."""
    out = io.StringIO(newline="")
    w = csv.writer(out)
    w.writerow([*L.REC_FIELDS, "rule_name"])
    for rows in blocks:
        idx = rows[:, X_NAMES].astype(np.int64)
        cuts = np.flatnonzero(idx[1:] != idx[:-1]) + 1
        for seg in np.split(rows, cuts):
            write_rows(w, seg[:, : L.N_REC], names[int(seg[0, X_NAMES])])
        yield out.getvalue().encode()
        out.seek(0)
        out.truncate()
    if out.tell():
        yield out.getvalue().encode()


def write_csv(rows: np.ndarray, names: Sequence[tuple[str, ...]]) -> str:
    """The CLI's trace CSV of these rows, whole (csv_pieces)."""
    return b"".join(csv_pieces([rows] if len(rows) else [], names)).decode()


def _obj(*props: str) -> dict[str, Any]:
    return {"type": "object", "properties": {p: {"type": "number"} for p in props}}


def _xy(*props: str) -> dict[str, Any]:
    return {"type": "object", "properties": {p: {"type": "number"} for p in props}}


_RULE = {"type": "object", "properties": {"index": {"type": "integer"}, "name": {"type": "string"}}}
CHANNELS: dict[str, tuple[str, dict[str, Any]]] = {
    "/ugv/pose": ("expertpid.UgvPose", _obj("t", "x", "y", "yaw")),
    "/uav/pose": ("expertpid.UavPose", _obj("t", "x", "y", "z")),
    "/errors": (
        "expertpid.Errors",
        {
            "type": "object",
            "properties": {
                **_obj("t", "e_l", "e_a", "cross_track", "along_track")["properties"],
                "reference": _xy("x", "y"),
            },
        },
    ),
    "/gains": (
        "expertpid.Gains",
        {
            "type": "object",
            "properties": {
                **_obj("t", "kp_a", "ki_a", "kd_a", "kp_l", "ki_l", "kd_l", "smooth_weight")[
                    "properties"
                ],
                "rule": _RULE,
                "cubic": {
                    "type": "object",
                    "properties": {
                        "linear": {"type": "array", "items": {"type": "number"}},
                        "angular": {"type": "array", "items": {"type": "number"}},
                    },
                },
            },
        },
    ),
    "/commands": (
        "expertpid.Commands",
        _obj("t", "u_linear", "u_angular", "u_linear_raw", "u_angular_raw", "v", "omega"),
    ),
    "/rule_switches": (
        "expertpid.RuleSwitch",
        {
            "type": "object",
            "properties": {
                "t": {"type": "number"},
                "from": _RULE,
                "to": _RULE,
                "jump": _xy("linear", "angular"),
            },
        },
    ),
}


class _Sink:
    """Where the MCAP writer writes: pieces handed out as they come (the writer only writes,
    tells and flushes)."""

    def __init__(self) -> None:
        self.pieces: list[bytes] = []
        self.position = 0

    def write(self, data: bytes) -> int:
        self.pieces.append(bytes(data))
        self.position += len(data)
        return len(data)

    def tell(self) -> int:
        return self.position

    def flush(self) -> None:
        pass

    def take(self) -> bytes:
        out, self.pieces = b"".join(self.pieces), []
        return out


def mcap_pieces(
    blocks: Iterable[np.ndarray],
    names: Sequence[tuple[str, ...]],
    metadata: dict[str, dict[str, str]],
) -> Iterator[bytes]:
    """The rows as an MCAP file, in pieces: one message per row on each channel (log time =
    simulation time), a message on /rule_switches at each switch; metadata records by name."""
    sink = _Sink()
    w = Writer(sink)  # type: ignore[arg-type]  # a stream is anything that writes and tells
    w.start(profile="", library="expertpid-lab")
    ids = {}
    for topic, (schema_name, schema) in CHANNELS.items():
        sid = w.register_schema(
            name=schema_name, encoding="jsonschema", data=json.dumps(schema).encode()
        )
        ids[topic] = w.register_channel(topic=topic, message_encoding="json", schema_id=sid)
    encode = msgspec.json.Encoder().encode
    prev: np.ndarray | None = None
    for rows in blocks:
        for row in rows:
            _add_row(w, ids, encode, names, row, prev)
            prev = row
        if sink.position:
            yield sink.take()
    for name, data in metadata.items():
        w.add_metadata(name, data)
    w.finish()
    yield sink.take()


def _add_row(
    w: Writer,
    ids: dict[str, int],
    encode: Any,
    names: Sequence[tuple[str, ...]],
    row: np.ndarray,
    prev: np.ndarray | None,
) -> None:
    t = float(row[L.R_T])
    ns = round(t * 1e9)
    r = row.tolist()
    rule = {"index": int(r[L.R_RULE]), "name": _name(names, row)}
    g = L.R_GAIN0
    c = L.R_CUBIC0
    messages = {
        "/ugv/pose": {"t": t, "x": r[L.R_X], "y": r[L.R_Y], "yaw": r[L.R_YAW]},
        "/uav/pose": {
            "t": t, "x": r[L.R_TX] - r[X_OFF_X], "y": r[L.R_TY] - r[X_OFF_Y], "z": r[X_UAV_Z],
        },
        "/errors": {
            "t": t, "e_l": r[L.R_EL], "e_a": r[L.R_EA], "cross_track": r[L.R_CROSS],
            "along_track": r[L.R_ALONG], "reference": {"x": r[L.R_TX], "y": r[L.R_TY]},
        },
        "/gains": {
            "t": t, "rule": rule, "kp_a": r[g], "ki_a": r[g + 1], "kd_a": r[g + 2],
            "kp_l": r[g + 3], "ki_l": r[g + 4], "kd_l": r[g + 5],
            "smooth_weight": r[L.R_SHARE],
            "cubic": {"linear": r[c : c + 4], "angular": r[c + 4 : c + 8]},
        },
        "/commands": {
            "t": t, "u_linear": r[L.R_UL], "u_angular": r[L.R_UA],
            "u_linear_raw": r[L.R_UL_RAW], "u_angular_raw": r[L.R_UA_RAW],
            "v": r[L.R_V], "omega": r[L.R_OMEGA],
        },
    }  # fmt: skip
    if prev is not None and prev[L.R_RULE] != row[L.R_RULE]:
        messages["/rule_switches"] = {
            "t": t,
            "from": {"index": int(prev[L.R_RULE]), "name": _name(names, prev)},
            "to": rule,
            "jump": {
                "linear": abs(r[L.R_UL] - float(prev[L.R_UL])),
                "angular": abs(r[L.R_UA] - float(prev[L.R_UA])),
            },
        }
    for topic, msg in messages.items():
        w.add_message(ids[topic], log_time=ns, publish_time=ns, data=encode(msg))


def write_mcap(
    rows: np.ndarray, names: Sequence[tuple[str, ...]], metadata: dict[str, dict[str, str]]
) -> bytes:
    """The rows as an MCAP file, whole (mcap_pieces)."""
    return b"".join(mcap_pieces([rows] if len(rows) else [], names, metadata))
