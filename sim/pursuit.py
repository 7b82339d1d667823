"""Pure pursuit, the geometric tracker of the paper's related work: the arc to a lookahead
point on the UAV's recent track (or to the UAV itself when it is nearer than the lookahead).

Each period (docs/model.md, "Pure pursuit"):
- the measured reference point joins the track (a ring buffer of TRACK_POINTS points in the
  robot's state block S_PP*, a point kept once it is track_spacing_m from the last one);
- the goal: the reference itself when e_l <= lookahead; else, walking the track from its newest
  point back, the point at the lookahead on the first segment that comes within it, as long as
  the track is ahead of the robot (a point behind it ends the walk at the last point ahead);
- the goal in the robot frame (x_r forward, y_r left), d^2 = x_r^2 + y_r^2: the arc tangent to
  the heading through the goal has curvature kappa = 2 y_r / d^2; a goal behind the robot
  (x_r < 0) turns it on kappa = +-2 / d (the arc of a goal abeam at that distance);
- speed v = k_v (e_l - standoff), within [0, v_max]; omega = kappa v, and where |omega| would
  pass the turn-rate limit, v is lowered so that omega is at it (the arc is kept);
- commands in command units: u_linear = v / scale, u_angular = omega / scale.

Compiled, inlined into the kernel (`sim.kernel._channels`).
"""

from __future__ import annotations

import math

from numba import njit

from sim import layout as L
from sim.pid import Channel

# State columns, in pure pursuit's block (sim.layout.S_PP0, N_PP_STATE columns).
S_PP_HEAD = L.S_PP0 + 0  # ring buffer of the track: write index
S_PP_COUNT = L.S_PP0 + 1  # points kept (at most TRACK_POINTS)
S_PP_BUF = L.S_PP0 + 2  # then TRACK_POINTS pairs (x, y) [m]
TRACK_POINTS = (L.N_PP_STATE - 2) // 2
# Parameter columns, in its block (sim.layout.P_PP0).
P_PP_LOOKAHEAD = L.P_PP0 + 0  # lookahead distance [m]
P_PP_GAIN = L.P_PP0 + 1  # speed gain k_v [1/s]
P_PP_STANDOFF = L.P_PP0 + 2  # stand-off distance [m]
P_PP_SPACING = L.P_PP0 + 3  # spacing of the track's points [m]


@njit(cache=True, inline="always")
def remember_track(st, spacing, tx, ty):  # fmt: skip
    """Keep the reference point (tx, ty) [m] in the track once it is `spacing` from the
    newest point kept (the first always)."""
    count = int(st[S_PP_COUNT])
    head = int(st[S_PP_HEAD])
    if count > 0:
        last = S_PP_BUF + 2 * ((head + TRACK_POINTS - 1) % TRACK_POINTS)
        dx = tx - st[last]
        dy = ty - st[last + 1]
        if dx * dx + dy * dy < spacing * spacing:
            return
    slot = S_PP_BUF + 2 * head
    st[slot] = tx
    st[slot + 1] = ty
    st[S_PP_HEAD] = (head + 1) % TRACK_POINTS
    st[S_PP_COUNT] = min(count + 1, TRACK_POINTS)


@njit(cache=True, inline="always")
def goal_point(st, lookahead, robot, ref):  # fmt: skip
    """The goal [m]: robot (x, y, yaw), ref (x, y) the reference point (the track's newest
    end). See the module's docstring."""
    rx, ry, yaw = robot
    gx, gy = ref
    la2 = lookahead * lookahead
    if (gx - rx) * (gx - rx) + (gy - ry) * (gy - ry) <= la2:
        return gx, gy
    c = math.cos(yaw)
    s = math.sin(yaw)
    head = int(st[S_PP_HEAD])
    for k in range(int(st[S_PP_COUNT])):  # newest to oldest
        slot = S_PP_BUF + 2 * ((head + TRACK_POINTS - 1 - k) % TRACK_POINTS)
        px = st[slot]
        py = st[slot + 1]
        fx = px - rx
        fy = py - ry
        if fx * c + fy * s <= 0.0:
            break  # the track from here back is behind the robot
        cc = fx * fx + fy * fy - la2
        if cc < 0.0:
            # |f + t (g - p)| = lookahead on the segment p -> g (p inside, g outside)
            dx = gx - px
            dy = gy - py
            a = dx * dx + dy * dy
            if a <= 0.0:
                return gx, gy
            b = fx * dx + fy * dy
            t = (-b + math.sqrt(b * b - a * cc)) / a
            return px + t * dx, py + t * dy
        gx = px
        gy = py
    return gx, gy


@njit(cache=True, inline="always")
def arc_curvature(x_r, y_r):  # fmt: skip
    """The curvature [1/m] of the arc tangent to the heading through the point (x_r, y_r)
    [m] of the robot frame: 2 y_r / d^2; a point behind (x_r < 0): +-2 / d; 0 at the robot."""
    d2 = x_r * x_r + y_r * y_r
    if d2 <= 0.0:
        return 0.0
    if x_r < 0.0:
        return math.copysign(2.0 / math.sqrt(d2), y_r)
    return 2.0 * y_r / d2


@njit(cache=True, inline="always")
def pursuit_channels(st, p, errors, pose, limits):  # fmt: skip
    """Pure pursuit's period: (lin, ang) as `Channel`s whose u and p are its commands (no
    integral, no derivative). errors: (e_l, e_a) measured; pose: the measured robot (x, y,
    yaw) and reference (x, y); limits: the commands' limits (linear, angular) [command
    units]. Writes the track into the state row st."""
    rx, ry, yaw, tx, ty = pose
    e_l, e_a = errors
    remember_track(st, p[P_PP_SPACING], tx, ty)
    gx, gy = goal_point(st, p[P_PP_LOOKAHEAD], (rx, ry, yaw), (tx, ty))
    c = math.cos(yaw)
    s = math.sin(yaw)
    dx = gx - rx
    dy = gy - ry
    kappa = arc_curvature(c * dx + s * dy, -s * dx + c * dy)
    scale = p[L.P_SCALE]
    v_max = p[L.P_V_MAX]
    w_max = p[L.P_W_MAX]
    v = min(max(p[P_PP_GAIN] * (e_l - p[P_PP_STANDOFF]), 0.0), v_max)
    if abs(kappa) * v > w_max:
        v = w_max / abs(kappa)
    omega = kappa * v
    u_l = min(v / scale, limits[0])
    u_a = min(max(omega / scale, -limits[1]), limits[1])
    lin = Channel(e_l, u_l, u_l, 0.0, 0.0, 0.0, limits[0])
    ang = Channel(e_a, u_a, u_a, 0.0, 0.0, 0.0, limits[1])
    return lin, ang
