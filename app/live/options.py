"""A run's options as JSON fields, named like the command line's (`expertpid run --help`), with
their bounds and the CLI's defaults; `to_run_spec()` gives the engine's `RunSpec`."""

from __future__ import annotations

from dataclasses import replace
from typing import Annotated, Literal

from pydantic import BaseModel, ConfigDict, Field

from sim.controllers import TRADITIONAL_GAINS
from sim.engine import DEFAULT_DT_S, NoiseParams
from sim.metrics import MetricParams
from sim.scenarios import RunSpec
from sim.vehicle import VehicleParams

Number = Annotated[float, Field(strict=True, allow_inf_nan=False)]
Coordinate = Annotated[float, Field(strict=True, allow_inf_nan=False, ge=-1e4, le=1e4)]
Gain = Annotated[float, Field(strict=True, allow_inf_nan=False, ge=0, le=100)]

_SPEC = RunSpec()
_METRICS = MetricParams()


class RunOptions(BaseModel):
    """What `expertpid run` takes, as JSON. Numbers are numbers ("0.3" is not one)."""

    model_config = ConfigDict(extra="forbid")

    scenario: str = Field(
        _SPEC.scenario,
        min_length=1,
        max_length=200,
        description="rear, random, line, circle, lateral (or an uploaded CSV's name)",
    )
    controller: Literal["pid", "expert", "expert-smooth"] = Field("expert-smooth")
    seed: int = Field(_SPEC.seed, strict=True, ge=0, lt=2**63, description="random scenario, noise")
    duration_s: Number | None = Field(
        None, gt=0, le=1e5, description="simulated seconds (live: none, runs until paused)"
    )
    start: tuple[Coordinate, Coordinate, Coordinate] = Field(
        _SPEC.start, description="UGV start pose x [m], y [m], yaw [deg]"
    )
    offset: tuple[Coordinate, Coordinate] = Field(
        _SPEC.formation_offset_m, description="formation offset from the UAV, world frame [m]"
    )
    dt_s: Number = Field(DEFAULT_DT_S, ge=1e-4, le=1.0, description="control period [s]")
    smoothing: Literal["error", "time"] = Field("error")
    distance_band_m: Number = Field(_SPEC.distance_band_m, ge=0, le=100)
    angle_band_deg: Number = Field(_SPEC.angle_band_deg, ge=0, le=180)
    window_s: Number = Field(_SPEC.window_s, gt=0, le=60)
    pid_gains: tuple[Gain, Gain, Gain, Gain, Gain, Gain] = Field(
        TRADITIONAL_GAINS, description="traditional PID: kp_a, ki_a, kd_a, kp_l, ki_l, kd_l"
    )
    command_scale: Number | None = Field(None, gt=0, le=1e3, description="default 4")
    speed_max_m_s: Number | None = Field(None, gt=0, le=1e3, description="default 0.8 m/s")
    turn_rate_max_rad_s: Number | None = Field(None, gt=0, le=1e3, description="default 3")
    pose_noise_m: Number = Field(0.0, ge=0, le=100)
    yaw_noise_deg: Number = Field(0.0, ge=0, le=180)
    mocap_rate_hz: Number | None = Field(None, ge=0.01, le=1e6)
    latency_s: Number = Field(0.0, ge=0, le=10)
    floor_noise: Number = Field(0.0, ge=0, le=0.5)
    tolerance_m: Number = Field(_METRICS.tolerance_m, gt=0, le=1e3)
    steady_window_s: Number = Field(_METRICS.steady_window_s, gt=0, le=1e5)
    arrival_radius_m: Number = Field(_SPEC.arrival_radius_m, ge=0, le=100)

    def to_run_spec(self) -> RunSpec:
        vehicle = VehicleParams()
        for field, name in (
            ("command_scale", "command_scale"),
            ("speed_max_m_s", "speed_max_m_s"),
            ("turn_rate_max_rad_s", "turn_rate_max_rad_s"),
        ):
            value = getattr(self, field)
            if value is not None:
                vehicle = replace(vehicle, **{name: value})
        return RunSpec(
            scenario=self.scenario, controller=self.controller, seed=self.seed,
            duration_s=self.duration_s, start=self.start, formation_offset_m=self.offset,
            dt_s=self.dt_s, smoothing=self.smoothing, distance_band_m=self.distance_band_m,
            angle_band_deg=self.angle_band_deg, window_s=self.window_s,
            pid_gains=self.pid_gains, arrival_radius_m=self.arrival_radius_m, vehicle=vehicle,
            noise=NoiseParams(pose_std_m=self.pose_noise_m, yaw_std_deg=self.yaw_noise_deg,
                              measurement_rate_hz=self.mocap_rate_hz, latency_s=self.latency_s,
                              floor_std=self.floor_noise),
            metrics=MetricParams(tolerance_m=self.tolerance_m,
                                 steady_window_s=self.steady_window_s),
        )  # fmt: skip
