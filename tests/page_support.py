"""The harness of the page's browser tests and of scripts/screenshots: a real uvicorn server
of the app on a free port (its own SQLite file), and Debian's Chromium, headless, driven by
Playwright (`executable_path`; Playwright's own browser downloads are never used)."""

from __future__ import annotations

import socket
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any
from urllib.parse import urlsplit

import uvicorn

from app.main import create_app
from app.settings import Settings

CHROMIUM = Path("/usr/bin/chromium")
LAUNCH_ARGS = [
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
]
LOCAL_HOSTS = {"127.0.0.1", "localhost"}
API_TIMEOUT_S = 60.0
"""For a test's own requests beside the browser: a check or a run-log file is built in a worker
at nice 19, which a busy machine (the suite's other pass, Chromium) can starve for longer than
httpx's default 5 s. These tests check what is answered, not how fast."""


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@contextmanager
def served_app(data_dir: Path, **settings: Any) -> Iterator[str]:
    """The app served by uvicorn in a thread; yields its base URL."""
    with serving(data_dir, **settings) as (base, _app):
        yield base


@contextmanager
def serving(data_dir: Path, **settings: Any) -> Iterator[tuple[str, Any]]:
    """The same, yielding the base URL and the app (its state: the live sessions, their 3D
    views), for tests that look at the server's side of what the browser shows."""
    port = free_port()
    app = create_app(Settings(db_url=f"sqlite:///{data_dir / 'page.db'}", **settings))
    config = uvicorn.Config(app, host="127.0.0.1", port=port, log_level="warning")
    server = uvicorn.Server(config)
    thread = threading.Thread(target=server.run, daemon=True)
    thread.start()
    deadline = time.monotonic() + 60
    while not server.started:
        if not thread.is_alive() or time.monotonic() > deadline:
            raise RuntimeError("the server did not start")
        time.sleep(0.05)
    try:
        yield f"http://127.0.0.1:{port}", app
    finally:
        server.should_exit = True
        thread.join(15)


def view_frame(page: Any) -> Any:
    """The embedded 3D view's frame (viser's client in the #viewer iframe)."""
    page.wait_for_function("() => document.getElementById('viewer').src.includes('/viser/')")
    deadline = time.monotonic() + 60
    while True:
        frame = next((f for f in page.frames if "/viser/" in f.url), None)
        if frame is not None:
            return frame
        if time.monotonic() > deadline:
            raise AssertionError("the 3D view's frame did not load")
        page.wait_for_timeout(100)


def quiet_view(page: Any, log: PageLog) -> None:
    """Unload the embedded 3D view (its frame to about:blank). Headless Chromium draws WebGL in
    software, on the page's own thread's clock: a test that does not look at the view should not
    wait behind it (on a loaded machine each of the page's answers can take seconds). What the
    view's frame was still fetching is aborted by the unload, not failed: the log knows it."""
    # Every frame but the page's own: the view's frame may still be on its first navigation
    # (its url not yet /viser/...), and that navigation is aborted by the unload too.
    log.unloaded.update(f for f in page.frames if f != page.main_frame)
    page.evaluate(
        "(() => { const v = document.getElementById('viewer');"
        " if (v.src !== 'about:blank') v.src = 'about:blank'; })()"
    )


class PageLog:
    """What a page said and fetched: console errors, page errors, failed requests, the 4xx
    answers (a rejected draft is one, and the page shows it), and every URL requested."""

    def __init__(self) -> None:
        self.errors: list[str] = []
        self.rejected: list[str] = []  # Chromium's notes of 4xx answers the page handles
        self.urls: list[str] = []
        self.unloaded: set[Any] = set()  # frames unloaded on purpose (quiet_view)

    def _console(self, m: Any) -> None:
        if m.type != "error":
            return
        if m.text.startswith("Failed to load resource: the server responded with a status of 4"):
            self.rejected.append(m.text)
        else:
            self.errors.append(m.text)

    def _failed(self, r: Any) -> None:
        try:
            aborted = r.failure == "net::ERR_ABORTED" and r.frame in self.unloaded
        except Exception:  # a worker's request has no frame
            aborted = False
        if not aborted:
            self.errors.append(f"failed: {r.url} ({r.failure})")

    def attach(self, page: Any) -> None:
        page.on("console", self._console)
        page.on("pageerror", lambda e: self.errors.append(f"page error: {e}"))
        page.on("requestfailed", self._failed)
        page.on("request", lambda r: self.urls.append(r.url))

    def foreign(self) -> list[str]:
        """Requests to anything but this machine (data:, blob: and about: stay local)."""
        out = []
        for url in self.urls:
            parts = urlsplit(url)
            if parts.scheme in ("data", "blob", "about"):
                continue
            if parts.hostname not in LOCAL_HOSTS:
                out.append(url)
        return out


@contextmanager
def browser_page(width: int = 1280, height: int = 800) -> Iterator[tuple[Any, PageLog]]:
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=str(CHROMIUM), args=LAUNCH_ARGS)
        try:
            context = browser.new_context(viewport={"width": width, "height": height},
                                          accept_downloads=True)  # fmt: skip
            page = context.new_page()
            page.set_default_timeout(90_000)  # a loaded machine: conditions, not times
            log = PageLog()
            log.attach(page)
            yield page, log
        finally:
            browser.close()


def open_lab(page: Any, base: str) -> None:
    """Load the page and wait until it has its session, its knowledge base and a frame."""
    page.goto(base + "/")
    page.wait_for_function("() => window.__lab && window.__lab.ready && window.__lab.frames > 0")
