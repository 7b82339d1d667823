"""app/protocol.py subclasses uvicorn's h11 protocol and reads names uvicorn does not promise
to keep. pyproject.toml bounds uvicorn to the versions this was tested with; this test is
what to run before raising the bound: it serves one real request through a subclass of the
same class and says which of those names the installed uvicorn no longer has."""

from __future__ import annotations

import asyncio
import socket
import threading
from importlib.metadata import version
from typing import Any

import uvicorn
from uvicorn.protocols.http.h11_impl import H11Protocol

METHODS = ("connection_made", "connection_lost", "data_received", "on_response_complete")
"""H11Protocol's methods app/protocol.py overrides (and calls through super())."""
PROTOCOL_ATTRIBUTES = ("connections", "conn", "cycle", "loop", "transport")
"""What app/protocol.py reads on the protocol object."""
CYCLE_ATTRIBUTES = ("response_started", "response_complete", "disconnected", "message_event")
"""What it reads and sets on the request's cycle (message_event wakes the app's receive())."""
CONN_ATTRIBUTES = ("their_state", "trailing_data")
"""What it reads of the h11 connection."""


async def _hello(scope: dict[str, Any], receive: Any, send: Any) -> None:
    if scope["type"] != "http":
        return
    await send({"type": "http.response.start", "status": 200, "headers": []})
    await send({"type": "http.response.body", "body": b"ok"})


def _missing_names() -> list[str]:
    """The names app/protocol.py needs that a real request through uvicorn's H11Protocol
    does not have."""
    seen: list[str] = []
    missing = [f"H11Protocol.{m}" for m in METHODS if not callable(getattr(H11Protocol, m, None))]

    class Probe(H11Protocol):  # type: ignore[misc]
        def on_response_complete(self) -> None:
            for name in PROTOCOL_ATTRIBUTES:
                if not hasattr(self, name):
                    missing.append(f"H11Protocol().{name}")
            cycle = getattr(self, "cycle", None)
            for name in CYCLE_ATTRIBUTES:
                if not hasattr(cycle, name):
                    missing.append(f"RequestResponseCycle().{name}")
            conn = getattr(self, "conn", None)
            for name in CONN_ATTRIBUTES:
                if not hasattr(conn, name):
                    missing.append(f"h11.Connection().{name}")
            seen.append("response")
            super().on_response_complete()

    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]
    config = uvicorn.Config(_hello, host="127.0.0.1", port=port, http=Probe, log_level="warning",
                            lifespan="off")  # fmt: skip
    server = uvicorn.Server(config)
    thread = threading.Thread(target=lambda: asyncio.run(server.serve()), daemon=True)
    thread.start()
    try:
        for _ in range(500):
            if server.started:
                break
            threading.Event().wait(0.01)
        assert server.started, "uvicorn did not start"
        with socket.create_connection(("127.0.0.1", port), timeout=5) as s:
            s.sendall(b"GET / HTTP/1.1\r\nHost: x\r\nConnection: close\r\n\r\n")
            answer = b""
            while chunk := s.recv(4096):
                answer += chunk
        assert answer.startswith(b"HTTP/1.1 200"), answer[:100]
    finally:
        server.should_exit = True
        thread.join(10)
    assert seen, "the request's response never completed through the protocol"
    return missing


def test_uvicorn_still_has_the_private_names_app_protocol_uses() -> None:
    missing = _missing_names()
    assert not missing, (
        f"uvicorn {version('uvicorn')} no longer has what app/protocol.py's connection guard "
        f"relies on: {', '.join(missing)}. Adapt app/protocol.py to this uvicorn, or keep "
        "pyproject.toml's upper bound on uvicorn below this version."
    )


def test_uvicorn_is_bounded_above_in_pyproject() -> None:
    import tomllib
    from pathlib import Path

    from packaging.requirements import Requirement

    meta = tomllib.loads((Path(__file__).resolve().parent.parent / "pyproject.toml").read_text())
    (req,) = [Requirement(r) for r in meta["project"]["dependencies"] if r.startswith("uvicorn")]
    assert any(s.operator in ("<", "<=", "==", "~=") for s in req.specifier), (
        f"{req}: app/protocol.py uses uvicorn's private names, so uvicorn needs an upper bound"
    )
    assert req.specifier.contains(version("uvicorn")), (
        f"the installed uvicorn {version('uvicorn')} is outside {req}"
    )
