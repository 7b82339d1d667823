"""Do no harm on each family's mean (the default) against on every case: what each scope
refuses, computed by hand from per-case metrics; the default's limits on a table that the
per-case limits on two seeds accepted; the scope on the command line and over REST."""

import dataclasses

import numpy as np
import pytest

import kb
from app.tune.command import DEFAULT_HARM, DEFAULT_VALIDATION_SEEDS, parse_seeds
from app.tune.objective import (
    FLOORS,
    PAPER_TERMS,
    TERMS,
    Harm,
    case_terms,
    family_groups,
    group_means,
    parse_harm,
)
from app.tune.search import TuneSpec, split_cases
from sim.engine import evaluate_gains
from sim.scenarios import RunSpec

OVERSHOOT = TERMS.index("overshoot")
LABELS = [("family:lateral", 100), ("family:rear", 100), ("family:lateral", 101),
          ("family:rear", 101)]  # fmt: skip


def _terms(overshoot: list[float]) -> np.ndarray:
    """Terms [n, T]: every term at 1 (well above its floor) but the overshoot."""
    t = np.ones((len(overshoot), len(TERMS)))
    t[:, OVERSHOOT] = overshoot
    return t


def test_family_groups_index_each_case_by_its_scenario_in_first_seen_order():
    assert family_groups(LABELS).tolist() == [0, 1, 0, 1]
    t = np.arange(4 * len(TERMS), dtype=float).reshape(1, 4, len(TERMS))
    means = group_means(t, family_groups(LABELS))
    np.testing.assert_array_equal(means[0, 0], (t[0, 0] + t[0, 2]) / 2)
    np.testing.assert_array_equal(means[0, 1], (t[0, 1] + t[0, 3]) / 2)


def test_the_family_scope_refuses_a_trade_between_one_familys_seeds_the_case_scope_misses():
    # Table 1: lateral overshoot 0.004 m (below the 1 cm floor) and 0.2 m on its two seeds.
    ref = _terms([0.004, 1.0, 0.2, 1.0])
    # The candidate: 0.0104 m and 0.2048 m: within 5 % of each case's limit (the first
    # measured against the floor), but the family's mean 0.1076 m is 5.5 % above Table 1's
    # mean, 0.102 m (over the floor, so the floor does not count).
    cand = _terms([0.0104, 1.0, 0.2048, 1.0])
    groups = family_groups(LABELS)
    by_hand = (0.0104 + 0.2048) / 2 / ((0.004 + 0.2) / 2)
    assert by_hand > 1.05
    assert Harm(5.0, 1.5, "case").feasible(cand[None], ref)[0]
    assert not Harm(5.0, 1.5, "family").feasible(cand[None], ref, groups)[0]
    excess = Harm().excess(cand[None], ref, groups)[0]
    assert excess.shape == (2, len(TERMS))  # one row per family
    assert excess[0, OVERSHOOT] == pytest.approx(by_hand / 1.05 - 1, rel=1e-12)
    assert np.count_nonzero(excess) == 1
    assert Harm().violations(cand, ref, LABELS) == [
        f"family:lateral (mean): overshoot {0.1076:.4g} > {0.102 * 1.05:.4g}"
    ]


def test_the_case_scope_refuses_one_bad_seed_that_the_familys_mean_absorbs():
    ref = _terms([0.2, 1.0, 0.2, 1.0])
    cand = _terms([0.22, 1.0, 0.18, 1.0])  # +10 % on one seed, -10 % on the other
    assert not Harm(5.0, 1.5, "case").feasible(cand[None], ref)[0]
    assert Harm(5.0, 1.5, "family").feasible(cand[None], ref, family_groups(LABELS))[0]


def test_the_floor_still_applies_to_a_familys_mean():
    floor = FLOORS["overshoot"]
    ref = _terms([0.0, 1.0, 0.0, 1.0])  # no overshoot at all: the limit is the floor's
    inside = _terms([floor, 1.0, floor * 1.04, 1.0])
    beyond = _terms([floor * 1.1, 1.0, floor * 1.1, 1.0])
    groups = family_groups(LABELS)
    assert Harm().feasible(inside[None], ref, groups)[0]
    assert not Harm().feasible(beyond[None], ref, groups)[0]


