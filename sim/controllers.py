"""The three controllers the paper compares, as specifications the kernel executes.

- ``pid``: the traditional PID, fixed gains. Default: Table 1's rule for ordinary pursuit
  (target ahead, |e_a| <= 60 deg, 3 m < e_l < 5 m): angular (0.3, 0.1, 0.08), linear (0.2, 0, 0).
  A PID tuned for ordinary following and left there, as the paper's baseline evidently was.
- ``expert``: gains switched by the knowledge base's rules (hard switching).
- ``expert-smooth``: the same with the cubic smoothing of eq. (15), read in the error domain
  (default: a band around each threshold) or in time (a window after each switch).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from kb.inference import check_band_widths
from kb.table import RuleTable
from sim import layout as L

Gains6 = tuple[float, float, float, float, float, float]

TRADITIONAL_GAINS: Gains6 = (0.3, 0.1, 0.08, 0.2, 0.0, 0.0)
"""kp_a, ki_a, kd_a, kp_l, ki_l, kd_l of the traditional PID (Table 1, 3-5 m, target ahead)."""

CONTROLLER_NAMES = ("pid", "expert", "expert-smooth")
SMOOTHING_MODES = ("error", "time")


@dataclass(frozen=True, eq=False)
class ControllerSpec:
    """What the kernel needs to run one controller.

    distance_band_m / angle_band_deg: full widths of the error-domain smoothing bands, centred
    on each threshold. window_s: the time-domain smoothing window. derivative_tau_s: the
    derivative filter's time constant (both channels)."""

    name: str
    kind: int
    table: RuleTable
    gains: Gains6 = TRADITIONAL_GAINS
    smoothing: str = "none"
    distance_band_m: float = 1.0
    angle_band_deg: float = 20.0
    window_s: float = 0.5
    derivative_tau_s: float = 0.05

    def validate(self) -> None:
        for i, g in enumerate(self.gains):
            if not (math.isfinite(g) and 0.0 <= g <= 100.0):
                raise ValueError(f"controller gain {i} must be in [0, 100] (got {g!r})")
        if not (math.isfinite(self.derivative_tau_s) and self.derivative_tau_s >= 0.0):
            raise ValueError("derivative filter time constant must be finite and >= 0")
        if self.smoothing == "error":
            check_band_widths(self.table, self.distance_band_m, math.radians(self.angle_band_deg))
        elif self.smoothing == "time":
            if not (math.isfinite(self.window_s) and 0.0 < self.window_s <= 60.0):
                raise ValueError(f"smoothing window must be in (0, 60] s (got {self.window_s!r})")
        elif self.smoothing != "none":
            raise ValueError(f"unknown smoothing {self.smoothing!r}: use error or time")

    @property
    def smoothing_code(self) -> int:
        return {"none": L.SMOOTH_NONE, "error": L.SMOOTH_ERROR, "time": L.SMOOTH_TIME}[
            self.smoothing
        ]


def traditional_pid(gains: Gains6 = TRADITIONAL_GAINS) -> ControllerSpec:
    return ControllerSpec("pid", L.CTRL_PID, RuleTable.single_rule(gains, "fixed"), gains)


def expert(table: RuleTable) -> ControllerSpec:
    return ControllerSpec("expert", L.CTRL_EXPERT, table)


def expert_smooth(
    table: RuleTable,
    smoothing: str = "error",
    distance_band_m: float = 1.0,
    angle_band_deg: float = 20.0,
    window_s: float = 0.5,
) -> ControllerSpec:
    return ControllerSpec("expert-smooth", L.CTRL_EXPERT, table, smoothing=smoothing,
                          distance_band_m=distance_band_m, angle_band_deg=angle_band_deg,
                          window_s=window_s)  # fmt: skip


def make_controller(
    name: str,
    table: RuleTable,
    *,
    gains: Gains6 = TRADITIONAL_GAINS,
    smoothing: str = "error",
    distance_band_m: float = 1.0,
    angle_band_deg: float = 20.0,
    window_s: float = 0.5,
) -> ControllerSpec:
    """A controller by its command-line name."""
    if name == "pid":
        return traditional_pid(gains)
    if name == "expert":
        return expert(table)
    if name == "expert-smooth":
        return expert_smooth(table, smoothing, distance_band_m, angle_band_deg, window_s)
    raise ValueError(f"unknown controller {name!r}: use one of {', '.join(CONTROLLER_NAMES)}")
