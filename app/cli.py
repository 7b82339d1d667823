"""The `expertpid` command line: run, compare, bench, tune, scenarios (the simulation) and serve
(the web app).

Every user error (a bad argument, a bad scenario or knowledge-base file) ends with one message
on stderr and exit status 2, never a traceback.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import os
import sys
from collections.abc import Sequence
from typing import Any

from pydantic import ValidationError
from pydantic.fields import FieldInfo

from app.labels import METRIC_ROWS
from app.options import MAX_PERIODS, RunOptions, check_periods
from sim.controllers import CONTROLLER_NAMES


class CliError(Exception):
    """A user error: printed as one message, exit status 2."""


def _whole(low: int, high: int | None = None) -> Any:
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


MAX_BENCH_SCENARIOS = 100_000
MAX_SWEEP_VALUES = 20
MAX_CSV_FILE_BYTES = 128 << 20
"""A recorded trajectory larger than this is refused unread (2,000,000 rows of 64 bytes)."""

# -- the run's options, derived from app.options.RunOptions ---------------------------------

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


def _extra(info: FieldInfo) -> dict[str, Any]:
    extra = info.json_schema_extra
    return extra if isinstance(extra, dict) else {}


def _default_text(value: Any, unit: str) -> str:
    if isinstance(value, tuple):
        return ",".join(f"{v:g}" for v in value)
    if isinstance(value, float):
        return f"{value:g}" + (f" {unit}" if unit and "," not in unit else "")
    return str(value)


def _add_run_options(p: argparse.ArgumentParser, exclude: tuple[str, ...] = ()) -> None:
    """One flag per field of RunOptions (its help, metavar, choices and default from the
    field); each is read as text here and validated through RunOptions (_run_options)."""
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
        help_text = info.description or ""
        if info.default is not None and "default" not in help_text:
            help_text += f" (default {_default_text(info.default, str(extra.get('unit', '')))})"
        kw: dict[str, Any] = {"dest": name, "default": None, "help": help_text}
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


_BOUND_WORDS = {"greater_than": ">", "greater_than_equal": ">=", "less_than": "<",
                "less_than_equal": "<="}  # fmt: skip


def _describe_option_error(err: Any) -> str:
    """One pydantic error of RunOptions as `--flag: reason`, in the CLI's words."""
    loc = tuple(err.get("loc", ()))
    msg = str(err.get("msg", "invalid")).removeprefix("Value error, ")
    if not loc:  # a check across fields names its field first: "duration_s: ..."
        field, _, rest = msg.partition(": ")
        if field in RunOptions.model_fields:
            return f"{flag_of(field)}: {rest}"
        return msg
    flag = flag_of(str(loc[0]))
    kind = err.get("type", "")
    if kind in _BOUND_WORDS:
        bound = next(iter(err.get("ctx", {}).values()), "?")
        reason = (
            f"must be {_BOUND_WORDS[kind]} {bound:g}" if isinstance(bound, float | int) else msg
        )
    elif kind == "finite_number":
        reason = "must be a finite number"
    else:
        reason = msg
    where = f" (value {int(loc[1]) + 1})" if len(loc) > 1 and isinstance(loc[1], int) else ""
    return f"{flag}{where}: {reason}"


