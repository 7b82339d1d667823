"""Train, validate, test: validation (not training) chooses what `tune` returns, early stopping
watches validation, the table's search started from the tuned PID flies like that PID before
its first step, "do no harm" refuses a candidate that breaks a limit on one validation case,
the report's paired bootstrap, and bad splits refused with a clear message. Short cases."""

import dataclasses
import math

import numpy as np
import pytest

import kb
from app.cli import main
from app.tune.check import Group, bootstrap, check
from app.tune.fair import acquire, pid_table
from app.tune.objective import (
    FLOORS,
    PAPER_TERMS,
    TERMS,
    Harm,
    case_scores,
    case_terms,
    family_groups,
    score,
)
from app.tune.search import Candidate, LocalEvaluator, TuneSpec, _Search, split_cases, tune
from sim.controllers import TRADITIONAL_GAINS
from sim.engine import evaluate_gains, simulate
from sim.scenarios import RunSpec, build_case
from sim.target import resolve

BASE = dataclasses.replace(RunSpec(), duration_s=8.0)
TABLE = kb.default_document().to_table()
# Training on the fixed rear flight alone, choosing on generated rear flights and jumps: what is
# best on the one training flight is not what is best on the others.
SPEC = TuneSpec(scenarios=("rear",), budget=150, base=BASE, sigma0=0.3,
                validation=("family:rear", "family:jumps"),
                validation_seeds=(100, 101))  # fmt: skip
NOT_JUMP = [i for i, t in enumerate(TERMS) if t != "jump"]


def validation_terms(spec: TuneSpec, gains: np.ndarray) -> np.ndarray:
    """Terms [n_validation, T] of a table's gains, flown again here."""
    cases, _ = split_cases(spec, "validation", TABLE, "expert-smooth")
    return case_terms(evaluate_gains(cases, gains[None]))[0]


@pytest.fixture(scope="module")
def plain_result():
    return tune(SPEC, TABLE)


def test_validation_not_training_chooses_the_result(plain_result):
    r = plain_result
    assert r.selected_by == "validation"
    tc = r.training_choice
    assert tc is not None and tc.validation_objective is not None
    # They disagree: the best on training is not the best on validation.
    assert tc.objective < r.objective and r.validation_objective < tc.validation_objective
    # What is returned is what its gains do on the validation flights, flown again.
    ref = validation_terms(SPEC, TABLE.gains)
    j = score(validation_terms(SPEC, r.gains)[None], ref, SPEC.weights, SPEC.aggregate)[0]
    assert j == pytest.approx(r.validation_objective, rel=1e-12)
    s = _Search(SPEC, TABLE, LocalEvaluator, None, None)
    tc_gains = s.par.gains(tc.x[None])[0]
    j_tc = score(validation_terms(SPEC, tc_gains)[None], ref, SPEC.weights, SPEC.aggregate)[0]
    assert j_tc == pytest.approx(tc.validation_objective, rel=1e-12) and j < j_tc
    # Every point of the learning curve has both sides; the chosen validation objective
    # never gets worse.
    vals = [p["validation"] for p in r.curve]
    assert all(v is not None for v in vals) and vals == sorted(vals, reverse=True)


def test_early_stopping_ends_when_validation_stops_improving():
    spec = dataclasses.replace(SPEC, budget=5000, patience=3)
    r = tune(spec, TABLE)
    assert r.stop_reason.startswith("early stop") and r.evaluations < 5000
    # No improvement in the last `patience` generations (the last point may still move: the
    # last generation's best are validated after the loop).
    last = [p["validation"] for p in r.curve][-4:-1]
    assert len(set(last)) == 1


def test_the_table_started_from_the_tuned_pid_flies_like_it_before_its_first_step():
    spec = TuneSpec(scenarios=("family:rear", "family:lateral"), seeds=2, budget=40, base=BASE,
                    start="pid")  # fmt: skip
    acq = acquire(spec, TABLE)
    assert acq.pid is not None and acq.from_pid is not None and acq.from_reference is None
    pid_gains = acq.pid.gains[0, 0]
    start = pid_table(TABLE, pid_gains)
    assert np.array_equal(acq.from_pid.start_gains, start.gains)
    # Every metric but the switch jump (a PID has no switch) is the tuned PID's, to rounding.
    np.testing.assert_allclose(acq.from_pid.start_terms[:, NOT_JUMP],
                               acq.pid.terms[:, NOT_JUMP], rtol=1e-12, atol=1e-15)  # fmt: skip
    # And so is the flight itself, step by step.
    run = dataclasses.replace(BASE, scenario="family:lateral", seed=1)
    tgt = resolve("family:lateral", 1)
    as_table = simulate(build_case(dataclasses.replace(run, controller="expert-smooth"), start,
                                   tgt))  # fmt: skip
    pid_run = dataclasses.replace(run, controller="pid", pid_gains=tuple(pid_gains))
    as_pid = simulate(build_case(pid_run, TABLE, tgt))
    for col in ("x", "y", "u_linear", "u_angular"):
        a, b = as_table.trace.columns[col], as_pid.trace.columns[col]
        np.testing.assert_allclose(a, b, rtol=0, atol=1e-12)


