"""The UAV's position from MAVLink (pymavlink, the `ros` extra), instead of a ROS topic.

`--uav mavlink:CONNECTION` opens a pymavlink connection (udpin:HOST:PORT, udpout:HOST:PORT,
udp:HOST:PORT, tcp:HOST:PORT, tcpin:HOST:PORT, or a serial device /dev/ttyX[,BAUD]), waits for
the first message (an unreachable endpoint ends the node with one message), then a thread reads
LOCAL_POSITION_NED (PX4's and ArduPilot's local position) or ATT_POS_MOCAP (a motion-capture
pose sent to the autopilot) and keeps the last position, in the lab's frame
(app.ros2.frames.lab_of_ned). It sends a GCS heartbeat once a second, so that an autopilot that
streams to the ground stations it hears (udpout, tcp) streams to the node.
"""

from __future__ import annotations

import contextlib
import re
import threading
import time
from collections.abc import Callable
from typing import Any

from app.ros2.frames import lab_of_ned
from app.ros2.tracker import PoseSample

POSITION_MESSAGES = ("LOCAL_POSITION_NED", "ATT_POS_MOCAP")
_NET = re.compile(r"^(udpin|udpout|udp|tcp|tcpin):[^:\s]+:\d{1,5}$")
_SERIAL = re.compile(r"^(/dev/[^\s,]+)(?:,(\d{3,7}))?$")
HEARTBEAT_S = 1.0


class MavlinkError(Exception):
    """The MAVLink endpoint cannot be used: one message for a person."""


def parse_connection(text: str) -> tuple[str, int | None]:
    """pymavlink's connection string (and a serial baud rate) of `mavlink:CONNECTION`."""
    conn = text.removeprefix("mavlink:")
    if _NET.match(conn):
        return conn, None
    serial = _SERIAL.match(conn)
    if serial:
        return serial.group(1), int(serial.group(2) or 57600)
    raise MavlinkError(
        f"--uav {text}: use mavlink:udpin:HOST:PORT, mavlink:udpout:HOST:PORT, "
        "mavlink:tcp:HOST:PORT, mavlink:tcpin:HOST:PORT or mavlink:/dev/ttyX[,BAUD]"
    )


def position_of(msg: Any) -> tuple[float, float, float] | None:
    """The lab-frame position in a LOCAL_POSITION_NED or ATT_POS_MOCAP message."""
    if msg.get_type() in POSITION_MESSAGES:
        return lab_of_ned(float(msg.x), float(msg.y), float(msg.z))
    return None


class MavlinkUav:
    """The UAV's last position from a MAVLink connection (see the module)."""

    def __init__(self, text: str, timeout_s: float,
                 clock: Callable[[], float] = time.monotonic) -> None:  # fmt: skip
        self.text = text
        self.timeout_s = timeout_s
        self.clock = clock
        self.conn: Any = None
        self._latest: PoseSample | None = None
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.messages = 0

    def open(self) -> MavlinkUav:
        """Connect and wait for the first message; MavlinkError if none comes in time."""
        from pymavlink import mavutil

        device, baud = parse_connection(self.text)
        try:
            if baud is None:
                self.conn = mavutil.mavlink_connection(device, source_system=255,
                                                       retries=1, reconnect_delay=0.2)  # fmt: skip
            else:
                self.conn = mavutil.mavlink_connection(device, baud=baud, source_system=255)
        except Exception as exc:  # pymavlink raises what the socket or serial port raises
            raise MavlinkError(f"--uav {self.text}: cannot open the connection: {exc}") from None
        self._heartbeat()
        deadline = self.clock() + self.timeout_s
        while True:
            left = deadline - self.clock()
            if left <= 0:
                self.close()
                raise MavlinkError(
                    f"--uav {self.text}: no MAVLink message within {self.timeout_s:g} s "
                    "(is the autopilot sending to this address?)"
                )
            msg = self._recv(min(left, HEARTBEAT_S))
            if msg is not None:
                self._take(msg)
                break
            self._heartbeat()
        self._thread = threading.Thread(target=self._run, name="mavlink", daemon=True)
        self._thread.start()
        return self

    def _recv(self, timeout_s: float) -> Any:
        try:
            msg = self.conn.recv_match(blocking=True, timeout=timeout_s)
        except (OSError, ConnectionError) as exc:
            raise MavlinkError(f"--uav {self.text}: {exc}") from None
        if msg is None or msg.get_type() == "BAD_DATA":
            return None
        return msg

    def _heartbeat(self) -> None:
        from pymavlink import mavutil

        link = mavutil.mavlink
        # (udpin before a peer has spoken has nobody to send to yet)
        with contextlib.suppress(OSError, AttributeError):
            self.conn.mav.heartbeat_send(link.MAV_TYPE_GCS, link.MAV_AUTOPILOT_INVALID, 0, 0, 0)

    def _take(self, msg: Any) -> None:
        self.messages += 1
        pos = position_of(msg)
        if pos is not None:
            with self._lock:
                self._latest = PoseSample(pos[0], pos[1], 0.0, pos[2],
                                          received_s=self.clock())  # fmt: skip

    def _run(self) -> None:
        last_beat = self.clock()
        while not self._stop.is_set():
            try:
                msg = self._recv(0.2)
            except MavlinkError:
                if self._stop.wait(0.2):
                    break
                continue
            if msg is not None:
                self._take(msg)
            if self.clock() - last_beat >= HEARTBEAT_S:
                self._heartbeat()
                last_beat = self.clock()

    def latest(self) -> PoseSample | None:
        with self._lock:
            return self._latest

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
        if self.conn is not None:
            with contextlib.suppress(OSError):
                self.conn.close()
