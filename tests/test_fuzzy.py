"""The fuzzy PID (`fuzzy-pid`): the knowledge base read fuzzily. The kernel's compiled
membership arithmetic gives the fuzzy logic library's (simpful's) Sugeno inference, the terms
cross at the table's thresholds, the controller tracks, and its scheduler follows the
knowledge base."""

from __future__ import annotations

import json
import math
import re
from pathlib import Path

import numpy as np
import pytest
from fastapi.testclient import TestClient

import kb
from app.cli import main
from app.flags import options_markdown
from app.main import create_app
from app.settings import Settings
from kb.fuzzy import fuzzy_rule_base
from sim import controllers as C
from sim import layout as L
from sim import params as P
from sim import target
from sim.engine import Case, Pool, simulate
from sim.expert import GAIN_NAMES, RuleTable
from sim.params import ParameterError
from sim.scenarios import RunSpec, build_case

TABLE = kb.default_document().to_table()  # Table 1: e_l 3 and 5 m, |e_a| 60 and 120 deg
GAIN_COLS = [L.R_GAIN0 + i for i in range(6)]


def _sample_points(table: RuleTable, scheduler: C.FuzzyScheduler, n: int, seed: int):
    """n points (e_l [m], e_a [rad]) over and beyond the thresholds: a quarter exactly on a
    threshold or a transition's edge of one axis (the other drawn at random), the rest
    uniform over e_l in [0, 1.6 x the last threshold] and e_a in [-pi, pi]."""
    rng = np.random.default_rng(seed)
    fz = fuzzy_rule_base(table, scheduler)
    h_l, h_a = fz.half_widths
    d = table.distance_thresholds_m
    a = table.angle_thresholds_rad
    special_l = np.concatenate([d, d - h_l, d + h_l])
    special_a = np.concatenate([a, a - h_a, a + h_a])
    top = 1.6 * float(d[-1])
    e_l = rng.uniform(0.0, top, n)
    e_a = rng.uniform(-math.pi, math.pi, n)
    k = n // 8
    e_l[:k] = rng.choice(special_l, k)
    sign = rng.choice([-1.0, 1.0], k)
    e_a[k : 2 * k] = sign * rng.choice(special_a, k)
    return e_l, e_a


def _kernel_gains(table: RuleTable, scheduler: C.FuzzyScheduler, e_l, e_a):
    """The gains the kernel puts in force in its first period for robots that see the
    target at distance e_l and bearing e_a: each robot at the origin with yaw -e_a, the
    target held at (e_l, 0). Returns (the recorded e_l, e_a, gains [n, 6])."""
    ctl = C.fuzzy_pid(table, scheduler)
    pool = Pool(capacity=len(e_l))
    for el, ea in zip(e_l, e_a, strict=True):
        pool.add(Case(target.hold(float(el), 0.0), ctl, start=(0.0, 0.0, -float(ea)),
                      duration_s=0.02))  # fmt: skip
    rec = pool.advance(1, record=True)
    assert rec is not None
    return rec[:, 0, L.R_EL], rec[:, 0, L.R_EA], rec[:, 0][:, GAIN_COLS]


@pytest.mark.parametrize(
    "scheduler",
    [C.FuzzyScheduler(), C.FuzzyScheduler(overlap_l=1.0, overlap_a=0.3, tnorm="min")],
    ids=["product-defaults", "min-wide-narrow"],
)
def test_kernel_gains_equal_the_fuzzy_librarys_inference_at_1000_points(scheduler):
    e_l, e_a = _sample_points(TABLE, scheduler, 1000, seed=19)
    got_l, got_a, got = _kernel_gains(TABLE, scheduler, e_l, e_a)
    # the robots saw the sampled points, thresholds and edges exactly
    assert np.array_equal(got_l, e_l) and np.array_equal(got_a, e_a)
    assert np.isin(TABLE.distance_thresholds_m, got_l).all()
    assert np.isin(TABLE.angle_thresholds_rad, np.abs(got_a)).all()
    fz = fuzzy_rule_base(TABLE, scheduler)
    expected = np.array([fz.gains(el, abs(ea)) for el, ea in zip(e_l, e_a, strict=True)])
    assert np.max(np.abs(got - expected)) <= 1e-9
    # the points cover the transitions: many blend two or four cells
    blended = ~np.isclose(expected[:, None, :], TABLE.gains.reshape(-1, 6)[None]).all(axis=2)
    assert blended.all(axis=1).sum() > 200


def test_terms_cross_at_the_thresholds_and_sum_to_one():
    fz = fuzzy_rule_base(TABLE)
    h_l, h_a = fz.half_widths
    assert (h_l, h_a) == pytest.approx((0.5 * 1.0, 0.5 * math.radians(30.0)))
    for var, prefix, thresholds, top in (
        ("e_l", "d", TABLE.distance_thresholds_m, 8.0),
        ("abs_e_a", "a", TABLE.angle_thresholds_rad, math.pi),
    ):
        lv = fz.system._lvs[var]
        for k, t in enumerate(thresholds):
            mu = lv.get_values(float(t))
            assert mu[f"{prefix}{k}"] == pytest.approx(0.5, abs=1e-15)
            assert mu[f"{prefix}{k + 1}"] == pytest.approx(0.5, abs=1e-15)
        for x in np.linspace(0.0, top, 97):
            assert sum(lv.get_values(float(x)).values()) == pytest.approx(1.0)


