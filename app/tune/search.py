"""The search: CMA-ES (the `cma` package) over a knowledge base's gains, and if asked its
thresholds, or over the six gains of the fixed-gain PID; each generation is one call of
`sim.engine.evaluate_gains` (candidates x scenarios x seeds), locally or split over a Dask
cluster (`app.tune.cluster`).

Parameters: each gain g = g0 + x * s with s = max(g0, 0.05) (so CMA-ES's step sigma0 = 0.3
moves a gain by about 30 % of its starting value) and x bounded so that 0 <= g <= max(5 g0, 1).
Thresholds (gains+thresholds): t = t0 + x * s with s = 0.5 m or 10 deg, then put in order with
room for the smoothing bands (a band's half width from 0, a whole band between two
thresholds, a half band below 180 deg). Seeded: CMA-ES draws its normal numbers from its own
numpy generator seeded with `seed`, nothing else is random, so the same spec gives the same
knowledge base (also with two searches at once in one process).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from typing import Any, Protocol

import numpy as np

from app.flights import resolve_scenario
from app.tune.objective import TERMS, Weights, case_terms, score
from sim.controllers import TRADITIONAL_GAINS
from sim.engine import Case, GainEvaluator
from sim.expert import RuleTable
from sim.scenarios import RunSpec, build_case
from sim.target import BUILTIN

__all__ = [
    "MAX_BUDGET",
    "Evaluator",
    "LocalEvaluator",
    "Progress",
    "TuneResult",
    "TuneSpec",
    "search_cases",
    "tune",
]

MODES = ("gains", "gains+thresholds")
TUNED_CONTROLLERS = ("expert-smooth", "pid")
MAX_BUDGET = 1_000_000
MAX_SEEDS = 1000
SEEDED_SCENARIOS = ("random",)
"""Built-in scenarios whose UAV track depends on the seed; the others are run once per seed
only when the platform's noise (seeded) is on."""
GAIN_STEP_MIN = 0.05
DISTANCE_STEP_M = 0.5
ANGLE_STEP_RAD = math.radians(10.0)
BAND_MARGIN = 1e-3  # relative room kept beyond the smoothing bands


@dataclass(frozen=True)
class TuneSpec:
    """What a tuning run searches and how. `base` holds everything of a run but its scenario,
    controller and seed (duration, vehicle, smoothing, noise, metrics)."""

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

    def validate(self) -> None:
        """ValueError `field: reason` for the first thing wrong."""
        if not self.scenarios:
            raise ValueError("scenarios: name at least one")
        for s in self.scenarios:
            if s not in BUILTIN and not s.lower().endswith((".csv", ".mcap")):
                raise ValueError(
                    f"scenarios: unknown scenario {s!r}: use {', '.join(BUILTIN)}, a CSV file "
                    "or a ROS 2 bag (.mcap)"
                )
        if len(set(self.scenarios)) != len(self.scenarios):
            raise ValueError("scenarios: each scenario once")
        if not (1 <= self.seeds <= MAX_SEEDS):
            raise ValueError(f"seeds: must be in [1, {MAX_SEEDS}] (got {self.seeds})")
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
        if self.popsize is not None and not (2 <= self.popsize <= 10_000):
            raise ValueError(f"popsize: must be in [2, 10000] (got {self.popsize})")
        if not (math.isfinite(self.sigma0) and 0.0 < self.sigma0 <= 10.0):
            raise ValueError(f"sigma0: must be in (0, 10] (got {self.sigma0})")
        if not (0 <= self.seed < 2**32):
            raise ValueError(f"seed: must be in [0, 2^32) (got {self.seed})")


def _seeds_of(scenario: str, seeds: Sequence[int], spec: RunSpec) -> list[int]:
    noisy = spec.noise != type(spec.noise)()
    if scenario in SEEDED_SCENARIOS or noisy:
        return list(seeds)
    return list(seeds[:1])  # the same UAV track and no noise: one run says it all


