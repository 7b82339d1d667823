"""/api/kbs: the knowledge-base library. CRUD with versions, restore, import and export,
inference. Every write to an existing knowledge base needs If-Match (428 without, 412 stale)."""

from __future__ import annotations

import math
import re
from typing import Annotated, Any

from anyio import to_thread
from fastapi import APIRouter, Path, Query, Request, Response
from pydantic import BeforeValidator
from starlette.convertors import StringConvertor, register_url_convertor

from app.access import INSTRUCTOR_RESPONSES, InstructorOnly
from app.api.deps import (
    ID_PATTERN,
    Precondition,
    Store,
    check_read_only,
    document_body,
    off_the_loop,
    parse_json_body,
    quote_etag,
    strict_document,
)
from app.errors import (
    BODY_RESPONSES,
    COMMON_RESPONSES,
    NOT_FOUND,
    PRECONDITION_RESPONSES,
    ApiError,
    Problem,
)
from app.schemas import (
    READ_ONLY_FIELDS,
    ChannelGains,
    Cubic,
    InferenceResult,
    KnowledgeBaseList,
    KnowledgeBaseRead,
    KnowledgeBaseSummary,
    MatchedRule,
    Smoothing,
    VersionList,
    VersionRead,
    VersionSummary,
    table1_example,
)
from kb.document import KnowledgeBaseDocument, dump_document
from kb.store import DEFAULT_KB_ID, MAX_VERSION, StoredKnowledgeBase, VersionInfo
from sim import params as P
from sim.expert import MIN_ANGLE_BAND_RAD, MIN_DISTANCE_BAND_M, infer, wrap_angle
from sim.params import ParameterError


class KbIdSegment(StringConvertor):
    """One path segment, but not `import` or `check`: /api/kbs/import and /api/kbs/check (a
    draft's checks) are routes of their own, and no knowledge base can have those ids (ids
    are generated, or `default`), so a GET there is a 405 naming POST rather than a 404 for a
    knowledge base that cannot exist."""

    regex = "(?!(?:import|check)(?:/|$))[^/]+"


register_url_convertor("kb_id", KbIdSegment())

router = APIRouter(prefix="/api/kbs", tags=["knowledge bases"], responses=COMMON_RESPONSES)
WRITE = [InstructorOnly]
"""Every write to the shared library: the instructor token when one is set (app.access)."""

KbId = Annotated[
    str,
    Path(
        description="the knowledge base's id (`default`: Table 1)",
        pattern=ID_PATTERN,
        examples=[DEFAULT_KB_ID],
    ),
]


def _decimal_digits(value: Any) -> Any:
    """A version in a URL is written in decimal digits: Python's int syntax (`1_0`, ` 1`,
    `+1`, other scripts' digits) is not a URL's."""
    if isinstance(value, str) and not re.fullmatch(r"[0-9]{1,10}", value):
        raise ValueError("must be a whole number written in the digits 0-9")
    return value


VersionNumber = Annotated[
    int,
    BeforeValidator(_decimal_digits),
    Path(ge=1, le=MAX_VERSION, description="version number, from 1"),
]
ETAG_HEADER = {"ETag": {"description": "the current version's ETag", "schema": {"type": "string"}}}
LOCATION_HEADER = {
    "Location": {"description": "URL of the new knowledge base", "schema": {"type": "string"}}
}
JSON_DOCUMENT_BODY: dict[str, Any] = {
    "required": True,
    "content": {
        "application/json": {
            "schema": {"$ref": "#/components/schemas/KnowledgeBaseDocument"},
            "example": table1_example(),
        }
    },
}
WRITE_BODY: dict[str, Any] = {
    "required": True,
    "description": "a knowledge-base document (the CLI's --kb file, or what GET returns)",
    "content": {
        "application/json": {"schema": {"$ref": "#/components/schemas/KnowledgeBaseWrite"}}
    },
}
MERGE_PATCH_BODY: dict[str, Any] = {
    "required": True,
    "description": "A JSON merge patch (RFC 7386) of the document: members replace, null "
    "removes, arrays (such as rules) are replaced whole.",
    "content": {
        media: {"schema": {"type": "object"}, "example": {"description": "tuned for class 2"}}
        for media in ("application/merge-patch+json", "application/json")
    },
}


def _read(kb: StoredKnowledgeBase) -> KnowledgeBaseRead:
    """The answer for a stored knowledge base. Its document was validated once, when it was
    written or first read, so the answer is assembled, not validated again."""
    doc = kb.document
    return KnowledgeBaseRead.model_construct(
        **{name: getattr(doc, name) for name in KnowledgeBaseDocument.model_fields},
        id=kb.id,
        version=kb.version,
        is_default=kb.is_default,
        created_at=kb.created_at,
        updated_at=kb.updated_at,
    )


