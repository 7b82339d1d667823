"""The command line as a user types it: run, compare, traces, recorded scenarios, bench, and
one clear message with exit status 2 for every bad input."""

import csv
import json
import math
import os
import subprocess
import sys

import pytest

import kb
from app.cli import main

METRIC_KEYS = {"average_deviation_m", "overshoot_m", "steady_state_deviation_m", "time_cost_s",
               "max_control_jump", "rule_switches"}  # fmt: skip
TRACE_COLUMNS = ["t", "x", "y", "yaw", "target_x", "target_y", "e_l", "e_a", "rule", "kp_a",
                 "ki_a", "kd_a", "kp_l", "ki_l", "kd_l", "u_linear", "u_angular"]  # fmt: skip


def cli(capsys, *args):
    code = main(list(args))
    out, err = capsys.readouterr()
    return code, out, err


def test_run_prints_the_metrics_as_json(capsys):
    code, out, _ = cli(capsys, "run", "--scenario", "rear", "--controller", "expert-smooth",
                       "--json")  # fmt: skip
    assert code == 0
    m = json.loads(out)
    assert set(m) >= METRIC_KEYS
    assert set(m["max_control_jump"]) == {"linear", "angular"}
    assert m["rule_switches"] >= 1 and m["time_cost_s"] > 0


def test_compare_keys_the_three_controllers(capsys):
    code, out, _ = cli(capsys, "compare", "--scenario", "rear", "--json")
    assert code == 0
    res = json.loads(out)
    assert set(res) == {"pid", "expert", "expert-smooth"}
    for m in res.values():
        assert set(m) >= METRIC_KEYS
    assert res["pid"]["rule_switches"] == 0
    code, text, _ = cli(capsys, "compare", "--scenario", "rear")
    assert "historical average deviation" in text and "expert-smooth" in text


def test_compare_equals_three_runs(capsys):
    _, out, _ = cli(capsys, "compare", "--scenario", "random", "--seed", "4", "--json",
                    "--duration", "8")  # fmt: skip
    both = json.loads(out)
    for name in ("pid", "expert-smooth"):
        _, one, _ = cli(capsys, "run", "--scenario", "random", "--seed", "4", "--controller",
                        name, "--json", "--duration", "8")  # fmt: skip
        assert json.loads(one) == both[name]


def test_trace_has_one_row_per_control_period(capsys, tmp_path):
    path = tmp_path / "trace.csv"
    code, _, _ = cli(capsys, "run", "--scenario", "circle", "--duration", "3", "--trace",
                     str(path))  # fmt: skip
    assert code == 0
    rows = list(csv.DictReader(path.open()))
    assert len(rows) == 150
    assert list(rows[0])[: len(TRACE_COLUMNS)] == TRACE_COLUMNS
    assert float(rows[1]["t"]) == pytest.approx(0.02)
    assert all(-3.1416 < float(r["e_a"]) <= 3.1416 for r in rows)


def test_recorded_scenario_runs_to_its_last_time_stamp(capsys, tmp_path):
    p = tmp_path / "mocap.csv"
    p.write_text("t,x,y,z\n" + "".join(f"{t * 0.5},{-0.2 * t},{0.1 * t},1.0\n"
                                       for t in range(21)))  # fmt: skip
    trace = tmp_path / "t.csv"
    code, out, _ = cli(capsys, "run", "--scenario", str(p), "--json", "--trace", str(trace))
    assert code == 0
    assert json.loads(out)["duration_s"] == pytest.approx(10.0)
    assert len(list(csv.DictReader(trace.open()))) == 500


def test_negative_start_pose_is_read_as_numbers(capsys):
    code, out, _ = cli(capsys, "run", "--scenario", "line", "--start", "-1,-0.5,-30", "--json",
                       "--duration", "2")  # fmt: skip
    assert code == 0 and json.loads(out)["duration_s"] == pytest.approx(2.0)


def trace_rows(capsys, tmp_path, name, *args):
    path = tmp_path / f"{name}.csv"
    code, _, err = cli(capsys, "run", "--trace", str(path), *args)
    assert code == 0, err
    return list(csv.DictReader(path.open()))


