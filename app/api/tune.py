"""Tuning jobs over REST: `POST /api/tune` starts one (202 with its id and Location), `GET
/api/tune/{id}` polls its progress and result (or the websocket `/api/tune/{id}/events`
pushes each change of it), `DELETE /api/tune/{id}` (or `POST
.../cancel`) cancels it, keeping the best found so far, `GET /api/tune/{id}/report` is its
report (Markdown; the plots under `.../report/{name}.png`), `GET /api/tune/{id}/document` the
tuned document as a file (stored or not). The search runs in a worker thread
(app.tune.jobs); EXPERTPID_CLIENT_MAX_TUNE_JOBS at a time per client (app.clients),
EXPERTPID_TUNE_MAX_JOBS at once."""

from __future__ import annotations

import asyncio
import dataclasses
import json
import math
from typing import Annotated, Any, Literal

from anyio import to_thread
from fastapi import APIRouter, Depends, Request, Response, WebSocket, WebSocketDisconnect
from fastapi.responses import FileResponse, PlainTextResponse
from pydantic import BaseModel, ConfigDict, Field

from app.access import require_instructor
from app.api.deps import Store, body_schema, json_object, off_the_loop, quote_etag, validated
from app.clients import Claim, client_key, tune_quota
from app.errors import BODY_RESPONSES, COMMON_RESPONSES, ApiError, Problem
from app.tune.fair import planned_robot_steps
from app.tune.jobs import Busy, Job, TuneJobs
from app.tune.objective import Aggregate, Harm, Weights
from app.tune.report import REPORT_FILES
from app.tune.search import (
    MAX_PATIENCE,
    MAX_SMOOTHNESS,
    MAX_VALIDATE_TOP,
    TuneSpec,
    split_cases,
)
from kb.store import NotFound, PreconditionFailed, StoreUnavailable, VersionConflict
from sim.families import FAMILIES
from sim.scenarios import RunSpec
from sim.target import BUILTIN, FAMILY_PREFIX

router = APIRouter(prefix="/api/tune", tags=["tuning"], responses=COMMON_RESPONSES)
JOB_NOT_FOUND: dict[int | str, dict[str, Any]] = {
    404: {"model": Problem, "description": "No such tuning job (or knowledge base)"}
}
START_RESPONSES: dict[int | str, dict[str, Any]] = {
    **JOB_NOT_FOUND,
    **BODY_RESPONSES,
    429: {
        "model": Problem,
        "description": "This client (or its address) runs its share of jobs, or the server "
        "as many as it may at once (Retry-After)",
    },
}

Weight = Annotated[float, Field(ge=0.0, allow_inf_nan=False)]
_W = Weights()
SCENARIO_NAMES = (*BUILTIN, *(FAMILY_PREFIX + f for f in FAMILIES))
Scenario = Literal[SCENARIO_NAMES]  # type: ignore[valid-type]
"""A built-in scenario or a family (a server reads no file a client names)."""
MAX_SCENARIOS = len(SCENARIO_NAMES)
MAX_SPLIT_SEEDS = 100
SeedList = Annotated[list[Annotated[int, Field(ge=0, lt=2**63)]],
                     Field(max_length=MAX_SPLIT_SEEDS)]  # fmt: skip


class ObjectiveWeights(BaseModel):
    """Weights of the objective's terms (app.tune.objective), each finite and >= 0, their sum
    finite."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False, strict=True)
    average: Weight = _W.average
    overshoot: Weight = _W.overshoot
    steady: Weight = _W.steady
    time: Weight = _W.time
    jump: Weight = _W.jump
    control: Weight = _W.control


class HarmLimits(BaseModel):
    """Do no harm (app.tune.objective.Harm): on each validation family's mean (scope
    `family`) or on every validation case (`case`) no metric of the paper more than worse_pct
    % worse than Table 1's, the jumps at most jump_multiple x."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False, strict=True)
    worse_pct: float = Field(5.0, ge=0.0, le=1000.0)
    jump_multiple: float = Field(1.5, ge=1.0, le=1000.0)
    scope: Literal["family", "case"] = "family"


