"""The step function: every mode of the lab (a browser's live run, a batch experiment, a sweep,
a tuning run) advances the world through it, over arrays of N robots (N = 1 for one simulation).

One control period of one robot, in the order of `_control`: the UAV's reference point ->
measured poses -> tracking errors (eq. 6-11) -> the gains in force (`_gains`: fixed, or the
rule table's, smoothed in the error domain; `sim.expert`) -> the two PID channels (eq. 13, 14;
`_channels`, `sim.pid`) -> the bumpless switch on the output (`_smooth`: time-domain
smoothing) -> the online metrics (`sim.metrics`) and, when asked, one record row -> the
delayed commands -> the driver -> wheel loop -> eq. (5) (`sim.vehicle`) -> the next pose.
Columns of the arrays are named in `sim.layout`; the small named tuples passed between the
parts (`sim.pid.Channel`, `sim.expert.Transition`...) live in registers once compiled.

Every robot has its own clock (`World.clock`, control periods done) and is advanced by its own
number of periods (`todo`; 0 for a paused or finished robot), so robots start, pause and end
at their own times in one call. Compiled with numba: `advance_serial` steps all robots on one
core, `advance_parallel` spreads chunks of robots over the cores; both run this one compiled
function, a robot's arithmetic never depends on the others, so they agree bit for bit. Both
release the GIL.

Adding a controller or a way of switching gains without a bump: each is one small function
and one branch of a dispatch on the robot's integer parameters (`ip`), so the controllers of
today run the code they ran before (a branch on a per-robot constant, which the processor
predicts). Give it a code in `sim/layout.py` (CTRL_* for a controller, SMOOTH_* for a
switching method; a new I_* column if it is an option of its own), its numbers in free P_*
columns, any memory it keeps between periods in free S_* columns (cleared by
`sim.engine.reset_state`), pack them in `sim.engine.pack_case` from its `ControllerSpec`, then:
- a gain schedule (a fuzzy surface, a bilinear interpolation over the rule table): a function
  that writes the six gains into `g` and returns (rule, share), and a branch in `_gains`;
- a controller that makes its commands without the PID channels (pure pursuit): a function
  that returns two `Channel`s (its outputs as u, its terms as p/i/d, zeros where it has none),
  and a branch in `_channels`;
- a different PID (velocity form, the integral re-initialised at a switch): a variant of
  `_pid_channels` chosen in `_channels`;
- something that acts on the gains before the channels (a first-order filter on them): a
  function on `g` and its state row, called from `_gains`' caller under its SMOOTH_* code;
- something that acts on the output (a command rate limit): a branch in `_smooth`.
Then a reference case in tests/kernel_support.py (the stored ones must not change).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
from numba import njit, prange

from sim import fastmath as fm
from sim import layout as L
from sim import metrics
from sim.expert import (
    TWO_PI,
    OldGains,
    RuleArrays,
    Transition,
    blend_gains,
    time_smooth,
    wrap_angle,
)
from sim.fuzzy import P_FZ_OVERLAP_A, P_FZ_OVERLAP_L, P_FZ_TNORM, fuzzy_gains
from sim.noise import STREAM_FLOOR, STREAM_POSE, STREAM_TARGET, STREAM_YAW, normal_pair
from sim.pid import Period, PidGains, pid_step, velocity_step
from sim.pursuit import pursuit_channels
from sim.schedule import scheduled_gains
from sim.target import Recorded, target_track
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


CHUNK_ROBOTS = 64  # robots stepped together, phase by phase (and per task of the parallel build)
TRACK_BLOCK = 64  # periods of the UAV's track evaluated together (vectorised: sim.fastmath)
SCRATCH = 14  # gains and cubics in force

# Rows of the per-chunk work arrays [N_WORK, CHUNK_ROBOTS]: one value per robot of the chunk,
# contiguous over robots so that the phases without branches run several robots at once.
W_X, W_Y, W_YAW, W_WR, W_WL, W_PATH = 0, 1, 2, 3, 4, 5  # the pose and wheels (state)
W_MX, W_MY, W_MYAW, W_MTX, W_MTY = 6, 7, 8, 9, 10  # the measured poses (state)
W_TX, W_TY, W_EL, W_EA, W_WRSET, W_WLSET = 11, 12, 13, 14, 15, 16  # this period's
W_FR, W_FL, W_LAG, W_MAXDW, W_HALFR, W_ROT, W_H, W_SUB, W_TODO = 17, 18, 19, 20, 21, 22, 23, 24, 25
W_LIM_L, W_LIM_A, W_ALPHA_D, W_HALF_L, W_HALF_A, W_HEAD = 26, 27, 28, 29, 30, 31  # constants
N_WORK = 32
_POSE = ((W_X, L.S_X), (W_Y, L.S_Y), (W_YAW, L.S_YAW), (W_WR, L.S_WR), (W_WL, L.S_WL),
         (W_PATH, L.S_PATH), (W_MX, L.S_MX), (W_MY, L.S_MY), (W_MYAW, L.S_MYAW),
         (W_MTX, L.S_MTX), (W_MTY, L.S_MTY))  # fmt: skip
"""The state columns a chunk keeps in its work rows while it steps (work row, state column)."""


def _advance_range(lo, hi, world, dt, todo, rec, space):  # fmt: skip
    """Advance robots lo..hi-1 (at most CHUNK_ROBOTS) of the World `world`, robot n by todo[n]
    control periods of dt [s] from its clock.

    Periods run in lock step over the chunk, each in phases over its robots: the branch-free
    ones (errors, the wheels and the pose) as loops the compiler vectorises, the controller
    as a plain loop whose robots the processor overlaps. rec [N, max(todo), N_REC] receives
    one row per period, or has shape [N, 0, N_REC] for none. space: the work space (scratch
    (SCRATCH,), work (N_WORK, CHUNK_ROBOTS), track (2, CHUNK_ROBOTS, TRACK_BLOCK)). Compiled
    without reference counting (_nrt=False): the increments and decrements of array views
    between inlined helpers otherwise cost more than the arithmetic of a step.
    """
    scratch, work, track = space
    nb = hi - lo
    most, most_sub, any_floor = _load_chunk(world, lo, nb, dt, todo, work)
    for s in range(most):
        for j in range(nb):
            n = lo + j
            if s < todo[n]:
                _reference(world, n, j, s, dt, todo[n], work, track)
                _measure(world, n, j, world.clock[n] + s, work)
        _errors(work, nb)
        for j in range(nb):
            n = lo + j
            if s < todo[n]:
                _control(world, n, j, s, dt, work, rec, scratch)
        # The driver's wheel loop and the body, eq. (5), per physics substep.
        for sub in range(most_sub):
            if any_floor:
                _floor(world, lo, nb, s, sub, todo, work)
            _drive(work, nb, s, sub)
    for j in range(nb):
        n = lo + j
        world.clock[n] += todo[n]
        st = world.state[n]
        for w, c in _POSE:
            st[c] = work[w, j]


@njit(cache=True, inline="always")
def _load_chunk(world, lo, nb, dt, todo, work):  # fmt: skip
    """Each robot's pose and constants into its column of the work rows. Returns (most
    periods of one robot, most substeps of a moving one, whether any has floor noise)."""
    most = 0
    most_sub = 1
    any_floor = False
    for j in range(nb):
        n = lo + j
        st = world.state[n]
        for w, c in _POSE:
            work[w, j] = st[c]
        _load_constants(world.fp[n], world.ip[n], dt, todo[n], work, j)
        most = max(most, todo[n])
        if todo[n] > 0:
            most_sub = max(most_sub, world.ip[n, L.I_SUBSTEPS])
            any_floor |= world.fp[n, L.P_SIG_FLOOR] > 0.0
    return most, most_sub, any_floor


@njit(cache=True, inline="always")
def _load_constants(p, q, dt, todo_n, work, j):  # fmt: skip
    """A robot's constants of this call (from its parameter rows p, q) into work column j."""
    substeps = q[L.I_SUBSTEPS]
    h = dt / substeps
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
    work[W_TODO, j] = todo_n
    work[W_LIM_L, j] = p[L.P_V_MAX] / p[L.P_SCALE]
    work[W_LIM_A, j] = p[L.P_W_MAX] / p[L.P_SCALE]
    work[W_ALPHA_D, j] = dt / (p[L.P_DTAU] + dt)
    error_smoothing = q[L.I_SMOOTH] == L.SMOOTH_ERROR
    work[W_HALF_L, j] = p[L.P_HALF_L] if error_smoothing else 0.0
    work[W_HALF_A, j] = p[L.P_HALF_A] if error_smoothing else 0.0
    work[W_HEAD, j] = p[L.P_HEAD_VMIN] * dt