def test_the_start_pose_is_the_first_rows_pose(capsys, tmp_path):
    rows = trace_rows(capsys, tmp_path, "start", "--scenario", "line", "--duration", "1",
                      "--start", "1.5,-2,30")  # fmt: skip
    first = rows[0]
    assert float(first["t"]) == 0.0
    assert (float(first["x"]), float(first["y"])) == (1.5, -2.0)
    assert float(first["yaw"]) == pytest.approx(math.radians(30), abs=1e-9)
    default = trace_rows(capsys, tmp_path, "default", "--scenario", "line", "--duration", "1")
    assert (float(default[0]["x"]), float(default[0]["y"]), float(default[0]["yaw"])) == (0, 0, 0)


def test_an_offset_shifts_the_reference_point_by_exactly_the_offset(capsys, tmp_path):
    base = trace_rows(capsys, tmp_path, "base", "--scenario", "circle", "--duration", "2")
    moved = trace_rows(capsys, tmp_path, "moved", "--scenario", "circle", "--duration", "2",
                       "--offset", "0.5,-0.25")  # fmt: skip
    assert len(base) == len(moved) == 100
    for b, m in zip(base, moved, strict=True):  # the UAV flies the same; the UGV does not
        assert float(m["target_x"]) - float(b["target_x"]) == pytest.approx(0.5, abs=1e-8)
        assert float(m["target_y"]) - float(b["target_y"]) == pytest.approx(-0.25, abs=1e-8)
    assert base[-1]["x"] != moved[-1]["x"]


def test_a_knowledge_base_of_one_gain_set_drives_as_the_traditional_pid(capsys, tmp_path):
    gains = (0.7, 0.05, 0.02, 0.3, 0.01, 0.04)
    doc = kb.default_document().model_dump(mode="json")
    for row in doc["rules"]:
        for cell in row:
            cell["angular"] = dict(zip(("kp", "ki", "kd"), gains[:3], strict=True))
            cell["linear"] = dict(zip(("kp", "ki", "kd"), gains[3:], strict=True))
    p = tmp_path / "uniform.json"
    p.write_text(json.dumps(doc))
    common = ("--scenario", "rear", "--duration", "6")
    expert = trace_rows(capsys, tmp_path, "expert", *common, "--controller", "expert",
                        "--kb", str(p))  # fmt: skip
    pid = trace_rows(capsys, tmp_path, "pid", *common, "--controller", "pid",
                     "--pid-gains", ",".join(map(str, gains)))  # fmt: skip
    assert len(expert) == len(pid) == 300
    assert len({r["rule"] for r in expert}) > 1  # the expert did switch rules...
    for e, q in zip(expert, pid, strict=True):  # ...and nothing else differs
        for column in ("x", "y", "yaw", "e_l", "e_a", "u_linear", "u_angular", "kp_a", "kd_l"):
            assert e[column] == q[column], (e["t"], column)


