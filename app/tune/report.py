"""The report of a tuning run (`--report DIR`): README.md and PNG plots (matplotlib, Agg).

- the objective's terms before and after on the searched cases;
- a held-out check: the paper's four metrics (and the switch jump) on seeds after the
  searched ones and on built-in scenarios the search did not use, for the starting knowledge
  base, the tuned one, the fixed-gain PID as Table 1 gives it and, if it was run, the
  fixed-gain PID tuned with the same budget; which metric improved and which did not;
- the convergence of the objective, trajectories of a few scenarios, the gains changed cell
  by cell; the timing (wall time, the optimiser's share, candidates/s, robot-steps/s).
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np

from app.tune.objective import TERMS, case_terms, mean_terms, score
from app.tune.search import TERM_LABELS, TuneResult, search_cases, tuned_table
from sim.engine import evaluate_gains, simulate
from sim.expert import GAIN_NAMES, RuleTable
from sim.target import BUILTIN

__all__ = ["held_out_check", "write_report"]

UNITS = {"average": "m", "overshoot": "m", "steady": "m", "time": "s", "jump": "", "control": ""}
TRAJECTORY_SCENARIOS = 3


def _cols(result: TuneResult, table: RuleTable) -> RuleTable:
    return tuned_table(table, result)


def held_out_check(
    start: RuleTable, result: TuneResult, baseline: TuneResult | None, held_out_seeds: int
) -> dict[str, Any]:
    """Term means [len(TERMS)] per controller on the held-out cases (seeds after the searched
    ones for seeded scenarios, and the built-in scenarios not searched, seed 0)."""
    spec = result.spec
    seeds = list(range(spec.seeds, spec.seeds + held_out_seeds))
    groups: dict[str, tuple[list[str], list[int]]] = {}
    seeded = [s for s in spec.scenarios if s == "random"]
    if seeded and seeds:
        groups["held-out seeds"] = (seeded, seeds)
    others = [s for s in BUILTIN if s not in spec.scenarios]
    if others:
        groups["held-out scenarios"] = (others, [0])
    out: dict[str, Any] = {}
    pid_start = np.asarray(spec.base.pid_gains, dtype=np.float64).reshape(1, 1, 1, 6)
    for group, (names, seed_list) in groups.items():
        rows: dict[str, np.ndarray] = {}
        cases, labels = search_cases(spec, start, "expert-smooth", names, seed_list)
        if result.spec.controller != "pid":
            tuned = _cols(result, start)
            gains = np.stack([start.gains, tuned.gains])
            d = np.stack([start.distance_thresholds_m, tuned.distance_thresholds_m])
            a = np.stack([start.angle_thresholds_rad, tuned.angle_thresholds_rad])
            m = evaluate_gains(cases, gains, d, a)
            terms = case_terms(m)
            rows["Table 1, expert-smooth"] = terms[0]
            rows["tuned, expert-smooth"] = terms[1]
        else:
            rows["Table 1, expert-smooth"] = case_terms(evaluate_gains(cases, start.gains[None]))[0]
        pid_cases, _ = search_cases(spec, start, "pid", names, seed_list)
        pid_gains = [pid_start]
        if result.spec.controller == "pid":
            pid_gains.append(result.gains[None])
        elif baseline is not None:
            pid_gains.append(baseline.gains[None])
        pm = case_terms(evaluate_gains(pid_cases, np.concatenate(pid_gains)))
        rows["PID, Table 1's gains"] = pm[0]
        if len(pm) > 1:
            rows["PID, tuned"] = pm[1]
        ref = rows["Table 1, expert-smooth"]
        objective = {k: float(score(v[None], ref, spec.weights)[0]) for k, v in rows.items()}
        rows = {k: mean_terms(v) for k, v in rows.items()}
        out[group] = {
            "cases": [f"{n}:{s}" for n, s in labels],
            "terms": rows,
            "objective": objective,
        }
    return out


def _fmt(v: float, unit: str) -> str:
    if not math.isfinite(v):
        return "n/a"
    return f"{v:.4g} {unit}".rstrip()


def _terms_table(rows: dict[str, np.ndarray], objective: dict[str, float] | None) -> list[str]:
    names = list(rows)
    lines = ["| term | " + " | ".join(names) + " |", "|---" * (len(names) + 1) + "|"]
    for i, t in enumerate(TERMS):
        cells = " | ".join(_fmt(float(rows[n][i]), UNITS[t]) for n in names)
        lines.append(f"| {TERM_LABELS[t]} | {cells} |")
    if objective is not None:
        lines.append("| **objective** | " + " | ".join(f"{objective[n]:.4f}" for n in names) + " |")
    return lines


def _verdicts(rows: dict[str, np.ndarray], before: str, after: str) -> list[str]:
    out = []
    for i, t in enumerate(TERMS):
        b, a = float(rows[before][i]), float(rows[after][i])
        if not (math.isfinite(a) and math.isfinite(b)):
            word = "not comparable (a run diverged)"
        elif a < b * (1 - 1e-9):
            word = f"improved ({(1 - a / b) * 100 if b else 0:.1f} % lower)"
        elif a <= b * (1 + 1e-9):
            word = "unchanged"
        else:
            word = f"**not improved** ({(a / b - 1) * 100 if b else math.inf:.1f} % higher)"
        out.append(f"- {TERM_LABELS[t]}: {word}")
    return out


def _plot_convergence(path: Path, runs: dict[str, TuneResult]) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4))
    for label, r in runs.items():
        if not r.history:
            continue
        ev, gen, best = zip(*r.history, strict=True)
        ax.plot(ev, best, label=f"{label}: best so far")
        ax.plot(ev, gen, ".", alpha=0.4, label=f"{label}: generation's best")
    ax.axhline(1.0, color="grey", lw=0.8, ls="--", label="Table 1, expert-smooth")
    ax.set_xlabel("candidate evaluations")
    ax.set_ylabel("objective (1 = Table 1)")
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _plot_trajectories(path: Path, start: RuleTable, result: TuneResult) -> list[str]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    spec = result.spec
    ctl = "pid" if spec.controller == "pid" else "expert-smooth"
    names = list(spec.scenarios[:TRAJECTORY_SCENARIOS])
    fig, axes = plt.subplots(1, len(names), figsize=(4.5 * len(names), 4.2), squeeze=False)
    if ctl == "pid":
        before = RuleTable.single_rule(tuple(spec.base.pid_gains))  # type: ignore[arg-type]
        after = RuleTable.single_rule(tuple(float(g) for g in result.gains[0, 0]))  # type: ignore[arg-type]
    else:
        before, after = start, tuned_table(start, result)
    for ax, name in zip(axes[0], names, strict=True):
        for label, tbl, style in (("before", before, "-"), ("tuned", after, "-")):
            pid = [float(g) for g in tbl.gains[0, 0]] if ctl == "pid" else None
            cases, _ = search_cases(spec, tbl, ctl, [name], [0], pid_gains=pid)
            tr = simulate(cases[0]).trace.columns
            if label == "before":
                ax.plot(tr["target_x"], tr["target_y"], "k--", lw=1, label="UAV (reference)")
            ax.plot(tr["x"], tr["y"], style, lw=1.3, label=f"UGV, {label}")
        ax.set_title(f"{name}, seed 0")
        ax.set_aspect("equal", adjustable="datalim")
        ax.set_xlabel("x [m]")
        ax.set_ylabel("y [m]")
        ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return names


def _plot_gains(path: Path, result: TuneResult, rule_names: tuple[str, ...]) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    before = result.start_gains.reshape(-1, 6)
    after = result.gains.reshape(-1, 6)
    change = (after - before) / np.maximum(before, 0.05)
    fig, ax = plt.subplots(figsize=(6, 0.45 * len(before) + 1.5))
    lim = max(float(np.abs(change).max()), 1e-6)
    im = ax.imshow(change, cmap="RdBu_r", vmin=-lim, vmax=lim, aspect="auto")
    ax.set_xticks(range(6), GAIN_NAMES)
    ax.set_yticks(range(len(before)), rule_names[: len(before)])
    for i in range(len(before)):
        for j in range(6):
            ax.text(j, i, f"{after[i, j]:.3g}", ha="center", va="center", fontsize=7)
    fig.colorbar(im, ax=ax, label="change / max(start gain, 0.05)")
    ax.set_title("tuned gains (text) and their change")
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
        f"| {label} | {r.evaluations} | {r.generations} x {r.popsize} | {r.wall_s:.2f} s | "
        f"{r.optimiser_share * 100:.1f} % | {cps:.0f} | {rps:.3g} | {r.stop_reason} |"
    )


def write_report(
    directory: str | Path,
    start_doc: Any,
    result: TuneResult,
    baseline: TuneResult | None = None,
    held_out_seeds: int = 3,
) -> Path:
    """Write DIR/README.md and its PNGs; returns the Markdown file's path."""
    out = Path(directory)
    out.mkdir(parents=True, exist_ok=True)
    start = start_doc.to_table()
    spec = result.spec
    runs = {("PID" if spec.controller == "pid" else "expert-smooth"): result}
    if baseline is not None:
        runs["PID (same budget)"] = baseline
    md = [f"# Tuning report: {start_doc.name}", ""]
    md += [
        f"Searched: {spec.controller}, {spec.mode}, on {', '.join(spec.scenarios)} with seeds "
        f"0..{spec.seeds - 1} ({len(result.labels)} cases of "
        f"{spec.base.duration_s or 20:g} s at {1 / spec.base.dt_s:g} Hz); CMA-ES (cma), "
        f"seed {spec.seed}, budget {spec.budget} evaluations, sigma0 {spec.sigma0:g}. "
        f"Objective weights: {spec.weights.text()} (1 = Table 1 with expert-smooth on the "
        "searched cases).",
        "",
        "## The searched cases, before and after",
        "",
    ]
    rows = {"start": mean_terms(result.start_terms), "tuned": mean_terms(result.terms)}
    objective = {"start": result.start_objective, "tuned": result.objective}
    if baseline is not None:
        rows["PID, Table 1's gains"] = mean_terms(baseline.start_terms)
        rows["PID, tuned"] = mean_terms(baseline.terms)
        objective["PID, Table 1's gains"] = baseline.start_objective
        objective["PID, tuned"] = baseline.objective
    md += [*_terms_table(rows, objective), ""]
    check = held_out_check(start, result, baseline, held_out_seeds)
    md += ["## Held-out check", ""]
    if not check:
        md += ["No held-out cases (every built-in scenario was searched and no seed is left).", ""]
    for group, data in check.items():
        md += [f"### {group}: {', '.join(data['cases'])}", ""]
        md += [*_terms_table(data["terms"], data["objective"]), ""]
        tuned_key = "PID, tuned" if spec.controller == "pid" else "tuned, expert-smooth"
        before_key = (
            "PID, Table 1's gains" if spec.controller == "pid" else "Table 1, expert-smooth"
        )
        md += [f"Each term, {tuned_key} against {before_key}:", ""]
        md += [*_verdicts(data["terms"], before_key, tuned_key), ""]
    md += [
        "A term not improved is one the search traded for the others at the weights above "
        "(`--objective` sets them), or one these cases hardly measure: a random flight that "
        "never stops leaves the UGV outside the settling band at the end, so its time cost "
        "is about the run's duration whatever the gains.",
        "",
    ]
    _plot_convergence(out / "convergence.png", runs)
    md += ["## Convergence", "", "![convergence](convergence.png)", ""]
    names = _plot_trajectories(out / "trajectories.png", start, result)
    md += [
        f"## Trajectories ({', '.join(names)}, seed 0)",
        "",
        "![trajectories](trajectories.png)",
        "",
    ]
    rule_names = start.rule_names if spec.controller != "pid" else ("fixed",)
    _plot_gains(out / "gains.png", result, rule_names)
    md += ["## Gains, cell by cell", "", "![gains](gains.png)", "", *_gain_rows(result, rule_names)]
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
        "| run | evaluations | generations x popsize | wall | optimiser's share | "
        "candidates/s | robot-steps/s | stopped |",
        "|---|---|---|---|---|---|---|---|",
    ]
    md += [_timing(label, r) for label, r in runs.items()]
    path = out / "README.md"
    path.write_text("\n".join(md) + "\n", encoding="utf-8")
    return path
