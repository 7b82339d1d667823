"""Dependencies shared by the routers: the store, the If-Match precondition, and how a body
is read: parsed by one rule (`parse_json_body`), validated strictly (`strict_document`),
in worker threads a few at a time (`off_the_loop`), never on the event loop."""

from __future__ import annotations

import json
from collections.abc import Callable
from typing import Annotated, Any, TypeVar

from anyio import to_thread
from fastapi import Depends, Header, Request
from pydantic import ValidationError

from app.errors import ApiError
from app.schemas import READ_ONLY_FIELDS, ReadOnlySent
from kb.document import (
    KnowledgeBaseDocument,
    KnowledgeBaseError,
    describe_validation_error,
    error_location,
    impossible_shape,
)
from kb.store import AnyEtag, IfMatch, KnowledgeBaseStore

MAX_NESTING = 32  # a knowledge base nests 5 deep; deeper is not one
T = TypeVar("T")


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


# --- bodies -------------------------------------------------------------------------------


UTF8_BOM = b"\xef\xbb\xbf"


def parse_json_body(
    raw: bytes, *, empty: tuple[int, str] | None = None, merge: bool = False
) -> Any:
    """A JSON body, by one rule for every endpoint that takes one: UTF-8 (RFC 8259), a
    leading byte order mark ignored; UTF-16 or UTF-32 is refused.

    NaN and infinities parse here and are rejected by the document's validation, which names
    the field they are in."""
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
    if merge and _object_depth(data) > MAX_NESTING:  # merge_patch recurses into objects
        raise ApiError(400, ["(body): nested too deeply to be a knowledge base"])
    return data


def _object_depth(data: Any) -> int:
    """How deep objects nest in objects (what merge_patch recurses into); lists are not
    walked, so that a large table costs nothing here."""
    deepest, stack = 0, [(data, 1)]
    while stack:
        node, d = stack.pop()
        if isinstance(node, dict):
            deepest = max(deepest, d)
            stack.extend((v, d + 1) for v in node.values() if isinstance(v, dict))
    return deepest


def strict_document(data: Any, source: str) -> KnowledgeBaseDocument:
    """Validate without type coercion: "0.3" is not a gain, 1 is not "1" (the OpenAPI schema
    says number, and a client sending a string has a bug worth hearing about)."""
    if not isinstance(data, dict):
        raise ApiError(422, ["(body): must be a JSON object"])
    try:
        return KnowledgeBaseDocument.model_validate(data, strict=True)
    except ValidationError as exc:
        raise KnowledgeBaseError(source, describe_validation_error(exc)) from None


def check_read_only(data: dict[str, Any], kb_id: str | None) -> None:
    sent = data.get("id")
    if kb_id is not None and sent is not None and sent != kb_id:
        raise ApiError(
            422, [f"id: is read-only and must match the path ({kb_id!r}), or be left out"]
        )


def document_from_body(raw: bytes, kb_id: str | None, source: str) -> KnowledgeBaseDocument:
    """Parse and validate a POST or PUT body, once: the read-only fields GET adds are checked
    (`id` must match the path) and dropped, the rest is the document, validated strictly."""
    data = parse_json_body(raw, empty=(422, "(body): a JSON document is required"))
    if not isinstance(data, dict):
        raise ApiError(422, ["(body): must be a JSON object"])
    sent = {k: data[k] for k in READ_ONLY_FIELDS if k in data}
    try:
        ReadOnlySent.model_validate(sent)
    except ValidationError as exc:
        raise KnowledgeBaseError(source, describe_validation_error(exc)) from None
    check_read_only(data, kb_id)
    return strict_document({k: v for k, v in data.items() if k not in READ_ONLY_FIELDS}, source)


async def off_the_loop(request: Request, work: Callable[[], T]) -> T:
    """Run CPU-bound work (parsing and validating a body) in a worker thread, a few at a time
    (app.state.validation_limiter), so that the event loop keeps answering meanwhile."""
    limiter = getattr(request.app.state, "validation_limiter", None)
    return await to_thread.run_sync(work, limiter=limiter)


def validation_problems(exc: ValidationError) -> list[str]:
    """'field: reason' lines; a check across fields names its field in its message."""
    lines = []
    for err in exc.errors(include_url=False, include_input=False):
        msg = str(err["msg"]).removeprefix("Value error, ")
        loc = tuple(err["loc"])
        lines.append(f"{error_location(loc)}: {msg}" if loc else msg)
    return lines


def json_object(raw: bytes, optional: bool = False) -> dict[str, Any]:
    """A body that must be a JSON object, parsed as every body is (call it off the loop);
    empty: {} when optional."""
    if optional and not raw.strip():
        return {}
    data = parse_json_body(raw, empty=(422, "(body): a JSON object is required"), merge=True)
    if not isinstance(data, dict):
        raise ApiError(422, ["(body): must be a JSON object"])
    return data
