"""Runs, comparisons and sweeps: the work beneath both shells. The command line (`app.cli`)
and the REST routers (`app.api.compare`) call these with validated `RunOptions`, a compiled
rule table and a target, so `expertpid compare --json` and `POST /api/compare` compute their
metrics by one code path.

Refusals are the simulation's own: `ParameterError` (its field is the run option's name),
`ScenarioError` (a recorded trajectory); each shell words them its way (a flag, a field).
Memory does not grow with a run's duration: metrics are kept online, records are streamed.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from typing import Any

import numpy as np
from pydantic import ValidationError

from app import study as S
from app.flights import MAX_FLIGHT_FILE_BYTES, resolve_scenario
from app.options import RunOptions, check_periods
from app.sweep import direction
from kb.problems import problems
from sim import layout as L
from sim import params as P
from sim.controllers import CONTROLLER_NAMES, PAPER_CONTROLLERS
from sim.engine import Batch, Case
from sim.expert import RuleTable
from sim.params import SMOOTHING, ParameterError
from sim.scenarios import build_case
from sim.target import BUILTIN, TargetSpec, is_named, parse_trajectory_csv, resolve

__all__ = [
    "MAX_CSV_FILE_BYTES",
    "MAX_SWEEP_VALUES",
    "TRACE_CHUNK",
    "Comparison",
    "case_for",
    "check_smoothings",
    "compare",
    "compared_controllers",
    "comparison_cases",
    "comparison_labels",
    "file_target",
    "json_metrics",
    "run",
    "study",
    "sweep",
    "sweep_values",
    "text_target",
    "trajectories",
]

MAX_CSV_FILE_BYTES = MAX_FLIGHT_FILE_BYTES
"""A recorded trajectory file (CSV or ROS 2 bag) larger than this is refused unread."""
MAX_SWEEP_VALUES = 20
"""Values of one axis of a sweep's grid."""
TRACE_CHUNK = 2000
"""Control periods recorded and handed on at a time: a trace's memory does not grow with it."""


# --- scenarios ------------------------------------------------------------------------------


def file_target(scenario: str, seed: int, topic: str | None = None) -> TargetSpec:
    """A built-in scenario or a family's flight (family:NAME), or a recorded flight read from
    a file (a regular file within MAX_CSV_FILE_BYTES): a UTF-8 CSV parsed by sim.target, or a
    ROS 2 bag's `topic` read by app.flights; ScenarioError naming the file."""
    return resolve_scenario(scenario, seed, topic)


def text_target(options: RunOptions, csv_text: str | None) -> TargetSpec:
    """A built-in scenario or a family's flight (family:NAME), or a recorded trajectory sent
    as text (named as the options' scenario when that ends in .csv); ParameterError for a
    scenario that is neither."""
    if csv_text is not None:
        name = options.scenario if options.scenario.endswith(".csv") else "upload.csv"
        return parse_trajectory_csv(csv_text.replace("\r\n", "\n"), name)
    if is_named(options.scenario):
        return resolve(options.scenario, options.seed)
    raise ParameterError(
        "scenario",
        f"{options.scenario[:64]!r} is not a built-in scenario ({', '.join(BUILTIN)}) or "
        "family:NAME; send a recording's text as scenario_csv",
    )


# --- cases ----------------------------------------------------------------------------------


def case_for(options: RunOptions, table: RuleTable, target: TargetSpec,
             controller: str | None = None) -> Case:  # fmt: skip
    """The validated case of a run (another controller than the options' if named);
    ParameterError naming the run option the engine refuses, or the duration of a recording
    that is more work than one run may ask for (field scenario)."""
    spec = options.to_run_spec()
    if controller is not None:
        spec = replace(spec, controller=controller)
    case = build_case(spec, table, target)
    try:
        check_periods(case.duration_s, case.dt_s)
    except ParameterError as exc:
        if options.duration_s is not None:
            raise
        raise ParameterError("scenario", f"{target.name}'s duration: {exc.message}") from None
    return case


def compared_controllers(names: Any, field: str = "controllers") -> tuple[str, ...]:
    """The controllers of a comparison: a list of distinct names of CONTROLLER_NAMES (None:
    the paper's three, PAPER_CONTROLLERS); ParameterError naming `field[i]` for a bad one."""
    if names is None:
        return PAPER_CONTROLLERS
    if not isinstance(names, list | tuple) or not 1 <= len(names) <= len(CONTROLLER_NAMES):
        n = f"got {len(names)}" if isinstance(names, list | tuple) else "not a list"
        raise ParameterError(field, f"1 to {len(CONTROLLER_NAMES)} controller names ({n})")
    for i, name in enumerate(names):
        if name not in CONTROLLER_NAMES:
            raise ParameterError(f"{field}[{i}]", f"{str(name)[:40]!r} is not one of "
                                 f"{', '.join(CONTROLLER_NAMES)}")  # fmt: skip
        if name in names[:i]:
            raise ParameterError(f"{field}[{i}]", f"{name!r} is named twice")
    return tuple(names)


