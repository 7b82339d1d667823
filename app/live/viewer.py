"""Each session's 3D view through the app's own port: `viewer_router(get_view, ...)`.

GET /viser/{session_id}/ serves viser's browser client (one offline file from the installed
viser package); the client derives its websocket address from the page's, without the
trailing slash, so WS /viser/{session_id} is proxied to that session's own viser server, with
the client's `viser-v<version>` subprotocol passed through, frames copied both ways, and
either side's close passed on to the other. One port is then enough behind a reverse proxy.

What the proxy checks in what a browser sends (each message is decoded, msgpack):
- requests for a viser share tunnel are dropped;
- /viser/{session_id}/watch/ is the same view, read-only: from its connection only the
  camera (and answers to viser's own requests) pass, no GUI or scene message, so that
  connection cannot start, pause, reset, drag or upload anything;
- a file upload ("Scenario from CSV") is capped as it streams, like a body through REST
  (`max_upload_bytes`, EXPERTPID_MAX_BODY_BYTES): a declared size above the cap is refused
  before any part is passed on, a part beyond the declared size ends the connection; one
  upload at a time per connection, at most `upload_budget_bytes` in flight over all of
  them, each finished within `upload_timeout_s` (else the connection is closed, and viser
  frees its buffer with it). A refusal is logged in one short line, never the file.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import threading
from collections.abc import Callable
from functools import cache
from pathlib import Path
from typing import Any

import msgspec
import viser
import websockets
from anyio import to_thread
from fastapi import APIRouter, Response, WebSocket
from fastapi.responses import JSONResponse
from starlette.websockets import WebSocketDisconnect, WebSocketState
from websockets.asyncio.client import ClientConnection, connect

__all__ = ["CLIENT_INDEX", "UploadBudget", "viewer_router"]

log = logging.getLogger("expertpid.live")

CLIENT_INDEX = Path(viser.__file__).resolve().parent / "client" / "build" / "index.html"
"""viser's whole browser client: scripts, styles and fonts are inlined, nothing is fetched."""

_NORMAL_CLOSE = 1000
_GOING_AWAY = 1001
_POLICY_VIOLATION = 1008
_TOO_BIG = 1009
_TRY_AGAIN_LATER = 1013

READ_ONLY_MESSAGES = frozenset({"ViewerCameraMessage"})
"""What a read-only (watch) connection may send: where its own camera is, which changes
nothing (viser counts a viewer from its first one); clicks, drags, uploads and every other
message are dropped in the proxy."""
_SHARE_MESSAGES = {"ShareUrlRequest", "ShareUrlDisconnect"}


@cache
def _client_html() -> bytes:
    return CLIENT_INDEX.read_bytes()


def _no_session(session_id: str) -> JSONResponse:
    return JSONResponse(
        status_code=404,
        content={"detail": f"no session {session_id!r}", "problems": []},
    )


class UploadBudget:
    """Bytes of uploads in flight over every view connection (thread-safe)."""

    def __init__(self, capacity_bytes: int) -> None:
        self.capacity_bytes = capacity_bytes
        self.in_flight = 0
        self._lock = threading.Lock()

    def take(self, n: int) -> bool:
        with self._lock:
            if self.in_flight + n > self.capacity_bytes:
                return False
            self.in_flight += n
            return True

    def give(self, n: int) -> None:
        with self._lock:
            self.in_flight = max(0, self.in_flight - n)


class _Cut(Exception):
    """End the browser's connection: (code, reason)."""

    def __init__(self, code: int, reason: str) -> None:
        self.code = code
        self.reason = reason
        super().__init__(reason)


