"""The options of one run, in one place: name, unit, bound, default and meaning of each.

`RunOptions` is what a person sets for a simulation: the command line derives its
`run`/`compare`/`sweep` flags from it (`--distance-band` is `distance_band_m`), and a REST
body of a run is this model as JSON. Each field is the parameter of the same name in
`sim.params` (default, bounds, unit, help), never retyped, so the flags, the REST schema and
the engine's own checks cannot disagree; beyond them, `MAX_PERIODS` caps the work one run
may ask for.
`to_run_spec()` gives the `sim.scenarios.RunSpec` the engine builds a case from.

Importing this module has no side effects (no compilation, no I/O).
"""

from __future__ import annotations

import dataclasses
import math
from typing import Annotated, Any

from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

from sim import params as P
from sim.engine import NoiseParams
from sim.metrics import MetricParams
from sim.params import Param, ParameterError
from sim.scenarios import RunSpec
from sim.vehicle import VehicleParams

__all__ = ["MAX_PERIODS", "OPTION_PARAMS", "RunOptions", "check_periods"]

_VEHICLE = VehicleParams()
_METRICS = MetricParams()

MAX_PERIODS = 5_000_000
"""Control periods one run may take (duration / dt): about 5-10 s of computing."""


def _bounds(p: Param) -> dict[str, Any]:
    """A parameter's bounds as pydantic's constraints (ge/gt, le/lt)."""
    out: dict[str, Any] = {}
    if p.low is not None:
        out["gt" if p.low_open else "ge"] = p.low
    if p.high is not None:
        out["lt" if p.high_open else "le"] = p.high
    return out


# Numbers must be numbers: no "0.3", no true; never NaN or an infinity.
Number = Annotated[float, Field(strict=True, allow_inf_nan=False)]
StartValue = Annotated[float, Field(strict=True, allow_inf_nan=False, **_bounds(P.START))]
OffsetValue = Annotated[float, Field(strict=True, allow_inf_nan=False, **_bounds(P.OFFSET))]
GainValue = Annotated[float, Field(strict=True, allow_inf_nan=False, **_bounds(P.PID_GAINS))]


def _opt(name: str, group: str = "scenario", metavar: str | None = None, **kw: Any) -> Any:
    """The field of parameter `name` (sim.params): its default, help and bounds, with its
    unit, its help-text group and the CLI's metavar as schema extras."""
    p = P.PARAMS[name]
    extra: dict[str, Any] = {"unit": p.unit, "group": group}
    if p.choices:
        extra["choices"] = extra["enum"] = list(p.choices)
    if metavar:
        extra["metavar"] = metavar
    if p.size == 1 and p.kind in ("number", "integer"):
        kw.update(_bounds(p))
    return Field(p.default, description=p.help, json_schema_extra=extra, **kw)


