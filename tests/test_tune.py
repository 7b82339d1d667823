"""`expertpid tune`: the search beats Table 1 on its objective, is reproducible, refuses bad
input with one message and exit status 2 (nothing written or stored), and its results are
documents that `run --kb` reads, with their provenance. Small: short cases, few candidates."""

import dataclasses
import json
import math

import numpy as np
import pytest

import kb
from app.cli import main
from app.tune.objective import Weights, case_terms, parse_weights, score
from app.tune.output import read_provenance
from app.tune.search import TuneSpec, search_cases, tune
from kb.store import KnowledgeBaseStore
from sim.engine import evaluate_gains
from sim.scenarios import RunSpec

SHORT = dataclasses.replace(RunSpec(), duration_s=10.0)


def cli(capsys, *args):
    code = main(["tune", "--quiet", *args])
    out, err = capsys.readouterr()
    return code, out, err


def test_the_tuned_table_beats_table_1_on_a_short_rear_case():
    table = kb.default_document().to_table()
    spec = TuneSpec(scenarios=("rear",), budget=60, base=SHORT)
    result = tune(spec, table)
    assert result.start_objective == pytest.approx(1.0)
    assert result.objective < 0.9
    assert result.evaluations <= 60
    # The objective reported is the one the engine measures for the tuned gains.
    cases, _ = search_cases(spec, table, "expert-smooth")
    terms = case_terms(evaluate_gains(cases, result.gains[None]))
    j = score(terms, result.reference_terms, spec.weights)[0]
    assert j == pytest.approx(result.objective, rel=1e-12)


def test_the_same_command_twice_gives_the_same_knowledge_base(capsys, tmp_path):
    outs = []
    for name in ("a.json", "b.json"):
        code, _, _ = cli(capsys, "--scenarios", "rear", "--budget", "30", "--duration", "8",
                         "--seed", "3", "--out", str(tmp_path / name))  # fmt: skip
        assert code == 0
        outs.append((tmp_path / name).read_bytes())
    assert outs[0] == outs[1]
    code, _, _ = cli(capsys, "--scenarios", "rear", "--budget", "30", "--duration", "8",
                     "--seed", "4", "--out", str(tmp_path / "c.json"))  # fmt: skip
    assert (tmp_path / "c.json").read_bytes() != outs[0]


def test_the_result_is_a_document_run_reads_with_its_provenance(capsys, tmp_path):
    out = tmp_path / "tuned.json"
    code, stdout, _ = cli(capsys, "--scenarios", "rear", "--budget", "30", "--duration", "8",
                          "--objective", "time=0.5,jump=0", "--out", str(out))  # fmt: skip
    assert code == 0 and "objective" in stdout
    doc = kb.load_document(out)
    prov = read_provenance(doc)
    assert prov is not None
    assert prov["scenarios"] == ["rear"] and prov["seeds"] == [0, 1, 2] and prov["budget"] == 30
    assert prov["method"] == "CMA-ES" and prov["settings"]["popsize"] >= 2
    assert prov["objective"]["weights"]["time"] == 0.5 and prov["objective"]["weights"]["jump"] == 0
    assert set(prov["metrics_before"]) == set(prov["metrics_after"]) == set(Weights().__dict__)
    assert prov["project_version"]
    assert prov["objective_after"] <= prov["objective_before"]
    assert main(["run", "--kb", str(out), "--scenario", "rear", "--duration", "8", "--json"]) == 0


def test_gains_and_thresholds_stay_a_valid_table(capsys, tmp_path):
    out = tmp_path / "t.json"
    code, _, _ = cli(capsys, "--scenarios", "rear", "--budget", "30", "--duration", "6",
                     "--tune", "gains+thresholds", "--out", str(out))  # fmt: skip
    assert code == 0
    doc = kb.load_document(out)  # validated: thresholds increasing, in range
    table = doc.to_table()
    kb.check_band_widths(table, 1.0, math.radians(20.0))


