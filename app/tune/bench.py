"""The figures of tuning's speed (`scripts/bench-tune`): the target case of 54 gains over 20
scenarios of 30 s at 50 Hz with 3,000 candidates (about 9e7 robot-steps), wall time with the
optimiser included and the optimiser's own share, candidates/s and robot-steps/s, locally and
on a local Dask cluster of two worker processes; how one generation's time scales with the
candidates, the scenarios and the workers; and the wall time to beat Table 1 by 10 % on the
objective on the rear and on the random case.

`--scale F` shrinks every size by F (the test suite runs it at a small F); the figures are
printed with the machine's load average beside them, since shared machines vary.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import time
from typing import Any

import numpy as np

import kb
from app.tune.cluster import DaskEvaluator
from app.tune.command import DEFAULT_TRAIN, DEFAULT_VALIDATION_SEEDS, parse_seeds
from app.tune.objective import Aggregate, Harm
from app.tune.search import LocalEvaluator, Progress, TuneSpec, search_cases, tune
from sim.engine import evaluate_gains
from sim.scenarios import RunSpec

TARGET_SCENARIOS = ("rear", "line", "circle", "lateral", "random")
TARGET_RANDOM_SEEDS = 16  # rear, line, circle, lateral once + 16 random seeds = 20 cases
VALIDATION = DEFAULT_TRAIN  # tune's default validation: the seven training families
VALIDATION_SEEDS = parse_seeds(DEFAULT_VALIDATION_SEEDS)  # seeds 100-109: 70 cases of 30 s


def _load() -> str:
    one, five, fifteen = os.getloadavg()
    return f"{one:.2f} {five:.2f} {fifteen:.2f}"


def _spec(budget: int, duration_s: float, seeds: int, popsize: int | None,
          scenarios: tuple[str, ...] = TARGET_SCENARIOS) -> TuneSpec:  # fmt: skip
    return TuneSpec(scenarios=scenarios, seeds=seeds, budget=budget, popsize=popsize,
                    base=dataclasses.replace(RunSpec(), duration_s=duration_s))  # fmt: skip


def target_case(scale: float, popsize: int | None, client: Any = None,
                validated: bool = False) -> dict[str, Any]:  # fmt: skip
    """The target case; `validated`: also the validation of `tune`'s default (each
    generation's 3 best on its 70 validation flights, here of 30 s; do no harm on the
    families' means, CVaR, smoothness), no early stop."""
    table = kb.default_document().to_table()
    budget = max(4, round(3000 * scale))
    spec = _spec(budget, 30.0 * max(scale, 0.02), TARGET_RANDOM_SEEDS, popsize)
    if validated:
        spec = dataclasses.replace(
            spec, validation=VALIDATION, validation_seeds=VALIDATION_SEEDS, harm=Harm(),
            aggregate=Aggregate("cvar"), smoothness=0.1,
        )  # fmt: skip
    factory: Any = LocalEvaluator if client is None else (lambda c: DaskEvaluator(client, c))
    cpu0 = time.process_time()
    r = tune(spec, table, evaluator_factory=factory)
    cpu_s = time.process_time() - cpu0  # this process's cores: what a shared machine's load
    # does not inflate (it only delays), so cpu_s / the cores is the time on a quiet machine
    where = "local"
    if client is not None:
        where = f"dask, {len(client.scheduler_info()['workers'])} workers"
    return {
        "where": where + (", with validation" if validated else ""),
        "cases": len(r.labels),
        "validation_cases": len(r.validation_labels),
        "validated": r.validation_evaluations,
        "candidates": r.evaluations,
        "popsize": r.popsize,
        "robot_steps": r.robot_steps,
        "wall_s": r.wall_s,
        "cpu_s": cpu_s,
        "evaluate_s": r.evaluate_s,
        "optimiser_share": r.optimiser_share,
        "candidates_per_s": r.evaluations / r.wall_s,
        "robot_steps_per_s": r.robot_steps / r.wall_s,
        "objective": r.objective,
        "load": _load(),
    }


def scaling(scale: float, client: Any = None) -> list[dict[str, Any]]:
    """One generation's evaluate_gains call for several candidate counts and case counts."""
    table = kb.default_document().to_table()
    duration = 30.0 * max(scale, 0.02)
    rows = []
    base = _spec(2, duration, TARGET_RANDOM_SEEDS, None)
    all_cases, _ = search_cases(base, table, "expert-smooth")
    rng = np.random.default_rng(0)
    for n_cases in (5, 10, 20):
        cases = all_cases[:n_cases]
        remote = DaskEvaluator(client, cases) if client is not None else None  # sent once
        for k in (15, 60, 240):
            k = max(2, round(k * min(1.0, scale * 10)))
            gains = table.gains[None] * rng.uniform(0.7, 1.3, size=(k, *table.gains.shape))
            for where in ("local, 1 core", "local, 2 cores", "dask") if client else (
                "local, 1 core", "local, 2 cores"):  # fmt: skip
                t0 = time.perf_counter()
                if remote is not None and where == "dask":
                    remote(gains, None, None)
                else:
                    evaluate_gains(cases, gains, parallel=where.endswith("2 cores"))
                dt = time.perf_counter() - t0
                steps = k * sum(c.n_steps or 0 for c in cases)
                rows.append({"cases": n_cases, "candidates": k, "where": where, "wall_s": dt,
                             "robot_steps_per_s": steps / dt, "load": _load()})  # fmt: skip
    return rows


