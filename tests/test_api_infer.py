"""GET /api/kbs/{id}/infer: every cell and boundary of Table 1 and eq. (16), through the API,
and the smoothing weights where the error-domain smoothing of SPEC §5 applies."""

from __future__ import annotations

import json
import math
from collections.abc import Iterator
from typing import Any

import pytest
from fastapi.testclient import TestClient
from test_kb_table1 import CASES

import kb
from app.main import create_app
from app.settings import Settings


@pytest.fixture(scope="module")
def client(tmp_path_factory: pytest.TempPathFactory) -> Iterator[TestClient]:
    path = tmp_path_factory.mktemp("infer") / "kb.db"
    with TestClient(create_app(Settings(db_url=f"sqlite:///{path}"))) as c:
        yield c


def infer(client: TestClient, **params: Any) -> dict[str, Any]:
    r = client.get("/api/kbs/default/infer", params=params)
    assert r.status_code == 200, r.text
    return r.json()


def triple(gains: dict[str, float]) -> tuple[float, float, float]:
    return (gains["kp"], gains["ki"], gains["kd"])


@pytest.mark.parametrize(("e_l", "e_a_deg", "angular", "linear"), CASES)
def test_table1_through_the_api(
    client: TestClient, e_l: float, e_a_deg: float, angular: tuple, linear: tuple
) -> None:
    out = infer(client, e_l=repr(e_l), e_a_deg=repr(e_a_deg))
    assert triple(out["angular"]) == angular
    assert triple(out["linear"]) == linear
    assert out["smoothing"] is None
    assert -180.0 < out["e_a_wrapped_deg"] <= 180.0
    expected = kb.infer(kb.default_document().to_table(), e_l, math.radians(e_a_deg))
    assert (out["rule"]["row"], out["rule"]["col"]) == (expected.row, expected.col)
    assert out["rule"]["name"] == expected.rule_name


def test_eq16_names_the_rule(client: TestClient) -> None:
    out = infer(client, e_l=6, e_a_deg=160)
    assert out["rule"] == {"index": 8, "row": 2, "col": 2, "name": "far-behind"}
    assert out["kb_id"] == "default" and out["version"] >= 1


def test_any_finite_angle_is_wrapped(client: TestClient) -> None:
    for e_a in (1e300, -1e300, 540.0, -540.0):
        out = infer(client, e_l=1, e_a_deg=e_a)
        assert -180.0 < out["e_a_wrapped_deg"] <= 180.0
    assert infer(client, e_l=1, e_a_deg=-180)["e_a_wrapped_deg"] == 180.0


def test_smoothing_reports_the_share_and_the_cubics_in_force(client: TestClient) -> None:
    table = kb.default_document().to_table()
    inside = infer(client, e_l=4.8, e_a_deg=118, distance_band_m=1.0, angle_band_deg=10.0)
    ref = kb.infer(table, 4.8, math.radians(118), 1.0, math.radians(10.0))
    g = ref.channel_gains()
    assert triple(inside["angular"]) == pytest.approx(triple(g["angular"]))
    assert triple(inside["linear"]) == pytest.approx(triple(g["linear"]))
    s = inside["smoothing"]
    assert s["share"] == pytest.approx(ref.share) and 0.0 < s["share"] < 1.0
    dc = s["distance_cubic"]
    assert (dc["a"], dc["b"], dc["c"], dc["d"]) == pytest.approx(ref.distance_cubic)
    # the weight cubic rises from 0 to 1 across the band [4.5, 5.5] m
    for x, w in ((4.5, 0.0), (5.0, 0.5), (5.5, 1.0)):
        assert dc["a"] * x**3 + dc["b"] * x**2 + dc["c"] * x + dc["d"] == pytest.approx(w)
    assert s["angle_cubic"] is not None
    outside = infer(client, e_l=8, e_a_deg=30, distance_band_m=1.0, angle_band_deg=10.0)
    assert outside["smoothing"]["share"] == 1.0
    assert outside["smoothing"]["distance_cubic"] is None
    assert triple(outside["linear"]) == (0.4, 0.0, 0.0)


def test_smoothed_gains_meet_the_rules_at_the_band_edges(client: TestClient) -> None:
    below = infer(client, e_l=4.5, e_a_deg=30, distance_band_m=1.0)
    above = infer(client, e_l=5.5, e_a_deg=30, distance_band_m=1.0)
    assert triple(below["linear"]) == pytest.approx((0.2, 0.0, 0.0))
    assert triple(above["linear"]) == pytest.approx((0.4, 0.0, 0.0))
    mid = infer(client, e_l=5.0, e_a_deg=30, distance_band_m=1.0)
    assert mid["linear"]["kp"] == pytest.approx(0.3)


def strict_json(text: str) -> Any:
    """Parse as RFC 8259 JSON: NaN and Infinity are not JSON."""

    def refuse(name: str) -> Any:
        raise AssertionError(f"{name} in a JSON answer")

    return json.loads(text, parse_constant=refuse)


def numbers_are_finite(node: Any, where: str = "") -> None:
    if isinstance(node, dict):
        for k, v in node.items():
            numbers_are_finite(v, f"{where}.{k}")
    elif isinstance(node, list):
        for i, v in enumerate(node):
            numbers_are_finite(v, f"{where}[{i}]")
    elif isinstance(node, float):
        assert math.isfinite(node), where


@pytest.mark.parametrize(
    ("params", "parameter"),
    [
        ({"distance_band_m": "1e-300"}, "distance_band_m"),
        ({"distance_band_m": "1e-105"}, "distance_band_m"),
        ({"distance_band_m": "5e-324"}, "distance_band_m"),
        ({"distance_band_m": "9.9e-7"}, "distance_band_m"),
        ({"angle_band_deg": "1e-300"}, "angle_band_deg"),
        ({"angle_band_deg": "1e-105"}, "angle_band_deg"),
        ({"angle_band_deg": "5e-5"}, "angle_band_deg"),
    ],
)
def test_bands_too_narrow_to_evaluate_are_422_naming_the_parameter(
    client: TestClient, params: dict[str, str], parameter: str
) -> None:
    r = client.get("/api/kbs/default/infer", params={"e_l": "3", "e_a_deg": "0", **params})
    assert r.status_code == 422, r.text
    assert r.json()["problems"][0].startswith(f"{parameter} (query parameter): ")


@pytest.mark.parametrize("exponent", range(-320, 1, 7))
def test_no_band_width_gives_a_500_or_a_number_that_is_not_one(
    client: TestClient, exponent: int
) -> None:
    """Over the whole range of doubles: either 422, or an answer in RFC 8259 JSON whose
    numbers are finite, and on the threshold (inside the band) the cubic is given."""
    width = f"1e{exponent}"
    for params in ({"distance_band_m": width}, {"angle_band_deg": width}):
        r = client.get("/api/kbs/default/infer", params={"e_l": "3", "e_a_deg": "60", **params})
        assert r.status_code in (200, 422), r.text
        body = strict_json(r.text)
        numbers_are_finite(body)
        if r.status_code == 200:
            key = "distance_cubic" if "distance_band_m" in params else "angle_cubic"
            assert body["smoothing"][key] is not None
