"""The search: CMA-ES (the `cma` package) over a knowledge base's gains, and if asked its
thresholds, or over the six gains of the fixed-gain PID, on training cases; the result is
chosen on validation cases when the spec has them. Each generation is one call of a
`sim.engine.GainEvaluator` (candidates x cases), locally or split over a Dask cluster
(`app.tune.cluster`): the generation's candidates on the training cases and, in the same
call, the previous generation's best few (`validate_top`) on the validation cases.

Parameters: each gain g = max(g0 + x * s, 0) with s = max(g0, 0.05) (so CMA-ES's step sigma0
= 0.3 moves a gain by about 30 % of its starting value) and x bounded so that g <= max(5 g0, 1)
and g0 + x s >= -s (ZERO_ROOM: a gain can stay at 0).
Thresholds (gains+thresholds): t = t0 + x * s with s = 0.5 m or 10 deg, then put in order with
room for the smoothing bands (a band's half width from 0, a whole band between two
thresholds, a half band below 180 deg). Seeded: CMA-ES draws its normal numbers from its own
numpy generator seeded with `seed`, nothing else is random, so the same spec gives the same
knowledge base (also with two searches at once in one process).

What CMA-ES minimises (the training fitness): the objective on the training cases
(app.tune.objective: relative to the reference table, Table 1 by default, aggregated with
the spec's tail), plus `smoothness` x (the candidate's roughness - the reference's), plus, in
"do no harm" mode, HARM_PENALTY x the mean over the training families (or cases, with the
limits' scope `case`) of the relative excess over the limits. What chooses the result: the
objective on the validation cases among the validated candidates (and the start) that keep
every limit on every validation family's mean (do no harm; scope `case`: on every validation
case; while none does, the one least beyond them); without validation cases, the training
fitness (as before validation existed).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from typing import Any, Protocol

import numpy as np

from app.flights import resolve_scenario
from app.tune.objective import (
    MEAN,
    TERMS,
    Aggregate,
    Harm,
    Weights,
    case_terms,
    family_groups,
    roughness,
    score,
)
from sim.controllers import TRADITIONAL_GAINS
from sim.engine import Case, GainEvaluator, NoiseParams
from sim.expert import RuleTable
from sim.scenarios import RunSpec, build_case
from sim.target import BUILTIN, FAMILY_PREFIX, is_named

__all__ = [
    "MAX_BUDGET",
    "Candidate",
    "Evaluator",
    "LocalEvaluator",
    "Progress",
    "TuneResult",
    "TuneSpec",
    "default_popsize",
    "search_cases",
    "split_cases",
    "tune",
    "varies_with_seed",
]

MODES = ("gains", "gains+thresholds")
TUNED_CONTROLLERS = ("expert-smooth", "pid")
STARTS = ("table", "pid", "both")
MAX_BUDGET = 1_000_000
MAX_SEEDS = 1000
MAX_SEED = 2**63
MAX_PATIENCE = 1_000_000
MAX_VALIDATE_TOP = 100
MAX_SMOOTHNESS = 100.0
SEEDED_SCENARIOS = ("random",)
"""Built-in scenarios whose UAV track depends on the seed (and every `family:NAME`); the
others are run once per seed only when the platform's noise (seeded) is on."""
GAIN_STEP_MIN = 0.05
DISTANCE_STEP_M = 0.5
ANGLE_STEP_RAD = math.radians(10.0)
BAND_MARGIN = 1e-3  # relative room kept beyond the smoothing bands
ZERO_ROOM = 1.0
"""How far (in steps) below the value that makes a gain 0 its parameter may go: every value
there is a gain of 0, so that CMA-ES can keep a gain off (a linear integral gain on a target
that hovers winds up: the distance it integrates is never negative) instead of sampling a
little of it in every candidate, as a bound at 0 would (cma's bound handling mirrors
samples back inside)."""
HARM_PENALTY = 10.0
"""Training fitness added per unit of relative excess over a do-no-harm limit, averaged over
the training families (scope case: cases): 10 % over one limit on one family of 7 adds
0.14."""
IMPROVEMENT = 1e-6
"""A validation objective lower by less than this is not an improvement (early stopping)."""
SPLITS = ("train", "validation", "test")