BAD_ARGS = [
    (["run", "--scenario", "nowhere"], "unknown scenario 'nowhere'"),
    (["run", "--scenario", "missing.csv"], "missing.csv: cannot read"),
    (["run", "--controller", "lqr"], "invalid choice: 'lqr'"),
    (["run", "--start", "1,2"], "--start: expected 3"),
    (["run", "--start", "1,2,nan"], "finite"),
    (["run", "--duration", "-1"], "must be > 0"),
    (["run", "--duration", "inf"], "finite"),
    (["run", "--seed", "x"], "not a whole number"),
    (["run", "--latency", "9"], "--latency: at most 0.64 s (32 control periods of 0.02 s"),
    (["run", "--angle-band", "130"], "--angle-band: width 130 deg is too wide"),
    (["run", "--pid-gains", "1,2,3"], "--pid-gains: expected 6"),
    (["run", "--pid-gains=1,0,0,1,0,-1"], "--pid-gains (value 6): must be >= 0"),
    (["run", "--kb", "nothere.json"], "nothere.json: cannot read"),
    (["bench", "--scenarios", "0"], "must be >= 1"),
    # values inside the types' range but beyond what a run may ask for
    (["run", "--duration", "1e5", "--dt", "1e-4"], "--duration: 100000 s at a control period"),
    (["run", "--mocap-rate", "1e-20"], "--mocap-rate: must be >= 0.1"),
    (["run", "--mocap-rate", "1e9"], "--mocap-rate: must be <= 10000"),
    (["run", "--pose-noise", "1e300"], "--pose-noise: must be <= 10"),
    (["run", "--dt", "1e-9"], "--dt: must be >= 0.0001"),
    (["run", "--seed", "-1"], "--seed: must be >= 0"),
    (["run", "--seed", str(2**63)], "--seed: must be < 9223372036854775808"),
    (["run", "--start", "1e300,0,0"], "--start (value 1): must be <= 10000"),
    (["run", "--command-scale", "1e9"], "--command-scale: must be <= 1000"),
    (["run", "--window", "0"], "--window: must be > 0"),
    (["run", "--steady-window", "nan"], "--steady-window: must be a finite number"),
    (["run", "--arrival-radius", "-1"], "--arrival-radius: must be >= 0"),
    (["compare", "--floor-noise", "0.9"], "--floor-noise: must be <= 0.5"),
    (["sweep", "--scales", "0,1"], "--scales: 0 must be > 0"),
    (["sweep", "--speeds", ",".join(["1"] * 21)], "--speeds: 1 to 20 values"),
    (["bench", "--steps", "1000000000000"], "--steps: '1000000000000' must be <= 5000000"),
    (["bench", "--scenarios", "10000000"], "must be <= 100000"),
    (["serve", "--port", "70000"], "--port: '70000' must be <= 65535"),
    (["serve", "--port", "-1"], "--port: '-1' must be >= 0"),
    # special files: refused by their kind, unread
    (["run", "--kb", "/dev/zero"], "/dev/zero: not a regular file (a character device)"),
    (["run", "--scenario", "/dev/urandom"], "/dev/urandom: not a regular file"),
    (["compare", "--kb", "."], ".: not a regular file (a directory)"),
]


