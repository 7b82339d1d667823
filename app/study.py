"""`expertpid study`: every controller and every smoothing on the same cases, in one batch, with
95 % confidence intervals over seeds: "is the expert PID better than what people use instead?"
and "is a cubic the best way to switch gains?", with the numbers.

A study is the grid scenarios x seeds x variants. A variant is a controller, or for a controller
that takes a smoothing (its built spec carries the smoothing asked for: today `expert-smooth`)
one variant per smoothing. The controllers and smoothings are read from sim.params' CONTROLLER
and SMOOTHING choices, so a controller or smoothing added there appears here unchanged.
`app.runs.study` builds every case through the run options and runs them in one batch.

Intervals: Student t over seeds (mean +- t_{0.975, n-1} s / sqrt(n), n the seeds whose run has
the metric; a run that never settled has no time cost). Paired differences against the
reference variant (`expert-smooth` with the default smoothing) on the same (scenario, seed),
with their own t interval: an interval that excludes 0 says the variant is better (lower) or
worse (higher) than the reference on that metric, for those cases.

Work is bounded before anything runs: at most MAX_STUDY_CASES cases and MAX_STUDY_PERIODS
robot-periods (cases x control periods); ParameterError names the flag's field otherwise.
"""

from __future__ import annotations

import csv
import io
import json
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from app.labels import METRIC_ROWS, MetricRow
from sim import params as P
from sim.params import ParameterError

__all__ = [
    "CONFIDENCE",
    "MAX_STUDY_CASES",
    "MAX_STUDY_PERIODS",
    "STUDY_METRICS",
    "Interval",
    "StudyResult",
    "Variant",
    "interval",
    "parse_names",
    "parse_seeds",
    "summarize",
    "t_quantile",
    "write_outputs",
]

MAX_STUDY_CASES = 10_000
"""Runs one study may ask for (scenarios x seeds x variants)."""
MAX_STUDY_PERIODS = 50_000_000
"""Robot-periods one study may ask for (each run's control periods, summed): about a minute
of computing on one core."""
CONFIDENCE = 0.95
_METRIC_KEYS = (
    "average_deviation_m",
    "overshoot_m",
    "steady_state_deviation_m",
    "time_cost_s",
    "max_switch_jump.linear",
    "max_switch_jump.angular",
    "max_control_jump.linear",
    "max_control_jump.angular",
)
STUDY_METRICS: tuple[MetricRow, ...] = tuple(
    next(r for r in METRIC_ROWS if r.key == k) for k in _METRIC_KEYS
)
"""The paper's four metrics, the jump at a rule switch and the largest jump of each command
(lower is better for every one)."""


# --- what to run ------------------------------------------------------------------------------


def parse_seeds(text: str, field: str = "seeds") -> list[int]:
    """ "0-9", "0,3,7", "0-4,10-12": distinct whole seeds in sim.params' SEED bounds, at most
    MAX_STUDY_CASES of them (counted before any list is made); ParameterError(field) else."""
    parts = [p.strip() for p in text.split(",")]
    spans: list[tuple[int, int]] = []
    count = 0
    for part in parts:
        low_text, dash, high_text = part.partition("-")
        try:
            low = int(low_text)
            high = int(high_text) if dash else low
        except ValueError:
            raise ParameterError(
                field, f"{part[:40]!r} is not a seed or a range of seeds (e.g. 0-9 or 0,3,7)"
            ) from None
        for v in (low, high):
            if not P.SEED.contains(v):
                raise ParameterError(field, f"seed {v} is not in {P.SEED.bounds_text()}")
        if high < low:
            raise ParameterError(field, f"{part!r}: a range goes up (write {high}-{low})")
        count += high - low + 1
        if count > MAX_STUDY_CASES:
            raise ParameterError(field, f"more than {MAX_STUDY_CASES:,} seeds")
        spans.append((low, high))
    seeds: list[int] = []
    seen: set[int] = set()
    for low, high in spans:
        for s in range(low, high + 1):
            if s in seen:
                raise ParameterError(field, f"seed {s} is given twice")
            seen.add(s)
            seeds.append(s)
    return seeds


