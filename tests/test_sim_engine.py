"""One code path: the pool, batches and single simulations, chunked and stepped, serial and
parallel, give the same trajectory bit for bit; every robot follows its own clock; seeds make
runs reproducible; a one-rule knowledge base is the traditional PID; the numerical scheme has
the order it claims."""

import json
import math
import os
import subprocess
import sys
import threading
import tracemalloc
from dataclasses import replace

import numpy as np
import pytest

import kb
from sim import controllers as C
from sim import layout as L
from sim import target
from sim.engine import Batch, Case, NoiseParams, Pool, evaluate_gains, simulate
from sim.expert import RuleTable
from sim.metrics import METRIC_COLUMNS
from sim.params import ParameterError
from sim.target import parse_trajectory_csv

TABLE = kb.default_document().to_table()
NOISY = NoiseParams(pose_std_m=0.01, yaw_std_deg=1.0, measurement_rate_hz=25.0,
                    latency_s=0.06, floor_std=0.05)  # fmt: skip
TIME = C.Smoothing(mode="time")


def rear_case(controller=None, **kw):
    kw.setdefault("duration_s", 12.0)
    return Case(target.rear(), controller or C.expert_smooth(TABLE), **kw)


def live(case):
    return replace(case, duration_s=math.inf)


def records(pool, slot, steps):
    """slot's records over `steps` periods, one period per advance call (as a live tick)."""
    return np.array([pool.advance(1, record=True)[slot, 0] for _ in range(steps)])


def test_batch_of_one_matches_the_kernel_interpreted_by_python():
    """numba's build against plain Python running the identical source, on noise, latency,
    substeps and time smoothing: the compiled code adds no error of its own."""
    code = (
        "import json, kb; from sim import target, controllers as C; "
        "from sim.engine import Case, NoiseParams, simulate; "
        "t = kb.default_document().to_table(); "
        "nz = NoiseParams(pose_std_m=0.01, yaw_std_deg=1.0, measurement_rate_hz=25.0, "
        "latency_s=0.06, floor_std=0.05); "
        "r = simulate(Case(target.rear(), C.expert_smooth(t, C.Smoothing(mode='time')), "
        "noise=nz, seed=3, substeps=2, duration_s=3.0)); "
        "print(json.dumps({k: list(map(float, v)) for k, v in r.trace.columns.items()}))"
    )
    env = dict(os.environ, NUMBA_DISABLE_JIT="1")
    out = subprocess.run([sys.executable, "-W", "ignore", "-c", code], env=env,
                         capture_output=True, text=True, check=True, timeout=300)  # fmt: skip
    interpreted = json.loads(out.stdout)
    compiled = simulate(rear_case(C.expert_smooth(TABLE, TIME), noise=NOISY, seed=3,
                                  substeps=2, duration_s=3.0)).trace  # fmt: skip
    for name, values in interpreted.items():
        assert np.allclose(compiled.columns[name], values, rtol=1e-12, atol=1e-14), name


def test_a_case_inside_a_large_parallel_batch_matches_it_alone():
    cases = [Case(target.random_motion(i), C.expert_smooth(TABLE), seed=i, noise=NOISY,
                  duration_s=6.0) for i in range(200)]  # fmt: skip
    big = Batch(cases, parallel=True)
    big.run()
    for i in (0, 63, 64, 199):
        alone = Batch([cases[i]], parallel=False)
        alone.run()
        assert np.array_equal(big.state[i], alone.state[0])
        assert big.metrics_of(i) == alone.metrics_of(0)


def test_stepping_one_period_at_a_time_equals_one_call():
    """The real-time path (one period per tick, recorded) and the batch path agree."""
    case = rear_case(noise=NOISY, seed=3)
    ticks = Batch([case], parallel=False)
    rows = records(ticks, 0, case.n_steps)
    whole = Batch([case], parallel=True)
    rec = whole.advance(case.n_steps, record=True)
    assert np.array_equal(rows, rec[0])
    assert np.array_equal(ticks.state, whole.state)
    chunked = Batch([case])
    chunked.run(chunk_steps=37)
    assert np.array_equal(chunked.state, whole.state)


