"""The discrete PID channel: bumpless ki, jumps from kp and kd, anti-windup, filtered D."""

import numpy as np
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


def test_anti_windup_holds_the_integral_where_the_output_reached_its_limit():
    # kp 0.1, ki 1, e 5, limit 1: p = 0.5 and each period adds ki e dt = 0.1 to the integral.
    # Periods 0-4 bring it to 0.5, where p + i = 1.0 is the limit; from period 5 on every
    # increment would push the output past it, so the integral stays 0.5 (without the
    # anti-windup it would climb to the clamp, 1.0).
    out = run([5.0] * 200, 0.1, 1.0, 0.0, limit=1.0)
    assert [round(o[2], 12) for o in out[:7]] == [0.1, 0.2, 0.3, 0.4, 0.5, 0.5, 0.5]
    assert out[-1][2] == pytest.approx(0.5, abs=1e-12)
    assert out[-1][0] == 1.0
    # when the error turns to -0.5 the integral takes the new increment -0.01 at once:
    # u = 0.1 * -0.5 + (0.5 - 0.01) = 0.44 (0.94 had it wound up to 1.0)
    back = run([5.0] * 200 + [-0.5], 0.1, 1.0, 0.0, limit=1.0)
    assert back[-1][2] == pytest.approx(0.49, abs=1e-12)
    assert back[-1][0] == pytest.approx(0.44, abs=1e-12)


def test_anti_windup_lets_an_increment_that_pulls_out_of_saturation_in():
    # held at 0.5 in saturation; an error of -5 takes the increment -0.1 (0.4), not held
    ramp = run([5.0] * 10 + [-5.0], 0.1, 1.0, 0.0, limit=1.0)
    assert ramp[-1][2] == pytest.approx(0.5 - 0.1, abs=1e-12)


def test_derivative_is_zero_at_first_and_filtered_after():
    out = run([0.0, 1.0, 1.0, 1.0], 0.0, 0.0, 1.0)
    assert out[0][3] == 0.0
    raw = 1.0 / DT
    assert out[1][3] == pytest.approx(ALPHA * raw)
    assert 0.0 < out[2][3] < out[1][3]


def test_output_is_clamped_symmetrically():
    assert run([-100.0], 1.0, 0.0, 0.0, limit=0.75)[0][0] == -0.75
    assert run([100.0], 1.0, 0.0, 0.0, limit=0.75)[0][0] == 0.75


def test_the_kernels_linear_integral_follows_conditional_integration_in_its_trace():
    """The kernel's own record, recomputed period by period: the integral takes ki e dt unless
    p + (i + ki e dt) + d would pass the limit in the error's direction, then it is held."""
    from sim import controllers as C
    from sim import target
    from sim.engine import Case, simulate

    gains = (0.3, 0.1, 0.08, 0.2, 0.05, 0.0)  # an integral on the linear channel
    case = Case(target.line(0.6, lead_m=6.0), C.traditional_pid(gains), duration_s=8.0)
    c = simulate(case).trace.columns
    v = case.vehicle
    limit = v.speed_max_m_s / v.command_scale
    e, p, d, ki, i = (c[k] for k in ("e_l", "p_l", "d_l", "ki_l", "i_l"))
    prev = np.concatenate([[0.0], i[:-1]])
    trial = prev + ki * e * case.dt_s
    unclamped = p + trial + d
    held = ((unclamped > limit) & (e > 0)) | ((unclamped < -limit) & (e < 0))
    want = np.clip(np.where(held, prev, trial), -limit, limit)
    # the run spends a while saturated, with an integral that would have grown meanwhile
    assert held.sum() >= 10
    assert np.any(held & (np.clip(trial, -limit, limit) > prev + 1e-6))
    assert np.allclose(i, want, rtol=0, atol=1e-12)