def parse_names(text: str | None, param: P.Param, field: str) -> list[str]:
    """A comma-separated list of distinct choices of `param` (None: all of them, in their
    order); ParameterError(field) naming the first that is not one."""
    if text is None:
        return list(param.choices)
    names = [n.strip() for n in text.split(",")]
    out: list[str] = []
    for n in names:
        if n not in param.choices:
            raise ParameterError(field, f"{n[:40]!r} is not {param.bounds_text()}")
        if n in out:
            raise ParameterError(field, f"{n!r} is given twice")
        out.append(n)
    return out


def parse_scenarios(text: str, field: str = "scenarios") -> list[str]:
    """Distinct, non-empty scenario names (each resolved later, as `run --scenario` does)."""
    names = [n.strip() for n in text.split(",")]
    for n in names:
        if not n:
            raise ParameterError(field, f"{text[:60]!r} has an empty scenario name")
        if names.count(n) > 1:
            raise ParameterError(field, f"{n[:40]!r} is given twice")
    return names


@dataclass(frozen=True)
class Variant:
    """One column of the study: a controller, and the smoothing when the controller takes one
    (None: it takes none)."""

    controller: str
    smoothing: str | None = None

    @property
    def label(self) -> str:
        return self.controller if self.smoothing is None else f"{self.controller}:{self.smoothing}"


REFERENCE = Variant(P.CONTROLLER.default, P.SMOOTHING.default)
"""What the other variants are compared with, pair by pair: the paper's expert-smooth."""


# --- statistics -------------------------------------------------------------------------------


def _betacf(a: float, b: float, x: float) -> float:
    """The continued fraction of the incomplete beta function (modified Lentz)."""
    tiny = 1e-300
    c, d = 1.0, 1.0 - (a + b) * x / (a + 1.0)
    d = 1.0 / (d if abs(d) > tiny else tiny)
    h = d
    for m in range(1, 500):
        m2 = 2 * m
        for num in (
            m * (b - m) * x / ((a + m2 - 1.0) * (a + m2)),
            -(a + m) * (a + b + m) * x / ((a + m2) * (a + m2 + 1.0)),
        ):
            d = 1.0 + num * d
            d = 1.0 / (d if abs(d) > tiny else tiny)
            c = 1.0 + num / c
            c = c if abs(c) > tiny else tiny
            h *= d * c
        if abs(d * c - 1.0) < 1e-15:
            break
    return h


def _betainc(a: float, b: float, x: float) -> float:
    """The regularised incomplete beta function I_x(a, b)."""
    if x <= 0.0:
        return 0.0
    if x >= 1.0:
        return 1.0
    ln = math.lgamma(a + b) - math.lgamma(a) - math.lgamma(b) + a * math.log(x) + b * math.log1p(-x)
    if x < (a + 1.0) / (a + b + 2.0):
        return math.exp(ln) * _betacf(a, b, x) / a
    return 1.0 - math.exp(ln) * _betacf(b, a, 1.0 - x) / b


def _t_cdf(t: float, df: int) -> float:
    tail = 0.5 * _betainc(0.5 * df, 0.5, df / (df + t * t))
    return 1.0 - tail if t >= 0 else tail


def t_quantile(p: float, df: int) -> float:
    """The p-quantile (0.5 < p < 1) of Student's t with df degrees of freedom (bisection on
    its distribution function)."""
    low, high = 0.0, 1.0
    while _t_cdf(high, df) < p:
        high *= 2.0
    for _ in range(200):
        mid = 0.5 * (low + high)
        if _t_cdf(mid, df) < p:
            low = mid
        else:
            high = mid
        if high - low < 1e-13 * high:
            break
    return 0.5 * (low + high)


