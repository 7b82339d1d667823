"""Each metric on a synthetic trace whose answer is known by hand (definitions: sim/metrics.py,
docs/metrics.md), and the kernel's online metrics against the same definitions on its trace."""

import numpy as np
import pytest

import kb
from sim import controllers as C
from sim import target
from sim.engine import Case, simulate
from sim.metrics import MetricParams, evaluate_trace

DT = 0.1


def trace(n, x, y, tx, ty, u_l=None, u_a=None, rule=None, **kw):
    t = np.arange(n) * DT
    zeros = np.zeros(n)
    columns = {
        "t": t, "x": np.broadcast_to(x, n), "y": np.broadcast_to(y, n),
        "target_x": np.broadcast_to(tx, n), "target_y": np.broadcast_to(ty, n),
        "u_linear": zeros if u_l is None else u_l, "u_angular": zeros if u_a is None else u_a,
        "rule": np.zeros(n, dtype=int) if rule is None else rule,
    }  # fmt: skip
    return evaluate_trace(columns, **kw)


def test_following_beside_the_track_at_a_constant_offset():
    # The UAV flies along +x at 1 m/s; the UGV follows 0.5 m behind and 0.4 m to its left.
    n = 100
    t = np.arange(n) * DT
    m = trace(n, t - 0.5, 0.4, t, 0.0)
    assert m.average_deviation_m == pytest.approx(0.4)
    assert m.peak_deviation_m == pytest.approx(0.4)
    assert m.overshoot_m == 0.0  # it never crosses to the other side of the track
    assert m.max_lead_m == 0.0  # nor gets ahead
    assert m.steady_state_deviation_m == pytest.approx(0.4)
    assert m.final_distance_m == pytest.approx(np.hypot(0.5, 0.4))
    assert m.time_cost_s is None  # always 0.64 m away: never within 0.1 m
    assert m.path_length_m == pytest.approx((n - 1) * DT)
    assert m.duration_s == pytest.approx(n * DT)


def test_overshoot_is_how_far_the_path_crosses_the_track():
    # UAV along +x; the UGV starts 0.5 m to the left, crosses to 0.3 m right, comes back.
    n = 60
    t = np.arange(n) * DT
    y = np.interp(t, [0.0, 2.0, 4.0, 5.9], [0.5, -0.3, 0.0, 0.0])
    m = trace(n, t, y, t, 0.0)
    assert m.overshoot_m == pytest.approx(0.3)
    assert m.peak_deviation_m == pytest.approx(0.5)
    assert m.average_deviation_m == pytest.approx(np.abs(y).mean())


def test_max_lead_is_how_far_the_ugv_gets_ahead_along_the_track():
    n = 50
    t = np.arange(n) * DT
    lead = np.interp(t, [0.0, 2.0, 4.9], [-1.0, 0.25, 0.0])
    m = trace(n, t + lead, 0.0, t, 0.0)
    assert m.max_lead_m == pytest.approx(0.25)
    assert m.overshoot_m == 0.0


def test_time_cost_is_when_the_distance_enters_the_band_for_good():
    # A hovering UAV at the origin; the UGV drives in from 2 m at 1 m/s and stops.
    n = 50
    t = np.arange(n) * DT
    x = np.minimum(-2.0 + t, 0.0)
    params = MetricParams(tolerance_m=0.15)
    m = trace(n, x, 0.0, 0.0, 0.0, params=params)
    assert m.time_cost_s == pytest.approx(1.9)  # first period with 2 - t <= 0.15
    # leaving the band again later moves the time cost to the last entry
    x2 = x.copy()
    x2[30:33] = 0.5
    assert trace(n, x2, 0.0, 0.0, 0.0, params=params).time_cost_s == pytest.approx(3.3)
    # ending outside the band: no time cost
    x3 = x.copy()
    x3[-1] = 0.5
    assert trace(n, x3, 0.0, 0.0, 0.0, params=params).time_cost_s is None
    # already inside from the start: zero
    assert trace(n, 0.0, 0.05, 0.0, 0.0, params=params).time_cost_s == 0.0


def test_steady_state_averages_the_last_window_only():
    n = 100  # 10 s; the window is the last 2 s
    t = np.arange(n) * DT
    y = np.where(t >= 8.0 - 1e-9, 0.02, 1.0)
    m = trace(n, t, y, t, 0.0)
    assert m.steady_state_deviation_m == pytest.approx(0.02)
    m5 = trace(n, t, y, t, 0.0, params=MetricParams(steady_window_s=5.0))
    assert m5.steady_state_deviation_m == pytest.approx((30 * 1.0 + 20 * 0.02) / 50)


def test_control_jumps_and_rule_switches():
    n = 6
    m = trace(n, 0.0, 0.0, 0.0, 0.0,
              u_l=np.array([0.0, 1.0, 1.5, 1.2, 1.2, 1.2]),
              u_a=np.array([0.0, -0.5, 0.5, 0.4, 0.4, -0.1]),
              rule=np.array([0, 0, 1, 1, 2, 1]))  # fmt: skip
    assert m.max_control_jump == {"linear": pytest.approx(1.0), "angular": pytest.approx(1.0)}
    assert m.rule_switches == 3