class RunOptions(BaseModel):
    """A run of one controller on one scenario, as a person sets it up. Every field is the
    parameter of sim.params of the same name: its default, bounds, unit and help."""

    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)

    scenario: str = _opt(
        "scenario", metavar="NAME|family:NAME|FILE.csv", min_length=1, max_length=4096
    )
    controller: str = _opt("controller", "controller")
    seed: int = _opt("seed", metavar="N", strict=True)
    duration_s: Number | None = _opt("duration_s", metavar="S")
    start: tuple[StartValue, StartValue, StartValue] = _opt("start", metavar="X,Y,YAW_DEG")
    offset: tuple[OffsetValue, OffsetValue] = _opt("offset", metavar="DX,DY")
    dt_s: Number = _opt("dt_s", metavar="S")
    smoothing: str = _opt("smoothing", "controller")
    distance_band_m: Number = _opt("distance_band_m", "controller", "M")
    angle_band_deg: Number = _opt("angle_band_deg", "controller", "DEG")
    window_s: Number = _opt("window_s", "controller", "S")
    gain_filter_tau_s: Number = _opt("gain_filter_tau_s", "controller", "S")
    rate_limit_linear: Number = _opt("rate_limit_linear", "controller", "UNITS_S")
    rate_limit_angular: Number = _opt("rate_limit_angular", "controller", "UNITS_S")
    pid_gains: tuple[GainValue, GainValue, GainValue, GainValue, GainValue, GainValue] = _opt(
        "pid_gains", "controller", "KPA,KIA,KDA,KPL,KIL,KDL"
    )
    command_scale: Number = _opt("command_scale", "vehicle and platform", "K")
    speed_max_m_s: Number = _opt("speed_max_m_s", "vehicle and platform", "M_S")
    turn_rate_max_rad_s: Number = _opt("turn_rate_max_rad_s", "vehicle and platform", "RAD_S")
    pose_noise_m: Number = _opt("pose_noise_m", "vehicle and platform", "M")
    yaw_noise_deg: Number = _opt("yaw_noise_deg", "vehicle and platform", "DEG")
    mocap_rate_hz: Number | None = _opt("mocap_rate_hz", "vehicle and platform", "HZ")
    latency_s: Number = _opt("latency_s", "vehicle and platform", "S")
    floor_noise: Number = _opt("floor_noise", "vehicle and platform", "STD")
    tolerance_m: Number = _opt("tolerance_m", "metrics", "M")
    steady_window_s: Number = _opt("steady_window_s", "metrics", "S")
    arrival_radius_m: Number = _opt("arrival_radius_m", "controller", "M")
    lookahead_m: Number = _opt("lookahead_m", "controller", "M")
    pursuit_speed_gain: Number = _opt("pursuit_speed_gain", "controller", "K_V")
    standoff_m: Number = _opt("standoff_m", "controller", "M")
    track_spacing_m: Number = _opt("track_spacing_m", "controller", "M")
    fuzzy_overlap_l: Number = _opt("fuzzy_overlap_l", "controller", "FRACTION")
    fuzzy_overlap_a: Number = _opt("fuzzy_overlap_a", "controller", "FRACTION")
    fuzzy_tnorm: str = _opt("fuzzy_tnorm", "controller")

    @field_validator("controller", "smoothing", "fuzzy_tnorm")
    @classmethod
    def _one_of_the_choices(cls, v: str, info: Any) -> str:
        try:
            P.PARAMS[info.field_name].check(v)
        except ParameterError as exc:
            raise ValueError(exc.message) from None
        return v

    @model_validator(mode="after")
    def _work_and_latency_fit(self) -> RunOptions:
        if self.duration_s is not None:
            check_periods(self.duration_s, self.dt_s, "duration_s")
        P.check_latency(self.latency_s, self.dt_s)
        return self

    def to_run_spec(self) -> RunSpec:
        """The simulation's spec of this run."""
        return RunSpec(
            scenario=self.scenario, controller=self.controller, seed=self.seed,
            duration_s=self.duration_s, start=self.start, formation_offset_m=self.offset,
            dt_s=self.dt_s, smoothing=self.smoothing, distance_band_m=self.distance_band_m,
            angle_band_deg=self.angle_band_deg, window_s=self.window_s,
            gain_filter_tau_s=self.gain_filter_tau_s, rate_limit_linear=self.rate_limit_linear,
            rate_limit_angular=self.rate_limit_angular,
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
            arrival_radius_m=self.arrival_radius_m, lookahead_m=self.lookahead_m,
            pursuit_speed_gain=self.pursuit_speed_gain, standoff_m=self.standoff_m,
            track_spacing_m=self.track_spacing_m,
            fuzzy_overlap_l=self.fuzzy_overlap_l, fuzzy_overlap_a=self.fuzzy_overlap_a,
            fuzzy_tnorm=self.fuzzy_tnorm,
        )  # fmt: skip


def check_periods(duration_s: float, dt_s: float, what: str = "duration_s") -> None:
    """Raise ParameterError (field `what`) when a run of duration_s at dt_s is more than
    MAX_PERIODS control periods (also for a recorded trajectory, whose duration is its last
    time stamp): a bound on the work one request may ask for."""
    periods = duration_s / dt_s
    if not math.isfinite(periods) or periods > MAX_PERIODS:
        raise ParameterError(
            what,
            f"{duration_s:g} s at a control period of {dt_s:g} s is {periods:.3g} "
            f"periods; at most {MAX_PERIODS:,} (a longer period, or a shorter run)",
        )


OPTION_PARAMS: dict[str, Param] = {name: P.PARAMS[name] for name in RunOptions.model_fields}
"""Each run option's parameter (sim.params): the CLI's help and GET /api/meta read it."""
