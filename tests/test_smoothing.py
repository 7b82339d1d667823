"""The cubic smoothing of eq. (15), both readings: the a, b, c, d in force are derived and
visible, and they describe what the controller does."""

import math

import numpy as np
import pytest

import kb
from sim import controllers as C
from sim import target
from sim.engine import Case, NoiseParams, simulate

TABLE = kb.default_document().to_table()


def cubic(coef, x):
    a, b, c, d = coef
    return ((a * x + b) * x + c) * x + d


@pytest.mark.parametrize("e_l", [2.55, 2.8, 3.0, 3.3, 3.49, 4.6, 5.0, 5.4])
def test_distance_band_cubic_gives_the_blend_of_the_two_rows(e_l):
    r = kb.infer(TABLE, e_l, math.radians(30.0), distance_band_m=1.0)
    w = cubic(r.distance_cubic, e_l)  # weight of the row above the threshold
    lower, upper = (0, 1) if e_l < 4.0 else (1, 2)
    expected = (1 - w) * TABLE.gains[lower, 0] + w * TABLE.gains[upper, 0]
    got = np.array([r.gains[g] for g in kb.GAIN_NAMES])
    assert np.allclose(got, expected, atol=1e-12)
    assert 0.0 < w < 1.0
    assert r.share == pytest.approx(w if r.row == upper else 1 - w)


def test_band_cubic_has_zero_slope_at_the_edges_and_half_at_the_threshold():
    r = kb.infer(TABLE, 3.0, 0.0, distance_band_m=1.0)
    a, b, c, _d = r.distance_cubic
    slope = lambda x: (3 * a * x + 2 * b) * x + c  # noqa: E731
    assert cubic(r.distance_cubic, 2.5) == pytest.approx(0.0, abs=1e-12)
    assert cubic(r.distance_cubic, 3.5) == pytest.approx(1.0)
    assert cubic(r.distance_cubic, 3.0) == pytest.approx(0.5)
    assert slope(2.5) == pytest.approx(0.0, abs=1e-9) and slope(3.5) == pytest.approx(0.0, abs=1e-9)


def test_outside_every_band_no_cubic_is_in_force():
    r = kb.infer(TABLE, 4.0, math.radians(90.0), distance_band_m=1.0,
                 angle_band_rad=math.radians(20.0))  # fmt: skip
    assert r.distance_cubic == (0.0, 0.0, 0.0, 0.0) and r.angle_cubic == (0.0, 0.0, 0.0, 0.0)
    assert r.share == 1.0


def test_time_smoothing_moves_the_output_along_the_recorded_cubic():
    ctl = C.expert_smooth(TABLE, C.Smoothing(mode="time", window_s=0.5))
    res = simulate(Case(target.rear(), ctl, duration_s=10.0))
    c = res.trace.columns
    switches = np.flatnonzero(np.diff(c["rule"]) != 0) + 1
    assert len(switches) >= 2
    window = 0.5
    periods = round(window / 0.02)
    # a switch with no other switch within the window after it
    gaps = np.diff(np.append(switches, len(c["rule"]) + periods + 2))
    k = int(switches[np.flatnonzero(gaps > periods + 1)[0]])
    coef = [c[f"cubic_a_{x}"][k] for x in "abcd"]
    offset0 = coef[3]
    assert offset0 != 0.0  # the jump the switch would have made
    # at the switch the output continues from the previous period's rule
    assert abs(c["u_angular"][k] - c["u_angular"][k - 1]) < abs(offset0)
    # the offset decays to zero over the window along the cubic, zero slope at its end
    assert cubic(coef, window) == pytest.approx(0.0, abs=1e-12)
    assert cubic(coef, 0.0) == offset0
    end = k + periods + 1
    assert c["smooth_weight"][k] == 0.0 and c["smooth_weight"][end] == 1.0
    assert 0.0 < c["smooth_weight"][k + periods // 2] < 1.0
    assert all(c[f"cubic_a_{x}"][end] == 0.0 for x in "abcd")


def test_latency_delays_the_commands_by_whole_periods():
    ctl = C.traditional_pid()
    base = simulate(Case(target.rear(), ctl, duration_s=1.0)).trace.columns
    late = simulate(Case(target.rear(), ctl, duration_s=1.0, noise=NoiseParams(latency_s=0.1)))
    w = late.trace.columns["wheel_r"]
    assert np.all(w[:6] == 0.0) and w[6] != 0.0  # the first command arrives 5 periods late
    assert base["wheel_r"][1] != 0.0


def test_motion_capture_rate_holds_the_measured_errors_between_samples():
    case = Case(target.line(), C.traditional_pid(), duration_s=2.0,
                noise=NoiseParams(measurement_rate_hz=10.0))  # fmt: skip
    c = simulate(case).trace.columns
    blocks = c["e_l"].reshape(-1, 5)  # 50 Hz control, 10 Hz measurements
    assert np.all(blocks == blocks[:, :1])
    # each sample is the true distance at its own time (no noise here)
    true = np.hypot(c["target_x"] - c["x"], c["target_y"] - c["y"]).reshape(-1, 5)
    assert np.allclose(blocks[:, 0], true[:, 0], rtol=0, atol=1e-12)
    assert not np.allclose(blocks[:, 1], true[:, 1], rtol=0, atol=1e-6)  # held, not re-measured
