"""Shared by the ROS 2 bag tests: a bag read back by the mcap ROS 2 reader (its schemas)."""

from __future__ import annotations

import io
from pathlib import Path
from typing import Any

from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory


def read_bag(
    source: Path | bytes, topics: list[str] | None = None
) -> list[tuple[int, str, str, Any]]:
    """(log time ns, topic, schema name, decoded message) of every message, in log-time order."""
    stream = io.BytesIO(source) if isinstance(source, bytes) else open(source, "rb")  # noqa: SIM115
    with stream:
        reader = make_reader(stream, decoder_factories=[DecoderFactory()])
        messages = reader.iter_decoded_messages(topics, log_time_order=True)
        return [(m.log_time, c.topic, s.name, msg) for s, c, m, msg in messages]
