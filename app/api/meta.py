"""GET /api/meta: the constants the page needs (gain order, controllers, scenarios, metric
labels, the run options' units and bounds), each defined once in Python and served, so that
static/ never restates them."""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter, Response

from app.labels import METRIC_ROWS
from app.options import RunOptions
from app.sweep import CHECKS, DEFAULT_SCALES, DEFAULT_SPEEDS
from app.version import PROJECT_VERSION
from sim.controllers import CONTROLLER_NAMES
from sim.expert import GAIN_NAMES, GAIN_PATHS
from sim.families import FAMILIES
from sim.target import BUILTIN, FAMILY_PREFIX

router = APIRouter(prefix="/api", tags=["meta"])

_BOUNDS = ("minimum", "maximum", "exclusiveMinimum", "exclusiveMaximum", "enum")


def _options() -> dict[str, dict[str, Any]]:
    schema = RunOptions.model_json_schema()
    out: dict[str, dict[str, Any]] = {}
    for name, prop in schema["properties"].items():
        entry: dict[str, Any] = {
            "unit": prop.get("unit", ""),
            "default": prop.get("default"),
            "help": prop.get("description", ""),
        }
        entry.update({k: prop[k] for k in _BOUNDS if k in prop})
        out[name] = entry
    return out


def _tune_defaults() -> dict[str, Any]:
    from app.api.tune import TuneRequest

    return TuneRequest().model_dump(mode="json")


def meta_document() -> dict[str, Any]:
    return {
        "version": PROJECT_VERSION,
        "gain_names": list(GAIN_NAMES),
        "gain_paths": [list(path) for path in GAIN_PATHS],  # [channel, term] of a rule, same order
        "controllers": list(CONTROLLER_NAMES),
        "scenarios": list(BUILTIN),
        "families": [FAMILY_PREFIX + name for name in FAMILIES],
        "metrics": [row.to_dict() for row in METRIC_ROWS],
        "options": _options(),
        # `expertpid sweep`'s grid and the columns of its table (the checks, in its order).
        # POST /api/tune's defaults (the Tune panel's first values).
        "tune": _tune_defaults(),
        "sweep": {
            "scales": list(DEFAULT_SCALES),
            "speeds": list(DEFAULT_SPEEDS),
            "checks": list(CHECKS),
        },
    }


@router.get("/meta", summary="The lab's constants: gain order, metric labels, option bounds")
def get_meta(response: Response) -> dict[str, Any]:
    response.headers["Cache-Control"] = "max-age=60"
    return meta_document()