@njit(cache=True, inline="always")
def _reference(world, n, j, s, dt, todo_n, work, track):  # fmt: skip
    """The reference point of robot n at its period s of this call: the UAV's ground
    projection plus the formation offset. The UAV's track is evaluated a block of periods
    ahead (into track[:, j]), since a loop of them vectorises."""
    q = world.ip[n]
    p = world.fp[n]
    b = s & (TRACK_BLOCK - 1)  # (a power of two)
    if b == 0:
        flight = Recorded(world.tbl_t, world.tbl_x, world.tbl_y, q[L.I_TBL_START],
                          q[L.I_TBL_LEN])  # fmt: skip
        target_track(q[L.I_TGT_KIND], p[L.P_TGT0 : L.P_TGT0 + L.N_TGT], flight,
                     world.clock[n] + s, min(TRACK_BLOCK, todo_n - s), dt, track[0, j],
                     track[1, j])  # fmt: skip
    work[W_TX, j] = track[0, j, b] + p[L.P_OFF_X]
    work[W_TY, j] = track[1, j, b] + p[L.P_OFF_Y]


@njit(cache=True, inline="always")
def _measure(world, n, j, k, work):  # fmt: skip
    """Motion capture at period k: both poses sampled every meas_every periods, with noise;
    held between samples."""
    q = world.ip[n]
    p = world.fp[n]
    meas_every = q[L.I_MEAS_EVERY]
    measure = True
    if meas_every > 1:  # (an integer division costs more than the rest of a step)
        measure = k % meas_every == 0
    if measure:
        mx = work[W_X, j]
        my = work[W_Y, j]
        myaw = work[W_YAW, j]
        mtx = work[W_TX, j]
        mty = work[W_TY, j]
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


