"""Checks of a knowledge base before a run, in plain words: document + vehicle -> findings.

Pure (no I/O, no clock): `check_document(doc, settings)` returns a `CheckReport`, a pydantic
model the CLI prints and the REST API returns as it is. What is checked (docs/check.md):

- per cell and channel, the linearised closed loop analysed with python-control, in discrete
  time at the control period (the kernel is discrete: it samples the errors once a period and
  holds the command, so the z-domain model is the simulator's own, latency being an exact
  z^-n and no delay approximation is needed): the driver's command scale, the first-order
  wheel-speed lag (tau) composed over the physics substeps exactly as `sim.vehicle` integrates
  it, the integration from speed to error, and the cell's PID as `sim.pid` computes it (the
  integral with the period's error, the derivative through its first-order filter).
  Saturation, the acceleration limit and the coupling of the channels (the bearing moves
  as the robot drives) are left out: the model holds for small errors inside the cell;
- the predicted command jump at each boundary: the P terms' difference at the error on the
  boundary, each side clamped to the channel's output limit, against the smoothing in force;
- chattering risk where measurement noise crosses a boundary with no smoothing band (the
  kernel has no hysteresis at thresholds), gains that decrease with distance, and the cells
  whose gains are reconstructed rather than read in the source.

A saved document is never refused for a finding: only `kb.document`'s validation refuses.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass, field
from functools import lru_cache
from typing import TYPE_CHECKING, Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict

from kb.document import KnowledgeBaseDocument
from sim import params as P
from sim.controllers import Smoothing
from sim.engine import NoiseParams
from sim.scenarios import RunSpec
from sim.vehicle import VehicleParams

if TYPE_CHECKING:
    import control as ct


def _control() -> Any:
    """python-control, imported when a check runs: with scipy.signal and matplotlib it takes
    3 s, which every `expertpid` command paid at its start and the server's process held for
    checks that run in their own worker (app/api/kb_check.py)."""
    import control

    return control


__all__ = [
    "BoundaryJump",
    "ChannelLoop",
    "CheckReport",
    "CheckSettings",
    "Finding",
    "check_document",
    "closed_loop",
    "predicted_jump",
    "step_error",
]

Severity = Literal["error", "warning", "info"]
Channel = Literal["linear", "angular"]
CHANNELS: tuple[Channel, ...] = ("angular", "linear")
_GAIN_INDEX = {"angular": 0, "linear": 3}  # sim.expert.GAIN_NAMES: kp_a, ki_a, kd_a, kp_l..
SEVERITY_ORDER = {"error": 0, "warning": 1, "info": 2}

DEFAULT_JUMP_FRACTION = 0.1
"""A boundary is named when its predicted jump exceeds this share of the channel's output
limit (the driver's limit in command units): 0.1 of 0.75 units is 0.3 rad/s at scale 4."""
DEFAULT_MIN_DAMPING = 0.3
"""A stable cell whose least damped closed-loop pole has a damping ratio below this is named
(0.3: an overshoot of about 37 % in a second-order step response)."""
MIN_PHASE_MARGIN_DEG = 30.0
MIN_GAIN_MARGIN = 2.0  # 6 dB
NOISE_SIGMAS = 2.0
"""Noise crosses a boundary while the error is within this many standard deviations of it."""


@dataclass(frozen=True)
class CheckSettings:
    """What the checks read besides the document: the vehicle, the control period, the
    platform's noise and latency, the controller and its smoothing, and the thresholds of
    the findings. Defaults are the simulation's own."""

    vehicle: VehicleParams = field(default_factory=VehicleParams)
    noise: NoiseParams = field(default_factory=NoiseParams)
    dt_s: float = P.DT.default
    substeps: int = P.SUBSTEPS.default
    derivative_tau_s: float = P.DERIVATIVE_TAU.default
    controller: str = P.CONTROLLER.default
    smoothing: Smoothing = field(default_factory=Smoothing)
    jump_fraction: float = DEFAULT_JUMP_FRACTION
    min_damping: float = DEFAULT_MIN_DAMPING

    @classmethod
    def from_spec(cls, spec: RunSpec, jump_fraction: float = DEFAULT_JUMP_FRACTION,
                  min_damping: float = DEFAULT_MIN_DAMPING) -> CheckSettings:  # fmt: skip
        """The settings of a run as a person sets it up (app.options.RunOptions.to_run_spec)."""
        return cls(vehicle=spec.vehicle, noise=spec.noise, dt_s=spec.dt_s,
                   substeps=spec.substeps, controller=spec.controller,
                   smoothing=spec.smoothing_params, jump_fraction=jump_fraction,
                   min_damping=min_damping)  # fmt: skip

    @property
    def latency_steps(self) -> int:
        return round(self.noise.latency_s / self.dt_s)

    def limit(self, channel: Channel) -> float:
        """The channel's output limit in command units (as sim.engine packs it)."""
        v = self.vehicle
        top = v.speed_max_m_s if channel == "linear" else v.turn_rate_max_rad_s
        return top / v.command_scale

    @property
    def switching(self) -> str:
        """How gains change at a boundary: 'none' (hard switching: `expert`), the smoothing
        mode of `expert-smooth` ('error', 'time', or another mode's name), 'bilinear' for a
        controller interpolating between the cells' centres (no step at a boundary), and
        'fixed' for one whose gains do not come from the table's cells."""
        if self.controller == "expert":
            return "none"
        if self.controller == "expert-smooth":
            return self.smoothing.mode
        if self.controller == "scheduled-pid":
            return "bilinear"
        return "fixed"


# --- report models -----------------------------------------------------------------------


class _Model(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")


class Pole(_Model):
    re: float
    im: float
    magnitude: float
    damping: float | None
    """Damping ratio of the pole's continuous equivalent s = ln(z)/dt; None at z = 0."""


class ChannelLoop(_Model):
    """One channel's linearised closed loop in one cell. Margins are None where infinite
    (no crossover); settling time and overshoot are of the reference point's step."""

    channel: Channel
    kp: float
    ki: float
    kd: float
    stable: bool
    poles: list[Pole]
    least_damping: float | None
    gain_margin: float | None
    phase_margin_deg: float | None
    settling_time_s: float | None
    overshoot_pct: float | None
    linear_up_to: float | None
    """The error (m or rad) up to which the P term stays inside the output limit: beyond it
    the channel saturates and the linear model no longer holds (None: kp is 0)."""


class CellCheck(_Model):
    row: int
    col: int
    name: str
    inferred: list[str]
    angular: ChannelLoop
    linear: ChannelLoop


class BoundaryJump(_Model):
    """The predicted command jump where the errors cross from cell a to cell b."""

    axis: Literal["distance", "angle"]
    threshold: float
    unit: str
    cell_a: str
    cell_b: str
    row_a: int
    col_a: int
    row_b: int
    col_b: int
    jump_linear: float
    jump_angular: float
    at_linear: float
    at_angular: float
    """The error at which each channel's jump is largest on this boundary: the threshold
    on its own axis, the worst case over the cell's range on the other (m, rad)."""


class Finding(_Model):
    kind: Literal["stability", "damping", "jump", "chattering", "monotonicity", "inferred"]
    severity: Severity
    where: str
    cells: list[tuple[int, int]]
    """The cells (row, column) the finding is about: one, or the two sides of a boundary."""
    numbers: dict[str, float | str | None]
    message: str
    advice: str


class CheckReport(_Model):
    name: str
    model: str
    """How the loops were modelled, in one sentence."""
    switching: str
    findings: list[Finding]
    cells: list[CellCheck]
    boundaries: list[BoundaryJump]

    def counts(self) -> dict[str, int]:
        out = dict.fromkeys(SEVERITY_ORDER, 0)
        for f in self.findings:
            out[f.severity] += 1
        return out


# --- the linear model ---------------------------------------------------------------------


def _plant(s: CheckSettings) -> ct.StateSpace:
    """Command u -> progress toward the reference (m for linear, rad for angular), over one
    control period: the driver's scale, the first-order wheel loop solved exactly per
    substep, the body moved by the mean of each substep's start and end speeds (sim.vehicle),
    then the latency as whole periods. State [speed, progress, delay line...]."""
    ct = _control()
    h = s.dt_s / s.substeps
    a = math.exp(-h / s.vehicle.wheel_tau_s)
    sub = np.array([[a, 0.0, 1.0 - a], [0.5 * h * (1.0 + a), 1.0, 0.5 * h * (1.0 - a)],
                    [0.0, 0.0, 1.0]])  # fmt: skip
    m = np.linalg.matrix_power(sub, s.substeps)  # [speed, progress, set point] -> next
    k = s.vehicle.command_scale
    plant = ct.ss(m[:2, :2], m[:2, 2:3] * k, [[0.0, 1.0]], [[0.0]], s.dt_s)
    n = s.latency_steps
    if n:
        shift = np.eye(n, k=-1)
        b = np.zeros((n, 1))
        b[0, 0] = 1.0
        c = np.zeros((1, n))
        c[0, -1] = 1.0
        plant = ct.series(ct.ss(shift, b, c, [[0.0]], s.dt_s), plant)
    return plant


def _pid(kp: float, ki: float, kd: float, s: CheckSettings) -> ct.StateSpace:
    """sim.pid's channel as a transfer function of the error: kp + ki dt z/(z-1) +
    kd alpha/dt (z-1)/(z-(1-alpha)), alpha = dt/(tau+dt); terms with a zero gain left out,
    so that no pole of a term that is absent enters the loop."""
    ct = _control()
    dt = s.dt_s
    parts = [ct.tf([kp], [1.0], dt)]
    if ki:
        parts.append(ct.tf([ki * dt, 0.0], [1.0, -1.0], dt))
    if kd:
        alpha = dt / (s.derivative_tau_s + dt)
        parts.append(ct.tf([kd * alpha / dt, -kd * alpha / dt], [1.0, -(1.0 - alpha)], dt))
    total = parts[0]
    for p in parts[1:]:
        total = ct.parallel(total, p)
    return ct.ss(total)


def closed_loop(kp: float, ki: float, kd: float, s: CheckSettings) -> tuple[Any, Any]:
    """(open loop L = PID * plant, closed loop T = L / (1 + L)) in discrete time (dt_s)."""
    ct = _control()
    loop = ct.series(_pid(kp, ki, kd, s), _plant(s))
    return loop, ct.feedback(loop, 1)


def step_error(kp: float, ki: float, kd: float, s: CheckSettings, steps: int) -> np.ndarray:
    """The error of the linear model, period by period, after the reference point steps by
    1 (m or rad) with the robot at rest on it: e = 1 - (T's step response)."""
    ct = _control()
    _, t_loop = closed_loop(kp, ki, kd, s)
    resp = ct.step_response(t_loop, T=np.arange(steps) * s.dt_s)
    return 1.0 - np.asarray(resp.outputs).reshape(-1)


def _pole(z: complex, dt: float) -> Pole:
    damping = None
    if abs(z) > 1e-12:
        sp = np.log(complex(z)) / dt
        damping = float(-sp.real / abs(sp)) if abs(sp) > 0 else 1.0
    return Pole(re=float(z.real), im=float(z.imag), magnitude=float(abs(z)), damping=damping)


def _finite_or_none(v: float) -> float | None:
    return float(v) if math.isfinite(v) else None


@lru_cache(maxsize=4096)
def _analyse(kp: float, ki: float, kd: float, channel: Channel, s: CheckSettings) -> ChannelLoop:
    ct = _control()
    loop, t_loop = closed_loop(kp, ki, kd, s)
    zs = np.linalg.eigvals(np.asarray(t_loop.A)) if t_loop.nstates else np.array([])
    poles = sorted((_pole(z, s.dt_s) for z in zs), key=lambda p: -p.magnitude)
    stable = all(p.magnitude < 1.0 - 1e-12 for p in poles)
    dampings = [p.damping for p in poles if p.damping is not None]
    least = min(dampings) if dampings else None
    gm = pm = None
    if kp or ki or kd:
        # The polynomial method: exact crossings of the rational L(z) (the frequency-response
        # fallback it warns about interpolates a sampled curve, slower and no more exact:
        # both agree to 1e-4 on Table 1's cells, and it misses phase crossovers near z = 1).
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            gm_raw, pm_raw, *_ = ct.stability_margins(loop, method="poly")
        gm, pm = _finite_or_none(gm_raw), _finite_or_none(pm_raw)
    settling = overshoot = None
    if stable and (kp or ki or kd):
        slowest = max(p.magnitude for p in poles)
        # Long enough for the slowest pole to decay to 1e-3 of its start (step_info takes
        # the final value from the DC gain, so the horizon only has to cover the settling).
        n = int(min(100_000, max(50, math.log(1e-3) / math.log(max(slowest, 1e-9)))))
        info = ct.step_info(t_loop, T=np.arange(n) * s.dt_s, SettlingTimeThreshold=0.02)
        settling = _finite_or_none(info["SettlingTime"])
        overshoot = _finite_or_none(info["Overshoot"])
    lim = s.limit(channel)
    return ChannelLoop(
        channel=channel, kp=kp, ki=ki, kd=kd, stable=stable, poles=poles,
        least_damping=least, gain_margin=gm, phase_margin_deg=pm,
        settling_time_s=settling, overshoot_pct=overshoot,
        linear_up_to=lim / kp if kp > 0 else None,
    )  # fmt: skip


def _gains(doc: KnowledgeBaseDocument, row: int, col: int, ch: Channel) -> tuple[float, ...]:
    g = doc.table.gains[row, col]
    i = _GAIN_INDEX[ch]
    return float(g[i]), float(g[i + 1]), float(g[i + 2])


# --- boundaries ---------------------------------------------------------------------------


def _clip(x: float, lim: float) -> float:
    return min(max(x, -lim), lim)


def predicted_jump(kp_a: float, kp_b: float, lo: float, hi: float, lim: float
                   ) -> tuple[float, float]:  # fmt: skip
    """The largest |clip(kp_a e) - clip(kp_b e)| for an error e in [lo, hi] (hi may be inf),
    and the e where it is: the jump of the P term when the gain changes at that error, each
    output clamped to +-lim as sim.pid clamps it. Piecewise linear in e, so its largest value
    is at an end or where one side reaches the limit."""
    big = max(kp_a, kp_b)
    top = hi if math.isfinite(hi) else max(lo, lim / min(k for k in (kp_a, kp_b, 1e300) if k > 0))
    candidates = {lo, top}
    for k in (kp_a, kp_b):
        if k > 0 and lo <= lim / k <= top:
            candidates.add(lim / k)
    if big == 0:
        return 0.0, lo
    best = max(candidates, key=lambda e: (abs(_clip(kp_a * e, lim) - _clip(kp_b * e, lim)), -e))
    return abs(_clip(kp_a * best, lim) - _clip(kp_b * best, lim)), best


def _edges(thresholds: list[float], i: int, top: float) -> tuple[float, float]:
    lo = thresholds[i - 1] if i > 0 else 0.0
    hi = thresholds[i] if i < len(thresholds) else top
    return lo, hi


def _boundary(
    doc: KnowledgeBaseDocument, s: CheckSettings, cells: tuple[int, int, int, int],
    ranges: tuple[tuple[float, float], tuple[float, float]], axis: Literal["distance", "angle"],
    threshold: float,
) -> BoundaryJump:  # fmt: skip
    """The jump from cell (i, j) to (k, l); ranges: the linear and angular errors' ranges on
    the boundary (one point on its own axis)."""
    i, j, k, m = cells
    jumps = [
        predicted_jump(_gains(doc, i, j, ch)[0], _gains(doc, k, m, ch)[0], *rng, s.limit(ch))
        for ch, rng in zip(CHANNELS[::-1], ranges, strict=True)
    ]
    return BoundaryJump(
        axis=axis, threshold=threshold, unit="m" if axis == "distance" else "deg",
        cell_a=doc.rule_name(i, j), cell_b=doc.rule_name(k, m), row_a=i, col_a=j, row_b=k, col_b=m,
        jump_linear=jumps[0][0], jump_angular=jumps[1][0], at_linear=jumps[0][1],
        at_angular=jumps[1][1],
    )  # fmt: skip


def _boundaries(doc: KnowledgeBaseDocument, s: CheckSettings) -> list[BoundaryJump]:
    d = list(doc.distance_thresholds_m)
    a = [math.radians(x) for x in doc.angle_thresholds_deg]
    rows, cols = doc.shape
    out = []
    for i, thr in enumerate(d):  # between rows i and i+1, in every column
        for j in range(cols):
            ranges = ((thr, thr), _edges(a, j, math.pi))
            out.append(_boundary(doc, s, (i, j, i + 1, j), ranges, "distance", thr))
    for j, thr in enumerate(a):  # between columns j and j+1, in every row
        for i in range(rows):
            ranges = (_edges(d, i, math.inf), (thr, thr))
            out.append(_boundary(doc, s, (i, j, i, j + 1), ranges, "angle", math.degrees(thr)))
    return out


def _sides(b: BoundaryJump) -> list[tuple[int, int]]:
    return [(b.row_a, b.col_a), (b.row_b, b.col_b)]


def _boundary_where(b: BoundaryJump) -> str:
    sym = "e_l" if b.axis == "distance" else "|e_a|"
    return f"boundary {sym} = {b.threshold:g} {b.unit} between {b.cell_a} and {b.cell_b}"


# --- findings -----------------------------------------------------------------------------


def _loop_findings(cell: CellCheck, s: CheckSettings) -> list[Finding]:
    out = []
    here = [(cell.row, cell.col)]
    for loop in (cell.angular, cell.linear):
        where = f"cell {cell.name} (row {cell.row}, column {cell.col}), {loop.channel} channel"
        gains = f"kp {loop.kp:g}, ki {loop.ki:g}, kd {loop.kd:g}"
        worst = loop.poles[0] if loop.poles else None
        numbers: dict[str, float | str | None] = {
            "kp": loop.kp, "ki": loop.ki, "kd": loop.kd,
            "gain_margin": loop.gain_margin, "phase_margin_deg": loop.phase_margin_deg,
            "least_damping": loop.least_damping,
        }  # fmt: skip
        if worst is not None:
            numbers["pole"] = _pole_text(worst)
            numbers["pole_magnitude"] = worst.magnitude
        if not (loop.kp or loop.ki or loop.kd):
            out.append(Finding(
                kind="stability", severity="warning", where=where, cells=here, numbers=numbers,
                message="no feedback: kp, ki and kd are all 0, so this channel's error is "
                "never corrected while the errors are in this cell (a pole at z = 1)",
                advice="give the channel a kp unless the cell is meant to hold this command",
            ))  # fmt: skip
            continue
        if not loop.stable and worst is not None and worst.magnitude <= 1.0 + 1e-9:
            out.append(Finding(
                kind="stability", severity="warning", where=where, cells=here, numbers=numbers,
                message=f"marginally stable with {gains}: a pole on the unit circle at z = "
                f"{_pole_text(worst)}, so an error here is not driven to zero",
                advice="add proportional gain",
            ))  # fmt: skip
            continue
        if not loop.stable:
            assert worst is not None
            out.append(Finding(
                kind="stability", severity="error", where=where, cells=here, numbers=numbers,
                message=f"unstable: the closed loop with {gains} has a pole at z = "
                f"{_pole_text(worst)} (|z| = {worst.magnitude:.4g} > 1) at dt {s.dt_s:g} s",
                advice="lower this cell's kp or kd (or shorten the control period); the "
                "gain margin says by how much kp may grow from a stable value",
            ))  # fmt: skip
            continue
        weak = []
        if loop.least_damping is not None and loop.least_damping < s.min_damping:
            weak.append(f"damping ratio {loop.least_damping:.3g} < {s.min_damping:g}")
        if loop.phase_margin_deg is not None and loop.phase_margin_deg < MIN_PHASE_MARGIN_DEG:
            weak.append(f"phase margin {loop.phase_margin_deg:.3g} deg < {MIN_PHASE_MARGIN_DEG:g}")
        if loop.gain_margin is not None and loop.gain_margin < MIN_GAIN_MARGIN:
            weak.append(f"gain margin {loop.gain_margin:.3g} < {MIN_GAIN_MARGIN:g}")
        if weak:
            least = min((p for p in loop.poles if p.damping is not None),
                        key=lambda p: p.damping or 0.0)  # fmt: skip
            out.append(Finding(
                kind="damping", severity="warning", where=where, cells=here, numbers=numbers,
                message=f"poorly damped with {gains}: {', '.join(weak)} (least damped pole "
                f"z = {_pole_text(least)})",
                advice="lower kp or ki, or add derivative gain, until the damping ratio is "
                f"at least {s.min_damping:g}",
            ))  # fmt: skip
    return out


def _pole_text(p: Pole) -> str:
    if abs(p.im) < 1e-12:
        return f"{p.re:.5g}"
    return f"{p.re:.5g} {'+' if p.im >= 0 else '-'} {abs(p.im):.5g}j"


def _jump_findings(bounds: list[BoundaryJump], s: CheckSettings) -> list[Finding]:
    out = []
    sw = s.switching
    for b in bounds:
        pairs: tuple[tuple[Channel, float], ...] = (
            ("linear", b.jump_linear),
            ("angular", b.jump_angular),
        )
        over = [(ch, j, s.limit(ch)) for ch, j in pairs if j > s.jump_fraction * s.limit(ch)]
        if not over or sw in ("fixed", "bilinear"):
            continue
        parts = [f"{ch} {j:.3g} units ({j / lim:.0%} of its limit {lim:.3g})"
                 for ch, j, lim in over]  # fmt: skip
        numbers: dict[str, float | str | None] = {
            "jump_linear": b.jump_linear, "jump_angular": b.jump_angular,
            "at_linear": b.at_linear, "at_angular": b.at_angular,
            "threshold_fraction": s.jump_fraction, "switching": sw,
        }  # fmt: skip
        text = f"a switch here jumps the command by {' and '.join(parts)} in one period"
        if sw == "none":
            severity: Severity = "warning"
            advice = (
                "use expert-smooth (error bands or a time window), or bring the two "
                "cells' kp closer"
            )
        elif sw == "error":
            band = (
                s.smoothing.distance_band_m if b.axis == "distance" else s.smoothing.angle_band_deg
            )
            if band <= 0:
                severity = "warning"
                advice = f"set a smoothing band on this axis (now 0 {b.unit})"
            else:
                severity = "info"
                text += f" without smoothing; the error band of {band:g} {b.unit} spreads it"
                advice = "none needed while the band is in force"
        else:
            severity = "info"
            text += f" without smoothing; the '{sw}' smoothing in force spreads it"
            advice = "none needed while this smoothing is in force"
        out.append(Finding(kind="jump", severity=severity, where=_boundary_where(b),
                           cells=_sides(b), numbers=numbers, message=text,
                           advice=advice))  # fmt: skip
    return out


def _chatter_findings(doc: KnowledgeBaseDocument, bounds: list[BoundaryJump],
                      s: CheckSettings) -> list[Finding]:  # fmt: skip
    sigma_pos = s.noise.pose_std_m
    sigma_yaw = math.radians(s.noise.yaw_std_deg)
    if s.switching in ("fixed", "bilinear") or (sigma_pos == 0 and sigma_yaw == 0):
        return []
    out = []
    d = list(doc.distance_thresholds_m)
    for b in bounds:
        if b.jump_linear == 0 and b.jump_angular == 0:
            continue  # the same P gains on both sides: crossing changes nothing that jumps
        band = s.smoothing.distance_band_m if b.axis == "distance" else s.smoothing.angle_band_deg
        if s.switching == "error" and band > 0:
            continue
        if b.axis == "distance":
            # Both poses are measured with noise of std sigma per axis: e_l's std is sqrt(2) sigma.
            sigma, unit, at = math.sqrt(2.0) * sigma_pos, "m", b.threshold
            zone = f"+-{NOISE_SIGMAS * sigma:.3g} m"
        else:
            # The bearing's noise from the positions is sqrt(2) sigma / e_l, largest nearest.
            lo, hi = _edges(d, b.row_a, math.inf)
            e_l = max(lo, 0.5 * (lo + hi) if math.isfinite(hi) else lo, 0.1)
            sigma = math.sqrt(sigma_yaw**2 + 2.0 * (sigma_pos / e_l) ** 2)
            unit, at = "deg", b.threshold
            sigma = math.degrees(sigma)
            zone = f"+-{NOISE_SIGMAS * sigma:.3g} deg (at e_l = {e_l:.3g} m)"
        if sigma == 0:
            continue
        out.append(Finding(
            kind="chattering", severity="warning", where=_boundary_where(b), cells=_sides(b),
            numbers={"noise_std": sigma, "unit": unit, "threshold": at,
                     "jump_linear": b.jump_linear, "jump_angular": b.jump_angular,
                     "switching": s.switching},
            message=f"measurement noise (std {sigma:.3g} {unit}) crosses this boundary back "
            f"and forth while the error is within {zone} of it, and with no smoothing band "
            f"and no hysteresis each crossing switches the gains (jumps up to "
            f"{max(b.jump_linear, b.jump_angular):.3g} units)",
            advice="use expert-smooth with an error band wider than the noise "
            f"({2 * NOISE_SIGMAS * sigma:.3g} {unit}), or make the cells' gains equal here",
        ))  # fmt: skip
    return out


def _monotonic_findings(doc: KnowledgeBaseDocument) -> list[Finding]:
    out = []
    rows, cols = doc.shape
    for j in range(cols):
        for i in range(rows - 1):
            near, far = _gains(doc, i, j, "linear")[0], _gains(doc, i + 1, j, "linear")[0]
            if far < near:
                thr = doc.distance_thresholds_m[i]
                out.append(Finding(
                    kind="monotonicity", severity="warning", cells=[(i, j), (i + 1, j)],
                    where=f"{doc.rule_name(i, j)} -> {doc.rule_name(i + 1, j)} "
                    f"(e_l past {thr:g} m)",
                    numbers={"kp_near": near, "kp_far": far, "threshold_m": thr},
                    message=f"the linear kp falls from {near:g} to {far:g} as the distance "
                    f"grows past {thr:g} m: the robot would be slower when further, against "
                    "the rule's intent (faster when further)",
                    advice=f"make the linear kp of {doc.rule_name(i + 1, j)} at least {near:g}",
                ))  # fmt: skip
    return out


def _inferred_findings(doc: KnowledgeBaseDocument) -> list[Finding]:
    out = []
    for i, row in enumerate(doc.rules):
        for j, rule in enumerate(row):
            if rule.inferred:
                paths = ", ".join(rule.inferred)
                g = {p: getattr(getattr(rule, p.split(".")[0]), p.split(".")[1])
                     for p in rule.inferred}  # fmt: skip
                out.append(Finding(
                    kind="inferred", severity="info", cells=[(i, j)],
                    where=f"cell {doc.rule_name(i, j)} (row {i}, column {j})",
                    numbers={p: float(v) for p, v in g.items()},
                    message=f"{paths} reconstructed, not read in the source",
                    advice="measure these gains on the platform or check them against the "
                    "source before relying on this cell",
                ))  # fmt: skip
    return out


def describe_model(s: CheckSettings) -> str:
    lat = s.latency_steps
    delay = f", latency z^-{lat} ({lat} periods)" if lat else ", no latency"
    return (
        f"discrete at dt = {s.dt_s:g} s (the kernel samples once a period and holds the "
        f"command, so no delay approximation is needed){delay}; plant: command scale "
        f"{s.vehicle.command_scale:g}, wheel-speed lag tau {s.vehicle.wheel_tau_s:g} s over "
        f"{s.substeps} substep(s), integrator to the error; PID with derivative filter tau "
        f"{s.derivative_tau_s:g} s; saturation-free, channels decoupled"
    )


def check_document(doc: KnowledgeBaseDocument, settings: CheckSettings | None = None
                   ) -> CheckReport:  # fmt: skip
    """Every check of a validated document; findings ordered by severity, then as found."""
    s = settings or CheckSettings()
    cells = []
    rows, cols = doc.shape
    for i in range(rows):
        for j in range(cols):
            loops = {ch: _analyse(*_gains(doc, i, j, ch), ch, s) for ch in CHANNELS}
            cells.append(CellCheck(row=i, col=j, name=doc.rule_name(i, j),
                                   inferred=list(doc.rules[i][j].inferred),
                                   angular=loops["angular"], linear=loops["linear"]))  # fmt: skip
    bounds = _boundaries(doc, s)
    findings = [f for c in cells for f in _loop_findings(c, s)]
    findings += _jump_findings(bounds, s)
    findings += _chatter_findings(doc, bounds, s)
    findings += _monotonic_findings(doc)
    findings += _inferred_findings(doc)
    findings.sort(key=lambda f: SEVERITY_ORDER[f.severity])
    return CheckReport(name=doc.name, model=describe_model(s), switching=s.switching,
                       findings=findings, cells=cells, boundaries=bounds)  # fmt: skip
