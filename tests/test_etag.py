"""An ETag is the version number and a random part. The random part is what refuses a write
based on another library's ETag: two databases (a reset one, another replica's) both hold
version 1 of `default`, and an If-Match read from one must not match the other."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

import kb
from kb.store import KnowledgeBaseStore, PreconditionFailed


def _store(path: Path) -> KnowledgeBaseStore:
    store = KnowledgeBaseStore(f"sqlite:///{path}")
    store.migrate()
    return store


def test_an_etag_from_another_library_with_the_same_version_does_not_match(
    tmp_path: Path,
) -> None:
    a, b = _store(tmp_path / "a.db"), _store(tmp_path / "b.db")
    try:
        etag_a, etag_b = a.get("default").etag, b.get("default").etag
        assert a.get("default").version == b.get("default").version == 1
        assert re.fullmatch(r"1-[0-9a-f]{16}", etag_a) and re.fullmatch(r"1-[0-9a-f]{16}", etag_b)
        assert etag_a != etag_b
        doc = kb.default_document().model_copy(update={"name": "edited"})
        with pytest.raises(PreconditionFailed):
            b.replace("default", kb.validate_document(doc.model_dump()), frozenset({etag_a}))
        assert b.get("default").etag == etag_b and b.get("default").version == 1
        written = b.replace("default", kb.validate_document(doc.model_dump()), frozenset({etag_b}))
        assert written.version == 2 and written.etag.startswith("2-")
        assert written.etag.split("-")[1] not in (etag_a.split("-")[1], etag_b.split("-")[1])
    finally:
        a.close()
        b.close()
