"""Tuning over REST: a job's lifecycle (202 and its id, polling, the result stored as a new
version, its report), cancelling keeps the best so far, one job per client and a bounded
number per server, and every bad input a 4xx naming the field with nothing stored."""

import threading
from collections.abc import Iterator
from pathlib import Path

import pytest
from fastapi.testclient import TestClient

from app.main import create_app
from app.settings import Settings
from app.tune.jobs import Busy, TuneJobs
from app.tune.objective import TERMS


@pytest.fixture
def client(tmp_path: Path) -> Iterator[TestClient]:
    app = create_app(Settings(db_url=f"sqlite:///{tmp_path / 'lib.db'}", data_dir=tmp_path))
    with TestClient(app) as c:
        yield c


def wait(client: TestClient, job_id: str) -> dict:
    job = client.app.state.tune_jobs.get(job_id)
    job.thread.join(300)  # a loaded machine tunes slowly; the job ends, the wait does
    r = client.get(f"/api/tune/{job_id}")
    assert r.status_code == 200
    return r.json()


SMALL = {"scenarios": ["rear"], "budget": 20, "duration_s": 4.0}


def test_a_job_runs_stores_a_version_and_has_a_report(client: TestClient) -> None:
    r = client.post("/api/tune", json={**SMALL, "store": True, "report": True})
    assert r.status_code == 202
    job_id = r.json()["id"]
    assert r.headers["location"] == f"/api/tune/{job_id}"
    assert r.json()["state"] in ("queued", "running")
    done = wait(client, job_id)
    assert done["state"] == "done" and done["evaluations"] <= 20
    result = done["result"]
    assert result["objective_after"] <= result["objective_before"]
    assert result["stored"]["version"] == 2
    versions = client.get("/api/kbs/default/versions").json()["items"]
    assert [v["version"] for v in versions] == [1, 2]
    assert client.get("/api/kbs/default").json()["notes"].startswith('{"kind":"expertpid-tune/1"')
    report = client.get(f"/api/tune/{job_id}/report")
    assert report.status_code == 200 and report.text.startswith("# Tuning report")
    png = client.get(f"/api/tune/{job_id}/report/convergence.png")
    assert png.status_code == 200 and png.content[:4] == b"\x89PNG"
    assert client.get(f"/api/tune/{job_id}/report/../../etc").status_code == 404


def test_cancel_keeps_the_best_so_far_and_one_job_per_client(client: TestClient) -> None:
    client.get("/")  # as a browser does: the page first, which gives it its client id
    r = client.post("/api/tune", json={"scenarios": ["rear"], "budget": 5000, "duration_s": 20})
    assert r.status_code == 202
    job_id = r.json()["id"]
    second = client.post("/api/tune", json=SMALL)
    assert second.status_code == 429 and int(second.headers["retry-after"]) >= 1
    assert "EXPERTPID_CLIENT_MAX_TUNE_JOBS" in second.json()["problems"][0]
    assert client.delete(f"/api/tune/{job_id}").status_code == 202
    done = wait(client, job_id)
    assert done["state"] == "cancelled"
    assert done["result"]["stopped"] == "cancelled"
    assert done["result"]["stored"] is None
    assert len(client.get("/api/kbs/default/versions").json()["items"]) == 1
    assert client.post(f"/api/tune/{job_id}/cancel").status_code == 202
    assert client.post("/api/tune", json=SMALL).status_code == 202  # the client may go on


BAD = [
    ({"scenarios": ["rear", "nowhere"]}, 422, "scenarios"),
    ({"budget": 0}, 422, "budget"),
    ({"budget": 10**7}, 422, "budget"),
    ({"objective": {"time": -1}}, 422, "objective.time"),
    ({"objective": {"speed": 1}}, 422, "objective.speed"),
    ({"objective": dict.fromkeys(TERMS, 0)}, 422, "objective"),
    ({"kb": "nope"}, 404, "kb"),
    ({"controller": "pid", "tune": "gains+thresholds"}, 422, "tune"),
    ({"controller": "pid", "store": True}, 422, "store"),
    ({"test": ["family:nope"], "test_seeds": [200]}, 422, "test"),
    ({"validation": ["family:rear"]}, 422, "validation_seeds"),
    ({"validation": ["family:rear"], "validation_seeds": [-1]}, 422, "validation_seeds"),
    ({"harm": {"worse_pct": -5}}, 422, "harm.worse_pct"),
    ({"harm": {"jump_multiple": 0.5}}, 422, "harm.jump_multiple"),
    ({"harm": {"scope": "seed"}}, 422, "harm.scope"),
    ({"scenarios": ["family:rear"], "seeds": 2, "validation": ["family:rear"],
      "validation_seeds": [1]}, 422, "validation"),
    ({"tail": "cvar", "tail_alpha": 0}, 422, "tail_alpha"),
]  # fmt: skip


