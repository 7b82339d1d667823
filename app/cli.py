"""The `expertpid` command line: run, compare, bench, tune, scenarios (the simulation) and serve
(the web app).

Every user error (a bad argument, a bad scenario or knowledge-base file) ends with one message
on stderr and exit status 2, never a traceback.
"""

from __future__ import annotations

import argparse
import csv
import json
import sys
from collections.abc import Sequence
from typing import Any

from app.flags import (
    CliError,
    add_run_options,
    flag_of,
    join_negative_lists,
    parameter_message,
    run_options,
    whole,
)
from app.labels import METRIC_ROWS
from app.options import MAX_PERIODS, RunOptions
from app.runs import MAX_CSV_FILE_BYTES, MAX_SWEEP_VALUES, TRACE_CHUNK
from sim.controllers import CONTROLLER_NAMES, PAPER_CONTROLLERS
from sim.params import ParameterError

__all__ = [
    "MAX_CSV_FILE_BYTES",
    "MAX_SWEEP_VALUES",
    "TRACE_CHUNK",
    "CliError",
    "build_parser",
    "flag_of",
    "main",
]


MAX_BENCH_SCENARIOS = 100_000


def _csv(values: tuple[float, ...]) -> str:
    return ",".join(f"{v:g}" for v in values)


def build_parser() -> argparse.ArgumentParser:
    from app.sweep import DEFAULT_SCALES, DEFAULT_SPEEDS

    parser = argparse.ArgumentParser(
        prog="expertpid",
        description="UGV tracking a UAV with an expert PID whose gains come from a knowledge base.",
    )
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    serve = sub.add_parser("serve", help="start the web app (REST API, knowledge-base library)")
    serve.add_argument("--host", default=None, help="interface to bind (default 127.0.0.1)")
    serve.add_argument(
        "--port", type=whole(0, 65536), default=None, help="port (default 8000; 0: any free)"
    )
    serve.add_argument(
        "--db",
        default=None,
        metavar="URL",
        help="database URL in SQLAlchemy form (default: SQLite in the data dir)",
    )
    serve.set_defaults(handler=_serve)

    run = sub.add_parser("run", help="simulate one controller on a scenario, print its metrics")
    add_run_options(run)
    run.add_argument("--trace", metavar="FILE.csv", help="write one row per control period")
    run.add_argument("--json", action="store_true", help="print the metrics as JSON")
    run.set_defaults(handler=_run)

    compare = sub.add_parser(
        "compare", help="controllers on one scenario (default the paper's three: Table 2)"
    )
    add_run_options(compare, exclude=("controller",))
    compare.add_argument(
        "--controllers",
        default=None,
        metavar="NAME,NAME,..",
        help=f"the controllers compared, in this order: of {', '.join(CONTROLLER_NAMES)} "
        f"(default {','.join(PAPER_CONTROLLERS)})",
    )
    compare.add_argument(
        "--smoothings", metavar="LIST", default=None,
        help="run expert-smooth once per smoothing mode of this comma-separated list (rows "
        "expert-smooth:MODE), or all of them: all",
    )  # fmt: skip
    compare.add_argument("--json", action="store_true", help="print the comparison as JSON")
    compare.set_defaults(handler=_compare)

    sweep = sub.add_parser(
        "sweep",
        help="where the paper's direction holds: a grid of the command scale and the speed limit",
    )
    add_run_options(sweep, exclude=("controller",))
    sweep.add_argument(
        "--scales",
        default=_csv(DEFAULT_SCALES),
        metavar="K,K,..",
        help=f"command scales (default {_csv(DEFAULT_SCALES)})",
    )
    sweep.add_argument(
        "--speeds",
        default=_csv(DEFAULT_SPEEDS),
        metavar="V,V,..",
        help=f"speed limits in m/s (default {_csv(DEFAULT_SPEEDS)})",
    )
    sweep.add_argument(
        "--controllers",
        default=None,
        metavar="NAME,NAME,..",
        help="further controllers run at every grid point beside the paper's three (their "
        "metrics in --json's rows; the direction is judged on the three)",
    )
    sweep.add_argument("--json", action="store_true")
    sweep.set_defaults(handler=_sweep)

    study = sub.add_parser(
        "study",
        help="every controller and smoothing on the same cases, intervals over seeds",
        description="Every controller (and, for one that takes a smoothing, every smoothing) "
        "on each scenario and seed, in one batch: the paper's four metrics and the jumps, "
        "with 95%% Student t intervals over seeds and paired differences against "
        "expert-smooth. Prints the Markdown tables; --out writes them with CSV, JSON and an "
        "SVG plot.",
    )
    add_run_options(study, exclude=("scenario", "controller", "smoothing", "seed"))
    study.add_argument(
        "--scenarios",
        default="rear,random",
        metavar="NAME,..",
        help="scenarios, as --scenario of run takes them (default rear,random)",
    )
    study.add_argument(
        "--topic", metavar="TOPIC", help="with a ROS 2 bag among the scenarios: its pose topic"
    )
    study.add_argument(
        "--seeds", default="0-9", metavar="A-B,C,..", help="seeds: ranges and values (default 0-9)"
    )
    study.add_argument(
        "--controllers",
        metavar="NAME,..",
        help="controllers (default: all, " + ", ".join(_choices("controller")) + ")",
    )
    study.add_argument(
        "--smoothings",
        metavar="NAME,..",
        help="smoothings of a controller that takes one "
        "(default: all, " + ", ".join(_choices("smoothing")) + ")",
    )
    study.add_argument("--out", metavar="DIR", help="write study.md, .csv, .json and .svg here")
    study.add_argument("--json", action="store_true", help="print the study as JSON")
    study.set_defaults(handler=_study)

    bench = sub.add_parser("bench", help="throughput of the batch engine and the single path")
    bench.add_argument(
        "--scenarios",
        type=whole(1, MAX_BENCH_SCENARIOS + 1),
        default=10_000,
        metavar="N",
        help=f"robots in the batch (default 10000, at most {MAX_BENCH_SCENARIOS})",
    )
    bench.add_argument(
        "--steps",
        type=whole(1, MAX_PERIODS + 1),
        default=3_000,
        metavar="S",
        help=f"control periods (default 3000, at most {MAX_PERIODS})",
    )
    bench.add_argument(
        "--cold-start",
        action="store_true",
        help="also time `expertpid run --scenario rear` with an empty numba cache (about 30 s)",
    )
    bench.add_argument("--json", action="store_true")
    bench.set_defaults(handler=_bench)

    from app.scenario_list import add_parser as add_scenarios_parser
    from app.tune.command import add_parser as add_tune_parser

    add_tune_parser(sub, add_run_options, whole)
    from app.check_command import add_parser as add_check_parser

    add_check_parser(sub)
    add_scenarios_parser(sub)
    from app.ros2.cli import add_parsers as add_ros2_parsers

    add_ros2_parsers(sub, whole)
    # `--scenari rear` is an unknown flag, not `--scenario` (argparse's abbreviations, off).
    for each in _parsers(parser):
        each.allow_abbrev = False
    return parser


