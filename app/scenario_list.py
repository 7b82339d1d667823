"""`expertpid scenarios`: the built-in scenarios and the scenario families (sim.families) with
their parameters' ranges, as text, Markdown (the table of docs/tuning.md) or JSON."""

from __future__ import annotations

import argparse
import json
from typing import Any

from sim.families import FAMILIES, PLATFORM, Param
from sim.target import BUILTIN, FAMILY_PREFIX

__all__ = ["BUILTIN_SUMMARIES", "add_parser", "describe", "markdown", "text"]

BUILTIN_SUMMARIES = {
    "rear": "from 1 m ahead of the UGV to 4 m behind and 2 m to its left at 1 m/s, then "
    "hovers (the paper's key case)",
    "random": "smooth random motion (two sines per axis) within 3 m of its start, below "
    "0.5 m/s; the seed picks it",
    "line": "straight ahead at 0.4 m/s from 1 m ahead",
    "circle": "a counter-clockwise circle of 2 m radius at 0.4 m/s through the UGV's start",
    "lateral": "crosses the UGV's path from right to left, 2 m ahead, over 6 m at 0.5 m/s",
}
"""One line per built-in scenario (sim.target.BUILTIN), for a person."""


def _param(p: Param) -> dict[str, Any]:
    return {"name": p.name, "low": p.low, "high": p.high, "unit": p.unit, "kind": p.kind,
            "each": p.each, "what": p.what}  # fmt: skip


def describe() -> dict[str, Any]:
    """Everything `expertpid scenarios --json` prints."""
    return {
        "builtins": [
            {"name": n, "summary": BUILTIN_SUMMARIES[n], "seeded": n == "random"} for n in BUILTIN
        ],
        "families": [
            {
                "name": FAMILY_PREFIX + f.name,
                "summary": f.summary,
                "reach_m": f.reach_m,
                "speed_max_m_s": f.speed_max_m_s,
                "params": [_param(p) for p in f.params],
            }
            for f in FAMILIES.values()
        ],
        "platform": [_param(p) for p in PLATFORM],
    }


def _range(p: dict[str, Any]) -> str:
    if p["kind"] == "sign":
        text = "-1 or +1"
    elif p["kind"] == "whole":
        text = f"{int(p['low'])}..{int(p['high'])}"
    else:
        text = f"{p['low']:g}..{p['high']:g}" + (f" {p['unit']}" if p["unit"] else "")
    return text + (" each" if p["each"] else "")


def text(d: dict[str, Any]) -> str:
    lines = ["Built-in scenarios (--scenario NAME; only random depends on --seed):"]
    width = max(len(b["name"]) for b in d["builtins"])
    lines += [f"  {b['name']:<{width}}  {b['summary']}" for b in d["builtins"]]
    lines += ["", "Families (--scenario family:NAME; --seed N picks the flight, the same for "
              "the same seed):"]  # fmt: skip
    for f in d["families"]:
        speed = "jumps" if f["speed_max_m_s"] is None else f"at most {f['speed_max_m_s']:g} m/s"
        lines.append(f"  {f['name']}: {f['summary']} (within {f['reach_m']:g} m of the UGV's "
                     f"start over 20 s, {speed})")  # fmt: skip
        lines += [f"      {p['name']:<18} {_range(p):<22} {p['what']}" for p in f["params"]]
    lines += ["", "Platform noise (tune --platform-noise), drawn per case:"]
    lines += [f"      {p['name']:<18} {_range(p):<22} {p['what']}" for p in d["platform"]]
    return "\n".join(lines)


def markdown(d: dict[str, Any]) -> str:
    """The families' table of docs/tuning.md."""
    lines = ["| family | flight | parameter | range | meaning |", "|---|---|---|---|---|"]
    for f in d["families"]:
        for k, p in enumerate(f["params"]):
            head = (f"`{f['name']}`", f["summary"]) if k == 0 else ("", "")
            lines.append(f"| {head[0]} | {head[1]} | `{p['name']}` | {_range(p)} | {p['what']} |")
    for k, p in enumerate(d["platform"]):
        head = ("platform noise", "drawn per case with `tune --platform-noise`") if k == 0 else (
            "", "")  # fmt: skip
        lines.append(f"| {head[0]} | {head[1]} | `{p['name']}` | {_range(p)} | {p['what']} |")
    return "\n".join(lines)


def add_parser(sub: Any) -> None:
    p = sub.add_parser(
        "scenarios",
        help="list the built-in scenarios and the scenario families with their ranges",
        description="The built-in scenarios and the generated families (family:NAME), with "
        "each family's parameters and their ranges.",
    )
    form = p.add_mutually_exclusive_group()
    form.add_argument("--json", action="store_true", help="as JSON")
    form.add_argument("--markdown", action="store_true", help="the families as a Markdown table")
    p.set_defaults(handler=run)


def run(args: argparse.Namespace) -> int:
    d = describe()
    if args.json:
        print(json.dumps(d, indent=2))
    elif args.markdown:
        print(markdown(d))
    else:
        print(text(d))
    return 0
