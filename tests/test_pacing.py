"""Each client's share of the event loop (app/pacing.py), against a real `expertpid serve`:
a client's requests beyond its pace wait their turn, and those that would wait too long are
refused with 429 and Retry-After; another client is not queued behind it; the clients of one
address share a looser pace; the instructor's token is not paced. The pace's arithmetic is
checked against a token bucket simulated here request by request."""

from __future__ import annotations

import asyncio
from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest
from library_support import ServerProcess

from app.pacing import Pace

TOKEN = "instructor-token-for-pacing"
INSTRUCTOR = {"Authorization": f"Bearer {TOKEN}"}
# One request every 2 s after a burst of 5; a wait above 3 s is refused. Requests sent at
# once arrive within milliseconds, far less than the 2 s between two turns, so how many go,
# wait and are refused does not depend on the machine's speed.
RATE, BURST, MAX_WAIT = 0.5, 5, 3.0


def start(tmp: Path, **env: str) -> ServerProcess:
    base = {
        "EXPERTPID_INSTRUCTOR_TOKEN": TOKEN,
        "EXPERTPID_SCENE_VIEW": "false",
        "EXPERTPID_CLIENT_REQUESTS_PER_S": str(RATE),
        "EXPERTPID_CLIENT_REQUESTS_BURST": str(BURST),
        "EXPERTPID_REQUESTS_MAX_WAIT_S": str(MAX_WAIT),
    }
    return ServerProcess(f"sqlite:///{tmp / 'pacing.db'}", tmp, {**base, **env}).start()


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[ServerProcess]:
    """Clients paced; their address's pace out of the way."""
    s = start(tmp_path_factory.mktemp("pacing"), EXPERTPID_ADDRESS_REQUESTS_PER_S="1000",
              EXPERTPID_ADDRESS_REQUESTS_BURST="10000")  # fmt: skip
    yield s
    s.stop()


@pytest.fixture(scope="module")
def class_server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[ServerProcess]:
    """A class on one address: each client's pace out of the way, the address's not."""
    s = start(tmp_path_factory.mktemp("pacing-class"), EXPERTPID_CLIENT_REQUESTS_BURST="100",
              EXPERTPID_ADDRESS_REQUESTS_PER_S=str(RATE),
              EXPERTPID_ADDRESS_REQUESTS_BURST="8")  # fmt: skip
    yield s
    s.stop()


def client_cookies(base: str, n: int) -> list[httpx.Cookies]:
    """n client ids, each minted on a request with the instructor's token (not paced)."""
    return [httpx.get(f"{base}/api/meta", headers=INSTRUCTOR, timeout=30).cookies
            for _ in range(n)]  # fmt: skip


def paced_and_refused(base: str) -> tuple[int, int]:
    stats = httpx.get(f"{base}/api/live/stats", headers=INSTRUCTOR, timeout=30).json()
    return stats["pacing"]["paced"], stats["pacing"]["refused"]


Answer = tuple[int, str | None, str, float]


async def at_once(base: str, cookies: list[httpx.Cookies], headers: dict[str, str] | None = None
                  ) -> list[Answer]:  # fmt: skip
    """One GET /api/meta per cookie, all sent at once: (status, Retry-After, the refusal's
    detail, done at)."""
    loop = asyncio.get_running_loop()

    async def one(jar: httpx.Cookies) -> Answer:
        async with httpx.AsyncClient(base_url=base, cookies=jar, timeout=60) as http:
            r = await http.get("/api/meta", headers=headers)
            detail = r.json()["detail"] if r.status_code == 429 else ""
            return r.status_code, r.headers.get("retry-after"), detail, loop.time()

    return list(await asyncio.gather(*[one(jar) for jar in cookies]))


def test_a_clients_requests_beyond_its_pace_wait_and_then_are_refused(
    server: ServerProcess,
) -> None:
    (jar,) = client_cookies(server.base_url, 1)
    before = paced_and_refused(server.base_url)
    got = asyncio.run(at_once(server.base_url, [jar] * 9))
    # The burst's 5 at once, one more 2 s later (within the 3 s), the other 3 refused.
    assert sorted(s for s, *_ in got) == [200] * 6 + [429] * 3
    refused = [(after, detail) for s, after, detail, _ in got if s == 429]
    assert all(int(after or 0) >= 1 for after, _ in refused)
    assert all("EXPERTPID_CLIENT_REQUESTS_PER_S" in detail for _, detail in refused)
    waited = sorted(at for s, *_, at in got if s == 200)
    assert waited[-1] - waited[0] > 1.0  # the 6th was answered a turn (2 s) after the burst
    after = paced_and_refused(server.base_url)
    assert (after[0] - before[0], after[1] - before[1]) == (1, 3)  # as the server counts them


def test_another_client_is_not_queued_behind_a_paced_one(server: ServerProcess) -> None:
    flooding, other = client_cookies(server.base_url, 2)

    async def run() -> tuple[list[float], float]:
        loop = asyncio.get_running_loop()
        flood = asyncio.ensure_future(at_once(server.base_url, [flooding] * 7))
        await asyncio.sleep(0.3)  # the flood's requests are in (and the 6th and 7th waiting)
        async with httpx.AsyncClient(base_url=server.base_url, cookies=other) as http:
            assert (await http.get("/api/meta")).status_code == 200
        other_done = loop.time()
        return [at for s, *_, at in await flood if s == 200], other_done

    flood_done, other_done = asyncio.run(run())
    # The other client was answered before the flood's paced request (2 s after its burst).
    assert len(flood_done) == 6 and sorted(flood_done)[-1] > other_done


def test_the_clients_of_one_address_share_a_looser_pace_and_the_instructor_is_not_paced(
    class_server: ServerProcess,
) -> None:
    jars = client_cookies(class_server.base_url, 12)
    # 12 clients, each within its own pace, share the address's: 8 at once, 1 after 2 s.
    got = asyncio.run(at_once(class_server.base_url, jars))
    assert sorted(s for s, *_ in got) == [200] * 9 + [429] * 3
    refusals = [detail for s, _, detail, _ in got if s == 429]
    assert all("EXPERTPID_ADDRESS_REQUESTS_PER_S" in d for d in refusals), refusals
    # The instructor, from the same address, now beyond its pace: every request answered.
    instructor = asyncio.run(at_once(class_server.base_url, jars, INSTRUCTOR))
    assert [s for s, *_ in instructor] == [200] * 12


def simulated_bucket(rate: float, burst: int, arrivals: list[float]) -> list[float]:
    """Each request's wait from a token bucket of `burst` tokens refilled at `rate` a second,
    where a waiting request holds its token from the moment it arrives (FIFO)."""
    tokens, last, waits = float(burst), 0.0, []
    for t in arrivals:
        tokens = min(float(burst), tokens + (t - last) * rate)
        last = t
        tokens -= 1.0
        waits.append(0.0 if tokens >= 0.0 else -tokens / rate)
    return waits


@pytest.mark.parametrize(
    ("rate", "burst", "arrivals"),
    [
        (10.0, 3, [0.0] * 8),
        (2.0, 1, [0.0, 0.1, 0.2, 1.5, 1.6, 5.0]),
        (50.0, 100, [i * 0.001 for i in range(300)]),
    ],
)
def test_the_pace_waits_as_a_token_bucket_does(
    rate: float, burst: int, arrivals: list[float]
) -> None:
    pace = Pace(rate, burst)
    waits = []
    for t in arrivals:
        waits.append(pace.wait("k", t))
        pace.commit("k", t)
    assert waits == pytest.approx(simulated_bucket(rate, burst, arrivals), abs=1e-9)
