"""ROS 2 bags in MCAP, in and out, without a ROS install (mcap and mcap-ros2-support are pure
Python, core dependencies of the lab).

In: `read_flight` reads one topic of a bag (geometry_msgs/PoseStamped or nav_msgs/Odometry)
as a recorded flight: the same `TargetSpec` a `t,x,y,z` CSV gives, so a bag is accepted
wherever a CSV is (`app.flights`). Time is the message's header stamp (the bag's log time if
every stamp is zero), from the first message; the position is read in the bag's world frame, which
is the lab's (app.ros2.frames). The file's size, the bytes its chunks inflate to and the number
of messages are bounded before the messages are decoded.

Out: `BagWriter` writes PoseStamped, Twist and the tracker's state (diagnostic_msgs/
DiagnosticArray) with their ROS 2 schemas (`ros2 bag`, Foxglove and the mcap ROS 2 reader open
them): the node's recordings and the live sessions' run logs (`write_runlog`).
"""

from __future__ import annotations

import io
import math
import struct
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import IO, Any, NamedTuple

import numpy as np

from app.ros2 import msgdefs
from app.ros2.frames import quaternion_of_yaw, twist_of_command, yaw_of_quaternion
from sim import layout as L
from sim.target import MAX_ABS_COORD_M, MAX_ROWS, MAX_TIME_S, TGT_TABLE, ScenarioError, TargetSpec
from sim.vehicle import VehicleParams

FLIGHT_TYPES = (msgdefs.POSE_STAMPED, msgdefs.ODOMETRY)
"""The message types a recorded flight is read from."""
DEFAULT_FLIGHT_TOPIC = "/uav/pose"
MAX_MESSAGES = MAX_ROWS
"""Messages of a flight's topic read from one bag (as the rows of a CSV flight)."""
MAX_INFLATED_BYTES = 256 << 20
"""What the chunks of one bag may inflate to, in all (a small file cannot claim more memory)."""

STATE_NAME = "expertpid_tracker"
OK, WARN, ERROR, STALE = 0, 1, 2, 3  # diagnostic_msgs/DiagnosticStatus levels


# --- in: a recorded flight ---------------------------------------------------------------


MAGIC = b"\x89MCAP0\r\n"
_OP_SCHEMA, _OP_CHANNEL, _OP_MESSAGE, _OP_CHUNK, _OP_FOOTER = 0x03, 0x04, 0x05, 0x06, 0x02


def _records(data: bytes, source: str, max_inflated: int) -> Iterator[tuple[Any, ...]]:
    """The schema, channel and message records of an MCAP file, in file order, chunks opened
    here with what they inflate to bounded; every other record is skipped by its length.
    Yields ("schema", id, name, encoding), ("channel", id, topic, encoding, schema_id) and
    ("message", channel_id, log_time_ns, data). A file cut after a whole record (a recording
    that was not closed) is read up to there."""
    if data[:8] != MAGIC:
        raise ScenarioError(f"{source}: not an MCAP file (no MCAP magic at its start)")
    inflated = 0
    try:
        off = 8
        while off < len(data):
            opcode, length = struct.unpack_from("<BQ", data, off)
            body = off + 9
            off = body + length
            if off > len(data):
                raise ScenarioError(f"{source}: the file is cut inside a record (truncated)")
            if opcode == _OP_FOOTER:
                break
            if opcode != _OP_CHUNK:
                yield from _record(opcode, data, body, off)
                continue
            # chunk: start, end, uncompressed size, crc, compression, records
            size, _crc, n = struct.unpack_from("<QII", data, body + 16)
            compression = data[body + 32 : body + 32 + n].decode()
            (clen,) = struct.unpack_from("<Q", data, body + 32 + n)
            inflated += size
            if inflated > max_inflated:
                raise ScenarioError(
                    f"{source}: its chunks inflate to more than {max_inflated >> 20} MiB"
                )
            start = body + 40 + n
            raw = _inflate(compression, data[start : start + clen], size, source)
            k = 0
            while k < len(raw):
                op, ln = struct.unpack_from("<BQ", raw, k)
                yield from _record(op, raw, k + 9, k + 9 + ln)
                k += 9 + ln
    except ScenarioError:
        raise
    except (struct.error, UnicodeDecodeError, ValueError, MemoryError) as exc:
        raise ScenarioError(f"{source}: not a readable MCAP file ({exc})") from None


