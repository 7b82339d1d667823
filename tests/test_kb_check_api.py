"""The checks of a knowledge base through its two shells: `GET /api/kbs/{id}/check` (and
`POST /api/kbs/check` for a draft) and `expertpid check --kb FILE|ID` give the same report for
the same document and run options; an invalid document is 422 / exit 2, and a warning
never refuses a save. Run on SQLite and, with EXPERTPID_TEST_POSTGRES_URL, on PostgreSQL."""

from __future__ import annotations

import json
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from fastapi.testclient import TestClient
from library_support import db_url  # noqa: F401  (fixture)

import kb
from app.cli import main
from app.main import create_app
from app.settings import Settings


@pytest.fixture
def client(db_url: str, tmp_path: Path) -> Iterator[TestClient]:  # noqa: F811
    app = create_app(Settings(db_url=db_url, data_dir=tmp_path / "unused"))
    with TestClient(app) as c:
        yield c


def unstable_draft() -> dict[str, Any]:
    data = kb.default_document().model_dump(mode="json")
    data["name"] = "too hard a turn"
    data["rules"][1][2]["angular"]["kp"] = 30.0  # mid-behind: unstable (see test_kb_check)
    return data


def cli_json(capsys: pytest.CaptureFixture[str], *argv: str) -> dict[str, Any]:
    assert main(["check", *argv, "--json"]) == 0
    return json.loads(capsys.readouterr().out)


def test_route_and_cli_give_the_same_findings(
    client: TestClient,
    db_url: str,  # noqa: F811
    capsys: pytest.CaptureFixture[str],
) -> None:
    created = client.post("/api/kbs", json=unstable_draft())
    assert created.status_code == 201  # a document with an unstable cell is saved
    kb_id = created.json()["id"]
    query = {"controller": "expert", "pose_noise_m": 0.01, "latency_s": 0.04}
    r = client.get(f"/api/kbs/{kb_id}/check", params=query)
    assert r.status_code == 200
    api = r.json()
    cli = cli_json(capsys, "--kb", kb_id, "--db", db_url, "--controller", "expert",
                   "--pose-noise", "0.01", "--latency", "0.04")  # fmt: skip
    assert api == cli
    kinds = {(f["kind"], f["severity"]) for f in api["findings"]}
    assert ("stability", "error") in kinds and ("chattering", "warning") in kinds
    assert "z^-2" in api["model"]  # the latency of 2 periods is in the loop
    # The draft route gives the same report for the same document, unsaved.
    draft = client.post("/api/kbs/check", params=query, json=unstable_draft())
    assert draft.status_code == 200 and draft.json() == api


def test_the_cli_reads_a_file_and_prints_plain_words(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    path = tmp_path / "draft.json"
    path.write_text(json.dumps(unstable_draft()))
    assert main(["check", "--kb", str(path)]) == 0  # exit 0 with an error finding
    out = capsys.readouterr().out
    assert "ERROR: cell mid-behind (row 1, column 2), angular channel: unstable" in out
    assert "what to do: lower this cell's kp" in out
    as_json = cli_json(capsys, "--kb", str(path))
    assert as_json["findings"][0]["kind"] == "stability"


def test_an_invalid_document_is_422_and_exit_2(
    client: TestClient, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    bad = unstable_draft()
    bad["rules"][0][0]["angular"]["kp"] = -1.0
    r = client.post("/api/kbs/check", json=bad)
    assert r.status_code == 422
    assert "rules[0][0].angular.kp" in json.dumps(r.json())
    path = tmp_path / "bad.json"
    path.write_text(json.dumps(bad))
    assert main(["check", "--kb", str(path)]) == 2
    err = capsys.readouterr().err
    assert "rules[0][0].angular.kp" in err and "Traceback" not in err


def test_bad_options_and_unknown_ids_are_named(
    client: TestClient,
    db_url: str,  # noqa: F811
    capsys: pytest.CaptureFixture[str],
) -> None:
    r = client.get("/api/kbs/default/check", params={"latency_s": 5.0})
    assert r.status_code == 422 and "latency_s" in json.dumps(r.json())
    r = client.get("/api/kbs/default/check", params={"jump_fraction": 0})
    assert r.status_code == 422 and "jump_fraction" in json.dumps(r.json())
    assert client.get("/api/kbs/nosuchkb/check").status_code == 404
    assert main(["check", "--kb", "nosuchkb", "--db", db_url]) == 2
    assert "no knowledge base 'nosuchkb'" in capsys.readouterr().err
    assert main(["check", "--jump-fraction", "nan"]) == 2
    assert "--jump-fraction" in capsys.readouterr().err