def _run_options(args: argparse.Namespace, **fixed: Any) -> RunOptions:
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
        raise CliError("; ".join(_describe_option_error(e) for e in exc.errors())) from None


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="expertpid",
        description="UGV tracking a UAV with an expert PID whose gains come from a knowledge base.",
    )
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    serve = sub.add_parser("serve", help="start the web app (REST API, knowledge-base library)")
    serve.add_argument("--host", default=None, help="interface to bind (default 127.0.0.1)")
    serve.add_argument(
        "--port", type=_whole(0, 65536), default=None, help="port (default 8000; 0: any free)"
    )
    serve.add_argument(
        "--db",
        default=None,
        metavar="URL",
        help="database URL in SQLAlchemy form (default: SQLite in the data dir)",
    )
    serve.set_defaults(handler=_serve)

    run = sub.add_parser("run", help="simulate one controller on a scenario, print its metrics")
    _add_run_options(run)
    run.add_argument("--trace", metavar="FILE.csv", help="write one row per control period")
    run.add_argument("--json", action="store_true", help="print the metrics as JSON")
    run.set_defaults(handler=_run)

    compare = sub.add_parser("compare", help="the three controllers on one scenario (Table 2)")
    _add_run_options(compare, exclude=("controller",))
    compare.add_argument("--json", action="store_true", help="print the comparison as JSON")
    compare.set_defaults(handler=_compare)

    sweep = sub.add_parser(
        "sweep",
        help="where the paper's direction holds: a grid of the command scale and the speed limit",
    )
    _add_run_options(sweep, exclude=("controller",))
    sweep.add_argument(
        "--scales",
        default="1,2,3,4,5,6,8",
        metavar="K,K,..",
        help="command scales (default 1,2,3,4,5,6,8)",
    )
    sweep.add_argument(
        "--speeds",
        default="0.4,0.6,0.8,1.0",
        metavar="V,V,..",
        help="speed limits in m/s (default 0.4,0.6,0.8,1.0)",
    )
    sweep.add_argument("--json", action="store_true")
    sweep.set_defaults(handler=_sweep)

    bench = sub.add_parser("bench", help="throughput of the batch engine and the single path")
    bench.add_argument(
        "--scenarios",
        type=_whole(1, MAX_BENCH_SCENARIOS + 1),
        default=10_000,
        metavar="N",
        help=f"robots in the batch (default 10000, at most {MAX_BENCH_SCENARIOS})",
    )
    bench.add_argument(
        "--steps",
        type=_whole(1, MAX_PERIODS + 1),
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

    add_tune_parser(sub, _add_run_options, _whole)
    add_scenarios_parser(sub)
    return parser


def _spec(args: argparse.Namespace, **fixed: Any) -> Any:
    try:
        return _run_options(args, **fixed).to_run_spec()
    except ValueError as exc:  # a field this engine does not have yet
        raise CliError(_describe_option_error({"msg": str(exc)})) from None


def _read_file(path: str, max_bytes: int) -> bytes:
    """A regular file's bytes, or CliError naming it: a FIFO, a device or a directory is
    refused by its kind, a file over max_bytes by its size, before anything is read."""
    from kb.document import FileRefused, read_regular_file

    try:
        return read_regular_file(path, max_bytes)
    except FileRefused as exc:
        raise CliError(f"{path}: {exc}") from None


def _load_target(scenario: str, seed: int) -> Any:
    """A built-in scenario, or a recorded trajectory read here (a regular file within the
    size limit) and parsed by sim.target."""
    from sim.target import BUILTIN, ScenarioError, parse_trajectory_csv, resolve

    try:
        if scenario in BUILTIN or not (
            scenario.lower().endswith(".csv") or os.path.lexists(scenario)
        ):
            return resolve(scenario, seed)
        raw = _read_file(scenario, MAX_CSV_FILE_BYTES)
        try:
            text = raw.decode("utf-8-sig")
        except UnicodeDecodeError:
            raise CliError(f"{scenario}: not a CSV file (not UTF-8 text)") from None
        return parse_trajectory_csv(text, scenario)  # (CR, LF or CRLF line endings)
    except ScenarioError as exc:
        raise CliError(str(exc)) from None


def _load_inputs(args: argparse.Namespace, options: RunOptions) -> tuple[Any, Any]:
    """The rule table and the target, or a CliError naming the file and the problem."""
    import kb

    try:
        doc = kb.load_document(args.kb) if args.kb else kb.default_document()
    except kb.KnowledgeBaseError as exc:
        raise CliError(str(exc)) from None
    return doc.to_table(), _load_target(options.scenario, options.seed)


def _case(spec: Any, table: Any, target: Any) -> Any:
    from sim.scenarios import build_case

    try:
        case = build_case(spec, table, target)
    except ValueError as exc:
        raise CliError(str(exc)) from None
    try:
        check_periods(case.duration_s, case.dt_s)
    except ValueError as exc:
        where = "--duration" if spec.duration_s is not None else f"{spec.scenario} (its duration)"
        raise CliError(f"{where}: {str(exc).removeprefix('duration_s: ')}") from None
    return case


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


def _checked(metrics: dict[str, Any], label: str) -> tuple[dict[str, Any], str | None]:
    """Metrics fit for JSON; when the run diverged, a `diverged` reason names what."""
    clean, bad = _finite(metrics)
    if not bad:
        return clean, None
    reason = f"{label} diverged: {', '.join(bad)} not finite"
    return {**clean, "diverged": reason}, reason


def _dumps(data: Any) -> str:
    return json.dumps(data, indent=2, allow_nan=False)


TRACE_CHUNK = 2000
"""Control periods recorded and written at a time: a trace's memory does not grow with it."""


def _write_trace(batch: Any, case: Any, path: str) -> None:
    """Run the batch of one to its end, writing one row per control period as it goes:
    the columns of sim.layout.REC_FIELDS, then rule_name (as sim.engine.Trace.write_csv)."""
    from sim import layout
    from sim.engine import write_rows

    names = case.controller.table.rule_names
    try:
        f = open(path, "w", newline="")  # noqa: SIM115  (closed below, errors reported)
    except OSError as exc:
        raise CliError(f"{path}: cannot write the trace: {exc.strerror}") from None
    try:
        with f:
            writer = csv.writer(f)
            writer.writerow([*layout.REC_FIELDS, "rule_name"])
            while not batch.done(0):  # each call stops at the case's end
                write_rows(writer, batch.advance(TRACE_CHUNK, record=True)[0], names)
    except OSError as exc:
        raise CliError(f"{path}: cannot write the trace: {exc.strerror}") from None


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
    lines = ["".ljust(width) + "".join(n.rjust(16) for n in names)]
    for r in METRIC_ROWS:
        cells = "".join(_fmt(_metric(columns[n], r.key), r.unit).rjust(16) for n in names)
        lines.append(r.label.ljust(width) + cells)
    return "\n".join(lines)


def _run(args: argparse.Namespace) -> int:
    from sim.engine import Batch

    options = _run_options(args)
    table, target = _load_inputs(args, options)
    case = _case(_spec(args), table, target)
    batch = Batch([case], parallel=False)
    if args.trace:
        _write_trace(batch, case, args.trace)
    else:
        batch.run()  # the metrics are kept online: memory does not grow with the duration
    metrics, diverged = _checked(batch.metrics()[0].to_dict(), "the run")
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


def comparison_cases(options: RunOptions, table: Any, target: Any) -> list[Any]:
    """The three controllers' cases of one comparison (CONTROLLER_NAMES' order); CliError
    naming the flag when an option does not fit the engine or the scenario."""
    cases = []
    for name in CONTROLLER_NAMES:
        try:
            spec = options.model_copy(update={"controller": name}).to_run_spec()
        except ValueError as exc:  # a field this engine does not have yet
            raise CliError(_describe_option_error({"msg": str(exc)})) from None
        cases.append(_case(spec, table, target))
    return cases


def compare_controllers(
    options: RunOptions, table: Any, target: Any
) -> tuple[dict[str, Any], list[str], list[Any]]:
    """`expertpid compare`: the metrics of each controller (JSON-ready, keyed by name), the
    divergence messages, and the cases run. POST /api/compare calls this too."""
    from sim.engine import Batch

    cases = comparison_cases(options, table, target)
    results: dict[str, Any] = {}
    problems = []
    for name, m in zip(CONTROLLER_NAMES, Batch(cases).run(), strict=True):
        results[name], diverged = _checked(m.to_dict(), name)
        if diverged:
            problems.append(diverged)
    return results, problems, cases


def _compare(args: argparse.Namespace) -> int:
    options = _run_options(args)
    table, target = _load_inputs(args, options)
    results, problems, cases = compare_controllers(options, table, target)
    if args.json:
        print(_dumps(results))
    else:
        print(f"scenario {target.name}, seed {options.seed}, {cases[0].duration_s:g} s")
        print(_table(results))
    for problem in problems:
        print(f"expertpid: {problem}", file=sys.stderr)
    return 1 if problems else 0


def _value_list(text: str, what: str, field: str) -> list[float]:
    """A comma-separated list of values of a RunOptions field, each within its bounds."""
    try:
        values = [float(p) for p in text.split(",")]
    except ValueError:
        raise CliError(f"{what}: {text!r} is not a list of numbers") from None
    if not 1 <= len(values) <= MAX_SWEEP_VALUES:
        raise CliError(f"{what}: 1 to {MAX_SWEEP_VALUES} values (got {len(values)})")
    for v in values:
        try:
            RunOptions.model_validate({field: v})
        except ValidationError as exc:
            reason = _describe_option_error(exc.errors()[0]).partition(": ")[2]
            raise CliError(f"{what}: {v:g} {reason}") from None
    return values


def _sweep(args: argparse.Namespace) -> int:
    from app.sweep import format_sweep, run_sweep

    options = _run_options(args)
    table, target = _load_inputs(args, options)
    scales = _value_list(args.scales, "--scales", "command_scale")
    speeds = _value_list(args.speeds, "--speeds", "speed_max_m_s")
    spec = _spec(args)
    _case(spec, table, target)  # report a bad option before the grid runs
    try:
        rows = run_sweep(spec, table, target, scales, speeds)
    except ValueError as exc:
        raise CliError(str(exc)) from None
    print(_dumps(rows) if args.json else format_sweep(rows))
    return 0


def _bench(args: argparse.Namespace) -> int:
    from app.bench import format_report, run_bench

    report = run_bench(args.scenarios, args.steps, cold_start=args.cold_start)
    print(_dumps(report) if args.json else format_report(report))
    return 0


def _serve(args: argparse.Namespace) -> int:
    from app.server import serve

    return serve(host=args.host, port=args.port, db_url=args.db)


LIST_OPTIONS = tuple(flag_of(f) for f in LIST_FIELDS)


def _join_negative_lists(argv: Sequence[str]) -> list[str]:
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


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(_join_negative_lists(sys.argv[1:] if argv is None else argv))
    try:
        return int(args.handler(args))
    except CliError as exc:
        print(f"expertpid: error: {exc}", file=sys.stderr)
        return 2
    except BrokenPipeError:  # e.g. `expertpid compare | head`
        sys.stderr.close()
        return 0


if __name__ == "__main__":
    sys.exit(main())
