"""`expertpid study`: every controller and smoothing on the same cases in one batch, its
intervals over seeds, its bounds, and docs/study.md being the command's output."""

from __future__ import annotations

import contextlib
import csv
import io
import json
import math
import shlex
import statistics
import xml.etree.ElementTree as ET

import pytest
from docs_support import README, STUDY, study_blocks

import app.runs
from app import study as S
from app.cli import main
from sim import params as P

SHORT = ["--duration", "4", "--pose-noise", "0.01", "--yaw-noise", "0.5"]
"""Short noisy runs: the seeds give different runs on every scenario."""


def _study_json(capsys, *args: str) -> dict:
    assert main(["study", *args, "--json"]) == 0
    return json.loads(capsys.readouterr().out)


def _value(metrics: dict, key: str) -> float:
    v = metrics
    for part in key.split("."):
        v = v[part]
    return math.nan if v is None else float(v)


@pytest.fixture(scope="module")
def small():
    """rear and random, seeds 0-2, every variant: the study and its batch's size."""
    sizes: list[int] = []
    real = app.runs.Batch

    class CountingBatch(real):  # type: ignore[misc, valid-type]
        def __init__(self, cases, *a, **kw):
            sizes.append(len(cases))
            super().__init__(cases, *a, **kw)

    mp = pytest.MonkeyPatch()
    mp.setattr(app.runs, "Batch", CountingBatch)
    try:
        out = io.StringIO()
        with contextlib.redirect_stdout(out):
            assert main(["study", "--scenarios", "rear,random", "--seeds", "0-2", *SHORT,
                         "--json"]) == 0  # fmt: skip
    finally:
        mp.undo()
    return json.loads(out.getvalue()), sizes


def test_every_controller_and_smoothing_of_the_params_is_studied(small):
    study, _ = small
    variants = study["scenarios"]["rear"]
    assert {v["controller"] for v in variants.values()} == set(P.CONTROLLER.choices)
    smoothed = {v["smoothing"] for v in variants.values() if v["controller"] == "expert-smooth"}
    assert smoothed == set(P.SMOOTHING.choices)
    assert study["reference"] == f"expert-smooth:{P.SMOOTHING.default}"


def test_the_whole_study_is_one_batch(small):
    study, sizes = small
    n_variants = len(study["scenarios"]["rear"])
    assert sizes == [2 * 3 * n_variants]
    assert len(study["runs"]) == 2 * 3 * n_variants


def test_the_means_equal_the_metrics_of_single_runs(small, capsys):
    study, _ = small
    for scenario, variants in study["scenarios"].items():
        for label, v in variants.items():
            singles = []
            for seed in (0, 1, 2):
                args = ["run", "--scenario", scenario, "--seed", str(seed), "--controller",
                        v["controller"], *SHORT, "--json"]  # fmt: skip
                if v["smoothing"]:
                    args += ["--smoothing", v["smoothing"]]
                assert main(args) == 0
                singles.append(json.loads(capsys.readouterr().out))
            for key in study["metrics"]:
                values = [_value(m, key) for m in singles]
                finite = [x for x in values if math.isfinite(x)]
                got = v["metrics"][key]
                assert got["n"] == len(finite), (scenario, label, key)
                if finite:
                    want = pytest.approx(statistics.fmean(finite), rel=1e-12, abs=1e-15)
                    assert got["mean"] == want, (scenario, label, key)


def test_the_paired_differences_are_those_of_the_runs(small):
    study, _ = small
    ref = study["reference"]
    runs = {(r["scenario"], r["seed"], r["variant"]): r["metrics"] for r in study["runs"]}
    for scenario, variants in study["scenarios"].items():
        assert variants[ref]["difference"] is None
        for label, v in variants.items():
            if label == ref:
                continue
            for key in study["metrics"]:
                diffs = [_value(runs[(scenario, s, label)], key)
                         - _value(runs[(scenario, s, ref)], key) for s in (0, 1, 2)]  # fmt: skip
                diffs = [d for d in diffs if math.isfinite(d)]
                got = v["difference"][key]
                if diffs:
                    assert got["mean"] == pytest.approx(statistics.fmean(diffs), abs=1e-12)


@pytest.mark.parametrize(
    ("df", "t"),
    [(1, 12.7062047), (2, 4.3026527), (4, 2.7764451), (9, 2.2621572), (30, 2.0422725),
     (1000, 1.9623391)],
)  # fmt: skip
def test_the_t_quantile_is_the_tables(df, t):
    assert S.t_quantile(0.975, df) == pytest.approx(t, abs=1e-6)