SMOOTHED = "expert-smooth"
"""The controller a comparison runs once per smoothing mode when asked to."""


def check_smoothings(smoothings: Sequence[str], field: str = "smoothings") -> list[str]:
    """Smoothing modes of a comparison (sim.params.SMOOTHING's choices; "all": every one),
    each once; ParameterError(field) naming the first that is not one."""
    if list(smoothings) == ["all"]:
        return list(P.SMOOTHING.choices)
    out: list[str] = []
    for i, mode in enumerate(smoothings):
        if mode not in P.SMOOTHING.choices:
            raise ParameterError(f"{field}[{i}]", f"{str(mode)[:40]!r} is not "
                                 f"{P.SMOOTHING.bounds_text()}, or all")  # fmt: skip
        if mode not in out:
            out.append(mode)
    return out


def comparison_labels(names: Sequence[str] = PAPER_CONTROLLERS,
                      smoothings: Sequence[str] = ()) -> list[str]:  # fmt: skip
    """The rows of a comparison, in the order of `names`: each controller, and with
    smoothings expert-smooth once per mode, labelled `expert-smooth:MODE`."""
    out: list[str] = []
    for name in names:
        if name == SMOOTHED and smoothings:
            out += [f"{name}:{mode}" for mode in smoothings]
        else:
            out.append(name)
    return out


def comparison_cases(options: RunOptions, table: RuleTable, target: TargetSpec,
                     names: Sequence[str] = PAPER_CONTROLLERS,
                     smoothings: Sequence[str] = ()) -> list[Case]:  # fmt: skip
    """The cases of one comparison, in comparison_labels' order (a label's smoothing mode
    in place of the options' own)."""
    cases = []
    for label in comparison_labels(names, smoothings):
        name, _, mode = label.partition(":")
        opts = options.model_copy(update={"smoothing": mode}) if mode else options
        cases.append(case_for(opts, table, target, name))
    return cases


# --- results --------------------------------------------------------------------------------


def _finite(metrics: dict[str, Any], prefix: str = "") -> tuple[dict[str, Any], list[str]]:
    """The metrics with every NaN or infinity as null, and the names of those."""
    clean: dict[str, Any] = {}
    bad: list[str] = []
    for key, value in metrics.items():
        if isinstance(value, dict):
            clean[key], sub = _finite(value, f"{prefix}{key}.")
            bad += sub
        elif isinstance(value, float) and not math.isfinite(value):
            clean[key] = None
            bad.append(prefix + key)
        else:
            clean[key] = value
    return clean, bad


def json_metrics(metrics: dict[str, Any], label: str) -> tuple[dict[str, Any], str | None]:
    """Metrics fit for JSON; when the run diverged, a `diverged` member and reason name what."""
    clean, bad = _finite(metrics)
    if not bad:
        return clean, None
    reason = f"{label} diverged: {', '.join(bad)} not finite"
    return {**clean, "diverged": reason}, reason


# --- the work -------------------------------------------------------------------------------


def run(case: Case, on_rows: Callable[[np.ndarray], None] | None = None) -> Batch:
    """Run one case to its end (a batch of one) and return the batch (its metrics:
    `.metrics()[0]`). With on_rows, the records (columns sim.layout.REC_FIELDS) are handed
    on TRACE_CHUNK control periods at a time as the run goes."""
    batch = Batch([case], parallel=False)
    if on_rows is None:
        batch.run()  # the metrics are kept online: memory does not grow with the duration
        return batch
    while not batch.done(0):  # each call stops at the case's end
        rec = batch.advance(TRACE_CHUNK, record=True)
        assert rec is not None
        on_rows(rec[0])
    return batch


@dataclass(frozen=True)
class Comparison:
    """`expertpid compare`: each row's metrics (JSON-ready, keyed by its label: the
    controller's name, `expert-smooth:MODE` for one smoothing of several), the divergence
    messages, the cases run and their labels."""

    metrics: dict[str, dict[str, Any]]
    diverged: list[str]
    cases: list[Case]
    labels: tuple[str, ...] = PAPER_CONTROLLERS


