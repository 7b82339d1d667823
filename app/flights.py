"""Recorded flights, in one place: a scenario named by a file is a `t,x,y[,z]` CSV or a ROS 2
bag (MCAP, one PoseStamped or Odometry topic), and both give the same `sim.target.TargetSpec`.
The command line, the live sessions' upload and tuning read their recorded flights here.
"""

from __future__ import annotations

import os

from app.ros2.bags import MAGIC, MAX_INFLATED_BYTES, read_flight
from sim.target import BUILTIN, ScenarioError, TargetSpec, parse_trajectory_csv, resolve

MAX_FLIGHT_FILE_BYTES = 128 << 20
"""A recorded flight's file larger than this is refused unread (2,000,000 CSV rows of 64
bytes); a bag's messages are bounded too (app.ros2.bags.MAX_MESSAGES)."""

MAX_UPLOAD_INFLATED_BYTES = 32 << 20
"""What the chunks of a bag uploaded to the server may inflate to (its body is at most
EXPERTPID_MAX_BODY_BYTES); a file read by the command line may inflate to
app.ros2.bags.MAX_INFLATED_BYTES."""

BAG_SUFFIX = ".mcap"


def is_bag(name: str, raw: bytes | None = None) -> bool:
    """Whether a flight is a ROS 2 bag: by its name, or by its first bytes."""
    return name.lower().endswith(BAG_SUFFIX) or (raw is not None and raw[:8] == MAGIC)


def names_a_file(scenario: str) -> bool:
    """Whether a scenario name is a file to read rather than a built-in scenario."""
    low = scenario.lower()
    return scenario not in BUILTIN and (
        low.endswith(".csv") or low.endswith(BAG_SUFFIX) or os.path.lexists(scenario)
    )


def parse_flight(
    raw: bytes, name: str, topic: str | None = None, max_inflated_bytes: int = MAX_INFLATED_BYTES
) -> TargetSpec:
    """A recorded flight from a file's bytes: a ROS 2 bag (the flight on `topic`; None: its
    /uav/pose or its only pose topic) or a CSV. Raises ScenarioError naming the file."""
    if is_bag(name, raw):
        return read_flight(raw, name, topic, max_inflated_bytes)
    if topic is not None:
        raise ScenarioError(f"{name}: a topic is read from a ROS 2 bag (.mcap), not a CSV")
    try:
        text = raw.decode("utf-8-sig")
    except UnicodeDecodeError:
        raise ScenarioError(f"{name}: not a CSV file (not UTF-8 text)") from None
    return parse_trajectory_csv(text, name)


def load_flight(path: str, topic: str | None = None) -> TargetSpec:
    """A recorded flight from a regular file within MAX_FLIGHT_FILE_BYTES."""
    from kb.document import FileRefused, read_regular_file

    try:
        raw = read_regular_file(path, MAX_FLIGHT_FILE_BYTES)
    except FileRefused as exc:
        raise ScenarioError(f"{path}: {exc}") from None
    return parse_flight(raw, path, topic)


def resolve_scenario(name: str, seed: int = 0, topic: str | None = None) -> TargetSpec:
    """A built-in scenario by name, or a recorded flight from its file (CSV or bag)."""
    if names_a_file(name):
        return load_flight(name, topic)
    if topic is not None:
        raise ScenarioError(f"--topic {topic}: a topic is read from a ROS 2 bag (.mcap), not "
                            f"from the scenario {name}")  # fmt: skip
    return resolve(name, seed)
