"""The controllers, as specifications the kernel executes: the three the paper compares and
those of its related work.

- ``pid``: the traditional PID, fixed gains. Default (sim.params.PID_GAINS): the gains of
  Table 1's rule for ordinary pursuit (target ahead, |e_a| <= 60 deg, 3 m < e_l < 5 m).
  A PID tuned for ordinary following and left there, as the paper's baseline evidently was.
- ``expert``: gains switched by the knowledge base's rules (hard switching).
- ``expert-smooth``: the same with the cubic smoothing of eq. (15), read in the error domain
  (default: a band around each threshold) or in time (a window after each switch).
- ``pure-pursuit``: the arc to a lookahead point on the UAV's recent track (sim.pursuit); no
  PID gains.
- ``scheduled-pid``: the knowledge base's gains interpolated bilinearly between the cells'
  centres (sim.schedule); no rule switches, so no smoothing.
- ``tuned-pid``: the fixed-gain PID with the tuned PID's gains (sim.params.TUNED_PID_GAINS,
  kb/data/tuned_pid.json), the GA-tuned PID's counterpart.

Every name is in sim.params.CONTROLLER's choices, and `make_controller` builds each.

The defaults of every knob are the fields' defaults here, written once.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from sim import layout as L
from sim import params as P
from sim.expert import RuleTable, check_band_widths
from sim.fuzzy import TNORMS

Gains6 = tuple[float, float, float, float, float, float]

TRADITIONAL_GAINS: Gains6 = P.PID_GAINS.default
"""kp_a, ki_a, kd_a, kp_l, ki_l, kd_l of the traditional PID (Table 1, 3-5 m, target ahead;
tests/test_kb_table1.py checks them against kb/data/table1.json)."""

CONTROLLER_NAMES: tuple[str, ...] = P.CONTROLLER.choices
PAPER_CONTROLLERS: tuple[str, ...] = ("pid", "expert", "expert-smooth")
"""The three the paper compares: what `compare` runs unless told otherwise."""
TUNED_GAINS: Gains6 = P.TUNED_PID_GAINS
NO_GAINS: Gains6 = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
SMOOTHING_MODES: tuple[str, ...] = P.SMOOTHING.choices
_SMOOTHING_CODES = {
    "none": L.SMOOTH_NONE,
    "error": L.SMOOTH_ERROR,
    "time": L.SMOOTH_TIME,
    "velocity": L.SMOOTH_VELOCITY,
    "bumpless": L.SMOOTH_BUMPLESS,
    "filter": L.SMOOTH_GAIN_FILTER,
    "rate": L.SMOOTH_RATE,
}


@dataclass(frozen=True)
class Smoothing:
    """How gains switch without a bump (docs/model.md). mode: the cubic of eq. (15) (SPEC
    §5) in the error domain, "error" (bands of full width distance_band_m / angle_band_deg
    centred on each threshold), or in time, "time" (a window of window_s after each switch);
    or one of the other ways: "velocity" (the PID in incremental form), "bumpless" (the
    integral re-initialised at a switch), "filter" (a first-order filter of time constant
    gain_filter_tau_s on the gains), "rate" (each command's change limited to
    rate_limit_linear / rate_limit_angular command units per second); or "none"."""

    mode: str = P.SMOOTHING.default
    distance_band_m: float = P.DISTANCE_BAND.default
    angle_band_deg: float = P.ANGLE_BAND.default
    window_s: float = P.WINDOW.default
    gain_filter_tau_s: float = P.GAIN_FILTER_TAU.default
    rate_limit_linear: float = P.RATE_LIMIT_LINEAR.default
    rate_limit_angular: float = P.RATE_LIMIT_ANGULAR.default


@dataclass(frozen=True)
class Pursuit:
    """Pure pursuit's parameters (sim.pursuit): lookahead [m], speed gain k_v [1/s],
    stand-off [m] and the spacing of the track's points [m]."""

    lookahead_m: float = P.LOOKAHEAD.default
    speed_gain: float = P.PURSUIT_SPEED_GAIN.default
    standoff_m: float = P.STANDOFF.default
    track_spacing_m: float = P.TRACK_SPACING.default

    def validate(self) -> None:
        P.LOOKAHEAD.check(self.lookahead_m)
        P.PURSUIT_SPEED_GAIN.check(self.speed_gain)
        P.STANDOFF.check(self.standoff_m)
        P.TRACK_SPACING.check(self.track_spacing_m)


@dataclass(frozen=True)
class FuzzyScheduler:
    """The fuzzy gain scheduler of `fuzzy-pid` (sim.fuzzy): the transitions' widths on e_l and
    |e_a|, each a fraction in (0, 1] of the widest that keeps them apart, and the t-norm of a
    rule's AND ("product" or "min")."""

    overlap_l: float = P.FUZZY_OVERLAP_L.default
    overlap_a: float = P.FUZZY_OVERLAP_A.default
    tnorm: str = P.FUZZY_TNORM.default

    def validate(self) -> None:
        P.FUZZY_OVERLAP_L.check(self.overlap_l)
        P.FUZZY_OVERLAP_A.check(self.overlap_a)
        P.FUZZY_TNORM.check(self.tnorm)

    @property
    def tnorm_code(self) -> int:
        return TNORMS.index(self.tnorm)