def _with_etag(response: Response, kb: StoredKnowledgeBase) -> KnowledgeBaseRead:
    response.headers["ETag"] = quote_etag(kb.etag)
    return _read(kb)


def _version_summary(v: VersionInfo) -> VersionSummary:
    return VersionSummary(
        version=v.version,
        etag=quote_etag(v.etag),
        action=v.action,
        restored_from=v.restored_from,
        name=v.name,
        created_at=v.created_at,
    )


def _created(response: Response, request: Request, kb: StoredKnowledgeBase) -> KnowledgeBaseRead:
    response.headers["Location"] = str(request.url_for("get_kb", kb_id=kb.id).path)
    return _with_etag(response, kb)


def merge_patch(target: Any, patch: Any) -> Any:
    """RFC 7386 JSON merge patch."""
    if not isinstance(patch, dict):
        return patch
    result = dict(target) if isinstance(target, dict) else {}
    for key, value in patch.items():
        if value is None:
            result.pop(key, None)
        else:
            result[key] = merge_patch(result.get(key), value)
    return result


@router.get("", summary="List the knowledge bases with their names and current versions")
def list_kbs(store: Store) -> KnowledgeBaseList:
    return KnowledgeBaseList(
        items=[
            KnowledgeBaseSummary(
                id=s.id,
                name=s.name,
                version=s.version,
                etag=quote_etag(s.etag),
                is_default=s.is_default,
                created_at=s.created_at,
                updated_at=s.updated_at,
            )
            for s in store.summaries()
        ]
    )


@router.post(
    "",
    dependencies=WRITE,
    status_code=201,
    summary="Create a knowledge base from a document",
    openapi_extra={"requestBody": WRITE_BODY},
    responses={
        **INSTRUCTOR_RESPONSES,
        201: {"headers": {**ETAG_HEADER, **LOCATION_HEADER}},
        **BODY_RESPONSES,
    },
)
async def create_kb(store: Store, request: Request, response: Response) -> KnowledgeBaseRead:
    """The body is a knowledge-base document; read-only fields (as GET returns them) are
    ignored, so GET's output can be posted to copy a knowledge base."""
    doc = await document_body(request)
    kb = await to_thread.run_sync(lambda: store.create(doc))
    return _created(response, request, kb)


@router.post(
    "/import",
    dependencies=WRITE,
    status_code=201,
    summary="Import a knowledge-base JSON file (the CLI's --kb format)",
    openapi_extra={"requestBody": JSON_DOCUMENT_BODY},
    responses={
        **INSTRUCTOR_RESPONSES,
        201: {"headers": {**ETAG_HEADER, **LOCATION_HEADER}},
        **BODY_RESPONSES,
    },
)
async def import_kb(store: Store, request: Request, response: Response) -> KnowledgeBaseRead:
    """The body is the file's bytes, exactly as `GET /api/kbs/{id}/export` wrote them or
    as the CLI's --kb reads them (any Content-Type). Creates a new knowledge base."""
    raw = await request.body()
    doc = await off_the_loop(request, lambda: strict_document(parse_json_body(raw), "import"))
    kb = await to_thread.run_sync(lambda: store.create(doc, action="import"))
    return _created(response, request, kb)


@router.post(
    "/default/recreate",
    dependencies=WRITE,
    summary="Recreate the default knowledge base (Table 1)",
    responses={
        **INSTRUCTOR_RESPONSES,
        200: {"description": "Reset to Table 1 as a new version", "headers": ETAG_HEADER},
        201: {
            "description": "Recreated after a deletion",
            "model": KnowledgeBaseRead,
            "headers": {**ETAG_HEADER, **LOCATION_HEADER},
        },
        **PRECONDITION_RESPONSES,
    },
)
def recreate_default(
    store: Store, if_match: Precondition, request: Request, response: Response
) -> KnowledgeBaseRead:
    """If the default knowledge base (id `default`) was deleted, it comes back as Table 1
    (201), continuing its version history. If it exists, this resets it to Table 1 as a new
    version; like any write to it, that needs If-Match with its current ETag."""
    kb, created = store.recreate_default(if_match)
    if created:
        response.status_code = 201
        return _created(response, request, kb)
    return _with_etag(response, kb)


