"""The paper's claims as this simulation measures them, and docs/paper.md saying exactly that."""

import pytest
from docs_support import FIGURES, block_pattern

import kb
from app.cli import main
from sim.controllers import CONTROLLER_NAMES
from sim.engine import Batch
from sim.scenarios import RunSpec, build_case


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
    m = block_pattern(name).search(FIGURES.read_text())
    assert m, f"{FIGURES.name} has no block {name}"
    return m.group(2)


def test_readme_shows_the_comparison_as_measured(capsys):
    assert main(["compare", "--scenario", "rear"]) == 0
    assert capsys.readouterr().out.rstrip("\n") == _block("compare:rear")


def test_readme_shows_the_sweep_as_measured(capsys):
    assert main(["sweep", "--scenario", "rear"]) == 0
    assert capsys.readouterr().out.rstrip("\n") == _block("sweep:rear")