def test_the_family_scope_needs_the_cases_families():
    with pytest.raises(ValueError, match=r"need each case.s family"):
        Harm().excess(_terms([0.1] * 4)[None], _terms([0.1] * 4))


@pytest.mark.parametrize(
    ("text", "expected"),
    [
        ("5,1.5", Harm(5.0, 1.5, "family")),
        ("3,2,case", Harm(3.0, 2.0, "case")),
        (" 5 , 1.5 , family ", Harm(5.0, 1.5, "family")),
        ("off", None),
    ],
)
def test_the_harm_flag_reads_the_scope_family_by_default(text, expected):
    assert parse_harm(text) == expected


@pytest.mark.parametrize("text", ["5,1.5,seed", "5", "5,1.5,case,x"])
def test_a_bad_harm_flag_says_what_to_write(text):
    with pytest.raises(ValueError, match=r"scope is family|PCT,MULTIPLE"):
        parse_harm(text)


OLD_DEFAULT = (Harm(5.0, 1.5, "case"), (100, 101))
"""Do no harm before: every case of two validation seeds per family."""
FAMILIES_SHORT = ("family:lateral", "family:rear")
BASE = dataclasses.replace(RunSpec(), duration_s=10.0)
TABLE = kb.default_document().to_table()


def test_the_default_refuses_a_table_the_old_default_accepted_from_its_family_means():
    new_harm, new_seeds = Harm(), parse_seeds(DEFAULT_VALIDATION_SEEDS)
    old_harm, old_seeds = OLD_DEFAULT
    assert set(old_seeds) < set(new_seeds) and new_harm == parse_harm(DEFAULT_HARM)
    spec = TuneSpec(scenarios=FAMILIES_SHORT, base=BASE, validation=FAMILIES_SHORT,
                    validation_seeds=new_seeds)  # fmt: skip
    cases, labels = split_cases(spec, "validation", TABLE, "expert-smooth")
    rng = np.random.default_rng(7)  # tables around Table 1, each gain x 0.8..1.25
    gains = TABLE.gains[None] * rng.uniform(0.8, 1.25, size=(60, *TABLE.gains.shape))
    terms = case_terms(evaluate_gains(cases, np.concatenate([TABLE.gains[None], gains])))
    ref, cands = terms[0], terms[1:]
    old_rows = np.array([s in old_seeds for _, s in labels])
    old_ok = old_harm.feasible(cands[:, old_rows], ref[old_rows])
    new_ok = new_harm.feasible(cands, ref, family_groups(labels))
    flipped = np.flatnonzero(old_ok & ~new_ok)
    assert len(flipped) > 0, "no table the old default accepted and the new one refuses"
    k = int(flipped[0])
    # By hand: the family means over the ten seeds, against Table 1's, at 5 % (floors kept).
    floor = np.array([FLOORS[t] for t in TERMS])
    factor = np.array([1.05 if t in PAPER_TERMS else 1.5 for t in TERMS])
    broken = []
    for fam in FAMILIES_SHORT:
        rows = np.array([n == fam for n, _ in labels])
        mean_c, mean_r = cands[k, rows].mean(axis=0), ref[rows].mean(axis=0)
        broken += [(fam, TERMS[i]) for i in range(len(TERMS))
                   if mean_c[i] > np.maximum(mean_r[i], floor[i]) * factor[i]]  # fmt: skip
        # and every case of the old seeds within its own limit
        old = rows & old_rows
        assert np.all(cands[k, old] <= np.maximum(ref[old], floor) * factor)
    assert broken, "the family means keep every limit"
    words = new_harm.violations(cands[k], ref, labels, limit=100)
    assert len(words) == len(broken)
    assert all(w.startswith(f"{f} (mean): {t} ") for w, (f, t) in zip(words, broken, strict=True))