@router.get(
    "/{kb_id:kb_id}",
    name="get_kb",
    summary="Read a knowledge base",
    responses={200: {"headers": ETAG_HEADER}, **NOT_FOUND},
)
def get_kb(kb_id: KbId, store: Store, response: Response) -> KnowledgeBaseRead:
    """The document plus read-only fields; PUT accepts it back unchanged."""
    return _with_etag(response, store.get(kb_id))


@router.put(
    "/{kb_id:kb_id}",
    dependencies=WRITE,
    summary="Replace a knowledge base (needs If-Match)",
    openapi_extra={"requestBody": WRITE_BODY},
    responses={
        **INSTRUCTOR_RESPONSES,
        200: {"headers": ETAG_HEADER},
        **NOT_FOUND,
        **PRECONDITION_RESPONSES,
        **BODY_RESPONSES,
    },
)
async def replace_kb(
    kb_id: KbId, store: Store, if_match: Precondition, request: Request, response: Response
) -> KnowledgeBaseRead:
    doc = await document_body(request, kb_id)
    kb = await to_thread.run_sync(lambda: store.replace(kb_id, doc, if_match))
    return _with_etag(response, kb)


@router.patch(
    "/{kb_id:kb_id}",
    dependencies=WRITE,
    summary="Change part of a knowledge base with a JSON merge patch (needs If-Match)",
    openapi_extra={"requestBody": MERGE_PATCH_BODY},
    responses={
        **INSTRUCTOR_RESPONSES,
        200: {"headers": ETAG_HEADER},
        415: {"model": Problem, "description": "The body is not a merge patch"},
        **NOT_FOUND,
        **PRECONDITION_RESPONSES,
        **BODY_RESPONSES,
    },
)
async def patch_kb(
    kb_id: KbId, store: Store, if_match: Precondition, request: Request, response: Response
) -> KnowledgeBaseRead:
    """Content-Type `application/merge-patch+json` (or `application/json`). The patch is
    applied to the current version inside the write's transaction; read-only fields in it
    are ignored (`id` must match)."""
    media = request.headers.get("content-type", "").split(";")[0].strip().lower()
    if media not in ("application/merge-patch+json", "application/json"):
        raise ApiError(
            415,
            [
                "Content-Type: a merge patch is application/merge-patch+json or "
                f"application/json (got {media or 'none'!r})"
            ],
        )
    raw = await request.body()
    patch = await off_the_loop(request, lambda: parse_json_body(raw, merge=True))
    if not isinstance(patch, dict):
        raise ApiError(422, ["(body): a merge patch of a knowledge base must be a JSON object"])
    check_read_only(patch, kb_id)
    patch = {k: v for k, v in patch.items() if k not in READ_ONLY_FIELDS}

    def apply(current: KnowledgeBaseDocument) -> KnowledgeBaseDocument:
        return strict_document(merge_patch(current.model_dump(mode="json"), patch), "patch")

    kb = await to_thread.run_sync(lambda: store.update(kb_id, apply, if_match, "patch"))
    return _with_etag(response, kb)


@router.delete(
    "/{kb_id:kb_id}",
    dependencies=WRITE,
    status_code=204,
    summary="Delete a knowledge base (needs If-Match)",
    responses={**INSTRUCTOR_RESPONSES, **NOT_FOUND, **PRECONDITION_RESPONSES},
)
def delete_kb(kb_id: KbId, store: Store, if_match: Precondition) -> Response:
    """Also the default: it is deleted only by this explicit request, and
    `POST /api/kbs/default/recreate` brings it back."""
    store.delete(kb_id, if_match)
    return Response(status_code=204)


@router.get(
    "/{kb_id:kb_id}/versions", summary="The version history, oldest first", responses=NOT_FOUND
)
def list_versions(kb_id: KbId, store: Store) -> VersionList:
    return VersionList(items=[_version_summary(v) for v in store.versions(kb_id)])


@router.get("/{kb_id:kb_id}/versions/{n}", summary="Read version n", responses=NOT_FOUND)
def get_version(kb_id: KbId, n: VersionNumber, store: Store) -> VersionRead:
    v = store.version(kb_id, n)
    return VersionRead(**_version_summary(v).model_dump(), document=v.document)


@router.post(
    "/{kb_id:kb_id}/versions/{n}/restore",
    dependencies=WRITE,
    summary="Restore version n as a new version (needs If-Match)",
    responses={
        **INSTRUCTOR_RESPONSES,
        200: {"headers": ETAG_HEADER},
        409: {"model": Problem, "description": "Version n is a deletion"},
        **NOT_FOUND,
        **PRECONDITION_RESPONSES,
    },
)
def restore_version(
    kb_id: KbId, n: VersionNumber, store: Store, if_match: Precondition, response: Response
) -> KnowledgeBaseRead:
    """Nothing is rewritten: version n's document becomes the newest version, with a new
    ETag, and the history records where it came from (`restored_from`). A deleted knowledge
    base keeps its history and comes back so: then send no If-Match, or the ETag of the
    deletion (from its history); `*` is 412, as nothing is current."""
    return _with_etag(response, store.restore(kb_id, n, if_match))


