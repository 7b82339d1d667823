"""The report of an acquisition (`--report DIR`, and a job's report over REST): README.md and
PNG plots (matplotlib, Agg).

- what was searched: the splits, the objective, its aggregate, the limits, each search (the
  PID, the table from Table 1, the table from the tuned PID) and which one was kept;
- per split and per family, each term for Table 1, the tuned table, the plain PID and the
  tuned PID (app.tune.check: flown again from the gains, not copied from the searches);
- the issue's targets on the test families, and the tuned table against the tuned PID with
  a paired bootstrap interval over the test cases, whichever way it comes out;
- the learning curves (training and validation), trajectories of a few cases, the tuned
  table as the page's grid (a heat map of each gain), the gains changed; the timing.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np

from app.tune.check import Check, Group, result_heatmap
from app.tune.fair import Acquired
from app.tune.objective import TERMS
from app.tune.search import TERM_LABELS, TuneResult, search_cases, tuned_table
from sim.engine import simulate
from sim.expert import GAIN_NAMES, RuleTable

__all__ = ["REPORT_FILES", "write_report"]

UNITS = {"average": "m", "overshoot": "m", "steady": "m", "time": "s", "jump": "", "control": ""}
TRAJECTORY_SCENARIOS = 3
REPORT_FILES = ("convergence.png", "trajectories.png", "gains.png")
SEARCH_LABELS = {"pid": "PID", "table": "table from Table 1", "pid-table": "table from the PID"}


def _fmt(v: float | None, unit: str = "") -> str:
    if v is None or not math.isfinite(v):
        return "n/a"
    return f"{v:.4g} {unit}".rstrip()


def _group_table(g: Group, controllers: tuple[str, ...]) -> list[str]:
    head = "| family | controller | " + " | ".join(TERM_LABELS[t] for t in TERMS)
    lines = [head + " | objective |", "|---" * (len(TERMS) + 3) + "|"]
    for fam in [*g.families, None]:
        for k, c in enumerate(controllers):
            name = ("**all**" if fam is None else f"{fam}") if k == 0 else ""
            cells = " | ".join(_fmt(float(v), UNITS[t])
                               for t, v in zip(TERMS, g.means(c, fam), strict=True))  # fmt: skip
            lines.append(f"| {name} | {c} | {cells} | {_fmt(g.objective(c, fam))} |")
    return lines


def _searches(acq: Acquired) -> list[str]:
    lines = [
        "| search | started from | training objective (start -> result) | validation "
        "objective (start -> result) | keeps the limits | evaluations | stopped |",
        "|---|---|---|---|---|---|---|",
    ]
    for key, r in (("pid", acq.pid), ("table", acq.from_reference), ("pid-table", acq.from_pid)):
        if r is None:
            continue
        chosen = " (**kept**)" if r is acq.chosen and key != "pid" else ""
        val = (f"{_fmt(r.start_validation_objective)} -> {_fmt(r.validation_objective)}"
               if r.validation_objective is not None else "-")  # fmt: skip
        feas = "-" if r.feasible is None else ("yes" if r.feasible else "**no**")
        lines.append(
            f"| {SEARCH_LABELS[key]}{chosen} | {r.start_label} | {_fmt(r.start_objective)} -> "
            f"{_fmt(r.objective)} | {val} | {feas} | {r.evaluations} + "
            f"{r.validation_evaluations} validated | {r.stop_reason} |"
        )
    return lines


def _targets(chk: Check) -> list[str]:
    t = chk.targets
    if t is None:
        return []
    lines = ["## The targets on the test cases", ""]
    if t["no_metric_worse"]:
        pct = t["no_metric_worse_than_pct"]
        lines.append(f"- No metric of the paper on any test family is more than {pct:g} % "
                     "worse than Table 1's: **met**.")  # fmt: skip
    else:
        lines.append(f"- Metrics more than {t['no_metric_worse_than_pct']:g} % worse than "
                     "Table 1's: **not met**:")  # fmt: skip
        for w in t["worse"]:
            lines.append(f"  - {w['family']}, {TERM_LABELS[w['term']]}: {_fmt(w['tuned'])} "
                         f"against {_fmt(w['table1'])} ({_fmt(w['pct'])} % worse)")  # fmt: skip
    word = "**met**" if t["objective_better"] else "**not met**"
    lines.append(f"- The objective on average over the test cases: {_fmt(t['objective_tuned'])} "
                 f"against Table 1's {_fmt(t['objective_table1'])}: {word}.")  # fmt: skip
    ratios = ", ".join(f"{j['family']} {_fmt(j['ratio'])}x"
                       for j in t["control_jump_ratio_by_family"])  # fmt: skip
    word = "**met**" if t["control_jump_ok"] else "**not met**"
    lines.append(
        f"- The largest control jump at most {t['control_jump_multiple']:g}x Table 1's: "
        f"{word} (family means: {ratios}; the largest over every test case "
        f"{_fmt(t['largest_control_jump_tuned'])} against "
        f"{_fmt(t['largest_control_jump_table1'])})."
    )
    b = chk.bootstrap
    if b is not None:
        lines += ["", "## The tuned table against the tuned PID", ""]
        if b["mean"] is None:
            lines.append(f"Not comparable: {b['verdict']}.")
        else:
            lines.append(
                f"Over the {b['cases']} test cases, the mean per-case score of the tuned table "
                f"minus the tuned PID's is {b['mean']:+.4f} (negative: the table is better), "
                f"{b['level'] * 100:g} % paired bootstrap interval [{b['low']:+.4f}, "
                f"{b['high']:+.4f}] ({b['resamples']} resamples of each family's seeds); the "
                f"table was better in {b['share_a_better'] * 100:.1f} % of the resamples. "
                f"Verdict: **{b['verdict']}**."
            )
            lines.append("")
            lines.append(
                "The PID scores 0 on the switch jump (it has no rules to switch), so a table "
                "that flies exactly like it scores a little worse on that term; the paper's "
                "four metrics and the control jump are measured alike."
            )
    return [*lines, ""]


def _plot_convergence(path: Path, runs: dict[str, TuneResult]) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4))
    for label, r in runs.items():
        if not r.curve:
            continue
        ev = [p["evaluations"] for p in r.curve]
        train = [p["train_best"] for p in r.curve]
        (line,) = ax.plot(ev, train, label=f"{label}: training (best so far)")
        if r.validation_labels:
            val = [p["validation"] for p in r.curve]
            ax.plot(ev, val, "--", color=line.get_color(), label=f"{label}: validation (chosen)")
    ax.axhline(1.0, color="grey", lw=0.8, ls=":", label="Table 1, expert-smooth")
    ax.set_xlabel("candidate evaluations")
    ax.set_ylabel("objective (1 = Table 1)")
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _plot_trajectories(path: Path, start: RuleTable, acq: Acquired) -> list[str]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    result = acq.chosen
    spec = result.spec
    names = list(spec.test[:TRAJECTORY_SCENARIOS] or spec.scenarios[:TRAJECTORY_SCENARIOS])
    seed = (spec.test_seeds or spec.train_seeds)[0]
    fig, axes = plt.subplots(1, len(names), figsize=(4.5 * len(names), 4.2), squeeze=False)
    flown: list[tuple[str, RuleTable, str]] = [("Table 1", start, "expert-smooth")]
    if spec.controller == "pid":
        flown.append(("tuned PID", RuleTable.single_rule(tuple(result.gains[0, 0])), "pid"))
    else:
        flown.append(("tuned table", tuned_table(start, result), "expert-smooth"))
        if acq.pid is not None:
            flown.append(("tuned PID", RuleTable.single_rule(tuple(acq.pid.gains[0, 0])), "pid"))
    for ax, name in zip(axes[0], names, strict=True):
        for k, (label, tbl, ctl) in enumerate(flown):
            pid = [float(g) for g in tbl.gains[0, 0]] if ctl == "pid" else None
            cases, _ = search_cases(spec, tbl, ctl, [name], [seed], pid_gains=pid)
            tr = simulate(cases[0]).trace.columns
            if k == 0:
                ax.plot(tr["target_x"], tr["target_y"], "k--", lw=1, label="UAV (reference)")
            ax.plot(tr["x"], tr["y"], lw=1.3, label=f"UGV, {label}")
        ax.set_title(f"{name}, seed {seed}")
        ax.set_aspect("equal", adjustable="datalim")
        ax.set_xlabel("x [m]")
        ax.set_ylabel("y [m]")
        ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return [f"{n}, seed {seed}" for n in names]


def _plot_gains(path: Path, heat: dict[str, Any]) -> None:
    """One heat map per gain, laid out as the page's grid (rows: distance, columns: angle)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows, cols = heat["rows"], heat["cols"]
    fig, axes = plt.subplots(2, 3, figsize=(3.2 * 3 + 1, (0.5 * len(rows) + 1.6) * 2),
                             squeeze=False)  # fmt: skip
    for ax, name in zip(axes.reshape(-1), GAIN_NAMES, strict=True):
        grid = np.array(heat["tuned"][name])
        im = ax.imshow(grid, cmap="viridis", aspect="auto")
        ax.set_xticks(range(len(cols)), cols, fontsize=6, rotation=20)
        ax.set_yticks(range(len(rows)), rows, fontsize=6)
        start = np.array(heat["start"][name]) if "start" in heat else None
        for i in range(grid.shape[0]):
            for j in range(grid.shape[1]):
                text = f"{grid[i, j]:.3g}"
                if start is not None:
                    text += f"\n({start[i, j]:.3g})"
                ax.text(j, i, text, ha="center", va="center", fontsize=6, color="w")
        ax.set_title(name, fontsize=9)
        fig.colorbar(im, ax=ax, shrink=0.8)
    fig.suptitle("tuned gains per cell (Table 1's in brackets); rows e_l, columns |e_a|",
                 fontsize=9)  # fmt: skip
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _gain_rows(result: TuneResult, rule_names: tuple[str, ...]) -> list[str]:
    lines = ["| rule | gain | start | tuned |", "|---|---|---|---|"]
    before = result.start_gains.reshape(-1, 6)
    after = result.gains.reshape(-1, 6)
    for i in range(len(before)):
        for j in range(6):
            if before[i, j] != after[i, j]:
                lines.append(
                    f"| {rule_names[i]} | {GAIN_NAMES[j]} | {before[i, j]:.4g} | "
                    f"{after[i, j]:.4g} |"
                )
    return lines


