"""Pool.set_pose: a robot whose pose is measured outside (a real robot's motion capture) is
controlled by the engine's own step. Fed its own trajectory's poses one period at a time, a
slot gives the trace's commands bit for bit; that is what the ROS 2 node relies on."""

import math
from dataclasses import replace

import numpy as np
import pytest

import kb
from sim import controllers as C
from sim import layout as L
from sim import target
from sim.engine import Case, Pool, simulate

TABLE = kb.default_document().to_table()
CONTROLLERS = {
    "expert-smooth-error": C.expert_smooth(TABLE),
    "expert-smooth-time": C.expert_smooth(TABLE, C.Smoothing(mode="time")),
    "expert": C.expert(TABLE),
    "pid": C.traditional_pid(),
}


def _replayed(case: Case, trace: dict[str, np.ndarray], hold_target: bool) -> np.ndarray:
    """Each period: the slot put at the trace's pose (and, with hold_target, its UAV held at
    the trace's reference point), advanced one period; its records."""
    pool = Pool(capacity=2, dt_s=case.dt_s)
    other = pool.add(replace(case, start=(5.0, -3.0, 1.0), duration_s=math.inf))
    live = replace(case, duration_s=math.inf)
    if hold_target:
        live = replace(live, target=target.hold(0.0, 0.0))
    slot = pool.add(live)
    assert other != slot
    rows = []
    for k in range(len(trace["t"])):
        pool.set_pose(slot, trace["x"][k], trace["y"][k], trace["yaw"][k])
        if hold_target:
            pool.set_target_position(slot, trace["target_x"][k], trace["target_y"][k])
        rec = pool.advance(1, record=True)
        assert rec is not None
        rows.append(rec[slot, 0].copy())
    return np.array(rows)


@pytest.mark.parametrize("name", list(CONTROLLERS))
@pytest.mark.parametrize("hold_target", [False, True], ids=["own-target", "held-target"])
def test_a_slot_fed_its_own_poses_gives_the_traces_commands_bit_for_bit(name, hold_target):
    case = Case(target.rear(), CONTROLLERS[name], duration_s=8.0, substeps=2)
    trace = simulate(case).trace.columns
    rows = _replayed(case, trace, hold_target)
    for col in ("u_linear", "u_angular", "e_l", "e_a", "rule", "kp_a", "kd_l", "smooth_weight"):
        got = rows[:, L.REC_FIELDS.index(col)]
        np.testing.assert_array_equal(got, trace[col], err_msg=col)


def test_a_pose_set_between_two_steps_is_the_one_the_next_step_measures():
    """The step after set_pose computes its errors from that pose, not from where the
    simulated vehicle would have driven."""
    pool = Pool(capacity=1)
    slot = pool.add(Case(target.hold(2.0, 0.0), C.expert_smooth(TABLE), duration_s=math.inf))
    pool.advance(3)
    pool.set_pose(slot, 0.0, 2.0, 3.0 * math.pi / 2.0)  # wrapped to -pi/2: facing -y
    rec = pool.advance(1, record=True)
    assert rec is not None
    row = rec[slot, 0]
    assert row[L.R_X] == 0.0 and row[L.R_Y] == 2.0
    assert row[L.R_YAW] == pytest.approx(-math.pi / 2.0, abs=1e-15)
    assert row[L.R_EL] == pytest.approx(math.hypot(2.0, -2.0), abs=1e-12)
    # bearing of the target from the robot: atan2(-2, 2) = -45 deg; heading -90 deg
    assert row[L.R_EA] == pytest.approx(math.radians(45.0), abs=1e-12)


@pytest.mark.parametrize(
    "pose", [(math.nan, 0.0, 0.0), (0.0, math.inf, 0.0), (0.0, 0.0, math.nan), (2e4, 0.0, 0.0)]
)
def test_a_pose_that_is_not_finite_or_out_of_range_is_refused(pose):
    pool = Pool(capacity=1)
    slot = pool.add(Case(target.rear(), C.expert_smooth(TABLE), duration_s=math.inf))
    before = pool.state[slot].copy()
    with pytest.raises(ValueError, match=r"pose|position"):
        pool.set_pose(slot, *pose)
    np.testing.assert_array_equal(pool.state[slot], before)
