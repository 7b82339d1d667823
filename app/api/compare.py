"""/api/compare, /api/sweep and /api/smoothing: what the command line computes, asked over
REST, on a built-in scenario (or a CSV's text) and an optional knowledge-base draft.

`POST /api/compare` runs `expertpid compare --json`'s own code path
(app.cli.compare_controllers): its `metrics` equal what the CLI prints for the same options.
`POST /api/sweep` runs `expertpid sweep --json`'s (app.sweep.run_sweep). `POST
/api/smoothing` gives, for a draft and two band widths, the weight cubic of each boundary as
the controller computes it (sim.expert.infer at the threshold). The simulations run in a
worker thread, one at a time (app.state.run_limiter), never on the event loop; RunOptions'
bounds cap each one's work.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from anyio import CapacityLimiter, to_thread
from fastapi import APIRouter, Request
from pydantic import ValidationError

from app.api.kbs import _parse_json_body, strict_document
from app.cli import MAX_SWEEP_VALUES, CliError, compare_controllers, comparison_cases, flag_of
from app.errors import BODY_RESPONSES, COMMON_RESPONSES, ApiError
from app.options import RunOptions
from app.ratelimit import CHECK_RATE
from kb.document import KnowledgeBaseDocument, KnowledgeBaseError, default_document
from sim import layout as L
from sim.controllers import CONTROLLER_NAMES
from sim.target import BUILTIN, ScenarioError, is_named, parse_trajectory_csv, resolve

router = APIRouter(prefix="/api", tags=["compare"], responses={**COMMON_RESPONSES,
                                                                 **BODY_RESPONSES})  # fmt: skip

MAX_TRAJECTORY_POINTS = 5000
MAX_TRAJECTORY_PERIODS = 1_000_000
"""Longer runs are compared without trajectories (recording them would double the work)."""
MAX_SWEEP_PERIODS = 30_000_000
"""Control periods of one sweep, all runs together (about 3 s of the batch engine)."""
DEFAULT_TRAJECTORY_POINTS = 800
COMPARE_EXTRA = ("kb", "scenario_csv", "trajectory_points")
SWEEP_EXTRA = ("kb", "scenario_csv", "scales", "speeds")
_FIELD_OF_FLAG = {flag_of(name): name for name in RunOptions.model_fields}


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
    "trajectory_points": {
        "type": "integer", "minimum": 0, "maximum": MAX_TRAJECTORY_POINTS,
        "default": DEFAULT_TRAJECTORY_POINTS,
        "description": "x-y points of each trajectory in the answer (evenly spaced in time)",
    },
}  # fmt: skip
SWEEP_FIELDS = {
    **KB_FIELD,
    "scales": {"type": "array", "items": {"type": "number"}, "minItems": 1,
               "maxItems": MAX_SWEEP_VALUES, "default": [1, 2, 3, 4, 5, 6, 8]},
    "speeds": {"type": "array", "items": {"type": "number"}, "minItems": 1,
               "maxItems": MAX_SWEEP_VALUES, "default": [0.4, 0.6, 0.8, 1.0]},
}  # fmt: skip


def _problems(exc: ValidationError, prefix: str = "") -> list[str]:
    lines = []
    for err in exc.errors(include_url=False, include_input=False):
        msg = str(err["msg"]).removeprefix("Value error, ")
        loc = "".join(f"[{p}]" if isinstance(p, int) else f".{p}" for p in err["loc"])
        where = (prefix + loc).lstrip(".")
        lines.append(f"{where}: {msg}" if where and not msg.startswith(f"{where}:") else msg)
    return lines


def _from_cli(exc: CliError) -> ApiError:
    """A CliError names a flag (`--duration: ...`): the REST answer names the field."""
    text = str(exc)
    flag, sep, rest = text.partition(": ")
    field = _FIELD_OF_FLAG.get(flag.partition(" ")[0])
    return ApiError(422, [f"{field}: {rest}" if sep and field else text])


def _body(raw: bytes) -> dict[str, Any]:
    if not raw.strip():
        return {}
    data = _parse_json_body(raw, merge=True)
    if not isinstance(data, dict):
        raise ApiError(422, ["(body): must be a JSON object"])
    return data


def _inputs(
    data: dict[str, Any], extra: tuple[str, ...]
) -> tuple[RunOptions, Any, Any, KnowledgeBaseDocument]:
    """Options, rule table, target and document of a body whose fields are RunOptions' and
    `extra`; ApiError naming each bad field (an unknown one too)."""
    fields = {k: v for k, v in data.items() if k not in extra}
    problems: list[str] = []
    options = None
    try:
        options = RunOptions.model_validate(fields)
    except ValidationError as exc:
        problems += _problems(exc)
    doc = default_document()
    if data.get("kb") is not None:
        try:
            doc = strict_document(data["kb"], "kb")
        except KnowledgeBaseError as exc:
            problems += [f"kb.{p}" if not p.startswith("(") else f"kb: {p}" for p in exc.problems]
        except ApiError as exc:
            problems += [f"kb: {p.partition(': ')[2]}" for p in exc.problems]
    csv_text = data.get("scenario_csv")
    if csv_text is not None and not isinstance(csv_text, str):
        problems.append("scenario_csv: must be the CSV file's text (a string)")
    if problems:
        raise ApiError(422, problems)
    assert options is not None
    try:
        if isinstance(csv_text, str):
            name = options.scenario if options.scenario.endswith(".csv") else "upload.csv"
            target = parse_trajectory_csv(csv_text.replace("\r\n", "\n"), name)
        elif is_named(options.scenario):
            target = resolve(options.scenario, options.seed)
        else:
            raise ApiError(
                422,
                [f"scenario: {options.scenario!r} is not a built-in scenario "
                 f"({', '.join(BUILTIN)}) or family:NAME; send a recording's text as "
                 "scenario_csv"],
            )  # fmt: skip
    except ScenarioError as exc:
        raise ApiError(422, [f"scenario_csv: {exc}"]) from None
    return options, doc.to_table(), target, doc


def _limiter(request: Request) -> CapacityLimiter:
    limiter: CapacityLimiter | None = getattr(request.app.state, "run_limiter", None)
    if limiter is None:
        limiter = request.app.state.run_limiter = CapacityLimiter(1)
    return limiter


def _trajectories(cases: list[Any], points: int) -> dict[str, Any]:
    """The three runs again, recorded, as x-y polylines of at most `points` points each
    (and the reference point the UGV follows, from the first run)."""
    from sim.engine import Batch

    if points <= 0 or max(int(c.n_steps or 0) for c in cases) > MAX_TRAJECTORY_PERIODS:
        return {}
    batch = Batch(cases)
    total = max(int(c.n_steps or 0) for c in cases)
    every = max(1, math.ceil(total / points))
    xs: list[list[np.ndarray]] = [[] for _ in cases]
    ref: list[np.ndarray] = []
    done = 0
    while done < total:
        n = min(2000 * every, total - done)
        rec = batch.advance(np.full(len(cases), n), record=True)
        assert rec is not None
        keep = np.arange((-done) % every, n, every)
        for i in range(len(cases)):
            xs[i].append(rec[i, keep][:, [L.R_X, L.R_Y]])
        ref.append(rec[0, keep][:, [L.R_TX, L.R_TY]])
        done += n

    def polyline(parts: list[np.ndarray]) -> dict[str, list[float | None]]:
        a = np.concatenate(parts) if parts else np.empty((0, 2))
        clean = [[float(v) if math.isfinite(v) else None for v in col] for col in a.T]
        return {"x": clean[0], "y": clean[1]}

    out = {name: polyline(xs[i]) for i, name in enumerate(CONTROLLER_NAMES)}
    out["reference"] = polyline(ref)
    return out


def _compare(data: dict[str, Any]) -> dict[str, Any]:
    options, table, target, doc = _inputs(data, COMPARE_EXTRA)
    points = data.get("trajectory_points", DEFAULT_TRAJECTORY_POINTS)
    if type(points) is not int or not 0 <= points <= MAX_TRAJECTORY_POINTS:
        raise ApiError(
            422, [f"trajectory_points: a whole number from 0 to {MAX_TRAJECTORY_POINTS}"]
        )
    try:
        metrics, diverged, cases = compare_controllers(options, table, target)
    except CliError as exc:
        raise _from_cli(exc) from None
    return {
        "scenario": target.name,
        "seed": options.seed,
        "duration_s": cases[0].duration_s,
        "kb_name": doc.name,
        "metrics": metrics,
        "diverged": diverged,
        "trajectories": _trajectories(cases, points),
    }


def _values(data: dict[str, Any], key: str, field: str, default: list[float]) -> list[float]:
    values = data.get(key, default)
    if not isinstance(values, list) or not 1 <= len(values) <= MAX_SWEEP_VALUES:
        raise ApiError(422, [f"{key}: a list of 1 to {MAX_SWEEP_VALUES} numbers"])
    out = []
    for i, v in enumerate(values):
        try:
            RunOptions.model_validate({field: v})
        except ValidationError as exc:
            reason = _problems(exc)[0].partition(": ")[2]
            raise ApiError(422, [f"{key}[{i}]: {reason}"]) from None
        out.append(float(v))
    return out


def _sweep(data: dict[str, Any]) -> dict[str, Any]:
    from app.sweep import CHECKS, run_sweep

    options, table, target, doc = _inputs(data, SWEEP_EXTRA)
    scales = _values(data, "scales", "command_scale", [1, 2, 3, 4, 5, 6, 8])
    speeds = _values(data, "speeds", "speed_max_m_s", [0.4, 0.6, 0.8, 1.0])
    try:
        cases = comparison_cases(options, table, target)  # a bad option before the grid runs
        work = len(scales) * len(speeds) * sum(int(c.n_steps or 0) for c in cases)
        if work > MAX_SWEEP_PERIODS:
            raise ApiError(422, [
                f"scales: {len(scales)} x {len(speeds)} speeds x 3 controllers of "
                f"{cases[0].n_steps} control periods is {work:,}; at most "
                f"{MAX_SWEEP_PERIODS:,} (fewer values, or a shorter duration_s)"])  # fmt: skip
        rows = run_sweep(options.to_run_spec(), table, target, scales, speeds)
    except CliError as exc:
        raise _from_cli(exc) from None
    except ValueError as exc:
        raise ApiError(422, [str(exc)]) from None
    return {"scenario": target.name, "kb_name": doc.name, "checks": list(CHECKS), "rows": rows}


@router.post(
    "/compare",
    summary="pid, expert and expert-smooth on one scenario, as `expertpid compare --json`",
    openapi_extra={"requestBody": _options_schema(COMPARE_FIELDS)},
    dependencies=[CHECK_RATE],
)
async def compare(request: Request) -> dict[str, Any]:
    """The body is `expertpid compare`'s options (RunOptions' names; all optional, the CLI's
    defaults), plus an optional knowledge-base draft `kb`, `scenario_csv` and
    `trajectory_points`. `metrics` is what `expertpid compare --json` prints."""
    data = _body(await request.body())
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
    data = _body(await request.body())
    return await to_thread.run_sync(lambda: _sweep(data), limiter=_limiter(request))


SMOOTHING_FIELDS = ("kb", "distance_band_m", "angle_band_deg")


def _abcd(c: tuple[float, float, float, float]) -> dict[str, float]:
    return dict(zip("abcd", c, strict=True))


def _smoothing(data: dict[str, Any]) -> dict[str, Any]:
    from sim.expert import infer

    doc = default_document()
    problems = [f"{k}: unknown field" for k in data if k not in SMOOTHING_FIELDS]
    if data.get("kb") is not None:
        try:
            doc = strict_document(data["kb"], "kb")
        except KnowledgeBaseError as exc:
            problems += [f"kb.{p}" for p in exc.problems]
        except ApiError as exc:
            problems += [f"kb: {p.partition(': ')[2]}" for p in exc.problems]
    bands: dict[str, float] = {}
    for key in ("distance_band_m", "angle_band_deg"):
        v = data.get(key, 0.0)
        if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v) or v < 0:
            problems.append(f"{key}: must be a finite number >= 0")
        else:
            bands[key] = float(v)
    if problems:
        raise ApiError(422, problems)
    table = doc.to_table()
    d_band, a_band = bands["distance_band_m"], math.radians(bands["angle_band_deg"])
    try:
        mid_a = float(table.angle_thresholds_rad[0]) / 2 if len(table.angle_thresholds_rad) else 0
        mid_d = float(table.distance_thresholds_m[0]) / 2 if len(table.distance_thresholds_m) else 0
        distance = []
        for t in table.distance_thresholds_m:
            r = infer(table, float(t), mid_a, d_band, 0.0)
            distance.append({"threshold": float(t), "unit": "m", "cubic": _abcd(r.distance_cubic)})
        angle = []
        for t, deg in zip(table.angle_thresholds_rad, doc.angle_thresholds_deg, strict=True):
            r = infer(table, mid_d, float(t), 0.0, a_band)
            angle.append({"threshold": deg, "unit": "deg",
                          "cubic": _abcd(r.angle_cubic)})  # fmt: skip
    except ValueError as exc:
        msg = str(exc)
        key = "angle_band_deg" if "angle" in msg.partition(":")[0] else "distance_band_m"
        raise ApiError(422, [f"{key}: {msg.partition(': ')[2] or msg}"]) from None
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
                    "distance_band_m": {"type": "number", "minimum": 0},
                    "angle_band_deg": {"type": "number", "minimum": 0},
                }}}},
        }
    },
)  # fmt: skip
async def smoothing(request: Request) -> dict[str, Any]:
    """For each threshold, the cubic w(x) the error-domain smoothing blends the two rules
    with inside that boundary's band (x: e_l in metres, |e_a| in radians); zeros with a
    band of 0. The same numbers as GET /api/kbs/{id}/infer's `smoothing`, for a draft."""
    data = _body(await request.body())
    return await to_thread.run_sync(lambda: _smoothing(data), limiter=_limiter(request))
