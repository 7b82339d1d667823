"""/api/kbs/{id}/check and /api/kbs/check: the checks of a knowledge base (kb.check) for a
stored one, or for a draft the page is editing. Nothing is stored and nothing is refused for
a finding; only an invalid draft is (422, as a save would refuse it).

A check's cost is the client's choice (a 17 x 17 table: 12 s of python-control the first
time), so it runs in a worker process of its own (`CheckWorkers`, app.workers), never in a
thread of the server, whose interpreter lock the tick needs; at most CHECKS_AT_ONCE are
under way or waiting (503 with Retry-After above)."""

from __future__ import annotations

import asyncio
from concurrent.futures import ProcessPoolExecutor
from typing import Annotated, Any

from anyio import to_thread
from fastapi import APIRouter, Query, Request
from pydantic import BaseModel, ConfigDict, Field, ValidationError

from app.api.deps import Store, document_body
from app.api.kbs import KbId
from app.errors import BODY_RESPONSES, COMMON_RESPONSES, NOT_FOUND, ApiError, Problem
from app.options import RunOptions
from app.workers import end_pool, low_priority_pool
from kb.check import DEFAULT_JUMP_FRACTION, CheckReport, CheckSettings, check_document
from kb.document import KnowledgeBaseDocument
from kb.problems import problems

router = APIRouter(prefix="/api/kbs", tags=["knowledge bases"], responses=COMMON_RESPONSES)

_RUN_FIELDS = ("controller", "smoothing", "distance_band_m", "angle_band_deg", "window_s",
               "dt_s", "command_scale", "speed_max_m_s", "turn_rate_max_rad_s",
               "pose_noise_m", "yaw_noise_deg", "latency_s")  # fmt: skip


class CheckQuery(BaseModel):
    """The run the knowledge base is checked for: each field is the run option of the same
    name (its bounds and default: GET /api/meta), plus the jump threshold."""

    model_config = ConfigDict(extra="forbid")
    controller: str | None = None
    smoothing: str | None = None
    distance_band_m: float | None = None
    angle_band_deg: float | None = None
    window_s: float | None = None
    dt_s: float | None = None
    command_scale: float | None = None
    speed_max_m_s: float | None = None
    turn_rate_max_rad_s: float | None = None
    pose_noise_m: float | None = None
    yaw_noise_deg: float | None = None
    latency_s: float | None = None
    jump_fraction: float = Field(
        DEFAULT_JUMP_FRACTION, gt=0.0, le=2.0, allow_inf_nan=False,
        description="a boundary is named when its predicted jump exceeds this share of the "
        "channel's output limit",
    )  # fmt: skip


def settings_of(query: CheckQuery) -> CheckSettings:
    """The query validated as run options (their bounds, their messages); 422 naming the
    query parameter else."""
    values: dict[str, Any] = {k: getattr(query, k) for k in _RUN_FIELDS}
    try:
        options = RunOptions.model_validate({k: v for k, v in values.items() if v is not None})
        spec = options.to_run_spec()
        settings = CheckSettings.from_spec(spec, jump_fraction=query.jump_fraction)
    except ValidationError as exc:
        raise ApiError(422, [f"{p} (query parameter)" for p in problems(exc)]) from None
    return settings


CHECK_PROCESSES = 1
CHECKS_AT_ONCE = 16


class CheckWorkers:
    """The checks' worker process (started with the first check) and their admission."""

    def __init__(self, processes: int = CHECK_PROCESSES, at_once: int = CHECKS_AT_ONCE) -> None:
        self.processes = processes
        self.at_once = at_once
        self.active = 0
        self._pool: ProcessPoolExecutor | None = None

    async def run(self, doc: KnowledgeBaseDocument, settings: CheckSettings) -> CheckReport:
        if self.active >= self.at_once:
            raise ApiError(
                503, [f"(request): {self.active} checks are under way; try again"],
                {"Retry-After": "2"},
            )  # fmt: skip
        self.active += 1
        try:
            if self._pool is None:
                self._pool = low_priority_pool(self.processes)
            return await asyncio.wrap_future(self._pool.submit(check_document, doc, settings))
        finally:
            self.active -= 1

    def close(self) -> None:
        pool, self._pool = self._pool, None
        if pool is not None:
            end_pool(pool)


BUSY: dict[int | str, dict[str, Any]] = {
    503: {"model": Problem, "description": "Many checks are under way (Retry-After)"}
}


def _workers(request: Request) -> CheckWorkers:
    workers: CheckWorkers = request.app.state.check_workers
    return workers


@router.get(
    "/{kb_id:kb_id}/check",
    summary="Check a stored knowledge base: stability per cell, jumps, chattering",
    responses={**NOT_FOUND, **BUSY},
)
async def check_kb(
    kb_id: KbId, store: Store, request: Request, query: Annotated[CheckQuery, Query()]
) -> CheckReport:
    """The findings for the knowledge base's current version, for the run the query sets up
    (default: the default run options). Findings never block a save."""
    settings = settings_of(query)
    kb = await to_thread.run_sync(lambda: store.get(kb_id))
    return await _workers(request).run(kb.document, settings)


@router.post(
    "/check",
    summary="Check a draft knowledge-base document without storing it",
    responses={**BODY_RESPONSES, **BUSY},
)
async def check_draft(request: Request, query: Annotated[CheckQuery, Query()]) -> CheckReport:
    """The body is a knowledge-base document (as PUT takes it); 422 if it is invalid, with
    the same problems a save would name."""
    settings = settings_of(query)
    doc = await document_body(request, source="body")
    return await _workers(request).run(doc, settings)
