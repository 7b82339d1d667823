"""Live sessions through a real uvicorn server and the real loop: the lifecycle, independence,
a knowledge base applied mid-run, the UAV dragged, a failing step contained, the cap, the run
log as CSV and MCAP, and bad input answered with a 4xx naming the field."""

from __future__ import annotations

import copy
import csv
import io
import json
import math
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest
from live_support import LiveServer, on_tick
from mcap.reader import make_reader
from websockets.exceptions import InvalidStatus
from websockets.sync.client import ClientConnection, connect

import kb
from sim import layout as L

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[LiveServer]:
    with LiveServer(tmp_path_factory.mktemp("live"), max_sessions=8) as srv:
        yield srv


@pytest.fixture
def http(server: LiveServer) -> Iterator[httpx.Client]:
    with server.client() as c:
        yield c
    for sid in list(server.manager.sessions):  # each test leaves the server empty
        c2 = server.client()
        c2.delete(f"/api/sessions/{sid}")
        c2.close()


def create(http: httpx.Client, **body: Any) -> dict[str, Any]:
    r = http.post("/api/sessions", json=body)
    assert r.status_code == 201, r.text
    out: dict[str, Any] = r.json()
    return out


def watch(server: LiveServer, sid: str) -> ClientConnection:
    return connect(f"{server.ws_url}/api/sessions/{sid}/telemetry", open_timeout=10)


def until(ws: ClientConnection, ok: Callable[[dict[str, Any]], bool], timeout_s: float = 20):
    """Messages until one satisfies ok (returned with those before it)."""
    seen = []
    while True:
        msg = json.loads(ws.recv(timeout=timeout_s))
        seen.append(msg)
        if ok(msg):
            return msg, seen


def is_frame(after_s: float = -1.0) -> Callable[[dict[str, Any]], bool]:
    return lambda m: m["type"] == "frame" and m["t"] > after_s


def uniform_kb(gains: dict[str, float]) -> dict[str, Any]:
    doc = kb.default_document().model_dump(mode="json")
    for row in doc["rules"]:
        for cell in row:
            cell["angular"] = {k[:2]: gains[k] for k in ("kp_a", "ki_a", "kd_a")}
            cell["linear"] = {k[:2]: gains[k] for k in ("kp_l", "ki_l", "kd_l")}
            cell.pop("inferred", None)
    return doc


def test_the_lifecycle_of_a_session(server: LiveServer, http: httpx.Client) -> None:
    s = create(http)
    sid = s["id"]
    assert s["viewer_url"] == f"/viser/{sid}/" and s["state"] == "paused" and s["t"] == 0
    assert s["settings"]["scenario"] == "rear" and s["settings"]["controller"] == "expert-smooth"
    assert s["kb"]["kb_id"] == "default" and s["kb"]["version"] >= 1
    assert http.get(f"/api/sessions/{sid}").json()["id"] == sid
    with watch(server, sid) as ws:
        first = json.loads(ws.recv(timeout=10))
        assert first["type"] == "frame" and first["t"] == 0 and first["state"] == "paused"
        assert http.post(f"/api/sessions/{sid}/start").json()["state"] == "running"
        until(ws, lambda m: m.get("kind") == "started")
        frame, _ = until(ws, is_frame(0.3))
        assert set(frame) >= {"t", "ugv", "uav", "reference", "e_l", "e_a", "rule", "gains",
                              "smooth_weight", "cubic", "u", "metrics", "state"}  # fmt: skip
        assert frame["uav"]["z"] == 1.5 and frame["metrics"]["duration_s"] > 0.3
        paused = http.post(f"/api/sessions/{sid}/pause").json()
        assert paused["state"] == "paused"
        until(ws, lambda m: m.get("kind") == "paused")
        t = http.get(f"/api/sessions/{sid}").json()["t"]
        assert t >= 0.3 and http.get(f"/api/sessions/{sid}").json()["t"] == t
        assert http.post(f"/api/sessions/{sid}/reset").json()["t"] == 0
        until(ws, lambda m: m.get("kind") == "reset")
        assert http.get(f"/api/sessions/{sid}").json()["log"]["rows"] == 0
    assert http.delete(f"/api/sessions/{sid}").status_code == 204
    assert http.get(f"/api/sessions/{sid}").status_code == 404
    assert sid not in server.manager.sessions


