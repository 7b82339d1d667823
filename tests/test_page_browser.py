"""The page in a real browser (headless Chromium, tests/page_support.py) against a real server:
it loads without a console error or a request leaving this machine, nothing clipped from
1024x768 up; the 3D view shows a paused session without a mouse move and, after 10 s of the
rear scenario, has both robots in its canvas and not under viser's panel; a gain edited and
applied reaches the session and its plots; a rule switch is marked on the plot; an invalid
value shows the server's message at its field, once however often it is refused, and the
header keeps the last valid value; a stale save shows the conflict, theirs and mine labelled,
and keeps both; Compare shows every figure `expertpid compare --json` prints, in the CLI's
order and labels, each linked to its heading in the docs' HTML page; a tuning job started on
the page ends with its result as the editor's draft.

One browser and one server for the module; each test waits on conditions, never a fixed time.
Skipped when /usr/bin/chromium is missing (`apt-get install -y chromium`; .ci/run does it).
"""

from __future__ import annotations

import json
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any
from urllib.parse import urljoin

import httpx
import pytest
from page_support import (
    API_TIMEOUT_S,
    CHROMIUM,
    browser_page,
    open_lab,
    quiet_view,
    serving,
    view_frame,
)

from app.cli import flag_of
from app.labels import METRIC_ROWS
from app.live.view import project
from app.options import RunOptions

pytestmark = [
    pytest.mark.slow,
    pytest.mark.skipif(
        not CHROMIUM.exists(), reason="needs Debian's chromium at /usr/bin/chromium"
    ),
]


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[str, Any]]:
    pytest.importorskip("playwright")
    with serving(tmp_path_factory.mktemp("page")) as (base, app):
        yield base, app


@pytest.fixture(scope="module")
def lab(server: tuple[str, Any]) -> Iterator[tuple[Any, Any, str]]:
    base, _app = server
    with browser_page(1440, 900) as (page, log):
        open_lab(page, base)
        yield page, log, base


VIEW_TESTS = {
    "test_the_page_loads_cleanly_with_labelled_inputs",
    "test_the_3d_view_shows_the_session_and_frames_the_chase",
}


@pytest.fixture(autouse=True)
def _view_only_where_looked_at(request: pytest.FixtureRequest, lab: tuple[Any, Any, str]) -> None:
    """The 3D view is unloaded for the tests that do not look at it (tests/page_support.py)."""
    if request.node.name not in VIEW_TESTS:
        quiet_view(lab[0], lab[1])


def js(page: Any, expr: str) -> Any:
    return page.evaluate(expr)


def test_the_page_loads_cleanly_with_labelled_inputs(lab: tuple[Any, Any, str]) -> None:
    page, log, _base = lab
    assert page.title() == "Expert-PID tracking lab"
    assert js(page, "document.querySelectorAll('#grid td').length") == 9  # Table 1: 3 x 3
    assert js(page, "document.querySelectorAll('#grid input.inferred').length") > 0
    unlabelled = js(
        page,
        """[...document.querySelectorAll('input, select')]
        .filter(e => !e.labels?.length && !e.getAttribute('aria-label'))
        .map(e => e.id || e.outerHTML)""",
    )
    assert unlabelled == []
    session = js(page, "window.__lab.session.id")
    assert js(page, "localStorage.getItem('expertpid.session')") == session
    assert log.errors == []
    assert log.rejected == []  # no request of a fresh load fails
    assert log.foreign() == []


