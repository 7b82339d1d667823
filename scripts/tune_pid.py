"""scripts/tune-pid: `expertpid tune --controller pid` (any further options passed on), its
result written as kb/data/tuned_pid.json with the command and the date added to the
provenance in its notes, and sim/params.py's TUNED_PID_GAINS rewritten to its gains (a test
ties the two)."""

from __future__ import annotations

import datetime
import json
import re
import shlex
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
DATA = ROOT / "kb" / "data" / "tuned_pid.json"
PARAMS = ROOT / "sim" / "params.py"
GAINS = ("angular", "kp"), ("angular", "ki"), ("angular", "kd"), ("linear", "kp"), (
    "linear", "ki"), ("linear", "kd")  # fmt: skip


def main(argv: list[str]) -> int:
    from app.cli import main as expertpid

    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "pid.json"
        args = ["tune", "--controller", "pid", *argv, "--out", str(out), "--quiet"]
        code = expertpid(args)
        if code != 0:
            return code
        doc = json.loads(out.read_text())
    notes = json.loads(doc["notes"])
    notes["command"] = "expertpid " + shlex.join(args[:-3])  # without the temporary file
    notes["date"] = datetime.datetime.now(datetime.UTC).strftime("%Y-%m-%d")
    doc["notes"] = json.dumps(notes, separators=(",", ":"), allow_nan=False)
    doc["name"] = "tuned PID (tuned-pid)"
    DATA.write_text(json.dumps(doc, indent=2) + "\n")
    rule = doc["rules"][0][0]
    gains = [float(rule[ch][k]) for ch, k in GAINS]
    text = PARAMS.read_text()
    block = "".join(f"    {g!r},\n" for g in gains)
    new, n = re.subn(
        r"(TUNED_PID_GAINS: tuple\[float, float, float, float, float, float\] = \(\n)(.*?)(\))",
        lambda m: m.group(1) + block + m.group(3), text, count=1, flags=re.S,
    )  # fmt: skip
    if n != 1:
        print("scripts/tune-pid: TUNED_PID_GAINS not found in sim/params.py", file=sys.stderr)
        return 1
    PARAMS.write_text(new)
    print(f"wrote {DATA.relative_to(ROOT)} and TUNED_PID_GAINS: {gains}")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
