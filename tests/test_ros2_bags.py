"""ROS 2 bags as recorded flights, without the ROS 2 extra: a bag's PoseStamped or Odometry
topic gives the same flight as the CSV of the same samples (the command line, a live session's
upload, tuning); a bag without the topic, or with it of another type, is one message (exit 2,
or 422); a live session's run log as a ROS 2 bag opens in the mcap ROS 2 reader."""

from __future__ import annotations

import io
import json
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from bag_support import read_bag, run_cli
from mcap_ros2.writer import Writer

import kb
from app.ros2 import msgdefs
from app.ros2.bags import BagWriter
from sim.target import parse_trajectory_csv

ROOT = Path(__file__).resolve().parent.parent
SAMPLES = [(0.0, 1.0, 0.0, 2.0), (0.5, 1.5, 0.25, 2.0), (1.25, 2.0, 1.0, 2.5), (3.0, 0.5, 2.0, 3.0)]
T0_NS = 1_700_000_000_123_456_789


def _pose_bag(topic: str = "/uav/pose") -> bytes:
    buf = io.BytesIO()
    w = BagWriter(buf)
    for t, x, y, z in SAMPLES:
        ns = T0_NS + round(t * 1e9)
        w.pose(topic, ns + 5_000_000, x, y, z, 0.3, stamp_ns=ns)  # logged 5 ms after its stamp
        w.twist("/cmd_vel", ns, 0.1, 0.0)
    w.finish()
    return buf.getvalue()