def _robots_in_view(page: Any, app: Any, frame: Any) -> list[str]:
    """What is wrong with the view's picture of the session now (empty: both robots are in
    the canvas, in front of the camera, and not under viser's panel). The camera is the
    browser's own, as it reported it to the server; the panel's box is read from its page."""
    sid = js(page, "window.__lab.session.id")
    view = app.state.live.view_of(sid)
    cams = view.camera_states()
    if len(cams) != 1:
        return [f"{len(cams)} cameras"]
    cam = cams[0]
    state = app.state.live.frame(sid)
    ugv, uav = state["ugv"], state["uav"]
    canvas, panel = frame.evaluate(
        """(sid) => {
        const c = [...document.querySelectorAll('canvas')].sort((a, b) =>
            b.clientWidth * b.clientHeight - a.clientWidth * a.clientHeight)[0]
            .getBoundingClientRect();
        const leaf = [...document.querySelectorAll('body *')].find(e =>
            e.children.length === 0 && e.textContent.includes('session ' + sid));
        let box = leaf;
        while (box && !['absolute', 'fixed'].includes(getComputedStyle(box).position)) {
            box = box.parentElement; }
        const p = (box || leaf).getBoundingClientRect();
        return [[c.x, c.y, c.width, c.height], [p.x, p.y, p.width, p.height]]; }""",
        sid,
    )
    wrong = []
    for name, point in (
        ("UGV", (ugv["x"], ugv["y"], 0.0)),
        ("UAV", (uav["x"], uav["y"], uav["z"])),
    ):
        x, y, depth = project(point, cam["position"], cam["wxyz"], cam["fov_rad"], cam["aspect"])
        px, py = canvas[0] + (x + 1) / 2 * canvas[2], canvas[1] + (y + 1) / 2 * canvas[3]
        if depth <= 0 or abs(x) >= 1 or abs(y) >= 1:
            wrong.append(f"{name} outside the canvas ({x:.2f}, {y:.2f}, depth {depth:.2f})")
        elif (
            panel[0] - 4 <= px <= panel[0] + panel[2] + 4
            and panel[1] - 4 <= py <= panel[1] + panel[3] + 4
        ):
            wrong.append(f"{name} under the panel at ({px:.0f}, {py:.0f}), panel {panel}")
    return wrong


def test_the_3d_view_shows_the_session_and_frames_the_chase(
    lab: tuple[Any, Any, str], server: tuple[str, Any]
) -> None:
    page, log, base = lab
    _base, app = server
    if not httpx.get(base + "/api/page", timeout=API_TIMEOUT_S).json()["viewer"]:
        pytest.skip("this server has no 3D view (viser not installed)")
    frame = view_frame(page)
    assert f"/viser/{js(page, 'window.__lab.session.id')}/" in frame.url
    # The scene's canvas (viser also keeps small helper canvases).
    frame.wait_for_function(
        "() => [...document.querySelectorAll('canvas')].some(c => c.width > 300 && c.height > 200)"
    )
    # A paused session at t = 0, and no mouse has moved: the view got the session's frame and
    # framed its two robots (the camera the browser reports looks at their middle).
    sid = js(page, "window.__lab.session.id")
    assert js(page, "window.__lab.session.state") == "paused"
    state = app.state.live.frame(sid)
    middle = (
        (state["ugv"]["x"] + state["uav"]["x"]) / 2,
        (state["ugv"]["y"] + state["uav"]["y"]) / 2,
        state["uav"]["z"] / 2,
    )
    view = app.state.live.view_of(sid)
    deadline = time.monotonic() + 30
    while not any(
        max(abs(a - b) for a, b in zip(c["look_at"], middle, strict=True)) < 0.05
        for c in view.camera_states()
    ):
        assert time.monotonic() < deadline, f"the camera did not frame {middle}"
        page.wait_for_timeout(100)
    assert view.follow
    assert _robots_in_view(page, app, frame) == []
    # 10 s of the rear scenario (at 4x: the follow keeps up): both still in the picture.
    page.fill("#speed", "4")
    page.dispatch_event("#speed", "change")
    page.wait_for_function("() => window.__lab.session.settings.real_time_factor === 4")
    page.click("#start")
    page.wait_for_function("() => window.__lab.lastFrame.t >= 10", timeout=120_000)
    # The bar's Pause, its click dispatched: the page is busy drawing the running view.
    page.dispatch_event("#pause", "click")
    page.wait_for_function("() => window.__lab.session.state === 'paused'")
    page.wait_for_timeout(1000)  # the browser reports its camera's last move
    assert _robots_in_view(page, app, frame) == []
    assert log.foreign() == []
    # Back to t = 0 and real time for the tests after this one.
    page.dispatch_event("#reset", "click")
    page.wait_for_function("() => window.__lab.session.t < 1")
    page.fill("#speed", "1")
    page.dispatch_event("#speed", "change")
    page.wait_for_function("() => window.__lab.session.settings.real_time_factor === 1")


