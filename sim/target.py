"""The UAV whose ground projection the UGV tracks: built-in trajectories and recorded ones.

Every target is a pure function of time, evaluated inside the kernel (`target_position`), so a
batch needs no memory per step. Built-in kinds are analytic; a recorded trajectory (CSV with
``t,x,y`` and optional ``z``, seconds and metres) is interpolated linearly and held at its last
point after its end. World frame: x forward of the UGV's default start pose, y to its left.
"""

from __future__ import annotations

import csv
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
from numba import njit

from sim import fastmath as fm
from sim.layout import N_TGT

TGT_SEGMENT = 0  # from A towards B at a constant speed from t_start, then hover at B
TGT_CIRCLE = 1  # constant speed on a circle
TGT_SINES = 2  # smooth random motion: a sum of sines per axis, bounded
TGT_TABLE = 3  # recorded trajectory, linear interpolation
TGT_HOLD = 4  # a point set from outside between two steps (a UAV dragged by hand), held

MAX_ABS_COORD_M = 1.0e4
MAX_TIME_S = 1.0e6
MAX_ROWS = 2_000_000


class ScenarioError(ValueError):
    """A scenario that cannot be used; the message names the file, the line and the problem."""


@dataclass(frozen=True, eq=False)
class TargetSpec:
    """A target trajectory. `params` are the kind's numbers (see the builders);
    `table` holds a recorded trajectory as columns (t, x, y, z)."""

    name: str
    kind: int
    params: tuple[float, ...] = ()
    table: np.ndarray | None = field(default=None, repr=False)
    end_time_s: float | None = None  # recorded trajectories: their last time stamp

    def __post_init__(self) -> None:
        if len(self.params) > N_TGT:
            raise ValueError(f"at most {N_TGT} target parameters")

    def position(self, t: float) -> tuple[float, float]:
        """Ground position (x, y) [m] at time t [s], by the kernel's own function."""
        tp = np.zeros(N_TGT)
        tp[: len(self.params)] = self.params
        tbl = self.table if self.table is not None else np.zeros((1, 4))
        flight = Recorded(np.ascontiguousarray(tbl[:, 0]), np.ascontiguousarray(tbl[:, 1]),
                          np.ascontiguousarray(tbl[:, 2]), 0, len(tbl))  # fmt: skip
        x, y = target_position(self.kind, tp, flight, float(t))
        return float(x), float(y)


class Recorded(NamedTuple):
    """Recorded trajectories as the compiled code reads them: the packed columns t [s], x, y
    [m] of every trajectory in use, and the rows start .. start + length - 1 of this one."""

    t: np.ndarray
    x: np.ndarray
    y: np.ndarray
    start: int
    length: int


@njit(cache=True, inline="always")
def target_position(kind: int, tp: np.ndarray, flight: Recorded, t: float) -> tuple[float, float]:
    """Ground position of the UAV at time t [s]. tp: the kind's parameters (N_TGT,); flight:
    the recorded trajectory (TGT_TABLE only)."""
    if kind == TGT_HOLD:
        return tp[0], tp[1]
    if kind == TGT_SEGMENT:
        ax, ay, bx, by, speed, t0 = tp[0], tp[1], tp[2], tp[3], tp[4], tp[5]
        dx = bx - ax
        dy = by - ay
        dist = math.sqrt(dx * dx + dy * dy)
        if t <= t0 or dist == 0.0:
            return ax, ay
        s = speed * (t - t0)
        if s >= dist:
            return bx, by
        f = s / dist
        return ax + f * dx, ay + f * dy
    if kind == TGT_CIRCLE:
        ang = tp[4] + tp[3] * t
        return tp[0] + tp[2] * fm.cos(ang), tp[1] + tp[2] * fm.sin(ang)
    if kind == TGT_SINES:
        return _sines(tp, t)
    return _interpolate(flight, t)  # TGT_TABLE


