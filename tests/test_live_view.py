"""The 3D view wired to the live loop: each session's view is made when its page is first
asked for, shows the knowledge base's rules, follows the session's frames while a browser
watches, and its panel's commands reach the session between two ticks."""

from __future__ import annotations

from pathlib import Path

import pytest
from live_support import LiveServer
from test_view import WireClient, wait_until

import kb

pytestmark = pytest.mark.slow


def test_the_view_follows_the_session_and_its_commands_reach_it(tmp_path: Path) -> None:
    with LiveServer(tmp_path, scene_view=True) as srv, srv.client() as http:
        s = http.post("/api/sessions", json={"scenario": "circle"}).json()
        sid = s["id"]
        page = http.get(s["viewer_url"])
        assert page.status_code == 200 and page.headers["content-type"].startswith("text/html")
        assert http.get("/viser/nosuch/").status_code == 404
        feeder = srv.manager.sessions[sid].view
        assert feeder is not None
        view = feeder.view
        wait_until(lambda: len(view.regions) == kb.default_document().to_table().n_rules,
                   "the view to draw the rule regions")  # fmt: skip

        def state() -> str:
            return str(http.get(f"/api/sessions/{sid}").json()["state"])

        def settings() -> dict:
            return dict(http.get(f"/api/sessions/{sid}").json()["settings"])

        browser = WireClient(f"{srv.ws_url}/viser/{sid}")
        try:
            wait_until(lambda: view.has_clients, "the browser to reach the session's view")
            view._on_command("start", {})  # as the panel's Start button
            wait_until(lambda: state() == "running", "the start to reach the session")
            wait_until(lambda: view.lit_rule is not None, "frames to reach the view")
            view._on_command("drag", {"x": 2.0, "y": 1.0, "phase": "start"})
            wait_until(lambda: http.get(f"/api/sessions/{sid}").json()["uav_held"] == [2.0, 1.0],
                       "the drag to reach the session")  # fmt: skip
            view._on_command("speed", {"factor": 4.0})
            wait_until(lambda: settings()["real_time_factor"] == 4.0, "the speed to reach it")
            csv_text = "t,x,y,z\n0,1,0,2\n5,3,3,2\n"
            view._on_command("scenario", {"csv_text": csv_text, "filename": "f.csv"})
            wait_until(lambda: settings()["scenario"] == "f.csv", "the upload to reach it")
        finally:
            browser.close()
        assert http.delete(f"/api/sessions/{sid}").status_code == 204
        # the session's viser server is stopped with it
        wait_until(lambda: not view.running, "the view to stop")
