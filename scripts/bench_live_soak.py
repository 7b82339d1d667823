"""`scripts/bench-live --soak MINUTES [--attack]`: victims watched for a whole lesson while an
attacker tries every way to stall them.

A real `expertpid serve` (3D views on) holds 60 running sessions (the victims); each has a
telemetry client, 20 of them a 3D-view client too (viser's wire format, as a browser). With
`--attack`, a second client (its own process, its own address 127.0.0.2) runs each attack of
issue 14 in turn, again and again, for the whole soak:

- `csv`: a 33 MB CSV sent through a 3D view (refused by its declared size);
- `views`: 40 more 3D views (the instructor's read-only watch of 40 victims), each drawn;
- `downloads`: 20 downloads of a victim's `log.mcap` at once, again and again;
- `websockets`: 1,000 websockets opened and held (its share is 200; the rest are refused);
- `bodies`: PATCH bodies of 0.5 MB of nested JSON, 20 at a time;
- `stalled`: an upload through a 3D view that never completes (cut after the body timeout).

Printed: the tick's lateness p50 / p99 / max over the soak (the loop's own counters), the
deadlines missed, the victims' frames delivered / expected (telemetry and 3D views, counted
by the clients in whole seconds from the start), `/api/health` p50 / p99 / max (polled 5
times a second), the server's RSS at the start and the end, its CPU in cores, and what each
attack did.
"""

from __future__ import annotations

import asyncio
import base64
import json
import multiprocessing
import os
import socket
import time
from pathlib import Path
from typing import Any

import httpx
import msgspec
import numpy as np
import websockets
import zstandard

VICTIMS = 60
VIEWS = 20
RATE_HZ = 30.0
SUBPROTOCOL = "viser-v1.1.1"
ATTACK_S = 20.0  # each attack's turn
ATTACKS = ("csv", "views", "downloads", "websockets", "bodies", "stalled")


