"""The pictures of README.md and docs/ (docs/img/), taken from the real page by the browser
tests' own harness (tests/page_support.py: a real server with its default knowledge base, the
paper's Table 1, and Debian's headless Chromium): a session of the rear scenario run to
t = 10 s, at 1440x900 and at 1024x768. Run by `scripts/screenshots`; tests/test_page_docs.py
checks that every picture README.md and docs/*.md show is one of PICTURES."""

from __future__ import annotations

import sys
import tempfile
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
OUT = ROOT / "docs" / "img"

WINDOWS = {"page.png": (1440, 900), "page-1024.png": (1024, 768)}
"""The whole window, by size: the bar, the 3D view, the editor."""
PARTS = {
    "viewer.png": "#viewer",
    "page-editor.png": "section.editor",
    "page-plots.png": "section.plots",
    "page-compare.png": "section.compare",
}
"""A part of the page at 1440x900, by its element."""
PICTURES = (*WINDOWS, *PARTS)
RUN_TO_S = 10.0


def _close_toast(page: Any) -> None:
    """Software WebGL is announced by viser's toast: closed, the picture shows the scene."""
    from playwright.sync_api import TimeoutError as NoToast

    close = page.frame_locator("#viewer").locator(".mantine-Notification-closeButton")
    try:
        close.first.wait_for(state="visible", timeout=30_000)
    except NoToast:
        return
    close.first.click()
    close.first.wait_for(state="detached")


class _Session:
    """The page's session by REST from here, as the browser (its cookies): a page busy
    drawing the view in software answers late, the server does not."""

    def __init__(self, page: Any, base: str) -> None:
        self.cookies = {c["name"]: c["value"] for c in page.context.cookies()}
        self.url = f"{base}/api/sessions/{page.evaluate('window.__lab.session.id')}"

    def __call__(self, method: str, path: str = "") -> Any:
        import httpx

        r = httpx.request(method, self.url + path, cookies=self.cookies, timeout=30)
        r.raise_for_status()
        return r.json()


def _run_rear(page: Any, base: str) -> None:
    from page_support import open_lab, view_frame

    open_lab(page, base)
    viewer = bool(page.evaluate("window.__lab.features.viewer"))
    if viewer:
        view_frame(page).wait_for_function(
            "() => [...document.querySelectorAll('canvas')].some(c => c.width > 300)"
        )
    page.fill("#plot-window", "12")
    page.dispatch_event("#plot-window", "change")
    session = _Session(page, base)
    page.dispatch_event("#start", "click")
    deadline = time.monotonic() + 300
    while session("GET")["t"] < RUN_TO_S:
        if time.monotonic() > deadline:
            raise SystemExit("the session did not reach t = 10 s")
        time.sleep(0.05)
    session("POST", "/pause")
    page.wait_for_function("() => window.__lab.session.state === 'paused'", timeout=120_000)
    if viewer:
        _close_toast(page)
    page.wait_for_timeout(1500)  # the camera's last move drawn
    page.evaluate("window.scrollTo(0, 0)")


def take(out: Path = OUT) -> list[Path]:
    sys.path.insert(0, str(ROOT / "tests"))
    from page_support import browser_page, served_app

    out.mkdir(parents=True, exist_ok=True)
    written = []
    with tempfile.TemporaryDirectory() as tmp, served_app(Path(tmp)) as base:
        for name, (width, height) in WINDOWS.items():
            with browser_page(width, height) as (page, log):
                _run_rear(page, base)
                page.screenshot(path=str(out / name))
                written.append(out / name)
                if name != "page.png":
                    continue
                # The bar not over the parts (a property set, not a style element: the CSP).
                page.evaluate("document.querySelector('.bar').style.position = 'static'")
                for part, selector in PARTS.items():
                    if part == "page-compare.png":
                        page.dispatch_event("#compare", "click")
                        page.wait_for_function(
                            "() => document.querySelectorAll('#metrics tr[data-controller]')"
                            ".length === 3"
                        )
                        page.dispatch_event("#sweep", "click")
                        page.wait_for_function(
                            "() => document.querySelectorAll('#sweep-table tr').length > 2",
                            timeout=300_000,
                        )
                    if part == "viewer.png" and not page.evaluate("window.__lab.features.viewer"):
                        continue
                    page.locator(selector).screenshot(path=str(out / part))
                    written.append(out / part)
                if log.errors:
                    raise SystemExit(f"the page logged errors: {log.errors}")
    return written


if __name__ == "__main__":
    print("wrote", ", ".join(str(p.relative_to(ROOT)) for p in take()))
