"""The instructor's watch is read-only on the server: the 3D view it opens
(/viser/{id}/watch/) is the session's scene, and its websocket passes on nothing but the
viewer's camera, so nothing sent on it (the panel's Start, Pause and Reset, a drag of the
UAV, a CSV upload) reaches the session. Checked in the proxy, against a whole app under a
real server, with a viser wire client for the browser."""

from __future__ import annotations

import time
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
        assert session.view is not None
        view = session.view.view  # the scene view its feeder draws
        watch = WireClient(f"{srv.ws_url}/viser/{sid}/watch")
        student = WireClient(f"{srv.ws_url}/viser/{sid}")
        try:
            wait_until(lambda: len(view.camera_states()) == 2, "both viewers to count")

            def everything_from_the_watch() -> None:
                # The panel's own controls (the session's Start, Pause and Reset are on the
                # page's bar, not in the view), a drag of the UAV, and a CSV upload sent to an
                # input of the view: none of it may pass the watch's proxy.
                send_message(
                    watch.ws, msgs.GuiUpdateMessage(_gui_uuid(watch, "Fit"), {"value": True})
                )
                send_message(watch.ws, msgs.TransformControlsDragStartMessage(name="/uav"))
                send_message(watch.ws, msgs.TransformControlsUpdateMessage(
                    name="/uav", wxyz=(1.0, 0.0, 0.0, 0.0), position=(5.0, 5.0, 1.0)))  # fmt: skip
                uuid = _gui_uuid(watch, "Fit")
                content = b"t,x,y\n0,0,0\n1,1,0\n"
                send_message(watch.ws, msgs.FileTransferStartUpload(
                    source_component_uuid=uuid, transfer_uuid="w1", filename="w.csv",
                    mime_type="text/csv", part_count=1, size_bytes=len(content)))  # fmt: skip
                send_message(watch.ws, msgs.FileTransferPart(uuid, "w1", 0, content))

            def fence(x: float) -> None:
                """A camera message after the watch's others, on the same socket (the one kind
                the watch may send): once the server has its position, it has read the rest.
                Sent again until seen: the view's following camera may move the watch's
                camera between its arrival and a look at it, and any copy of it comes after
                the messages it fences."""
                sent = [0.0]

                def seen() -> bool:
                    if time.monotonic() - sent[0] > 0.2:
                        send_message(watch.ws, msgs.ViewerCameraMessage(
                            wxyz=(1.0, 0.0, 0.0, 0.0), position=(x, 0.0, 9.0), fov=1.0,
                            near=0.01, far=100.0, image_height=480, image_width=640,
                            look_at=(0.0, 0.0, 0.0), up_direction=(0.0, 0.0, 1.0)))  # fmt: skip
                        sent[0] = time.monotonic()
                    return any(abs(c["position"][0] - x) < 1e-9 for c in view.camera_states())

                wait_until(seen, "the watch's camera")

            def state() -> dict:
                return dict(http.get(f"/api/sessions/{sid}").json())

            # Paused: nothing from the watch starts it or moves the UAV.
            everything_from_the_watch()
            fence(11.0)
            assert state()["state"] == "paused" and state()["t"] == 0.0
            assert srv.manager.sessions[sid].settings.held is None  # the watch's drag refused
            assert http.post(f"/api/sessions/{sid}/start").status_code in (200, 202)
            wait_until(lambda: state()["state"] == "running" and state()["t"] > 0.5,
                       "the run to advance")  # fmt: skip
            before = state()
            everything_from_the_watch()
            fence(12.0)
            assert srv.manager.sessions[sid].settings.held is None
            # A marker sent after the watch's messages, on the student's connection: a drag
            # that does pass, so the watch's were read and refused, not merely late.
            send_message(student.ws, msgs.TransformControlsDragStartMessage(name="/uav"))
            send_message(student.ws, msgs.TransformControlsUpdateMessage(
                name="/uav", wxyz=(1.0, 0.0, 0.0, 0.0), position=(-2.0, 1.5, 1.0)))  # fmt: skip

            def dragged_to_the_marker() -> bool:
                # The drag's start holds the UAV where it was, its update where it is put.
                held = srv.manager.sessions[sid].settings.held
                return held is not None and abs(held[0] + 2.0) < 1e-6 and abs(held[1] - 1.5) < 1e-6

            wait_until(dragged_to_the_marker, "the student's drag")
            after = state()
            assert after["state"] == "running"
            assert after["t"] >= before["t"]  # not reset to 0
            assert srv.manager.sessions[sid].settings.uploaded is None  # no upload got through
            assert srv.manager.sessions[sid].settings.options.scenario == "circle"
            # The watch sees the run: frames reach it as they reach the student's view.
            watch.wait_for(lambda m: m["type"] == "SetPositionMessage" and m["name"] == "/ugv")
        finally:
            watch.close()
            student.close()