@njit(cache=True, inline="always")
def _errors(work, nb):  # fmt: skip
    """Tracking errors, eq. (6)-(11), from the measured poses: no branch, every robot of the
    chunk at once."""
    for j in range(nb):
        xe = work[W_MTX, j] - work[W_MX, j]
        ye = work[W_MTY, j] - work[W_MY, j]
        work[W_EL, j] = math.sqrt(xe * xe + ye * ye)
        work[W_EA, j] = wrap_difference(fm.atan2(ye, xe) - work[W_MYAW, j])


@njit(cache=True, inline="always")
def wrap_difference(a: float) -> float:
    """Wrap a difference of two angles of [-pi, pi] to (-pi, pi], without branches."""
    a = a - TWO_PI if a > math.pi else a
    return a + TWO_PI if a <= -math.pi else a


@njit(cache=True, inline="always")
def _floor(world, lo, nb, s, sub, todo, work):  # fmt: skip
    """Floor unevenness: each wheel's ground speed off by a random relative error, per
    substep (robots without it keep factors of 1)."""
    for j in range(nb):
        n = lo + j
        sig_floor = world.fp[n, L.P_SIG_FLOOR]
        if s < todo[n] and sub < world.ip[n, L.I_SUBSTEPS] and sig_floor > 0.0:
            n1, n2 = normal_pair(world.ip[n, L.I_SEED], world.clock[n] + s,
                                 STREAM_FLOOR + 2 * sub)  # fmt: skip
            work[W_FR, j] = 1.0 + sig_floor * n1
            work[W_FL, j] = 1.0 + sig_floor * n2


