"""The library through a real `expertpid serve` (uvicorn) process on a free port: a round trip
of CRUD, preconditions, import and export over HTTP; the body limit on a chunked upload; the
default data directory; and the crash test: SIGKILL during a burst of writes, then every
acknowledged write is found after a restart on the same database."""

from __future__ import annotations

import json
import sqlite3
import threading
from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest
from library_support import ServerProcess, db_url, server_factory  # noqa: F401  (fixtures)

import kb

pytestmark = pytest.mark.slow


def table1() -> dict:
    return kb.default_document().model_dump(mode="json")


def start(servers: list[ServerProcess], url: str | None, cwd: Path, **env: str) -> ServerProcess:
    server = ServerProcess(url, cwd, env).start()
    servers.append(server)
    return server


def test_round_trip_through_a_real_server(
    server_factory: list[ServerProcess],  # noqa: F811
    db_url: str,  # noqa: F811
    tmp_path: Path,
) -> None:
    server = start(server_factory, db_url, tmp_path)
    with httpx.Client(base_url=server.base_url, timeout=30) as c:
        assert c.get("/api/health").json()["status"] == "ok"
        got = c.get("/api/kbs/default")
        body = got.json()
        body["rules"][0][0]["linear"]["kp"] = 0.2
        assert c.put("/api/kbs/default", json=body).status_code == 428
        put = c.put("/api/kbs/default", json=body, headers={"If-Match": got.headers["etag"]})
        assert put.status_code == 200 and put.json()["version"] == 2
        stale = c.put("/api/kbs/default", json=body, headers={"If-Match": got.headers["etag"]})
        assert stale.status_code == 412
        exported = c.get("/api/kbs/default/export")
        imported = c.post(
            "/api/kbs/import",
            content=exported.content,
            headers={"content-type": "application/json"},
        )
        assert imported.status_code == 201
        assert c.get(imported.headers["location"] + "/export").content == exported.content
        restored = c.post(
            "/api/kbs/default/versions/1/restore", headers={"If-Match": put.headers["etag"]}
        )
        assert restored.json()["rules"] == table1()["rules"]
        gone = c.delete(
            imported.headers["location"], headers={"If-Match": imported.headers["etag"]}
        )
        assert gone.status_code == 204
        assert [i["id"] for i in c.get("/api/kbs").json()["items"]] == ["default"]
        bad = c.post(
            "/api/kbs",
            content=json.dumps(table1()).replace("0.18", "NaN"),
            headers={"content-type": "application/json"},
        )
        assert bad.status_code == 422 and "must be a finite number" in bad.text
    server.stop()


