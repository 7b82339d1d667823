"""The command line's flags of a run, derived from `app.options.RunOptions`: one flag per field
(`--distance-band` is `distance_band_m`), its help with the parameter's bounds and default
(sim.params), read as text and validated through RunOptions. A user error is a `CliError`:
one message naming the flag, exit status 2. `app.cli` and `app.tune.command` build their
parsers with these, so no command imports another's privates.
"""

from __future__ import annotations

import argparse
from collections.abc import Sequence
from typing import Any

from pydantic import ValidationError
from pydantic.fields import FieldInfo

from app.options import OPTION_PARAMS, RunOptions
from kb.problems import Loc, location, problems
from sim import params as P
from sim.params import ParameterError

__all__ = [
    "LIST_FIELDS",
    "LIST_OPTIONS",
    "CliError",
    "add_run_options",
    "flag_of",
    "flag_where",
    "join_negative_lists",
    "parameter_message",
    "run_options",
    "whole",
]


class CliError(Exception):
    """A user error: printed as one message, exit status 2."""


def whole(low: int, high: int | None = None) -> Any:
    """An argparse type for a whole number in [low, high)."""

    def parse(text: str) -> int:
        try:
            v = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not a whole number") from None
        if v < low:
            raise argparse.ArgumentTypeError(f"{text!r} must be >= {low}")
        if high is not None and v >= high:
            raise argparse.ArgumentTypeError(f"{text!r} must be <= {high - 1}")
        return v

    return parse


FLAG_SPELLINGS: dict[str, str] = {}
"""Field -> flag where the flag is not the field's name without its unit suffix."""
_UNIT_SUFFIXES = ("_m_s", "_rad_s", "_deg", "_hz", "_m", "_s")
LIST_FIELDS = ("start", "offset", "pid_gains")


def flag_of(field: str) -> str:
    """distance_band_m -> --distance-band, speed_max_m_s -> --speed-max, dt_s -> --dt."""
    if field in FLAG_SPELLINGS:
        return FLAG_SPELLINGS[field]
    name = field
    for suffix in _UNIT_SUFFIXES:
        if name.endswith(suffix):
            name = name.removesuffix(suffix)
            break
    return "--" + name.replace("_", "-")


LIST_OPTIONS = tuple(flag_of(f) for f in LIST_FIELDS)


def flag_where(loc: Loc) -> str:
    """Where a problem of a run option is, in the CLI's words: ('start', 1) ->
    '--start (value 2)'; a name that is not a run option stays as it is."""
    if not loc or str(loc[0]) not in RunOptions.model_fields:
        return location(loc)
    index = f" (value {int(loc[1]) + 1})" if len(loc) > 1 and isinstance(loc[1], int) else ""
    return flag_of(str(loc[0])) + index


def parameter_message(exc: ParameterError) -> str:
    """The engine's refusal in the CLI's words: '--window: must be in (0, 60] s (...)'."""
    return f"{flag_where((exc.field,))}: {exc.message}"


def _extra(info: FieldInfo) -> dict[str, Any]:
    extra = info.json_schema_extra
    return extra if isinstance(extra, dict) else {}


def _default_text(value: Any, unit: str) -> str:
    if isinstance(value, tuple):
        return ",".join(f"{v:g}" for v in value)
    if isinstance(value, float):
        return f"{value:g}" + (f" {unit}" if unit and "," not in unit else "")
    return str(value)


def help_text(name: str) -> str:
    """A run option's help: what it is, its bounds (the parameter's, as the engine checks
    them) and its default."""
    info = RunOptions.model_fields[name]
    param = OPTION_PARAMS[name]
    text = info.description or ""
    notes = []
    bounds = param.bounds_text()
    if bounds and param.kind != "choice":
        notes.append(("each in " if param.size > 1 else "in ") + bounds)
    if info.default is not None:
        notes.append(f"default {_default_text(info.default, param.unit)}")
    return f"{text} ({'; '.join(notes)})" if notes else text


