"""The fair start: the fixed-gain PID is tuned first; the rule table's search then starts from
Table 1 and from the tuned PID in every cell (a table that flies exactly like that PID:
every cell's gains equal, so every blend of them is them), and the one better on validation
is kept. So the table is never worse on validation than the PID it contains, and the report
can say whether the table's structure earned anything over a tuned PID.

`spec.start`: `both` (the default of `expertpid tune`), `table` (Table 1 only) or `pid` (the
tuned PID only). Each search gets `spec.budget` evaluations; the PID is tuned with the same
budget, the same cases, objective, limits and validation.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from app.tune.search import (
    LocalEvaluator,
    Progress,
    TuneResult,
    TuneSpec,
    default_popsize,
    split_cases,
    tune,
)
from sim.expert import RuleTable

__all__ = ["Acquired", "acquire", "pid_table", "planned_robot_steps", "searches_of"]


@dataclass
class Acquired:
    """The searches of one acquisition and the one chosen. `chosen` is the rule table's result
    (the PID's when the controller tuned is the PID); `pid` the tuned PID's, when it ran."""

    spec: TuneSpec
    chosen: TuneResult
    pid: TuneResult | None
    from_reference: TuneResult | None
    from_pid: TuneResult | None
    chosen_start: str
    wall_s: float

    @property
    def evaluations(self) -> int:
        return sum(r.evaluations for r in self.results())

    @property
    def robot_steps(self) -> int:
        return sum(r.robot_steps for r in self.results())

    @property
    def evaluate_s(self) -> float:
        return sum(r.evaluate_s for r in self.results())

    def results(self) -> list[TuneResult]:
        return [r for r in (self.pid, self.from_reference, self.from_pid) if r is not None]


def pid_table(table: RuleTable, pid_gains: Any) -> RuleTable:
    """`table` with the PID's six gains in every cell: the same thresholds, so the same
    switches, and the same commands as the fixed-gain PID."""
    g = np.broadcast_to(np.asarray(pid_gains, dtype=np.float64).reshape(6), table.gains.shape)
    return table.with_gains(g.copy())


def searches_of(spec: TuneSpec, baseline: bool = True) -> list[str]:
    """The searches an acquisition runs, in order: pid, table (from Table 1), pid-table."""
    if spec.controller == "pid":
        return ["pid"]
    out = ["pid"] if baseline or spec.start in ("pid", "both") else []
    if spec.start in ("table", "both"):
        out.append("table")
    if spec.start in ("pid", "both"):
        out.append("pid-table")
    return out


def _key(r: TuneResult) -> tuple[float, float]:
    """What `better` means: keeping the limits first (else breaking them least), then the
    validation objective (the training objective without validation cases)."""
    j = r.validation_objective if r.validation_objective is not None else r.objective
    return (r.violation, j if math.isfinite(j) else math.inf)


def acquire(
    spec: TuneSpec,
    table: RuleTable,
    evaluator_factory: Callable[[list[Any]], Any] = LocalEvaluator,
    on_progress: Callable[[Progress], None] | None = None,
    should_stop: Callable[[], bool] | None = None,
    baseline: bool = True,
    on_search: Callable[[str], None] | None = None,
) -> Acquired:
    """Run the searches of `searches_of(spec, baseline)` and choose. Progress counts the
    evaluations of all of them against their total budget. `on_search(name)` is told as each
    search begins (the command line prints it)."""
    t0 = time.perf_counter()
    plan = searches_of(spec, baseline)
    total = spec.budget * len(plan)
    done = 0

    def progress(p: Progress) -> None:
        if on_progress is not None:
            on_progress(dataclasses.replace(p, evaluations=done + p.evaluations, budget=total,
                                            elapsed_s=time.perf_counter() - t0))  # fmt: skip

    halted = False  # cancelled or interrupted (Ctrl-C): the searches left return their start

    def stop() -> bool:
        return halted or (should_stop is not None and should_stop())

    def run(name: str, s: TuneSpec, start: RuleTable | None, label: str) -> TuneResult:
        nonlocal done, halted
        if on_search is not None:
            on_search(name)
        was_halted = halted
        r = tune(s, table, evaluator_factory, progress, stop, start, label)
        done += spec.budget
        if was_halted and r.evaluations == 0:
            r.stop_reason = "not run: an earlier search was stopped"
        halted = halted or r.interrupted
        return r

    pid = from_ref = from_pid = None
    if "pid" in plan:
        pid_spec = dataclasses.replace(spec, controller="pid", mode="gains")
        pid = run("pid", pid_spec, None, "the fixed-gain PID with Table 1's ordinary-pursuit gains")
        if spec.controller == "pid":
            return Acquired(spec, pid, pid, None, None, "the PID", time.perf_counter() - t0)
    if "table" in plan:
        from_ref = run("table", spec, None, "Table 1")
    if "pid-table" in plan and pid is not None and not (stop() and from_ref is not None):
        start = pid_table(table, pid.gains[0, 0])
        from_pid = run("pid-table", spec, start, "the tuned PID in every cell")
    candidates = [(r, label) for r, label in ((from_ref, "Table 1"),
                  (from_pid, "the tuned PID in every cell")) if r is not None]  # fmt: skip
    chosen, label = min(candidates, key=lambda c: _key(c[0]))  # ties: Table 1's, listed first
    return Acquired(spec, chosen, pid, from_ref, from_pid, label, time.perf_counter() - t0)


def planned_robot_steps(spec: TuneSpec, table: RuleTable, baseline: bool = False) -> float:
    """An upper bound of an acquisition's work (app.tune.fair.acquire, then app.tune.check), in
    robot-steps: each search's budget x the training cases' periods, plus the validated share
    (validate_top of each generation) x the validation cases' periods, plus the check (four
    controllers on every split, held-out cases included)."""

    def periods(split: str) -> int:
        cases, _ = split_cases(spec, split, table, "expert-smooth")
        return sum(c.n_steps or 0 for c in cases)

    tr, va, te = periods("train"), periods("validation"), periods("test")
    total = 0.0
    for name in searches_of(spec, baseline):
        n = 6 if name == "pid" else table.gains.size + (
            len(table.distance_thresholds_m) + len(table.angle_thresholds_rad)
            if spec.mode == "gains+thresholds" else 0)  # fmt: skip
        lam = max(min(spec.popsize or default_popsize(n), spec.budget), 2)
        share = min(1.0, spec.validate_top / lam) if va else 0.0
        total += spec.budget * (tr + share * va) + spec.validate_top * va
    held_out = 0 if spec.test else 2 * (tr + va) + 5 * periods("train") // max(1, spec.seeds)
    return total + 4 * (tr + va + te + held_out)