def _parsers(parser: argparse.ArgumentParser) -> list[argparse.ArgumentParser]:
    """The parser and every subcommand's parser under it."""
    out = [parser]
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for child in dict.fromkeys(action.choices.values()):
                out += _parsers(child)
    return out


def _inputs(args: argparse.Namespace, options: RunOptions) -> tuple[Any, Any]:
    """The rule table (--kb, or Table 1) and the target, or a CliError naming the file and
    the problem."""
    from app.runs import file_target
    from sim.target import ScenarioError

    table = _kb_table(args)
    try:
        return table, file_target(options.scenario, options.seed, args.topic)
    except ScenarioError as exc:
        raise CliError(str(exc)) from None


def _kb_table(args: argparse.Namespace) -> Any:
    """The rule table of --kb (or Table 1), or a CliError naming the file and the problem."""
    import kb

    try:
        doc = kb.load_document(args.kb) if args.kb else kb.default_document()
    except kb.KnowledgeBaseError as exc:
        raise CliError(str(exc)) from None
    return doc.to_table()


def _cli_errors(work: Any) -> Any:
    """work(), with the engine's refusal of a run option in the CLI's words (its flag)."""
    try:
        return work()
    except ParameterError as exc:
        raise CliError(parameter_message(exc)) from None


def _dumps(data: Any) -> str:
    return json.dumps(data, indent=2, allow_nan=False)


