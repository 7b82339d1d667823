"""Exercises: a task on the knowledge base, checked by the batch engine.

An exercise is a small YAML or JSON file in `exercises/` (EXPERTPID_EXERCISES_DIR): a title
and a text, the cases to run (a built-in scenario, its seeds, other run options), which parts
of the knowledge base the student may change (paths such as `rules[0][1].angular.*`), and
goals on the metrics (`overshoot_m` below 0.2 on the case `rear`). `check` runs a knowledge
base on every case and seed in one batch of the engine and says, for each goal, whether it is
met and by what figure (the worst over the seeds). A knowledge base that differs from Table 1
outside what the exercise allows is refused, naming the first fields that differ.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import math
import re
import threading
import time
from collections import OrderedDict
from pathlib import Path
from typing import Any, Literal

import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from app.options import RunOptions
from kb.compiled import KnowledgeBase, compile_document
from kb.document import default_document
from kb.problems import problems
from sim.engine import Batch
from sim.expert import GAIN_PATHS
from sim.metrics import Metrics
from sim.scenarios import build_case
from sim.target import BUILTIN, is_named

log = logging.getLogger("uvicorn.error")

MAX_PERIODS_PER_CHECK = 1_000_000
"""Control periods one check may run over all its cases and seeds (a bound on its work)."""
MAX_RESULTS = 10_000
"""Results (student, exercise) remembered; the oldest go first."""
FILE_SUFFIXES = (".yaml", ".yml", ".json")


def _metric_names() -> tuple[str, ...]:
    names: list[str] = []
    for f in dataclasses.fields(Metrics):
        if f.name in ("max_control_jump", "max_switch_jump"):
            names += [f"{f.name}.linear", f"{f.name}.angular"]
        else:
            names.append(f.name)
    return tuple(names)


METRICS = _metric_names()
"""The metrics a goal may name (sim.metrics.Metrics; the jumps per channel)."""


class ExerciseError(ValueError):
    """An exercise file that cannot be used: its name and the problems."""


class CaseSpec(BaseModel):
    """A scenario run with each of its seeds; `options` are any other run options."""

    model_config = ConfigDict(extra="forbid")

    name: str | None = Field(None, description="how goals refer to it (default: the scenario)")
    scenario: str = Field(description=f"one of {', '.join(BUILTIN)}, or family:NAME")
    seeds: list[int] = Field([0], min_length=1, max_length=50)
    options: dict[str, Any] = Field(
        default_factory=dict, description="run options (RunOptions), e.g. controller, duration_s"
    )

    @model_validator(mode="after")
    def _runnable(self) -> CaseSpec:
        if not is_named(self.scenario):
            raise ValueError(
                f"scenario: {self.scenario!r} is not one of {', '.join(BUILTIN)} or family:NAME"
            )
        if {"scenario", "seed"} & set(self.options):
            raise ValueError("options: scenario and seed are set by scenario and seeds")
        for seed in self.seeds:
            self.run_options(seed)  # raises ValueError naming the option
        return self

    @property
    def label(self) -> str:
        return self.name or self.scenario

    def run_options(self, seed: int) -> RunOptions:
        return RunOptions.model_validate({**self.options, "scenario": self.scenario, "seed": seed})


class Goal(BaseModel):
    """A metric below (or above) a bound on some cases (default: every case), on each seed."""

    model_config = ConfigDict(extra="forbid")

    metric: Literal[METRICS]  # type: ignore[valid-type]
    below: float | None = Field(None, allow_inf_nan=False)
    above: float | None = Field(None, allow_inf_nan=False)
    cases: list[str] | None = Field(None, description="case names (default: all)")

    @model_validator(mode="after")
    def _one_bound(self) -> Goal:
        if (self.below is None) == (self.above is None):
            raise ValueError("a goal has exactly one of below and above")
        return self

    @property
    def label(self) -> str:
        bound = f"< {self.below:g}" if self.below is not None else f"> {self.above:g}"
        on = f" on {', '.join(self.cases)}" if self.cases else ""
        return f"{self.metric} {bound}{on}"

    def met_by(self, value: float | None) -> bool:
        if value is None or not math.isfinite(value):
            return False
        return value < self.below if self.below is not None else value > self.above  # type: ignore[operator]


class Exercise(BaseModel):
    model_config = ConfigDict(extra="forbid")

    id: str = Field(pattern=r"^[a-z0-9][a-z0-9-]{0,63}$")
    title: str = Field(min_length=1, max_length=200)
    text: str = Field(min_length=1, max_length=10_000)
    cases: list[CaseSpec] = Field(min_length=1, max_length=20)
    may_change: list[str] = Field(
        min_length=1,
        max_length=100,
        description="paths of the knowledge base the student may change, e.g. "
        "rules[0][1].angular.* (a path covers what is under it; * is one name or index)",
    )
    goals: list[Goal] = Field(min_length=1, max_length=50)

    @model_validator(mode="after")
    def _consistent(self) -> Exercise:
        labels = [c.label for c in self.cases]
        if len(set(labels)) != len(labels):
            raise ValueError("cases: two cases have the same name; name them (name: ...)")
        for i, g in enumerate(self.goals):
            for name in g.cases or ():
                if name not in labels:
                    raise ValueError(f"goals[{i}].cases: no case {name!r} (cases: {labels})")
        periods = 0.0
        for c in self.cases:
            spec = c.run_options(c.seeds[0]).to_run_spec()
            periods += len(c.seeds) * (spec.duration_s or 20.0) / spec.dt_s
        if periods > MAX_PERIODS_PER_CHECK:
            raise ValueError(
                f"cases: {periods:.3g} control periods in all; at most {MAX_PERIODS_PER_CHECK:,}"
            )
        for p in self.may_change:
            _pattern(p)
        return self

    def allows(self, path: str) -> bool:
        return any(_pattern(p).match(path) for p in self.may_change)

    def summary(self) -> dict[str, Any]:
        return {
            "id": self.id,
            "title": self.title,
            "text": self.text,
            "cases": [
                {"name": c.label, "scenario": c.scenario, "seeds": c.seeds, "options": c.options}
                for c in self.cases
            ],
            "may_change": self.may_change,
            "goals": [{**g.model_dump(), "label": g.label} for g in self.goals],
        }


_PATTERNS: dict[str, re.Pattern[str]] = {}


def _pattern(path: str) -> re.Pattern[str]:
    """`rules[0][1].angular.*` -> a regex: `*` is one name or index, and a path also covers
    everything under it."""
    if path not in _PATTERNS:
        if not re.fullmatch(r"[A-Za-z_*][A-Za-z0-9_*]*(\[(\d+|\*)\]|\.[A-Za-z_*][A-Za-z0-9_]*)*"
                            r"(\.\*)?", path):  # fmt: skip
            raise ValueError(f"may_change: {path!r} is not a path such as rules[0][1].angular.*")
        body = re.escape(path).replace(r"\*", r"[^.\[\]]+")
        _PATTERNS[path] = re.compile(rf"^{body}(?:$|[.\[])")
    return _PATTERNS[path]


# --- what a knowledge base does, as paths of its document -----------------------------------


def behaviour(kb: KnowledgeBase) -> dict[str, Any]:
    """Everything of a knowledge base that changes what the controller does, keyed by the
    path of the document field it comes from (names, description and notes are left out)."""
    t = kb.table
    out: dict[str, Any] = {}
    for name, values, above in (
        ("distance", kb.distance_thresholds_m, t.distance_above),
        ("angle", kb.angle_thresholds_deg, t.angle_above),
    ):
        unit = "m" if name == "distance" else "deg"
        for i, v in enumerate(values):
            out[f"{name}_thresholds_{unit}[{i}]"] = float(v)
            out[f"{name}_boundaries[{i}]"] = "above" if above[i] else "below"
    rows, cols, _ = t.gains.shape
    for r in range(rows):
        for c in range(cols):
            for k, (channel, term) in enumerate(GAIN_PATHS):
                out[f"rules[{r}][{c}].{channel}.{term}"] = float(t.gains[r, c, k])
    return out


_BASE: dict[str, Any] | None = None


def base_behaviour() -> dict[str, Any]:
    """Table 1's, which every exercise starts from."""
    global _BASE
    if _BASE is None:
        _BASE = behaviour(compile_document(default_document()))
    return _BASE


