"""/api/exercises: the exercises (app/exercises.py), checking a draft or a session's knowledge
base against one, and the instructor's list of who met which goals."""

from __future__ import annotations

from typing import Annotated, Any

from anyio import CapacityLimiter, to_thread
from fastapi import APIRouter, Path, Request, Response
from pydantic import BaseModel, ConfigDict, Field, model_validator

from app.access import INSTRUCTOR_RESPONSES, InstructorOnly
from app.api.deps import Id, body_schema, json_object, off_the_loop, strict_document, validated
from app.errors import BODY_RESPONSES, COMMON_RESPONSES, ApiError, Problem
from app.exercises import Exercise, ResultsBook, check, forbidden_changes
from app.live.sessions import SessionManager, UnknownSession
from app.ratelimit import CHECK_RATE, RATE_RESPONSES
from app.replicas import peer_items
from kb.compiled import KnowledgeBase, compile_document

router = APIRouter(prefix="/api/exercises", tags=["exercises"], responses=COMMON_RESPONSES)

ExerciseId = Annotated[str, Path(pattern=r"^[a-z0-9][a-z0-9-]{0,63}$")]
NOT_FOUND: dict[int | str, dict[str, Any]] = {
    404: {"model": Problem, "description": "No such exercise (or session)"},
}


class CheckRequest(BaseModel):
    """What to check: a draft knowledge-base document, or the one a live session runs."""

    model_config = ConfigDict(extra="forbid")

    session_id: Id | None = None
    document: dict[str, Any] | None = Field(None, description="a knowledge-base document")
    student: str | None = Field(
        None,
        min_length=1,
        max_length=64,
        pattern=r"^[^\x00-\x1f\x7f]+$",
        description="a name for the instructor's list (default: the session id)",
    )

    @model_validator(mode="after")
    def _one_source(self) -> CheckRequest:
        if (self.session_id is None) == (self.document is None):
            raise ValueError("(body): give exactly one of session_id and document")
        return self


def exercises_of(request: Request) -> dict[str, Exercise]:
    exercises: dict[str, Exercise] = getattr(request.app.state, "exercises", {})
    return exercises


def results_of(request: Request) -> ResultsBook:
    book: ResultsBook | None = getattr(request.app.state, "exercise_results", None)
    if book is None:
        book = request.app.state.exercise_results = ResultsBook()
    return book


def _exercise(request: Request, exercise_id: str) -> Exercise:
    ex = exercises_of(request).get(exercise_id)
    if ex is None:
        raise ApiError(404, [f"exercise_id (path parameter): no exercise {exercise_id!r}"])
    return ex


def _limiter(request: Request) -> CapacityLimiter:
    limiter: CapacityLimiter | None = getattr(request.app.state, "check_limiter", None)
    if limiter is None:
        limiter = CapacityLimiter(request.app.state.settings.check_threads)
        request.app.state.check_limiter = limiter
    return limiter


@router.get("", summary="The exercises: text, cases, what may change, goals")
async def list_exercises(request: Request) -> dict[str, list[dict[str, Any]]]:
    return {"items": [ex.summary() for ex in exercises_of(request).values()]}


@router.get(
    "/results",
    summary="Who met which goals (the last check of each student and exercise)",
    dependencies=[InstructorOnly],
    responses=INSTRUCTOR_RESPONSES,
)
async def list_results(request: Request, response: Response) -> dict[str, list[dict[str, Any]]]:
    """With several replicas, the results kept on every replica (app.replicas)."""
    peers = await peer_items(request, response, "/api/exercises/results")
    return {"items": results_of(request).all() + peers}


@router.get("/{exercise_id}", summary="One exercise", responses=NOT_FOUND)
async def get_exercise(exercise_id: ExerciseId, request: Request) -> dict[str, Any]:
    return _exercise(request, exercise_id).summary()


@router.post(
    "/{exercise_id}/check",
    summary="Run a draft, or a session's knowledge base, on the exercise's cases",
    dependencies=[CHECK_RATE],
    responses={**NOT_FOUND, **BODY_RESPONSES, **RATE_RESPONSES},
    openapi_extra={
        "requestBody": {
            "required": True,
            "content": {
                "application/json": {
                    "schema": body_schema(CheckRequest),
                    "example": {"session_id": "Zk3...", "student": "Ada"},
                }
            },
        }
    },
)
async def check_exercise(exercise_id: ExerciseId, request: Request) -> dict[str, Any]:
    """Each goal met or not, with its figure (the worst over the seeds) and each run's value.
    A knowledge base that changes what the exercise does not let change is refused (422),
    each such field named. The result is kept for the instructor's list under `student`
    (or the session id)."""
    ex = _exercise(request, exercise_id)
    raw = await request.body()
    body = await off_the_loop(request, lambda: validated(CheckRequest, json_object(raw)))
    kb: KnowledgeBase
    if body.session_id is not None:
        m: SessionManager = request.app.state.live
        try:
            kb = m.registry.touch(body.session_id).settings.kb
        except UnknownSession:
            raise ApiError(
                404, [f"session_id: no session {body.session_id!r} (it may have expired)"]
            ) from None
    else:
        document = body.document

        def validate() -> KnowledgeBase:
            return compile_document(strict_document(document, "document"))

        kb = await to_thread.run_sync(validate, limiter=_limiter(request))
    forbidden = forbidden_changes(ex, kb)
    if forbidden:
        raise ApiError(422, forbidden[:100])
    result = await to_thread.run_sync(lambda: check(ex, kb), limiter=_limiter(request))
    who = body.student or body.session_id
    if who is not None:
        results_of(request).record(who, result, body.session_id)
    return {**result, "student": who}