def test_the_table_is_kept_from_whichever_start_is_better_on_validation():
    spec = dataclasses.replace(SPEC, budget=30, start="both")
    acq = acquire(spec, TABLE)
    a, b = acq.from_reference, acq.from_pid
    assert a is not None and b is not None
    better = a if a.validation_objective <= b.validation_objective else b
    assert acq.chosen is better
    assert acq.chosen_start == ("Table 1" if better is a else "the tuned PID in every cell")


def _one_case_limits(terms: np.ndarray, reference: np.ndarray) -> tuple[float, float, int]:
    """A worse_pct that exactly one validation case breaks (the jumps left free), one that no
    case breaks, and that case."""
    floor = np.array([FLOORS[t] for t in TERMS])
    ratio = terms / np.maximum(reference, floor)
    worst = ratio[:, [TERMS.index(t) for t in PAPER_TERMS]].max(axis=1)
    order = np.argsort(worst)
    top, second = worst[order[-1]], max(worst[order[-2]], 1.0)
    assert top > second
    between = ((top + second) / 2 - 1) * 100
    return between, (top - 1) * 100 * 1.001, int(order[-1])


def test_do_no_harm_refuses_a_candidate_that_breaks_a_limit_on_one_validation_case(plain_result):
    r = plain_result
    ref = validation_terms(SPEC, TABLE.gains)
    terms = validation_terms(SPEC, r.gains)
    assert r.validation_objective < r.start_validation_objective  # it is better on the whole
    strict_pct, loose_pct, case = _one_case_limits(terms, ref)
    for pct, kept in ((strict_pct, "start"), (loose_pct, "candidate")):
        harm = Harm(pct, 1000.0, "case")
        broken = harm.excess(terms[None], ref)[0].max(axis=1) > 0
        assert broken.sum() == (1 if kept == "start" else 0) and (kept != "start" or broken[case])
        s = _Search(dataclasses.replace(SPEC, harm=harm), TABLE, LocalEvaluator, None, None)
        start = Candidate(np.zeros(s.par.n), 0, 1.0, 1.0, s.ref_tr)
        cand = Candidate(np.ones(s.par.n), 1, r.objective, r.objective, r.terms)
        s._validated([start, cand], np.stack([ref, terms]))
        assert s.chosen is (start if kept == "start" else cand)
        assert cand.feasible is (kept == "candidate") and start.feasible is True


def test_the_acquisition_keeps_a_table_within_the_limits_over_a_better_one_beyond(plain_result):
    from app.tune.fair import _key

    harm = Harm(5.0, 1.5)
    ref = validation_terms(SPEC, TABLE.gains)
    start = pid_table(TABLE, TRADITIONAL_GAINS)  # the plain PID: beyond a limit from the start
    r = tune(dataclasses.replace(SPEC, harm=harm, budget=30), TABLE, start=start)
    # The result says how far beyond the limits it is, as the limits measure it here.
    assert r.feasible is False and r.violation > 0
    groups = family_groups(r.validation_labels)
    excess = harm.excess(validation_terms(SPEC, r.gains)[None], ref, groups)
    assert r.violation == pytest.approx(excess[0].sum(), rel=1e-12)
    inside = dataclasses.replace(r, violation=0.0, validation_objective=0.95)
    beyond = dataclasses.replace(r, violation=0.3, validation_objective=0.80)
    assert min((beyond, inside), key=_key) is inside


@pytest.mark.parametrize("scope", ["family", "case"])
def test_with_do_no_harm_the_result_keeps_every_limit_on_validation(plain_result, scope):
    harm = Harm(5.0, 1.5, scope)
    ref = validation_terms(SPEC, TABLE.gains)
    groups = family_groups(plain_result.validation_labels)
    if scope == "case":  # the search without limits breaks one on a case (its family means
        # are all better than Table 1's: tests/test_tune_harm.py has the family's refusals)
        assert not harm.feasible(validation_terms(SPEC, plain_result.gains)[None], ref)[0]
    r = tune(dataclasses.replace(SPEC, harm=harm), TABLE)
    assert r.feasible is True
    assert harm.feasible(validation_terms(SPEC, r.gains)[None], ref, groups)[0]
    assert r.validation_objective <= r.start_validation_objective