@dataclass(frozen=True, eq=False)
class ControllerSpec:
    """What the kernel needs to run one controller.

    derivative_tau_s: the derivative filter's time constant (both channels);
    arrival_radius_m: inside this distance the heading command holds still (0: off, as in
    the paper)."""

    name: str
    kind: int
    table: RuleTable
    gains: Gains6 = TRADITIONAL_GAINS
    smoothing: Smoothing = field(default_factory=lambda: Smoothing(mode="none"))
    derivative_tau_s: float = P.DERIVATIVE_TAU.default
    arrival_radius_m: float = P.ARRIVAL_RADIUS.default
    pursuit: Pursuit = field(default_factory=Pursuit)
    fuzzy: FuzzyScheduler = field(default_factory=FuzzyScheduler)

    def validate(self) -> None:
        """Raise ParameterError naming the run option that is outside its bounds. Every
        number of the smoothing is within its bounds whatever the mode; the bands must also
        fit the table's thresholds when they are in use (error mode)."""
        P.PID_GAINS.check(self.gains)
        P.DERIVATIVE_TAU.check(self.derivative_tau_s)
        P.ARRIVAL_RADIUS.check(self.arrival_radius_m)
        self.pursuit.validate()
        self.fuzzy.validate()
        sm = self.smoothing
        if sm.mode != "none":
            P.SMOOTHING.check(sm.mode)
        P.DISTANCE_BAND.check(sm.distance_band_m)
        P.ANGLE_BAND.check(sm.angle_band_deg)
        P.WINDOW.check(sm.window_s)
        P.GAIN_FILTER_TAU.check(sm.gain_filter_tau_s)
        P.RATE_LIMIT_LINEAR.check(sm.rate_limit_linear)
        P.RATE_LIMIT_ANGULAR.check(sm.rate_limit_angular)
        if sm.mode == "error":
            check_band_widths(self.table, sm.distance_band_m, math.radians(sm.angle_band_deg))

    @property
    def smoothing_code(self) -> int:
        return _SMOOTHING_CODES[self.smoothing.mode]


def traditional_pid(
    gains: Gains6 = TRADITIONAL_GAINS, arrival_radius_m: float = 0.0
) -> ControllerSpec:
    P.PID_GAINS.check(gains)  # named as the run option, before its one-rule table is built
    return ControllerSpec("pid", L.CTRL_PID, RuleTable.single_rule(gains, "fixed"), gains,
                          arrival_radius_m=arrival_radius_m)  # fmt: skip


def expert(table: RuleTable, arrival_radius_m: float = 0.0) -> ControllerSpec:
    return ControllerSpec("expert", L.CTRL_EXPERT, table, arrival_radius_m=arrival_radius_m)


def expert_smooth(
    table: RuleTable, smoothing: Smoothing | None = None, arrival_radius_m: float = 0.0
) -> ControllerSpec:
    return ControllerSpec("expert-smooth", L.CTRL_EXPERT, table, smoothing=smoothing or Smoothing(),
                          arrival_radius_m=arrival_radius_m)  # fmt: skip


def pure_pursuit(pursuit: Pursuit | None = None) -> ControllerSpec:
    pursuit = pursuit or Pursuit()
    pursuit.validate()
    return ControllerSpec("pure-pursuit", L.CTRL_PURE_PURSUIT,
                          RuleTable.single_rule(NO_GAINS, "pure pursuit"), NO_GAINS,
                          pursuit=pursuit)  # fmt: skip


def scheduled_pid(table: RuleTable, arrival_radius_m: float = 0.0) -> ControllerSpec:
    return ControllerSpec("scheduled-pid", L.CTRL_SCHEDULED, table,
                          arrival_radius_m=arrival_radius_m)  # fmt: skip


def tuned_pid(arrival_radius_m: float = 0.0) -> ControllerSpec:
    return ControllerSpec("tuned-pid", L.CTRL_PID, RuleTable.single_rule(TUNED_GAINS, "tuned"),
                          TUNED_GAINS, arrival_radius_m=arrival_radius_m)  # fmt: skip


def fuzzy_pid(
    table: RuleTable, fuzzy: FuzzyScheduler | None = None, arrival_radius_m: float = 0.0
) -> ControllerSpec:
    """The PID whose gains are the knowledge base read fuzzily (sim.fuzzy), no smoothing."""
    return ControllerSpec("fuzzy-pid", L.CTRL_FUZZY, table, fuzzy=fuzzy or FuzzyScheduler(),
                          arrival_radius_m=arrival_radius_m)  # fmt: skip


def make_controller(
    name: str,
    table: RuleTable,
    *,
    gains: Gains6 = TRADITIONAL_GAINS,
    smoothing: Smoothing | None = None,
    arrival_radius_m: float = 0.0,
    pursuit: Pursuit | None = None,
    fuzzy: FuzzyScheduler | None = None,
) -> ControllerSpec:
    """A controller by its command-line name (one of CONTROLLER_NAMES): `gains` are the
    traditional PID's, `smoothing` expert-smooth's, `pursuit` pure pursuit's, `fuzzy` fuzzy-pid's
    scheduler; each controller reads only its own (each is checked whatever the controller, as
    every run option is)."""
    if pursuit is not None:
        pursuit.validate()
    if fuzzy is not None:
        fuzzy.validate()
    if name == "pid":
        return traditional_pid(gains, arrival_radius_m)
    if name == "expert":
        return expert(table, arrival_radius_m)
    if name == "expert-smooth":
        return expert_smooth(table, smoothing, arrival_radius_m)
    if name == "pure-pursuit":
        return pure_pursuit(pursuit)
    if name == "scheduled-pid":
        return scheduled_pid(table, arrival_radius_m)
    if name == "tuned-pid":
        return tuned_pid(arrival_radius_m)
    if name == "fuzzy-pid":
        return fuzzy_pid(table, fuzzy, arrival_radius_m)
    raise P.ParameterError("controller", f"{name!r} is not {P.CONTROLLER.bounds_text()}")
