"""The ROS 2 node `expertpid_tracker` (rclpy, the `ros` extra): the UAV's and the UGV's poses
in, velocity commands out at the control rate, computed by `app.ros2.tracker` (the engine's own
step), with the safety rules there; the state at a low rate; Ctrl-C publishes one zero Twist
before the node exits.

Threads: rclpy's executor runs every callback (poses, timers) on the main thread, the only one
that touches the tracker; the MAVLink reader and the knowledge-base follower run on their own
and hand over their latest value under a lock, taken between two control periods.
"""

from __future__ import annotations

import signal
import threading
import time
from dataclasses import dataclass
from typing import Any

import rclpy
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from geometry_msgs.msg import PoseStamped, Twist
from nav_msgs.msg import Odometry
from rcl_interfaces.msg import ParameterDescriptor
from rclpy.duration import Duration
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from rclpy.qos import QoSProfile, ReliabilityPolicy, qos_profile_sensor_data

from app.ros2 import bags
from app.ros2.bags import ERROR, OK, WARN, BagWriter, number, pose_of, record_values, stamp_ns
from app.ros2.library import Follower, Knowledge, LibraryClient, from_json
from app.ros2.mavlink import MavlinkError, MavlinkUav
from app.ros2.params import NODE_NAME, PARAMS, NodeSettings, SettingsError, node_settings
from app.ros2.tracker import Lockstep, PoseSample, Step, Supervisor, Tracker

TYPE_NAMES = {PoseStamped: "geometry_msgs/msg/PoseStamped", Odometry: "nav_msgs/msg/Odometry",
              Twist: "geometry_msgs/msg/Twist",
              DiagnosticArray: "diagnostic_msgs/msg/DiagnosticArray"}  # fmt: skip
WARN_EVERY_S = 1.0
GRAPH_CHECK_S = 1.0
SPIN_S = 0.05


class NodeFailed(Exception):
    """A fault the node cannot run with (a bad parameter, a topic of another type...)."""


@dataclass
class Inputs:
    """What the command line gives the node beyond its ROS arguments."""

    ros_args: list[str]
    knowledge: Knowledge | None = None
    follow: LibraryClient | None = None
    uav: str | None = None
    record: str | None = None


def _coerce(default: Any, value: Any) -> Any:
    """A parameter's value in its default's type (1 for a float parameter is 1.0)."""
    if isinstance(default, bool):
        return bool(value)
    if isinstance(default, float) and isinstance(value, int | float):
        return float(value)
    if isinstance(default, list) and isinstance(value, list | tuple):
        return [float(v) for v in value]
    return value


