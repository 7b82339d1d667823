"""The benchmark's numpy reference: the model of the bench's cases written as numpy array
operations over all robots, one Python iteration per control period (lock step).

It is what a careful numpy programmer would write instead of the compiled kernel, for the one
configuration the benchmark runs: the expert PID with error-domain smoothing on seeded random
flights (`sim.target.TGT_SINES`), one physics substep, no platform noise or latency, one rule
table shared by every robot. It keeps the online metrics the kernel keeps for the figures the
paper compares (cross-track deviation, distance, control jumps, rule switches). A test checks
that it follows the kernel's trajectories, so that the comparison is between two programs of
one model. Not used by the lab itself.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from sim.engine import Case
from sim.target import TGT_SINES


def _wrap(a: np.ndarray) -> np.ndarray:
    return np.pi - np.mod(np.pi - a, 2.0 * np.pi)


def _axis(x: np.ndarray, thr: np.ndarray, above: np.ndarray, half: float) -> tuple:
    hard = np.zeros(x.shape, dtype=np.int64)
    for t, up in zip(thr, above, strict=True):
        hard += (x > t) | ((x == t) & up)
    lo, hi, s = hard.copy(), hard.copy(), np.zeros_like(x)
    for m, t in enumerate(thr):
        band = np.abs(x - t) < half
        u = (x - (t - half)) / (2.0 * half)
        lo = np.where(band, m, lo)
        hi = np.where(band, m + 1, hi)
        s = np.where(band, u * u * (3.0 - 2.0 * u), s)
    return hard, lo, hi, s


def run(cases: Sequence[Case], n_steps: int) -> dict[str, np.ndarray]:
    """Step the cases n_steps periods; return the final pose and the metric accumulators."""
    c0 = cases[0]
    table, sm, v = c0.controller.table, c0.controller.smoothing, c0.vehicle
    for c in cases:
        if (c.target.kind != TGT_SINES or c.controller.table is not table or c.substeps != 1
                or c.controller.smoothing != sm or c.vehicle != v):  # fmt: skip
            raise ValueError("the numpy reference runs the bench's configuration only")
    n = len(cases)
    tp = np.array([c.target.params for c in cases]).T
    dt = c0.dt_s
    lim_l, lim_a = v.speed_max_m_s / v.command_scale, v.turn_rate_max_rad_s / v.command_scale
    alpha_d = dt / (c0.controller.derivative_tau_s + dt)
    lag = 1.0 - math.exp(-dt / v.wheel_tau_s)
    max_dw = v.wheel_accel_max_rad_s2 * dt
    half_l, half_a = sm.distance_band_m / 2.0, math.radians(sm.angle_band_deg) / 2.0
    gains = table.gains
    x, y, yaw = (np.zeros(n) for _ in range(3))
    wr, wl = np.zeros(n), np.zeros(n)
    integ_l, integ_a, df_l, df_a = (np.zeros(n) for _ in range(4))
    el_prev, ea_prev, ul_prev, ua_prev = (np.zeros(n) for _ in range(4))
    rule_prev = np.full(n, -1)
    hx, hy = np.ones(n), np.zeros(n)
    ptx, pty = np.zeros(n), np.zeros(n)
    sum_cross, max_cross, sum_dist, jump_l, jump_a, switches = (np.zeros(n) for _ in range(6))
    last_out = np.full(n, -1.0)
    head_step = c0.metrics.heading_speed_min_m_s * dt
    tol = c0.metrics.tolerance_m
    for k in range(n_steps):
        t = k * dt
        tx = tp[0] + tp[2] * np.sin(tp[3] * t + tp[4]) + tp[5] * np.sin(tp[6] * t + tp[7])
        ty = tp[1] + tp[8] * np.sin(tp[9] * t + tp[10]) + tp[11] * np.sin(tp[12] * t + tp[13])
        xe, ye = tx - x, ty - y
        e_l = np.sqrt(xe * xe + ye * ye)
        e_a = _wrap(np.arctan2(ye, xe) - yaw)
        row, r0, r1, sr = _axis(e_l, table.distance_thresholds_m, table.distance_above, half_l)
        col, c0_, c1, sc = _axis(np.abs(e_a), table.angle_thresholds_rad, table.angle_above,
                                 half_a)  # fmt: skip
        g = (
            ((1 - sr) * (1 - sc))[:, None] * gains[r0, c0_]
            + ((1 - sr) * sc)[:, None] * gains[r0, c1]
            + (sr * (1 - sc))[:, None] * gains[r1, c0_]
            + (sr * sc)[:, None] * gains[r1, c1]
        )
        rule = row * table.n_cols + col
        u = []
        for e, de, integ, df, kp, ki, kd, lim in (
            (e_l, e_l - el_prev, integ_l, df_l, g[:, 3], g[:, 4], g[:, 5], lim_l),
            (e_a, _wrap(e_a - ea_prev), integ_a, df_a, g[:, 0], g[:, 1], g[:, 2], lim_a),
        ):
            df[:] = df + alpha_d * (de / dt - df) if k > 0 else 0.0
            trial = integ + ki * e * dt
            unclamped = kp * e + trial + kd * df
            trial = np.where(((unclamped > lim) & (e > 0)) | ((unclamped < -lim) & (e < 0)),
                             integ, trial)  # fmt: skip
            integ[:] = np.clip(trial, -lim, lim)
            u.append(np.clip(kp * e + integ + kd * df, -lim, lim))
        u_l, u_a = u
        # metrics
        mdx, mdy = tx - ptx, ty - pty
        md = np.sqrt(mdx * mdx + mdy * mdy)
        moved = (md > head_step) & (k > 0)
        hx = np.where(moved, mdx / np.where(moved, md, 1.0), hx)
        hy = np.where(moved, mdy / np.where(moved, md, 1.0), hy)
        rx, ry = x - tx, y - ty
        cross = np.abs(rx * hy - ry * hx)
        dist = np.sqrt(rx * rx + ry * ry)
        sum_cross += cross
        max_cross = np.maximum(max_cross, cross)
        sum_dist += dist
        last_out = np.where(dist > tol, t, last_out)
        if k > 0:
            jump_l = np.maximum(jump_l, np.abs(u_l - ul_prev))
            jump_a = np.maximum(jump_a, np.abs(u_a - ua_prev))
            switches += rule != rule_prev
        ptx, pty, el_prev, ea_prev, ul_prev, ua_prev, rule_prev = tx, ty, e_l, e_a, u_l, u_a, rule
        # driver, wheels, pose
        vv = np.clip(v.command_scale * u_l, -v.speed_max_m_s, v.speed_max_m_s)
        ww = np.clip(v.command_scale * u_a, -v.turn_rate_max_rad_s, v.turn_rate_max_rad_s)
        wr_set = (vv + 0.5 * ww * v.track_m) / v.wheel_radius_m
        wl_set = (vv - 0.5 * ww * v.track_m) / v.wheel_radius_m
        top = np.maximum(np.abs(wr_set), np.abs(wl_set))
        f = np.where(top > v.wheel_speed_max_rad_s, v.wheel_speed_max_rad_s / top, 1.0)
        wr_new = wr + np.clip((wr_set * f - wr) * lag, -max_dw, max_dw)
        wl_new = wl + np.clip((wl_set * f - wl) * lag, -max_dw, max_dw)
        gr, gl = 0.5 * (wr + wr_new), 0.5 * (wl + wl_new)
        wr, wl = wr_new, wl_new
        speed = 0.5 * v.wheel_radius_m * (gr + gl)
        omega = v.wheel_radius_m / v.track_m * (gr - gl)
        half = 0.5 * omega * dt
        sinc = np.where(np.abs(half) < 1e-9, 1.0, np.sin(half) / np.where(half == 0, 1.0, half))
        step = speed * dt * sinc
        x = x + step * np.cos(yaw + half)
        y = y + step * np.sin(yaw + half)
        yaw = _wrap(yaw + omega * dt)
    return {"x": x, "y": y, "yaw": yaw, "average_deviation_m": sum_cross / n_steps,
            "peak_deviation_m": max_cross, "rule_switches": switches,
            "max_jump_linear": jump_l, "max_jump_angular": jump_a}  # fmt: skip
