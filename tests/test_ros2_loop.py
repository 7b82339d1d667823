"""`expertpid ros2` closing the loop for real on its timer: a UGV simulated in the test (the
project's vehicle model integrating the Twists it receives, on the wall clock) and a UAV flying
the rear scenario, both publishing PoseStamped over Fast DDS; the UGV ends within the rear
case's tolerance and the metrics of the exchanged poses are within 10 % of `expertpid run
--scenario rear`. Then the UAV's position from a MAVLink stream sent with pymavlink, and a
knowledge base followed in a real `expertpid serve`'s library."""

from __future__ import annotations

import json
import math
import subprocess
import sys
import threading
import time
from pathlib import Path

import httpx
import numpy as np
import pytest
from library_support import ServerProcess
from ros_support import (  # noqa: F401  (fixtures)
    NodeProcess,
    Peer,
    domain,
    free_udp_port,
    nodes,
    peers,
    pose_msg,
)

from sim.metrics import MetricParams, evaluate_trace
from sim.target import resolve
from sim.vehicle import VehicleParams, move, wheel_loop

pytestmark = pytest.mark.slow

PERIOD_S = 0.02
SUBSTEP_S = 0.002
REAR_S = 20.0
CLOSE_METRICS = ("average_deviation_m", "peak_deviation_m", "average_distance_m",
                 "path_length_m", "time_cost_s")  # fmt: skip
"""Metrics compared within 10 %; the ones near zero by design (overshoot, steady state) are
compared in metres."""


class SimulatedUgv:
    """The vehicle model (sim.vehicle: the driver's wheel set points, the wheel-speed loop,
    eq. 4's arc) integrating the Twists received, each in force from its arrival."""

    def __init__(self, v: VehicleParams) -> None:
        self.v = v
        self.x = self.y = self.yaw = 0.0
        self.wr = self.wl = 0.0
        self.lag = 1.0 - math.exp(-SUBSTEP_S / v.wheel_tau_s)
        self.max_dw = v.wheel_accel_max_rad_s2 * SUBSTEP_S
        self.t = 0.0

    def advance(self, t_end: float, twists: list[tuple[float, float, float]]) -> None:
        """To t_end [s], with twists (time [s], linear.x, angular.z) in arrival order."""
        v, r = self.v, self.v.wheel_radius_m
        k = 0
        lin = ang = 0.0
        while self.t + 1e-12 < t_end:
            while k < len(twists) and twists[k][0] <= self.t:
                lin, ang = twists[k][1], twists[k][2]
                k += 1
            h = min(SUBSTEP_S, t_end - self.t)
            wr_set = (lin + 0.5 * ang * v.track_m) / r
            wl_set = (lin - 0.5 * ang * v.track_m) / r
            wr0, wl0 = self.wr, self.wl
            self.wr = wheel_loop(self.wr, wr_set, self.lag, self.max_dw)
            self.wl = wheel_loop(self.wl, wl_set, self.lag, self.max_dw)
            wr_m, wl_m = 0.5 * (wr0 + self.wr), 0.5 * (wl0 + self.wl)
            self.x, self.y, self.yaw = move(self.x, self.y, self.yaw, 0.5 * r * (wr_m + wl_m),
                                            r * (wr_m - wl_m) / v.track_m, h)  # fmt: skip
            self.t += h


def _reference_metrics(tmp: Path) -> dict[str, float]:
    out = subprocess.run([sys.executable, "-m", "app.cli", "run", "--scenario", "rear", "--json"],
                         cwd=tmp, capture_output=True, text=True, timeout=300)  # fmt: skip
    assert out.returncode == 0, out.stderr
    return json.loads(out.stdout)


def test_the_node_closes_the_loop_on_the_rear_scenario(tmp_path, domain, nodes, peers):  # noqa: F811
    want = _reference_metrics(tmp_path)
    rear = resolve("rear")
    ugv = SimulatedUgv(VehicleParams())
    SimulatedUgv(VehicleParams()).advance(0.01, [(0.0, 0.1, 0.1)])  # compiled before t0
    rear.position(0.0)
    nodes.append(node := NodeProcess([], domain, tmp_path))
    peers.append(peer := Peer(domain))
    node.wait_for("50 Hz")
    peer.wait_matched()
    t0 = time.monotonic()
    rows = []
    k = 0
    while k * PERIOD_S <= REAR_S - PERIOD_S / 2:
        time.sleep(max(0.0, t0 + k * PERIOD_S - time.monotonic()))
        t = time.monotonic() - t0
        with peer._lock:
            twists = [(at - t0, v, w) for at, v, w in peer.twists if at - t0 <= t]
        ugv.advance(t, twists)
        tx, ty = rear.position(t)
        stamp = time.time()
        peer.uav.publish(pose_msg(stamp, tx, ty))
        peer.ugv.publish(pose_msg(stamp, ugv.x, ugv.y, ugv.yaw))
        lin, ang = twists[-1][1:] if twists else (0.0, 0.0)
        rows.append((t, ugv.x, ugv.y, tx, ty, lin, ang))
        k += 1
    assert node.interrupt() == 0
    a = np.array(rows)
    late = np.flatnonzero(np.diff(a[:, 0]) > 3 * PERIOD_S)
    print(f"{len(a)} periods; {len(late)} late by more than two periods")
    scale = VehicleParams().command_scale
    nominal = np.arange(len(a)) * PERIOD_S  # (each row within a few ms of it)
    columns = {"t": nominal, "x": a[:, 1], "y": a[:, 2], "target_x": a[:, 3],
               "target_y": a[:, 4], "u_linear": a[:, 5] / scale, "u_angular": a[:, 6] / scale,
               "rule": np.zeros(len(a), dtype=np.int64)}  # fmt: skip
    got = evaluate_trace(columns, params=MetricParams()).to_dict()
    print({k: (got[k], want[k]) for k in (*CLOSE_METRICS, "overshoot_m", "final_distance_m")})
    final = math.hypot(a[-1, 1] - a[-1, 3], a[-1, 2] - a[-1, 4])
    assert final <= MetricParams().tolerance_m, f"the UGV ends {final:.3f} m from the UAV"
    for key in CLOSE_METRICS:
        assert got[key] == pytest.approx(want[key], rel=0.10), key
    assert abs(got["overshoot_m"] - want["overshoot_m"]) <= 0.05
    assert abs(got["steady_state_deviation_m"] - want["steady_state_deviation_m"]) <= 0.02