def _trace_writer(case: Any, path: str) -> Any:
    """A file for `--trace` and the function that writes records to it (the columns of
    sim.layout.REC_FIELDS, then rule_name, as sim.engine.Trace.write_csv)."""
    from sim import layout
    from sim.engine import write_rows

    names = case.controller.table.rule_names
    try:
        f = open(path, "w", newline="")  # noqa: SIM115  (closed by the caller)
    except OSError as exc:
        raise CliError(f"{path}: cannot write the trace: {exc.strerror}") from None
    writer = csv.writer(f)
    writer.writerow([*layout.REC_FIELDS, "rule_name"])
    return f, lambda rows: write_rows(writer, rows, names)


def _metric(d: dict[str, Any], key: str) -> Any:
    for part in key.split("."):
        d = d[part]
    return d


def _fmt(v: Any, unit: str) -> str:
    if v is None:
        return "n/a"
    if isinstance(v, int):
        return str(v)
    return f"{v:.4g} {unit}".rstrip()


def _table(columns: dict[str, dict[str, Any]]) -> str:
    names = list(columns)
    width = max(len(r.label) for r in METRIC_ROWS)
    col = max(16, *(len(n) + 2 for n in names))  # (expert-smooth:bumpless)
    lines = ["".ljust(width) + "".join(n.rjust(col) for n in names)]
    for r in METRIC_ROWS:
        cells = "".join(_fmt(_metric(columns[n], r.key), r.unit).rjust(col) for n in names)
        lines.append(r.label.ljust(width) + cells)
    return "\n".join(lines)


def _run(args: argparse.Namespace) -> int:
    from app import runs

    options = run_options(args)
    table, target = _inputs(args, options)
    case = _cli_errors(lambda: runs.case_for(options, table, target))
    if args.trace:
        f, write = _trace_writer(case, args.trace)
        try:
            with f:
                batch = runs.run(case, write)
        except OSError as exc:
            raise CliError(f"{args.trace}: cannot write the trace: {exc.strerror}") from None
    else:
        batch = runs.run(case)
    metrics, diverged = runs.json_metrics(batch.metrics()[0].to_dict(), "the run")
    if args.json:
        print(_dumps(metrics))
    else:
        print(
            f"scenario {target.name}, controller {options.controller}, "
            f"{case.duration_s:g} s at {1 / case.dt_s:g} Hz"
        )
        print(_table({options.controller: metrics}))
    if diverged:
        print(f"expertpid: {diverged}", file=sys.stderr)
        return 1
    return 0


def _compare(args: argparse.Namespace) -> int:
    from app import runs

    options = run_options(args)
    names = _controller_list(args.controllers)
    smoothings: list[str] = []
    if args.smoothings is not None:
        try:
            smoothings = runs.check_smoothings(args.smoothings.split(","))
        except ParameterError as exc:
            raise CliError(f"--smoothings: {exc.message}") from None
    table, target = _inputs(args, options)
    result = _cli_errors(lambda: runs.compare(options, table, target, names, smoothings))
    if args.json:
        print(_dumps(result.metrics))
    else:
        how = "" if smoothings else f", expert-smooth with {options.smoothing} smoothing"
        print(f"scenario {target.name}, seed {options.seed}, {result.cases[0].duration_s:g} s"
              f"{how}")  # fmt: skip
        print(_table(result.metrics))
    for problem in result.diverged:
        print(f"expertpid: {problem}", file=sys.stderr)
    return 1 if result.diverged else 0


def _controller_list(text: str | None) -> tuple[str, ...]:
    """--controllers NAME,NAME,.. (None: the paper's three), each a controller's name."""
    from app.runs import compared_controllers

    if text is None:
        return PAPER_CONTROLLERS
    try:
        return compared_controllers([part.strip() for part in text.split(",")])
    except ParameterError as exc:
        raise CliError(f"--controllers: {exc.message}") from None


