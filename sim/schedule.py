"""The scheduled PID: the knowledge base's gains interpolated bilinearly in (e_l, |e_a|) between
the cells' centres, the continuous alternative to switching rules (docs/model.md, "Scheduled
PID").

A cell's centre on an axis is the middle of its interval. The first distance interval starts
at 0; the outer distance interval (beyond the last threshold, open) is read as wide as the one
below it, so its centre is the last threshold plus half that width (1.5 x the threshold when
there is one); the outer angle interval ends at 180 deg. Below the first centre and beyond the
last the gains are held (clamped). At each centre the gains are the cell's own; between two
they are linear on each axis, so they are continuous everywhere, also across a threshold.

`rule` is the nearest cell: on each axis the cell whose centre is nearer (a tie goes to the
outer one); `share` is that cell's bilinear weight (1 at its centre, at least 1/4).

Compiled, inlined into the kernel (`sim.kernel._gains`); `scheduled_gains_at` is the same
code for one point, for tests and people.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from sim.expert import RuleTable


@njit(cache=True, inline="always")
def _centre(k, thresholds, n, top):  # fmt: skip
    """The centre of interval k of n + 1 (n thresholds, the last interval ending at top)."""
    lo = 0.0 if k == 0 else thresholds[k - 1]
    hi = top if k == n else thresholds[k]
    return 0.5 * (lo + hi)


@njit(cache=True, inline="always")
def axis_weights(x, thresholds, n, top):  # fmt: skip
    """Where x stands between the centres of one axis: (lo, hi, w), the intervals lo and
    hi = lo + 1 whose centres bracket x and the weight w of hi (lo = hi and w = 0 outside the
    outermost centres: held)."""
    if n == 0:
        return 0, 0, 0.0
    c_lo = _centre(0, thresholds, n, top)
    if x <= c_lo:
        return 0, 0, 0.0
    for k in range(1, n + 1):
        c_hi = _centre(k, thresholds, n, top)
        if x < c_hi:
            return k - 1, k, (x - c_lo) / (c_hi - c_lo)
        c_lo = c_hi
    return n, n, 0.0


@njit(cache=True, inline="always")
def distance_top(thresholds, n):  # fmt: skip
    """Where the open outer distance interval is taken to end: the last threshold plus the
    width of the interval below it."""
    if n == 0:
        return 0.0
    below = thresholds[n - 2] if n > 1 else 0.0
    return 2.0 * thresholds[n - 1] - below


@njit(cache=True, inline="always")
def scheduled_gains(e_l, abs_e_a, rules, g, cub):  # fmt: skip
    """The gains at (e_l [m], |e_a| [rad]) into g[0:6] (GAIN_NAMES' order), the cubics of
    smoothing (none) zeroed in cub; returns (rule, share) of the nearest cell."""
    nd = rules.n_distance
    na = rules.n_angle
    dthr = rules.distance_thresholds
    r0, r1, wr = axis_weights(e_l, dthr, nd, distance_top(dthr, nd))
    c0, c1, wc = axis_weights(abs_e_a, rules.angle_thresholds, na, math.pi)
    gains = rules.gains
    for i in range(6):
        g[i] = ((1.0 - wr) * ((1.0 - wc) * gains[r0, c0, i] + wc * gains[r0, c1, i])
                + wr * ((1.0 - wc) * gains[r1, c0, i] + wc * gains[r1, c1, i]))  # fmt: skip
    for i in range(8):
        cub[i] = 0.0
    row = r1 if wr >= 0.5 else r0
    col = c1 if wc >= 0.5 else c0
    share = (wr if wr >= 0.5 else 1.0 - wr) * (wc if wc >= 0.5 else 1.0 - wc)
    return row * (na + 1) + col, share


def scheduled_gains_at(
    table: RuleTable, e_l_m: float, e_a_rad: float
) -> tuple[np.ndarray, int, float]:
    """The scheduled PID's gains (6, GAIN_NAMES' order), rule and share at one point
    (e_a wrapped or not: |e_a| is read)."""
    g = np.empty(6)
    cub = np.empty(8)
    rule, share = scheduled_gains(float(e_l_m), abs(float(e_a_rad)), table.arrays(), g, cub)
    return g, int(rule), float(share)


def cell_centres(table: RuleTable) -> tuple[np.ndarray, np.ndarray]:
    """The cells' centres: distances [m] (n_rows,) and |e_a| [rad] (n_cols,)."""
    d, a = table.distance_thresholds_m, table.angle_thresholds_rad
    d_top = float(distance_top(d, len(d))) if len(d) else 0.0
    rows = [_centre(k, d, len(d), d_top) for k in range(table.n_rows)] if len(d) else [0.0]
    cols = [_centre(k, a, len(a), math.pi) for k in range(table.n_cols)] if len(a) else [0.0]
    return np.array(rows, dtype=np.float64), np.array(cols, dtype=np.float64)