def test_the_switch_jump_counts_only_the_periods_where_the_rule_changed():
    # jumps of u_l: 1.0 (no switch), 0.5 (switch 0->1), 0.3, 0 (1->2), 0 (2->1)
    # jumps of u_a: 0.9 (no switch), 0.4 (switch), 0.9, 0 (switch), 0.2 (switch)
    m = trace(6, 0.0, 0.0, 0.0, 0.0,
              u_l=np.array([0.0, 1.0, 1.5, 1.2, 1.2, 1.2]),
              u_a=np.array([0.0, -0.9, -0.5, 0.4, 0.4, 0.2]),
              rule=np.array([0, 0, 1, 1, 2, 1]))  # fmt: skip
    assert m.max_switch_jump == {"linear": pytest.approx(0.5), "angular": pytest.approx(0.4)}
    assert m.max_control_jump == {"linear": pytest.approx(1.0), "angular": pytest.approx(0.9)}
    # no switch at all: no switch jump, whatever the commands do
    calm = trace(4, 0.0, 0.0, 0.0, 0.0, u_l=np.array([0.0, 2.0, -2.0, 0.0]))
    assert calm.max_switch_jump == {"linear": 0.0, "angular": 0.0}
    assert calm.max_control_jump["linear"] == pytest.approx(4.0)


def metrics_by_the_definitions(c, dt, yaw0, params=None):
    """docs/metrics.md's figures computed afresh from a trace's columns with numpy, sharing
    nothing with sim/metrics.py: the forward axis h, then c, s, a, e per period, then each
    figure as the table defines it."""
    params = params or MetricParams()
    t, x, y, tx, ty = (np.asarray(c[k], dtype=float) for k in ("t", "x", "y", "target_x",
                                                                "target_y"))  # fmt: skip
    n = len(t)
    step = np.hypot(np.diff(tx), np.diff(ty))
    moves = np.concatenate([[False], step > params.heading_speed_min_m_s * dt])
    h = np.empty((n, 2))
    axis = np.array([np.cos(yaw0), np.sin(yaw0)])
    for k in range(n):  # h follows the reference point's motion, held while it hovers
        if moves[k]:
            axis = np.array([tx[k] - tx[k - 1], ty[k] - ty[k - 1]]) / step[k - 1]
        h[k] = axis
    dx, dy = x - tx, y - ty
    s = dx * h[:, 1] - dy * h[:, 0]
    cross, lead, e = np.abs(s), dx * h[:, 0] + dy * h[:, 1], np.hypot(dx, dy)
    window = t >= t[0] + n * dt - params.steady_window_s - 1e-9
    if not moves.any():
        overshoot = cross.max()
    else:
        first = int(np.argmax(moves))
        s0 = s[first]
        after = cross[first:] if abs(s0) <= params.tolerance_m else -np.sign(s0) * s[first:]
        overshoot = max(0.0, after.max())
    outside = np.flatnonzero(e > params.tolerance_m)
    if outside.size == 0:
        time_cost = 0.0
    elif outside[-1] == n - 1:
        time_cost = None
    else:
        time_cost = t[outside[-1] + 1] - t[0]
    du_l, du_a = np.abs(np.diff(c["u_linear"])), np.abs(np.diff(c["u_angular"]))
    switch = np.diff(np.asarray(c["rule"])) != 0
    return {
        "average_deviation_m": cross.mean(),
        "overshoot_m": overshoot,
        "steady_state_deviation_m": cross[window].mean(),
        "time_cost_s": time_cost,
        "max_control_jump": {"linear": du_l.max(), "angular": du_a.max()},
        "max_switch_jump": {
            "linear": du_l[switch].max(initial=0.0),
            "angular": du_a[switch].max(initial=0.0),
        },
        "rule_switches": int(switch.sum()),
        "peak_deviation_m": cross.max(),
        "max_lead_m": max(0.0, lead.max()),
        "final_distance_m": e[window].mean(),
        "average_distance_m": e.mean(),
        "path_length_m": np.hypot(np.diff(x), np.diff(y)).sum(),
        "duration_s": n * dt,
    }


KERNEL_RUNS = {
    "rear, PID": lambda t: Case(target.rear(), C.traditional_pid(), duration_s=15.0),
    "rear, expert": lambda t: Case(target.rear(), C.expert(t), duration_s=15.0),
    "rear, smooth": lambda t: Case(target.rear(), C.expert_smooth(t), duration_s=15.0),
    "random, time smoothing": lambda t: Case(
        target.random_motion(1), C.expert_smooth(t, C.Smoothing(mode="time")), duration_s=12.0
    ),
    "line, offset, start turned": lambda t: Case(
        target.line(0.3, heading_deg=60.0),
        C.expert(t),
        duration_s=10.0,
        start=(0.5, -1.0, 2.0),
        formation_offset_m=(0.0, 0.6),
    ),
}
SWITCHING = ("rear, smooth", "random, time smoothing")


@pytest.mark.parametrize("name", KERNEL_RUNS)
def test_kernel_metrics_equal_the_definitions_applied_to_its_trace(name):
    """The kernel's online accumulators against docs/metrics.md applied to its own trace by
    an independent numpy computation (the path length only within bounds: the trace's polyline
    is made of chords of the integrated path)."""
    case = KERNEL_RUNS[name](kb.default_document().to_table())
    res = simulate(case)
    c = res.trace.columns
    want = metrics_by_the_definitions(c, case.dt_s, float(c["yaw"][0]))
    got = res.metrics
    if name in SWITCHING:  # switches whose jumps are not the run's largest: a switch jump
        # taken every period would show here
        assert want["rule_switches"] > 0
        assert want["max_switch_jump"]["linear"] < want["max_control_jump"]["linear"]
    for key, value in want.items():
        if key == "path_length_m":
            # chords of the arcs, and the trace ends before the last period's motion
            assert value <= got.path_length_m <= 1.01 * value
        elif value is None:
            assert getattr(got, key) is None, key
        else:
            assert getattr(got, key) == pytest.approx(value, rel=1e-9, abs=1e-12), key