def test_two_sessions_are_independent(server: LiveServer, http: httpx.Client) -> None:
    a, b = create(http), create(http, controller="expert")
    http.patch(f"/api/sessions/{a['id']}", json={"command_scale": 2.0})
    http.put(f"/api/sessions/{a['id']}/kb", json=uniform_kb(dict.fromkeys(kb.GAIN_NAMES, 0.5)))
    with watch(server, a["id"]) as ws:
        http.post(f"/api/sessions/{a['id']}/start")
        until(ws, is_frame(0.2))
    got_b = http.get(f"/api/sessions/{b['id']}").json()
    assert got_b["t"] == 0 and got_b["state"] == "paused"
    assert got_b["settings"]["command_scale"] == 4.0 and got_b["kb"]["kb_id"] == "default"
    assert got_b["settings"]["controller"] == "expert"
    got_a = http.get(f"/api/sessions/{a['id']}").json()
    assert got_a["settings"]["command_scale"] == 2.0 and got_a["kb"]["sha256"]


def test_a_knowledge_base_applied_mid_run_changes_the_gains_within_one_period(
    server: LiveServer, http: httpx.Client
) -> None:
    s = create(http, controller="expert", scenario="circle")
    sid = s["id"]
    new = {"kp_a": 0.61, "ki_a": 0.02, "kd_a": 0.03, "kp_l": 0.44, "ki_l": 0.05, "kd_l": 0.06}
    with watch(server, sid) as ws:
        http.post(f"/api/sessions/{sid}/start")
        before, _ = until(ws, is_frame(0.2))
        assert before["gains"] != new
        r = http.put(f"/api/sessions/{sid}/kb", json=uniform_kb(new))
        assert r.status_code == 200, r.text
        event, _ = until(ws, lambda m: m.get("kind") == "kb")
        assert event["kb"]["sha256"] and event["kb"]["kb_id"] is None
        frame, _ = until(ws, is_frame(event["t"]))
        assert frame["gains"] == new
        http.post(f"/api/sessions/{sid}/pause")
    rows = list(csv.DictReader(io.StringIO(http.get(f"/api/sessions/{sid}/log.csv").text)))
    old = [r for r in rows if float(r["t"]) <= event["t"] + 1e-9]
    after = [r for r in rows if float(r["t"]) > event["t"] + 1e-9]
    assert old and after
    assert all(float(r["kp_l"]) != new["kp_l"] for r in old)
    assert all(float(r["kp_l"]) == new["kp_l"] for r in after)  # from the very next period
    back = http.put(f"/api/sessions/{sid}/kb", json={"kb_id": "default"})
    assert back.status_code == 200 and back.json()["kb"]["kb_id"] == "default"


def test_dragging_the_uav_moves_the_reference_point(server: LiveServer, http: httpx.Client) -> None:
    s = create(http, offset=[0.5, 0.0])
    sid = s["id"]
    with watch(server, sid) as ws:
        http.post(f"/api/sessions/{sid}/start")
        until(ws, is_frame(0.1))
        # as the 3D view's transform control reports a drag
        server.manager.command(sid, "drag", {"x": 3.0, "y": -2.0, "phase": "start"})
        frame, _ = until(ws, lambda m: m["type"] == "frame" and m["uav"]["x"] == 3.0)
        assert frame["uav"]["y"] == -2.0 and frame["reference"] == {"x": 3.5, "y": -2.0}
        server.manager.command(sid, "drag", {"x": 4.0, "y": 1.0, "phase": "update"})
        frame, _ = until(ws, lambda m: m["type"] == "frame" and m["uav"]["x"] == 4.0)
        assert frame["reference"] == {"x": 4.5, "y": 1.0}
        e_l = frame["e_l"]
        later, _ = until(ws, is_frame(frame["t"] + 1.0))
        assert later["e_l"] < e_l  # the UGV heads for the new point
        held = http.put(f"/api/sessions/{sid}/uav", json={"x": -1.0, "y": 0.0})
        assert held.json()["uav_held"] == [-1.0, 0.0]
        until(ws, lambda m: m["type"] == "frame" and m["reference"]["x"] == -0.5)
        assert http.delete(f"/api/sessions/{sid}/uav").json()["uav_held"] is None


