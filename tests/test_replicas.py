"""Three replicas (`expertpid serve` processes) behind a real nginx running the repository's
configuration (nginx/expertpid.conf.template), one database: sessions made through nginx
land on all three replicas, each where nginx's hash of its id points, and every request and
websocket of a session reaches the replica that holds it (its telemetry, its 3D view, an
exercise check naming it, the Location of its creation); the instructor's list shows the
sessions of all; one client's quota holds across replicas; a tuning job is found again by
its id.
scripts/replicas-smoke does the same with a throwaway PostgreSQL, and scripts/docker-smoke
--replicas with compose's `replicas` profile.

The database is EXPERTPID_TEST_POSTGRES_URL's when set (CI sets it), else one SQLite file
that the replicas share. Skipped, saying so, only where nginx is not installed."""

from __future__ import annotations

import random
import re
import zlib
from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest
from library_support import POSTGRES_URL, reset_postgres
from replicas_support import (
    NGINX,
    Topology,
    spread_sessions,
    telemetry_frames,
    topology,
    view_messages,
)

import kb
from app.replicas import upstream_index

REPLICAS = 3
pytestmark = [
    pytest.mark.slow,
    pytest.mark.skipif(not NGINX.exists(), reason="needs nginx (apt-get install nginx)"),
]


@pytest.fixture(scope="module")
def topo(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Topology]:
    work = tmp_path_factory.mktemp("replicas")
    if POSTGRES_URL:
        reset_postgres(POSTGRES_URL)
        db_url = POSTGRES_URL
    else:
        db_url = f"sqlite:///{work / 'shared.db'}"
    with topology(REPLICAS, db_url, work) as t:
        yield t


def test_the_hash_is_nginxs_cache_memcached_formula() -> None:
    """Computed another way: crc32 of the key's bytes, bits 16-30, modulo the replicas."""
    rng = random.Random(3)
    for _ in range(200):
        key = "".join(rng.choice("abcXYZ019_-") for _ in range(rng.randint(1, 24)))
        crc = zlib.crc32(key.encode())
        assert upstream_index(key, 3) == (crc // 65536 % 32768) % 3


def test_sessions_made_through_nginx_land_on_every_replica_where_their_id_hashes(
    topo: Topology,
) -> None:
    made = spread_sessions(topo)
    assert {s["replica"] for _, s in made} == set(range(REPLICAS))
    client, _ = made[0]
    # The Location of the creation, followed through nginx, reaches the holder.
    r = client.post("/api/sessions", json={"scenario": "line"})
    assert r.status_code == 201
    followed = client.get(r.headers["location"])
    assert followed.status_code == 200 and followed.json()["id"] == r.json()["id"]
    for c, s in made:
        assert c.get(f"/api/sessions/{s['id']}").json()["settings"]["scenario"] == "circle"


def test_telemetry_and_the_3d_view_of_each_replicas_sessions_work_through_nginx(
    topo: Topology,
) -> None:
    made = spread_sessions(topo)
    seen = {}
    for client, session in made:
        if session["replica"] in seen:
            continue
        frames = telemetry_frames(topo, client, session, 2.0)
        messages, csp = view_messages(topo, client, session)
        assert frames >= 20, (session, frames)  # 30 Hz for 2 s; a loaded machine gets fewer
        assert messages > 10 and "'sha256-" in csp and "frame-ancestors 'self'" in csp
        seen[session["replica"]] = frames
    assert set(seen) == set(range(REPLICAS))


def test_an_exercise_check_naming_a_session_reaches_the_replica_that_holds_it(
    topo: Topology,
) -> None:
    """Asked by another client than the session's, one without cookies (a script): without
    the body's key nginx would send both by that client's address, to one replica."""
    made = spread_sessions(topo)
    one_each = {s["replica"]: s for _, s in made}
    with httpx.Client(base_url=topo.base_url, timeout=60) as other:
        for session in one_each.values():
            other.cookies.clear()  # keeps none: its key is its address, whatever it is sent
            r = other.post("/api/exercises/hand-over/check",
                           json={"session_id": session["id"], "student": "Ada"})  # fmt: skip
            assert r.status_code == 200, r.text
            assert r.json()["student"] == "Ada"


def test_the_instructors_lists_show_the_sessions_and_results_of_every_replica(
    topo: Topology,
) -> None:
    made = spread_sessions(topo)
    doc = kb.default_document().model_dump(mode="json")
    for c, _ in made[:4]:  # draft checks land on whichever replica the client's key hashes to
        check = {"document": doc, "student": f"s-{id(c)}"}
        assert c.post("/api/exercises/hand-over/check", json=check).status_code == 200
    with httpx.Client(base_url=topo.base_url, timeout=30) as instructor:
        listed = instructor.get("/api/sessions", headers=topo.instructor)
        assert listed.status_code == 200, listed.text
        assert "x-expertpid-replicas-missing" not in listed.headers
        ids = {i["id"] for i in listed.json()["items"]}
        assert {s["id"] for _, s in made} <= ids
        for replica in topo.replicas:  # each replica alone knows only its own
            own = httpx.get(f"{replica.base_url}/api/sessions", headers={
                **topo.instructor, "X-Expertpid-Local": "1"}).json()["items"]  # fmt: skip
            assert {i["id"] for i in own} < ids
        results = instructor.get("/api/exercises/results", headers=topo.instructor).json()
        students = {i["student"] for i in results["items"]}
        assert {f"s-{id(c)}" for c, _ in made[:4]} <= students
        assert instructor.get("/api/sessions").status_code == 401  # still the instructor's


def test_one_clients_quota_holds_across_replicas(topo: Topology) -> None:
    c = topo.browser()
    codes = [c.post("/api/sessions").status_code for _ in range(3)]
    assert codes == [201, 201, 429]  # its creations all reach one replica


def test_a_tuning_job_is_found_again_through_nginx_by_its_id(topo: Topology) -> None:
    c = topo.browser()
    r = c.post("/api/tune", json={"scenarios": ["rear"], "budget": 4, "duration_s": 2.0})
    assert r.status_code == 202, r.text
    job = r.json()["id"]
    home = topo.replicas[upstream_index(job, REPLICAS)]
    assert httpx.get(f"{home.base_url}/api/tune/{job}").status_code == 200
    for _ in range(3):  # every poll through nginx reaches the replica that runs it
        assert c.get(r.headers["location"]).json()["id"] == job
    assert c.delete(f"/api/tune/{job}").status_code == 202


def test_nginx_refuses_nothing_the_app_would_take_and_passes_its_refusals(topo: Topology) -> None:
    c = topo.browser()
    r = c.post("/api/sessions", headers={"Origin": "http://evil.example"})
    assert r.status_code == 403 and "Origin" in r.json()["detail"]
    r = c.get("/api/health", headers={"Host": "evil.example"})
    assert r.status_code == 400 and "Host" in r.json()["detail"]


def test_the_template_has_the_two_variables_it_is_filled_with() -> None:
    text = (Path(__file__).resolve().parent.parent / "nginx/expertpid.conf.template").read_text()
    assert "${EXPERTPID_NGINX_LISTEN}" in text and "${EXPERTPID_REPLICA_SERVERS}" in text
    assert re.search(r"^\s*hash \$expertpid_key;\s*$", text, re.M)  # not `consistent`