class TuneRequest(BaseModel):
    """A tuning job: what `expertpid tune` takes, for a knowledge base of the library. The
    defaults are those of before the splits (one search on rear and random, chosen on
    training); `expertpid tune`'s plan is `search_from: both` with validation and test."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False, strict=True)
    kb: str = Field("default", min_length=1, max_length=64, description="library id to tune")
    scenarios: list[Scenario] = Field(
        default_factory=lambda: ["rear", "random"],
        min_length=1,
        max_length=MAX_SCENARIOS,
        description="training scenarios: built-ins or family:NAME",
    )
    seeds: int = Field(1, ge=1, le=100, description="training seeds 0..seeds-1")
    validation: list[Scenario] = Field(
        default_factory=list, max_length=MAX_SCENARIOS,
        description="validation scenarios, which choose the result (none: training does)",
    )  # fmt: skip
    validation_seeds: SeedList = Field(default_factory=list)
    test: list[Scenario] = Field(
        default_factory=list, max_length=MAX_SCENARIOS,
        description="test scenarios, never searched, reported in result.check",
    )  # fmt: skip
    test_seeds: SeedList = Field(default_factory=list)
    budget: int = Field(300, ge=2, description="candidate evaluations of each search")
    objective: ObjectiveWeights = Field(default_factory=ObjectiveWeights)
    tail: Literal["none", "worst", "cvar"] = Field("none", description="the aggregate's tail")
    tail_alpha: float = Field(0.25, gt=0.0, le=1.0, description="cvar: the worst share")
    tail_weight: float = Field(0.5, ge=0.0, le=1.0, description="J = (1-w) mean + w tail")
    harm: HarmLimits | None = Field(None, description="do no harm (null: off)")
    smoothness: float = Field(0.0, ge=0.0, le=MAX_SMOOTHNESS)
    patience: int = Field(0, ge=0, le=MAX_PATIENCE, description="early stopping; 0: off")
    validate_top: int = Field(3, ge=1, le=MAX_VALIDATE_TOP)
    platform_noise: bool = False
    search_from: Literal["table", "pid", "both"] = Field(
        "table", description="the table's search starts from Table 1, the tuned PID or both"
    )
    sigma0: float = Field(0.3, gt=0.0, le=10.0)
    tune: Literal["gains", "gains+thresholds"] = "gains"
    controller: Literal["expert-smooth", "pid"] = "expert-smooth"
    seed: int = Field(0, ge=0, lt=2**32)
    popsize: int | None = Field(None, ge=2, le=1000)
    duration_s: float = Field(20.0, gt=0.0, le=120.0)
    store: bool = Field(False, description="store the result as a new version of `kb`")
    report: bool = Field(False, description="write a report (held-out check, plots)")
    baseline: bool = Field(False, description="also tune the fixed-gain PID, for the comparison")


def get_jobs(request: Request) -> TuneJobs:
    jobs: TuneJobs = request.app.state.tune_jobs
    return jobs


def _spec(body: TuneRequest, max_budget: int) -> TuneSpec:
    if body.budget > max_budget:
        raise ApiError(422, [f"budget: at most {max_budget} on this server (got {body.budget})"])
    if body.controller == "pid" and body.tune != "gains":
        raise ApiError(422, ["tune: the fixed-gain PID has no thresholds; use gains"])
    if body.controller == "pid" and body.store:
        raise ApiError(422, ["store: a fixed-gain PID is not stored as a version of a rule table"])
    try:
        weights = Weights(**body.objective.model_dump())
    except ValueError as exc:
        raise ApiError(422, [f"objective: {exc}"]) from None
    spec = TuneSpec(scenarios=tuple(body.scenarios), seeds=body.seeds, budget=body.budget,
                    weights=weights, mode=body.tune, controller=body.controller, seed=body.seed,
                    popsize=body.popsize, sigma0=body.sigma0,
                    base=dataclasses.replace(RunSpec(), duration_s=body.duration_s),
                    validation=tuple(body.validation),
                    validation_seeds=tuple(body.validation_seeds), test=tuple(body.test),
                    test_seeds=tuple(body.test_seeds),
                    aggregate=Aggregate(body.tail, body.tail_alpha, body.tail_weight),
                    harm=None if body.harm is None else Harm(**body.harm.model_dump()),
                    smoothness=body.smoothness, patience=body.patience,
                    validate_top=body.validate_top, platform_noise=body.platform_noise,
                    start=body.search_from)  # fmt: skip
    try:
        spec.validate()
    except ValueError as exc:
        raise ApiError(422, [str(exc)]) from None
    return spec


def _finite(v: float | None) -> float | None:
    return None if v is None or not math.isfinite(v) else float(v)


def _searches(acq: Any) -> dict[str, Any]:
    out = {}
    for key, r in (("pid", acq.pid), ("table", acq.from_reference), ("pid_table", acq.from_pid)):
        if r is None:
            continue
        out[key] = {
            "started_from": r.start_label,
            "objective_before": _finite(r.start_objective),
            "objective_after": _finite(r.objective),
            "validation_objective_before": _finite(r.start_validation_objective),
            "validation_objective_after": _finite(r.validation_objective),
            "feasible": r.feasible,
            "evaluations": r.evaluations,
            "validation_evaluations": r.validation_evaluations,
            "generations": r.generations,
            "stopped": r.stop_reason,
            "learning_curve": r.curve,
        }
        if key == "pid":
            out[key]["gains"] = [float(g) for g in r.gains[0, 0]]
    return out


def _summary(acq: Any, doc: Any, stored: Any, not_stored: str | None, job_id: str,
             extra: dict[str, Any]) -> dict[str, Any]:  # fmt: skip
    """The job's result; `outcome` says in words whether the document was stored, and the
    document stays downloadable (`GET /api/tune/{id}/document`) whatever happened."""
    result = acq.chosen
    if stored is not None:
        outcome = f"done, stored as version {stored.version} of {stored.id!r}"
    elif not_stored is not None:
        outcome = f"done, not stored: {not_stored}"
    else:
        outcome = "done"
    return {
        "outcome": outcome,
        "not_stored": not_stored,
        "document_url": f"/api/tune/{job_id}/document",
        "objective_before": _finite(result.start_objective),
        "objective_after": _finite(result.objective),
        "validation_objective_before": _finite(result.start_validation_objective),
        "validation_objective_after": _finite(result.validation_objective),
        "selected_by": result.selected_by,
        "kept": acq.chosen_start,
        "evaluations": result.evaluations,
        "evaluations_all_searches": acq.evaluations,
        "generations": result.generations,
        "stopped": result.stop_reason,
        "wall_s": round(acq.wall_s, 3),
        "optimiser_share": round(result.optimiser_share, 4),
        "searches": _searches(acq),
        "learning_curve": result.curve,
        "document": doc.model_dump(mode="json"),
        "stored": None
        if stored is None
        else {
            "id": stored.id,
            "version": stored.version,
            "etag": quote_etag(stored.etag),
        },
        **extra,
    }


@router.post(
    "",
    status_code=202,
    summary="start a tuning job",
    responses=START_RESPONSES,
    openapi_extra={
        "requestBody": {
            "required": True,
            "content": {"application/json": {"schema": body_schema(TuneRequest)}},
        }
    },
)
async def start_tune(request: Request, response: Response, store: Store,
                     claim: Annotated[Claim, Depends(tune_quota)]) -> dict[str, Any]:  # fmt: skip
    raw = await request.body()
    # parsed and validated in a worker thread, like every body
    body = await off_the_loop(request, lambda: validated(TuneRequest, json_object(raw)))
    settings = request.app.state.settings
    if body.store:  # a write to the shared library: the instructor's, when a token is set
        require_instructor(request)
    spec = _spec(body, settings.tune_max_budget)
    try:
        stored = await to_thread.run_sync(lambda: store.get(body.kb))
    except NotFound:
        raise ApiError(404, [f"kb: no knowledge base {body.kb!r}"]) from None
    table = stored.document.to_table()

    def prepare() -> float:
        for split in ("train", "validation", "test"):
            split_cases(spec, split, table, "expert-smooth")  # compiles
        return planned_robot_steps(spec, table, body.baseline)

    work_steps = await to_thread.run_sync(prepare)
    if work_steps > settings.tune_max_robot_steps:
        raise ApiError(422, [f"budget: {work_steps:.3g} robot-steps (budget x cases x periods, "
                             f"every search and the check); at most "
                             f"{settings.tune_max_robot_steps:.3g} on this server"])  # fmt: skip

    def work(job: Job, on_progress: Any) -> tuple[Any, dict[str, Any]]:
        from app.tune.check import check, result_heatmap
        from app.tune.fair import acquire
        from app.tune.output import acquisition_summary, tuned_document
        from app.tune.search import tuned_table

        label = f"library {body.kb} version {stored.version}"
        acq = acquire(spec, table, on_progress=on_progress, should_stop=job.cancel.is_set,
                      baseline=body.baseline)  # fmt: skip
        result = acq.chosen
        doc = tuned_document(stored.document, result, label, acquisition_summary(acq))
        job.document = doc
        extra: dict[str, Any] = {"heatmap": result_heatmap(table, acq)}
        saved, not_stored = None, None
        if body.store and not job.cancel.is_set():
            try:
                saved = store.update(body.kb, lambda _c: doc, frozenset({stored.etag}), "replace")
            except (PreconditionFailed, VersionConflict, NotFound) as exc:
                not_stored = f"conflict: {exc}"  # changed (or deleted) while the job ran
            except StoreUnavailable as exc:
                not_stored = f"the database did not answer: {exc}"
            if not_stored is not None:
                job.note = f"done, not stored: {not_stored}"
        chk = None
        if not job.cancel.is_set():
            tuned = None if spec.controller == "pid" else tuned_table(table, result)
            pid = None if acq.pid is None else tuple(float(g) for g in acq.pid.gains[0, 0])
            chk = check(spec, table, tuned, pid)
            extra["check"] = chk.to_dict()
        if job.report_dir is not None and chk is not None:
            from app.tune.report import write_report

            write_report(job.report_dir, stored.document, acq, chk)
        return result, _summary(acq, doc, saved, not_stored, job.id, extra)

    try:
        job = get_jobs(request).start(client_key(request), spec.budget, work, body.report)
    except Busy as exc:
        status = 409 if exc.per_client else 429
        raise ApiError(status, [f"(request): {exc.reason}"], headers={"Retry-After": "5"}) from None
    claim.hold(job.id)
    response.headers["Location"] = f"{request.scope.get('root_path', '')}/api/tune/{job.id}"
    return job.snapshot()


def _job(request: Request, job_id: str) -> Job:
    job = get_jobs(request).get(job_id)
    if job is None:
        raise ApiError(404, [f"id: no tuning job {job_id!r}"])
    return job


@router.get(
    "/{job_id}",
    summary="a tuning job's progress, and its result when done",
    responses=JOB_NOT_FOUND,
)
async def get_tune(job_id: str, request: Request) -> dict[str, Any]:
    return _job(request, job_id).snapshot()


@router.delete(
    "/{job_id}",
    status_code=202,
    summary="cancel a tuning job (keeps its best)",
    responses=JOB_NOT_FOUND,
)
async def delete_tune(job_id: str, request: Request) -> dict[str, Any]:
    _job(request, job_id)
    job = get_jobs(request).cancel(job_id)
    assert job is not None
    return job.snapshot()


@router.post(
    "/{job_id}/cancel", status_code=202, summary="cancel a tuning job", responses=JOB_NOT_FOUND
)
async def cancel_tune(job_id: str, request: Request) -> dict[str, Any]:
    return await delete_tune(job_id, request)


@router.get(
    "/{job_id}/document",
    summary="the tuned knowledge-base document, as a file (stored or not)",
    responses={
        **JOB_NOT_FOUND,
        409: {"model": Problem, "description": "No result yet"},
        200: {"content": {"application/json": {}}},
    },
)
async def get_document(job_id: str, request: Request) -> Response:
    """The document the job tuned, as `GET /api/kbs/{id}/export` gives a stored one (and
    `POST /api/kbs/import` or `expertpid run --kb` take it): also when storing it met a
    conflict, or the job was cancelled (its best so far)."""
    job = _job(request, job_id)
    if job.result is None:
        raise ApiError(
            409, [f"document: the job is {job.state}; its document comes with its result"]
        )
    text = json.dumps(job.result["document"], ensure_ascii=False, indent=2)
    return Response(
        text,
        media_type="application/json",
        headers={"Content-Disposition": f'attachment; filename="tuned-{job_id}.json"'},
    )


@router.get(
    "/{job_id}/report",
    summary="the job's report (Markdown)",
    responses={
        **JOB_NOT_FOUND,
        409: {"model": Problem, "description": "Not done yet"},
        200: {"content": {"text/markdown": {"schema": {"type": "string"}}}},
    },
)
async def get_report(job_id: str, request: Request) -> Response:
    job = _job(request, job_id)
    if job.report_dir is None:
        raise ApiError(404, ["report: this job was started without report: true"])
    if job.state != "done":
        raise ApiError(409, [f"report: the job is {job.state}; its report comes when it is done"])
    text = (job.report_dir / "README.md").read_text(encoding="utf-8")
    return PlainTextResponse(text, media_type="text/markdown; charset=utf-8")


@router.get(
    "/{job_id}/report/{name}",
    summary="a plot of the job's report",
    responses={
        **JOB_NOT_FOUND,
        200: {"content": {"image/png": {"schema": {"type": "string", "format": "binary"}}}},
    },
)
async def get_report_file(job_id: str, name: str, request: Request) -> Response:
    job = _job(request, job_id)
    if name not in REPORT_FILES or job.report_dir is None or job.state != "done":
        raise ApiError(404, [f"name: no {name!r} in this job's report"])
    return FileResponse(job.report_dir / name, media_type="image/png")


EVENT_POLL_S = 0.1


@router.websocket("/{job_id}/events")
async def tune_events(websocket: WebSocket, job_id: str) -> None:
    """The job's snapshot (as GET returns it) each time it changes, the last one when the job
    has ended; then the socket is closed. An unknown job closes it with code 4404."""
    jobs: TuneJobs = websocket.app.state.tune_jobs
    job = jobs.get(job_id)
    await websocket.accept()
    if job is None:
        await websocket.close(code=4404, reason=f"no tuning job {job_id!r}")
        return
    last: dict[str, Any] | None = None
    try:
        while True:
            snap = job.snapshot()
            if snap != last:
                await websocket.send_json(snap)
                last = snap
            if snap["state"] not in ("queued", "running"):
                break
            await asyncio.sleep(EVENT_POLL_S)
    except WebSocketDisconnect:
        return
    await websocket.close()
