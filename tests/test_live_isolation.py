"""Nothing a client sends can stall the tick, shown by construction against a real server: a
3D view, a download or a body whose work blocks for ever leaves the sessions' simulated time
advancing, telemetry flowing and /api/health answering; a CSV through the 3D view is capped
as it streams (the tick never sees it); an upload that never completes is cut and freed.
Timing figures are for scripts/bench-live, not here."""

from __future__ import annotations

import contextlib
import json
import logging
import os
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any, ClassVar

import httpx
import pytest
from live_support import LiveServer, ServedProcess
from test_view import WireClient, _gui_uuid, send_message, wait_until
from websockets.exceptions import ConnectionClosed
from websockets.sync.client import connect

import app.api.exercises
import app.api.sessions
import app.api.tune
import app.live.downloads
import app.live.sessions
import app.main

pytestmark = pytest.mark.slow


def advancing(http: httpx.Client, sids: list[str], seconds: float = 1.0) -> None:
    """The sessions' simulated time moves on (by at least a fifth of the wall time: the
    machine is shared; a stalled tick would move it by nothing)."""
    before = [http.get(f"/api/sessions/{s}").json()["t"] for s in sids]
    time.sleep(seconds)
    after = [http.get(f"/api/sessions/{s}").json()["t"] for s in sids]
    assert all(b - a >= 0.2 * seconds for a, b in zip(before, after, strict=True)), (before, after)


def frames_flow(srv: LiveServer, sid: str, n: int = 20) -> None:
    with connect(f"{srv.ws_url}/api/sessions/{sid}/telemetry", open_timeout=10) as ws:
        ts = []
        while len(ts) < n:
            msg = json.loads(ws.recv(timeout=10))
            if msg["type"] == "frame":
                ts.append(msg["t"])
        assert ts[-1] > ts[0]


def tick_figures(http: httpx.Client, seconds: float = 3.0) -> dict[str, float]:
    """The tick's own counters over the next `seconds` (GET /api/live/stats): its duration
    and lateness p50 [ms], its ticks and the deadlines it missed."""
    time.sleep(seconds)
    st = http.get("/api/live/stats", params={"window_s": seconds}).json()
    return {"duration_p50": st["duration_ms"]["p50"], "lateness_p50": st["lateness_ms"]["p50"],
            "missed": st["window"]["missed"], "ticks": st["window"]["ticks"]}  # fmt: skip


def not_slower(without: dict[str, float], with_: dict[str, float], what: str) -> None:
    """The ticks with `what` keep their deadlines as without it, by their own counters: as
    many ticks, at most 5 % more deadlines missed, the median lateness within 5 ms of the
    quiet one (a tick doing that work itself, as it once did, missed 64 % of its deadlines,
    or stopped). The figures are printed; timing targets are scripts/bench-live's."""
    print(f"\ntick without {what}: {without}; with: {with_}")
    assert with_["ticks"] >= 0.9 * without["ticks"], (without, with_)
    assert with_["missed"] <= without["missed"] + 0.05 * without["ticks"], (without, with_)
    assert with_["lateness_p50"] <= without["lateness_p50"] + 5.0, (without, with_)


def healthy(srv: LiveServer) -> None:
    assert httpx.get(f"{srv.base_url}/api/health", timeout=5).status_code == 200


def started(http: httpx.Client, n: int, **body: Any) -> list[str]:
    sids = []
    for _ in range(n):
        sid = http.post("/api/sessions", json={"scenario": "circle", **body}).json()["id"]
        assert http.post(f"/api/sessions/{sid}/start").status_code == 200
        sids.append(sid)
    return sids


# --- 3D views -------------------------------------------------------------------------------