@njit(cache=True, inline="always")
def _drive(work, nb, s, sub):  # fmt: skip
    """One substep of the wheel loop and the body, no branch: the loop moves each wheel's
    speed; the body moves along the exact arc of the twist of the mean wheel speeds over the
    substep (second order in the substep; tests measure the order). Robots past their
    periods or substeps keep their values."""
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


# --- one robot's controller ---------------------------------------------------------------


@njit(cache=True, inline="always")
def _control(world, n, j, s, dt, work, rec, scratch):  # fmt: skip
    """Robot n's controller for its period s of this call (work column j): gains, the two
    channels, the bumpless switch, the online metrics, the record, the command latency and
    the driver's wheel set points (into work)."""
    st = world.state[n]
    p = world.fp[n]
    q = world.ip[n]
    g = scratch[0:6]  # the gains in force
    cub = scratch[6:14]  # the smoothing cubics in force
    t = (world.clock[n] + s) * dt
    e_l = work[W_EL, j]
    e_a = work[W_EA, j]
    has_prev = st[L.S_HAS_PREV] > 0.5
    inside, e_a_ctl, abs_e_a = _arrival(st, p[L.P_ARRIVE], e_l, e_a)
    rule, share = _gains(world, q, p, (e_l, abs_e_a), (work[W_HALF_L, j], work[W_HALF_A, j]),
                         g, cub)  # fmt: skip
    if q[L.I_SMOOTH] == L.SMOOTH_GAIN_FILTER:
        _filter_gains(st, g, p[L.P_SW_TAU], dt)
    switched = has_prev & (rule != int(st[L.S_RULE_PREV]))
    period = Period(dt, 1.0 / dt, work[W_ALPHA_D, j])
    pose = (work[W_MX, j], work[W_MY, j], work[W_MYAW, j], work[W_MTX, j], work[W_MTY, j])
    lin, ang = _channels(st, (p, q), g, (e_l, e_a, e_a_ctl, inside), has_prev, period,
                         (work[W_LIM_L, j], work[W_LIM_A, j]), pose)  # fmt: skip
    u_l, u_a, share = _smooth(st, p, q, (switched, has_prev), g, (lin, ang, share), dt, cub)
    cfg = metrics.MetricSettings(p[L.P_TOL], p[L.P_SS_FROM], work[W_HEAD, j])
    cross, along = metrics.update(st, t, (work[W_X, j], work[W_Y, j]),
                                  (work[W_TX, j], work[W_TY, j]), (u_l, u_a), switched,
                                  cfg)  # fmt: skip
    if rec.shape[1] > 0:
        r = rec[n, s]
        _record_motion(r, work, j, t, (cross, along))
        _record_control(r, (e_l, e_a, rule, share), g, cub, lin, ang, (u_l, u_a))
        r[L.R_UL_RAW], r[L.R_UA_RAW] = _unsmoothed(world, q, rule, lin, ang)
    _remember(st, (e_l, e_a, inside), rule, lin, ang, (u_l, u_a))
    cmd_l, cmd_a = _delay(st, q[L.I_LATENCY], u_l, u_a)
    # The driver: command -> limited twist -> wheel set points.
    work[W_WRSET, j], work[W_WLSET, j] = wheel_setpoints(
        cmd_l, cmd_a, p[L.P_SCALE], p[L.P_V_MAX], p[L.P_W_MAX], p[L.P_R], p[L.P_TRACK],
        p[L.P_WHEEL_MAX],
    )  # fmt: skip


@njit(cache=True, inline="always")
def _arrival(st, arrive, e_l, e_a):  # fmt: skip
    """Inside the arrival radius the bearing is meaningless: the heading channel sees no
    error and the rule match keeps the last |e_a| measured outside it. Entered below the
    radius, left beyond twice it. Returns (inside, e_a for the channel, |e_a| for the rules)."""
    inside = st[L.S_INSIDE] > 0.5
    inside = e_l <= 2.0 * arrive if inside else e_l < arrive
    e_a_ctl = e_a
    abs_e_a = abs(e_a)
    if inside:
        e_a_ctl = 0.0
        abs_e_a = st[L.S_EA_HELD]
    else:
        st[L.S_EA_HELD] = abs_e_a
    return inside, e_a_ctl, abs_e_a