def search_cases(
    spec: TuneSpec,
    table: RuleTable,
    controller: str,
    scenarios: Sequence[str] | None = None,
    seeds: Sequence[int] | None = None,
    pid_gains: Sequence[float] | None = None,
) -> tuple[list[Case], list[tuple[str, int]]]:
    """The cases of a search (or of a check): each scenario x each seed, a scenario whose
    track the seed does not change once (without noise). Returns the cases and their labels."""
    cases, labels = [], []
    names = spec.scenarios if scenarios is None else scenarios
    seed_list = list(range(spec.seeds)) if seeds is None else list(seeds)
    gains: Any = tuple(pid_gains) if pid_gains is not None else spec.base.pid_gains
    for name in names:
        for s in _seeds_of(name, seed_list, spec.base):
            run = replace(spec.base, scenario=name, controller=controller, seed=s,
                          pid_gains=gains)  # fmt: skip
            cases.append(build_case(run, table, resolve_scenario(name, s)))
            labels.append((name, s))
    return cases, labels


class Evaluator(Protocol):
    """Metrics [K, n_cases, len(METRIC_COLUMNS)] of K candidates on the search's cases."""

    def __call__(
        self, gains: np.ndarray, dthr: np.ndarray | None, athr: np.ndarray | None
    ) -> np.ndarray: ...


class LocalEvaluator:
    """All candidates of a generation in one call of a `sim.engine.GainEvaluator` (the
    cases packed once for the whole search), on this machine's cores."""

    def __init__(self, cases: Sequence[Case]) -> None:
        self.cases = list(cases)
        self._evaluate = GainEvaluator(self.cases)

    def __call__(
        self, gains: np.ndarray, dthr: np.ndarray | None, athr: np.ndarray | None
    ) -> np.ndarray:
        return self._evaluate(gains, dthr, athr)


class Parametrization:
    """Between CMA-ES's vector x and a candidate's gains [rows, cols, 6] and thresholds."""

    def __init__(self, table: RuleTable, mode: str, distance_band_m: float,
                 angle_band_rad: float) -> None:  # fmt: skip
        self.shape = table.gains.shape
        self.g0 = table.gains.reshape(-1).astype(np.float64)
        self.g_step = np.maximum(self.g0, GAIN_STEP_MIN)
        g_max = np.maximum(5.0 * self.g0, 1.0)
        lower = -self.g0 / self.g_step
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
class TuneResult:
    """The best candidate found and how the search went. Objective values are relative to
    the starting knowledge base (expert-smooth) on the search's cases: it scores 1.0."""

    spec: TuneSpec
    start_gains: np.ndarray  # [rows, cols, 6]
    gains: np.ndarray
    start_thresholds: tuple[np.ndarray, np.ndarray]  # distance [m], angle [rad]
    thresholds: tuple[np.ndarray, np.ndarray]
    start_objective: float
    objective: float
    reference_terms: np.ndarray  # [n_cases, len(TERMS)]: the starting knowledge base's
    start_terms: np.ndarray  # [n_cases, len(TERMS)], as reference_terms
    terms: np.ndarray  # the best candidate's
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
) -> TuneResult:
    """Run the search; Ctrl-C (KeyboardInterrupt) or should_stop() ends it after the current
    generation with the best candidate found so far."""
    from threadpoolctl import threadpool_limits

    # CMA-ES's eigendecomposition (54 x 54) is 5-10x slower on a multithreaded BLAS that
    # competes with the kernel's threads than on one thread (0.2 vs 1-6 ms measured).
    with threadpool_limits(limits=1, user_api="blas"):
        return _tune(spec, table, evaluator_factory, on_progress, should_stop)


