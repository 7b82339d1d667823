"""What the routers share (the FastAPI template's deps): the store, the If-Match precondition,
the shape of ids and version numbers, and the one way a JSON body is parsed and validated
(once, off the event loop) and a knowledge base is compiled for a run. Routers import these,
never each other's private names."""

from __future__ import annotations

import json
from collections.abc import Callable
from typing import Annotated, Any, TypeVar

from anyio import to_thread
from fastapi import Depends, Header, Request
from pydantic import BaseModel, Field, ValidationError

from app.errors import ApiError
from app.schemas import READ_ONLY_FIELDS, ReadOnlySent
from kb.compiled import KnowledgeBase, compile_document
from kb.document import (
    KnowledgeBaseDocument,
    KnowledgeBaseError,
    default_document,
    impossible_shape,
)
from kb.problems import problems
from kb.store import (
    DEFAULT_KB_ID,
    MAX_VERSION,
    AnyEtag,
    IfMatch,
    KnowledgeBaseStore,
    NotFound,
)

T = TypeVar("T")
M = TypeVar("M", bound=BaseModel)

ID_PATTERN = r"^[A-Za-z0-9_-]{1,64}$"
"""Every id in a path or a body: a knowledge base's, a session's, a tuning job's."""
Id = Annotated[str, Field(pattern=ID_PATTERN)]
VersionNumber = Annotated[
    int, Field(strict=True, ge=1, le=MAX_VERSION, description="a version number, from 1")
]
"""A knowledge base's version in a body: bounded like the store's column (kb.store)."""
MAX_NESTING = 32  # a knowledge base nests 5 deep; deeper is not one


def get_store(request: Request) -> KnowledgeBaseStore:
    store: KnowledgeBaseStore = request.app.state.store
    return store


Store = Annotated[KnowledgeBaseStore, Depends(get_store)]


def parse_if_match(value: str | None) -> IfMatch:
    """`*` -> any; a list of quoted ETags -> those (weak ones never match a write); an
    unquoted token is taken as an ETag too, for hand-typed requests. Absent or blank: None."""
    if value is None or not value.strip():
        return None
    parts = [p.strip() for p in value.split(",") if p.strip()]
    if parts == ["*"]:
        return AnyEtag
    if "*" in parts:
        raise ApiError(400, ["If-Match (header): * cannot be combined with ETags"])
    tags = set()
    for tag in parts:
        if tag.startswith("W/"):
            continue
        if len(tag) >= 2 and tag[0] == tag[-1] == '"':
            tag = tag[1:-1]
        if tag:
            tags.add(tag)
    return frozenset(tags)


def _if_match(
    request: Request,
    _documented: Annotated[
        str | None,
        Header(
            alias="If-Match",
            description="The ETag of the version this write is based on (from GET), or *. "
            "Required: 428 without it, 412 when it is not the current one.",
            examples=['"3-5f0c2a9d41e87b06"'],
        ),
    ] = None,
) -> IfMatch:
    # Several If-Match fields are one list (RFC 9110, 5.3): their order must not matter.
    fields = request.headers.getlist("if-match")
    return parse_if_match(", ".join(fields) if fields else None)


Precondition = Annotated[IfMatch, Depends(_if_match)]


def quote_etag(etag: str) -> str:
    return f'"{etag}"'


# --- bodies ---------------------------------------------------------------------------------

UTF8_BOM = b"\xef\xbb\xbf"


