"""`--kb FILE|ID` of the commands that read a knowledge base from a file or the library
(`expertpid tune`, `expertpid check`): one lookup, one set of messages."""

from __future__ import annotations

import argparse
import os
from dataclasses import dataclass
from typing import Any


@dataclass
class Source:
    """Where a knowledge base came from (and, for a library one, where a result goes back)."""

    document: Any
    label: str
    kb_id: str | None = None
    etag: str | None = None
    store: Any = None


def is_file(text: str) -> bool:
    """Whether `--kb TEXT` names a file rather than a library id."""
    return text.lower().endswith(".json") or os.path.sep in text or os.path.lexists(text)


def open_source(args: argparse.Namespace, error: type[Exception]) -> Source:
    """The knowledge base of `args.kb` (a file, a library id with `args.db`, or Table 1 when
    empty); `error(message)` naming the flag when it cannot be read."""
    import kb

    if not args.kb:
        return Source(kb.default_document(), "Table 1 (kb/data/table1.json)")
    if is_file(args.kb):
        try:
            return Source(kb.load_document(args.kb), f"file {os.path.basename(args.kb)}")
        except kb.KnowledgeBaseError as exc:
            raise error(str(exc)) from None
    from app.settings import Settings
    from kb.store import KnowledgeBaseStore, NotFound, StoreError

    url = args.db or Settings().database_url()
    try:
        store = KnowledgeBaseStore(url)
        store.migrate()
        stored = store.get(args.kb)
    except NotFound:
        raise error(f"--kb: no knowledge base {args.kb!r} in the library ({url})") from None
    except StoreError as exc:
        raise error(f"--db: {exc}") from None
    label = f"library {args.kb} version {stored.version}"
    return Source(stored.document, label, args.kb, stored.etag, store)