def forbidden_changes(exercise: Exercise, kb: KnowledgeBase) -> list[str]:
    """'path: why' for each field that differs from Table 1 where the exercise does not
    allow a change (empty: the knowledge base may be checked)."""
    base, mine = base_behaviour(), behaviour(kb)
    allowed = ", ".join(exercise.may_change)
    problems = []
    for path in [*base, *(p for p in mine if p not in base)]:
        if base.get(path) == mine.get(path) or exercise.allows(path):
            continue
        if path not in mine:
            why = "is missing (the table's shape changed)"
        elif path not in base:
            why = "is not in Table 1 (the table's shape changed)"
        else:
            why = f"changed from {base[path]!r} to {mine[path]!r}"
        problems.append(f"{path}: {why}; this exercise lets you change only {allowed}")
    return problems


# --- checking -----------------------------------------------------------------------------


def _value(m: Metrics, metric: str) -> float | None:
    name, _, channel = metric.partition(".")
    v = getattr(m, name)
    if channel:
        v = v[channel]
    return None if v is None else float(v)


def check(exercise: Exercise, kb: KnowledgeBase) -> dict[str, Any]:
    """Run kb on every case and seed (one batch per case) and judge every goal. CPU-bound:
    call it in a worker thread."""
    runs: dict[str, list[tuple[int, Metrics]]] = {}
    for c in exercise.cases:
        cases = [build_case(c.run_options(s).to_run_spec(), kb.table) for s in c.seeds]
        metrics = Batch(cases, parallel=False).run()
        runs[c.label] = list(zip(c.seeds, metrics, strict=True))
    goals = []
    for g in exercise.goals:
        per_run: list[dict[str, Any]] = []
        values: list[float | None] = []
        for label in g.cases or [c.label for c in exercise.cases]:
            for seed, m in runs[label]:
                v = _value(m, g.metric)
                values.append(v)
                per_run.append({"case": label, "seed": seed, "value": v, "met": g.met_by(v)})
        known = [v for v in values if v is not None]
        figure: float | None = None
        if len(known) == len(values):
            figure = max(known) if g.below is not None else min(known)
        goals.append({
            "label": g.label, "metric": g.metric, "below": g.below, "above": g.above,
            "figure": figure, "met": all(r["met"] for r in per_run), "runs": per_run,
        })  # fmt: skip
    return {
        "exercise": exercise.id,
        "passed": all(g["met"] for g in goals),
        "goals": goals,
        "kb": kb.provenance(),
    }