def test_a_cells_fields_are_a_rules_gains_in_the_order_the_meta_serves(
    lab: tuple[Any, Any, str],
) -> None:
    page, log, base = lab
    meta = httpx.get(f"{base}/api/meta", timeout=API_TIMEOUT_S).json()
    paths = js(
        page,
        """[...document.querySelectorAll('#grid td[data-cell="0,0"] input[type=number]')]
        .map(i => i.dataset.path)""",
    )
    assert paths == [f"rules[0][0].{ch}.{term}" for ch, term in meta["gain_paths"]]
    assert log.errors == []


def test_nothing_is_clipped_from_1024x768_up_and_tab_walks_the_editor(
    lab: tuple[Any, Any, str],
) -> None:
    page, log, _base = lab
    # Laptop and projector sizes: nothing wider than the window, and the rule grid whole
    # (no column clipped or scrolled away), from 1024x768 up.
    for width, height in ((1024, 768), (1280, 800), (1920, 1080)):
        page.set_viewport_size({"width": width, "height": height})
        page.wait_for_function(f"() => window.innerWidth === {width}")
        assert js(page, "document.documentElement.scrollWidth") <= width
        wrap = js(
            page,
            """(() => { const w = document.querySelector('.grid-wrap');
            const g = document.getElementById('grid').getBoundingClientRect();
            const r = w.getBoundingClientRect();
            return [w.scrollWidth, w.clientWidth, g.right, r.right]; })()""",
        )
        assert wrap[0] <= wrap[1] and wrap[2] <= wrap[3] + 0.5, f"the grid is clipped at {width}"
    page.set_viewport_size({"width": 1440, "height": 900})
    # From the keyboard: Tab walks the editor's controls in order; a grid field takes focus.
    page.focus("#kb-name")
    page.keyboard.press("Tab")
    assert js(page, "document.activeElement.id") == "apply"
    page.focus('#grid input[data-path="rules[0][0].angular.kp"]')
    page.keyboard.press("Tab")
    assert js(page, "document.activeElement.dataset.path") == "rules[0][0].angular.ki"
    assert log.errors == []


def test_a_rule_switch_is_marked_on_the_plot(lab: tuple[Any, Any, str]) -> None:
    page, log, _base = lab
    page.click("#start")
    # The rear scenario switches rules within its first two seconds (docs/paper.md).
    page.wait_for_function("() => window.__lab.plots.switches.length > 0")
    mark = js(page, "window.__lab.plots.switches[0]")
    names = [c["name"] for row in js(page, "window.__lab.editor.draft.rules") for c in row]
    assert mark["name"] in names
    page.wait_for_function(f"() => window.__lab.charts.u.data[0].at(-1) > {mark['t']}")
    t = js(page, "window.__lab.charts.u.data[0]")
    assert t[0] <= mark["t"] <= t[-1]  # on the plotted time axis
    assert js(page, "window.__lab.charts.u.data.length") == 5  # applied and unsmoothed
    # The cell in force is lit in the grid: the one of the newest frame's rule.
    page.wait_for_function("""() => {
        const r = window.__lab.lastFrame.rule.index, lit = document.querySelector('#grid td.lit');
        return lit && lit.dataset.cell === `${Math.floor(r / 3)},${r % 3}`; }""")
    assert log.errors == []


