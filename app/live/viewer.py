"""Each session's 3D view through the app's own port: `viewer_router(get_view)`.

GET /viser/{session_id}/ serves viser's browser client (one offline file from the installed
viser package); the client derives its websocket address from the page's, without the
trailing slash, so WS /viser/{session_id} is proxied to that session's own viser server, with
the client's `viser-v<version>` subprotocol passed through, frames copied both ways, and
either side's close passed on to the other. One port is then enough behind a reverse proxy.
The proxy drops a browser's requests for a viser share tunnel.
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

    async def proxy(websocket: WebSocket, session_id: str) -> None:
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
            await _pump(websocket, upstream)

    # The client connects to the page's address less its trailing slash; accept both.
    router.add_api_websocket_route("/{session_id}", proxy)
    router.add_api_websocket_route("/{session_id}/", proxy)
    return router


async def _pump(downstream: WebSocket, upstream: ClientConnection) -> None:
    """Copy frames both ways until one side closes, then close the other with its code."""

    async def browser_to_viser() -> tuple[int, str]:
        while True:
            message = await downstream.receive()
            if message["type"] == "websocket.disconnect":
                return int(message.get("code", _NORMAL_CLOSE)), ""
            data = message.get("bytes")
            if data is not None and _is_share_request(data):
                continue
            await upstream.send(data if data is not None else message.get("text", ""))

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


def _is_share_request(data: bytes) -> bool:
    """Whether a browser's message asks viser to open (or close) a share tunnel, which would
    publish this session through viser's share service: the proxy does not pass those on."""
    try:
        message = msgspec.msgpack.decode(data)
    except msgspec.DecodeError:
        return False
    return isinstance(message, dict) and message.get("type") in _SHARE_MESSAGES


def _upstream_code(code: int) -> int:
    # Codes a client may not send (1005, 1006, 1015) become "going away".
    return code if code in (1000, 1001) or 3000 <= code < 5000 or 1007 <= code <= 1014 else 1001