@dataclass(frozen=True)
class TuneSpec:
    """What a tuning run searches and how. `base` holds everything of a run but its scenario,
    controller and seed (duration, vehicle, smoothing, noise, metrics).

    The cases: `scenarios` x seeds 0..`seeds`-1 are the training cases; `validation` x
    `validation_seeds` choose the result (none: the training fitness does); `test` x
    `test_seeds` are never used by the search, only reported (app.tune.check). A scenario
    whose flight no seed changes is run once (unless noise is on)."""

    scenarios: tuple[str, ...] = ("rear", "random")
    seeds: int = 1
    budget: int = 200
    weights: Weights = field(default_factory=Weights)
    mode: str = "gains"
    controller: str = "expert-smooth"
    seed: int = 0
    popsize: int | None = None
    sigma0: float = 0.3
    base: RunSpec = field(default_factory=RunSpec)
    validation: tuple[str, ...] = ()
    validation_seeds: tuple[int, ...] = ()
    test: tuple[str, ...] = ()
    test_seeds: tuple[int, ...] = ()
    aggregate: Aggregate = MEAN
    harm: Harm | None = None
    smoothness: float = 0.0
    patience: int = 0  # generations without a better validation objective; 0: never stop early
    validate_top: int = 3
    platform_noise: bool = False
    start: str = "table"  # app.tune.fair: table (Table 1), pid (the tuned PID), both

    @property
    def train_seeds(self) -> tuple[int, ...]:
        return tuple(range(self.seeds))

    def split(self, name: str) -> tuple[tuple[str, ...], tuple[int, ...]]:
        """A split's scenarios and seeds: train, validation or test."""
        if name == "train":
            return self.scenarios, self.train_seeds
        if name == "validation":
            return self.validation, self.validation_seeds
        if name == "test":
            return self.test, self.test_seeds
        raise ValueError(f"no split {name!r}: {', '.join(SPLITS)}")

    def validate(self) -> None:
        """ValueError `field: reason` for the first thing wrong."""
        for name, field_name, seeds_name in (
            (self.scenarios, "scenarios", None),
            (self.validation, "validation", "validation_seeds"),
            (self.test, "test", "test_seeds"),
        ):
            _check_scenarios(name, field_name, required=seeds_name is None)
            if seeds_name is not None:
                _check_seeds(getattr(self, seeds_name), seeds_name, bool(name), field_name)
        if not (1 <= self.seeds <= MAX_SEEDS):
            raise ValueError(f"seeds: must be in [1, {MAX_SEEDS}] (got {self.seeds})")
        self._check_disjoint()
        if not (2 <= self.budget <= MAX_BUDGET):
            raise ValueError(
                f"budget: must be in [2, {MAX_BUDGET}] candidate evaluations (got {self.budget})"
            )
        if self.mode not in MODES:
            raise ValueError(f"tune: {self.mode!r} is not one of {', '.join(MODES)}")
        if self.controller not in TUNED_CONTROLLERS:
            raise ValueError(
                f"controller: {self.controller!r} is not one of {', '.join(TUNED_CONTROLLERS)}"
            )
        if self.controller == "pid" and self.mode != "gains":
            raise ValueError("tune: the fixed-gain PID has no thresholds; use --tune gains")
        if self.start not in STARTS:
            raise ValueError(f"start: {self.start!r} is not one of {', '.join(STARTS)}")
        if self.popsize is not None and not (2 <= self.popsize <= 10_000):
            raise ValueError(f"popsize: must be in [2, 10000] (got {self.popsize})")
        if not (math.isfinite(self.sigma0) and 0.0 < self.sigma0 <= 10.0):
            raise ValueError(f"sigma0: must be in (0, 10] (got {self.sigma0})")
        if not (0 <= self.seed < 2**32):
            raise ValueError(f"seed: must be in [0, 2^32) (got {self.seed})")
        if not (math.isfinite(self.smoothness) and 0.0 <= self.smoothness <= MAX_SMOOTHNESS):
            raise ValueError(
                f"smoothness: must be in [0, {MAX_SMOOTHNESS:g}] (got {self.smoothness!r})"
            )
        if not (0 <= self.patience <= MAX_PATIENCE):
            raise ValueError(f"patience: must be in [0, {MAX_PATIENCE}] (got {self.patience})")
        if not (1 <= self.validate_top <= MAX_VALIDATE_TOP):
            raise ValueError(
                f"validate_top: must be in [1, {MAX_VALIDATE_TOP}] (got {self.validate_top})"
            )
        if self.patience and not self.validation:
            raise ValueError("patience: early stopping needs validation scenarios")

    def _check_disjoint(self) -> None:
        """No case in two splits: validation and test flights are ones the search never saw."""
        seen: dict[tuple[str, int | None], str] = {}
        for split in SPLITS:
            names, seeds = self.split(split)
            for name in names:
                for s in _seeds_of(name, list(seeds), self.base, self.platform_noise):
                    key = (
                        name,
                        s if varies_with_seed(name, self.base, self.platform_noise) else None,
                    )
                    if key in seen and seen[key] != split:
                        what = name if key[1] is None else f"{name} seed {s}"
                        why = (
                            "" if key[1] is not None else " (its flight is the same for every seed)"
                        )
                        raise ValueError(
                            f"{split}: {what} is also a {seen[key]} case{why}; each split needs "
                            "flights of its own"
                        )
                    seen[key] = split