def rss_mb(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    return float("nan")


def children(pid: int) -> list[int]:
    """The server's child processes (the 3D views' host, the run-log builders)."""
    out: list[int] = []
    for task in Path(f"/proc/{pid}/task").iterdir():
        text = (task / "children").read_text().split()
        out.extend(int(c) for c in text)
    return out


def children_figures(pid: int) -> tuple[float, float]:
    """RSS [MB] and CPU time [s] of the server's children, summed (those gone are left out)."""
    from bench_live import _cpu_s

    rss, cpu = 0.0, 0.0
    for c in children(pid):
        try:
            rss, cpu = rss + rss_mb(c), cpu + _cpu_s(c)
        except OSError:
            continue
    return rss, cpu


def children_by_name(pid: int) -> dict[str, float]:
    """RSS [MB] of the server's children by process name (expertpid-views: the 3D views'
    host; expertpid-work: a run-log builder or a check's worker; python: multiprocessing's
    resource tracker)."""
    out: dict[str, float] = {}
    for c in children(pid):
        try:
            name = Path(f"/proc/{c}/comm").read_text().strip()
            out[name] = out.get(name, 0.0) + rss_mb(c)
        except OSError:
            continue
    return {k: round(v, 1) for k, v in sorted(out.items())}


def log_mb(server: Any) -> float:
    """What the victims' run logs hold in memory [MB]: the chunk each is filling (the full
    ones are in its log file on disk, app.live.runlog)."""
    from app.live.runlog import CHUNK_BYTES

    rows = [server.http.get(f"/api/sessions/{s}").json()["log"]["rows"] for s in server.sessions]
    return sum(CHUNK_BYTES for r in rows if int(r) > 0) / 2**20


# --- viser's wire format (what a browser sends and reads) ------------------------------------


def _encode(message: dict[str, Any]) -> bytes:
    return msgspec.msgpack.encode(message)


CAMERA = _encode({"type": "ViewerCameraMessage", "wxyz": (1.0, 0.0, 0.0, 0.0),
                  "position": (0.0, 0.0, 5.0), "fov": 1.0, "near": 0.01, "far": 100.0,
                  "image_height": 480, "image_width": 640, "look_at": (0.0, 0.0, 0.0),
                  "up_direction": (0.0, 0.0, 1.0)})  # fmt: skip


def _messages(raw: bytes) -> list[dict[str, Any]]:
    """The messages of one server -> client window (binary buffers left out)."""
    size, compressed = int.from_bytes(raw[:8], "little"), int.from_bytes(raw[8:16], "little")
    inner = msgspec.msgpack.decode(
        zstandard.ZstdDecompressor().decompress(raw[16 : 16 + compressed], size)
    )
    return list(inner["messages"])


async def _view(url: str, until: float, got: list[float] | None) -> str | None:
    """A 3D-view client until `until`; the arrival of each new UGV pose in `got`. Returns
    how it ended early (None: held to the end)."""
    try:
        async with websockets.connect(url, subprotocols=[SUBPROTOCOL], max_size=None,
                                      open_timeout=30) as ws:  # fmt: skip
            await ws.send(CAMERA)
            while (left := until - time.time()) > 0:
                try:
                    raw = await asyncio.wait_for(ws.recv(), left)
                except TimeoutError:
                    return None
                if got is None or not isinstance(raw, bytes):
                    continue
                now = time.time()
                for m in _messages(raw):
                    if m.get("type") == "SetPositionMessage" and m.get("name") == "/ugv":
                        got.append(now)
    except (OSError, websockets.WebSocketException, TimeoutError) as exc:
        return f"{type(exc).__name__}: {exc}"
    return None


async def _telemetry(url: str, until: float, got: list[float]) -> str | None:
    try:
        async with websockets.connect(url, max_size=2**20, open_timeout=30) as ws:
            while (left := until - time.time()) > 0:
                try:
                    text = await asyncio.wait_for(ws.recv(), left)
                except TimeoutError:
                    return None
                if json.loads(text)["type"] == "frame":
                    got.append(time.time())
    except (OSError, websockets.WebSocketException, TimeoutError) as exc:
        return f"{type(exc).__name__}: {exc}"
    return None


async def _health(url: str, until: float, took: list[float], at: list[float]) -> None:
    async with httpx.AsyncClient(base_url=url, timeout=30) as http:
        while time.time() < until:
            t = time.perf_counter()
            at.append(time.time())
            try:
                await http.get("/api/health")
                took.append(time.perf_counter() - t)
            except httpx.TransportError:
                took.append(float("inf"))
            await asyncio.sleep(0.2)


def _in_window(times: list[float], start: float, until: float) -> int:
    a = np.asarray(times)
    return int(np.count_nonzero((a >= start) & (a < until)))


def _clients(kind: str, url: str, sids: list[str], start: float, until: float, out: Any) -> None:
    """One process of the victims' clients (kind "telemetry", "view" or "health"): what they
    counted in out."""
    ws = url.replace("http://", "ws://")

    async def run() -> dict[str, Any]:
        if kind == "health":
            took: list[float] = []
            at: list[float] = []
            await _health(url, until, took, at)
            return {"health": took, "health_at": at}
        times: list[list[float]] = [[] for _ in sids]
        if kind == "telemetry":
            urls = [f"{ws}/api/sessions/{s}/telemetry" for s in sids]
            ends = await asyncio.gather(*[_telemetry(u, until, times[i])
                                          for i, u in enumerate(urls)])  # fmt: skip
        else:
            ends = await asyncio.gather(*[_view(f"{ws}/viser/{s}", until, times[i])
                                          for i, s in enumerate(sids)])  # fmt: skip
        every = np.concatenate([np.asarray(t) for t in times]) if times else np.zeros(0)
        per_second = np.histogram(every, bins=np.arange(start, until + 0.5, 1.0))[0]
        return {"delivered": sum(_in_window(t, start, until) for t in times),
                "per_second": per_second.tolist(),
                "cut": [e for e in ends if e is not None]}  # fmt: skip

    out.put((kind, asyncio.run(run())))


def _victims(url: str, sids: list[str], start: float, until: float) -> dict[str, Any]:
    """The victims' clients, each kind in processes of their own (two for telemetry), so that
    what they count is not their own interpreter's backlog."""
    ctx = multiprocessing.get_context("spawn")
    out = ctx.Queue()
    half = len(sids) // 2
    jobs = [("telemetry", sids[:half]), ("telemetry", sids[half:]), ("view", sids[:VIEWS]),
            ("health", [])]  # fmt: skip
    procs = [ctx.Process(target=_clients, args=(kind, url, group, start, until, out))
             for kind, group in jobs]  # fmt: skip
    for p in procs:
        p.start()
    got = [out.get(timeout=until - time.time() + 120) for _ in procs]
    for p in procs:
        p.join(30)
    tel = [r for kind, r in got if kind == "telemetry"]
    view = next(r for kind, r in got if kind == "view")
    health_r = next(r for kind, r in got if kind == "health")
    health = health_r["health"]
    seconds = until - start
    return {
        "telemetry_delivered": sum(r["delivered"] for r in tel),
        "telemetry_expected": round(len(sids) * RATE_HZ * seconds),
        "view_delivered": view["delivered"],
        "view_expected": round(min(VIEWS, len(sids)) * RATE_HZ * seconds),
        "cut": [c for r in [*tel, view] for c in r["cut"]],
        "health_at": list(zip(health_r["health_at"], health, strict=True)),
        "telemetry_per_second": np.sum([r["per_second"] for r in tel], axis=0).tolist(),
        "view_per_second": view["per_second"],
        "health_ms": {
            q: float(np.percentile(health, p)) * 1e3 if health else float("nan")
            for q, p in (("p50", 50), ("p99", 99), ("max", 100))
        },
    }


# --- the attacker (a process of its own, from 127.0.0.2) -------------------------------------


def _nested(depth: int = 40_000) -> bytes:
    """About 0.5 MB of nested JSON (valid, deep: the parser's work, refused as a setting)."""
    return b'{"scenario": ' + b'{"a": [' * (depth // 2) + b"1" + b"]}" * (depth // 2) + b"}"


def _upgrade(host: str, port: int, path: str) -> socket.socket | None:
    sock = socket.create_connection((host, port), timeout=30, source_address=("127.0.0.2", 0))
    key = base64.b64encode(os.urandom(16)).decode()
    sock.sendall(
        f"GET {path} HTTP/1.1\r\nHost: {host}:{port}\r\nUpgrade: websocket\r\n"
        f"Connection: Upgrade\r\nSec-WebSocket-Key: {key}\r\nSec-WebSocket-Version: 13\r\n\r\n"
        .encode()
    )  # fmt: skip
    head = sock.recv(4096)
    if head.startswith(b"HTTP/1.1 101"):
        return sock
    sock.close()
    return None


async def _gui_uuid(ws: Any, label: str) -> str:
    while True:
        raw = await asyncio.wait_for(ws.recv(), 30)
        if isinstance(raw, bytes):
            for m in _messages(raw):
                if str(m.get("type", "")).startswith("Gui") and (
                    m.get("props", {}).get("label") == label
                ):
                    return str(m["uuid"])


async def _upload(url: str, size: int, send: int, hold_s: float) -> str:
    """Declare an upload of `size` bytes through a 3D view, send `send` of them; how it
    ended."""
    try:
        async with websockets.connect(url, subprotocols=[SUBPROTOCOL], max_size=None,
                                      open_timeout=30) as ws:  # fmt: skip
            await ws.send(CAMERA)
            uuid = await _gui_uuid(ws, "Fit")  # an input of the view: viser buffers to any
            transfer = base64.b16encode(os.urandom(8)).decode()
            chunk = 512 * 1024
            count = max(1, -(-size // chunk))
            await ws.send(_encode({"type": "FileTransferStartUpload", "source_component_uuid": uuid,
                                   "transfer_uuid": transfer, "filename": "big.csv",
                                   "mime_type": "text/csv", "part_count": count,
                                   "size_bytes": size}))  # fmt: skip
            row = b"0,1.0,2.0\n" * (chunk // 10)
            for i in range(-(-send // chunk)):
                part = row[: min(chunk, send - i * chunk)]
                await ws.send(_encode({"type": "FileTransferPart", "source_component_uuid": uuid,
                                       "transfer_uuid": transfer, "part_index": i,
                                       "content": part}))  # fmt: skip
            end = time.time() + hold_s
            while time.time() < end:
                await asyncio.wait_for(ws.recv(), end - time.time())
            return "held"
    except TimeoutError:
        return "held"
    except websockets.ConnectionClosed as exc:
        return f"closed {exc.rcvd.code if exc.rcvd else '-'}"


async def _attack(kind: str, url: str, victims: list[str], own: str, until: float) -> str:
    ws = url.replace("http://", "ws://")
    host, port = "127.0.0.1", int(url.rsplit(":", 1)[1])
    transport = httpx.AsyncHTTPTransport(local_address="127.0.0.2")
    async with httpx.AsyncClient(base_url=url, transport=transport, timeout=60) as http:
        if kind == "csv":
            n, ends = 0, []
            while time.time() < until:
                ends.append(await _upload(f"{ws}/viser/{own}", 33_000_000, 0, 1.0))
                n += 1
            return f"{n} CSVs of 33 MB declared: {sorted(set(ends))}"
        if kind == "views":
            ends = await asyncio.gather(*[_view(f"{ws}/viser/{s}/watch", until, [])
                                          for s in victims[VIEWS : VIEWS + 40]])  # fmt: skip
            return f"40 watch views held, {sum(e is not None for e in ends)} cut"
        if kind == "downloads":
            served, codes = [0], set()

            async def one() -> None:
                while time.time() < until:
                    r = await http.get(f"/api/sessions/{victims[0]}/log.mcap")
                    codes.add(r.status_code)
                    served[0] += r.status_code == 200

            await asyncio.gather(*[one() for _ in range(20)])
            return f"{served[0]} MCAP downloads, 20 at once, answers {sorted(codes)}"
        if kind == "websockets":
            path = f"/api/sessions/{own}/telemetry"
            socks = await asyncio.to_thread(
                lambda: [_upgrade(host, port, path) for _ in range(1000)]
            )
            held = [s for s in socks if s is not None]
            await asyncio.sleep(max(0.0, until - time.time()))
            for s in held:
                s.close()
            return f"1,000 websockets: {len(held)} opened, {1000 - len(held)} refused"
        if kind == "bodies":
            body, codes, n = _nested(), set(), [0]
            headers = {"content-type": "application/json"}

            async def patch() -> None:
                while time.time() < until:
                    r = await http.patch(f"/api/sessions/{own}", content=body, headers=headers)
                    codes.add(r.status_code)
                    n[0] += 1

            await asyncio.gather(*[patch() for _ in range(20)])
            return f"{n[0]} PATCH bodies of {len(body) / 1e6:.2f} MB, answers {sorted(codes)}"
        if kind == "stalled":
            ends = []
            while time.time() < until:
                ends.append(await _upload(f"{ws}/viser/{own}", 900_000, 600_000,
                                          until - time.time()))  # fmt: skip
            return f"{len(ends)} stalled uploads: {sorted(set(ends))}"
    raise ValueError(kind)


def attacker(url: str, victims: list[str], until: float, out: Any) -> None:
    """Each attack in turn, ATTACK_S each, until `until` (in a process of its own)."""

    async def run() -> None:
        transport = httpx.AsyncHTTPTransport(local_address="127.0.0.2")
        async with httpx.AsyncClient(base_url=url, transport=transport, timeout=60) as http:
            own = (await http.post("/api/sessions", json={"scenario": "circle"})).json()["id"]
            await http.post(f"/api/sessions/{own}/start")
            await http.get(f"/viser/{own}/")  # its view started
        i = 0
        while (now := time.time()) < until - 1.0:
            kind = ATTACKS[i % len(ATTACKS)]
            try:
                done = await _attack(kind, url, victims, own, min(until, now + ATTACK_S))
            except Exception as exc:  # an attack that fails is reported, the next one runs
                done = f"failed: {type(exc).__name__}: {exc}"[:200]
            out.put((kind, now, time.time(), done))
            i += 1

    asyncio.run(run())


# --- the soak --------------------------------------------------------------------------------


def soak(server: Any, minutes: float, attack: bool) -> dict[str, Any]:
    """60 victims watched for `minutes` (optionally under attack): the figures."""
    server.grow(VICTIMS)
    for sid in server.sessions[:VIEWS]:
        server.http.get(f"/viser/{sid}/").raise_for_status()  # their views started
    time.sleep(3.0)
    start = time.time() + 15.0  # the clients' processes started and connected by then
    until = start + minutes * 60.0
    reports: Any = None
    proc = None
    if attack:
        ctx = multiprocessing.get_context("spawn")
        reports = ctx.Queue()
        proc = ctx.Process(target=attacker, args=(server.url, server.sessions, until, reports))
        proc.start()
    rss0, log0, cpu0 = rss_mb(server.proc.pid), log_mb(server), None
    kids0: tuple[float, float] | None = None
    named0: dict[str, float] = {}
    from bench_live import _cpu_s

    def cpu_at_start() -> None:
        nonlocal cpu0, kids0
        time.sleep(max(0.0, start - time.time()))
        cpu0 = _cpu_s(server.proc.pid)
        kids0 = children_figures(server.proc.pid)
        named0.update(children_by_name(server.proc.pid))

    import threading

    at_start = threading.Thread(target=cpu_at_start)
    at_start.start()
    out = _victims(server.url, server.sessions, start, until)
    at_start.join()
    assert cpu0 is not None and kids0 is not None
    kids = children_figures(server.proc.pid)
    named = children_by_name(server.proc.pid)
    cpu = (_cpu_s(server.proc.pid) - cpu0) / (time.time() - start)
    kids_cpu = max(0.0, kids[1] - kids0[1]) / (time.time() - start)
    stats = server.http.get("/api/live/stats", params={"window_s": minutes * 60.0}).json()
    attacks: list[Any] = []
    if proc is not None:
        proc.join(60)
        if proc.is_alive():
            proc.terminate()
        while not reports.empty():
            attacks.append(reports.get())
    per_attack = by_attack(out, attacks, start)
    return {**out, "minutes": minutes, "attack": attack, "lateness_ms": stats["lateness_ms"],
            "ticks": stats["window"]["ticks"], "missed": stats["window"]["missed"],
            "rss_mb_start": rss0, "rss_mb_end": rss_mb(server.proc.pid), "cpu_cores": cpu,
            "log_mb_start": log0, "log_mb_end": log_mb(server),
            "children_rss_mb_start": kids0[0], "children_rss_mb_end": kids[0],
            "children_rss_mb_by_name_start": named0, "children_rss_mb_by_name_end": named,
            "children_cpu_cores": kids_cpu,
            "publisher": stats["publisher"], "downloads": stats["downloads"], "gc": stats["gc"],
            "load_average_1min": os.getloadavg()[0],
            "attacks": [f"{kind}: {done}" for kind, _, _, done in attacks],
            "by_attack": per_attack}  # fmt: skip


def by_attack(out: dict[str, Any], attacks: list[Any], start: float) -> dict[str, Any]:
    """For each kind of attack, over the seconds of its turns: /api/health p50 / p99 [ms]
    and the victims' telemetry and 3D-view frames delivered / expected (whole seconds)."""
    tel = np.asarray(out["telemetry_per_second"])
    view = np.asarray(out["view_per_second"])
    health = np.asarray(out["health_at"]).reshape(-1, 2)
    result: dict[str, Any] = {}
    for kind in ATTACKS:
        seconds = np.zeros(len(tel), bool)
        in_turn = np.zeros(len(health), bool)
        for k, t0, t1, _ in attacks:
            if k == kind:
                seconds[max(0, int(np.ceil(t0 - start))) : max(0, int(t1 - start))] = True
                in_turn |= (health[:, 0] >= t0) & (health[:, 0] < t1)
        n = int(seconds.sum())
        if n == 0:
            continue
        took = health[in_turn, 1] * 1e3
        result[kind] = {
            "seconds": n,
            "telemetry_pct": 100.0 * tel[seconds].sum() / (VICTIMS * RATE_HZ * n),
            "view_pct": 100.0 * view[seconds].sum() / (VIEWS * RATE_HZ * n),
            "health_p50_ms": float(np.percentile(took, 50)) if len(took) else float("nan"),
            "health_p99_ms": float(np.percentile(took, 99)) if len(took) else float("nan"),
        }
    return result


def print_soak(r: dict[str, Any]) -> None:
    la, h = r["lateness_ms"], r["health_ms"]
    tel = 100.0 * r["telemetry_delivered"] / max(1, r["telemetry_expected"])
    view = 100.0 * r["view_delivered"] / max(1, r["view_expected"])
    print(
        f"soak {r['minutes']:g} min, {VICTIMS} sessions ({VIEWS} with a 3D view), "
        f"{'under attack' if r['attack'] else 'no attacker'}:"
    )
    print(
        f"  tick lateness p50 {la['p50']:.3f} / p99 {la['p99']:.3f} / max {la['max']:.1f} ms "
        f"over {r['ticks']} ticks, {r['missed']} deadlines missed"
    )
    print(
        f"  telemetry frames {r['telemetry_delivered']} / {r['telemetry_expected']} "
        f"({tel:.2f} %); 3D-view frames {r['view_delivered']} / {r['view_expected']} "
        f"({view:.2f} %); sockets cut: {len(r['cut'])} {r['cut'][:3]}"
    )
    print(f"  /api/health p50 {h['p50']:.1f} / p99 {h['p99']:.1f} / max {h['max']:.1f} ms")
    print(
        f"  server RSS {r['rss_mb_start']:.0f} -> {r['rss_mb_end']:.0f} MB, CPU "
        f"{r['cpu_cores']:.2f} cores; machine load {r['load_average_1min']:.1f}"
    )
    grown = r["rss_mb_end"] - r["rss_mb_start"]
    logs = r["log_mb_end"] - r["log_mb_start"]
    print(
        f"  of the RSS growth ({grown:.0f} MB), the victims' run logs in memory {logs:.0f} MB "
        f"({r['log_mb_start']:.0f} -> {r['log_mb_end']:.0f} MB: the chunk each is filling), "
        f"the rest {grown - logs:.0f} MB"
    )
    print(
        f"  child processes (3D views' host, run-log builders): RSS "
        f"{r['children_rss_mb_start']:.0f} -> {r['children_rss_mb_end']:.0f} MB, CPU "
        f"{r['children_cpu_cores']:.2f} cores; by process, MB: "
        f"{r['children_rss_mb_by_name_start']} -> {r['children_rss_mb_by_name_end']}"
    )
    print(f"  publisher {r['publisher']}; downloads {r['downloads']}")
    g = r["gc"]
    print(
        "  garbage collections (generations 0 / 1 / 2): "
        + ", ".join(
            f"{int(n)} x, max {m:.1f} ms"
            for n, m in zip(g["collections"], g["max_ms"], strict=True)
        )
        + f"; {sum(g['total_ms']) / 1e3:.1f} s in all"
    )
    for a in r["attacks"]:
        print(f"  attack {a}")
    for kind, f in r["by_attack"].items():
        print(
            f"  during {kind} ({f['seconds']} s): telemetry {f['telemetry_pct']:.1f} %, 3D views "
            f"{f['view_pct']:.1f} %, /api/health p50 {f['health_p50_ms']:.0f} / p99 "
            f"{f['health_p99_ms']:.0f} ms"
        )
