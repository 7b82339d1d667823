"""The paper's claims as this simulation measures them, and README saying exactly that."""

import re
from pathlib import Path

import pytest

import kb
from app.cli import main
from sim.controllers import CONTROLLER_NAMES
from sim.engine import Batch
from sim.scenarios import RunSpec, build_case

README = Path(__file__).resolve().parent.parent / "README.md"


@pytest.fixture(scope="module")
def rear():
    table = kb.default_document().to_table()
    cases = [build_case(RunSpec(scenario="rear", controller=n), table) for n in CONTROLLER_NAMES]
    return dict(zip(CONTROLLER_NAMES, Batch(cases).run(), strict=True))


def test_expert_smooth_beats_the_traditional_pid_where_the_paper_says(rear):
    pid, smooth = rear["pid"], rear["expert-smooth"]
    assert smooth.average_deviation_m < pid.average_deviation_m
    assert smooth.overshoot_m < pid.overshoot_m
    assert smooth.peak_deviation_m < pid.peak_deviation_m
    assert smooth.path_length_m < pid.path_length_m


def test_smoothing_at_least_halves_the_switching_jumps(rear):
    hard, smooth = rear["expert"], rear["expert-smooth"]
    assert hard.rule_switches >= 2 and smooth.rule_switches == hard.rule_switches
    for channel in ("linear", "angular"):
        assert smooth.max_control_jump[channel] <= 0.5 * hard.max_control_jump[channel]


def test_time_smoothing_also_halves_them():
    table = kb.default_document().to_table()
    spec = RunSpec(scenario="rear", smoothing="time")
    hard = Batch([build_case(RunSpec(scenario="rear", controller="expert"), table)]).run()[0]
    smooth = Batch([build_case(spec, table)]).run()[0]
    for channel in ("linear", "angular"):
        assert smooth.max_control_jump[channel] <= 0.5 * hard.max_control_jump[channel]


def _block(name):
    text = README.read_text()
    m = re.search(rf"<!-- {name} -->\n```\n(.*?)\n```\n<!-- /{name} -->", text, re.S)
    assert m, f"README has no block {name}"
    return m.group(1)


def test_readme_shows_the_comparison_as_measured(capsys):
    assert main(["compare", "--scenario", "rear"]) == 0
    assert capsys.readouterr().out.rstrip("\n") == _block("compare:rear")


def test_readme_shows_the_sweep_as_measured(capsys):
    assert main(["sweep", "--scenario", "rear"]) == 0
    assert capsys.readouterr().out.rstrip("\n") == _block("sweep:rear")