@njit(cache=True, inline="always")
def _gains(world, q, p, errors, half, g, cub):  # fmt: skip
    """The gains in force, into g[0:6] (GAIN_NAMES' order), by the controller's kind; returns
    (rule, share). errors: (e_l, |e_a|); half: the error-domain half band widths (0: none)."""
    ctrl = q[L.I_CTRL]
    if (ctrl == L.CTRL_PID) | (ctrl == L.CTRL_PURE_PURSUIT):
        return _fixed_gains(p, g, cub)
    kb = q[L.I_KB]
    rules = RuleArrays(world.kb_dthr[kb], world.kb_dabove[kb], world.kb_nd[kb],
                       world.kb_athr[kb], world.kb_aabove[kb], world.kb_na[kb],
                       world.kb_gains[kb])  # fmt: skip
    if ctrl == L.CTRL_SCHEDULED:
        return scheduled_gains(errors[0], errors[1], rules, g, cub)
    if ctrl == L.CTRL_FUZZY:
        return fuzzy_gains(errors[0], errors[1], rules, (p[P_FZ_OVERLAP_L], p[P_FZ_OVERLAP_A]),
                           int(p[P_FZ_TNORM]), g, cub)  # fmt: skip
    return blend_gains(errors[0], errors[1], rules, half[0], half[1], g, cub)


@njit(cache=True, inline="always")
def _fixed_gains(p, g, cub):  # fmt: skip
    """The traditional PID: its own six gains, one rule, no cubic (pure pursuit: zeros)."""
    for i in range(6):
        g[i] = p[L.P_GAIN0 + i]
    for i in range(8):
        cub[i] = 0.0
    return 0, 1.0


@njit(cache=True, inline="always")
def _filter_gains(st, g, tau, dt):  # fmt: skip
    """`filter` smoothing: the six gains in g through a first-order filter of time constant
    tau [s], g_f <- g_f + (1 - exp(-dt / tau)) (g - g_f), exact for gains held over a
    period; the first period starts the filter at the gains of the first rule."""
    if st[L.S_SW_GF_ON] > 0.5:
        a = 1.0 - math.exp(-dt / tau)
        for i in range(6):
            f = st[L.S_SW_GF0 + i]
            f += a * (g[i] - f)
            st[L.S_SW_GF0 + i] = f
            g[i] = f
    else:
        for i in range(6):
            st[L.S_SW_GF0 + i] = g[i]
        st[L.S_SW_GF_ON] = 1.0


@njit(cache=True, inline="always")
def _channels(st, params, g, errors, has_prev, period, limits, pose):  # fmt: skip
    """The two channels' period by the controller's form: pure pursuit's arc (sim.pursuit;
    pose: the measured robot (x, y, yaw) and reference (x, y)), or the PID of eq. (13), (14),
    in velocity form under `velocity` smoothing, its integrals re-initialised at a change of
    gains under `bumpless`. params: the robot's parameter rows (float p, integer q)."""
    p, q = params
    if q[L.I_CTRL] == L.CTRL_PURE_PURSUIT:
        return pursuit_channels(st, p, (errors[0], errors[1]), pose, limits)
    mode = q[L.I_SMOOTH]
    if mode == L.SMOOTH_VELOCITY:
        return _velocity_channels(st, g, errors, has_prev, period, limits)
    if mode == L.SMOOTH_BUMPLESS:
        _bumpless_integrals(st, g, has_prev)
    return _pid_channels(st, g, errors, has_prev, period, limits)