def compare(options: RunOptions, table: RuleTable, target: TargetSpec,
            names: Sequence[str] = PAPER_CONTROLLERS,
            smoothings: Sequence[str] = ()) -> Comparison:  # fmt: skip
    """The controllers of `names` (default the paper's three: Table 2) on one scenario, in
    one batch; with smoothings (modes checked by check_smoothings), expert-smooth once per
    mode."""
    labels = comparison_labels(names, smoothings)
    cases = comparison_cases(options, table, target, names, smoothings)
    results: dict[str, dict[str, Any]] = {}
    diverged = []
    for name, m in zip(labels, Batch(cases).run(), strict=True):
        results[name], reason = json_metrics(m.to_dict(), name)
        if reason:
            diverged.append(reason)
    return Comparison(results, diverged, cases, tuple(labels))


def sweep_values(values: Any, field: str, what: str) -> list[float]:
    """One axis of a sweep's grid: a list of 1 to MAX_SWEEP_VALUES values of the run option
    `field`, each within its bounds; ParameterError(what, ...) naming the first bad one
    (`what[i]`)."""
    if not isinstance(values, list) or not 1 <= len(values) <= MAX_SWEEP_VALUES:
        n = f"got {len(values)}" if isinstance(values, list) else "not a list"
        raise ParameterError(what, f"1 to {MAX_SWEEP_VALUES} values ({n})")
    out = []
    for i, v in enumerate(values):
        try:
            RunOptions.model_validate({field: v})
        except ValidationError as exc:
            reason = problems(exc)[0].partition(": ")[2]
            shown = f"{v:g}" if isinstance(v, float) else repr(v)[:40]
            raise ParameterError(f"{what}[{i}]", f"{shown} {reason}") from None
        out.append(float(v))
    return out


def sweep(options: RunOptions, table: RuleTable, target: TargetSpec, scales: list[float],
          speeds: list[float], max_periods: int | None = None,
          names: tuple[str, ...] = PAPER_CONTROLLERS) -> list[dict[str, Any]]:  # fmt: skip
    """Does the paper's direction hold (app.sweep.direction), over a grid of the command
    scale and the speed limit? One batch runs the paper's three controllers (and any other of
    `names`, whose metrics join each row's) at every grid point. A bad option is refused
    before the grid runs; with max_periods, so is a grid of more control periods than that
    (ParameterError naming scales)."""
    names = PAPER_CONTROLLERS + tuple(n for n in names if n not in PAPER_CONTROLLERS)
    cases = comparison_cases(options, table, target, names)
    work = len(scales) * len(speeds) * sum(int(c.n_steps or 0) for c in cases)
    if max_periods is not None and work > max_periods:
        raise ParameterError(
            "scales",
            f"{len(scales)} x {len(speeds)} speeds x {len(names)} controllers of "
            f"{cases[0].n_steps} control periods is {work:,}; at most {max_periods:,} (fewer "
            "values, or a shorter duration_s)",
        )
    grid = [(k, v) for k in scales for v in speeds]
    grid_cases = []
    for k, v in grid:
        vehicle = replace(cases[0].vehicle, command_scale=k, speed_max_m_s=v)
        grid_cases += [replace(c, vehicle=vehicle) for c in cases]
    metrics = Batch(grid_cases).run()
    out = []
    per = len(names)
    for g, (k, v) in enumerate(grid):
        m = {n: metrics[per * g + i].to_dict() for i, n in enumerate(names)}
        out.append({"command_scale": k, "speed_max_m_s": v, "holds": direction(m),
                    "metrics": m})  # fmt: skip
    return out