def _string(buf: bytes, off: int) -> tuple[str, int]:
    (n,) = struct.unpack_from("<I", buf, off)
    return buf[off + 4 : off + 4 + n].decode(), off + 4 + n


def _record(op: int, buf: bytes, body: int, end: int) -> Iterator[tuple[Any, ...]]:
    if end > len(buf):
        raise ValueError("a record runs past the end of its chunk")
    if op == _OP_MESSAGE:
        channel_id, _seq, log_time = struct.unpack_from("<HIQ", buf, body)
        yield ("message", channel_id, log_time, buf[body + 22 : end])
    elif op == _OP_SCHEMA:
        (sid,) = struct.unpack_from("<H", buf, body)
        name, k = _string(buf, body + 2)
        encoding, k = _string(buf, k)
        (n,) = struct.unpack_from("<I", buf, k)
        yield ("schema", sid, name, encoding, buf[k + 4 : k + 4 + n])
    elif op == _OP_CHANNEL:
        cid, sid = struct.unpack_from("<HH", buf, body)
        topic, k = _string(buf, body + 4)
        encoding, k = _string(buf, k)
        yield ("channel", cid, topic, encoding, sid)


def _inflate(compression: str, data: bytes, size: int, source: str) -> bytes:
    if compression == "zstd":
        import zstandard

        raw: bytes = zstandard.ZstdDecompressor().decompress(data, max_output_size=size)
    elif compression == "lz4":
        import lz4.frame

        raw = lz4.frame.LZ4FrameDecompressor().decompress(data, max_length=size + 1)
    elif compression == "":
        raw = data
    else:
        raise ScenarioError(f"{source}: unknown chunk compression {compression!r}")
    if len(raw) != size:
        raise ScenarioError(f"{source}: a chunk does not inflate to the size it declares")
    return raw


def _pick_topic(
    source: str, topic: str | None, channels: dict[int, Any], schemas: dict[int, Any]
) -> str:
    types = {c.topic: schemas[c.schema_id].name if c.schema_id in schemas else "(no schema)"
             for c in channels.values()}  # fmt: skip
    flights = sorted(t for t, name in types.items() if name in FLIGHT_TYPES)
    listed = ", ".join(f"{t} ({types[t]})" for t in sorted(types)) or "none"
    if topic is None:
        if DEFAULT_FLIGHT_TOPIC in flights:
            return DEFAULT_FLIGHT_TOPIC
        if len(flights) == 1:
            return flights[0]
        raise ScenarioError(
            f"{source}: name the flight's topic (--topic): "
            + (f"its pose topics are {', '.join(flights)}" if flights else f"topics: {listed}")
        )
    if topic not in types:
        raise ScenarioError(f"{source}: no topic {topic!r} in the bag; its topics: {listed}")
    if types[topic] not in FLIGHT_TYPES:
        raise ScenarioError(
            f"{source}: topic {topic} is {types[topic]}; a flight is read from "
            f"{' or '.join(FLIGHT_TYPES)}"
        )
    return topic


class _Channel(NamedTuple):
    topic: str
    message_encoding: str
    schema_id: int


def read_flight(
    data: bytes,
    source: str,
    topic: str | None = None,
    max_inflated_bytes: int = MAX_INFLATED_BYTES,
) -> TargetSpec:
    """The flight on `topic` of a ROS 2 bag (MCAP bytes) as a recorded trajectory (t, x, y,
    z), t [s] from the first message, sorted by time (a repeated stamp keeps its first
    message). topic None: /uav/pose if the bag has it, else its only pose topic. Raises
    ScenarioError naming the file and the problem."""
    from mcap.records import Schema

    if not data:
        raise ScenarioError(f"{source}: the file is empty")
    schemas: dict[int, Any] = {}
    channels: dict[int, _Channel] = {}
    messages: dict[int, list[tuple[int, bytes]]] = {}
    flight_channels: set[int] = set()
    for record in _records(data, source, max_inflated_bytes):
        kind = record[0]
        if kind == "message":
            cid = record[1]
            if cid not in flight_channels:
                continue
            got = messages.setdefault(cid, [])
            if len(got) >= MAX_MESSAGES:
                raise ScenarioError(f"{source}: topic {channels[cid].topic} has more than "
                                    f"{MAX_MESSAGES} messages")  # fmt: skip
            got.append((record[2], record[3]))
        elif kind == "schema":
            _, sid, name, encoding, text = record
            schemas[sid] = Schema(id=sid, name=name, encoding=encoding, data=text)
        else:
            _, cid, topic_name, encoding, sid = record
            channels[cid] = _Channel(topic_name, encoding, sid)
            if sid in schemas and schemas[sid].name in FLIGHT_TYPES:
                flight_channels.add(cid)
    chosen = _pick_topic(source, topic, channels, schemas)
    ids = [cid for cid, c in channels.items() if c.topic == chosen]
    rows = _decode(source, chosen, [(channels[i], schemas[channels[i].schema_id]) for i in ids],
                   [messages.get(i, []) for i in ids])  # fmt: skip
    return _flight(source, chosen, rows)


