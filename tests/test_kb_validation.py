"""Validation names the field that is wrong and says why."""

import copy
import json

import pytest
from pydantic import ValidationError

import kb
from kb.problems import MAX_PROBLEMS, problems


def base():
    return kb.default_document().model_dump(mode="json")


def edited(path, value):
    doc = base()
    target = doc
    for key in path[:-1]:
        target = target[key]
    target[path[-1]] = value
    return doc


BAD = [
    (edited(["rules", 2, 1, "angular", "kp"], -0.1), "rules[2][1].angular.kp", "must be >= 0"),
    (edited(["rules", 0, 0, "linear", "kd"], 1e6), "rules[0][0].linear.kd", "must be <= 100"),
    (edited(["rules", 0, 0, "linear", "ki"], "fast"), "rules[0][0].linear.ki", "number"),
    (edited(["rules", 0, 0, "linear", "ki"], "0.3"), "rules[0][0].linear.ki", "number"),
    (edited(["rules", 0, 0, "linear", "ki"], True), "rules[0][0].linear.ki", "number"),
    (edited(["distance_thresholds_m"], ["3", 5.0]), "distance_thresholds_m[0]", "number"),
    (edited(["distance_thresholds_m"], [5.0, 3.0]), "distance_thresholds_m", "increasing"),
    (edited(["distance_thresholds_m"], [3.0, 3.0]), "distance_thresholds_m", "increasing"),
    (edited(["distance_thresholds_m"], [-1.0, 3.0]), "distance_thresholds_m", "outside"),
    (edited(["angle_thresholds_deg"], [60.0, 190.0]), "angle_thresholds_deg", "outside"),
    (edited(["angle_thresholds_deg"], [60.0]), "rules", "columns"),
    (edited(["distance_boundaries"], ["below"]), "distance_boundaries", "one entry"),
    (edited(["angle_boundaries"], ["below", "sideways"]), "angle_boundaries[1]", "below"),
    (edited(["name"], ""), "name", "at least 1"),
    (edited(["name"], "   "), "name", "blank"),
    (edited(["name"], "x" * 101), "name", "at most 100"),
    (edited(["colour"], "red"), "colour", "Extra inputs"),
    (edited(["rules", 1, 1, "angular", "kq"], 0.1), "rules[1][1].angular.kq", "Extra"),
]


@pytest.mark.parametrize(("doc", "where", "why"), BAD)
def test_bad_document_is_rejected_with_field_and_reason(doc, where, why):
    with pytest.raises(kb.KnowledgeBaseError) as err:
        kb.validate_document(doc, "kb.json")
    text = str(err.value)
    assert text.startswith("kb.json: ")
    assert any(p.startswith(where + ":") and why in p for p in err.value.problems), text


def test_row_shape_mismatch_names_the_row():
    doc = base()
    doc["rules"][1] = doc["rules"][1][:2]
    with pytest.raises(kb.KnowledgeBaseError) as err:
        kb.validate_document(doc)
    assert any("rules: row 1 has 2 rules" in p for p in err.value.problems)


@pytest.mark.parametrize("literal", ["NaN", "Infinity", "-Infinity", "1e309"])
def test_non_finite_numbers_are_rejected(literal):
    text = json.dumps(base()).replace('"kp": 0.6', f'"kp": {literal}', 1)
    assert literal in text
    with pytest.raises(kb.KnowledgeBaseError) as err:
        kb.parse_document(text, "kb.json")
    assert "kb.json" in str(err.value)


def test_malformed_json_gives_line_and_column(tmp_path):
    p = tmp_path / "kb.json"
    p.write_text('{\n  "name": "x",\n  oops\n}\n')
    with pytest.raises(kb.KnowledgeBaseError) as err:
        kb.load_document(p)
    assert "line 3" in str(err.value) and str(p) in str(err.value)


def test_empty_and_binary_files_are_rejected(tmp_path):
    empty = tmp_path / "empty.json"
    empty.write_text("  \n")
    with pytest.raises(kb.KnowledgeBaseError, match="empty"):
        kb.load_document(empty)
    binary = tmp_path / "bin.json"
    binary.write_bytes(b"\xff\xfe\x00\x01")
    with pytest.raises(kb.KnowledgeBaseError, match="UTF-8"):
        kb.load_document(binary)
    with pytest.raises(kb.KnowledgeBaseError, match="cannot read"):
        kb.load_document(tmp_path / "missing.json")


def test_document_round_trips_through_json():
    doc = kb.default_document()
    again = kb.parse_document(kb.dump_document(doc))
    assert again == doc
    assert copy.deepcopy(again.model_dump()) == doc.model_dump()


def test_deeply_nested_json_is_rejected_not_crashed():
    with pytest.raises(kb.KnowledgeBaseError, match="more than any knowledge base holds"):
        kb.parse_document("[" * 100_000 + "]" * 100_000, "deep.json")
    with pytest.raises(kb.KnowledgeBaseError, match="nested too deeply"):
        kb.parse_document("[" * 10_000 + "]" * 10_000, "deep.json")


def test_an_impossible_shape_is_one_problem_found_before_any_cell_is_validated():
    doc = kb.default_document().model_dump(mode="json")
    cases = {
        "cells": ({**doc, "rules": [[{}] * 349_000]}, "more than any knowledge base holds"),
        "table": ({**doc, "rules": [[0] * 1000] * 1000}, "rules: List should have at most 17"),
        "unknown": ({**doc, **{f"k{i}": 0 for i in range(50_000)}}, "50000 unknown fields"),
    }
    for name, (data, message) in cases.items():
        # One problem, not one per cell: no cell was validated (a timing would only say so
        # loosely, and a loaded machine breaks it).
        with pytest.raises(kb.KnowledgeBaseError) as exc:
            kb.parse_document(json.dumps(data), name)
        assert len(exc.value.problems) == 1 and message in exc.value.problems[0], name
    # many real problems: the first MAX_PROBLEMS, then how many more
    bad = {**doc, "rules": [[{"angular": {}, "linear": {}}] * 3] * 3}
    with pytest.raises(kb.KnowledgeBaseError) as exc:
        kb.validate_document(bad)
    assert len(exc.value.problems) == 54  # 9 cells x 2 channels x 3 gains
    with pytest.raises(ValidationError) as raw:
        kb.KnowledgeBaseDocument.model_validate(bad)
    lines = problems(raw.value, limit=5)
    assert len(lines) == 6 and lines[-1] == (
        "(document): 49 more problems not listed (only the first 5 are)"
    )
    assert MAX_PROBLEMS == 100
