"""A tuning result's terms are the chosen candidate's: the table the search returns, run
again case by case through the one-robot recorded path (sim.engine.simulate, not the
search's batch evaluator), gives exactly `TuneResult.terms`, and they score
`TuneResult.objective`. Wrong terms would go into the tuned document's provenance."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

import kb
from app.tune.objective import case_terms, score
from app.tune.search import TuneSpec, search_cases, tune, tuned_table
from sim.engine import simulate
from sim.metrics import METRIC_COLUMNS, Metrics
from sim.scenarios import RunSpec


def metric_row(m: Metrics) -> list[float]:
    """A Metrics as METRIC_COLUMNS (the jump dicts flattened, None as NaN)."""
    flat = {**m.to_dict()}
    for name in ("max_control_jump", "max_switch_jump"):
        jumps = flat.pop(name)
        flat[f"{name}_linear"], flat[f"{name}_angular"] = jumps["linear"], jumps["angular"]
    return [math.nan if flat[c] is None else float(flat[c]) for c in METRIC_COLUMNS]


@pytest.mark.parametrize("mode", ["gains", "gains+thresholds"])
def test_the_results_terms_are_those_of_the_table_it_returns(mode: str) -> None:
    table = kb.default_document().to_table()
    base = dataclasses.replace(RunSpec(), duration_s=4.0)
    spec = TuneSpec(scenarios=("rear", "lateral"), budget=24, base=base, mode=mode, seed=3)
    result = tune(spec, table)
    assert result.objective < result.start_objective  # a candidate other than the start won
    cases, _ = search_cases(spec, tuned_table(table, result), "expert-smooth")
    rows = [metric_row(simulate(case).metrics) for case in cases]
    terms = case_terms(np.array([rows]))[0]
    np.testing.assert_allclose(result.terms, terms, rtol=1e-12, atol=0)
    j = score(terms[None], result.reference_terms, spec.weights)[0]
    assert j == pytest.approx(result.objective, rel=1e-12)
