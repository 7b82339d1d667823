"""A student's page on a server with an instructor token, in a real browser (headless
Chromium, tests/page_support.py): it loads with no console error and no refused request (the
page asks GET /api/whoami, never an instructor's route); a wrong token is refused by whoami
before any other request carries it, and changes nothing; a refused Save says in plain words
whose the library is and offers Export JSON and "Apply to my session"; the right token makes
the tab the instructor's.
"""

from __future__ import annotations

import json
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest
from page_support import API_TIMEOUT_S, CHROMIUM, browser_page, open_lab, quiet_view, served_app

pytestmark = [
    pytest.mark.slow,
    pytest.mark.skipif(
        not CHROMIUM.exists(), reason="needs Debian's chromium at /usr/bin/chromium"
    ),
]

TOKEN = "the-instructors-token"


@pytest.fixture(scope="module")
def student(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[Any, Any, str, list]]:
    pytest.importorskip("playwright")
    data = tmp_path_factory.mktemp("student")
    with served_app(data, instructor_token=TOKEN) as base, browser_page(1440, 900) as (page, log):
        sent: list[tuple[str, str, str]] = []  # (method, url, Authorization) of each request
        page.on(
            "request",
            lambda r: sent.append((r.method, r.url, r.headers.get("authorization", ""))),
        )
        open_lab(page, base)
        page.wait_for_function("() => window.__teach && window.__teach.role !== null")
        yield page, log, base, sent


def js(page: Any, expr: str) -> Any:
    return page.evaluate(expr)


def test_a_students_page_and_the_token_and_save_they_meet(
    student: tuple[Any, Any, str, list], tmp_path: Path
) -> None:
    page, log, base, sent = student
    # The load: nothing refused, nothing logged; the instructor's panel not even asked for.
    assert log.errors == [] and log.rejected == []
    assert js(page, "window.__teach.role") == {"role": "student", "open": False, "token": "none"}
    assert not [u for m, u, _ in sent if m == "GET" and u.endswith("/api/sessions")]
    assert js(page, "document.getElementById('instructor').hidden") is True
    quiet_view(page, log)  # what follows does not look at the 3D view

    # A wrong token: refused by whoami, kept nowhere, sent with no other request.
    page.fill("#instructor-token", "not-the-token")
    page.click("#instructor-use")
    page.wait_for_function(
        "() => document.getElementById('instructor-state').textContent"
        ".includes('not the instructor')"
    )
    assert js(page, "sessionStorage.getItem('expertpid.instructorToken')") is None
    with_it = [u for _m, u, auth in sent if auth == "Bearer not-the-token"]
    assert len(with_it) == 1 and with_it[0].endswith("/api/whoami")
    assert js(page, "document.getElementById('instructor').hidden") is True
    assert log.rejected == []  # whoami says no with a 200

    # Save, as a student: plain words, the draft kept, Export JSON and Apply offered.
    page.fill('#grid input[data-path="rules[0][0].linear.kp"]', "0.33")
    page.click("#save")
    box = page.locator("#refused")
    box.wait_for(state="visible")
    assert "Saving to the shared library is for the instructor" in box.inner_text()
    assert "Authorization" not in box.inner_text() + page.inner_text("#kb-status")
    with page.expect_download() as download:
        page.click("#refused-export")
    exported = json.loads(Path(download.value.path()).read_text())
    assert exported["rules"][0][0]["linear"]["kp"] == 0.33
    page.click("#refused-apply")
    page.wait_for_function(
        "() => document.getElementById('kb-status').textContent.startsWith('Applied')"
    )
    sid = js(page, "window.__lab.session.id")
    assert httpx.get(f"{base}/api/sessions/{sid}", timeout=API_TIMEOUT_S).json()["kb"]["sha256"]
    assert box.is_hidden()
    stored = httpx.get(f"{base}/api/kbs/default", timeout=API_TIMEOUT_S).json()
    assert stored["version"] == 1 and stored["rules"][0][0]["linear"]["kp"] != 0.33

    # The right token: the tab is the instructor's; the panel lists the live sessions.
    page.fill("#instructor-token", TOKEN)
    page.click("#instructor-use")
    page.wait_for_function("() => window.__teach.role.role === 'instructor'")
    assert js(page, "sessionStorage.getItem('expertpid.instructorToken')") == TOKEN
    page.wait_for_function("() => !document.getElementById('instructor').hidden")
    page.click("#save")
    page.wait_for_function(
        "() => document.getElementById('kb-status').textContent.startsWith('Saved')"
    )
    assert httpx.get(f"{base}/api/kbs/default", timeout=API_TIMEOUT_S).json()["version"] == 2
    assert log.errors == []