def test_a_job_with_splits_reports_every_split_the_learning_curve_and_the_heat_map(
    client: TestClient,
) -> None:
    body = {"scenarios": ["family:rear"], "seeds": 2, "validation": ["family:rear"],
            "validation_seeds": [100], "test": ["family:jumps"], "test_seeds": [200, 201],
            "budget": 20, "duration_s": 4.0, "search_from": "both", "harm": {},
            "tail": "cvar", "smoothness": 0.1}  # fmt: skip
    r = client.post("/api/tune", json=body)
    assert r.status_code == 202, r.text
    done = wait(client, r.json()["id"])
    assert done["state"] == "done", done
    result = done["result"]
    assert result["selected_by"] == "validation" and set(result["searches"]) == {
        "pid", "table", "pid_table"}  # fmt: skip
    chk = result["check"]
    assert [g["split"] for g in chk["groups"]] == ["train", "validation", "test"]
    test = chk["groups"][-1]["families"]["family:jumps"]
    assert set(test) == {"Table 1", "tuned table", "plain PID", "tuned PID", "cases"}
    assert test["cases"] == 2 and chk["tuned_table_vs_tuned_pid"]["cases"] == 2
    curve = result["learning_curve"]
    assert curve and all(p["train"] is not None and p["validation"] is not None for p in curve)
    heat = result["heatmap"]
    assert len(heat["tuned"]["kp_a"]) == len(heat["rows"]) == 3
    assert len(heat["tuned"]["kp_a"][0]) == len(heat["cols"]) == 3


@pytest.mark.parametrize(("body", "status", "field"), BAD)
def test_bad_input_is_a_4xx_naming_the_field_and_stores_nothing(client: TestClient, body, status,
                                                                 field) -> None:  # fmt: skip
    r = client.post("/api/tune", json={**SMALL, "store": True, **body})
    assert r.status_code == status
    assert any(p.startswith(field) for p in r.json()["problems"]), r.json()
    assert len(client.get("/api/kbs/default/versions").json()["items"]) == 1


def test_a_nan_weight_is_refused(client: TestClient) -> None:
    r = client.post("/api/tune", content=b'{"objective": {"time": NaN}, "budget": 4}',
                    headers={"content-type": "application/json"})  # fmt: skip
    assert 400 <= r.status_code < 500


def test_an_unknown_job_is_404(client: TestClient) -> None:
    assert client.get("/api/tune/nope").status_code == 404
    assert client.delete("/api/tune/nope").status_code == 404


def test_the_server_runs_a_bounded_number_of_jobs_at_once() -> None:
    jobs = TuneJobs(max_running=2)
    release = threading.Event()

    def work(job, _progress):
        release.wait(30)
        raise RuntimeError("stopped by the test")

    a = jobs.start("10.0.0.1", 2, work, False)
    b = jobs.start("10.0.0.2", 2, work, False)
    with pytest.raises(Busy, match="at most 2"):
        jobs.start("10.0.0.3", 2, work, False)
    with pytest.raises(Busy, match="per client"):
        jobs.start("10.0.0.1", 2, work, False)
    release.set()
    for j in (a, b):
        j.thread.join(10)
        assert j.state == "failed" and "stopped by the test" in j.error
    jobs.start("10.0.0.3", 2, lambda job, p: (_ for _ in ()).throw(RuntimeError("x")), False)
    jobs.shutdown()


def test_the_websocket_pushes_progress_until_the_job_ends(client: TestClient) -> None:
    job_id = client.post("/api/tune", json=SMALL).json()["id"]
    states = []
    with client.websocket_connect(f"/api/tune/{job_id}/events") as ws:
        while True:
            snap = ws.receive_json()
            states.append(snap["state"])
            if snap["state"] not in ("queued", "running"):
                break
    assert states[-1] == "done" and snap["evaluations"] == snap["result"]["evaluations"]
    from starlette.websockets import WebSocketDisconnect

    with (
        client.websocket_connect("/api/tune/nope/events") as ws,
        pytest.raises(WebSocketDisconnect) as closed,
    ):
        ws.receive_json()
    assert closed.value.code == 4404
