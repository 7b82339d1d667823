"""The `expertpid` command line: run, compare, bench (the simulation) and serve (the web app).

Every user error (a bad argument, a bad scenario or knowledge-base file) ends with one message
on stderr and exit status 2, never a traceback.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from collections.abc import Sequence
from dataclasses import replace
from typing import Any

from sim.controllers import CONTROLLER_NAMES, SMOOTHING_MODES


class CliError(Exception):
    """A user error: printed as one message, exit status 2."""


def _floats(text: str, n: int, what: str) -> tuple[float, ...]:
    parts = text.split(",")
    if len(parts) != n:
        raise argparse.ArgumentTypeError(f"{what}: expected {n} comma-separated numbers")
    try:
        values = tuple(float(p) for p in parts)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{what}: {text!r} is not {n} numbers") from None
    if not all(math.isfinite(v) for v in values):
        raise argparse.ArgumentTypeError(f"{what}: numbers must be finite")
    return values


def _gains(text: str) -> tuple[float, ...]:
    values = _floats(text, 6, "--pid-gains")
    if not all(0.0 <= v <= 100.0 for v in values):
        raise argparse.ArgumentTypeError("--pid-gains: each gain must be in [0, 100]")
    return values


def _finite(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not math.isfinite(v):
        raise argparse.ArgumentTypeError(f"{text!r} is not a finite number")
    return v


def _positive(text: str) -> float:
    v = _finite(text)
    if v <= 0.0:
        raise argparse.ArgumentTypeError(f"{text!r} must be > 0")
    return v


def _non_negative(text: str) -> float:
    v = _finite(text)
    if v < 0.0:
        raise argparse.ArgumentTypeError(f"{text!r} must be >= 0")
    return v


def _whole(low: int, high: int | None = None) -> Any:
    """An argparse type for a whole number in [low, high)."""

    def parse(text: str) -> int:
        try:
            v = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not a whole number") from None
        if v < low or (high is not None and v >= high):
            bound = f"must be >= {low}" if high is None else f"must be in [{low}, {high})"
            raise argparse.ArgumentTypeError(f"{text!r} {bound}")
        return v

    return parse


_count = _whole(1)
_seed = _whole(0, 2**63)


def _add_scenario_options(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("scenario")
    g.add_argument(
        "--scenario",
        default="rear",
        metavar="NAME|FILE.csv",
        help="rear (default), random, line, circle, lateral, or a CSV trajectory "
        "with the header t,x,y[,z] in seconds and metres",
    )
    g.add_argument("--kb", metavar="FILE.json", help="knowledge base (default: Table 1)")
    g.add_argument(
        "--start",
        type=lambda s: _floats(s, 3, "--start"),
        default=(0.0, 0.0, 0.0),
        metavar="X,Y,YAW_DEG",
        help="UGV start pose (default 0,0,0)",
    )
    g.add_argument(
        "--offset",
        type=lambda s: _floats(s, 2, "--offset"),
        default=(0.0, 0.0),
        metavar="DX,DY",
        help="formation offset from the UAV, world frame [m]",
    )
    g.add_argument(
        "--duration",
        type=_positive,
        metavar="S",
        help="simulated seconds (default 20; a CSV runs to its last time stamp)",
    )
    g.add_argument("--seed", type=_seed, default=0, help="seed of random scenarios and noise")
    g.add_argument(
        "--dt", type=_positive, default=0.02, metavar="S", help="control period (default 0.02 s)"
    )
    c = p.add_argument_group("controller")
    c.add_argument(
        "--smoothing",
        choices=SMOOTHING_MODES,
        default="error",
        help="expert-smooth: cubic in the error domain (default) or in time",
    )
    c.add_argument(
        "--distance-band",
        type=_non_negative,
        default=1.0,
        metavar="M",
        help="error-domain band width around each e_l threshold (default 1 m)",
    )
    c.add_argument(
        "--angle-band",
        type=_non_negative,
        default=20.0,
        metavar="DEG",
        help="error-domain band width around each |e_a| threshold (default 20 deg)",
    )
    c.add_argument(
        "--window",
        type=_positive,
        default=0.5,
        metavar="S",
        help="time-domain smoothing window (default 0.5 s)",
    )
    c.add_argument(
        "--pid-gains",
        type=_gains,
        metavar="KPA,KIA,KDA,KPL,KIL,KDL",
        help="gains of the traditional PID (default 0.3,0.1,0.08,0.2,0,0)",
    )
    v = p.add_argument_group("vehicle and platform")
    v.add_argument(
        "--command-scale",
        type=_positive,
        metavar="K",
        help="driver scale: m/s per unit of u_linear, rad/s per unit of u_angular (default 4)",
    )
    v.add_argument(
        "--speed-max",
        type=_positive,
        metavar="M_S",
        help="driver's linear speed limit (default 0.8 m/s)",
    )
    v.add_argument(
        "--turn-rate-max",
        type=_positive,
        metavar="RAD_S",
        help="driver's turn-rate limit (default 3 rad/s)",
    )
    v.add_argument(
        "--pose-noise",
        type=_non_negative,
        default=0.0,
        metavar="M",
        help="motion-capture position noise, std (default 0)",
    )
    v.add_argument(
        "--yaw-noise",
        type=_non_negative,
        default=0.0,
        metavar="DEG",
        help="motion-capture yaw noise, std (default 0)",
    )
    v.add_argument(
        "--mocap-rate",
        type=_positive,
        metavar="HZ",
        help="motion-capture rate (default: every control period)",
    )
    v.add_argument(
        "--latency",
        type=_non_negative,
        default=0.0,
        metavar="S",
        help="command latency (default 0)",
    )
    v.add_argument(
        "--floor-noise",
        type=_non_negative,
        default=0.0,
        metavar="STD",
        help="floor unevenness: relative std of wheel ground speed (default 0)",
    )
    m = p.add_argument_group("metrics")
    m.add_argument(
        "--tolerance",
        type=_positive,
        default=0.1,
        metavar="M",
        help="settling tolerance of the time cost (default 0.1 m)",
    )
    m.add_argument(
        "--steady-window",
        type=_positive,
        default=2.0,
        metavar="S",
        help="steady-state window at the end of the run (default 2 s)",
    )


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="expertpid",
        description="UGV tracking a UAV with an expert PID whose gains come from a knowledge base.",
    )
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    serve = sub.add_parser("serve", help="start the web app (REST API, knowledge-base library)")
    serve.add_argument("--host", default=None, help="interface to bind (default 127.0.0.1)")
    serve.add_argument("--port", type=int, default=None, help="port (default 8000)")
    serve.add_argument(
        "--db",
        default=None,
        metavar="URL",
        help="database URL in SQLAlchemy form (default: SQLite in the data dir)",
    )
    serve.set_defaults(handler=_serve)

    run = sub.add_parser("run", help="simulate one controller on a scenario, print its metrics")
    _add_scenario_options(run)
    run.add_argument(
        "--controller",
        choices=CONTROLLER_NAMES,
        default="expert-smooth",
        help="default expert-smooth",
    )
    run.add_argument("--trace", metavar="FILE.csv", help="write one row per control period")
    run.add_argument("--json", action="store_true", help="print the metrics as JSON")
    run.set_defaults(handler=_run)

    compare = sub.add_parser("compare", help="the three controllers on one scenario (Table 2)")
    _add_scenario_options(compare)
    compare.add_argument("--json", action="store_true", help="print the comparison as JSON")
    compare.set_defaults(handler=_compare)

    sweep = sub.add_parser(
        "sweep",
        help="where the paper's direction holds: a grid of the command scale and the speed limit",
    )
    _add_scenario_options(sweep)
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
    bench.add_argument("--scenarios", type=_count, default=10_000, metavar="N")
    bench.add_argument("--steps", type=_count, default=3_000, metavar="S")
    bench.add_argument("--json", action="store_true")
    bench.set_defaults(handler=_bench)
    return parser


def _spec(args: argparse.Namespace, controller: str = "expert-smooth") -> Any:
    from sim.engine import NoiseParams
    from sim.metrics import MetricParams
    from sim.scenarios import RunSpec
    from sim.vehicle import VehicleParams

    vehicle = VehicleParams()
    for opt, name in (
        ("command_scale", "command_scale"),
        ("speed_max", "speed_max_m_s"),
        ("turn_rate_max", "turn_rate_max_rad_s"),
    ):
        if getattr(args, opt) is not None:
            vehicle = replace(vehicle, **{name: getattr(args, opt)})
    kw: dict[str, Any] = {}
    if args.pid_gains is not None:
        kw["pid_gains"] = args.pid_gains
    return RunSpec(
        scenario=args.scenario, controller=controller, seed=args.seed,
        duration_s=args.duration, start=args.start, formation_offset_m=args.offset,
        dt_s=args.dt, smoothing=args.smoothing, distance_band_m=args.distance_band,
        angle_band_deg=args.angle_band, window_s=args.window, vehicle=vehicle,
        noise=NoiseParams(pose_std_m=args.pose_noise, yaw_std_deg=args.yaw_noise,
                          measurement_rate_hz=args.mocap_rate, latency_s=args.latency,
                          floor_std=args.floor_noise),
        metrics=MetricParams(tolerance_m=args.tolerance, steady_window_s=args.steady_window),
        **kw,
    )  # fmt: skip


def _load_inputs(args: argparse.Namespace) -> tuple[Any, Any]:
    """The rule table and the target, or a CliError naming the file and the problem."""
    import kb
    from sim.target import ScenarioError, resolve

    try:
        doc = kb.load_document(args.kb) if args.kb else kb.default_document()
    except kb.KnowledgeBaseError as exc:
        raise CliError(str(exc)) from None
    try:
        target = resolve(args.scenario, args.seed)
    except ScenarioError as exc:
        raise CliError(str(exc)) from None
    return doc.to_table(), target


def _case(spec: Any, table: Any, target: Any) -> Any:
    from sim.scenarios import build_case

    try:
        return build_case(spec, table, target)
    except ValueError as exc:
        raise CliError(str(exc)) from None


METRIC_ROWS = (
    ("historical average deviation", "average_deviation_m", "m"),
    ("overshoot", "overshoot_m", "m"),
    ("steady-state deviation", "steady_state_deviation_m", "m"),
    ("time cost", "time_cost_s", "s"),
    ("max control jump, linear", "max_control_jump.linear", ""),
    ("max control jump, angular", "max_control_jump.angular", ""),
    ("rule switches", "rule_switches", ""),
    ("peak deviation", "peak_deviation_m", "m"),
    ("final distance", "final_distance_m", "m"),
    ("path length", "path_length_m", "m"),
)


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
    width = max(len(r[0]) for r in METRIC_ROWS)
    lines = ["".ljust(width) + "".join(n.rjust(16) for n in names)]
    for label, key, unit in METRIC_ROWS:
        cells = "".join(_fmt(_metric(columns[n], key), unit).rjust(16) for n in names)
        lines.append(label.ljust(width) + cells)
    return "\n".join(lines)


def _run(args: argparse.Namespace) -> int:
    from sim.engine import simulate

    table, target = _load_inputs(args)
    case = _case(_spec(args, args.controller), table, target)
    result = simulate(case)
    if args.trace:
        try:
            result.trace.write_csv(args.trace)
        except OSError as exc:
            raise CliError(f"{args.trace}: cannot write the trace: {exc.strerror}") from None
    metrics = result.metrics.to_dict()
    if args.json:
        print(json.dumps(metrics, indent=2))
    else:
        print(
            f"scenario {target.name}, controller {args.controller}, "
            f"{case.duration_s:g} s at {1 / case.dt_s:g} Hz"
        )
        print(_table({args.controller: metrics}))
    return 0


def _compare(args: argparse.Namespace) -> int:
    from sim.engine import Batch

    table, target = _load_inputs(args)
    cases = [_case(_spec(args, name), table, target) for name in CONTROLLER_NAMES]
    results = {n: m.to_dict() for n, m in zip(CONTROLLER_NAMES, Batch(cases).run(), strict=True)}
    if args.json:
        print(json.dumps(results, indent=2))
    else:
        print(f"scenario {target.name}, seed {args.seed}, {cases[0].duration_s:g} s")
        print(_table(results))
    return 0


def _positive_list(text: str, what: str) -> list[float]:
    try:
        values = [float(p) for p in text.split(",")]
    except ValueError:
        raise CliError(f"{what}: {text!r} is not a list of numbers") from None
    if not values or not all(math.isfinite(v) and v > 0.0 for v in values):
        raise CliError(f"{what}: values must be finite and > 0")
    return values


def _sweep(args: argparse.Namespace) -> int:
    from app.sweep import format_sweep, run_sweep

    table, target = _load_inputs(args)
    scales = _positive_list(args.scales, "--scales")
    speeds = _positive_list(args.speeds, "--speeds")
    spec = _spec(args)
    _case(spec, table, target)  # report a bad option before the grid runs
    try:
        rows = run_sweep(spec, table, target, scales, speeds)
    except ValueError as exc:
        raise CliError(str(exc)) from None
    print(json.dumps(rows, indent=2) if args.json else format_sweep(rows))
    return 0


def _bench(args: argparse.Namespace) -> int:
    from app.bench import format_report, run_bench

    report = run_bench(args.scenarios, args.steps)
    print(json.dumps(report, indent=2) if args.json else format_report(report))
    return 0


def _serve(args: argparse.Namespace) -> int:
    from app.server import serve

    return serve(host=args.host, port=args.port, db_url=args.db)


LIST_OPTIONS = ("--start", "--offset", "--pid-gains")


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
