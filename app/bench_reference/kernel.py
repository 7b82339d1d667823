"""The step function: every mode of the lab (a browser's live run, a batch experiment, a sweep,
a tuning run) advances the world through it, over arrays of N robots (N = 1 for one simulation).

One control period of one robot: the UAV's reference point -> measured poses -> tracking errors
(eq. 6-11) -> rule match and gains, smoothed (`sim.expert`) -> two PID channels (eq. 13, 14;
`sim.pid`) -> delayed commands -> the driver -> wheel loop -> eq. (5) (`sim.vehicle`) -> the
next pose; beside it the online metrics (`sim.metrics`) and, when asked, one record row.
Columns are named in `sim.layout`.

Every robot has its own clock (`World.clock`, control periods done) and is advanced by its own
number of periods (`todo`; 0 for a paused or finished robot), so robots start, pause and end
at their own times in one call. Compiled with numba: `advance_serial` steps all robots on one
core, `advance_parallel` spreads chunks of robots over the cores; both run this one compiled
function, a robot's arithmetic never depends on the others, so they agree bit for bit. Both
release the GIL.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
from numba import njit, prange

from app.bench_reference import fastmath as fm
from app.bench_reference import layout as L
from app.bench_reference import metrics
from app.bench_reference.expert import TWO_PI, blend_gains, time_smooth, wrap_angle
from app.bench_reference.noise import (
    STREAM_FLOOR,
    STREAM_POSE,
    STREAM_TARGET,
    STREAM_YAW,
    normal_pair,
)
from app.bench_reference.pid import pid_step
from app.bench_reference.target import target_track
from app.bench_reference.vehicle import move, wheel_loop, wheel_setpoints


class World(NamedTuple):
    """Everything the kernel reads and writes, for N robots (one row each) and the pools they
    share. state/clock are updated in place; the rest is read only.

    state [N, N_STATE] f8, fp [N, N_PARAM] f8, ip [N, N_IPARAM] i8, clock [N] i8;
    kb_*: the rule-table pool, K tables padded to one shape: thresholds [K, T] with their sides
    (bool) and counts [K], gains [K, rows, cols, 6]; tbl_*: the packed recorded trajectories."""

    state: np.ndarray
    fp: np.ndarray
    ip: np.ndarray
    clock: np.ndarray
    kb_dthr: np.ndarray
    kb_dabove: np.ndarray
    kb_nd: np.ndarray
    kb_athr: np.ndarray
    kb_aabove: np.ndarray
    kb_na: np.ndarray
    kb_gains: np.ndarray
    tbl_t: np.ndarray
    tbl_x: np.ndarray
    tbl_y: np.ndarray


CHUNK_ROBOTS = 64  # robots stepped together, phase by phase (and per task of the parallel build)
TRACK_BLOCK = 64  # periods of the UAV's track evaluated together (vectorised: sim.fastmath)
SCRATCH = 14  # gains and cubics in force

# Rows of the per-chunk work arrays [N_WORK, CHUNK_ROBOTS]: one value per robot of the chunk,
# contiguous over robots so that the phases without branches run several robots at once.
W_X, W_Y, W_YAW, W_WR, W_WL, W_PATH = 0, 1, 2, 3, 4, 5
W_MX, W_MY, W_MYAW, W_MTX, W_MTY = 6, 7, 8, 9, 10
W_TX, W_TY, W_EL, W_EA, W_WRSET, W_WLSET = 11, 12, 13, 14, 15, 16
W_FR, W_FL, W_LAG, W_MAXDW, W_HALFR, W_ROT, W_H, W_SUB, W_TODO = 17, 18, 19, 20, 21, 22, 23, 24, 25
W_LIM_L, W_LIM_A, W_ALPHA_D, W_HALF_L, W_HALF_A, W_HEAD = 26, 27, 28, 29, 30, 31
N_WORK = 32


def _advance_range(
    lo: int, hi: int, world: tuple, dt: float, todo: np.ndarray, rec: np.ndarray,
    scratch: np.ndarray, work: np.ndarray, track: np.ndarray,
) -> None:  # fmt: skip
    """Advance robots lo..hi-1 (at most CHUNK_ROBOTS), robot n by todo[n] control periods of
    dt [s] from its clock.

    Periods run in lock step over the chunk, each in phases over its robots: the branch-free
    ones (errors, the wheels and the pose) as loops the compiler vectorises, the controller
    as a plain loop whose robots the processor overlaps. rec [N, max(todo), N_REC] receives
    one row per period, or has shape [N, 0, N_REC] for none. scratch (SCRATCH,), work
    (N_WORK, CHUNK_ROBOTS), track (2, CHUNK_ROBOTS, TRACK_BLOCK): work space. Compiled
    without reference counting (_nrt=False): the increments and decrements of array views
    between inlined helpers otherwise cost more than the arithmetic of a step.
    """
    (state, fp, ip, clock, kb_dthr, kb_dabove, kb_nd, kb_athr, kb_aabove, kb_na, kb_gains,
     tbl_t, tbl_x, tbl_y) = world  # fmt: skip
    record = rec.shape[1] > 0
    nb = hi - lo
    g = scratch[0:6]  # gains in force
    cub = scratch[6:14]  # smoothing cubics in force
    inv_dt = 1.0 / dt
    most = 0
    most_sub = 1
    any_floor = False
    for j in range(nb):
        n = lo + j
        st = state[n]
        p = fp[n]
        substeps = ip[n, L.I_SUBSTEPS]
        h = dt / substeps
        work[W_X, j] = st[L.S_X]
        work[W_Y, j] = st[L.S_Y]
        work[W_YAW, j] = st[L.S_YAW]
        work[W_WR, j] = st[L.S_WR]
        work[W_WL, j] = st[L.S_WL]
        work[W_PATH, j] = st[L.S_PATH]
        work[W_MX, j] = st[L.S_MX]
        work[W_MY, j] = st[L.S_MY]
        work[W_MYAW, j] = st[L.S_MYAW]
        work[W_MTX, j] = st[L.S_MTX]
        work[W_MTY, j] = st[L.S_MTY]
        work[W_FR, j] = 1.0
        work[W_FL, j] = 1.0
        work[W_WRSET, j] = 0.0  # (robots that do not move this period compute with these)
        work[W_WLSET, j] = 0.0
        work[W_LAG, j] = 1.0 - math.exp(-h / p[L.P_WHEEL_TAU])
        work[W_MAXDW, j] = p[L.P_WHEEL_ACC] * h
        work[W_HALFR, j] = 0.5 * p[L.P_R]
        work[W_ROT, j] = p[L.P_R] / p[L.P_TRACK]
        work[W_H, j] = h
        work[W_SUB, j] = substeps
        work[W_TODO, j] = todo[n]
        work[W_LIM_L, j] = p[L.P_V_MAX] / p[L.P_SCALE]
        work[W_LIM_A, j] = p[L.P_W_MAX] / p[L.P_SCALE]
        work[W_ALPHA_D, j] = dt / (p[L.P_DTAU] + dt)
        error_smoothing = ip[n, L.I_SMOOTH] == L.SMOOTH_ERROR
        work[W_HALF_L, j] = p[L.P_HALF_L] if error_smoothing else 0.0
        work[W_HALF_A, j] = p[L.P_HALF_A] if error_smoothing else 0.0
        work[W_HEAD, j] = p[L.P_HEAD_VMIN] * dt
        most = max(most, todo[n])
        if todo[n] > 0:
            most_sub = max(most_sub, substeps)
            any_floor |= p[L.P_SIG_FLOOR] > 0.0

    for s in range(most):
        # The reference point: the UAV's ground projection plus the formation offset; the
        # UAV's track is evaluated a block of periods ahead, per robot.
        b = s & (TRACK_BLOCK - 1)  # (a power of two)
        for j in range(nb):
            n = lo + j
            if s >= todo[n]:
                continue
            q = ip[n]
            p = fp[n]
            if b == 0:
                target_track(q[L.I_TGT_KIND], p[L.P_TGT0 : L.P_TGT0 + L.N_TGT], tbl_t, tbl_x,
                             tbl_y, q[L.I_TBL_START], q[L.I_TBL_LEN], clock[n] + s,
                             min(TRACK_BLOCK, todo[n] - s), dt, track[0, j],
                             track[1, j])  # fmt: skip
            tx = track[0, j, b] + p[L.P_OFF_X]
            ty = track[1, j, b] + p[L.P_OFF_Y]
            work[W_TX, j] = tx
            work[W_TY, j] = ty

            # Motion capture: poses sampled every meas_every periods, with noise; held between.
            k = clock[n] + s
            meas_every = q[L.I_MEAS_EVERY]
            measure = True
            if meas_every > 1:  # (an integer division costs more than the rest of a step)
                measure = k % meas_every == 0
            if measure:
                mx = work[W_X, j]
                my = work[W_Y, j]
                myaw = work[W_YAW, j]
                mtx = tx
                mty = ty
                sig_pos = p[L.P_SIG_POS]
                sig_yaw = p[L.P_SIG_YAW]
                seed = q[L.I_SEED]
                if sig_pos > 0.0:
                    n1, n2 = normal_pair(seed, k, STREAM_POSE)
                    mx += sig_pos * n1
                    my += sig_pos * n2
                    n1, n2 = normal_pair(seed, k, STREAM_TARGET)
                    mtx += sig_pos * n1
                    mty += sig_pos * n2
                if sig_yaw > 0.0:
                    n1, _ = normal_pair(seed, k, STREAM_YAW)
                    myaw = wrap_angle(myaw + sig_yaw * n1)
                work[W_MX, j] = mx
                work[W_MY, j] = my
                work[W_MYAW, j] = myaw
                work[W_MTX, j] = mtx
                work[W_MTY, j] = mty

        # Tracking errors, eq. (6)-(11): no branch, every robot of the chunk at once.
        for j in range(nb):
            xe = work[W_MTX, j] - work[W_MX, j]
            ye = work[W_MTY, j] - work[W_MY, j]
            work[W_EL, j] = math.sqrt(xe * xe + ye * ye)
            work[W_EA, j] = wrap_difference(fm.atan2(ye, xe) - work[W_MYAW, j])

        for j in range(nb):
            n = lo + j
            if s >= todo[n]:
                continue
            _control(s, n, j, state[n], fp[n], ip[n], clock[n] + s, dt, inv_dt, work, rec, record,
                     g, cub, kb_dthr, kb_dabove, kb_nd, kb_athr, kb_aabove, kb_na,
                     kb_gains)  # fmt: skip

        # The driver's wheel loop and the body, eq. (5): per substep the loop moves each
        # wheel's speed; the body moves along the exact arc of the twist of the mean wheel
        # speeds over the substep (second order in the substep; tests measure the order).
        for sub in range(most_sub):
            if any_floor:
                for j in range(nb):
                    n = lo + j
                    sig_floor = fp[n, L.P_SIG_FLOOR]
                    if s < todo[n] and sub < ip[n, L.I_SUBSTEPS] and sig_floor > 0.0:
                        n1, n2 = normal_pair(ip[n, L.I_SEED], clock[n] + s, STREAM_FLOOR + 2 * sub)
                        work[W_FR, j] = 1.0 + sig_floor * n1
                        work[W_FL, j] = 1.0 + sig_floor * n2
            for j in range(nb):
                on = (s < work[W_TODO, j]) & (sub < work[W_SUB, j])
                wr0 = work[W_WR, j]
                wl0 = work[W_WL, j]
                wr = wheel_loop(wr0, work[W_WRSET, j], work[W_LAG, j], work[W_MAXDW, j])
                wl = wheel_loop(wl0, work[W_WLSET, j], work[W_LAG, j], work[W_MAXDW, j])
                gr = 0.5 * (wr0 + wr) * work[W_FR, j]
                gl = 0.5 * (wl0 + wl) * work[W_FL, j]
                v = work[W_HALFR, j] * (gr + gl)
                omega = work[W_ROT, j] * (gr - gl)
                h = work[W_H, j]
                x, y, yaw = move(work[W_X, j], work[W_Y, j], work[W_YAW, j], v, omega, h)
                path = work[W_PATH, j] + abs(v) * h
                work[W_WR, j] = wr if on else wr0
                work[W_WL, j] = wl if on else wl0
                work[W_X, j] = x if on else work[W_X, j]
                work[W_Y, j] = y if on else work[W_Y, j]
                work[W_YAW, j] = yaw if on else work[W_YAW, j]
                work[W_PATH, j] = path if on else work[W_PATH, j]

    for j in range(nb):
        n = lo + j
        st = state[n]
        clock[n] += todo[n]
        st[L.S_X] = work[W_X, j]
        st[L.S_Y] = work[W_Y, j]
        st[L.S_YAW] = work[W_YAW, j]
        st[L.S_WR] = work[W_WR, j]
        st[L.S_WL] = work[W_WL, j]
        st[L.S_PATH] = work[W_PATH, j]
        st[L.S_MX] = work[W_MX, j]
        st[L.S_MY] = work[W_MY, j]
        st[L.S_MYAW] = work[W_MYAW, j]
        st[L.S_MTX] = work[W_MTX, j]
        st[L.S_MTY] = work[W_MTY, j]


@njit(cache=True, inline="always")
def wrap_difference(a: float) -> float:
    """Wrap a difference of two angles of [-pi, pi] to (-pi, pi], without branches."""
    a = a - TWO_PI if a > math.pi else a
    return a + TWO_PI if a <= -math.pi else a


@njit(cache=True, inline="always")
def _control(s, n, j, st, p, q, k, dt, inv_dt, work, rec, record, g, cub, kb_dthr, kb_dabove,
             kb_nd, kb_athr, kb_aabove, kb_na, kb_gains):  # fmt: skip
    """One robot's controller for one period: gains (rule match, error-domain smoothing),
    the two PID channels, time-domain smoothing, the online metrics, the record, the command
    latency and the driver's wheel set points (into work)."""
    t = k * dt
    kb = q[L.I_KB]
    na = kb_na[kb]
    gtab = kb_gains[kb]
    ctrl = q[L.I_CTRL]
    smooth = q[L.I_SMOOTH]
    latency = q[L.I_LATENCY]
    lim_l = work[W_LIM_L, j]
    lim_a = work[W_LIM_A, j]
    alpha_d = work[W_ALPHA_D, j]
    half_l = work[W_HALF_L, j]
    half_a = work[W_HALF_A, j]
    arrive = p[L.P_ARRIVE]

    e_l = work[W_EL, j]
    e_a = work[W_EA, j]
    has_prev = st[L.S_HAS_PREV] > 0.5
    rule_prev = int(st[L.S_RULE_PREV])
    integ_l = st[L.S_INT_L]
    integ_a = st[L.S_INT_A]
    df_l = st[L.S_DF_L]
    df_a = st[L.S_DF_A]
    ea_prev = st[L.S_EA_PREV]

    # Inside the arrival radius the bearing is meaningless: the heading channel sees no error
    # and the rule match keeps the last |e_a| measured outside it.
    inside = st[L.S_INSIDE] > 0.5
    inside = e_l <= 2.0 * arrive if inside else e_l < arrive
    e_a_ctl = e_a
    abs_e_a = abs(e_a)
    if inside:
        e_a_ctl = 0.0
        abs_e_a = st[L.S_EA_HELD]
    else:
        st[L.S_EA_HELD] = abs_e_a

    # Gains: fixed, or inferred from the rule table (error-domain smoothing inside).
    if ctrl == L.CTRL_PID:
        for i in range(6):
            g[i] = p[L.P_GAIN0 + i]
        rule = 0
        share = 1.0
        for i in range(8):
            cub[i] = 0.0
    else:
        rule, share = blend_gains(e_l, abs_e_a, kb_dthr[kb], kb_dabove[kb], kb_nd[kb],
                                  kb_athr[kb], kb_aabove[kb], na, gtab, half_l, half_a, g,
                                  cub)  # fmt: skip
    switched = has_prev & (rule != rule_prev)

    # Two PID channels, eq. (13) and (14).
    de_l = e_l - st[L.S_EL_PREV]
    de_a = 0.0 if inside else wrap_angle(e_a - ea_prev)
    u_l, p_l, integ_l, d_l, df_l = pid_step(
        e_l, de_l, has_prev, integ_l, df_l, g[3], g[4], g[5], dt, inv_dt, alpha_d, lim_l
    )
    u_a, p_a, integ_a, d_a, df_a = pid_step(
        e_a_ctl, de_a, has_prev, integ_a, df_a, g[0], g[1], g[2], dt, inv_dt, alpha_d, lim_a
    )
    raw_l = u_l
    raw_a = u_a

    # Time-domain smoothing: from the old rule's output to the new one's over `window`.
    if smooth == L.SMOOTH_TIME:
        # A change of the gains in force starts a transition: a rule switch, or the same
        # rule of a knowledge base swapped in between two steps.
        pg_kp_l = st[L.S_PG_KP_L]
        pg_kd_l = st[L.S_PG_KD_L]
        pg_kp_a = st[L.S_PG_KP_A]
        pg_kd_a = st[L.S_PG_KD_A]
        regain = switched | (
            has_prev
            & ((g[3] != pg_kp_l) | (g[5] != pg_kd_l) | (g[0] != pg_kp_a) | (g[2] != pg_kd_a))
        )
        u_l, u_a, ts_l, ts_a, ts_age, share = time_smooth(
            regain, has_prev, e_l, e_a_ctl, integ_l, integ_a, df_l, df_a, pg_kp_l, pg_kd_l,
            pg_kp_a, pg_kd_a, u_l, u_a, st[L.S_TS_L], st[L.S_TS_A], st[L.S_TS_AGE],
            p[L.P_WINDOW], dt, lim_l, lim_a, cub,
        )  # fmt: skip
        st[L.S_TS_L] = ts_l
        st[L.S_TS_A] = ts_a
        st[L.S_TS_AGE] = ts_age
        st[L.S_PG_KP_L] = g[3]
        st[L.S_PG_KD_L] = g[5]
        st[L.S_PG_KP_A] = g[0]
        st[L.S_PG_KD_A] = g[2]

    # Online metrics, on the true pose against the reference point (sim.metrics).
    x = work[W_X, j]
    y = work[W_Y, j]
    tx = work[W_TX, j]
    ty = work[W_TY, j]
    m = metrics.load(st)
    m, cross, along = metrics.update(m, t, x, y, tx, ty, u_l, u_a, st[L.S_UL_PREV],
                                     st[L.S_UA_PREV], switched, has_prev, p[L.P_TOL],
                                     p[L.P_SS_FROM], work[W_HEAD, j])  # fmt: skip
    metrics.store(st, m)

    if record:
        if smooth == L.SMOOTH_ERROR:
            # Without smoothing: the hard rule's own gains on the same PID state.
            hg = gtab[rule // (na + 1), rule % (na + 1)]
            raw_l = min(max(hg[3] * e_l + integ_l + hg[5] * df_l, -lim_l), lim_l)
            raw_a = min(max(hg[0] * e_a_ctl + integ_a + hg[2] * df_a, -lim_a), lim_a)
        wr = work[W_WR, j]
        wl = work[W_WL, j]
        r = rec[n, s]
        r[L.R_T] = t
        r[L.R_X] = x
        r[L.R_Y] = y
        r[L.R_YAW] = work[W_YAW, j]
        r[L.R_TX] = tx
        r[L.R_TY] = ty
        r[L.R_EL] = e_l
        r[L.R_EA] = e_a
        r[L.R_RULE] = rule
        for i in range(6):
            r[L.R_GAIN0 + i] = g[i]
        r[L.R_UL] = u_l
        r[L.R_UA] = u_a
        r[L.R_TERM0] = p_l
        r[L.R_TERM0 + 1] = integ_l
        r[L.R_TERM0 + 2] = d_l
        r[L.R_TERM0 + 3] = p_a
        r[L.R_TERM0 + 4] = integ_a
        r[L.R_TERM0 + 5] = d_a
        r[L.R_SHARE] = share
        for i in range(8):
            r[L.R_CUBIC0 + i] = cub[i]
        r[L.R_V] = work[W_HALFR, j] * (wr + wl)
        r[L.R_OMEGA] = work[W_ROT, j] * (wr - wl)
        r[L.R_WR] = wr
        r[L.R_WL] = wl
        r[L.R_CROSS] = cross
        r[L.R_ALONG] = along
        r[L.R_UL_RAW] = raw_l
        r[L.R_UA_RAW] = raw_a

    st[L.S_INT_L] = integ_l
    st[L.S_INT_A] = integ_a
    st[L.S_DF_L] = df_l
    st[L.S_DF_A] = df_a
    st[L.S_EL_PREV] = e_l
    if not inside:
        st[L.S_EA_PREV] = e_a
    st[L.S_INSIDE] = 1.0 if inside else 0.0
    st[L.S_HAS_PREV] = 1.0
    st[L.S_RULE_PREV] = rule
    st[L.S_UL_PREV] = u_l
    st[L.S_UA_PREV] = u_a

    # Wi-Fi latency: the command reaches the driver `latency` periods later.
    cmd_l = u_l
    cmd_a = u_a
    if latency > 0:
        head = int(st[L.S_LAT_HEAD])
        slot = L.S_LAT_BUF + 2 * head
        cmd_l = st[slot]
        cmd_a = st[slot + 1]
        st[slot] = u_l
        st[slot + 1] = u_a
        st[L.S_LAT_HEAD] = (head + 1) % latency

    # The driver: command -> limited twist -> wheel set points.
    work[W_WRSET, j], work[W_WLSET, j] = wheel_setpoints(
        cmd_l,
        cmd_a,
        p[L.P_SCALE],
        p[L.P_V_MAX],
        p[L.P_W_MAX],
        p[L.P_R],
        p[L.P_TRACK],
        p[L.P_WHEEL_MAX],
    )


_advance_range_jit = njit(cache=True, nogil=True, _nrt=False, error_model="numpy")(  # type: ignore[call-overload]
    _advance_range
)


@njit(cache=True, nogil=True)
def advance_serial(dt, todo, rec, *world):  # fmt: skip
    """Every robot, on one core, a chunk of CHUNK_ROBOTS after the other. world: the fields of
    a `World`, in order (passed unpacked: numba types a tuple of arrays on every call, several
    microseconds a tick)."""
    n = world[0].shape[0]
    scratch = np.empty(SCRATCH)
    work = np.empty((N_WORK, CHUNK_ROBOTS))
    track = np.empty((2, CHUNK_ROBOTS, TRACK_BLOCK))
    for lo in range(0, n, CHUNK_ROBOTS):
        _advance_range_jit(lo, min(lo + CHUNK_ROBOTS, n), world, dt, todo, rec, scratch, work,
                           track)  # fmt: skip


@njit(cache=True, nogil=True, parallel=True)
def advance_parallel(dt, todo, rec, *world):  # fmt: skip
    """Every robot, chunks of CHUNK_ROBOTS spread over the cores. The loop body is the serial
    build of the same function: numba's parallel outlining optimises a loop body less well."""
    n = world[0].shape[0]
    n_chunks = (n + CHUNK_ROBOTS - 1) // CHUNK_ROBOTS
    scratch = np.empty((n_chunks, SCRATCH))
    work = np.empty((n_chunks, N_WORK, CHUNK_ROBOTS))
    track = np.empty((n_chunks, 2, CHUNK_ROBOTS, TRACK_BLOCK))
    for c in prange(n_chunks):
        lo = c * CHUNK_ROBOTS
        hi = min(lo + CHUNK_ROBOTS, n)
        _advance_range_jit(lo, hi, world, dt, todo, rec, scratch[c], work[c], track[c])


@njit(cache=True, nogil=True)
def plan(steps, active, clock, end, todo):  # fmt: skip
    """todo[i] = the periods slot i advances by: steps[i] (steps[0] for all when steps has one
    entry) if active, cut at its end (end < 0: none). Returns (slots that move, most periods
    of one slot)."""
    one = steps.shape[0] == 1
    moving = 0
    most = 0
    for i in range(todo.shape[0]):
        k = 0
        if active[i]:
            k = steps[0] if one else steps[i]
            if end[i] >= 0:
                k = min(k, max(end[i] - clock[i], 0))
            k = max(k, 0)
        todo[i] = k
        if k > 0:
            moving += 1
            most = max(most, k)
    return moving, most
