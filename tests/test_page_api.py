"""The REST side of the page: POST /api/compare equals `expertpid compare --json`, POST
/api/sweep equals `expertpid sweep --json`, POST /api/smoothing gives each boundary's cubic,
bad input is a 4xx naming the field; the page and its assets are served by the app."""

from __future__ import annotations

import json
import re
import subprocess
import sys
from collections.abc import Iterator
from html.parser import HTMLParser
from pathlib import Path
from typing import Any

import pytest
from fastapi.testclient import TestClient

import kb
from app.main import create_app
from app.settings import Settings

ROOT = Path(__file__).resolve().parent.parent


@pytest.fixture(scope="module")
def client(tmp_path_factory: pytest.TempPathFactory) -> Iterator[TestClient]:
    path = tmp_path_factory.mktemp("page") / "kb.db"
    # One client runs every compare and sweep of the module: its own share of runs is raised.
    settings = Settings(db_url=f"sqlite:///{path}", scene_view=False, client_check_burst=1000)
    with TestClient(create_app(settings)) as c:
        yield c


def cli_json(*args: str) -> Any:
    out = subprocess.run(
        [sys.executable, "-m", "app.cli", *args, "--json"],
        capture_output=True, text=True, cwd=ROOT, check=False,
    )  # fmt: skip
    assert out.returncode == 0, out.stderr
    return json.loads(out.stdout)


def edited_draft() -> dict[str, Any]:
    doc = kb.default_document().model_dump(mode="json")
    doc["rules"][1][0]["linear"]["kp"] = 0.31
    return doc


def test_compare_equals_the_cli(client: TestClient, tmp_path: Path) -> None:
    draft = edited_draft()
    path = tmp_path / "draft.json"
    path.write_text(json.dumps(draft))
    body = {"scenario": "rear", "duration_s": 12.0, "smoothing": "time", "kb": draft}
    r = client.post("/api/compare", json=body)
    assert r.status_code == 200, r.text
    got = r.json()
    want = cli_json("compare", "--scenario", "rear", "--duration", "12", "--smoothing", "time",
                    "--kb", str(path))  # fmt: skip
    assert got["metrics"] == want
    assert list(got["metrics"]) == ["pid", "expert", "expert-smooth"]
    assert got["diverged"] == []
    trajectories = got["trajectories"]
    assert set(trajectories) == {"pid", "expert", "expert-smooth", "reference"}
    assert 100 < len(trajectories["pid"]["x"]) <= 800
    assert len(trajectories["pid"]["x"]) == len(trajectories["pid"]["y"])


def test_compare_defaults_are_the_cli_defaults(client: TestClient) -> None:
    r = client.post("/api/compare", json={"trajectory_points": 0})
    assert r.status_code == 200, r.text
    assert r.json()["metrics"] == cli_json("compare")
    assert r.json()["trajectories"] == {}


@pytest.mark.parametrize(
    ("body", "field"),
    [
        ({"duration_s": -1}, "duration_s: "),
        ({"command_scale": "4"}, "command_scale: "),
        ({"smoothing": "sometimes"}, "smoothing: "),
        ({"scenario": "elsewhere"}, "scenario: "),
        ({"no_such_option": 1}, "no_such_option: "),
        ({"trajectory_points": 10**6}, "trajectory_points: "),
        ({"scales": [1, 2]}, "scales: "),  # a sweep's field, not compare's
        ({"scenario_csv": "t,x,y\n0,1,0\n0,2,0\n"}, "scenario_csv: "),
        ({"kb": {**edited_draft(), "distance_thresholds_m": [5.0, 3.0]}}, "kb."),
    ],
)
def test_compare_refuses_bad_input_naming_the_field(
    client: TestClient, body: dict[str, Any], field: str
) -> None:
    r = client.post("/api/compare", json=body)
    assert r.status_code == 422, r.text
    assert any(p.startswith(field) for p in r.json()["problems"]), r.json()


def test_a_gain_out_of_range_in_the_draft_is_named_by_its_path(client: TestClient) -> None:
    draft = edited_draft()
    draft["rules"][0][1]["angular"]["kp"] = -1
    r = client.post("/api/compare", json={"kb": draft})
    assert r.status_code == 422
    assert any(p.startswith("kb.rules[0][1].angular.kp: ") for p in r.json()["problems"])


def test_compare_of_a_csv_scenario(client: TestClient) -> None:
    csv = "t,x,y\n0,1,0\n5,3,1\n10,4,3\n"
    r = client.post("/api/compare", json={"scenario_csv": csv, "scenario": "mine.csv"})
    assert r.status_code == 200, r.text
    assert r.json()["scenario"] == "mine.csv"
    assert r.json()["duration_s"] == pytest.approx(10.0)


