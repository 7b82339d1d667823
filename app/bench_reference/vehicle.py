"""sim/vehicle.py's compiled functions at commit 8197ca7, verbatim."""

from __future__ import annotations

import math

from numba import njit

from app.bench_reference import fastmath as fm


@njit(cache=True, inline="always")
def wheel_setpoints(
    u_linear: float,
    u_angular: float,
    scale: float,
    v_max: float,
    w_max: float,
    radius: float,
    track: float,
    wheel_max: float,
) -> tuple[float, float]:
    """Driver: control amounts -> limited twist -> wheel-speed set points (right, left) [rad/s].

    Wheel saturation scales both wheels together, keeping the commanded curvature."""
    v = min(max(scale * u_linear, -v_max), v_max)
    w = min(max(scale * u_angular, -w_max), w_max)
    inv_r = 1.0 / radius  # (the kernel's callers are inlined: this folds into a constant)
    wr = (v + 0.5 * w * track) * inv_r
    wl = (v - 0.5 * w * track) * inv_r
    m = max(abs(wr), abs(wl))
    if m > wheel_max:
        f = wheel_max / m
        wr *= f
        wl *= f
    return wr, wl


@njit(cache=True, inline="always")
def wheel_loop(w: float, w_set: float, lag: float, max_dw: float) -> float:
    """One substep of the inner wheel-speed loop: exact first-order lag (lag = 1 - exp(-h/tau)),
    its change limited by the acceleration limit (max_dw = accel * h)."""
    dw = (w_set - w) * lag
    return w + min(max(dw, -max_dw), max_dw)


@njit(cache=True, inline="always")
def move(
    x: float, y: float, yaw: float, v: float, omega: float, h: float
) -> tuple[float, float, float]:
    """Eq. (4), exact for v [m/s] and omega [rad/s] constant over h [s]: the arc, i.e. the
    chord of length v h sinc(omega h / 2) along the heading at the substep's midpoint (a
    straight line of length v h when omega is 0)."""
    half = 0.5 * omega * h
    mid = yaw + half
    # sin(z)/z: by its series for |z| < 0.1 (exact to machine precision there), else the
    # quotient; both are computed and one is taken, so that a loop of moves has no branch.
    z2 = half * half
    series = 1.0 - z2 / 6.0 * (1.0 - z2 / 20.0 * (1.0 - z2 / 42.0 * (1.0 - z2 / 72.0)))
    small = abs(half) < 0.1
    safe = 1.0 if small else half
    f = series if small else fm.sin(safe) / safe
    step = v * h * f
    x += step * fm.cos(mid)
    y += step * fm.sin(mid)
    yaw += omega * h
    yaw = yaw - 2.0 * math.pi if yaw > math.pi else yaw
    yaw = yaw + 2.0 * math.pi if yaw <= -math.pi else yaw
    return x, y, yaw
