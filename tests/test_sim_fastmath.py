"""The vectorisable sine, cosine and atan2 against the C library's (math): within two units in
the last place over the arguments the simulation uses, and the same special values."""

import math

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from sim import fastmath as fm

ANGLES = st.floats(min_value=-1.5e6, max_value=1.5e6, allow_nan=False)
COORDS = st.floats(min_value=-1e6, max_value=1e6, allow_nan=False, allow_subnormal=False)


def ulps(got, want):
    return abs(got - want) / math.ulp(max(abs(want), 1e-300))


@settings(deadline=None, max_examples=500)
@given(ANGLES)
def test_sine_and_cosine_are_within_two_ulps_of_libm(x):
    for f, ref in ((fm.sin, math.sin), (fm.cos, math.cos)):
        want = ref(x)
        if abs(want) > 1e-8:  # near a root, the absolute error is what is bounded
            assert ulps(f(x), want) <= 2.0, (f, x)
        assert abs(f(x) - want) <= 4.5e-16


@settings(deadline=None, max_examples=500)
@given(COORDS, COORDS)
def test_atan2_is_within_two_ulps_of_libm(y, x):
    want = math.atan2(y, x)
    assert ulps(fm.atan2(y, x), want) <= 2.0 or abs(fm.atan2(y, x) - want) <= 1e-300


def test_special_values_match_libm():
    for y, x in ((0.0, 1.0), (-0.0, 1.0), (0.0, -1.0), (-0.0, -1.0), (0.0, 0.0), (1.0, 0.0),
                 (-1.0, 0.0), (1.0, 1.0), (-1.0, -1.0), (1e-300, -1.0), (5.0, 5.0)):  # fmt: skip
        assert math.copysign(1.0, fm.atan2(y, x)) == math.copysign(1.0, math.atan2(y, x))
        assert fm.atan2(y, x) == math.atan2(y, x) or ulps(fm.atan2(y, x), math.atan2(y, x)) <= 1
    for k in range(-8, 9):
        x = k * math.pi / 4
        assert abs(fm.sin(x) - math.sin(x)) < 1e-15 and abs(fm.cos(x) - math.cos(x)) < 1e-15


def test_a_compiled_loop_gives_what_the_scalar_calls_give():
    """The kernel evaluates several arguments at once; the numbers must not depend on it."""
    from numba import njit

    @njit
    def many(x, out):
        for i in range(x.shape[0]):
            out[i] = fm.sin(x[i]) + fm.cos(x[i]) + fm.atan2(x[i], 1.5 - x[i])

    x = np.random.default_rng(3).uniform(-20, 20, 1001)
    out = np.empty_like(x)
    many(x, out)
    one = np.array([fm.sin(v) + fm.cos(v) + fm.atan2(v, 1.5 - v) for v in x])
    assert np.array_equal(out, one)