def _check_scenarios(names: tuple[str, ...], field_name: str, required: bool) -> None:
    if required and not names:
        raise ValueError(f"{field_name}: name at least one scenario")
    if len(names) > len(BUILTIN) + 64:
        raise ValueError(f"{field_name}: at most {len(BUILTIN) + 64} scenarios")
    for s in names:
        if not (is_named(s) or s.lower().endswith((".csv", ".mcap"))):
            if s.startswith(FAMILY_PREFIX):
                from sim.families import FAMILIES

                raise ValueError(
                    f"{field_name}: unknown scenario family {s.removeprefix(FAMILY_PREFIX)!r}: "
                    f"use family:NAME with NAME one of {', '.join(FAMILIES)}"
                )
            raise ValueError(
                f"{field_name}: unknown scenario {s!r}: use {', '.join(BUILTIN)}, "
                "family:NAME, a CSV file or a ROS 2 bag (.mcap)"
            )
    if len(set(names)) != len(names):
        raise ValueError(f"{field_name}: each scenario once")


def _check_seeds(seeds: tuple[int, ...], seeds_name: str, has_scenarios: bool,
                 field_name: str) -> None:  # fmt: skip
    if has_scenarios and not seeds:
        raise ValueError(f"{seeds_name}: name at least one seed for the {field_name} scenarios")
    if seeds and not has_scenarios:
        raise ValueError(f"{field_name}: name at least one scenario for the {seeds_name}")
    if len(seeds) > MAX_SEEDS:
        raise ValueError(f"{seeds_name}: at most {MAX_SEEDS} seeds (got {len(seeds)})")
    for s in seeds:
        if isinstance(s, bool) or not isinstance(s, int) or not (0 <= s < MAX_SEED):
            raise ValueError(f"{seeds_name}: each seed a whole number in [0, 2^63) (got {s!r})")
    if len(set(seeds)) != len(seeds):
        raise ValueError(f"{seeds_name}: each seed once")


def _noisy(spec: RunSpec, platform_noise: bool) -> bool:
    return platform_noise or spec.noise != type(spec.noise)()


def varies_with_seed(scenario: str, spec: RunSpec, platform_noise: bool = False) -> bool:
    """Whether a scenario's cases differ from seed to seed: a family, a seeded built-in, or
    any scenario with noise."""
    return (scenario in SEEDED_SCENARIOS or scenario.startswith(FAMILY_PREFIX)
            or _noisy(spec, platform_noise))  # fmt: skip


def _seeds_of(scenario: str, seeds: Sequence[int], spec: RunSpec,
              platform_noise: bool = False) -> list[int]:  # fmt: skip
    if varies_with_seed(scenario, spec, platform_noise):
        return list(seeds)
    return list(seeds[:1])  # the same UAV track and no noise: one run says it all


def _platform(scenario: str, seed: int, base: NoiseParams) -> NoiseParams:
    from sim.families import platform_noise

    return replace(base, **platform_noise(scenario, seed))


def search_cases(
    spec: TuneSpec,
    table: RuleTable,
    controller: str,
    scenarios: Sequence[str] | None = None,
    seeds: Sequence[int] | None = None,
    pid_gains: Sequence[float] | None = None,
) -> tuple[list[Case], list[tuple[str, int]]]:
    """The cases of a search (or of a check): each scenario x each seed, a scenario whose
    track the seed does not change once (without noise). Returns the cases and their labels.
    With `platform_noise`, each case's noise is drawn from sim.families.PLATFORM for it."""
    cases, labels = [], []
    names = spec.scenarios if scenarios is None else scenarios
    seed_list = list(range(spec.seeds)) if seeds is None else list(seeds)
    gains: Any = tuple(pid_gains) if pid_gains is not None else spec.base.pid_gains
    for name in names:
        for s in _seeds_of(name, seed_list, spec.base, spec.platform_noise):
            run = replace(spec.base, scenario=name, controller=controller, seed=s,
                          pid_gains=gains)  # fmt: skip
            if spec.platform_noise:
                run = replace(run, noise=_platform(name, s, spec.base.noise))
            cases.append(build_case(run, table, resolve_scenario(name, s)))
            labels.append((name, s))
    return cases, labels


