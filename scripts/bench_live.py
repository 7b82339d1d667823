"""`scripts/bench-live`: the live side measured against a real `expertpid serve` process.

For each control period (default 20 ms and 10 ms) and each number of running sessions
(1, 10, 60): the loop's tick lateness p50 / p99 / max over a window, and the server's CPU in
cores (from /proc). Then telemetry: one websocket client per session, 60 sessions, at the
default 30 Hz for 20 s: frames delivered against expected, and the latency (receipt minus
the frame's `wall` time stamp, same machine) p50 / p99. Not a test: figures for docs/live.md.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import websockets

CLK_TCK = os.sysconf("SC_CLK_TCK")


def _cpu_s(pid: int) -> float:
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / CLK_TCK  # utime + stime


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port: int = s.getsockname()[1]
        return port


class Server:
    def __init__(self, dt_s: float, data: Path, **env_extra: str) -> None:
        self.port = _free_port()
        env = {k: v for k, v in os.environ.items() if not k.startswith("EXPERTPID_")}
        env.update(
            EXPERTPID_LIVE_DT_S=str(dt_s), EXPERTPID_MAX_SESSIONS="64",
            EXPERTPID_SCENE_VIEW="false", EXPERTPID_SESSION_IDLE_S="3600",
            EXPERTPID_LOG_LEVEL="warning", EXPERTPID_DB_URL=f"sqlite:///{data / 'bench.db'}",
        )  # fmt: skip
        env.update(env_extra)
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "app.cli", "serve", "--port", str(self.port)], env=env
        )
        self.url = f"http://127.0.0.1:{self.port}"
        token = env_extra.get("EXPERTPID_INSTRUCTOR_TOKEN")
        headers = {"Authorization": f"Bearer {token}"} if token else {}
        self.http = httpx.Client(base_url=self.url, timeout=30, headers=headers)
        deadline = time.monotonic() + 120
        while True:
            try:
                if self.http.get("/api/health").status_code == 200:
                    break
            except httpx.TransportError:
                pass
            if time.monotonic() > deadline or self.proc.poll() is not None:
                raise SystemExit("bench-live: the server did not start")
            time.sleep(0.2)
        self.sessions: list[str] = []

    def grow(self, n: int) -> None:
        while len(self.sessions) < n:
            seed = len(self.sessions)
            r = self.http.post("/api/sessions", json={"scenario": "random", "seed": seed})
            r.raise_for_status()
            sid = r.json()["id"]
            self.http.post(f"/api/sessions/{sid}/start").raise_for_status()
            self.sessions.append(sid)

    def window(self, seconds: float) -> dict[str, Any]:
        cpu0, t0 = _cpu_s(self.proc.pid), time.monotonic()
        time.sleep(seconds)
        cpu1, t1 = _cpu_s(self.proc.pid), time.monotonic()
        stats: dict[str, Any] = self.http.get(
            "/api/live/stats", params={"window_s": seconds}
        ).json()
        stats["cpu_cores"] = (cpu1 - cpu0) / (t1 - t0)
        stats["load_average_1min"] = os.getloadavg()[0]
        return stats

    def stop(self) -> None:
        self.http.close()
        self.proc.terminate()
        self.proc.wait(30)


async def _watch(url: str, until: float, got: list[float], lat: list[float]) -> None:
    async with websockets.connect(url, max_size=2**20) as ws:
        while (left := until - time.time()) > 0:
            try:
                text = await asyncio.wait_for(ws.recv(), left)
            except TimeoutError:
                break
            now = time.time()
            msg = json.loads(text)
            if msg["type"] == "frame":
                got.append(now)
                lat.append(now - msg["wall"])


def telemetry(server: Server, seconds: float, rate_hz: float) -> dict[str, Any]:
    ws_base = server.url.replace("http://", "ws://")
    got: list[float] = []
    lat: list[float] = []

    async def run() -> dict[str, Any]:
        start = time.time() + 2.0  # connected by then; frames counted from here
        until = start + seconds
        tasks = [
            asyncio.create_task(_watch(f"{ws_base}/api/sessions/{sid}/telemetry", until, got, lat))
            for sid in server.sessions
        ]
        await asyncio.sleep(start - time.time())
        cpu0 = _cpu_s(server.proc.pid)
        await asyncio.gather(*tasks)
        cpu = (_cpu_s(server.proc.pid) - cpu0) / (time.time() - start)
        return {"start": start, "until": until, "cpu_cores": cpu}

    before = server.http.get("/api/live/stats").json()
    out = asyncio.run(run())
    after = server.http.get("/api/live/stats").json()
    at = np.array(got)
    lats = np.array(lat)[(at >= out["start"]) & (at < out["until"])]
    delivered = len(lats)
    expected = round(len(server.sessions) * rate_hz * seconds)
    return {
        "clients": len(server.sessions),
        "seconds": seconds,
        "rate_hz": rate_hz,
        "frames_delivered": delivered,
        "frames_expected": expected,
        "delivered_pct": 100.0 * delivered / expected,
        "latency_ms": {
            "p50": float(np.percentile(lats, 50)) * 1e3,
            "p99": float(np.percentile(lats, 99)) * 1e3,
            "max": float(lats.max()) * 1e3,
        },
        "server_cpu_cores": out["cpu_cores"],
        "load_average_1min": os.getloadavg()[0],
        # why frames are missing: ticks the loop missed, frames the server dropped for slow
        # clients (around the whole run, connecting included)
        "ticks_missed": after["missed"] - before["missed"],
        "frames_dropped": after["telemetry"]["frames_dropped"]
        - before["telemetry"]["frames_dropped"],
    }


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="bench-live", description=__doc__)
    p.add_argument("--sessions", default="1,10,60", help="numbers of running sessions")
    p.add_argument("--periods", default="0.02,0.01", help="control periods [s]")
    p.add_argument("--window", type=float, default=10.0, help="seconds measured per point")
    p.add_argument("--telemetry-seconds", type=float, default=20.0)
    p.add_argument("--json", action="store_true")
    p.add_argument(
        "--soak",
        type=float,
        metavar="MINUTES",
        help="instead: 60 sessions (20 with a 3D view) watched for MINUTES",
    )
    p.add_argument(
        "--attack",
        action="store_true",
        help="with --soak: an attacker runs each attack of issue 14 in turn",
    )
    args = p.parse_args(argv)
    if args.soak is not None:
        return _soak(args.soak, args.attack, args.json)
    counts = [int(v) for v in args.sessions.split(",")]
    report: dict[str, Any] = {"ticks": [], "telemetry": None}
    with tempfile.TemporaryDirectory(prefix="bench-live-") as tmp:
        for dt in (float(v) for v in args.periods.split(",")):
            server = Server(dt, Path(tmp))
            try:
                for n in counts:
                    server.grow(n)
                    time.sleep(1.0)  # settle
                    st = server.window(args.window)
                    point = {"period_ms": dt * 1e3, "sessions": n, **st}
                    report["ticks"].append(point)
                    if not args.json:
                        la = st["lateness_ms"]
                        print(f"{1 / dt:5.0f} Hz {n:3d} sessions: lateness p50 {la['p50']:.3f} "
                              f"p99 {la['p99']:.3f} max {la['max']:.3f} ms; tick p99 "
                              f"{st['duration_ms']['p99']:.3f} ms; missed {st['missed']}; "
                              f"cpu {st['cpu_cores']:.3f} cores; machine load "
                              f"{st['load_average_1min']:.1f}", flush=True)  # fmt: skip
                if dt == 0.02 and max(counts) == len(server.sessions):
                    t = telemetry(server, args.telemetry_seconds, 30.0)
                    report["telemetry"] = t
                    if not args.json:
                        print(f"telemetry {t['clients']} clients x {t['rate_hz']:g} Hz x "
                              f"{t['seconds']:g} s: {t['frames_delivered']} of "
                              f"{t['frames_expected']} frames ({t['delivered_pct']:.2f} %), "
                              f"latency p50 {t['latency_ms']['p50']:.2f} p99 "
                              f"{t['latency_ms']['p99']:.2f} max {t['latency_ms']['max']:.2f} "
                              f"ms; server cpu {t['server_cpu_cores']:.3f} cores; machine load "
                              f"{t['load_average_1min']:.1f}; ticks missed {t['ticks_missed']}, "
                              f"frames dropped for slow clients {t['frames_dropped']}",
                              flush=True)  # fmt: skip
            finally:
                server.stop()
    if args.json:
        print(json.dumps(report, indent=2))
    return 0


def passed_on(*names: str) -> dict[str, str]:
    """Settings of the environment passed on to the server (the others are the bench's)."""
    return {n: os.environ[n] for n in names if n in os.environ}


def _soak(minutes: float, attack: bool, as_json: bool) -> int:
    from bench_live_soak import print_soak, soak

    with tempfile.TemporaryDirectory(prefix="bench-live-") as tmp:
        # The victims' sessions are made with the instructor's token (exempt from the
        # per-client quotas: the 60 sessions stand for 60 students); the attacker has none.
        server = Server(0.02, Path(tmp), EXPERTPID_SCENE_VIEW="true",
                        EXPERTPID_MAX_SESSIONS="128",
                        EXPERTPID_INSTRUCTOR_TOKEN="bench-live-instructor",
                        **passed_on("EXPERTPID_VIEW_PROCESS"))  # fmt: skip
        try:
            report = soak(server, minutes, attack)
        finally:
            server.stop()
    if as_json:
        print(json.dumps(report, indent=2))
    else:
        print_soak(report)
    return 0


if __name__ == "__main__":
    sys.exit(main())
