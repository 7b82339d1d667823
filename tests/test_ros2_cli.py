"""`expertpid ros2` and `expertpid export` at their edges: without the extra one line says which
to install; an unreachable server or MAVLink endpoint, a topic used with another type, a bad
parameter: one message, exit 2. A parameter file from `expertpid export` runs as it is: the
node's commands are those of the exported knowledge base."""

from __future__ import annotations

import json
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import pytest
import yaml
from bag_support import run_cli
from ros_support import (  # noqa: F401  (fixtures)
    NODE_START_TIMEOUT_S,
    RELIABLE,
    ROOT,
    NodeProcess,
    Peer,
    domain,
    free_tcp_port,
    free_udp_port,
    nodes,
    peers,
    pose_msg,
)

import kb
from app.ros2 import EXTRA_HINT
from app.ros2.frames import twist_of_command
from app.ros2.tracker import PoseSample, Tracker
from kb.document import dump_document
from kb.store import KnowledgeBaseStore
from sim.scenarios import RunSpec

pytestmark = pytest.mark.slow  # (nodes started in child processes)

WITHOUT_ROS = (
    "import sys\n"
    "for name in ('rclpy', 'geometry_msgs', 'nav_msgs', 'diagnostic_msgs', 'pymavlink'):\n"
    "    sys.modules[name] = None  # as if the extra were not installed\n"
    "from app.cli import main\n"
    "raise SystemExit(main(sys.argv[1:]))\n"
)


def _without_ros(*args: str, cwd: Path) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-c", WITHOUT_ROS, *args], cwd=cwd,
                          capture_output=True, text=True, timeout=600)  # fmt: skip


def test_without_the_extra_ros2_says_in_one_line_which_extra_to_install(tmp_path):
    out = _without_ros("ros2", cwd=tmp_path)
    assert out.returncode == 2 and out.stdout == ""
    assert out.stderr.count("\n") == 1 and EXTRA_HINT in out.stderr
    assert "pip install -e '.[dev,ros]'" in out.stderr
    # the rest of the lab runs without it
    ok = _without_ros("run", "--scenario", "rear", "--duration", "1", "--json", cwd=tmp_path)
    assert ok.returncode == 0, ok.stderr
    assert json.loads(ok.stdout)["duration_s"] == 1.0


def test_an_unreachable_server_is_one_message(tmp_path):
    port = free_tcp_port()
    out = run_cli(
        "ros2", "--server", f"http://127.0.0.1:{port}", "--kb-id", "default", cwd=tmp_path
    )
    assert out.returncode == 2
    assert out.stderr.startswith(
        f"expertpid: error: cannot reach the server http://127.0.0.1:{port}"
    )
    assert out.stderr.count("\n") == 1
    out = run_cli("export", "--kb", "default", "--server", f"http://127.0.0.1:{port}", cwd=tmp_path)
    assert out.returncode == 2 and "cannot reach the server" in out.stderr
    out = run_cli("ros2", "--kb-id", "default", cwd=tmp_path)
    assert out.returncode == 2 and "--server URL" in out.stderr


def _one_error(node: NodeProcess) -> str:
    status = node.proc.wait(timeout=NODE_START_TIMEOUT_S)
    errors = [line for line in node.stderr().splitlines() if line.startswith("expertpid: error:")]
    assert status == 2 and len(errors) == 1, node.stderr()
    assert "Traceback" not in node.stderr()
    return errors[0]


def test_an_unreachable_mavlink_endpoint_is_one_message(tmp_path, domain, nodes):  # noqa: F811
    port = free_udp_port()
    endpoint = f"mavlink:udpin:127.0.0.1:{port}"
    args = ["--uav", endpoint, "--ros-args", "-p", "mavlink_timeout_s:=1.0"]
    nodes.append(node := NodeProcess(args, domain, tmp_path))
    assert _one_error(node) == (
        f"expertpid: error: --uav mavlink:udpin:127.0.0.1:{port}: no MAVLink message within "
        "1 s (is the autopilot sending to this address?)"
    )
    nodes.append(node := NodeProcess(["--uav", "mavlink:udpin:nowhere"], domain, tmp_path))
    assert "use mavlink:udpin:HOST:PORT" in _one_error(node)


def test_a_topic_used_with_another_type_is_one_message(tmp_path, domain, nodes):  # noqa: F811
    import rclpy
    from nav_msgs.msg import Odometry
    from rclpy.context import Context
    from rclpy.node import Node

    context = Context()
    rclpy.init(context=context, domain_id=domain)
    other = Node("mocap", context=context)
    try:
        other.create_publisher(Odometry, "/ugv/pose", 10)
        nodes.append(node := NodeProcess([], domain, tmp_path))
        assert _one_error(node) == (
            "expertpid: error: topic /ugv/pose is nav_msgs/msg/Odometry at node /mocap; "
            "this node uses it as geometry_msgs/msg/PoseStamped"
        )
    finally:
        other.destroy_node()
        rclpy.shutdown(context=context)