def study(
    options: RunOptions,
    table: RuleTable,
    scenarios: list[str],
    seeds: list[int],
    controllers: list[str],
    smoothings: list[str],
    topic: str | None = None,
) -> S.StudyResult:
    """`expertpid study` (app.study): every variant (a controller, or a controller that takes
    a smoothing with each smoothing) on every scenario and seed, the cases built from the
    options as `run` builds them and run in ONE batch; intervals over seeds. Bounded before
    it runs: ParameterError naming seeds (too many cases or robot-periods), or the run
    option the engine refuses; ScenarioError for a scenario that is none."""

    def options_for(scenario: str, seed: int, controller: str, smoothing: str) -> RunOptions:
        values = {**options.model_dump(exclude_unset=True), "scenario": scenario, "seed": seed,
                  "controller": controller, "smoothing": smoothing}  # fmt: skip
        return RunOptions.model_validate(values)

    targets: dict[tuple[str, int], TargetSpec] = {}

    def case(scenario: str, seed: int, controller: str, smoothing: str) -> Case:
        o = options_for(scenario, seed, controller, smoothing)
        key = (scenario, seed if is_named(scenario) else 0)  # a recording is read once
        if key not in targets:
            targets[key] = file_target(scenario, seed, topic)
        return case_for(o, table, targets[key])

    # The variants: a controller whose spec carries the smoothing asked for takes smoothings.
    variants: list[S.Variant] = []
    first = scenarios[0], seeds[0]
    for c in controllers:
        takes = bool(smoothings) and all(
            case(*first, c, s).controller.smoothing.mode == s for s in smoothings
        )
        variants += [S.Variant(c, s) for s in smoothings] if takes else [S.Variant(c)]
    n_cases = len(scenarios) * len(seeds) * len(variants)
    if n_cases > S.MAX_STUDY_CASES:
        raise ParameterError(
            "seeds",
            f"{len(scenarios)} scenarios x {len(seeds)} seeds x {len(variants)} variants is "
            f"{n_cases:,} runs; at most {S.MAX_STUDY_CASES:,} (fewer seeds, scenarios or "
            "controllers)",
        )
    smoothing0 = smoothings[0] if smoothings else SMOOTHING.default
    periods = {sc: int(case(sc, seeds[0], controllers[0], smoothing0).n_steps or 0)
               for sc in scenarios}  # fmt: skip
    work = sum(periods.values()) * len(seeds) * len(variants)
    if work > S.MAX_STUDY_PERIODS:
        raise ParameterError(
            "seeds",
            f"{n_cases:,} runs of {', '.join(f'{p:,}' for p in periods.values())} control "
            f"periods is {work:,} robot-periods; at most {S.MAX_STUDY_PERIODS:,} (fewer seeds "
            "or variants, a shorter duration_s or a longer dt_s)",
        )
    keys = [(sc, seed, v) for sc in scenarios for seed in seeds for v in variants]
    cases = [case(sc, seed, v.controller, v.smoothing or smoothing0) for sc, seed, v in keys]
    metrics = Batch(cases).run()
    runs_out = []
    for (sc, seed, v), m in zip(keys, metrics, strict=True):
        clean, _ = json_metrics(m.to_dict(), v.label)
        runs_out.append({"scenario": sc, "seed": seed, "variant": v.label,
                         "controller": v.controller, "smoothing": v.smoothing,
                         "metrics": clean})  # fmt: skip
    seed_free = [sc for sc in scenarios if len(seeds) > 1 and _seed_free(cases, keys, sc)]
    arguments = {"scenarios": scenarios, "seeds": seeds, "controllers": controllers,
                 "smoothings": smoothings,
                 "options": options.model_dump(mode="json", exclude_unset=True)}  # fmt: skip
    return S.summarize(arguments, scenarios, seeds, variants, runs_out, seed_free)


def _seed_free(cases: list[Case], keys: list[tuple[str, int, Any]], scenario: str) -> bool:
    """Whether the scenario's runs are the same whatever the seed: the same flight, and no
    noise the seed would draw."""
    mine = [c for c, k in zip(cases, keys, strict=True) if k[0] == scenario]
    noise = mine[0].noise
    noisy = noise.pose_std_m > 0 or noise.yaw_std_deg > 0 or noise.floor_std > 0
    return not noisy and len({(c.target.name, c.target.params) for c in mine}) == 1


def trajectories(cases: list[Case], points: int, max_periods: int,
                 names: Sequence[str] = PAPER_CONTROLLERS) -> dict[str, Any]:  # fmt: skip
    """The runs again, recorded, as x-y polylines of at most `points` points each, keyed by
    names (and the reference point the UGV follows, from the first run); {} for no points or
    runs longer than max_periods (recording them would double the work)."""
    total = max(int(c.n_steps or 0) for c in cases)
    if points <= 0 or total > max_periods:
        return {}
    batch = Batch(cases)
    every = max(1, math.ceil(total / points))
    xs: list[list[np.ndarray]] = [[] for _ in cases]
    ref: list[np.ndarray] = []
    done = 0
    while done < total:
        n = min(2000 * every, total - done)
        rec = batch.advance(np.full(len(cases), n), record=True)
        assert rec is not None
        keep = np.arange((-done) % every, n, every)
        for i in range(len(cases)):
            xs[i].append(rec[i, keep][:, [L.R_X, L.R_Y]])
        ref.append(rec[0, keep][:, [L.R_TX, L.R_TY]])
        done += n

    def polyline(parts: list[np.ndarray]) -> dict[str, list[float | None]]:
        a = np.concatenate(parts) if parts else np.empty((0, 2))
        clean = [[float(v) if math.isfinite(v) else None for v in col] for col in a.T]
        return {"x": clean[0], "y": clean[1]}

    out = {name: polyline(xs[i]) for i, name in enumerate(names)}
    out["reference"] = polyline(ref)
    return out
