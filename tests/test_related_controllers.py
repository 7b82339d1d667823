"""The controllers of the related work (pure-pursuit, scheduled-pid, tuned-pid): each follows
a hovering UAV to within the settling tolerance and a moving one with bounded error; pure
pursuit's arc is the geometric one; the scheduled PID is the crisp table at the cells' centres
and continuous across a threshold; each is selectable by `compare --controllers` and over REST.
"""

from __future__ import annotations

import json
import math
import re
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from fastapi.testclient import TestClient

import kb
from app.cli import main
from app.flags import options_markdown
from app.main import create_app
from app.settings import Settings
from sim import layout as L
from sim import params as P
from sim import pursuit
from sim.controllers import CONTROLLER_NAMES, PAPER_CONTROLLERS, make_controller
from sim.engine import Batch, simulate
from sim.expert import infer
from sim.scenarios import RunSpec, build_case
from sim.schedule import cell_centres, scheduled_gains_at
from sim.target import hold, resolve

NEW = ("pure-pursuit", "scheduled-pid", "tuned-pid")
TABLE = kb.default_document().to_table()


def case_of(controller: str, target: Any, **spec: Any) -> Any:
    return build_case(RunSpec(controller=controller, **spec), TABLE, target)


def test_every_controller_name_is_one_the_engine_builds() -> None:
    assert set(NEW) <= set(CONTROLLER_NAMES)
    assert PAPER_CONTROLLERS == ("pid", "expert", "expert-smooth")
    assert [make_controller(n, TABLE).name for n in CONTROLLER_NAMES] == list(CONTROLLER_NAMES)
    with pytest.raises(P.ParameterError) as exc:
        make_controller("pure-persuit", TABLE)
    assert exc.value.field == "controller" and "pure-persuit" in exc.value.message


# --- following ---------------------------------------------------------------------------


@pytest.mark.parametrize("controller", NEW)
@pytest.mark.parametrize("where", [(3.0, 1.0), (-2.0, 2.5), (0.5, -4.0)])
def test_a_hovering_uav_is_reached_within_the_settling_tolerance(
    controller: str, where: tuple[float, float]
) -> None:
    case = case_of(controller, hold(*where), duration_s=25.0)
    result = simulate(case)
    c = result.trace.columns
    final = math.hypot(c["target_x"][-1] - c["x"][-1], c["target_y"][-1] - c["y"][-1])
    start = math.hypot(*where)
    assert final < case.metrics.tolerance_m, (controller, where, final)
    assert result.metrics.time_cost_s is not None and result.metrics.time_cost_s < 20.0
    assert start > 10 * case.metrics.tolerance_m  # it had somewhere to go


@pytest.mark.parametrize("controller", NEW)
@pytest.mark.parametrize("scenario", ["rear", "circle"])
def test_a_moving_uav_is_followed_with_bounded_error(controller: str, scenario: str) -> None:
    """Rear: the UAV flies behind the UGV; circle: a steady turn (where every controller
    lags). From 10 s on the distance stays within 1.5 times the largest of the paper's
    expert-smooth on the same flight (and within 1 m), and the run's average deviation within
    twice its."""
    target = resolve(scenario)
    batch = Batch([case_of(n, target) for n in (controller, "expert-smooth")])
    rec = batch.advance(1000, record=True)
    assert rec is not None
    mine, reference = batch.metrics()
    assert np.all(np.isfinite(rec[0, :, L.R_EL]))
    worst, worst_ref = (float(rec[i, 500:, L.R_EL].max()) for i in (0, 1))  # from 10 s on
    assert worst < min(1.5 * worst_ref, 1.0), (controller, scenario, worst, worst_ref)
    assert mine.average_deviation_m < 2.0 * reference.average_deviation_m


# --- pure pursuit's geometry -------------------------------------------------------------


def arc_centre(robot: tuple[float, float, float], point: tuple[float, float]) -> np.ndarray:
    """The centre of the circle through the robot, tangent to its heading, through the point:
    the intersection of the robot's normal with the perpendicular bisector of robot-point."""
    x, y, yaw = robot
    r = np.array([x, y])
    p = np.array(point)
    n = np.array([-math.sin(yaw), math.cos(yaw)])
    # r + s n = m + u b, with m the chord's midpoint and b perpendicular to the chord
    m = 0.5 * (r + p)
    chord = p - r
    b = np.array([-chord[1], chord[0]])
    s, _ = np.linalg.solve(np.column_stack([n, -b]), m - r)
    return r + s * n


