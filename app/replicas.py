"""Several replicas of the app behind nginx, on one shared PostgreSQL.

nginx picks a replica by hashing a key (nginx/expertpid.conf.template): a session's id in
the path (`/api/sessions/{id}/...`, `/viser/{id}/...`), a tuning job's id (`/api/tune/{id}`),
the session id in the body of an exercise check; anything else (creating a session or a
job, the page, the library) by the browser's client cookie, else its address. With every
replica up, nginx's `hash` (not `consistent`) sends key K to replica

    ((crc32(K) >> 16) & 0x7fff) % N        (Cache::Memcached's formula, weight 1 each)

so a replica makes the ids of what it holds such that they hash to itself (`make_id`):
every later request and websocket about that session lands where it lives. Creation is
balanced by the clients' random cookie ids, and one client's sessions are made on one
replica, so its quota is exact.

What is per replica and not shared: the live sessions and tuning jobs (in memory), the rate
buckets and quotas per address, EXPERTPID_MAX_SESSIONS and EXPERTPID_TUNE_MAX_JOBS, the
exercise results (kept where the check ran). The instructor's lists (`GET /api/sessions`,
`GET /api/exercises/results`) ask every other replica (`peer_items`) and show them all.
"""

from __future__ import annotations

import json
import secrets
import urllib.error
import urllib.request
import zlib
from collections.abc import Callable
from typing import Any

from anyio import create_task_group, to_thread
from fastapi import Request, Response

from app.settings import Settings

__all__ = [
    "LOCAL_HEADER",
    "check_settings",
    "make_id",
    "peer_items",
    "render_nginx_conf",
    "upstream_index",
]

LOCAL_HEADER = "X-Expertpid-Local"
"""Sent by a replica asking its peers: answer with what you hold only (no asking further)."""
MISSING_HEADER = "X-Expertpid-Replicas-Missing"
PEER_TIMEOUT_S = 3.0
MAX_PEER_BYTES = 16 << 20


def upstream_index(key: str, replicas: int) -> int:
    """The replica (from 0, in the order of nginx's upstream block) that nginx's `hash KEY`
    picks when every replica is up, each of weight 1."""
    if replicas <= 1:
        return 0
    h = (zlib.crc32(key.encode("utf-8")) >> 16) & 0x7FFF
    return h % replicas


def make_id(settings: Settings, nbytes: int = 12) -> Callable[[], str]:
    """A maker of ids (url-safe, random) that nginx routes to this replica; plain random ids
    when the server is alone."""
    n = len(settings.replica_urls)
    me = settings.replica_index
    if n <= 1:
        return lambda: secrets.token_urlsafe(nbytes)

    def new_id() -> str:
        while True:  # N tries on average
            candidate = secrets.token_urlsafe(nbytes)
            if upstream_index(candidate, n) == me:
                return candidate

    return new_id


def check_settings(settings: Settings) -> list[str]:
    """Problems of the replica settings, each naming its variable (empty: fine)."""
    problems = []
    n = len(settings.replica_urls)
    if n and settings.replica_index >= n:
        problems.append(
            f"EXPERTPID_REPLICA_INDEX: {settings.replica_index} is not a place in "
            f"EXPERTPID_REPLICA_URLS ({n} replicas: 0 to {n - 1})"
        )
    if n > 1 and settings.client_secret is None:
        problems.append(
            "EXPERTPID_CLIENT_SECRET: must be set, the same on every replica, when "
            "EXPERTPID_REPLICA_URLS names several (each would sign client ids with its own)"
        )
    return problems


def _peers(settings: Settings) -> list[str]:
    return [u for i, u in enumerate(settings.replica_urls) if i != settings.replica_index]


def _fetch(url: str, headers: dict[str, str]) -> list[dict[str, Any]]:
    req = urllib.request.Request(url, headers=headers)
    with urllib.request.urlopen(req, timeout=PEER_TIMEOUT_S) as answer:
        data = answer.read(MAX_PEER_BYTES + 1)
    if len(data) > MAX_PEER_BYTES:
        raise ValueError("answer too large")
    items = json.loads(data)["items"]
    if not isinstance(items, list):
        raise ValueError("no list of items")
    return items


async def peer_items(request: Request, response: Response, path: str) -> list[dict[str, Any]]:
    """The `items` of GET `path` on every other replica, asked at once (in worker threads),
    with this request's Authorization. A replica that does not answer in time is left out
    and named in the X-Expertpid-Replicas-Missing header. Nothing when this server is alone
    or is itself being asked by a peer."""
    settings: Settings = request.app.state.settings
    peers = _peers(settings)
    if not peers or request.headers.get(LOCAL_HEADER):
        return []
    headers = {LOCAL_HEADER: "1", "Accept": "application/json"}
    if "authorization" in request.headers:
        headers["Authorization"] = request.headers["authorization"]
    found: dict[str, list[dict[str, Any]]] = {}
    missing: list[str] = []

    async def ask(base: str) -> None:
        try:
            found[base] = await to_thread.run_sync(_fetch, base + path, headers)
        except (OSError, ValueError, KeyError, TypeError, urllib.error.URLError):
            missing.append(base)

    async with create_task_group() as tg:
        for base in peers:
            tg.start_soon(ask, base)
    if missing:
        response.headers[MISSING_HEADER] = ", ".join(sorted(missing))
    return [item for base in peers for item in found.get(base, [])]


def render_nginx_conf(template: str, listen: str, servers: list[str]) -> str:
    """nginx/expertpid.conf.template with its two variables filled in, as the nginx image's
    envsubst fills them in compose: where nginx listens, and the replicas' addresses
    (host:port) in the order of their EXPERTPID_REPLICA_INDEX."""
    lines = " ".join(f"server {s} max_fails=0;" for s in servers)
    return template.replace("${EXPERTPID_NGINX_LISTEN}", listen).replace(
        "${EXPERTPID_REPLICA_SERVERS}", lines
    )
