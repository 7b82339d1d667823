"""Table 1 and eq. (16): every cell and every boundary selects the rule the paper says."""

import math

import pytest

import kb

TABLE = kb.default_document().to_table()

# (e_l [m], e_a [deg], expected angular (kp, ki, kd), expected linear (kp, ki, kd))
CASES = [
    # eq. (16)
    (6.0, 160.0, (0.6, 0.0, 0.0), (0.2, 0.0, 0.0)),
    # every cell, well inside it
    (8.0, 150.0, (0.6, 0.0, 0.0), (0.2, 0.0, 0.0)),
    (8.0, 90.0, (0.4, 0.0, 0.1), (0.3, 0.0, 0.0)),
    (8.0, 30.0, (0.3, 0.1, 0.08), (0.4, 0.0, 0.0)),
    (4.0, 150.0, (0.6, 0.0, 0.0), (0.15, 0.0, 0.0)),
    (4.0, 90.0, (0.4, 0.0, 0.1), (0.18, 0.0, 0.0)),
    (4.0, 30.0, (0.3, 0.1, 0.08), (0.2, 0.0, 0.0)),
    (1.0, 150.0, (0.6, 0.0, 0.0), (0.1, 0.0, 0.0)),
    (1.0, 90.0, (0.4, 0.0, 0.1), (0.15, 0.0, 0.0)),
    (1.0, 30.0, (0.3, 0.1, 0.08), (0.18, 0.0, 0.05)),
    # boundaries as the paper writes them: e_l = 5 -> top row, 3 -> bottom row,
    # |e_a| = 120 -> first column (>= 120), 60 -> last column (<= 60)
    (5.0, 150.0, (0.6, 0.0, 0.0), (0.2, 0.0, 0.0)),
    (3.0, 150.0, (0.6, 0.0, 0.0), (0.1, 0.0, 0.0)),
    (4.0, 120.0, (0.6, 0.0, 0.0), (0.15, 0.0, 0.0)),
    (4.0, 60.0, (0.3, 0.1, 0.08), (0.2, 0.0, 0.0)),
    (5.0, 120.0, (0.6, 0.0, 0.0), (0.2, 0.0, 0.0)),
    (3.0, 60.0, (0.3, 0.1, 0.08), (0.18, 0.0, 0.05)),
    (5.0, 60.0, (0.3, 0.1, 0.08), (0.4, 0.0, 0.0)),
    (3.0, 120.0, (0.6, 0.0, 0.0), (0.1, 0.0, 0.0)),
    # just inside the open intervals
    (5.0 - 1e-9, 120.0 - 1e-7, (0.4, 0.0, 0.1), (0.18, 0.0, 0.0)),
    (3.0 + 1e-9, 60.0 + 1e-7, (0.4, 0.0, 0.1), (0.18, 0.0, 0.0)),
    # the extremes of the ranges
    (0.0, 0.0, (0.3, 0.1, 0.08), (0.18, 0.0, 0.05)),
    (1e6, 180.0, (0.6, 0.0, 0.0), (0.2, 0.0, 0.0)),
    # negative e_a and e_a beyond 180 deg are wrapped first
    (6.0, -160.0, (0.6, 0.0, 0.0), (0.2, 0.0, 0.0)),
    (6.0, 200.0, (0.6, 0.0, 0.0), (0.2, 0.0, 0.0)),  # 200 -> -160
    (4.0, 300.0, (0.3, 0.1, 0.08), (0.2, 0.0, 0.0)),  # 300 -> -60: last column
    (4.0, -300.0, (0.3, 0.1, 0.08), (0.2, 0.0, 0.0)),  # -300 -> 60
    (4.0, 240.0, (0.6, 0.0, 0.0), (0.15, 0.0, 0.0)),  # 240 -> -120: first column
    (4.0, 720.0 + 90.0, (0.4, 0.0, 0.1), (0.18, 0.0, 0.0)),
    (4.0, -180.0, (0.6, 0.0, 0.0), (0.15, 0.0, 0.0)),
]


@pytest.mark.parametrize(("e_l", "e_a_deg", "angular", "linear"), CASES)
def test_table1_selects_the_papers_rule(e_l, e_a_deg, angular, linear):
    result = kb.infer(TABLE, e_l, math.radians(e_a_deg))
    g = result.channel_gains()
    assert (g["angular"]["kp"], g["angular"]["ki"], g["angular"]["kd"]) == angular
    assert (g["linear"]["kp"], g["linear"]["ki"], g["linear"]["kd"]) == linear
    assert result.share == 1.0


def test_eq16_names_the_far_behind_rule():
    result = kb.infer(TABLE, 6.0, math.radians(160.0))
    assert (result.row, result.col) == (2, 2)
    assert result.rule_name == "far-behind"


def test_default_kb_marks_the_inferred_bottom_row():
    doc = kb.default_document()
    for rule in doc.rules[0]:
        assert set(rule.inferred) == {"angular.kd", "linear.kd"}
    for row in doc.rules[1:]:
        for rule in row:
            assert rule.inferred == []
    assert "inferred" in doc.notes


def test_table_shape_is_not_fixed_at_3x3():
    doc = kb.default_document().model_dump()
    doc["distance_thresholds_m"] = [1.0, 3.0, 5.0]
    doc["distance_boundaries"] = ["above", "below", "above"]
    doc["rules"].insert(0, [doc["rules"][0][0]] * 3)
    doc["angle_thresholds_deg"] = [60.0, 120.0, 170.0]
    doc["angle_boundaries"] = ["below", "above", "above"]
    for row in doc["rules"]:
        row.append(row[-1] | {"angular": {"kp": 0.9, "ki": 0.0, "kd": 0.0}})
    table = kb.validate_document(doc).to_table()
    assert (table.n_rows, table.n_cols) == (4, 4)
    assert kb.infer(table, 0.5, math.radians(175.0)).gains["kp_a"] == 0.9
    assert kb.infer(table, 1.0, 0.0).row == 1  # 1 m belongs to the row above
    assert kb.infer(table, 0.99, 0.0).row == 0


def test_the_traditional_pids_default_gains_are_table_1s_rule_for_ordinary_pursuit():
    """sim cannot read the knowledge base (data flows one way), so sim.params restates the
    gains of rules[1][0]; this keeps the two equal, read from the JSON file itself."""
    import json
    from pathlib import Path

    from sim.params import PID_GAINS

    data = json.loads((Path(kb.__file__).parent / "data" / "table1.json").read_text())
    rule = data["rules"][1][0]
    assert data["distance_thresholds_m"][:2] == [3.0, 5.0] and data["angle_thresholds_deg"][0] == 60
    expected = [rule[c][t] for c in ("angular", "linear") for t in ("kp", "ki", "kd")]
    assert list(PID_GAINS.default) == expected
