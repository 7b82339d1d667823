"""The 3D view in a real browser: Debian's Chromium, headless, driven by Playwright, loads a
session's view through the app's port, renders its WebGL canvas, shows the frames a fake
simulation feeds, and fetches nothing from outside this machine.

Skipped when /usr/bin/chromium is missing (`apt-get install -y chromium`; .ci/run does it).
Playwright's own browser downloads are never used.
"""

from __future__ import annotations

import io
import math
import os
import tempfile
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from urllib.parse import urlsplit

import numpy as np
import pytest
import uvicorn
from fastapi import FastAPI
from page_support import CHROMIUM, LAUNCH_ARGS, free_port

from app.live.view import SceneView
from app.live.viewer import viewer_router

SCREENSHOT_ENV = "EXPERTPID_VIEWER_SCREENSHOT"
"""If set, the test also saves its screenshot to this path (of the fake scene; docs' pictures
are scripts/screenshots' own, from real sessions)."""

pytestmark = [
    pytest.mark.slow,
    pytest.mark.skipif(
        not CHROMIUM.exists(), reason="needs Debian's chromium at /usr/bin/chromium"
    ),
]


class FakeSimulation:
    """Feeds a SceneView frames at 20 Hz: the UAV on a circle, the UGV lagging behind it, the
    rule the cell of the UAV's position relative to the UGV."""

    def __init__(self, view: SceneView) -> None:
        self.view = view
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def __enter__(self) -> FakeSimulation:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join(5)

    def _run(self) -> None:
        t = 0.0
        while not self._stop.wait(0.05):
            t += 0.05
            a, lag = 0.4 * t, 0.4 * t - 0.5
            uav = (2.0 * math.cos(a), 2.0 * math.sin(a), 1.5)
            ugv = (1.6 * math.cos(lag), 1.6 * math.sin(lag))
            yaw = lag + math.pi / 2
            dx, dy = uav[0] - ugv[0], uav[1] - ugv[1]
            e_l, e_a = math.hypot(dx, dy), math.remainder(math.atan2(dy, dx) - yaw, math.tau)
            cells = [
                r.index
                for r in self.view.regions
                if r.r_inner_m <= e_l < r.r_outer_m and r.angle_lo_rad <= abs(e_a) < r.angle_hi_rad
            ]
            rule = cells[0] if cells else 0
            self.view.update(
                {
                    "type": "frame",
                    "session": "s1",
                    "t": t,
                    "ugv": {"x": ugv[0], "y": ugv[1], "yaw": yaw},
                    "uav": {"x": uav[0], "y": uav[1], "z": uav[2]},
                    "reference": {"x": uav[0], "y": uav[1]},
                    "e_l": e_l,
                    "e_a": e_a,
                    "rule": {"index": rule, "name": f"cell-{rule}"},
                    "state": "running",
                }
            )


@pytest.fixture
def served_view() -> Iterator[tuple[str, SceneView, list[tuple[str, dict]]]]:
    commands: list[tuple[str, dict]] = []
    view = SceneView("s1", lambda name, args: commands.append((name, args)))
    view.start()
    view.set_rules([0.5, 1.5, 3.0], [15.0, 45.0, 90.0])
    app = FastAPI()
    app.include_router(viewer_router(lambda sid: view if sid == "s1" else None))
    port = free_port()
    server = uvicorn.Server(uvicorn.Config(app, host="127.0.0.1", port=port, log_level="warning"))
    thread = threading.Thread(target=server.run, daemon=True)
    thread.start()
    deadline = time.monotonic() + 10
    while not server.started:
        assert time.monotonic() < deadline, "uvicorn did not start"
        time.sleep(0.02)
    try:
        yield f"http://127.0.0.1:{port}", view, commands
    finally:
        server.should_exit = True
        thread.join(10)
        view.stop()


def test_the_viewer_loads_in_headless_chromium_renders_and_follows_the_simulation(
    served_view: tuple[str, SceneView, list[tuple[str, dict]]],
) -> None:
    playwright_api = pytest.importorskip("playwright.sync_api")
    from PIL import Image

    base, view, _commands = served_view
    requests: list[str] = []
    with (
        tempfile.TemporaryDirectory() as profile,
        playwright_api.sync_playwright() as p,
        FakeSimulation(view),
    ):
        browser = p.chromium.launch_persistent_context(
            profile,
            executable_path=str(CHROMIUM),
            args=LAUNCH_ARGS,
            headless=True,
            viewport={"width": 1100, "height": 700},
        )
        try:
            page = browser.new_page()
            page.on("request", lambda r: requests.append(r.url))
            page.goto(f"{base}/viser/s1/", wait_until="load", timeout=30_000)
            page.wait_for_selector("canvas", state="attached", timeout=30_000)
            # The panel floats minimized (the page's bar holds the session's controls): opened,
            # it shows the status, which follows the frames, and the camera's two controls.
            page.wait_for_function(
                "() => document.body.innerText.includes('session s1')", timeout=30_000
            )
            # (the mouse itself: the software renderer keeps the page too busy for "stable")
            box = page.get_by_text("session s1").first.bounding_box()
            assert box is not None
            page.mouse.click(box["x"] + box["width"] / 2, box["y"] + box["height"] / 2)
            page.wait_for_function(
                "() => document.body.innerText.includes('cell-')", timeout=30_000, polling=200
            )
            assert view.has_clients

            # The status line follows the frames: its simulated time moves on.
            first = page.inner_text("body")
            page.wait_for_function(
                "t0 => !document.body.innerText.includes(t0)",
                arg=_status_time(first),
                timeout=10_000,
                polling=200,
            )
            assert "Follow" in first and "Fit" in first
            assert "Scenario" not in first and "Controller" not in first  # the bar's, not here

            # The largest canvas is the scene's (viser also keeps small helper canvases).
            width, height = page.evaluate(
                "() => [...document.querySelectorAll('canvas')]"
                ".map(c => [c.width, c.height]).sort((a, b) => b[0] * b[1] - a[0] * a[1])[0]"
            )
            assert width > 500 and height > 300
            # A click in the panel comes back through the proxy: Follow off frees the camera.
            assert view.follow
            box = page.get_by_label("Follow").bounding_box()
            assert box is not None
            page.mouse.click(box["x"] + box["width"] / 2, box["y"] + box["height"] / 2)
            deadline = time.monotonic() + 10
            while view.follow:
                assert time.monotonic() < deadline, "Follow stayed on"
                page.wait_for_timeout(50)

            # Software rendering is announced by a toast: close it, the screenshot shows the scene.
            close = page.locator(".mantine-Notification-closeButton")
            if close.count():
                close.first.click()
            page.wait_for_timeout(500)  # a few more scene updates drawn by the software renderer
            png = page.screenshot()
        finally:
            browser.close()

    if os.environ.get(SCREENSHOT_ENV):
        Path(os.environ[SCREENSHOT_ENV]).write_bytes(png)
    pixels = np.asarray(Image.open(io.BytesIO(png)).convert("RGB"), dtype=np.float64)
    assert pixels.std() > 5.0, "the screenshot is blank"
    assert len({tuple(p) for p in pixels[::7, ::7].reshape(-1, 3)}) > 50, "too few colours"

    outside = [u for u in requests if urlsplit(u).scheme in ("http", "https", "ws", "wss")
               and urlsplit(u).hostname not in ("127.0.0.1", "localhost")]  # fmt: skip
    assert outside == [], "the viewer fetched something from outside this machine"


def _status_time(text: str) -> str:
    """The 't = 1.2 s' part of the status line."""
    start = text.index("t = ")
    return text[start : text.index(" s", start) + 2]
