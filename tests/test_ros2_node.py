"""`expertpid ros2` for real: the node in a child process, rclpy over Fast DDS in a ROS domain
of each test's own on localhost. The deterministic mode gives `expertpid run --trace`'s
commands; its recording is a ROS 2 bag the mcap reader opens with its schemas, and the flight
in it replays as a scenario; stale and non-finite poses stop the robot; Ctrl-C sends a zero
Twist; MAVLink drives the UAV; a parameter file from `expertpid export` runs as it is."""

from __future__ import annotations

import csv
import math
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from bag_support import read_bag
from ros_support import (  # noqa: F401  (fixtures)
    ROOT,
    NodeProcess,
    Peer,
    domain,
    free_udp_port,
    nodes,
    peers,
    pose_msg,
)

import kb
from app.ros2.frames import twist_of_command
from sim.engine import simulate
from sim.scenarios import RunSpec, build_case

pytestmark = pytest.mark.slow  # (nodes started in child processes)

T0_S = 1000.0  # the stamps of the poses sent: T0_S + the trace's t
WINDOW = 4  # poses sent ahead of the Twists received


def _cli(*args: str, cwd: Path) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "app.cli", *args], cwd=cwd,
                          capture_output=True, text=True, timeout=300)  # fmt: skip


def _read_csv(path: Path) -> dict[str, np.ndarray]:
    with open(path, newline="") as f:
        rows = list(csv.DictReader(f))
    return {k: np.array([float(r[k]) for r in rows]) for k in rows[0] if k != "rule_name"}


@pytest.fixture(scope="module")
def rear_run(tmp_path_factory: pytest.TempPathFactory) -> dict[str, object]:
    """`expertpid run --scenario rear --trace`, and the same run in this process (whose
    poses are exact: the CSV has ten digits)."""
    tmp = tmp_path_factory.mktemp("rear")
    out = _cli("run", "--scenario", "rear", "--trace", str(tmp / "rear.csv"), cwd=tmp)
    assert out.returncode == 0, out.stderr
    trace = _read_csv(tmp / "rear.csv")
    exact = simulate(build_case(RunSpec(), kb.default_document().to_table())).trace.columns
    for col in ("t", "x", "y", "yaw", "target_x", "target_y", "u_linear", "u_angular"):
        np.testing.assert_allclose(exact[col], trace[col], rtol=1e-9, atol=1e-9, err_msg=col)
    return {"trace": trace, "exact": exact, "dir": tmp}


@pytest.fixture(scope="module")
def deterministic_run(rear_run: dict[str, object]) -> dict[str, object]:
    """The node in deterministic mode, recording, fed the rear run's poses pair by pair."""
    import random

    from ros_support import ros_env  # noqa: F401  (the domain fixture is function-scoped)

    tmp: Path = rear_run["dir"]  # type: ignore[assignment]
    exact: dict[str, np.ndarray] = rear_run["exact"]  # type: ignore[assignment]
    d = random.randint(1, 200)
    bag = tmp / "node.mcap"
    node = NodeProcess(["--record", str(bag), "--ros-args", "-p", "deterministic:=true"], d, tmp)
    peer = Peer(d)
    try:
        node.wait_for("deterministic")
        peer.wait_matched()
        n = len(exact["t"])
        started = time.monotonic()
        for k in range(n):
            t = T0_S + float(exact["t"][k])
            peer.uav.publish(pose_msg(t, float(exact["target_x"][k]), float(exact["target_y"][k])))
            peer.ugv.publish(pose_msg(t, float(exact["x"][k]), float(exact["y"][k]),
                                      float(exact["yaw"][k])))  # fmt: skip
            peer.until(lambda k=k: _commands(peer) >= k + 1 - WINDOW, 30.0, f"Twist {k}")
        peer.until(lambda: _commands(peer) >= n, 30.0, "the last Twist")
        elapsed = time.monotonic() - started
        status = node.interrupt()
        twists = list(peer.twists)
    finally:
        peer.close()
        node.kill()
    return {"twists": twists, "status": status, "bag": bag, "elapsed_s": elapsed,
            "log": "".join(node.log)}  # fmt: skip


def _commands(peer: Peer) -> int:
    """Twists received that are commands (the watchdog's zero Twists, sent while no UGV pose
    comes, are not: no command of the rear run is exactly zero)."""
    with peer._lock:
        return sum(1 for _, v, w in peer.twists if (v, w) != (0.0, 0.0))


