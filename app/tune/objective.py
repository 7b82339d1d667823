"""The objective a tuning run minimises: the paper's four metrics and the largest control jump
at rule switches, each relative to the starting knowledge base, in a weighted sum.

For a set of cases (scenarios x seeds) and metrics [K, n_cases, len(METRIC_COLUMNS)] from
`sim.engine.evaluate_gains`, term i of candidate k is the mean over the cases of metric i,
divided by the same mean for the reference (the starting knowledge base, expert-smooth, on
the same cases; never less than the term's floor). J = sum_i w_i term_i / sum_i w_i: the
reference scores exactly 1.0 whatever the weights, and 0.9 is "10 % better".

A run that never settles (time cost null) counts its whole duration as its time cost; a
metric that is not finite otherwise (a diverged run) makes the candidate's objective +inf.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np

from sim.metrics import METRIC_COLUMNS

__all__ = ["TERMS", "Weights", "objective_terms", "parse_weights", "score"]

_COL = {name: i for i, name in enumerate(METRIC_COLUMNS)}

TERMS = ("average", "overshoot", "steady", "time", "jump")
"""Names of the objective's terms, as `--objective` spells them."""
TERM_METRICS = {
    "average": "average_deviation_m",
    "overshoot": "overshoot_m",
    "steady": "steady_state_deviation_m",
    "time": "time_cost_s",
    "jump": "max_switch_jump (linear + angular)",
}
FLOORS = {"average": 1e-3, "overshoot": 1e-3, "steady": 1e-4, "time": 0.1, "jump": 1e-3}
"""Smallest reference value of each term (m, m, m, s, command units): a reference of 0
(e.g. no rule switch at all) does not divide by zero."""


@dataclass(frozen=True)
class Weights:
    """Weights of the objective's terms; each finite and >= 0, not all 0."""

    average: float = 0.3
    overshoot: float = 0.2
    steady: float = 0.1
    time: float = 0.3
    jump: float = 0.1

    def __post_init__(self) -> None:
        for name, w in asdict(self).items():
            if isinstance(w, bool) or not isinstance(w, int | float):
                raise ValueError(f"{name}: weight must be a number (got {w!r})")
            if not math.isfinite(w) or w < 0.0:
                raise ValueError(f"{name}: weight must be a finite number >= 0 (got {w!r})")
        if sum(asdict(self).values()) <= 0.0:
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


def objective_terms(metrics: np.ndarray) -> np.ndarray:
    """Per candidate, the mean over the cases of each term's metric: [K, n_cases, M] ->
    [K, len(TERMS)] (time cost null -> the run's duration; any other non-finite -> inf)."""
    m = np.asarray(metrics, dtype=np.float64)
    time = m[..., _COL["time_cost_s"]]
    time = np.where(np.isnan(time), m[..., _COL["duration_s"]], time)
    jump = m[..., _COL["max_switch_jump_linear"]] + m[..., _COL["max_switch_jump_angular"]]
    per_case = np.stack(
        [m[..., _COL["average_deviation_m"]], m[..., _COL["overshoot_m"]],
         m[..., _COL["steady_state_deviation_m"]], time, jump],
        axis=-1,
    )  # fmt: skip
    per_case = np.where(np.isfinite(per_case), per_case, np.inf)
    return np.asarray(per_case.mean(axis=1))


def score(terms: np.ndarray, reference: np.ndarray, weights: Weights) -> np.ndarray:
    """The objective of each candidate: terms [K, len(TERMS)], reference [len(TERMS)]."""
    floor = np.array([FLOORS[t] for t in TERMS])
    scale = np.maximum(np.asarray(reference, dtype=np.float64), floor)
    with np.errstate(invalid="ignore"):
        w = weights.array()
        j = (np.asarray(terms) / scale) @ w / w.sum()
    return np.where(np.isfinite(j), j, np.inf)
