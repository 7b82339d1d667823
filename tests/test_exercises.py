"""Exercises (app/exercises.py, /api/exercises): the shipped files load and validate; a
knowledge base that meets the goals passes, Table 1 does not; a change outside what the
exercise allows is refused naming the field; a session's knowledge base is checked as a
draft is; the instructor's list shows who met which goals; bad files are named."""

from __future__ import annotations

import json
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from fastapi.testclient import TestClient

import kb
from app.exercises import (
    ExerciseError,
    base_behaviour,
    check,
    compile_document,
    forbidden_changes,
    load_exercises,
    parse_exercise,
)
from app.main import create_app
from app.settings import EXERCISES_DIR as EXERCISES_DIR_DEFAULT
from app.settings import Settings
from kb.document import KnowledgeBaseDocument

TOKEN = "teach-token"
INSTRUCTOR = {"Authorization": f"Bearer {TOKEN}"}


def table1() -> dict[str, Any]:
    return kb.default_document().model_dump(mode="json")


def edited(**cells: dict[str, dict[str, float]]) -> dict[str, Any]:
    """Table 1 with some cells' gains changed: edited(r0c1={"angular": {"kp": 0.3}})."""
    doc = table1()
    for key, channels in cells.items():
        r, c = int(key[1]), int(key[3])
        for channel, gains in channels.items():
            doc["rules"][r][c][channel].update(gains)
    return doc


# Solutions found with the engine (docs/teaching.md, "Exercises"): each meets every goal of its
# exercise.
SOLUTIONS = {
    "hand-over": edited(r0c1={"angular": {"kp": 0.3, "kd": 0.08}}),
    "less-overshoot": edited(r0c0={"angular": {"kp": 0.4, "kd": 0.08}}),
    "settle-faster": edited(
        r0c0={"angular": {"kp": 0.4}, "linear": {"kp": 0.25, "kd": 0.05}},
    ),
}


@pytest.fixture(scope="module")
def client(tmp_path_factory: pytest.TempPathFactory) -> Iterator[TestClient]:
    db = tmp_path_factory.mktemp("ex") / "lib.db"
    # One client plays every student of the module: its own share of checks is theirs.
    settings = Settings(db_url=f"sqlite:///{db}", scene_view=False, instructor_token=TOKEN,
                        client_check_burst=1000)  # fmt: skip
    with TestClient(create_app(settings)) as c:
        yield c


def compiled(doc: dict[str, Any]) -> Any:
    return compile_document(KnowledgeBaseDocument.model_validate(doc))


def test_the_shipped_exercises_load_and_validate() -> None:
    exercises = load_exercises(EXERCISES_DIR_DEFAULT)
    assert list(exercises) == ["hand-over", "less-overshoot", "settle-faster"]
    suffixes = {p.suffix for p in EXERCISES_DIR_DEFAULT.iterdir()}
    assert {".yaml", ".json"} <= suffixes  # both formats are shown


@pytest.mark.parametrize("exercise_id", list(SOLUTIONS))
def test_table1_does_not_pass_and_the_solution_does(exercise_id: str) -> None:
    ex = load_exercises(EXERCISES_DIR_DEFAULT)[exercise_id]
    assert forbidden_changes(ex, compiled(SOLUTIONS[exercise_id])) == []
    before = check(ex, compiled(table1()))
    after = check(ex, compiled(SOLUTIONS[exercise_id]))
    assert not before["passed"] and after["passed"]
    for goal in after["goals"]:
        assert goal["met"] and goal["figure"] is not None
        bound = goal["below"] if goal["below"] is not None else goal["above"]
        assert (goal["figure"] < bound) if goal["below"] is not None else goal["figure"] > bound


def test_the_figure_is_the_worst_run_and_each_run_is_listed() -> None:
    ex = load_exercises(EXERCISES_DIR_DEFAULT)["less-overshoot"]
    result = check(ex, compiled(table1()))
    deviation = next(g for g in result["goals"] if g["metric"] == "average_deviation_m")
    assert [(r["case"], r["seed"]) for r in deviation["runs"]] == [("random", 1), ("random", 2)]
    assert deviation["figure"] == max(r["value"] for r in deviation["runs"])


def test_the_check_is_the_engine_run_for_that_case() -> None:
    """The figure is what `expertpid run` computes for the same case (one code path)."""
    from app.options import RunOptions
    from sim.engine import simulate
    from sim.scenarios import build_case

    ex = load_exercises(EXERCISES_DIR_DEFAULT)["hand-over"]
    doc = SOLUTIONS["hand-over"]
    result = check(ex, compiled(doc))
    spec = RunOptions(scenario="rear", controller="expert").to_run_spec()
    table = KnowledgeBaseDocument.model_validate(doc).to_table()
    metrics = simulate(build_case(spec, table)).metrics
    jump = next(g for g in result["goals"] if g["metric"] == "max_switch_jump.angular")
    assert jump["figure"] == metrics.max_switch_jump["angular"]


