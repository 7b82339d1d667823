"""The objective a tuning run minimises: the paper's four metrics, the largest control jump
at rule switches and the largest control jump anywhere, each relative to the starting
knowledge base, in a weighted sum.

For a set of cases (scenarios x seeds) and metrics [K, n_cases, len(METRIC_COLUMNS)] from
`sim.engine.evaluate_gains`, term i of candidate k on case c is its metric i divided by the
reference's (the starting knowledge base, expert-smooth, on the same case; never less than
the term's floor), so that every case counts alike whatever its scale. J = mean over the
cases of sum_i w_i term_i, divided by sum_i w_i: the reference scores 1.0 whatever the
weights (a little less where its metric is below the floor), and 0.9 is "10 % better".

A run that never settles (time cost null) counts its whole duration as its time cost; a
metric that is not finite otherwise (a diverged run) makes the candidate's objective +inf.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import asdict, dataclass

import numpy as np

from sim.metrics import METRIC_COLUMNS

__all__ = [
    "MEAN",
    "TERMS",
    "Aggregate",
    "Harm",
    "Weights",
    "case_scores",
    "case_terms",
    "family_groups",
    "group_means",
    "mean_terms",
    "parse_harm",
    "parse_tail",
    "parse_weights",
    "roughness",
    "score",
]

_COL = {name: i for i, name in enumerate(METRIC_COLUMNS)}

TERMS = ("average", "overshoot", "steady", "time", "jump", "control")
"""Names of the objective's terms, as `--objective` spells them."""
TERM_METRICS = {
    "average": "average_deviation_m",
    "overshoot": "overshoot_m",
    "steady": "steady_state_deviation_m",
    "time": "time_cost_s",
    "jump": "max_switch_jump (linear + angular)",
    "control": "max_control_jump (linear + angular)",
}
FLOORS = {"average": 1e-2, "overshoot": 1e-2, "steady": 1e-3, "time": 0.5, "jump": 1e-2,
          "control": 1e-2}  # fmt: skip
"""Smallest reference value of each term (m, m, m, s, command units): differences below
these are not worth a trade (1 cm, 1 mm of steady-state deviation, half a second, 0.01
command units), and a reference of 0 (e.g. no rule switch at all) does not divide by zero."""


@dataclass(frozen=True)
class Weights:
    """Weights of the objective's terms; each finite and >= 0, not all 0. `control` (the
    largest step of either command anywhere) keeps a search from buying tracking with a
    command that swings: with it at 0, tables tuned on rear and random jumped 4-12x harder
    than Table 1 and did worse than it on scenarios they were not tuned on."""

    average: float = 0.3
    overshoot: float = 0.2
    steady: float = 0.1
    time: float = 0.3
    jump: float = 0.1
    control: float = 0.1

    def __post_init__(self) -> None:
        for name, w in asdict(self).items():
            if isinstance(w, bool) or not isinstance(w, int | float):
                raise ValueError(f"{name}: weight must be a number (got {w!r})")
            if not math.isfinite(w) or w < 0.0:
                raise ValueError(f"{name}: weight must be a finite number >= 0 (got {w!r})")
        total = sum(asdict(self).values())
        if not math.isfinite(total):  # each finite, yet the score would be inf or nan
            raise ValueError(f"the weights' sum must be finite (got {total!r})")
        if total <= 0.0:
            raise ValueError("at least one weight must be > 0")

    def array(self) -> np.ndarray:
        return np.array([getattr(self, t) for t in TERMS])

    def text(self) -> str:
        return ",".join(f"{t}={getattr(self, t):g}" for t in TERMS)


def parse_weights(text: str) -> Weights:
    """`average=0.3,time=0.5` -> Weights (terms not named keep their default)."""
    values: dict[str, float] = {}
    for part in text.split(","):
        if not part.strip():
            continue
        name, sep, value = part.partition("=")
        name = name.strip()
        if not sep or name not in TERMS:
            raise ValueError(
                f"{part.strip()!r}: use TERM=WEIGHT with TERM one of {', '.join(TERMS)}"
            )
        try:
            values[name] = float(value)
        except ValueError:
            raise ValueError(f"{name}: {value.strip()!r} is not a number") from None
    return Weights(**values)