def add_run_options(p: argparse.ArgumentParser, exclude: tuple[str, ...] = ()) -> None:
    """One flag per field of RunOptions (its help, metavar, choices and default from the
    field); each is read as text here and validated through RunOptions (run_options)."""
    groups: dict[str, Any] = {}
    for name, info in RunOptions.model_fields.items():
        if name in exclude:
            continue
        extra = _extra(info)
        group_name = str(extra.get("group", "scenario"))
        if group_name not in groups:
            groups[group_name] = p.add_argument_group(group_name)
            if group_name == "scenario":
                groups[group_name].add_argument(
                    "--kb", metavar="FILE.json", help="knowledge base (default: Table 1)"
                )
                if "scenario" not in exclude:
                    groups[group_name].add_argument(
                        "--topic", metavar="TOPIC", help="with --scenario FILE.mcap (a ROS 2 "
                        "bag): the flight's topic, PoseStamped or Odometry (default /uav/pose, "
                        "or the bag's only pose topic)",
                    )  # fmt: skip
        kw: dict[str, Any] = {"dest": name, "default": None, "help": help_text(name)}
        if "choices" in extra:
            kw["choices"] = extra["choices"]
        else:
            kw["metavar"] = extra.get("metavar", name.upper())
        groups[group_name].add_argument(flag_of(name), **kw)


def _parse_value(name: str, info: FieldInfo, text: str) -> Any:
    """The text of a flag as the Python value RunOptions validates (a number stays a
    number: RunOptions checks its bounds and says what is wrong)."""
    flag = flag_of(name)
    default = info.default
    if name in LIST_FIELDS:
        n = len(default)
        parts = text.split(",")
        if len(parts) != n:
            raise CliError(f"{flag}: expected {n} comma-separated numbers, got {text!r}")
        try:
            return tuple(float(part) for part in parts)
        except ValueError:
            raise CliError(f"{flag}: {text!r} is not {n} numbers") from None
    if info.annotation is int:
        try:
            return int(text)
        except ValueError:
            raise CliError(f"{flag}: {text!r} is not a whole number") from None
    if info.annotation is str:
        return text
    try:
        return float(text)
    except ValueError:
        raise CliError(f"{flag}: {text!r} is not a number") from None


def run_options(args: argparse.Namespace, **fixed: Any) -> RunOptions:
    """The flags given, validated through RunOptions; CliError `--flag: reason` else."""
    values: dict[str, Any] = {}
    for name, info in RunOptions.model_fields.items():
        text = getattr(args, name, None)
        if text is not None:
            values[name] = _parse_value(name, info, text)
    values.update(fixed)
    try:
        return RunOptions.model_validate(values)
    except ValidationError as exc:
        raise CliError("; ".join(problems(exc, where=flag_where))) from None


def join_negative_lists(argv: Sequence[str]) -> list[str]:
    """`--start -1,0,90` reads as `--start=-1,0,90`: argparse would take "-1,0,90" for an
    option, since it is not a plain negative number."""
    out: list[str] = []
    i = 0
    while i < len(argv):
        tok = argv[i]
        nxt = argv[i + 1] if i + 1 < len(argv) else ""
        if tok in LIST_OPTIONS and nxt.startswith("-") and "," in nxt:
            out.append(f"{tok}={nxt}")
            i += 2
        else:
            out.append(tok)
            i += 1
    return out


def options_markdown(names: tuple[str, ...]) -> str:
    """A Markdown table of run options (flag, unit, bounds, default, meaning), generated from
    their parameters: docs/model.md's block of each controller's options is this text
    (tests/test_related_controllers.py checks it)."""
    lines = ["| option | flag | unit | bounds | default | meaning |", "|---|---|---|---|---|---|"]
    for name in names:
        p = OPTION_PARAMS[name]
        default = p.default if not isinstance(p.default, float) else P.number_text(p.default)
        lines.append(f"| `{name}` | `{flag_of(name)}` | {p.unit} | {p.bounds_text()} | "
                     f"{default} | {p.help} |")  # fmt: skip
    return "\n".join(lines)
