"""The switching modes on the page, in a real browser against a real server: the bar's
smoothing selector offers every mode of sim.params, choosing one and typing its numbers in the
smoothing panel reaches the session, and Compare with "every smoothing" shows expert-smooth
once per mode with the figures POST /api/compare gives for the same body.

Skipped when /usr/bin/chromium is missing (tests/page_support.py)."""

from __future__ import annotations

import re
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest
from page_support import API_TIMEOUT_S, CHROMIUM, browser_page, open_lab, quiet_view, served_app

from app.options import RunOptions
from sim import params as P

ROOT = Path(__file__).resolve().parent.parent


def test_each_number_of_the_smoothing_panel_is_a_run_option_of_its_bounds() -> None:
    """The panel's inputs name RunOptions fields (the session's PATCH takes them by name) and
    refuse in the browser what the server refuses (min above the exclusive lower bound)."""
    html = (ROOT / "static/index.html").read_text()
    panel = html[html.index('<details id="smoothing-panel"') :]
    panel = panel[: panel.index("</details>")]
    inputs = re.findall(r'<input id="([a-z-]+)" data-path="([a-z_]+)"[^>]*min="([0-9.]+)"', panel)
    fields = {path: float(low) for _id, path, low in inputs}
    assert set(fields) == {"distance_band_m", "angle_band_deg", "window_s", "gain_filter_tau_s",
                           "rate_limit_linear", "rate_limit_angular"}  # fmt: skip
    for path, low in fields.items():
        assert path in RunOptions.model_fields, path
        p = P.PARAMS[path]
        assert low >= (p.low or 0.0) and (low > p.low if p.low_open else True), path


@pytest.fixture(scope="module")
def lab(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[Any, Any, str]]:
    pytest.importorskip("playwright")
    with (
        served_app(tmp_path_factory.mktemp("switch")) as base,
        browser_page(1440, 900) as (
            page,
            log,
        ),
    ):
        open_lab(page, base)
        quiet_view(page, log)
        yield page, log, base


@pytest.mark.slow
@pytest.mark.skipif(not CHROMIUM.exists(), reason="needs Debian's chromium at /usr/bin/chromium")
def test_a_switching_mode_and_its_numbers_reach_the_session(lab: tuple[Any, Any, str]) -> None:
    page, log, base = lab
    offered = page.evaluate("[...document.querySelectorAll('#smoothing option')].map(o => o.value)")
    assert offered == list(P.SMOOTHING.choices)
    sid = page.evaluate("window.__lab.session.id")
    page.select_option("#smoothing", "rate")
    page.wait_for_function("() => window.__lab.session.settings.smoothing === 'rate'")
    page.fill("#rate-limit-linear", "0.3")
    page.dispatch_event("#rate-limit-linear", "change")
    page.wait_for_function("() => window.__lab.session.settings.rate_limit_linear === 0.3")
    page.fill("#gain-filter-tau", "0.7")
    page.dispatch_event("#gain-filter-tau", "change")
    page.wait_for_function("() => window.__lab.session.settings.gain_filter_tau_s === 0.7")
    settings = httpx.get(f"{base}/api/sessions/{sid}", timeout=API_TIMEOUT_S).json()["settings"]
    got = (settings["smoothing"], settings["rate_limit_linear"], settings["gain_filter_tau_s"])
    assert got == ("rate", 0.3, 0.7)
    # A value the server refuses is said, and the session keeps its own.
    page.fill("#rate-limit-angular", "-1")
    page.dispatch_event("#rate-limit-angular", "change")
    page.wait_for_function(
        "() => document.getElementById('bar-message').textContent.includes('rate_limit_angular')"
    )
    kept = httpx.get(f"{base}/api/sessions/{sid}", timeout=API_TIMEOUT_S).json()["settings"]
    assert kept["rate_limit_angular"] == P.RATE_LIMIT_ANGULAR.default
    assert log.errors == []


