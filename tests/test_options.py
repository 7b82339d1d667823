"""app.options.RunOptions: the one model of a run's options. Its defaults are the
simulation's, its bounds hold, and the CLI's flags are derived from it, one per field."""

from __future__ import annotations

import dataclasses
import json
import subprocess
import sys

import pytest
from pydantic import ValidationError

from app.cli import build_parser, flag_of
from app.options import MAX_PERIODS, RunOptions
from kb.document import MAX_GAIN
from sim.engine import NoiseParams
from sim.metrics import MetricParams
from sim.scenarios import RunSpec
from sim.vehicle import VehicleParams


def test_the_defaults_are_the_simulations_own() -> None:
    spec = RunOptions().to_run_spec()
    assert spec == RunSpec()
    assert spec.vehicle == VehicleParams() and spec.noise == NoiseParams()
    assert spec.metrics == MetricParams()


def test_each_option_reaches_its_place_in_the_run_spec() -> None:
    o = RunOptions(scenario="line", controller="pid", seed=7, duration_s=3.0,
                   start=(1.0, -2.0, 30.0), offset=(0.5, -0.25), dt_s=0.01, smoothing="time",
                   distance_band_m=0.5, angle_band_deg=10.0, window_s=0.3,
                   pid_gains=(1, 2, 3, 4, 5, 6), command_scale=2.0, speed_max_m_s=0.5,
                   turn_rate_max_rad_s=1.5, pose_noise_m=0.01, yaw_noise_deg=2.0,
                   mocap_rate_hz=120.0, latency_s=0.05, floor_noise=0.1, tolerance_m=0.2,
                   steady_window_s=1.0)  # fmt: skip
    s = o.to_run_spec()
    assert (s.scenario, s.controller, s.seed, s.duration_s) == ("line", "pid", 7, 3.0)
    assert s.start == (1.0, -2.0, 30.0) and s.formation_offset_m == (0.5, -0.25)
    assert (s.dt_s, s.smoothing, s.distance_band_m, s.angle_band_deg, s.window_s) == (
        0.01, "time", 0.5, 10.0, 0.3)  # fmt: skip
    assert s.pid_gains == (1, 2, 3, 4, 5, 6)
    assert s.vehicle == dataclasses.replace(
        VehicleParams(), command_scale=2.0, speed_max_m_s=0.5, turn_rate_max_rad_s=1.5
    )
    assert s.noise == NoiseParams(0.01, 2.0, 120.0, 0.05, 0.1)
    assert s.metrics == dataclasses.replace(MetricParams(), tolerance_m=0.2, steady_window_s=1.0)


@pytest.mark.parametrize(
    "bad",
    [
        {"dt_s": "0.02"},  # numbers are numbers
        {"seed": True},
        {"seed": 1.5},
        {"duration_s": float("nan")},
        {"pose_noise_m": float("inf")},
        {"pid_gains": (0, 0, 0, 0, 0, MAX_GAIN + 1)},
        {"pid_gains": (0, 0, 0)},
        {"controller": "lqr"},
        {"smoothing": "both"},
        {"fuzzy_overlap_l": 0.0},
        {"fuzzy_overlap_a": 1.01},
        {"fuzzy_tnorm": "max"},
        {"duration_s": 1e5, "dt_s": 1e-4},  # 1e9 control periods
        {"mocap_rate_hz": 1e-20},
        {"latency_s": 1.0},  # 50 periods of 0.02 s; the buffer holds 32
        {"colour": "red"},
    ],
)
def test_values_outside_the_bounds_are_refused(bad: dict) -> None:
    with pytest.raises(ValidationError):
        RunOptions.model_validate(bad)


def test_the_work_of_one_run_is_bounded() -> None:
    RunOptions(duration_s=MAX_PERIODS * 0.01, dt_s=0.01)
    with pytest.raises(ValidationError, match="periods"):
        RunOptions(duration_s=MAX_PERIODS * 0.01 * 1.01, dt_s=0.01)


def test_every_field_is_documented_with_a_unit_and_is_a_flag_of_run() -> None:
    schema = RunOptions.model_json_schema()
    parser = build_parser()
    help_text = subprocess.run([sys.executable, "-m", "app.cli", "run", "--help"],
                               capture_output=True, text=True, timeout=60).stdout  # fmt: skip
    for name, info in RunOptions.model_fields.items():
        assert info.description, name
        assert "unit" in schema["properties"][name], name
        assert flag_of(name) in help_text, name
    args = parser.parse_args(["run", "--distance-band", "0.5", "--speed-max", "0.3"])
    assert (args.distance_band_m, args.speed_max_m_s) == ("0.5", "0.3")
    json.dumps(schema)  # the REST side can publish it


def test_the_flags_keep_their_spelling() -> None:
    assert [flag_of(f) for f in RunOptions.model_fields] == [
        "--scenario", "--controller", "--seed", "--duration", "--start", "--offset", "--dt",
        "--smoothing", "--distance-band", "--angle-band", "--window", "--gain-filter-tau",
        "--rate-limit-linear", "--rate-limit-angular", "--pid-gains",
        "--command-scale", "--speed-max", "--turn-rate-max", "--pose-noise", "--yaw-noise",
        "--mocap-rate", "--latency", "--floor-noise", "--tolerance", "--steady-window",
        "--arrival-radius", "--lookahead", "--pursuit-speed-gain", "--standoff",
        "--track-spacing", "--fuzzy-overlap-l", "--fuzzy-overlap-a", "--fuzzy-tnorm",
    ]  # fmt: skip


def test_importing_the_model_has_no_side_effects() -> None:
    code = ("import sys; import app.options; "
            "print(sorted(m for m in sys.modules if m.startswith(('fastapi', 'uvicorn', "
            "'sqlalchemy'))))")  # fmt: skip
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=60).stdout  # fmt: skip
    assert out.strip() == "[]"
