"""GET /api/meta serves the constants the page needs, each as the rest of the lab has it: the
metric rows are the CLI's compare table (label for label, in order), each key is a metric of
a run's metrics object, the gain names are the order of a telemetry frame's gains, and the
version is the installed package's."""

from __future__ import annotations

import subprocess
import sys
from collections.abc import Iterator
from importlib.metadata import version
from pathlib import Path
from typing import Any

import pytest
from fastapi.testclient import TestClient

from app.main import create_app
from app.settings import Settings

ROOT = Path(__file__).resolve().parent.parent


@pytest.fixture(scope="module")
def meta(tmp_path_factory: pytest.TempPathFactory) -> Iterator[dict[str, Any]]:
    path = tmp_path_factory.mktemp("meta") / "kb.db"
    with TestClient(create_app(Settings(db_url=f"sqlite:///{path}", scene_view=False))) as c:
        r = c.get("/api/meta")
        assert r.status_code == 200, r.text
        yield r.json()


def _cli(*args: str) -> str:
    out = subprocess.run([sys.executable, "-m", "app.cli", *args], capture_output=True,
                         text=True, cwd=ROOT, check=False)  # fmt: skip
    assert out.returncode == 0, out.stderr
    return out.stdout


def test_metric_rows_are_the_cli_compare_table_in_its_order(meta: dict[str, Any]) -> None:
    table = _cli("compare", "--scenario", "line", "--duration", "2").splitlines()[2:]
    labels = [line[: len(line) - 3 * 16].rstrip() for line in table]
    assert [m["label"] for m in meta["metrics"]] == labels


def test_each_metric_key_names_a_figure_of_a_run(meta: dict[str, Any]) -> None:
    import json

    run = json.loads(_cli("run", "--scenario", "line", "--duration", "2", "--json"))
    for m in meta["metrics"]:
        value: Any = run
        for part in m["key"].split("."):
            assert part in value, m["key"]
            value = value[part]
        assert value is None or isinstance(value, int | float), m["key"]


def test_gain_names_are_the_order_of_a_frames_gains(meta: dict[str, Any]) -> None:
    import numpy as np

    from app.live.sessions import build_frame
    from sim import layout as L

    row = np.zeros(L.N_REC)
    row[L.R_GAIN0 : L.R_GAIN0 + 6] = np.arange(6)
    frame = build_frame("s", row, 1.5, (0.0, 0.0), ("r",), {}, "paused")
    assert list(frame["gains"]) == meta["gain_names"]
    assert list(frame["gains"].values()) == list(range(6))


def test_version_is_the_installed_packages(meta: dict[str, Any]) -> None:
    assert meta["version"] == version("expertpid-lab")


def test_option_bounds_are_those_the_run_options_enforce(meta: dict[str, Any]) -> None:
    from pydantic import ValidationError

    from app.options import RunOptions

    band = meta["options"]["distance_band_m"]
    RunOptions(distance_band_m=band["maximum"])
    with pytest.raises(ValidationError):
        RunOptions(distance_band_m=band["maximum"] * 1.001)
    assert "rear" in meta["scenarios"] and "expert-smooth" in meta["controllers"]


def test_gain_paths_are_a_rules_gain_fields_in_the_gain_names_order(meta: dict[str, Any]) -> None:
    """The editor's grid and its diff walk these: every gain field of a stored rule (the
    document's models), named as the six gain names say (kp_a: angular.kp)."""
    from kb.document import Gains, Rule

    channels = [k for k, f in Rule.model_fields.items() if f.annotation is Gains]
    fields = {(ch, term) for ch in channels for term in Gains.model_fields}
    assert {tuple(p) for p in meta["gain_paths"]} == fields
    short = {"angular": "a", "linear": "l"}
    assert [f"{term}_{short[ch]}" for ch, term in meta["gain_paths"]] == meta["gain_names"]
