"""The page in a real browser (headless Chromium, tests/page_support.py) against a real server:
it loads without a console error or a request leaving this machine; a gain edited and
applied reaches the session and its plots; a rule switch is marked on the plot; an invalid
value shows the server's message at its field; a stale save shows the conflict and keeps
both; compare shows the three rows `expertpid compare --json` prints.

One browser and one server for the module; each test waits on conditions, never a fixed time.
Skipped when /usr/bin/chromium is missing (`apt-get install -y chromium`; .ci/run does it).
"""

from __future__ import annotations

import json
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest
from page_support import CHROMIUM, browser_page, open_lab, served_app

from app.cli import flag_of
from app.options import RunOptions

pytestmark = [
    pytest.mark.slow,
    pytest.mark.skipif(
        not CHROMIUM.exists(), reason="needs Debian's chromium at /usr/bin/chromium"
    ),
]


@pytest.fixture(scope="module")
def lab(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[Any, Any, str]]:
    pytest.importorskip("playwright")
    data = tmp_path_factory.mktemp("page")
    with served_app(data) as base, browser_page() as (page, log):
        open_lab(page, base)
        yield page, log, base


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
    # Laptop and projector sizes: nothing wider than the window (the grid scrolls inside).
    for width, height in ((1280, 800), (1920, 1080)):
        page.set_viewport_size({"width": width, "height": height})
        page.wait_for_function(f"() => window.innerWidth === {width}")
        assert js(page, "document.documentElement.scrollWidth") <= width
    page.set_viewport_size({"width": 1280, "height": 800})
    # From the keyboard: Tab walks the editor's controls in order; a grid field takes focus.
    page.focus("#kb-name")
    page.keyboard.press("Tab")
    assert js(page, "document.activeElement.id") == "apply"
    page.focus('#grid input[data-path="rules[0][0].angular.kp"]')
    page.keyboard.press("Tab")
    assert js(page, "document.activeElement.dataset.path") == "rules[0][0].angular.ki"
    assert log.errors == []
    assert log.rejected == []  # no request of a fresh load fails
    assert log.foreign() == []


def test_the_3d_view_renders_in_its_frame(lab: tuple[Any, Any, str]) -> None:
    page, log, base = lab
    if not httpx.get(base + "/api/page").json()["viewer"]:
        pytest.skip("this server has no 3D view (viser not installed)")
    page.wait_for_function("() => document.getElementById('viewer').src.includes('/viser/')")
    frame = page.locator("#viewer").element_handle().content_frame()
    assert frame is not None and f"/viser/{js(page, 'window.__lab.session.id')}/" in frame.url
    # The scene's canvas (viser also keeps small helper canvases), and its panel.
    frame.wait_for_function(
        "() => [...document.querySelectorAll('canvas')].some(c => c.width > 300 && c.height > 200)"
    )
    frame.wait_for_function("() => document.body.innerText.includes('Simulation')")
    assert log.foreign() == []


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
    session = httpx.get(f"{base}/api/sessions/{sid}").json()
    assert session["kb"]["sha256"]  # a draft is in force
    rows = httpx.get(f"{base}/api/sessions/{sid}/log.csv").text.strip().splitlines()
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
    r = httpx.put(f"{base}/api/sessions/{sid}/kb", json=draft)
    assert r.status_code == 422
    want = [p for p in r.json()["problems"] if p.startswith(path + ": ")]
    assert want and shown.inner_text() == want[0]
    field = page.locator(f'#grid input[data-path="{path}"]')
    assert field.get_attribute("aria-invalid") == "true"
    page.fill(f'#grid input[data-path="{path}"]', "0.4")
    assert field.get_attribute("aria-invalid") is None


def test_a_stale_save_shows_the_conflict_and_keeps_both(lab: tuple[Any, Any, str]) -> None:
    page, log, base = lab
    page.click("#kb-load")
    page.wait_for_function("() => window.__lab.editor.etag !== null")
    # Someone else saves a new version in between.
    current = httpx.get(f"{base}/api/kbs/default")
    theirs = current.json()
    before = theirs["rules"][2][2]["angular"]["kp"]
    theirs["rules"][2][2]["angular"]["kp"] = 0.65
    r = httpx.put(
        f"{base}/api/kbs/default", json=theirs, headers={"If-Match": current.headers["ETag"]}
    )
    assert r.status_code == 200, r.text
    path = "rules[0][0].linear.kd"
    page.fill(f'#grid input[data-path="{path}"]', "0.06")
    page.click("#save")
    box = page.locator("#conflict")
    box.wait_for(state="visible")
    text = box.inner_text()
    assert f"version {r.json()['version']}" in text
    assert f"angular.kp 0.65 -> {before:g}" in text  # what they changed, against my draft
    stored = httpx.get(f"{base}/api/kbs/default").json()
    assert stored["version"] == r.json()["version"]
    assert stored["rules"][2][2]["angular"]["kp"] == 0.65  # theirs kept
    assert stored["rules"][0][0]["linear"]["kd"] == 0.05
    assert js(page, "window.__lab.editor.draft.rules[0][0].linear.kd") == 0.06  # mine kept
    page.click("#conflict-copy")
    page.wait_for_function("() => window.__lab.editor.kbId !== 'default'")
    mine = httpx.get(f"{base}/api/kbs/{js(page, 'window.__lab.editor.kbId')}").json()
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


def test_compare_shows_the_clis_three_rows(lab: tuple[Any, Any, str], tmp_path: Path) -> None:
    page, log, _base = lab
    page.click("#compare")
    page.wait_for_function(
        "() => document.querySelectorAll('#metrics tr[data-controller]').length === 3"
    )
    body = js(page, "window.__lab.compare.request")
    shown = js(page, "window.__lab.compare.result.metrics")
    kb_file = tmp_path / "draft.json"
    kb_file.write_text(json.dumps(body["kb"]))
    exe = Path(sys.executable).with_name("expertpid")
    out = subprocess.run([str(exe), "compare", "--json", "--kb", str(kb_file), *_cli_args(body)],
                         capture_output=True, text=True, check=False)  # fmt: skip
    assert out.returncode == 0, out.stderr
    assert shown == json.loads(out.stdout)
    rows = js(
        page,
        """[...document.querySelectorAll('#metrics tr[data-controller]')]
        .map(r => [r.dataset.controller,
                   r.querySelector('td[data-key=average_deviation_m]').textContent])""",
    )
    assert [r[0] for r in rows] == ["pid", "expert", "expert-smooth"]
    for name, text in rows:
        assert float(text) == pytest.approx(shown[name]["average_deviation_m"], rel=1e-3)
    assert js(page, "Object.keys(window.__lab.compare.result.trajectories).length") == 4
    assert log.errors == []
    assert log.foreign() == []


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
    v1 = httpx.get(f"{base}/api/kbs/default/versions/1").json()["document"]
    page.click("#version-restore")
    page.wait_for_function("() => window.__lab.editor.version === 3")
    now = httpx.get(f"{base}/api/kbs/default").json()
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
    first = httpx.get(f"{base}/api/sessions/{sid}").json()["kb"]["sha256"]
    assert first
    page.get_by_label("remove row 2").click()
    page.get_by_label("remove column 1").click()
    assert js(page, "document.querySelectorAll('#grid td').length") == 9
    assert js(page, "window.__lab.editor.draft.distance_thresholds_m.length") == 2
    page.click("#apply")
    page.wait_for_function(f"() => window.__lab.session.kb.sha256 !== '{first}'")
    assert js(page, "document.getElementById('kb-status').textContent").startswith("Applied")
    assert log.errors == []
