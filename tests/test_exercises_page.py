"""The teaching parts of the page in a real browser (static/teach.js; headless Chromium, as
tests/test_page_browser.py): the exercises are listed and a check shows each goal with its
figure, a forbidden change shows the server's message; the instructor's token is kept in
sessionStorage, sent with the page's requests, and opens the instructor's panel (every
session, live; one watched read-only in the 3D view; who met which goals).

Skipped when /usr/bin/chromium is missing (`apt-get install -y chromium`)."""

from __future__ import annotations

import json
from collections.abc import Iterator
from typing import Any

import pytest
from page_support import CHROMIUM, browser_page, open_lab, served_app

import kb

pytestmark = [
    pytest.mark.slow,
    pytest.mark.skipif(
        not CHROMIUM.exists(), reason="needs Debian's chromium at /usr/bin/chromium"
    ),
]

TOKEN = "page-instructor-token"


@pytest.fixture(scope="module")
def lab(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[Any, Any, str]]:
    pytest.importorskip("playwright")
    data = tmp_path_factory.mktemp("teach-page")
    with served_app(data, instructor_token=TOKEN) as base, browser_page() as (page, log):
        open_lab(page, base)
        page.wait_for_selector("#exercise-hand-over")
        yield page, log, base


def test_the_exercises_are_listed_with_what_may_change(lab: tuple[Any, Any, str]) -> None:
    page, log, _ = lab
    ids = page.evaluate("[...document.querySelectorAll('.exercise')].map(e => e.dataset.exercise)")
    assert ids == ["hand-over", "less-overshoot", "settle-faster"]
    assert "rules[0][1].angular.*" in page.inner_text("#exercise-hand-over")
    assert log.errors == []


def test_a_check_shows_each_goal_with_its_figure(lab: tuple[Any, Any, str]) -> None:
    page, _, _ = lab
    page.fill("#student-name", "Ada")
    page.dispatch_event("#student-name", "change")
    page.click("#exercise-hand-over .check-draft")
    page.wait_for_selector("#exercise-hand-over .teach-fail")
    rows = page.evaluate(
        "[...document.querySelectorAll('#exercise-hand-over .exercise-goals-table tr')].slice(1)"
        ".map(r => [...r.children].map(c => c.textContent))"
    )
    assert rows[0][0] == "max_switch_jump.angular < 0.05" and rows[0][2] == "not met"
    assert float(rows[0][1]) > 0.05
    page.evaluate(
        """(() => { const a = window.__lab.editor.draft.rules[0][1].angular;
                    a.kp = 0.3; a.kd = 0.08; })()"""
    )
    page.click("#exercise-hand-over .check-draft")
    page.wait_for_selector("#exercise-hand-over .teach-pass")
    assert "All goals met." in page.inner_text("#exercise-hand-over .exercise-result")


def test_a_forbidden_change_shows_the_servers_message(lab: tuple[Any, Any, str]) -> None:
    page, _, _ = lab
    page.evaluate("window.__lab.editor.draft.rules[0][1].angular.kp = 0.3")
    page.click("#exercise-less-overshoot .check-draft")
    page.wait_for_selector("#exercise-less-overshoot .teach-problems li")
    text = page.inner_text("#exercise-less-overshoot .teach-problems")
    assert "rules[0][1].angular.kp: changed from 0.4 to 0.3" in text
    assert "lets you change only rules[0][0].angular.*" in text


def test_the_token_opens_the_instructors_panel(lab: tuple[Any, Any, str]) -> None:
    page, _, base = lab
    assert page.evaluate("document.getElementById('instructor').hidden")  # a student's tab
    doc = kb.default_document().model_dump(mode="json")
    body = json.dumps(json.dumps({**doc, "name": "from the page"}))
    post = f"""fetch('api/kbs', {{method: 'POST', headers: {{'Content-Type': 'application/json'}},
                body: {body}}}).then(r => r.status)"""
    assert page.evaluate(post) == 401
    page.fill("#instructor-token", TOKEN)
    page.click("#instructor-use")
    # Kept once the server has accepted it (the button asks first: a request, then the tab).
    page.wait_for_function("() => !document.getElementById('instructor').hidden")
    assert page.evaluate("sessionStorage.getItem('expertpid.instructorToken')") == TOKEN
    assert page.evaluate("localStorage.getItem('expertpid.instructorToken')") is None
    sid = page.evaluate("window.__lab.session.id")
    page.wait_for_selector(f'#sessions-table tr[data-session="{sid}"]')
    row = page.inner_text(f'#sessions-table tr[data-session="{sid}"]')
    assert "(this tab)" in row and "rear" in row
    page.wait_for_function(
        "() => [...document.querySelectorAll('#results-table th')]"
        ".some(th => th.textContent === 'Ada')"
    )
    # The page's own requests now carry the token: a library write goes through.
    assert page.evaluate(post) == 201
    # Watch: the session's 3D view, under a layer that takes every click (read-only).
    page.click(f'#sessions-table tr[data-session="{sid}"] .watch-button')
    page.wait_for_selector("#watch:not([hidden])")
    if page.evaluate("window.__lab.features.viewer"):
        src = page.get_attribute("#watch-frame", "src")
        assert src == f"viser/{sid}/watch/"  # the read-only URL (tests/test_watch.py)
        hit = page.evaluate(
            """(() => {
                const box = document.querySelector('.teach-watch-box');
                box.scrollIntoView({block: "center"});
                const b = box.getBoundingClientRect();
                const x = b.left + b.width / 2, y = b.top + b.height / 2;
                return document.elementFromPoint(x, y).className;
            })()"""
        )
        assert hit == "teach-shield"
    page.click("#instructor-forget")
    page.wait_for_function("() => document.getElementById('instructor').hidden")
    assert page.evaluate(post) == 401
    assert base.startswith("http://127.0.0.1")
