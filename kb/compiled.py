"""A knowledge base as a run uses it: its compiled rule table and where it came from (a stored
version, or a draft known by the hash of its content). The live sessions, the exercises'
checks and the REST routers all make one with `compile_document`."""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass
from typing import Any

from kb.document import KnowledgeBaseDocument
from sim.expert import RuleTable

__all__ = ["KnowledgeBase", "compile_document", "content_hash"]


@dataclass(frozen=True)
class KnowledgeBase:
    """A compiled knowledge base and its provenance. distance_thresholds_m and
    angle_thresholds_deg are the document's own numbers (the 3D view draws them)."""

    table: RuleTable
    name: str
    kb_id: str | None = None
    version: int | None = None
    sha256: str | None = None
    distance_thresholds_m: tuple[float, ...] = ()
    angle_thresholds_deg: tuple[float, ...] = ()

    def provenance(self) -> dict[str, Any]:
        return {"kb_id": self.kb_id, "version": self.version, "sha256": self.sha256,
                "name": self.name}  # fmt: skip


def content_hash(document: dict[str, Any]) -> str:
    """sha256 of a document's canonical JSON (sorted keys, no spaces)."""
    text = json.dumps(document, sort_keys=True, separators=(",", ":"), allow_nan=False)
    return hashlib.sha256(text.encode()).hexdigest()


def compile_document(
    doc: KnowledgeBaseDocument, kb_id: str | None = None, version: int | None = None
) -> KnowledgeBase:
    """The document's table (compiled when the document was validated) with its provenance:
    a stored version (kb_id, version), or else a draft known by its content's sha256."""
    sha256 = content_hash(doc.model_dump(mode="json")) if kb_id is None else None
    return KnowledgeBase(
        doc.to_table(), doc.name, kb_id=kb_id, version=version, sha256=sha256,
        distance_thresholds_m=tuple(doc.distance_thresholds_m),
        angle_thresholds_deg=tuple(doc.angle_thresholds_deg),
    )  # fmt: skip