def test_each_case_runs_for_its_own_duration_in_one_batch():
    short, long_ = rear_case(duration_s=5.0), rear_case(duration_s=10.0)
    for order in ((short, long_), (long_, short)):
        batch = Batch(list(order))
        got = batch.run()
        for case, m in zip(order, got, strict=True):
            assert m.duration_s == pytest.approx(case.duration_s)
            assert m == simulate(case).metrics  # and its steady-state window is its own


def test_a_robot_added_later_runs_on_its_own_clock():
    """Its target, noise and metrics start at its own t = 0, whatever the pool did before."""
    noisy = rear_case(noise=NOISY, seed=9)
    pool = Pool(4)
    first = pool.add(live(rear_case(C.traditional_pid())))
    pool.advance(123)
    late = pool.add(live(noisy))
    rows = pool.advance(200, record=True)[late]
    assert pool.clock[first] == 323 and pool.clock[late] == 200
    alone = simulate(noisy, n_steps=200).trace
    assert np.array_equal(rows[:, L.R_X], alone.columns["x"])
    assert np.array_equal(rows[:, L.R_EA], alone.columns["e_a"])
    assert rows[0, L.R_T] == 0.0


def test_pause_resume_remove_and_add_leave_the_other_slots_alone():
    cases = [live(rear_case(noise=NOISY, seed=s)) for s in range(3)]
    undisturbed = Pool(3)
    for c in cases:
        undisturbed.add(c)
    undisturbed.advance(300)
    pool = Pool(3)
    a, b, c = (pool.add(x) for x in cases)
    pool.advance(100)
    pool.pause(b)
    pool.advance(50)
    assert pool.clock[b] == 100  # a paused robot's clock stands still
    pool.resume(b)
    pool.remove(c)
    d = pool.add(live(rear_case(C.expert(TABLE))))
    assert d == c  # the free slot is reused
    pool.advance(150)
    assert np.array_equal(pool.state[a], undisturbed.state[0])
    assert pool.clock[b] == 250
    # b was paused for 50 periods: it is where the undisturbed one was after 250 periods
    again = Pool(1)
    again.add(cases[1])
    again.advance(250)
    assert np.array_equal(pool.state[b], again.state[0])


def test_a_pool_grows_when_full_and_keeps_every_slot():
    pool = Pool(2)
    slots = [pool.add(live(Case(target.random_motion(i), C.expert(TABLE), seed=i)))
             for i in range(5)]  # fmt: skip
    assert slots == [0, 1, 2, 3, 4] and pool.capacity >= 5
    pool.advance(40)
    for i, s in enumerate(slots):
        alone = Pool(1)
        alone.add(live(Case(target.random_motion(i), C.expert(TABLE), seed=i)))
        alone.advance(40)
        assert np.array_equal(pool.state[s], alone.state[0])


def test_reset_then_rerun_repeats_the_run_exactly():
    pool = Pool(2)
    s = pool.add(rear_case(noise=NOISY, seed=4))
    other = pool.add(live(rear_case(C.traditional_pid())))
    first = pool.advance(600, record=True)[s]
    m1 = pool.metrics_of(s)
    pool.reset(s)
    assert pool.clock[s] == 0 and pool.clock[other] == 600
    second = pool.advance(600, record=True)[s]
    assert np.array_equal(first, second)
    assert pool.metrics_of(s) == m1 == simulate(rear_case(noise=NOISY, seed=4)).metrics


def test_tables_of_different_shapes_in_one_batch_each_match_their_run_alone():
    data = kb.default_document().model_dump(mode="json")
    data["distance_thresholds_m"] = [2.0, 3.0, 5.0]
    data["distance_boundaries"] = ["below", "below", "above"]
    data["rules"] = [data["rules"][0], *data["rules"]]
    four_by_three = kb.validate_document(data).to_table()
    one = RuleTable.single_rule(C.TRADITIONAL_GAINS)
    cases = [rear_case(C.expert_smooth(t), seed=i) for i, t in
             enumerate((TABLE, four_by_three, one))]  # fmt: skip
    batch = Batch(cases)
    for i, m in enumerate(batch.run()):
        assert m == simulate(cases[i]).metrics