def test_pure_pursuits_curvature_is_the_arc_through_the_goal_at_sampled_poses() -> None:
    """Through the kernel: with the lookahead beyond the UAV, the goal is the UAV itself; the
    first period's commands give omega / v, which must be the signed curvature 1/R of the
    circle tangent to the heading through the UAV, its centre found by solving for it."""
    rng = np.random.default_rng(19)
    checked = 0
    cases, expected = [], []
    while len(cases) < 200:
        yaw = rng.uniform(-math.pi, math.pi)
        x, y = rng.uniform(-3, 3, 2)
        tx, ty = rng.uniform(-5, 5, 2)
        fwd = (tx - x) * math.cos(yaw) + (ty - y) * math.sin(yaw)
        if fwd <= 0.05 or math.hypot(tx - x, ty - y) < 0.2:
            continue  # ahead of the robot (a goal behind turns it on +-2/d: below)
        centre = arc_centre((x, y, yaw), (tx, ty))
        radius = math.hypot(*(centre - (x, y)))
        left = (centre - (x, y)) @ (-math.sin(yaw), math.cos(yaw)) > 0
        expected.append((1.0 if left else -1.0) / radius)
        cases.append(case_of("pure-pursuit", hold(tx, ty), start=(x, y, math.degrees(yaw)),
                             lookahead_m=50.0, duration_s=0.02))  # fmt: skip
    rec = Batch(cases).advance(1, record=True)
    assert rec is not None
    u_l, u_a = rec[:, 0, L.R_UL], rec[:, 0, L.R_UA]
    assert np.all(u_l > 0)
    np.testing.assert_allclose(u_a / u_l, expected, rtol=1e-9, atol=1e-12)
    checked = len(cases)
    assert checked == 200


def test_a_goal_behind_the_robot_turns_it_on_the_arc_of_its_distance() -> None:
    for y_r in (0.7, -0.7, 0.0):
        kappa = pursuit.arc_curvature(-1.0, y_r)
        assert kappa == pytest.approx(math.copysign(2.0, y_r) / math.hypot(1.0, y_r), rel=1e-12)
    assert pursuit.arc_curvature(0.0, 0.0) == 0.0


def test_the_goal_on_the_track_is_at_the_lookahead() -> None:
    """A straight track along y = 1 from x = 0 to x = 6 (the UAV at its end), the robot at
    the origin facing +x: the goal is the track's point at the lookahead, ahead of the robot."""
    st = np.zeros(L.N_STATE)
    for x in np.arange(0.0, 6.01, 0.25):
        pursuit.remember_track(st, 0.2, float(x), 1.0)
    assert st[pursuit.S_PP_COUNT] == min(25, pursuit.TRACK_POINTS)
    for lookahead in (1.5, 2.0, 3.7):
        gx, gy = pursuit.goal_point(st, lookahead, (0.0, 0.0, 0.0), (6.0, 1.0))
        assert math.hypot(gx, gy) == pytest.approx(lookahead, rel=1e-12)
        assert gy == pytest.approx(1.0) and gx == pytest.approx(math.sqrt(lookahead**2 - 1))
    # the UAV nearer than the lookahead: the UAV itself
    assert pursuit.goal_point(st, 7.0, (0.0, 0.0, 0.0), (6.0, 1.0)) == (6.0, 1.0)
    # facing away from the track: its points behind end the walk at the UAV
    assert pursuit.goal_point(st, 1.5, (0.0, 0.0, math.pi), (6.0, 1.0)) == (6.0, 1.0)


def test_a_track_point_is_kept_only_once_the_uav_has_moved_the_spacing() -> None:
    st = np.zeros(L.N_STATE)
    for x in (0.0, 0.05, 0.1, 0.19, 0.2, 0.3, 0.41):
        pursuit.remember_track(st, 0.2, x, 0.0)
    kept = [st[pursuit.S_PP_BUF + 2 * k] for k in range(int(st[pursuit.S_PP_COUNT]))]
    assert kept == [0.0, 0.2, 0.41]
    for k in range(100):  # the ring keeps the newest TRACK_POINTS
        pursuit.remember_track(st, 0.2, 1.0 + k, 0.0)
    assert st[pursuit.S_PP_COUNT] == pursuit.TRACK_POINTS
    newest = pursuit.S_PP_BUF + 2 * ((int(st[pursuit.S_PP_HEAD]) - 1) % pursuit.TRACK_POINTS)
    assert st[newest] == 100.0


