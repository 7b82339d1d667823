"""The options of one run, in one place: name, unit, bound, default and meaning of each.

`RunOptions` is what a person sets for a simulation: the command line derives its
`run`/`compare`/`sweep` flags from it (`--distance-band` is `distance_band_m`), and a REST
body of a run is this model as JSON. Defaults are read from the simulation's own
dataclasses (`RunSpec`, `VehicleParams`, `NoiseParams`, `MetricParams`), never retyped; the
bounds also cap the work one run may ask for (at most `MAX_PERIODS` control periods).
`to_run_spec()` gives the `sim.scenarios.RunSpec` the engine builds a case from.

Importing this module has no side effects (no compilation, no I/O).
"""

from __future__ import annotations

import dataclasses
import math
from typing import Annotated, Any

from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

from kb.document import MAX_GAIN
from sim.controllers import CONTROLLER_NAMES, SMOOTHING_MODES
from sim.engine import NoiseParams
from sim.metrics import MetricParams
from sim.scenarios import DEFAULT_DURATION_S, RunSpec
from sim.vehicle import VehicleParams

__all__ = ["MAX_PERIODS", "RunOptions", "check_periods"]

_SPEC = RunSpec()
_VEHICLE = VehicleParams()
_NOISE = NoiseParams()
_METRICS = MetricParams()

MAX_PERIODS = 5_000_000
"""Control periods one run may take (duration / dt): about 5-10 s of computing."""
MAX_DURATION_S = 1e5
MIN_DT_S, MAX_DT_S = 1e-4, 1.0
MAX_COORD_M = 1e4
MIN_MOCAP_RATE_HZ, MAX_MOCAP_RATE_HZ = 0.1, 10_000.0
MAX_LATENCY_PERIODS = 32  # sim.layout.MAX_LATENCY_STEPS: the command ring buffer's length

# Numbers must be numbers: no "0.3", no true; never NaN or an infinity.
Number = Annotated[float, Field(strict=True, allow_inf_nan=False)]
Coordinate = Annotated[float, Field(strict=True, allow_inf_nan=False, ge=-MAX_COORD_M,
                                    le=MAX_COORD_M)]  # fmt: skip


def _opt(
    default: Any,
    description: str,
    unit: str = "",
    group: str = "scenario",
    metavar: str | None = None,
    **bounds: Any,
) -> Any:
    """A field with its unit, its help-text group and the CLI's metavar as schema extras."""
    extra: dict[str, Any] = {"unit": unit, "group": group}
    if "choices" in bounds:
        extra["choices"] = extra["enum"] = list(bounds.pop("choices"))
    if metavar:
        extra["metavar"] = metavar
    return Field(default, description=description, json_schema_extra=extra, **bounds)