def test_several_recorded_trajectories_in_one_batch_each_match_their_run_alone():
    flights = [
        parse_trajectory_csv("t,x,y\n" + "".join(f"{k * 0.5},{a * k * 0.1},{b * k * 0.05}\n"
                                                 for k in range(30)), f"f{a}{b}.csv")
        for a, b in ((1, 1), (-1, 2), (0.5, -3))
    ]  # fmt: skip
    cases = [Case(f, C.expert_smooth(TABLE), duration_s=14.5) for f in flights]
    batch = Batch(cases)
    got = batch.run()
    for i, f in enumerate(flights):
        alone = simulate(cases[i])
        assert got[i] == alone.metrics
        t = alone.trace.columns["t"]
        expected = np.array([f.position(tt) for tt in t])
        assert np.array_equal(alone.trace.columns["target_x"], expected[:, 0])


def test_formation_offset_shifts_the_reference_point_by_exactly_the_offset():
    case = Case(target.circle(), C.expert(TABLE), duration_s=4.0, formation_offset_m=(-0.5, 0.25))
    cols = simulate(case).trace.columns
    uav = np.array([target.circle().position(t) for t in cols["t"]])
    assert np.array_equal(cols["target_x"], uav[:, 0] - 0.5)
    assert np.array_equal(cols["target_y"], uav[:, 1] + 0.25)
    # and the controller's error is measured to the offset point
    assert np.allclose(
        cols["e_l"],
        np.hypot(cols["target_x"] - cols["x"], cols["target_y"] - cols["y"]),
        atol=1e-12,
    )


def test_a_held_target_moves_the_reference_point_from_the_next_period():
    pool = Pool(1)
    s = pool.add(live(rear_case()))
    pool.advance(50)
    pool.set_target_position(s, 2.0, -1.5)
    rows = pool.advance(3, record=True)[s]
    assert rows[:, L.R_TX].tolist() == [2.0] * 3 and rows[:, L.R_TY].tolist() == [-1.5] * 3
    pool.set_target_position(s, 2.5, -1.0)
    row = pool.advance(1, record=True)[s, 0]
    assert (row[L.R_TX], row[L.R_TY]) == (2.5, -1.0)
    assert pool.clock[s] == 54  # the robot's clock carried on through the switch


def _blend_from_document(doc, e_l, e_a_rad, band_m, band_deg):
    """Error-domain smoothing computed another way: from the document's degrees and cells,
    one axis at a time, with the weight w(u) = 3u^2 - 2u^3 across each band."""

    def axis(x, thresholds, above, half):
        hard = sum(
            x > t or (x == t and a == "above") for t, a in zip(thresholds, above, strict=True)
        )
        for m, t in enumerate(thresholds):
            if abs(x - t) < half:
                u = (x - (t - half)) / (2 * half)
                return [(m, 1 - (3 * u * u - 2 * u**3)), (m + 1, 3 * u * u - 2 * u**3)]
        return [(hard, 1.0)]

    rows = axis(e_l, doc.distance_thresholds_m, doc.distance_boundaries, band_m / 2)
    deg = abs(math.degrees(math.atan2(math.sin(e_a_rad), math.cos(e_a_rad))))
    cols = axis(deg, doc.angle_thresholds_deg, doc.angle_boundaries, band_deg / 2)
    out = np.zeros(6)
    for r, wr in rows:
        for c, wc in cols:
            cell = doc.rules[r][c]
            g = [cell.angular.kp, cell.angular.ki, cell.angular.kd, cell.linear.kp,
                 cell.linear.ki, cell.linear.kd]  # fmt: skip
            out += wr * wc * np.array(g)
    return out


def test_the_kernels_smoothed_gains_are_the_documents_rules_blended():
    doc = kb.default_document()
    sm = C.Smoothing(distance_band_m=1.0, angle_band_deg=20.0)
    case = Case(target.random_motion(2), C.expert_smooth(TABLE, sm), duration_s=40.0)
    cols = simulate(case).trace.columns
    gains = np.column_stack([cols[g] for g in kb.GAIN_NAMES])
    blended = 0
    for k in range(len(cols["t"])):
        expected = _blend_from_document(doc, cols["e_l"][k], cols["e_a"][k], 1.0, 20.0)
        assert np.allclose(gains[k], expected, rtol=0, atol=1e-9), k
        blended += cols["smooth_weight"][k] < 1.0
    assert blended > 20  # the run crossed bands, so the blend was exercised


