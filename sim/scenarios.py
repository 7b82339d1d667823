"""A run described in the words of a person: which scenario, which controller, which knobs.

`RunSpec` is the flat form the command line and the web app fill in (their options are derived
from it, see `app.options`); `build_case` turns it into the `Case` the engine runs. Its
defaults are read from the dataclasses that own them, not written again here.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from sim import params as P
from sim.controllers import (
    TRADITIONAL_GAINS,
    FuzzyScheduler,
    Gains6,
    Pursuit,
    Smoothing,
    make_controller,
)
from sim.engine import DEFAULT_DT_S, Case, NoiseParams
from sim.expert import RuleTable
from sim.metrics import MetricParams
from sim.target import TGT_TABLE, TargetSpec, resolve
from sim.vehicle import VehicleParams

DEFAULT_DURATION_S = 20.0
_SMOOTHING = Smoothing()
_PURSUIT = Pursuit()
_FUZZY = FuzzyScheduler()


@dataclass(frozen=True)
class RunSpec:
    """Defaults, units and bounds of every field: sim.params."""

    scenario: str = P.SCENARIO.default
    controller: str = P.CONTROLLER.default
    seed: int = P.SEED.default
    duration_s: float | None = P.DURATION.default  # None: 20 s, or a recording's last time
    start: tuple[float, float, float] = P.START.default  # x [m], y [m], yaw [deg]
    formation_offset_m: tuple[float, float] = P.OFFSET.default
    dt_s: float = DEFAULT_DT_S
    smoothing: str = _SMOOTHING.mode
    distance_band_m: float = _SMOOTHING.distance_band_m
    angle_band_deg: float = _SMOOTHING.angle_band_deg
    window_s: float = _SMOOTHING.window_s
    gain_filter_tau_s: float = _SMOOTHING.gain_filter_tau_s
    rate_limit_linear: float = _SMOOTHING.rate_limit_linear
    rate_limit_angular: float = _SMOOTHING.rate_limit_angular
    pid_gains: Gains6 = TRADITIONAL_GAINS
    arrival_radius_m: float = P.ARRIVAL_RADIUS.default
    lookahead_m: float = _PURSUIT.lookahead_m
    pursuit_speed_gain: float = _PURSUIT.speed_gain
    standoff_m: float = _PURSUIT.standoff_m
    track_spacing_m: float = _PURSUIT.track_spacing_m
    fuzzy_overlap_l: float = _FUZZY.overlap_l
    fuzzy_overlap_a: float = _FUZZY.overlap_a
    fuzzy_tnorm: str = _FUZZY.tnorm
    substeps: int = P.SUBSTEPS.default
    vehicle: VehicleParams = field(default_factory=VehicleParams)
    noise: NoiseParams = field(default_factory=NoiseParams)
    metrics: MetricParams = field(default_factory=MetricParams)

    @property
    def smoothing_params(self) -> Smoothing:
        return Smoothing(self.smoothing, self.distance_band_m, self.angle_band_deg, self.window_s,
                         self.gain_filter_tau_s, self.rate_limit_linear,
                         self.rate_limit_angular)  # fmt: skip

    @property
    def pursuit_params(self) -> Pursuit:
        return Pursuit(self.lookahead_m, self.pursuit_speed_gain, self.standoff_m,
                       self.track_spacing_m)  # fmt: skip

    @property
    def fuzzy_params(self) -> FuzzyScheduler:
        return FuzzyScheduler(self.fuzzy_overlap_l, self.fuzzy_overlap_a, self.fuzzy_tnorm)


def duration_for(target: TargetSpec, spec: RunSpec) -> float:
    if spec.duration_s is not None:
        return spec.duration_s
    if target.kind == TGT_TABLE and target.end_time_s is not None:
        return max(target.end_time_s, spec.dt_s)
    return DEFAULT_DURATION_S


def build_case(spec: RunSpec, table: RuleTable, target: TargetSpec | None = None) -> Case:
    """The Case for a spec, validated; raises ParameterError naming the run option (or
    ScenarioError) with a message for a person."""
    tgt = target if target is not None else resolve(spec.scenario, spec.seed)
    ctl = make_controller(spec.controller, table, gains=spec.pid_gains,
                          smoothing=spec.smoothing_params,
                          arrival_radius_m=spec.arrival_radius_m,
                          pursuit=spec.pursuit_params,
                          fuzzy=spec.fuzzy_params)  # fmt: skip
    x, y, yaw_deg = spec.start
    case = Case(
        target=tgt, controller=ctl, vehicle=spec.vehicle, noise=spec.noise,
        metrics=spec.metrics, start=(x, y, math.radians(yaw_deg)),
        formation_offset_m=spec.formation_offset_m, seed=spec.seed,
        duration_s=duration_for(tgt, spec), dt_s=spec.dt_s, substeps=spec.substeps,
    )  # fmt: skip
    case.validate()
    return case