def _value_list(text: str, flag: str, field: str) -> list[float]:
    """A comma-separated list of values of a RunOptions field, each within its bounds."""
    from app.runs import sweep_values

    try:
        values = [float(p) for p in text.split(",")]
    except ValueError:
        raise CliError(f"{flag}: {text!r} is not a list of numbers") from None
    try:
        return sweep_values(values, field, flag)
    except ParameterError as exc:
        raise CliError(f"{flag}: {exc.message}") from None


def _sweep(args: argparse.Namespace) -> int:
    from app import runs
    from app.sweep import format_sweep

    options = run_options(args)
    table, target = _inputs(args, options)
    scales = _value_list(args.scales, "--scales", "command_scale")
    speeds = _value_list(args.speeds, "--speeds", "speed_max_m_s")
    names = _controller_list(args.controllers)
    rows = _cli_errors(lambda: runs.sweep(options, table, target, scales, speeds, None, names))
    print(_dumps(rows) if args.json else format_sweep(rows))
    return 0


def _choices(name: str) -> tuple[str, ...]:
    from sim.params import PARAMS

    return PARAMS[name].choices


def _study(args: argparse.Namespace) -> int:
    from pathlib import Path

    from app import runs
    from app import study as S
    from sim.params import PARAMS
    from sim.target import ScenarioError

    def flag_error(exc: ParameterError) -> CliError:
        return CliError(f"--{exc.field}: {exc.message}")

    try:
        scenarios = S.parse_scenarios(args.scenarios)
        seeds = S.parse_seeds(args.seeds)
        controllers = S.parse_names(args.controllers, PARAMS["controller"], "controllers")
        smoothings = S.parse_names(args.smoothings, PARAMS["smoothing"], "smoothings")
    except ParameterError as exc:
        raise flag_error(exc) from None
    options = run_options(args)
    table = _kb_table(args)
    try:
        result = runs.study(options, table, scenarios, seeds, controllers, smoothings,
                            args.topic)  # fmt: skip
    except ScenarioError as exc:
        raise CliError(f"--scenarios: {exc}") from None
    except ParameterError as exc:
        if exc.field == "seeds":
            raise flag_error(exc) from None
        raise CliError(parameter_message(exc)) from None
    if args.out:
        try:
            for path in S.write_outputs(result, Path(args.out)):
                print(f"wrote {path}", file=sys.stderr)
        except OSError as exc:
            raise CliError(f"--out: cannot write {exc.filename}: {exc.strerror}") from None
    print(_dumps(result.to_dict()) if args.json else S.format_markdown(result))
    return 0


def _bench(args: argparse.Namespace) -> int:
    from app.bench import format_report, run_bench

    report = run_bench(args.scenarios, args.steps, cold_start=args.cold_start)
    print(_dumps(report) if args.json else format_report(report))
    return 0


def _serve(args: argparse.Namespace) -> int:
    from app.server import serve

    return serve(host=args.host, port=args.port, db_url=args.db)


def main(argv: Sequence[str] | None = None) -> int:
    from app.ros2.cli import split_ros_args

    parser = build_parser()
    argv, ros_args = split_ros_args(sys.argv[1:] if argv is None else argv)
    args, unknown = parser.parse_known_args(join_negative_lists(argv))
    if unknown:  # told with the subcommand's usage, not the top level's
        sub = next(p for p in _parsers(parser) if p.prog == f"{parser.prog} {args.command}")
        sub.error(f"unrecognized arguments: {' '.join(unknown)}")
    args.ros_args = ros_args
    try:
        if ros_args and args.command != "ros2":
            raise CliError("--ros-args: only `expertpid ros2` takes ROS arguments")
        return int(args.handler(args))
    except CliError as exc:
        print(f"expertpid: error: {exc}", file=sys.stderr)
        return 2
    except BrokenPipeError:  # e.g. `expertpid compare | head`
        sys.stderr.close()
        return 0


if __name__ == "__main__":
    sys.exit(main())
