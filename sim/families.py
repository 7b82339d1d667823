"""Scenario families: seeded generators of UAV flights, one kind of flight each.

A family draws its parameters from the ranges of its table (`FAMILIES[name].params`, the one
place they are written; `expertpid scenarios` and docs/tuning.md show them) with a numpy
generator seeded by the family's name and the run's seed, and builds a `TargetSpec` of a kind
the kernel already flies: a segment, a circle, a sum of sines, or a sampled table
(`TGT_TABLE`: its corners only, since the kernel interpolates linearly) for flights of several
legs: a pass and return, steps, jumps. `resolve("family:NAME", seed)` (sim.target) is the way
in for every command. The same (family, seed) is the same flight, on every machine.

World frame as in sim.target: the UGV starts at the origin facing +x, y to its left. Flights
are made for runs of 20 s (the default duration): the flights that end (rear, lateral,
steps, jumps, and hover but for its drift) end by 17 s, so that the last 2 s (the
steady-state window) see whether the UGV settles.

`platform_noise(name, seed)` draws the platform's imperfections (motion-capture noise,
command latency, floor unevenness) from `PLATFORM`, for runs that ask for them (`expertpid
tune --platform-noise`); a run's own noise options do the same by hand.
"""

from __future__ import annotations

import math
import zlib
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from sim.target import (
    FAMILY_PREFIX,
    TGT_CIRCLE,
    TGT_SEGMENT,
    TGT_SINES,
    TGT_TABLE,
    ScenarioError,
    TargetSpec,
    sines_params,
)

__all__ = [
    "FAMILIES",
    "FAMILY_PREFIX",
    "PLATFORM",
    "Family",
    "Flight",
    "Param",
    "family_of",
    "flight",
    "platform_noise",
    "sample",
]

JUMP_S = 1e-3
"""A jump is a table row this long after the one before it: within one control period."""


@dataclass(frozen=True)
class Param:
    """One parameter of a family: drawn uniformly from [low, high]; `whole`: a whole number
    in low..high; `sign`: -1 or +1 (low and high are -1 and 1); `each`: one draw per leg,
    step or jump (a list)."""

    name: str
    low: float
    high: float
    unit: str
    what: str
    kind: str = "uniform"  # uniform, whole, sign
    each: bool = False

    def draw(self, rng: np.random.Generator, n: int | None = None) -> Any:
        size = None if n is None else n
        v: Any
        if self.kind == "whole":
            v = rng.integers(int(self.low), int(self.high), endpoint=True, size=size)
        elif self.kind == "sign":
            v = rng.choice(np.array([-1.0, 1.0]), size=size)
        else:
            v = rng.uniform(self.low, self.high, size=size)
        if n is None:
            return int(v) if self.kind == "whole" else float(v)
        return [float(x) for x in v]

    def range_text(self) -> str:
        if self.kind == "sign":
            return "-1 or +1"
        if self.kind == "whole":
            return f"{int(self.low)}..{int(self.high)}"
        return f"{self.low:g}..{self.high:g}"


@dataclass(frozen=True)
class Flight:
    """A family's flight for one seed: the values drawn (lists for `each` parameters) and the
    target the kernel flies."""

    family: str
    seed: int
    values: dict[str, Any]
    target: TargetSpec


@dataclass(frozen=True)
class Family:
    """A kind of flight: its parameters' ranges, how far from the UGV's start it goes
    (`reach_m`, for runs of 20 s) and how fast (`speed_max_m_s`; None: it jumps)."""

    name: str
    summary: str
    params: tuple[Param, ...]
    build: Callable[[dict[str, Any], np.random.Generator, int], TargetSpec]
    reach_m: float
    speed_max_m_s: float | None
    count: str | None = None  # the whole-number parameter that sets how many `each` draws

    def param(self, name: str) -> Param:
        return next(p for p in self.params if p.name == name)


def _rng(name: str, seed: int, stream: int = 0) -> np.random.Generator:
    return np.random.default_rng([zlib.crc32(name.encode()), int(seed), stream])