@njit(cache=True, inline="always")
def _velocity_channels(st, g, errors, has_prev, period, limits):  # fmt: skip
    """`velocity` smoothing: both channels in velocity form (sim.pid.velocity_step) from the
    previous commands and filtered derivatives. Inside the arrival radius the heading's error
    and its change are 0: the heading command holds (its derivative part decays)."""
    e_l, e_a, e_a_ctl, inside = errors
    de_l = e_l - st[L.S_EL_PREV]
    de_a = 0.0 if inside else wrap_angle(e_a - st[L.S_EA_PREV])
    lin = velocity_step(e_l, de_l, has_prev, st[L.S_UL_PREV], st[L.S_DF_L],
                        PidGains(g[3], g[4], g[5]), period, limits[0])  # fmt: skip
    ang = velocity_step(e_a_ctl, de_a, has_prev, st[L.S_UA_PREV], st[L.S_DF_A],
                        PidGains(g[0], g[1], g[2]), period, limits[1])  # fmt: skip
    return lin, ang


@njit(cache=True, inline="always")
def _bumpless_integrals(st, g, has_prev):  # fmt: skip
    """`bumpless` smoothing: when kp or kd of a channel changed since the previous period
    (a rule switch, a table swapped in), its integral is re-initialised so that the new gains
    would have given the previous output from the previous errors, i = u_prev - kp_new e_prev
    - kd_new d_prev: this period's output is then the previous one plus the error change's
    part. Keeps this period's kp, kd for the next."""
    if has_prev:
        if (g[3] != st[L.S_SW_BL_KP_L]) | (g[5] != st[L.S_SW_BL_KD_L]):
            st[L.S_INT_L] = st[L.S_UL_PREV] - g[3] * st[L.S_EL_PREV] - g[5] * st[L.S_DF_L]
        if (g[0] != st[L.S_SW_BL_KP_A]) | (g[2] != st[L.S_SW_BL_KD_A]):
            e_prev = 0.0 if st[L.S_INSIDE] > 0.5 else st[L.S_EA_PREV]
            st[L.S_INT_A] = st[L.S_UA_PREV] - g[0] * e_prev - g[2] * st[L.S_DF_A]
    st[L.S_SW_BL_KP_L] = g[3]
    st[L.S_SW_BL_KD_L] = g[5]
    st[L.S_SW_BL_KP_A] = g[0]
    st[L.S_SW_BL_KD_A] = g[2]


@njit(cache=True, inline="always")
def _pid_channels(st, g, errors, has_prev, period, limits):  # fmt: skip
    """The linear channel on e_l and the angular one on e_a (wrapped differences), from the
    integral and filtered derivative in the state row st. errors: (e_l, e_a, e_a for the
    channel, inside the arrival radius); limits: (linear, angular). Returns (lin, ang)."""
    e_l, e_a, e_a_ctl, inside = errors
    de_l = e_l - st[L.S_EL_PREV]
    de_a = 0.0 if inside else wrap_angle(e_a - st[L.S_EA_PREV])
    lin = pid_step(e_l, de_l, has_prev, st[L.S_INT_L], st[L.S_DF_L], PidGains(g[3], g[4], g[5]),
                   period, limits[0])  # fmt: skip
    ang = pid_step(e_a_ctl, de_a, has_prev, st[L.S_INT_A], st[L.S_DF_A],
                   PidGains(g[0], g[1], g[2]), period, limits[1])  # fmt: skip
    return lin, ang


@njit(cache=True, inline="always")
def _smooth(st, p, q, flags, g, out, dt, cub):  # fmt: skip
    """The bumpless switch on the output, by the smoothing mode: the time-domain transition,
    the rate limit, or the channels' outputs as they are. flags: (switched, has_prev); out:
    (lin, ang, share). Returns (u_l, u_a, share)."""
    lin, ang, share = out
    mode = q[L.I_SMOOTH]
    if mode == L.SMOOTH_TIME:
        return _time_transition(st, p[L.P_WINDOW], flags, g, (lin, ang), dt, cub)
    if mode == L.SMOOTH_RATE:
        u_l = _rate_limit(lin.u, st[L.S_UL_PREV], p[L.P_SW_RATE_L] * dt)
        u_a = _rate_limit(ang.u, st[L.S_UA_PREV], p[L.P_SW_RATE_A] * dt)
        return u_l, u_a, share
    return lin.u, ang.u, share