def test_pure_pursuits_speed_comes_from_the_distance_within_the_vehicles_limits() -> None:
    """Straight ahead (kappa = 0): v = k_v (d - standoff), capped at v_max; a sharp turn at
    the turn-rate limit lowers v so that omega = w_max."""
    spec = {"lookahead_m": 50.0, "pursuit_speed_gain": 0.5, "standoff_m": 0.4,
            "duration_s": 0.02}  # fmt: skip
    cases = [case_of("pure-pursuit", hold(d, 0.0), **spec) for d in (0.3, 1.0, 2.0, 9.0)]
    sharp = {**spec, "pursuit_speed_gain": 5.0, "standoff_m": 0.0}
    cases.append(case_of("pure-pursuit", hold(0.1, 0.5), **sharp))
    rec = Batch(cases).advance(1, record=True)
    assert rec is not None
    scale, v_max, w_max = 4.0, 0.8, 3.0
    v = rec[:, 0, L.R_UL] * scale
    np.testing.assert_allclose(v[:4], [0.0, 0.3, 0.8, v_max], rtol=1e-12, atol=1e-15)
    assert rec[:4, 0, L.R_UA].tolist() == [0.0] * 4
    kappa = 2 * 0.5 / (0.1**2 + 0.5**2)  # 0.8 m/s on it would turn at 3.08 rad/s
    assert rec[4, 0, L.R_UA] * scale == pytest.approx(w_max, rel=1e-12)
    assert v[4] == pytest.approx(w_max / kappa, rel=1e-12) and v[4] < v_max


# --- the scheduled PID -------------------------------------------------------------------


def test_the_scheduled_pid_is_the_crisp_table_at_the_cells_centres() -> None:
    rows, cols = cell_centres(TABLE)
    d, a = TABLE.distance_thresholds_m, TABLE.angle_thresholds_rad
    np.testing.assert_allclose(rows, [d[0] / 2, (d[0] + d[1]) / 2, d[1] + (d[1] - d[0]) / 2])
    np.testing.assert_allclose(cols, [a[0] / 2, (a[0] + a[1]) / 2, (a[1] + math.pi) / 2])
    for r, e_l in enumerate(rows):
        for c, e_a in enumerate(cols):
            g, rule, share = scheduled_gains_at(TABLE, e_l, e_a)
            crisp = infer(TABLE, float(e_l), float(e_a))
            assert crisp.rule == rule == r * TABLE.n_cols + c and share == 1.0
            np.testing.assert_allclose(g, TABLE.gains[r, c], rtol=0, atol=1e-15)
            np.testing.assert_allclose(g, list(crisp.gains.values()), rtol=0, atol=1e-15)


def test_the_kernel_runs_the_scheduled_gains() -> None:
    """The first period's recorded gains of a scheduled-pid run equal scheduled_gains_at the
    errors it measured, at a centre (the cell's gains) and between centres."""
    rows, cols = cell_centres(TABLE)
    points = [(rows[1], cols[0]), (rows[2], cols[1]), (4.4, math.radians(75)), (2.2, 2.0)]
    cases = [case_of("scheduled-pid", hold(e * math.cos(b), e * math.sin(b)), duration_s=0.02)
             for e, b in points]  # fmt: skip
    rec = Batch(cases).advance(1, record=True)
    assert rec is not None
    for i, (e_l, e_a) in enumerate(points):
        g, rule, share = scheduled_gains_at(TABLE, e_l, e_a)
        np.testing.assert_allclose(rec[i, 0, L.R_GAIN0 : L.R_GAIN0 + 6], g, rtol=1e-12)
        assert rec[i, 0, L.R_RULE] == rule and rec[i, 0, L.R_SHARE] == pytest.approx(share)
    np.testing.assert_allclose(rec[0, 0, L.R_GAIN0 : L.R_GAIN0 + 6], TABLE.gains[1, 0])


def test_the_scheduled_pid_is_continuous_across_a_threshold_where_the_table_jumps() -> None:
    eps = 1e-9
    thresholds = [(t, 0.3) for t in TABLE.distance_thresholds_m] + [
        (4.0, t) for t in TABLE.angle_thresholds_rad]  # fmt: skip
    for e_l, e_a in thresholds:
        is_distance = e_a == 0.3
        below = (e_l - eps, e_a) if is_distance else (e_l, e_a - eps)
        above = (e_l + eps, e_a) if is_distance else (e_l, e_a + eps)
        smooth = [scheduled_gains_at(TABLE, *pt)[0] for pt in (below, above)]
        crisp = [np.array(list(infer(TABLE, *pt).gains.values())) for pt in (below, above)]
        assert np.max(np.abs(crisp[1] - crisp[0])) > 0.01  # the table switches here
        assert np.max(np.abs(smooth[1] - smooth[0])) < 1e-6  # the schedule does not


