"""The vehicle behind its driver: eq. (4)-(5), the wheel-speed loop, the limits."""

import math

import numpy as np
import pytest

from sim.vehicle import VehicleParams, move, wheel_loop, wheel_setpoints

V = VehicleParams()


def setpoints(u_l, u_a, v=V):
    return wheel_setpoints(u_l, u_a, v.command_scale, v.speed_max_m_s, v.turn_rate_max_rad_s,
                           v.wheel_radius_m, v.track_m, v.wheel_speed_max_rad_s)  # fmt: skip


def twist(wr, wl, v=V):
    """Eq. (5): body speed and turn rate of the wheel speeds."""
    return v.wheel_radius_m * (wr + wl) / 2.0, v.wheel_radius_m * (wr - wl) / v.track_m


def test_wheel_setpoints_invert_eq5_below_the_limits():
    wr, wl = setpoints(0.1, 0.2)  # 0.4 m/s, 0.8 rad/s at scale 4
    speed, turn = twist(wr, wl)
    assert speed == pytest.approx(0.4) and turn == pytest.approx(0.8)


def test_driver_limits_speed_and_turn_rate():
    speed, turn = twist(*setpoints(10.0, 0.0))
    assert speed == pytest.approx(V.speed_max_m_s) and turn == 0.0
    speed, turn = twist(*setpoints(0.0, -10.0))
    assert speed == pytest.approx(0.0, abs=1e-12) and turn == pytest.approx(-V.turn_rate_max_rad_s)


def test_wheel_saturation_keeps_the_commanded_curvature():
    v = VehicleParams(wheel_speed_max_rad_s=15.0)
    wr, wl = setpoints(0.2, 0.5, v)  # asks 0.8 m/s and 2 rad/s
    assert max(abs(wr), abs(wl)) == pytest.approx(15.0)
    speed, turn = twist(wr, wl, v)
    assert turn / speed == pytest.approx(2.0 / 0.8)


def test_wheel_loop_is_a_first_order_lag_with_acceleration_limit():
    h, tau = 0.001, 0.08
    lag = 1.0 - math.exp(-h / tau)
    w = 0.0
    for _ in range(80):  # one time constant, far from the acceleration limit
        w = wheel_loop(w, 1.0, lag, 1e9)
    assert w == pytest.approx(1.0 - math.exp(-1.0), rel=1e-9)
    w = 0.0
    for _ in range(10):
        w = wheel_loop(w, 20.0, lag, 50.0 * h)  # 50 rad/s^2 limits the start of a big step
    assert w == pytest.approx(10 * 50.0 * h)


def test_move_straight_and_in_a_circle():
    x, y, yaw = move(0.0, 0.0, 0.0, 0.5, 0.0, 2.0)
    assert (x, y, yaw) == (1.0, 0.0, 0.0)
    # a full circle of radius 1 at 1 m/s, 1 rad/s, in small steps, returns to the start
    x = y = yaw = 0.0
    n = 10_000
    for _ in range(n):
        x, y, yaw = move(x, y, yaw, 1.0, 1.0, 2 * math.pi / n)
    assert np.hypot(x, y) < 1e-6 and abs(yaw) < 1e-9


def test_yaw_stays_wrapped():
    yaw = 3.1
    for _ in range(100):
        _x, _y, yaw = move(0.0, 0.0, yaw, 0.0, 3.0, 0.05)
        assert -math.pi < yaw <= math.pi


@pytest.mark.parametrize("field", ["wheel_radius_m", "track_m", "command_scale"])
@pytest.mark.parametrize("value", [0.0, -1.0, math.nan, math.inf])
def test_vehicle_params_are_validated(field, value):
    from dataclasses import replace

    with pytest.raises(ValueError, match=field):
        replace(V, **{field: value}).validate()


@pytest.mark.parametrize("turns", [0.25, 0.5, 1.0, 1.7])
@pytest.mark.parametrize("omega", [1.0, -2.5])
def test_move_follows_the_exact_arc_in_one_step(turns, omega):
    """Constant v and omega: the pose after one step of any length is on the circle of
    radius v / omega (closed form), not only in the limit of small steps."""
    v, yaw0 = 0.7, 0.4
    h = turns * 2 * math.pi / abs(omega)
    x, y, yaw = move(1.0, -2.0, yaw0, v, omega, h)
    r = v / omega
    ex = 1.0 + r * (math.sin(yaw0 + omega * h) - math.sin(yaw0))
    ey = -2.0 - r * (math.cos(yaw0 + omega * h) - math.cos(yaw0))
    assert x == pytest.approx(ex, abs=1e-14) and y == pytest.approx(ey, abs=1e-14)
    assert math.cos(yaw) == pytest.approx(math.cos(yaw0 + omega * h), abs=1e-14)


def test_move_is_continuous_where_its_small_angle_series_takes_over():
    # |omega h / 2| = 0.1 is where sin(z)/z switches from its series to the quotient
    below = move(0.0, 0.0, 0.0, 1.0, 0.2 * (1 - 1e-12), 1.0)
    above = move(0.0, 0.0, 0.0, 1.0, 0.2 * (1 + 1e-12), 1.0)
    assert below[0] == pytest.approx(above[0], abs=1e-12)
    assert below[1] == pytest.approx(above[1], abs=1e-12)
