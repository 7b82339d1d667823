"""Shared by the ROS 2 tests: a bag read back by the mcap ROS 2 reader (its schemas), and the
command line run in the test process."""

from __future__ import annotations

import contextlib
import io
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory

from app.cli import main


def read_bag(
    source: Path | bytes, topics: list[str] | None = None
) -> list[tuple[int, str, str, Any]]:
    """(log time ns, topic, schema name, decoded message) of every message, in log-time order."""
    stream = io.BytesIO(source) if isinstance(source, bytes) else open(source, "rb")  # noqa: SIM115
    with stream:
        reader = make_reader(stream, decoder_factories=[DecoderFactory()])
        messages = reader.iter_decoded_messages(topics, log_time_order=True)
        return [(m.log_time, c.topic, s.name, msg) for s, c, m, msg in messages]


@dataclass
class Ran:
    returncode: int
    stdout: str
    stderr: str


def run_cli(*args: str, cwd: Path) -> Ran:
    """`expertpid ARGS` in this process (its main, as the console script calls it)."""
    out, err = io.StringIO(), io.StringIO()
    old = os.getcwd()
    os.chdir(cwd)
    try:
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
            try:
                code = main(list(args))
            except SystemExit as exc:  # argparse's usage errors
                code = int(exc.code or 0)
    finally:
        os.chdir(old)
    return Ran(code, out.getvalue(), err.getvalue())