def test_the_scheduled_pid_holds_the_gains_beyond_the_outer_centres() -> None:
    rows, _ = cell_centres(TABLE)
    for e_l, e_a, r, c in [(0.01, 0.0, 0, 0), (50.0, math.pi, 2, 2), (rows[2] + 3, 0.0, 2, 0)]:
        g, _, _ = scheduled_gains_at(TABLE, e_l, e_a)
        np.testing.assert_allclose(g, TABLE.gains[r, c])


def test_the_scheduled_pid_reports_the_nearest_cell_and_its_weight() -> None:
    rows, cols = cell_centres(TABLE)
    e_l = rows[0] + 0.25 * (rows[1] - rows[0])  # a quarter of the way to the next centre
    g, rule, share = scheduled_gains_at(TABLE, e_l, cols[0])
    assert rule == 0 and share == pytest.approx(0.75)
    np.testing.assert_allclose(g, 0.75 * TABLE.gains[0, 0] + 0.25 * TABLE.gains[1, 0])


# --- the tuned PID -----------------------------------------------------------------------


def test_the_tuned_pid_flies_the_stored_tuned_gains() -> None:
    """kb/data/tuned_pid.json (written by scripts/tune-pid) is the controller's data: its one
    rule's gains are sim.params.TUNED_PID_GAINS, and tuned-pid is the fixed-gain PID with
    them."""
    doc = json.loads((Path(kb.__file__).parent / "data" / "tuned_pid.json").read_text())
    rule = doc["rules"][0][0]
    stored = tuple(rule[ch][k] for ch in ("angular", "linear") for k in ("kp", "ki", "kd"))
    assert stored == P.TUNED_PID_GAINS
    provenance = json.loads(doc["notes"])  # expertpid tune's, with the command and the date
    assert {"command", "budget", "seeds", "date", "evaluations"} <= set(provenance)
    assert provenance["controller"] == "pid" and provenance["kind"] == "expertpid-tune/1"
    assert provenance["command"].startswith("expertpid tune --controller pid")
    target = resolve("random", 4)
    tuned = simulate(case_of("tuned-pid", target))
    as_pid = simulate(case_of("pid", target, pid_gains=stored))
    assert tuned.metrics == as_pid.metrics
    assert tuned.metrics != simulate(case_of("pid", target)).metrics


# --- everywhere a controller is chosen ---------------------------------------------------


def test_compare_runs_the_controllers_named_in_their_order(capsys: Any) -> None:
    code = main(["compare", "--scenario", "rear", "--duration", "4", "--controllers",
                 "pure-pursuit,pid,scheduled-pid", "--json"])  # fmt: skip
    out = json.loads(capsys.readouterr().out)
    assert code == 0 and list(out) == ["pure-pursuit", "pid", "scheduled-pid"]
    for name in out:  # each as `run --controller NAME` gives it
        assert main(["run", "--scenario", "rear", "--duration", "4", "--controller", name,
                     "--json"]) == 0  # fmt: skip
        assert json.loads(capsys.readouterr().out) == out[name]
    assert main(["compare", "--scenario", "rear", "--duration", "4", "--json"]) == 0
    assert list(json.loads(capsys.readouterr().out)) == list(PAPER_CONTROLLERS)


@pytest.mark.parametrize(
    ("value", "words"),
    [("pid,pure-persuit", "'pure-persuit' is not one of"), ("pid,pid", "'pid' is named twice"),
     ("", "'' is not one of")],
)  # fmt: skip
def test_compare_refuses_a_bad_controller_naming_it(capsys: Any, value: str, words: str) -> None:
    code = main(["compare", "--scenario", "rear", "--controllers", value])
    err = capsys.readouterr().err
    assert code == 2 and "--controllers" in err and words in err and "Traceback" not in err


def test_run_refuses_a_bad_pursuit_option_naming_its_flag(capsys: Any) -> None:
    code = main(["run", "--controller", "pure-pursuit", "--lookahead", "0"])
    err = capsys.readouterr().err
    assert code == 2 and "--lookahead: must be > 0" in err


@pytest.fixture
def client(tmp_path: Path) -> Any:
    with TestClient(create_app(Settings(db_url=f"sqlite:///{tmp_path / 'kb.db'}"))) as c:
        yield c


