"""The discrete PID channel: bumpless ki, jumps from kp and kd, anti-windup, filtered D."""

import pytest

from sim.pid import Period, PidGains, pid_step

DT = 0.02
ALPHA = DT / (0.05 + DT)
PERIOD = Period(DT, 1.0 / DT, ALPHA)


def run(errors, kp, ki, kd, limit=10.0, gains_at=None):
    integ = dfilt = 0.0
    prev = None
    out = []
    for k, e in enumerate(errors):
        if gains_at and k in gains_at:
            kp, ki, kd = gains_at[k]
        de = 0.0 if prev is None else e - prev
        ch = pid_step(e, de, prev is not None, integ, dfilt, PidGains(kp, ki, kd), PERIOD, limit)
        u, p, i, d, dfilt = ch.u, ch.p, ch.i, ch.d, ch.dfilt
        integ = i
        prev = e
        out.append((u, p, i, d))
    return out


def test_integral_accumulates_ki_e_dt():
    out = run([1.0] * 50, 0.0, 0.5, 0.0)
    assert out[-1][2] == pytest.approx(50 * 0.5 * 1.0 * DT)


def test_a_change_of_ki_alone_never_jumps_the_output():
    out = run([1.0] * 40, 0.3, 0.1, 0.0, gains_at={20: (0.3, 2.0, 0.0)})
    assert abs(out[20][0] - out[19][0]) < 2.0 * 1.0 * DT + 1e-12  # one period of the new ki


def test_a_change_of_kp_jumps_the_output_by_the_gain_step():
    out = run([2.0] * 40, 0.3, 0.0, 0.0, gains_at={20: (0.6, 0.0, 0.0)})
    assert out[20][0] - out[19][0] == pytest.approx(0.3 * 2.0)


def test_anti_windup_stops_integrating_into_saturation():
    out = run([5.0] * 500, 0.1, 1.0, 0.0, limit=1.0)
    assert out[-1][0] == 1.0
    assert out[-1][2] <= 1.0  # the integral is held, not wound up to 50
    back = run([5.0] * 500 + [-0.5] * 3, 0.1, 1.0, 0.0, limit=1.0)
    assert back[-1][0] < 1.0  # so it leaves saturation at once when the error turns


def test_derivative_is_zero_at_first_and_filtered_after():
    out = run([0.0, 1.0, 1.0, 1.0], 0.0, 0.0, 1.0)
    assert out[0][3] == 0.0
    raw = 1.0 / DT
    assert out[1][3] == pytest.approx(ALPHA * raw)
    assert 0.0 < out[2][3] < out[1][3]


def test_output_is_clamped_symmetrically():
    assert run([-100.0], 1.0, 0.0, 0.0, limit=0.75)[0][0] == -0.75
    assert run([100.0], 1.0, 0.0, 0.0, limit=0.75)[0][0] == 0.75
