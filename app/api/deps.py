"""Dependencies shared by the routers: the store, the If-Match precondition."""

from __future__ import annotations

from typing import Annotated

from fastapi import Depends, Header, Request

from app.errors import ApiError
from kb.store import AnyEtag, IfMatch, KnowledgeBaseStore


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
