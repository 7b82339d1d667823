"""Scenario families (sim.families): seeded generators whose flights stay inside the ranges
their table documents, reachable as `--scenario family:NAME` from every command, listed by
`expertpid scenarios`, and refused with a clear message when the family is unknown."""

import json
import math
from pathlib import Path

import numpy as np
import pytest

from app.cli import main
from app.scenario_list import describe, markdown
from sim.families import FAMILIES, PLATFORM, flight, platform_noise, sample
from sim.target import ScenarioError, resolve

SEEDS = range(40)
DT_S = 0.02
TIMES = np.arange(0.0, 20.0 + DT_S / 2, DT_S)
FINITE = ("rear", "lateral", "steps", "jumps")  # flights that end, by 17 s
ROOT = Path(__file__).resolve().parent.parent


def track(name: str, seed: int) -> np.ndarray:
    spec = resolve(f"family:{name}", seed)
    return np.array([spec.position(float(t)) for t in TIMES])


@pytest.mark.parametrize("name", FAMILIES)
def test_the_same_seed_is_the_same_flight_and_another_seed_another(name):
    a, b = flight(name, 7), flight(f"family:{name}", 7)
    assert a.values == b.values and a.target.params == b.target.params
    np.testing.assert_array_equal(track(name, 7), track(name, 7))
    assert sample(name, 8) != a.values
    assert not np.array_equal(track(name, 8), track(name, 7))


@pytest.mark.parametrize("name", FAMILIES)
def test_each_family_stays_inside_its_documented_ranges(name):
    fam = FAMILIES[name]
    for seed in SEEDS:
        values = sample(name, seed)
        for p in fam.params:
            drawn = values[p.name] if p.each else [values[p.name]]
            if p.each:  # one draw per leg: as many as the family's count says
                assert len(drawn) == values[fam.count], (seed, p.name)
            for v in drawn:
                assert p.low <= v <= p.high, (seed, p.name, v)
                if p.kind == "sign":
                    assert v in (-1.0, 1.0)
                if p.kind == "whole":
                    assert v == int(v)
        xy = track(name, seed)
        reach = np.hypot(xy[:, 0], xy[:, 1]).max()
        assert reach <= fam.reach_m, (seed, reach)
        speed = np.hypot(*np.diff(xy, axis=0).T) / DT_S
        if fam.speed_max_m_s is not None:
            assert speed.max() <= fam.speed_max_m_s * (1 + 1e-9), (seed, speed.max())
        if name in FINITE:  # it has stopped by 17 s: the steady-state window sees it settle
            still = xy[TIMES >= 17.0]
            assert np.ptp(still, axis=0).max() == 0.0, seed


def test_the_families_draw_what_their_ranges_say_not_one_corner():
    """Over many seeds every uniform parameter spreads over most of its range, and both signs
    come up: a generator stuck at one value would pass the range test above."""
    for name, fam in FAMILIES.items():
        draws = [sample(name, s) for s in range(200)]
        for p in fam.params:
            vals = np.concatenate([np.atleast_1d(d[p.name]) for d in draws])
            if p.kind == "uniform":
                spread = (vals.max() - vals.min()) / (p.high - p.low)
                assert spread > 0.8, (name, p.name, spread)
            else:
                assert set(vals) == set(range(int(p.low), int(p.high) + 1)) - (
                    {0} if p.kind == "sign" else set()), (name, p.name)  # fmt: skip


def test_a_jump_moves_the_target_within_one_control_period():
    f = flight("jumps", 3)
    t = f.values["after_s"][0]
    before, after = f.target.position(t - 0.01), f.target.position(t + 0.01)
    assert math.dist(before, after) == pytest.approx(f.values["jump_m"][0], abs=1e-9)


def test_a_rear_flight_ends_behind_the_ugv_on_the_side_drawn():
    for seed in SEEDS:
        v = sample("rear", seed)
        x, y = resolve("family:rear", seed).position(20.0)
        assert x == pytest.approx(-v["behind_m"]) and y == pytest.approx(v["side"] * v["lateral_m"])
    assert {sample("rear", s)["side"] for s in SEEDS} == {-1.0, 1.0}