def _tune(
    spec: TuneSpec,
    table: RuleTable,
    evaluator_factory: Callable[[list[Case]], Evaluator],
    on_progress: Callable[[Progress], None] | None,
    should_stop: Callable[[], bool] | None,
) -> TuneResult:
    import cma

    spec.validate()
    t_start = time.perf_counter()
    sm = spec.base.smoothing_params
    ref_cases, labels = search_cases(spec, table, "expert-smooth")
    reference_eval = evaluator_factory(ref_cases)
    ref_metrics = reference_eval(table.gains[None], None, None)
    reference_terms = case_terms(ref_metrics)[0]
    if spec.controller == "pid":
        start_table = RuleTable.single_rule(tuple(spec.base.pid_gains), "fixed")  # type: ignore[arg-type]
        cases, _ = search_cases(spec, start_table, "pid")
        evaluate = evaluator_factory(cases)
    else:
        start_table, cases, evaluate = table, ref_cases, reference_eval
    par = Parametrization(start_table, spec.mode, sm.distance_band_m,
                          math.radians(sm.angle_band_deg))  # fmt: skip
    if spec.controller == "pid":
        start_terms = case_terms(evaluate(start_table.gains[None], None, None))[0]
    else:
        start_terms = reference_terms
    start_j = float(score(start_terms[None], reference_terms, spec.weights)[0])
    default_lam = 4 + int(3 * math.log(par.n))
    lam = min(spec.popsize or default_lam, spec.budget)
    lam = max(lam, 2)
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
    es = cma.CMAEvolutionStrategy(np.zeros(par.n), spec.sigma0, settings)
    best_x = np.zeros(par.n)
    best_j, best_terms = start_j, start_terms
    history: list[tuple[int, float, float]] = []
    evaluations = generations = 0
    evaluate_s = 0.0
    interrupted = False
    stop_reason = "budget"
    steps_per_candidate = sum(c.n_steps or 0 for c in cases)
    try:
        while evaluations + lam <= spec.budget:
            if should_stop is not None and should_stop():
                interrupted, stop_reason = True, "cancelled"
                break
            xs = np.array(es.ask())
            xs = np.clip(xs, par.lower, par.upper)
            dthr, athr = par.thresholds_of(xs)
            t0 = time.perf_counter()
            metrics = evaluate(par.gains(xs), dthr, athr)
            evaluate_s += time.perf_counter() - t0
            terms = case_terms(metrics)
            js = score(terms, reference_terms, spec.weights)
            es.tell(list(xs), [float(j) if math.isfinite(j) else 1e30 for j in js])
            evaluations += lam
            generations += 1
            i = int(np.argmin(js))
            if js[i] < best_j:
                best_j, best_x, best_terms = float(js[i]), xs[i].copy(), terms[i]
            history.append((evaluations, float(js[i]), best_j))
            if on_progress is not None:
                on_progress(Progress(evaluations, spec.budget, generations, best_j,
                                     time.perf_counter() - t_start, start_j))  # fmt: skip
            if es.stop() and "maxfevals" not in es.stop():
                stop_reason = "converged: " + ", ".join(sorted(es.stop()))
                break
    except KeyboardInterrupt:
        interrupted, stop_reason = True, "interrupted (Ctrl-C)"
    best_gains = par.gains(best_x[None])[0]
    dthr_b, athr_b = par.thresholds_of(best_x[None])
    start_thr = (np.asarray(start_table.distance_thresholds_m),
                 np.asarray(start_table.angle_thresholds_rad))  # fmt: skip
    thr = (start_thr[0] if dthr_b is None else dthr_b[0],
           start_thr[1] if athr_b is None else athr_b[0])  # fmt: skip
    public = {k: v for k, v in settings.items() if k not in ("randn", "bounds")}
    public.update(sigma0=spec.sigma0, seed=spec.seed, parameters=par.n,
                  package=f"cma {cma.__version__}", gain_step_min=GAIN_STEP_MIN)  # fmt: skip
    return TuneResult(
        spec=spec, start_gains=start_table.gains.copy(), gains=best_gains,
        start_thresholds=start_thr, thresholds=thr, start_objective=start_j,
        objective=best_j, reference_terms=reference_terms, start_terms=start_terms,
        terms=best_terms, history=history, evaluations=evaluations, generations=generations,
        popsize=lam, interrupted=interrupted, stop_reason=stop_reason,
        wall_s=time.perf_counter() - t_start, evaluate_s=evaluate_s, cma_settings=public,
        labels=labels, robot_steps=evaluations * steps_per_candidate,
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
