"""Each session's 3D view through the app's own port: `viewer_router(get_view)`.

GET /viser/{session_id}/ serves viser's browser client (one offline file from the installed
viser package); the client derives its websocket address from the page's, without the
trailing slash, so WS /viser/{session_id} is proxied to that session's own viser server, with
the client's `viser-v<version>` subprotocol passed through, frames copied both ways, and
either side's close passed on to the other. One port is then enough behind a reverse proxy.
The proxy drops a browser's requests for a viser share tunnel.

GET /viser/{session_id}/watch/ is the same client, read-only (the instructor's watch): its
websocket, WS /viser/{session_id}/watch, passes on only the viewer's own camera reports
(viser counts a viewer from its first one); the GUI panel's clicks, drags of the UAV, file
uploads and every other message are dropped here, in the proxy, so no page or script on
that URL can start, pause, reset or steer the session.
"""

from __future__ import annotations

import asyncio
import contextlib
from collections.abc import Callable
from functools import cache
from pathlib import Path
from typing import TYPE_CHECKING

import msgspec
import viser
import websockets
from fastapi import APIRouter, Response, WebSocket
from fastapi.responses import JSONResponse
from starlette.websockets import WebSocketDisconnect, WebSocketState
from websockets.asyncio.client import ClientConnection, connect

if TYPE_CHECKING:
    from app.live.view import SceneView

__all__ = ["CLIENT_INDEX", "viewer_router"]

CLIENT_INDEX = Path(viser.__file__).resolve().parent / "client" / "build" / "index.html"
"""viser's whole browser client: scripts, styles and fonts are inlined, nothing is fetched."""

_NORMAL_CLOSE = 1000
_GOING_AWAY = 1001
_POLICY_VIOLATION = 1008


@cache
def _client_html() -> bytes:
    return CLIENT_INDEX.read_bytes()


def _no_session(session_id: str) -> JSONResponse:
    return JSONResponse(
        status_code=404,
        content={"detail": f"no session {session_id!r}", "problems": []},
    )


def viewer_router(get_view: Callable[[str], SceneView | None]) -> APIRouter:
    """Routes serving the 3D view of the session `get_view(session_id)` returns (None: 404)."""
    router = APIRouter(prefix="/viser", tags=["3D view"])

    @router.get(
        "/{session_id}/",
        response_class=Response,
        responses={200: {"content": {"text/html": {}}}, 404: {"description": "no such session"}},
        summary="The 3D view of a session (viser's browser client)",
    )
    def viewer_page(session_id: str) -> Response:
        if get_view(session_id) is None:
            return _no_session(session_id)
        return Response(
            _client_html(), media_type="text/html", headers={"Cache-Control": "no-cache"}
        )

    router.add_api_route(
        "/{session_id}/watch/",
        viewer_page,
        response_class=Response,
        responses={200: {"content": {"text/html": {}}}, 404: {"description": "no such session"}},
        summary="The 3D view of a session, read-only (the instructor's watch)",
    )

    async def proxy(websocket: WebSocket, session_id: str) -> None:
        await _proxy(websocket, session_id, read_only=False)

    async def watch_proxy(websocket: WebSocket, session_id: str) -> None:
        await _proxy(websocket, session_id, read_only=True)

    async def _proxy(websocket: WebSocket, session_id: str, read_only: bool) -> None:
        view = get_view(session_id)
        if view is None:
            await websocket.close(code=_POLICY_VIOLATION, reason=f"no session {session_id!r}")
            return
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
        async with upstream:
            await websocket.accept(subprotocol=upstream.subprotocol)
            await _pump(websocket, upstream, _passes_read_only if read_only else _passes)

    # The client connects to the page's address less its trailing slash; accept both.
    router.add_api_websocket_route("/{session_id}/watch", watch_proxy)
    router.add_api_websocket_route("/{session_id}/watch/", watch_proxy)
    router.add_api_websocket_route("/{session_id}", proxy)
    router.add_api_websocket_route("/{session_id}/", proxy)
    return router


async def _pump(
    downstream: WebSocket, upstream: ClientConnection, passes: Callable[[bytes], bool]
) -> None:
    """Copy frames both ways until one side closes, then close the other with its code;
    a browser's binary message goes on only when `passes(data)`, its text never on a
    read-only view."""

    async def browser_to_viser() -> tuple[int, str]:
        while True:
            message = await downstream.receive()
            if message["type"] == "websocket.disconnect":
                return int(message.get("code", _NORMAL_CLOSE)), ""
            data = message.get("bytes")
            if data is not None:
                if passes(data):
                    await upstream.send(data)
            elif passes is _passes:
                await upstream.send(message.get("text", ""))

    async def viser_to_browser() -> tuple[int, str]:
        try:
            async for data in upstream:
                if isinstance(data, bytes):
                    await downstream.send_bytes(data)
                else:
                    await downstream.send_text(data)
        except websockets.ConnectionClosed:
            pass
        code = upstream.close_code
        return (code, upstream.close_reason or "") if code is not None else (_GOING_AWAY, "")

    up = asyncio.create_task(browser_to_viser())
    down = asyncio.create_task(viser_to_browser())
    done, pending = await asyncio.wait({up, down}, return_when=asyncio.FIRST_COMPLETED)
    for task in pending:
        task.cancel()
    await asyncio.gather(*pending, return_exceptions=True)
    finished = done.pop()
    try:
        code, reason = finished.result()
    except (WebSocketDisconnect, websockets.ConnectionClosed, RuntimeError):
        code, reason = _GOING_AWAY, ""
    if finished is up:
        await upstream.close(code=_upstream_code(code), reason=reason)
    elif downstream.application_state != WebSocketState.DISCONNECTED:
        with contextlib.suppress(RuntimeError, WebSocketDisconnect):
            await downstream.close(code=code, reason=reason)


_SHARE_MESSAGES = {"ShareUrlRequest", "ShareUrlDisconnect"}
_READ_ONLY_MESSAGES = {"ViewerCameraMessage"}
"""What a read-only viewer may send: where its own camera is, which changes nothing."""


def _message_type(data: bytes) -> str | None:
    try:
        message = msgspec.msgpack.decode(data)
    except msgspec.DecodeError:
        return None
    kind = message.get("type") if isinstance(message, dict) else None
    return kind if isinstance(kind, str) else None


def _passes(data: bytes) -> bool:
    """Everything but a request for a share tunnel, which would publish this session through
    viser's share service."""
    return _message_type(data) not in _SHARE_MESSAGES


def _passes_read_only(data: bytes) -> bool:
    return _message_type(data) in _READ_ONLY_MESSAGES


def _upstream_code(code: int) -> int:
    # Codes a client may not send (1005, 1006, 1015) become "going away".
    return code if code in (1000, 1001) or 3000 <= code < 5000 or 1007 <= code <= 1014 else 1001