def split_cases(spec: TuneSpec, split: str, table: RuleTable, controller: str,
                pid_gains: Sequence[float] | None = None,
                ) -> tuple[list[Case], list[tuple[str, int]]]:  # fmt: skip
    """The cases of one split (train, validation, test); none for an empty split."""
    names, seeds = spec.split(split)
    if not names:
        return [], []
    return search_cases(spec, table, controller, names, seeds, pid_gains)


def default_popsize(n_parameters: int) -> int:
    """CMA-ES's default population for n parameters."""
    return 4 + int(3 * math.log(n_parameters))


class Evaluator(Protocol):
    """Metrics [K, n_cases, len(METRIC_COLUMNS)] of K candidates on the search's cases; with
    pairs (bool [K, n_cases]) only those (candidate, case) pairs are run, the rest NaN."""

    def __call__(
        self,
        gains: np.ndarray,
        dthr: np.ndarray | None,
        athr: np.ndarray | None,
        pairs: np.ndarray | None = None,
    ) -> np.ndarray: ...


class LocalEvaluator:
    """All candidates of a generation in one call of a `sim.engine.GainEvaluator` (the
    cases packed once for the whole search), on this machine's cores."""

    def __init__(self, cases: Sequence[Case]) -> None:
        self.cases = list(cases)
        self._evaluate = GainEvaluator(self.cases)

    def __call__(
        self,
        gains: np.ndarray,
        dthr: np.ndarray | None,
        athr: np.ndarray | None,
        pairs: np.ndarray | None = None,
    ) -> np.ndarray:
        return self._evaluate(gains, dthr, athr, pairs)


class Parametrization:
    """Between CMA-ES's vector x and a candidate's gains [rows, cols, 6] and thresholds."""

    def __init__(self, table: RuleTable, mode: str, distance_band_m: float,
                 angle_band_rad: float) -> None:  # fmt: skip
        self.shape = table.gains.shape
        self.g0 = table.gains.reshape(-1).astype(np.float64)
        self.g_step = np.maximum(self.g0, GAIN_STEP_MIN)
        g_max = np.maximum(5.0 * self.g0, 1.0)
        lower = -self.g0 / self.g_step - ZERO_ROOM  # below: the gain is 0 (a plateau)
        upper = (g_max - self.g0) / self.g_step
        self.d0 = np.asarray(table.distance_thresholds_m, dtype=np.float64)
        self.a0 = np.asarray(table.angle_thresholds_rad, dtype=np.float64)
        self.thresholds = mode == "gains+thresholds"
        self.d_band = distance_band_m
        self.a_band = angle_band_rad
        if self.thresholds:
            n_t = len(self.d0) + len(self.a0)
            lower = np.concatenate([lower, np.full(n_t, -20.0)])
            upper = np.concatenate([upper, np.full(n_t, 20.0)])
        self.lower, self.upper = lower, upper
        self.n = len(lower)

    def gains(self, x: np.ndarray) -> np.ndarray:
        """[K, n] -> gains [K, rows, cols, 6]."""
        ng = len(self.g0)
        g = self.g0 + x[:, :ng] * self.g_step
        g = np.clip(g, 0.0, None)
        return g.reshape(len(x), *self.shape)

    def thresholds_of(self, x: np.ndarray) -> tuple[np.ndarray | None, np.ndarray | None]:
        if not self.thresholds:
            return None, None
        ng, nd = len(self.g0), len(self.d0)
        d = self.d0 + x[:, ng : ng + nd] * DISTANCE_STEP_M
        a = self.a0 + x[:, ng + nd :] * ANGLE_STEP_RAD
        return (_ordered(d, self.d_band, 0.01, math.inf),
                _ordered(a, self.a_band, math.radians(1.0), math.pi))  # fmt: skip


def _ordered(t: np.ndarray, band: float, gap_min: float, upper: float) -> np.ndarray:
    """Thresholds [K, n] put in strictly increasing order with room for a smoothing band of
    full width `band` around each (half a band from 0 and from `upper`)."""
    n = t.shape[1]
    if n == 0:
        return t
    gap = max(band * (1.0 + BAND_MARGIN), gap_min)
    first = max(band / 2.0 * (1.0 + BAND_MARGIN), gap_min)
    out = np.array(t, dtype=np.float64)
    out[:, 0] = np.maximum(out[:, 0], first)
    for i in range(1, n):
        out[:, i] = np.maximum(out[:, i], out[:, i - 1] + gap)
    if math.isfinite(upper):
        last = upper - first
        for i in range(n - 1, -1, -1):
            out[:, i] = np.minimum(out[:, i], last - (n - 1 - i) * gap)
    return out