class _Uploads:
    """The uploads of one connection, checked as their parts stream through."""

    def __init__(self, session_id: str, max_bytes: int, budget: UploadBudget) -> None:
        self.session_id = session_id
        self.max_bytes = max_bytes
        self.budget = budget
        self.active: dict[str, list[int]] = {}  # transfer -> [declared size, received]
        self.refused: set[str] = set()

    def _refuse(self, transfer: str, why: str) -> bool:
        if len(self.refused) < 64:
            self.refused.add(transfer)
        log.warning("session %s: an upload through the 3D view refused: %s", self.session_id,
                    why)  # fmt: skip
        return False

    def passes(self, message: dict[str, Any]) -> bool:
        kind = message.get("type")
        transfer = str(message.get("transfer_uuid", ""))[:64]
        if kind == "FileTransferStartUpload":
            size = message.get("size_bytes")
            if not isinstance(size, int) or size < 0:
                return self._refuse(transfer, "no size declared")
            if size > self.max_bytes:
                return self._refuse(
                    transfer, f"{size} bytes declared, the limit is {self.max_bytes} bytes"
                )
            if self.active:
                return self._refuse(transfer, "one upload at a time")
            if not self.budget.take(size):
                return self._refuse(transfer, "the server is receiving other uploads")
            self.active[transfer] = [size, 0]
            return True
        if kind == "FileTransferPart":
            if transfer not in self.active:
                return False  # a part of a refused (or unknown) transfer: dropped
            content = message.get("content")
            entry = self.active[transfer]
            entry[1] += len(content) if isinstance(content, bytes | bytearray) else 0
            if entry[1] > entry[0]:
                self._refuse(transfer, f"more than the {entry[0]} bytes it declared")
                raise _Cut(_TOO_BIG, "an upload larger than it declared")
            if entry[1] == entry[0]:
                self.finish(transfer)
            return True
        return True

    def finish(self, transfer: str) -> None:
        entry = self.active.pop(transfer, None)
        if entry is not None:
            self.budget.give(entry[0])

    def close(self) -> None:
        for transfer in list(self.active):
            self.finish(transfer)


def viewer_router(
    get_view: Callable[[str], Any],
    *,
    start_view: Callable[[str], Any] | None = None,
    max_upload_bytes: int = 1_048_576,
    upload_budget: UploadBudget | None = None,
    upload_timeout_s: float = 30.0,
    max_connections_per_view: int = 16,
) -> APIRouter:
    """Routes serving the 3D view of a session: get_view(session_id) gives its started view
    (anything with a `port`), or None; start_view(session_id) starts it (blocking: it is run
    in a worker thread) and returns it, or None when there is no such session."""
    router = APIRouter(prefix="/viser", tags=["3D view"])
    budget = upload_budget or UploadBudget(8 * max_upload_bytes)
    connections: dict[str, int] = {}

    def find(session_id: str) -> Any:
        view = get_view(session_id)
        if view is None and start_view is not None:
            view = start_view(session_id)
        return view

    def page(session_id: str) -> Response:
        if find(session_id) is None:  # a sync route: FastAPI runs it in a worker thread
            return _no_session(session_id)
        return Response(
            _client_html(), media_type="text/html", headers={"Cache-Control": "no-cache"}
        )

    for path, summary in (
        ("/{session_id}/", "The 3D view of a session (viser's browser client)"),
        ("/{session_id}/watch/", "The 3D view of a session, read-only (the instructor's watch)"),
    ):
        router.add_api_route(
            path, page, methods=["GET"], response_class=Response, summary=summary,
            responses={200: {"content": {"text/html": {}}},
                       404: {"description": "no such session"}},
            name="viewer_page" if "watch" not in path else "watch_page",
        )  # fmt: skip

    async def proxy(websocket: WebSocket, session_id: str, read_only: bool) -> None:
        view = get_view(session_id)
        if view is None and start_view is not None:
            view = await to_thread.run_sync(start_view, session_id)
        if view is None:
            await websocket.close(code=_POLICY_VIOLATION, reason=f"no session {session_id!r}")
            return
        if connections.get(session_id, 0) >= max_connections_per_view:
            await websocket.close(code=_TRY_AGAIN_LATER, reason="too many browsers on this view")
            return
        connections[session_id] = connections.get(session_id, 0) + 1
        try:
            offered = websocket.scope.get("subprotocols") or []
            try:
                upstream = await connect(
                    f"ws://127.0.0.1:{view.port}",
                    subprotocols=[websockets.Subprotocol(p) for p in offered] or None,
                    max_size=None,
                    compression=None,
                    open_timeout=5,
                )
            except (OSError, RuntimeError, websockets.InvalidHandshake, TimeoutError):
                await websocket.close(code=_GOING_AWAY, reason="the session's view is not running")
                return
            uploads = _Uploads(session_id, max_upload_bytes, budget)
            try:
                async with upstream:
                    await websocket.accept(subprotocol=upstream.subprotocol)
                    await _pump(websocket, upstream, read_only, uploads, upload_timeout_s)
            finally:
                uploads.close()
        finally:
            left = connections.get(session_id, 1) - 1
            if left > 0:
                connections[session_id] = left
            else:
                connections.pop(session_id, None)

    async def control(websocket: WebSocket, session_id: str) -> None:
        await proxy(websocket, session_id, read_only=False)

    async def watch(websocket: WebSocket, session_id: str) -> None:
        await proxy(websocket, session_id, read_only=True)

    # The client connects to the page's address less its trailing slash; accept both.
    router.add_api_websocket_route("/{session_id}", control)
    router.add_api_websocket_route("/{session_id}/", control)
    router.add_api_websocket_route("/{session_id}/watch", watch)
    router.add_api_websocket_route("/{session_id}/watch/", watch)
    return router