class TrackerNode:
    """The node and what it holds: tracker, publishers, subscriptions, recorder."""

    def __init__(self, inputs: Inputs) -> None:
        self.node = Node(NODE_NAME)
        self.log = self.node.get_logger()
        self.fatal: str | None = None
        self.recorder: BagWriter | None = None
        self.mav: MavlinkUav | None = None
        self.follower: Follower | None = None
        self._swap_lock = threading.Lock()
        self._swap: Knowledge | None = None
        self._follow_notes: list[str] = []
        self.settings = self._settings(inputs)
        s = self.settings
        knowledge = inputs.knowledge or self._param_knowledge()
        self.knowledge = knowledge
        self.tracker = Tracker(s.spec, knowledge.document.to_table(), knowledge.label)
        self.supervisor = Supervisor(self.tracker, s.stale_after_s)
        self.lockstep = Lockstep(self.tracker, s.stale_after_s) if s.deterministic else None
        self.steps = 0
        self.last: Step | None = None
        self.last_step_wall = time.monotonic()
        self.zero_sent = False
        self._fault_text = ""
        self._state_due = False  # a state at the next period (the first of a new version)
        self._make_topics()
        if s.uav:
            self.mav = MavlinkUav(s.uav, s.mavlink_timeout_s)
            try:
                self.mav.open()
            except MavlinkError as exc:
                self.node.destroy_node()
                raise NodeFailed(str(exc)) from None
            self.log.info(f"UAV position from MAVLink {s.uav.removeprefix('mavlink:')}")
        record = inputs.record or s.record
        if record:
            try:
                self.recorder = BagWriter(record, max_bytes=int(s.record_max_mb * (1 << 20)))
            except OSError as exc:
                if self.mav is not None:
                    self.mav.close()
                self.node.destroy_node()
                raise NodeFailed(f"record: cannot write {record}: {exc.strerror}") from None
        if inputs.follow is not None:
            self.follower = Follower(inputs.follow, knowledge, self._new_knowledge,
                                     self._follow_note).start()  # fmt: skip
        period = self.tracker.dt_s
        if self.lockstep is None:
            self.node.create_timer(period, self._on_tick)
        else:
            self.node.create_timer(period, self._on_watchdog)
        self.node.create_timer(1.0 / s.state_rate_hz, self._publish_state)
        self.node.create_timer(GRAPH_CHECK_S, self._check_graph)
        mode = "deterministic (a step per UGV pose)" if self.lockstep else f"{1 / period:g} Hz"
        self.log.info(f"{knowledge.label}: controller {s.controller}, {mode}, commands on "
                      f"{self.cmd_pub.topic_name}")  # fmt: skip

    # --- setup ------------------------------------------------------------------------------

    def _settings(self, inputs: Inputs) -> NodeSettings:
        values = {}
        for p in PARAMS:
            desc = ParameterDescriptor(description=p.description, dynamic_typing=True)
            value = self.node.declare_parameter(p.name, p.default, desc).value
            values[p.name] = _coerce(p.default, value)
        if inputs.uav:
            values["uav"] = inputs.uav
        try:
            return node_settings(values)
        except SettingsError as exc:
            raise NodeFailed("parameters: " + "; ".join(exc.problems)) from None

    def _param_knowledge(self) -> Knowledge:
        import kb
        from app.ros2.library import LibraryError

        text = self.settings.kb_json
        if not text:
            return Knowledge(kb.default_document(), "Table 1 (the default knowledge base)")
        try:
            return from_json(text, self.settings.kb_label)
        except LibraryError as exc:
            raise NodeFailed(f"kb_json: {exc}") from None

    def _make_topics(self) -> None:
        s = self.settings
        n = self.node
        if s.deterministic:
            pose_qos: Any = QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE)
            cmd_qos: Any = QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE)
        else:
            pose_qos, cmd_qos = qos_profile_sensor_data, QoSProfile(depth=10)
        self.expected: list[tuple[str, str]] = []
        ugv_type, ugv_topic = (Odometry, s.ugv_odom_topic) if s.ugv_odom_topic else (
            PoseStamped, s.ugv_pose_topic)  # fmt: skip
        try:
            sub = n.create_subscription(ugv_type, ugv_topic, self._on_ugv, pose_qos)
            self.expected.append((sub.topic_name, TYPE_NAMES[ugv_type]))
            if not s.uav:
                uav_type, uav_topic = (Odometry, s.uav_odom_topic) if s.uav_odom_topic else (
                    PoseStamped, s.uav_pose_topic)  # fmt: skip
                sub = n.create_subscription(uav_type, uav_topic, self._on_uav, pose_qos)
                self.expected.append((sub.topic_name, TYPE_NAMES[uav_type]))
            self.cmd_pub = n.create_publisher(Twist, s.cmd_vel_topic, cmd_qos)
            self.state_pub = n.create_publisher(DiagnosticArray, s.state_topic, 10)
        except Exception as exc:  # rclpy's invalid-name exceptions have no common base
            raise NodeFailed(f"topics: {exc}") from None
        self.expected.append((self.cmd_pub.topic_name, TYPE_NAMES[Twist]))
        self.expected.append((self.state_pub.topic_name, TYPE_NAMES[DiagnosticArray]))
        self.topics = {"ugv": ugv_topic, "uav": s.uav_pose_topic if s.uav else (
            s.uav_odom_topic or s.uav_pose_topic)}  # fmt: skip

    # --- inputs -----------------------------------------------------------------------------

    def _now_ns(self) -> int:
        return int(self.node.get_clock().now().nanoseconds)

    def _sample(self, msg: Any) -> tuple[PoseSample, int]:
        """The pose and its log time [ns], read at the instant it is taken as arrived, so that
        a recording's ages are the ages the staleness rule saw."""
        x, y, z, yaw = pose_of(msg)
        log_ns = self._now_ns()
        return PoseSample(x, y, yaw, z, stamp_ns(msg), time.monotonic()), log_ns

    def _record_pose(self, which: str, p: PoseSample, frame_id: str = "world",
                     log_ns: int | None = None) -> None:  # fmt: skip
        if self.recorder is not None:
            ns = self._now_ns() if log_ns is None else log_ns
            self.recorder.pose(self.topics[which], ns, p.x, p.y, p.z, p.yaw,
                               frame_id, p.stamp_ns)  # fmt: skip

    def _on_ugv(self, msg: Any) -> None:
        p, log_ns = self._sample(msg)
        self._record_pose("ugv", p, msg.header.frame_id, log_ns)
        self.supervisor.ugv = p
        if self.lockstep is not None:
            self._apply_swap()
            for step in self.lockstep.on_ugv(p):
                self._publish(step)

    def _on_uav(self, msg: Any) -> None:
        p, log_ns = self._sample(msg)
        self._record_pose("uav", p, msg.header.frame_id, log_ns)
        self.supervisor.uav = p
        if self.lockstep is not None:
            for step in self.lockstep.on_uav(p):
                self._publish(step)

    def _new_knowledge(self, k: Knowledge) -> None:  # the follower's thread
        with self._swap_lock:
            self._swap = k

    def _follow_note(self, text: str) -> None:  # the follower's thread
        with self._swap_lock:
            self._follow_notes.append(text)

    def _apply_swap(self) -> None:
        with self._swap_lock:
            k, self._swap = self._swap, None
            notes, self._follow_notes = self._follow_notes, []
        for note in notes:
            self.log.warning(note)
        if k is None:
            return
        try:
            self.tracker.set_table(k.document.to_table(), k.label)
        except ValueError as exc:  # e.g. bands that do not fit the new table
            self.log.error(f"{k.label}: not taken, the knowledge base in force stays: {exc}")
            return
        self.knowledge = k
        self.log.info(f"{k.label} in force from the next control period")
        self._state_due = True

    # --- the control period -----------------------------------------------------------------

    def _on_tick(self) -> None:
        self._apply_swap()
        if self.mav is not None:
            self.supervisor.uav = self.mav.latest()
            if self.supervisor.uav is not None:
                self._record_pose("uav", self.supervisor.uav)
        now_ns = self._now_ns()  # the period's log time: the instant its poses are judged
        self._publish(self.supervisor.tick(time.monotonic(), now_ns), now_ns)

    def _on_watchdog(self) -> None:
        """Deterministic mode: no UGV pose for stale_after_s (wall clock) stops the robot.
        The controller's state is left alone: in this mode it follows the poses' stamps
        only, so a replay gives the same commands however fast it is played."""
        idle = time.monotonic() - self.last_step_wall
        if idle > self.settings.stale_after_s and not self.zero_sent:
            why = f"ugv: no pose for {idle:.3f} s" if self.steps else "ugv: no pose received yet"
            self._publish(Step(0.0, 0.0, faults=(why,), stamp_ns=self._now_ns()))

    def _publish(self, step: Step, log_ns: int | None = None) -> None:
        msg = Twist()
        msg.linear.x = step.linear_m_s
        msg.angular.z = step.angular_rad_s
        self.cmd_pub.publish(msg)
        self.steps += 1
        self.last = step
        self.last_step_wall = time.monotonic()
        self.zero_sent = step.linear_m_s == 0.0 and step.angular_rad_s == 0.0
        ns = self._now_ns() if log_ns is None else log_ns
        if self.recorder is not None:
            self.recorder.twist(self.cmd_pub.topic_name, ns, step.linear_m_s, step.angular_rad_s)
            level, text, values = self._state(step)
            self.recorder.state(self.state_pub.topic_name, ns, level, text, values)
        fault_text = "; ".join(step.faults)
        if fault_text:
            self.log.warning(f"zero Twist: {fault_text}", throttle_duration_sec=WARN_EVERY_S)
        if bool(fault_text) != bool(self._fault_text):
            if not fault_text:
                self.log.info("poses in hand again: tracking")
            self._fault_text = fault_text
            self._state_due = True
        if self._state_due:
            self._state_due = False
            self._publish_state()

    def _state(self, step: Step | None) -> tuple[int, str, list[tuple[str, str]]]:
        k = self.knowledge
        values: list[tuple[str, str]] = []
        if step is not None and step.row is not None:
            t = step.stamp_ns * 1e-9
            values = record_values(step.row, step.rule_name,
                                   (step.linear_m_s, step.angular_rad_s), t)  # fmt: skip
        elif step is not None:
            values = [("t", number(step.stamp_ns * 1e-9))]
        faults = step.faults if step is not None else ("no control period yet",)
        for name in ("ugv", "uav"):
            values.append((f"{name}_stale", str(any(f.startswith(name) for f in faults)).lower()))
            pose = getattr(step, name, None) if step is not None else None
            if pose is not None:
                values += [(f"{name}_x", number(pose.x)), (f"{name}_y", number(pose.y))]
                if name == "ugv":
                    values.append(("ugv_yaw", number(pose.yaw)))
        values += [("kb", k.label), ("kb_id", k.kb_id), ("kb_version", str(k.version)),
                   ("controller", self.settings.controller), ("steps", str(self.steps)),
                   ("faults", "; ".join(faults))]  # fmt: skip
        if faults:
            level = ERROR if step is None else WARN
            return level, "zero Twist: " + "; ".join(faults), values
        assert step is not None
        return OK, f"tracking: rule {step.rule_name}", values

    def _publish_state(self) -> None:
        level, text, values = self._state(self.last)
        msg = DiagnosticArray()
        msg.header.stamp = self.node.get_clock().now().to_msg()
        status = DiagnosticStatus(level=bytes([level]), name=bags.STATE_NAME, message=text,
                                  hardware_id="ugv")  # fmt: skip
        status.values = [KeyValue(key=key, value=value) for key, value in values]
        msg.status = [status]
        self.state_pub.publish(msg)

    def _check_graph(self) -> None:
        """A topic that another node uses with another type is a wiring mistake that ROS
        would leave silent: say it and stop."""
        for topic, expected in self.expected:
            infos = (self.node.get_publishers_info_by_topic(topic)
                     + self.node.get_subscriptions_info_by_topic(topic))  # fmt: skip
            for info in infos:
                if info.topic_type != expected:
                    self.fatal = (f"topic {topic} is {info.topic_type} at node "
                                  f"{info.node_namespace.rstrip('/')}/{info.node_name}; "
                                  f"this node uses it as {expected}")  # fmt: skip
                    return

    # --- the end ----------------------------------------------------------------------------

    def stop(self) -> None:
        """One zero Twist, acknowledged (at most a second), then everything closed."""
        try:
            self.cmd_pub.publish(Twist())
            self.cmd_pub.wait_for_all_acked(Duration(seconds=1.0))
        except Exception as exc:  # the context may already be gone
            self.log.error(f"the final zero Twist could not be sent: {exc}")
        if self.follower is not None:
            self.follower.stop()
        if self.mav is not None:
            self.mav.close()
        if self.recorder is not None:
            self.recorder.twist(self.cmd_pub.topic_name, self._now_ns(), 0.0, 0.0)
            self.recorder.finish()
        self.node.destroy_node()