@dataclass(frozen=True)
class Progress:
    """How a search goes: `best` is the objective of what it would return now (on the
    validation cases when it has them, else its training fitness); `start` the start's."""

    evaluations: int
    budget: int
    generation: int
    best: float
    elapsed_s: float
    start: float = 1.0  # the starting point's objective

    @property
    def eta_s(self) -> float:
        if self.evaluations <= 0:
            return math.inf
        return self.elapsed_s / self.evaluations * (self.budget - self.evaluations)


@dataclass
class Candidate:
    """One candidate the search scored: CMA-ES's vector, when it was evaluated (evaluations
    so far), its training objective (plain) and fitness (with the penalties) and terms
    [n_train, len(TERMS)]; once validated, its validation objective and terms and whether it
    keeps the do-no-harm limits on validation (None: no such check)."""

    x: np.ndarray
    evaluations: int
    objective: float
    fitness: float
    terms: np.ndarray
    validation_objective: float | None = None
    validation_terms: np.ndarray | None = None
    feasible: bool | None = None
    violation: float = 0.0  # the sum of the relative excesses over the limits (validation)


@dataclass
class TuneResult:
    """The candidate chosen and how the search went. Objective values are relative to the
    reference knowledge base (expert-smooth; Table 1 by default) on the same cases: it scores
    1.0. `objective`, `terms`: the chosen candidate's on the training cases; `validation_*`:
    on the validation cases (None without them); `training_choice`: the candidate of the best
    training fitness, which is what the search would return without validation."""

    spec: TuneSpec
    start_gains: np.ndarray  # [rows, cols, 6]
    gains: np.ndarray
    start_thresholds: tuple[np.ndarray, np.ndarray]  # distance [m], angle [rad]
    thresholds: tuple[np.ndarray, np.ndarray]
    start_objective: float
    objective: float
    reference_terms: np.ndarray  # [n_cases, len(TERMS)]: the reference knowledge base's
    start_terms: np.ndarray  # [n_cases, len(TERMS)], as reference_terms
    terms: np.ndarray  # the chosen candidate's
    history: list[tuple[int, float, float]]  # (evaluations, generation's best, best so far)
    evaluations: int
    generations: int
    popsize: int
    interrupted: bool
    stop_reason: str
    wall_s: float
    evaluate_s: float
    cma_settings: dict[str, Any]
    labels: list[tuple[str, int]]
    robot_steps: int
    validation_labels: list[tuple[str, int]] = field(default_factory=list)
    validation_reference_terms: np.ndarray | None = None
    validation_start_terms: np.ndarray | None = None
    validation_terms: np.ndarray | None = None
    start_validation_objective: float | None = None
    validation_objective: float | None = None
    start_feasible: bool | None = None
    feasible: bool | None = None
    violation: float = 0.0
    selected_by: str = "training"
    validation_evaluations: int = 0
    training_choice: Candidate | None = None
    curve: list[dict[str, Any]] = field(default_factory=list)
    start_label: str = "the reference"

    @property
    def optimiser_share(self) -> float:
        """Share of the wall time spent outside evaluate_gains (CMA-ES and bookkeeping)."""
        return 0.0 if self.wall_s <= 0 else max(0.0, 1.0 - self.evaluate_s / self.wall_s)


def tune(
    spec: TuneSpec,
    table: RuleTable,
    evaluator_factory: Callable[[list[Case]], Evaluator] = LocalEvaluator,
    on_progress: Callable[[Progress], None] | None = None,
    should_stop: Callable[[], bool] | None = None,
    start: RuleTable | None = None,
    start_label: str | None = None,
) -> TuneResult:
    """Run the search; Ctrl-C (KeyboardInterrupt) or should_stop() ends it after the current
    generation with the best candidate found so far.

    `table` is the reference every objective is relative to (and the limits of do-no-harm);
    the search starts from it, or from `start`: a table of its shape and thresholds for
    expert-smooth, a one-rule table of the PID's gains for the PID."""
    from threadpoolctl import threadpool_limits

    # CMA-ES's eigendecomposition (54 x 54) is 5-10x slower on a multithreaded BLAS that
    # competes with the kernel's threads than on one thread (0.2 vs 1-6 ms measured).
    with threadpool_limits(limits=1, user_api="blas"):
        return _Search(spec, table, evaluator_factory, start, start_label).run(
            on_progress, should_stop
        )