def test_a_bad_parameter_is_one_message(tmp_path, domain, nodes):  # noqa: F811
    args = ["--ros-args", "-p", "control_rate_hz:=0.0", "-p", "cmd_vel_topic:=bad topic!"]
    nodes.append(node := NodeProcess(args, domain, tmp_path))
    line = _one_error(node)
    assert line.startswith("expertpid: error: parameters: control_rate_hz: must be in [1, 1000]")


def _stored_kb(tmp_path: Path) -> tuple[str, str, kb.KnowledgeBaseDocument]:
    """A library (SQLite) holding a knowledge base with other gains than Table 1's."""
    body = kb.default_document().model_dump(mode="json")
    body["name"] = "for the robot"
    for row in body["rules"]:
        for rule in row:
            rule["linear"]["kp"] *= 0.5
            rule["angular"]["kp"] *= 1.5
    doc = kb.document.validate_document(body, "robot")
    url = f"sqlite:///{tmp_path / 'library.db'}"
    store = KnowledgeBaseStore(url)
    store.migrate()
    kb_id = store.create(doc).id
    store.close()
    return url, kb_id, doc


def _odometry(t_s: float, x: float, y: float, yaw: float) -> Any:
    from nav_msgs.msg import Odometry

    m = Odometry()
    p = pose_msg(t_s, x, y, yaw)
    m.header, m.child_frame_id, m.pose.pose = p.header, "base_link", p.pose
    return m


def test_an_exported_parameter_file_runs_the_exported_knowledge_base(
    tmp_path,
    domain,  # noqa: F811
    nodes,  # noqa: F811
    peers,  # noqa: F811
):
    url, kb_id, doc = _stored_kb(tmp_path)
    out = run_cli("export", "--kb", kb_id, "--db", url, "--format", "ros2-params", "-o", "p.yaml",
               cwd=tmp_path)  # fmt: skip
    assert out.returncode == 0, out.stderr
    params = yaml.safe_load((tmp_path / "p.yaml").read_text())["expertpid_tracker"]
    kb_json = params["ros__parameters"]["kb_json"]
    assert kb_json == dump_document(doc) and params["ros__parameters"]["control_rate_hz"] == 50.0
    missing = run_cli("export", "--kb", "nope", "--db", url, cwd=tmp_path)
    assert missing.returncode == 2 and missing.stderr.startswith("expertpid: error: --kb: ")
    # (and the UGV's pose from nav_msgs/Odometry, as a wheel-odometry or mocap driver gives it)
    args = ["--ros-args", "--params-file", "p.yaml", "-p", "deterministic:=true",
            "-p", "ugv_odom_topic:=/ugv/odom"]  # fmt: skip
    nodes.append(node := NodeProcess(args, domain, tmp_path))
    peers.append(peer := Peer(domain))
    from nav_msgs.msg import Odometry

    odom = peer.node.create_publisher(Odometry, "/ugv/odom", RELIABLE)
    node.wait_for("deterministic")
    peer.until(lambda: odom.get_subscription_count() > 0 and peer.uav.get_subscription_count() > 0
               and peer.node.count_publishers("/cmd_vel") > 0, 30.0, "the node")  # fmt: skip
    ugv, uav = (0.2, -0.1, 0.3), (3.0, 1.0)
    n = 5
    for k in range(n):
        t = 100.0 + 0.02 * k
        peer.uav.publish(pose_msg(t, *uav))
        odom.publish(_odometry(t, *ugv))
        time.sleep(0.05)
    peer.until(lambda: sum(1 for _, v, _w in peer.twists if v != 0.0) >= n, 30.0, "the Twists")
    assert node.interrupt() == 0
    got = [(v, w) for _, v, w in peer.twists if (v, w) != (0.0, 0.0)][:n]
    want_tracker = Tracker(RunSpec(), doc.to_table())
    table1 = Tracker(RunSpec(), kb.default_document().to_table())
    vehicle = RunSpec().vehicle
    for k in range(n):
        p_ugv = PoseSample(*ugv, stamp_ns=k)
        p_uav = PoseSample(*uav, stamp_ns=k)
        step = want_tracker.step(p_ugv, p_uav)
        other = table1.step(p_ugv, p_uav)
        assert got[k] == pytest.approx(twist_of_command(step.u_linear, step.u_angular, vehicle),
                                       abs=1e-12)  # fmt: skip
        assert got[k] != pytest.approx((other.linear_m_s, other.angular_rad_s), abs=1e-6)
    assert f"{kb_id} version 1" in node.stderr()