def test_at_a_cells_centre_the_fuzzy_gains_are_the_cells_own():
    ctl_rows = [1.5, 4.0, 7.0]  # centres of 0-3, 3-5 and beyond 5 m (outside the transitions)
    cols = [math.radians(20.0), math.radians(90.0), math.radians(160.0)]
    e_l = np.repeat(ctl_rows, 3)
    e_a = np.tile(cols, 3)
    _, _, got = _kernel_gains(TABLE, C.FuzzyScheduler(), e_l, e_a)
    assert np.array_equal(got, TABLE.gains.reshape(9, 6))


def test_a_one_rule_table_makes_the_fuzzy_pid_the_fixed_gain_pid():
    gains = (0.5, 0.05, 0.1, 0.3, 0.01, 0.02)
    one = RuleTable.single_rule(gains)
    case = lambda ctl: Case(target.rear(), ctl, duration_s=6.0)  # noqa: E731
    fuzzy = simulate(case(C.fuzzy_pid(one))).trace.columns
    pid = simulate(case(C.traditional_pid(gains))).trace.columns
    for name in ("x", "y", "u_linear", "u_angular", *GAIN_NAMES):
        assert np.array_equal(fuzzy[name], pid[name]), name


def test_the_scheduler_follows_the_knowledge_base():
    scheduler = C.FuzzyScheduler()
    points_l = np.array([4.0, 3.0, 3.2, 5.0])
    points_a = np.array([math.radians(30.0)] * 4)
    _, _, before = _kernel_gains(TABLE, scheduler, points_l, points_a)
    # one cell's gains changed (3-5 m, ahead): its centre gives the new gains, the points of
    # its transitions move by the cell's membership there, a point outside it does not move
    gains = TABLE.gains.copy()
    gains[1, 0] = [0.9, 0.2, 0.3, 0.6, 0.05, 0.1]
    edited = TABLE.with_gains(gains)
    _, _, after = _kernel_gains(edited, scheduler, points_l, points_a)
    assert np.array_equal(after[0], gains[1, 0])
    mu = np.array([0.5, (3.2 - 2.5) / 1.0])  # the cell's e_l membership at 3.0 and 3.2 m
    expected = before[1:3] + mu[:, None] * (gains[1, 0] - TABLE.gains[1, 0])
    assert np.allclose(after[1:3], expected, atol=1e-12)
    assert not np.allclose(after[1:3], before[1:3])
    assert np.allclose(after[3], 0.5 * gains[1, 0] + 0.5 * TABLE.gains[2, 0], atol=1e-12)
    # thresholds moved: the crossover moves with them (4 m is now the e_l threshold)
    moved = RuleTable(np.array([2.0, 4.0]), TABLE.distance_above, TABLE.angle_thresholds_rad,
                      TABLE.angle_above, TABLE.gains, TABLE.rule_names)  # fmt: skip
    _, _, at_new = _kernel_gains(moved, scheduler, np.array([4.0]), points_a[:1])
    assert np.allclose(at_new[0], 0.5 * TABLE.gains[1, 0] + 0.5 * TABLE.gains[2, 0])
    assert not np.allclose(at_new[0], before[0])


def test_a_knowledge_base_swapped_in_a_run_reaches_the_fuzzy_scheduler_at_the_next_step():
    ctl = C.fuzzy_pid(TABLE)
    pool = Pool(capacity=1)
    slot = pool.add(Case(target.hold(4.0, 0.0), ctl, duration_s=10.0))
    first = pool.advance(1, record=True)
    gains = TABLE.gains.copy()
    gains[1, 0] = [0.9, 0.2, 0.3, 0.6, 0.05, 0.1]
    pool.set_table(slot, TABLE.with_gains(gains))
    second = pool.advance(1, record=True)
    assert first is not None and second is not None
    assert np.array_equal(first[0, 0, GAIN_COLS], TABLE.gains[1, 0])
    assert np.array_equal(second[0, 0, GAIN_COLS], gains[1, 0])


def test_fuzzy_pid_reaches_a_static_target():
    res = simulate(Case(target.hold(3.0, 2.0), C.fuzzy_pid(TABLE), duration_s=20.0))
    c = res.trace.columns
    assert c["e_l"][-1] < 0.1  # the settling tolerance of the metrics
    assert res.metrics.final_distance_m is not None and res.metrics.final_distance_m < 0.1
    assert res.metrics.time_cost_s is not None and res.metrics.time_cost_s < 15.0


