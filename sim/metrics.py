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
from collections.abc import Mapping
from dataclasses import asdict, dataclass
from typing import NamedTuple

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


class MetricSettings(NamedTuple):
    """What the online metrics read besides the trace: the settling tolerance [m], the start
    of the steady-state window [s], and the distance the reference point must move in one
    control period for its forward axis to follow [m] (heading_speed_min_m_s * dt)."""

    tolerance_m: float
    steady_from_s: float
    heading_step_m: float


@njit(cache=True, inline="always")
def update(acc, t, pos, ref, command, switched, cfg):  # fmt: skip
    """One control period of the online metrics, updating the accumulators in place.

    acc: a row of the kernel's state (the accumulators at S_HX.., the previous commands at
    S_UL_PREV/S_UA_PREV, S_HAS_PREV whether a period ran before); pos (x, y): the UGV's true
    position, ref (tx, ty): the reference point, at time t [s]; command (u_l, u_a): this
    period's commands; switched: the rule in force changed at this period; cfg: a
    MetricSettings. Returns (cross-track deviation, along-track lead)."""
    x, y = pos
    tx, ty = ref
    moved = _follow_forward_axis(acc, tx, ty, cfg.heading_step_m)
    rx = x - tx
    ry = y - ty
    hx = acc[L.S_HX]
    hy = acc[L.S_HY]
    along = rx * hx + ry * hy
    side = rx * hy - ry * hx  # signed cross-track deviation
    cross = abs(side)
    dist = math.sqrt(rx * rx + ry * ry)
    _overshoot(acc, side, cross, moved, cfg.tolerance_m)
    if t >= cfg.steady_from_s:
        acc[L.S_N_SS] += 1.0
        acc[L.S_SUM_SS_CROSS] += cross
        acc[L.S_SUM_SS_DIST] += dist
    if dist > cfg.tolerance_m:
        acc[L.S_LAST_OUT_T] = t
    if acc[L.S_HAS_PREV] > 0.5:
        _jumps(acc, command, switched)
    acc[L.S_SUM_CROSS] += cross
    acc[L.S_N] += 1.0
    acc[L.S_MAX_ALONG] = max(acc[L.S_MAX_ALONG], along)
    acc[L.S_MAX_CROSS] = max(acc[L.S_MAX_CROSS], cross)
    acc[L.S_SUM_DIST] += dist
    return cross, along


@njit(cache=True, inline="always")
def _follow_forward_axis(acc, tx, ty, step):  # fmt: skip
    """The UAV's forward axis follows the reference point's motion over the last period when
    it moved more than `step` [m]; returns whether it did. Remembers the point."""
    moved = False
    if acc[L.S_N] > 0.0:
        mdx = tx - acc[L.S_PTX]
        mdy = ty - acc[L.S_PTY]
        md = math.sqrt(mdx * mdx + mdy * mdy)
        if md > step:
            inv = 1.0 / md
            acc[L.S_HX] = mdx * inv
            acc[L.S_HY] = mdy * inv
            moved = True
    acc[L.S_PTX] = tx
    acc[L.S_PTY] = ty
    return moved


@njit(cache=True, inline="always")
def _overshoot(acc, side, cross, moved, tol):  # fmt: skip
    """The side of the track taken when the UAV first moves (2: not yet; 0: on the track,
    within tol), and the largest crossing to the other side since (the largest c if on it)."""
    side0 = acc[L.S_SIDE0]
    if moved & (side0 == 2.0):  # the side is taken once the UAV's track is known
        side0 = 0.0
        if cross > tol:
            side0 = 1.0 if side > 0.0 else -1.0
        acc[L.S_SIDE0] = side0
    over = 0.0  # until the UAV moves; finalize() falls back on the peak if it never does
    if side0 != 2.0:
        over = cross if side0 == 0.0 else -side0 * side
    acc[L.S_MAX_OVER] = max(acc[L.S_MAX_OVER], over)


