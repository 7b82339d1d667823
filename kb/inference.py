"""The inference engine: from the tracking errors (e_l, e_a) to the rule in force and its gains.

Compiled with numba so that the simulation kernel (`sim.kernel`) and the scalar API here share
one implementation. The hard match honours each threshold's boundary side; the error-domain
smoothing of SPEC §5 blends neighbouring rules with a cubic over a band of chosen width centred
on each threshold (zero width: hard switching, i.e. the expert PID without smoothing).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numba import njit

from kb.table import GAIN_NAMES, RuleTable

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
    match; share is its weight in the blend (1 outside every band). cubic_out[0:4] and [4:8]
    receive the weight cubics in force on the e_l axis (metres) and the |e_a| axis (radians).
    With zero band widths the blend is exactly the hard match's gains.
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


def check_band_widths(table: RuleTable, distance_band_m: float, angle_band_rad: float) -> None:
    """Raise ValueError unless the smoothing bands fit: finite, non-negative, not overlapping,
    and inside the range of their error (e_l >= 0, 0 <= |e_a| <= pi)."""
    for label, width, thr, upper, unit, scale in (
        ("distance band", distance_band_m, table.distance_thresholds_m, math.inf, "m", 1.0),
        ("angle band", angle_band_rad, table.angle_thresholds_rad, math.pi, "deg", 180.0 / math.pi),
    ):
        if not math.isfinite(width) or width < 0.0:
            raise ValueError(
                f"{label}: width must be finite and >= 0 (got {width * scale:g} {unit})"
            )
        if width == 0.0 or len(thr) == 0:
            continue
        half = width / 2.0
        edges = np.concatenate(([0.0], thr, [upper]))
        gaps = np.diff(edges)
        # Inner gaps hold two half bands, the outer ones one.
        room = np.concatenate(([gaps[0]], gaps[1:-1] / 2.0, [gaps[-1]]))
        if half > room.min() + 1e-12:
            raise ValueError(
                f"{label}: width {width * scale:g} {unit} is too wide for thresholds "
                f"{', '.join(f'{t * scale:g}' for t in thr)} {unit}: bands would overlap "
                f"or leave the range (at most {2 * room.min() * scale:g} {unit})"
            )


@dataclass(frozen=True)
class Inference:
    """The outcome of inference at one point, for people and the REST API."""

    rule: int
    row: int
    col: int
    rule_name: str
    gains: dict[str, float]
    share: float
    distance_cubic: tuple[float, float, float, float]
    angle_cubic: tuple[float, float, float, float]

    def channel_gains(self) -> dict[str, dict[str, float]]:
        g = self.gains
        return {
            "angular": {"kp": g["kp_a"], "ki": g["ki_a"], "kd": g["kd_a"]},
            "linear": {"kp": g["kp_l"], "ki": g["ki_l"], "kd": g["kd_l"]},
        }


def infer(
    table: RuleTable,
    e_l: float,
    e_a_rad: float,
    distance_band_m: float = 0.0,
    angle_band_rad: float = 0.0,
) -> Inference:
    """Match (e_l, e_a) against the table; e_a is wrapped to (-pi, pi] first.

    With band widths > 0 the gains are the error-domain smoothed blend (SPEC §5).
    """
    if not (math.isfinite(e_l) and math.isfinite(e_a_rad)):
        raise ValueError("e_l and e_a must be finite")
    if e_l < 0.0:
        raise ValueError(f"e_l is a distance and must be >= 0 (got {e_l:g})")
    check_band_widths(table, distance_band_m, angle_band_rad)
    abs_e_a = abs(wrap_angle(float(e_a_rad)))
    gains_out = np.zeros(6)
    cubic_out = np.zeros(8)
    rule, share = blend_gains(
        float(e_l),
        abs_e_a,
        table.distance_thresholds_m,
        table.distance_above,
        len(table.distance_thresholds_m),
        table.angle_thresholds_rad,
        table.angle_above,
        len(table.angle_thresholds_rad),
        table.gains,
        distance_band_m / 2.0,
        angle_band_rad / 2.0,
        gains_out,
        cubic_out,
    )
    rule = int(rule)
    c = [float(v) for v in cubic_out]
    return Inference(
        rule=rule,
        row=rule // table.n_cols,
        col=rule % table.n_cols,
        rule_name=table.rule_names[rule],
        gains={name: float(v) for name, v in zip(GAIN_NAMES, gains_out, strict=True)},
        share=float(share),
        distance_cubic=(c[0], c[1], c[2], c[3]),
        angle_cubic=(c[4], c[5], c[6], c[7]),
    )
