"""The instructor's watch is read-only on the server: the 3D view it opens
(/viser/{id}/watch/) is the session's scene, and its websocket passes on nothing but the
viewer's camera, so nothing sent on it (the panel's Start, Pause and Reset, a drag of the
UAV, a CSV upload) reaches the session. Checked in the proxy, against a whole app under a
real server, with a viser wire client for the browser."""

from __future__ import annotations

from pathlib import Path

import pytest
from live_support import LiveServer
from test_view import WireClient, _gui_uuid, send_message, wait_until

pytestmark = pytest.mark.slow


def test_the_watch_connection_cannot_start_pause_or_reset(tmp_path: Path) -> None:
    from viser import _messages as msgs

    with LiveServer(tmp_path, scene_view=True) as srv, srv.client() as http:
        s = http.post("/api/sessions", json={"scenario": "circle"}).json()
        sid = s["id"]
        page = http.get(f"/viser/{sid}/watch/")
        assert page.status_code == 200 and page.content == http.get(s["viewer_url"]).content
        assert "frame-ancestors 'self'" in page.headers["content-security-policy"]
        session = srv.manager.sessions[sid]
        view = session.view
        assert view is not None
        watch = WireClient(f"{srv.ws_url}/viser/{sid}/watch")
        student = WireClient(f"{srv.ws_url}/viser/{sid}")
        try:
            wait_until(lambda: len(view._server.get_clients()) == 2, "both viewers to count")

            def click(client: WireClient, label: str, value: object = True) -> None:
                send_message(
                    client.ws, msgs.GuiUpdateMessage(_gui_uuid(client, label), {"value": value})
                )

            def everything_from_the_watch() -> None:
                for label in ("Start", "Pause", "Reset"):
                    click(watch, label)
                click(watch, "Speed (x real time)", 7.0)
                send_message(watch.ws, msgs.TransformControlsDragStartMessage(name="/uav"))
                send_message(watch.ws, msgs.TransformControlsUpdateMessage(
                    name="/uav", wxyz=(1.0, 0.0, 0.0, 0.0), position=(5.0, 5.0, 1.0)))  # fmt: skip
                uuid = _gui_uuid(watch, "Scenario from CSV")
                content = b"t,x,y\n0,0,0\n1,1,0\n"
                send_message(watch.ws, msgs.FileTransferStartUpload(
                    source_component_uuid=uuid, transfer_uuid="w1", filename="w.csv",
                    mime_type="text/csv", part_count=1, size_bytes=len(content)))  # fmt: skip
                send_message(watch.ws, msgs.FileTransferPart(uuid, "w1", 0, content))

            # Paused: the watch's Start does not start it; the student's Start, after it, does.
            everything_from_the_watch()
            click(student, "Start")
            wait_until(lambda: session.state == "running", "the student's Start")
            t_running = http.get(f"/api/sessions/{sid}").json()["state"]
            # Running: the watch's Pause and Reset do not pause or reset it.
            wait_until(lambda: session.held is None and http.get(f"/api/sessions/{sid}").json()
                       ["t"] > 0.5, "the run to advance")  # fmt: skip
            before = http.get(f"/api/sessions/{sid}").json()
            everything_from_the_watch()
            click(student, "Speed (x real time)", 2.0)  # a marker sent after the watch's
            wait_until(lambda: session.real_time_factor == 2.0, "the student's speed")
            after = http.get(f"/api/sessions/{sid}").json()
            assert after["state"] == "running" == t_running
            assert after["t"] >= before["t"]  # not reset to 0
            assert session.held is None  # no drag got through
            assert session.options.scenario == "circle"  # no upload got through
            # The watch sees the run: frames reach it as they reach the student's view.
            wait_until(lambda: view.lit_rule is not None, "frames to reach the view")
            watch.wait_for(lambda m: m["type"] == "SetPositionMessage" and m["name"] == "/ugv")
        finally:
            watch.close()
            student.close()