def test_an_applied_gain_reaches_the_session_and_its_plot(lab: tuple[Any, Any, str]) -> None:
    page, log, base = lab
    page.select_option("#controller", "expert")  # no blending: the gains are the cell's own
    page.wait_for_function("() => window.__lab.session.settings.controller === 'expert'")
    sid = js(page, "window.__lab.session.id")
    # From t = 0, so that the run does not reach its end (20 s) before the check.
    page.click("#reset")
    page.wait_for_function("() => window.__lab.session.t < 1")
    page.click("#start")
    page.wait_for_function("() => window.__lab.session.state === 'running'")
    for field in page.locator('#grid input[data-path$=".linear.kp"]').all():
        field.fill("0.77")
    page.click("#apply")
    page.wait_for_function("() => window.__lab.lastFrame.gains.kp_l === 0.77")
    page.wait_for_function("() => window.__lab.charts.gains.data[4].includes(0.77)")
    session = httpx.get(f"{base}/api/sessions/{sid}", timeout=API_TIMEOUT_S).json()
    assert session["kb"]["sha256"]  # a draft is in force
    rows = (
        httpx.get(f"{base}/api/sessions/{sid}/log.csv", timeout=API_TIMEOUT_S)
        .text.strip()
        .splitlines()
    )
    header = rows[0].split(",")
    assert float(rows[-1].split(",")[header.index("kp_l")]) == 0.77
    assert log.errors == []


def test_an_invalid_value_shows_the_servers_message_at_its_field(
    lab: tuple[Any, Any, str],
) -> None:
    page, _log, base = lab
    path = "rules[0][1].angular.kp"
    page.fill(f'#grid input[data-path="{path}"]', "-1")
    draft = js(page, "window.__lab.editor.draft")
    page.click("#apply")
    shown = page.locator(f'.problem[data-for="{path}"]')
    shown.wait_for()
    sid = js(page, "window.__lab.session.id")
    r = httpx.put(f"{base}/api/sessions/{sid}/kb", json=draft, timeout=API_TIMEOUT_S)
    assert r.status_code == 422
    want = [p for p in r.json()["problems"] if p.startswith(path + ": ")]
    assert want and shown.inner_text() == want[0]
    field = page.locator(f'#grid input[data-path="{path}"]')
    assert field.get_attribute("aria-invalid") == "true"
    page.fill(f'#grid input[data-path="{path}"]', "0.4")
    assert field.get_attribute("aria-invalid") is None


def test_a_value_refused_three_times_has_one_message_and_the_header_keeps_the_valid_one(
    lab: tuple[Any, Any, str],
) -> None:
    page, _log, _base = lab
    path = "distance_thresholds_m[0]"
    field = page.locator(f'#grid input[data-path="{path}"]')
    valid = field.input_value()
    header = page.locator('#grid .range[data-axis="distance"][data-k="0"]').inner_text()
    assert header == f"e_l [0, {valid}] m"
    for bad in ("-1", "-2", "-3"):
        page.fill(f'#grid input[data-path="{path}"]', bad)
        page.dispatch_event(f'#grid input[data-path="{path}"]', "change")
        page.click("#apply")
        page.wait_for_function(
            "() => document.getElementById('kb-status').textContent.startsWith('Not applied')"
        )
        page.wait_for_function(
            "() => document.querySelector('.problem[data-for=\"distance_thresholds_m\"]')"
            f"?.textContent.includes('{bad} m')"
        )
    messages = js(
        page, "[...document.querySelectorAll('.editor .problem')].map(e => e.textContent)"
    )
    assert len(messages) == 1 and "-3 m" in messages[0], messages
    ranges = js(
        page,
        "[...document.querySelectorAll('#grid .range[data-axis=distance]')]"
        ".map(e => e.textContent)",
    )
    assert ranges[0] == header and ranges[1].startswith(f"e_l ({valid}, ")
    page.fill(f'#grid input[data-path="{path}"]', valid)
    page.dispatch_event(f'#grid input[data-path="{path}"]', "change")
    page.wait_for_function("() => document.querySelectorAll('.editor .problem').length === 0")


