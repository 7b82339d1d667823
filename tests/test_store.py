"""The knowledge-base store, on SQLite and (when EXPERTPID_TEST_POSTGRES_URL is set) on a real
PostgreSQL server: versions, restore, preconditions, ETags that never repeat, no lost update."""

from __future__ import annotations

import sqlite3
import threading
from collections.abc import Iterator
from pathlib import Path

import pytest
from library_support import db_url  # noqa: F401  (fixture)
from sqlalchemy import text

import kb
from kb.store import (
    DEFAULT_KB_ID,
    AnyEtag,
    KnowledgeBaseStore,
    NotFound,
    PreconditionFailed,
    PreconditionRequired,
    StoreError,
    VersionConflict,
    normalize_db_url,
)


@pytest.fixture
def store(db_url: str) -> Iterator[KnowledgeBaseStore]:  # noqa: F811
    s = KnowledgeBaseStore(db_url)
    s.migrate()
    yield s
    s.close()


def edited(doc: kb.KnowledgeBaseDocument, **changes: object) -> kb.KnowledgeBaseDocument:
    return kb.validate_document({**doc.model_dump(mode="json"), **changes})


def test_a_new_database_holds_the_default_knowledge_base(store: KnowledgeBaseStore) -> None:
    [summary] = store.summaries()
    assert summary.id == DEFAULT_KB_ID and summary.version == 1
    assert store.get(DEFAULT_KB_ID).document == kb.default_document()
    assert store.schema_revision() == "0001"


def test_migrating_again_keeps_the_library(store: KnowledgeBaseStore, db_url: str) -> None:  # noqa: F811
    created = store.create(edited(kb.default_document(), name="mine"))
    store.close()
    again = KnowledgeBaseStore(db_url)
    again.migrate()
    assert [s.id for s in again.summaries()] == [DEFAULT_KB_ID, created.id]
    assert again.get(created.id) == created
    again.close()


def test_a_deleted_default_stays_deleted_across_restarts(
    store: KnowledgeBaseStore,
    db_url: str,  # noqa: F811
) -> None:
    store.delete(DEFAULT_KB_ID, AnyEtag)
    store.close()
    again = KnowledgeBaseStore(db_url)
    again.migrate()
    assert again.summaries() == []
    again.close()


def test_every_write_is_a_new_version_with_a_new_etag(store: KnowledgeBaseStore) -> None:
    v1 = store.get(DEFAULT_KB_ID)
    v2 = store.replace(DEFAULT_KB_ID, edited(v1.document, description="two"), [v1.etag])
    v3 = store.update(DEFAULT_KB_ID, lambda d: edited(d, notes="three"), [v2.etag], action="patch")
    assert (v2.version, v3.version) == (2, 3)
    assert len({v1.etag, v2.etag, v3.etag}) == 3
    history = store.versions(DEFAULT_KB_ID)
    assert [(h.version, h.action, h.etag) for h in history] == [
        (1, "create", v1.etag),
        (2, "replace", v2.etag),
        (3, "patch", v3.etag),
    ]
    assert store.version(DEFAULT_KB_ID, 2).document == v2.document
    assert store.version(DEFAULT_KB_ID, 1).document == kb.default_document()
    with pytest.raises(NotFound):
        store.version(DEFAULT_KB_ID, 4)


def test_restore_copies_an_old_version_forward(store: KnowledgeBaseStore) -> None:
    v1 = store.get(DEFAULT_KB_ID)
    v2 = store.replace(DEFAULT_KB_ID, edited(v1.document, name="changed"), [v1.etag])
    v3 = store.restore(DEFAULT_KB_ID, 1, [v2.etag])
    assert v3.version == 3 and v3.document == v1.document and v3.etag != v1.etag
    assert store.versions(DEFAULT_KB_ID)[-1].restored_from == 1
    with pytest.raises(PreconditionFailed):
        store.restore(DEFAULT_KB_ID, 1, [v2.etag])


def test_writes_need_the_current_etag(store: KnowledgeBaseStore) -> None:
    v1 = store.get(DEFAULT_KB_ID)
    doc = edited(v1.document, description="x")
    with pytest.raises(PreconditionRequired):
        store.replace(DEFAULT_KB_ID, doc, None)
    with pytest.raises(PreconditionFailed):
        store.replace(DEFAULT_KB_ID, doc, ["1-0000000000000000"])
    with pytest.raises(PreconditionFailed):
        store.replace(DEFAULT_KB_ID, doc, [])
    v2 = store.replace(DEFAULT_KB_ID, doc, ["stale", v1.etag])
    with pytest.raises(PreconditionFailed) as stale:
        store.replace(DEFAULT_KB_ID, doc, [v1.etag])
    assert stale.value.current_etag == v2.etag
    with pytest.raises(PreconditionRequired):
        store.delete(DEFAULT_KB_ID, None)
    assert store.replace(DEFAULT_KB_ID, doc, AnyEtag).version == 3


def test_a_failed_change_writes_nothing(store: KnowledgeBaseStore) -> None:
    before = store.get(DEFAULT_KB_ID)

    def broken(_doc: kb.KnowledgeBaseDocument) -> kb.KnowledgeBaseDocument:
        raise kb.KnowledgeBaseError("patch", ["name: must not be blank"])

    with pytest.raises(kb.KnowledgeBaseError):
        store.update(DEFAULT_KB_ID, broken, [before.etag], action="patch")
    assert store.get(DEFAULT_KB_ID) == before
    assert store.count_versions() == 1


