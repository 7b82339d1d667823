"""The check of an acquisition: every split's cases (train, validation, test) flown by Table 1,
the tuned table, the plain PID (the paper's ordinary-pursuit gains) and the tuned PID; the
terms per family and split; the objective; the issue's targets on the test families; a
paired bootstrap of the tuned table against the tuned PID over the test cases.

Everything here is recomputed from the documents' gains, not copied from the searches: what
the report says is what the tables fly. JSON-ready through `to_dict`.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from app.tune.objective import JUMP_TERMS, PAPER_TERMS, TERMS, case_scores, case_terms
from app.tune.search import SEEDED_SCENARIOS, TuneSpec, search_cases
from sim.engine import evaluate_gains
from sim.expert import GAIN_NAMES, RuleTable
from sim.target import BUILTIN, FAMILY_PREFIX

__all__ = [
    "CONTROLLERS",
    "Check",
    "Group",
    "bootstrap",
    "check",
    "heatmap",
    "held_out_groups",
    "result_heatmap",
]

CONTROLLERS = ("Table 1", "tuned table", "plain PID", "tuned PID")
BOOTSTRAP_RESAMPLES = 2000
LEVEL = 0.95
TARGET_WORSE_PCT = 5.0
TARGET_JUMP_MULTIPLE = 1.5


@dataclass
class Group:
    """One group of cases (a split, or the held-out cases of a run without a test split):
    the terms [n, len(TERMS)] and per-case scores [n] (1 = Table 1) of each controller."""

    split: str
    title: str
    labels: list[tuple[str, int]]
    terms: dict[str, np.ndarray] = field(default_factory=dict)
    scores: dict[str, np.ndarray] = field(default_factory=dict)
    left_out: tuple[str, ...] = ()  # scenarios in no other split

    @property
    def families(self) -> list[str]:
        return list(dict.fromkeys(name for name, _ in self.labels))

    def rows(self, family: str | None) -> np.ndarray:
        return np.array([family is None or n == family for n, _ in self.labels])

    def means(self, controller: str, family: str | None = None) -> np.ndarray:
        return np.asarray(self.terms[controller][self.rows(family)].mean(axis=0))

    def objective(self, controller: str, family: str | None = None) -> float:
        return float(self.scores[controller][self.rows(family)].mean())


@dataclass
class Check:
    groups: list[Group]
    controllers: tuple[str, ...]
    bootstrap: dict[str, Any] | None
    targets: dict[str, Any] | None

    def to_dict(self) -> dict[str, Any]:
        return {
            "controllers": list(self.controllers),
            "terms": list(TERMS),
            "groups": [_group_dict(g, self.controllers) for g in self.groups],
            "tuned_table_vs_tuned_pid": self.bootstrap,
            "targets": self.targets,
        }


def _num(v: float) -> float | None:
    return float(v) if math.isfinite(v) else None


def _group_dict(g: Group, controllers: tuple[str, ...]) -> dict[str, Any]:
    fams: dict[str, Any] = {}
    for fam in [*g.families, None]:
        key = "all" if fam is None else fam
        fams[key] = {
            c: {"objective": _num(g.objective(c, fam)),
                **{t: _num(v) for t, v in zip(TERMS, g.means(c, fam), strict=True)}}
            for c in controllers
        }  # fmt: skip
        fams[key]["cases"] = int(g.rows(fam).sum())
    return {"split": g.split, "title": g.title, "left_out": list(g.left_out),
            "cases": [f"{n}:{s}" for n, s in g.labels], "families": fams}  # fmt: skip


def held_out_groups(spec: TuneSpec, seeds: int = 3) -> list[tuple[str, str, list[str], list[int]]]:
    """Without a test split: seeds after the searched ones of the seeded training scenarios,
    and the built-in scenarios not searched (seed 0), as before the splits existed."""
    out = []
    seeded = [s for s in spec.scenarios
              if s in SEEDED_SCENARIOS or s.startswith(FAMILY_PREFIX)]  # fmt: skip
    taken = set(spec.validation_seeds)
    later = [s for s in range(spec.seeds, spec.seeds + seeds + len(taken)) if s not in taken]
    if seeded and seeds:
        out.append(("test", "held-out seeds", seeded, later[:seeds]))
    others = [s for s in BUILTIN if s not in spec.scenarios and s not in spec.validation]
    if others:
        out.append(("test", "held-out scenarios", others, [0]))
    return out


def _groups(spec: TuneSpec, held_out_seeds: int) -> list[tuple[str, str, list[str], list[int]]]:
    out = [("train", "training", list(spec.scenarios), list(spec.train_seeds))]
    if spec.validation:
        out.append(("validation", "validation", list(spec.validation),
                    list(spec.validation_seeds)))  # fmt: skip
    if spec.test:
        out.append(("test", "test", list(spec.test), list(spec.test_seeds)))
    else:
        out += held_out_groups(spec, held_out_seeds)
    return out


def check(
    spec: TuneSpec,
    reference: RuleTable,
    tuned: RuleTable | None,
    tuned_pid: tuple[float, ...] | None,
    held_out_seeds: int = 3,
) -> Check:
    """Fly every group's cases with Table 1 (`reference`), the tuned table (None: the PID was
    tuned alone), the plain PID (spec.base.pid_gains) and the tuned PID (None: not tuned)."""
    controllers = [c for c, on in zip(CONTROLLERS, (True, tuned is not None, True,
                   tuned_pid is not None), strict=True) if on]  # fmt: skip
    groups = []
    searched = set(spec.scenarios) | set(spec.validation)
    for split, title, names, seeds in _groups(spec, held_out_seeds):
        cases, labels = search_cases(spec, reference, "expert-smooth", names, seeds)
        g = Group(split, title, labels)
        if split == "test":
            g.left_out = tuple(n for n in names if n not in searched)
        tables = [reference] + ([tuned] if tuned is not None else [])
        m = evaluate_gains(
            cases,
            np.stack([t.gains for t in tables]),
            np.stack([t.distance_thresholds_m for t in tables]),
            np.stack([t.angle_thresholds_rad for t in tables]),
        )
        terms = case_terms(m)
        g.terms["Table 1"] = terms[0]
        if tuned is not None:
            g.terms["tuned table"] = terms[1]
        pids = [tuple(spec.base.pid_gains)] + ([tuple(tuned_pid)] if tuned_pid else [])
        pid_cases, _ = search_cases(spec, reference, "pid", names, seeds)
        pm = case_terms(evaluate_gains(pid_cases, np.array(pids).reshape(-1, 1, 1, 6)))
        g.terms["plain PID"] = pm[0]
        if tuned_pid is not None:
            g.terms["tuned PID"] = pm[1]
        for c in controllers:
            g.scores[c] = case_scores(g.terms[c][None], g.terms["Table 1"], spec.weights)[0]
        groups.append(g)
    tests = [g for g in groups if g.split == "test"]
    boot = None
    if tests and "tuned table" in controllers and "tuned PID" in controllers:
        boot = bootstrap(tests, "tuned table", "tuned PID", spec.seed)
    targets = _targets(tests) if tests and "tuned table" in controllers else None
    return Check(groups, tuple(controllers), boot, targets)


def bootstrap(
    groups: list[Group],
    a: str,
    b: str,
    seed: int,
    resamples: int = BOOTSTRAP_RESAMPLES,
    level: float = LEVEL,
) -> dict[str, Any]:
    """The paired bootstrap of the mean per-case score difference a - b (negative: a is
    better) over the groups' cases: each family's seeds resampled with replacement (so every
    family keeps its count), `resamples` times, seeded. The interval is the percentile one."""
    diffs: list[np.ndarray] = []
    for g in groups:
        d = g.scores[a] - g.scores[b]
        for fam in g.families:
            diffs.append(d[g.rows(fam)])
    flat = np.concatenate(diffs)
    if not np.all(np.isfinite(flat)):
        return {"a": a, "b": b, "cases": len(flat), "mean": None, "low": None, "high": None,
                "share_a_better": None, "verdict": "not comparable: a run diverged"}  # fmt: skip
    rng = np.random.default_rng([int(seed), 17])
    n = len(flat)
    stats = np.zeros(resamples)
    for d in diffs:
        idx = rng.integers(0, len(d), size=(resamples, len(d)))
        stats += d[idx].sum(axis=1)
    stats /= n
    lo, hi = np.quantile(stats, [(1 - level) / 2, (1 + level) / 2])
    mean = float(flat.mean())
    if hi < 0:
        verdict = f"{a} better than {b}"
    elif lo > 0:
        verdict = f"{a} worse than {b}"
    else:
        verdict = f"no clear difference between {a} and {b}"
    return {"a": a, "b": b, "cases": n, "mean": mean, "low": float(lo), "high": float(hi),
            "level": level, "resamples": resamples,
            "share_a_better": float((stats < 0).mean()), "verdict": verdict}  # fmt: skip


def _targets(tests: list[Group]) -> dict[str, Any]:
    """The issue's targets on the test families: the tuned table at most 5 % worse than Table
    1 on each of the paper's four metrics (family means), better on the objective on average
    (the mean of the per-case scores), its largest control jump at most 1.5x Table 1's (family
    means and the largest over every test case)."""
    worse: list[dict[str, Any]] = []
    jump_fams: list[dict[str, Any]] = []
    for g in tests:
        for fam in g.families:
            t1, tu = g.means("Table 1", fam), g.means("tuned table", fam)
            for i, t in enumerate(TERMS):
                if t in PAPER_TERMS and tu[i] > t1[i] * (1 + TARGET_WORSE_PCT / 100) + 1e-12:
                    pct = (tu[i] / t1[i] - 1) * 100 if t1[i] else math.inf
                    worse.append({"family": fam, "term": t, "table1": _num(t1[i]),
                                  "tuned": _num(tu[i]), "pct": _num(pct)})  # fmt: skip
            i = TERMS.index("control")
            ratio = tu[i] / t1[i] if t1[i] else math.inf
            jump_fams.append({"family": fam, "ratio": _num(ratio)})
    tuned_scores = np.concatenate([g.scores["tuned table"] for g in tests])
    t1_scores = np.concatenate([g.scores["Table 1"] for g in tests])
    ci = TERMS.index("control")
    largest_t1 = max(float(g.terms["Table 1"][:, ci].max()) for g in tests)
    largest_tu = max(float(g.terms["tuned table"][:, ci].max()) for g in tests)
    jump_ok = all(j["ratio"] is not None and j["ratio"] <= TARGET_JUMP_MULTIPLE for j in jump_fams)
    return {
        "no_metric_worse_than_pct": TARGET_WORSE_PCT,
        "worse": worse,
        "no_metric_worse": not worse,
        "objective_tuned": _num(float(tuned_scores.mean())),
        "objective_table1": _num(float(t1_scores.mean())),
        "objective_better": bool(tuned_scores.mean() < t1_scores.mean()),
        "control_jump_multiple": TARGET_JUMP_MULTIPLE,
        "control_jump_ratio_by_family": jump_fams,
        "largest_control_jump_table1": largest_t1,
        "largest_control_jump_tuned": largest_tu,
        "control_jump_ok": bool(jump_ok and largest_tu <= TARGET_JUMP_MULTIPLE * largest_t1),
        "jump_terms": list(JUMP_TERMS),
    }


def _interval_labels(thresholds: np.ndarray, unit: str, scale: float = 1.0) -> list[str]:
    t = [f"{v * scale:.3g}" for v in thresholds]
    if not t:
        return ["any"]
    inner = [f"{a}-{b} {unit}" for a, b in itertools.pairwise(t)]
    return [f"< {t[0]} {unit}", *inner, f">= {t[-1]} {unit}"]


def heatmap(table: RuleTable, start: RuleTable | None = None) -> dict[str, Any]:
    """The table as the page's grid (rows: distance intervals, columns: |e_a| intervals), one
    matrix [rows][cols] per gain, and the start's beside it when given."""

    def grid(t: RuleTable) -> dict[str, list[list[float]]]:
        return {name: t.gains[:, :, k].tolist() for k, name in enumerate(GAIN_NAMES)}

    out: dict[str, Any] = {
        "gains": list(GAIN_NAMES),
        "rows": _interval_labels(table.distance_thresholds_m, "m"),
        "cols": _interval_labels(table.angle_thresholds_rad, "deg", 180.0 / math.pi),
        "rule_names": [
            list(table.rule_names[i * table.n_cols : (i + 1) * table.n_cols])
            for i in range(table.n_rows)
        ],
        "distance_thresholds_m": table.distance_thresholds_m.tolist(),
        "angle_thresholds_deg": np.degrees(table.angle_thresholds_rad).tolist(),
        "tuned": grid(table),
    }
    if start is not None and start.shape == table.shape:
        out["start"] = grid(start)
    return out


def result_heatmap(start: RuleTable, acq: Any) -> dict[str, Any]:
    """The heat map of an acquisition's result (app.tune.fair.Acquired): the tuned table
    beside `start`, or the tuned PID's one cell."""
    from app.tune.search import tuned_table

    r = acq.chosen
    if r.spec.controller == "pid":
        return heatmap(RuleTable.single_rule(tuple(float(g) for g in r.gains[0, 0])))  # type: ignore[arg-type]
    return heatmap(tuned_table(start, r), start)