def test_a_change_outside_what_is_allowed_is_named() -> None:
    ex = load_exercises(EXERCISES_DIR_DEFAULT)["hand-over"]  # rules[0][1].angular.* only
    doc = edited(r0c1={"angular": {"kp": 0.3}, "linear": {"kp": 0.5}})
    problems = forbidden_changes(ex, compiled(doc))
    assert problems == [
        "rules[0][1].linear.kp: changed from 0.15 to 0.5; this exercise lets you change only "
        "rules[0][1].angular.*"
    ]
    doc = table1()
    doc["distance_thresholds_m"][0] = 2.5
    assert forbidden_changes(ex, compiled(doc))[0].startswith("distance_thresholds_m[0]: ")
    doc = table1()
    doc["angle_boundaries"][0] = "above"
    assert forbidden_changes(ex, compiled(doc))[0].startswith("angle_boundaries[0]: ")


def test_names_and_descriptions_are_not_behaviour() -> None:
    ex = load_exercises(EXERCISES_DIR_DEFAULT)["hand-over"]
    doc = table1()
    doc["name"], doc["description"] = "mine", "my attempt"
    doc["rules"][0][1]["name"] = "side, near"
    assert forbidden_changes(ex, compiled(doc)) == []


def test_a_table_of_another_shape_is_refused() -> None:
    ex = load_exercises(EXERCISES_DIR_DEFAULT)["hand-over"]
    doc = table1()
    doc["distance_thresholds_m"] = [3.0]
    doc["distance_boundaries"] = ["below"]
    doc["rules"] = doc["rules"][:2]
    problems = forbidden_changes(ex, compiled(doc))
    assert any("is missing (the table's shape changed)" in p for p in problems)


@pytest.mark.parametrize(
    ("pattern", "path", "allowed"),
    [
        ("rules[0][1].angular.*", "rules[0][1].angular.kp", True),
        ("rules[0][1].angular.*", "rules[0][1].linear.kp", False),
        ("rules[0][1].angular", "rules[0][1].angular.kd", True),
        ("rules[0][1]", "rules[0][1].linear.ki", True),
        ("rules[0][1]", "rules[0][10].linear.ki", False),
        ("rules[*][2].angular.kp", "rules[2][2].angular.kp", True),
        ("rules[*][2].angular.kp", "rules[2][1].angular.kp", False),
        ("distance_thresholds_m", "distance_thresholds_m[1]", True),
    ],
)
def test_what_a_path_allows(pattern: str, path: str, allowed: bool) -> None:
    ex = load_exercises(EXERCISES_DIR_DEFAULT)["hand-over"].model_copy(
        update={"may_change": [pattern]}
    )
    assert ex.allows(path) is allowed
    assert path in base_behaviour() or "[10]" in path


# --- files --------------------------------------------------------------------------------

GOOD = {
    "id": "x",
    "title": "t",
    "text": "t",
    "cases": [{"scenario": "rear"}],
    "may_change": ["rules[0][0].angular.*"],
    "goals": [{"metric": "overshoot_m", "below": 0.2}],
}


@pytest.mark.parametrize(
    ("change", "message"),
    [
        ({"goals": [{"metric": "overshot_m", "below": 0.2}]}, "goals[0].metric"),
        ({"goals": [{"metric": "overshoot_m"}]}, "exactly one of below and above"),
        ({"goals": [{"metric": "overshoot_m", "below": 1, "cases": ["lateral"]}]}, "no case"),
        ({"cases": [{"scenario": "mars"}]}, "is not one of"),
        ({"cases": [{"scenario": "rear", "options": {"controller": "lqr"}}]}, "controller"),
        ({"cases": [{"scenario": "rear", "options": {"duration_s": 1e5}, "seeds": [0, 1]}]},
         "control periods"),
        ({"may_change": ["rules[0]..angular"]}, "is not a path"),
        ({"id": "Bad Id"}, "id"),
        ({"extra": 1}, "extra"),
    ],
)  # fmt: skip
def test_a_bad_exercise_file_is_refused_naming_the_field(
    change: dict[str, Any], message: str
) -> None:
    with pytest.raises(ExerciseError, match=r"^bad\.json: ") as err:
        parse_exercise(json.dumps({**GOOD, **change}), "bad.json")
    assert message in str(err.value)