def test_of_concurrent_writers_with_the_same_etag_exactly_one_wins(
    server_factory: list[ServerProcess],  # noqa: F811
    db_url: str,  # noqa: F811
    tmp_path: Path,
) -> None:
    server = start(server_factory, db_url, tmp_path)
    writers = 8
    etag = httpx.get(server.base_url + "/api/kbs/default").headers["etag"]
    ready = threading.Barrier(writers)
    statuses: list[int] = []

    def write(i: int) -> None:
        with httpx.Client(base_url=server.base_url, timeout=30) as c:
            body = {**table1(), "notes": f"writer {i}"}
            ready.wait()
            r = c.put("/api/kbs/default", json=body, headers={"If-Match": etag})
            statuses.append(r.status_code)

    threads = [threading.Thread(target=write, args=(i,)) for i in range(writers)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert sorted(statuses) == [200] + [412] * (writers - 1)
    history = httpx.get(server.base_url + "/api/kbs/default/versions").json()["items"]
    assert [v["version"] for v in history] == [1, 2]
    server.stop()


def test_a_chunked_body_over_the_limit_is_refused(
    server_factory: list[ServerProcess],  # noqa: F811
    tmp_path: Path,
) -> None:
    server = start(
        server_factory,
        f"sqlite:///{tmp_path / 'kb.db'}",
        tmp_path,
        EXPERTPID_MAX_BODY_BYTES="4096",
    )

    def chunks() -> Iterator[bytes]:  # an iterator: httpx sends it chunked, no Content-Length
        yield b'{"name": "big", "notes": "'
        for _ in range(12):
            yield b"x" * 1024
        yield b'"}'

    with httpx.Client(base_url=server.base_url, timeout=30) as c:
        r = c.post("/api/kbs", content=chunks(), headers={"content-type": "application/json"})
        assert r.request.headers.get("transfer-encoding") == "chunked"
        assert "content-length" not in r.request.headers
        assert r.status_code == 413 and "too large" in r.json()["detail"]
    with httpx.Client(base_url=server.base_url, timeout=30) as c:
        declared = c.post("/api/kbs", content=b"x" * 5000)
        assert declared.status_code == 413
        assert len(c.get("/api/kbs").json()["items"]) == 1
    server.stop()


def test_the_default_database_is_created_under_the_data_dir(
    server_factory: list[ServerProcess],  # noqa: F811
    tmp_path: Path,
) -> None:
    server = start(server_factory, None, tmp_path)
    with httpx.Client(base_url=server.base_url, timeout=30) as c:
        assert c.get("/api/health").json()["database"] == "sqlite"
    server.stop()
    assert (tmp_path / "data" / "expertpid.db").is_file()


class Burst:
    """One writer thread per knowledge base, each PUTting new versions back to back with the
    ETag of its last acknowledged one, recording what the server acknowledged."""

    def __init__(
        self, acked: dict[str, dict[int, tuple[str, str]]], base_url: str, run: int
    ) -> None:
        self.acked = acked
        self.base_url = base_url
        self.run = run
        self.count = 0
        self.lock = threading.Condition()
        self.errors: list[BaseException] = []
        self.threads = [threading.Thread(target=self.guarded, args=(k,)) for k in acked]

    def guarded(self, kb_id: str) -> None:
        try:
            self.write(kb_id)
        except BaseException as exc:  # reported by join(), not lost in the thread
            with self.lock:
                self.errors.append(exc)
                self.lock.notify_all()

    def write(self, kb_id: str) -> None:
        versions = self.acked[kb_id]
        etag = versions[max(versions)][0]
        with httpx.Client(base_url=self.base_url, timeout=30) as c:
            for i in range(100_000):
                notes = f"run {self.run} write {i}"
                try:
                    r = c.put(
                        f"/api/kbs/{kb_id}",
                        json={**table1(), "name": kb_id, "notes": notes},
                        headers={"If-Match": f'"{etag}"'},
                    )
                except httpx.TransportError:
                    return  # the server is gone: this write was never acknowledged
                assert r.status_code == 200, r.text
                etag = r.headers["etag"].strip('"')
                with self.lock:
                    versions[r.json()["version"]] = (etag, notes)
                    self.count += 1
                    self.lock.notify_all()

    def run_until(self, acks: int) -> None:
        for t in self.threads:
            t.start()
        with self.lock:
            done = self.lock.wait_for(lambda: self.count >= acks or self.errors, timeout=120)
        assert done and not self.errors, self.errors

    def join(self) -> None:
        for t in self.threads:
            t.join()
        assert not self.errors, self.errors


KILL_RUNS = 3
WRITERS = 4
ACKS_BEFORE_KILL = 120


def test_sigkill_during_a_burst_of_writes_loses_no_acknowledged_write(
    server_factory: list[ServerProcess],  # noqa: F811
    tmp_path: Path,
) -> None:
    """Writers PUT new versions as fast as the server takes them; once enough are
    acknowledged the server is killed with SIGKILL mid-burst. After each restart on the
    same database, every acknowledged version is there with its ETag and its content."""
    path = tmp_path / "crash.db"
    crash_db = f"sqlite:///{path}"
    server = start(server_factory, crash_db, tmp_path)
    acked: dict[str, dict[int, tuple[str, str]]] = {}  # kb id -> version -> (etag, notes)
    with httpx.Client(base_url=server.base_url, timeout=30) as c:
        for w in range(WRITERS):
            r = c.post("/api/kbs", json={**table1(), "name": f"writer {w}", "notes": "0"})
            assert r.status_code == 201
            acked[r.json()["id"]] = {1: (r.headers["etag"].strip('"'), "0")}
    total_acked = sum(len(v) for v in acked.values())
    interrupted = 0

    for run in range(KILL_RUNS):
        burst = Burst(acked, server.base_url, run)
        burst.run_until(ACKS_BEFORE_KILL)
        server.kill()
        burst.join()
        total_acked += burst.count
        interrupted += 1

        server = start(server_factory, crash_db, tmp_path)
        with httpx.Client(base_url=server.base_url, timeout=30) as c:
            for kb_id, versions in acked.items():
                history = {
                    v["version"]: v["etag"].strip('"')
                    for v in c.get(f"/api/kbs/{kb_id}/versions").json()["items"]
                }
                lost = [n for n, (etag, _) in versions.items() if history.get(n) != etag]
                assert lost == [], f"acknowledged versions lost: {lost}"
                for n, (_, notes) in versions.items():
                    doc = c.get(f"/api/kbs/{kb_id}/versions/{n}").json()["document"]
                    assert doc["notes"] == notes
                current = c.get(f"/api/kbs/{kb_id}")
                # at most the one write in flight at the kill committed unacknowledged
                assert max(versions) <= current.json()["version"] <= max(versions) + 1
                if current.json()["version"] > max(versions):
                    n = current.json()["version"]
                    versions[n] = (current.headers["etag"].strip('"'), current.json()["notes"])

    server.stop()
    with sqlite3.connect(path) as raw:
        assert raw.execute("PRAGMA integrity_check").fetchone() == ("ok",)
    print(
        f"\ncrash test: {interrupted} SIGKILLs, {total_acked} acknowledged writes, 0 lost "
        f"(every version of {WRITERS} knowledge bases checked)"
    )


def test_serve_reports_a_database_it_cannot_use(
    capsys: pytest.CaptureFixture[str], tmp_path: Path
) -> None:
    from app.server import serve

    assert serve(db_url="mysql://u@localhost/db") == 2
    assert "unsupported database 'mysql'" in capsys.readouterr().err
    assert serve(db_url="postgresql://nobody@127.0.0.1:1/db") == 1  # nothing listens on port 1
    assert "the database did not answer" in capsys.readouterr().err
    blocked = tmp_path / "file"
    blocked.write_text("")
    assert serve(db_url=f"sqlite:///{blocked / 'sub' / 'kb.db'}") == 1
    assert "cannot create the database's directory" in capsys.readouterr().err
