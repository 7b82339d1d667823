"""The knowledge-base library: every knowledge base with its full version history, in a database.

SQLAlchemy 2 over SQLite (the embedded default) or PostgreSQL. The schema is created and
migrated with Alembic (`kb/migrations`) when a store opens. Every accepted write appends a
version; a knowledge base's row holds its current version and ETag. A write is one
transaction that locks the row, checks the caller's precondition (the ETag it last read) and
writes, so two concurrent editors never lose an update silently. On SQLite the transaction is
BEGIN IMMEDIATE with synchronous=FULL (a commit is on disk before it is acknowledged); on
PostgreSQL the row is read with SELECT ... FOR UPDATE.

ETags are ``<version>-<64 random bits>``: they change with every write and never repeat for
different content under one id, also after a delete and a re-create (deletion keeps the history
and the version counter as a tombstone).
"""

from __future__ import annotations

import json
import secrets
import threading
from collections import OrderedDict
from collections.abc import Callable, Collection, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import Any, Literal

from sqlalchemy import (
    Boolean,
    Column,
    DateTime,
    Engine,
    ForeignKey,
    Integer,
    MetaData,
    String,
    Table,
    Text,
    create_engine,
    event,
    func,
    insert,
    select,
    text,
    update,
)
from sqlalchemy.engine import URL, Connection, make_url
from sqlalchemy.exc import ArgumentError, DBAPIError, OperationalError
from sqlalchemy.exc import TimeoutError as PoolTimeout
from sqlalchemy.pool import StaticPool

from kb.document import (
    KnowledgeBaseDocument,
    KnowledgeBaseError,
    default_document,
    validate_document,
)
from kb.problems import location

__all__ = [
    "DEFAULT_KB_ID",
    "MAX_VERSION",
    "AnyEtag",
    "KnowledgeBaseStore",
    "NotFound",
    "PreconditionFailed",
    "PreconditionRequired",
    "StoreError",
    "StoreUnavailable",
    "StoredKnowledgeBase",
    "StoredVersion",
    "VersionConflict",
    "VersionInfo",
    "check_storable",
    "normalize_db_url",
]

DEFAULT_KB_ID = "default"
"""The id of the default knowledge base (the paper's Table 1), seeded into a new database."""
MAX_VERSION = 2**31 - 1
"""Version numbers fit the column (a 32-bit integer in PostgreSQL); a larger one names no
version (NotFound), and the REST API refuses it as a number out of range (422)."""

Action = Literal["create", "import", "replace", "patch", "restore", "delete", "recreate"]

metadata = MetaData()

knowledge_bases = Table(
    "knowledge_bases",
    metadata,
    Column("id", String(64), primary_key=True),
    Column("name", String(200), nullable=False),
    Column("current_version", Integer, nullable=False),
    Column("etag", String(64), nullable=False),
    Column("deleted", Boolean, nullable=False),
    Column("created_at", DateTime(timezone=True), nullable=False),
    Column("updated_at", DateTime(timezone=True), nullable=False),
)

kb_versions = Table(
    "kb_versions",
    metadata,
    Column("kb_id", String(64), ForeignKey("knowledge_bases.id"), primary_key=True),
    Column("version", Integer, primary_key=True),
    Column("etag", String(64), nullable=False),
    Column("action", String(16), nullable=False),
    Column("restored_from", Integer, nullable=True),
    Column("name", String(200), nullable=True),
    Column("document", Text, nullable=True),  # JSON; NULL for a deletion's tombstone
    Column("created_at", DateTime(timezone=True), nullable=False),
)


class StoreError(Exception):
    """A request the store refuses; the message says why, for a person."""


class NotFound(StoreError):
    pass


class PreconditionRequired(StoreError):
    """A write to an existing knowledge base came without the ETag it was based on."""


class PreconditionFailed(StoreError):
    """The ETag the caller sent is not the current one: someone else wrote in between."""

    def __init__(self, message: str, current_etag: str | None) -> None:
        super().__init__(message)
        self.current_etag = current_etag


