"""sim/expert.py's compiled functions at commit 8197ca7, verbatim."""

from __future__ import annotations

import math

import numpy as np
from numba import njit

TWO_PI = 2.0 * math.pi


@njit(cache=True, inline="always")
def wrap_angle(angle_rad: float) -> float:
    """Wrap an angle to (-pi, pi] (eq. 11's e_a as the rule table and the PID read it)."""
    # The branches cover every difference of two wrapped angles without the slow fmod.
    # (numba compiles `and`/`or` into slow branches: the kernel code uses & | and nested ifs.)
    if angle_rad > math.pi:
        if angle_rad <= 3.0 * math.pi:
            return angle_rad - TWO_PI
    elif angle_rad > -math.pi:
        return angle_rad
    elif angle_rad > -3.0 * math.pi:
        return angle_rad + TWO_PI
    return math.pi - (math.pi - angle_rad) % TWO_PI


@njit(cache=True, inline="always")
def interval_index(x: float, thresholds: np.ndarray, above: np.ndarray, n: int) -> int:
    """Index of the interval of x among n ascending thresholds, honouring boundary sides."""
    k = 0
    for m in range(n):
        t = thresholds[m]
        k += (x > t) | ((x == t) & above[m])
    return k


@njit(cache=True, inline="always")
def _band(
    x: float, thresholds: np.ndarray, n: int, hard: int, half_width: float
) -> tuple[int, int, float, float, float, float, float]:
    """Where x stands on one axis: (lo, hi, s, a, b, c, d).

    Inside the band of threshold m the intervals lo = m and hi = m + 1 share, hi with weight
    s = w(x) and lo with 1 - s, and (a, b, c, d) are the coefficients of the cubic w(x): with x0
    the band's lower edge and W its width, w(x) = 3((x-x0)/W)^2 - 2((x-x0)/W)^3, zero slope at
    both edges. Outside every band lo = hi = the hard match, s = 0 and the cubic is zero.
    """
    lo = hard
    hi = hard
    s = 0.0
    a = 0.0
    b = 0.0
    c = 0.0
    d = 0.0
    for m in range(n):
        if abs(x - thresholds[m]) < half_width:
            lo = m
            hi = m + 1
            x0 = thresholds[m] - half_width
            w = 2.0 * half_width
            u = (x - x0) / w
            s = u * u * (3.0 - 2.0 * u)
            w2 = w * w
            w3 = w2 * w
            a = -2.0 / w3
            b = 6.0 * x0 / w3 + 3.0 / w2
            c = -6.0 * x0 * x0 / w3 - 6.0 * x0 / w2
            d = 2.0 * x0 * x0 * x0 / w3 + 3.0 * x0 * x0 / w2
    return lo, hi, s, a, b, c, d


@njit(cache=True, inline="always")
def blend_gains(
    e_l: float,
    abs_e_a: float,
    d_thr: np.ndarray,
    d_above: np.ndarray,
    n_d: int,
    a_thr: np.ndarray,
    a_above: np.ndarray,
    n_a: int,
    gains: np.ndarray,
    half_l: float,
    half_a: float,
    gains_out: np.ndarray,
    cubic_out: np.ndarray,
) -> tuple[int, float]:
    """Gains in force at (e_l, |e_a|), written to gains_out[0:6]; returns (rule, share).

    gains: (rows, cols, 6) with rows = n_d + 1 and cols = n_a + 1 in use. The rule is the hard
    match, which is also the dominant rule of a blend; share is its weight in the blend (1
    outside every band). cubic_out[0:4] and [4:8] receive the weight cubics in force on the e_l
    axis (metres) and the |e_a| axis (radians). With zero band widths the blend is exactly the
    hard match's gains.
    """
    row = interval_index(e_l, d_thr, d_above, n_d)
    col = interval_index(abs_e_a, a_thr, a_above, n_a)
    r0, r1, sr, cubic_out[0], cubic_out[1], cubic_out[2], cubic_out[3] = _band(
        e_l, d_thr, n_d, row, half_l
    )
    c0, c1, sc, cubic_out[4], cubic_out[5], cubic_out[6], cubic_out[7] = _band(
        abs_e_a, a_thr, n_a, col, half_a
    )
    w00 = (1.0 - sr) * (1.0 - sc)
    w01 = (1.0 - sr) * sc
    w10 = sr * (1.0 - sc)
    w11 = sr * sc
    for g in range(6):
        gains_out[g] = (w00 * gains[r0, c0, g] + w01 * gains[r0, c1, g]
                        + w10 * gains[r1, c0, g] + w11 * gains[r1, c1, g])  # fmt: skip
    share = (1.0 - sr if row == r0 else sr) * (1.0 - sc if col == c0 else sc)
    return row * (n_a + 1) + col, share


@njit(cache=True, inline="always")
def smoothstep(z: float) -> float:
    """3z^2 - 2z^3: 0 at z = 0, 1 at z = 1, zero slope at both ends."""
    return z * z * (3.0 - 2.0 * z)


@njit(cache=True, inline="always")
def time_smooth(
    switched: bool,
    has_prev: bool,
    e_l: float,
    e_a: float,
    integ_l: float,
    integ_a: float,
    df_l: float,
    df_a: float,
    prev_kp_l: float,
    prev_kd_l: float,
    prev_kp_a: float,
    prev_kd_a: float,
    u_l: float,
    u_a: float,
    ts_l: float,
    ts_a: float,
    ts_age: float,
    window: float,
    dt: float,
    lim_l: float,
    lim_a: float,
    cub: np.ndarray,
) -> tuple[float, float, float, float, float, float]:
    """Time-domain smoothing (SPEC §5, second reading), one control period.

    At a switch the output continues from what the old rule (gains prev_*, kept in the robot's
    state) gives now and joins the new rule's output u along a cubic over `window` seconds:
    u_out = u + offset * (1 - w(age / window)). A switch inside a running transition starts
    from the output then in force. Returns (u_l, u_a, offset_l, offset_a, age, share) and
    writes the cubics of the offsets in the time since the switch to cub[0:4] (linear) and
    cub[4:8] (angular); share = w is the new rule's weight (1 once the window has passed).
    """
    if switched:
        fade = 0.0
        if ts_age < window:
            fade = 1.0 - smoothstep(ts_age / window)
        old_l = prev_kp_l * e_l + integ_l + prev_kd_l * df_l + ts_l * fade
        old_a = prev_kp_a * e_a + integ_a + prev_kd_a * df_a + ts_a * fade
        ts_l = min(max(old_l, -lim_l), lim_l) - u_l
        ts_a = min(max(old_a, -lim_a), lim_a) - u_a
        ts_age = 0.0
    elif has_prev:
        ts_age += dt
    for i in range(8):
        cub[i] = 0.0
    share = 1.0
    if ts_age < window:
        share = smoothstep(ts_age / window)
        u_l = min(max(u_l + ts_l * (1.0 - share), -lim_l), lim_l)
        u_a = min(max(u_a + ts_a * (1.0 - share), -lim_a), lim_a)
        w3 = window * window * window
        cub[0] = 2.0 * ts_l / w3
        cub[1] = -3.0 * ts_l / (window * window)
        cub[3] = ts_l
        cub[4] = 2.0 * ts_a / w3
        cub[5] = -3.0 * ts_a / (window * window)
        cub[7] = ts_a
    return u_l, u_a, ts_l, ts_a, ts_age, share
