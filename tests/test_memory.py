"""app/memory.py: what a burst of large, short-lived blocks leaves in the process."""

from __future__ import annotations

import json
import os
import platform
import subprocess
import sys

import pytest

# A 10 MB block freed (glibc's threshold then rises to 10 MB), 50 blocks of 1 MB built and
# every other one freed, so that no freed block borders the heap's top and none can be trimmed
# whatever holes the heap had before (a small block made after them, as this test once did,
# may land in such a hole and let the top be trimmed): the RSS before and after, less the 25 MB
# still live. One thread, so that what malloc does is the same on every run.
_BURST = """
import gc, json, sys
from app.memory import return_large_blocks
def rss_mb():
    for line in open("/proc/self/status"):
        if line.startswith("VmRSS"):
            return int(line.split()[1]) / 1024
held = return_large_blocks() if sys.argv[1] == "held" else False
before = rss_mb()
big = bytearray(10 << 20)
del big
blocks = [bytearray(1 << 20) for _ in range(50)]
live = blocks[1::2]
del blocks
gc.collect()
print(json.dumps({"held": held, "grown_mb": rss_mb() - before - len(live)}))
"""


def _burst(mode: str) -> dict[str, float]:
    # glibc's defaults: none of its malloc settings from the environment (any of them turns the
    # threshold's rise off; a Dask nanny, for one, sets MALLOC_TRIM_THRESHOLD_ in its process).
    env = {k: v for k, v in os.environ.items()
           if not k.startswith("MALLOC_") and k != "GLIBC_TUNABLES"}  # fmt: skip
    out = subprocess.run(
        [sys.executable, "-c", _BURST, mode], capture_output=True, text=True, check=True, env=env
    )
    return dict(json.loads(out.stdout))


@pytest.mark.skipif(
    platform.system() != "Linux" or platform.libc_ver()[0] != "glibc", reason="glibc's malloc"
)
def test_a_burst_of_large_blocks_leaves_no_rss_behind_once_the_threshold_is_held() -> None:
    held = _burst("held")
    assert held["held"] is True
    # 25 MB were freed; with the threshold held, each block had its own mapping, gone with it.
    assert held["grown_mb"] < 5.0, held
    # The same with glibc's default keeps them (measured here: 25.0 MB): the figure the held
    # threshold is measured against, in the same run.
    default = _burst("default")
    assert default["grown_mb"] > held["grown_mb"] + 20.0, (default, held)