def test_a_rule_table_of_another_shape_can_be_swapped_in_mid_run():
    one = RuleTable.single_rule((0.9, 0.0, 0.0, 0.15, 0.0, 0.0), "one")
    for ctl in (C.expert(TABLE), C.expert_smooth(TABLE), C.expert_smooth(TABLE, TIME)):
        pool = Pool(2)
        s = pool.add(live(rear_case(ctl)))
        witness = pool.add(live(rear_case(C.traditional_pid())))
        pool.advance(60)
        pool.set_table(s, one)
        rows = pool.advance(100, record=True)
        gains = rows[s, :, L.R_GAIN0 : L.R_GAIN0 + 6]
        assert np.array_equal(gains, np.tile(one.gains[0, 0], (100, 1)))  # from the next period
        assert np.all(np.isfinite(rows[s, :, L.R_UA]))
        pool.set_table(s, TABLE)  # and back, across shapes again
        pool.advance(10)
        solo = Pool(1)
        solo.add(live(rear_case(C.traditional_pid())))
        solo.advance(170)
        assert np.array_equal(pool.state[witness], solo.state[0])


def test_time_smoothing_across_a_table_swap_starts_from_the_old_rules_output():
    """The old rule's gains are kept in the robot's state: at a swap to a table with other
    gains (the same rule in force) the output does not jump, where the unsmoothed one does."""
    strong = TABLE.with_gains(TABLE.gains * 0 + np.array([0.9, 0, 0, 0.4, 0, 0]))
    jumps = {}
    for name, ctl in (("smooth", C.expert_smooth(TABLE, TIME)), ("hard", C.expert(TABLE))):
        pool = Pool(1)
        s = pool.add(live(rear_case(ctl)))
        before = pool.advance(150, record=True)[s, -1]  # u_angular unsaturated here
        pool.set_table(s, strong)
        after = pool.advance(1, record=True)[s, 0]
        assert after[L.R_RULE] == before[L.R_RULE]  # no rule switch: only the gains changed
        jumps[name] = abs(after[L.R_UA] - before[L.R_UA])
    assert jumps["hard"] > 0.02
    assert jumps["smooth"] < 0.2 * jumps["hard"]