def test_deterministic_mode_gives_the_commands_of_run_trace(rear_run, deterministic_run):
    trace = rear_run["trace"]
    vehicle = RunSpec().vehicle
    commands = zip(trace["u_linear"], trace["u_angular"], strict=True)
    want = np.array([twist_of_command(ul, ua, vehicle) for ul, ua in commands])
    got = np.array([(v, w) for _, v, w in deterministic_run["twists"] if (v, w) != (0.0, 0.0)])
    assert got.shape == want.shape
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-9 * vehicle.command_scale)
    # and the commands themselves, in command units, at the same t (the recording's state)
    states = {}
    for _ns, _topic, _schema, msg in read_bag(deterministic_run["bag"],
                                               ["/expertpid_tracker/state"]):  # fmt: skip
        values = {kv.key: kv.value for kv in msg.status[0].values}
        if "u_linear" in values and float(values["t"]) >= T0_S:
            states[round((float(values["t"]) - T0_S) / 0.02)] = values
    assert sorted(states) == list(range(len(trace["t"])))
    for k, values in states.items():
        assert float(values["t"]) - T0_S == pytest.approx(trace["t"][k], abs=1e-6)
        assert abs(float(values["u_linear"]) - trace["u_linear"][k]) <= 1e-9
        assert abs(float(values["u_angular"]) - trace["u_angular"][k]) <= 1e-9
    assert deterministic_run["status"] == 0


def test_the_nodes_recording_is_a_ros2_bag_with_its_schemas(rear_run, deterministic_run):
    exact = rear_run["exact"]
    by_topic: dict[str, list] = {}
    schemas: dict[str, str] = {}
    for _ns, topic, schema, msg in read_bag(deterministic_run["bag"]):
        by_topic.setdefault(topic, []).append(msg)
        schemas[topic] = schema
    assert schemas == {
        "/uav/pose": "geometry_msgs/msg/PoseStamped",
        "/ugv/pose": "geometry_msgs/msg/PoseStamped",
        "/cmd_vel": "geometry_msgs/msg/Twist",
        "/expertpid_tracker/state": "diagnostic_msgs/msg/DiagnosticArray",
    }
    ugv = by_topic["/ugv/pose"]
    assert [p.pose.position.x for p in ugv] == list(exact["x"])
    assert ugv[5].header.stamp.sec == int(T0_S) and ugv[0].header.frame_id == "world"
    sent = [(v, w) for _, v, w in deterministic_run["twists"]]
    written = [(t.linear.x, t.angular.z) for t in by_topic["/cmd_vel"]]
    assert written[-1] == (0.0, 0.0)  # the zero Twist sent at Ctrl-C
    assert [c for c in written if c != (0.0, 0.0)] == [c for c in sent if c != (0.0, 0.0)]


def test_a_bags_flight_replayed_as_a_scenario_gives_the_same_uav_track(rear_run, deterministic_run):
    tmp: Path = rear_run["dir"]
    exact = rear_run["exact"]
    out = _cli("run", "--scenario", str(deterministic_run["bag"]), "--topic", "/uav/pose",
               "--trace", str(tmp / "replay.csv"), cwd=tmp)  # fmt: skip
    assert out.returncode == 0, out.stderr
    replay = _read_csv(tmp / "replay.csv")
    n = len(replay["t"])
    assert n == len(exact["t"]) - 1  # the flight ends at its last stamp, 19.98 s
    np.testing.assert_allclose(replay["t"], exact["t"][:n], atol=1e-12)
    np.testing.assert_allclose(replay["target_x"], exact["target_x"][:n], atol=1e-8)
    np.testing.assert_allclose(replay["target_y"], exact["target_y"][:n], atol=1e-8)


PERIOD_S = 0.02
STALE_S = 0.2


def _publish_for(peer: Peer, seconds: float, ugv: tuple[float, float, float] | None) -> None:
    """The UAV at (3, 1) and the UGV at `ugv` (None: not sent) at 50 Hz, stamped now."""
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        t = time.time()
        peer.uav.publish(pose_msg(t, 3.0, 1.0))
        if ugv is not None:
            peer.ugv.publish(pose_msg(t, *ugv))
        time.sleep(PERIOD_S)


