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
from dataclasses import asdict, dataclass

import numpy as np

from sim.metrics import METRIC_COLUMNS

__all__ = ["TERMS", "Weights", "case_terms", "mean_terms", "parse_weights", "score"]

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


def score(terms: np.ndarray, reference: np.ndarray, weights: Weights) -> np.ndarray:
    """The objective of each candidate: terms [K, n_cases, len(TERMS)] (`case_terms`),
    reference [n_cases, len(TERMS)] (the starting knowledge base's)."""
    floor = np.array([FLOORS[t] for t in TERMS])
    scale = np.maximum(np.asarray(reference, dtype=np.float64), floor)
    w = weights.array()
    with np.errstate(invalid="ignore"):
        j = ((np.asarray(terms) / scale) @ w).mean(axis=-1) / w.sum()
    return np.where(np.isfinite(j), j, np.inf)
