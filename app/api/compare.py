"""/api/compare, /api/sweep and /api/smoothing: what the command line computes, asked over
REST, on a built-in scenario (or a CSV's text) and an optional knowledge-base draft.

`POST /api/compare` runs `expertpid compare --json`'s own code path (app.runs.compare): its
`metrics` equal what the CLI prints for the same options. `POST /api/sweep` runs `expertpid
sweep --json`'s (app.runs.sweep). `POST
/api/smoothing` gives, for a draft and two band widths, the weight cubic of each boundary as
the controller computes it (sim.expert.infer at the threshold). The simulations run in a
worker thread, one at a time (app.state.run_limiter), never on the event loop; RunOptions'
bounds cap each one's work.
"""

from __future__ import annotations

import math
from typing import Any

from anyio import CapacityLimiter, to_thread
from fastapi import APIRouter, Request
from pydantic import ValidationError

from app import runs
from app.api.deps import draft_problems, json_object
from app.errors import BODY_RESPONSES, COMMON_RESPONSES, ApiError
from app.options import RunOptions
from app.ratelimit import CHECK_RATE
from app.sweep import DEFAULT_SCALES as SWEEP_SCALES
from app.sweep import DEFAULT_SPEEDS as SWEEP_SPEEDS
from kb.document import KnowledgeBaseDocument, default_document
from kb.problems import problems
from sim import params as P
from sim.controllers import CONTROLLER_NAMES, PAPER_CONTROLLERS
from sim.params import ParameterError
from sim.target import ScenarioError

router = APIRouter(prefix="/api", tags=["compare"], responses={**COMMON_RESPONSES,
                                                                 **BODY_RESPONSES})  # fmt: skip

MAX_TRAJECTORY_POINTS = 5000
MAX_TRAJECTORY_PERIODS = 1_000_000
"""Longer runs are compared without trajectories (recording them would double the work)."""
MAX_SWEEP_PERIODS = 30_000_000
"""Control periods of one sweep, all runs together (about 3 s of the batch engine)."""
DEFAULT_TRAJECTORY_POINTS = 800
COMPARE_EXTRA = ("kb", "scenario_csv", "trajectory_points", "controllers", "smoothings")
SWEEP_EXTRA = ("kb", "scenario_csv", "scales", "speeds")
DEFAULT_SCALES = list(SWEEP_SCALES)  # the CLI's, defined once in app/sweep.py
DEFAULT_SPEEDS = list(SWEEP_SPEEDS)


def _options_schema(extra: dict[str, Any]) -> dict[str, Any]:
    schema = RunOptions.model_json_schema(ref_template="#/components/schemas/{model}")
    schema["properties"] = {**schema["properties"], **extra}
    return {"required": False, "content": {"application/json": {"schema": schema}}}


KB_FIELD = {
    "kb": {
        "anyOf": [{"$ref": "#/components/schemas/KnowledgeBaseDocument"}, {"type": "null"}],
        "description": "a knowledge-base draft (default, or null: Table 1, kb/data/table1.json)",
    },
    "scenario_csv": {
        "anyOf": [{"type": "string"}, {"type": "null"}],
        "description": "a recorded UAV trajectory as CSV text (t,x,y[,z]); scenario is its name",
    },
}
COMPARE_FIELDS = {
    **KB_FIELD,
    "controllers": {
        "anyOf": [{"type": "array", "items": {"enum": list(CONTROLLER_NAMES)}, "minItems": 1,
                   "maxItems": len(CONTROLLER_NAMES), "uniqueItems": True}, {"type": "null"}],
        "description": "the controllers compared, in this order (default, or null: "
        f"{', '.join(PAPER_CONTROLLERS)})",
    },
    "trajectory_points": {
        "type": "integer", "minimum": 0, "maximum": MAX_TRAJECTORY_POINTS,
        "default": DEFAULT_TRAJECTORY_POINTS,
        "description": "x-y points of each trajectory in the answer (evenly spaced in time)",
    },
    "smoothings": {
        "anyOf": [{"type": "array",
                   "items": {"type": "string", "enum": [*P.SMOOTHING.choices, "all"]},
                   "maxItems": len(P.SMOOTHING.choices)}, {"type": "null"}],
        "default": [],
        "description": "expert-smooth once per smoothing mode listed (rows expert-smooth:MODE; "
                       "[\"all\"]: every mode); none (or null): once, with the options' "
                       "smoothing",
    },
}  # fmt: skip
SWEEP_FIELDS = {
    **KB_FIELD,
    "scales": {"type": "array", "items": {"type": "number"}, "minItems": 1,
               "maxItems": runs.MAX_SWEEP_VALUES, "default": DEFAULT_SCALES},
    "speeds": {"type": "array", "items": {"type": "number"}, "minItems": 1,
               "maxItems": runs.MAX_SWEEP_VALUES, "default": DEFAULT_SPEEDS},
}  # fmt: skip