@dataclass(frozen=True)
class Interval:
    """The mean of n values and its confidence interval [low, high] (None when n < 2: no
    spread to judge by; mean None when n = 0)."""

    mean: float | None
    low: float | None
    high: float | None
    n: int

    def to_dict(self) -> dict[str, Any]:
        return {"mean": self.mean, "low": self.low, "high": self.high, "n": self.n}


def interval(values: Sequence[float], confidence: float = CONFIDENCE) -> Interval:
    """Mean and Student-t interval of the finite values (NaN: the run has no such value)."""
    a = np.asarray(values, dtype=float)
    a = a[np.isfinite(a)]
    n = len(a)
    if n == 0:
        return Interval(None, None, None, 0)
    if np.ptp(a) <= 1e-12 * np.abs(a).max():  # one value, however often, to its last bits
        v = float(a[0])
        return Interval(v, None, None, 1) if n < 2 else Interval(v, v, v, n)
    mean = float(a.mean())
    half = t_quantile(0.5 + confidence / 2.0, n - 1) * float(a.std(ddof=1)) / math.sqrt(n)
    return Interval(mean, mean - half, mean + half, n)


# --- the result -------------------------------------------------------------------------------


def _value(metrics: dict[str, Any], key: str) -> float:
    v: Any = metrics
    for part in key.split("."):
        v = v[part]
    return math.nan if v is None else float(v)


@dataclass(frozen=True)
class StudyResult:
    """Per scenario and variant, per metric: the interval of the metric over seeds and that of
    its paired difference against the reference (None for the reference itself, or when the
    reference is not in the study). `runs`: each run's metrics, in the batch's order."""

    arguments: dict[str, Any]
    scenarios: list[str]
    seeds: list[int]
    variants: list[Variant]
    summary: dict[str, dict[str, dict[str, Interval]]]
    difference: dict[str, dict[str, dict[str, Interval] | None]]
    runs: list[dict[str, Any]] = field(repr=False)
    seed_free: list[str] = field(default_factory=list)
    """Scenarios whose runs do not depend on the seed (no noise and a fixed flight): their
    intervals have no width."""

    @property
    def reference(self) -> Variant | None:
        return REFERENCE if REFERENCE in self.variants else None

    def to_dict(self) -> dict[str, Any]:
        ref = self.reference
        return {
            "arguments": self.arguments,
            "interval": f"{CONFIDENCE:.0%} Student t over seeds",
            "reference": ref.label if ref else None,
            "metrics": [r.key for r in STUDY_METRICS],
            "seed_free": self.seed_free,
            "scenarios": {
                s: {
                    v.label: {
                        "controller": v.controller,
                        "smoothing": v.smoothing,
                        "metrics": {k: i.to_dict() for k, i in self.summary[s][v.label].items()},
                        "difference": _diff_dict(self.difference[s][v.label]),
                    }
                    for v in self.variants
                }
                for s in self.scenarios
            },
            "runs": self.runs,
        }


def _diff_dict(d: dict[str, Interval] | None) -> dict[str, Any] | None:
    return None if d is None else {k: i.to_dict() for k, i in d.items()}


def _difference(a: float, b: float) -> float:
    """a - b, and 0 when they differ only by the rounding of their last bits (the same
    command reached by another order of operations is not "higher")."""
    d = a - b
    return 0.0 if abs(d) <= 1e-12 * max(abs(a), abs(b)) else d


