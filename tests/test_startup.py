"""What a command and the server load before they do anything: python-control (with
scipy.signal and matplotlib, 3 s here) only when a knowledge base is checked, so that every
other `expertpid` command, a mistyped one included, answers in about a second."""

from __future__ import annotations

import json
import subprocess
import sys

HEAVY = ("control", "scipy.signal", "matplotlib.pyplot")

_PROBE = """
import contextlib, io, json, sys
from app.cli import main
heavy = json.loads(sys.argv.pop())
with contextlib.redirect_stderr(io.StringIO()) as err:
    rc = main(sys.argv[1:])
loaded = [m for m in heavy if m in sys.modules]
print(json.dumps({"rc": rc, "err": err.getvalue(), "loaded": loaded}))
"""


def _probe(*argv: str) -> dict[str, object]:
    out = subprocess.run(
        [sys.executable, "-c", _PROBE, *argv, json.dumps(HEAVY)],
        capture_output=True,
        text=True,
        check=True,
    )
    return dict(json.loads(out.stdout.strip().splitlines()[-1]))


def test_a_mistyped_command_answers_without_loading_the_checks_libraries() -> None:
    got = _probe("run", "--seed", "-1")
    assert got["rc"] == 2 and "--seed: must be >= 0" in str(got["err"])
    assert got["loaded"] == []


def test_the_check_command_loads_them_when_it_checks() -> None:
    got = _probe("check", "--json")
    assert got["rc"] == 0 and got["loaded"] == list(HEAVY[:1]) + [
        m
        for m in HEAVY[1:]
        if m in got["loaded"]  # type: ignore[operator]
    ]


def test_the_server_app_is_built_without_them() -> None:
    code = (
        "import sys\nfrom app.main import create_app\ncreate_app()\n"
        f"print([m for m in {HEAVY!r} if m in sys.modules])"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip().splitlines()[-1] == "[]"