def parse_json_body(
    raw: bytes, *, empty: tuple[int, str] | None = None, merge: bool = False
) -> Any:
    """A JSON body, by one rule for every endpoint that takes one: UTF-8 (RFC 8259), a
    leading byte order mark ignored; UTF-16 or UTF-32 is refused. merge: the body may be any
    JSON (a merge patch, run options) but not nested more than MAX_NESTING objects deep;
    otherwise it must have a knowledge base's size (kb.document.impossible_shape).

    NaN and infinities parse here and are rejected by the validation, which names the field
    they are in."""
    raw = raw.removeprefix(UTF8_BOM)
    if raw.startswith((b"\xff\xfe", b"\xfe\xff")) or b"\x00" in raw[:4]:
        raise ApiError(400, ["(body): not UTF-8 text (UTF-16 or UTF-32; JSON is UTF-8)"])
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError:
        raise ApiError(400, ["(body): not UTF-8 text"]) from None
    if not text.strip():
        status, problem = empty or (400, "(body): empty; a JSON document is required")
        raise ApiError(status, [problem])
    if not merge and (too_big := impossible_shape(raw)):
        raise ApiError(422, [too_big])
    try:
        data = json.loads(text)
    except json.JSONDecodeError as exc:
        raise ApiError(
            400,
            [f"(body): not valid JSON at line {exc.lineno}, column {exc.colno} ({exc.msg})"],
        ) from None
    except RecursionError:
        raise ApiError(400, ["(body): nested too deeply to be a knowledge base"]) from None
    except ValueError as exc:  # e.g. an integer with too many digits
        raise ApiError(400, [f"(body): {exc}"]) from None
    if merge and object_depth(data) > MAX_NESTING:  # merge_patch recurses into objects
        raise ApiError(400, ["(body): nested too deeply to be a knowledge base"])
    return data


def object_depth(data: Any) -> int:
    """How deep objects nest in objects (what merge_patch recurses into); lists are not
    walked, so that a large table costs nothing here."""
    deepest, stack = 0, [(data, 1)]
    while stack:
        node, d = stack.pop()
        if isinstance(node, dict):
            deepest = max(deepest, d)
            stack.extend((v, d + 1) for v in node.values() if isinstance(v, dict))
    return deepest


def json_object(raw: bytes, optional: bool = False) -> dict[str, Any]:
    """A body that is a JSON object of run options or settings (parse_json_body with
    merge); empty: {} when optional."""
    if optional and not raw.strip():
        return {}
    data = parse_json_body(raw, empty=(422, "(body): a JSON object is required"), merge=True)
    if not isinstance(data, dict):
        raise ApiError(422, ["(body): must be a JSON object"])
    return data


def validated(model: type[M], data: Any, prefix: str = "") -> M:
    """data validated as model, or ApiError 422 with one 'field: reason' line per problem."""
    try:
        return model.model_validate(data)
    except ValidationError as exc:
        raise ApiError(422, problems(exc, prefix=prefix)) from None


async def off_the_loop(request: Request, work: Callable[[], T]) -> T:
    """Run CPU-bound work (parsing and validating a body) in a worker thread, a few at a time
    (app.state.validation_limiter), so that the event loop keeps answering meanwhile."""
    limiter = getattr(request.app.state, "validation_limiter", None)
    return await to_thread.run_sync(work, limiter=limiter)


def is_json(request: Request) -> bool:
    media = request.headers.get("content-type", "").split(";")[0].strip().lower()
    return media == "application/json" or (media.startswith("application/") and
                                            media.endswith("+json"))  # fmt: skip


# --- knowledge-base documents ---------------------------------------------------------------


def strict_document(data: Any, source: str) -> KnowledgeBaseDocument:
    """Validate (and so compile) without type coercion: "0.3" is not a gain, 1 is not "1"
    (the OpenAPI schema says number, and a client sending a string has a bug worth hearing
    about). KnowledgeBaseError naming each problem's field."""
    if not isinstance(data, dict):
        raise ApiError(422, ["(body): must be a JSON object"])
    try:
        return KnowledgeBaseDocument.model_validate(data, strict=True)
    except ValidationError as exc:
        raise KnowledgeBaseError(source, problems(exc)) from None


def draft_problems(data: Any, field: str) -> tuple[KnowledgeBaseDocument | None, list[str]]:
    """A draft document inside a body (its member `field`), validated strictly: the document,
    or the problems, each named under the field ("kb.rules[0][1].angular.kp: ...")."""
    try:
        return strict_document(data, field), []
    except KnowledgeBaseError as exc:
        return None, [f"{field}.{p}" if not p.startswith("(") else f"{field}: {p}"
                      for p in exc.problems]  # fmt: skip
    except ApiError as exc:
        return None, [f"{field}: {p.partition(': ')[2]}" for p in exc.problems]