def _table(name: str, rows: list[tuple[float, float, float]]) -> TargetSpec:
    """A sampled flight from its corners (t, x, y): the kernel interpolates between them and
    holds the last. end_time_s stays None, so a run lasts its default 20 s."""
    tbl = np.zeros((len(rows), 4))
    tbl[:, :3] = rows
    tbl.setflags(write=False)
    return TargetSpec(name, TGT_TABLE, (), tbl)


def _legs(start: tuple[float, float], t0: float) -> list[tuple[float, float, float]]:
    return [(0.0, *start)] if t0 <= 0.0 else [(0.0, *start), (t0, *start)]


def _move(rows: list[tuple[float, float, float]], to: tuple[float, float], speed: float,
          hold_s: float = 0.0) -> None:  # fmt: skip
    t, x, y = rows[-1]
    t += math.hypot(to[0] - x, to[1] - y) / speed
    rows.append((t, *to))
    if hold_s > 0.0:
        rows.append((t + hold_s, *to))


def _rear(v: dict[str, Any], _rng: np.random.Generator, seed: int) -> TargetSpec:
    a = (v["lead_m"], 0.0)
    b = (-v["behind_m"], v["side"] * v["lateral_m"])
    return TargetSpec(f"family:rear:{seed}", TGT_SEGMENT, (*a, *b, v["speed_m_s"], v["delay_s"]))


def _lateral(v: dict[str, Any], _rng: np.random.Generator, seed: int) -> TargetSpec:
    x, half, d = v["ahead_m"], v["half_span_m"], v["direction"]
    a, b = (x, -d * half), (x, d * half)
    rows = _legs(a, v["delay_s"])
    _move(rows, b, v["speed_m_s"], v["pause_s"])
    _move(rows, a, v["speed_m_s"])
    return _table(f"family:lateral:{seed}", rows)


def _circle(v: dict[str, Any], _rng: np.random.Generator, seed: int) -> TargetSpec:
    r, d = v["radius_m"], v["direction"]
    # Through (lead, 0), tangent to +x there: centre to the left (counter-clockwise) or right.
    params = (v["lead_m"], d * r, r, d * v["speed_m_s"] / r, -d * math.pi / 2)
    return TargetSpec(f"family:circle:{seed}", TGT_CIRCLE, params)


def _line(v: dict[str, Any], _rng: np.random.Generator, seed: int) -> TargetSpec:
    h = math.radians(v["heading_deg"])
    far = 1.0e6
    a = (v["lead_m"], 0.0)
    b = (a[0] + far * math.cos(h), far * math.sin(h))
    return TargetSpec(f"family:line:{seed}", TGT_SEGMENT, (*a, *b, v["speed_m_s"], v["delay_s"]))


def _random(v: dict[str, Any], rng: np.random.Generator, seed: int) -> TargetSpec:
    params = sines_params(rng, v["arena_half_m"], v["speed_max_m_s"], v["lead_m"])
    return TargetSpec(f"family:random:{seed}", TGT_SINES, params)


def _steps(v: dict[str, Any], _rng: np.random.Generator, seed: int) -> TargetSpec:
    p = (v["lead_m"], 0.0)
    rows = _legs(p, v["hold_s"][0])
    for i in range(v["count"]):
        b = math.radians(v["bearing_deg"][i])
        p = (p[0] + v["step_m"][i] * math.cos(b), p[1] + v["step_m"][i] * math.sin(b))
        _move(rows, p, v["speed_m_s"][i], v["hold_s"][i + 1] if i + 1 < v["count"] else 0.0)
    return _table(f"family:steps:{seed}", rows)


def _jumps(v: dict[str, Any], _rng: np.random.Generator, seed: int) -> TargetSpec:
    p = (v["lead_m"], 0.0)
    rows = [(0.0, *p)]
    t = 0.0
    for i in range(v["count"]):
        t += v["after_s"][i]
        b = math.radians(v["bearing_deg"][i])
        rows.append((t, *p))
        p = (p[0] + v["jump_m"][i] * math.cos(b), p[1] + v["jump_m"][i] * math.sin(b))
        rows.append((t + JUMP_S, *p))
    return _table(f"family:jumps:{seed}", rows)


