"""The names a person reads for the lab's figures, defined once: the command line's tables,
the page's Compare and Sweep and the reports all take their rows from here.

Each row is a metric of `sim.metrics.Metrics.to_dict()` (a dotted key for the nested ones),
its label, its unit and the anchor of its definition in docs/metrics.md.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

__all__ = ["METRIC_ROWS", "MetricRow"]


@dataclass(frozen=True)
class MetricRow:
    key: str  # dotted path into a metrics object, e.g. "max_switch_jump.linear"
    label: str
    unit: str  # "" for command units and counts
    doc: str  # docs page and anchor of the definition, e.g. "metrics#average_deviation_m"

    def to_dict(self) -> dict[str, str]:
        return asdict(self)


def _row(key: str, label: str, unit: str) -> MetricRow:
    return MetricRow(key, label, unit, f"metrics#{key.split('.')[0]}")


METRIC_ROWS: tuple[MetricRow, ...] = (
    _row("average_deviation_m", "historical average deviation", "m"),
    _row("overshoot_m", "overshoot", "m"),
    _row("steady_state_deviation_m", "steady-state deviation", "m"),
    _row("time_cost_s", "time cost", "s"),
    _row("max_control_jump.linear", "max control jump, linear", ""),
    _row("max_control_jump.angular", "max control jump, angular", ""),
    _row("max_switch_jump.linear", "max jump at a switch, linear", ""),
    _row("max_switch_jump.angular", "max jump at a switch, angular", ""),
    _row("rule_switches", "rule switches", ""),
    _row("peak_deviation_m", "peak deviation", "m"),
    _row("final_distance_m", "final distance", "m"),
    _row("path_length_m", "path length", "m"),
)
"""The metrics in the order and with the labels of `expertpid compare`'s table."""