def test_platform_noise_is_seeded_in_range_and_leaves_the_flight_alone():
    a, b = platform_noise("family:rear", 5), platform_noise("rear", 5)
    assert a == b and a != platform_noise("rear", 6)
    for s in SEEDS:
        drawn = platform_noise("family:random", s)
        assert all(p.low <= drawn[p.name] <= p.high for p in PLATFORM)
    assert flight("rear", 5).values == sample("rear", 5)


@pytest.mark.parametrize("bad", ["family:nope", "family:", "nope"])
def test_an_unknown_family_names_the_known_ones(bad):
    with pytest.raises(ScenarioError) as err:
        resolve(bad, 0)
    assert "family:NAME" in str(err.value)
    if bad.startswith("family:"):
        with pytest.raises(ScenarioError, match="unknown scenario family"):
            flight(bad, 0)


def test_a_seed_out_of_range_is_refused():
    with pytest.raises(ScenarioError, match="seed"):
        sample("rear", -1)


def test_run_flies_a_family_by_seed_and_refuses_an_unknown_one(capsys):
    assert main(["run", "--scenario", "family:lateral", "--seed", "4", "--duration", "3",
                 "--json"]) == 0  # fmt: skip
    first = json.loads(capsys.readouterr().out)
    assert main(["run", "--scenario", "family:lateral", "--seed", "4", "--duration", "3",
                 "--json"]) == 0  # fmt: skip
    assert json.loads(capsys.readouterr().out) == first
    assert main(["run", "--scenario", "family:nope", "--duration", "3"]) == 2
    err = capsys.readouterr().err
    assert "unknown scenario" in err and "Traceback" not in err


def test_scenarios_lists_every_family_with_its_ranges(capsys):
    assert main(["scenarios", "--json"]) == 0
    listed = json.loads(capsys.readouterr().out)
    assert [f["name"] for f in listed["families"]] == [f"family:{n}" for n in FAMILIES]
    for f in listed["families"]:
        fam = FAMILIES[f["name"].removeprefix("family:")]
        assert [(p["name"], p["low"], p["high"]) for p in f["params"]] == [
            (p.name, p.low, p.high) for p in fam.params]  # fmt: skip
    assert main(["scenarios"]) == 0
    text = capsys.readouterr().out
    assert all(f"family:{n}" in text for n in FAMILIES) and "behind_m" in text


def test_the_documented_table_is_the_generators_own():
    """docs/tuning.md carries `expertpid scenarios --markdown` as it is now."""
    doc = (ROOT / "docs" / "tuning.md").read_text(encoding="utf-8")
    assert markdown(describe()) in doc


@pytest.fixture(scope="module")
def client(tmp_path_factory: pytest.TempPathFactory):
    from fastapi.testclient import TestClient

    from app.main import create_app
    from app.settings import Settings

    path = tmp_path_factory.mktemp("families") / "kb.db"
    with TestClient(create_app(Settings(db_url=f"sqlite:///{path}", scene_view=False))) as c:
        yield c


def test_compare_and_sessions_take_a_family_and_refuse_an_unknown_one(client, capsys):
    body = {"scenario": "family:steps", "seed": 3, "duration_s": 6.0, "trajectory_points": 0}
    r = client.post("/api/compare", json=body)
    assert r.status_code == 200, r.text
    assert main(["compare", "--scenario", "family:steps", "--seed", "3", "--duration", "6",
                 "--json"]) == 0  # fmt: skip
    assert r.json()["metrics"] == json.loads(capsys.readouterr().out)
    bad = client.post("/api/compare", json={**body, "scenario": "family:nope"})
    assert bad.status_code == 422 and "family:NAME" in bad.text
    s = client.post("/api/sessions", json={"scenario": "family:circle", "seed": 2})
    assert s.status_code in (200, 201), s.text
    assert s.json()["settings"]["scenario"] == "family:circle"
    client.delete(f"/api/sessions/{s.json()['id']}")
    bad = client.post("/api/sessions", json={"scenario": "family:nope"})
    assert bad.status_code == 422 and "family:NAME" in bad.text


def test_an_exercise_case_may_be_a_family():
    from pydantic import ValidationError

    from app.exercises import CaseSpec

    assert CaseSpec(scenario="family:hover", seeds=[1, 2]).scenario == "family:hover"
    with pytest.raises(ValidationError, match="family:NAME"):
        CaseSpec(scenario="family:nope")