def _hover(v: dict[str, Any], _rng: np.random.Generator, seed: int) -> TargetSpec:
    b = math.radians(v["bearing_deg"])
    a = (v["distance_m"] * math.cos(b), v["distance_m"] * math.sin(b))
    h = math.radians(v["drift_heading_deg"])
    far = 1.0e6
    end = (a[0] + far * math.cos(h), a[1] + far * math.sin(h))
    return TargetSpec(f"family:hover:{seed}", TGT_SEGMENT, (*a, *end, v["drift_m_s"], 0.0))


_SIDE = "sign"
FAMILIES: dict[str, Family] = {
    f.name: f
    for f in (
        Family(
            "rear",
            "from ahead of the UGV to a point behind it, on a random side, then hover",
            (
                Param("lead_m", 0.5, 2.0, "m", "where it hovers ahead at the start"),
                Param("behind_m", 2.0, 6.0, "m", "how far behind the UGV's start it goes"),
                Param("lateral_m", 0.5, 3.0, "m", "the end point's offset to the side"),
                Param("side", -1, 1, "", "+1 left, -1 right", _SIDE),
                Param("speed_m_s", 0.6, 1.2, "m/s", "ground speed"),
                Param("delay_s", 0.0, 2.0, "s", "hover before it goes"),
            ),
            _rear, reach_m=6.8, speed_max_m_s=1.2,
        ),
        Family(
            "lateral",
            "crosses the UGV's path sideways, pauses, and comes back",
            (
                Param("ahead_m", 1.0, 4.0, "m", "how far ahead the crossing is"),
                Param("half_span_m", 1.0, 2.0, "m", "half the crossing's length"),
                Param("direction", -1, 1, "", "+1 right to left, -1 left to right", _SIDE),
                Param("speed_m_s", 0.6, 1.0, "m/s", "ground speed"),
                Param("pause_s", 0.0, 2.0, "s", "hover at the far end"),
                Param("delay_s", 0.0, 1.0, "s", "hover before it goes"),
            ),
            _lateral, reach_m=4.5, speed_max_m_s=1.0,
        ),
        Family(
            "circle",
            "a circle through a point ahead, tangent to the UGV's heading, either way round",
            (
                Param("radius_m", 1.0, 4.0, "m", "radius"),
                Param("speed_m_s", 0.2, 0.6, "m/s", "ground speed"),
                Param("direction", -1, 1, "", "+1 counter-clockwise, -1 clockwise", _SIDE),
                Param("lead_m", 0.0, 1.5, "m", "where on the x axis it starts"),
            ),
            _circle, reach_m=9.5, speed_max_m_s=0.6,
        ),
        Family(
            "line",
            "a straight flight at a constant speed from a point ahead",
            (
                Param("lead_m", 0.5, 2.0, "m", "where it hovers ahead at the start"),
                Param("heading_deg", -60.0, 60.0, "deg", "its heading (0: the UGV's)"),
                Param("speed_m_s", 0.2, 0.6, "m/s", "ground speed"),
                Param("delay_s", 0.0, 2.0, "s", "hover before it goes"),
            ),
            _line, reach_m=14.0, speed_max_m_s=0.6,
        ),
        Family(
            "random",
            "smooth random motion (two sines per axis) in an arena of random size",
            (
                Param("arena_half_m", 1.5, 5.0, "m", "it stays within this of its start"),
                Param("speed_max_m_s", 0.2, 0.7, "m/s", "its ground speed stays below"),
                Param("lead_m", 0.5, 2.0, "m", "its start ahead of the UGV"),
            ),
            _random, reach_m=9.1, speed_max_m_s=0.7,
        ),
        Family(
            "steps",
            "hovers, then moves fast to another point, a few times (a staircase)",
            (
                Param("lead_m", 0.5, 2.0, "m", "where it hovers ahead at the start"),
                Param("count", 2, 3, "", "how many moves", "whole"),
                Param("step_m", 0.5, 1.5, "m", "each move's length", each=True),
                Param("bearing_deg", -180.0, 180.0, "deg", "each move's direction", each=True),
                Param("speed_m_s", 1.0, 2.0, "m/s", "each move's speed", each=True),
                Param("hold_s", 2.0, 4.0, "s", "hover before each move", each=True),
            ),
            _steps, reach_m=6.5, speed_max_m_s=2.0, count="count",
        ),
        Family(
            "jumps",
            "hovers and jumps to another point from one control period to the next",
            (
                Param("lead_m", 0.5, 2.0, "m", "where it hovers ahead at the start"),
                Param("count", 1, 3, "", "how many jumps", "whole"),
                Param("jump_m", 0.5, 2.5, "m", "each jump's length", each=True),
                Param("bearing_deg", -180.0, 180.0, "deg", "each jump's direction", each=True),
                Param("after_s", 2.0, 5.0, "s", "time before each jump", each=True),
            ),
            _jumps, reach_m=9.5, speed_max_m_s=None, count="count",
        ),
        Family(
            "hover",
            "hovers anywhere around the UGV (behind it too), drifting slowly",
            (
                Param("distance_m", 0.5, 3.0, "m", "how far from the UGV's start"),
                Param("bearing_deg", -180.0, 180.0, "deg", "where (0 ahead, 180 behind)"),
                Param("drift_m_s", 0.0, 0.05, "m/s", "drift speed"),
                Param("drift_heading_deg", -180.0, 180.0, "deg", "drift direction"),
            ),
            _hover, reach_m=4.0, speed_max_m_s=0.05,
        ),
    )
}  # fmt: skip
"""The families by name; reach_m bounds the distance from the UGV's start over 20 s."""

