"""sim/target.py's compiled functions at commit 8197ca7, verbatim."""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from app.bench_reference import fastmath as fm

TGT_SEGMENT = 0  # from A towards B at a constant speed from t_start, then hover at B

TGT_CIRCLE = 1  # constant speed on a circle

TGT_SINES = 2  # smooth random motion: a sum of sines per axis, bounded

TGT_TABLE = 3  # recorded trajectory, linear interpolation

TGT_HOLD = 4  # a point set from outside between two steps (a UAV dragged by hand), held


@njit(cache=True, inline="always")
def target_position(
    kind: int,
    tp: np.ndarray,
    tbl_t: np.ndarray,
    tbl_x: np.ndarray,
    tbl_y: np.ndarray,
    start: int,
    length: int,
    t: float,
) -> tuple[float, float]:
    """Ground position of the UAV at time t [s]. tp: the kind's parameters (N_TGT,)."""
    if kind == TGT_HOLD:
        return tp[0], tp[1]
    if kind == TGT_SEGMENT:
        ax, ay, bx, by, speed, t0 = tp[0], tp[1], tp[2], tp[3], tp[4], tp[5]
        dx = bx - ax
        dy = by - ay
        dist = math.sqrt(dx * dx + dy * dy)
        if t <= t0 or dist == 0.0:
            return ax, ay
        s = speed * (t - t0)
        if s >= dist:
            return bx, by
        f = s / dist
        return ax + f * dx, ay + f * dy
    if kind == TGT_CIRCLE:
        ang = tp[4] + tp[3] * t
        return tp[0] + tp[2] * fm.cos(ang), tp[1] + tp[2] * fm.sin(ang)
    if kind == TGT_SINES:
        return _sines(tp, t)
    # TGT_TABLE
    last = start + length - 1
    if t <= tbl_t[start]:
        return tbl_x[start], tbl_y[start]
    if t >= tbl_t[last]:
        return tbl_x[last], tbl_y[last]
    lo = start
    hi = last
    while hi - lo > 1:  # tbl_t[lo] < t < tbl_t[hi]
        mid = (lo + hi) // 2
        if tbl_t[mid] <= t:
            lo = mid
        else:
            hi = mid
    f = (t - tbl_t[lo]) / (tbl_t[hi] - tbl_t[lo])
    return tbl_x[lo] + f * (tbl_x[hi] - tbl_x[lo]), tbl_y[lo] + f * (tbl_y[hi] - tbl_y[lo])


@njit(cache=True, inline="always")
def _sines(tp: np.ndarray, t: float) -> tuple[float, float]:
    """TGT_SINES: per axis a centre plus two sines (amplitude, frequency, phase)."""
    x = tp[0] + tp[2] * fm.sin(tp[3] * t + tp[4])
    x += tp[5] * fm.sin(tp[6] * t + tp[7])
    y = tp[1] + tp[8] * fm.sin(tp[9] * t + tp[10])
    y += tp[11] * fm.sin(tp[12] * t + tp[13])
    return x, y


@njit(cache=True, inline="always")
def target_track(
    kind: int,
    tp: np.ndarray,
    tbl_t: np.ndarray,
    tbl_x: np.ndarray,
    tbl_y: np.ndarray,
    start: int,
    length: int,
    k0: int,
    n: int,
    dt: float,
    out_x: np.ndarray,
    out_y: np.ndarray,
) -> None:
    """The positions at the control periods k0 .. k0 + n - 1 (t = k dt) into out_x/out_y[:n]:
    the same numbers as target_position at each t. The analytic kinds' loops have no branch
    and use sim.fastmath, so the compiler evaluates several periods at once."""
    if kind == TGT_SINES:
        for s in range(n):
            out_x[s], out_y[s] = _sines(tp, (k0 + s) * dt)
    elif kind == TGT_CIRCLE:
        for s in range(n):
            ang = tp[4] + tp[3] * ((k0 + s) * dt)
            out_x[s] = tp[0] + tp[2] * fm.cos(ang)
            out_y[s] = tp[1] + tp[2] * fm.sin(ang)
    else:
        for s in range(n):
            out_x[s], out_y[s] = target_position(kind, tp, tbl_t, tbl_x, tbl_y, start, length,
                                                 (k0 + s) * dt)  # fmt: skip