def test_a_failing_step_stops_that_session_only(server: LiveServer, http: httpx.Client) -> None:
    bad, good = create(http), create(http)
    m = server.manager
    with watch(server, bad["id"]) as ws, watch(server, good["id"]) as ws_good:
        http.post(f"/api/sessions/{bad['id']}/start")
        http.post(f"/api/sessions/{good['id']}/start")
        until(ws, is_frame(0.1))
        # the robot's state blows up (as a diverging model would)
        on_tick(
            m, bad["id"], lambda world, slot: world.pool.state.__setitem__((slot, L.S_X), math.nan)
        )
        event, _ = until(ws, lambda msg: msg.get("kind") == "error")
        assert "not finite" in event["message"]
        got = http.get(f"/api/sessions/{bad['id']}").json()
        assert got["state"] == "error" and "not finite" in got["error"]
        assert http.post(f"/api/sessions/{bad['id']}/start").status_code == 409
        t_good = http.get(f"/api/sessions/{good['id']}").json()["t"]
        until(ws_good, is_frame(t_good + 0.2))
        assert http.get(f"/api/sessions/{good['id']}").json()["state"] == "running"
        assert http.post(f"/api/sessions/{bad['id']}/reset").json()["state"] == "paused"


def test_the_run_log_as_mcap(server: LiveServer, http: httpx.Client) -> None:
    s = create(http, scenario="lateral", seed=7)
    sid = s["id"]
    with watch(server, sid) as ws:
        http.post(f"/api/sessions/{sid}/start")
        until(ws, is_frame(0.5))
        http.post(f"/api/sessions/{sid}/pause")
    rows = list(csv.DictReader(io.StringIO(http.get(f"/api/sessions/{sid}/log.csv").text)))
    r = http.get(f"/api/sessions/{sid}/log.mcap")
    assert r.status_code == 200 and r.headers["x-log-truncated"] == "false"
    reader = make_reader(io.BytesIO(r.content))
    by_topic: dict[str, list[dict[str, Any]]] = {}
    for schema, channel, message in reader.iter_messages():
        assert schema is not None and schema.encoding == "jsonschema"
        assert channel.message_encoding == "json"
        by_topic.setdefault(channel.topic, []).append(json.loads(message.data))
    assert len(by_topic["/ugv/pose"]) == len(rows) == len(by_topic["/gains"])
    assert {"/uav/pose", "/errors", "/commands"} <= set(by_topic)
    assert by_topic["/ugv/pose"][-1]["x"] == pytest.approx(float(rows[-1]["x"]), rel=1e-9)
    meta = {m.name: m.metadata for m in make_reader(io.BytesIO(r.content)).iter_metadata()}
    assert meta["provenance"]["seed"] == "7" and meta["provenance"]["scenario"] == "lateral"
    assert meta["provenance"]["kb_id"] == "default" and meta["provenance"]["project_version"]
    assert meta["log"]["truncated"] == "false"


def test_an_uploaded_csv_becomes_the_scenario(server: LiveServer, http: httpx.Client) -> None:
    s = create(http)
    sid = s["id"]
    r = http.put(f"/api/sessions/{sid}/scenario?name=flight.csv",
                 content="t,x,y,z\n0,1,0,2\n10,5,5,4\n")  # fmt: skip
    assert r.status_code == 200 and r.json()["settings"]["scenario"] == "flight.csv"
    with watch(server, sid) as ws:
        http.post(f"/api/sessions/{sid}/start")
        frame, _ = until(ws, is_frame(1.0))
        assert 2.0 < frame["uav"]["z"] < 4.0
    bad = http.put(f"/api/sessions/{sid}/scenario", content="t,x,y\n0,1,zero\n")
    assert bad.status_code == 422 and "upload.csv:2: column y" in bad.json()["problems"][0]


