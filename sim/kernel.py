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

from sim import layout as L
from sim import metrics
from sim.expert import blend_gains, time_smooth, wrap_angle
from sim.noise import STREAM_FLOOR, STREAM_POSE, STREAM_TARGET, STREAM_YAW, normal_pair
from sim.pid import pid_step
from sim.target import target_track
from sim.vehicle import move, wheel_loop, wheel_setpoints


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


CHUNK_ROBOTS = 64  # robots per task of the parallel build
TRACK_BLOCK = 64  # periods of the UAV's track evaluated together (vectorised: sim.fastmath)
SCRATCH = 14 + 2 * TRACK_BLOCK


def _advance_range(
    lo: int, hi: int, world: tuple, dt: float, todo: np.ndarray, rec: np.ndarray,
    scratch: np.ndarray,
) -> None:  # fmt: skip
    """Advance robots lo..hi-1, robot n by todo[n] control periods of dt [s] from its clock.

    rec [N, max(todo), N_REC] receives one row per period, or has shape [N, 0, N_REC] for none.
    scratch: (SCRATCH,) work space. Compiled without reference counting (_nrt=False): the
    increments and decrements of array views between inlined helpers otherwise cost more
    than the arithmetic of a step.
    """
    (state, fp, ip, clock, kb_dthr, kb_dabove, kb_nd, kb_athr, kb_aabove, kb_na, kb_gains,
     tbl_t, tbl_x, tbl_y) = world  # fmt: skip
    record = rec.shape[1] > 0
    for n in range(lo, hi):
        n_steps = todo[n]
        if n_steps <= 0:
            continue
        k0 = clock[n]
        st = state[n]
        p = fp[n]
        q = ip[n]
        kb = q[L.I_KB]
        dthr = kb_dthr[kb]
        dabove = kb_dabove[kb]
        nd = kb_nd[kb]
        athr = kb_athr[kb]
        aabove = kb_aabove[kb]
        na = kb_na[kb]
        gtab = kb_gains[kb]
        ctrl = q[L.I_CTRL]
        smooth = q[L.I_SMOOTH]
        seed = q[L.I_SEED]
        latency = q[L.I_LATENCY]
        meas_every = q[L.I_MEAS_EVERY]
        tkind = q[L.I_TGT_KIND]
        tstart = q[L.I_TBL_START]
        tlen = q[L.I_TBL_LEN]
        substeps = q[L.I_SUBSTEPS]
        tp = p[L.P_TGT0 : L.P_TGT0 + L.N_TGT]

        radius = p[L.P_R]
        half_r = 0.5 * radius
        track = p[L.P_TRACK]
        r_over_track = radius / track
        wheel_max = p[L.P_WHEEL_MAX]
        scale = p[L.P_SCALE]
        v_max = p[L.P_V_MAX]
        w_max = p[L.P_W_MAX]
        lim_l = v_max / scale
        lim_a = w_max / scale
        h = dt / substeps
        lag = 1.0 - math.exp(-h / p[L.P_WHEEL_TAU])
        max_dw = p[L.P_WHEEL_ACC] * h
        alpha_d = dt / (p[L.P_DTAU] + dt)
        inv_dt = 1.0 / dt
        half_l = p[L.P_HALF_L] if smooth == L.SMOOTH_ERROR else 0.0
        half_a = p[L.P_HALF_A] if smooth == L.SMOOTH_ERROR else 0.0
        window = p[L.P_WINDOW]
        sig_pos = p[L.P_SIG_POS]
        sig_yaw = p[L.P_SIG_YAW]
        sig_floor = p[L.P_SIG_FLOOR]
        off_x = p[L.P_OFF_X]
        off_y = p[L.P_OFF_Y]
        tol = p[L.P_TOL]
        ss_from = p[L.P_SS_FROM]
        head_step = p[L.P_HEAD_VMIN] * dt
        arrive = p[L.P_ARRIVE]

        x = st[L.S_X]
        y = st[L.S_Y]
        yaw = st[L.S_YAW]
        wr = st[L.S_WR]
        wl = st[L.S_WL]
        integ_l = st[L.S_INT_L]
        integ_a = st[L.S_INT_A]
        el_prev = st[L.S_EL_PREV]
        ea_prev = st[L.S_EA_PREV]
        df_l = st[L.S_DF_L]
        df_a = st[L.S_DF_A]
        has_prev = st[L.S_HAS_PREV] > 0.5
        rule_prev = int(st[L.S_RULE_PREV])
        ul_prev = st[L.S_UL_PREV]
        ua_prev = st[L.S_UA_PREV]
        ts_l = st[L.S_TS_L]
        ts_a = st[L.S_TS_A]
        ts_age = st[L.S_TS_AGE]
        pg_kp_l = st[L.S_PG_KP_L]
        pg_kd_l = st[L.S_PG_KD_L]
        pg_kp_a = st[L.S_PG_KP_A]
        pg_kd_a = st[L.S_PG_KD_A]
        ea_held = st[L.S_EA_HELD]
        inside = st[L.S_INSIDE] > 0.5
        mx = st[L.S_MX]
        my = st[L.S_MY]
        myaw = st[L.S_MYAW]
        mtx = st[L.S_MTX]
        mty = st[L.S_MTY]

        m_path = st[L.S_PATH]
        m = metrics.load(st)

        g = scratch[0:6]  # gains in force
        cub = scratch[6:14]  # smoothing cubics in force
        track_x = scratch[14 : 14 + TRACK_BLOCK]  # the UAV's track, a block of periods ahead
        track_y = scratch[14 + TRACK_BLOCK : 14 + 2 * TRACK_BLOCK]
        for s in range(n_steps):
            k = k0 + s
            t = k * dt

            # The reference point: the UAV's ground projection plus the formation offset.
            b = s & (TRACK_BLOCK - 1)  # (a power of two)
            if b == 0:
                target_track(tkind, tp, tbl_t, tbl_x, tbl_y, tstart, tlen, k,
                             min(TRACK_BLOCK, n_steps - s), dt, track_x, track_y)  # fmt: skip
            tx = track_x[b] + off_x
            ty = track_y[b] + off_y

            # Motion capture: poses sampled every meas_every periods, with noise; held between.
            measure = True
            if meas_every > 1:  # (an integer division costs more than the rest of a step)
                measure = k % meas_every == 0
            if measure:
                mx = x
                my = y
                myaw = yaw
                mtx = tx
                mty = ty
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

            # Tracking errors, eq. (6)-(11).
            xe = mtx - mx
            ye = mty - my
            e_l = math.sqrt(xe * xe + ye * ye)
            e_a = wrap_angle(math.atan2(ye, xe) - myaw)
            # Inside the arrival radius the bearing is meaningless: the heading channel sees
            # no error and the rule match keeps the last |e_a| measured outside it.
            inside = e_l <= 2.0 * arrive if inside else e_l < arrive
            e_a_ctl = e_a
            abs_e_a = abs(e_a)
            if inside:
                e_a_ctl = 0.0
                abs_e_a = ea_held
            else:
                ea_held = abs_e_a

            # Gains: fixed, or inferred from the rule table (error-domain smoothing inside).
            if ctrl == L.CTRL_PID:
                for i in range(6):
                    g[i] = p[L.P_GAIN0 + i]
                rule = 0
                share = 1.0
                for i in range(8):
                    cub[i] = 0.0
            else:
                rule, share = blend_gains(
                    e_l, abs_e_a, dthr, dabove, nd, athr, aabove, na, gtab, half_l, half_a, g, cub
                )
            switched = has_prev & (rule != rule_prev)

            # Two PID channels, eq. (13) and (14).
            de_l = e_l - el_prev
            de_a = 0.0 if inside else wrap_angle(e_a - ea_prev)
            u_l, p_l, integ_l, d_l, df_l = pid_step(
                e_l, de_l, has_prev, integ_l, df_l, g[3], g[4], g[5], dt, inv_dt, alpha_d, lim_l
            )
            u_a, p_a, integ_a, d_a, df_a = pid_step(
                e_a_ctl, de_a, has_prev, integ_a, df_a, g[0], g[1], g[2], dt, inv_dt, alpha_d,
                lim_a,
            )  # fmt: skip
            raw_l = u_l
            raw_a = u_a

            # Time-domain smoothing: from the old rule's output to the new one's over `window`.
            if smooth == L.SMOOTH_TIME:
                # A change of the gains in force starts a transition: a rule switch, or the
                # same rule of a knowledge base swapped in between two steps.
                regain = switched | (
                    has_prev
                    & (
                        (g[3] != pg_kp_l)
                        | (g[5] != pg_kd_l)
                        | (g[0] != pg_kp_a)
                        | (g[2] != pg_kd_a)
                    )
                )
                u_l, u_a, ts_l, ts_a, ts_age, share = time_smooth(
                    regain, has_prev, e_l, e_a_ctl, integ_l, integ_a, df_l, df_a, pg_kp_l,
                    pg_kd_l, pg_kp_a, pg_kd_a, u_l, u_a, ts_l, ts_a, ts_age, window, dt, lim_l,
                    lim_a, cub,
                )  # fmt: skip
                pg_kp_l = g[3]
                pg_kd_l = g[5]
                pg_kp_a = g[0]
                pg_kd_a = g[2]

            # Online metrics, on the true pose against the reference point (sim.metrics).
            m, cross, along = metrics.update(m, t, x, y, tx, ty, u_l, u_a, ul_prev, ua_prev,
                                             switched, has_prev, tol, ss_from,
                                             head_step)  # fmt: skip

            if record:
                if smooth == L.SMOOTH_ERROR:
                    # Without smoothing: the hard rule's own gains on the same PID state.
                    hg = gtab[rule // (na + 1), rule % (na + 1)]
                    raw_l = min(max(hg[3] * e_l + integ_l + hg[5] * df_l, -lim_l), lim_l)
                    raw_a = min(max(hg[0] * e_a_ctl + integ_a + hg[2] * df_a, -lim_a), lim_a)
                r = rec[n, s]
                r[L.R_T] = t
                r[L.R_X] = x
                r[L.R_Y] = y
                r[L.R_YAW] = yaw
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
                r[L.R_V] = half_r * (wr + wl)
                r[L.R_OMEGA] = r_over_track * (wr - wl)
                r[L.R_WR] = wr
                r[L.R_WL] = wl
                r[L.R_CROSS] = cross
                r[L.R_ALONG] = along
                r[L.R_UL_RAW] = raw_l
                r[L.R_UA_RAW] = raw_a

            el_prev = e_l
            if not inside:
                ea_prev = e_a
            has_prev = True
            rule_prev = rule
            ul_prev = u_l
            ua_prev = u_a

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

            # The driver and the vehicle, eq. (5): per substep the wheel loop moves each
            # wheel's speed; the body moves along the exact arc of the twist of the mean wheel
            # speeds over the substep (second order in the substep; tests measure the order).
            wr_set, wl_set = wheel_setpoints(
                cmd_l, cmd_a, scale, v_max, w_max, radius, track, wheel_max
            )
            for sub in range(substeps):
                wr0 = wr
                wl0 = wl
                wr = wheel_loop(wr, wr_set, lag, max_dw)
                wl = wheel_loop(wl, wl_set, lag, max_dw)
                gr = 0.5 * (wr0 + wr)
                gl = 0.5 * (wl0 + wl)
                if sig_floor > 0.0:
                    n1, n2 = normal_pair(seed, k, STREAM_FLOOR + 2 * sub)
                    gr *= 1.0 + sig_floor * n1
                    gl *= 1.0 + sig_floor * n2
                v = half_r * (gr + gl)
                omega = r_over_track * (gr - gl)
                x, y, yaw = move(x, y, yaw, v, omega, h)
                m_path += abs(v) * h

        clock[n] = k0 + n_steps
        st[L.S_X] = x
        st[L.S_Y] = y
        st[L.S_YAW] = yaw
        st[L.S_WR] = wr
        st[L.S_WL] = wl
        st[L.S_INT_L] = integ_l
        st[L.S_INT_A] = integ_a
        st[L.S_EL_PREV] = el_prev
        st[L.S_EA_PREV] = ea_prev
        st[L.S_DF_L] = df_l
        st[L.S_DF_A] = df_a
        st[L.S_HAS_PREV] = 1.0 if has_prev else 0.0
        st[L.S_RULE_PREV] = rule_prev
        st[L.S_UL_PREV] = ul_prev
        st[L.S_UA_PREV] = ua_prev
        st[L.S_TS_L] = ts_l
        st[L.S_TS_A] = ts_a
        st[L.S_TS_AGE] = ts_age
        st[L.S_PG_KP_L] = pg_kp_l
        st[L.S_PG_KD_L] = pg_kd_l
        st[L.S_PG_KP_A] = pg_kp_a
        st[L.S_PG_KD_A] = pg_kd_a
        st[L.S_EA_HELD] = ea_held
        st[L.S_INSIDE] = 1.0 if inside else 0.0
        st[L.S_MX] = mx
        st[L.S_MY] = my
        st[L.S_MYAW] = myaw
        st[L.S_MTX] = mtx
        st[L.S_MTY] = mty
        st[L.S_PATH] = m_path
        metrics.store(st, m)


_advance_range_jit = njit(cache=True, nogil=True, _nrt=False)(_advance_range)  # type: ignore[call-overload]


@njit(cache=True, nogil=True)
def advance_serial(dt, todo, rec, *world):  # fmt: skip
    """Every robot, on one core. world: the fields of a `World`, in order (passed unpacked:
    numba types a tuple of arrays on every call, several microseconds a tick)."""
    scratch = np.empty(SCRATCH)
    _advance_range_jit(0, world[0].shape[0], world, dt, todo, rec, scratch)


@njit(cache=True, nogil=True, parallel=True)
def advance_parallel(dt, todo, rec, *world):  # fmt: skip
    """Every robot, chunks of CHUNK_ROBOTS spread over the cores. The loop body is the serial
    build of the same function: numba's parallel outlining optimises a loop body less well."""
    n = world[0].shape[0]
    n_chunks = (n + CHUNK_ROBOTS - 1) // CHUNK_ROBOTS
    scratch = np.empty((n_chunks, SCRATCH))
    for c in prange(n_chunks):
        lo = c * CHUNK_ROBOTS
        hi = min(lo + CHUNK_ROBOTS, n)
        _advance_range_jit(lo, hi, world, dt, todo, rec, scratch[c])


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
