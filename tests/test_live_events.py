"""What a telemetry client receives, checked over a real websocket (no browser): the frame
sent before the first step shows the rule the start pose is in (worked out by hand from
Table 1's thresholds), and the rule_switch events are exactly the switches of the session's
run log, with their times, rules and command jumps."""

from __future__ import annotations

import csv
import io
import itertools
import json
import time
from collections.abc import Iterator
from typing import Any

import httpx
import pytest
from live_support import LiveServer
from websockets.sync.client import connect

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[LiveServer]:
    with LiveServer(tmp_path_factory.mktemp("events"), max_sessions=8) as srv:
        yield srv


@pytest.fixture
def http(server: LiveServer) -> Iterator[httpx.Client]:
    with server.client() as c:
        yield c


# Table 1: distance thresholds 3 and 5 m, |heading error| thresholds 60 and 120 deg; rules
# row-major (row = distance band, column = angle band), 3 x 3. The rear scenario's UAV is at
# (1, 0) at t = 0; the reference point is the UAV plus the formation offset.
START_RULES = [
    ((0.0, 0.0, 0.0), (0.0, 0.0), 0),  # e_l 1 m, e_a 0: row 0, column 0
    ((1.0, -2.0, 0.0), (0.0, 0.0), 1),  # e_l 2 m, bearing 90 deg, yaw 0: column 1
    ((-3.0, 0.0, 90.0), (0.0, 0.0), 4),  # e_l 4 m (row 1), bearing 0, yaw 90: column 1
    ((7.0, 0.0, 0.0), (0.0, 0.0), 8),  # e_l 6 m (row 2), bearing 180 deg: column 2
    ((1.0, 0.0, 0.0), (0.0, -2.0), 1),  # the offset counts: e_l 2 m, bearing -90 deg
    ((1.0, 0.0, 0.0), (4.0, 0.0), 3),  # reference (5, 0) ahead: e_l 4 m, e_a 0
]


def _receive(ws: Any, timeout_s: float = 20.0) -> dict[str, Any]:
    message: dict[str, Any] = json.loads(ws.recv(timeout=timeout_s))
    return message


@pytest.mark.parametrize(("start", "offset", "rule"), START_RULES)
def test_the_frame_before_the_first_step_shows_the_rule_of_the_start_pose(
    server: LiveServer, http: httpx.Client, start: tuple, offset: tuple, rule: int
) -> None:
    sid = http.post("/api/sessions", json={"scenario": "rear", "start": list(start),
                                           "offset": list(offset)}).json()["id"]  # fmt: skip
    try:
        with connect(f"{server.ws_url}/api/sessions/{sid}/telemetry") as ws:
            first = _receive(ws)
            assert first["type"] == "frame" and first["t"] == 0.0 and first["state"] == "paused"
            assert first["rule"]["index"] == rule, first["rule"]
            assert http.post(f"/api/sessions/{sid}/start").status_code == 200
            while (msg := _receive(ws))["type"] != "frame" or msg["t"] == 0.0:
                pass
            http.post(f"/api/sessions/{sid}/pause")
        rows = list(csv.DictReader(io.StringIO(http.get(f"/api/sessions/{sid}/log.csv").text)))
        # The first period the kernel ran computed its rule from the same pose.
        assert int(float(rows[0]["rule"])) == rule
    finally:
        http.delete(f"/api/sessions/{sid}")


def test_rule_switch_events_are_the_switches_of_the_run_log(
    server: LiveServer, http: httpx.Client
) -> None:
    sid = http.post("/api/sessions", json={"scenario": "rear", "duration_s": 12.0,
                                           "real_time_factor": 10.0}).json()["id"]  # fmt: skip
    events: list[dict[str, Any]] = []
    try:
        with connect(f"{server.ws_url}/api/sessions/{sid}/telemetry") as ws:
            assert _receive(ws)["type"] == "frame"
            assert http.post(f"/api/sessions/{sid}/start").status_code == 200
            deadline = time.monotonic() + 120
            while True:
                assert time.monotonic() < deadline, "the run did not reach its duration"
                msg = _receive(ws)
                if msg["type"] == "event" and msg["kind"] == "rule_switch":
                    events.append(msg)
                elif msg["type"] == "frame" and msg["state"] == "paused" and msg["t"] > 0:
                    break
        text = http.get(f"/api/sessions/{sid}/log.csv").text
    finally:
        http.delete(f"/api/sessions/{sid}")
    rows = list(csv.DictReader(io.StringIO(text)))
    assert len(rows) == 600  # 12 s of 0.02 s periods
    expected = []
    for before, row in itertools.pairwise(rows):
        a, b = int(float(before["rule"])), int(float(row["rule"]))
        if a != b:
            expected.append({
                "t": float(row["t"]), "from": (a, before["rule_name"]), "to": (b, row["rule_name"]),
                "linear": abs(float(row["u_linear"]) - float(before["u_linear"])),
                "angular": abs(float(row["u_angular"]) - float(before["u_angular"])),
            })  # fmt: skip
    assert len(expected) >= 2  # the rear scenario crosses rule boundaries
    got = [
        {"t": e["t"], "from": (e["from"]["index"], e["from"]["name"]),
         "to": (e["to"]["index"], e["to"]["name"]),
         "linear": e["jump"]["linear"], "angular": e["jump"]["angular"]}
        for e in events
    ]  # fmt: skip
    assert [g["t"] for g in got] == pytest.approx([e["t"] for e in expected], abs=1e-9)
    assert [(g["from"], g["to"]) for g in got] == [(e["from"], e["to"]) for e in expected]
    for g, e in zip(got, expected, strict=True):
        assert g["linear"] == pytest.approx(e["linear"], rel=1e-6, abs=1e-9)
        assert g["angular"] == pytest.approx(e["angular"], rel=1e-6, abs=1e-9)