@njit(cache=True, inline="always")
def _rate_limit(u, u_prev, most):  # fmt: skip
    """`rate` smoothing: the command u moved from the previous one (0 at rest, before the
    first period) by at most `most` (the rate limit times dt); u itself when within it."""
    du = u - u_prev
    if du > most:
        return u_prev + most
    if du < -most:
        return u_prev - most
    return u  # (exactly: u_prev + du may differ from u in its last bit)


@njit(cache=True, inline="always")
def _time_transition(st, window, flags, g, channels, dt, cub):  # fmt: skip
    """Time-domain smoothing (sim.expert.time_smooth) on the transition kept in the state
    row. A change of the gains in force starts a transition: a rule switch, or the same rule
    of a knowledge base swapped in between two steps; the gains of the previous period are
    kept in the state row, so the table may change shape in between."""
    switched, has_prev = flags
    lin, ang = channels
    old = OldGains(st[L.S_PG_KP_L], st[L.S_PG_KD_L], st[L.S_PG_KP_A], st[L.S_PG_KD_A])
    changed = (g[3] != old.kp_l) | (g[5] != old.kd_l) | (g[0] != old.kp_a) | (g[2] != old.kd_a)
    regain = switched | (has_prev & changed)
    tr = Transition(st[L.S_TS_L], st[L.S_TS_A], st[L.S_TS_AGE])
    u_l, u_a, tr, share = time_smooth(regain, has_prev, old, lin, ang, tr, (window, dt), cub)
    st[L.S_TS_L] = tr.offset_l
    st[L.S_TS_A] = tr.offset_a
    st[L.S_TS_AGE] = tr.age_s
    st[L.S_PG_KP_L] = g[3]
    st[L.S_PG_KD_L] = g[5]
    st[L.S_PG_KP_A] = g[0]
    st[L.S_PG_KD_A] = g[2]
    return u_l, u_a, share


