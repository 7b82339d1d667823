"""Switching gains without a bump, beside the cubic: the PID in velocity form, the integral
re-initialised at a switch (bumpless transfer), a first-order filter on the gains and a rate
limit on the commands (docs/model.md). Each is checked against its equation worked by hand
from the recorded errors, gains and commands of a run of the kernel."""

import itertools
import json
import math
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from fastapi.testclient import TestClient

import kb
from app.cli import main
from app.main import create_app
from app.settings import Settings
from sim import controllers as C
from sim import params as P
from sim import target
from sim.engine import Case, simulate
from sim.params import ParameterError

ROOT = Path(__file__).resolve().parent.parent
TABLE = kb.default_document().to_table()
DT = 0.02
TAU_D = C.ControllerSpec("x", 0, TABLE).derivative_tau_s
LIMIT_L = 0.8 / 4.0  # the driver's speed limit in command units (defaults of VehicleParams)
LIMIT_A = 3.0 / 4.0
MOVING = {
    "rear": lambda: target.rear(),
    "random": lambda: target.random_motion(5),
}


def _trace(mode: str, scenario: str = "rear", duration_s: float = 12.0, **kw: float):
    ctl = C.expert_smooth(TABLE, C.Smoothing(mode=mode, **kw))  # type: ignore[arg-type]
    res = simulate(Case(MOVING[scenario](), ctl, duration_s=duration_s))
    return res.trace.columns, res.metrics


def _filtered_derivative(e: np.ndarray, angle: bool) -> np.ndarray:
    """The derivative filter of sim.pid worked out again: d_0 = 0, then
    d_k = d_{k-1} + dt / (tau + dt) * ((e_k - e_{k-1}) / dt - d_{k-1})."""
    alpha = DT / (TAU_D + DT)
    d = np.zeros(len(e))
    for k in range(1, len(e)):
        de = e[k] - e[k - 1]
        if angle:
            de = math.atan2(math.sin(de), math.cos(de))
        d[k] = d[k - 1] + alpha * (de / DT - d[k - 1])
    return d


CHANNELS = {  # channel: (error, command, gains kp, ki, kd, limit, wrapped)
    "linear": ("e_l", "u_linear", ("kp_l", "ki_l", "kd_l"), LIMIT_L, False),
    "angular": ("e_a", "u_angular", ("kp_a", "ki_a", "kd_a"), LIMIT_A, True),
}


def _error_change_part(c, channel: str, k: int) -> float:
    """u_k - u_{k-1} of a PID whose gains were those of period k at periods k-1 and k: the
    part of the output's change due to the error's change alone."""
    e_name, _, (kp, ki, kd), _, wrapped = CHANNELS[channel]
    e = c[e_name]
    d = _filtered_derivative(e, wrapped)
    de = e[k] - e[k - 1]
    if wrapped:
        de = math.atan2(math.sin(de), math.cos(de))
    return c[kp][k] * de + c[ki][k] * e[k] * DT + c[kd][k] * (d[k] - d[k - 1])


def _gain_changes(c, channel: str) -> list[int]:
    """Periods where kp or kd of the channel changed and the output is clear of its limit."""
    _, u_name, (kp, _, kd), limit, _ = CHANNELS[channel]
    u = c[u_name]
    changed = (np.diff(c[kp]) != 0) | (np.diff(c[kd]) != 0)
    ks = np.flatnonzero(changed) + 1
    return [int(k) for k in ks if abs(u[k]) < 0.99 * limit and abs(u[k - 1]) < 0.99 * limit]


@pytest.mark.parametrize("scenario", list(MOVING))
@pytest.mark.parametrize("mode", ["velocity", "bumpless"])
def test_at_a_gain_change_the_output_moves_by_the_error_change_part_alone(mode, scenario):
    """velocity: u_k = u_{k-1} + kp (e_k - e_{k-1}) + ki e_k dt + kd (d_k - d_{k-1}) at the
    new gains; bumpless: the same at the period of the switch (the integral re-initialised
    to i = u_prev - kp_new e_prev - kd_new d_prev). The plain PID jumps by the gain change
    times the previous error on top of that: the check tells them apart."""
    c, _ = _trace(mode, scenario, 30.0)
    plain, _ = _trace("none", scenario, 30.0)
    checked = 0
    for channel, (_, u_name, *_rest) in CHANNELS.items():
        for k in _gain_changes(c, channel):
            jump = c[u_name][k] - c[u_name][k - 1]
            assert jump == pytest.approx(_error_change_part(c, channel, k), abs=1e-12), (
                channel, k)  # fmt: skip
            checked += 1
    assert checked >= 3
    # The position form at its own switches: off the error change's part by the gain step.
    misses = [abs(plain[u][k] - plain[u][k - 1] - _error_change_part(plain, ch, k))
              for ch, (_, u, *_r) in CHANNELS.items()
              for k in _gain_changes(plain, ch)]  # fmt: skip
    assert max(misses) > 1e-3