@pytest.mark.parametrize("scenario", ["rear", "circle"])
def test_fuzzy_pid_follows_a_moving_target_with_bounded_error(scenario):
    tgt = target.rear() if scenario == "rear" else target.circle()
    fz = simulate(Case(tgt, C.fuzzy_pid(TABLE), duration_s=30.0))
    ex = simulate(Case(tgt, C.expert_smooth(TABLE), duration_s=30.0))
    c = fz.trace.columns
    late = c["t"] > 10.0
    assert np.max(c["e_l"][late]) < 1.5
    # within a factor of the paper's controller on the same flight
    assert fz.metrics.average_distance_m < 1.5 * ex.metrics.average_distance_m + 0.1


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [
        ({"overlap_l": 0.0}, "fuzzy_overlap_l"),
        ({"overlap_l": 1.5}, "fuzzy_overlap_l"),
        ({"overlap_a": math.nan}, "fuzzy_overlap_a"),
        ({"overlap_a": -0.2}, "fuzzy_overlap_a"),
        ({"tnorm": "max"}, "fuzzy_tnorm"),
    ],
)
def test_bad_fuzzy_parameters_are_named(kwargs, field):
    ctl = C.fuzzy_pid(TABLE, C.FuzzyScheduler(**kwargs))
    with pytest.raises(ParameterError) as err:
        Pool(capacity=1).add(Case(target.rear(), ctl))
    assert err.value.field == field
    assert P.PARAMS[field].bounds_text() in err.value.message


# --- selectable wherever a controller is -----------------------------------------------------


def test_compare_and_run_select_the_fuzzy_pid_with_its_options(capsys) -> None:
    opts = ["--scenario", "rear", "--duration", "4", "--fuzzy-overlap-a", "1", "--fuzzy-tnorm",
            "min"]  # fmt: skip
    assert main(["compare", *opts, "--controllers", "fuzzy-pid,expert-smooth", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert list(out) == ["fuzzy-pid", "expert-smooth"]
    assert main(["run", *opts, "--controller", "fuzzy-pid", "--json"]) == 0
    ran = json.loads(capsys.readouterr().out)
    assert ran == out["fuzzy-pid"]
    spec = RunSpec(scenario="rear", controller="fuzzy-pid", duration_s=4.0, fuzzy_overlap_a=1.0,
                   fuzzy_tnorm="min")  # fmt: skip
    assert simulate(build_case(spec, TABLE)).metrics.to_dict() == ran
    # the options reach the scheduler: the default overlap flies another run
    assert main(["run", "--scenario", "rear", "--duration", "4", "--controller", "fuzzy-pid",
                 "--json"]) == 0  # fmt: skip
    assert json.loads(capsys.readouterr().out) != ran


@pytest.mark.parametrize(
    ("flag", "value", "words"),
    [("--fuzzy-overlap-l", "0", "--fuzzy-overlap-l: must be > 0"),
     ("--fuzzy-overlap-a", "1.5", "--fuzzy-overlap-a: must be <= 1"),
     ("--fuzzy-tnorm", "max", "invalid choice: 'max'")],
)  # fmt: skip
def test_run_refuses_a_bad_fuzzy_option_naming_its_flag(capsys, flag, value, words) -> None:
    try:
        code = main(["run", "--controller", "fuzzy-pid", flag, value])
    except SystemExit as stop:  # argparse's own refusal of a choice
        code = stop.code
    err = capsys.readouterr().err
    assert code == 2 and words in err and "Traceback" not in err


def test_rest_compare_runs_the_fuzzy_pid_and_names_a_bad_option(tmp_path: Path) -> None:
    settings = Settings(db_url=f"sqlite:///{tmp_path / 'kb.db'}")
    with TestClient(create_app(settings)) as client:
        body = {"scenario": "circle", "duration_s": 3.0, "trajectory_points": 10,
                "controllers": ["fuzzy-pid", "pid"]}  # fmt: skip
        r = client.post("/api/compare", json=body)
        assert r.status_code == 200, r.text
        assert list(r.json()["metrics"]) == ["fuzzy-pid", "pid"]
        assert "fuzzy-pid" in client.get("/api/meta").json()["controllers"]
        r = client.post("/api/compare", json={**body, "fuzzy_tnorm": "max"})
        assert r.status_code == 422 and "fuzzy_tnorm" in r.text and "Traceback" not in r.text
        r = client.post("/api/compare", json={**body, "fuzzy_overlap_a": 0})
        assert r.status_code == 422 and "fuzzy_overlap_a" in r.text


def test_docs_model_lists_the_fuzzy_options_as_the_parameters_define_them() -> None:
    text = (Path(__file__).resolve().parent.parent / "docs" / "model.md").read_text()
    m = re.search(r"<!-- options:fuzzy -->\n(.*?)\n<!-- /options:fuzzy -->", text, re.S)
    assert m is not None
    assert m.group(1) == options_markdown(("fuzzy_overlap_l", "fuzzy_overlap_a", "fuzzy_tnorm"))
