"""A discrete PID channel as a real controller needs it (paper eq. 13 and 14 leave this out).

- The integral state accumulates ki*e*dt, so a change of ki alone never jumps the output
  (changes of kp and kd do: that is what the smoothing at rule switches is for).
- Anti-windup by conditional integration: no integration that pushes a saturated output further.
- The derivative acts on the error, low-pass filtered (time constant tau), zero on the first
  period; for the angular channel the error difference is wrapped across +-pi first.
- The output is clamped to +-limit (the driver's limit in command units).
"""

from __future__ import annotations

from numba import njit


@njit(cache=True, inline="always")
def pid_step(
    e: float,
    de: float,
    has_prev: bool,
    integ: float,
    dfilt: float,
    kp: float,
    ki: float,
    kd: float,
    dt: float,
    inv_dt: float,
    alpha_d: float,
    limit: float,
) -> tuple[float, float, float, float, float]:
    """One period. e: error; de: e - e_prev (wrapped for angles); inv_dt = 1 / dt;
    alpha_d = dt / (tau + dt).

    Returns (u, p, i, d, dfilt'): the clamped output, its three terms (i is also the next
    integral state) and the next filtered derivative."""
    p = kp * e
    if has_prev:
        dfilt += alpha_d * (de * inv_dt - dfilt)
    else:
        dfilt = 0.0
    d = kd * dfilt
    trial = integ + ki * e * dt
    unclamped = p + trial + d
    if ((unclamped > limit) & (e > 0.0)) | ((unclamped < -limit) & (e < 0.0)):
        trial = integ
    trial = min(max(trial, -limit), limit)
    u = min(max(p + trial + d, -limit), limit)
    return u, p, trial, d, dfilt