def summarize(arguments: dict[str, Any], scenarios: list[str], seeds: list[int],
              variants: list[Variant], runs: list[dict[str, Any]],
              seed_free: list[str] | None = None) -> StudyResult:  # fmt: skip
    """The intervals of a study's runs (each {"scenario", "seed", "variant", "metrics"})."""
    values: dict[tuple[str, str, str], dict[int, float]] = {}
    for r in runs:
        for row in STUDY_METRICS:
            key = (r["scenario"], r["variant"], row.key)
            values.setdefault(key, {})[r["seed"]] = _value(r["metrics"], row.key)
    ref = REFERENCE if REFERENCE in variants else None
    summary: dict[str, dict[str, dict[str, Interval]]] = {}
    difference: dict[str, dict[str, dict[str, Interval] | None]] = {}
    for s in scenarios:
        summary[s], difference[s] = {}, {}
        for v in variants:
            summary[s][v.label] = {
                row.key: interval([values[(s, v.label, row.key)][seed] for seed in seeds])
                for row in STUDY_METRICS
            }
            if ref is None or v == ref:
                difference[s][v.label] = None
                continue
            difference[s][v.label] = {
                row.key: interval(
                    [
                        _difference(
                            values[(s, v.label, row.key)][seed],
                            values[(s, ref.label, row.key)][seed],
                        )
                        for seed in seeds
                    ]
                )
                for row in STUDY_METRICS
            }
    return StudyResult(arguments, scenarios, seeds, variants, summary, difference, runs,
                       seed_free or [])  # fmt: skip


# --- formatting -------------------------------------------------------------------------------


def _num(v: float | None) -> str:
    return "n/a" if v is None else f"{v:.3g}"


def _cell(i: Interval, seeds: int) -> str:
    if i.mean is None:
        return "n/a"
    text = _num(i.mean)
    if i.low is not None and i.high is not None:
        text += f" ± {_num((i.high - i.low) / 2)}"
    if i.n < seeds:
        text += f" ({i.n}/{seeds})"
    return text


def _diff_cell(i: Interval) -> str:
    if i.mean is None:
        return "n/a"
    if i.mean == 0.0 and i.low == i.high:
        return "0"
    if i.low is None or i.high is None:
        return f"{i.mean:+.3g}"
    mark = ""
    if i.high < 0:
        mark = " **lower**"
    elif i.low > 0:
        mark = " **higher**"
    if i.low == i.high:  # the same run whatever the seed: the difference is exact
        return f"{i.mean:+.3g}{mark}"
    return f"{i.mean:+.3g} [{i.low:+.3g}, {i.high:+.3g}]{mark}"


def _header(row: MetricRow) -> str:
    return f"{row.label} [{row.unit}]" if row.unit else row.label


def format_markdown(result: StudyResult) -> str:
    """The tables: per scenario the mean ± half-width of each metric, then the paired
    differences against the reference (its interval in brackets; **lower**/**higher** where
    it excludes 0)."""
    n = len(result.seeds)
    cols = [_header(r) for r in STUDY_METRICS]
    lines = [
        f"{CONFIDENCE:.0%} Student t intervals over {n} seeds (mean ± half-width; (k/{n}): "
        "only k runs have the value); lower is better for every metric."
    ]
    ref = result.reference
    for s in result.scenarios:
        lines += ["", f"#### {s}" + (" (the seeds give the same run)" if s in result.seed_free
                                       else ""), ""]  # fmt: skip
        lines.append("| variant | " + " | ".join(cols) + " |")
        lines.append("|---|" + "---:|" * len(cols))
        for v in result.variants:
            cells = [_cell(result.summary[s][v.label][r.key], n) for r in STUDY_METRICS]
            lines.append(f"| {v.label} | " + " | ".join(cells) + " |")
        if ref is None or len(result.variants) < 2:
            continue
        lines += ["", f"Paired differences against {ref.label} on {s}, same seeds:", ""]
        lines.append("| variant | " + " | ".join(cols) + " |")
        lines.append("|---|" + "---:|" * len(cols))
        for v in result.variants:
            d = result.difference[s][v.label]
            if d is None:
                continue
            lines.append(
                f"| {v.label} | " + " | ".join(_diff_cell(d[r.key]) for r in STUDY_METRICS) + " |"
            )
    return "\n".join(lines)


