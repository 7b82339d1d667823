"""A tuning result as a knowledge-base document, with its provenance.

The document model has no provenance field, so the provenance is JSON text in the document's
`notes` (a short summary goes into `description`): objective and weights, scenarios, seeds,
budget, method and settings, the objective's terms before and after, the project's version.
It holds nothing that changes from one run of the same command to the next (no clock, no
wall time): the same command gives the same document, byte for byte.
"""

from __future__ import annotations

import json
import math
from importlib import metadata
from typing import Any

import numpy as np

from app.tune.objective import FLOORS, TERM_METRICS, TERMS, mean_terms
from app.tune.search import TuneResult
from kb.document import MAX_DESCRIPTION, MAX_NAME, MAX_NOTES, KnowledgeBaseDocument
from kb.document import validate_document as _validate

__all__ = ["PROVENANCE_KIND", "project_version", "provenance", "tuned_document"]

PROVENANCE_KIND = "expertpid-tune/1"
_CHANNELS = (("angular", ("kp", "ki", "kd")), ("linear", ("kp", "ki", "kd")))


def project_version() -> str:
    try:
        return metadata.version("expertpid-lab")
    except metadata.PackageNotFoundError:  # pragma: no cover - run from a source tree
        return "unknown"


def _terms(values: np.ndarray) -> dict[str, float | None]:
    return {t: (float(v) if math.isfinite(v) else None) for t, v in zip(TERMS, values, strict=True)}


def _opt(v: float | None) -> float | None:
    return None if v is None or not math.isfinite(v) else float(v)


def _split(result: TuneResult) -> dict[str, Any]:
    """What the splits, the aggregate and the limits were, and what chose the result."""
    spec = result.spec
    out: dict[str, Any] = {
        "validation": {
            "scenarios": list(spec.validation),
            "seeds": list(spec.validation_seeds),
            "cases": len(result.validation_labels),
        },
        "test": {"scenarios": list(spec.test), "seeds": list(spec.test_seeds)},
        "selected_by": result.selected_by,
        "aggregate": spec.aggregate.text(),
        "do_no_harm": None if spec.harm is None else spec.harm.text(),
        "smoothness": spec.smoothness,
        "patience": spec.patience,
        "validate_top": spec.validate_top,
        "platform_noise": spec.platform_noise,
        "started_from_gains": result.start_label,
    }
    if result.validation_labels:
        out["validation_objective_before"] = _opt(result.start_validation_objective)
        out["validation_objective_after"] = _opt(result.validation_objective)
        out["feasible"] = result.feasible
        if result.validation_terms is not None:
            out["validation_metrics_after"] = _terms(mean_terms(result.validation_terms))
    return out


def provenance(result: TuneResult, source: str, acquisition: dict[str, Any] | None = None
               ) -> dict[str, Any]:  # fmt: skip
    """The provenance of a tuned document: the search that chose it (`result`) and, for an
    acquisition (app.tune.fair), what the other searches found."""
    spec = result.spec
    prov = {
        "kind": PROVENANCE_KIND,
        "project_version": project_version(),
        "started_from": source,
        "controller": spec.controller,
        "tuned": spec.mode,
        "objective": {
            "weights": {t: getattr(spec.weights, t) for t in TERMS},
            "terms": TERM_METRICS,
            "definition": "mean over the cases of the sum of weight x the term's metric / "
            "the starting knowledge base's on the same case (expert-smooth, at least the "
            "floor), divided by the sum of the weights; an unsettled run's time cost is its "
            "duration; metrics_before/after are means over the cases",
            "floors": FLOORS,
        },
        "scenarios": list(spec.scenarios),
        "seeds": list(range(spec.seeds)),
        "cases": [f"{name}:{seed}" for name, seed in result.labels],
        "duration_s": result_duration(result),
        "budget": spec.budget,
        "evaluations": result.evaluations,
        "generations": result.generations,
        "stopped": result.stop_reason,
        "method": "CMA-ES",
        "settings": result.cma_settings,
        "objective_before": result.start_objective,
        "objective_after": result.objective,
        "metrics_before": _terms(mean_terms(result.start_terms)),
        "metrics_after": _terms(mean_terms(result.terms)),
        **_split(result),
    }
    if acquisition is not None:
        prov["acquisition"] = acquisition
    return prov