def _decode(
    source: str, topic: str, kinds: Sequence[tuple[Any, Any]], batches: Sequence[list[Any]]
) -> list[tuple[int, int, float, float, float]]:
    """(stamp ns, log time ns, x, y, z) of each message."""
    from mcap_ros2.decoder import DecoderFactory

    factory = DecoderFactory()
    out: list[tuple[int, int, float, float, float]] = []
    for (channel, schema), batch in zip(kinds, batches, strict=True):
        if channel.message_encoding != "cdr":
            raise ScenarioError(f"{source}: topic {topic} is encoded as "
                                f"{channel.message_encoding!r}, not ROS 2's cdr")  # fmt: skip
        try:
            decode = factory.decoder_for("cdr", schema)
        except Exception as exc:
            raise ScenarioError(f"{source}: the schema of {topic} cannot be read ({exc})") from None
        assert decode is not None
        odometry = schema.name == msgdefs.ODOMETRY
        for k, (log_time, raw) in enumerate(batch):
            fast = _fast_position(raw, odometry)
            if fast is not None:
                out.append((fast[0], int(log_time), *fast[1:]))
                continue
            try:
                msg = decode(raw)
                pose = msg.pose.pose if odometry else msg.pose
                stamp = msg.header.stamp
                ns = int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)
                p = pose.position
                out.append((ns, int(log_time), float(p.x), float(p.y), float(p.z)))
            except Exception as exc:
                raise ScenarioError(
                    f"{source}: message {k + 1} of {topic} cannot be decoded "
                    f"({type(exc).__name__}: {exc})"
                ) from None
    return out


def _fast_position(raw: bytes, odometry: bool) -> tuple[int, float, float, float] | None:
    """(stamp ns, x, y, z) of a little-endian CDR PoseStamped or Odometry read straight from
    its bytes (their layout is the same in every ROS 2 release); None where the bytes are not
    that layout, for the schema's own decoder to read (20 times slower)."""
    try:
        if raw[:2] != b"\x00\x01":  # CDR, little-endian
            return None
        sec, nanosec, n = struct.unpack_from("<iII", raw, 4)
        off = 12 + n  # past header.frame_id (offsets from the end of the 4-byte preamble)
        if odometry:
            off = (off + 3) & ~3
            (m,) = struct.unpack_from("<I", raw, 4 + off)
            off += 4 + m  # past child_frame_id
        off = (off + 7) & ~7
        x, y, z = struct.unpack_from("<3d", raw, 4 + off)
        if n < 1 or raw[4 + 12 + n - 1] != 0 or len(raw) < 4 + off + 56:
            return None
        return sec * 1_000_000_000 + nanosec, x, y, z
    except (struct.error, IndexError):
        return None


