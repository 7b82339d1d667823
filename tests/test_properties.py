"""Invariants, checked with hypothesis: wrapped angles stay in range; inference returns exactly
one rule for every finite input; with smoothing, the gains are continuous in (e_l, e_a)."""

import math

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

import kb
from sim.expert import wrap_angle

TABLE = kb.default_document().to_table()
finite = st.floats(allow_nan=False, allow_infinity=False, min_value=-1e9, max_value=1e9)
distance = st.floats(min_value=0.0, max_value=1e6, allow_nan=False)
DIST_BAND = 1.0
ANGLE_BAND = math.radians(20.0)


@given(finite)
def test_wrapped_angles_stay_in_range_and_keep_their_direction(a):
    w = wrap_angle(a)
    assert -math.pi < w <= math.pi
    assert abs(math.cos(w) - math.cos(a)) < 1e-6
    assert abs(math.sin(w) - math.sin(a)) < 1e-6


@given(distance, finite)
def test_inference_returns_exactly_one_rule_of_the_table(e_l, e_a):
    r = kb.infer(TABLE, e_l, e_a)
    assert 0 <= r.rule < TABLE.n_rules
    assert r.share == 1.0
    expected = TABLE.gains[r.row, r.col]
    assert [r.gains[g] for g in kb.GAIN_NAMES] == list(expected)
    # the rule is the one whose intervals contain the point, and no other
    rows = [
        i
        for i in range(TABLE.n_rows)
        if _in_interval(e_l, i, TABLE.distance_thresholds_m, TABLE.distance_above)
    ]
    cols = [
        j
        for j in range(TABLE.n_cols)
        if _in_interval(abs(wrap_angle(e_a)), j, TABLE.angle_thresholds_rad, TABLE.angle_above)
    ]
    assert rows == [r.row] and cols == [r.col]


def _in_interval(x, i, thr, above):
    lo_ok = i == 0 or x > thr[i - 1] or (x == thr[i - 1] and above[i - 1])
    hi_ok = i == len(thr) or x < thr[i] or (x == thr[i] and not above[i])
    return lo_ok and hi_ok


def _gains(e_l, e_a):
    r = kb.infer(TABLE, e_l, e_a, DIST_BAND, ANGLE_BAND)
    return np.array([r.gains[g] for g in kb.GAIN_NAMES])


# The largest slope of the blend: the cubic 3u^2 - 2u^3 has slope 1.5 per band width, times
# the largest step between neighbouring rules, on each axis.
STEP = float(
    np.abs(np.diff(TABLE.gains, axis=0)).max() + np.abs(np.diff(TABLE.gains, axis=1)).max()
)
LIPSCHITZ_L = 1.5 / DIST_BAND * STEP
LIPSCHITZ_A = 1.5 / ANGLE_BAND * STEP


@settings(max_examples=300)
@given(st.floats(0.0, 10.0), st.floats(-math.pi, math.pi), st.floats(-1e-3, 1e-3),
       st.floats(-1e-3, 1e-3))  # fmt: skip
def test_smoothed_gains_are_continuous_in_the_errors(e_l, e_a, d_l, d_a):
    e_l2 = max(0.0, e_l + d_l)
    e_a2 = e_a + d_a
    if abs(e_a2) > math.pi or abs(e_a) > math.pi - 1e-9:
        return
    diff = np.abs(_gains(e_l2, e_a2) - _gains(e_l, e_a)).max()
    bound = LIPSCHITZ_L * abs(e_l2 - e_l) + LIPSCHITZ_A * abs(abs(e_a2) - abs(e_a)) + 1e-12
    assert diff <= bound


@given(st.floats(0.0, 10.0), st.floats(0.0, math.pi))
def test_smoothed_gains_stay_within_the_neighbouring_rules(e_l, e_a):
    g = _gains(e_l, e_a)
    assert np.all(g >= TABLE.gains.min(axis=(0, 1)) - 1e-12)
    assert np.all(g <= TABLE.gains.max(axis=(0, 1)) + 1e-12)
    r = kb.infer(TABLE, e_l, e_a, DIST_BAND, ANGLE_BAND)
    assert 0.0 < r.share <= 1.0


@st.composite
def tables(draw):
    """Valid knowledge bases of any shape: 0-5 thresholds per axis, any boundary sides."""
    d = sorted(draw(st.sets(st.floats(0.1, 50.0), max_size=5)))
    a = sorted(draw(st.sets(st.floats(1.0, 179.0), max_size=5)))
    side = st.sampled_from(["below", "above"])
    gain = st.floats(0.0, 2.0)
    rule = st.builds(lambda *g: {"angular": dict(zip(["kp", "ki", "kd"], g[:3], strict=True)),
                                 "linear": dict(zip(["kp", "ki", "kd"], g[3:], strict=True))},
                     *[gain] * 6)  # fmt: skip
    doc = {
        "name": "drawn",
        "distance_thresholds_m": d,
        "distance_boundaries": draw(st.lists(side, min_size=len(d), max_size=len(d))),
        "angle_thresholds_deg": a,
        "angle_boundaries": draw(st.lists(side, min_size=len(a), max_size=len(a))),
        "rules": [[draw(rule) for _ in range(len(a) + 1)] for _ in range(len(d) + 1)],
    }
    return kb.validate_document(doc).to_table()


@settings(max_examples=200)
@given(tables(), distance, finite)
def test_any_table_yields_exactly_one_rule_for_every_finite_input(table, e_l, e_a):
    r = kb.infer(table, e_l, e_a)
    assert 0 <= r.rule < table.n_rules
    rows = [
        i
        for i in range(table.n_rows)
        if _in_interval(e_l, i, table.distance_thresholds_m, table.distance_above)
    ]
    cols = [j for j in range(table.n_cols)
            if _in_interval(abs(wrap_angle(e_a)), j, table.angle_thresholds_rad,
                            table.angle_above)]  # fmt: skip
    assert rows == [r.row] and cols == [r.col]
    assert [r.gains[g] for g in kb.GAIN_NAMES] == list(table.gains[r.row, r.col])
