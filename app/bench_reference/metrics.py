"""sim/metrics.py's compiled functions at commit 8197ca7, verbatim."""

from __future__ import annotations

import math

from numba import njit

from app.bench_reference import layout as L


@njit(cache=True, inline="always")
def update(m, t, x, y, tx, ty, u_l, u_a, ul_prev, ua_prev, switched, has_prev, tol, ss_from,
           head_step):  # fmt: skip
    """One control period of the online metrics.

    m: the M_COUNT accumulators in the order of the state columns from S_HX; (x, y) the UGV's
    true position and (tx, ty) the reference point at time t; u_* the commands of this and the
    previous period; switched: the rule in force changed at this period. Returns (m',
    cross-track deviation, along-track lead)."""
    (hx, hy, ptx, pty, sum_cross, n, max_along, max_cross, sum_ss_cross, n_ss, sum_ss_dist,
     last_out, jump_l, jump_a, switches, sum_dist, side0, max_over, sw_jump_l,
     sw_jump_a) = m  # fmt: skip
    moved = False
    if n > 0.0:
        mdx = tx - ptx
        mdy = ty - pty
        md = math.sqrt(mdx * mdx + mdy * mdy)
        if md > head_step:
            inv = 1.0 / md
            hx = mdx * inv
            hy = mdy * inv
            moved = True
    rx = x - tx
    ry = y - ty
    along = rx * hx + ry * hy
    side = rx * hy - ry * hx  # signed cross-track deviation
    cross = abs(side)
    if moved & (side0 == 2.0):  # the side is taken once the UAV's track is known
        side0 = 0.0
        if cross > tol:
            side0 = 1.0 if side > 0.0 else -1.0
    over = 0.0  # until the UAV moves; finalize() falls back on the peak if it never does
    if side0 != 2.0:
        over = cross if side0 == 0.0 else -side0 * side
    dist = math.sqrt(rx * rx + ry * ry)
    if t >= ss_from:
        n_ss += 1.0
        sum_ss_cross += cross
        sum_ss_dist += dist
    if dist > tol:
        last_out = t
    if has_prev:
        dl = abs(u_l - ul_prev)
        da = abs(u_a - ua_prev)
        jump_l = max(jump_l, dl)
        jump_a = max(jump_a, da)
        if switched:
            switches += 1.0
            sw_jump_l = max(sw_jump_l, dl)
            sw_jump_a = max(sw_jump_a, da)
    m = (hx, hy, tx, ty, sum_cross + cross, n + 1.0, max(max_along, along),
         max(max_cross, cross), sum_ss_cross, n_ss, sum_ss_dist, last_out, jump_l, jump_a,
         switches, sum_dist + dist, side0, max(max_over, over), sw_jump_l,
         sw_jump_a)  # fmt: skip
    return m, cross, along


@njit(cache=True, inline="always")
def load(st):
    """The accumulators of one state row, as update() takes them."""
    o = L.M_FIRST
    return (st[o], st[o + 1], st[o + 2], st[o + 3], st[o + 4], st[o + 5], st[o + 6],
            st[o + 7], st[o + 8], st[o + 9], st[o + 10], st[o + 11], st[o + 12], st[o + 13],
            st[o + 14], st[o + 15], st[o + 16], st[o + 17], st[o + 18],
            st[o + 19])  # fmt: skip


@njit(cache=True, inline="always")
def store(st, m) -> None:
    o = L.M_FIRST
    for i in range(L.M_COUNT):
        st[o + i] = m[i]
