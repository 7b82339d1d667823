"""A session's run log: the records since the last reset, bounded to the last N rows, and its
two file forms: CSV in the CLI's trace columns (`expertpid run --trace`) and MCAP (JSON
channels with JSON schemas, the provenance in the file's metadata) for Foxglove.

The tick appends to a `RunLog`; readers get a `LogView` of it (`RunLog.view()`, O(chunks)):
rows already written are never written again (a chunk is filled once, and a reset starts new
chunks), so a view shares the chunks without a copy and stays valid while the tick runs on.
The files are written in pieces (`csv_pieces`, `mcap_pieces`), to be streamed out."""

from __future__ import annotations

import csv
import io
import json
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


class RunLog:
    """Rows of records (sim.layout.REC_FIELDS) plus the UAV's pose and the rule names in force,
    in chunks; only the last max_rows are kept (memory: at most max_rows + two chunks)."""

    def __init__(self, max_rows: int) -> None:
        if max_rows < 1:
            raise ValueError("a run log keeps at least one row")
        self.max_rows = max_rows
        self.names: list[tuple[str, ...]] = []
        self.clear()

    def clear(self) -> None:
        self._chunks: list[np.ndarray] = []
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
                self._chunks.append(np.empty((CHUNK_ROWS, N_LOG)))
                self._fill = 0
            take = min(n - i, CHUNK_ROWS - self._fill)
            rows = self._chunks[-1][self._fill : self._fill + take]
            rows[:, : L.N_REC] = rec[i : i + take]
            rows[:, X_NAMES : X_OFF_Y + 1] = (names, *offset)
            rows[:, X_UAV_Z] = uav_z[i : i + take] if isinstance(uav_z, np.ndarray) else uav_z
            self._fill += take
            self._total += take
            i += take
        while self._total - CHUNK_ROWS >= self.max_rows:
            self._chunks.pop(0)
            self._total -= CHUNK_ROWS
            self.dropped += CHUNK_ROWS

    def __len__(self) -> int:
        return min(self._total, self.max_rows)

    def rows(self) -> np.ndarray:
        """A copy of the rows kept, oldest first: [n, N_LOG]."""
        if not self._chunks:
            return np.empty((0, N_LOG))
        out = np.concatenate(self._chunks)[: self._total]
        return out[-self.max_rows :].copy()

    def truncated(self) -> bool:
        return self.dropped > 0 or self._total > self.max_rows

    def view(self) -> LogView:
        """What the log holds now, as an immutable view (no rows copied)."""
        return LogView(tuple(self._chunks), self._total, self.max_rows, tuple(self.names),
                       self.dropped)  # fmt: skip


class LogView(NamedTuple):
    """A run log as it stood at one tick: its chunks (shared, never written again below
    `total`), the rows they hold and the rule names in force."""

    chunks: tuple[np.ndarray, ...]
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
        skip = self._skip()
        return float(self.chunks[skip // CHUNK_ROWS][skip % CHUNK_ROWS, L.R_T])

    def last_t(self) -> float | None:
        if not len(self):
            return None
        last = self.total - 1
        return float(self.chunks[last // CHUNK_ROWS][last % CHUNK_ROWS, L.R_T])

    def blocks(self, rows: int = CHUNK_ROWS) -> Iterator[np.ndarray]:
        """The rows kept, oldest first, in blocks of at most `rows` (copies)."""
        skip, end = self._skip(), self.total
        i = skip
        while i < end:
            c, r = divmod(i, CHUNK_ROWS)
            take = min(rows, CHUNK_ROWS - r, end - i)
            yield self.chunks[c][r : r + take].copy()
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