class VersionConflict(StoreError):
    """The request contradicts the state of the history (e.g. restoring a deletion)."""


class StoreUnavailable(StoreError):
    """The database did not answer (down, or locked for longer than the busy timeout)."""


class _AnyEtag:
    """`If-Match: *`: any current version matches."""

    def __repr__(self) -> str:
        return "AnyEtag"


AnyEtag = _AnyEtag()
IfMatch = Collection[str] | _AnyEtag | None
"""What the caller's If-Match names: ETags (unquoted), any (`*`), or nothing (None)."""


@dataclass(frozen=True)
class StoredKnowledgeBase:
    id: str
    version: int
    etag: str
    created_at: datetime
    updated_at: datetime
    document: KnowledgeBaseDocument

    @property
    def is_default(self) -> bool:
        return self.id == DEFAULT_KB_ID


@dataclass(frozen=True)
class KnowledgeBaseSummary:
    id: str
    name: str
    version: int
    etag: str
    created_at: datetime
    updated_at: datetime

    @property
    def is_default(self) -> bool:
        return self.id == DEFAULT_KB_ID


@dataclass(frozen=True)
class VersionInfo:
    version: int
    etag: str
    action: str
    restored_from: int | None
    name: str | None
    created_at: datetime


@dataclass(frozen=True)
class StoredVersion(VersionInfo):
    document: KnowledgeBaseDocument | None  # None: the version is a deletion


def normalize_db_url(url: str) -> URL:
    """Parse a database URL in SQLAlchemy form; `postgresql://` uses psycopg 3."""
    try:
        parsed = make_url(url)
    except ArgumentError:
        raise StoreError(f"not a database URL: {url!r}") from None
    if parsed.drivername in ("postgresql", "postgres"):
        parsed = parsed.set(drivername="postgresql+psycopg")
    if parsed.get_backend_name() not in ("sqlite", "postgresql"):
        raise StoreError(
            f"unsupported database {parsed.get_backend_name()!r}: use sqlite:/// or postgresql://"
        )
    return parsed


def _now() -> datetime:
    return datetime.now(UTC)


def _aware(value: datetime) -> datetime:
    # SQLite hands back naive datetimes; everything stored is UTC.
    return value if value.tzinfo is not None else value.replace(tzinfo=UTC)


def _new_etag(version: int) -> str:
    return f"{version}-{secrets.token_hex(8)}"


def check_storable(doc: KnowledgeBaseDocument) -> None:
    """Reject text no database stores faithfully: NUL (PostgreSQL refuses it) and lone
    surrogates (not Unicode; no UTF-8 encoder accepts them)."""
    problems = []
    stack: list[tuple[tuple[int | str, ...], Any]] = [((), doc.model_dump(mode="json"))]
    while stack:
        path, node = stack.pop()
        if isinstance(node, dict):
            stack.extend(((*path, k), v) for k, v in node.items())
        elif isinstance(node, list):
            stack.extend(((*path, i), v) for i, v in enumerate(node))
        elif isinstance(node, str):
            if "\x00" in node:
                problems.append(f"{location(path)}: must not contain the NUL character")
            elif any(0xD800 <= ord(c) <= 0xDFFF for c in node):
                problems.append(f"{location(path)}: contains a lone surrogate, not text")
    if problems:
        raise KnowledgeBaseError("knowledge base", sorted(problems))


_DECODED: OrderedDict[str, KnowledgeBaseDocument] = OrderedDict()
_DECODED_MAX = 256
_DECODED_LOCK = threading.Lock()


def _remember(raw: str, doc: KnowledgeBaseDocument) -> None:
    with _DECODED_LOCK:
        _DECODED[raw] = doc
        _DECODED.move_to_end(raw)
        while len(_DECODED) > _DECODED_MAX:
            _DECODED.popitem(last=False)


