"""The paper's four metrics, and the control-output measures, computed online.

The paper does not define its metrics; these are the definitions used here (docs/metrics.md
explains them with figures). All are measured on the true pose of the UGV (not the noisy
measurement) against the reference point q_r: the UAV's ground projection plus the formation
offset. The UAV's *forward axis* is the line through q_r along the UAV's direction of travel:
the direction of q_r's motion over the last control period, updated while q_r moves faster
than `heading_speed_min_m_s`, held while it hovers, and the UGV's start heading until q_r first
moves. Per control period, with d = q_0 - q_r (UGV minus reference):

- cross-track deviation c = |d x h|: the distance between the forward axes of the two vehicles.
- along-track lead a = d . h: how far the UGV is ahead of the UAV along its travel.
- distance e = |d|.

Then, over the run (every control period counts once):

- average_deviation_m (the paper's "historical average deviation"): mean of c over the run.
- overshoot_m: the overshoot of the cross-track response, as of a step response: the UGV
  starts on one side of the UAV's track and should close onto it; overshoot is how far its
  path crosses over to the other side (the "long route" of the paper's Fig. 7 swings across
  the track; Fig. 9's expert PID reduces it). With signed deviation s = d x h and s_0 its value
  when the UAV first moves: max(0, max of -sign(s_0) s); if the UGV is then on the track
  (|s_0| <= tolerance_m), or the UAV never moves, the largest c.
- steady_state_deviation_m: mean of c over the steady-state window, the last
  `steady_window_s` seconds of the run.
- time_cost_s: the time at which e enters the tolerance band |e| <= tolerance_m for the last
  time (and then stays in it to the end); null if the run ends outside the band.
- max_control_jump: the largest change of each command between two consecutive control
  periods, in command units ({"linear": .., "angular": ..}).
- max_switch_jump: the same, over the control periods in which the rule in force changed
  (for error-domain smoothing the dominant rule, which is the hard match): the jump at rule
  switches that the paper's smoothing is about ({"linear": .., "angular": ..}; 0 without switches).
- rule_switches: how often the rule matched in the knowledge base changed between periods.

Extra: peak_deviation_m (max of c), max_lead_m (max(0, max of a): how far the UGV ever got
ahead of the UAV along its travel), final_distance_m (mean of e over the steady-state window),
average_distance_m (mean of e), path_length_m (distance the UGV's centre travelled).
Memory is a fixed number of accumulators per robot, whatever the number of steps.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np
from numba import njit

from sim import layout as L
from sim import params as P


@dataclass(frozen=True)
class MetricParams:
    """What the metrics are measured with; defaults, units and bounds: sim.params."""

    tolerance_m: float = P.TOLERANCE.default
    steady_window_s: float = P.STEADY_WINDOW.default
    heading_speed_min_m_s: float = P.HEADING_SPEED_MIN.default

    def validate(self) -> None:
        """Raise ParameterError naming the first field outside its bounds."""
        P.TOLERANCE.check(self.tolerance_m)
        P.STEADY_WINDOW.check(self.steady_window_s)
        P.HEADING_SPEED_MIN.check(self.heading_speed_min_m_s)


@dataclass(frozen=True)
class Metrics:
    average_deviation_m: float
    overshoot_m: float
    steady_state_deviation_m: float | None
    time_cost_s: float | None
    max_control_jump: dict[str, float]
    max_switch_jump: dict[str, float]
    rule_switches: int
    peak_deviation_m: float
    max_lead_m: float
    final_distance_m: float | None
    average_distance_m: float
    path_length_m: float
    duration_s: float

    def to_dict(self) -> dict[str, object]:
        return asdict(self)


def finalize(state_row: np.ndarray, dt: float, t0: float = 0.0) -> Metrics:
    """Turn one robot's online accumulators (a row of the kernel's state) into Metrics."""
    n = state_row[L.S_N]
    if n < 1:
        raise ValueError("no control period has run yet")
    t_last = t0 + (n - 1.0) * dt
    n_ss = state_row[L.S_N_SS]
    last_out = state_row[L.S_LAST_OUT_T]
    if last_out < 0.0:
        time_cost: float | None = 0.0
    elif last_out >= t_last - 0.5 * dt:
        time_cost = None
    else:
        time_cost = float(last_out + dt - t0)
    return Metrics(
        average_deviation_m=float(state_row[L.S_SUM_CROSS] / n),
        overshoot_m=float(
            state_row[L.S_MAX_CROSS] if state_row[L.S_SIDE0] == 2.0 else state_row[L.S_MAX_OVER]
        ),
        steady_state_deviation_m=float(state_row[L.S_SUM_SS_CROSS] / n_ss) if n_ss else None,
        time_cost_s=time_cost,
        max_control_jump={
            "linear": float(state_row[L.S_MAX_JUMP_L]),
            "angular": float(state_row[L.S_MAX_JUMP_A]),
        },
        max_switch_jump={
            "linear": float(state_row[L.S_MAX_SW_JUMP_L]),
            "angular": float(state_row[L.S_MAX_SW_JUMP_A]),
        },
        rule_switches=int(state_row[L.S_SWITCHES]),
        peak_deviation_m=float(state_row[L.S_MAX_CROSS]),
        max_lead_m=float(state_row[L.S_MAX_ALONG]),
        final_distance_m=float(state_row[L.S_SUM_SS_DIST] / n_ss) if n_ss else None,
        average_distance_m=float(state_row[L.S_SUM_DIST] / n),
        path_length_m=float(state_row[L.S_PATH]),
        duration_s=float(n * dt),
    )


METRIC_COLUMNS = (
    "average_deviation_m", "overshoot_m", "steady_state_deviation_m", "time_cost_s",
    "max_control_jump_linear", "max_control_jump_angular", "max_switch_jump_linear",
    "max_switch_jump_angular", "rule_switches", "peak_deviation_m", "max_lead_m",
    "final_distance_m", "average_distance_m", "path_length_m", "duration_s",
)  # fmt: skip
"""Columns of `finalize_array`: the Metrics fields, the jump dicts flattened; None is NaN."""


def finalize_array(state: np.ndarray, dt: float) -> np.ndarray:
    """`finalize` for many robots at once: state [N, N_STATE] -> [N, len(METRIC_COLUMNS)]."""
    n = state[:, L.S_N]
    if np.any(n < 1):
        raise ValueError("no control period has run yet for some robot")
    t_last = (n - 1.0) * dt
    n_ss = state[:, L.S_N_SS]
    last_out = state[:, L.S_LAST_OUT_T]
    time_cost = np.where(last_out < 0.0, 0.0, last_out + dt)
    time_cost[last_out >= t_last - 0.5 * dt] = np.nan
    with np.errstate(invalid="ignore", divide="ignore"):
        ss = np.where(n_ss > 0, state[:, L.S_SUM_SS_CROSS] / n_ss, np.nan)
        final = np.where(n_ss > 0, state[:, L.S_SUM_SS_DIST] / n_ss, np.nan)
    over = np.where(state[:, L.S_SIDE0] == 2.0, state[:, L.S_MAX_CROSS], state[:, L.S_MAX_OVER])
    cols = (state[:, L.S_SUM_CROSS] / n, over, ss, time_cost, state[:, L.S_MAX_JUMP_L],
            state[:, L.S_MAX_JUMP_A], state[:, L.S_MAX_SW_JUMP_L], state[:, L.S_MAX_SW_JUMP_A],
            state[:, L.S_SWITCHES], state[:, L.S_MAX_CROSS], state[:, L.S_MAX_ALONG], final,
            state[:, L.S_SUM_DIST] / n, state[:, L.S_PATH], n * dt)  # fmt: skip
    return np.column_stack(cols)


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


def initial(row: np.ndarray, yaw0_rad: float) -> None:
    """Clear one state row's accumulators; the UAV's forward axis starts as the UGV's heading."""
    row[L.M_FIRST : L.M_FIRST + L.M_COUNT] = 0.0
    row[L.S_HX] = math.cos(yaw0_rad)
    row[L.S_HY] = math.sin(yaw0_rad)
    row[L.S_LAST_OUT_T] = -1.0
    row[L.S_SIDE0] = 2.0
    row[L.S_PATH] = 0.0