def test_sweep_equals_the_cli(client: TestClient) -> None:
    body = {"scenario": "rear", "scales": [2, 4], "speeds": [0.6, 1.0], "duration_s": 10.0}
    r = client.post("/api/sweep", json=body)
    assert r.status_code == 200, r.text
    want = cli_json("sweep", "--scenario", "rear", "--scales", "2,4", "--speeds", "0.6,1",
                    "--duration", "10")  # fmt: skip
    assert r.json()["rows"] == want
    assert r.json()["checks"] == list(want[0]["holds"])


@pytest.mark.parametrize(
    ("body", "field"),
    [
        ({"scales": []}, "scales: "),
        ({"scales": [1] * 21}, "scales: "),
        ({"speeds": [0.5, -1]}, "speeds[1]: "),
        ({"scales": ["x"]}, "scales[0]: "),
        ({"mocap_rate_hz": 0}, "mocap_rate_hz: "),
        ({"duration_s": 90000.0}, "scales: "),  # the grid's whole work is bounded
    ],
)
def test_sweep_refuses_bad_input_naming_the_field(
    client: TestClient, body: dict[str, Any], field: str
) -> None:
    r = client.post("/api/sweep", json=body)
    assert r.status_code == 422, r.text
    assert any(p.startswith(field) for p in r.json()["problems"]), r.json()


def test_smoothing_gives_each_boundary_its_cubic(client: TestClient) -> None:
    r = client.post("/api/smoothing", json={"distance_band_m": 1.0, "angle_band_deg": 10.0})
    assert r.status_code == 200, r.text
    got = r.json()
    doc = kb.default_document()
    assert [b["threshold"] for b in got["distance"]] == doc.distance_thresholds_m
    assert [b["threshold"] for b in got["angle"]] == doc.angle_thresholds_deg
    # The weight is 1/2 at the threshold itself, 0 and 1 at the band's edges.
    for b in got["distance"]:
        a, bb, c, d = (b["cubic"][k] for k in "abcd")
        t = b["threshold"]
        assert a * t**3 + bb * t**2 + c * t + d == pytest.approx(0.5)
        x = t + 0.5
        assert a * x**3 + bb * x**2 + c * x + d == pytest.approx(1.0)
    # The same numbers as the library's inference at that point.
    t = got["distance"][0]["threshold"]
    inf = client.get("/api/kbs/default/infer",
                     params={"e_l": t, "e_a_deg": 10, "distance_band_m": 1.0}).json()  # fmt: skip
    assert inf["smoothing"]["distance_cubic"] == pytest.approx(got["distance"][0]["cubic"])
    assert all(v == 0 for b in got["angle"] for v in b["cubic"].values()) is False


def test_smoothing_refuses_a_band_that_does_not_fit(client: TestClient) -> None:
    r = client.post("/api/smoothing", json={"distance_band_m": 50.0})
    assert r.status_code == 422
    assert r.json()["problems"][0].startswith("distance_band_m: ")


def test_the_page_and_its_assets_are_served(client: TestClient) -> None:
    page = client.get("/")
    assert page.status_code == 200
    assert "<title>" in page.text and 'type="module"' in page.text
    assert client.get("/favicon.ico").status_code == 200
    vendor = "/static/vendor/uplot/"
    for asset in ("/static/app.js", vendor + "uPlot.esm.js", vendor + "LICENSE"):
        assert client.get(asset).status_code == 200, asset


class _Inline(HTMLParser):
    """What in an HTML page a Content-Security-Policy without 'unsafe-inline' refuses: a
    script with a body, a style element, a style attribute, an on* handler attribute."""

    def __init__(self) -> None:
        super().__init__()
        self.found: list[str] = []
        self._script = False

    def handle_starttag(self, tag: str, attrs: list[tuple[str, str | None]]) -> None:
        self._script = tag == "script"
        if tag == "style":
            self.found.append("<style>")
        for name, _value in attrs:
            if name == "style" or name.startswith("on"):
                self.found.append(f"<{tag} {name}=...>")

    def handle_data(self, data: str) -> None:
        if self._script and data.strip():
            self.found.append(f"<script> {data.strip()[:40]}")

    def handle_endtag(self, tag: str) -> None:
        self._script = False


def test_the_page_has_no_inline_script_style_or_handler(client: TestClient) -> None:
    # The page, and the docs' pages (a table's column alignment among what they render).
    for url in ["/", *(f"/doc/{p.stem}" for p in sorted((ROOT / "docs").glob("*.md")))]:
        found = _Inline()
        found.feed(client.get(url).text)
        assert found.found == [], url
    # Nor do its scripts write any into the page (markup in strings, style attributes).
    for script in sorted((ROOT / "static").glob("*.js")):
        text = script.read_text()
        for pattern in (
            r"style\s*=\s*['\"]",
            r"\bon[a-z]+\s*=\s*['\"]",
            r"setAttribute\(\s*['\"](style|on)",
        ):
            assert not re.search(pattern, text), (script.name, pattern)