def case_terms(metrics: np.ndarray) -> np.ndarray:
    """Each term's metric per candidate and case: [K, n_cases, M] -> [K, n_cases, len(TERMS)]
    (time cost null -> the run's duration; any other non-finite -> inf)."""
    m = np.asarray(metrics, dtype=np.float64)
    time = m[..., _COL["time_cost_s"]]
    time = np.where(np.isnan(time), m[..., _COL["duration_s"]], time)
    jump = m[..., _COL["max_switch_jump_linear"]] + m[..., _COL["max_switch_jump_angular"]]
    control = m[..., _COL["max_control_jump_linear"]] + m[..., _COL["max_control_jump_angular"]]
    per_case = np.stack(
        [m[..., _COL["average_deviation_m"]], m[..., _COL["overshoot_m"]],
         m[..., _COL["steady_state_deviation_m"]], time, jump, control],
        axis=-1,
    )  # fmt: skip
    return np.where(np.isfinite(per_case), per_case, np.inf)


def mean_terms(terms: np.ndarray) -> np.ndarray:
    """Means over the cases, for tables: [..., n_cases, len(TERMS)] -> [..., len(TERMS)]."""
    return np.asarray(np.asarray(terms).mean(axis=-2))


def case_scores(terms: np.ndarray, reference: np.ndarray, weights: Weights) -> np.ndarray:
    """Each candidate's score on each case: sum_i w_i term_i / max(reference_i, floor_i),
    divided by sum_i w_i; terms [K, n_cases, len(TERMS)], reference [n_cases, len(TERMS)]
    -> [K, n_cases] (+inf where a term is not finite). The reference scores 1 on each case
    (a little less where its metric is below the floor)."""
    floor = np.array([FLOORS[t] for t in TERMS])
    scale = np.maximum(np.asarray(reference, dtype=np.float64), floor)
    w = weights.array()
    with np.errstate(invalid="ignore"):
        j = (np.asarray(terms) / scale) @ w / w.sum()
    return np.where(np.isfinite(j), j, np.inf)


TAILS = ("none", "cvar", "worst")


@dataclass(frozen=True)
class Aggregate:
    """How the cases' scores make one objective: J = (1 - weight) mean + weight tail, the
    tail being the mean of the worst `alpha` share of the cases (CVaR; at least one case),
    `worst` the worst case, `none` no tail (J = the mean). Each case's score is 1 for the
    reference, so J is 1 for it too, whatever the aggregate."""

    tail: str = "none"
    alpha: float = 0.25
    weight: float = 0.5

    def __post_init__(self) -> None:
        if self.tail not in TAILS:
            raise ValueError(f"tail: {self.tail!r} is not one of {', '.join(TAILS)}")
        if not (math.isfinite(self.alpha) and 0.0 < self.alpha <= 1.0):
            raise ValueError(f"tail: the share alpha must be in (0, 1] (got {self.alpha!r})")
        if not (math.isfinite(self.weight) and 0.0 <= self.weight <= 1.0):
            raise ValueError(f"tail weight: must be in [0, 1] (got {self.weight!r})")

    def __call__(self, scores: np.ndarray) -> np.ndarray:
        """[K, n_cases] -> [K]."""
        s = np.asarray(scores, dtype=np.float64)
        mean = s.mean(axis=-1)
        if self.tail == "none" or self.weight == 0.0:
            return np.asarray(mean)
        n = s.shape[-1]
        worst = 1 if self.tail == "worst" else max(1, math.ceil(self.alpha * n - 1e-9))
        tail = -np.sort(-s, axis=-1)[..., :worst].mean(axis=-1)
        with np.errstate(invalid="ignore"):
            j = (1.0 - self.weight) * mean + self.weight * tail
        return np.where(np.isnan(j), np.inf, j)

    def text(self) -> str:
        if self.tail == "none" or self.weight == 0.0:
            return "the mean over the cases"
        what = "the worst case" if self.tail == "worst" else (
            f"the mean of the worst {self.alpha * 100:g} % of the cases (CVaR)")  # fmt: skip
        return f"{1 - self.weight:g} x the mean over the cases + {self.weight:g} x {what}"


MEAN = Aggregate()