@router.get(
    "/{kb_id:kb_id}/export",
    summary="Export as a JSON file (the CLI's --kb format)",
    response_class=Response,
    responses={
        200: {
            "model": KnowledgeBaseDocument,
            "description": "The document alone, as `expertpid run --kb` reads it",
            "headers": ETAG_HEADER,
        },
        **NOT_FOUND,
    },
)
def export_kb(kb_id: KbId, store: Store) -> Response:
    kb = store.get(kb_id)
    return Response(
        content=dump_document(kb.document),
        media_type="application/json",
        headers={
            "ETag": quote_etag(kb.etag),
            "Content-Disposition": f'attachment; filename="{kb.id}.json"',
        },
    )


@router.get(
    "/{kb_id:kb_id}/infer", summary="The rule and gains in force at (e_l, e_a)", responses=NOT_FOUND
)
def infer_gains(
    kb_id: KbId,
    store: Store,
    e_l: Annotated[float, Query(ge=0.0, allow_inf_nan=False, description="distance error, m")],
    e_a_deg: Annotated[
        float,
        Query(allow_inf_nan=False, description="heading error, degrees; any finite value"),
    ],
    distance_band_m: Annotated[
        float,
        Query(
            ge=P.DISTANCE_BAND.low,
            le=P.DISTANCE_BAND.high,
            allow_inf_nan=False,
            description=f"smoothing band width on e_l, m: 0 (none) or at least "
            f"{MIN_DISTANCE_BAND_M:g}, at most {P.DISTANCE_BAND.high:g}",
        ),
    ] = 0.0,
    angle_band_deg: Annotated[
        float,
        Query(
            ge=P.ANGLE_BAND.low,
            le=P.ANGLE_BAND.high,
            allow_inf_nan=False,
            description=f"smoothing band width on |e_a|, deg: 0 (none) or at least "
            f"{math.degrees(MIN_ANGLE_BAND_RAD):.3g} ({MIN_ANGLE_BAND_RAD:g} rad), at most "
            f"{P.ANGLE_BAND.high:g}",
        ),
    ] = 0.0,
) -> InferenceResult:
    """e_a is wrapped to (-180, 180] as in the controller; the table reads |e_a|. With a
    band width > 0 the gains are the smoothed blend of SPEC §5 (error domain), and
    `smoothing` gives the matched rule's share and the weight cubics in force."""
    kb = store.get(kb_id)
    table = kb.document.to_table()
    e_a_rad = math.radians(e_a_deg)
    try:
        result = infer(table, e_l, e_a_rad, distance_band_m, math.radians(angle_band_deg))
    except ParameterError as exc:  # a band width that does not fit this table
        raise ApiError(422, [f"{exc.field} (query parameter): {exc.message}"]) from None
    numbers = [*result.gains.values(), result.share, *result.distance_cubic, *result.angle_cubic]
    if not all(math.isfinite(v) for v in numbers):
        raise ApiError(
            422,
            ["distance_band_m, angle_band_deg (query parameters): the blend is not finite "
             "for these band widths"],
        )  # fmt: skip
    gains = result.channel_gains()
    smoothing = None
    if distance_band_m > 0.0 or angle_band_deg > 0.0:
        dc, ac = result.distance_cubic, result.angle_cubic
        smoothing = Smoothing(
            distance_band_m=distance_band_m,
            angle_band_deg=angle_band_deg,
            share=result.share,
            distance_cubic=Cubic(a=dc[0], b=dc[1], c=dc[2], d=dc[3]) if any(dc) else None,
            angle_cubic=Cubic(a=ac[0], b=ac[1], c=ac[2], d=ac[3]) if any(ac) else None,
        )
    return InferenceResult(
        kb_id=kb.id,
        version=kb.version,
        e_l=e_l,
        e_a_deg=e_a_deg,
        e_a_wrapped_deg=math.degrees(wrap_angle(e_a_rad)),
        rule=MatchedRule(index=result.rule, row=result.row, col=result.col, name=result.rule_name),
        angular=ChannelGains(**gains["angular"]),
        linear=ChannelGains(**gains["linear"]),
        smoothing=smoothing,
    )