@njit(cache=True, inline="always")
def _jumps(acc, command, switched):  # fmt: skip
    """The commands' changes since the previous period: the largest of all, and the largest
    in periods where the rule changed (counted)."""
    u_l, u_a = command
    dl = abs(u_l - acc[L.S_UL_PREV])
    da = abs(u_a - acc[L.S_UA_PREV])
    acc[L.S_MAX_JUMP_L] = max(acc[L.S_MAX_JUMP_L], dl)
    acc[L.S_MAX_JUMP_A] = max(acc[L.S_MAX_JUMP_A], da)
    if switched:
        acc[L.S_SWITCHES] += 1.0
        acc[L.S_MAX_SW_JUMP_L] = max(acc[L.S_MAX_SW_JUMP_L], dl)
        acc[L.S_MAX_SW_JUMP_A] = max(acc[L.S_MAX_SW_JUMP_A], da)


def initial(row: np.ndarray, yaw0_rad: float) -> None:
    """Clear one state row's accumulators; the UAV's forward axis starts as the UGV's heading."""
    row[L.M_FIRST : L.M_FIRST + L.M_COUNT] = 0.0
    row[L.S_HX] = math.cos(yaw0_rad)
    row[L.S_HY] = math.sin(yaw0_rad)
    row[L.S_LAST_OUT_T] = -1.0
    row[L.S_SIDE0] = 2.0
    row[L.S_PATH] = 0.0


@njit(cache=True)
def _evaluate(row, cols, rule, cfg):  # fmt: skip
    """update() over a trace: cols (t, x, y, target x, target y, u_linear, u_angular)."""
    t, x, y, tx, ty, u_l, u_a = cols
    path = 0.0
    for k in range(t.shape[0]):
        j = k - 1 if k > 0 else 0
        switched = (k > 0) & (rule[k] != rule[j])
        update(row, t[k], (x[k], y[k]), (tx[k], ty[k]), (u_l[k], u_a[k]), switched, cfg)
        row[L.S_HAS_PREV] = 1.0
        row[L.S_UL_PREV] = u_l[k]
        row[L.S_UA_PREV] = u_a[k]
        if k > 0:
            path += math.sqrt((x[k] - x[j]) ** 2 + (y[k] - y[j]) ** 2)
    row[L.S_PATH] = path


TRACE_COLUMNS = ("t", "x", "y", "target_x", "target_y", "u_linear", "u_angular")
"""The columns of a trace the metrics read (names of sim.layout.REC_FIELDS), and "rule"."""


def evaluate_trace(
    columns: Mapping[str, np.ndarray], yaw0_rad: float = 0.0, params: MetricParams | None = None
) -> Metrics:
    """The metrics of a recorded or synthetic trace, by the same update the kernel runs.

    columns: arrays of one control period per entry, equally spaced in t, named as a
    `Trace`'s columns: TRACE_COLUMNS and "rule". Path length is the polyline's.
    """
    params = params or MetricParams()
    params.validate()
    arrays = tuple(np.ascontiguousarray(columns[name], dtype=np.float64)
                   for name in TRACE_COLUMNS)  # fmt: skip
    rule = np.ascontiguousarray(columns["rule"], dtype=np.int64)
    n = len(arrays[0])
    if n < 1 or any(len(a) != n for a in arrays) or len(rule) != n:
        raise ValueError("trace columns must be non-empty and of one length")
    t = arrays[0]
    dt = float(t[1] - t[0]) if n > 1 else 1.0
    row = np.zeros(L.N_STATE)
    initial(row, yaw0_rad)
    ss_from = float(t[0]) + n * dt - params.steady_window_s - 1e-9
    cfg = MetricSettings(params.tolerance_m, ss_from, params.heading_speed_min_m_s * dt)
    _evaluate(row, arrays, rule, cfg)
    return finalize(row, dt, t0=float(t[0]))