def run(inputs: Inputs) -> int:
    """Run the node until SIGINT or SIGTERM (exit 0) or a fault it cannot run with (one
    message on stderr, exit 2). A signal is noted and acted on between two callbacks (within
    SPIN_S), so it never cuts one in half."""
    import sys

    rclpy.init(args=["expertpid", *inputs.ros_args],
               signal_handler_options=rclpy.signals.SignalHandlerOptions.NO)  # fmt: skip
    stopping = threading.Event()
    old = {sig: signal.signal(sig, lambda _s, _f: stopping.set())
           for sig in (signal.SIGINT, signal.SIGTERM)}  # fmt: skip
    tracker: TrackerNode | None = None
    try:
        try:
            tracker = TrackerNode(inputs)
        except NodeFailed as exc:
            print(f"expertpid: error: {exc}", file=sys.stderr)
            return 2
        executor = SingleThreadedExecutor()
        executor.add_node(tracker.node)
        while tracker.fatal is None and not stopping.is_set():
            executor.spin_once(timeout_sec=SPIN_S)
        if tracker.fatal is not None:
            tracker.log.error(tracker.fatal)
            print(f"expertpid: error: {tracker.fatal}", file=sys.stderr)
            return 2
        return 0
    finally:
        if tracker is not None:
            tracker.stop()
        if rclpy.ok():
            rclpy.shutdown()
        for sig, handler in old.items():
            signal.signal(sig, handler)


__all__ = ["Inputs", "NodeFailed", "TrackerNode", "run"]
