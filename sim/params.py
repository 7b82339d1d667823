"""The simulation's parameters, once: the name, unit, bounds, default and meaning of each.

Every layer reads its bounds here. The engine's own checks (`Case.validate`,
`ControllerSpec.validate`, `VehicleParams.validate`, the band-width check, `RuleTable`) call
`Param.check`, which raises `ParameterError(field, message)`; `app.options.RunOptions` builds
its fields from the same entries (so the command line's flags, their help and the REST
bodies' schema show the same bounds); the sim dataclasses take their defaults from here.

A parameter's `name` is the run option's name (a RunOptions field, a REST body's field; the
CLI's flag is it without its unit suffix): `ParameterError.field` is that name, so no layer
guesses the field from a message. Parameters a person does not set for a run (the wheel
radius, the derivative filter...) are named as their dataclass field.

Pure data: this module imports only sim.layout (the state's sizes).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Literal

from sim.layout import MAX_LATENCY_STEPS

__all__ = ["PARAMS", "Param", "ParameterError", "number_text"]


class ParameterError(ValueError):
    """A parameter outside what the simulation accepts. `field` names it (the run option's
    name, or a knowledge-base document's field for a rule table), `message` says why;
    str() is "field: message"."""

    def __init__(self, field: str, message: str) -> None:
        self.field = field
        self.message = message
        super().__init__(f"{field}: {message}")


def number_text(v: float | int) -> str:
    """A bound as a person types it and Python reads it back exactly: 0.0001, 1e-06, 60,
    9223372036854775808."""
    if isinstance(v, int) or (float(v).is_integer() and abs(v) < 1e16):
        return str(int(v))
    return repr(float(v))


Kind = Literal["number", "integer", "choice", "text"]


@dataclass(frozen=True)
class Param:
    """One parameter. Bounds are on each component of a vector (size > 1); low/high None:
    unbounded on that side; low_open/high_open: the bound itself is refused (exclusive).
    A number is also refused when it is not finite. optional: None is a value too (its
    meaning is in the help)."""

    name: str
    unit: str
    default: Any
    help: str
    low: float | None = None
    high: float | None = None
    low_open: bool = False
    high_open: bool = False
    kind: Kind = "number"
    size: int = 1
    optional: bool = False
    choices: tuple[str, ...] = ()

    def contains(self, v: float) -> bool:
        """Whether one number (one component) is within the bounds (an int is compared
        exactly: 2^63 - 1 is below 2^63)."""
        if not isinstance(v, int) and not math.isfinite(v):
            return False
        if self.low is not None and (v <= self.low if self.low_open else v < self.low):
            return False
        return not (self.high is not None and (v >= self.high if self.high_open else v > self.high))

    def bounds_text(self) -> str:
        """'[0, 10] m', '(0, 60] s', '>= 0', 'one of pid, expert'; '' when unbounded."""
        if self.kind == "choice":
            return "one of " + ", ".join(self.choices)
        if self.low is None and self.high is None:
            return ""
        unit = f" {self.unit}" if self.unit and "," not in self.unit else ""
        if self.high is None:
            return f"{'>' if self.low_open else '>='} {number_text(self.low or 0)}{unit}"
        if self.low is None:
            return f"{'<' if self.high_open else '<='} {number_text(self.high)}{unit}"
        left, right = "(" if self.low_open else "[", ")" if self.high_open else "]"
        return f"{left}{number_text(self.low)}, {number_text(self.high)}{right}{unit}"

    def check(self, value: Any, got: Any = None) -> None:
        """Raise ParameterError unless value (a number, or size numbers) is within the
        bounds; `got` is what the message shows (default: value), e.g. degrees where the
        simulation holds radians."""
        shown = value if got is None else got
        if value is None and self.optional:
            return
        if self.kind == "choice":
            if value not in self.choices:
                raise ParameterError(self.name, f"{_short(shown)} is not {self.bounds_text()}")
            return
        values: Sequence[Any] = value if self.size > 1 else (value,)
        if len(values) != self.size:
            raise ParameterError(self.name, f"needs {self.size} numbers (got {len(values)})")
        for i, v in enumerate(values):
            bad = isinstance(v, bool) or not isinstance(v, int | float)
            if not bad and self.kind == "integer" and not float(v).is_integer():
                bad = True
            if bad or not self.contains(v):
                where = f"value {i + 1} " if self.size > 1 else ""
                what = "a whole number" if self.kind == "integer" else "finite and"
                shown_v = shown[i] if self.size > 1 and got is not None else v
                raise ParameterError(
                    self.name, f"{where}must be {what} in {self.bounds_text()} (got {shown_v!r})"
                )


def _short(value: Any, limit: int = 40) -> str:
    text = repr(value)
    return text if len(text) <= limit else text[: limit - 3] + "..."


MAX_GAIN = 100.0
"""No rule of a tracking PID needs a larger gain; a larger one is a typo."""
MAX_COORD_M = 1e4
"""Start poses, formation offsets and held positions are within this of the origin [m]."""


def _p(name: str, unit: str, default: Any, help: str, **kw: Any) -> Param:
    return Param(name, unit, default, help, **kw)


# --- a run: the scenario, the controller, the clock -----------------------------------------
SCENARIO = _p(
    "scenario",
    "",
    "rear",
    "rear, random, line, circle, lateral, family:NAME (a generated flight, picked by the seed; "
    "`expertpid scenarios` lists them), or a CSV trajectory with the header t,x,y[,z] in "
    "seconds and metres",
    kind="text",
)
CONTROLLER = _p(
    "controller",
    "",
    "expert-smooth",
    "the controller: pid (fixed gains), expert (the knowledge base's rules switched), "
    "expert-smooth (switched with the cubic smoothing), pure-pursuit (the arc to a lookahead "
    "point on the UAV's track), scheduled-pid (the rules' gains interpolated between the cells' "
    "centres), tuned-pid (the fixed gains of the tuned PID, kb/data/tuned_pid.json), fuzzy-pid "
    "(the rules read as a fuzzy Sugeno system over e_l and the size of e_a)",
    kind="choice",
    choices=(
        "pid",
        "expert",
        "expert-smooth",
        "pure-pursuit",
        "scheduled-pid",
        "tuned-pid",
        "fuzzy-pid",
    ),
)
SEED = _p(
    "seed",
    "",
    0,
    "seed of random scenarios and noise",
    low=0,
    high=2**63,
    high_open=True,
    kind="integer",
)
DURATION = _p(
    "duration_s",
    "s",
    None,
    "simulated seconds (default 20; a CSV runs to its last time stamp)",
    low=0.0,
    high=1e5,
    low_open=True,
    optional=True,
)
START = _p(
    "start",
    "m, m, deg",
    (0.0, 0.0, 0.0),
    "UGV start pose: x [m], y [m], yaw [deg]",
    low=-MAX_COORD_M,
    high=MAX_COORD_M,
    size=3,
)
OFFSET = _p(
    "offset",
    "m",
    (0.0, 0.0),
    "formation offset from the UAV, world frame",
    low=-MAX_COORD_M,
    high=MAX_COORD_M,
    size=2,
)
MIN_DT_S, MAX_DT_S = 1e-4, 1.0
DT = _p("dt_s", "s", 0.02, "control period", low=MIN_DT_S, high=MAX_DT_S)
SUBSTEPS = _p(
    "substeps", "", 1, "physics substeps per control period", low=1, high=100, kind="integer"
)

# --- the controller ----------------------------------------------------------------------
MIN_DISTANCE_BAND_M = 1e-6
MIN_ANGLE_BAND_RAD = 1e-6
"""A smoothing band is off (0) or at least this wide: narrower ones are not computable in
floating point (the cubic's coefficients grow as 1/width^3)."""
SMOOTHING = _p(
    "smoothing",
    "",
    "error",
    "expert-smooth's way of switching gains without a bump: the cubic in the error domain "
    "(error) or in time (time), the PID in velocity form (velocity), the integral "
    "re-initialised at a switch (bumpless), a first-order filter on the gains (filter), a "
    "rate limit on the commands (rate)",
    kind="choice",
    choices=("error", "time", "velocity", "bumpless", "filter", "rate"),
)
DISTANCE_BAND = _p(
    "distance_band_m",
    "m",
    1.0,
    "error-domain band width around each e_l "
    f"threshold (0, or at least {MIN_DISTANCE_BAND_M:g} m, and fitting between the "
    "thresholds)",
    low=0.0,
    high=1000.0,
)
ANGLE_BAND = _p(
    "angle_band_deg",
    "deg",
    20.0,
    "error-domain band width around each |e_a| "
    f"threshold (0, or at least {math.degrees(MIN_ANGLE_BAND_RAD):.3g} deg, and fitting "
    "between the thresholds)",
    low=0.0,
    high=180.0,
)
WINDOW = _p("window_s", "s", 0.5, "time-domain smoothing window", low=0.0, high=60.0, low_open=True)
GAIN_FILTER_TAU = _p(
    "gain_filter_tau_s",
    "s",
    0.3,
    "filter smoothing: time constant of the first-order filter on the six gains",
    low=0.0,
    high=60.0,
    low_open=True,
)
RATE_LIMIT_LINEAR = _p(
    "rate_limit_linear",
    "units/s",
    1.0,
    "rate smoothing: most change of u_linear per second (command units per second)",
    low=0.0,
    high=1e4,
    low_open=True,
)
RATE_LIMIT_ANGULAR = _p(
    "rate_limit_angular",
    "units/s",
    4.0,
    "rate smoothing: most change of u_angular per second (command units per second)",
    low=0.0,
    high=1e4,
    low_open=True,
)
PID_GAINS = _p(
    "pid_gains",
    "command units",
    (0.3, 0.1, 0.08, 0.2, 0.0, 0.0),  # Table 1's rules[1][0] (sim reads no kb: a test ties them)
    "gains of the traditional PID, angular (kp, ki, kd) then linear (kp, ki, kd)",
    low=0.0,
    high=MAX_GAIN,
    size=6,
)
ARRIVAL_RADIUS = _p(
    "arrival_radius_m",
    "m",
    0.0,
    "within this distance of the reference "
    "point the heading command holds still (entered below it, left beyond "
    "twice it; 0: off, as in the paper)",
    low=0.0,
    high=100.0,
)
DERIVATIVE_TAU = _p(
    "derivative_tau_s",
    "s",
    0.05,
    "the derivative filter's time constant (both channels; 0: unfiltered)",
    low=0.0,
    high=1000.0,
)

TUNED_PID_GAINS: tuple[float, float, float, float, float, float] = (
    0.35404904609598375,
    0.11315114723978073,
    0.08285909093639016,
    0.1758330231874884,
    0.0,
    0.003282511443842477,
)
"""The tuned-pid controller's gains (GAIN_NAMES' order): kb/data/tuned_pid.json's one rule,
written by scripts/tune-pid with its provenance (sim reads no kb: a test ties them)."""

# --- pure pursuit (sim.pursuit) ------------------------------------------------------------
LOOKAHEAD = _p(
    "lookahead_m",
    "m",
    0.8,
    "pure-pursuit: the lookahead distance; the goal is the point of the UAV's recent track "
    "this far from the UGV, or the UAV itself when it is nearer",
    low=0.0,
    high=100.0,
    low_open=True,
)
PURSUIT_SPEED_GAIN = _p(
    "pursuit_speed_gain",
    "1/s",
    1.0,
    "pure-pursuit: forward speed per metre of distance beyond the stand-off",
    low=0.0,
    high=100.0,
    low_open=True,
)
STANDOFF = _p(
    "standoff_m",
    "m",
    0.0,
    "pure-pursuit: the distance from the UAV at which the UGV stops",
    low=0.0,
    high=100.0,
)
TRACK_SPACING = _p(
    "track_spacing_m",
    "m",
    0.2,
    "pure-pursuit: spacing of the points of the UAV's track kept (the last 35)",
    low=0.0,
    high=10.0,
    low_open=True,
)

# --- the vehicle and its driver (sim.vehicle.VehicleParams) --------------------------------
WHEEL_RADIUS = _p(
    "wheel_radius_m", "m", 0.04, "drive wheel radius", low=0.0, high=10.0, low_open=True
)
TRACK = _p(
    "track_m", "m", 0.20, "distance between the drive wheels", low=0.0, high=100.0, low_open=True
)
WHEEL_SPEED_MAX = _p(
    "wheel_speed_max_rad_s",
    "rad/s",
    25.0,
    "wheel-speed limit (1.0 m/s at the rim)",
    low=0.0,
    high=1e4,
    low_open=True,
)
WHEEL_ACCEL_MAX = _p(
    "wheel_accel_max_rad_s2",
    "rad/s^2",
    50.0,
    "wheel acceleration limit (2.0 m/s^2 at the rim)",
    low=0.0,
    high=1e6,
    low_open=True,
)
WHEEL_TAU = _p(
    "wheel_tau_s",
    "s",
    0.08,
    "inner wheel-speed loop time constant",
    low=0.0,
    high=100.0,
    low_open=True,
)
COMMAND_SCALE = _p(
    "command_scale",
    "(m/s)/unit",
    4.0,
    "driver scale: m/s per unit of u_linear, rad/s per unit of u_angular",
    low=0.0,
    high=1000.0,
    low_open=True,
)
SPEED_MAX = _p(
    "speed_max_m_s", "m/s", 0.8, "driver's linear speed limit", low=0.0, high=100.0, low_open=True
)
TURN_RATE_MAX = _p(
    "turn_rate_max_rad_s",
    "rad/s",
    3.0,
    "driver's turn-rate limit",
    low=0.0,
    high=100.0,
    low_open=True,
)

# --- what the platform adds (sim.engine.NoiseParams) --------------------------------------
POSE_NOISE = _p("pose_noise_m", "m", 0.0, "motion-capture position noise, std", low=0.0, high=10.0)
YAW_NOISE = _p("yaw_noise_deg", "deg", 0.0, "motion-capture yaw noise, std", low=0.0, high=180.0)
MOCAP_RATE = _p(
    "mocap_rate_hz",
    "Hz",
    None,
    "motion-capture rate (default: every control period)",
    low=0.1,
    high=1e4,
    optional=True,
)
MAX_LATENCY_PERIODS = MAX_LATENCY_STEPS
"""The command ring buffer's length: latency in whole control periods is at most this."""
LATENCY = _p(
    "latency_s",
    "s",
    0.0,
    f"command latency, rounded to whole control periods, at most {MAX_LATENCY_PERIODS} of them",
    low=0.0,
    high=MAX_LATENCY_PERIODS * MAX_DT_S,
)


def check_latency(latency_s: float, dt_s: float) -> None:
    """Raise ParameterError unless the latency is at most MAX_LATENCY_PERIODS control
    periods of dt_s (rounded to whole periods, as the simulation applies it)."""
    if round(latency_s / dt_s) > MAX_LATENCY_PERIODS:
        raise ParameterError(
            LATENCY.name,
            f"at most {MAX_LATENCY_PERIODS * dt_s:g} s ({MAX_LATENCY_PERIODS} control "
            f"periods of {dt_s:g} s; got {latency_s!r})",
        )


FLOOR_NOISE = _p(
    "floor_noise",
    "",
    0.0,
    "floor unevenness: relative std of wheel ground speed",
    low=0.0,
    high=0.5,
)

# --- the metrics (sim.metrics.MetricParams) ------------------------------------------------
TOLERANCE = _p(
    "tolerance_m",
    "m",
    0.1,
    "settling tolerance of the time cost",
    low=0.0,
    high=100.0,
    low_open=True,
)
STEADY_WINDOW = _p(
    "steady_window_s",
    "s",
    2.0,
    "steady-state window at the end of the run",
    low=0.0,
    high=1e5,
    low_open=True,
)
HEADING_SPEED_MIN = _p(
    "heading_speed_min_m_s",
    "m/s",
    0.05,
    "the UAV's forward axis is updated while the reference point moves faster than this",
    low=0.0,
    high=100.0,
    low_open=True,
)

# --- a knowledge base's rule table (sim.expert.RuleTable; the document's field names) -----
MAX_THRESHOLDS = 16
"""Per axis: a table has at most 17 x 17 rules."""
MAX_DISTANCE_THRESHOLD_M = 1000.0
DISTANCE_THRESHOLD = _p(
    "distance_thresholds_m",
    "m",
    None,
    "thresholds on e_l, strictly increasing",
    low=0.0,
    high=MAX_DISTANCE_THRESHOLD_M,
    low_open=True,
)
ANGLE_THRESHOLD = _p(
    "angle_thresholds_deg",
    "deg",
    None,
    "thresholds on |e_a|, strictly increasing",
    low=0.0,
    high=180.0,
    low_open=True,
    high_open=True,
)
GAIN = _p("rules", "command units", None, "each gain of each rule", low=0.0, high=MAX_GAIN)

# --- the fuzzy gain scheduler (sim.fuzzy): the knowledge base read fuzzily --------------
FUZZY_OVERLAP_L = _p(
    "fuzzy_overlap_l",
    "",
    0.5,
    "fuzzy-pid: width of the e_l terms' transitions around each threshold, as a fraction of "
    "the widest that keeps them apart (1: the terms overlap up to the middle of each interval)",
    low=0.0,
    high=1.0,
    low_open=True,
)
FUZZY_OVERLAP_A = _p(
    "fuzzy_overlap_a",
    "",
    0.5,
    "fuzzy-pid: the same for the terms on the size of the heading error, abs(e_a)",
    low=0.0,
    high=1.0,
    low_open=True,
)
FUZZY_TNORM = _p(
    "fuzzy_tnorm",
    "",
    "product",
    "fuzzy-pid: the AND of a rule's two memberships (its firing strength)",
    kind="choice",
    choices=("product", "min"),
)

PARAMS: dict[str, Param] = {
    p.name: p
    for p in (
        SCENARIO,
        CONTROLLER,
        SEED,
        DURATION,
        START,
        OFFSET,
        DT,
        SUBSTEPS,
        SMOOTHING,
        DISTANCE_BAND,
        ANGLE_BAND,
        WINDOW,
        GAIN_FILTER_TAU,
        RATE_LIMIT_LINEAR,
        RATE_LIMIT_ANGULAR,
        PID_GAINS,
        ARRIVAL_RADIUS,
        DERIVATIVE_TAU,
        LOOKAHEAD,
        PURSUIT_SPEED_GAIN,
        STANDOFF,
        TRACK_SPACING,
        WHEEL_RADIUS,
        TRACK,
        WHEEL_SPEED_MAX,
        WHEEL_ACCEL_MAX,
        WHEEL_TAU,
        COMMAND_SCALE,
        SPEED_MAX,
        TURN_RATE_MAX,
        POSE_NOISE,
        YAW_NOISE,
        MOCAP_RATE,
        LATENCY,
        FLOOR_NOISE,
        TOLERANCE,
        STEADY_WINDOW,
        HEADING_SPEED_MIN,
        DISTANCE_THRESHOLD,
        ANGLE_THRESHOLD,
        GAIN,
        FUZZY_OVERLAP_L,
        FUZZY_OVERLAP_A,
        FUZZY_TNORM,
    )
}
"""Every parameter by its name."""
