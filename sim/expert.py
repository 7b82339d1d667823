"""The expert controller's knowledge side, in one place: the rule table, rule matching (eq. 16),
the error-domain band blending and the time-domain smoothing of eq. (15).

`RuleTable` is the immutable table the simulation reads; `kb` compiles its documents into it.
Rows are distance intervals in ascending e_l, columns heading intervals in ascending |e_a|;
rule ``r = row * n_cols + col``; gains ordered as `GAIN_NAMES`. The compiled functions are
inlined into the kernel (`sim.kernel`); `infer` is the same code for one point, for people
and the REST API.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
from numba import njit

from sim import params as P
from sim.params import MAX_GAIN, MAX_THRESHOLDS, MIN_ANGLE_BAND_RAD, MIN_DISTANCE_BAND_M
from sim.pid import Channel

__all__ = ["GAIN_NAMES", "GAIN_PATHS", "MAX_GAIN", "MAX_THRESHOLDS", "MIN_ANGLE_BAND_RAD",
           "MIN_DISTANCE_BAND_M", "Inference", "RuleTable", "check_band_widths", "infer",
           "wrap_angle"]  # fmt: skip

GAIN_NAMES = ("kp_a", "ki_a", "kd_a", "kp_l", "ki_l", "kd_l")
"""Order of the six gains everywhere: angular (kp, ki, kd), then linear (kp, ki, kd)."""
GAIN_PATHS: tuple[tuple[str, str], ...] = tuple(
    ("angular" if name.endswith("_a") else "linear", name[:2]) for name in GAIN_NAMES
)
"""Each gain of GAIN_NAMES as (channel, term) of a knowledge-base rule: ("angular", "kp")..."""

TWO_PI = 2.0 * math.pi


@dataclass(frozen=True, eq=False)
class RuleTable:
    """Thresholds, boundary sides and gains of a knowledge base; validated when built.

    distance_thresholds_m: (n_rows - 1,) strictly increasing, > 0, metres.
    distance_above: (n_rows - 1,) bool; True if e_l equal to the threshold belongs to the row above.
    angle_thresholds_rad: (n_cols - 1,) strictly increasing in (0, pi), radians of |e_a|.
    angle_above: (n_cols - 1,) bool, as distance_above for the columns.
    gains: (n_rows, n_cols, 6) float64, ordered as GAIN_NAMES, each in [0, MAX_GAIN].
    rule_names: one label per rule, row-major.
    """

    distance_thresholds_m: np.ndarray
    distance_above: np.ndarray
    angle_thresholds_rad: np.ndarray
    angle_above: np.ndarray
    gains: np.ndarray
    rule_names: tuple[str, ...]

    def __post_init__(self) -> None:
        conv = {
            "distance_thresholds_m": np.float64,
            "distance_above": np.bool_,
            "angle_thresholds_rad": np.float64,
            "angle_above": np.bool_,
            "gains": np.float64,
        }
        for name, dtype in conv.items():
            arr: np.ndarray = np.array(getattr(self, name), dtype=dtype, copy=True)
            arr.setflags(write=False)
            object.__setattr__(self, name, arr)
        self._check()

    def _check(self) -> None:
        """Raise ParameterError naming the knowledge-base field (as the document spells it:
        angle thresholds in degrees) that the table cannot hold."""
        d, a, g = self.distance_thresholds_m, self.angle_thresholds_rad, self.gains
        for param, thr, above, scale in (
            (P.DISTANCE_THRESHOLD, d, self.distance_above, 1.0),
            (P.ANGLE_THRESHOLD, a, self.angle_above, 180.0 / math.pi),
        ):
            if thr.ndim != 1 or above.shape != thr.shape:
                raise P.ParameterError(param.name, "thresholds and sides must be 1-D, one each")
            if len(thr) > MAX_THRESHOLDS:
                raise P.ParameterError(param.name, f"at most {MAX_THRESHOLDS} thresholds")
            for i, t in enumerate(thr.tolist()):
                # Checked as the simulation holds it: 5e-324 deg is 0 rad, not above 0.
                inside = math.isfinite(t) and param.contains(t * scale)
                if param is P.ANGLE_THRESHOLD:
                    inside = inside and 0.0 < t < math.pi
                if not inside:
                    raise P.ParameterError(
                        f"{param.name}[{i}]",
                        f"is {t * scale!r} {param.unit} as the controller computes with it "
                        f"({t!r} in its own units); it must lie in {param.bounds_text()}",
                    )
                if i and t <= thr[i - 1]:
                    raise P.ParameterError(
                        f"{param.name}[{i}]",
                        "thresholds must be strictly increasing as the controller computes "
                        f"with them ({thr[i - 1] * scale!r} then {t * scale!r} {param.unit})",
                    )
        if g.ndim != 3 or g.shape != (len(d) + 1, len(a) + 1, 6):
            raise P.ParameterError(
                "rules",
                f"gains must have shape ({len(d) + 1}, {len(a) + 1}, 6) for {len(d)} distance "
                f"and {len(a)} angle thresholds (got {g.shape})",
            )
        if not np.all(np.isfinite(g)) or np.any(g < 0.0) or np.any(g > MAX_GAIN):
            raise P.ParameterError("rules", f"every gain must be finite and in "
                                   f"{P.GAIN.bounds_text()}")  # fmt: skip
        if len(self.rule_names) != g.shape[0] * g.shape[1]:
            raise P.ParameterError("rules", "one rule name per rule")

    def arrays(self) -> RuleArrays:
        """The table as the compiled code reads it."""
        return RuleArrays(self.distance_thresholds_m, self.distance_above,
                          len(self.distance_thresholds_m), self.angle_thresholds_rad,
                          self.angle_above, len(self.angle_thresholds_rad),
                          self.gains)  # fmt: skip

    @property
    def n_rows(self) -> int:
        return int(self.gains.shape[0])

    @property
    def n_cols(self) -> int:
        return int(self.gains.shape[1])

    @property
    def n_rules(self) -> int:
        return self.n_rows * self.n_cols

    @property
    def shape(self) -> tuple[int, int]:
        return self.n_rows, self.n_cols

    def with_gains(self, gains: np.ndarray) -> RuleTable:
        """The same thresholds and names with other gains (validated)."""
        return RuleTable(self.distance_thresholds_m, self.distance_above,
                         self.angle_thresholds_rad, self.angle_above, gains,
                         self.rule_names)  # fmt: skip

    @classmethod
    def single_rule(
        cls, gains: tuple[float, float, float, float, float, float], name: str = "fixed"
    ) -> RuleTable:
        """A table with one rule: the expert PID with it is a fixed-gain PID."""
        return cls(
            distance_thresholds_m=np.zeros(0),
            distance_above=np.zeros(0, dtype=np.bool_),
            angle_thresholds_rad=np.zeros(0),
            angle_above=np.zeros(0, dtype=np.bool_),
            gains=np.asarray(gains, dtype=np.float64).reshape(1, 1, 6),
            rule_names=(name,),
        )


# --- compiled: inlined into the kernel ------------------------------------------------------


@njit(cache=True, inline="always")
def wrap_angle(angle_rad: float) -> float:
    """Wrap an angle to (-pi, pi] (eq. 11's e_a as the rule table and the PID read it)."""
    # The branches cover every difference of two wrapped angles without the slow fmod.
    # (numba compiles `and`/`or` into slow branches: the kernel code uses & | and nested ifs.)
    if angle_rad > math.pi:
        if angle_rad <= 3.0 * math.pi:
            return angle_rad - TWO_PI
    elif angle_rad > -math.pi:
        return angle_rad
    elif angle_rad > -3.0 * math.pi:
        return angle_rad + TWO_PI
    return math.pi - (math.pi - angle_rad) % TWO_PI


@njit(cache=True, inline="always")
def interval_index(x: float, thresholds: np.ndarray, above: np.ndarray, n: int) -> int:
    """Index of the interval of x among n ascending thresholds, honouring boundary sides."""
    k = 0
    for m in range(n):
        t = thresholds[m]
        k += (x > t) | ((x == t) & above[m])
    return k


@njit(cache=True, inline="always")
def _band(
    x: float, thresholds: np.ndarray, n: int, hard: int, half_width: float
) -> tuple[int, int, float, float, float, float, float]:
    """Where x stands on one axis: (lo, hi, s, a, b, c, d).

    Inside the band of threshold m the intervals lo = m and hi = m + 1 share, hi with weight
    s = w(x) and lo with 1 - s, and (a, b, c, d) are the coefficients of the cubic w(x): with x0
    the band's lower edge and W its width, w(x) = 3((x-x0)/W)^2 - 2((x-x0)/W)^3, zero slope at
    both edges. Outside every band lo = hi = the hard match, s = 0 and the cubic is zero.
    """
    lo = hard
    hi = hard
    s = 0.0
    a = 0.0
    b = 0.0
    c = 0.0
    d = 0.0
    for m in range(n):
        if abs(x - thresholds[m]) < half_width:
            lo = m
            hi = m + 1
            x0 = thresholds[m] - half_width
            w = 2.0 * half_width
            u = (x - x0) / w
            s = u * u * (3.0 - 2.0 * u)
            w2 = w * w
            w3 = w2 * w
            a = -2.0 / w3
            b = 6.0 * x0 / w3 + 3.0 / w2
            c = -6.0 * x0 * x0 / w3 - 6.0 * x0 / w2
            d = 2.0 * x0 * x0 * x0 / w3 + 3.0 * x0 * x0 / w2
    return lo, hi, s, a, b, c, d


class RuleArrays(NamedTuple):
    """A rule table as the compiled code reads it: a `RuleTable`'s arrays, or one table of the
    kernel's padded pool with its counts of thresholds in use (n_distance, n_angle)."""

    distance_thresholds: np.ndarray
    distance_above: np.ndarray
    n_distance: int
    angle_thresholds: np.ndarray
    angle_above: np.ndarray
    n_angle: int
    gains: np.ndarray


@njit(cache=True, inline="always")
def blend_gains(
    e_l: float,
    abs_e_a: float,
    rules: RuleArrays,
    half_l: float,
    half_a: float,
    gains_out: np.ndarray,
    cubic_out: np.ndarray,
) -> tuple[int, float]:
    """Gains in force at (e_l, |e_a|), written to gains_out[0:6]; returns (rule, share).

    half_l, half_a: half band widths (0: no band). The rule is the hard match, which is also
    the dominant rule of a blend; share is its weight in the blend (1 outside every band).
    cubic_out[0:4] and [4:8] receive the weight cubics in force on the e_l axis (metres) and
    the |e_a| axis (radians). With zero band widths the blend is exactly the hard match's gains.
    """
    n_d = rules.n_distance
    n_a = rules.n_angle
    d_thr = rules.distance_thresholds
    a_thr = rules.angle_thresholds
    gains = rules.gains
    row = interval_index(e_l, d_thr, rules.distance_above, n_d)
    col = interval_index(abs_e_a, a_thr, rules.angle_above, n_a)
    r0, r1, sr, cubic_out[0], cubic_out[1], cubic_out[2], cubic_out[3] = _band(
        e_l, d_thr, n_d, row, half_l
    )
    c0, c1, sc, cubic_out[4], cubic_out[5], cubic_out[6], cubic_out[7] = _band(
        abs_e_a, a_thr, n_a, col, half_a
    )
    w00 = (1.0 - sr) * (1.0 - sc)
    w01 = (1.0 - sr) * sc
    w10 = sr * (1.0 - sc)
    w11 = sr * sc
    for g in range(6):
        gains_out[g] = (w00 * gains[r0, c0, g] + w01 * gains[r0, c1, g]
                        + w10 * gains[r1, c0, g] + w11 * gains[r1, c1, g])  # fmt: skip
    share = (1.0 - sr if row == r0 else sr) * (1.0 - sc if col == c0 else sc)
    return row * (n_a + 1) + col, share


@njit(cache=True, inline="always")
def smoothstep(z: float) -> float:
    """3z^2 - 2z^3: 0 at z = 0, 1 at z = 1, zero slope at both ends."""
    return z * z * (3.0 - 2.0 * z)


class Transition(NamedTuple):
    """A time-domain transition (SPEC §5, second reading): the offsets of the linear and the
    angular output at its start (old rule's output minus new rule's) and its age [s]."""

    offset_l: float
    offset_a: float
    age_s: float


class OldGains(NamedTuple):
    """The kp and kd of both channels in force at the previous period: at a switch, the old
    rule's output now is kp e + i + kd d_f (its integral is the channel's own)."""

    kp_l: float
    kd_l: float
    kp_a: float
    kd_a: float


@njit(cache=True, inline="always")
def _offset(kp: float, kd: float, ch: Channel, carried: float) -> float:
    """At a switch: the old rule's output now (with what is left of a running transition,
    clamped to the channel's limit) minus the new rule's output."""
    old = kp * ch.e + ch.i + kd * ch.dfilt + carried
    return min(max(old, -ch.limit), ch.limit) - ch.u


@njit(cache=True, inline="always")
def time_smooth(
    switched: bool,
    has_prev: bool,
    old: OldGains,
    lin: Channel,
    ang: Channel,
    tr: Transition,
    timing: tuple[float, float],
    cub: np.ndarray,
) -> tuple[float, float, Transition, float]:
    """Time-domain smoothing (SPEC §5, second reading), one control period.

    At a switch the output continues from what the old rule (gains `old`, kept in the robot's
    state) gives now and joins the new rule's output (lin.u, ang.u) along a cubic over the
    window: u_out = u + offset * (1 - w(age / window)). A switch inside a running transition
    starts from the output then in force. timing: (window [s], dt [s]). Returns (u_l, u_a,
    the transition, share) and writes the cubics of the offsets in the time since the switch
    to cub[0:4] (linear) and cub[4:8] (angular); share = w is the new rule's weight (1 once
    the window has passed).
    """
    window, dt = timing
    offset_l, offset_a, age = tr
    if switched:
        fade = 0.0
        if age < window:
            fade = 1.0 - smoothstep(age / window)
        offset_l = _offset(old.kp_l, old.kd_l, lin, offset_l * fade)
        offset_a = _offset(old.kp_a, old.kd_a, ang, offset_a * fade)
        age = 0.0
    elif has_prev:
        age += dt
    u_l = lin.u
    u_a = ang.u
    for i in range(8):
        cub[i] = 0.0
    share = 1.0
    if age < window:
        share = smoothstep(age / window)
        u_l = min(max(u_l + offset_l * (1.0 - share), -lin.limit), lin.limit)
        u_a = min(max(u_a + offset_a * (1.0 - share), -ang.limit), ang.limit)
        _transition_cubic(offset_l, window, cub[0:4])
        _transition_cubic(offset_a, window, cub[4:8])
    return u_l, u_a, Transition(offset_l, offset_a, age), share


@njit(cache=True, inline="always")
def _transition_cubic(offset: float, window: float, out: np.ndarray) -> None:
    """The offset's cubic in the time since the switch, offset (1 - w(t / window)): its
    coefficients a, b, c, d (c = 0: zero slope at the switch)."""
    w3 = window * window * window
    out[0] = 2.0 * offset / w3
    out[1] = -3.0 * offset / (window * window)
    out[3] = offset


# --- for people and the REST API ------------------------------------------------------------


def check_band_widths(table: RuleTable, distance_band_m: float, angle_band_rad: float) -> None:
    """Raise ParameterError (field distance_band_m or angle_band_deg) unless the smoothing
    bands fit: finite, 0 or at least the minimum width, not overlapping, and inside the range
    of their error (e_l >= 0, |e_a| <= pi)."""
    for param, width, thr, upper, scale, minimum in (
        (P.DISTANCE_BAND, distance_band_m, table.distance_thresholds_m, math.inf, 1.0,
         MIN_DISTANCE_BAND_M),
        (P.ANGLE_BAND, angle_band_rad, table.angle_thresholds_rad, math.pi, 180.0 / math.pi,
         MIN_ANGLE_BAND_RAD),
    ):  # fmt: skip
        unit = param.unit
        if not math.isfinite(width) or width < 0.0:
            raise P.ParameterError(
                param.name, f"width must be finite and >= 0 (got {width * scale:g} {unit})"
            )
        if width == 0.0 or len(thr) == 0:
            continue
        if width < minimum:
            raise P.ParameterError(
                param.name,
                f"width {width * scale:g} {unit} is below the smallest computable width, "
                f"{minimum * scale:g} {unit} (use 0 for no smoothing)",
            )
        half = width / 2.0
        edges = np.concatenate(([0.0], thr, [upper]))
        gaps = np.diff(edges)
        # Inner gaps hold two half bands, the outer ones one.
        room = np.concatenate(([gaps[0]], gaps[1:-1] / 2.0, [gaps[-1]]))
        if half > room.min() + 1e-12:
            raise P.ParameterError(
                param.name,
                f"width {width * scale:g} {unit} is too wide for thresholds "
                f"{', '.join(f'{t * scale:g}' for t in thr)} {unit}: bands would overlap "
                f"or leave the range (at most {2 * room.min() * scale:g} {unit})",
            )


@dataclass(frozen=True)
class Inference:
    """The outcome of inference at one point."""

    rule: int
    row: int
    col: int
    rule_name: str
    gains: dict[str, float]
    share: float
    distance_cubic: tuple[float, float, float, float]
    angle_cubic: tuple[float, float, float, float]

    def channel_gains(self) -> dict[str, dict[str, float]]:
        """{"angular": {"kp": .., "ki": .., "kd": ..}, "linear": {...}} (GAIN_PATHS)."""
        out: dict[str, dict[str, float]] = {"angular": {}, "linear": {}}
        for name, (channel, term) in zip(GAIN_NAMES, GAIN_PATHS, strict=True):
            out[channel][term] = self.gains[name]
        return out


def infer(
    table: RuleTable,
    e_l: float,
    e_a_rad: float,
    distance_band_m: float = 0.0,
    angle_band_rad: float = 0.0,
) -> Inference:
    """Match (e_l, e_a) against the table; e_a is wrapped to (-pi, pi] first.

    With band widths > 0 the gains are the error-domain smoothed blend (SPEC §5).
    """
    if not math.isfinite(e_l) or e_l < 0.0:
        raise P.ParameterError("e_l", f"is a distance and must be finite and >= 0 (got {e_l!r})")
    if not math.isfinite(e_a_rad):
        raise P.ParameterError("e_a", f"must be finite (got {e_a_rad!r})")
    check_band_widths(table, distance_band_m, angle_band_rad)
    abs_e_a = abs(wrap_angle(float(e_a_rad)))
    gains_out = np.zeros(6)
    cubic_out = np.zeros(8)
    rule, share = blend_gains(
        float(e_l),
        abs_e_a,
        table.arrays(),
        distance_band_m / 2.0,
        angle_band_rad / 2.0,
        gains_out,
        cubic_out,
    )
    rule = int(rule)
    c = [float(v) for v in cubic_out]
    return Inference(
        rule=rule,
        row=rule // table.n_cols,
        col=rule % table.n_cols,
        rule_name=table.rule_names[rule],
        gains={name: float(v) for name, v in zip(GAIN_NAMES, gains_out, strict=True)},
        share=float(share),
        distance_cubic=(c[0], c[1], c[2], c[3]),
        angle_cubic=(c[4], c[5], c[6], c[7]),
    )
