"""`expertpid check --kb FILE|ID`: the checks of a knowledge base (kb.check) in plain words,
or as JSON (--json, the same report GET /api/kbs/{id}/check returns). Exit 0 whatever the
findings (warnings never refuse a knowledge base), 2 for an invalid document or option."""

from __future__ import annotations

import argparse
import json
from typing import Any

from app.flags import CliError, add_run_options, run_options
from app.kb_source import open_source

CHECK_FIELDS = ("controller", "smoothing", "distance_band_m", "angle_band_deg", "window_s",
                "dt_s", "command_scale", "speed_max_m_s", "turn_rate_max_rad_s",
                "pose_noise_m", "yaw_noise_deg", "latency_s")  # fmt: skip
"""The run options a check reads (the others do not change a finding)."""


def add_parser(sub: Any) -> None:
    from app.options import RunOptions
    from kb.check import DEFAULT_JUMP_FRACTION

    p = sub.add_parser(
        "check",
        help="check a knowledge base: stability per cell, switch jumps, chattering risk",
        description="Each cell's linearised closed loop (python-control), the predicted "
        "command jump at each boundary against the smoothing in force, chattering risk, "
        "monotonicity and inferred cells, for the run the flags set up. Exit 0 with "
        "warnings; 2 for an invalid document.",
    )
    add_run_options(p, exclude=tuple(f for f in RunOptions.model_fields if f not in CHECK_FIELDS))
    for action in p._actions:
        if action.dest == "kb":
            action.metavar = "FILE.json|ID"
            action.help = (
                "knowledge-base file, or the id of one in the library (--db); default: Table 1"
            )
    p.add_argument("--db", metavar="URL", help="the library's database (with --kb ID)")
    p.add_argument(
        "--jump-fraction", type=float, default=DEFAULT_JUMP_FRACTION, metavar="F",
        help="name a boundary whose predicted jump exceeds this share of the channel's "
        f"output limit (default {DEFAULT_JUMP_FRACTION:g})",
    )  # fmt: skip
    p.add_argument("--json", action="store_true", help="print the report as JSON")
    p.set_defaults(handler=run_command)


def format_report(report: Any) -> str:
    counts = report.counts()
    lines = [
        f"{report.name}: {counts['error']} error(s), {counts['warning']} warning(s), "
        f"{counts['info']} note(s); switching: {report.switching}",
        f"model: {report.model}",
        "",
        f"{'cell':<20}{'channel':<9}{'stable':<8}{'GM':>8}{'PM deg':>8}{'settle s':>10}"
        f"{'damping':>9}  slowest pole",
    ]
    for c in report.cells:
        for loop in (c.angular, c.linear):
            pole = loop.poles[0] if loop.poles else None
            lines.append(
                f"{c.name[:19]:<20}{loop.channel:<9}{'yes' if loop.stable else 'NO':<8}"
                f"{_num(loop.gain_margin):>8}{_num(loop.phase_margin_deg):>8}"
                f"{_num(loop.settling_time_s):>10}{_num(loop.least_damping):>9}  "
                + (f"|z| {pole.magnitude:.4g}" if pole else "-")
            )
    lines.append("")
    for f in report.findings:
        lines.append(f"{f.severity.upper()}: {f.where}: {f.message}")
        lines.append(f"  what to do: {f.advice}")
    return "\n".join(lines)


def _num(v: float | None) -> str:
    return "inf" if v is None else f"{v:.3g}"


def run_command(args: argparse.Namespace) -> int:
    from kb.check import CheckSettings, check_document

    if not (0.0 < args.jump_fraction <= 2.0):
        raise CliError(f"--jump-fraction: {args.jump_fraction:g} must be in (0, 2]")
    options = run_options(args)
    doc = open_source(args, CliError).document
    settings = CheckSettings.from_spec(options.to_run_spec(), jump_fraction=args.jump_fraction)
    report = check_document(doc, settings)
    if args.json:
        print(json.dumps(report.model_dump(mode="json"), indent=2, allow_nan=False))
    else:
        print(format_report(report))
    return 0