def _inputs(
    data: dict[str, Any], extra: tuple[str, ...]
) -> tuple[RunOptions, Any, Any, KnowledgeBaseDocument]:
    """Options, rule table, target and document of a body whose fields are RunOptions' and
    `extra`; ApiError naming each bad field (an unknown one too)."""
    fields = {k: v for k, v in data.items() if k not in extra}
    found: list[str] = []
    options = None
    try:
        options = RunOptions.model_validate(fields)
    except ValidationError as exc:
        found += problems(exc)
    doc: KnowledgeBaseDocument | None = default_document()
    if data.get("kb") is not None:
        doc, kb_problems = draft_problems(data["kb"], "kb")
        found += kb_problems
    csv_text = data.get("scenario_csv")
    if csv_text is not None and not isinstance(csv_text, str):
        found.append("scenario_csv: must be the CSV file's text (a string)")
    if found:
        raise ApiError(422, found)
    assert options is not None and doc is not None
    try:
        target = runs.text_target(options, csv_text)
    except ScenarioError as exc:
        raise ApiError(422, [f"scenario_csv: {exc}"]) from None
    return options, doc.to_table(), target, doc


def _limiter(request: Request) -> CapacityLimiter:
    limiter: CapacityLimiter | None = getattr(request.app.state, "run_limiter", None)
    if limiter is None:
        limiter = request.app.state.run_limiter = CapacityLimiter(1)
    return limiter


def _compare(data: dict[str, Any]) -> dict[str, Any]:
    options, table, target, doc = _inputs(data, COMPARE_EXTRA)
    points = data.get("trajectory_points", DEFAULT_TRAJECTORY_POINTS)
    if type(points) is not int or not 0 <= points <= MAX_TRAJECTORY_POINTS:
        raise ApiError(
            422, [f"trajectory_points: a whole number from 0 to {MAX_TRAJECTORY_POINTS}"]
        )
    smoothings = data.get("smoothings")
    if smoothings is None:  # (not `or []`: an empty object or string is a wrong type, a 422)
        smoothings = []
    if not isinstance(smoothings, list) or len(smoothings) > len(P.SMOOTHING.choices):
        n = len(P.SMOOTHING.choices)
        modes_text = P.SMOOTHING.bounds_text()
        raise ApiError(422, [f"smoothings: a list of at most {n} modes ({modes_text}), or all"])
    modes = runs.check_smoothings(smoothings)  # a ParameterError is a 422 naming its field
    names = runs.compared_controllers(data.get("controllers"))
    result = runs.compare(options, table, target, names, modes)
    trajectories = runs.trajectories(result.cases, points, MAX_TRAJECTORY_PERIODS, result.labels)
    return {
        "scenario": target.name,
        "seed": options.seed,
        "duration_s": result.cases[0].duration_s,
        "kb_name": doc.name,
        "smoothing": options.smoothing,
        "smoothings": modes,
        "metrics": result.metrics,
        "diverged": result.diverged,
        "trajectories": trajectories,
    }


def _sweep(data: dict[str, Any]) -> dict[str, Any]:
    from app.sweep import CHECKS

    options, table, target, doc = _inputs(data, SWEEP_EXTRA)
    scales = runs.sweep_values(data.get("scales", DEFAULT_SCALES), "command_scale", "scales")
    speeds = runs.sweep_values(data.get("speeds", DEFAULT_SPEEDS), "speed_max_m_s", "speeds")
    rows = runs.sweep(options, table, target, scales, speeds, MAX_SWEEP_PERIODS)
    return {"scenario": target.name, "kb_name": doc.name, "checks": list(CHECKS), "rows": rows}