class RunOptions(BaseModel):
    """A run of one controller on one scenario, as a person sets it up."""

    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)

    scenario: str = _opt(
        _SPEC.scenario,
        "rear, random, line, circle, lateral, family:NAME (a generated flight, picked by the "
        "seed; `expertpid scenarios` lists them), or a CSV trajectory with the header "
        "t,x,y[,z] in seconds and metres",
        metavar="NAME|family:NAME|FILE.csv",
        min_length=1,
        max_length=4096,
    )
    controller: str = _opt(
        _SPEC.controller,
        f"the controller: {', '.join(CONTROLLER_NAMES)}",
        group="controller",
        choices=CONTROLLER_NAMES,
    )
    seed: int = _opt(
        _SPEC.seed, "seed of random scenarios and noise", metavar="N", strict=True, ge=0,
        lt=2**63,
    )  # fmt: skip
    duration_s: Number | None = _opt(
        _SPEC.duration_s,
        f"simulated seconds (default {DEFAULT_DURATION_S:g}; a CSV runs to its last time stamp)",
        "s",
        metavar="S",
        gt=0.0,
        le=MAX_DURATION_S,
    )
    start: tuple[Coordinate, Coordinate, Coordinate] = _opt(
        _SPEC.start, "UGV start pose: x [m], y [m], yaw [deg]", "m, m, deg",
        metavar="X,Y,YAW_DEG",
    )  # fmt: skip
    offset: tuple[Coordinate, Coordinate] = _opt(
        _SPEC.formation_offset_m, "formation offset from the UAV, world frame", "m",
        metavar="DX,DY",
    )  # fmt: skip
    dt_s: Number = _opt(_SPEC.dt_s, "control period", "s", metavar="S", ge=MIN_DT_S, le=MAX_DT_S)
    smoothing: str = _opt(
        _SPEC.smoothing,
        "expert-smooth: cubic in the error domain (error) or in time (time)",
        group="controller",
        choices=SMOOTHING_MODES,
    )
    distance_band_m: Number = _opt(
        _SPEC.distance_band_m,
        "error-domain band width around each e_l threshold",
        "m",
        "controller",
        "M",
        ge=0.0,
        le=1000.0,
    )
    angle_band_deg: Number = _opt(
        _SPEC.angle_band_deg,
        "error-domain band width around each |e_a| threshold",
        "deg",
        "controller",
        "DEG",
        ge=0.0,
        le=180.0,
    )
    window_s: Number = _opt(
        _SPEC.window_s, "time-domain smoothing window", "s", "controller", "S", gt=0.0,
        le=600.0,
    )  # fmt: skip
    pid_gains: tuple[Number, Number, Number, Number, Number, Number] = _opt(
        _SPEC.pid_gains,
        f"gains of the traditional PID, angular then linear, each in [0, {MAX_GAIN:g}]",
        "command units",
        "controller",
        "KPA,KIA,KDA,KPL,KIL,KDL",
    )
    command_scale: Number = _opt(
        _VEHICLE.command_scale,
        "driver scale: m/s per unit of u_linear, rad/s per unit of u_angular",
        "(m/s)/unit",
        "vehicle and platform",
        "K",
        gt=0.0,
        le=1000.0,
    )
    speed_max_m_s: Number = _opt(
        _VEHICLE.speed_max_m_s, "driver's linear speed limit", "m/s", "vehicle and platform",
        "M_S", gt=0.0, le=100.0,
    )  # fmt: skip
    turn_rate_max_rad_s: Number = _opt(
        _VEHICLE.turn_rate_max_rad_s, "driver's turn-rate limit", "rad/s",
        "vehicle and platform", "RAD_S", gt=0.0, le=100.0,
    )  # fmt: skip
    pose_noise_m: Number = _opt(
        _NOISE.pose_std_m, "motion-capture position noise, std", "m", "vehicle and platform",
        "M", ge=0.0, le=10.0,
    )  # fmt: skip
    yaw_noise_deg: Number = _opt(
        _NOISE.yaw_std_deg, "motion-capture yaw noise, std", "deg", "vehicle and platform",
        "DEG", ge=0.0, le=180.0,
    )  # fmt: skip
    mocap_rate_hz: Number | None = _opt(
        _NOISE.measurement_rate_hz,
        "motion-capture rate (default: every control period)",
        "Hz",
        "vehicle and platform",
        "HZ",
        ge=MIN_MOCAP_RATE_HZ,
        le=MAX_MOCAP_RATE_HZ,
    )
    latency_s: Number = _opt(
        _NOISE.latency_s,
        f"command latency, at most {MAX_LATENCY_PERIODS} control periods",
        "s",
        "vehicle and platform",
        "S",
        ge=0.0,
        le=MAX_LATENCY_PERIODS * MAX_DT_S,
    )
    floor_noise: Number = _opt(
        _NOISE.floor_std, "floor unevenness: relative std of wheel ground speed", "",
        "vehicle and platform", "STD", ge=0.0, le=0.5,
    )  # fmt: skip
    tolerance_m: Number = _opt(
        _METRICS.tolerance_m, "settling tolerance of the time cost", "m", "metrics", "M",
        gt=0.0, le=100.0,
    )  # fmt: skip
    steady_window_s: Number = _opt(
        _METRICS.steady_window_s, "steady-state window at the end of the run", "s",
        "metrics", "S", gt=0.0, le=MAX_DURATION_S,
    )  # fmt: skip
    arrival_radius_m: Number = _opt(
        _SPEC.arrival_radius_m,
        "within this distance of the reference point the heading command holds still "
        "(entered below it, left beyond twice it; 0: off, as in the paper)",
        "m",
        "controller",
        "M",
        ge=0.0,
        le=100.0,
    )

    @field_validator("controller", "smoothing")
    @classmethod
    def _one_of_the_choices(cls, v: str, info: Any) -> str:
        choices = CONTROLLER_NAMES if info.field_name == "controller" else SMOOTHING_MODES
        if v not in choices:
            raise ValueError(f"{v!r} is not one of {', '.join(choices)}")
        return v

    @field_validator("pid_gains")
    @classmethod
    def _gains_in_range(cls, v: tuple[float, ...]) -> tuple[float, ...]:
        if not all(0.0 <= g <= MAX_GAIN for g in v):
            raise ValueError(f"each gain must be in [0, {MAX_GAIN:g}]")
        return v

    @model_validator(mode="after")
    def _work_and_latency_fit(self) -> RunOptions:
        if self.duration_s is not None:
            check_periods(self.duration_s, self.dt_s, "duration_s")
        if round(self.latency_s / self.dt_s) > MAX_LATENCY_PERIODS:
            raise ValueError(
                f"latency_s: at most {MAX_LATENCY_PERIODS * self.dt_s:g} s "
                f"({MAX_LATENCY_PERIODS} control periods of {self.dt_s:g} s)"
            )
        return self

    def to_run_spec(self) -> RunSpec:
        """The simulation's spec of this run."""
        return RunSpec(
            scenario=self.scenario, controller=self.controller, seed=self.seed,
            duration_s=self.duration_s, start=self.start, formation_offset_m=self.offset,
            dt_s=self.dt_s, smoothing=self.smoothing, distance_band_m=self.distance_band_m,
            angle_band_deg=self.angle_band_deg, window_s=self.window_s,
            pid_gains=self.pid_gains,
            vehicle=dataclasses.replace(
                _VEHICLE, command_scale=self.command_scale, speed_max_m_s=self.speed_max_m_s,
                turn_rate_max_rad_s=self.turn_rate_max_rad_s,
            ),
            noise=NoiseParams(
                pose_std_m=self.pose_noise_m, yaw_std_deg=self.yaw_noise_deg,
                measurement_rate_hz=self.mocap_rate_hz, latency_s=self.latency_s,
                floor_std=self.floor_noise,
            ),
            metrics=dataclasses.replace(
                _METRICS, tolerance_m=self.tolerance_m, steady_window_s=self.steady_window_s
            ),
            arrival_radius_m=self.arrival_radius_m,
        )  # fmt: skip


def check_periods(duration_s: float, dt_s: float, what: str = "duration_s") -> None:
    """Raise ValueError when a run of duration_s at dt_s is more than MAX_PERIODS control
    periods (also for a recorded trajectory, whose duration is its last time stamp)."""
    periods = duration_s / dt_s
    if not math.isfinite(periods) or periods > MAX_PERIODS:
        raise ValueError(
            f"{what}: {duration_s:g} s at a control period of {dt_s:g} s is {periods:.3g} "
            f"periods; at most {MAX_PERIODS:,} (a longer period, or a shorter run)"
        )
