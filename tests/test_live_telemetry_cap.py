"""The telemetry sockets' cap per session holds while upgrades arrive faster than they are
accepted: a socket is counted from its check, not from after its accept (which awaits)."""

from __future__ import annotations

import asyncio
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

import pytest
from live_support import LiveServer
from starlette.websockets import WebSocket
from websockets.exceptions import InvalidStatus
from websockets.sync.client import connect


def test_a_socket_counts_against_its_session_while_its_upgrade_is_accepted() -> None:
    from app.live.telemetry import TelemetryHub

    hub = TelemetryHub(asyncio.new_event_loop(), 5.0, lambda _sid, _n: None)
    with hub.accepting("s"):
        assert (hub.count("s"), hub.count("t")) == (1, 0)
        with hub.accepting("s"):
            assert hub.count("s") == 2
        assert hub.count("s") == 1
    assert hub.count("s") == 0
    with pytest.raises(RuntimeError), hub.accepting("s"):  # an accept that fails
        raise RuntimeError("the client left")
    assert hub.count("s") == 0


@pytest.mark.slow
def test_upgrades_that_arrive_while_others_are_accepted_cannot_pass_the_cap(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    accept = WebSocket.accept

    async def slow_accept(self: WebSocket, *args: Any, **kwargs: Any) -> None:
        await asyncio.sleep(0.5)  # as on a loaded machine: others arrive meanwhile
        await accept(self, *args, **kwargs)

    monkeypatch.setattr(WebSocket, "accept", slow_accept)
    with LiveServer(tmp_path, max_clients_per_session=2) as srv, srv.client() as http:
        sid = http.post("/api/sessions").json()["id"]
        url = f"{srv.ws_url}/api/sessions/{sid}/telemetry"
        opened: list[Any] = []

        def one(_: int) -> int:
            try:
                ws = connect(url, open_timeout=20)
            except InvalidStatus as exc:
                return int(exc.response.status_code)
            opened.append(ws)
            return 101

        try:
            with ThreadPoolExecutor(8) as pool:
                answers = sorted(pool.map(one, range(8)))
        finally:
            for ws in opened:
                ws.close()
        assert answers == [101, 101] + [429] * 6