@router.post(
    "/compare",
    summary="pid, expert and expert-smooth (once per smoothing asked) on one scenario, as "
    "`expertpid compare --json`",
    openapi_extra={"requestBody": _options_schema(COMPARE_FIELDS)},
    dependencies=[CHECK_RATE],
)
async def compare(request: Request) -> dict[str, Any]:
    """The body is `expertpid compare`'s options (RunOptions' names; all optional, the CLI's
    defaults), plus an optional knowledge-base draft `kb`, `scenario_csv` and
    `trajectory_points`. `metrics` is what `expertpid compare --json` prints."""
    data = json_object(await request.body(), optional=True)
    return await to_thread.run_sync(lambda: _compare(data), limiter=_limiter(request))


@router.post(
    "/sweep",
    summary="Where the paper's direction holds, as `expertpid sweep --json`",
    openapi_extra={"requestBody": _options_schema(SWEEP_FIELDS)},
    dependencies=[CHECK_RATE],
)
async def sweep(request: Request) -> dict[str, Any]:
    """compare's options plus `scales` and `speeds` (the grid of command scale and speed
    limit); each row says, per check of app.sweep.CHECKS, whether the direction holds."""
    data = json_object(await request.body(), optional=True)
    return await to_thread.run_sync(lambda: _sweep(data), limiter=_limiter(request))


SMOOTHING_FIELDS = ("kb", "distance_band_m", "angle_band_deg")


def _number_schema(param: P.Param) -> dict[str, Any]:
    return {"type": "number", "minimum": param.low, "maximum": param.high,
            "default": 0, "description": param.help}  # fmt: skip


def _abcd(c: tuple[float, float, float, float]) -> dict[str, float]:
    return dict(zip("abcd", c, strict=True))


def _smoothing(data: dict[str, Any]) -> dict[str, Any]:
    from sim.expert import infer

    doc: KnowledgeBaseDocument | None = default_document()
    found = [f"{k}: unknown field" for k in data if k not in SMOOTHING_FIELDS]
    if data.get("kb") is not None:
        doc, kb_problems = draft_problems(data["kb"], "kb")
        found += kb_problems
    bands: dict[str, float] = {}
    for param in (P.DISTANCE_BAND, P.ANGLE_BAND):
        v = data.get(param.name, 0.0)
        try:
            param.check(v)
        except ParameterError as exc:
            found.append(str(exc))
        else:
            bands[param.name] = float(v)
    if found:
        raise ApiError(422, found)
    assert doc is not None
    table = doc.to_table()
    d_band, a_band = bands["distance_band_m"], math.radians(bands["angle_band_deg"])
    mid_a = float(table.angle_thresholds_rad[0]) / 2 if len(table.angle_thresholds_rad) else 0
    mid_d = float(table.distance_thresholds_m[0]) / 2 if len(table.distance_thresholds_m) else 0
    # A band that does not fit the thresholds: ParameterError naming it (a 422).
    distance = []
    for t in table.distance_thresholds_m:
        r = infer(table, float(t), mid_a, d_band, 0.0)
        distance.append({"threshold": float(t), "unit": "m", "cubic": _abcd(r.distance_cubic)})
    angle = []
    for t, deg in zip(table.angle_thresholds_rad, doc.angle_thresholds_deg, strict=True):
        r = infer(table, mid_d, float(t), 0.0, a_band)
        angle.append({"threshold": deg, "unit": "deg", "cubic": _abcd(r.angle_cubic)})
    return {
        "variable": {"distance": "e_l [m]", "angle": "|e_a| [rad]"},
        "distance": distance,
        "angle": angle,
    }


@router.post(
    "/smoothing",
    summary="The weight cubic a x^3 + b x^2 + c x + d of each boundary of a draft",
    openapi_extra={
        "requestBody": {
            "required": False,
            "content": {"application/json": {"schema": {
                "type": "object", "additionalProperties": False, "properties": {
                    "kb": KB_FIELD["kb"],
                    "distance_band_m": _number_schema(P.DISTANCE_BAND),
                    "angle_band_deg": _number_schema(P.ANGLE_BAND),
                }}}},
        }
    },
)  # fmt: skip
async def smoothing(request: Request) -> dict[str, Any]:
    """For each threshold, the cubic w(x) the error-domain smoothing blends the two rules
    with inside that boundary's band (x: e_l in metres, |e_a| in radians); zeros with a
    band of 0. The same numbers as GET /api/kbs/{id}/infer's `smoothing`, for a draft."""
    data = json_object(await request.body(), optional=True)
    return await to_thread.run_sync(lambda: _smoothing(data), limiter=_limiter(request))