def check_read_only(data: dict[str, Any], kb_id: str | None) -> None:
    sent = data.get("id")
    if kb_id is not None and sent is not None and sent != kb_id:
        raise ApiError(
            422, [f"id: is read-only and must match the path ({kb_id!r}), or be left out"]
        )


def document_from_data(data: Any, kb_id: str | None, source: str) -> KnowledgeBaseDocument:
    """A parsed POST or PUT body as a document: the read-only fields GET adds are checked
    (`id` must match the path) and dropped, the rest is the document, validated strictly
    (and so compiled), once."""
    if not isinstance(data, dict):
        raise ApiError(422, ["(body): must be a JSON object"])
    sent = {k: data[k] for k in READ_ONLY_FIELDS if k in data}
    try:
        ReadOnlySent.model_validate(sent)
    except ValidationError as exc:
        raise KnowledgeBaseError(source, problems(exc)) from None
    check_read_only(data, kb_id)
    return strict_document({k: v for k, v in data.items() if k not in READ_ONLY_FIELDS}, source)


def document_from_body(raw: bytes, kb_id: str | None, source: str) -> KnowledgeBaseDocument:
    """Parse and validate a POST or PUT body, once (document_from_data)."""
    data = parse_json_body(raw, empty=(422, "(body): a JSON document is required"))
    return document_from_data(data, kb_id, source)


async def document_body(
    request: Request, kb_id: str | None = None, source: str = "body"
) -> KnowledgeBaseDocument:
    if not is_json(request):
        raise ApiError(422, ["(body): must be a JSON object (Content-Type: application/json)"])
    raw = await request.body()
    return await off_the_loop(request, lambda: document_from_body(raw, kb_id, source))


def stored_kb(
    store: KnowledgeBaseStore, kb_id: str | None, version: int | None, field: str = "kb_id"
) -> KnowledgeBase:
    """A stored knowledge base compiled for a run (newest version unless one is named);
    without an id the default one, or the bundled Table 1 if the default was deleted."""
    if kb_id is None:
        try:
            kb = store.get(DEFAULT_KB_ID)
        except NotFound:
            return compile_document(default_document())
        return compile_document(kb.document, kb.id, kb.version)
    try:
        if version is None:
            kb = store.get(kb_id)
            return compile_document(kb.document, kb.id, kb.version)
        v = store.version(kb_id, version)
    except NotFound:
        what = f"{kb_id!r}" if version is None else f"{kb_id!r} version {version}"
        raise ApiError(422, [f"{field}: no knowledge base {what}"]) from None
    if v.document is None:
        raise ApiError(422, [f"{field}: version {version} of {kb_id!r} is a deletion"])
    return compile_document(v.document, kb_id, version)


def draft_kb(data: Any) -> KnowledgeBase:
    """A draft document (a parsed body), validated as POST /api/kbs does it, compiled."""
    return compile_document(document_from_data(data, None, "body"))


def body_schema(model: type[BaseModel]) -> dict[str, Any]:
    """The JSON schema of a body that a route parses itself (in a worker thread), for its
    `openapi_extra`: pydantic's schema with its `$defs` written in place, since a `#/$defs/...`
    reference would point at the root of the OpenAPI document, where there is none."""
    schema = model.model_json_schema()
    defs = schema.pop("$defs", {})

    def inline(node: Any) -> Any:
        if isinstance(node, dict):
            ref = node.get("$ref")
            if isinstance(ref, str) and ref.startswith("#/$defs/"):
                return inline(defs[ref.removeprefix("#/$defs/")])
            return {k: inline(v) for k, v in node.items()}
        if isinstance(node, list):
            return [inline(v) for v in node]
        return node

    return dict(inline(schema))
