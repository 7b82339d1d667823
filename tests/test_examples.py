"""The examples are documentation: they must run, and what they print must be what the lab
computes by another way (the command line, or RunSpec and the batch engine)."""

import ast
import csv
import json
import re
import subprocess
import sys
from itertools import pairwise
from pathlib import Path

import pytest

import kb
from app.cli import main
from sim.engine import Batch
from sim.scenarios import RunSpec, build_case

ROOT = Path(__file__).resolve().parent.parent
EXAMPLES = sorted((ROOT / "examples").glob("*.py"))


@pytest.mark.parametrize("path", EXAMPLES, ids=lambda p: p.name)
def test_example_runs(path):
    proc = subprocess.run([sys.executable, str(path)], capture_output=True, text=True,
                          timeout=300)  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip()


@pytest.fixture(scope="module")
def printed() -> list[str]:
    proc = subprocess.run([sys.executable, str(ROOT / "examples" / "python_api.py")],
                          capture_output=True, text=True, timeout=300, check=True)  # fmt: skip
    return proc.stdout.splitlines()


def cli_json(capsys, *args):
    assert main(list(args)) == 0
    return json.loads(capsys.readouterr().out)


def test_python_api_prints_what_the_command_line_computes(printed, capsys, tmp_path):
    # 1. the rear case, expert-smooth: the metrics, rounded as the example rounds them
    label, _, literal = printed[0].partition(": ")
    assert label == "expert-smooth on rear"
    trace = tmp_path / "rear.csv"
    metrics = cli_json(capsys, "run", "--scenario", "rear", "--controller", "expert-smooth",
                       "--json", "--trace", str(trace))  # fmt: skip
    expected = {k: round(v, 3) for k, v in metrics.items() if isinstance(v, float)}
    assert ast.literal_eval(literal) == expected

    # 2. its rule switches: when the trace's rule changes, and to which
    rows = list(csv.DictReader(trace.open()))
    switches = [(round(float(b["t"]), 2), b["rule_name"])
                for a, b in pairwise(rows) if a["rule"] != b["rule"]]  # fmt: skip
    assert printed[1] == f"rule switches: {switches}"

    # 3. Table 1 against the edited table, unsmoothed expert
    doc = kb.default_document().model_dump(mode="json")
    doc["rules"][0][1]["angular"]["kp"] = 0.8
    edited = tmp_path / "edited.json"
    edited.write_text(json.dumps(doc))
    for line, extra in ((printed[2], ()), (printed[3], ("--kb", str(edited)))):
        m = cli_json(capsys, "run", "--scenario", "rear", "--controller", "expert", "--json",
                     *extra)  # fmt: skip
        got = re.fullmatch(r"(.+?)\s+average deviation ([\d.]+) m, time cost (\S+) s", line)
        assert got, line
        assert got.group(2) == f"{m['average_deviation_m']:.3f}"
        assert got.group(3) == str(m["time_cost_s"])


def test_python_api_batch_means_match_run_specs_through_the_engine(printed):
    table = kb.default_document().to_table()
    for line, controller in zip(printed[4:6], ("pid", "expert-smooth"), strict=True):
        cases = [build_case(RunSpec(scenario="random", controller=controller, seed=s,
                                    duration_s=60.0), table) for s in range(500)]  # fmt: skip
        runs = Batch(cases).run()
        mean = sum(m.average_deviation_m for m in runs) / len(runs)
        assert line == (
            f"{controller:14s} mean average deviation over 500 random flights: {mean:.3f} m"
        )