def parse_tail(text: str, weight: float) -> Aggregate:
    """`none`, `worst` or `cvar:ALPHA` (ALPHA in (0, 1]) with the tail's weight."""
    name, _, arg = text.strip().partition(":")
    if name not in TAILS or (name != "cvar" and arg):
        raise ValueError(f"{text!r}: use none, worst or cvar:ALPHA (e.g. cvar:0.25)")
    if name == "cvar":
        try:
            alpha = float(arg) if arg else 0.25
        except ValueError:
            raise ValueError(f"{arg!r} is not a number (cvar:ALPHA, ALPHA in (0, 1])") from None
        return Aggregate("cvar", alpha, weight)
    return Aggregate(name, 0.25, weight)


def score(
    terms: np.ndarray, reference: np.ndarray, weights: Weights, aggregate: Aggregate = MEAN
) -> np.ndarray:
    """The objective of each candidate: terms [K, n_cases, len(TERMS)] (`case_terms`),
    reference [n_cases, len(TERMS)] (the starting knowledge base's) -> [K]."""
    j = aggregate(case_scores(terms, reference, weights))
    return np.where(np.isfinite(j), j, np.inf)


PAPER_TERMS = ("average", "overshoot", "steady", "time")
JUMP_TERMS = ("jump", "control")


HARM_SCOPES = ("family", "case")


def family_groups(labels: Sequence[tuple[str, int]]) -> np.ndarray:
    """Each case's family (its scenario) as an index, in the order the families first come:
    [("family:rear", 0), ("family:lateral", 0), ("family:rear", 1)] -> [0, 1, 0]."""
    index: dict[str, int] = {}
    return np.array([index.setdefault(name, len(index)) for name, _ in labels], dtype=np.int64)


def group_means(terms: np.ndarray, groups: np.ndarray) -> np.ndarray:
    """The mean of each group's cases: [..., n, T] with groups [n] (0..G-1) -> [..., G, T]."""
    t = np.asarray(terms, dtype=np.float64)
    g = np.asarray(groups)
    return np.stack([t[..., g == i, :].mean(axis=-2) for i in range(int(g.max()) + 1)],
                    axis=-2)  # fmt: skip