def test_evaluate_gains_equals_a_batch_of_the_same_tables():
    rng = np.random.default_rng(0)
    k = 5
    gains = np.clip(TABLE.gains[None] * rng.uniform(0.5, 1.5, (k, 3, 3, 6)), 0, 100)
    cases = [rear_case(C.expert_smooth(TABLE), duration_s=6.0),
             Case(target.random_motion(1), C.expert_smooth(TABLE), duration_s=4.0, seed=1,
                  noise=NOISY)]  # fmt: skip
    got = evaluate_gains(cases, gains)
    assert got.shape == (k, 2, len(METRIC_COLUMNS))
    tables = [TABLE.with_gains(g) for g in gains]
    batch = Batch([replace(c, controller=C.expert_smooth(t)) for t in tables for c in cases])
    for i, m in enumerate(batch.run()):
        row = dict(zip(METRIC_COLUMNS, got[i // 2, i % 2], strict=True))
        assert row["average_deviation_m"] == m.average_deviation_m
        assert row["max_switch_jump_angular"] == m.max_switch_jump["angular"]
        assert row["rule_switches"] == m.rule_switches
        tc = row["time_cost_s"]
        assert (m.time_cost_s is None and math.isnan(tc)) or tc == m.time_cost_s


def test_evaluate_gains_tunes_the_fixed_gain_pid_with_one_rule():
    gains = np.array([[[C.TRADITIONAL_GAINS]], [[(0.6, 0.0, 0.1, 0.3, 0.0, 0.0)]]])
    got = evaluate_gains([rear_case(C.traditional_pid(), duration_s=8.0)], gains)
    for k in range(2):
        pid = C.traditional_pid(tuple(gains[k, 0, 0]))
        m = simulate(rear_case(pid, duration_s=8.0)).metrics
        assert got[k, 0, METRIC_COLUMNS.index("overshoot_m")] == m.overshoot_m


def test_the_pose_scheme_is_second_order_in_the_physics_substep():
    """Position error against a fine reference falls about 4x per doubling of substeps."""
    fine = simulate(rear_case(substeps=64, duration_s=8.0)).trace.columns
    errs = []
    for sub in (1, 2, 4):
        c = simulate(rear_case(substeps=sub, duration_s=8.0)).trace.columns
        errs.append(np.max(np.hypot(c["x"] - fine["x"], c["y"] - fine["y"])))
    ratios = [errs[0] / errs[1], errs[1] / errs[2]]
    assert all(3.0 < r < 5.5 for r in ratios), (errs, ratios)


def test_same_seed_same_trajectory_other_seed_other_noise():
    a = simulate(rear_case(noise=NOISY, seed=11)).trace.columns
    b = simulate(rear_case(noise=NOISY, seed=11)).trace.columns
    c = simulate(rear_case(noise=NOISY, seed=12)).trace.columns
    assert np.array_equal(a["x"], b["x"]) and np.array_equal(a["e_a"], b["e_a"])
    assert not np.array_equal(a["x"], c["x"])


def test_noise_free_run_ignores_the_seed():
    a = simulate(rear_case(seed=1)).trace.columns["x"]
    b = simulate(rear_case(seed=2)).trace.columns["x"]
    assert np.array_equal(a, b)


@pytest.mark.parametrize("smoothing", ["none", "error", "time"])
@pytest.mark.parametrize("scenario", ["rear", "random", "circle"])
def test_single_rule_knowledge_base_reproduces_the_traditional_pid(smoothing, scenario):
    gains = C.TRADITIONAL_GAINS
    one = RuleTable.single_rule(gains)
    expert = replace(C.expert(one), smoothing=C.Smoothing(mode=smoothing))
    tgt = target.resolve(scenario, seed=5)
    pid_run = simulate(Case(tgt, C.traditional_pid(gains), noise=NOISY, seed=5, duration_s=10))
    exp_run = simulate(Case(tgt, expert, noise=NOISY, seed=5, duration_s=10))
    for name in ("x", "y", "yaw", "u_linear", "u_angular", "i_a", "d_a"):
        assert np.array_equal(pid_run.trace.columns[name], exp_run.trace.columns[name]), name


def test_expert_without_smoothing_uses_the_hard_rule_gains():
    res = simulate(rear_case(C.expert(TABLE)))
    cols = res.trace.columns
    doc = kb.default_document()
    for k in range(0, len(res.trace), 50):
        expected = _blend_from_document(doc, cols["e_l"][k], cols["e_a"][k], 0.0, 0.0)
        assert [cols[g][k] for g in kb.GAIN_NAMES] == expected.tolist()


def test_recorded_terms_add_up_to_the_command_when_unsaturated():
    cols = simulate(rear_case(C.expert(TABLE))).trace.columns
    total = cols["p_l"] + cols["i_l"] + cols["d_l"]
    free = np.abs(total) < 0.8 / 4.0 - 1e-9
    assert free.sum() > 100
    assert np.allclose(total[free], cols["u_linear"][free], rtol=0, atol=1e-12)


def test_the_unsmoothed_output_is_the_hard_rules_and_equals_the_output_without_bands():
    smooth = simulate(rear_case(C.expert_smooth(TABLE))).trace.columns
    inside = smooth["smooth_weight"] < 1.0
    assert inside.sum() > 10
    assert not np.array_equal(smooth["u_angular"][inside], smooth["u_angular_raw"][inside])
    assert np.array_equal(smooth["u_angular"][~inside], smooth["u_angular_raw"][~inside])
    hard = simulate(rear_case(C.expert(TABLE))).trace.columns
    assert np.array_equal(hard["u_linear"], hard["u_linear_raw"])


def test_the_arrival_radius_holds_the_heading_command_near_the_target():
    # the UAV hovers over the UGV's goal; without a radius the bearing of a target a few
    # millimetres away swings and so does u_angular; with it, the heading holds
    case = rear_case(C.expert(TABLE), noise=NoiseParams(pose_std_m=0.003), seed=1,
                     duration_s=20.0)  # fmt: skip
    free = simulate(case).trace.columns
    held_case = replace(case, controller=C.expert(TABLE, arrival_radius_m=0.05))
    held = simulate(held_case).trace.columns
    inside = held["p_a"] == 0.0  # entered below 5 cm, left beyond 10 cm
    assert inside.sum() > 100
    assert np.all(held["e_l"][inside] <= 0.1)
    steady = inside[1:] & inside[:-1]
    assert np.abs(np.diff(held["u_angular"]))[steady].max() < 0.05  # the D term fading
    near = (free["e_l"][1:] < 0.05) & (free["e_l"][:-1] < 0.05)
    assert np.abs(np.diff(free["u_angular"]))[near].max() > 0.3  # what it removes


def test_memory_of_a_run_without_records_does_not_grow_with_its_length():
    def peak(steps):
        cases = [Case(target.random_motion(i), C.expert_smooth(TABLE),
                      duration_s=steps * 0.02) for i in range(200)]  # fmt: skip
        batch = Batch(cases)
        tracemalloc.start()
        try:
            batch.run(chunk_steps=500)
            return tracemalloc.get_traced_memory()[1]
        finally:
            tracemalloc.stop()

    short, long_ = peak(500), peak(10_000)
    assert long_ < 1.5 * short, (short, long_)


def test_a_long_batch_releases_the_gil():
    cases = [Case(target.random_motion(i), C.expert_smooth(TABLE), duration_s=40.0)
             for i in range(400)]  # fmt: skip
    batch = Batch(cases, parallel=False)
    batch.advance(1)
    done = threading.Event()
    counted = 0

    def run():
        batch.run(chunk_steps=2000)
        done.set()

    worker = threading.Thread(target=run)
    worker.start()
    while not done.is_set():
        counted += 1  # runs only while the worker's kernel call does not hold the GIL
    worker.join()
    assert counted > 10_000


def test_bad_cases_and_pools_are_refused_with_a_message():
    with pytest.raises(ValueError, match="control period"):
        Batch([rear_case(), replace(rear_case(), dt_s=0.01)])
    # The engine names the run option a bad parameter is (sim.params), not only in its text.
    for field, bad in (
        ("latency_s", rear_case(noise=NoiseParams(latency_s=5.0))),
        ("angle_band_deg", rear_case(C.expert_smooth(TABLE, C.Smoothing(angle_band_deg=90.0)))),
        ("distance_band_m",
         rear_case(C.expert_smooth(TABLE, C.Smoothing(distance_band_m=1e-300)))),
        ("mocap_rate_hz", rear_case(noise=NoiseParams(measurement_rate_hz=1e-20))),
    ):  # fmt: skip
        with pytest.raises(ParameterError) as err:
            Batch([bad])
        assert err.value.field == field
        assert str(err.value).startswith(f"{field}: ")
    with pytest.raises(ParameterError, match="smallest computable"):
        Batch([rear_case(C.expert_smooth(TABLE, C.Smoothing(distance_band_m=1e-300)))])
    with pytest.raises(ValueError, match="at least one"):
        Batch([])
    pool = Pool(1)
    with pytest.raises(KeyError, match="slot 0"):
        pool.reset(0)
    s = pool.add(rear_case(C.traditional_pid()))
    with pytest.raises(ValueError, match="no rule table"):
        pool.set_table(s, TABLE)
    with pytest.raises(ValueError, match="gains must have shape"):
        evaluate_gains([rear_case()], np.zeros((2, 3, 3)))
    with pytest.raises(ParameterError, match=r"^distance_thresholds_m\[1\]: .*increasing"):
        RuleTable(np.array([3.0, 2.0]), np.zeros(2, bool), np.zeros(0), np.zeros(0, bool),
                  np.zeros((3, 1, 6)), ("a", "b", "c"))  # fmt: skip


def test_a_gain_evaluator_packs_once_and_gives_every_generation_what_a_fresh_call_gives():
    from sim.engine import GainEvaluator

    cases = [rear_case(duration_s=3.0), Case(target.circle(), C.expert(TABLE), duration_s=2.0)]
    rng = np.random.default_rng(1)
    evaluate = GainEvaluator(cases)
    for _ in range(3):
        gains = TABLE.gains[None] * rng.uniform(0.5, 1.5, (4, 3, 3, 6))
        assert np.array_equal(evaluate(gains), evaluate_gains(cases, gains), equal_nan=True)
