"""Shared by the ROS 2 tests: each test in a ROS domain of its own on localhost only, the node
`expertpid ros2` in a child process (stopped with SIGINT), and a peer node in the test process
(rclpy with its own context, spun on a thread) that publishes poses and records what the node
publishes."""

from __future__ import annotations

import contextlib
import math
import os
import queue
import random
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest

ROOT = Path(__file__).resolve().parent.parent
NODE_START_TIMEOUT_S = 300.0  # (a cold numba cache compiles the step first)

if os.environ.get("EXPERTPID_REQUIRE_ROS"):  # CI: a missing extra fails, never skips
    import rclpy
else:
    rclpy = pytest.importorskip("rclpy", reason="the ROS 2 extra (pip install -e '.[dev,ros]')")

from diagnostic_msgs.msg import DiagnosticArray  # noqa: E402
from geometry_msgs.msg import PoseStamped, Twist  # noqa: E402
from rclpy.context import Context  # noqa: E402
from rclpy.executors import SingleThreadedExecutor  # noqa: E402
from rclpy.node import Node  # noqa: E402
from rclpy.qos import QoSProfile, ReliabilityPolicy  # noqa: E402


def ros_env(domain: int) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if not k.startswith("EXPERTPID_")}
    env.update(ROS_DOMAIN_ID=str(domain), ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST",
               PYTHONUNBUFFERED="1")  # fmt: skip
    return env


@pytest.fixture
def domain(monkeypatch: pytest.MonkeyPatch) -> int:
    """A random ROS_DOMAIN_ID for this test, discovery on localhost only."""
    d = random.randint(1, 200)
    monkeypatch.setenv("ROS_DOMAIN_ID", str(d))
    monkeypatch.setenv("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    return d


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def free_tcp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class NodeProcess:
    """`expertpid ros2 ARGS` in a child process; its stderr collected line by line."""

    def __init__(self, args: list[str], domain: int, cwd: Path) -> None:
        self.args = args
        self.lines: queue.Queue[str | None] = queue.Queue()
        self.log: list[str] = []
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "app.cli", "ros2", *args],
            cwd=cwd, env=ros_env(domain), stdin=subprocess.DEVNULL,
            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
        )  # fmt: skip
        stderr = self.proc.stderr
        assert stderr is not None

        def drain() -> None:
            for line in stderr:
                self.log.append(line)
                self.lines.put(line)
            self.lines.put(None)

        threading.Thread(target=drain, daemon=True).start()

    def wait_for(self, text: str, timeout_s: float = NODE_START_TIMEOUT_S) -> str:
        deadline = time.monotonic() + timeout_s
        while True:
            try:
                line = self.lines.get(timeout=max(0.01, deadline - time.monotonic()))
            except queue.Empty:
                raise AssertionError(f"no {text!r} from the node:\n" + "".join(self.log)) from None
            if line is None:
                self.proc.wait()
                raise AssertionError(f"the node exited ({self.proc.returncode}) before "
                                     f"{text!r}:\n" + "".join(self.log))  # fmt: skip
            if text in line:
                return line

    def interrupt(self, timeout_s: float = 30.0) -> int:
        """SIGINT, as Ctrl-C; the exit status."""
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)
        return self.proc.wait(timeout=timeout_s)

    def kill(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait()

    def stderr(self) -> str:
        self.proc.wait(timeout=30)
        time.sleep(0.05)
        return "".join(self.log)


@pytest.fixture
def nodes(tmp_path: Path) -> Iterator[list[NodeProcess]]:
    started: list[NodeProcess] = []
    yield started
    for n in started:
        n.kill()


def pose_msg(t_s: float, x: float, y: float, yaw: float = 0.0, z: float = 0.0) -> Any:
    m = PoseStamped()
    ns = round(t_s * 1e9)
    m.header.stamp.sec, m.header.stamp.nanosec = ns // 1_000_000_000, ns % 1_000_000_000
    m.header.frame_id = "world"
    m.pose.position.x, m.pose.position.y, m.pose.position.z = x, y, z
    m.pose.orientation.z, m.pose.orientation.w = math.sin(yaw / 2.0), math.cos(yaw / 2.0)
    return m


RELIABLE = QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE)


class Peer:
    """The test's side of the wire: publishes the UAV's and the UGV's poses, records the
    Twists and the states the node publishes (with their arrival times)."""

    def __init__(self, domain: int, name: str = "peer", qos: Any = RELIABLE,
                 state_topic: str = "/expertpid_tracker/state") -> None:  # fmt: skip
        self.context = Context()
        rclpy.init(context=self.context, domain_id=domain)
        self.node = Node(name, context=self.context)
        self.uav = self.node.create_publisher(PoseStamped, "/uav/pose", qos)
        self.ugv = self.node.create_publisher(PoseStamped, "/ugv/pose", qos)
        self.twists: list[tuple[float, float, float]] = []  # (arrival, linear.x, angular.z)
        self.states: list[tuple[float, dict[str, str], str, int]] = []
        self._lock = threading.Lock()
        self.node.create_subscription(Twist, "/cmd_vel", self._on_twist, qos)
        self.node.create_subscription(DiagnosticArray, state_topic, self._on_state, 10)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        self.thread = threading.Thread(target=self._spin, daemon=True)
        self.thread.start()

    def _spin(self) -> None:
        with contextlib.suppress(Exception):  # the context shut down under it
            self.executor.spin()

    def _on_twist(self, m: Any) -> None:
        with self._lock:
            self.twists.append((time.monotonic(), m.linear.x, m.angular.z))

    def _on_state(self, m: Any) -> None:
        st = m.status[0]
        with self._lock:
            self.states.append((time.monotonic(), {kv.key: kv.value for kv in st.values},
                                st.message, st.level[0]))  # fmt: skip

    def n_twists(self) -> int:
        with self._lock:
            return len(self.twists)

    def wait_matched(self, timeout_s: float = 30.0) -> None:
        """Until the node subscribes to both poses and publishes Twists to us."""
        self.until(lambda: self.uav.get_subscription_count() > 0
                   and self.ugv.get_subscription_count() > 0
                   and self.node.count_publishers("/cmd_vel") > 0, timeout_s,
                   "discovery of the node")  # fmt: skip

    def until(self, ok: Callable[[], bool], timeout_s: float, what: str) -> None:
        deadline = time.monotonic() + timeout_s
        while not ok():
            if time.monotonic() > deadline:
                raise AssertionError(f"timed out waiting for {what}")
            time.sleep(0.002)

    def last_state(self) -> dict[str, str]:
        with self._lock:
            return dict(self.states[-1][1]) if self.states else {}

    def close(self) -> None:
        self.executor.shutdown(timeout_sec=2.0)
        self.node.destroy_node()
        rclpy.shutdown(context=self.context)
        self.thread.join(timeout=5.0)


@pytest.fixture
def peers(domain: int) -> Iterator[list[Peer]]:
    made: list[Peer] = []
    yield made
    for p in made:
        p.close()