def test_rest_compare_takes_the_controllers_and_names_a_bad_one(client: TestClient) -> None:
    body = {"scenario": "circle", "duration_s": 3.0, "trajectory_points": 10,
            "controllers": ["tuned-pid", "pure-pursuit"]}  # fmt: skip
    r = client.post("/api/compare", json=body)
    assert r.status_code == 200, r.text
    out = r.json()
    assert list(out["metrics"]) == ["tuned-pid", "pure-pursuit"]
    assert set(out["trajectories"]) == {"tuned-pid", "pure-pursuit", "reference"}
    assert main(["compare", "--scenario", "circle", "--duration", "3", "--controllers",
                 "tuned-pid,pure-pursuit", "--json"]) == 0  # fmt: skip
    r = client.post("/api/compare", json={**body, "controllers": ["pid", "fuzzy-pd"]})
    assert r.status_code == 422
    assert "controllers[1]" in r.text and "fuzzy-pd" in r.text
    r = client.post("/api/compare", json={**body, "lookahead_m": -1})
    assert r.status_code == 422 and "lookahead_m" in r.text


def test_the_page_offers_every_controller(client: TestClient) -> None:
    meta = client.get("/api/meta").json()
    assert meta["controllers"] == list(CONTROLLER_NAMES)


def test_docs_model_lists_the_controllers_options_as_the_parameters_define_them() -> None:
    text = (Path(__file__).resolve().parent.parent / "docs" / "model.md").read_text()
    m = re.search(r"<!-- options:related -->\n(.*?)\n<!-- /options:related -->", text, re.S)
    assert m is not None
    names = ("controller", "lookahead_m", "pursuit_speed_gain", "standoff_m", "track_spacing_m")
    assert m.group(1) == options_markdown(names)


@pytest.mark.slow
@pytest.mark.parametrize("controller", ["pure-pursuit", "scheduled-pid", "fuzzy-pid"])
def test_a_session_over_rest_runs_a_new_controller_as_expertpid_run_does(
    tmp_path: Path, capsys: Any, controller: str
) -> None:
    """A real server: a session created with the controller (and a pursuit option) runs to
    its end; its run log is `expertpid run --trace`'s file for the same options, byte for
    byte, and its settings name the controller."""
    from live_support import LiveServer

    opts = {"scenario": "circle", "controller": controller, "duration_s": 2.0,
            "lookahead_m": 0.5}  # fmt: skip
    with LiveServer(tmp_path, max_sessions=2) as server, server.client() as http:
        r = http.post("/api/sessions", json={**opts, "real_time_factor": 10.0})
        assert r.status_code == 201, r.text
        sid = r.json()["id"]
        assert r.json()["settings"]["controller"] == controller
        assert http.post(f"/api/sessions/{sid}/start").status_code == 200
        for _ in range(300):  # 2 simulated seconds at 10x: about 0.2 s of wall time
            s = http.get(f"/api/sessions/{sid}").json()
            if s["state"] == "paused" and s["t"] > 1.9:
                break
            time.sleep(0.05)
        assert s["state"] == "paused" and s["t"] == pytest.approx(2.0)
        log = http.get(f"/api/sessions/{sid}/log.csv")
        assert log.status_code == 200
        bad = http.post("/api/sessions", json={**opts, "controller": "pure-persuit"})
        assert bad.status_code == 422 and "controller" in bad.text
        http.delete(f"/api/sessions/{sid}")
    trace = tmp_path / "trace.csv"
    argv = ["run", "--scenario", "circle", "--controller", controller, "--duration", "2",
            "--lookahead", "0.5", "--trace", str(trace)]  # fmt: skip
    assert main(argv) == 0
    capsys.readouterr()
    assert log.content == trace.read_bytes()


def test_an_exercise_runs_a_new_controller_and_names_a_bad_one() -> None:
    """An exercise's case may name any controller (scheduled-pid reads the student's table);
    its figure is the engine's run of that case; a misspelt controller is refused, named."""
    from app.exercises import ExerciseError, check, compile_document, parse_exercise

    text = """
id: scheduled
title: The schedule between the cells
text: Tune the table for the scheduled PID.
cases:
  - scenario: rear
    seeds: [0]
    options: {controller: scheduled-pid, duration_s: 6}
may_change: ["rules[*][*].*"]
goals:
  - metric: overshoot_m
    below: 1.0
"""
    ex = parse_exercise(text, "scheduled.yaml")
    doc = kb.default_document()
    result = check(ex, compile_document(doc))
    case = case_of("scheduled-pid", resolve("rear"), duration_s=6.0)
    overshoot = next(g for g in result["goals"] if g["metric"] == "overshoot_m")
    assert overshoot["figure"] == simulate(case).metrics.overshoot_m
    assert (
        overshoot["figure"]
        != simulate(case_of("expert-smooth", resolve("rear"), duration_s=6.0)).metrics.overshoot_m
    )
    with pytest.raises(ExerciseError) as exc:
        parse_exercise(text.replace("scheduled-pid", "schedule-pid"), "bad.yaml")
    assert "controller" in str(exc.value) and "schedule-pid" in str(exc.value)