def test_intervals_bracket_the_mean_and_shrink_with_more_seeds(capsys):
    args = ["--scenarios", "random", "--controllers", "pid,expert", *SHORT]
    few = _study_json(capsys, *args, "--seeds", "0-4")
    many = _study_json(capsys, *args, "--seeds", "0-19")
    runs = {(r["seed"], r["variant"]): r["metrics"] for r in few["runs"]}
    for label in ("pid", "expert"):
        for key in ("average_deviation_m", "overshoot_m", "max_control_jump.linear"):
            a = few["scenarios"]["random"][label]["metrics"][key]
            b = many["scenarios"]["random"][label]["metrics"][key]
            for i in (a, b):
                assert i["low"] < i["mean"] < i["high"], (label, key, i)
            # The half-width is t_{0.975,4} s / sqrt(5), s the seeds' standard deviation.
            values = [_value(runs[(s, label)], key) for s in range(5)]
            half = 2.7764451 * statistics.stdev(values) / math.sqrt(5)
            assert (a["high"] - a["low"]) / 2 == pytest.approx(half, rel=1e-6)
            assert b["high"] - b["low"] < a["high"] - a["low"], (label, key)


def test_a_scenario_the_seeds_do_not_change_is_said(capsys):
    assert main(["study", "--scenarios", "rear", "--seeds", "0-2", "--controllers", "pid",
                 "--duration", "2"]) == 0  # fmt: skip
    out = capsys.readouterr().out
    assert "#### rear (the seeds give the same run)" in out
    assert "± 0 " in out  # a zero-width interval, shown as such


@pytest.mark.parametrize(
    ("args", "words"),
    [
        (["--controllers", "pid,lqr"], "--controllers: 'lqr' is not one of"),
        (["--smoothings", "spline"], "--smoothings: 'spline' is not one of"),
        (["--controllers", "pid,pid"], "--controllers: 'pid' is given twice"),
        (["--seeds", "0-9999"], "--seeds: "),
        (["--seeds", "3-1"], "--seeds: '3-1': a range goes up"),
        (["--seeds", "0,x"], "--seeds: 'x' is not a seed"),
        (["--seeds", "0,1,0"], "--seeds: seed 0 is given twice"),
        (["--seeds", "0-1000000000000000"], "--seeds: more than 10,000 seeds"),
        (["--scenarios", "rear,nowhere"], "--scenarios: unknown scenario 'nowhere'"),
        (["--scenarios", "rear,"], "--scenarios: "),
        (["--window", "0"], "--window: "),
        (["--scenarios", "rear", "--seeds", "0-99", "--duration", "10000"], "robot-periods"),
    ],
)
def test_bad_input_is_exit_2_with_a_message(capsys, args, words):
    assert main(["study", *args]) == 2
    captured = capsys.readouterr()
    assert captured.out == ""
    assert words in captured.err and "Traceback" not in captured.err


def test_too_large_a_study_is_refused_before_it_runs(monkeypatch, capsys):
    built = []
    real = app.runs.case_for
    monkeypatch.setattr(app.runs, "case_for", lambda *a, **kw: built.append(1) or real(*a, **kw))
    assert main(["study", "--scenarios", "rear,random", "--seeds", "0-2999"]) == 2
    err = capsys.readouterr().err
    assert "runs; at most 10,000" in err
    assert len(built) <= len(P.CONTROLLER.choices) * len(P.SMOOTHING.choices)


def test_out_writes_the_tables_their_csv_json_and_an_svg_plot(tmp_path, capsys):
    args = ["study", "--scenarios", "random", "--seeds", "0-2", *SHORT, "--out", str(tmp_path)]
    assert main(args) == 0
    printed = capsys.readouterr().out
    assert (tmp_path / "study.md").read_text() == printed
    data = json.loads((tmp_path / "study.json").read_text())
    rows = list(csv.DictReader((tmp_path / "study.csv").open()))
    variants = data["scenarios"]["random"]
    assert len(rows) == len(variants) * len(data["metrics"])
    for row in rows:
        label = row["controller"] + (f":{row['smoothing']}" if row["smoothing"] else "")
        want = variants[label]["metrics"][row["metric"]]
        assert (float(row["mean"]) if row["mean"] else None) == want["mean"]
        assert int(row["n"]) == want["n"]
    svg = ET.parse(tmp_path / "study.svg").getroot()
    assert svg.tag.endswith("svg")
    text = " ".join(t.text or "" for t in svg.iter() if t.tag.endswith("text"))
    for label in variants:
        assert label in text


def test_the_plot_is_the_same_bytes_for_the_same_study(tmp_path, capsys):
    for d in ("a", "b"):
        assert main(["study", "--scenarios", "rear", "--seeds", "0-1", "--controllers",
                     "pid,expert", "--duration", "2", "--out", str(tmp_path / d)]) == 0  # fmt: skip
    capsys.readouterr()
    assert (tmp_path / "a/study.svg").read_bytes() == (tmp_path / "b/study.svg").read_bytes()


def test_docs_study_is_the_commands_output_for_its_arguments(capsys):
    blocks = study_blocks().findall(STUDY.read_text())
    commands = [shlex.split(b[1])[1:] for b in blocks]
    assert ["study", "--scenarios", "rear,random", "--seeds", "0-9"] in commands
    for _, command, table, _ in blocks:
        assert main(shlex.split(command)[1:]) == 0
        assert capsys.readouterr().out.rstrip("\n") == table, command


def test_readme_links_the_study():
    assert "docs/study.md" in README.read_text()
