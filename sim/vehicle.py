"""The UGV: a two-wheel differential drive (paper eq. 4 and 5) behind its underlying driver.

The expert PID's commands (u_linear, u_angular) are control amounts. The driver (the paper's
STM32) scales them into a body twist (`command_scale`), limits it, converts it to wheel-speed set
points with the wheel radius and track, and holds them with its own wheel-speed loop: a
first-order lag with a time constant and an acceleration limit, saturating at the wheel-speed
limit, solved exactly at the physics substeps. Over a substep the body moves by eq. (5) along
the exact arc of the twist of the wheels' mean speed over the substep (the mean of its start
and end speeds): the scheme is second order in the substep, and the arc adds no error of its
own (tests/test_sim_engine.py measures the order).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from numba import njit

from sim import fastmath as fm
from sim import params as P


@dataclass(frozen=True)
class VehicleParams:
    """A small indoor Raspberry-Pi class robot (SPEC §1). All values are model choices: the
    paper gives none of them. Defaults, units and bounds: sim.params."""

    wheel_radius_m: float = P.WHEEL_RADIUS.default
    track_m: float = P.TRACK.default  # distance between the drive wheels
    wheel_speed_max_rad_s: float = P.WHEEL_SPEED_MAX.default  # 1.0 m/s at the rim
    wheel_accel_max_rad_s2: float = P.WHEEL_ACCEL_MAX.default  # 2.0 m/s^2 at the rim
    wheel_tau_s: float = P.WHEEL_TAU.default  # inner wheel-speed loop time constant
    command_scale: float = P.COMMAND_SCALE.default  # m/s per unit of u_linear, rad/s per u_angular
    speed_max_m_s: float = P.SPEED_MAX.default  # driver's limit on the linear speed set point
    turn_rate_max_rad_s: float = P.TURN_RATE_MAX.default  # driver's limit on the turn rate

    def validate(self) -> None:
        """Raise ParameterError naming the first field outside its bounds."""
        for name, value in self.__dict__.items():
            P.PARAMS[name].check(value)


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