class Autopilot:
    """A UAV's autopilot in a thread: its position streamed over MAVLink (pymavlink) at 50 Hz
    as LOCAL_POSITION_NED, or ATT_POS_MOCAP, from before the node listens until closed."""

    def __init__(self, port: int) -> None:
        from pymavlink import mavutil

        self.conn = mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=1)
        self.ned = (1.0, 3.0, -1.5)
        self.message = "LOCAL_POSITION_NED"
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        t0 = time.monotonic()
        while not self._stop.wait(PERIOD_S):
            north, east, down = self.ned
            ms = int((time.monotonic() - t0) * 1000)
            if self.message == "LOCAL_POSITION_NED":
                self.conn.mav.local_position_ned_send(ms, north, east, down, 0.0, 0.0, 0.0)
            else:
                self.conn.mav.att_pos_mocap_send(ms * 1000, [1.0, 0.0, 0.0, 0.0], north, east,
                                                 down)  # fmt: skip

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=5.0)
        self.conn.close()


def _ugv_at_origin(peer: Peer, seconds: float) -> None:
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        peer.ugv.publish(pose_msg(time.time(), 0.0, 0.0, 0.0))
        time.sleep(PERIOD_S)


def test_a_mavlink_stream_drives_the_uav_position(tmp_path, domain, nodes, peers):  # noqa: F811
    port = free_udp_port()
    autopilot = Autopilot(port)
    try:
        nodes.append(node := NodeProcess(["--uav", f"mavlink:udpin:127.0.0.1:{port}"], domain,
                                         tmp_path))  # fmt: skip
        peers.append(peer := Peer(domain))
        node.wait_for("50 Hz")  # (after the first MAVLink message)
        peer.until(lambda: peer.ugv.get_subscription_count() > 0, 30.0, "the node's UGV topic")
        # north 1, east 3: in the lab's frame (x east, y north) the UAV is at (3, 1), left
        _ugv_at_origin(peer, 1.5)
        left = peer.last_state()
        autopilot.ned, autopilot.message = (-1.0, 3.0, -1.5), "ATT_POS_MOCAP"
        n_before = peer.n_twists()
        _ugv_at_origin(peer, 1.5)
        right = peer.last_state()
        with peer._lock:
            late_twists = [w for _, _, w in peer.twists[n_before:]][-10:]
    finally:
        autopilot.close()
    assert node.interrupt() == 0
    assert (float(left["uav_x"]), float(left["uav_y"])) == (3.0, 1.0)
    assert (float(right["uav_x"]), float(right["uav_y"])) == (3.0, -1.0)
    assert left["uav_stale"] == "false" and right["faults"] == ""
    assert float(left["e_a"]) == pytest.approx(math.atan2(1.0, 3.0), abs=1e-9)
    assert float(right["e_a"]) == pytest.approx(-math.atan2(1.0, 3.0), abs=1e-9)
    assert late_twists and all(w < 0.0 for w in late_twists)  # it turns right, to the UAV


def _stream_poses(peer: Peer, seconds: float) -> None:
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        t = time.time()
        peer.uav.publish(pose_msg(t, 3.0, 1.0))
        peer.ugv.publish(pose_msg(t, 0.0, 0.0))
        time.sleep(PERIOD_S)


def test_follow_applies_a_newly_saved_version_within_a_second(tmp_path, domain, nodes, peers):  # noqa: F811
    server = ServerProcess(f"sqlite:///{tmp_path / 'library.db'}", tmp_path).start()
    try:
        nodes.append(node := NodeProcess(["--server", server.base_url, "--kb-id", "default",
                                          "--follow"], domain, tmp_path))  # fmt: skip
        peers.append(peer := Peer(domain))
        node.wait_for("50 Hz")
        peer.wait_matched()
        _stream_poses(peer, 1.0)
        before = peer.last_state()
        assert before["kb_version"] == "1" and before["faults"] == ""
        with httpx.Client(base_url=server.base_url, timeout=30) as c:
            got = c.get("/api/kbs/default")
            body = got.json()
            for row in body["rules"]:
                for rule in row:
                    rule["linear"]["kp"] = 0.123
            put = c.put("/api/kbs/default", json=body, headers={"If-Match": got.headers["etag"]})
            saved_at = time.monotonic()
            assert put.status_code == 200 and put.json()["version"] == 2
        end = saved_at + 3.0
        swapped_at = None
        while time.monotonic() < end and swapped_at is None:
            _stream_poses(peer, 0.05)
            with peer._lock:
                new = [(at, s) for at, s, _m, _l in peer.states
                       if s.get("kb_version") == "2"]  # fmt: skip
            if new:
                swapped_at, state = new[0]
        assert node.interrupt() == 0
    finally:
        server.stop()
    assert swapped_at is not None, "the new version was not taken:\n" + "".join(node.log)
    print(f"version 2 in force {swapped_at - saved_at:.3f} s after it was saved")
    assert swapped_at - saved_at < 1.0
    assert float(before["kp_l"]) != 0.123 and float(state["kp_l"]) == 0.123
    assert "default version 2" in state["kb"]
