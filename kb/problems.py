"""Why an input was refused, as "field: reason" lines: the one function that turns pydantic's
validation errors into them, for every layer (a knowledge-base file or body, a REST body's
run options, the command line's flags, an exercise file, the server's settings).

A line names where (`rules[2][1].angular.kp`, or what the caller's `where` makes of it: a
flag, an environment variable, a query parameter) and why, never the whole input: each line
is cut to `MAX_LINE` characters, and at most `MAX_PROBLEMS` lines are listed, then one that
says how many more there were. A check across fields (a model validator) has no location of
its own: its message names its field first ("duration_s: ..."), and that name is used.
"""

from __future__ import annotations

import re
from collections.abc import Callable, Mapping, Sequence
from typing import Any

from pydantic import ValidationError

__all__ = ["MAX_LINE", "MAX_PROBLEMS", "cut", "location", "problems"]

MAX_PROBLEMS = 100
MAX_LINE = 300
"""Characters of one problem line: an echoed value longer than this is cut."""

Loc = tuple[int | str, ...]
_NAMED = re.compile(r"^(\([\w ]+\)|[A-Za-z_]\w*(?:\[\d+\]|\.[A-Za-z_]\w*)*): (.*)$", re.S)
"""A message that names its field first: 'duration_s: ...', 'kb.rules[0][1]: ...', '(body): ...'."""


def location(loc: Loc) -> str:
    """('rules', 2, 1, 'angular', 'kp') -> 'rules[2][1].angular.kp'; () -> '(document)'."""
    out = ""
    for part in loc:
        if isinstance(part, int):
            out += f"[{part}]"
        else:
            out += ("." if out else "") + str(part)
    return out or "(document)"


def cut(text: str, limit: int = MAX_LINE) -> str:
    """text, or its first limit characters and how many were left out."""
    if len(text) <= limit:
        return text
    return f"{text[: limit - 30]}... ({len(text) - limit + 30} more characters)"


_BOUND_WORDS = {"greater_than": ">", "greater_than_equal": ">=", "less_than": "<",
                "less_than_equal": "<="}  # fmt: skip


def _reason(err: Mapping[str, Any]) -> str:
    """pydantic's message, with a bound said as a person reads it: 'must be <= 10'."""
    kind = err.get("type", "")
    ctx = err.get("ctx") or {}
    if kind in _BOUND_WORDS and ctx:
        bound = next(iter(ctx.values()))
        if isinstance(bound, int | float) and not isinstance(bound, bool):
            text = str(bound) if isinstance(bound, int) else f"{bound:.15g}"
            return f"must be {_BOUND_WORDS[kind]} {text}"
    if kind == "finite_number":
        return "must be a finite number"
    return str(err.get("msg", "invalid")).removeprefix("Value error, ")


def problems(
    errors: ValidationError | Sequence[Mapping[str, Any]],
    *,
    where: Callable[[Loc], str] = location,
    prefix: str = "",
    limit: int = MAX_PROBLEMS,
) -> list[str]:
    """One 'where: why' line per error (pydantic's ValidationError, or the list its
    `errors()` gives, e.g. FastAPI's). `where` turns a location into a name (default:
    `location`); `prefix` goes before it (e.g. "kb." for a document inside a body)."""
    if isinstance(errors, ValidationError):
        errors = errors.errors(include_url=False, include_input=False)
    lines = []
    for err in errors[:limit]:
        msg = _reason(err)
        loc: Loc = tuple(err.get("loc", ()))
        if not loc and (named := _NAMED.match(msg)):
            loc, msg = (named.group(1),), named.group(2)
        lines.append(cut(f"{prefix}{where(loc)}: {msg}" if loc or not prefix else
                         f"{prefix.rstrip('.')}: {msg}"))  # fmt: skip
    more = len(errors) - len(lines)
    if more > 0:
        lines.append(f"(document): {more} more problems not listed (only the first {limit} are)")
    return lines
