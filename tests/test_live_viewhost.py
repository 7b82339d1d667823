"""The 3D views drawn in a process of their own (app.live.viewhost), against a real server,
a real host process with real viser servers, and wire clients as browsers: a view shows the
session's own poses and passes a drag back to it; a host that cannot draw at all (stopped
by SIGSTOP) leaves the ticks, telemetry, REST and /api/health as they were, and its views
carry on from the newest frame when it runs again; the host ends with the server."""

from __future__ import annotations

import csv
import io
import os
import signal
import time
from pathlib import Path

import pytest
from live_support import LiveServer
from test_live_isolation import advancing, frames_flow, healthy, not_slower, started, tick_figures
from test_view import WireClient, send_message, wait_until


def ugv_positions(client: WireClient) -> list[tuple[float, float]]:
    return [
        (float(m["position"][0]), float(m["position"][1]))
        for m in client.snapshot()
        if m["type"] == "SetPositionMessage" and m["name"] == "/ugv"
    ]


@pytest.mark.slow
def test_a_view_in_the_host_process_shows_the_sessions_poses_and_passes_a_drag_back(
    tmp_path: Path,
) -> None:
    from viser import _messages as msgs

    with LiveServer(tmp_path, scene_view=True) as srv, srv.client() as http:
        (sid,) = started(http, 1)
        assert http.get(f"/viser/{sid}/").status_code == 200
        host = srv.app.state.view_host
        assert host.pid is not None and host.pid != os.getpid()
        wait_until(lambda: Path(f"/proc/{host.pid}/comm").read_text() == "expertpid-views\n",
                   "the host to name itself (ps and top show it)")  # fmt: skip
        browser = WireClient(f"{srv.ws_url}/viser/{sid}")
        try:
            wait_until(lambda: len(ugv_positions(browser)) >= 20, "poses to reach the view")
            send_message(browser.ws, msgs.TransformControlsDragStartMessage(name="/uav"))
            send_message(browser.ws, msgs.TransformControlsUpdateMessage(
                name="/uav", wxyz=(1.0, 0.0, 0.0, 0.0), position=(1.5, -2.0, 0.7)))  # fmt: skip
            wait_until(
                lambda: http.get(f"/api/sessions/{sid}").json()["uav_held"] == [1.5, -2.0],
                "the drag in the host's view to reach the session",
            )
            assert http.post(f"/api/sessions/{sid}/pause").status_code == 200
            shown = ugv_positions(browser)
        finally:
            browser.close()
        rows = list(csv.DictReader(io.StringIO(http.get(f"/api/sessions/{sid}/log.csv").text)))
        logged = [(float(r["x"]), float(r["y"])) for r in rows]
        # Every pose the view showed is one the session's run log recorded (the view draws
        # the session's frames, decimated, never anything else).
        for x, y in shown:
            assert min(abs(x - lx) + abs(y - ly) for lx, ly in logged) < 1e-9, (x, y)
        assert len(set(shown)) >= 10
    pid = host.pid
    assert host._proc is None
    assert not Path(f"/proc/{pid}").exists(), "the host process outlived the server"


@pytest.mark.slow
def test_a_host_that_cannot_draw_leaves_the_ticks_and_telemetry_as_they_were(
    tmp_path: Path,
) -> None:
    with LiveServer(tmp_path, scene_view=True) as srv, srv.client() as http:
        sids = started(http, 10)
        for sid in sids:
            assert http.get(f"/viser/{sid}/").status_code == 200
        browsers = [WireClient(f"{srv.ws_url}/viser/{sid}") for sid in sids]
        try:
            for b in browsers:
                wait_until(lambda b=b: len(ugv_positions(b)) >= 5, "poses to reach each view")
            without = tick_figures(http)
            host_pid = srv.app.state.view_host.pid
            os.kill(host_pid, signal.SIGSTOP)  # the views' drawing stops dead
            try:
                time.sleep(1.0)
                frozen = [len(ugv_positions(b)) for b in browsers]
                not_slower(without, tick_figures(http), "a host process that draws nothing")
                advancing(http, sids[:3] + sids[-3:])
                frames_flow(srv, sids[0])
                healthy(srv)
                assert http.post(f"/api/sessions/{sids[1]}/pause").json()["state"] == "paused"
                assert [len(ugv_positions(b)) for b in browsers] == frozen  # nothing drawn
            finally:
                os.kill(host_pid, signal.SIGCONT)
            # Running again, the host draws the newest frames: the views move on.
            for b, n in zip(browsers[2:], frozen[2:], strict=True):
                wait_until(lambda b=b, n=n: len(ugv_positions(b)) > n + 5, "the views to move on")
        finally:
            for b in browsers:
                b.close()


def _frame(i: int) -> dict:
    return {"t": 0.02 * i, "ugv": {"x": float(i), "y": 0.0, "yaw": 0.0},
            "uav": {"x": 1.0, "y": 1.0, "z": 1.5}, "reference": {"x": 1.0, "y": 1.0},
            "rule": {"index": 0, "name": "r"}, "e_l": 1.0, "e_a": 0.1, "state": "running",
            "metrics": {"not": "sent"}}  # fmt: skip


@pytest.mark.parametrize("frames", [400])
def test_frames_offered_while_the_host_is_stopped_replace_each_other(frames: int) -> None:
    """Not slow: one host, one real view, a wire client on its viser port."""
    from app.live.view import SceneView
    from app.live.viewhost import ViewHost

    host = ViewHost(SceneView, 1.0 / 30.0)
    try:
        view = host.make_view("s1", lambda name, args: None)
        client = WireClient(f"ws://127.0.0.1:{view.start()}")
        try:
            wait_until(lambda: view.has_clients, "the client to count")
            view.offer(_frame(1))  # (a pose at the origin is no change: not sent)
            client.wait_for(lambda m: m["type"] == "SetPositionMessage" and m["name"] == "/ugv")
            os.kill(host.pid, signal.SIGSTOP)
            try:
                for i in range(2, frames + 2):
                    view.offer(_frame(i))  # never waits for the host
                    time.sleep(0.001)
            finally:
                os.kill(host.pid, signal.SIGCONT)
            client.wait_for(lambda m: m["type"] == "SetPositionMessage" and m["name"] == "/ugv"
                            and m["position"][0] == float(frames + 1))  # fmt: skip
            shown = {x for x, _ in ugv_positions(client)}
            # Frames replaced in their slot, or in the host's feeder, were never drawn: the
            # stopped host got the newest few, not a queue of all of them.
            assert view.offered == frames + 1
            assert view.dropped + view.drawn == view.offered
            assert len(shown) < frames / 4, sorted(shown)
        finally:
            client.close()
        view.stop()
        wait_until(lambda: host.query("s1", "running") is None, "the view to stop in the host")
    finally:
        pid = host.pid
        host.close()
    assert pid is not None and not Path(f"/proc/{pid}").exists()