def _flight(
    source: str, topic: str, rows: list[tuple[int, int, float, float, float]]
) -> TargetSpec:
    if not rows:
        raise ScenarioError(f"{source}: topic {topic} has no messages")
    by_stamp = any(r[0] != 0 for r in rows)  # a driver that leaves stamps at 0: log time
    ns = np.array([r[0] if by_stamp else r[1] for r in rows], dtype=np.int64)
    xyz = np.array([r[2:] for r in rows], dtype=np.float64)
    order = np.argsort(ns, kind="stable")
    ns, xyz = ns[order], xyz[order]
    keep = np.ones(len(ns), dtype=np.bool_)
    keep[1:] = ns[1:] != ns[:-1]
    ns, xyz = ns[keep], xyz[keep]
    bad = np.flatnonzero(~np.all(np.isfinite(xyz), axis=1))
    if len(bad):
        raise ScenarioError(f"{source}: message at {(ns[bad[0]] - ns[0]) * 1e-9:g} s of {topic} "
                            "has a position that is not finite")  # fmt: skip
    far = np.flatnonzero(np.any(np.abs(xyz) > MAX_ABS_COORD_M, axis=1))
    if len(far):
        raise ScenarioError(f"{source}: message at {(ns[far[0]] - ns[0]) * 1e-9:g} s of {topic} "
                            f"is beyond +-{MAX_ABS_COORD_M:g} m")  # fmt: skip
    t = (ns - ns[0]).astype(np.float64) * 1e-9
    if t[-1] > MAX_TIME_S:
        raise ScenarioError(f"{source}: topic {topic} spans {t[-1]:g} s, more than "
                            f"{MAX_TIME_S:g} s")  # fmt: skip
    table = np.column_stack([t, xyz])
    table.setflags(write=False)
    return TargetSpec(Path(source).name, TGT_TABLE, (), table, end_time_s=float(t[-1]))


# --- out: ROS 2 messages -----------------------------------------------------------------