BAD_CREATE = [
    ({"scenario": "nowhere"}, "scenario"),
    ({"scenario": "/etc/passwd.csv"}, "scenario"),
    ({"controller": "fuzzy"}, "controller"),
    ({"seed": -1}, "seed"),
    ({"seed": "1"}, "seed"),
    ({"start": [0, 0]}, "start"),
    ({"offset": [0, "x"]}, "offset"),
    ({"dt_s": 0.01}, "dt_s"),
    ({"smoothing": "cubic"}, "smoothing"),
    ({"distance_band_m": -1}, "distance_band_m"),
    ({"angle_band_deg": 500}, "angle_band_deg"),
    ({"window_s": 0}, "window_s"),
    ({"pid_gains": [1, 2, 3]}, "pid_gains"),
    ({"command_scale": 0}, "command_scale"),
    ({"speed_max_m_s": "fast"}, "speed_max_m_s"),
    ({"turn_rate_max_rad_s": -3}, "turn_rate_max_rad_s"),
    ({"pose_noise_m": -0.1}, "pose_noise_m"),
    ({"yaw_noise_deg": 1000}, "yaw_noise_deg"),
    ({"mocap_rate_hz": 0}, "mocap_rate_hz"),
    ({"latency_s": 5}, "latency_s"),
    ({"floor_noise": 2}, "floor_noise"),
    ({"tolerance_m": 0}, "tolerance_m"),
    ({"steady_window_s": -2}, "steady_window_s"),
    ({"arrival_radius_m": 1000}, "arrival_radius_m"),
    ({"duration_s": 0}, "duration_s"),
    ({"distance_band_m": 50}, "distance_band_m"),
    ({"angle_band_deg": 170}, "angle_band_deg"),
    ({"kb_id": "no such"}, "kb_id"),
    ({"kb_id": "nope"}, "kb_id"),
    ({"kb_id": "default", "kb_version": 999}, "kb_id"),
    ({"kb_version": 0}, "kb_version"),
    ({"real_time_factor": 11}, "real_time_factor"),
    ({"real_time_factor": 0.01}, "real_time_factor"),
    ({"colour": "red"}, "colour"),
]


@pytest.mark.parametrize(("body", "field"), BAD_CREATE)
def test_a_bad_field_is_named(http: httpx.Client, body: dict[str, Any], field: str) -> None:
    r = http.post("/api/sessions", json=body)
    assert 400 <= r.status_code < 500 and r.status_code != 404, r.text
    assert any(p.startswith(field) for p in r.json()["problems"]), r.json()
    s = create(http)
    p = http.patch(f"/api/sessions/{s['id']}", json=body)
    assert 400 <= p.status_code < 500, p.text
    assert any(x.startswith(field) for x in p.json()["problems"]), p.json()
    assert http.get(f"/api/sessions/{s['id']}").json()["settings"] == s["settings"]


