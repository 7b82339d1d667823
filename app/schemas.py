"""What the REST API sends and accepts, beyond the knowledge-base document itself."""

from __future__ import annotations

from datetime import datetime
from typing import Any

from pydantic import BaseModel, ConfigDict, Field

from kb.document import KnowledgeBaseDocument, default_document

FINITE = ConfigDict(allow_inf_nan=False)
"""For answers whose schema says number: a NaN or an infinity is refused, never sent as null."""

READ_ONLY_FIELDS = ("id", "version", "is_default", "created_at", "updated_at")
"""Fields GET adds to the document; PUT accepts them back (the id must match the path)."""


def table1_example() -> dict[str, Any]:
    return default_document().model_dump(mode="json")


class ReadOnlySent(BaseModel):
    """The read-only fields that GET adds and a write may send back: typed as GET gives
    them; `id` must then match the path, the others are ignored."""

    model_config = ConfigDict(strict=True)

    id: str | None = Field(None, description="read-only; must match the path if sent")
    version: int | None = Field(None, description="read-only; ignored")
    is_default: bool | None = Field(None, description="read-only; ignored")
    created_at: str | None = Field(None, description="read-only; ignored")
    updated_at: str | None = Field(None, description="read-only; ignored")


class KnowledgeBaseWrite(KnowledgeBaseDocument, ReadOnlySent):
    """The body of POST and PUT: a knowledge-base document. The read-only fields that GET
    adds may be sent back unchanged: `id` must then match the path, the others are ignored
    (the precondition of a write is its If-Match header, not `version`). The routes validate
    a body once, as a ReadOnlySent and a KnowledgeBaseDocument; this model is its schema."""

    model_config = ConfigDict(json_schema_extra={"examples": [table1_example()]})


class KnowledgeBaseRead(KnowledgeBaseDocument):
    """A stored knowledge base: its document plus read-only fields. PUT accepts it as is."""

    id: str
    version: int = Field(description="the current version number (1, 2, ...)")
    is_default: bool = Field(description="whether this is the default knowledge base (Table 1)")
    created_at: datetime
    updated_at: datetime


class KnowledgeBaseSummary(BaseModel):
    id: str
    name: str
    version: int
    etag: str = Field(description="the current ETag, as the ETag header carries it (quoted)")
    is_default: bool
    created_at: datetime
    updated_at: datetime


class KnowledgeBaseList(BaseModel):
    items: list[KnowledgeBaseSummary]


class VersionSummary(BaseModel):
    version: int
    etag: str = Field(description="the ETag this version had while it was current (quoted)")
    action: str = Field(
        description="what made it: create, import, replace, patch, restore, delete, recreate"
    )
    restored_from: int | None = Field(description="for a restore: the version it copies")
    name: str | None = Field(description="the knowledge base's name in it (null: a deletion)")
    created_at: datetime


class VersionList(BaseModel):
    items: list[VersionSummary]


class VersionRead(VersionSummary):
    document: KnowledgeBaseDocument | None = Field(
        description="the knowledge base as it was (null: the version is a deletion)"
    )


class Health(BaseModel):
    status: str = Field(examples=["ok"])
    database: str = Field(description="sqlite or postgresql")
    schema_revision: str | None = Field(description="the Alembic revision of the schema")


class ChannelGains(BaseModel):
    model_config = FINITE

    kp: float
    ki: float
    kd: float


class MatchedRule(BaseModel):
    index: int = Field(description="row * n_cols + col")
    row: int = Field(description="distance interval, ascending e_l")
    col: int = Field(description="heading interval, ascending |e_a|")
    name: str


class Cubic(BaseModel):
    """w(x) = a x^3 + b x^2 + c x + d: the weight of the upper side across the band."""

    model_config = FINITE

    a: float
    b: float
    c: float
    d: float


class Smoothing(BaseModel):
    model_config = FINITE

    distance_band_m: float
    angle_band_deg: float
    share: float = Field(
        description="weight of the matched rule in the blend (1: outside every band)"
    )
    distance_cubic: Cubic | None = Field(
        description="weight cubic over e_l in metres, when e_l lies in a band"
    )
    angle_cubic: Cubic | None = Field(
        description="weight cubic over |e_a| in radians, when |e_a| lies in a band"
    )


class InferenceResult(BaseModel):
    model_config = FINITE

    kb_id: str
    version: int
    e_l: float = Field(description="distance error, metres")
    e_a_deg: float = Field(description="heading error as given, degrees")
    e_a_wrapped_deg: float = Field(description="e_a wrapped to (-180, 180], degrees")
    rule: MatchedRule
    angular: ChannelGains
    linear: ChannelGains
    smoothing: Smoothing | None = Field(
        description="the smoothing in force (null: no band widths given, hard switching)"
    )