@pytest.mark.slow
@pytest.mark.skipif(not CHROMIUM.exists(), reason="needs Debian's chromium at /usr/bin/chromium")
def test_a_late_event_and_a_field_being_typed_keep_the_newer_settings(
    lab: tuple[Any, Any, str],
) -> None:
    """The websocket's "settings" events can arrive after the answer to a later change (a busy
    server): one older than what the page shows is dropped, and no event overwrites a field
    being typed in (fill, then change: what a CI run saw fail, an event landing between)."""
    page, log, base = lab
    sid = page.evaluate("window.__lab.session.id")
    page.evaluate(
        """() => { const lab = window.__lab, own = lab.onEvent.bind(lab); lab.seen = [];
        lab.onEvent = (e) => { if (e.kind === "settings") lab.seen.push(e); own(e); }; }"""
    )
    for value in ("1.5", "2.5"):
        page.fill("#window", value)
        page.dispatch_event("#window", "change")
        page.wait_for_function(f"() => window.__lab.seen.some(e => e.settings.window_s == {value})")
    page.wait_for_function("() => window.__lab.session.settings.window_s === 2.5")
    # The first change's event (as the server sent it) delivered again, late.
    first = "window.__lab.seen.find(e => e.settings.window_s === 1.5)"
    page.evaluate(f"() => window.__lab.onEvent({first})")
    assert page.evaluate("window.__lab.session.settings.window_s") == 2.5
    assert page.input_value("#window") == "2.5"
    # Typed, not yet changed: the newest event, delivered again, leaves what is typed.
    page.fill("#gain-filter-tau", "0.9")
    page.evaluate("() => window.__lab.onEvent(window.__lab.seen.at(-1))")
    assert page.input_value("#gain-filter-tau") == "0.9"
    page.dispatch_event("#gain-filter-tau", "change")
    page.wait_for_function("() => window.__lab.session.settings.gain_filter_tau_s === 0.9")
    settings = httpx.get(f"{base}/api/sessions/{sid}", timeout=API_TIMEOUT_S).json()["settings"]
    assert (settings["window_s"], settings["gain_filter_tau_s"]) == (2.5, 0.9)
    assert log.errors == []


@pytest.mark.slow
@pytest.mark.skipif(not CHROMIUM.exists(), reason="needs Debian's chromium at /usr/bin/chromium")
def test_compare_with_every_smoothing_shows_one_row_per_mode(lab: tuple[Any, Any, str]) -> None:
    page, log, base = lab
    page.check("#compare-smoothings")
    page.click("#compare")
    rows = 2 + len(P.SMOOTHING.choices)
    page.wait_for_function(
        f"() => document.querySelectorAll('#metrics tr[data-controller]').length === {rows}"
    )
    names = page.evaluate(
        "[...document.querySelectorAll('#metrics tr[data-controller]')]"
        ".map(r => r.dataset.controller)"
    )
    assert names == ["pid", "expert", *(f"expert-smooth:{m}" for m in P.SMOOTHING.choices)]
    body = page.evaluate("window.__lab.compare.request")
    assert body["smoothings"] == ["all"]
    shown = page.evaluate("window.__lab.compare.result.metrics")
    assert shown == httpx.post(f"{base}/api/compare", json=body, timeout=120).json()["metrics"]
    assert "every smoothing" in page.evaluate(
        "document.getElementById('compare-status').textContent"
    )
    assert page.evaluate("Object.keys(window.__lab.compare.result.trajectories).length") == rows + 1
    assert log.errors == []


def test_compare_with_every_controller_shows_the_related_works_rows(
    lab: tuple[Any, Any, str],
) -> None:
    """The box "every controller" sends every name of /api/meta's controllers: one row each,
    in that order, the figures the REST API gives for the same body, one trajectory each."""
    page, log, base = lab
    page.uncheck("#compare-smoothings")
    page.check("#compare-controllers")
    page.evaluate("window.__lab.compare.result = null")
    page.click("#compare")
    page.wait_for_function("() => window.__lab.compare.result !== null")
    names = page.evaluate(
        "[...document.querySelectorAll('#metrics tr[data-controller]')]"
        ".map(r => r.dataset.controller)"
    )
    expected = httpx.get(f"{base}/api/meta", timeout=API_TIMEOUT_S).json()["controllers"]
    assert names == expected and "pure-pursuit" in names and "fuzzy-pid" in names
    body = page.evaluate("window.__lab.compare.request")
    assert body["controllers"] == expected
    shown = page.evaluate("window.__lab.compare.result.metrics")
    assert shown == httpx.post(f"{base}/api/compare", json=body, timeout=120).json()["metrics"]
    assert "every controller" in page.evaluate(
        "document.getElementById('compare-status').textContent"
    )
    drawn = page.evaluate("Object.keys(window.__lab.compare.result.trajectories)")
    assert sorted(drawn) == sorted([*expected, "reference"])
    page.uncheck("#compare-controllers")
    assert log.errors == []