def test_bad_knowledge_bases_are_refused_with_the_library_shape(http: httpx.Client) -> None:
    sid = create(http)["id"]
    url = f"/api/sessions/{sid}/kb"
    doc = kb.default_document().model_dump(mode="json")
    nan = json.dumps(doc).replace("0.18", "NaN", 1)
    library = http.post("/api/kbs", content=nan, headers={"content-type": "application/json"})
    r = http.put(url, content=nan, headers={"content-type": "application/json"})
    assert r.status_code == library.status_code == 422
    assert r.json()["problems"] == library.json()["problems"]
    wrong = copy.deepcopy(doc)
    wrong["rules"] = wrong["rules"][:1]
    cases = [
        (b"{not json", 400, "(body)"),
        (b"[1, 2]", 422, "(body)"),
        (json.dumps({"kb_id": 5}).encode(), 422, "kb_id"),
        (json.dumps({"kb_id": "nope"}).encode(), 422, "kb_id"),
        (json.dumps({"kb_id": "default", "version": 0}).encode(), 422, "version"),
        (json.dumps({"kb_id": "default", "extra": 1}).encode(), 422, "extra"),
        (json.dumps(wrong).encode(), 422, "rules"),
        (json.dumps({**doc, "distance_thresholds_m": "3"}).encode(), 422, "distance_thr"),
    ]
    for body, status, field in cases:
        r = http.put(url, content=body, headers={"content-type": "application/json"})
        assert r.status_code == status, (body, r.text)
        assert any(p.startswith(field) for p in r.json()["problems"]), (body, r.json())
    assert http.get(f"/api/sessions/{sid}").json()["kb"]["kb_id"] == "default"


def test_an_unknown_session_is_404(server: LiveServer, http: httpx.Client) -> None:
    for method, path in [
        ("GET", ""), ("PATCH", ""), ("DELETE", ""), ("POST", "/start"), ("POST", "/pause"),
        ("POST", "/reset"), ("PUT", "/kb"), ("GET", "/log.csv"), ("GET", "/log.mcap"),
        ("PUT", "/uav"), ("DELETE", "/uav"), ("PUT", "/scenario"),
    ]:  # fmt: skip
        body = {"x": 0, "y": 0} if path == "/uav" else {}
        r = http.request(method, f"/api/sessions/nosuch{path}", json=body)
        assert r.status_code == 404, (method, path, r.text)
        assert r.json()["problems"][0].startswith("session_id")
    with pytest.raises(InvalidStatus) as refused:
        watch(server, "nosuch")
    assert refused.value.response.status_code == 404


def test_a_settings_event_shows_the_version_the_answer_to_its_change_shows(
    server: LiveServer, http: httpx.Client
) -> None:
    """Each change of settings counts one, and its "settings" event carries the settings and
    the count its PATCH answered with: a client can drop an event older than an answer (a
    speed alone is applied without a rebuild; the others rebuild the case)."""
    s = create(http)
    sid = s["id"]
    with watch(server, sid) as ws:
        bodies = [{"real_time_factor": 2.0}, {"rate_limit_linear": 0.3}, {"controller": "pid"}]
        answers = [http.patch(f"/api/sessions/{sid}", json=b).json() for b in bodies]
        events = []
        while len(events) < len(bodies):
            ev, _ = until(ws, lambda m: m["type"] == "event" and m["kind"] == "settings")
            events.append(ev)
    assert [a["settings_version"] for a in answers] == [s["settings_version"] + i
                                                        for i in (1, 2, 3)]  # fmt: skip
    got = [(e["settings_version"], e["settings"]) for e in events]
    assert got == [(a["settings_version"], a["settings"]) for a in answers]


def test_the_cap_answers_429_with_retry_after(tmp_path: Path) -> None:
    with LiveServer(tmp_path, max_sessions=2, session_idle_s=30) as srv, srv.client() as c:
        create(c)
        create(c)
        r = c.post("/api/sessions", json={})
        assert r.status_code == 429 and 1 <= int(r.headers["retry-after"]) <= 30
        assert r.json()["problems"]


def test_nothing_sent_above_stopped_the_loop(server: LiveServer, http: httpx.Client) -> None:
    import time

    loop = server.app.state.loop
    deadline = time.monotonic() + 60.0  # run alone (or first, with worksteal) the server is new
    while (stats := http.get("/api/live/stats").json())["ticks"] <= 100:
        assert time.monotonic() < deadline, stats["ticks"]
        time.sleep(0.2)
    assert loop.running and stats["errors"] == 0
    # The collections it counted are some of those the interpreter counts since it started.
    import gc

    for g, counted in enumerate(stats["gc"]["collections"]):
        assert counted <= gc.get_stats()[g]["collections"]
    assert stats["gc"]["frozen"] == [0.0]  # an app among others leaves the collector alone
