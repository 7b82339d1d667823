"""What an adversarial client tries against a real `expertpid serve` process: bodies built to
make the answer or the validation huge, while the event loop must keep answering."""

from __future__ import annotations

import json
import threading
import time
from pathlib import Path

import httpx
import pytest
from library_support import ServerProcess, server_factory  # noqa: F401  (fixture)

import kb
from kb.document import MAX_PROBLEMS

pytestmark = pytest.mark.slow


def table1() -> dict:
    return kb.default_document().model_dump(mode="json")


def peak_rss_mb(server: ServerProcess) -> float:
    assert server.proc is not None
    for line in Path(f"/proc/{server.proc.pid}/status").read_text().splitlines():
        if line.startswith("VmHWM:"):
            return int(line.split()[1]) / 1024
    raise AssertionError("no VmHWM")


HUGE_BODIES = {
    "349,000 empty cells": {**table1(), "rules": [[{}] * 349_000]},
    "1000 x 1000 table": {**table1(), "rules": [[{}] * 1000] * 1000},
    "100,000 unknown fields": {**table1(), **{f"k{i}": 0 for i in range(100_000)}},
    "a problem in every cell of 17 x 17": {
        **table1(),
        "distance_thresholds_m": [float(i + 1) for i in range(16)],
        "distance_boundaries": ["below"] * 16,
        "angle_thresholds_deg": [float(10 * i + 5) for i in range(16)],
        "angle_boundaries": ["below"] * 16,
        "rules": [[{"angular": {"kp": "x" * 40}, "linear": {}, "z": 1}] * 17] * 17,
    },
}


def test_huge_bodies_get_a_short_answer_in_bounded_memory_and_health_keeps_answering(
    server_factory: list[ServerProcess],  # noqa: F811
    tmp_path: Path,
) -> None:
    server = ServerProcess(
        f"sqlite:///{tmp_path / 'kb.db'}", tmp_path, {"EXPERTPID_MAX_BODY_BYTES": str(8 << 20)}
    ).start()
    server_factory.append(server)
    bodies = [json.dumps(b).encode() for b in HUGE_BODIES.values()]
    with httpx.Client(base_url=server.base_url, timeout=60) as c:
        assert c.get("/api/health").status_code == 200
        before_mb = peak_rss_mb(server)
        answers: list[httpx.Response] = []
        latencies: list[float] = []
        done = threading.Event()

        def post(body: bytes) -> None:
            with httpx.Client(base_url=server.base_url, timeout=60) as own:
                for _ in range(3):
                    answers.append(
                        own.post(
                            "/api/kbs", content=body, headers={"content-type": "application/json"}
                        )
                    )

        def probe() -> None:
            with httpx.Client(base_url=server.base_url, timeout=60) as own:
                while not done.is_set():
                    t = time.perf_counter()
                    assert own.get("/api/health").status_code == 200
                    latencies.append(time.perf_counter() - t)
                    time.sleep(0.02)

        prober = threading.Thread(target=probe)
        prober.start()
        posters = [threading.Thread(target=post, args=(b,)) for b in bodies]
        for t in posters:
            t.start()
        for t in posters:
            t.join()
        done.set()
        prober.join()
        for r in answers:
            assert r.status_code == 422, r.text[:300]
            assert len(r.content) < 20_000
            problems = r.json()["problems"]
            assert len(problems) <= MAX_PROBLEMS + 1
        assert any("more problems not listed" in r.text for r in answers)
        assert max(latencies) < 1.0, sorted(latencies)[-5:]
        grown_mb = peak_rss_mb(server) - before_mb
        assert grown_mb < 300, grown_mb
        assert [i["id"] for i in c.get("/api/kbs").json()["items"]] == ["default"]
        print(
            f"\n{len(answers)} huge bodies refused; health: median "
            f"{sorted(latencies)[len(latencies) // 2] * 1000:.0f} ms, max "
            f"{max(latencies) * 1000:.0f} ms over {len(latencies)} probes; "
            f"server peak memory grew {grown_mb:.0f} MB"
        )
    server.stop()