@njit(cache=True, inline="always")
def _interpolate(flight: Recorded, t: float) -> tuple[float, float]:
    """A recorded trajectory at t: linear between its rows, held before and after them."""
    tbl_t, tbl_x, tbl_y, start, length = flight
    last = start + length - 1
    if t <= tbl_t[start]:
        return tbl_x[start], tbl_y[start]
    if t >= tbl_t[last]:
        return tbl_x[last], tbl_y[last]
    lo = start
    hi = last
    while hi - lo > 1:  # tbl_t[lo] < t < tbl_t[hi]
        mid = (lo + hi) // 2
        if tbl_t[mid] <= t:
            lo = mid
        else:
            hi = mid
    f = (t - tbl_t[lo]) / (tbl_t[hi] - tbl_t[lo])
    return tbl_x[lo] + f * (tbl_x[hi] - tbl_x[lo]), tbl_y[lo] + f * (tbl_y[hi] - tbl_y[lo])


@njit(cache=True, inline="always")
def _sines(tp: np.ndarray, t: float) -> tuple[float, float]:
    """TGT_SINES: per axis a centre plus two sines (amplitude, frequency, phase)."""
    x = tp[0] + tp[2] * fm.sin(tp[3] * t + tp[4])
    x += tp[5] * fm.sin(tp[6] * t + tp[7])
    y = tp[1] + tp[8] * fm.sin(tp[9] * t + tp[10])
    y += tp[11] * fm.sin(tp[12] * t + tp[13])
    return x, y


@njit(cache=True, inline="always")
def target_track(
    kind: int,
    tp: np.ndarray,
    flight: Recorded,
    k0: int,
    n: int,
    dt: float,
    out_x: np.ndarray,
    out_y: np.ndarray,
) -> None:
    """The positions at the control periods k0 .. k0 + n - 1 (t = k dt) into out_x/out_y[:n]:
    the same numbers as target_position at each t. The analytic kinds' loops have no branch
    and use sim.fastmath, so the compiler evaluates several periods at once."""
    if kind == TGT_SINES:
        for s in range(n):
            out_x[s], out_y[s] = _sines(tp, (k0 + s) * dt)
    elif kind == TGT_CIRCLE:
        for s in range(n):
            ang = tp[4] + tp[3] * ((k0 + s) * dt)
            out_x[s] = tp[0] + tp[2] * fm.cos(ang)
            out_y[s] = tp[1] + tp[2] * fm.sin(ang)
    else:
        for s in range(n):
            out_x[s], out_y[s] = target_position(kind, tp, flight, (k0 + s) * dt)


# --- built-in scenarios --------------------------------------------------------------------


def segment(
    name: str,
    start: tuple[float, float],
    end: tuple[float, float],
    speed_m_s: float,
    t_start_s: float = 0.0,
) -> TargetSpec:
    """Fly from start to end at a constant ground speed from t_start_s, then hover."""
    if not speed_m_s > 0.0:
        raise ValueError("speed must be > 0")
    return TargetSpec(name, TGT_SEGMENT, (*start, *end, speed_m_s, t_start_s))


def rear(
    lead_m: float = 1.0, distance_m: float = 4.0, lateral_m: float = 2.0, speed_m_s: float = 1.0
) -> TargetSpec:
    """The paper's key case: the UAV, hovering lead_m ahead of the UGV (at the origin, facing
    +x), flies at speed_m_s to a point distance_m behind and lateral_m to the left of the UGV
    and hovers there: against the UGV's non-holonomic constraint. The lateral offset makes the
    turning direction well defined and keeps the UAV from passing straight over the UGV,
    where the bearing to it, and so every controller's output, would flip in one period."""
    return segment("rear", (lead_m, 0.0), (-distance_m, lateral_m), speed_m_s)


def line(speed_m_s: float = 0.4, lead_m: float = 1.0, heading_deg: float = 0.0) -> TargetSpec:
    """Straight flight at a constant speed, starting lead_m ahead of the UGV."""
    h = math.radians(heading_deg)
    far = 1.0e6
    return segment(
        "line", (lead_m, 0.0), (lead_m + far * math.cos(h), far * math.sin(h)), speed_m_s
    )