def test_the_paired_bootstrap_brackets_the_mean_and_says_which_way():
    rng = np.random.default_rng(1)
    for shift, verdict in ((-0.2, "better"), (0.2, "worse"), (0.0, "no clear difference")):
        g = Group("test", "test", [("a", s) for s in range(30)] + [("b", s) for s in range(20)])
        base = rng.uniform(0.5, 1.5, 50)
        g.scores = {"x": base + shift + rng.normal(0, 0.02, 50), "y": base}
        out = bootstrap([g], "x", "y", seed=0)
        d = g.scores["x"] - g.scores["y"]
        assert out["mean"] == pytest.approx(d.mean()) and out["low"] < d.mean() < out["high"]
        half = 1.96 * d.std(ddof=1) / math.sqrt(len(d))  # the normal interval, for scale
        assert out["high"] - out["low"] == pytest.approx(2 * half, rel=0.25)
        assert verdict in out["verdict"]


def test_the_check_scores_each_controller_against_table_1_from_its_own_flights():
    spec = TuneSpec(scenarios=("family:rear",), seeds=2, budget=20, base=BASE,
                    validation=("family:rear",), validation_seeds=(100,),
                    test=("family:jumps",), test_seeds=(200, 201))  # fmt: skip
    tuned = dataclasses.replace(TABLE, gains=TABLE.gains * 1.2)
    pid = (0.35, 0.05, 0.07, 0.22, 0.01, 0.04)
    chk = check(spec, TABLE, tuned, pid)
    assert [g.split for g in chk.groups] == ["train", "validation", "test"]
    test = chk.groups[-1]
    cases, _ = split_cases(spec, "test", TABLE, "pid", pid)
    want = case_terms(evaluate_gains(cases, np.array(pid).reshape(1, 1, 1, 6)))[0]
    np.testing.assert_array_equal(test.terms["tuned PID"], want)
    cases, _ = split_cases(spec, "test", TABLE, "expert-smooth")
    t1, tu = case_terms(evaluate_gains(cases, np.stack([TABLE.gains, tuned.gains])))
    np.testing.assert_array_equal(test.terms["tuned table"], tu)
    want_j = case_scores(tu[None], t1, spec.weights)[0].mean()
    assert test.objective("tuned table") == pytest.approx(want_j, rel=1e-12)
    assert chk.targets is not None and chk.bootstrap is not None
    assert test.left_out == ("family:jumps",)


def test_pairs_run_only_the_pairs_asked_for_and_change_nothing_else():
    cases, _ = split_cases(SPEC, "validation", TABLE, "expert-smooth")
    gains = np.stack([TABLE.gains, TABLE.gains * 1.3])
    full = evaluate_gains(cases, gains)
    pairs = np.array([[True, False, False, True], [False, True, True, False]])
    part = evaluate_gains(cases, gains, pairs=pairs)
    np.testing.assert_array_equal(part[pairs], full[pairs])
    assert np.isnan(part[~pairs]).all()


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--test", "family:nope"], "--test: unknown scenario family 'nope'"),
        (["--validation", "family:nope"], "--validation: unknown scenario family 'nope'"),
        (["--scenarios", "none"], "--scenarios: name at least one scenario"),
        (["--validation-seeds", ""], "--validation-seeds: name at least one seed"),
        (["--test-seeds", "5..2"], "--test-seeds: '5..2': the range ends before it starts"),
        (["--harm=-5,1.5"], "--harm: the percentage must be in [0, 1000] (got -5.0)"),
        (["--harm", "5,0.5"], "--harm: the jumps' multiple must be in [1, 1000]"),
        (["--harm", "5,1.5,seed"], "--harm: 'seed': the scope is family"),
        (["--tail", "cvar:2"], "--tail: the share alpha must be in (0, 1]"),
        (["--tail-weight=-1"], "--tail-weight: must be in [0, 1]"),
        (["--smoothness=-0.1"], "--smoothness: must be in [0, 100]"),
        (["--validation-seeds", "0..1"], "is also a train case"),
    ],
)
def test_bad_splits_and_limits_are_one_message_and_exit_2(capsys, tmp_path, args, message):
    out = tmp_path / "tuned.json"
    code = main(["tune", "--quiet", "--scenarios", "family:rear", "--duration", "2", "--budget",
                 "4", *args, "--out", str(out)])  # fmt: skip
    err = capsys.readouterr().err
    assert code == 2 and message in err and "Traceback" not in err, err
    assert not out.exists()
