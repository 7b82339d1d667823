"""A knowledge base read fuzzily, built with a fuzzy logic library (simpful): the rule base
that `fuzzy-pid` runs, as the library states and infers it (docs/model.md, "The fuzzy PID").

The kernel does not call the library: it evaluates the same zero-order Sugeno system with its
own membership arithmetic (`sim.fuzzy.fuzzy_gains`, compiled), and tests hold the two equal.
This module is where the rule base is written in the library's terms, to read, to plot and to
check the compiled form against.

Terms (per axis, one per interval of the table): point-based trapezoids, shouldered at both
ends; term k of an axis with thresholds t_0 < ... < t_{n-1} and transition half width h is 0
up to t_{k-1} - h, rises linearly to 1 at t_{k-1} + h, is 1 up to t_k - h and falls linearly
to 0 at t_k + h. Rules: "IF (e_l IS d<row>) AND (abs_e_a IS a<col>) THEN (<gain> IS
r<row>c<col>_<gain>)", one per cell and gain, the consequents the cell's gains as crisp
values. AND: product (simpful's AND_PRODUCT) or minimum (its default). Defuzzification:
simpful's Sugeno inference, the firing-weighted mean of the crisp consequents.
"""

from __future__ import annotations

import math

import numpy as np
import simpful as sf

from sim.controllers import FuzzyScheduler
from sim.expert import GAIN_NAMES, RuleTable
from sim.fuzzy import transition_half_widths

__all__ = ["FuzzyRuleBase", "fuzzy_rule_base", "term_points"]

E_L = "e_l"
ABS_E_A = "abs_e_a"


def term_points(thresholds: np.ndarray, half_width: float) -> list[list[list[float]]]:
    """The points (x, membership) of each term of one axis, in interval order."""
    t = [float(v) for v in thresholds]
    h = half_width
    n = len(t)
    if n == 0:
        return [[[0.0, 1.0], [1.0, 1.0]]]  # one term, membership 1 everywhere (shouldered)
    terms = [[[t[0] - h, 1.0], [t[0] + h, 0.0]]]
    for k in range(1, n):
        terms.append([[t[k - 1] - h, 0.0], [t[k - 1] + h, 1.0], [t[k] - h, 1.0], [t[k] + h, 0.0]])
    terms.append([[t[n - 1] - h, 0.0], [t[n - 1] + h, 1.0]])
    return terms


class FuzzyRuleBase:
    """A rule table's fuzzy reading as a simpful FuzzySystem (`system`), with inference at a
    point. half_widths: the transitions' half widths (e_l [m], |e_a| [rad])."""

    def __init__(self, table: RuleTable, scheduler: FuzzyScheduler) -> None:
        scheduler.validate()
        self.table = table
        self.scheduler = scheduler
        self.half_widths = transition_half_widths(
            table.distance_thresholds_m, table.angle_thresholds_rad,
            scheduler.overlap_l, scheduler.overlap_a,
        )  # fmt: skip
        operators = ["AND_PRODUCT"] if scheduler.tnorm == "product" else None
        fs = sf.FuzzySystem(operators=operators, show_banner=False, verbose=False)
        for name, thresholds, half, prefix in (
            (E_L, table.distance_thresholds_m, self.half_widths[0], "d"),
            (ABS_E_A, table.angle_thresholds_rad, self.half_widths[1], "a"),
        ):
            sets = [sf.FuzzySet(points=pts, term=f"{prefix}{k}")
                    for k, pts in enumerate(term_points(thresholds, half))]  # fmt: skip
            fs.add_linguistic_variable(name, sf.LinguisticVariable(sets, concept=name))
        rules = []
        for r in range(table.n_rows):
            for c in range(table.n_cols):
                for i, gain in enumerate(GAIN_NAMES):
                    out = f"r{r}c{c}_{gain}"
                    fs.set_crisp_output_value(out, float(table.gains[r, c, i]), verbose=False)
                    rules.append(
                        f"IF ({E_L} IS d{r}) AND ({ABS_E_A} IS a{c}) THEN ({gain} IS {out})"
                    )
        fs.add_rules(rules, verbose=False)
        self.system = fs

    def gains(self, e_l: float, abs_e_a: float) -> np.ndarray:
        """The six gains (GAIN_NAMES' order) by the library's Sugeno inference at
        (e_l [m], |e_a| [rad])."""
        if not (math.isfinite(e_l) and math.isfinite(abs_e_a)):
            raise ValueError("e_l and |e_a| must be finite")
        self.system.set_variable(E_L, float(e_l), verbose=False)
        self.system.set_variable(ABS_E_A, float(abs_e_a), verbose=False)
        out = self.system.Sugeno_inference(list(GAIN_NAMES), ignore_warnings=True)
        return np.array([float(out[g]) for g in GAIN_NAMES])


def fuzzy_rule_base(table: RuleTable, scheduler: FuzzyScheduler | None = None) -> FuzzyRuleBase:
    """The fuzzy reading of a rule table with the library (default: the run options'
    defaults)."""
    return FuzzyRuleBase(table, scheduler or FuzzyScheduler())