@pytest.mark.parametrize(("args", "message"), BAD_ARGS)
def test_bad_arguments_exit_2_with_one_message(args, message, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    proc = subprocess.run([sys.executable, "-m", "app.cli", *args], capture_output=True,
                          text=True, timeout=60)  # fmt: skip
    assert proc.returncode == 2, proc.stderr
    assert message in proc.stderr
    assert "Traceback" not in proc.stderr
    assert proc.stdout == ""


BAD_CSV = [
    ("", "empty"),
    ("t,x\n0,1\n", ":1: header must name the columns t,x,y"),
    ("t,x,y\n0,0,0\n1,one,0\n", ":3: column x: 'one' is not a number"),
    ("t,x,y\n0,0,0\n1,NaN,0\n", ":3: column x: 'NaN' is not finite"),
    ("t,x,y\n0,0,0\n0,1,0\n", ":3: time 0 s is not after"),
    ("t,x,y\n0,0,0\n1,1e9,0\n", ":3: column x: 1e+09 m is beyond"),
    (
        "t,x,y\n0,0,0\n1," + "1" * 140_000 + ",0\n",
        ":3: not a CSV file (field larger than field limit",
    ),
]


@pytest.mark.parametrize(("text", "message"), BAD_CSV)
def test_bad_scenario_file_exits_2_naming_file_and_line(text, message, tmp_path, capsys):
    p = tmp_path / "flight.csv"
    p.write_text(text)
    code, out, err = cli(capsys, "run", "--scenario", str(p))
    assert code == 2 and out == ""
    assert err.startswith(f"expertpid: error: {p}")
    assert message in err


def test_bad_knowledge_base_file_exits_2_with_the_validation_message(tmp_path, capsys):
    doc = kb.default_document().model_dump(mode="json")
    doc["distance_thresholds_m"] = [5.0, 3.0]
    p = tmp_path / "kb.json"
    p.write_text(json.dumps(doc))
    code, _, err = cli(capsys, "compare", "--kb", str(p))
    assert code == 2
    assert f"{p}: distance_thresholds_m: thresholds must be strictly increasing" in err
    p.write_text("{not json")
    code, _, err = cli(capsys, "run", "--kb", str(p))
    assert code == 2 and "line 1, column 2: not valid JSON" in err


def test_unwritable_trace_exits_2(tmp_path, capsys):
    code, _, err = cli(capsys, "run", "--duration", "1", "--trace",
                       str(tmp_path / "no" / "such" / "dir.csv"))  # fmt: skip
    assert code == 2 and "cannot write the trace" in err


def test_bench_prints_figures_that_agree_with_each_other(capsys):
    code, out, _ = cli(capsys, "bench", "--scenarios", "64", "--steps", "50", "--json")
    assert code == 0
    r = json.loads(out)
    assert (r["scenarios"], r["steps"]) == (64, 50)
    # a rate is the work done over the time it took
    assert r["robot_steps_per_s"] * r["batch_seconds"] == pytest.approx(64 * 50, rel=1e-9)
    assert r["single_robot_steps_per_s"] * r["single_step_us"] == pytest.approx(1e6, rel=1e-9)
    for ref in ("numpy", "interpreted"):
        rate = r[f"{ref}_robot_steps_per_s"]
        assert r[f"speedup_vs_{ref}"] == pytest.approx(r["robot_steps_per_s"] / rate)
    assert r["live_tick_us"]["robots"] == 60 and r["live_tick_us"]["slots"] == 64
    assert r["live_tick_us"]["p50"] <= r["live_tick_us"]["p99"]
    (short, m_short), (long, m_long) = r["memory_peak_bytes"].items()
    assert (short, long) == ("5_steps", "50_steps")
    assert r["memory_ratio_10x_steps"] == pytest.approx(m_long / m_short)
    assert 0 < r["interpreted_robot_steps_per_s"] < r["robot_steps_per_s"]  # compiled wins


def test_a_fifo_is_refused_by_its_kind_without_waiting_for_a_writer(tmp_path):
    fifo = tmp_path / "pipe.csv"
    os.mkfifo(fifo)
    for flag in ("--kb", "--scenario"):
        proc = subprocess.run([sys.executable, "-m", "app.cli", "run", flag, str(fifo)],
                              capture_output=True, text=True, timeout=60)  # fmt: skip
        assert proc.returncode == 2
        assert f"{fifo}: not a regular file (a FIFO)" in proc.stderr


def test_a_file_over_the_size_limit_is_refused_before_it_is_read(tmp_path, capsys):
    from app.cli import MAX_CSV_FILE_BYTES
    from kb.document import MAX_FILE_BYTES

    for flag, name, limit in (("--kb", "kb.json", MAX_FILE_BYTES),
                              ("--scenario", "flight.csv", MAX_CSV_FILE_BYTES)):  # fmt: skip
        p = tmp_path / name
        with p.open("wb") as f:  # sparse: costs no disk, and reading it would cost time
            f.truncate(limit + 1)
        code, out, err = cli(capsys, "run", flag, str(p))
        assert code == 2 and out == ""
        assert f"{p}: {limit + 1} bytes, more than the limit of {limit} bytes" in err


def test_cr_only_line_endings_read_as_lines(tmp_path, capsys):
    rows = ["t,x,y", "0,1,0", "2,1,1", "4,0,1"]
    runs = []
    for ending in ("\n", "\r\n", "\r"):
        p = tmp_path / f"flight{len(runs)}.csv"
        p.write_bytes(ending.join(rows).encode() + ending.encode())
        code, out, err = cli(capsys, "run", "--scenario", str(p), "--json")
        assert code == 0, err
        runs.append(json.loads(out))
    assert runs[0] == runs[1] == runs[2]
    assert runs[0]["duration_s"] == pytest.approx(4.0)


def test_serve_settings_and_databases_it_cannot_use_exit_2(tmp_path, capsys, monkeypatch):
    from app.server import serve

    monkeypatch.setenv("EXPERTPID_MAX_BODY_BYTES", "abc")
    assert serve() == 2
    assert "EXPERTPID_MAX_BODY_BYTES: Input should be a valid integer" in capsys.readouterr().err
    monkeypatch.delenv("EXPERTPID_MAX_BODY_BYTES")
    not_sqlite = tmp_path / "notes.db"
    not_sqlite.write_text("these are my notes, not a database\n" * 100)
    assert serve(db_url=f"sqlite:///{not_sqlite}") == 2
    err = capsys.readouterr().err
    assert "cannot use it: file is not a database" in err and "Traceback" not in err
    assert not_sqlite.read_text().startswith("these are my notes")
    monkeypatch.setenv("EXPERTPID_LOG_LEVEL", "loud")
    assert serve() == 2
    assert "EXPERTPID_LOG_LEVEL: Input should be 'critical'" in capsys.readouterr().err
    monkeypatch.delenv("EXPERTPID_LOG_LEVEL")
    import socket

    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        assert serve(port=port, db_url=f"sqlite:///{tmp_path / 'ok.db'}") == 2
    assert f"cannot listen on 127.0.0.1:{port}" in capsys.readouterr().err


def test_json_output_is_json_and_a_run_that_diverges_says_so(capsys, monkeypatch):
    import dataclasses

    from sim.engine import Batch

    real = Batch.metrics

    def diverged(self):
        return [dataclasses.replace(m, average_deviation_m=math.nan,
                                    overshoot_m=math.inf) for m in real(self)]  # fmt: skip

    monkeypatch.setattr(Batch, "metrics", diverged)
    for command in ("run", "compare"):
        code, out, err = cli(capsys, command, "--duration", "1", "--json")
        assert code == 1
        data = json.loads(out, parse_constant=lambda c: pytest.fail(f"{c} in JSON"))
        first = data if command == "run" else data["pid"]
        assert first["average_deviation_m"] is None and first["overshoot_m"] is None
        assert "average_deviation_m, overshoot_m not finite" in first["diverged"]
        assert "diverged" in err


def test_the_trace_is_written_as_the_run_goes_exactly_as_the_engine_records_it(capsys, tmp_path):
    from app.cli import TRACE_CHUNK
    from sim.engine import simulate
    from sim.scenarios import RunSpec, build_case

    path = tmp_path / "trace.csv"
    duration = (2 * TRACE_CHUNK + 17) * 0.02  # three chunks, the last a partial one
    code, _, _ = cli(capsys, "run", "--scenario", "random", "--seed", "3", "--duration",
                     repr(duration), "--trace", str(path))  # fmt: skip
    assert code == 0
    case = build_case(RunSpec(scenario="random", seed=3, duration_s=duration),
                      kb.default_document().to_table())  # fmt: skip
    expected = tmp_path / "expected.csv"
    simulate(case).trace.write_csv(expected)
    assert path.read_text() == expected.read_text()


def peak_rss_mb(*args: str) -> float:
    code = ("import resource, sys; from app.cli import main; sys.stdout = open('/dev/null', 'w');"
            f"main({list(args)!r}); sys.stderr.write(str(resource.getrusage("
            "resource.RUSAGE_SELF).ru_maxrss))")  # fmt: skip
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          timeout=300)  # fmt: skip
    return int(proc.stderr.strip().splitlines()[-1]) / 1024


@pytest.mark.slow
def test_memory_of_a_run_does_not_grow_with_its_duration(tmp_path):
    short = peak_rss_mb("run", "--duration", "20", "--json")
    long = peak_rss_mb("run", "--duration", "20000", "--json")  # a million control periods
    assert long - short < 30, (short, long)
    traced = peak_rss_mb("run", "--duration", "4000", "--trace", str(tmp_path / "t.csv"))
    assert traced - short < 30, (short, traced)
    assert sum(1 for _ in (tmp_path / "t.csv").open()) == 200_001