class StuckView:
    """A 3D view whose drawing never returns (as a view stuck on a slow browser would)."""

    release: ClassVar[threading.Event] = threading.Event()
    stuck: ClassVar[set[str]] = set()
    lock: ClassVar[threading.Lock] = threading.Lock()

    def __init__(self, session_id: str, on_command: Callable[[str, dict], None]) -> None:
        self.session_id = session_id
        self.port = 1

    has_clients = True

    def start(self) -> int:
        return self.port

    def stop(self) -> None:
        pass

    def set_rules(self, *_: Any) -> None:
        pass

    def show_settings(self, **_: Any) -> None:
        pass

    def update(self, frame: dict) -> None:
        with StuckView.lock:
            StuckView.stuck.add(self.session_id)
        StuckView.release.wait()


def test_forty_watched_views_stuck_drawing_do_not_stop_the_ticks(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(app.main, "scene_view_factory", lambda: StuckView)
    StuckView.release.clear()
    StuckView.stuck.clear()
    try:
        with LiveServer(tmp_path, scene_view=True, view_process=False) as srv, srv.client() as http:
            sids = started(http, 40)
            without = tick_figures(http)
            for sid in sids:  # each session's page starts its view
                assert http.get(f"/viser/{sid}/").status_code == 200
            wait_until(lambda: len(StuckView.stuck) == 40, "every view to be stuck drawing")
            not_slower(without, tick_figures(http), "40 views stuck drawing")
            advancing(http, sids[:5] + sids[-5:])
            frames_flow(srv, sids[0])
            healthy(srv)
            assert http.post(f"/api/sessions/{sids[3]}/pause").json()["state"] == "paused"
    finally:
        StuckView.release.set()


# --- run-log downloads ------------------------------------------------------------------


def stuck_build(*_: Any) -> bytes:
    """A run-log file whose building never ends (until the test's release file exists), in
    the download's worker process: it says which process it is in."""
    folder = Path(os.environ["EXPERTPID_TEST_STUCK_DIR"])
    (folder / f"building-{os.getpid()}-{time.monotonic_ns()}").touch()
    while not (folder / "release").exists():
        time.sleep(0.05)
    return b"\x89MCAP0\r\n"


def test_twenty_downloads_whose_building_never_ends_do_not_stop_the_ticks(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    stuck = tmp_path / "stuck"
    stuck.mkdir()
    monkeypatch.setenv("EXPERTPID_TEST_STUCK_DIR", str(stuck))  # the workers inherit it
    monkeypatch.setattr(app.live.downloads, "build_file", stuck_build)
    answers: list[int] = []

    def download(url: str) -> None:
        with httpx.stream("GET", url, timeout=120) as r:
            answers.append(r.status_code)
            for _ in r.iter_bytes():
                pass

    with LiveServer(tmp_path, log_downloads_open=20) as srv, srv.client() as http:
        sids = started(http, 3)
        without = tick_figures(http)
        url = f"{srv.base_url}/api/sessions/{sids[0]}/log.mcap"
        threads = [threading.Thread(target=download, args=(url,)) for _ in range(20)]
        try:
            for t in threads:
                t.start()
            wait_until(lambda: len(answers) == 20, "twenty downloads to start")
            assert answers == [200] * 20
            at_once = srv.settings.log_download_processes

            def building() -> list[str]:
                return [p.name for p in stuck.iterdir() if p.name.startswith("building-")]

            deadline = time.monotonic() + 60  # the worker processes start
            while len(building()) < at_once:
                assert time.monotonic() < deadline, "the builders did not start"
                time.sleep(0.1)
            not_slower(without, tick_figures(http), "20 downloads under way")
            advancing(http, sids)
            frames_flow(srv, sids[1])
            healthy(srv)
            more = http.get(url)  # beyond the downloads open at once
            assert more.status_code == 503 and int(more.headers["retry-after"]) >= 1
            assert more.json()["problems"][0].startswith("(request): 20 run-log downloads")
            pids = {int(name.split("-")[1]) for name in building()}
            assert len(building()) == at_once and len(pids) == at_once  # one file each
            assert os.getpid() not in pids  # built outside the server's process
        finally:
            (stuck / "release").touch()
            for t in threads:
                t.join(60)
        assert srv.app.state.downloads.active == 0
        assert len(building()) == 20  # each was built in its turn, at_once at a time


def test_twenty_real_mcap_downloads_at_once_do_not_slow_the_ticks(tmp_path: Path) -> None:
    """The files built for real (a session's log of some 20 simulated seconds, 20 at once,
    again and again for the whole window) by `expertpid serve` in a process of its own (the
    clients' threads are not the server's): the tick's own counters as without them."""
    with ServedProcess(tmp_path) as srv, srv.client() as http:
        sids = []
        for _ in range(3):
            sid = http.post("/api/sessions", json={"real_time_factor": 10}).json()["id"]
            assert http.post(f"/api/sessions/{sid}/start").status_code == 200
            sids.append(sid)
        time.sleep(2.0)  # the downloaded one paused (its log stays as it is), two run on
        assert http.post(f"/api/sessions/{sids[0]}/pause").status_code == 200
        without = tick_figures(http)
        url = f"{srv.base_url}/api/sessions/{sids[0]}/log.mcap"
        sizes: list[int] = []
        stop = threading.Event()

        def download() -> None:
            while not stop.is_set():
                r = httpx.get(url, timeout=120)
                assert r.status_code == 200
                sizes.append(len(r.content))

        threads = [threading.Thread(target=download) for _ in range(20)]
        for t in threads:
            t.start()
        try:
            deadline = time.monotonic() + 120  # 20 at once, two built at a time
            while not sizes:
                assert time.monotonic() < deadline, "no download was served"
                time.sleep(0.1)
            with_ = tick_figures(http)
        finally:
            stop.set()
            for t in threads:
                t.join(120)
        not_slower(without, with_, f"20 MCAP downloads at once ({len(sizes)} served)")
        assert len(set(sizes)) == 1 and sizes[0] > 50_000  # the same file, every time
        assert http.get("/api/live/stats").json()["downloads"]["active"] == 0


# --- knowledge-base checks ------------------------------------------------------------------


def cpu_seconds(pid: int) -> float:
    """A process's own CPU time (user + system, not its children's) [s], from /proc."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def largest_table(seed: int) -> dict[str, Any]:
    """A valid knowledge base of the largest size (17 x 17 cells), its gains spread by seed."""
    import random

    from kb.store import default_document
    from sim.expert import MAX_THRESHOLDS

    d = default_document().model_dump(mode="json")
    n, rng = MAX_THRESHOLDS, random.Random(seed)
    d["distance_thresholds_m"] = [0.2 * (i + 1) for i in range(n)]
    d["angle_thresholds_deg"] = [5.0 * (i + 1) for i in range(n)]
    d["distance_boundaries"], d["angle_boundaries"] = ["below"] * n, ["below"] * n
    cell = d["rules"][0][0]

    def spread() -> dict[str, Any]:
        return {ch: {g: v * rng.uniform(0.5, 1.5) for g, v in cell[ch].items()}
                for ch in ("linear", "angular")}  # fmt: skip

    d["rules"] = [[spread() for _ in range(n + 1)] for _ in range(n + 1)]
    return d


def test_the_check_of_a_largest_table_runs_apart_and_does_not_slow_the_ticks(
    tmp_path: Path,
) -> None:
    """A 17 x 17 table's check is seconds of python-control (12 s on this machine the first
    time); `expertpid serve` runs it in a worker process, so while it runs the server's own
    CPU hardly moves (in a thread of the server it took a whole core, and the ticks' median
    lateness went from 0.1 to 1.3 ms) and the ticks keep their deadlines by their own
    counters. The check's answer is tests/test_kb_check_api.py's; here one check follows
    another (tables of other gains) for the whole window, however fast the machine makes
    them (on a quiet one a check ended within the window once), and the server is left with
    the last still under way."""
    with ServedProcess(tmp_path) as srv, srv.client() as http:
        started(http, 3)
        time.sleep(2.0)
        without = tick_figures(http)
        stop, answers = threading.Event(), []

        def checks() -> None:
            seed = 1
            while not stop.is_set():
                with contextlib.suppress(httpx.HTTPError):
                    r = httpx.post(f"{srv.base_url}/api/kbs/check", json=largest_table(seed),
                                   timeout=300)  # fmt: skip
                    answers.append(r.status_code)
                seed += 1

        checking = threading.Thread(target=checks, daemon=True)
        checking.start()
        time.sleep(3.0)  # the worker started, the first check under way
        cpu0, t0 = cpu_seconds(srv.proc.pid), time.monotonic()
        with_ = tick_figures(http, 5.0)
        server_cpu, window = cpu_seconds(srv.proc.pid) - cpu0, time.monotonic() - t0
        assert checking.is_alive() and set(answers) <= {200}, answers  # checks all along
        stop.set()
        srv.proc.kill()  # not waiting for the last check (its worker ends with the server)
    print(f"server CPU {server_cpu:.2f} s in a window of {window:.1f} s during the check")
    assert server_cpu < 0.3 * window, (server_cpu, window)
    not_slower(without, with_, "the check of a 17 x 17 table")


# --- bodies ---------------------------------------------------------------------------------


def test_bodies_are_parsed_in_worker_threads_and_a_stuck_parse_stalls_nothing(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    release = threading.Event()
    parsed_in: list[threading.Thread] = []
    real = app.api.sessions.json_object

    def stuck(raw: bytes, optional: bool = False) -> dict[str, Any]:
        parsed_in.append(threading.current_thread())
        release.wait()
        return real(raw, optional)

    with LiveServer(tmp_path, validation_threads=2) as srv, srv.client() as http:
        [sid] = started(http, 1)  # (creating one parses its body too: before the patch)
        for module in (app.api.sessions, app.api.exercises, app.api.tune):
            monkeypatch.setattr(module, "json_object", stuck)
        requests = [
            ("PATCH", f"/api/sessions/{sid}", {"command_scale": 2.0}),
            ("PUT", f"/api/sessions/{sid}/uav", {"x": 1.0, "y": 2.0}),
            ("POST", "/api/exercises/hand-over/check", {"session_id": sid, "colour": 1}),
            ("POST", "/api/tune", {"budget": 1}),
        ]
        answers: dict[str, int] = {}

        def send(method: str, path: str, body: dict) -> None:
            with srv.client() as own:
                answers[path] = own.request(method, path, json=body).status_code

        threads = [threading.Thread(target=send, args=r) for r in requests]
        try:
            for t in threads:
                t.start()
            wait_until(lambda: len(parsed_in) == 2, "two parses to be stuck (2 threads)")
            advancing(http, [sid])
            frames_flow(srv, sid)
            healthy(srv)
            assert all(t is not srv.thread for t in parsed_in)  # never the event loop's
        finally:
            release.set()
            for t in threads:
                t.join(30)
        assert len(parsed_in) == 4
        assert answers == {
            f"/api/sessions/{sid}": 200,
            f"/api/sessions/{sid}/uav": 200,
            "/api/exercises/hand-over/check": 422,
            "/api/tune": 422,
        }


# --- a CSV through the 3D view ---------------------------------------------------------------


@pytest.fixture
def parses(monkeypatch: pytest.MonkeyPatch) -> list[str]:
    """The threads in which a CSV is parsed for a session (by name)."""
    where: list[str] = []
    real = app.live.sessions.parse_trajectory_csv

    def recording(text: str, source: str) -> Any:
        where.append(threading.current_thread().name)
        return real(text, source)

    monkeypatch.setattr(app.live.sessions, "parse_trajectory_csv", recording)
    return where


def upload(client: WireClient, content: bytes, declared: int | None = None,
           transfer: str = "t1", parts: int | None = None) -> None:  # fmt: skip
    """Send a file as viser's client does (512 KiB parts), to a GUI input of the view (the
    panel's "Fit" button: the view has no upload button, but a client may send one anyway,
    and viser buffers an upload to any input)."""
    from viser import _messages as msgs

    uuid = _gui_uuid(client, "Fit")
    size = len(content) if declared is None else declared
    chunk = 512 * 1024
    count = max(1, -(-len(content) // chunk))
    send_message(client.ws, msgs.FileTransferStartUpload(
        source_component_uuid=uuid, transfer_uuid=transfer, filename="flight.csv",
        mime_type="text/csv", part_count=count, size_bytes=size,
    ))  # fmt: skip
    for i in range(count if parts is None else parts):
        part = content[i * chunk : (i + 1) * chunk]
        send_message(client.ws, msgs.FileTransferPart(uuid, transfer, i, part))


def test_a_33_mb_csv_through_the_3d_view_is_refused_by_size_and_never_reaches_the_tick(
    tmp_path: Path, parses: list[str], caplog: pytest.LogCaptureFixture
) -> None:
    caplog.set_level(logging.WARNING, logger="expertpid.live")
    big = b"t,x,y\n" + b"".join(b"%d,1.0,2.0\n" % i for i in range(3_300_000))
    assert len(big) > 33_000_000
    with LiveServer(tmp_path, scene_view=True) as srv, srv.client() as http:
        [sid] = started(http, 1)
        assert http.get(f"/viser/{sid}/").status_code == 200
        client = WireClient(f"{srv.ws_url}/viser/{sid}")
        try:
            loop = srv.app.state.loop
            ticks = loop.ticks
            upload(client, big)
            advancing(http, [sid])
            assert loop.ticks > ticks  # the loop ticked on through the upload
            healthy(srv)
            assert http.get(f"/api/sessions/{sid}").json()["settings"]["scenario"] == "circle"
            assert parses == []  # never parsed, anywhere
            refusals = [r.getMessage() for r in caplog.records if "refused" in r.getMessage()]
            assert len(refusals) == 1 and len(refusals[0]) < 200, refusals
            assert f"{len(big)} bytes declared" in refusals[0]
            # A file within the cap is passed on to viser whole, and its share given back.
            upload(client, b"t,x,y,z\n0,1,0,2\n5,3,3,2\n", transfer="t2")
            wait_until(lambda: srv.app.state.upload_budget.in_flight == 0, "the share back")
            assert [r.getMessage() for r in caplog.records if "refused" in r.getMessage()] == (
                refusals
            )
            assert parses == []  # the view has no upload button: nothing becomes a scenario
        finally:
            client.close()


def test_an_upload_that_never_completes_is_cut_and_its_buffer_freed(
    tmp_path: Path, parses: list[str]
) -> None:
    with LiveServer(tmp_path, scene_view=True, body_timeout_s=2) as srv, srv.client() as http:
        [sid] = started(http, 1)
        assert http.get(f"/viser/{sid}/").status_code == 200
        feeder = srv.manager.sessions[sid].view
        view = feeder.view  # viser's own buffer of uploads in flight: view.uploads_buffered
        client = WireClient(f"{srv.ws_url}/viser/{sid}")
        content = b"t,x,y\n" + b"0,1,0\n" * 150_000  # 900 kB: two parts, one sent
        upload(client, content, parts=1)
        wait_until(lambda: view.uploads_buffered == 1, "viser to buffer part 1")
        client._thread.join(15)
        assert not client._thread.is_alive(), "the stalled upload's socket was not closed"
        assert client.ws.close_code == 1008
        wait_until(lambda: view.uploads_buffered == 0, "viser to free the buffer")
        # A client that sends more than it declared is cut too.
        liar = WireClient(f"{srv.ws_url}/viser/{sid}")
        upload(liar, b"t,x,y\n0,1,0\n" * 100, declared=10, transfer="t3")
        liar._thread.join(15)
        assert liar.ws.close_code == 1009
        wait_until(lambda: view.uploads_buffered == 0, "viser to free the buffer")
        assert parses == []
        assert srv.app.state.upload_budget.in_flight == 0  # the proxy's count is given back
        with pytest.raises(ConnectionClosed):
            client.ws.recv(timeout=1)
        healthy(srv)