def _timing(label: str, r: TuneResult) -> str:
    cps = r.evaluations / r.wall_s if r.wall_s else 0.0
    rps = r.robot_steps / r.wall_s if r.wall_s else 0.0
    return (
        f"| {label} | {r.evaluations} + {r.validation_evaluations} | {r.generations} x "
        f"{r.popsize} | {r.wall_s:.2f} s | {r.optimiser_share * 100:.1f} % | {cps:.0f} | "
        f"{rps:.3g} | {r.stop_reason} |"
    )


def write_report(directory: str | Path, start_doc: Any, acq: Acquired, chk: Check) -> Path:
    """Write DIR/README.md and its PNGs; returns the Markdown file's path."""
    out = Path(directory)
    out.mkdir(parents=True, exist_ok=True)
    start = start_doc.to_table()
    result = acq.chosen
    spec = result.spec
    base = spec.base
    md = [f"# Tuning report: {start_doc.name}", ""]
    split_text = [f"training {', '.join(spec.scenarios)} x seeds 0..{spec.seeds - 1} "
                  f"({len(result.labels)} cases)"]  # fmt: skip
    if spec.validation:
        split_text.append(f"validation {', '.join(spec.validation)} x seeds "
                          f"{_seeds_text(spec.validation_seeds)} "
                          f"({len(result.validation_labels)} cases)")  # fmt: skip
    if spec.test:
        split_text.append(f"test {', '.join(spec.test)} x seeds {_seeds_text(spec.test_seeds)}")
    md += [
        f"Cases of {base.duration_s or 20:g} s at {1 / base.dt_s:g} Hz"
        + (" with platform noise drawn per case" if spec.platform_noise else "")
        + ": "
        + "; ".join(split_text)
        + ". "
        f"CMA-ES (cma), seed {spec.seed}, budget {spec.budget} evaluations per search, sigma0 "
        f"{spec.sigma0:g}, {spec.mode}. Objective weights {spec.weights.text()}, aggregated as "
        f"{spec.aggregate.text()} (1 = Table 1 with expert-smooth on the same cases). "
        + ("Do no harm: " + spec.harm.text() + ". " if spec.harm else "")
        + (f"Smoothness penalty {spec.smoothness:g}. " if spec.smoothness else "")
        + (
            f"Early stopping after {spec.patience} generations without a better validation "
            "objective. "
            if spec.patience
            else ""
        )
        + f"The result is chosen on {result.selected_by}.",
        "",
        "## The searches",
        "",
        *_searches(acq),
        "",
        f"Kept: the table started from {acq.chosen_start}."
        if spec.controller != "pid"
        else "Kept: the tuned PID.",
        "",
    ]
    for g in chk.groups:
        left = f" (left out of training and validation: {', '.join(g.left_out)})" if (
            g.left_out) else ""  # fmt: skip
        md += [f"## {g.title.capitalize()}: {len(g.labels)} cases{left}", ""]
        md += [*_group_table(g, chk.controllers), ""]
    md += _targets(chk)
    searches = (("pid", acq.pid), ("table", acq.from_reference), ("pid-table", acq.from_pid))
    runs = {SEARCH_LABELS[k]: r for k, r in searches if r is not None}
    _plot_convergence(out / "convergence.png", runs)
    md += ["## Learning curves", "", "![learning curves](convergence.png)", ""]
    names = _plot_trajectories(out / "trajectories.png", start, acq)
    md += [f"## Trajectories ({'; '.join(names)})", "", "![trajectories](trajectories.png)", ""]
    heat = result_heatmap(start, acq)
    _plot_gains(out / "gains.png", heat)
    rule_names = start.rule_names if spec.controller != "pid" else ("fixed",)
    md += ["## The tuned table, gain by gain", "", "![gains](gains.png)", "",
           *_gain_rows(result, rule_names)]  # fmt: skip
    if spec.mode == "gains+thresholds":
        d0, a0 = result.start_thresholds
        d1, a1 = result.thresholds
        md += [
            "",
            f"Distance thresholds: {np.round(d0, 3).tolist()} -> {np.round(d1, 3).tolist()} m; "
            f"angle thresholds: {np.round(np.degrees(a0), 2).tolist()} -> "
            f"{np.round(np.degrees(a1), 2).tolist()} deg.",
        ]
    md += [
        "",
        "## Timing",
        "",
        "| search | evaluations (+ validated) | generations x popsize | wall | optimiser's "
        "share | candidates/s | robot-steps/s | stopped |",
        "|---|---|---|---|---|---|---|---|",
    ]
    md += [_timing(label, r) for label, r in runs.items()]
    path = out / "README.md"
    path.write_text("\n".join(md) + "\n", encoding="utf-8")
    return path


def _seeds_text(seeds: tuple[int, ...]) -> str:
    s = list(seeds)
    if len(s) > 2 and s == list(range(s[0], s[-1] + 1)):
        return f"{s[0]}..{s[-1]}"
    return ",".join(str(v) for v in s)