def test_the_fixed_gain_pid_is_tuned_as_a_one_rule_document(capsys, tmp_path):
    out = tmp_path / "pid.json"
    code, stdout, _ = cli(capsys, "--scenarios", "rear", "--budget", "30", "--duration", "8",
                          "--controller", "pid", "--out", str(out))  # fmt: skip
    assert code == 0 and "fixed-gain PID" in stdout
    doc = kb.load_document(out)
    assert doc.shape == (1, 1)
    assert read_provenance(doc)["controller"] == "pid"


BAD = [
    (["--scenarios", "rear,nowhere"], "--scenarios: unknown scenario 'nowhere'"),
    (["--budget", "0"], "--budget"),
    (["--objective", "time=-1"], "--objective: time"),
    (["--objective", "average=nan"], "--objective: average"),
    (["--objective", "speed=1"], "--objective"),
    (["--objective", "average=0,overshoot=0,steady=0,time=0,jump=0,control=0"], "--objective"),
    (["--cluster", "tcp://127.0.0.1:9"], "--cluster"),
    (["--controller", "pid", "--tune", "gains+thresholds"], "--tune"),
]


@pytest.mark.parametrize(("args", "message"), BAD)
def test_bad_input_is_one_message_and_exit_2_and_nothing_written(capsys, tmp_path, args,
                                                                 message):  # fmt: skip
    out = tmp_path / "never.json"
    code, _, err = cli(capsys, "--duration", "2", "--budget", "4", *args, "--out", str(out))
    assert code == 2
    assert err.startswith("expertpid: error: ") and message in err
    assert err.count("\n") == 1
    assert not out.exists()


def test_bad_input_stores_nothing_in_the_library(capsys, tmp_path):
    url = f"sqlite:///{tmp_path / 'lib.db'}"
    store = KnowledgeBaseStore(url)
    store.migrate()
    before = store.versions("default")
    code, _, _ = cli(capsys, "--kb", "default", "--db", url, "--budget", "0")
    assert code == 2
    assert store.versions("default") == before
    code, _, err = cli(capsys, "--kb", "no-such-id", "--db", url, "--budget", "4")
    assert code == 2 and "no-such-id" in err
    store.close()


def test_a_tuned_table_is_a_new_library_version(capsys, tmp_path):
    url = f"sqlite:///{tmp_path / 'lib.db'}"
    code, out, _ = cli(capsys, "--kb", "default", "--db", url, "--scenarios", "rear",
                       "--budget", "30", "--duration", "8")  # fmt: skip
    assert code == 0 and "version 2" in out
    store = KnowledgeBaseStore(url)
    versions = store.versions("default")
    assert [v.version for v in versions] == [1, 2]
    prov = read_provenance(store.get("default").document)
    assert prov is not None and prov["started_from"] == "library default version 1"
    store.close()


def test_weights_are_parsed_and_checked():
    assert parse_weights("") == Weights()
    assert parse_weights("time=1").time == 1.0
    for text in ("time=-0.1", "time=inf", "time=x", "nope=1", "time"):
        with pytest.raises(ValueError):
            parse_weights(text)
    w = Weights()
    ref = np.array([[0.1, 0.2, 0.01, 10.0, 0.05, 0.1], [0.3, 0.1, 0.02, 5.0, 0.1, 0.2]])
    assert score(ref[None], ref, w)[0] == pytest.approx(1.0)
    better = ref * np.array([1, 1, 1, 0.5, 1, 1])  # half the time cost on both cases
    assert score(better[None], ref, w)[0] == pytest.approx(1 - 0.3 / 2 / sum(w.array()))
    assert json.dumps(dataclasses.asdict(w))