PLATFORM = (
    Param("pose_std_m", 0.0, 0.01, "m", "motion-capture noise on each measured position"),
    Param("yaw_std_deg", 0.0, 1.0, "deg", "motion-capture noise on the UGV's measured yaw"),
    Param("latency_s", 0.0, 0.06, "s", "command latency (Wi-Fi), in whole control periods"),
    Param("floor_std", 0.0, 0.05, "", "floor unevenness: each wheel's speed, relative"),
)
"""The platform's imperfections a run may draw per case (sim.engine.NoiseParams' fields)."""


def family_of(name: str) -> Family:
    """The family of `NAME` or `family:NAME`; ScenarioError naming the known ones else."""
    key = name.removeprefix(FAMILY_PREFIX)
    fam = FAMILIES.get(key)
    if fam is None:
        raise ScenarioError(
            f"unknown scenario family {key!r}: use family:NAME with NAME one of "
            f"{', '.join(FAMILIES)}"
        )
    return fam


def sample(name: str, seed: int) -> dict[str, Any]:
    """The parameters of family `name`'s flight for `seed`, drawn in the table's order (an
    `each` parameter: one value per leg, as many as the family's count)."""
    fam = family_of(name)
    if not (0 <= int(seed) < 2**63):
        raise ScenarioError(f"seed: must be in [0, 2^63) (got {seed})")
    rng = _rng(fam.name, seed)
    values: dict[str, Any] = {}
    for p in fam.params:
        if p.each:
            n = int(values[fam.count]) if fam.count else 1
            values[p.name] = p.draw(rng, n)
        else:
            values[p.name] = p.draw(rng)
    return values


def flight(name: str, seed: int) -> Flight:
    """Family `name`'s flight for `seed` (same seed, same flight)."""
    fam = family_of(name)
    values = sample(fam.name, seed)
    rng = _rng(fam.name, seed, 1)  # for the draws a family makes beyond its table
    return Flight(fam.name, int(seed), values, fam.build(values, rng, int(seed)))


def platform_noise(scenario: str, seed: int) -> dict[str, float]:
    """NoiseParams fields drawn from PLATFORM for a scenario (a family, or any other name)
    and a seed, from a stream of their own: the flight is the same with and without it."""
    rng = _rng(scenario.removeprefix(FAMILY_PREFIX), seed, 2)
    return {p.name: p.draw(rng) for p in PLATFORM}
