"""The checks of the draft beside the grid, in a real browser (headless Chromium,
tests/page_support.py) against a real server: Table 1's notes (its inferred cells) on load; a
gain made unstable by hand is named with its pole and its cell marked, as the route says,
while it is typed and before anything is saved; the finding goes once the gain is back; an
invalid value is not checked; nothing else on the page breaks."""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any

import httpx
import pytest
from page_support import API_TIMEOUT_S, CHROMIUM, browser_page, open_lab, quiet_view, served_app

import kb

pytestmark = [
    pytest.mark.slow,
    pytest.mark.skipif(
        not CHROMIUM.exists(), reason="needs Debian's chromium at /usr/bin/chromium"
    ),
]

KP = '#grid input[data-path="rules[1][2].angular.kp"]'  # mid-behind, angular kp


@pytest.fixture(scope="module")
def lab(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[Any, Any, str]]:
    pytest.importorskip("playwright")
    with (
        served_app(tmp_path_factory.mktemp("checks")) as base,
        browser_page(1440, 900) as (page, log),
    ):
        open_lab(page, base)
        quiet_view(page, log)
        yield page, log, base


def findings(page: Any) -> list[dict[str, str]]:
    return page.evaluate(
        """[...document.querySelectorAll('#kb-check li.finding')].map(li => ({
            severity: li.className.replace('finding ', ''), kind: li.dataset.kind,
            where: li.querySelector('.where').textContent,
            message: li.querySelector('.message').textContent }))"""
    )


def test_the_draft_is_checked_as_it_changes(lab: tuple[Any, Any, str]) -> None:
    page, log, base = lab
    page.wait_for_function("() => document.getElementById('kb-check').dataset.state === 'done'")
    shown = findings(page)
    inferred = sorted(f["where"] for f in shown if f["kind"] == "inferred")
    assert inferred == [
        "cell near-ahead (row 0, column 0)",
        "cell near-behind (row 0, column 2)",
        "cell near-side (row 0, column 1)",
    ]
    assert not [f for f in shown if f["severity"] == "error"]

    page.fill(KP, "30")  # typed, not applied nor saved
    page.wait_for_selector("#kb-check li.finding.error")
    [bad] = [f for f in findings(page) if f["severity"] == "error"]
    assert bad["where"] == "cell mid-behind (row 1, column 2), angular channel"
    # The same words as the route's for the same draft and the page's options.
    draft = page.evaluate("window.__lab.editor.draft")
    query = page.evaluate("window.__lab.checks.query()")
    api = httpx.post(f"{base}/api/kbs/check?{query}", json=draft, timeout=API_TIMEOUT_S).json()
    [api_bad] = [f for f in api["findings"] if f["severity"] == "error"]
    assert bad["message"] == api_bad["message"] and "|z| = " in bad["message"]
    assert page.evaluate(
        "document.querySelector('#grid td[data-cell=\"1,2\"]').classList.contains('check-error')"
    )
    stored = httpx.get(f"{base}/api/kbs/default", timeout=API_TIMEOUT_S).json()
    assert stored["rules"][1][2]["angular"]["kp"] == 0.6  # nothing was saved

    page.fill(KP, "0.6")
    page.wait_for_function("() => !document.querySelector('#kb-check li.finding.error')")
    assert not page.evaluate("document.querySelectorAll('#grid td.check-error').length")

    page.fill(KP, "-1")  # invalid: refused as a save would refuse it
    page.wait_for_function("() => document.getElementById('kb-check').dataset.state === 'refused'")
    assert "rules[1][2].angular.kp" in page.inner_text("#kb-check")
    page.fill(KP, "0.6")
    page.wait_for_function("() => document.getElementById('kb-check').dataset.state === 'done'")
    assert kb.default_document().rules[1][2].angular.kp == 0.6
    assert log.errors == []
    assert log.foreign() == []
