"""A discrete PID channel as a real controller needs it (paper eq. 13 and 14 leave this out).

- The integral state accumulates ki*e*dt, so a change of ki alone never jumps the output
  (changes of kp and kd do: that is what the smoothing at rule switches is for).
- Anti-windup by conditional integration: no integration that pushes a saturated output further.
- The derivative acts on the error, low-pass filtered (time constant tau), zero on the first
  period; for the angular channel the error difference is wrapped across +-pi first.
- The output is clamped to +-limit (the driver's limit in command units).
- `velocity_step` is the same channel in velocity (incremental) form: the output moves by
  the increments of the three terms at the gains in force, so a change of any gain never
  jumps it, and with no integral state there is nothing to wind up.

The small tuples below are what the compiled kernel passes between its parts; numba keeps
them in registers, so naming the values costs nothing.
"""

from __future__ import annotations

from typing import NamedTuple

from numba import njit


class Period(NamedTuple):
    """The constants of one control period: dt [s], 1 / dt, and the derivative filter's
    alpha_d = dt / (tau + dt)."""

    dt: float
    inv_dt: float
    alpha_d: float


class PidGains(NamedTuple):
    kp: float
    ki: float
    kd: float


class Channel(NamedTuple):
    """One channel's period: the error it acted on, its clamped output u, the three terms
    (i is also the next integral state), the next filtered derivative and the output limit."""

    e: float
    u: float
    p: float
    i: float
    d: float
    dfilt: float
    limit: float


@njit(cache=True, inline="always")
def pid_step(
    e: float,
    de: float,
    has_prev: bool,
    integ: float,
    dfilt: float,
    gains: PidGains,
    period: Period,
    limit: float,
) -> Channel:
    """One period. e: error; de: e - e_prev (wrapped for angles); has_prev: a period ran before
    (else the derivative starts at zero); integ, dfilt: the channel's integral and filtered
    derivative from the previous period."""
    p = gains.kp * e
    if has_prev:
        dfilt += period.alpha_d * (de * period.inv_dt - dfilt)
    else:
        dfilt = 0.0
    d = gains.kd * dfilt
    trial = integ + gains.ki * e * period.dt
    unclamped = p + trial + d
    if ((unclamped > limit) & (e > 0.0)) | ((unclamped < -limit) & (e < 0.0)):
        trial = integ  # anti-windup: this period's increment would push the output further out
    trial = min(max(trial, -limit), limit)
    u = min(max(p + trial + d, -limit), limit)
    return Channel(e, u, p, trial, d, dfilt, limit)


@njit(cache=True, inline="always")
def velocity_step(
    e: float,
    de: float,
    has_prev: bool,
    u_prev: float,
    dfilt: float,
    gains: PidGains,
    period: Period,
    limit: float,
) -> Channel:
    """One period in velocity form: u_k = u_{k-1} + kp (e_k - e_{k-1}) + ki e_k dt
    + kd (d_k - d_{k-1}), d the filtered derivative of `pid_step`, clamped to +-limit.
    de: e_k - e_{k-1} (wrapped for angles; e_{-1} = 0); u_prev: the previous output (0
    before the first period); dfilt: the previous filtered derivative. The terms returned
    are the position form's p = kp e and d = kd d_k, and i = u - p - d (what the integral
    would hold)."""
    if has_prev:
        df = dfilt + period.alpha_d * (de * period.inv_dt - dfilt)
    else:
        dfilt = 0.0
        df = 0.0
    du = gains.kp * de + gains.ki * e * period.dt + gains.kd * (df - dfilt)
    u = min(max(u_prev + du, -limit), limit)
    p = gains.kp * e
    d = gains.kd * df
    return Channel(e, u, p, u - p - d, d, df, limit)
