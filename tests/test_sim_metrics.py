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


def test_kernel_metrics_equal_the_definitions_applied_to_its_trace():
    table = kb.default_document().to_table()
    for ctl in (C.traditional_pid(), C.expert(table), C.expert_smooth(table)):
        res = simulate(Case(target.rear(), ctl, duration_s=15.0))
        c = res.trace.columns
        again = evaluate_trace(c)
        online = res.metrics
        for name in ("average_deviation_m", "overshoot_m", "steady_state_deviation_m",
                     "time_cost_s", "max_control_jump", "rule_switches", "peak_deviation_m",
                     "max_lead_m", "final_distance_m", "average_distance_m"):  # fmt: skip
            assert getattr(again, name) == pytest.approx(getattr(online, name), abs=1e-12), name
        # the trace's polyline is a chord of the integrated path
        assert again.path_length_m == pytest.approx(online.path_length_m, rel=1e-3)