def lateral(offset_m: float = 2.0, half_span_m: float = 3.0, speed_m_s: float = 0.5) -> TargetSpec:
    """The UAV crosses the UGV's path sideways, offset_m ahead, from right to left."""
    return segment("lateral", (offset_m, -half_span_m), (offset_m, half_span_m), speed_m_s)


def circle(radius_m: float = 2.0, speed_m_s: float = 0.4) -> TargetSpec:
    """Counter-clockwise circle through the origin, tangent to +x there."""
    if not radius_m > 0.0:
        raise ValueError("radius must be > 0")
    return TargetSpec(
        "circle", TGT_CIRCLE, (0.0, radius_m, radius_m, speed_m_s / radius_m, -math.pi / 2)
    )


def random_motion(
    seed: int, arena_half_m: float = 3.0, speed_max_m_s: float = 0.5, lead_m: float = 1.0
) -> TargetSpec:
    """Seeded smooth random motion (the paper's Fig. 11 case): per axis a sum of two sines with
    random frequencies (0.1-0.6 rad/s) and phases, scaled so that the UAV stays within
    +-arena_half_m of its start, lead_m ahead of the UGV, and its ground speed stays below
    speed_max_m_s."""
    params = sines_params(np.random.default_rng(seed), arena_half_m, speed_max_m_s, lead_m)
    return TargetSpec(f"random:{seed}", TGT_SINES, params)


def sines_params(
    rng: np.random.Generator, arena_half_m: float, speed_max_m_s: float, lead_m: float
) -> tuple[float, ...]:
    """TGT_SINES parameters of random_motion, drawn from rng."""
    params: list[float] = [lead_m, 0.0]  # centres, shifted below so that it starts at the lead
    for axis in range(2):
        amp = rng.uniform(0.5, 1.0, 2)
        omega = rng.uniform(0.1, 0.6, 2)
        phase = rng.uniform(-math.pi, math.pi, 2)
        bound = 2.0 * amp.sum()  # |x - x0| <= 2 sum(A)
        speed = float((amp * omega).sum())  # |dx/dt| <= sum(A w)
        f = min(arena_half_m / bound, speed_max_m_s / math.sqrt(2.0) / speed)
        for k in range(2):
            params += [float(amp[k] * f), float(omega[k]), float(phase[k])]
            params[axis] -= float(amp[k] * f * math.sin(phase[k]))
    return tuple(params)


def hold(x_m: float, y_m: float, name: str = "held") -> TargetSpec:
    """The UAV held at a point (x, y) [m]: where a hand put it."""
    if not (math.isfinite(x_m) and math.isfinite(y_m)):
        raise ValueError("a held target's position must be finite")
    if max(abs(x_m), abs(y_m)) > MAX_ABS_COORD_M:
        raise ValueError(f"a held target's position must be within +-{MAX_ABS_COORD_M:g} m")
    return TargetSpec(name, TGT_HOLD, (float(x_m), float(y_m)))


# --- recorded trajectories -----------------------------------------------------------------


def _bad(path: str, line_no: int | None, problem: str) -> ScenarioError:
    where = f"{path}:{line_no}" if line_no is not None else path
    return ScenarioError(f"{where}: {problem}")


def parse_trajectory_csv(text: str, source: str) -> TargetSpec:
    """Parse a recorded UAV trajectory: a header naming t, x, y (z optional), then rows of
    finite numbers with strictly increasing t. Lines may end in LF, CRLF or CR. Raise
    ScenarioError naming the line."""
    if not text.strip():
        raise _bad(source, None, "the file is empty")
    if "\x00" in text:
        raise _bad(source, None, "not a CSV file (binary content)")
    reader = csv.reader(text.splitlines())
    try:
        return _parse_rows(reader, source)
    except csv.Error as exc:
        raise _bad(source, reader.line_num, f"not a CSV file ({exc})") from None