def test_text_a_database_cannot_store_is_rejected(store: KnowledgeBaseStore) -> None:
    with pytest.raises(kb.KnowledgeBaseError, match=r"description: must not contain the NUL"):
        store.create(edited(kb.default_document(), description="a\x00b"))
    with pytest.raises(kb.KnowledgeBaseError, match=r"name: "):  # not Unicode text
        store.create(edited(kb.default_document(), name="\ud800"))
    assert store.count_versions() == 1


def test_delete_then_recreate_never_repeats_an_etag(store: KnowledgeBaseStore) -> None:
    seen = [store.get(DEFAULT_KB_ID).etag]
    for _ in range(3):
        store.delete(DEFAULT_KB_ID, [seen[-1]])
        with pytest.raises(NotFound):
            store.get(DEFAULT_KB_ID)
        with pytest.raises(PreconditionFailed):
            store.recreate_default([seen[-1]])
        kb_, created = store.recreate_default(None)
        assert created and kb_.document == kb.default_document()
        seen.append(kb_.etag)
    history = store.versions(DEFAULT_KB_ID)
    etags = [h.etag for h in history]
    assert len(set(etags)) == len(etags) == 7
    assert [h.action for h in history] == ["create"] + ["delete", "recreate"] * 3
    with pytest.raises(PreconditionFailed):
        store.replace(DEFAULT_KB_ID, kb.default_document(), [seen[0]])
    with pytest.raises(VersionConflict):
        store.restore(DEFAULT_KB_ID, 2, AnyEtag)  # version 2 is the first deletion


def test_recreating_a_present_default_resets_it_and_needs_its_etag(
    store: KnowledgeBaseStore,
) -> None:
    v1 = store.get(DEFAULT_KB_ID)
    v2 = store.replace(DEFAULT_KB_ID, edited(v1.document, name="tuned"), [v1.etag])
    with pytest.raises(PreconditionRequired):
        store.recreate_default(None)
    with pytest.raises(PreconditionFailed):
        store.recreate_default([v1.etag])
    v3, created = store.recreate_default([v2.etag])
    assert not created and v3.version == 3 and v3.document == kb.default_document()


def test_unknown_ids_are_not_found(store: KnowledgeBaseStore) -> None:
    for call in (
        lambda: store.get("nope"),
        lambda: store.versions("nope"),
        lambda: store.replace("nope", kb.default_document(), AnyEtag),
        lambda: store.delete("nope", AnyEtag),
        lambda: store.restore("nope", 1, AnyEtag),
    ):
        with pytest.raises(NotFound):
            call()


def test_concurrent_editors_never_lose_an_update(store: KnowledgeBaseStore) -> None:
    """Each of 6 threads adds 1 to a counter 10 times by read, write-with-If-Match, retry on
    412. With the check and the write in one transaction, the counter ends at exactly 60."""
    writers, rounds = 6, 10
    counter = store.create(edited(kb.default_document(), notes="0"))
    conflicts = 0
    lock = threading.Lock()
    start = threading.Barrier(writers)

    def writer() -> None:
        nonlocal conflicts
        start.wait()
        for _ in range(rounds):
            while True:
                current = store.get(counter.id)
                doc = edited(current.document, notes=str(int(current.document.notes) + 1))
                try:
                    store.replace(counter.id, doc, [current.etag])
                    break
                except PreconditionFailed:
                    with lock:
                        conflicts += 1

    threads = [threading.Thread(target=writer) for _ in range(writers)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    final = store.get(counter.id)
    assert final.document.notes == str(writers * rounds)
    assert final.version == 1 + writers * rounds
    notes = [store.version(counter.id, h.version).document for h in store.versions(counter.id)]
    assert [d.notes for d in notes if d is not None] == [str(i) for i in range(61)]


def test_database_urls() -> None:
    assert normalize_db_url("postgresql://u@h/db").drivername == "postgresql+psycopg"
    assert normalize_db_url("postgres://u@h/db").drivername == "postgresql+psycopg"
    assert normalize_db_url("sqlite:///rel.db").database == "rel.db"
    with pytest.raises(StoreError, match="unsupported database"):
        normalize_db_url("mysql://u@h/db")
    with pytest.raises(StoreError, match="not a database URL"):
        normalize_db_url("no url")


def test_sqlite_commits_are_durable_and_the_data_dir_is_created(tmp_path: Path) -> None:
    path = tmp_path / "new" / "dir" / "kb.db"
    s = KnowledgeBaseStore(f"sqlite:///{path}")
    s.migrate()
    with s._engine.connect() as conn:  # the pragmas every pooled connection carries
        assert conn.execute(text("PRAGMA journal_mode")).scalar() == "wal"
        assert conn.execute(text("PRAGMA synchronous")).scalar() == 2  # FULL
        assert conn.execute(text("PRAGMA busy_timeout")).scalar() == 10000
    s.close()
    with sqlite3.connect(path) as raw:
        assert raw.execute("PRAGMA integrity_check").fetchone() == ("ok",)