@dataclass(frozen=True)
class Harm:
    """ "Do no harm": each of the paper's four metrics at most (1 + worse_pct / 100) x the
    reference's, the largest switch jump and the largest control jump at most jump_multiple x
    the reference's (each reference value taken at least at its floor, so that a difference
    too small to count is not a violation).

    `scope` says of what: `family` (the default) the means over each family's cases (a
    scenario's seeds), the quantity a family's report and the issue's target compare, so a
    candidate that trades one family's metric for the others' is refused however the cases
    average; `case` every case on its own, which on few seeds per family lets a family's mean
    move with the seeds drawn (the scope before families were compared)."""

    worse_pct: float = 5.0
    jump_multiple: float = 1.5
    scope: str = "family"

    def __post_init__(self) -> None:
        if not (math.isfinite(self.worse_pct) and 0.0 <= self.worse_pct <= 1000.0):
            raise ValueError(f"the percentage must be in [0, 1000] (got {self.worse_pct!r})")
        if not (math.isfinite(self.jump_multiple) and 1.0 <= self.jump_multiple <= 1000.0):
            raise ValueError(
                f"the jumps' multiple must be in [1, 1000] (got {self.jump_multiple!r})"
            )
        if self.scope not in HARM_SCOPES:
            raise ValueError(f"the scope must be one of {', '.join(HARM_SCOPES)} "
                             f"(got {self.scope!r})")  # fmt: skip

    def limits(self, reference: np.ndarray) -> np.ndarray:
        """The largest allowed value of each term on each row (a case or a family's mean):
        [n, T] -> [n, T]."""
        floor = np.array([FLOORS[t] for t in TERMS])
        factor = np.array([1.0 + self.worse_pct / 100.0 if t in PAPER_TERMS
                           else self.jump_multiple for t in TERMS])  # fmt: skip
        return np.maximum(np.asarray(reference, dtype=np.float64), floor) * factor

    def _rows(self, terms: np.ndarray, reference: np.ndarray, groups: np.ndarray | None
              ) -> tuple[np.ndarray, np.ndarray]:  # fmt: skip
        """What the limits apply to: the cases, or (scope family) each family's means."""
        if self.scope == "case":
            return np.asarray(terms), np.asarray(reference)
        if groups is None:
            raise ValueError("scope family: the limits need each case's family (groups)")
        return group_means(terms, groups), group_means(reference, groups)

    def excess(self, terms: np.ndarray, reference: np.ndarray,
               groups: np.ndarray | None = None) -> np.ndarray:  # fmt: skip
        """How far each term is beyond its limit, relative to it (0 within): terms [K, n, T],
        reference [n, T] -> [K, n, T] (scope case) or [K, G, T] (scope family: the family
        means, groups [n] as family_groups gives them)."""
        return self._excess(*self._rows(terms, reference, groups))

    def _excess(self, terms: np.ndarray, reference: np.ndarray) -> np.ndarray:
        with np.errstate(invalid="ignore"):
            e = np.maximum(terms / self.limits(reference) - 1.0, 0.0)
        return np.where(np.isnan(e), np.inf, e)

    def feasible(self, terms: np.ndarray, reference: np.ndarray,
                 groups: np.ndarray | None = None) -> np.ndarray:  # fmt: skip
        """Whether each candidate keeps every limit: [K, n, T] -> [K]."""
        return np.asarray(np.all(self.excess(terms, reference, groups) == 0.0, axis=(-2, -1)))

    def violations(self, terms: np.ndarray, reference: np.ndarray,
                   labels: Sequence[tuple[str, int]], limit: int = 5) -> list[str]:  # fmt: skip
        """One candidate's broken limits in words ([n, T] terms, the cases' labels), at most
        `limit` of them."""
        groups = family_groups(labels)
        t, r = self._rows(terms[None], reference, groups)
        names = ([f"{n} seed {s}" for n, s in labels] if self.scope == "case"
                 else [f"{n} (mean)" for n in dict.fromkeys(n for n, _ in labels)])  # fmt: skip
        lim = self.limits(r)
        out = []
        for c, i in zip(*np.nonzero(self._excess(t, r)[0]), strict=True):
            out.append(f"{names[c]}: {TERMS[i]} {t[0, c, i]:.4g} > {lim[c, i]:.4g}")
        return out[:limit] + ([f"and {len(out) - limit} more"] if len(out) > limit else [])

    def text(self) -> str:
        where = ("each family's mean over its validation cases" if self.scope == "family"
                 else "every validation case")  # fmt: skip
        return (f"{where}: the four metrics at most {self.worse_pct:g} % worse than Table "
                f"1's, the jumps at most {self.jump_multiple:g}x")  # fmt: skip


def parse_harm(text: str) -> Harm | None:
    """`off`, or `PCT,MULTIPLE[,family|case]` (e.g. 5,1.5: family means)."""
    if text.strip() == "off":
        return None
    parts = [p.strip() for p in text.split(",")]
    if len(parts) not in (2, 3):
        raise ValueError(f"{text!r}: use PCT,MULTIPLE[,family|case] (e.g. 5,1.5) or off")
    scope = parts[2] if len(parts) == 3 else "family"
    if scope not in HARM_SCOPES:
        raise ValueError(f"{scope!r}: the scope is family (each family's mean) or case")
    try:
        pct, mult = (float(p) for p in parts[:2])
    except ValueError:
        raise ValueError(f"{text!r}: PCT and MULTIPLE must be numbers") from None
    return Harm(pct, mult, scope)


def roughness(gains: np.ndarray, scale: np.ndarray) -> np.ndarray:
    """How much neighbouring cells' gains differ (what makes the jump at a switch): the mean,
    over the pairs of cells next to each other in a row or a column and over the six gains, of
    |g_a - g_b| / scale (per gain). gains [K, rows, cols, 6] -> [K]; 0 for one cell."""
    g = np.asarray(gains, dtype=np.float64) / np.asarray(scale, dtype=np.float64)
    diffs = []
    if g.shape[1] > 1:
        diffs.append(np.abs(np.diff(g, axis=1)).reshape(len(g), -1))
    if g.shape[2] > 1:
        diffs.append(np.abs(np.diff(g, axis=2)).reshape(len(g), -1))
    if not diffs:
        return np.zeros(len(g))
    return np.asarray(np.concatenate(diffs, axis=1).mean(axis=1))