def test_a_bad_file_is_left_out_and_logged(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    (tmp_path / "a.json").write_text(json.dumps(GOOD))
    (tmp_path / "b.yaml").write_text("id: [unclosed\n")
    (tmp_path / "c.json").write_text(json.dumps(GOOD))  # the same id again
    (tmp_path / "notes.txt").write_text("not an exercise")
    assert list(load_exercises(tmp_path)) == ["x"]
    text = caplog.text
    assert "b.yaml: not valid YAML" in text and "c.json: id 'x' is already used" in text


# --- over REST ----------------------------------------------------------------------------


def test_get_lists_the_exercises(client: TestClient) -> None:
    items = client.get("/api/exercises").json()["items"]
    assert [i["id"] for i in items] == ["hand-over", "less-overshoot", "settle-faster"]
    first = items[0]
    assert first["may_change"] == ["rules[0][1].angular.*"]
    assert first["goals"][0]["label"] == "max_switch_jump.angular < 0.05"
    assert client.get("/api/exercises/hand-over").json()["title"] == first["title"]
    assert client.get("/api/exercises/none").status_code == 404


def test_a_draft_that_meets_the_goals_passes(client: TestClient) -> None:
    r = client.post(
        "/api/exercises/hand-over/check",
        json={"document": SOLUTIONS["hand-over"], "student": "Ada"},
    )
    assert r.status_code == 200, r.text
    body = r.json()
    assert body["passed"] and body["student"] == "Ada" and body["kb"]["sha256"]
    assert all(g["met"] for g in body["goals"])


def test_a_draft_that_breaks_a_constraint_is_refused_with_a_message(client: TestClient) -> None:
    doc = edited(r0c0={"angular": {"kp": 0.4}})
    r = client.post("/api/exercises/hand-over/check", json={"document": doc})
    assert r.status_code == 422
    assert r.json()["problems"] == [
        "rules[0][0].angular.kp: changed from 0.3 to 0.4; this exercise lets you change only "
        "rules[0][1].angular.*"
    ]


def test_an_invalid_draft_is_refused_as_the_library_refuses_it(client: TestClient) -> None:
    doc = table1()
    doc["rules"][0][1]["angular"]["kp"] = "0.3"
    r = client.post("/api/exercises/hand-over/check", json={"document": doc})
    assert r.status_code == 422 and "rules[0][1].angular.kp" in r.text


@pytest.mark.parametrize(
    "body",
    [{}, {"session_id": "a", "document": {}}, {"student": "x"}, {"session_id": "a", "x": 1}],
)
def test_a_check_needs_exactly_one_source(client: TestClient, body: dict[str, Any]) -> None:
    assert client.post("/api/exercises/hand-over/check", json=body).status_code == 422


def test_a_sessions_knowledge_base_is_checked_and_the_instructor_sees_it(
    client: TestClient,
) -> None:
    sid = client.post("/api/sessions", json={"controller": "expert"}).json()["id"]
    assert (
        client.put(f"/api/sessions/{sid}/kb", json=SOLUTIONS["less-overshoot"]).status_code == 200
    )
    r = client.post("/api/exercises/less-overshoot/check", json={"session_id": sid})
    assert r.status_code == 200 and r.json()["passed"] and r.json()["student"] == sid
    r = client.post("/api/exercises/hand-over/check", json={"session_id": sid})
    assert r.status_code == 422  # that session changed the near-ahead rule
    [item] = [
        i for i in client.get("/api/sessions", headers=INSTRUCTOR).json()["items"] if i["id"] == sid
    ]
    assert item["exercises"]["less-overshoot"]["passed"]
    assert len(item["exercises"]["less-overshoot"]["met"]) == 3
    assert (
        client.post("/api/exercises/hand-over/check", json={"session_id": "gone"}).status_code
        == 404
    )


def test_the_instructor_list_shows_who_met_which_goals(client: TestClient) -> None:
    client.post("/api/exercises/settle-faster/check", json={"document": table1(), "student": "Bo"})
    client.post(
        "/api/exercises/settle-faster/check",
        json={"document": SOLUTIONS["settle-faster"], "student": "Cy"},
    )
    assert client.get("/api/exercises/results").status_code == 401
    assert (
        client.get("/api/exercises/results", headers={"Authorization": "Bearer x"}).status_code
        == 403
    )
    items = client.get("/api/exercises/results", headers=INSTRUCTOR).json()["items"]
    mine = {i["student"]: i for i in items if i["exercise"] == "settle-faster"}
    assert not mine["Bo"]["passed"] and "time_cost_s < 9.5 on rear" in mine["Bo"]["not_met"]
    assert mine["Cy"]["passed"] and mine["Cy"]["not_met"] == []
    # A new check by the same student replaces the old one.
    client.post(
        "/api/exercises/settle-faster/check",
        json={"document": SOLUTIONS["settle-faster"], "student": "Bo"},
    )
    items = client.get("/api/exercises/results", headers=INSTRUCTOR).json()["items"]
    bo = [i for i in items if i["student"] == "Bo" and i["exercise"] == "settle-faster"]
    assert len(bo) == 1 and bo[0]["passed"]