def acquisition_summary(acq: Any) -> dict[str, Any]:
    """What each search of an acquisition (app.tune.fair.Acquired) found, for the provenance:
    nothing that changes from one run of the same command to the next."""
    out: dict[str, Any] = {"kept": acq.chosen_start}
    for key, r in (("pid", acq.pid), ("from_table1", acq.from_reference),
                   ("from_pid", acq.from_pid)):  # fmt: skip
        if r is None:
            continue
        out[key] = {
            "objective_before": _opt(r.start_objective),
            "objective_after": _opt(r.objective),
            "validation_objective_before": _opt(r.start_validation_objective),
            "validation_objective_after": _opt(r.validation_objective),
            "feasible": r.feasible,
            "evaluations": r.evaluations,
            "stopped": r.stop_reason,
        }
    if acq.pid is not None:
        out["pid"]["gains"] = [float(g) for g in acq.pid.gains[0, 0]]
    return out


def result_duration(result: TuneResult) -> float | None:
    d = result.spec.base.duration_s
    return None if d is None else float(d)


def _rule(gains: np.ndarray, old: dict[str, Any]) -> dict[str, Any]:
    rule = dict(old)
    values = iter(float(g) for g in gains)
    for channel, names in _CHANNELS:
        rule[channel] = {n: next(values) for n in names}
    changed = not np.array_equal(gains, _gains_of(old))
    if changed:
        rule["inferred"] = []  # found by the search, no longer a reconstruction of the paper's
    return rule


def _gains_of(rule: dict[str, Any]) -> np.ndarray:
    return np.array([rule[c][n] for c, names in _CHANNELS for n in names], dtype=np.float64)


def tuned_document(
    start: KnowledgeBaseDocument,
    result: TuneResult,
    source: str,
    acquisition: dict[str, Any] | None = None,
) -> KnowledgeBaseDocument:
    """The starting document with the tuned gains (and thresholds), provenance in `notes`.
    For the fixed-gain PID: a one-rule document (an expert PID with one rule is that PID)."""
    data = start.model_dump(mode="json")
    if result.spec.controller == "pid":
        data.update(distance_thresholds_m=[], distance_boundaries=[], angle_thresholds_deg=[],
                    angle_boundaries=[])  # fmt: skip
        values = iter(float(g) for g in result.gains[0, 0])
        rule: dict[str, Any] = {"name": "fixed", "inferred": []}
        for channel, names in _CHANNELS:
            rule[channel] = {n: next(values) for n in names}
        data["rules"] = [[rule]]
        name = f"fixed-gain PID tuned on {', '.join(result.spec.scenarios)}"
    else:
        rows, cols = result.gains.shape[:2]
        data["rules"] = [[_rule(result.gains[i, j], data["rules"][i][j]) for j in range(cols)]
                         for i in range(rows)]  # fmt: skip
        d, a = result.thresholds
        data["distance_thresholds_m"] = [float(v) for v in d]
        data["angle_thresholds_deg"] = [float(v) for v in np.degrees(a)]
        name = f"{start.name} (tuned)"
    data["name"] = name[:MAX_NAME]
    prov = provenance(result, source, acquisition)
    chosen_on = "training"
    if result.validation_objective is not None:
        before = result.start_validation_objective
        chosen_on = (f"validation (objective {result.validation_objective:.4g} against "
                     f"{math.nan if before is None else before:.4g} at the start)")  # fmt: skip
    data["description"] = (
        f"Tuned by `expertpid tune` (CMA-ES, {result.evaluations} evaluations) from {source} "
        f"on {', '.join(result.spec.scenarios)}: objective {result.objective:.4g} against "
        f"{result.start_objective:.4g} at the start (1.0 = the starting knowledge base); "
        f"chosen on {chosen_on}. Provenance: the JSON in notes."
    )[:MAX_DESCRIPTION]
    notes = json.dumps(prov, separators=(",", ":"), allow_nan=False)
    for key in ("cases", "acquisition"):  # the longest parts go first when it is too long
        if len(notes) <= MAX_NOTES:
            break
        prov[key] = f"left out: the provenance is limited to {MAX_NOTES} characters"
        notes = json.dumps(prov, separators=(",", ":"), allow_nan=False)
    data["notes"] = notes[:MAX_NOTES]
    return _validate(data, "tuned knowledge base")


def read_provenance(doc: KnowledgeBaseDocument) -> dict[str, Any] | None:
    """The provenance a tuned document carries in its notes, or None."""
    try:
        data = json.loads(doc.notes)
    except ValueError:
        return None
    return data if isinstance(data, dict) and data.get("kind") == PROVENANCE_KIND else None