def _encode(doc: KnowledgeBaseDocument) -> str:
    check_storable(doc)
    raw = json.dumps(doc.model_dump(mode="json"), separators=(",", ":"), sort_keys=False)
    _remember(raw, doc)  # the document written was validated: reading it back needs no check
    return raw


def _decode(raw: str) -> KnowledgeBaseDocument:
    """A stored document, validated when this process first reads it (or wrote it) and then
    served from memory: a stored version never changes, and a document is immutable."""
    with _DECODED_LOCK:
        doc = _DECODED.get(raw)
    if doc is None:
        doc = validate_document(json.loads(raw), "stored knowledge base")
        _remember(raw, doc)
    return doc


_WRITE = "expertpid_write"
_MIGRATIONS = Path(__file__).with_name("migrations")
_PG_LOCK_KEY = 0x6B625F7374  # advisory lock held while migrating and seeding


class KnowledgeBaseStore:
    """The library of knowledge bases in one database. Thread-safe; one per process."""

    def __init__(self, url: str, *, busy_timeout_s: float = 10.0, echo: bool = False) -> None:
        self.url = normalize_db_url(url)
        self.backend = self.url.get_backend_name()
        self._engine = self._make_engine(busy_timeout_s, echo)

    # -- engine -----------------------------------------------------------------------------

    def _make_engine(self, busy_timeout_s: float, echo: bool) -> Engine:
        if self.backend == "postgresql":
            return create_engine(self.url, pool_pre_ping=True, echo=echo)
        database = self.url.database or ""
        kwargs: dict[str, Any] = {}
        if database in ("", ":memory:"):
            kwargs["poolclass"] = StaticPool  # one connection, or each would see its own db
        else:
            parent = Path(database).expanduser().parent
            try:
                parent.mkdir(parents=True, exist_ok=True)
            except OSError as exc:
                raise StoreUnavailable(
                    f"cannot create the database's directory {parent}: {exc.strerror}"
                ) from None
        engine = create_engine(
            self.url,
            connect_args={"timeout": busy_timeout_s, "check_same_thread": False},
            echo=echo,
            **kwargs,
        )
        busy_ms = int(busy_timeout_s * 1000)

        @event.listens_for(engine, "connect")
        def _on_connect(dbapi_connection: Any, _record: Any) -> None:
            # Let SQLAlchemy, not the sqlite3 module, emit BEGIN (see _on_begin).
            dbapi_connection.isolation_level = None
            cur = dbapi_connection.cursor()
            if database not in ("", ":memory:"):
                cur.execute("PRAGMA journal_mode=WAL")
            cur.execute("PRAGMA synchronous=FULL")  # fsync at every commit
            cur.execute(f"PRAGMA busy_timeout={busy_ms}")
            cur.execute("PRAGMA foreign_keys=ON")
            cur.close()

        @event.listens_for(engine, "begin")
        def _on_begin(conn: Connection) -> None:
            # A writer takes the write lock at BEGIN, so its precondition check and its write
            # see the same state; a reader begins deferred.
            immediate = conn.get_execution_options().get(_WRITE, False)
            conn.exec_driver_sql("BEGIN IMMEDIATE" if immediate else "BEGIN")

        return engine

    @contextmanager
    def _transaction(self, write: bool) -> Iterator[Connection]:
        try:
            with self._engine.connect() as conn:
                if write:
                    conn.execution_options(**{_WRITE: True})
                with conn.begin():
                    yield conn
        except OperationalError as exc:
            raise StoreUnavailable(_db_problem(exc)) from exc
        except PoolTimeout as exc:
            raise StoreUnavailable("the database did not answer: every connection is busy") from exc
        except DBAPIError as exc:
            if exc.connection_invalidated:
                raise StoreUnavailable(_db_problem(exc)) from exc
            raise

    def close(self) -> None:
        self._engine.dispose()

    # -- schema -----------------------------------------------------------------------------

    def migrate(self) -> None:
        """Bring the schema to the newest revision (Alembic), then seed the default once."""
        from alembic import command
        from alembic.config import Config

        cfg = Config()
        cfg.set_main_option("script_location", str(_MIGRATIONS))
        with self._transaction(write=True) as conn:
            if self.backend == "postgresql":
                conn.execute(text("SELECT pg_advisory_xact_lock(:k)"), {"k": _PG_LOCK_KEY})
            cfg.attributes["connection"] = conn
            command.upgrade(cfg, "head")
            self._seed_default(conn)

    def schema_revision(self) -> str | None:
        with self._transaction(write=False) as conn:
            return conn.execute(text("SELECT version_num FROM alembic_version")).scalar()

    def _seed_default(self, conn: Connection) -> None:
        # Seeded once per database: a default that was deleted stays deleted (its tombstone
        # row remains) until someone recreates it explicitly.
        exists = conn.execute(
            select(knowledge_bases.c.id).where(knowledge_bases.c.id == DEFAULT_KB_ID)
        ).first()
        if exists is None:
            self._insert_new(conn, DEFAULT_KB_ID, default_document(), "create")

    # -- reads ------------------------------------------------------------------------------

    def summaries(self) -> list[KnowledgeBaseSummary]:
        kb = knowledge_bases.c
        with self._transaction(write=False) as conn:
            rows = conn.execute(
                select(kb.id, kb.name, kb.current_version, kb.etag, kb.created_at, kb.updated_at)
                .where(kb.deleted.is_(False))
                .order_by(kb.created_at, kb.id)
            ).all()
        return [
            KnowledgeBaseSummary(
                id=r.id,
                name=r.name,
                version=r.current_version,
                etag=r.etag,
                created_at=_aware(r.created_at),
                updated_at=_aware(r.updated_at),
            )
            for r in rows
        ]

    def get(self, kb_id: str) -> StoredKnowledgeBase:
        with self._transaction(write=False) as conn:
            return self._current(conn, self._live_row(conn, kb_id, lock=False))

    def versions(self, kb_id: str) -> list[VersionInfo]:
        v = kb_versions.c
        with self._transaction(write=False) as conn:
            self._any_row(conn, kb_id, lock=False)  # a deleted one keeps its history
            rows = conn.execute(
                select(v.version, v.etag, v.action, v.restored_from, v.name, v.created_at)
                .where(v.kb_id == kb_id)
                .order_by(v.version)
            ).all()
        return [
            VersionInfo(
                version=r.version,
                etag=r.etag,
                action=r.action,
                restored_from=r.restored_from,
                name=r.name,
                created_at=_aware(r.created_at),
            )
            for r in rows
        ]

    def version(self, kb_id: str, n: int) -> StoredVersion:
        with self._transaction(write=False) as conn:
            self._any_row(conn, kb_id, lock=False)
            return self._version(conn, kb_id, n)

    # -- writes -----------------------------------------------------------------------------

    def create(self, doc: KnowledgeBaseDocument, action: Action = "create") -> StoredKnowledgeBase:
        with self._transaction(write=True) as conn:
            kb_id = secrets.token_hex(8)
            self._insert_new(conn, kb_id, doc, action)
            return self._current(conn, self._live_row(conn, kb_id, lock=False))

    def replace(
        self, kb_id: str, doc: KnowledgeBaseDocument, if_match: IfMatch
    ) -> StoredKnowledgeBase:
        return self.update(kb_id, lambda _current: doc, if_match, "replace")

    def update(
        self,
        kb_id: str,
        change: Callable[[KnowledgeBaseDocument], KnowledgeBaseDocument],
        if_match: IfMatch,
        action: Action,
        restored_from: int | None = None,
    ) -> StoredKnowledgeBase:
        """Write `change(current document)` as a new version if `if_match` names the current
        ETag. `change` runs inside the transaction, on the locked current version; whatever it
        raises aborts the write and propagates."""
        _require(if_match)
        with self._transaction(write=True) as conn:
            row = self._live_row(conn, kb_id, lock=True)
            _check(row, if_match)
            new = change(self._current(conn, row).document)
            self._append(conn, kb_id, row.current_version + 1, new, action, restored_from)
            return self._current(conn, self._live_row(conn, kb_id, lock=False))

    def restore(self, kb_id: str, n: int, if_match: IfMatch) -> StoredKnowledgeBase:
        """Make version n's document the current one, as a new version.

        Also for a deleted knowledge base, which comes back so: then If-Match is either
        absent or the ETag of the deletion (as its history lists it); `*` fails, as nothing
        is current."""
        with self._transaction(write=True) as conn:
            row = self._any_row(conn, kb_id, lock=True)
            if row.deleted:
                if if_match is AnyEtag:
                    raise PreconditionFailed(
                        f"If-Match: * needs a current version, but {kb_id!r} is deleted; "
                        "send no If-Match, or the ETag of the deletion",
                        row.etag,
                    )
                if if_match is not None:
                    _check(row, if_match)
            else:
                _require(if_match)
                _check(row, if_match)
            old = self._version(conn, kb_id, n)
            if old.document is None:
                raise VersionConflict(
                    f"version {n} of knowledge base {kb_id!r} is a deletion; it has no document"
                )
            self._append(conn, kb_id, row.current_version + 1, old.document, "restore", n)
            return self._current(conn, self._live_row(conn, kb_id, lock=False))

    def delete(self, kb_id: str, if_match: IfMatch) -> None:
        """Delete (the history stays, as does the version counter, so ETags never repeat)."""
        _require(if_match)
        with self._transaction(write=True) as conn:
            row = self._live_row(conn, kb_id, lock=True)
            _check(row, if_match)
            version = row.current_version + 1
            etag = _new_etag(version)
            now = _now()
            conn.execute(
                insert(kb_versions).values(
                    kb_id=kb_id,
                    version=version,
                    etag=etag,
                    action="delete",
                    restored_from=None,
                    name=None,
                    document=None,
                    created_at=now,
                )
            )
            conn.execute(
                update(knowledge_bases)
                .where(knowledge_bases.c.id == kb_id)
                .values(current_version=version, etag=etag, deleted=True, updated_at=now)
            )

    def recreate_default(self, if_match: IfMatch) -> tuple[StoredKnowledgeBase, bool]:
        """Bring back the default knowledge base (Table 1) under its id.

        Deleted (or never seeded): recreated, returns (kb, True). Present: reset to Table 1
        as a new version, which like any write to it needs its current ETag; (kb, False).
        """
        doc = default_document()
        with self._transaction(write=True) as conn:
            row = conn.execute(
                select(knowledge_bases)
                .where(knowledge_bases.c.id == DEFAULT_KB_ID)
                .with_for_update()
            ).first()
            if row is None:
                self._insert_new(conn, DEFAULT_KB_ID, doc, "create")
                created = True
            elif row.deleted:
                if if_match is not None:
                    raise PreconditionFailed(
                        "If-Match names a version, but the default knowledge base is deleted",
                        None,
                    )
                self._append(conn, DEFAULT_KB_ID, row.current_version + 1, doc, "recreate", None)
                created = True
            else:
                if if_match is None:
                    raise PreconditionRequired(
                        "the default knowledge base exists; to reset it to Table 1 send "
                        "If-Match with its current ETag"
                    )
                _check(row, if_match)
                self._append(conn, DEFAULT_KB_ID, row.current_version + 1, doc, "recreate", None)
                created = False
            kb = self._current(conn, self._live_row(conn, DEFAULT_KB_ID, lock=False))
        return kb, created

    # -- internals --------------------------------------------------------------------------

    def _insert_new(
        self, conn: Connection, kb_id: str, doc: KnowledgeBaseDocument, action: Action
    ) -> None:
        now = _now()
        etag = _new_etag(1)
        conn.execute(
            insert(knowledge_bases).values(
                id=kb_id,
                name=doc.name,
                current_version=1,
                etag=etag,
                deleted=False,
                created_at=now,
                updated_at=now,
            )
        )
        conn.execute(
            insert(kb_versions).values(
                kb_id=kb_id,
                version=1,
                etag=etag,
                action=action,
                restored_from=None,
                name=doc.name,
                document=_encode(doc),
                created_at=now,
            )
        )

    def _append(
        self,
        conn: Connection,
        kb_id: str,
        version: int,
        doc: KnowledgeBaseDocument,
        action: Action,
        restored_from: int | None,
    ) -> None:
        now = _now()
        etag = _new_etag(version)
        conn.execute(
            insert(kb_versions).values(
                kb_id=kb_id,
                version=version,
                etag=etag,
                action=action,
                restored_from=restored_from,
                name=doc.name,
                document=_encode(doc),
                created_at=now,
            )
        )
        conn.execute(
            update(knowledge_bases)
            .where(knowledge_bases.c.id == kb_id)
            .values(
                name=doc.name, current_version=version, etag=etag, deleted=False, updated_at=now
            )
        )

    def _live_row(self, conn: Connection, kb_id: str, *, lock: bool) -> Any:
        row = self._any_row(conn, kb_id, lock=lock)
        if row.deleted:
            raise NotFound(
                f"no knowledge base with id {kb_id!r} (it was deleted; its history can "
                "still be listed, and a version restored)"
            )
        return row

    def _any_row(self, conn: Connection, kb_id: str, *, lock: bool) -> Any:
        """The knowledge base's row, also when it is deleted (its history stays)."""
        query = select(knowledge_bases).where(knowledge_bases.c.id == kb_id)
        if lock:
            query = query.with_for_update()
        row = conn.execute(query).first()
        if row is None:
            raise NotFound(f"no knowledge base with id {kb_id!r}")
        return row

    def _current(self, conn: Connection, row: Any) -> StoredKnowledgeBase:
        raw = conn.execute(
            select(kb_versions.c.document).where(
                kb_versions.c.kb_id == row.id, kb_versions.c.version == row.current_version
            )
        ).scalar_one()
        return StoredKnowledgeBase(
            id=row.id,
            version=row.current_version,
            etag=row.etag,
            created_at=_aware(row.created_at),
            updated_at=_aware(row.updated_at),
            document=_decode(raw),
        )

    def _version(self, conn: Connection, kb_id: str, n: int) -> StoredVersion:
        if not 1 <= n <= MAX_VERSION:  # never handed to the database, which would overflow
            raise NotFound(f"knowledge base {kb_id!r} has no version {n}")
        r = conn.execute(
            select(kb_versions).where(kb_versions.c.kb_id == kb_id, kb_versions.c.version == n)
        ).first()
        if r is None:
            raise NotFound(f"knowledge base {kb_id!r} has no version {n}")
        return StoredVersion(
            version=r.version,
            etag=r.etag,
            action=r.action,
            restored_from=r.restored_from,
            name=r.name,
            created_at=_aware(r.created_at),
            document=None if r.document is None else _decode(r.document),
        )

    def count_versions(self) -> int:
        with self._transaction(write=False) as conn:
            return int(conn.execute(select(func.count()).select_from(kb_versions)).scalar_one())


def _require(if_match: IfMatch) -> None:
    if if_match is None:
        raise PreconditionRequired(
            "this write needs If-Match with the ETag of the version it is based on "
            "(from GET); If-Match: * accepts any current version"
        )


def _check(row: Any, if_match: IfMatch) -> None:
    if if_match is AnyEtag:
        return
    assert if_match is not None and not isinstance(if_match, _AnyEtag)
    if row.etag not in if_match:
        raise PreconditionFailed(
            f"If-Match does not name the current version of {row.id!r} (version "
            f"{row.current_version}): it was changed since it was read; GET it again",
            row.etag,
        )


def _db_problem(exc: DBAPIError) -> str:
    first = str(exc.orig).strip().splitlines()[0] if exc.orig is not None else str(exc)
    return f"the database did not answer: {first}"
