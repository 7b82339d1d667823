"""The step function: every mode of the lab (a browser's live run, a batch experiment, a sweep)
advances the world through `advance`, over arrays of N robots (N = 1 for one simulation).

One control period of one robot: the UAV's reference point -> measured poses -> tracking errors
(eq. 6-11) -> rule match and gains (kb.inference), smoothed -> two PID channels (eq. 13, 14) ->
delayed commands -> the driver -> wheel loop -> eq. (5) -> the next pose; beside it the online
metrics and, when asked, one record row. Columns are named in `sim.layout`.

Compiled with numba: `advance_serial` steps all robots on one core, `advance_parallel` spreads
chunks of robots over the cores; both run this one compiled function, and a robot's arithmetic
never depends on the others, so they agree bit for bit.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit, prange

from kb.inference import blend_gains, wrap_angle
from sim import layout as L
from sim import metrics
from sim.noise import STREAM_FLOOR, STREAM_POSE, STREAM_TARGET, STREAM_YAW, normal_pair
from sim.pid import pid_step
from sim.target import target_position
from sim.vehicle import move, wheel_loop, wheel_setpoints


def _advance_range(
    lo: int,
    hi: int,
    state: np.ndarray,
    fp: np.ndarray,
    ip: np.ndarray,
    kb_dthr: np.ndarray,
    kb_dabove: np.ndarray,
    kb_nd: np.ndarray,
    kb_athr: np.ndarray,
    kb_aabove: np.ndarray,
    kb_na: np.ndarray,
    kb_gains: np.ndarray,
    tbl_t: np.ndarray,
    tbl_x: np.ndarray,
    tbl_y: np.ndarray,
    dt: float,
    k0: int,
    n_steps: int,
    rec: np.ndarray,
    scratch: np.ndarray,
) -> None:
    """Advance robots lo..hi-1 by n_steps control periods of dt [s], from global step k0.

    state [N, N_STATE] is updated in place; fp [N, N_PARAM] and ip [N, N_IPARAM] are the
    robots' parameters; kb_* the packed rule tables; tbl_* the packed recorded trajectories;
    rec [N, n_steps, N_REC] receives one row per period, or has shape [N, 0, N_REC] for none.
    scratch: (14,) work space. Compiled without reference counting (_nrt=False): the
    increments and decrements of array views between inlined helpers otherwise cost more
    than the arithmetic of a step.
    """
    record = rec.shape[1] > 0
    for n in range(lo, hi):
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
        ncols = na + 1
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
        mx = st[L.S_MX]
        my = st[L.S_MY]
        myaw = st[L.S_MYAW]
        mtx = st[L.S_MTX]
        mty = st[L.S_MTY]

        m_path = st[L.S_PATH]
        m = metrics.load(st)

        g = scratch[0:6]  # gains in force
        cub = scratch[6:14]  # smoothing cubics in force
        for s in range(n_steps):
            k = k0 + s
            t = k * dt

            # The reference point: the UAV's ground projection plus the formation offset.
            tx, ty = target_position(tkind, tp, tbl_t, tbl_x, tbl_y, tstart, tlen, t)
            tx += off_x
            ty += off_y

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
                    e_l, abs(e_a), dthr, dabove, nd, athr, aabove, na, gtab, half_l, half_a, g, cub
                )

            # Two PID channels, eq. (13) and (14).
            de_l = e_l - el_prev
            de_a = wrap_angle(e_a - ea_prev)
            u_l, p_l, integ_l, d_l, df_l = pid_step(
                e_l, de_l, has_prev, integ_l, df_l, g[3], g[4], g[5], dt, inv_dt, alpha_d, lim_l
            )
            u_a, p_a, integ_a, d_a, df_a = pid_step(
                e_a, de_a, has_prev, integ_a, df_a, g[0], g[1], g[2], dt, inv_dt, alpha_d, lim_a
            )

            # Time-domain smoothing: at a switch the output continues from what the old rule
            # gives now and joins the new rule's output along a cubic over `window` seconds.
            if smooth == L.SMOOTH_TIME:
                if has_prev & (rule != rule_prev):
                    r0 = rule_prev // ncols
                    c0 = rule_prev % ncols
                    fade = 0.0
                    if ts_age < window:
                        z = ts_age / window
                        fade = 1.0 - z * z * (3.0 - 2.0 * z)
                    old_l = gtab[r0, c0, 3] * e_l + integ_l + gtab[r0, c0, 5] * df_l + ts_l * fade
                    old_a = gtab[r0, c0, 0] * e_a + integ_a + gtab[r0, c0, 2] * df_a + ts_a * fade
                    ts_l = min(max(old_l, -lim_l), lim_l) - u_l
                    ts_a = min(max(old_a, -lim_a), lim_a) - u_a
                    ts_age = 0.0
                elif has_prev:
                    ts_age += dt
                for i in range(8):
                    cub[i] = 0.0
                share = 1.0
                if ts_age < window:
                    z = ts_age / window
                    share = z * z * (3.0 - 2.0 * z)
                    u_l = min(max(u_l + ts_l * (1.0 - share), -lim_l), lim_l)
                    u_a = min(max(u_a + ts_a * (1.0 - share), -lim_a), lim_a)
                    w3 = window * window * window
                    cub[0] = 2.0 * ts_l / w3
                    cub[1] = -3.0 * ts_l / (window * window)
                    cub[3] = ts_l
                    cub[4] = 2.0 * ts_a / w3
                    cub[5] = -3.0 * ts_a / (window * window)
                    cub[7] = ts_a

            # Online metrics, on the true pose against the reference point (sim.metrics).
            m, cross, along = metrics.update(m, t, x, y, tx, ty, u_l, u_a, ul_prev, ua_prev,
                                             rule, rule_prev, has_prev, tol, ss_from,
                                             head_step)  # fmt: skip

            if record:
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

            el_prev = e_l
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

            # The driver and the vehicle, eq. (5).
            wr_set, wl_set = wheel_setpoints(
                cmd_l, cmd_a, scale, v_max, w_max, radius, track, wheel_max
            )
            for sub in range(substeps):
                wr = wheel_loop(wr, wr_set, lag, max_dw)
                wl = wheel_loop(wl, wl_set, lag, max_dw)
                gr = wr
                gl = wl
                if sig_floor > 0.0:
                    n1, n2 = normal_pair(seed, k, STREAM_FLOOR + 2 * sub)
                    gr *= 1.0 + sig_floor * n1
                    gl *= 1.0 + sig_floor * n2
                v = half_r * (gr + gl)
                omega = r_over_track * (gr - gl)
                x, y, yaw = move(x, y, yaw, v, omega, h)
                m_path += abs(v) * h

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
        st[L.S_MX] = mx
        st[L.S_MY] = my
        st[L.S_MYAW] = myaw
        st[L.S_MTX] = mtx
        st[L.S_MTY] = mty
        st[L.S_PATH] = m_path
        metrics.store(st, m)


_advance_range_jit = njit(cache=True, _nrt=False)(_advance_range)  # type: ignore[call-overload]
CHUNK_ROBOTS = 64


@njit(cache=True)
def advance_serial(state, fp, ip, kb_dthr, kb_dabove, kb_nd, kb_athr, kb_aabove, kb_na,
                   kb_gains, tbl_t, tbl_x, tbl_y, dt, k0, n_steps, rec):  # fmt: skip
    """Every robot, on one core."""
    scratch = np.empty(14)
    _advance_range_jit(0, state.shape[0], state, fp, ip, kb_dthr, kb_dabove, kb_nd, kb_athr,
                       kb_aabove, kb_na, kb_gains, tbl_t, tbl_x, tbl_y, dt, k0, n_steps, rec,
                       scratch)  # fmt: skip


@njit(cache=True, parallel=True)
def advance_parallel(state, fp, ip, kb_dthr, kb_dabove, kb_nd, kb_athr, kb_aabove, kb_na,
                     kb_gains, tbl_t, tbl_x, tbl_y, dt, k0, n_steps, rec):  # fmt: skip
    """Every robot, chunks of CHUNK_ROBOTS spread over the cores. The loop body is the serial
    build of the same function: numba's parallel outlining optimises a loop body less well."""
    n = state.shape[0]
    n_chunks = (n + CHUNK_ROBOTS - 1) // CHUNK_ROBOTS
    scratch = np.empty((n_chunks, 14))
    for c in prange(n_chunks):
        lo = c * CHUNK_ROBOTS
        hi = min(lo + CHUNK_ROBOTS, n)
        _advance_range_jit(lo, hi, state, fp, ip, kb_dthr, kb_dabove, kb_nd, kb_athr,
                           kb_aabove, kb_na, kb_gains, tbl_t, tbl_x, tbl_y, dt, k0, n_steps,
                           rec, scratch[c])  # fmt: skip