def test_the_velocity_form_between_switches_is_the_plain_pid():
    """Away from saturation and switches, both forms of the PID give the same commands: the
    velocity form sums to the position form (its integral is u - p - d)."""
    c, _ = _trace("velocity", duration_s=12.0)
    i_l = c["u_linear"] - c["p_l"] - c["d_l"]
    assert np.allclose(i_l, c["i_l"], atol=1e-12)
    # the first period: u_0 = kp e_0 + ki e_0 dt (no derivative yet), as the position form
    u0 = c["kp_a"][0] * c["e_a"][0] + c["ki_a"][0] * c["e_a"][0] * DT
    assert c["u_angular"][0] == pytest.approx(min(max(u0, -LIMIT_A), LIMIT_A), abs=1e-15)


def test_bumpless_leaves_the_output_as_the_plain_pid_until_the_first_switch():
    c, _ = _trace("bumpless")
    plain, _ = _trace("none")
    first = int(np.flatnonzero(np.diff(plain["rule"]) != 0)[0]) + 1
    assert np.array_equal(c["u_angular"][:first], plain["u_angular"][:first])
    assert not np.array_equal(c["u_angular"][: first + 50], plain["u_angular"][: first + 50])


@pytest.mark.parametrize("tau", [0.1, 0.4])
def test_the_filtered_gains_follow_the_first_order_response_in_closed_form(tau):
    """Between two rule switches the rule's gains g are held, so from the gains g_0 in force
    before the switch at period k0: g_f(k0 + m) = g + (g_0 - g) exp(-(m + 1) dt / tau)."""
    c, _ = _trace("filter", "random", 30.0, gain_filter_tau_s=tau)
    na = len(TABLE.angle_thresholds_rad) + 1
    rule = c["rule"].astype(int)
    held = TABLE.gains[rule // na, rule % na]  # the matched rule's own gains [steps, 6]
    got = np.stack([c[g] for g in kb.GAIN_NAMES], axis=1)
    starts = [0, *(np.flatnonzero(np.diff(rule) != 0) + 1), len(rule)]
    assert len(starts) >= 5
    assert np.array_equal(got[0], held[0])  # the filter starts at the first rule's gains
    for k0, k1 in itertools.pairwise(starts[1:]):
        m = np.arange(k1 - k0)[:, None]
        expected = held[k0] + (got[k0 - 1] - held[k0]) * np.exp(-(m + 1) * DT / tau)
        assert np.allclose(got[k0:k1], expected, rtol=0, atol=1e-12)
    assert not np.allclose(got, held)  # the filter acts


@pytest.mark.parametrize("scenario", list(MOVING))
def test_the_rate_limit_is_never_exceeded_and_is_the_identity_where_not_reached(scenario):
    rate_l, rate_a = 0.2, 0.5
    c, m = _trace("rate", scenario, rate_limit_linear=rate_l, rate_limit_angular=rate_a)
    at_limit = 0
    for u, rate in (("u_linear", rate_l), ("u_angular", rate_a)):
        steps = np.abs(np.diff(np.concatenate([[0.0], c[u]])))  # from rest
        assert steps.max() <= rate * DT * (1 + 1e-12)
        at_limit += int(np.sum(steps >= rate * DT * (1 - 1e-9)))
        # where the channel's own change is within the limit, the command is it, exactly
        raw = c[u + "_raw"]
        prev = np.concatenate([[0.0], c[u][:-1]])
        free = np.abs(raw - prev) <= rate * DT * (1 - 1e-9)
        assert free.sum() > 100 and np.array_equal(c[u][free], raw[free])
    assert at_limit >= 20  # the limit is in force somewhere
    jumps = m.max_control_jump
    assert jumps["linear"] <= rate_l * DT * (1 + 1e-12)
    assert jumps["angular"] <= rate_a * DT * (1 + 1e-12)


def test_a_rate_limit_never_reached_is_the_identity():
    c, _ = _trace("rate", "random", rate_limit_linear=1e4, rate_limit_angular=1e4)
    plain, _ = _trace("none", "random")
    for col in ("u_linear", "u_angular", "x", "y", "yaw"):
        assert np.array_equal(c[col], plain[col]), col


MODES = ["velocity", "bumpless", "filter", "rate"]


def _hold(mode: str):
    ctl = C.expert_smooth(TABLE, C.Smoothing(mode=mode))
    return simulate(Case(target.hold(2.0, 1.5), ctl, duration_s=15.0)).trace.columns


@pytest.mark.parametrize("mode", ["bumpless", "filter", "rate"])
def test_each_mode_reaches_a_static_target(mode):
    c = _hold(mode)
    assert c["e_l"][0] == pytest.approx(2.5)
    assert np.max(c["e_l"][-100:]) < 0.1  # the last 2 s within the settling tolerance


def test_the_velocity_form_without_integral_action_stops_where_its_increments_sum_to_zero():
    """Table 1 has ki_l = 0 in every rule: the linear channel in velocity form has no integral
    action, and its first output is clamped (kp_l e_0 > limit), so the distance the clamp
    took is never made up: u_end = u_0 + kp_l (e_end - e_0) + kd_l (0 - 0) = 0 at rest, the
    UGV stops at e_0 - u_0 / kp_l (bounded, short of the target)."""
    c = _hold("velocity")
    assert np.all(c["kp_l"] == c["kp_l"][0]) and np.all(c["ki_l"] == 0.0)  # one row of gains
    assert c["u_linear"][0] == LIMIT_L
    stop = c["e_l"][0] - c["u_linear"][0] / c["kp_l"][0]
    assert np.max(c["e_l"]) <= c["e_l"][0] + 1e-12
    assert c["e_l"][-1] == pytest.approx(stop, abs=2e-3)
    assert stop > 1.0  # far off: what the plain PID (position form) does not do
    assert np.max(_hold("none")["e_l"][-100:]) < 0.1


@pytest.mark.parametrize("scenario", list(MOVING))
@pytest.mark.parametrize("mode", MODES)
def test_each_mode_follows_a_moving_target_with_bounded_error(mode, scenario):
    """As close as the cubic (error) smoothing within a factor, and never lost."""
    c, m = _trace(mode, scenario, duration_s=20.0)
    _, cubic = _trace("error", scenario, duration_s=20.0)
    assert np.max(c["e_l"][250:]) < 3.0  # after the first 5 s: never more than 3 m behind
    assert m.average_deviation_m < 2.0 * cubic.average_deviation_m + 0.05


BAD = [
    ({"mode": "cubic"}, "smoothing", "'cubic' is not one of error, time, velocity"),
    ({"mode": "filter", "gain_filter_tau_s": 0.0}, "gain_filter_tau_s",
     "must be finite and in (0, 60] s"),
    ({"mode": "filter", "gain_filter_tau_s": math.nan}, "gain_filter_tau_s", "(got nan)"),
    ({"mode": "rate", "rate_limit_linear": -1.0}, "rate_limit_linear", "in (0, 10000] units/s"),
    ({"mode": "rate", "rate_limit_angular": math.inf}, "rate_limit_angular", "(got inf)"),
]  # fmt: skip


@pytest.mark.parametrize(("kw", "field", "message"), BAD)
def test_bad_switching_values_are_refused_naming_the_option(kw, field, message):
    ctl = C.expert_smooth(TABLE, C.Smoothing(**kw))
    with pytest.raises(ParameterError) as err:
        Case(target.rear(), ctl).validate()
    assert err.value.field == field
    assert message in err.value.message
    assert P.PARAMS[field].name == field  # a run option of that name exists


CLI_BAD = [
    (["--smoothing", "cubic"], "--smoothing: invalid choice: 'cubic' (choose from 'error', "
     "'time', 'velocity', 'bumpless', 'filter', 'rate')"),
    (["--smoothing", "filter", "--gain-filter-tau", "0"], "--gain-filter-tau: must be > 0"),
    (["--smoothing", "rate", "--rate-limit-linear", "-2"], "--rate-limit-linear: must be > 0"),
    (["--rate-limit-angular", "nan"], "--rate-limit-angular: must be a finite number"),
]  # fmt: skip


@pytest.mark.parametrize(("args", "message"), CLI_BAD)
def test_the_command_line_refuses_bad_switching_values_with_exit_2(args, message):
    proc = subprocess.run([sys.executable, "-m", "app.cli", "run", "--duration", "1", *args],
                          capture_output=True, text=True, timeout=120, cwd=ROOT)  # fmt: skip
    assert proc.returncode == 2, proc.stderr
    assert message in proc.stderr
    assert "Traceback" not in proc.stderr and proc.stdout == ""


@pytest.fixture(scope="module")
def client(tmp_path_factory: pytest.TempPathFactory) -> Iterator[TestClient]:
    path = tmp_path_factory.mktemp("switch") / "kb.db"
    settings = Settings(db_url=f"sqlite:///{path}", scene_view=False, client_check_burst=1000)
    with TestClient(create_app(settings)) as c:
        yield c


@pytest.mark.parametrize(
    ("body", "field"),
    [
        ({"smoothing": "cubic"}, "smoothing: "),
        ({"smoothing": "filter", "gain_filter_tau_s": 0}, "gain_filter_tau_s: "),
        ({"smoothing": "rate", "rate_limit_linear": -1.0}, "rate_limit_linear: "),
        ({"rate_limit_angular": "4"}, "rate_limit_angular: "),
    ],
)
def test_rest_refuses_bad_switching_values_naming_the_field(client, body, field):
    for path in ("/api/compare", "/api/sessions"):
        r = client.post(path, json={**body, "duration_s": 1.0})
        assert r.status_code == 422, (path, r.text)
        assert any(p.startswith(field) for p in r.json()["problems"]), (path, r.json())


def test_a_session_runs_each_switching_mode_and_reports_its_settings(client):
    modes = (("velocity", {}), ("bumpless", {}), ("filter", {"gain_filter_tau_s": 0.2}),
             ("rate", {"rate_limit_linear": 0.3, "rate_limit_angular": 2.0}))  # fmt: skip
    for mode, extra in modes:
        r = client.post("/api/sessions", json={"scenario": "rear", "smoothing": mode, **extra})
        assert r.status_code in (200, 201), r.text
        s = r.json()
        assert s["settings"]["smoothing"] == mode
        for k, v in extra.items():
            assert s["settings"][k] == v
        client.delete(f"/api/sessions/{s['id']}")


def _cli(capsys, *args: str) -> tuple[int, str, str]:
    code = main(list(args))
    out, err = capsys.readouterr()
    return code, out, err


def test_compare_runs_expert_smooth_once_per_smoothing_as_single_runs_do(capsys, client):
    opts = ("--scenario", "rear", "--seed", "3", "--duration", "8")
    code, out, _ = _cli(capsys, "compare", *opts, "--smoothings", "all", "--json")
    assert code == 0
    got = json.loads(out)
    labels = ["pid", "expert", *(f"expert-smooth:{m}" for m in P.SMOOTHING.choices)]
    assert list(got) == labels
    for mode in P.SMOOTHING.choices:
        _, one, _ = _cli(capsys, "run", *opts, "--controller", "expert-smooth", "--smoothing",
                         mode, "--json")  # fmt: skip
        assert got[f"expert-smooth:{mode}"] == json.loads(one), mode
        assert set(got[f"expert-smooth:{mode}"]["max_switch_jump"]) == {"linear", "angular"}
    # the smoothing changes what expert-smooth does: no two modes give the same run
    runs = {json.dumps(got[label], sort_keys=True) for label in labels[2:]}
    assert len(runs) == len(P.SMOOTHING.choices)
    # REST: the same numbers, and the answer names the smoothing(s)
    r = client.post("/api/compare", json={"scenario": "rear", "seed": 3, "duration_s": 8.0,
                                          "smoothings": ["velocity", "rate"]})  # fmt: skip
    assert r.status_code == 200, r.text
    body = r.json()
    assert body["smoothings"] == ["velocity", "rate"]
    assert list(body["metrics"]) == ["pid", "expert", "expert-smooth:velocity",
                                     "expert-smooth:rate"]  # fmt: skip
    assert body["metrics"]["expert-smooth:rate"] == got["expert-smooth:rate"]
    assert set(body["trajectories"]) == {*body["metrics"], "reference"}
    # one smoothing, the options' own: the rows keep their names, the header says which
    code, text, _ = _cli(capsys, "compare", *opts, "--smoothing", "bumpless")
    assert code == 0 and "expert-smooth with bumpless smoothing" in text.splitlines()[0]
    r = client.post("/api/compare", json={"duration_s": 2.0, "smoothing": "filter"})
    assert r.json()["smoothing"] == "filter" and r.json()["smoothings"] == []


def test_compare_refuses_an_unknown_smoothing_naming_it(capsys, client):
    proc = subprocess.run([sys.executable, "-m", "app.cli", "compare", "--smoothings",
                           "error,cubic"], capture_output=True, text=True, timeout=120,
                          cwd=ROOT)  # fmt: skip
    assert proc.returncode == 2 and proc.stdout == ""
    assert "--smoothings: 'cubic' is not one of error, time" in proc.stderr
    for bad, field in ((["cubic"], "smoothings[0]: "), ("all", "smoothings: "),
                       (["error"] * 7, "smoothings: "), ({}, "smoothings: "),
                       ("", "smoothings: ")):  # fmt: skip
        r = client.post("/api/compare", json={"duration_s": 1.0, "smoothings": bad})
        assert r.status_code == 422, r.text
        assert any(p.startswith(field) for p in r.json()["problems"]), r.json()
