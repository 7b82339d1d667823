"""app/live/gcwatch.py: the garbage collections the live figures count."""

from __future__ import annotations

import gc
import subprocess
import sys
import time
from pathlib import Path

from live_support import ServedProcess

from app.live.gcwatch import GcPauses


def test_a_full_collection_is_counted_in_its_generation_within_the_time_it_took() -> None:
    pauses = GcPauses()
    pauses.install()
    try:
        garbage = [[i] for i in range(200_000)]  # something for the collector to walk
        before = pauses.stats()
        t0 = time.perf_counter()
        gc.collect(2)
        elapsed_ms = (time.perf_counter() - t0) * 1e3
        after = pauses.stats()
    finally:
        pauses.remove()
    del garbage
    assert after["collections"][2] == before["collections"][2] + 1
    took = after["total_ms"][2] - before["total_ms"][2]
    assert 0.0 < took <= elapsed_ms + 1e-3  # measured inside the call gc.collect timed outside
    assert after["max_ms"][2] >= took - 1e-3
    assert pauses not in gc.callbacks  # removed: the collector no longer calls it


def test_serve_freezes_its_start_out_of_the_collections_walks(tmp_path: Path) -> None:
    # What a fresh interpreter holds once it has imported the app: the bulk of the start.
    imported = subprocess.run(
        [sys.executable, "-c", "import gc, app.main; print(len(gc.get_objects()))"],
        capture_output=True, text=True, check=True,
    )  # fmt: skip
    with ServedProcess(tmp_path) as server, server.client() as http:
        stats = http.get("/api/live/stats").json()
    assert stats["gc"]["frozen"][0] >= 0.9 * int(imported.stdout)


def test_garbage_made_after_the_freeze_is_still_collected() -> None:
    script = (
        "import gc\n"
        "from app.live.gcwatch import freeze_startup_heap\n"
        "frozen = freeze_startup_heap()\n"
        "a = []; b = [a]; a.append(b); del a, b\n"  # a cycle made after the freeze
        "print(frozen == gc.get_freeze_count(), gc.collect() >= 2)\n"
    )
    out = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, check=True)
    assert out.stdout.split() == ["True", "True"]


def test_serve_gives_the_frozen_heap_back_when_it_ends(tmp_path: Path) -> None:
    """serve() called in a process that goes on (a test, another program) leaves its collector
    as it found it: here the port is taken, so the app starts (and freezes) and then ends."""
    script = (
        "import gc, socket, sys\n"
        "from app.server import serve\n"
        "taken = socket.socket(); taken.bind(('127.0.0.1', 0)); taken.listen()\n"
        f"code = serve(port=taken.getsockname()[1], db_url='sqlite:///{tmp_path / 'kb.db'}')\n"
        "print(code, gc.get_freeze_count())\n"
    )
    out = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True,
                         check=True, timeout=120)  # fmt: skip
    assert out.stdout.split() == ["2", "0"], out.stderr
