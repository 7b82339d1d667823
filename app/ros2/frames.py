"""Frames and units between ROS 2, MAVLink and the lab (pure: no ROS import).

The lab's world frame is the ROS world frame of the poses (REP 103: x, y on the floor, z up,
angles counter-clockwise, yaw 0 along +x). A pose's yaw is read from its quaternion; the UAV's
ground projection is its (x, y). MAVLink's local frame is NED (x north, y east, z down): its
positions are turned into the lab's frame the way MAVROS turns NED into ENU, x = east (y_ned),
y = north (x_ned), z = -z_ned. The controller's commands (u_linear, u_angular, in command
units) become a Twist through the vehicle model's driver (`sim.vehicle.wheel_setpoints`):
times the command scale, clamped to the speed and turn-rate limits, and both wheels scaled
together where one would exceed the wheel-speed limit.
"""

from __future__ import annotations

import math

from sim.vehicle import VehicleParams, wheel_setpoints


def yaw_of_quaternion(x: float, y: float, z: float, w: float) -> float:
    """The heading [rad] (rotation about z) of a unit quaternion, in (-pi, pi]."""
    return math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


def quaternion_of_yaw(yaw_rad: float) -> tuple[float, float, float, float]:
    """(x, y, z, w) of a rotation by yaw about z."""
    return 0.0, 0.0, math.sin(yaw_rad / 2.0), math.cos(yaw_rad / 2.0)


def lab_of_ned(north_m: float, east_m: float, down_m: float) -> tuple[float, float, float]:
    """A MAVLink local NED position in the lab's frame (x east, y north, z up)."""
    return east_m, north_m, -down_m


def twist_of_command(u_linear: float, u_angular: float, v: VehicleParams) -> tuple[float, float]:
    """The body twist (linear.x [m/s], angular.z [rad/s]) the vehicle model's driver makes of
    a command: scaled, clamped to the speed and turn-rate limits, and cut to the wheel-speed
    limit keeping the curvature (the same function as the simulation's driver)."""
    if not (math.isfinite(u_linear) and math.isfinite(u_angular)):
        return 0.0, 0.0
    wr, wl = wheel_setpoints(
        u_linear, u_angular, v.command_scale, v.speed_max_m_s, v.turn_rate_max_rad_s,
        v.wheel_radius_m, v.track_m, v.wheel_speed_max_rad_s,
    )  # fmt: skip
    r = v.wheel_radius_m
    return 0.5 * r * (wr + wl), r * (wr - wl) / v.track_m