@pytest.fixture(scope="module")
def timer_run(tmp_path_factory: pytest.TempPathFactory) -> dict[str, object]:
    """The node on its timer through: good poses, non-finite UGV poses, good ones, no UGV
    pose (stale), good ones, then SIGINT."""
    import random

    tmp = tmp_path_factory.mktemp("timer")
    d = random.randint(1, 200)
    bag = tmp / "timer.mcap"
    node = NodeProcess(["--record", str(bag)], d, tmp)
    peer = Peer(d)
    marks: dict[str, float] = {}
    try:
        node.wait_for("50 Hz")
        peer.wait_matched()
        _publish_for(peer, 1.0, (0.0, 0.0, 0.0))
        marks["nan"] = time.monotonic()
        _publish_for(peer, 0.5, (math.nan, 0.0, 0.0))
        marks["good"] = time.monotonic()
        _publish_for(peer, 0.5, (0.0, 0.0, 0.0))
        marks["stale"] = time.monotonic()
        _publish_for(peer, 0.6, None)
        marks["again"] = time.monotonic()
        _publish_for(peer, 0.5, (0.0, 0.0, 0.0))
        marks["sigint"] = time.monotonic()
        status = node.interrupt()
        time.sleep(0.3)
        twists = list(peer.twists)
    finally:
        peer.close()
        node.kill()
    return {"bag": bag, "twists": twists, "marks": marks, "status": status,
            "log": "".join(node.log)}  # fmt: skip


def _bag_events(bag: Path) -> list[tuple[int, str, object]]:
    """(log time ns, topic, message) in log-time order."""
    return [(ns, topic, msg) for ns, topic, _schema, msg in read_bag(bag)]


def test_a_non_finite_pose_gives_a_zero_twist_from_the_next_period(timer_run):
    events = _bag_events(timer_run["bag"])
    latest_ugv = None
    checked = 0
    for _ns, topic, msg in events:
        if topic == "/ugv/pose":
            latest_ugv = msg.pose.position.x
        elif topic == "/cmd_vel" and latest_ugv is not None and math.isnan(latest_ugv):
            assert (msg.linear.x, msg.angular.z) == (0.0, 0.0)
            checked += 1
    assert checked >= 15  # 0.5 s of non-finite poses at 50 Hz
    states = [m for _, topic, m in events if topic == "/expertpid_tracker/state"]
    reasons = {kv.value for s in states for kv in s.status[0].values if kv.key == "faults"}
    assert "ugv: pose is not finite" in reasons
    # the warning is throttled: not one per period
    assert 1 <= timer_run["log"].count("ugv: pose is not finite") <= 3


def _steps(events: list[tuple[int, str, object]]) -> list[tuple[int, tuple, dict, int | None]]:
    """Each control period of a recording: (log time, its Twist, its state's values, the log
    time of the last finite UGV pose before it, or None)."""
    out = []
    last_ugv: int | None = None
    twist: tuple | None = None
    for ns, topic, msg in events:
        if topic == "/ugv/pose":  # (a non-finite pose is the other test's)
            last_ugv = ns if math.isfinite(msg.pose.position.x) else None
        elif topic == "/cmd_vel":
            twist = (msg.linear.x, msg.angular.z)
        elif topic == "/expertpid_tracker/state" and twist is not None:
            out.append((ns, twist, {kv.key: kv.value for kv in msg.status[0].values}, last_ugv))
            twist = None
    return out


def test_a_pose_older_than_stale_after_s_gives_a_zero_twist(timer_run):
    stale_ages = []
    for ns, twist, state, last_ugv in _steps(_bag_events(timer_run["bag"])):
        if last_ugv is None:
            continue
        age = (ns - last_ugv) * 1e-9
        if age > STALE_S + 0.001:  # (the two times are taken microseconds apart)
            assert twist == (0.0, 0.0), f"a command {age:.3f} s after the last UGV pose"
            assert "ugv: pose is" in state["faults"] and "(stale after 0.2 s)" in state["faults"]
            stale_ages.append(age)
        elif age < STALE_S - 0.001 and "uav" not in state["faults"]:
            assert twist != (0.0, 0.0), f"a zero Twist {age:.3f} s after a good UGV pose"
    assert len(stale_ages) >= 10, "the UGV's pose was never stale"
    # the first zero Twist: one control period after the pose turned stale (a late timer
    # callback on a loaded machine adds to it)
    print(f"first zero Twist {stale_ages[0]:.3f} s after the last UGV pose")
    assert stale_ages[0] <= STALE_S + PERIOD_S + 0.1


def test_the_node_tracks_again_when_the_poses_come_back(timer_run):
    marks = timer_run["marks"]
    twists = timer_run["twists"]
    late = [(v, w) for at, v, w in twists if marks["again"] + 0.2 < at < marks["sigint"]]
    assert late and all(v > 0.0 for v, _ in late)  # the UAV is ahead: forward


def test_ctrl_c_publishes_one_zero_twist_before_the_node_exits(timer_run):
    marks = timer_run["marks"]
    twists = timer_run["twists"]
    assert timer_run["status"] == 0
    before = [(v, w) for at, v, w in twists if at < marks["sigint"]]
    after = [(v, w) for at, v, w in twists if at >= marks["sigint"]]
    assert before[-1] != (0.0, 0.0)
    assert after and after[-1] == (0.0, 0.0)