# --- files --------------------------------------------------------------------------------


def parse_exercise(text: str, source: str) -> Exercise:
    try:
        data = json.loads(text) if source.endswith(".json") else yaml.safe_load(text)
    except (json.JSONDecodeError, yaml.YAMLError) as exc:
        kind = "JSON" if source.endswith(".json") else "YAML"
        first = str(exc).splitlines()[0]
        raise ExerciseError(f"{source}: not valid {kind}: {first}") from None
    if not isinstance(data, dict):
        raise ExerciseError(f"{source}: an exercise is a mapping (id, title, text, ...)")
    try:
        return Exercise.model_validate(data)
    except ValidationError as exc:
        raise ExerciseError(f"{source}: " + "; ".join(problems(exc))) from None


def load_exercises(directory: Path) -> dict[str, Exercise]:
    """Every exercise file of the directory, by id, in file-name order. A file that cannot be
    used is logged (file and problem) and left out; the others load."""
    out: dict[str, Exercise] = {}
    if not directory.is_dir():
        log.warning("exercises: %s is not a directory; no exercises", directory)
        return out
    for path in sorted(directory.iterdir()):
        if path.suffix not in FILE_SUFFIXES or not path.is_file():
            continue
        try:
            ex = parse_exercise(path.read_text(encoding="utf-8"), path.name)
        except (ExerciseError, OSError, UnicodeDecodeError) as exc:
            log.error("exercises: %s", exc)
            continue
        if ex.id in out:
            log.error("exercises: %s: id %r is already used by another file", path.name, ex.id)
            continue
        out[ex.id] = ex
    return out


# --- who met which goals ------------------------------------------------------------------


class ResultsBook:
    """The last check of each (student, exercise), for the instructor's view. In memory: a
    restart forgets it, as it forgets the sessions."""

    def __init__(self, max_entries: int = MAX_RESULTS) -> None:
        self.max_entries = max_entries
        self._entries: OrderedDict[tuple[str, str], dict[str, Any]] = OrderedDict()
        self._lock = threading.Lock()

    def record(self, who: str, result: dict[str, Any], session_id: str | None) -> None:
        entry = {
            "student": who,
            "session_id": session_id,
            "exercise": result["exercise"],
            "passed": result["passed"],
            "met": [g["label"] for g in result["goals"] if g["met"]],
            "not_met": [g["label"] for g in result["goals"] if not g["met"]],
            "kb": result["kb"],
            "checked_at": time.time(),
        }
        with self._lock:
            key = (who, result["exercise"])
            self._entries.pop(key, None)
            self._entries[key] = entry
            while len(self._entries) > self.max_entries:
                self._entries.popitem(last=False)

    def all(self) -> list[dict[str, Any]]:
        with self._lock:
            return list(self._entries.values())

    def of(self, session_id: str) -> dict[str, Any]:
        """exercise id -> the last result checked from this session (or under its id)."""
        with self._lock:
            return {
                e["exercise"]: {k: e[k] for k in ("passed", "met", "not_met", "checked_at")}
                for e in self._entries.values()
                if e["session_id"] == session_id or e["student"] == session_id
            }