def format_csv(result: StudyResult) -> str:
    """One row per scenario, variant and metric: the interval and the paired difference's."""
    out = io.StringIO()
    w = csv.writer(out, lineterminator="\n")
    w.writerow(["scenario", "controller", "smoothing", "metric", "mean", "low", "high", "n",
                "diff_mean", "diff_low", "diff_high", "diff_n"])  # fmt: skip

    def cells(i: Interval | None) -> list[Any]:
        if i is None:
            return ["", "", "", ""]
        return ["" if x is None else repr(x) for x in (i.mean, i.low, i.high)] + [i.n]

    for s in result.scenarios:
        for v in result.variants:
            d = result.difference[s][v.label]
            for r in STUDY_METRICS:
                i = result.summary[s][v.label][r.key]
                w.writerow([s, v.controller, v.smoothing or "", r.key, *cells(i),
                            *cells(d[r.key] if d else None)])  # fmt: skip
    return out.getvalue()


def plot_svg(result: StudyResult, path: Path) -> None:
    """One panel per scenario and metric: each variant's mean with its interval."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.ticker import MaxNLocator

    ncol = 4
    nrow = len(result.scenarios) * math.ceil(len(STUDY_METRICS) / ncol)
    labels = [v.label for v in result.variants]
    height = 0.22 * len(labels) + 1.0
    fig, axes = plt.subplots(nrow, ncol, figsize=(3.3 * ncol + 1.2, height * nrow), squeeze=False)
    panels = [(s, r) for s in result.scenarios for r in STUDY_METRICS]
    ys = np.arange(len(labels))[::-1]
    for ax, (s, r) in zip(axes.reshape(-1), panels, strict=False):
        ints = [result.summary[s][lab][r.key] for lab in labels]
        mean = np.array([np.nan if i.mean is None else i.mean for i in ints])
        low = np.array([np.nan if i.low is None else i.low for i in ints])
        high = np.array([np.nan if i.high is None else i.high for i in ints])
        err = np.vstack([np.nan_to_num(mean - low), np.nan_to_num(high - mean)])
        ax.errorbar(mean, ys, xerr=err, fmt="o", ms=3, capsize=2, lw=1)
        if not np.isfinite(mean).any():
            ax.text(0.5, 0.5, "no run has the value", transform=ax.transAxes, ha="center",
                    fontsize=7, color="grey")  # fmt: skip
        ax.xaxis.set_major_locator(MaxNLocator(4))
        ref = result.reference
        if ref is not None and ref.label in labels:
            ref_mean = mean[labels.index(ref.label)]
            if math.isfinite(ref_mean):
                ax.axvline(ref_mean, color="grey", lw=0.8, ls=":")
        ax.set_yticks(ys)
        ax.set_yticklabels(labels if ax in axes[:, 0] else [], fontsize=7)
        ax.set_title(f"{s}: {_header(r)}", fontsize=8)
        ax.tick_params(axis="x", labelsize=7)
        ax.grid(axis="x", lw=0.3)
    for ax in axes.reshape(-1)[len(panels) :]:
        ax.set_visible(False)
    n = len(result.seeds)
    fig.suptitle(f"means and {CONFIDENCE:.0%} t intervals over {n} seeds (lower is better)",
                 fontsize=9)  # fmt: skip
    fig.tight_layout()
    # No date in the file, ids from a fixed salt (the same study writes the same bytes), and
    # text kept as text (searchable, and smaller than glyph outlines).
    with matplotlib.rc_context({"svg.hashsalt": "expertpid-study", "svg.fonttype": "none"}):
        fig.savefig(path, format="svg", metadata={"Date": None})
    plt.close(fig)


OUTPUT_FILES = ("study.md", "study.csv", "study.json", "study.svg")


def write_outputs(result: StudyResult, out_dir: Path) -> list[Path]:
    """study.md, study.csv, study.json and study.svg in out_dir (created); OSError as raised."""
    out_dir.mkdir(parents=True, exist_ok=True)
    paths = [out_dir / name for name in OUTPUT_FILES]
    paths[0].write_text(format_markdown(result) + "\n")
    paths[1].write_text(format_csv(result))
    paths[2].write_text(json.dumps(result.to_dict(), indent=1, allow_nan=False) + "\n")
    plot_svg(result, paths[3])
    return paths