def _decoded(data: bytes) -> dict[str, Any] | None:
    try:
        message = msgspec.msgpack.decode(data)
    except msgspec.DecodeError:
        return None
    return message if isinstance(message, dict) else None


async def _pump(
    downstream: WebSocket,
    upstream: ClientConnection,
    read_only: bool,
    uploads: _Uploads,
    upload_timeout_s: float,
) -> None:
    """Copy frames both ways until one side closes, then close the other with its code."""

    async def browser_to_viser() -> tuple[int, str]:
        while True:
            if uploads.active:  # an upload under way must keep coming
                try:
                    message = await asyncio.wait_for(downstream.receive(), upload_timeout_s)
                except TimeoutError:
                    log.warning("session %s: an upload through the 3D view did not complete "
                                "within %g s", uploads.session_id, upload_timeout_s)  # fmt: skip
                    raise _Cut(_POLICY_VIOLATION, "the upload did not complete in time") from None
            else:
                message = await downstream.receive()
            if message["type"] == "websocket.disconnect":
                return int(message.get("code", _NORMAL_CLOSE)), ""
            data = message.get("bytes")
            if data is None:
                if read_only:
                    continue
                await upstream.send(message.get("text", ""))
                continue
            decoded = _decoded(data)
            kind = decoded.get("type") if decoded is not None else None
            if kind in _SHARE_MESSAGES:
                continue
            if read_only and kind not in READ_ONLY_MESSAGES:
                continue
            if decoded is not None and not uploads.passes(decoded):
                continue
            await upstream.send(data)

    async def viser_to_browser() -> tuple[int, str]:
        try:
            async for data in upstream:
                if isinstance(data, bytes):
                    await downstream.send_bytes(data)
                else:
                    await downstream.send_text(data)
        except (websockets.ConnectionClosed, WebSocketDisconnect):
            pass  # either side went away: the code below says which
        code = upstream.close_code
        return (code, upstream.close_reason or "") if code is not None else (_GOING_AWAY, "")

    up = asyncio.create_task(browser_to_viser())
    down = asyncio.create_task(viser_to_browser())
    done, pending = await asyncio.wait({up, down}, return_when=asyncio.FIRST_COMPLETED)
    for task in pending:
        task.cancel()
    await asyncio.gather(*pending, return_exceptions=True)
    finished = up if up in done else done.pop()
    for task in done - {finished}:
        task.exception()  # both ended at once: the other's end is known, never left unread
    cut: _Cut | None = None
    try:
        code, reason = finished.result()
    except _Cut as exc:
        cut = exc
        code, reason = exc.code, exc.reason
    except (WebSocketDisconnect, websockets.ConnectionClosed, RuntimeError):
        code, reason = _GOING_AWAY, ""
    if finished is up:
        await upstream.close(code=_upstream_code(code), reason=reason)
    if (finished is not up or cut is not None) and (
        downstream.application_state != WebSocketState.DISCONNECTED
    ):
        with contextlib.suppress(RuntimeError, WebSocketDisconnect):
            await downstream.close(code=code, reason=reason)


def _upstream_code(code: int) -> int:
    # Codes a client may not send (1005, 1006, 1015) become "going away".
    return code if code in (1000, 1001) or 3000 <= code < 5000 or 1007 <= code <= 1014 else 1001
