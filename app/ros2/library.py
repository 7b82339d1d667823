"""Where the node's knowledge base comes from: a JSON file (`--kb FILE.json`), the parameter
`kb_json` (a `--params-file` from `expertpid export`), or a lab server's library
(`--server URL --kb-id ID [--version N]`, the instructor's token if the server wants one).
`Follower` polls the server and hands each newly saved version to the node, which swaps it in
between two control periods. HTTP with the standard library (no dependency of the extra).
"""

from __future__ import annotations

import json
import threading
import urllib.error
import urllib.parse
import urllib.request
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import kb
from kb.document import KnowledgeBaseDocument, KnowledgeBaseError, validate_document

POLL_S = 0.25
"""How often --follow asks the server for the current version (a new one is in force within
a second: a poll, a request and a control period)."""
TIMEOUT_S = 3.0
MAX_ANSWER_BYTES = 8 << 20
READ_ONLY = ("id", "version", "is_default", "created_at", "updated_at")


class LibraryError(Exception):
    """The knowledge base cannot be had: one message for a person."""


@dataclass(frozen=True)
class Knowledge:
    """A knowledge base for the node: the document and where it came from."""

    document: KnowledgeBaseDocument
    label: str
    kb_id: str = ""
    version: int = 0


def from_file(path: str) -> Knowledge:
    try:
        doc = kb.load_document(path)
    except KnowledgeBaseError as exc:
        raise LibraryError(str(exc)) from None
    return Knowledge(doc, f"file {path}")


def from_json(text: str, label: str) -> Knowledge:
    try:
        doc = kb.document.parse_document(text, "kb_json")
    except KnowledgeBaseError as exc:
        raise LibraryError(str(exc)) from None
    return Knowledge(doc, label or f"kb_json ({doc.name})")


class LibraryClient:
    """Reads a lab server's library over HTTP (GET /api/kbs/{id}, /versions/{n})."""

    def __init__(self, base_url: str, token: str | None = None, timeout_s: float = TIMEOUT_S):
        parsed = urllib.parse.urlparse(base_url)
        if parsed.scheme not in ("http", "https") or not parsed.netloc:
            raise LibraryError(f"--server: {base_url!r} is not an http:// or https:// URL")
        self.base_url = base_url.rstrip("/")
        self.token = token
        self.timeout_s = timeout_s

    def _get(self, path: str) -> Any:
        url = self.base_url + path
        req = urllib.request.Request(url, headers={"Accept": "application/json"})
        if self.token:
            req.add_header("Authorization", f"Bearer {self.token}")
        try:
            with urllib.request.urlopen(req, timeout=self.timeout_s) as resp:
                raw = resp.read(MAX_ANSWER_BYTES + 1)
        except urllib.error.HTTPError as exc:
            detail = _problem_text(exc)
            if exc.code in (401, 403):
                raise LibraryError(f"{url}: {exc.code}: the server wants the instructor's token "
                                   f"(--token){detail}") from None  # fmt: skip
            raise LibraryError(f"{url}: {exc.code} {exc.reason}{detail}") from None
        except (urllib.error.URLError, OSError) as exc:
            reason = getattr(exc, "reason", exc)
            raise LibraryError(f"cannot reach the server {self.base_url}: {reason}") from None
        if len(raw) > MAX_ANSWER_BYTES:
            raise LibraryError(f"{url}: the answer is larger than {MAX_ANSWER_BYTES} bytes")
        try:
            return json.loads(raw)
        except ValueError:
            raise LibraryError(f"{url}: the answer is not JSON (is this an expertpid server?)"
                               ) from None  # fmt: skip

    def get(self, kb_id: str, version: int | None = None) -> Knowledge:
        quoted = urllib.parse.quote(kb_id, safe="")
        if version is None:
            data = self._get(f"/api/kbs/{quoted}")
            n = data.get("version") if isinstance(data, dict) else None
            fields = {k: v for k, v in data.items() if k not in READ_ONLY} if n else None
        else:
            data = self._get(f"/api/kbs/{quoted}/versions/{version}")
            n = data.get("version") if isinstance(data, dict) else None
            fields = data.get("document") if isinstance(data, dict) else None
            if isinstance(data, dict) and "document" in data and fields is None:
                raise LibraryError(f"{kb_id} version {version} is a deletion: no document")
        if not isinstance(n, int) or not isinstance(fields, dict):
            raise LibraryError(f"{self.base_url}: the answer for {kb_id} is not a knowledge base")
        try:
            doc = validate_document(fields, f"{kb_id} version {n}")
        except KnowledgeBaseError as exc:
            raise LibraryError(str(exc)) from None
        return Knowledge(doc, f"{kb_id} version {n} ({self.base_url})", kb_id, n)


def _problem_text(exc: urllib.error.HTTPError) -> str:
    try:
        body = json.loads(exc.read(65536))
        problems = body.get("problems") or [body.get("detail")]
        return ": " + "; ".join(str(p) for p in problems if p)
    except Exception:
        return ""


class Follower:
    """A thread that asks the server for the knowledge base's current version every POLL_S
    and calls `on_new` with each version newer than the last; errors go to `on_error`
    (the node keeps its knowledge base and warns)."""

    def __init__(self, client: LibraryClient, current: Knowledge,
                 on_new: Callable[[Knowledge], None], on_error: Callable[[str], None],
                 poll_s: float = POLL_S) -> None:  # fmt: skip
        self.client = client
        self.kb_id = current.kb_id
        self.version = current.version
        self.on_new = on_new
        self.on_error = on_error
        self.poll_s = poll_s
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="kb-follow", daemon=True)

    def start(self) -> Follower:
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(timeout=TIMEOUT_S + 1.0)

    def _run(self) -> None:
        failing = False
        while not self._stop.wait(self.poll_s):
            try:
                got = self.client.get(self.kb_id)
            except LibraryError as exc:
                if not failing:
                    self.on_error(f"--follow: {exc} (the knowledge base in force stays)")
                failing = True
                continue
            if failing:
                self.on_error(f"--follow: the server answers again ({self.kb_id} version "
                              f"{got.version})")  # fmt: skip
            failing = False
            if got.version != self.version:
                self.version = got.version
                self.on_new(got)