def test_a_stale_save_shows_the_conflict_and_keeps_both(lab: tuple[Any, Any, str]) -> None:
    page, log, base = lab
    page.click("#kb-load")
    page.wait_for_function("() => window.__lab.editor.etag !== null")
    # Someone else saves a new version in between.
    current = httpx.get(f"{base}/api/kbs/default", timeout=API_TIMEOUT_S)
    theirs = current.json()
    before = theirs["rules"][2][2]["angular"]["kp"]
    theirs["rules"][2][2]["angular"]["kp"] = 0.65
    r = httpx.put(
        f"{base}/api/kbs/default",
        json=theirs,
        headers={"If-Match": current.headers["ETag"]},
        timeout=API_TIMEOUT_S,
    )
    assert r.status_code == 200, r.text
    path = "rules[0][0].linear.kd"
    page.fill(f'#grid input[data-path="{path}"]', "0.06")
    page.click("#save")
    box = page.locator("#conflict")
    box.wait_for(state="visible")
    text = box.inner_text()
    assert f"version {r.json()['version']}" in text
    # What differs, theirs and mine labelled: their 0.65, my draft's value.
    assert box.locator("th.theirs").inner_text().startswith("theirs (version ")
    assert box.locator("th.mine").inner_text().startswith("mine")
    row = box.locator("tr", has_text="(far-behind) angular.kp")
    assert row.locator("td.theirs").inner_text() == "0.65"
    assert row.locator("td.mine").inner_text() == f"{before:g}"
    labels = [
        box.locator(f"#{b}").inner_text()
        for b in ("conflict-reload", "conflict-keep", "conflict-copy")
    ]
    assert labels == ["Load theirs", "Keep mine", "Save mine as new"]
    stored = httpx.get(f"{base}/api/kbs/default", timeout=API_TIMEOUT_S).json()
    assert stored["version"] == r.json()["version"]
    assert stored["rules"][2][2]["angular"]["kp"] == 0.65  # theirs kept
    assert stored["rules"][0][0]["linear"]["kd"] == 0.05
    assert js(page, "window.__lab.editor.draft.rules[0][0].linear.kd") == 0.06  # mine kept
    page.click("#conflict-copy")
    page.wait_for_function("() => window.__lab.editor.kbId !== 'default'")
    mine = httpx.get(
        f"{base}/api/kbs/{js(page, 'window.__lab.editor.kbId')}", timeout=API_TIMEOUT_S
    ).json()
    assert mine["rules"][0][0]["linear"]["kd"] == 0.06
    assert log.errors == []


def _cli_args(body: dict[str, Any]) -> list[str]:
    """`expertpid compare` flags for the options of a request body that differ from the
    defaults (the same RunOptions)."""
    defaults = RunOptions()
    args = []
    for name, value in body.items():
        if name not in RunOptions.model_fields or name == "controller" or value is None:
            continue
        if value == getattr(defaults, name) or (
            isinstance(value, list) and tuple(value) == getattr(defaults, name)
        ):
            continue
        text = ",".join(repr(v) for v in value) if isinstance(value, list) else repr(value)
        args += [flag_of(name), text.strip("'")]
    return args