def test_the_report_has_every_split_against_the_pids_the_targets_and_the_plots(capsys, tmp_path):
    rep = tmp_path / "report"
    code, out, _ = cli(capsys, "--scenarios", "rear,random", "--budget", "20", "--duration", "5",
                       "--validation-seeds", "100", "--test", "family:jumps,lateral",
                       "--test-seeds", "200,201", "--report", str(rep))  # fmt: skip
    assert code == 0 and "report:" in out
    text = (rep / "README.md").read_text()
    for png in ("convergence.png", "trajectories.png", "gains.png"):
        assert (rep / png).stat().st_size > 1000
        assert f"]({png})" in text
    assert "## Training: 4 cases" in text and "## Validation: 1 cases" in text
    assert "## Test: 3 cases (left out of training and validation: family:jumps, lateral)" in text
    for controller in ("Table 1", "tuned table", "plain PID", "tuned PID"):
        assert f"| {controller} |" in text
    assert "## The targets on the test cases" in text and "paired bootstrap interval" in text
    assert "| rule | gain | start | tuned |" in text and "optimiser's share" in text


def test_the_speed_figures_script_runs_at_a_small_scale(capsys):
    from app.tune.bench import main as bench

    assert bench(["--scale", "0.003", "--no-dask", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    t = out["target_local"]
    assert t["cases"] == 20 and t["candidates"] >= 4 and 0 <= t["optimiser_share"] <= 1
    v = out["target_validated"]
    assert v["cases"] == 20 and v["validation_cases"] == 70 and v["validated"] > 0  # tune's
    for case in (t, v):  # default validation: 7 families x 10 seeds; CPU within the cores
        assert 0.0 < case["cpu_s"] <= case["wall_s"] * out["cpus"] + 0.05
    assert v["robot_steps"] > t["robot_steps"]  # the validation's steps are counted
    assert out["validation_cost"] == pytest.approx(v["wall_s"] / t["wall_s"])
    assert {b["scenario"] for b in out["beat_table1_by_10pct"]} == {"rear", "random"}
    assert "load" in t


def test_ctrl_c_keeps_the_best_so_far():
    table = kb.default_document().to_table()
    spec = TuneSpec(scenarios=("rear",), budget=600, popsize=10, base=SHORT)
    seen = []

    def interrupt_after_three(p):
        seen.append(p.best)
        if p.generation == 3:
            raise KeyboardInterrupt

    result = tune(spec, table, on_progress=interrupt_after_three)
    assert result.interrupted and result.stop_reason.startswith("interrupted")
    assert result.evaluations == 30 and result.objective == seen[-1] <= result.start_objective


def test_ctrl_c_in_the_first_search_ends_the_acquisition():
    from app.tune.fair import acquire

    table = kb.default_document().to_table()
    spec = TuneSpec(scenarios=("rear",), budget=600, popsize=10, base=SHORT, start="both")
    searches = []

    def interrupt_at_two(p):
        if p.generation == 2:
            raise KeyboardInterrupt

    acq = acquire(spec, table, on_progress=interrupt_at_two, on_search=searches.append)
    assert searches == ["pid", "table"] and acq.from_pid is None  # the rest is not run
    assert acq.pid is not None and acq.pid.stop_reason.startswith("interrupted")
    assert acq.pid.evaluations == 20
    r = acq.chosen
    assert r is acq.from_reference and r.evaluations == 0 and r.stop_reason.startswith("not run")


def test_ctrl_c_on_the_command_line_writes_the_best_so_far(tmp_path):
    import os
    import signal
    import subprocess
    import sys
    import time

    out = tmp_path / "best.json"
    p = subprocess.Popen(
        [sys.executable, "-m", "app.cli", "tune", "--scenarios", "rear", "--duration", "5",
         "--budget", "1000000", "--search-from", "table", "--no-baseline", "--test", "none",
         "--out", str(out)],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE,
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL),
    )  # fmt: skip
    seen, deadline = b"", time.monotonic() + 120
    while b"gen=3" not in seen and time.monotonic() < deadline:  # the bar after 3 generations
        chunk = os.read(p.stderr.fileno(), 4096)
        if not chunk:
            break
        seen += chunk
    p.send_signal(signal.SIGINT)
    stdout, _ = p.communicate(timeout=60)
    assert p.returncode == 0, seen[-300:]
    assert b"stopped: interrupted" in stdout
    prov = read_provenance(kb.load_document(out))
    assert prov["stopped"].startswith("interrupted") and 0 < prov["evaluations"] < 1_000_000
