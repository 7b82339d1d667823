"""app/memory.py: what a burst of large, short-lived blocks leaves in the process."""

from __future__ import annotations

import json
import platform
import subprocess
import sys

import pytest

# 20 threads at once, each building five files of 10 MB from 250 KB pieces (as a run-log
# download is joined from its pieces) and dropping them: the RSS before and after.
_BURST = """
import gc, json, os, sys, threading
from app.memory import return_large_blocks
def rss_mb():
    for line in open("/proc/self/status"):
        if line.startswith("VmRSS"):
            return int(line.split()[1]) / 1024
held = return_large_blocks() if sys.argv[1] == "held" else False
before = rss_mb()
def build():
    for _ in range(5):
        pieces = [os.urandom(1000) * 250 for _ in range(40)]
        blob = b"".join(pieces)
        del pieces, blob
threads = [threading.Thread(target=build) for _ in range(20)]
for t in threads: t.start()
for t in threads: t.join()
gc.collect()
print(json.dumps({"held": held, "grown_mb": rss_mb() - before}))
"""


def _burst(mode: str) -> dict[str, float]:
    out = subprocess.run(
        [sys.executable, "-c", _BURST, mode], capture_output=True, text=True, check=True
    )
    return dict(json.loads(out.stdout))


@pytest.mark.skipif(
    platform.system() != "Linux" or platform.libc_ver()[0] != "glibc", reason="glibc's malloc"
)
def test_a_burst_of_large_blocks_leaves_no_rss_behind_once_the_threshold_is_held() -> None:
    held = _burst("held")
    assert held["held"] is True
    # 20 x 10 MB were live at the peak; what stays is the interpreter's own small change.
    assert held["grown_mb"] < 10.0, held
    # The same burst with glibc's default (its threshold rises to the blocks' size) keeps
    # far more: the figure the held threshold is measured against, in the same run.
    default = _burst("default")
    assert default["grown_mb"] > held["grown_mb"] + 10.0, (default, held)