@njit(cache=True)
def _evaluate(row, t, x, y, tx, ty, u_l, u_a, rule, tol, ss_from, head_step):  # fmt: skip
    m = load(row)
    path = 0.0
    for k in range(t.shape[0]):
        has_prev = k > 0
        j = k - 1 if has_prev else 0
        switched = has_prev & (rule[k] != rule[j])
        m, _c, _a = update(m, t[k], x[k], y[k], tx[k], ty[k], u_l[k], u_a[k], u_l[j], u_a[j],
                           switched, has_prev, tol, ss_from, head_step)  # fmt: skip
        if has_prev:
            path += math.sqrt((x[k] - x[j]) ** 2 + (y[k] - y[j]) ** 2)
    store(row, m)
    row[L.S_PATH] = path


def evaluate_trace(
    t: np.ndarray,
    x: np.ndarray,
    y: np.ndarray,
    target_x: np.ndarray,
    target_y: np.ndarray,
    u_linear: np.ndarray,
    u_angular: np.ndarray,
    rule: np.ndarray,
    yaw0_rad: float = 0.0,
    params: MetricParams | None = None,
) -> Metrics:
    """The metrics of a recorded or synthetic trace, by the same update the kernel runs.

    Arrays of one control period per entry, equally spaced in t; path length is the polyline's.
    """
    params = params or MetricParams()
    params.validate()
    arrays = [np.ascontiguousarray(a, dtype=np.float64)
              for a in (t, x, y, target_x, target_y, u_linear, u_angular)]  # fmt: skip
    n = len(arrays[0])
    if n < 1 or any(len(a) != n for a in arrays) or len(rule) != n:
        raise ValueError("trace columns must be non-empty and of one length")
    dt = float(arrays[0][1] - arrays[0][0]) if n > 1 else 1.0
    row = np.zeros(L.N_STATE)
    initial(row, yaw0_rad)
    ss_from = float(arrays[0][0]) + n * dt - params.steady_window_s - 1e-9
    t_, x_, y_, tx_, ty_, ul_, ua_ = arrays
    _evaluate(row, t_, x_, y_, tx_, ty_, ul_, ua_, np.ascontiguousarray(rule, dtype=np.int64),
              params.tolerance_m, ss_from, params.heading_speed_min_m_s * dt)  # fmt: skip
    return finalize(row, dt, t0=float(arrays[0][0]))