def _parse_rows(reader: Any, source: str) -> TargetSpec:
    header: list[str] | None = None
    header_line = 0
    for row in reader:
        header_line = reader.line_num
        if row and any(c.strip() for c in row):
            header = [c.strip().lower() for c in row]
            break
    if header is None:
        raise _bad(source, None, "the file is empty")
    missing = [c for c in ("t", "x", "y") if c not in header]
    if missing:
        raise _bad(
            source, header_line,
            f"header must name the columns t,x,y (z optional); missing {','.join(missing)} "
            f"in {','.join(header)!r}",
        )  # fmt: skip
    cols = {name: header.index(name) for name in ("t", "x", "y", "z") if name in header}
    rows: list[tuple[float, float, float, float]] = []
    prev_t = -math.inf
    for row in reader:
        line_no = reader.line_num
        if not row or not any(c.strip() for c in row):
            continue
        if len(row) != len(header):
            raise _bad(source, line_no, f"expected {len(header)} fields, found {len(row)}")
        values = {}
        for name, idx in cols.items():
            cell = row[idx].strip()
            try:
                v = float(cell)
            except ValueError:
                raise _bad(source, line_no, f"column {name}: {cell!r} is not a number") from None
            if not math.isfinite(v):
                raise _bad(source, line_no, f"column {name}: {cell!r} is not finite")
            limit = MAX_TIME_S if name == "t" else MAX_ABS_COORD_M
            if abs(v) > limit:
                unit = "s" if name == "t" else "m"
                raise _bad(
                    source, line_no, f"column {name}: {v:g} {unit} is beyond +-{limit:g} {unit}"
                )
            values[name] = v
        t = values["t"]
        if t <= prev_t:
            raise _bad(
                source, line_no, f"time {t:g} s is not after the previous row's {prev_t:g} s"
            )
        prev_t = t
        rows.append((t, values["x"], values["y"], values.get("z", 0.0)))
        if len(rows) > MAX_ROWS:
            raise _bad(source, line_no, f"more than {MAX_ROWS} rows")
    if not rows:
        raise _bad(source, None, "no data rows after the header")
    table = np.array(rows, dtype=np.float64)
    table.setflags(write=False)
    return TargetSpec(Path(source).name, TGT_TABLE, (), table, end_time_s=float(table[-1, 0]))


def load_trajectory_csv(path: str | Path) -> TargetSpec:
    p = Path(path)
    try:
        raw = p.read_bytes()
    except OSError as exc:
        raise _bad(str(p), None, f"cannot read: {exc.strerror}") from None
    try:
        text = raw.decode("utf-8-sig")
    except UnicodeDecodeError:
        raise _bad(str(p), None, "not a CSV file (not UTF-8 text)") from None
    return parse_trajectory_csv(text, str(p))


BUILTIN = {
    "rear": lambda seed: rear(),
    "random": lambda seed: random_motion(seed),
    "line": lambda seed: line(),
    "circle": lambda seed: circle(),
    "lateral": lambda seed: lateral(),
}
"""Built-in scenarios by name; each takes the run's seed (only `random` uses it)."""

FAMILY_PREFIX = "family:"
"""`family:NAME` names a generated flight of family NAME (sim.families), one per seed."""


def is_named(name: str) -> bool:
    """Whether `name` is a scenario resolve() builds itself (a built-in or `family:NAME`),
    rather than a file."""
    if name in BUILTIN:
        return True
    from sim.families import FAMILIES  # sim.families builds on this module

    return name.startswith(FAMILY_PREFIX) and name[len(FAMILY_PREFIX) :] in FAMILIES


def resolve(name_or_path: str, seed: int = 0) -> TargetSpec:
    """A built-in scenario by name, a generated flight (`family:NAME`, seeded), or a recorded
    trajectory from a CSV file."""
    if name_or_path in BUILTIN:
        return BUILTIN[name_or_path](seed)
    if name_or_path.startswith(FAMILY_PREFIX):
        from sim.families import flight

        return flight(name_or_path, seed).target
    if name_or_path.lower().endswith(".csv") or Path(name_or_path).exists():
        return load_trajectory_csv(name_or_path)
    raise ScenarioError(
        f"unknown scenario {name_or_path!r}: use one of {', '.join(BUILTIN)}, "
        "family:NAME (`expertpid scenarios` lists them) or a CSV file"
    )