def _time(ns: int) -> dict[str, int]:
    return {"sec": ns // 1_000_000_000, "nanosec": ns % 1_000_000_000}


class BagWriter:
    """A ROS 2 bag (MCAP, profile ros2) being written: PoseStamped, Twist and the tracker's
    state (DiagnosticArray) with their schemas. Times are nanoseconds (log time; a message's
    header stamp where it has one). With max_bytes, messages past that size are dropped
    (`full` says so) and the file stays readable."""

    def __init__(self, output: str | Path | IO[bytes], max_bytes: int | None = None) -> None:
        from mcap_ros2.writer import Writer

        self._file: IO[bytes] | None = None
        if isinstance(output, str | Path):
            self._file = open(output, "wb")  # noqa: SIM115  (closed by finish)
            stream: IO[bytes] = self._file
        else:
            stream = output
        self._stream = stream
        self._start = stream.tell() if stream.seekable() else 0
        self.max_bytes = max_bytes
        self.full = False
        self._w = Writer(stream)
        self._schemas = {
            name: self._w.register_msgdef(name, msgdefs.definition(name))
            for name in (msgdefs.POSE_STAMPED, msgdefs.TWIST, msgdefs.DIAGNOSTIC_ARRAY)
        }

    def _write(self, topic: str, datatype: str, msg: dict[str, Any], ns: int) -> None:
        if self.full:
            return
        if self.max_bytes is not None and self._stream.tell() - self._start > self.max_bytes:
            self.full = True
            return
        self._w.write_message(topic, self._schemas[datatype], msg, log_time=ns, publish_time=ns)

    def pose(
        self, topic: str, ns: int, x: float, y: float, z: float, yaw: float,
        frame_id: str = "world", stamp_ns: int | None = None,
    ) -> None:  # fmt: skip
        qx, qy, qz, qw = quaternion_of_yaw(yaw)
        msg = {
            "header": {"stamp": _time(ns if stamp_ns is None else stamp_ns), "frame_id": frame_id},
            "pose": {
                "position": {"x": x, "y": y, "z": z},
                "orientation": {"x": qx, "y": qy, "z": qz, "w": qw},
            },
        }
        self._write(topic, msgdefs.POSE_STAMPED, msg, ns)

    def twist(self, topic: str, ns: int, linear_m_s: float, angular_rad_s: float) -> None:
        msg = {
            "linear": {"x": linear_m_s, "y": 0.0, "z": 0.0},
            "angular": {"x": 0.0, "y": 0.0, "z": angular_rad_s},
        }
        self._write(topic, msgdefs.TWIST, msg, ns)

    def state(
        self, topic: str, ns: int, level: int, message: str, values: Sequence[tuple[str, str]]
    ) -> None:
        self._write(topic, msgdefs.DIAGNOSTIC_ARRAY, state_message(ns, level, message, values), ns)

    def metadata(self, name: str, data: dict[str, str]) -> None:
        self._w.add_metadata(name, data)

    def finish(self) -> None:
        self._w.finish()
        if self._file is not None:
            self._file.close()


def state_message(
    ns: int, level: int, message: str, values: Sequence[tuple[str, str]]
) -> dict[str, Any]:
    """The tracker's state as a diagnostic_msgs/DiagnosticArray (one status, key-values)."""
    return {
        "header": {"stamp": _time(ns), "frame_id": ""},
        "status": [
            {
                "level": level,
                "name": STATE_NAME,
                "message": message,
                "hardware_id": "ugv",
                "values": [{"key": k, "value": v} for k, v in values],
            }
        ],
    }


def number(v: float) -> str:
    """A number in a state value: repr, so that it reads back to the same float."""
    return repr(float(v))


STATE_KEYS = ("t", "rule", "rule_name", "e_l", "e_a", "kp_a", "ki_a", "kd_a", "kp_l", "ki_l",
              "kd_l", "u_linear", "u_angular", "smooth_weight", "linear_m_s",
              "angular_rad_s")  # fmt: skip
"""The state's keys common to the node and the run logs (the node adds its stale flags,
poses and knowledge base)."""


def record_values(
    row: np.ndarray, rule_name: str, twist: tuple[float, float], t: float | None = None
) -> list[tuple[str, str]]:
    """The common state key-values of one record row (sim.layout.REC_FIELDS)."""
    g = L.R_GAIN0
    vals = [row[L.R_T] if t is None else t, row[L.R_RULE], rule_name, row[L.R_EL],
            row[L.R_EA], *row[g : g + 6], row[L.R_UL], row[L.R_UA], row[L.R_SHARE],
            *twist]  # fmt: skip
    out = []
    for key, v in zip(STATE_KEYS, vals, strict=True):
        if key == "rule":
            out.append((key, str(int(v))))
        elif isinstance(v, str):
            out.append((key, v))
        else:
            out.append((key, number(v)))
    return out


# --- the live sessions' run logs ---------------------------------------------------------


RUNLOG_TOPICS = {"ugv": "/ugv/pose", "uav": "/uav/pose", "cmd": "/cmd_vel",
                 "state": f"/{STATE_NAME}/state"}  # fmt: skip


def write_runlog(
    rows: np.ndarray,
    names: Sequence[tuple[str, ...]],
    metadata: dict[str, dict[str, str]],
    vehicle: VehicleParams,
) -> bytes:
    """A session's run log (app.live.runlog rows) as a ROS 2 bag: per period the UGV's and
    the UAV's PoseStamped, the commanded Twist (the vehicle's driver's scale and limits) and
    the state; log time = the simulation's time; the provenance as metadata records."""
    from app.live.runlog import X_NAMES, X_OFF_X, X_OFF_Y, X_UAV_Z

    buf = io.BytesIO()
    w = BagWriter(buf)
    for row in rows:
        ns = round(float(row[L.R_T]) * 1e9)
        w.pose(RUNLOG_TOPICS["ugv"], ns, row[L.R_X], row[L.R_Y], 0.0, row[L.R_YAW])
        w.pose(RUNLOG_TOPICS["uav"], ns, row[L.R_TX] - row[X_OFF_X], row[L.R_TY] - row[X_OFF_Y],
               row[X_UAV_Z], 0.0)  # fmt: skip
        twist = twist_of_command(float(row[L.R_UL]), float(row[L.R_UA]), vehicle)
        w.twist(RUNLOG_TOPICS["cmd"], ns, *twist)
        name = names[int(row[X_NAMES])][int(row[L.R_RULE])]
        w.state(RUNLOG_TOPICS["state"], ns, OK, f"rule {name}", record_values(row, name, twist))
    for key, data in metadata.items():
        w.metadata(key, data)
    w.finish()
    return buf.getvalue()


def pose_of(msg: Any) -> tuple[float, float, float, float]:
    """(x, y, z, yaw) of a PoseStamped or Odometry message (decoded or rclpy)."""
    pose = msg.pose.pose if hasattr(msg.pose, "pose") else msg.pose
    p, q = pose.position, pose.orientation
    return float(p.x), float(p.y), float(p.z), yaw_of_quaternion(q.x, q.y, q.z, q.w)


def stamp_ns(msg: Any) -> int:
    s = msg.header.stamp
    return int(s.sec) * 1_000_000_000 + int(s.nanosec)


def finite(*values: float) -> bool:
    return all(math.isfinite(v) for v in values)
