"""The node's units and frames against hand computations: a command becomes a Twist scaled and
clamped by the vehicle model's driver; MAVLink's NED becomes the lab's ENU; a pose's yaw."""

from __future__ import annotations

import math

import pytest

from app.ros2.frames import lab_of_ned, quaternion_of_yaw, twist_of_command, yaw_of_quaternion
from sim.vehicle import VehicleParams


def test_a_command_is_scaled_into_a_twist_within_the_limits():
    v = VehicleParams()  # scale 4, 0.8 m/s, 3 rad/s, wheels 0.04 m on a 0.2 m track, 25 rad/s
    assert twist_of_command(0.1, -0.05, v) == pytest.approx((0.4, -0.2), abs=1e-15)
    assert twist_of_command(0.5, 0.0, v) == pytest.approx((0.8, 0.0))  # 2 m/s asked
    assert twist_of_command(0.0, -2.0, v) == pytest.approx((0.0, -3.0))  # -8 rad/s asked
    # 0.8 m/s and 3 rad/s: the outer wheel would turn (0.8 + 0.3) / 0.04 = 27.5 rad/s > 25, so
    # both wheels are scaled by 25 / 27.5, keeping the curvature
    f = 25.0 / 27.5
    assert twist_of_command(1.0, 1.0, v) == pytest.approx((0.8 * f, 3.0 * f), abs=1e-12)
    assert twist_of_command(math.nan, 0.1, v) == (0.0, 0.0)


def test_mavlink_ned_becomes_the_labs_east_north_up():
    assert lab_of_ned(1.0, 3.0, -1.5) == (3.0, 1.0, 1.5)  # north 1, east 3, 1.5 m up


@pytest.mark.parametrize("yaw", [0.0, 0.3, -2.0, math.pi / 2, 3.1])
def test_a_poses_yaw_reads_back_from_its_quaternion(yaw):
    x, y, z, w = quaternion_of_yaw(yaw)
    assert (x, y, z, w) == pytest.approx((0.0, 0.0, math.sin(yaw / 2), math.cos(yaw / 2)))
    assert yaw_of_quaternion(x, y, z, w) == pytest.approx(yaw, abs=1e-12)
