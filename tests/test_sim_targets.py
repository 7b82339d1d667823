"""Targets: built-in scenarios, recorded trajectories and their errors."""

import math

import numpy as np
import pytest

from sim import target
from sim.target import ScenarioError, load_trajectory_csv, parse_trajectory_csv


def test_rear_flies_from_ahead_to_behind_and_hovers():
    rear = target.rear()
    assert rear.position(0.0) == (1.0, 0.0)
    end = (-4.0, 2.0)
    flight = math.hypot(5.0, 2.0) / 1.0
    assert rear.position(flight + 0.01) == end
    assert rear.position(100.0) == end
    x, y = rear.position(flight / 2)
    assert (x, y) == pytest.approx((-1.5, 1.0))


def test_circle_and_line_and_lateral():
    c = target.circle(radius_m=2.0, speed_m_s=0.4)
    for t in (0.0, 3.0, 17.0):
        x, y = c.position(t)
        assert math.hypot(x, y - 2.0) == pytest.approx(2.0)
    assert c.position(0.0) == pytest.approx((0.0, 0.0))
    ln = target.line(speed_m_s=0.4, lead_m=1.0)
    assert ln.position(10.0) == pytest.approx((5.0, 0.0))
    lat = target.lateral()
    assert lat.position(0.0) == (2.0, -3.0) and lat.position(100.0) == (2.0, 3.0)


@pytest.mark.parametrize("seed", range(20))
def test_random_motion_is_seeded_bounded_and_speed_limited(seed):
    r = target.random_motion(seed, arena_half_m=3.0, speed_max_m_s=0.5)
    assert r.position(0.0) == pytest.approx((1.0, 0.0), abs=1e-12)
    ts = np.arange(0.0, 300.0, 0.05)
    pts = np.array([r.position(t) for t in ts]) - (1.0, 0.0)
    assert np.abs(pts).max() <= 3.0 + 1e-9
    speed = np.hypot(*np.diff(pts, axis=0).T) / 0.05
    assert speed.max() <= 0.5 + 1e-6
    assert target.random_motion(seed).params == r.params
    assert target.random_motion(seed + 100).params != r.params


def test_csv_is_interpolated_and_held_at_its_last_point(tmp_path):
    p = tmp_path / "uav.csv"
    p.write_text("t,x,y,z\n0,0,0,1\n1,1,0,1.2\n3,1,2,1.1\n")
    tgt = load_trajectory_csv(p)
    assert tgt.end_time_s == 3.0
    assert tgt.position(-1.0) == (0.0, 0.0)
    assert tgt.position(0.5) == pytest.approx((0.5, 0.0))
    assert tgt.position(2.0) == pytest.approx((1.0, 1.0))
    assert tgt.position(99.0) == (1.0, 2.0)
    assert tgt.table is not None and tgt.table[1, 3] == 1.2


def test_csv_columns_may_come_in_any_order_and_z_is_optional():
    tgt = parse_trajectory_csv("y, t ,X\n5,0,1\n6,2,3\n", "m.csv")
    assert tgt.position(1.0) == pytest.approx((2.0, 5.5))


BAD = [
    ("", None, "empty"),
    ("\n\n", None, "empty"),
    ("t,x\n0,1\n", 1, "missing y"),
    ("time,x,y\n0,1,2\n", 1, "missing t"),
    ("t,x,y\n", None, "no data rows"),
    ("t,x,y\n0,1,2\n1,a,2\n", 3, "column x: 'a' is not a number"),
    ("t,x,y\n0,1,2\n1,nan,2\n", 3, "not finite"),
    ("t,x,y\n0,1,2\n1,2,inf\n", 3, "not finite"),
    ("t,x,y\n0,1,2\n1,2,1e309\n", 3, "not finite"),
    ("t,x,y\n0,1,2\n0,2,2\n", 3, "not after the previous"),
    ("t,x,y\n1,1,2\n0.5,2,2\n", 3, "not after the previous"),
    ("t,x,y\n0,1,2\n1,2e5,2\n", 3, "beyond"),
    ("t,x,y\n0,1,2\n1,2\n", 3, "expected 3 fields"),
    ("t,x,y\n0,1,2\x00\n", None, "binary"),
]


@pytest.mark.parametrize(("text", "line", "problem"), BAD)
def test_bad_csv_names_the_file_the_line_and_the_problem(text, line, problem):
    with pytest.raises(ScenarioError) as err:
        parse_trajectory_csv(text, "flight.csv")
    msg = str(err.value)
    where = f"flight.csv:{line}:" if line is not None else "flight.csv:"
    assert msg.startswith(where), msg
    assert problem in msg


def test_unreadable_and_non_text_files(tmp_path):
    with pytest.raises(ScenarioError, match="cannot read"):
        load_trajectory_csv(tmp_path / "missing.csv")
    p = tmp_path / "photo.csv"
    p.write_bytes(b"\x89PNG\r\n\x1a\n\xff\xfe")
    with pytest.raises(ScenarioError, match="not a CSV"):
        load_trajectory_csv(p)


def test_resolve_names_the_choices():
    with pytest.raises(ScenarioError, match="rear, random, line, circle, lateral"):
        target.resolve("sideways")
