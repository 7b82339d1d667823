"""The fuzzy gain scheduler (`fuzzy-pid`): the knowledge base read fuzzily, as a zero-order
Takagi-Sugeno-Kang system over (e_l, |e_a|) (docs/model.md, "The fuzzy PID").

Each axis has one linguistic term per interval of the rule table: a trapezoid that is 1 inside
its interval and ramps linearly to 0 across a transition of half width h centred on each of
its thresholds, so neighbouring terms cross at 0.5 exactly at the threshold and the terms of an
axis sum to 1 everywhere. The half width is a fraction (the run option fuzzy_overlap_*) of the
widest that keeps the transitions apart and inside the axis (0 <= e_l, |e_a| <= pi). Every cell
is a rule "IF e_l IS row AND |e_a| IS col THEN gains = the cell's gains"; its firing strength is
the t-norm (product or minimum) of its two memberships; the gains are the firing-weighted mean
of the cells' gains. kb.fuzzy builds the same system with a fuzzy logic library (simpful), and
a test holds the two equal.

`fuzzy_gains` is the compiled form the kernel inlines (`sim.kernel._gains`, CTRL_FUZZY): the
half widths come from the table's thresholds in force, so a knowledge base swapped in between
two steps is read with its own terms.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from sim import layout as L
from sim.expert import RuleArrays, interval_index

__all__ = ["TNORMS", "fuzzy_gains", "max_half_width", "transition_half_widths"]

TNORMS = ("product", "min")
"""The t-norms of a rule's AND, by their code in P_FZ_TNORM (its index here)."""

# The fuzzy scheduler's columns of its parameter block (sim.layout.P_FZ0, 4 columns).
P_FZ_OVERLAP_L = L.P_FZ0 + 0  # fraction of the widest transition on e_l, (0, 1]
P_FZ_OVERLAP_A = L.P_FZ0 + 1  # ... on |e_a|
P_FZ_TNORM = L.P_FZ0 + 2  # index in TNORMS


@njit(cache=True, inline="always")
def max_half_width(thresholds: np.ndarray, n: int, upper: float) -> float:
    """The widest half width of a transition around each of n ascending thresholds such that
    no two transitions overlap and none leaves [0, upper] (the room of check_band_widths): the
    least of the first threshold, half of each inner gap and upper minus the last. 0 for n = 0."""
    if n == 0:
        return 0.0
    room = min(thresholds[0], upper - thresholds[n - 1])
    for m in range(1, n):
        room = min(room, 0.5 * (thresholds[m] - thresholds[m - 1]))
    return room


@njit(cache=True, inline="always")
def _terms(x: float, thresholds: np.ndarray, n: int, hard: int, h: float):  # fmt: skip
    """The (at most two) terms of one axis in which x has a membership: (lo, hi, mu_lo,
    mu_hi). Inside the transition of threshold m (|x - t_m| < h) terms m and m + 1 share,
    mu_hi = (x - t_m + h) / 2h; elsewhere the hard match alone, with membership 1."""
    lo = hard
    hi = hard
    s = 0.0
    for m in range(n):
        if abs(x - thresholds[m]) < h:
            lo = m
            hi = m + 1
            s = (x - (thresholds[m] - h)) / (2.0 * h)
    return lo, hi, 1.0 - s, s


@njit(cache=True, inline="always")
def fuzzy_gains(
    e_l: float,
    abs_e_a: float,
    rules: RuleArrays,
    overlap: tuple[float, float],
    tnorm: int,
    gains_out: np.ndarray,
    cubic_out: np.ndarray,
) -> tuple[int, float]:
    """The fuzzy scheduler's gains at (e_l [m], |e_a| [rad]), written to gains_out[0:6];
    returns (rule, share): the hard match, which is the rule of the largest firing strength,
    and its share of the total strength. overlap: the fractions (e_l, |e_a|) of the widest
    transitions; tnorm: the index in TNORMS. cubic_out[0:8] is cleared (no cubic here)."""
    n_d = rules.n_distance
    n_a = rules.n_angle
    d_thr = rules.distance_thresholds
    a_thr = rules.angle_thresholds
    gains = rules.gains
    h_l = overlap[0] * max_half_width(d_thr, n_d, math.inf)
    h_a = overlap[1] * max_half_width(a_thr, n_a, math.pi)
    row = interval_index(e_l, d_thr, rules.distance_above, n_d)
    col = interval_index(abs_e_a, a_thr, rules.angle_above, n_a)
    r0, r1, mr0, mr1 = _terms(e_l, d_thr, n_d, row, h_l)
    c0, c1, mc0, mc1 = _terms(abs_e_a, a_thr, n_a, col, h_a)
    if tnorm == 0:
        w00 = mr0 * mc0
        w01 = mr0 * mc1
        w10 = mr1 * mc0
        w11 = mr1 * mc1
    else:
        w00 = min(mr0, mc0)
        w01 = min(mr0, mc1)
        w10 = min(mr1, mc0)
        w11 = min(mr1, mc1)
    total = w00 + w01 + w10 + w11
    for g in range(6):
        gains_out[g] = (w00 * gains[r0, c0, g] + w01 * gains[r0, c1, g]
                        + w10 * gains[r1, c0, g] + w11 * gains[r1, c1, g]) / total  # fmt: skip
    for i in range(8):
        cubic_out[i] = 0.0
    mu_row = mr0 if row == r0 else mr1
    mu_col = mc0 if col == c0 else mc1
    strongest = mu_row * mu_col if tnorm == 0 else min(mu_row, mu_col)
    return row * (n_a + 1) + col, strongest / total


def transition_half_widths(
    distance_thresholds_m: np.ndarray,
    angle_thresholds_rad: np.ndarray,
    overlap_l: float,
    overlap_a: float,
) -> tuple[float, float]:
    """The transitions' half widths (e_l [m], |e_a| [rad]) of a table's terms for the overlap
    fractions, as the kernel computes them."""
    d = np.asarray(distance_thresholds_m, dtype=np.float64)
    a = np.asarray(angle_thresholds_rad, dtype=np.float64)
    return (
        overlap_l * float(max_half_width(d, len(d), math.inf)),
        overlap_a * float(max_half_width(a, len(a), math.pi)),
    )