class _Search:
    """One search's cases, reference, scores and state (tune() runs it)."""

    def __init__(self, spec: TuneSpec, table: RuleTable,
                 evaluator_factory: Callable[[list[Case]], Evaluator],
                 start: RuleTable | None, start_label: str | None) -> None:  # fmt: skip
        spec.validate()
        self.t_start = time.perf_counter()
        self.spec = spec
        self.pid = spec.controller == "pid"
        ref_tr, self.labels = split_cases(spec, "train", table, "expert-smooth")
        ref_va, self.val_labels = split_cases(spec, "validation", table, "expert-smooth")
        self.n_tr, self.n_va = len(ref_tr), len(ref_va)
        self.groups_tr = family_groups(self.labels)
        self.groups_va = family_groups(self.val_labels) if self.val_labels else None
        ref_eval = evaluator_factory(ref_tr + ref_va)
        ref_terms = case_terms(ref_eval(table.gains[None], None, None))[0]
        self.ref_tr, self.ref_va = ref_terms[: self.n_tr], ref_terms[self.n_tr :]
        if self.pid:
            pid0 = spec.base.pid_gains if start is None else tuple(start.gains[0, 0])
            self.start_table = RuleTable.single_rule(tuple(float(g) for g in pid0), "fixed")  # type: ignore[arg-type]
            gains6 = [float(g) for g in self.start_table.gains[0, 0]]
            cases = (split_cases(spec, "train", table, "pid", gains6)[0]
                     + split_cases(spec, "validation", table, "pid", gains6)[0])  # fmt: skip
            self.evaluate = evaluator_factory(cases)
        else:
            self.start_table = table if start is None else start
            if self.start_table.shape != table.shape:
                raise ValueError("start: the starting table must have the reference's shape")
            cases, self.evaluate = ref_tr + ref_va, ref_eval
        self.start_label = start_label or ("the reference" if start is None else "a given start")
        self.steps_tr = sum(c.n_steps or 0 for c in cases[: self.n_tr])
        self.steps_va = sum(c.n_steps or 0 for c in cases[self.n_tr :])
        sm = spec.base.smoothing_params
        self.par = Parametrization(self.start_table, spec.mode, sm.distance_band_m,
                                   math.radians(sm.angle_band_deg))  # fmt: skip
        self.gain_scale = np.maximum(table.gains.reshape(-1, 6).mean(axis=0), GAIN_STEP_MIN)
        self.rough_ref = float(roughness(table.gains[None], self.gain_scale)[0])
        self.evaluate_s = 0.0
        self.generations = 0
        self.improved_at = 0
        self.chosen: Candidate | None = None

    # -- scores -----------------------------------------------------------------------------

    def _run(self, gains: np.ndarray, dthr: Any, athr: Any, pairs: np.ndarray | None) -> Any:
        t0 = time.perf_counter()
        metrics = self.evaluate(gains, dthr, athr, pairs)
        self.evaluate_s += time.perf_counter() - t0
        return case_terms(metrics)

    def fitness(self, terms: np.ndarray, gains: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Training objective (plain) and fitness (with the penalties) of K candidates."""
        spec = self.spec
        plain = score(terms, self.ref_tr, spec.weights, spec.aggregate)
        fit = plain.copy()
        if spec.smoothness and not self.pid:
            fit += spec.smoothness * (roughness(gains, self.gain_scale) - self.rough_ref)
        if spec.harm is not None:
            excess = spec.harm.excess(terms, self.ref_tr, self.groups_tr)
            fit += HARM_PENALTY * excess.sum(axis=(1, 2)) / excess.shape[1]
        return plain, np.where(np.isfinite(fit), fit, np.inf)

    def judge(self, terms: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Validation objective of K candidates, and how far each is beyond the limits (the
        sum over the cases and terms of the relative excess; 0: it keeps every limit)."""
        spec = self.spec
        j = score(terms, self.ref_va, spec.weights, spec.aggregate)
        if spec.harm is None:
            return j, np.zeros(len(j))
        return j, spec.harm.excess(terms, self.ref_va, self.groups_va).sum(axis=(1, 2))

    def _validated(self, cands: list[Candidate], terms: np.ndarray) -> None:
        j, violation = self.judge(terms)
        for i, c in enumerate(cands):
            c.validation_objective, c.validation_terms = float(j[i]), terms[i]
            c.violation = float(violation[i])
            c.feasible = None if self.spec.harm is None else c.violation == 0.0
            self._offer(c)

    def _offer(self, c: Candidate) -> None:
        """The chosen candidate: the lowest validation objective among those that keep
        every limit; while none does, the one that breaks them least."""
        best = self.chosen
        assert c.validation_objective is not None
        if best is None:
            better = True
        elif c.violation > 0.0 or best.violation > 0.0:
            better = c.violation < best.violation * (1.0 - IMPROVEMENT)
        else:
            assert best.validation_objective is not None
            better = c.validation_objective < best.validation_objective - IMPROVEMENT
        if better:
            self.chosen = c
            self.improved_at = self.generations

    # -- the loop ---------------------------------------------------------------------------

    def run(self, on_progress: Callable[[Progress], None] | None,
            should_stop: Callable[[], bool] | None) -> TuneResult:  # fmt: skip
        import cma

        spec, par = self.spec, self.par
        n_tr, n_va = self.n_tr, self.n_va
        validating = n_va > 0
        x0 = np.zeros(par.n)
        t_all = self._run(self.start_table.gains[None], None, None, None)
        plain0, fit0 = self.fitness(t_all[:, :n_tr], self.start_table.gains[None])
        start = Candidate(x0, 0, float(plain0[0]), float(fit0[0]), t_all[0, :n_tr])
        if validating:
            self._validated([start], t_all[:, n_tr:])
        best_fit = start  # the training choice
        lam = max(min(spec.popsize or default_popsize(par.n), spec.budget), 2)
        rng = np.random.default_rng(spec.seed)

        def randn(*shape: int) -> np.ndarray:
            return rng.standard_normal(shape)

        settings: dict[str, Any] = {
            "popsize": lam,
            "bounds": [par.lower.tolist(), par.upper.tolist()],
            "maxfevals": spec.budget,
            "randn": randn,
            "verbose": -9,
            "CMA_diagonal": False,
        }
        es = cma.CMAEvolutionStrategy(x0, spec.sigma0, settings)
        history: list[tuple[int, float, float]] = []
        curve: list[dict[str, Any]] = []
        evaluations = validation_evaluations = robot_steps = 0
        interrupted = False
        stop_reason = "budget"
        pending: list[Candidate] = []
        start_progress = start.validation_objective if validating else start.fitness

        def progress_best() -> float:
            if validating:
                assert self.chosen is not None and self.chosen.validation_objective is not None
                return self.chosen.validation_objective
            return best_fit.fitness

        try:
            while evaluations + lam <= spec.budget:
                if should_stop is not None and should_stop():
                    interrupted, stop_reason = True, "cancelled"
                    break
                xs = np.clip(np.array(es.ask()), par.lower, par.upper)
                x_all = np.concatenate([xs, *(c.x[None] for c in pending)])
                pairs = None
                if pending:
                    pairs = np.zeros((len(x_all), n_tr + n_va), dtype=np.bool_)
                    pairs[:lam, :n_tr] = True
                    pairs[lam:, n_tr:] = True
                elif validating:
                    pairs = np.zeros((len(x_all), n_tr + n_va), dtype=np.bool_)
                    pairs[:, :n_tr] = True
                gains = par.gains(x_all)
                dthr, athr = par.thresholds_of(x_all)
                terms = self._run(gains, dthr, athr, pairs)
                plain, fit = self.fitness(terms[:lam, :n_tr], gains[:lam])
                es.tell(list(xs), [float(j) if math.isfinite(j) else 1e30 for j in fit])
                evaluations += lam
                validation_evaluations += len(pending)
                robot_steps += lam * self.steps_tr + len(pending) * self.steps_va
                self.generations += 1
                if pending:
                    self._validated(pending, terms[lam:, n_tr:])
                cands = [Candidate(xs[i].copy(), evaluations, float(plain[i]), float(fit[i]),
                                   terms[i, :n_tr]) for i in range(lam)]  # fmt: skip
                order = sorted(range(lam), key=lambda i: fit[i])
                i = order[0]
                if cands[i].fitness < best_fit.fitness:
                    best_fit = cands[i]
                pending = [cands[k] for k in order[: spec.validate_top]
                           if math.isfinite(fit[k])] if validating else []  # fmt: skip
                history.append((evaluations, float(fit[i]), best_fit.fitness))
                curve.append(self._point(evaluations, plain, fit, best_fit, validating))
                if on_progress is not None:
                    on_progress(Progress(evaluations, spec.budget, self.generations,
                                         progress_best(), time.perf_counter() - self.t_start,
                                         start_progress or 1.0))  # fmt: skip
                if es.stop() and "maxfevals" not in es.stop():
                    stop_reason = "converged: " + ", ".join(sorted(es.stop()))
                    break
                if (
                    validating
                    and spec.patience
                    and (self.generations - self.improved_at >= spec.patience)
                ):
                    stop_reason = (f"early stop: the validation objective did not improve in "
                                   f"{spec.patience} generations")  # fmt: skip
                    break
        except KeyboardInterrupt:
            interrupted, stop_reason = True, "interrupted (Ctrl-C)"
        if pending:  # the last generation's best, validated on their own
            try:
                x_p = np.stack([c.x for c in pending])
                pairs = np.zeros((len(x_p), n_tr + n_va), dtype=np.bool_)
                pairs[:, n_tr:] = True
                dthr, athr = par.thresholds_of(x_p)
                terms = self._run(par.gains(x_p), dthr, athr, pairs)
                validation_evaluations += len(pending)
                robot_steps += len(pending) * self.steps_va
                self._validated(pending, terms[:, n_tr:])
                if curve and self.chosen is not None:
                    curve[-1]["validation"] = self.chosen.validation_objective
            except KeyboardInterrupt:
                interrupted, stop_reason = True, "interrupted (Ctrl-C)"
        public = {k: v for k, v in settings.items() if k not in ("randn", "bounds")}
        public.update(sigma0=spec.sigma0, seed=spec.seed, parameters=par.n,
                      package=f"cma {cma.__version__}", gain_step_min=GAIN_STEP_MIN)  # fmt: skip
        chosen = self.chosen if validating else best_fit
        assert chosen is not None
        return self._result(start, chosen, best_fit, history, curve, evaluations,
                            validation_evaluations, lam, interrupted, stop_reason, public,
                            robot_steps)  # fmt: skip

    def _point(self, evaluations: int, plain: np.ndarray, fit: np.ndarray, best: Candidate,
               validating: bool) -> dict[str, Any]:  # fmt: skip
        """One point of the learning curve."""

        def num(v: float | None) -> float | None:
            return None if v is None or not math.isfinite(v) else float(v)

        chosen = self.chosen
        return {
            "evaluations": evaluations,
            "generation": self.generations,
            "train": num(float(np.min(plain))),
            "train_fitness": num(float(np.min(fit))),
            "train_best": num(best.objective),
            "validation": num(chosen.validation_objective) if validating and chosen else None,
        }

    def _result(
        self,
        start: Candidate,
        chosen: Candidate,
        best_fit: Candidate,
        history: list[tuple[int, float, float]],
        curve: list[dict[str, Any]],
        evaluations: int,
        validation_evaluations: int,
        lam: int,
        interrupted: bool,
        stop_reason: str,
        settings: dict[str, Any],
        robot_steps: int,
    ) -> TuneResult:
        par, spec = self.par, self.spec
        x = chosen.x[None]
        dthr_b, athr_b = par.thresholds_of(x)
        st = self.start_table
        start_thr = (np.asarray(st.distance_thresholds_m), np.asarray(st.angle_thresholds_rad))
        thr = (start_thr[0] if dthr_b is None else dthr_b[0],
               start_thr[1] if athr_b is None else athr_b[0])  # fmt: skip
        validating = self.n_va > 0
        return TuneResult(
            spec=spec, start_gains=st.gains.copy(), gains=par.gains(x)[0],
            start_thresholds=start_thr, thresholds=thr, start_objective=start.objective,
            objective=chosen.objective, reference_terms=self.ref_tr, start_terms=start.terms,
            terms=chosen.terms, history=history, evaluations=evaluations,
            generations=self.generations, popsize=lam, interrupted=interrupted,
            stop_reason=stop_reason, wall_s=time.perf_counter() - self.t_start,
            evaluate_s=self.evaluate_s, cma_settings=settings, labels=self.labels,
            robot_steps=robot_steps, validation_labels=self.val_labels,
            validation_reference_terms=self.ref_va if validating else None,
            validation_start_terms=start.validation_terms,
            validation_terms=chosen.validation_terms,
            start_validation_objective=start.validation_objective,
            validation_objective=chosen.validation_objective, start_feasible=start.feasible,
            feasible=chosen.feasible, violation=chosen.violation,
            selected_by="validation" if validating else "training",
            validation_evaluations=validation_evaluations, training_choice=best_fit,
            curve=curve, start_label=self.start_label,
        )  # fmt: skip


def tuned_table(table: RuleTable, result: TuneResult) -> RuleTable:
    """The starting table with the tuned gains (and thresholds)."""
    d, a = result.thresholds
    return replace(table, gains=result.gains.copy(), distance_thresholds_m=np.array(d),
                   angle_thresholds_rad=np.array(a))  # fmt: skip


_LABELS = ("average deviation", "overshoot", "steady-state deviation", "time cost", "switch jump",
           "control jump")  # fmt: skip
TERM_LABELS = dict(zip(TERMS, _LABELS, strict=True))
DEFAULT_PID_GAINS = TRADITIONAL_GAINS