def time_to_beat(scenario: str, scale: float, target: float = 0.9) -> dict[str, Any]:
    """Wall time (with the optimiser) until the best objective is at most target x Table 1's."""
    table = kb.default_document().to_table()
    budget = max(4, round(30_000 * scale))  # the search stops as soon as it gets there
    spec = _spec(budget, 20.0 * max(scale, 0.05), 1, None, (scenario,))
    reached: dict[str, float] = {}

    def watch(p: Progress) -> None:
        if p.best <= target * p.start and "s" not in reached:
            reached.update(s=p.elapsed_s, evaluations=float(p.evaluations))

    class Stop:
        def __call__(self) -> bool:
            return "s" in reached

    r = tune(spec, table, on_progress=watch, should_stop=Stop())
    return {"scenario": scenario, "target": target, "reached": "s" in reached,
            "wall_s": reached.get("s"), "evaluations": reached.get("evaluations"),
            "best": r.objective, "load": _load()}  # fmt: skip


def _warm() -> None:
    table = kb.default_document().to_table()
    cases, _ = search_cases(_spec(2, 0.1, 1, None, ("rear",)), table, "expert-smooth")
    evaluate_gains(cases, table.gains[None])


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="bench-tune", description=__doc__.split("\n\n")[0])
    p.add_argument("--scale", type=float, default=1.0, help="shrink every size (default 1)")
    p.add_argument("--popsize", type=int, default=None, help="CMA-ES population (default cma's)")
    p.add_argument("--no-dask", action="store_true", help="skip the local Dask cluster")
    p.add_argument("--json", action="store_true")
    args = p.parse_args(argv)
    out: dict[str, Any] = {"load_at_start": _load(), "cpus": os.cpu_count()}
    _warm()  # load the compiled kernel, so that no figure includes it
    out["target_local"] = target_case(args.scale, args.popsize)
    out["target_validated"] = target_case(args.scale, args.popsize, validated=True)
    out["validation_cost"] = out["target_validated"]["wall_s"] / out["target_local"]["wall_s"]
    client = cluster = None
    if not args.no_dask:
        from distributed import Client, LocalCluster

        cluster = LocalCluster(n_workers=2, processes=True, threads_per_worker=1,
                               dashboard_address=None)  # fmt: skip
        client = Client(cluster)
        client.run(_warm)
    try:
        if client is not None:
            out["target_dask"] = target_case(args.scale, args.popsize, client)
        out["scaling"] = scaling(args.scale, client)
    finally:
        if client is not None:
            client.close()
            cluster.close()  # type: ignore[union-attr]
    out["beat_table1_by_10pct"] = [time_to_beat(s, args.scale) for s in ("rear", "random")]
    out["load_at_end"] = _load()
    if args.json:
        print(json.dumps(out, indent=2))
    else:
        print(format_report(out))
    return 0


def format_report(out: dict[str, Any]) -> str:
    lines = [f"cpus {out['cpus']}, load average at start {out['load_at_start']}"]
    for key in ("target_local", "target_validated", "target_dask"):
        t = out.get(key)
        if t is None:
            continue
        val = (f" + {t['validated']} validated x {t['validation_cases']} cases"
               if t["validation_cases"] else "")  # fmt: skip
        lines.append(
            f"target case, {t['where']}: {t['candidates']} candidates (popsize {t['popsize']}) x "
            f"{t['cases']} cases{val}, {t['robot_steps']:.3g} robot-steps in {t['wall_s']:.2f} s "
            f"(CPU {t['cpu_s']:.1f} s) "
            f"(optimiser and bookkeeping {t['optimiser_share'] * 100:.1f} %), "
            f"{t['candidates_per_s']:.0f} candidates/s, "
            f"{t['robot_steps_per_s']:.3g} robot-steps/s, "
            f"objective {t['objective']:.3f}; load {t['load']}"
        )
    lines.append(f"with validation / without: {out['validation_cost']:.2f}x the wall time")
    lines.append("one generation (one evaluate_gains call):")
    lines.append(
        f"{'cases':>6} {'cands':>6} {'where':>15} {'wall s':>8} {'robot-steps/s':>14}  load"
    )
    for r in out["scaling"]:
        lines.append(f"{r['cases']:>6} {r['candidates']:>6} {r['where']:>15} {r['wall_s']:>8.3f} "
                     f"{r['robot_steps_per_s']:>14.3g}  {r['load']}")  # fmt: skip
    for b in out["beat_table1_by_10pct"]:
        if b["reached"]:
            lines.append(f"beat Table 1 by 10 % on {b['scenario']}: {b['wall_s']:.2f} s, "
                         f"{b['evaluations']:.0f} evaluations; load {b['load']}")  # fmt: skip
        else:
            lines.append(f"beat Table 1 by 10 % on {b['scenario']}: not reached (best "
                         f"{b['best']:.3f}); load {b['load']}")  # fmt: skip
    lines.append(f"load average at end {out['load_at_end']}")
    return "\n".join(lines)


if __name__ == "__main__":
    sys.exit(main())
