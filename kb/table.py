"""The knowledge base as the simulation consumes it: immutable numpy arrays.

A `RuleTable` is what a validated knowledge-base document compiles to (see `kb.document`).
Rows are distance intervals in ascending e_l, columns are heading intervals in ascending |e_a|.
Rule ``r = row * n_cols + col``. Gains are ordered as `GAIN_NAMES`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

GAIN_NAMES = ("kp_a", "ki_a", "kd_a", "kp_l", "ki_l", "kd_l")
"""Order of the six gains everywhere: angular (kp, ki, kd), then linear (kp, ki, kd)."""


@dataclass(frozen=True, eq=False)
class RuleTable:
    """Thresholds, boundary sides and gains of a knowledge base.

    distance_thresholds_m: (n_rows - 1,) strictly increasing, metres.
    distance_above: (n_rows - 1,) bool; True if e_l equal to the threshold belongs to the row above.
    angle_thresholds_rad: (n_cols - 1,) strictly increasing in (0, pi), radians of |e_a|.
    angle_above: (n_cols - 1,) bool; True if |e_a| equal to the threshold belongs to the
        column above.
    gains: (n_rows, n_cols, 6) float64, ordered as GAIN_NAMES.
    rule_names: one label per rule, row-major.
    """

    distance_thresholds_m: np.ndarray
    distance_above: np.ndarray
    angle_thresholds_rad: np.ndarray
    angle_above: np.ndarray
    gains: np.ndarray
    rule_names: tuple[str, ...]

    def __post_init__(self) -> None:
        for name in (
            "distance_thresholds_m",
            "distance_above",
            "angle_thresholds_rad",
            "angle_above",
            "gains",
        ):
            getattr(self, name).setflags(write=False)

    @property
    def n_rows(self) -> int:
        return int(self.gains.shape[0])

    @property
    def n_cols(self) -> int:
        return int(self.gains.shape[1])

    @property
    def n_rules(self) -> int:
        return self.n_rows * self.n_cols

    @classmethod
    def single_rule(
        cls, gains: tuple[float, float, float, float, float, float], name: str = "fixed"
    ) -> RuleTable:
        """A table with one rule: the expert PID with it is a fixed-gain PID."""
        return cls(
            distance_thresholds_m=np.zeros(0),
            distance_above=np.zeros(0, dtype=np.bool_),
            angle_thresholds_rad=np.zeros(0),
            angle_above=np.zeros(0, dtype=np.bool_),
            gains=np.asarray(gains, dtype=np.float64).reshape(1, 1, 6).copy(),
            rule_names=(name,),
        )
