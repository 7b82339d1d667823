"""Branch-free sine, cosine and atan2 that the compiler can vectorise (libm calls cannot be).

fdlibm's method: reduce x by k pi/2 in three exact parts (Cody-Waite, exact for |k| < 2^20,
i.e. |x| < 1.6e6 rad), then its minimax kernels on [-pi/4, pi/4]; atan2 by fdlibm's atan
reduction and kernel on [0, 1] and the octant's symmetries. Within two units in the last place
of libm's results (tests/test_sim_fastmath.py). Used where
the same sine is taken for many independent inputs in a row (a target's track over a block
of control periods), so that a loop of them runs several at once.
"""

from __future__ import annotations

import math

from numba import njit

_TWO_OVER_PI = 6.36619772367581382433e-01
_PIO2_1 = 1.57079632673412561417e00  # first 33 bits of pi/2
_PIO2_2 = 6.07710050630396597660e-11  # next 33 bits
_PIO2_3 = 2.02226624871116645580e-21  # the rest
_S1 = -1.66666666666666324348e-01
_S2 = 8.33333333332248946124e-03
_S3 = -1.98412698298579493134e-04
_S4 = 2.75573137070700676789e-06
_S5 = -2.50507602534068634195e-08
_S6 = 1.58969099521155010221e-10
_C1 = 4.16666666666666019037e-02
_C2 = -1.38888888888741095749e-03
_C3 = 2.48015872894767294178e-05
_C4 = -2.75573143513906633035e-07
_C5 = 2.08757232129817482790e-09
_C6 = -1.13596475577881948265e-11


@njit(cache=True, inline="always")
def _reduce(x: float) -> tuple[float, int]:
    k = round(x * _TWO_OVER_PI)
    r = ((x - k * _PIO2_1) - k * _PIO2_2) - k * _PIO2_3
    return r, int(k)


@njit(cache=True, inline="always")
def _kernels(r: float) -> tuple[float, float]:
    z = r * r
    s = r + r * z * (_S1 + z * (_S2 + z * (_S3 + z * (_S4 + z * (_S5 + z * _S6)))))
    c = 1.0 - (0.5 * z - z * z * (_C1 + z * (_C2 + z * (_C3 + z * (_C4 + z * (_C5 + z * _C6))))))
    return s, c


@njit(cache=True, inline="always")
def sin(x: float) -> float:
    r, k = _reduce(x)
    s, c = _kernels(r)
    q = k & 3
    v = c if q & 1 else s
    return -v if q & 2 else v


@njit(cache=True, inline="always")
def cos(x: float) -> float:
    r, k = _reduce(x)
    s, c = _kernels(r)
    q = k & 3
    v = s if q & 1 else c
    return -v if (q + 1) & 2 else v


# atan on [0, 1] (fdlibm's reduction: [0, 7/16), [7/16, 11/16), [11/16, 1]) and its kernel
_ATAN_HI_1 = 4.63647609000806093515e-01  # atan(0.5)
_ATAN_LO_1 = 2.26987774529616870924e-17
_ATAN_HI_2 = 7.85398163397448278999e-01  # atan(1)
_ATAN_LO_2 = 3.06161699786838301793e-17
_PIO2_HI = 1.57079632679489655800e00
_PIO2_LO = 6.12323399573676603587e-17
_PI_HI = 3.14159265358979311600e00
_PI_LO = 1.22464679914735317720e-16
_AT0 = 3.33333333333329318027e-01
_AT1 = -1.99999999998764832476e-01
_AT2 = 1.42857142725034663711e-01
_AT3 = -1.11111104054623557880e-01
_AT4 = 9.09088713343650656196e-02
_AT5 = -7.69187620504482999495e-02
_AT6 = 6.66107313738753120669e-02
_AT7 = -5.83357013379057348645e-02
_AT8 = 4.97687799461593236017e-02
_AT9 = -3.65315727442169155270e-02
_AT10 = 1.62858201153657823623e-02


@njit(cache=True, inline="always")
def atan2(y: float, x: float) -> float:
    """atan2 without branches that block vectorisation: the angle of (x, y) in [-pi, pi]."""
    ax = abs(x)
    ay = abs(y)
    big = max(ax, ay)
    small = min(ax, ay)
    t = small / (big if big > 0.0 else 1.0)  # in [0, 1]; 0 at the origin
    # fdlibm's reduction of atan(t) to |u| < 7/16: u = t, (2t - 1) / (2 + t) or (t - 1) / (t + 1)
    mid = t >= 0.4375
    high = t >= 0.6875
    num = (t - 1.0) if high else ((2.0 * t - 1.0) if mid else t)
    den = (t + 1.0) if high else ((2.0 + t) if mid else 1.0)
    u = num / den
    hi = _ATAN_HI_2 if high else (_ATAN_HI_1 if mid else 0.0)
    lo = _ATAN_LO_2 if high else (_ATAN_LO_1 if mid else 0.0)
    z = u * u
    w = z * z
    s1 = z * (_AT0 + w * (_AT2 + w * (_AT4 + w * (_AT6 + w * (_AT8 + w * _AT10)))))
    s2 = w * (_AT1 + w * (_AT3 + w * (_AT5 + w * (_AT7 + w * _AT9))))
    a = hi - ((u * (s1 + s2) - lo) - u)  # atan(t), in [0, pi/4]
    a = (_PIO2_HI - (a - _PIO2_LO)) if ay > ax else a  # atan(|y| / |x|), in [0, pi/2]
    a = (_PI_HI - (a - _PI_LO)) if math.copysign(1.0, x) < 0.0 else a  # left half-plane, -0
    return math.copysign(a, y)