def _odometry_bag(topic: str) -> bytes:
    """Odometry written by mcap-ros2-support's own writer, from ROS 2's .msg text."""
    buf = io.BytesIO()
    w = Writer(buf)
    schema = w.register_msgdef(msgdefs.ODOMETRY, msgdefs.definition(msgdefs.ODOMETRY))
    for t, x, y, z in SAMPLES:
        ns = T0_NS + round(t * 1e9)
        msg: dict[str, Any] = {
            "header": {"stamp": {"sec": ns // 10**9, "nanosec": ns % 10**9}, "frame_id": "odom"},
            "child_frame_id": "base_link",
            "pose": {"pose": {"position": {"x": x, "y": y, "z": z},
                              "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}},
                     "covariance": [0.0] * 36},
            "twist": {"twist": {"linear": {"x": 0.0, "y": 0.0, "z": 0.0},
                                "angular": {"x": 0.0, "y": 0.0, "z": 0.0}},
                      "covariance": [0.0] * 36},
        }  # fmt: skip
        w.write_message(topic, schema, msg, log_time=ns, publish_time=ns)
    w.finish()
    return buf.getvalue()


def _csv_trace(tmp: Path, scenario: str, *extra: str) -> str:
    out = run_cli("run", "--scenario", scenario, *extra, "--trace", str(tmp / "t.csv"), cwd=tmp)
    assert out.returncode == 0, out.stderr
    return (tmp / "t.csv").read_text()


CSV = "t,x,y,z\n" + "".join(f"{t!r},{x!r},{y!r},{z!r}\n" for t, x, y, z in SAMPLES)


@pytest.mark.parametrize("kind", ["PoseStamped", "Odometry"])
def test_a_bags_flight_runs_as_the_csv_of_its_samples(tmp_path, kind):
    bag = _pose_bag() if kind == "PoseStamped" else _odometry_bag("/uav/odom")
    (tmp_path / "flight.mcap").write_bytes(bag)
    (tmp_path / "flight.csv").write_text(CSV)
    want = _csv_trace(tmp_path, "flight.csv")
    topic = "/uav/pose" if kind == "PoseStamped" else "/uav/odom"
    assert _csv_trace(tmp_path, "flight.mcap", "--topic", topic) == want
    # without --topic: /uav/pose, or the bag's only pose topic
    assert _csv_trace(tmp_path, "flight.mcap") == want
    spec = parse_trajectory_csv(CSV, "flight.csv")
    from app.flights import parse_flight

    got = parse_flight(bag, "flight.mcap")
    assert spec.table is not None and got.table is not None
    np.testing.assert_array_equal(got.table, spec.table)


def test_a_bag_without_the_topic_is_one_message(tmp_path):
    (tmp_path / "b.mcap").write_bytes(_pose_bag("/drone/pose"))
    out = run_cli("run", "--scenario", "b.mcap", "--topic", "/uav/pose", cwd=tmp_path)
    assert out.returncode == 2 and out.stdout == ""
    assert out.stderr == (
        "expertpid: error: b.mcap: no topic '/uav/pose' in the bag; its topics: /cmd_vel "
        "(geometry_msgs/msg/Twist), /drone/pose (geometry_msgs/msg/PoseStamped)\n"
    )
    out = run_cli("run", "--scenario", "b.mcap", "--topic", "/cmd_vel", cwd=tmp_path)
    assert out.returncode == 2
    assert out.stderr == (
        "expertpid: error: b.mcap: topic /cmd_vel is geometry_msgs/msg/Twist; a flight is read "
        "from geometry_msgs/msg/PoseStamped or nav_msgs/msg/Odometry\n"
    )
    (tmp_path / "cut.mcap").write_bytes(_pose_bag()[:-200][:60])
    out = run_cli("run", "--scenario", "cut.mcap", cwd=tmp_path)
    assert out.returncode == 2 and out.stderr.count("\n") == 1 and "cut.mcap" in out.stderr
    out = run_cli("run", "--scenario", "rear", "--topic", "/uav/pose", cwd=tmp_path)
    assert out.returncode == 2 and "--topic" in out.stderr and "Traceback" not in out.stderr


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory):
    from live_support import LiveServer

    with LiveServer(tmp_path_factory.mktemp("bags"), max_sessions=4) as srv:
        yield srv


@pytest.mark.slow
def test_a_session_takes_a_bag_upload_and_gives_its_run_log_as_a_ros2_bag(server):
    with server.client() as http:
        sid = http.post("/api/sessions", json={}).json()["id"]
        try:
            bad = http.put(f"/api/sessions/{sid}/scenario?name=f.mcap&topic=/nope",
                           content=_pose_bag())  # fmt: skip
            assert bad.status_code == 422
            assert bad.json()["problems"][0].startswith("f.mcap: no topic '/nope' in the bag")
            r = http.put(f"/api/sessions/{sid}/scenario?name=f.mcap&topic=/uav/pose",
                         content=_pose_bag())  # fmt: skip
            assert r.status_code == 200 and r.json()["settings"]["scenario"] == "f.mcap"
            target = server.manager.sessions[sid].uploaded
            assert target.table is not None
            np.testing.assert_array_equal(target.table,
                                          parse_trajectory_csv(CSV, "f.csv").table)  # fmt: skip
            http.post(f"/api/sessions/{sid}/start")
            deadline = time.monotonic() + 30
            while len(http.get(f"/api/sessions/{sid}/log.csv").text.splitlines()) < 20:
                assert time.monotonic() < deadline
            http.post(f"/api/sessions/{sid}/pause")
            rows = http.get(f"/api/sessions/{sid}/log.csv").text.splitlines()
            log = http.get(f"/api/sessions/{sid}/log.mcap?profile=ros2")
            assert log.status_code == 200
        finally:
            http.delete(f"/api/sessions/{sid}")
    messages = read_bag(log.content)
    schemas = {topic: schema for _ns, topic, schema, _m in messages}
    assert schemas == {"/ugv/pose": msgdefs.POSE_STAMPED, "/uav/pose": msgdefs.POSE_STAMPED,
                       "/cmd_vel": msgdefs.TWIST,
                       "/expertpid_tracker/state": msgdefs.DIAGNOSTIC_ARRAY}  # fmt: skip
    ugv = [m for _ns, topic, _s, m in messages if topic == "/ugv/pose"]
    header = rows[0].split(",")
    last = dict(zip(header, rows[len(ugv)].split(","), strict=False))
    assert len(ugv) == len(rows) - 1
    assert ugv[-1].pose.position.x == pytest.approx(float(last["x"]), rel=1e-9)


def test_tuning_reads_a_bags_flight_as_the_csv_of_its_samples(tmp_path, monkeypatch):
    from app.tune.search import TuneSpec, search_cases

    (tmp_path / "flight.mcap").write_bytes(_pose_bag())
    (tmp_path / "flight.csv").write_text(CSV)
    monkeypatch.chdir(tmp_path)
    table = kb.default_document().to_table()
    spec = TuneSpec(scenarios=("flight.mcap", "flight.csv"), seeds=1, budget=2)
    spec.validate()
    (bag_case, csv_case), labels = search_cases(spec, table, "expert-smooth")
    assert labels == [("flight.mcap", 0), ("flight.csv", 0)]
    assert bag_case.target.table is not None and csv_case.target.table is not None
    np.testing.assert_array_equal(bag_case.target.table, csv_case.target.table)
    assert bag_case.duration_s == csv_case.duration_s == SAMPLES[-1][0]


def test_bench_ros2_prints_its_figures_against_their_references(capsys):
    from app.ros2.bench import main as bench

    assert bench(["--periods", "20", "--messages", "200", "--repeat", "1", "--json"]) == 0
    figures = json.loads(capsys.readouterr().out)
    c, b = figures["control_step"], figures["bag_reading"]
    assert c["periods"] == 20 and b["messages"] == 200
    assert c["ratio"] == pytest.approx(c["node_step_us"] / c["engine_period_us"])
    assert c["share_of_period"] == pytest.approx(c["node_step_us"] * 1e-6 / 0.02)
    assert b["vs_decoder"] == pytest.approx(b["read_flight_msg_per_s"] / b["decoder_msg_per_s"])