def test_compare_shows_every_figure_of_the_cli_and_links_its_definition(
    lab: tuple[Any, Any, str], tmp_path: Path
) -> None:
    page, log, _base = lab
    assert js(page, "document.getElementById('compare-empty').hidden") is False  # says what comes
    page.click("#compare")
    page.wait_for_function(
        "() => document.querySelectorAll('#metrics tr[data-controller]').length === 3"
    )
    assert js(page, "document.getElementById('compare-empty').hidden") is True
    body = js(page, "window.__lab.compare.request")
    shown = js(page, "window.__lab.compare.result.metrics")
    kb_file = tmp_path / "draft.json"
    kb_file.write_text(json.dumps(body["kb"]))
    exe = Path(sys.executable).with_name("expertpid")
    out = subprocess.run([str(exe), "compare", "--json", "--kb", str(kb_file), *_cli_args(body)],
                         capture_output=True, text=True, check=False)  # fmt: skip
    assert out.returncode == 0, out.stderr
    cli = json.loads(out.stdout)
    assert shown == cli
    # The CLI's rows, in its order, with its labels: the switch-jump rows among them.
    heads = js(
        page,
        "[...document.querySelectorAll('#metrics th[data-key]')]"
        ".map(h => [h.dataset.key, h.querySelector('a').textContent])",
    )
    assert heads == [[r.key, r.label] for r in METRIC_ROWS]
    assert "max jump at a switch, linear" in [h[1] for h in heads]
    cells = js(
        page,
        """[...document.querySelectorAll('#metrics tr[data-controller]')].map(r =>
        [r.dataset.controller,
         [...r.querySelectorAll('td')].map(td => [td.dataset.key, td.textContent])])""",
    )
    assert [c[0] for c in cells] == ["pid", "expert", "expert-smooth"]
    for name, row in cells:
        assert [k for k, _ in row] == [r.key for r in METRIC_ROWS]
        for key, text in row:
            value: Any = cli[name]
            for part in key.split("."):
                value = value[part]
            if value is None:
                assert text == "n/a"
            else:
                assert float(text) == pytest.approx(value, rel=1e-3, abs=1e-12), (name, key)
    assert js(page, "Object.keys(window.__lab.compare.result.trajectories).length") == 4
    assert js(page, "document.getElementById('compare-status').textContent").startswith(
        "rear, seed 0"
    )
    # Each label links to its definition: an HTML page whose heading carries the anchor.
    link = page.locator('#metrics th[data-key="max_switch_jump.linear"] a')
    url = link.get_attribute("href")
    doc = page.context.new_page()
    try:
        answer = doc.goto(urljoin(page.url, url))
        assert answer is not None and answer.headers["content-type"].startswith("text/html")
        target = doc.evaluate(
            "(() => { const t = document.querySelector(':target');"
            " return t && [t.tagName, t.id]; })()"
        )
        assert target == ["H3", "max_switch_jump"]
    finally:
        doc.close()
    # Sweep keeps its own status line: Compare's stays.
    page.fill("#sweep-scales", "2, 4")
    page.fill("#sweep-speeds", "0.6")
    page.click("#sweep")
    page.wait_for_function("() => document.querySelectorAll('#sweep-table tr').length === 3")
    assert js(page, "window.__lab.compare.sweepRequest.scales") == [2, 4]
    assert js(page, "document.getElementById('compare-status').textContent").startswith(
        "rear, seed 0"
    )
    assert js(page, "document.getElementById('sweep-status').textContent").startswith(
        "Sweep of rear"
    )
    assert log.errors == []
    assert log.foreign() == []


def _gains(doc: dict[str, Any]) -> list[list[Any]]:
    return [[c[ch] for c in row for ch in ("angular", "linear")] for row in doc["rules"]]


def test_a_tuning_job_from_the_page_ends_with_its_result_as_the_draft(
    lab: tuple[Any, Any, str],
) -> None:
    page, log, base = lab
    page.select_option("#kb-select", "default")
    page.click("#kb-load")
    page.wait_for_function("() => window.__lab.editor.kbId === 'default'")
    page.fill("#tune-budget", "6")
    page.fill("#tune-duration", "6")
    for name in js(page, "window.__lab.meta.scenarios"):
        box = page.locator(f'#tune-scenarios input[data-scenario="{name}"]')
        if box.is_checked() != (name == "rear"):
            box.click()
    page.click("#tune-start")
    page.wait_for_function(
        "() => (window.__tune.job && window.__tune.done === window.__tune.job.id)"
        " || document.getElementById('tune-status').classList.contains('error')",
        timeout=600_000,  # a loaded machine: alone it takes seconds
    )
    assert (
        js(page, "document.getElementById('tune-status').classList.contains('error')") is False
    ), page.inner_text("#tune-status")
    job = js(page, "window.__tune.job.id")
    result = httpx.get(f"{base}/api/tune/{job}", timeout=API_TIMEOUT_S).json()
    assert result["state"] == "done" and result["evaluations"] == 6
    tuned = result["result"]["document"]
    draft = js(page, "window.__lab.editor.draft")
    assert _gains(draft) == _gains(tuned)
    assert draft["distance_thresholds_m"] == tuned["distance_thresholds_m"]
    # Its report on the page: the tables and the figures.
    page.wait_for_function("() => document.querySelectorAll('#tune-report img').length > 0")
    assert js(page, "document.querySelectorAll('#tune-report table').length") > 0
    src = js(page, "document.querySelector('#tune-report img').getAttribute('src')")
    assert httpx.get(f"{base}/{src}", timeout=API_TIMEOUT_S).headers["content-type"] == "image/png"
    summary = js(
        page, "document.querySelector('#tune-summary td[data-field=evaluations]').textContent"
    )
    assert summary == "6"
    # Not stored by tuning: the library still has the version it started from.
    assert (
        httpx.get(f"{base}/api/kbs/default", timeout=API_TIMEOUT_S).json()["rules"]
        != tuned["rules"]
    )
    assert log.errors == []


