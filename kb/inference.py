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
    return math.pi - (math.pi - angle_rad) % TWO_PI


@njit(cache=True, inline="always")
def interval_index(x: float, thresholds: np.ndarray, above: np.ndarray, n: int) -> int:
    """Index of the interval of x among n ascending thresholds, honouring boundary sides."""
    k = 0
    for m in range(n):
        t = thresholds[m]
        if x > t or (x == t and above[m]):
            k += 1
        else:
            break
    return k


@njit(cache=True, inline="always")
def step_weight(x: float, threshold: float, above: bool, half_width: float) -> float:
    """Weight of the side above a threshold: 0 below the band, 1 above it, a cubic between.

    The cubic 3u^2 - 2u^3 (u from 0 to 1 across the band) has zero slope at both band edges,
    so the gains are continuous in the errors with a continuous first derivative.
    """
    if half_width <= 0.0:
        return 1.0 if (x > threshold or (x == threshold and above)) else 0.0
    lo = threshold - half_width
    if x <= lo:
        return 0.0
    if x >= threshold + half_width:
        return 1.0
    u = (x - lo) / (2.0 * half_width)
    return u * u * (3.0 - 2.0 * u)


@njit(cache=True, inline="always")
def _band_cubic(
    x: float, thresholds: np.ndarray, n: int, half_width: float, out: np.ndarray, o: int
) -> None:
    """Coefficients (a, b, c, d) of the weight cubic of the band that contains x, else zeros.

    With x0 the band's lower edge and w its width: w(x) = 3((x-x0)/w)^2 - 2((x-x0)/w)^3.
    """
    out[o] = 0.0
    out[o + 1] = 0.0
    out[o + 2] = 0.0
    out[o + 3] = 0.0
    if half_width <= 0.0:
        return
    for m in range(n):
        if abs(x - thresholds[m]) < half_width:
            x0 = thresholds[m] - half_width
            w = 2.0 * half_width
            w2 = w * w
            w3 = w2 * w
            out[o] = -2.0 / w3
            out[o + 1] = 6.0 * x0 / w3 + 3.0 / w2
            out[o + 2] = -6.0 * x0 * x0 / w3 - 6.0 * x0 / w2
            out[o + 3] = 2.0 * x0 * x0 * x0 / w3 + 3.0 * x0 * x0 / w2
            return


@njit(cache=True, inline="always")
def _interval_weight(
    x: float, i: int, thresholds: np.ndarray, above: np.ndarray, n: int, half_width: float
) -> float:
    """Weight of interval i: S_i(x) - S_{i+1}(x) with S_0 = 1 and S_{n+1} = 0."""
    lower = 1.0 if i == 0 else step_weight(x, thresholds[i - 1], above[i - 1], half_width)
    upper = 0.0 if i == n else step_weight(x, thresholds[i], above[i], half_width)
    return lower - upper


@njit(cache=True)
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
    """
    row = interval_index(e_l, d_thr, d_above, n_d)
    col = interval_index(abs_e_a, a_thr, a_above, n_a)
    n_cols = n_a + 1
    for g in range(6):
        gains_out[g] = 0.0
    share = 1.0
    if half_l <= 0.0 and half_a <= 0.0:
        for g in range(6):
            gains_out[g] = gains[row, col, g]
    else:
        # Bands do not overlap (validated), so only the neighbours of the hard match can weigh.
        for i in range(max(row - 1, 0), min(row + 2, n_d + 1)):
            wr = _interval_weight(e_l, i, d_thr, d_above, n_d, half_l)
            if wr == 0.0:
                continue
            for j in range(max(col - 1, 0), min(col + 2, n_a + 1)):
                wc = _interval_weight(abs_e_a, j, a_thr, a_above, n_a, half_a)
                if wc == 0.0:
                    continue
                w = wr * wc
                if i == row and j == col:
                    share = w
                for g in range(6):
                    gains_out[g] += w * gains[i, j, g]
    _band_cubic(e_l, d_thr, n_d, half_l, cubic_out, 0)
    _band_cubic(abs_e_a, a_thr, n_a, half_a, cubic_out, 4)
    return row * n_cols + col, share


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