@njit(cache=True, inline="always")
def _unsmoothed(world, q, rule, lin, ang):  # fmt: skip
    """The commands as they would be without smoothing: with error-domain smoothing the hard
    rule's own gains on the same PID state; otherwise the channels' outputs (before a
    time-domain transition)."""
    if q[L.I_SMOOTH] != L.SMOOTH_ERROR:
        return lin.u, ang.u
    kb = q[L.I_KB]
    na = world.kb_na[kb]
    hg = world.kb_gains[kb, rule // (na + 1), rule % (na + 1)]
    raw_l = min(max(hg[3] * lin.e + lin.i + hg[5] * lin.dfilt, -lin.limit), lin.limit)
    raw_a = min(max(hg[0] * ang.e + ang.i + hg[2] * ang.dfilt, -ang.limit), ang.limit)
    return raw_l, raw_a


@njit(cache=True, inline="always")
def _record_motion(r, work, j, t, deviation):  # fmt: skip
    """The record's time, poses, wheels, twist and (cross-track, along-track) deviation."""
    wr = work[W_WR, j]
    wl = work[W_WL, j]
    r[L.R_T] = t
    r[L.R_X] = work[W_X, j]
    r[L.R_Y] = work[W_Y, j]
    r[L.R_YAW] = work[W_YAW, j]
    r[L.R_TX] = work[W_TX, j]
    r[L.R_TY] = work[W_TY, j]
    r[L.R_V] = work[W_HALFR, j] * (wr + wl)
    r[L.R_OMEGA] = work[W_ROT, j] * (wr - wl)
    r[L.R_WR] = wr
    r[L.R_WL] = wl
    r[L.R_CROSS] = deviation[0]
    r[L.R_ALONG] = deviation[1]


@njit(cache=True, inline="always")
def _record_control(r, matched, g, cub, lin, ang, u):  # fmt: skip
    """The record's errors, rule, gains, cubics, the channels' terms and the commands.
    matched: (e_l, e_a, rule, share); u: the commands (u_l, u_a)."""
    r[L.R_EL] = matched[0]
    r[L.R_EA] = matched[1]
    r[L.R_RULE] = matched[2]
    r[L.R_SHARE] = matched[3]
    for i in range(6):
        r[L.R_GAIN0 + i] = g[i]
    for i in range(8):
        r[L.R_CUBIC0 + i] = cub[i]
    r[L.R_UL] = u[0]
    r[L.R_UA] = u[1]
    r[L.R_TERM0] = lin.p
    r[L.R_TERM0 + 1] = lin.i
    r[L.R_TERM0 + 2] = lin.d
    r[L.R_TERM0 + 3] = ang.p
    r[L.R_TERM0 + 4] = ang.i
    r[L.R_TERM0 + 5] = ang.d


@njit(cache=True, inline="always")
def _remember(st, errors, rule, lin, ang, u):  # fmt: skip
    """What the next period reads: the channels' integrals and filtered derivatives, the
    errors (e_a only outside the arrival radius), the rule and the commands (u_l, u_a)."""
    e_l, e_a, inside = errors
    st[L.S_INT_L] = lin.i
    st[L.S_INT_A] = ang.i
    st[L.S_DF_L] = lin.dfilt
    st[L.S_DF_A] = ang.dfilt
    st[L.S_EL_PREV] = e_l
    if not inside:
        st[L.S_EA_PREV] = e_a
    st[L.S_INSIDE] = 1.0 if inside else 0.0
    st[L.S_HAS_PREV] = 1.0
    st[L.S_RULE_PREV] = rule
    st[L.S_UL_PREV] = u[0]
    st[L.S_UA_PREV] = u[1]


@njit(cache=True, inline="always")
def _delay(st, latency, u_l, u_a):  # fmt: skip
    """Wi-Fi latency: the commands reach the driver `latency` periods later (a ring buffer in
    the state row). Returns the commands that reach it now."""
    if latency == 0:
        return u_l, u_a
    head = int(st[L.S_LAT_HEAD])
    slot = L.S_LAT_BUF + 2 * head
    cmd_l = st[slot]
    cmd_a = st[slot + 1]
    st[slot] = u_l
    st[slot + 1] = u_a
    st[L.S_LAT_HEAD] = (head + 1) % latency
    return cmd_l, cmd_a


# --- entry points -------------------------------------------------------------------------

_advance_range_jit = njit(cache=True, nogil=True, _nrt=False, error_model="numpy")(  # type: ignore[call-overload]
    _advance_range
)


@njit(cache=True, nogil=True)
def advance_serial(dt, todo, rec, *world):  # fmt: skip
    """Every robot, on one core, a chunk of CHUNK_ROBOTS after the other. world: the fields of
    a `World`, in order (passed unpacked: numba types a tuple of arrays on every call, several
    microseconds a tick)."""
    w = World(*world)
    n = w.state.shape[0]
    space = (np.empty(SCRATCH), np.empty((N_WORK, CHUNK_ROBOTS)),
             np.empty((2, CHUNK_ROBOTS, TRACK_BLOCK)))  # fmt: skip
    for lo in range(0, n, CHUNK_ROBOTS):
        _advance_range_jit(lo, min(lo + CHUNK_ROBOTS, n), w, dt, todo, rec, space)


@njit(cache=True, nogil=True, parallel=True)
def advance_parallel(dt, todo, rec, *world):  # fmt: skip
    """Every robot, chunks of CHUNK_ROBOTS spread over the cores. The loop body is the serial
    build of the same function: numba's parallel outlining optimises a loop body less well."""
    w = World(*world)
    n = w.state.shape[0]
    n_chunks = (n + CHUNK_ROBOTS - 1) // CHUNK_ROBOTS
    scratch = np.empty((n_chunks, SCRATCH))
    work = np.empty((n_chunks, N_WORK, CHUNK_ROBOTS))
    track = np.empty((n_chunks, 2, CHUNK_ROBOTS, TRACK_BLOCK))
    for c in prange(n_chunks):
        lo = c * CHUNK_ROBOTS
        hi = min(lo + CHUNK_ROBOTS, n)
        _advance_range_jit(lo, hi, w, dt, todo, rec, (scratch[c], work[c], track[c]))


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
