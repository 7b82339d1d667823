"""The three controllers the paper compares, as specifications the kernel executes.

- ``pid``: the traditional PID, fixed gains. Default: Table 1's rule for ordinary pursuit
  (target ahead, |e_a| <= 60 deg, 3 m < e_l < 5 m): angular (0.3, 0.1, 0.08), linear (0.2, 0, 0).
  A PID tuned for ordinary following and left there, as the paper's baseline evidently was.
- ``expert``: gains switched by the knowledge base's rules (hard switching).
- ``expert-smooth``: the same with the cubic smoothing of eq. (15), read in the error domain
  (default: a band around each threshold) or in time (a window after each switch).

The defaults of every knob are the fields' defaults here, written once.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from sim import layout as L
from sim.expert import MAX_GAIN, RuleTable, check_band_widths

Gains6 = tuple[float, float, float, float, float, float]

TRADITIONAL_GAINS: Gains6 = (0.3, 0.1, 0.08, 0.2, 0.0, 0.0)
"""kp_a, ki_a, kd_a, kp_l, ki_l, kd_l of the traditional PID (Table 1, 3-5 m, target ahead)."""

CONTROLLER_NAMES = ("pid", "expert", "expert-smooth")
SMOOTHING_MODES = ("error", "time")
_SMOOTHING_CODES = {"none": L.SMOOTH_NONE, "error": L.SMOOTH_ERROR, "time": L.SMOOTH_TIME}


@dataclass(frozen=True)
class Smoothing:
    """The cubic smoothing of eq. (15) (SPEC §5). mode: "error" (bands of full width
    distance_band_m / angle_band_deg centred on each threshold), "time" (a window of window_s
    after each switch) or "none"."""

    mode: str = "error"
    distance_band_m: float = 1.0
    angle_band_deg: float = 20.0
    window_s: float = 0.5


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
    derivative_tau_s: float = 0.05
    arrival_radius_m: float = 0.0

    def validate(self) -> None:
        for i, g in enumerate(self.gains):
            if not (math.isfinite(g) and 0.0 <= g <= MAX_GAIN):
                raise ValueError(f"controller gain {i} must be in [0, {MAX_GAIN:g}] (got {g!r})")
        if not (math.isfinite(self.derivative_tau_s) and self.derivative_tau_s >= 0.0):
            raise ValueError("derivative filter time constant must be finite and >= 0")
        if not (math.isfinite(self.arrival_radius_m) and 0.0 <= self.arrival_radius_m <= 100.0):
            raise ValueError(
                f"arrival radius must be in [0, 100] m (got {self.arrival_radius_m!r})"
            )
        sm = self.smoothing
        if sm.mode == "error":
            check_band_widths(self.table, sm.distance_band_m, math.radians(sm.angle_band_deg))
        elif sm.mode == "time":
            if not (math.isfinite(sm.window_s) and 0.0 < sm.window_s <= 60.0):
                raise ValueError(f"smoothing window must be in (0, 60] s (got {sm.window_s!r})")
        elif sm.mode != "none":
            raise ValueError(f"unknown smoothing {sm.mode!r}: use error or time")

    @property
    def smoothing_code(self) -> int:
        return _SMOOTHING_CODES[self.smoothing.mode]


def traditional_pid(
    gains: Gains6 = TRADITIONAL_GAINS, arrival_radius_m: float = 0.0
) -> ControllerSpec:
    return ControllerSpec("pid", L.CTRL_PID, RuleTable.single_rule(gains, "fixed"), gains,
                          arrival_radius_m=arrival_radius_m)  # fmt: skip


def expert(table: RuleTable, arrival_radius_m: float = 0.0) -> ControllerSpec:
    return ControllerSpec("expert", L.CTRL_EXPERT, table, arrival_radius_m=arrival_radius_m)


def expert_smooth(
    table: RuleTable, smoothing: Smoothing | None = None, arrival_radius_m: float = 0.0
) -> ControllerSpec:
    return ControllerSpec("expert-smooth", L.CTRL_EXPERT, table, smoothing=smoothing or Smoothing(),
                          arrival_radius_m=arrival_radius_m)  # fmt: skip


def make_controller(
    name: str,
    table: RuleTable,
    *,
    gains: Gains6 = TRADITIONAL_GAINS,
    smoothing: Smoothing | None = None,
    arrival_radius_m: float = 0.0,
) -> ControllerSpec:
    """A controller by its command-line name."""
    if name == "pid":
        return traditional_pid(gains, arrival_radius_m)
    if name == "expert":
        return expert(table, arrival_radius_m)
    if name == "expert-smooth":
        return expert_smooth(table, smoothing, arrival_radius_m)
    raise ValueError(f"unknown controller {name!r}: use one of {', '.join(CONTROLLER_NAMES)}")