def test_versions_compare_and_restore(lab: tuple[Any, Any, str]) -> None:
    page, log, base = lab
    page.select_option("#kb-select", "default")
    page.click("#kb-load")
    page.wait_for_function(
        "() => window.__lab.editor.kbId === 'default' && window.__lab.editor.version === 2"
    )
    page.click("#versions-panel summary")
    page.select_option("#version-select", "1")
    page.click("#version-compare")
    diff = page.locator("#version-diff")
    diff.get_by_text("1 change(s)").wait_for()
    assert "cell 3,3" in diff.inner_text() and "angular.kp" in diff.inner_text()
    v1 = httpx.get(f"{base}/api/kbs/default/versions/1", timeout=API_TIMEOUT_S).json()["document"]
    page.click("#version-restore")
    page.wait_for_function("() => window.__lab.editor.version === 3")
    now = httpx.get(f"{base}/api/kbs/default", timeout=API_TIMEOUT_S).json()
    assert now["rules"] == v1["rules"]
    assert js(page, "window.__lab.editor.draft.rules") == v1["rules"]
    assert log.errors == []


def test_export_and_import_the_draft(lab: tuple[Any, Any, str], tmp_path: Path) -> None:
    page, log, _base = lab
    with page.expect_download() as download:
        page.click("#export")
    exported = json.loads(Path(download.value.path()).read_text())
    assert exported == js(page, "window.__lab.editor.draft")
    exported["name"] = "Imported"
    exported["rules"][1][1]["linear"]["kp"] = 0.21
    path = tmp_path / "imported.json"
    path.write_text(json.dumps(exported))
    page.set_input_files("#import", str(path))
    page.wait_for_function("() => window.__lab.editor.draft.name === 'Imported'")
    assert page.input_value('#grid input[data-path="rules[1][1].linear.kp"]') == "0.21"
    assert page.input_value("#kb-name") == "Imported"
    assert log.errors == []


def test_an_uploaded_csv_is_the_scenario_of_the_session_and_of_compare(
    lab: tuple[Any, Any, str], tmp_path: Path
) -> None:
    page, log, _base = lab
    path = tmp_path / "flight.csv"
    path.write_text("t,x,y\n0,1,0\n4,2,1\n8,2,3\n")
    page.set_input_files("#scenario-file", str(path))
    page.wait_for_function("() => window.__lab.session.settings.scenario === 'flight.csv'")
    assert page.input_value("#scenario") == "csv"
    page.click("#compare")
    page.wait_for_function("() => window.__lab.compare.result.scenario === 'flight.csv'")
    assert js(page, "window.__lab.compare.request.scenario_csv") == path.read_text()
    assert log.errors == []


def test_rows_and_columns_added_and_removed_apply_cleanly(lab: tuple[Any, Any, str]) -> None:
    page, log, base = lab
    page.select_option("#kb-select", "default")
    page.click("#kb-load")
    page.wait_for_function("() => window.__lab.editor.kbId === 'default'")
    page.click("#add-row")
    page.click("#add-col")
    assert js(page, "document.querySelectorAll('#grid td').length") == 16
    page.click("#apply")
    page.wait_for_function(
        "() => document.getElementById('kb-status').textContent.startsWith('Applied')"
    )
    sid = js(page, "window.__lab.session.id")
    first = httpx.get(f"{base}/api/sessions/{sid}", timeout=API_TIMEOUT_S).json()["kb"]["sha256"]
    assert first
    page.get_by_label("remove row 2").click()
    page.get_by_label("remove column 1").click()
    assert js(page, "document.querySelectorAll('#grid td').length") == 9
    assert js(page, "window.__lab.editor.draft.distance_thresholds_m.length") == 2
    page.click("#apply")
    page.wait_for_function(f"() => window.__lab.session.kb.sha256 !== '{first}'")
    assert js(page, "document.getElementById('kb-status').textContent").startswith("Applied")
    assert log.errors == []
